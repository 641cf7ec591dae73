//! The workload of `benches/tesdf_query.rs`, shared with the profiling examples: the depot map
//! after each frame of a slow flight, the query points, and the two baselines (a dense grid with
//! the same trilinear interpolation, a per-voxel hash look-up).

use std::collections::HashMap;

use nalgebra::{Isometry3, Point3, Vector3};
use occmap_octree::{BlockMapSource, MapSettings, OccupancyMap, OccupancySource};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_sensors::{DepthCamera, DepthSettings, look_at, worlds};
use tesdf::{APRON_EDGE, Tesdf};

/// Voxel size, metres.
pub const S: f64 = 0.05;

/// Camera poses of a slow flight through the depot start area, 15 cm a frame.
pub fn poses(frames: usize) -> Vec<Isometry3<f64>> {
    path_poses(frames, 0.15)
}

/// Metres a frame of the closed loop: 640 x 480 depth at 15 Hz (`rate_hz` of
/// `teleop_sim::DepthCameraSettings`) at the scenarios' 1 m/s.
pub const PIPELINE_STEP_M: f64 = 1.0 / 15.0;

/// The flight path of [`poses`] (the same path, parametrised by distance flown), one frame
/// every `step_m` metres.
pub fn path_poses(frames: usize, step_m: f64) -> Vec<Isometry3<f64>> {
    (0..frames)
        .map(|k| {
            let t = k as f64 * step_m;
            let eye = Point3::new(t, 0.4 * (0.5 * t).sin(), 1.2);
            let yaw = 0.35 * (0.7 * t).sin();
            look_at(&eye, &(eye + Vector3::new(yaw.cos(), yaw.sin(), -0.1)))
        })
        .collect()
}

/// The flight of [`maps`] (15 cm a frame, 6 m depth range) integrated by `occmap-octree`'s
/// log-odds map with its default settings on one thread: the map after each frame.
pub fn log_odds_maps(frames: usize) -> Vec<OccupancyMap> {
    integrate_log_odds(&poses(frames), DepthSettings::default())
}

/// The pipeline's workload: the same path at the closed loop's motion ([`PIPELINE_STEP_M`] a
/// frame), the camera with the simulated flights' settings (D455-like 640 x 480, 40 m depth
/// range), integrated by `occmap-octree`'s log-odds map with its default settings (0.05 m,
/// 5 m integration range, carving beyond it) on one thread. The map after each frame.
pub fn pipeline_maps(frames: usize) -> Vec<OccupancyMap> {
    integrate_log_odds(
        &path_poses(frames, PIPELINE_STEP_M),
        DepthSettings {
            max_range_m: 40.0,
            ..DepthSettings::default()
        },
    )
}

/// Frames from `poses` integrated by the log-odds map (default settings, one thread).
fn integrate_log_odds(poses: &[Isometry3<f64>], depth: DepthSettings) -> Vec<OccupancyMap> {
    let world = worlds::depot();
    let mut cam = DepthCamera::new(sensor_types::PinholeCamera::d455_like(), depth).unwrap();
    let mut map = OccupancyMap::new(MapSettings {
        parallel: false,
        ..MapSettings::default()
    })
    .unwrap();
    assert!((map.settings().resolution_m - S).abs() < 1e-12);
    let mut out = Vec::new();
    for t_w_c in poses {
        let depth = cam.render(&world, t_w_c);
        map.integrate(&depth, cam.camera(), t_w_c).unwrap();
        out.push(map.clone());
    }
    out
}

/// The map after each frame (integrating every 2nd pixel per axis; at 5 m that is still one
/// ray per voxel).
pub fn maps(frames: usize) -> Vec<BlockMapSource> {
    let world = worlds::depot();
    let mut cam = DepthCamera::new(
        sensor_types::PinholeCamera::d455_like(),
        DepthSettings::default(),
    )
    .unwrap();
    let mut map = BlockMapSource::new(S);
    let mut out = Vec::new();
    for t_w_c in poses(frames) {
        let depth = cam.render(&world, &t_w_c);
        super::integrate_depth(&mut map, &depth, cam.camera(), &t_w_c, 2);
        out.push(map.clone());
    }
    out
}

/// A dense grid of the field's voxel-centre samples over the stored blocks' bounds.
pub struct Dense {
    /// Lowest voxel.
    pub lo: [i32; 3],
    /// Voxels per axis.
    pub dims: [usize; 3],
    /// Samples, x fastest.
    pub values: Vec<f32>,
}

impl Dense {
    pub fn new(field: &Tesdf) -> Self {
        let mut lo = [i32::MAX; 3];
        let mut hi = [i32::MIN; 3];
        for (b, _) in field.blocks() {
            for k in 0..3 {
                lo[k] = lo[k].min(8 * b[k]);
                hi[k] = hi[k].max(8 * b[k] + 8);
            }
        }
        let dims = [0, 1, 2].map(|k| (hi[k] - lo[k] + 1) as usize);
        let mut values = vec![-0.5f32; dims[0] * dims[1] * dims[2]];
        for (b, samples) in field.blocks() {
            for z in 0..8 {
                for y in 0..8 {
                    for x in 0..8 {
                        let v = [8 * b[0] + x, 8 * b[1] + y, 8 * b[2] + z];
                        let r = [0, 1, 2].map(|k| (v[k] - lo[k]) as usize);
                        values[r[0] + dims[0] * (r[1] + dims[1] * r[2])] = samples
                            [x as usize + APRON_EDGE * (y as usize + APRON_EDGE * z as usize)];
                    }
                }
            }
        }
        Self { lo, dims, values }
    }

    #[inline]
    pub fn value_and_gradient(&self, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        let inv = 1.0 / S;
        let u = [p.x * inv - 0.5, p.y * inv - 0.5, p.z * inv - 0.5];
        let f = u.map(floor_i);
        let c = [0, 1, 2].map(|k| f[k] - i64::from(self.lo[k]));
        if (0..3).any(|k| c[k] < 0 || c[k] + 1 >= self.dims[k] as i64) {
            return (-0.5, Vector3::zeros());
        }
        let (nx, nxy) = (self.dims[0], self.dims[0] * self.dims[1]);
        let i = c[0] as usize + nx * c[1] as usize + nxy * c[2] as usize;
        let at = |j: usize| f64::from(self.values[j]);
        trilinear(
            [
                at(i),
                at(i + 1),
                at(i + nx),
                at(i + 1 + nx),
                at(i + nxy),
                at(i + 1 + nxy),
                at(i + nx + nxy),
                at(i + 1 + nx + nxy),
            ],
            [0, 1, 2].map(|k| u[k] - f[k] as f64),
            inv,
        )
    }
}

/// `v.floor()` as an integer without a libm call (x86-64's baseline SSE2 has no rounding
/// instruction): the same trick in every implementation measured here.
#[inline(always)]
fn floor_i(v: f64) -> i64 {
    let t = v as i64;
    t - i64::from((t as f64) > v)
}

/// Trilinear value and gradient from the 8 corners (x fastest).
#[inline(always)]
fn trilinear(c: [f64; 8], t: [f64; 3], inv: f64) -> (f64, Vector3<f64>) {
    let [c000, c100, c010, c110, c001, c101, c011, c111] = c;
    let [tx, ty, tz] = t;
    let c00 = c000 + tx * (c100 - c000);
    let c10 = c010 + tx * (c110 - c010);
    let c01 = c001 + tx * (c101 - c001);
    let c11 = c011 + tx * (c111 - c011);
    let c0 = c00 + ty * (c10 - c00);
    let c1 = c01 + ty * (c11 - c01);
    let dx0 = (c100 - c000) + ty * ((c110 - c010) - (c100 - c000));
    let dx1 = (c101 - c001) + ty * ((c111 - c011) - (c101 - c001));
    let g = Vector3::new(
        dx0 + tz * (dx1 - dx0),
        (c10 - c00) + tz * ((c11 - c01) - (c10 - c00)),
        c1 - c0,
    );
    (c0 + tz * (c1 - c0), g * inv)
}

/// The naive way: one hash look-up per corner voxel (std `HashMap`).
pub struct PerVoxel(HashMap<[i32; 3], f32>);

impl PerVoxel {
    pub fn new(field: &Tesdf) -> Self {
        let mut m = HashMap::new();
        for (b, samples) in field.blocks() {
            for z in 0..8 {
                for y in 0..8 {
                    for x in 0..8 {
                        m.insert(
                            [8 * b[0] + x, 8 * b[1] + y, 8 * b[2] + z],
                            samples
                                [x as usize + APRON_EDGE * (y as usize + APRON_EDGE * z as usize)],
                        );
                    }
                }
            }
        }
        Self(m)
    }

    pub fn value_and_gradient(&self, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        let inv = 1.0 / S;
        let u = [p.x * inv - 0.5, p.y * inv - 0.5, p.z * inv - 0.5];
        let f = u.map(floor_i);
        let c = f.map(|v| v as i32);
        let at = |dx, dy, dz| {
            f64::from(
                self.0
                    .get(&[c[0] + dx, c[1] + dy, c[2] + dz])
                    .copied()
                    .unwrap_or(-0.5),
            )
        };
        trilinear(
            [
                at(0, 0, 0),
                at(1, 0, 0),
                at(0, 1, 0),
                at(1, 1, 0),
                at(0, 0, 1),
                at(1, 0, 1),
                at(0, 1, 1),
                at(1, 1, 1),
            ],
            [0, 1, 2].map(|k| u[k] - f[k] as f64),
            inv,
        )
    }
}

/// Points along the flight, random points, and the observed bounds (blocks, `lo .. hi`).
pub type QueryPoints = (Vec<Point3<f64>>, Vec<Point3<f64>>, [i32; 3], [i32; 3]);

/// Query points: `n` along the flight of `frames` frames (cache-hot) and `n` uniformly random in
/// the bounds of the blocks observed in `map`.
pub fn query_points(map: &BlockMapSource, frames: usize, n: usize) -> QueryPoints {
    // Points: along the flight (1 cm apart, cache-hot) and uniformly random in the bounds of
    // the observed blocks.
    let poses = poses(frames);
    let along: Vec<Point3<f64>> = (0..n)
        .map(|i| {
            let a = i as f64 / n as f64 * (poses.len() - 1) as f64;
            let k = (a as usize).min(poses.len() - 2);
            let (p, q) = (poses[k].translation.vector, poses[k + 1].translation.vector);
            Point3::from(
                p + (q - p) * (a - k as f64) + Vector3::new(0.0, 0.0, 0.01 * (i % 7) as f64),
            )
        })
        .collect();
    let mut observed = Vec::new();
    map.observed_blocks(&mut observed);
    let mut lo = [i32::MAX; 3];
    let mut hi = [i32::MIN; 3];
    for b in &observed {
        for k in 0..3 {
            lo[k] = lo[k].min(b[k]);
            hi[k] = hi[k].max(b[k] + 1);
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let random: Vec<Point3<f64>> = (0..n)
        .map(|_| {
            let r = |k: usize, rng: &mut ChaCha8Rng| {
                rng.random_range(f64::from(lo[k]) * 8.0 * S..f64::from(hi[k]) * 8.0 * S)
            };
            Point3::new(r(0, &mut rng), r(1, &mut rng), r(2, &mut rng))
        })
        .collect();
    (along, random, lo, hi)
}
