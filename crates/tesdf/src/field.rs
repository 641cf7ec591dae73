//! The field: settings, storage per block, full and incremental update.

use nalgebra::Point3;
use occmap_octree::{BLOCK_EDGE, BLOCK_VOXELS, BlockIndex, Occupancy, OccupancySource, VoxelIndex};
use rayon::prelude::*;

use crate::edt::{Edt, LANES, Lane, Ranges};
use crate::error::TesdfError;
use crate::pending::{BlockSet, CHUNK_EDGE, Pending, chunk_of};
use occmap_octree::BlockHashMap;

/// Samples per stored block edge: the block's 8 voxels plus one apron voxel from the next block,
/// so that every trilinear cell whose lower corner lies in the block reads one block only.
pub(crate) const APRON_EDGE: usize = BLOCK_EDGE + 1;
/// Samples per stored block (`9^3`).
pub(crate) const APRON_SAMPLES: usize = APRON_EDGE * APRON_EDGE * APRON_EDGE;

/// Largest supported `h_b / s` (the paper's 0.5 m at 0.05 m is 10): beyond it a region's
/// margin, and its memory, would grow without bound.
pub const MAX_TRUNCATION_VOXELS: f64 = 64.0;

/// Settings of a [`Tesdf`].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct TesdfSettings {
    /// The truncation bound `h_b` of eq. (2), metres: `|h| <= h_b`. Default 0.5 m (the paper).
    /// Must be finite and at least one voxel.
    pub truncation_m: f64,
    /// Recompute independent chunks on the rayon pool. The result is the same either way
    /// (exact); default `true`.
    pub parallel: bool,
    /// [`Tesdf::update_around`] and [`Tesdf::refresh_around`]: every out-of-date block with a
    /// sample within this distance of the given point is recomputed, metres. Default 2 m: in
    /// our flights the on-board safety filter (`teleop-safety`) reads the field within 1.3-1.9 m
    /// of the camera around the vehicle (its collision envelope along the look-ahead; the
    /// vehicle moves 7 cm between depth frames at 1 m/s and 15 Hz), and within this radius of
    /// the operator's reference around it (refreshed there before each tick). Must be finite
    /// and non-negative.
    pub focus_radius_m: f64,
    /// [`Tesdf::update_around`]: while an update has recomputed fewer blocks than this, it
    /// also recomputes out-of-date blocks beyond the radius, nearest first (the nearest chunk
    /// of `8^3` blocks first, the nearest blocks within it first), so that the field
    /// catches up where the vehicle is not (yet) when there is little to do near it. Default
    /// 128 (the blocks within the radius come first and are never limited).
    pub focus_block_budget: usize,
}

impl Default for TesdfSettings {
    fn default() -> Self {
        Self {
            truncation_m: 0.5,
            parallel: true,
            focus_radius_m: 2.0,
            focus_block_budget: 128,
        }
    }
}

impl TesdfSettings {
    /// Checks the settings on their own (the voxel size is checked at
    /// [`Tesdf::update`]).
    pub fn validate(&self) -> Result<(), TesdfError> {
        if !(self.truncation_m.is_finite() && self.truncation_m > 0.0) {
            return Err(TesdfError::InvalidTruncation(self.truncation_m));
        }
        if !(self.focus_radius_m.is_finite() && self.focus_radius_m >= 0.0) {
            return Err(TesdfError::InvalidFocusRadius(self.focus_radius_m));
        }
        Ok(())
    }
}

/// What an [`update`](Tesdf::update) did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UpdateStats {
    /// Blocks the source reported as changed since the last update.
    pub reported_blocks: usize,
    /// Of those, the blocks where a voxel changed between free and not free (log-odds
    /// changes that keep every class, and changes between occupied and unknown, leave the
    /// field as it is).
    pub class_changed_blocks: usize,
    /// Blocks whose field was recomputed: those with a sample within `h_b + s/2` (the
    /// dependency radius, rounded up) of a voxel that changed class.
    pub recomputed_blocks: usize,
    /// Distance-transform regions (chunks of up to `8^3` blocks plus the margin) processed.
    pub regions: usize,
    /// Voxels in those regions, margins included.
    pub region_voxels: usize,
    /// Whether the field was rebuilt from scratch (first update, new voxel size, or a source
    /// whose revision went backwards).
    pub full: bool,
    /// Blocks left out of date after the update (only [`Tesdf::update_around`] leaves any):
    /// they read as unknown, [`SampleStatus::Pending`](crate::SampleStatus::Pending).
    pub pending_blocks: usize,
}

/// A truncated Euclidean signed distance field over an [`OccupancySource`] (paper, eq. 2).
///
/// # Convention
/// A voxel is safe when [`Occupancy::Free`]; occupied and unknown voxels are unsafe. The
/// boundary of the free set is the set of faces between a safe and an unsafe voxel. At a voxel
/// centre `c` the stored sample is
///
/// `h(c) = ± min(h_b, s (|c - q|_vox - 1/2))`, `+` for a free voxel, `-` otherwise,
///
/// where `q` is the nearest centre of a voxel of the opposite class (exact Euclidean distance
/// in voxel units, by a separable squared EDT) and `s` the voxel size. Subtracting half a voxel
/// removes the bias of centre-to-centre distances: two face-adjacent voxels of opposite
/// classes get `+s/2` and `-s/2`, so the interpolated field crosses zero exactly on their
/// common face and its slope across it is 1. For a plane boundary along a grid axis the samples
/// are then exact distances to the face.
///
/// Between centres the field is the trilinear interpolant of the samples (see
/// [`Tesdf::sample`]). Outside every stored block (nothing observed within `h_b`) the field is
/// `-h_b` with a zero gradient.
///
/// # Updates
/// [`Tesdf::update`] brings every block up to date: the field then equals a full
/// recomputation. [`Tesdf::update_around`] brings up to date only the blocks near a point (the
/// vehicle) and a few more, nearest first; the other blocks whose samples changed are
/// *pending*: they read as unknown (`-h_b`, zero gradient, [`SampleStatus::Pending`]), which
/// is never more optimistic than the truth, until an update or [`Tesdf::refresh_around`]
/// reaches them. Every block that is
/// not pending equals the full recomputation (tested along simulated flights).
///
/// [`SampleStatus::Pending`]: crate::SampleStatus::Pending
#[derive(Clone, Debug)]
pub struct Tesdf {
    settings: TesdfSettings,
    /// Voxel size of the source the field was built from; `None` before the first update.
    voxel_size_m: Option<f64>,
    /// Free-ness of every observed block's voxels, mirrored from the source at each update.
    classes: BlockHashMap<Box<FreeMask>>,
    /// Samples of every block whose `9^3` samples are not all `-h_b` and that is not pending.
    pub(crate) blocks: BlockHashMap<Box<[f32; APRON_SAMPLES]>>,
    /// Blocks whose samples may have changed since they were last computed (see
    /// [`Tesdf::update_around`]); none of them is in `blocks`.
    pub(crate) pending: Pending,
    /// The last refresh's focus and [`Pending::marked`] then: the same focus with no block
    /// marked since has nothing left to refresh.
    refreshed: Option<([u64; 3], u64)>,
    last_revision: Option<u64>,
    scratch: Scratch,
    output: RegionOutput,
    /// `1 / s`, or 0 before the first update.
    pub(crate) inv_voxel: f64,
    /// `-h_b` as stored.
    pub(crate) outside: f32,
}

impl Tesdf {
    /// An empty field (every point unknown: `-h_b`) with validated settings.
    pub fn new(settings: TesdfSettings) -> Result<Self, TesdfError> {
        settings.validate()?;
        Ok(Self {
            settings,
            voxel_size_m: None,
            classes: BlockHashMap::default(),
            blocks: BlockHashMap::default(),
            pending: Pending::default(),
            refreshed: None,
            last_revision: None,
            scratch: Scratch::default(),
            output: RegionOutput::default(),
            inv_voxel: 0.0,
            outside: -(settings.truncation_m as f32),
        })
    }

    /// The settings.
    pub fn settings(&self) -> &TesdfSettings {
        &self.settings
    }

    /// The truncation bound `h_b`, metres.
    pub fn truncation_m(&self) -> f64 {
        self.settings.truncation_m
    }

    /// Voxel size of the map the field was built from, or `None` before the first update.
    pub fn voxel_size_m(&self) -> Option<f64> {
        self.voxel_size_m
    }

    /// The source revision the field reflects, or `None` before the first update.
    pub fn revision(&self) -> Option<u64> {
        self.last_revision
    }

    /// Number of stored blocks (blocks whose samples are not all `-h_b`).
    pub fn stored_blocks(&self) -> usize {
        self.blocks.len()
    }

    /// Number of pending blocks: out of date, read as unknown until an update or a refresh
    /// reaches them
    /// (see [`Tesdf::update_around`]; 0 after [`Tesdf::update`]).
    pub fn pending_blocks(&self) -> usize {
        self.pending.len()
    }

    /// Whether a block is pending.
    pub fn is_pending(&self, block: BlockIndex) -> bool {
        self.pending.contains(block)
    }

    /// The stored samples (`9^3`, index `x + 9 y + 81 z`, voxels `8 b ..= 8 b + 8` per axis) of a
    /// block, or `None` when the block is all `-h_b`.
    pub fn block_samples(&self, block: BlockIndex) -> Option<&[f32; APRON_SAMPLES]> {
        self.blocks.get(&block).map(|b| &**b)
    }

    /// The sample at a voxel centre, metres (`-h_b` where nothing is stored).
    pub fn voxel_value(&self, voxel: VoxelIndex) -> f32 {
        let block = occmap_octree::block_of_voxel(voxel);
        let i = occmap_octree::voxel_in_block(voxel);
        let edge = BLOCK_EDGE;
        let (x, y, z) = (i % edge, (i / edge) % edge, i / (edge * edge));
        self.blocks
            .get(&block)
            .map_or(self.outside, |b| b[x + APRON_EDGE * (y + APRON_EDGE * z)])
    }

    /// Every stored block with its samples, in no particular order.
    pub fn blocks(&self) -> impl Iterator<Item = (BlockIndex, &[f32; APRON_SAMPLES])> {
        self.blocks.iter().map(|(k, b)| (*k, &**b))
    }

    /// Brings the field up to date with `source`: on the first call (or after a change of
    /// voxel size, or if the source's revision went backwards) a full computation, afterwards
    /// only the blocks within `h_b` of blocks whose voxel classes changed since the last call.
    ///
    /// The result is identical to a full recomputation (tested). Blocks left pending by
    /// [`Tesdf::update_around`] are brought up to date too.
    pub fn update(&mut self, source: &impl OccupancySource) -> Result<UpdateStats, TesdfError> {
        self.update_with(source, None)
    }

    /// Like [`Tesdf::update`], but recomputes now only the out-of-date blocks with a sample
    /// within [`TesdfSettings::focus_radius_m`] of `focus` (the vehicle, world frame, metres),
    /// and then, nearest first (by chunk of `8^3` blocks, then by block), more until
    /// [`TesdfSettings::focus_block_budget`] blocks are recomputed in all. The others
    /// stay pending and read as unknown (`-h_b`, zero gradient,
    /// [`SampleStatus::Pending`](crate::SampleStatus::Pending)) until an update or
    /// [`Tesdf::refresh_around`] reaches them.
    ///
    /// Every query within the focus radius of `focus` then equals that of a full
    /// recomputation, and so does every block that is not pending (tested). The cost follows
    /// the changes near the vehicle, not the whole frontier of observed space: a far block
    /// whose samples change over many frames is computed once, when it is needed.
    ///
    /// A `focus` with a NaN or infinite coordinate is near nothing: only the budget is spent,
    /// chunk by chunk in index order.
    pub fn update_around(
        &mut self,
        source: &impl OccupancySource,
        focus: &Point3<f64>,
    ) -> Result<UpdateStats, TesdfError> {
        self.update_with(source, Some(focus))
    }

    /// [`Tesdf::update`] (`focus` `None`) and [`Tesdf::update_around`].
    fn update_with(
        &mut self,
        source: &impl OccupancySource,
        focus: Option<&Point3<f64>>,
    ) -> Result<UpdateStats, TesdfError> {
        let s = source.voxel_size_m();
        if !(s.is_finite() && s > 0.0) {
            return Err(TesdfError::InvalidVoxelSize(s));
        }
        let hb = self.settings.truncation_m;
        if hb < s {
            return Err(TesdfError::TruncationBelowVoxel {
                truncation_m: hb,
                voxel_size_m: s,
            });
        }
        if hb / s > MAX_TRUNCATION_VOXELS {
            return Err(TesdfError::TruncationTooWide {
                truncation_m: hb,
                voxel_size_m: s,
                max_voxels: MAX_TRUNCATION_VOXELS,
            });
        }
        let revision = source.revision();
        let full = self.voxel_size_m != Some(s) || self.last_revision.is_none_or(|r| revision < r);
        let mut reported = Vec::new();
        if full {
            self.classes.clear();
            self.blocks.clear();
            self.pending.clear();
            self.voxel_size_m = Some(s);
            self.inv_voxel = 1.0 / s;
            source.observed_blocks(&mut reported);
        } else if self.last_revision == Some(revision) {
            if self.pending.is_empty() {
                return Ok(UpdateStats::default());
            }
            // Nothing new from the source; the pending blocks may still be due.
        } else if let Some(r) = self.last_revision {
            source.changed_blocks_since(r, &mut reported);
        }
        reported.sort_unstable();
        reported.dedup();

        // Mirror the classes (free or not); keep the blocks where one changed, with the box
        // of the voxels that changed.
        let mut class_changed: Vec<(BlockIndex, [usize; 3], [usize; 3])> = Vec::new();
        let mut states = [Occupancy::Unknown; BLOCK_VOXELS];
        let mut mask: FreeMask = [0; BLOCK_VOXELS];
        const UNOBSERVED: FreeMask = [0; BLOCK_VOXELS];
        for &b in &reported {
            let observed = source.block_occupancy(b, &mut states);
            let key = b;
            if observed {
                for (m, s) in mask.iter_mut().zip(&states) {
                    *m = u8::from(*s == Occupancy::Free);
                }
                let old = self.classes.get(&key).map_or(&UNOBSERVED, |m| &**m);
                if let Some((lo, hi)) = changed_box(old, &mask) {
                    class_changed.push((b, lo, hi));
                }
                if mask == UNOBSERVED {
                    // Nothing free: the same as unobserved for the field.
                    self.classes.remove(&key);
                } else {
                    match self.classes.get_mut(&key) {
                        Some(old) => **old = mask,
                        None => {
                            self.classes.insert(key, Box::new(mask));
                        }
                    }
                }
            } else if let Some(old) = self.classes.remove(&key)
                && let Some((lo, hi)) = changed_box(&old, &UNOBSERVED)
            {
                class_changed.push((b, lo, hi));
            }
        }

        let geometry = Geometry::new(s, hb);
        // Blocks with a sample within the dependency radius of a changed voxel.
        let mut affected = BlockSet::default();
        for (b, lo, hi) in &class_changed {
            geometry.affected_blocks(*b, *lo, *hi, |t| {
                affected.insert(t);
            });
        }
        // What is due now: everything, or (with a focus) what is near it and the nearest few
        // beyond; the rest waits, read as unknown.
        let mut targets: Vec<BlockIndex> = Vec::with_capacity(affected.len());
        match focus {
            None => {
                targets.extend(affected.into_blocks());
                self.pending.take_all(&mut targets);
            }
            Some(focus) => {
                // A non-finite focus is near nothing (and has no distances: the budget goes
                // in index order). The radius gets a little slack so that rounding never
                // leaves a block that a query within the radius reads out of date.
                let finite = focus.iter().all(|c| c.is_finite());
                let r = self.settings.focus_radius_m + 1e-6 * s;
                let r2 = r * r;
                let near = |b: BlockIndex| finite && geometry.distance2_to_block(focus, b) <= r2;
                for b in affected.into_blocks() {
                    if near(b) {
                        targets.push(b);
                        self.pending.remove(b);
                    } else {
                        self.blocks.remove(&b);
                        self.pending.insert(b);
                    }
                }
                if finite {
                    let (lo, hi) = geometry.chunks_within(focus, r);
                    self.pending.take_near(lo, hi, near, &mut targets);
                }
                targets.sort_unstable();
                targets.dedup();
                let key = |d2: f64| if finite { d2 } else { 0.0 };
                self.pending.take_first(
                    self.settings
                        .focus_block_budget
                        .saturating_sub(targets.len()),
                    |c| key(geometry.distance2_to_chunk(focus, c)),
                    |b| key(geometry.distance2_to_block(focus, b)),
                    &mut targets,
                );
            }
        }
        let mut stats = UpdateStats {
            reported_blocks: reported.len(),
            class_changed_blocks: class_changed.len(),
            full,
            ..UpdateStats::default()
        };
        self.recompute(targets, &geometry, &mut stats);
        self.last_revision = Some(revision);
        Ok(stats)
    }

    /// Recomputes the pending blocks with a sample within
    /// [`TesdfSettings::focus_radius_m`] of `focus`, from the classes of the last update (no
    /// new data is read, no budget is spent); returns how many. Cheap when none is pending
    /// there. For a reader about to query the field away from the last focus (the pipeline
    /// calls it at the operator's reference before filtering): afterwards every query within
    /// the radius of `focus` equals the full recomputation's, too.
    ///
    /// Its cost is that of the blocks it recomputes, about 25 µs each on one core at the
    /// paper's settings: nothing when the point is near the last focus (the blocks there are up
    /// to date), up to the whole sphere (a few hundred blocks, 15-20 ms) for a point in a
    /// region seen only from afar and never updated since.
    pub fn refresh_around(&mut self, focus: &Point3<f64>) -> usize {
        let (Some(s), false) = (self.voxel_size_m, self.pending.is_empty()) else {
            return 0;
        };
        if !focus.iter().all(|c| c.is_finite()) {
            return 0;
        }
        // A repeat (the same point, as a reference held still tick after tick, and no block
        // marked pending since) finds nothing: the look through the pending blocks is skipped.
        let repeat = (focus.coords.map(f64::to_bits).into(), self.pending.marked());
        if self.refreshed == Some(repeat) {
            return 0;
        }
        let geometry = Geometry::new(s, self.settings.truncation_m);
        let r = self.settings.focus_radius_m + 1e-6 * s;
        let r2 = r * r;
        let mut targets = Vec::new();
        let (lo, hi) = geometry.chunks_within(focus, r);
        self.pending.take_near(
            lo,
            hi,
            |b| geometry.distance2_to_block(focus, b) <= r2,
            &mut targets,
        );
        let mut stats = UpdateStats::default();
        self.recompute(targets, &geometry, &mut stats);
        self.refreshed = Some(repeat);
        stats.recomputed_blocks
    }

    /// Computes and stores the samples of `targets` (none pending), one distance transform per
    /// planned box; fills the recomputation figures of `stats`.
    fn recompute(
        &mut self,
        mut targets: Vec<BlockIndex>,
        geometry: &Geometry,
        stats: &mut UpdateStats,
    ) {
        targets.sort_unstable();
        targets.dedup();
        // Group by chunk, deterministically, then split each chunk where boxes that fit its
        // targets cost less than one box around them all.
        targets.sort_unstable_by_key(|b| (chunk_of(*b), *b));
        let mut groups: Vec<std::ops::Range<usize>> = Vec::new();
        let mut start = 0;
        while start < targets.len() {
            let c = chunk_of(targets[start]);
            let mut end = start + 1;
            while end < targets.len() && chunk_of(targets[end]) == c {
                end += 1;
            }
            let origin = c.map(|c| c * CHUNK_EDGE);
            geometry.plan(
                &mut targets[start..end],
                start,
                origin,
                CHUNK_EDGE,
                &mut groups,
            );
            start = end;
        }
        stats.recomputed_blocks = targets.len();
        stats.regions = groups.len();
        stats.pending_blocks = self.pending.len();
        if self.settings.parallel && groups.len() > 1 {
            let classes = &self.classes;
            let results: Vec<RegionOutput> = groups
                .par_iter()
                .map_init(Scratch::default, |scratch, range| {
                    let mut out = RegionOutput::default();
                    out.voxels =
                        scratch.compute(classes, &targets[range.clone()], geometry, &mut out);
                    out
                })
                .collect();
            for (range, out) in groups.iter().zip(&results) {
                stats.region_voxels += out.voxels;
                self.store(&targets[range.clone()], out);
            }
        } else {
            let mut out = std::mem::take(&mut self.output);
            for range in &groups {
                let voxels = self.scratch.compute(
                    &self.classes,
                    &targets[range.clone()],
                    geometry,
                    &mut out,
                );
                stats.region_voxels += voxels;
                self.store(&targets[range.clone()], &out);
            }
            self.output = out;
        }
    }

    /// Stores the samples of `targets` computed into `out` (drops the all `-h_b` blocks).
    fn store(&mut self, targets: &[BlockIndex], out: &RegionOutput) {
        for (i, b) in targets.iter().enumerate() {
            let key = *b;
            if out.outside[i] {
                self.blocks.remove(&key);
                continue;
            }
            let src = &out.samples[i * APRON_SAMPLES..(i + 1) * APRON_SAMPLES];
            match self.blocks.get_mut(&key) {
                Some(stored) => stored.copy_from_slice(src),
                None => {
                    let mut samples = Box::new([0.0f32; APRON_SAMPLES]);
                    samples.copy_from_slice(src);
                    self.blocks.insert(key, samples);
                }
            }
        }
    }
}

/// The samples of one region's target blocks, `APRON_SAMPLES` per block in target order.
#[derive(Clone, Debug, Default)]
struct RegionOutput {
    samples: Vec<f32>,
    /// Per target block: all its samples are `-h_b`.
    outside: Vec<bool>,
    /// Voxels of the region, margins included.
    voxels: usize,
}

/// Transform buffers of both lane widths.
#[derive(Clone, Debug, Default)]
struct Scratch {
    narrow: Edt<u8>,
    wide: Edt<i16>,
}

impl Scratch {
    /// Computes the samples of `targets` (blocks of one chunk) with one distance transform
    /// over their bounding box plus the margin; returns the region's voxel count.
    fn compute(
        &mut self,
        classes: &BlockHashMap<Box<FreeMask>>,
        targets: &[BlockIndex],
        g: &Geometry,
        out: &mut RegionOutput,
    ) -> usize {
        if g.cap2 < u32::from(u8::MAX) {
            compute_region(&mut self.narrow, classes, targets, g, out)
        } else {
            compute_region(&mut self.wide, classes, targets, g, out)
        }
    }
}

/// Free-ness of a block's voxels (index `x + 8 y + 64 z`): the one thing the field depends on.
type FreeMask = [u8; BLOCK_VOXELS];

/// See [`Scratch::compute`].
fn compute_region<L: Lane>(
    edt: &mut Edt<L>,
    classes: &BlockHashMap<Box<FreeMask>>,
    targets: &[BlockIndex],
    g: &Geometry,
    out: &mut RegionOutput,
) -> usize {
    let edge = BLOCK_EDGE as i32;
    let (lo, hi) = bounds(targets);
    // Target voxels: 8 lo ..= 8 hi + 8 per axis (the apron included); region adds margin.
    let origin: VoxelIndex = [0, 1, 2].map(|k| edge * lo[k] - g.margin);
    // The target's x extent is padded to whole vectors of the passes (`edt::LANES`): the extra
    // columns are real voxels of the region, computed and not stored.
    let extent = |k: usize| -> usize {
        let n = ((hi[k] - lo[k] + 1) * edge + 1) as usize;
        if k == 0 { n.div_ceil(LANES) * LANES } else { n }
    };
    let dims = [0, 1, 2].map(|k| extent(k) + 2 * g.margin as usize);
    let target: Ranges = [0, 1, 2].map(|k| {
        let first = g.margin as usize;
        first..first + extent(k)
    });
    edt.prepare(dims, &target);
    fill_classes(&mut edt.free, classes, origin, dims);
    edt.transform(g.cap2);

    out.samples.clear();
    out.samples.resize(targets.len() * APRON_SAMPLES, 0.0);
    out.outside.clear();
    let outside = g.lut_unsafe[g.lut_unsafe.len() - 1];
    for (t, b) in targets.iter().enumerate() {
        let samples = &mut out.samples[t * APRON_SAMPLES..(t + 1) * APRON_SAMPLES];
        let base = [0, 1, 2].map(|k| (edge * (b[k] - lo[k])) as usize);
        let mut all_outside = true;
        let last = g.lut_free.len() - 1;
        for z in 0..APRON_EDGE {
            for y in 0..APRON_EDGE {
                let (free, a, b) = edt.target_row(base[1] + y, base[2] + z);
                let row = base[0]..base[0] + APRON_EDGE;
                let dst = &mut samples[APRON_EDGE * (y + APRON_EDGE * z)..][..APRON_EDGE];
                for (((h, &f), &a), &b) in dst
                    .iter_mut()
                    .zip(&free[row.clone()])
                    .zip(&a[row.clone()])
                    .zip(&b[row])
                {
                    *h = if f != 0 {
                        g.lut_free[a.index().min(last)]
                    } else {
                        g.lut_unsafe[b.index().min(last)]
                    };
                    // Exact: truncated samples are `-h_b` as stored, bit for bit.
                    all_outside &= h.to_bits() == outside.to_bits();
                }
            }
        }
        out.outside.push(all_outside);
    }
    dims[0] * dims[1] * dims[2]
}

/// Copies the classes of the region from the mirrored blocks (unobserved = unsafe, as the
/// buffer was reset).
fn fill_classes(
    free: &mut [u8],
    classes: &BlockHashMap<Box<FreeMask>>,
    origin: VoxelIndex,
    dims: [usize; 3],
) {
    let edge = BLOCK_EDGE as i32;
    let end: [i32; 3] = [0, 1, 2].map(|k| origin[k] + dims[k] as i32);
    let b_lo = origin.map(|o| o.div_euclid(edge));
    let b_hi: [i32; 3] = end.map(|e| (e - 1).div_euclid(edge));
    let [nx, ny, _] = dims;
    for bz in b_lo[2]..=b_hi[2] {
        for by in b_lo[1]..=b_hi[1] {
            for bx in b_lo[0]..=b_hi[0] {
                let Some(mask) = classes.get(&[bx, by, bz]) else {
                    continue;
                };
                let base = [bx * edge, by * edge, bz * edge];
                let lo = [0, 1, 2].map(|k| base[k].max(origin[k]));
                let hi = [0, 1, 2].map(|k| (base[k] + edge).min(end[k]));
                let len = (hi[0] - lo[0]) as usize;
                for vz in lo[2]..hi[2] {
                    for vy in lo[1]..hi[1] {
                        let dst = (lo[0] - origin[0]) as usize
                            + nx * ((vy - origin[1]) as usize + ny * (vz - origin[2]) as usize);
                        let src = (lo[0] - base[0]) as usize
                            + BLOCK_EDGE
                                * ((vy - base[1]) as usize + BLOCK_EDGE * (vz - base[2]) as usize);
                        if len == BLOCK_EDGE {
                            // A whole row of the block: one word.
                            free[dst..dst + BLOCK_EDGE]
                                .copy_from_slice(&mask[src..src + BLOCK_EDGE]);
                        } else {
                            free[dst..dst + len].copy_from_slice(&mask[src..src + len]);
                        }
                    }
                }
            }
        }
    }
}

/// The bounding box (inclusive) of a non-empty set of blocks.
fn bounds(blocks: &[BlockIndex]) -> ([i32; 3], [i32; 3]) {
    let mut lo = [i32::MAX; 3];
    let mut hi = [i32::MIN; 3];
    for b in blocks {
        for k in 0..3 {
            lo[k] = lo[k].min(b[k]);
            hi[k] = hi[k].max(b[k]);
        }
    }
    (lo, hi)
}

/// The sample for a voxel of class `free` whose nearest opposite-class centre is at squared
/// distance `d2` voxels (infinite: none within the truncation). The one formula of the
/// convention, shared with the brute-force oracle of the tests.
pub fn signed_value(free: bool, d2: f32, voxel_size_m: f64, truncation_m: f64) -> f32 {
    let magnitude = if d2.is_infinite() {
        truncation_m
    } else {
        ((f64::from(d2).sqrt() - 0.5) * voxel_size_m).min(truncation_m)
    };
    let magnitude = magnitude as f32;
    if free { magnitude } else { -magnitude }
}

/// Sizes derived from the voxel size and the truncation.
struct Geometry {
    /// Voxel size, metres.
    voxel_size_m: f64,
    /// Squared distances (voxel units) above this are truncated anyway: an integer at least
    /// `(h_b / s + 1/2)^2`.
    cap2: u32,
    /// Margin, voxels: every voxel whose class can change a sample lies within it.
    margin: i32,
    /// [`signed_value`] of a free / non-free voxel at squared distance `0 ..= cap2`, then the
    /// truncated value (index `cap2 + 1`).
    lut_free: Vec<f32>,
    lut_unsafe: Vec<f32>,
}

impl Geometry {
    fn new(voxel_size_m: f64, truncation_m: f64) -> Self {
        let reach = truncation_m / voxel_size_m + 0.5;
        let cap2 = (reach * reach).ceil() + 1.0;
        let cap2_int = cap2 as u32;
        let lut = |free: bool| -> Vec<f32> {
            (0..=cap2_int)
                .map(|d2| signed_value(free, d2 as f32, voxel_size_m, truncation_m))
                .chain(std::iter::once(signed_value(
                    free,
                    f32::INFINITY,
                    voxel_size_m,
                    truncation_m,
                )))
                .collect()
        };
        Self {
            voxel_size_m,
            cap2: cap2_int,
            // The passes read `floor(sqrt(cap2))` voxels either way along each axis.
            margin: (cap2.sqrt().floor() as i32).max(1),
            lut_free: lut(true),
            lut_unsafe: lut(false),
        }
    }

    /// The estimated cost of one distance transform over the box of blocks `lo ..= hi`: the
    /// entries the passes compute (pass 1 over every line of the region, for the x of the
    /// target; pass 2 for the x and y of the target on every z; pass 3 for the target), plus
    /// half an entry per region voxel for filling the classes and the feature rows.
    fn region_cost(&self, lo: [i32; 3], hi: [i32; 3]) -> f64 {
        let edge = BLOCK_EDGE as i32;
        let t = [0, 1, 2].map(|k| f64::from((hi[k] - lo[k] + 1) * edge + 1));
        let m = f64::from(2 * self.margin);
        let (tx, ty, tz) = (t[0], t[1], t[2]);
        0.5 * (tx + m) * (ty + m) * (tz + m)
            + tx * (ty + m) * (tz + m)
            + tx * ty * (tz + m)
            + tx * ty * tz
    }

    /// Splits `blocks` (all inside the cube of `edge` blocks at block `origin`; at index
    /// `offset` of the caller's list) into groups, each computed by one transform over its
    /// bounding box: the whole set, or recursively its octants when those cost less
    /// ([`Geometry::region_cost`]). Reorders `blocks`; pushes the groups' index ranges.
    fn plan(
        &self,
        blocks: &mut [BlockIndex],
        offset: usize,
        origin: [i32; 3],
        edge: i32,
        groups: &mut Vec<std::ops::Range<usize>>,
    ) -> f64 {
        let (lo, hi) = bounds(blocks);
        let whole = self.region_cost(lo, hi);
        if edge <= 1 || blocks.len() <= 1 {
            groups.push(offset..offset + blocks.len());
            return whole;
        }
        let half = edge / 2;
        let octant = |b: &BlockIndex| -> usize {
            (0..3)
                .map(|k| usize::from(b[k] >= origin[k] + half) << k)
                .sum()
        };
        blocks.sort_unstable_by_key(|b| (octant(b), *b));
        let mark = groups.len();
        let mut split = 0.0;
        let mut start = 0;
        while start < blocks.len() {
            let o = octant(&blocks[start]);
            let mut end = start + 1;
            while end < blocks.len() && octant(&blocks[end]) == o {
                end += 1;
            }
            let child = [0, 1, 2].map(|k| origin[k] + if o >> k & 1 == 1 { half } else { 0 });
            split += self.plan(&mut blocks[start..end], offset + start, child, half, groups);
            if split >= whole {
                break;
            }
            start = end;
        }
        if split < whole {
            split
        } else {
            groups.truncate(mark);
            groups.push(offset..offset + blocks.len());
            whole
        }
    }

    /// Squared distance, metres, from `p` to the box of the samples of block `t` (the
    /// centres of voxels `8 t ..= 8 t + 8` per axis): a point of the box is read from the block.
    fn distance2_to_block(&self, p: &Point3<f64>, t: BlockIndex) -> f64 {
        self.distance2_to_cube(p, t, BLOCK_EDGE as f64)
    }

    /// Squared distance, metres, from `p` to the samples of any block of chunk `c`.
    fn distance2_to_chunk(&self, p: &Point3<f64>, c: [i32; 3]) -> f64 {
        self.distance2_to_cube(p, c, f64::from(CHUNK_EDGE) * BLOCK_EDGE as f64)
    }

    /// Squared distance, metres, from `p` to the box of voxel centres `edge c ..= edge c +
    /// edge` (voxel units) per axis.
    fn distance2_to_cube(&self, p: &Point3<f64>, c: [i32; 3], edge: f64) -> f64 {
        let s = self.voxel_size_m;
        (0..3)
            .map(|k| {
                let lo = (edge * f64::from(c[k]) + 0.5) * s;
                let hi = lo + edge * s;
                let d = (lo - p[k]).max(p[k] - hi).max(0.0);
                d * d
            })
            .sum()
    }

    /// The chunks (inclusive box) that may hold a block with a sample within `radius_m` of
    /// the finite point `p`, clamped to half the index range (a larger box makes
    /// [`Pending::take_near`] visit the pending chunks instead of the box's).
    fn chunks_within(&self, p: &Point3<f64>, radius_m: f64) -> ([i32; 3], [i32; 3]) {
        let edge = f64::from(CHUNK_EDGE) * BLOCK_EDGE as f64 * self.voxel_size_m;
        let limit = f64::from(i32::MAX / 2);
        let index = |v: f64| v.clamp(-limit, limit) as i32;
        let lo = [0, 1, 2].map(|k| index(((p[k] - radius_m) / edge).floor() - 1.0));
        let hi = [0, 1, 2].map(|k| index(((p[k] + radius_m) / edge).floor() + 1.0));
        (lo, hi)
    }

    /// Calls `f` with every block `t` having a sample (voxels `8 t ..= 8 t + 8` per axis)
    /// within the dependency radius (`sqrt(cap2)`) of a voxel of the box `lo ..= hi` (voxels
    /// within block `c`). A sample depends on a voxel's class only within that radius: farther
    /// classes only enter squared distances above `cap2`, which are truncated.
    fn affected_blocks(
        &self,
        c: BlockIndex,
        lo: [usize; 3],
        hi: [usize; 3],
        mut f: impl FnMut(BlockIndex),
    ) {
        let edge = BLOCK_EDGE as i32;
        let vlo: [i32; 3] = [0, 1, 2].map(|k| edge * c[k] + lo[k] as i32);
        let vhi: [i32; 3] = [0, 1, 2].map(|k| edge * c[k] + hi[k] as i32);
        // Per axis: gap between the sample interval [8t, 8t + 8] and [vlo, vhi].
        let gap = |t: i32, k: usize| -> i64 {
            let (a, b) = (edge * t, edge * t + edge);
            i64::from((vlo[k] - b).max(a - vhi[k]).max(0))
        };
        let range = |k: usize| {
            (vlo[k] - self.margin - edge).div_euclid(edge)..=(vhi[k] + self.margin).div_euclid(edge)
        };
        let cap2 = i64::from(self.cap2);
        for tz in range(2) {
            let gz = gap(tz, 2).pow(2);
            if gz > cap2 {
                continue;
            }
            for ty in range(1) {
                let gy = gz + gap(ty, 1).pow(2);
                if gy > cap2 {
                    continue;
                }
                for tx in range(0) {
                    if gy + gap(tx, 0).pow(2) <= cap2 {
                        f([tx, ty, tz]);
                    }
                }
            }
        }
    }
}

/// The box (block-local voxel indices, inclusive) of the voxels whose class differs, if any.
/// Compares a row of 8 voxels (one word) at a time.
fn changed_box(old: &FreeMask, new: &FreeMask) -> Option<([usize; 3], [usize; 3])> {
    let mut lo = [BLOCK_EDGE; 3];
    let mut hi = [0; 3];
    let mut any = false;
    for (row, (a, b)) in old
        .chunks_exact(BLOCK_EDGE)
        .zip(new.chunks_exact(BLOCK_EDGE))
        .enumerate()
    {
        let word = |r: &[u8]| r.try_into().map_or(0, u64::from_le_bytes);
        let diff = word(a) ^ word(b);
        if diff == 0 {
            continue;
        }
        // Byte x of the word is voxel x of the row (little endian).
        let x_lo = diff.trailing_zeros() as usize / 8;
        let x_hi = 7 - diff.leading_zeros() as usize / 8;
        let (y, z) = (row % BLOCK_EDGE, row / BLOCK_EDGE);
        lo = [lo[0].min(x_lo), lo[1].min(y), lo[2].min(z)];
        hi = [hi[0].max(x_hi), hi[1].max(y), hi[2].max(z)];
        any = true;
    }
    any.then_some((lo, hi))
}

#[cfg(test)]
mod truncation_tests {
    use super::*;
    use occmap_octree::{BlockMapSource, Occupancy};

    /// The box of differing voxels, by brute force over voxel indices.
    fn brute_box(old: &FreeMask, new: &FreeMask) -> Option<([usize; 3], [usize; 3])> {
        let mut found: Option<([usize; 3], [usize; 3])> = None;
        for (i, (a, b)) in old.iter().zip(new).enumerate() {
            if a != b {
                let v = [i % 8, (i / 8) % 8, i / 64];
                let (lo, hi) = found.get_or_insert((v, v));
                for k in 0..3 {
                    lo[k] = lo[k].min(v[k]);
                    hi[k] = hi[k].max(v[k]);
                }
            }
        }
        found
    }

    #[test]
    fn changed_box_is_the_box_of_the_differing_voxels() {
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as usize
        };
        let old: FreeMask = std::array::from_fn(|i| u8::from(i % 3 == 0));
        assert_eq!(changed_box(&old, &old), None);
        for flips in [1, 2, 3, 7, 40] {
            for _ in 0..50 {
                let mut new = old;
                for _ in 0..flips {
                    new[next() % BLOCK_VOXELS] ^= 1;
                }
                assert_eq!(changed_box(&old, &new), brute_box(&old, &new));
            }
        }
    }

    #[test]
    fn a_truncation_of_too_many_voxels_is_an_error_not_an_allocation() {
        let mut map = BlockMapSource::new(0.05);
        map.set_voxel([0, 0, 0], Occupancy::Free);
        let mut field = Tesdf::new(TesdfSettings {
            truncation_m: 1e3,
            ..TesdfSettings::default()
        })
        .unwrap();
        assert!(matches!(
            field.update(&map),
            Err(TesdfError::TruncationTooWide { .. })
        ));
    }
}
