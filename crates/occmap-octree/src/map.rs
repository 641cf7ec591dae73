//! The map: a hashed top level of blocks of `8^3` voxels, each stored coarsely (one value for
//! all 512 voxels) or densely, with min / max summaries per block and per super-block of
//! `8^3` blocks; queries over them.

use nalgebra::{Point3, Vector3};

use crate::{
    BLOCK_EDGE, BLOCK_VOXELS, BlockHashMap, BlockIndex, MapError, MapSettings, Occupancy,
    OccupancySource, VoxelIndex, block_of_voxel, voxel_in_block,
};

/// Blocks per super-block edge: a super-block holds `8 x 8 x 8` blocks (`64^3` voxels).
pub const SUPER_EDGE: usize = 8;
/// Voxels per super-block edge.
const SUPER_VOXELS_EDGE: i32 = (SUPER_EDGE * BLOCK_EDGE) as i32;
const EDGE: i32 = BLOCK_EDGE as i32;

/// Integer index of a super-block: super-block `s` holds blocks `8 s ..= 8 s + 7` per axis.
pub type SuperIndex = [i32; 3];

/// The super-block that holds block `b`.
#[must_use]
pub fn super_of_block(b: BlockIndex) -> SuperIndex {
    let e = SUPER_EDGE as i32;
    [b[0].div_euclid(e), b[1].div_euclid(e), b[2].div_euclid(e)]
}

/// The voxels of a block: coarse (one log-odds for all 512) or dense.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Voxels {
    /// Every voxel holds this value (typically free space far from surfaces).
    Uniform(f32),
    /// One value per voxel, index `x + 8 y + 64 z`.
    Dense(Box<[f32; BLOCK_VOXELS]>),
}

/// A block with the min / max of its voxels and the revision of its last change.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Block {
    pub(crate) voxels: Voxels,
    pub(crate) min: f32,
    pub(crate) max: f32,
    pub(crate) changed_at: u64,
}

impl Block {
    pub(crate) fn uniform(value: f32, changed_at: u64) -> Self {
        Self {
            voxels: Voxels::Uniform(value),
            min: value,
            max: value,
            changed_at,
        }
    }

    /// A block from 512 values, stored coarsely when they are all equal.
    pub(crate) fn from_values(values: &[f32; BLOCK_VOXELS], changed_at: u64) -> Self {
        let (mut min, mut max) = (f32::INFINITY, f32::NEG_INFINITY);
        for &v in values {
            min = min.min(v);
            max = max.max(v);
        }
        if min.to_bits() == max.to_bits() {
            Self::uniform(min, changed_at)
        } else {
            Self {
                voxels: Voxels::Dense(Box::new(*values)),
                min,
                max,
                changed_at,
            }
        }
    }

    #[inline]
    pub(crate) fn get(&self, i: usize) -> f32 {
        match &self.voxels {
            Voxels::Uniform(v) => *v,
            Voxels::Dense(d) => d.get(i).copied().unwrap_or(0.0),
        }
    }

    pub(crate) fn values(&self) -> [f32; BLOCK_VOXELS] {
        match &self.voxels {
            Voxels::Uniform(v) => [*v; BLOCK_VOXELS],
            Voxels::Dense(d) => **d,
        }
    }

    pub(crate) fn is_uniform(&self) -> bool {
        self.min.to_bits() == self.max.to_bits()
    }

    fn is_observed(&self) -> bool {
        self.min != 0.0 || self.max != 0.0
    }
}

/// The smallest and largest log-odds over a node (block or super-block); unobserved voxels
/// count as `0` (unknown).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NodeSummary {
    /// Smallest log-odds (most free).
    pub min_log_odds: f32,
    /// Largest log-odds (most occupied).
    pub max_log_odds: f32,
}

impl NodeSummary {
    /// `true` if every voxel of the node is observed free.
    #[must_use]
    pub fn is_free(&self) -> bool {
        self.max_log_odds < 0.0
    }
}

/// The first voxel a ray stops at.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayHit {
    /// The voxel.
    pub voxel: VoxelIndex,
    /// Distance from the ray origin to where the ray enters the voxel, metres.
    pub distance_m: f64,
    /// Where the ray enters the voxel, world frame.
    pub point: Point3<f64>,
    /// The voxel's class.
    pub occupancy: Occupancy,
}

/// A multi-resolution occupancy map with explicit free space.
///
/// Three levels: a hash map of super-blocks (`64^3` voxels) that keep only min / max
/// summaries, a hash map of blocks (`8^3` voxels) each stored coarsely (one value) when all its
/// voxels agree (typically free space far from surfaces) or densely otherwise, and the voxels.
/// Integration updates coarse blocks as one value while they stay uniform and expands them on
/// demand; a block that becomes uniform is collapsed again.
#[derive(Clone, Debug)]
pub struct OccupancyMap {
    pub(crate) settings: MapSettings,
    pub(crate) blocks: BlockHashMap<Block>,
    supers: BlockHashMap<NodeSummary>,
    pub(crate) revision: u64,
}

impl PartialEq for OccupancyMap {
    fn eq(&self, other: &Self) -> bool {
        self.settings == other.settings
            && self.revision == other.revision
            && self.blocks == other.blocks
    }
}

fn contains(lo: [i32; 3], hi: [i32; 3], node_lo: [i32; 3], node_hi: [i32; 3]) -> bool {
    (0..3).all(|k| lo[k] <= node_lo[k] && node_hi[k] <= hi[k])
}

/// Tells the box traversal what it may skip.
#[derive(Clone, Copy)]
enum BoxMode {
    /// Exact min and max.
    Exact,
    /// Only the max matters: partial nodes whose max is below `skip_below` or not above the
    /// running max are not visited; stop as soon as the max reaches `stop_at`.
    Max { skip_below: f32, stop_at: f32 },
}

impl OccupancyMap {
    /// An empty map (everything unknown).
    pub fn new(settings: MapSettings) -> Result<Self, MapError> {
        settings.validate()?;
        Ok(Self {
            settings,
            blocks: BlockHashMap::default(),
            supers: BlockHashMap::default(),
            revision: 0,
        })
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &MapSettings {
        &self.settings
    }

    /// The voxel that contains `p` (world frame), or `None` for a non-finite point or one
    /// beyond the index range.
    #[must_use]
    pub fn voxel_of_point(&self, p: &Point3<f64>) -> Option<VoxelIndex> {
        let r = self.settings.resolution_m;
        let f = |x: f64| {
            let v = (x / r).floor();
            (v.is_finite() && v.abs() < 1.0e9).then_some(v as i32)
        };
        Some([f(p.x)?, f(p.y)?, f(p.z)?])
    }

    /// The centre of voxel `v`, world frame.
    #[must_use]
    pub fn voxel_center(&self, v: VoxelIndex) -> Point3<f64> {
        let r = self.settings.resolution_m;
        Point3::new(
            (f64::from(v[0]) + 0.5) * r,
            (f64::from(v[1]) + 0.5) * r,
            (f64::from(v[2]) + 0.5) * r,
        )
    }

    /// The log-odds of voxel `v` (`0` if never observed).
    #[must_use]
    pub fn voxel_log_odds(&self, v: VoxelIndex) -> f32 {
        self.blocks
            .get(&block_of_voxel(v))
            .map_or(0.0, |b| b.get(voxel_in_block(v)))
    }

    /// The log-odds at a point (`0` if never observed or not a valid point).
    #[must_use]
    pub fn log_odds_at(&self, p: &Point3<f64>) -> f32 {
        self.voxel_of_point(p)
            .map_or(0.0, |v| self.voxel_log_odds(v))
    }

    /// The class of the voxel at a point.
    #[must_use]
    pub fn occupancy_at(&self, p: &Point3<f64>) -> Occupancy {
        Occupancy::from_log_odds(self.log_odds_at(p))
    }

    /// Sets one voxel's log-odds (clamped to the settings' range; NaN is ignored), a new
    /// revision if it changes. Integration is the normal way to change the map; this is for
    /// priors (e.g. marking a start volume) and tests.
    pub fn set_voxel_log_odds(&mut self, v: VoxelIndex, log_odds: f32) -> bool {
        if log_odds.is_nan() {
            return false;
        }
        let value = log_odds.clamp(self.settings.log_odds_min, self.settings.log_odds_max);
        let b = block_of_voxel(v);
        let mut values = self
            .blocks
            .get(&b)
            .map_or([0.0; BLOCK_VOXELS], Block::values);
        let slot = &mut values[voxel_in_block(v)];
        if slot.to_bits() == value.to_bits() {
            return false;
        }
        *slot = value;
        self.commit(vec![(b, Block::from_values(&values, 0))]);
        true
    }

    /// Inserts changed blocks under a new revision and refreshes the super-block summaries.
    /// Returns the revision (unchanged when `changed` is empty).
    pub(crate) fn commit(&mut self, changed: Vec<(BlockIndex, Block)>) -> u64 {
        if changed.is_empty() {
            return self.revision;
        }
        self.revision += 1;
        let mut supers: Vec<SuperIndex> = Vec::new();
        for (b, mut block) in changed {
            block.changed_at = self.revision;
            self.blocks.insert(b, block);
            supers.push(super_of_block(b));
        }
        supers.sort_unstable();
        supers.dedup();
        for s in supers {
            self.refresh_super(s);
        }
        self.revision
    }

    /// Recomputes all super-block summaries (after loading).
    pub(crate) fn rebuild_summaries(&mut self) {
        let mut supers: Vec<SuperIndex> = self.blocks.keys().map(|b| super_of_block(*b)).collect();
        supers.sort_unstable();
        supers.dedup();
        self.supers.clear();
        for s in supers {
            self.refresh_super(s);
        }
    }

    fn refresh_super(&mut self, s: SuperIndex) {
        let e = SUPER_EDGE as i32;
        let (mut min, mut max, mut present) = (f32::INFINITY, f32::NEG_INFINITY, 0usize);
        for z in 0..e {
            for y in 0..e {
                for x in 0..e {
                    if let Some(b) = self.blocks.get(&[s[0] * e + x, s[1] * e + y, s[2] * e + z]) {
                        present += 1;
                        min = min.min(b.min);
                        max = max.max(b.max);
                    }
                }
            }
        }
        if present == 0 {
            self.supers.remove(&s);
            return;
        }
        if present < SUPER_EDGE * SUPER_EDGE * SUPER_EDGE {
            min = min.min(0.0);
            max = max.max(0.0);
        }
        self.supers.insert(
            s,
            NodeSummary {
                min_log_odds: min,
                max_log_odds: max,
            },
        );
    }

    /// The min / max log-odds of a block, or `None` if it was never touched.
    #[must_use]
    pub fn block_summary(&self, b: BlockIndex) -> Option<NodeSummary> {
        self.blocks.get(&b).map(|b| NodeSummary {
            min_log_odds: b.min,
            max_log_odds: b.max,
        })
    }

    /// The min / max log-odds of a super-block (missing blocks count as unknown, `0`), or
    /// `None` if none of its blocks was ever touched.
    #[must_use]
    pub fn super_block_summary(&self, s: SuperIndex) -> Option<NodeSummary> {
        self.supers.get(&s).copied()
    }

    /// `true` if block `b` is stored coarsely (one value for its 512 voxels).
    #[must_use]
    pub fn is_block_coarse(&self, b: BlockIndex) -> bool {
        self.blocks
            .get(&b)
            .is_some_and(|b| matches!(b.voxels, Voxels::Uniform(_)))
    }

    fn voxel_box(&self, a: &Point3<f64>, b: &Point3<f64>) -> Option<([i32; 3], [i32; 3])> {
        let lo = Point3::new(a.x.min(b.x), a.y.min(b.y), a.z.min(b.z));
        let hi = Point3::new(a.x.max(b.x), a.y.max(b.y), a.z.max(b.z));
        Some((self.voxel_of_point(&lo)?, self.voxel_of_point(&hi)?))
    }

    /// `true` if every voxel that overlaps the axis-aligned box with corners `a`, `b` (world
    /// frame) is observed free. Answered from the super-block and block summaries where they
    /// suffice, visiting voxels only in partly covered blocks that are not entirely free.
    #[must_use]
    pub fn is_box_free(&self, a: &Point3<f64>, b: &Point3<f64>) -> bool {
        let Some((lo, hi)) = self.voxel_box(a, b) else {
            return false;
        };
        let (_, max) = self.box_extremes(
            lo,
            hi,
            BoxMode::Max {
                skip_below: 0.0,
                stop_at: 0.0,
            },
        );
        max < 0.0
    }

    /// The largest log-odds ("most occupied value") over the voxels overlapping the box
    /// (unobserved voxels count as `0`); `None` for a non-finite box.
    #[must_use]
    pub fn max_log_odds_in_box(&self, a: &Point3<f64>, b: &Point3<f64>) -> Option<f32> {
        let (lo, hi) = self.voxel_box(a, b)?;
        let (_, max) = self.box_extremes(
            lo,
            hi,
            BoxMode::Max {
                skip_below: f32::NEG_INFINITY,
                stop_at: self.settings.log_odds_max,
            },
        );
        Some(max)
    }

    /// The smallest and largest log-odds over the voxels overlapping the box (unobserved
    /// voxels count as `0`); `None` for a non-finite box.
    #[must_use]
    pub fn log_odds_range_in_box(&self, a: &Point3<f64>, b: &Point3<f64>) -> Option<NodeSummary> {
        let (lo, hi) = self.voxel_box(a, b)?;
        let (min, max) = self.box_extremes(lo, hi, BoxMode::Exact);
        Some(NodeSummary {
            min_log_odds: min,
            max_log_odds: max,
        })
    }

    /// Min and max over the inclusive voxel range `lo ..= hi`.
    fn box_extremes(&self, lo: [i32; 3], hi: [i32; 3], mode: BoxMode) -> (f32, f32) {
        let mut acc = (f32::INFINITY, f32::NEG_INFINITY);
        let merge = |acc: &mut (f32, f32), min: f32, max: f32| {
            acc.0 = acc.0.min(min);
            acc.1 = acc.1.max(max);
        };
        // Whether a partly covered node must be visited.
        let visit = |acc: &(f32, f32), node_max: f32| match mode {
            BoxMode::Exact => true,
            BoxMode::Max { skip_below, .. } => node_max >= skip_below && node_max > acc.1,
        };
        let done = |acc: &(f32, f32)| match mode {
            BoxMode::Exact => false,
            BoxMode::Max { stop_at, .. } => acc.1 >= stop_at,
        };
        let s_lo = lo.map(|v| v.div_euclid(SUPER_VOXELS_EDGE));
        let s_hi = hi.map(|v| v.div_euclid(SUPER_VOXELS_EDGE));
        for sz in s_lo[2]..=s_hi[2] {
            for sy in s_lo[1]..=s_hi[1] {
                for sx in s_lo[0]..=s_hi[0] {
                    let s = [sx, sy, sz];
                    let n_lo = s.map(|v| v * SUPER_VOXELS_EDGE);
                    let n_hi = n_lo.map(|v| v + SUPER_VOXELS_EDGE - 1);
                    match self.supers.get(&s) {
                        None => merge(&mut acc, 0.0, 0.0),
                        Some(sum) => {
                            let uniform = sum.min_log_odds.to_bits() == sum.max_log_odds.to_bits();
                            if uniform || contains(lo, hi, n_lo, n_hi) {
                                merge(&mut acc, sum.min_log_odds, sum.max_log_odds);
                            } else if visit(&acc, sum.max_log_odds) {
                                let c_lo = [0, 1, 2].map(|k| lo[k].max(n_lo[k]));
                                let c_hi = [0, 1, 2].map(|k| hi[k].min(n_hi[k]));
                                self.blocks_extremes(c_lo, c_hi, &mut acc, &visit, &done);
                            }
                        }
                    }
                    if done(&acc) {
                        return acc;
                    }
                }
            }
        }
        acc
    }

    /// Min and max over the inclusive voxel range `lo ..= hi` inside one super-block.
    fn blocks_extremes(
        &self,
        lo: [i32; 3],
        hi: [i32; 3],
        acc: &mut (f32, f32),
        visit: &dyn Fn(&(f32, f32), f32) -> bool,
        done: &dyn Fn(&(f32, f32)) -> bool,
    ) {
        let b_lo = block_of_voxel(lo);
        let b_hi = block_of_voxel(hi);
        for bz in b_lo[2]..=b_hi[2] {
            for by in b_lo[1]..=b_hi[1] {
                for bx in b_lo[0]..=b_hi[0] {
                    let bi = [bx, by, bz];
                    let n_lo = bi.map(|v| v * EDGE);
                    let n_hi = n_lo.map(|v| v + EDGE - 1);
                    match self.blocks.get(&bi) {
                        None => {
                            acc.0 = acc.0.min(0.0);
                            acc.1 = acc.1.max(0.0);
                        }
                        Some(block) => {
                            if block.is_uniform() || contains(lo, hi, n_lo, n_hi) {
                                acc.0 = acc.0.min(block.min);
                                acc.1 = acc.1.max(block.max);
                            } else if visit(acc, block.max) {
                                let c_lo = [0, 1, 2].map(|k| lo[k].max(n_lo[k]));
                                let c_hi = [0, 1, 2].map(|k| hi[k].min(n_hi[k]));
                                for z in c_lo[2]..=c_hi[2] {
                                    for y in c_lo[1]..=c_hi[1] {
                                        for x in c_lo[0]..=c_hi[0] {
                                            let v = block.get(voxel_in_block([x, y, z]));
                                            acc.0 = acc.0.min(v);
                                            acc.1 = acc.1.max(v);
                                        }
                                    }
                                }
                            }
                        }
                    }
                    if done(acc) {
                        return;
                    }
                }
            }
        }
    }

    /// `true` if every voxel that intersects the closed ball (`center`, `radius_m`) is
    /// observed free. Uses the summaries: nodes entirely free or entirely outside the ball are
    /// skipped, a node entirely inside the ball that is not entirely free answers `false`.
    #[must_use]
    pub fn is_sphere_free(&self, center: &Point3<f64>, radius_m: f64) -> bool {
        if !(radius_m.is_finite() && radius_m >= 0.0) {
            return false;
        }
        let r = Vector3::repeat(radius_m);
        let Some((lo, hi)) = self.voxel_box(&(center - r), &(center + r)) else {
            return false;
        };
        let res = self.settings.resolution_m;
        let c = center.coords / res;
        let rr = radius_m / res;
        // Squared distance from the ball centre to the box [n_lo, n_hi + 1) in voxel units,
        // and the squared distance to its farthest corner.
        let dist = |n_lo: [i32; 3], n_hi: [i32; 3]| {
            let (mut near, mut far) = (0.0, 0.0);
            for k in 0..3 {
                let (a, b) = (f64::from(n_lo[k]), f64::from(n_hi[k]) + 1.0);
                let d = if c[k] < a {
                    a - c[k]
                } else if c[k] > b {
                    c[k] - b
                } else {
                    0.0
                };
                near += d * d;
                let f = (c[k] - a).abs().max((c[k] - b).abs());
                far += f * f;
            }
            (near, far)
        };
        let r2 = rr * rr;
        let s_lo = lo.map(|v| v.div_euclid(SUPER_VOXELS_EDGE));
        let s_hi = hi.map(|v| v.div_euclid(SUPER_VOXELS_EDGE));
        for sz in s_lo[2]..=s_hi[2] {
            for sy in s_lo[1]..=s_hi[1] {
                for sx in s_lo[0]..=s_hi[0] {
                    let s = [sx, sy, sz];
                    let n_lo = s.map(|v| v * SUPER_VOXELS_EDGE);
                    let n_hi = n_lo.map(|v| v + SUPER_VOXELS_EDGE - 1);
                    let (near, far) = dist(n_lo, n_hi);
                    if near > r2 {
                        continue;
                    }
                    let Some(sum) = self.supers.get(&s) else {
                        return false;
                    };
                    if sum.is_free() {
                        continue;
                    }
                    if far <= r2 {
                        return false;
                    }
                    let b_lo = block_of_voxel([0, 1, 2].map(|k| lo[k].max(n_lo[k])));
                    let b_hi = block_of_voxel([0, 1, 2].map(|k| hi[k].min(n_hi[k])));
                    for bz in b_lo[2]..=b_hi[2] {
                        for by in b_lo[1]..=b_hi[1] {
                            for bx in b_lo[0]..=b_hi[0] {
                                let bi = [bx, by, bz];
                                let m_lo = bi.map(|v| v * EDGE);
                                let m_hi = m_lo.map(|v| v + EDGE - 1);
                                let (near, far) = dist(m_lo, m_hi);
                                if near > r2 {
                                    continue;
                                }
                                let Some(block) = self.blocks.get(&bi) else {
                                    return false;
                                };
                                if block.max < 0.0 {
                                    continue;
                                }
                                if far <= r2 || block.is_uniform() {
                                    return false;
                                }
                                for z in m_lo[2]..=m_hi[2] {
                                    for y in m_lo[1]..=m_hi[1] {
                                        for x in m_lo[0]..=m_hi[0] {
                                            if block.get(voxel_in_block([x, y, z])) >= 0.0
                                                && dist([x, y, z], [x, y, z]).0 <= r2
                                            {
                                                return false;
                                            }
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        true
    }

    /// Casts a ray from `origin` along `direction` (any length) for at most `max_distance_m`
    /// through the voxel grid; returns the first voxel that is occupied (or, with
    /// `stop_at_unknown`, occupied or unknown). `None` if the ray leaves the range first, or
    /// for a zero / non-finite direction.
    #[must_use]
    pub fn cast_ray(
        &self,
        origin: &Point3<f64>,
        direction: &Vector3<f64>,
        max_distance_m: f64,
        stop_at_unknown: bool,
    ) -> Option<RayHit> {
        let dir = direction.try_normalize(1e-12)?;
        if !(dir.iter().all(|d| d.is_finite()) && max_distance_m.is_finite()) {
            return None;
        }
        let res = self.settings.resolution_m;
        let mut v = self.voxel_of_point(origin)?;
        let p = origin.coords / res;
        let max_t = max_distance_m / res;
        let mut step = [0i32; 3];
        let mut t_max = [f64::INFINITY; 3];
        let mut t_delta = [f64::INFINITY; 3];
        for k in 0..3 {
            if dir[k] > 0.0 {
                step[k] = 1;
                t_max[k] = (f64::from(v[k]) + 1.0 - p[k]) / dir[k];
                t_delta[k] = 1.0 / dir[k];
            } else if dir[k] < 0.0 {
                step[k] = -1;
                t_max[k] = (f64::from(v[k]) - p[k]) / dir[k];
                t_delta[k] = -1.0 / dir[k];
            }
        }
        let mut t = 0.0;
        let mut cached: Option<(BlockIndex, Option<&Block>)> = None;
        // A ray crosses at most 3 voxel faces per voxel length; the cap keeps a huge
        // `max_distance_m` from overflowing the count (it ends at the map's edge anyway).
        let steps = (3.0 * max_t.max(0.0)).ceil().min(1e9) as usize + 3;
        for _ in 0..steps {
            if t > max_t {
                return None;
            }
            let b = block_of_voxel(v);
            let block = match cached {
                Some((cb, blk)) if cb == b => blk,
                _ => {
                    let blk = self.blocks.get(&b);
                    cached = Some((b, blk));
                    blk
                }
            };
            let lo = block.map_or(0.0, |blk| blk.get(voxel_in_block(v)));
            let occ = Occupancy::from_log_odds(lo);
            if occ == Occupancy::Occupied || (stop_at_unknown && occ == Occupancy::Unknown) {
                return Some(RayHit {
                    voxel: v,
                    distance_m: t * res,
                    point: origin + dir * (t * res),
                    occupancy: occ,
                });
            }
            let k = if t_max[0] <= t_max[1] && t_max[0] <= t_max[2] {
                0
            } else if t_max[1] <= t_max[2] {
                1
            } else {
                2
            };
            t = t_max[k];
            t_max[k] += t_delta[k];
            v[k] = v[k].checked_add(step[k])?;
        }
        None
    }

    /// The axis-aligned bounds of all stored blocks (world frame, metres), or `None` for an
    /// empty map. Block-granular: the box may extend up to 7 voxels beyond observed ones.
    #[must_use]
    pub fn bounds(&self) -> Option<(Point3<f64>, Point3<f64>)> {
        let mut it = self.blocks.keys();
        let first = *it.next()?;
        let (mut lo, mut hi) = (first, first);
        for b in it {
            for k in 0..3 {
                lo[k] = lo[k].min(b[k]);
                hi[k] = hi[k].max(b[k]);
            }
        }
        let s = self.settings.resolution_m * BLOCK_EDGE as f64;
        Some((
            Point3::new(
                f64::from(lo[0]) * s,
                f64::from(lo[1]) * s,
                f64::from(lo[2]) * s,
            ),
            Point3::new(
                f64::from(hi[0] + 1) * s,
                f64::from(hi[1] + 1) * s,
                f64::from(hi[2] + 1) * s,
            ),
        ))
    }

    /// Number of stored blocks (coarse and dense).
    #[must_use]
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Number of blocks stored coarsely (one value).
    #[must_use]
    pub fn coarse_block_count(&self) -> usize {
        self.blocks
            .values()
            .filter(|b| matches!(b.voxels, Voxels::Uniform(_)))
            .count()
    }

    /// Number of observed voxels (log-odds not `0`).
    #[must_use]
    pub fn observed_voxel_count(&self) -> usize {
        self.blocks
            .values()
            .map(|b| match &b.voxels {
                Voxels::Uniform(v) => {
                    if *v == 0.0 {
                        0
                    } else {
                        BLOCK_VOXELS
                    }
                }
                Voxels::Dense(d) => d.iter().filter(|v| **v != 0.0).count(),
            })
            .sum()
    }

    /// Heap memory held by the map, bytes (hash tables at their capacity plus dense voxel
    /// arrays).
    #[must_use]
    pub fn memory_bytes(&self) -> usize {
        let dense = self.blocks.len() - self.coarse_block_count();
        let block_entry = std::mem::size_of::<(BlockIndex, Block)>() + 1;
        let super_entry = std::mem::size_of::<(SuperIndex, NodeSummary)>() + 1;
        self.blocks.capacity() * block_entry
            + dense * std::mem::size_of::<[f32; BLOCK_VOXELS]>()
            + self.supers.capacity() * super_entry
    }

    /// The blocks changed after `revision` (see [`OccupancySource::changed_blocks_since`]).
    pub fn blocks_changed_since(&self, revision: u64) -> impl Iterator<Item = BlockIndex> + '_ {
        self.blocks
            .iter()
            .filter(move |(_, b)| b.changed_at > revision)
            .map(|(i, _)| *i)
    }
}

impl OccupancySource for OccupancyMap {
    fn voxel_size_m(&self) -> f64 {
        self.settings.resolution_m
    }

    fn block_occupancy(&self, block: BlockIndex, out: &mut [Occupancy; BLOCK_VOXELS]) -> bool {
        match self.blocks.get(&block) {
            Some(b) if b.is_observed() => {
                match &b.voxels {
                    Voxels::Uniform(v) => out.fill(Occupancy::from_log_odds(*v)),
                    Voxels::Dense(d) => {
                        for (o, v) in out.iter_mut().zip(d.iter()) {
                            *o = Occupancy::from_log_odds(*v);
                        }
                    }
                }
                true
            }
            _ => false,
        }
    }

    fn revision(&self) -> u64 {
        self.revision
    }

    /// Every block whose log-odds changed after `revision`, including a block whose voxels all
    /// returned to unknown (so that readers drop what they derived from it).
    fn changed_blocks_since(&self, revision: u64, out: &mut Vec<BlockIndex>) {
        out.extend(self.blocks_changed_since(revision));
    }

    fn observed_blocks(&self, out: &mut Vec<BlockIndex>) {
        out.extend(
            self.blocks
                .iter()
                .filter(|(_, b)| b.is_observed())
                .map(|(i, _)| *i),
        );
    }

    fn voxel_occupancy(&self, voxel: VoxelIndex) -> Occupancy {
        Occupancy::from_log_odds(self.voxel_log_odds(voxel))
    }
}
