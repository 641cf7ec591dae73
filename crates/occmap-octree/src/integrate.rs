//! Depth integration: per-voxel projection (supereight-style) over the blocks in the
//! frustum, with a conservative min / max depth pyramid that finds whole blocks in free space
//! (updated as one coarse value) and whole blocks or super-blocks that get no update.

use glam::{Mat3, Vec3};
use nalgebra::Isometry3;
use rayon::prelude::*;
use sensor_types::{DepthImage, PinholeCamera};

use crate::map::{Block, OccupancyMap, SUPER_EDGE, Voxels};
use crate::{BLOCK_EDGE, BLOCK_VOXELS, BlockIndex, MapError, MapSettings, VoxelIndex};

const EDGE: i32 = BLOCK_EDGE as i32;
const SUPER_VOXELS: i32 = (SUPER_EDGE * BLOCK_EDGE) as i32;
/// Safety margin of the conservative cube tests against float rounding, metres (the tests
/// bound the convex hull of the voxel centres, and pixel rectangles are dilated by a pixel).
const MARGIN_M: f32 = 1e-3;

/// What one integration did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct IntegrationReport {
    /// The map's revision after the integration (unchanged if nothing changed).
    pub revision: u64,
    /// The blocks whose log-odds changed, once each.
    pub changed_blocks: Vec<BlockIndex>,
    /// Blocks in the frustum that were examined (not culled as a whole super-block).
    pub blocks_examined: usize,
    /// Blocks found entirely in observed free space and updated as a whole.
    pub blocks_updated_coarse: usize,
    /// Blocks updated voxel by voxel.
    pub blocks_updated_per_voxel: usize,
}

/// A pyramid over the pixels' update intervals: per tile, the smallest depth up to which every
/// pixel observes free space (`-inf` if a pixel is invalid) and the largest depth any pixel
/// updates (`-inf` if none does).
#[derive(Debug)]
struct Pyramid {
    /// `(width, height, min free limit, max update limit)` per level; level `k` tiles are `2^k`
    /// pixels square.
    levels: Vec<(usize, usize, Vec<f32>, Vec<f32>)>,
}

impl Pyramid {
    /// `free[i]`: depth below which pixel `i` observes free space; `reach[i]`: depth up to
    /// which it updates anything.
    fn new(free: Vec<f32>, reach: Vec<f32>, w: usize, h: usize) -> Self {
        let mut levels = vec![(w, h, free, reach)];
        while let Some((pw, ph, pmin, pmax)) = levels.last() {
            if *pw <= 1 && *ph <= 1 {
                break;
            }
            let (nw, nh) = (pw.div_ceil(2), ph.div_ceil(2));
            let mut nmin = vec![f32::INFINITY; nw * nh];
            let mut nmax = vec![f32::NEG_INFINITY; nw * nh];
            for y in 0..*ph {
                for x in 0..*pw {
                    let (i, j) = (y * pw + x, (y / 2) * nw + x / 2);
                    nmin[j] = nmin[j].min(pmin[i]);
                    nmax[j] = nmax[j].max(pmax[i]);
                }
            }
            levels.push((nw, nh, nmin, nmax));
        }
        Self { levels }
    }

    /// The smallest free limit and the largest update limit over a superset of the inclusive
    /// pixel rectangle: the tiles of the finest level that covers it with at most 4 x 4 tiles
    /// (so at most 1.7 times its size per axis). Conservative (`(-inf, inf)`) if out of range.
    fn query(&self, x0: usize, x1: usize, y0: usize, y1: usize) -> (f32, f32) {
        let (mut min, mut max) = (f32::INFINITY, f32::NEG_INFINITY);
        for (k, (w, _, lmin, lmax)) in self.levels.iter().enumerate() {
            if (x1 >> k) - (x0 >> k) <= 3 && (y1 >> k) - (y0 >> k) <= 3 {
                for ty in (y0 >> k)..=(y1 >> k) {
                    for tx in (x0 >> k)..=(x1 >> k) {
                        let i = ty * w + tx;
                        min = min.min(lmin.get(i).copied().unwrap_or(f32::NEG_INFINITY));
                        max = max.max(lmax.get(i).copied().unwrap_or(f32::INFINITY));
                    }
                }
                return (min, max);
            }
        }
        (f32::NEG_INFINITY, f32::INFINITY)
    }
}

/// How a cube of voxels is updated by a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum CubeKind {
    /// No voxel gets an update (outside the frustum, behind every surface, or before the
    /// near plane).
    Skip,
    /// Every voxel is observed free.
    AllMiss,
    /// Some voxels may get updates: evaluate each.
    Mixed,
}

/// One depth frame, prepared for integration (f32, glam).
#[derive(Debug)]
pub(crate) struct Frame {
    width: usize,
    height: usize,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    /// Camera from world: `p_c = r_c_w * p_w + t_c_w`.
    r_c_w: Mat3,
    t_c_w: Vec3,
    /// Camera-frame offsets of one voxel step along world x, y, z.
    step: [Vec3; 3],
    /// Sanitised depth, metres; `0` marks a pixel without information, `+inf` a return beyond
    /// `max_range` that observes free space up to `max_range` (when the settings carve them).
    depth: Vec<f32>,
    pyramid: Pyramid,
    res: f32,
    min_range: f32,
    max_range: f32,
    band_k: f32,
    band_min: f32,
    hit: f32,
    miss: f32,
    /// Voxel index range (inclusive) of the frustum's bounding box.
    lo: [i32; 3],
    hi: [i32; 3],
}

impl Frame {
    pub(crate) fn new(
        settings: &MapSettings,
        depth: &DepthImage,
        camera: &PinholeCamera,
        t_w_c: &Isometry3<f64>,
    ) -> Result<Self, MapError> {
        camera.validate()?;
        if !camera.distortion.is_zero() {
            return Err(MapError::DistortedCamera);
        }
        if depth.width() != camera.width || depth.height() != camera.height {
            return Err(MapError::ImageSizeMismatch {
                image_width: depth.width(),
                image_height: depth.height(),
                camera_width: camera.width,
                camera_height: camera.height,
            });
        }
        let m = t_w_c.to_homogeneous();
        if !m.iter().all(|v| v.is_finite()) {
            return Err(MapError::NonFinitePose);
        }
        let t_c_w = t_w_c.inverse();
        let r = t_c_w.rotation.to_rotation_matrix();
        let r = r.matrix();
        let r_c_w = Mat3::from_cols(
            Vec3::new(r[(0, 0)] as f32, r[(1, 0)] as f32, r[(2, 0)] as f32),
            Vec3::new(r[(0, 1)] as f32, r[(1, 1)] as f32, r[(2, 1)] as f32),
            Vec3::new(r[(0, 2)] as f32, r[(1, 2)] as f32, r[(2, 2)] as f32),
        );
        let tv = t_c_w.translation.vector;
        let (min_r, max_r) = (settings.min_range_m as f32, settings.max_range_m as f32);
        let carve_far = settings.carve_beyond_max_range;
        let sanitised: Vec<f32> = depth
            .as_slice()
            .iter()
            .map(|&d| {
                if d >= min_r && d <= max_r {
                    d
                } else if carve_far && d > max_r && d.is_finite() {
                    f32::INFINITY
                } else {
                    0.0
                }
            })
            .collect();
        let band_k = (settings.occupied_band_sigmas * settings.noise_sigma_at_1m_m) as f32;
        let band_min = settings.occupied_band_min_m as f32;
        let band = |d: f32| (band_k * d * d).max(band_min);
        // Per pixel: free below `free`, updated up to `reach` (see `update_at`).
        let (free, reach): (Vec<f32>, Vec<f32>) = sanitised
            .iter()
            .map(|&d| {
                if d.is_infinite() {
                    (max_r, max_r)
                } else if d > 0.0 {
                    (d - band(d), d + band(d))
                } else {
                    (f32::NEG_INFINITY, f32::NEG_INFINITY)
                }
            })
            .unzip();
        let (w, h) = (camera.width, camera.height);
        // Bounding box of the frustum up to the farthest possible update.
        let far = settings.max_range_m + settings.occupied_band_m(settings.max_range_m);
        let centre = t_w_c.translation.vector;
        let (mut lo, mut hi) = (centre, centre);
        for (u, v) in [
            (-0.5, -0.5),
            (w as f64 - 0.5, -0.5),
            (-0.5, h as f64 - 0.5),
            (w as f64 - 0.5, h as f64 - 0.5),
        ] {
            let p_c = nalgebra::Point3::new(
                (u - camera.cx) / camera.fx * far,
                (v - camera.cy) / camera.fy * far,
                far,
            );
            let p_w = (t_w_c * p_c).coords;
            lo = lo.inf(&p_w);
            hi = hi.sup(&p_w);
        }
        let res = settings.resolution_m;
        let to_voxel = |x: f64| (x / res).floor().clamp(-1.0e9, 1.0e9) as i32;
        Ok(Self {
            width: w,
            height: h,
            fx: camera.fx as f32,
            fy: camera.fy as f32,
            cx: camera.cx as f32,
            cy: camera.cy as f32,
            step: [
                r_c_w.x_axis * res as f32,
                r_c_w.y_axis * res as f32,
                r_c_w.z_axis * res as f32,
            ],
            r_c_w,
            t_c_w: Vec3::new(tv.x as f32, tv.y as f32, tv.z as f32),
            pyramid: Pyramid::new(free, reach, w, h),
            depth: sanitised,
            res: res as f32,
            min_range: min_r,
            max_range: max_r,
            band_k,
            band_min,
            hit: settings.log_odds_hit,
            miss: settings.log_odds_miss,
            lo: [to_voxel(lo.x), to_voxel(lo.y), to_voxel(lo.z)],
            hi: [to_voxel(hi.x), to_voxel(hi.y), to_voxel(hi.z)],
        })
    }

    /// The inclusive voxel range of the frustum's bounding box.
    #[cfg(test)]
    pub(crate) fn voxel_range(&self) -> ([i32; 3], [i32; 3]) {
        (self.lo, self.hi)
    }

    #[inline]
    fn band(&self, d: f32) -> f32 {
        (self.band_k * d * d).max(self.band_min)
    }

    /// The camera-frame centre of the lowest voxel of block `b`.
    #[inline]
    fn block_origin(&self, b: BlockIndex) -> Vec3 {
        let p_w = Vec3::new(
            (b[0] * EDGE) as f32 + 0.5,
            (b[1] * EDGE) as f32 + 0.5,
            (b[2] * EDGE) as f32 + 0.5,
        ) * self.res;
        self.r_c_w * p_w + self.t_c_w
    }

    /// The camera-frame centre of voxel `local` (`0..8` per axis) of the block whose lowest
    /// voxel centre is at `origin`: the one formula every path uses, so that they agree to
    /// the bit.
    #[inline]
    fn local_center(&self, origin: Vec3, local: [i32; 3]) -> Vec3 {
        origin
            + self.step[0] * local[0] as f32
            + self.step[1] * local[1] as f32
            + self.step[2] * local[2] as f32
    }

    /// The log-odds increment this frame gives voxel `v` (`0` for none): the sensor model,
    /// voxel by voxel (the dense brute-force reference of the tests).
    #[cfg(test)]
    pub(crate) fn voxel_update(&self, v: VoxelIndex) -> f32 {
        let b = crate::block_of_voxel(v);
        let origin = self.block_origin(b);
        self.update_at(self.local_center(origin, [0, 1, 2].map(|k| v[k] - b[k] * EDGE)))
    }

    /// The sensor model at a voxel centre `p_c` in the camera frame.
    #[inline]
    fn update_at(&self, p_c: Vec3) -> f32 {
        let z = p_c.z;
        if z.is_nan() || z < self.min_range {
            return 0.0;
        }
        let inv_z = 1.0 / z;
        // The pixel is `floor(·)` of these. For values in `[0, width)` truncation is the floor,
        // and `floor(v) < 0 ⇔ v < 0`, `floor(v) ≥ width ⇔ v ≥ width` (an integer): the same
        // test without `floorf`, a libm call on baseline x86-64 (no SSE4.1 `roundss`). NaN
        // fails `v >= 0`.
        let u = self.fx * p_c.x * inv_z + self.cx + 0.5;
        let w = self.fy * p_c.y * inv_z + self.cy + 0.5;
        if !(u >= 0.0 && w >= 0.0 && u < self.width as f32 && w < self.height as f32) {
            return 0.0;
        }
        let d = self
            .depth
            .get(w as usize * self.width + u as usize)
            .copied()
            .unwrap_or(0.0);
        if d <= 0.0 {
            return 0.0;
        }
        if d.is_infinite() {
            // A return beyond the range: free up to the range, nothing known beyond.
            return if z < self.max_range { self.miss } else { 0.0 };
        }
        let band = self.band(d);
        if z < d - band {
            self.miss
        } else if z <= d + band {
            self.hit
        } else {
            0.0
        }
    }

    /// Classifies the cube of `edge^3` voxels whose lowest voxel is `min_voxel` from the
    /// projections of the 8 corners of its voxel centres' convex hull.
    pub(crate) fn classify(&self, min_voxel: VoxelIndex, edge: i32) -> CubeKind {
        // The convex hull of the voxel centres: the cube shrunk by half a voxel.
        let p0 = (Vec3::new(
            min_voxel[0] as f32,
            min_voxel[1] as f32,
            min_voxel[2] as f32,
        ) + 0.5)
            * self.res;
        let e = (edge - 1) as f32 * self.res;
        let c0 = self.r_c_w * p0 + self.t_c_w;
        let (ex, ey, ez) = (
            self.r_c_w.x_axis * e,
            self.r_c_w.y_axis * e,
            self.r_c_w.z_axis * e,
        );
        let mut corners = [c0; 8];
        for (k, c) in corners.iter_mut().enumerate() {
            if k & 1 != 0 {
                *c += ex;
            }
            if k & 2 != 0 {
                *c += ey;
            }
            if k & 4 != 0 {
                *c += ez;
            }
        }
        let (mut z_min, mut z_max) = (f32::INFINITY, f32::NEG_INFINITY);
        for c in &corners {
            z_min = z_min.min(c.z);
            z_max = z_max.max(c.z);
        }
        if z_max < self.min_range - MARGIN_M {
            return CubeKind::Skip;
        }
        if z_min < self.min_range + MARGIN_M {
            return CubeKind::Mixed;
        }
        let (mut u_min, mut u_max, mut v_min, mut v_max) = (
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
        );
        for c in &corners {
            let inv = 1.0 / c.z;
            let u = self.fx * c.x * inv + self.cx;
            let v = self.fy * c.y * inv + self.cy;
            u_min = u_min.min(u);
            u_max = u_max.max(u);
            v_min = v_min.min(v);
            v_max = v_max.max(v);
        }
        let (x0, x1) = ((u_min + 0.5).floor() - 1.0, (u_max + 0.5).floor() + 1.0);
        let (y0, y1) = ((v_min + 0.5).floor() - 1.0, (v_max + 0.5).floor() + 1.0);
        let (w, h) = (self.width as f32, self.height as f32);
        if x1 < 0.0 || y1 < 0.0 || x0 >= w || y0 >= h {
            return CubeKind::Skip;
        }
        let inside = x0 >= 0.0 && y0 >= 0.0 && x1 < w && y1 < h;
        let clamp = |x: f32, n: f32| x.clamp(0.0, n - 1.0) as usize;
        let (free_min, reach_max) =
            self.pyramid
                .query(clamp(x0, w), clamp(x1, w), clamp(y0, h), clamp(y1, h));
        if z_min > reach_max + MARGIN_M {
            return CubeKind::Skip;
        }
        if inside && z_max < free_min - MARGIN_M {
            return CubeKind::AllMiss;
        }
        CubeKind::Mixed
    }

    /// The blocks that may get updates, with their kind, by a two-level descent
    /// (super-blocks, then blocks) over the frustum's bounding box.
    pub(crate) fn candidate_blocks(&self) -> Vec<(BlockIndex, CubeKind)> {
        let s_lo = self.lo.map(|v| v.div_euclid(SUPER_VOXELS));
        let s_hi = self.hi.map(|v| v.div_euclid(SUPER_VOXELS));
        let se = SUPER_EDGE as i32;
        let mut out = Vec::new();
        for sz in s_lo[2]..=s_hi[2] {
            for sy in s_lo[1]..=s_hi[1] {
                for sx in s_lo[0]..=s_hi[0] {
                    let s = [sx, sy, sz];
                    let kind = self.classify(s.map(|v| v * SUPER_VOXELS), SUPER_VOXELS);
                    if kind == CubeKind::Skip {
                        continue;
                    }
                    for bz in 0..se {
                        for by in 0..se {
                            for bx in 0..se {
                                let b = [s[0] * se + bx, s[1] * se + by, s[2] * se + bz];
                                let k = if kind == CubeKind::AllMiss {
                                    CubeKind::AllMiss
                                } else {
                                    self.classify(b.map(|v| v * EDGE), EDGE)
                                };
                                if k != CubeKind::Skip {
                                    out.push((b, k));
                                }
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// The new state of block `b` after this frame, or `None` if no voxel changes.
    fn update_block(
        &self,
        b: BlockIndex,
        kind: CubeKind,
        old: Option<&Block>,
        lo: f32,
        hi: f32,
    ) -> Option<Block> {
        let clamp = |v: f32| v.clamp(lo, hi);
        match kind {
            CubeKind::Skip => None,
            CubeKind::AllMiss => match old {
                None => Some(Block::uniform(clamp(self.miss), 0)),
                Some(Block {
                    voxels: Voxels::Uniform(v),
                    ..
                }) => {
                    let n = clamp(v + self.miss);
                    (n.to_bits() != v.to_bits()).then(|| Block::uniform(n, 0))
                }
                Some(block) => {
                    let mut values = block.values();
                    let mut changed = false;
                    for v in &mut values {
                        let n = clamp(*v + self.miss);
                        changed |= n.to_bits() != v.to_bits();
                        *v = n;
                    }
                    changed.then(|| Block::from_values(&values, 0))
                }
            },
            CubeKind::Mixed => {
                let mut values = old.map_or([0.0; BLOCK_VOXELS], Block::values);
                let mut changed = false;
                let origin = self.block_origin(b);
                let mut i = 0;
                for z in 0..EDGE {
                    for y in 0..EDGE {
                        for x in 0..EDGE {
                            let u = self.update_at(self.local_center(origin, [x, y, z]));
                            if u != 0.0 {
                                let v = values[i];
                                let n = clamp(v + u);
                                changed |= n.to_bits() != v.to_bits();
                                values[i] = n;
                            }
                            i += 1;
                        }
                    }
                }
                changed.then(|| Block::from_values(&values, 0))
            }
        }
    }
}

impl OccupancyMap {
    /// Integrates one depth image (metres along the optical axis, `0`/NaN/out of range =
    /// no information) seen by an undistorted pinhole `camera` at pose `t_w_c` (camera to
    /// world; camera z forward, x right, y down). Returns the changed blocks; the map keeps
    /// them under the new revision.
    pub fn integrate(
        &mut self,
        depth: &DepthImage,
        camera: &PinholeCamera,
        t_w_c: &Isometry3<f64>,
    ) -> Result<IntegrationReport, MapError> {
        let frame = Frame::new(&self.settings, depth, camera, t_w_c)?;
        let candidates = frame.candidate_blocks();
        let (lo, hi) = (self.settings.log_odds_min, self.settings.log_odds_max);
        let blocks = &self.blocks;
        let work = |(b, kind): &(BlockIndex, CubeKind)| {
            frame
                .update_block(*b, *kind, blocks.get(b), lo, hi)
                .map(|blk| (*b, blk, *kind))
        };
        let changed: Vec<(BlockIndex, Block, CubeKind)> = if self.settings.parallel {
            candidates
                .par_iter()
                .with_min_len(16)
                .filter_map(work)
                .collect()
        } else {
            candidates.iter().filter_map(work).collect()
        };
        let mut report = IntegrationReport {
            blocks_examined: candidates.len(),
            ..IntegrationReport::default()
        };
        for (_, _, kind) in &changed {
            if *kind == CubeKind::AllMiss {
                report.blocks_updated_coarse += 1;
            } else {
                report.blocks_updated_per_voxel += 1;
            }
        }
        report.changed_blocks = changed.iter().map(|(b, _, _)| *b).collect();
        report.revision = self.commit(changed.into_iter().map(|(b, blk, _)| (b, blk)).collect());
        Ok(report)
    }
}
