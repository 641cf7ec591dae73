//! Shared helpers of the tests and benches: maps from analytic shapes and from simulated depth
//! frames, and the brute-force oracle.
#![allow(dead_code, unreachable_pub, clippy::unwrap_used, clippy::expect_used)] // test support: each user takes a part

pub mod workload;

use nalgebra::{Isometry3, Point2, Point3};
use occmap_octree::{BlockMapSource, Occupancy, OccupancySource, VoxelIndex};
use sensor_types::{DepthImage, PinholeCamera};

/// Centre of voxel `v`, metres.
pub fn centre(v: VoxelIndex, s: f64) -> Point3<f64> {
    Point3::new(
        (f64::from(v[0]) + 0.5) * s,
        (f64::from(v[1]) + 0.5) * s,
        (f64::from(v[2]) + 0.5) * s,
    )
}

/// Sets every voxel of the box `lo ..= hi` (voxel indices) to `classify(centre)`.
pub fn classify_box(
    map: &mut BlockMapSource,
    lo: VoxelIndex,
    hi: VoxelIndex,
    mut classify: impl FnMut(&Point3<f64>) -> Occupancy,
) {
    let s = map.voxel_size_m();
    for z in lo[2]..=hi[2] {
        for y in lo[1]..=hi[1] {
            for x in lo[0]..=hi[0] {
                let c = centre([x, y, z], s);
                map.set_voxel([x, y, z], classify(&c));
            }
        }
    }
}

/// Integrates a depth frame the simple way: every valid pixel (every `stride`-th in x and y)
/// marks the voxels along its ray free, then its end point occupied. The last frame wins, so
/// classes flip back and forth with noise: every kind of change happens.
pub fn integrate_depth(
    map: &mut BlockMapSource,
    depth: &DepthImage,
    camera: &PinholeCamera,
    t_w_c: &Isometry3<f64>,
    stride: usize,
) {
    let s = map.voxel_size_m();
    let voxel = |p: &Point3<f64>| -> VoxelIndex {
        [
            (p.x / s).floor() as i32,
            (p.y / s).floor() as i32,
            (p.z / s).floor() as i32,
        ]
    };
    let origin = t_w_c.translation.vector;
    let mut ends = Vec::new();
    for y in (0..depth.height()).step_by(stride) {
        for x in (0..depth.width()).step_by(stride) {
            let z = f64::from(*depth.get(x, y).unwrap());
            if z.is_nan() || z <= 0.0 {
                continue;
            }
            let Some(p_c) = camera.unproject_depth(&Point2::new(x as f64, y as f64), z) else {
                continue;
            };
            let end = t_w_c * p_c;
            let dir = end.coords - origin;
            let len = dir.norm();
            let steps = ((len - s) / (0.5 * s)).max(0.0) as usize;
            for i in 0..steps {
                let p = Point3::from(origin + dir * (i as f64 * 0.5 * s / len));
                map.set_voxel(voxel(&p), Occupancy::Free);
            }
            ends.push(voxel(&end));
        }
    }
    for v in ends {
        map.set_voxel(v, Occupancy::Occupied);
    }
}

/// The classes of a box of voxels in a dense array, for a fast brute force.
pub struct Dense {
    lo: VoxelIndex,
    dims: [i32; 3],
    free: Vec<bool>,
    voxel_size_m: f64,
}

impl Dense {
    /// Copies the classes of `lo ..= hi` from `map`.
    pub fn new(map: &impl OccupancySource, lo: VoxelIndex, hi: VoxelIndex) -> Self {
        let dims = [0, 1, 2].map(|k| hi[k] - lo[k] + 1);
        let mut free = Vec::with_capacity((dims[0] * dims[1] * dims[2]) as usize);
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                for x in lo[0]..=hi[0] {
                    free.push(map.voxel_occupancy([x, y, z]) == Occupancy::Free);
                }
            }
        }
        Self {
            lo,
            dims,
            free,
            voxel_size_m: map.voxel_size_m(),
        }
    }

    /// Whether `v` is free (outside the box: not free).
    pub fn is_free(&self, v: VoxelIndex) -> bool {
        let r = [0, 1, 2].map(|k| v[k] - self.lo[k]);
        if (0..3).any(|k| r[k] < 0 || r[k] >= self.dims[k]) {
            return false;
        }
        self.free[(r[0] + self.dims[0] * (r[1] + self.dims[1] * r[2])) as usize]
    }

    /// The brute-force sample at `v` (the nearest opposite-class centre, through the
    /// crate's one formula): the first voxel of the
    /// opposite class in `offsets` (every offset of the cube of half edge `reach`, sorted by
    /// length, see [`sorted_offsets`]); the box must hold that cube, or everything free in it.
    pub fn brute_force_value(
        &self,
        v: VoxelIndex,
        offsets: &[([i32; 3], f32)],
        truncation_m: f64,
    ) -> f32 {
        let free = self.is_free(v);
        let best = offsets
            .iter()
            .find(|(d, _)| self.is_free([v[0] + d[0], v[1] + d[1], v[2] + d[2]]) != free)
            .map_or(f32::INFINITY, |(_, d2)| *d2);
        tesdf::signed_value(free, best, self.voxel_size_m, truncation_m)
    }
}

/// Every offset of the cube of half edge `reach` with its squared length, shortest first.
pub fn sorted_offsets(reach: i32) -> Vec<([i32; 3], f32)> {
    let mut out = Vec::new();
    for dz in -reach..=reach {
        for dy in -reach..=reach {
            for dx in -reach..=reach {
                out.push(([dx, dy, dz], (dx * dx + dy * dy + dz * dz) as f32));
            }
        }
    }
    out.sort_by(|a, b| a.1.total_cmp(&b.1));
    out
}

/// Half edge, voxels, of a cube that holds every voxel that can change a sample.
pub fn reach_voxels(voxel_size_m: f64, truncation_m: f64) -> i32 {
    (truncation_m / voxel_size_m + 0.5).ceil() as i32 + 1
}
