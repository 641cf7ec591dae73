//! Integration against a dense brute-force grid of the same sensor model, against an
//! independent f64 implementation of it, and exactness of the changed-block sets.

use std::collections::{HashMap, HashSet};

use nalgebra::{Isometry3, Point3, Vector3};
use sensor_types::{DepthImage, PinholeCamera};
use sim_sensors::{DepthCamera, DepthSettings, Object, World, look_at};

use super::integrate::{CubeKind, Frame};
use crate::{BLOCK_EDGE, BLOCK_VOXELS, BlockIndex, MapSettings, OccupancyMap, OccupancySource};

/// A closed room (5 x 5 x 2.5 m inside) with a box, a sphere and a pillar.
pub(crate) fn room() -> World {
    let wall = |c: [f64; 3], h: [f64; 3]| Object::cuboid(Point3::from(c), Vector3::from(h), 0.0, 0);
    World::new(vec![
        wall([0.0, 0.0, -0.1], [2.6, 2.6, 0.1]),
        wall([0.0, 0.0, 2.6], [2.6, 2.6, 0.1]),
        wall([-2.6, 0.0, 1.25], [0.1, 2.6, 1.35]),
        wall([2.6, 0.0, 1.25], [0.1, 2.6, 1.35]),
        wall([0.0, -2.6, 1.25], [2.6, 0.1, 1.35]),
        wall([0.0, 2.6, 1.25], [2.6, 0.1, 1.35]),
        Object::cuboid(
            Point3::new(1.2, 0.6, 0.4),
            Vector3::new(0.4, 0.3, 0.4),
            0.3,
            1,
        ),
        Object::sphere(Point3::new(-1.0, 1.3, 1.4), 0.45, 2),
        Object::upright_cylinder(Point3::new(-0.8, -1.2, 0.0), 0.25, 2.5, 3),
    ])
    .unwrap()
}

pub(crate) fn small_camera() -> PinholeCamera {
    PinholeCamera::d455_like().scaled(0.125) // 80 x 60
}

pub(crate) fn poses() -> Vec<Isometry3<f64>> {
    let c = Point3::new(0.0, 0.0, 1.2);
    vec![
        look_at(&c, &Point3::new(2.0, 0.5, 0.6)),
        look_at(&c, &Point3::new(-1.0, 1.5, 1.2)),
        look_at(&Point3::new(0.5, -0.5, 1.5), &Point3::new(-1.0, -1.5, 0.5)),
        look_at(&Point3::new(-0.5, 0.3, 1.0), &Point3::new(1.5, 0.8, 0.2)),
    ]
}

fn render(noise: bool, frames: usize) -> Vec<(DepthImage, Isometry3<f64>)> {
    let settings = if noise {
        DepthSettings {
            seed: 7,
            ..DepthSettings::default()
        }
    } else {
        DepthSettings::noise_free()
    };
    let world = room();
    let cam = DepthCamera::new(small_camera(), settings).unwrap();
    poses()
        .into_iter()
        .take(frames)
        .enumerate()
        .map(|(i, t)| (cam.render_frame(&world, &t, i as u64), t))
        .collect()
}

fn settings(parallel: bool) -> MapSettings {
    MapSettings {
        max_range_m: 4.0,
        parallel,
        ..MapSettings::default()
    }
}

/// The inclusive voxel range of the room plus half a metre.
fn grid() -> ([i32; 3], [i32; 3]) {
    ([-62, -62, -14], [61, 61, 63])
}

fn inside(v: [i32; 3], lo: [i32; 3], hi: [i32; 3]) -> bool {
    (0..3).all(|k| lo[k] <= v[k] && v[k] <= hi[k])
}

#[test]
fn integration_equals_a_dense_brute_force_grid() {
    let s = settings(false);
    let frames = render(true, 4);
    let mut map = OccupancyMap::new(s).unwrap();
    let (lo, hi) = grid();
    let n = [0, 1, 2].map(|k| (hi[k] - lo[k] + 1) as usize);
    let mut dense = vec![0.0f32; n[0] * n[1] * n[2]];
    let cam = small_camera();
    let mut coarse_total = 0;
    for (depth, t) in &frames {
        let report = map.integrate(depth, &cam, t).unwrap();
        coarse_total += report.blocks_updated_coarse;
        let frame = Frame::new(&s, depth, &cam, t).unwrap();
        let mut i = 0;
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                for x in lo[0]..=hi[0] {
                    let u = frame.voxel_update([x, y, z]);
                    if u != 0.0 {
                        dense[i] = (dense[i] + u).clamp(s.log_odds_min, s.log_odds_max);
                    }
                    i += 1;
                }
            }
        }
    }
    assert!(
        coarse_total >= 10,
        "the coarse free-space path was exercised: {coarse_total}"
    );
    let mut i = 0;
    let mut observed = 0;
    for z in lo[2]..=hi[2] {
        for y in lo[1]..=hi[1] {
            for x in lo[0]..=hi[0] {
                let got = map.voxel_log_odds([x, y, z]);
                assert_eq!(got.to_bits(), dense[i].to_bits(), "voxel {:?}", [x, y, z]);
                observed += usize::from(dense[i] != 0.0);
                i += 1;
            }
        }
    }
    assert!(observed > 100_000, "{observed}");
    assert_eq!(
        map.observed_voxel_count(),
        observed,
        "nothing observed outside the grid"
    );
    let mut blocks = Vec::new();
    map.observed_blocks(&mut blocks);
    for b in blocks {
        let corner = b.map(|v| v * BLOCK_EDGE as i32);
        assert!(
            inside(corner, [lo[0] - 8, lo[1] - 8, lo[2] - 8], hi),
            "{b:?}"
        );
    }
}

#[test]
fn parallel_and_serial_integration_agree() {
    let frames = render(true, 2);
    let mut a = OccupancyMap::new(settings(false)).unwrap();
    let mut b = OccupancyMap::new(settings(true)).unwrap();
    for (depth, t) in &frames {
        let ra = a.integrate(depth, &small_camera(), t).unwrap();
        let rb = b.integrate(depth, &small_camera(), t).unwrap();
        assert_eq!(ra, rb);
    }
    let mut sa = a.blocks.keys().copied().collect::<Vec<_>>();
    sa.sort_unstable();
    assert!(sa.iter().all(|k| a.blocks.get(k) == b.blocks.get(k)));
    assert_eq!(a.blocks.len(), b.blocks.len());
}

/// An independent f64 implementation of the sensor model (nalgebra, the camera's own
/// projection): agrees with the map up to float rounding at class boundaries.
#[test]
fn the_sensor_model_matches_an_independent_f64_implementation() {
    // A range shorter than the room, so that returns beyond it occur.
    let s = MapSettings {
        max_range_m: 2.5,
        ..settings(false)
    };
    let frames = render(true, 2);
    let cam = small_camera();
    let (lo, hi) = grid();
    let (mut agree, mut differ) = (0usize, 0usize);
    let mut far_pixels = 0usize;
    for (depth, t) in &frames {
        let frame = Frame::new(&s, depth, &cam, t).unwrap();
        let t_c_w = t.inverse();
        for z in (lo[2]..=hi[2]).step_by(2) {
            for y in (lo[1]..=hi[1]).step_by(2) {
                for x in (lo[0]..=hi[0]).step_by(2) {
                    let p_w = Point3::new(
                        (f64::from(x) + 0.5) * s.resolution_m,
                        (f64::from(y) + 0.5) * s.resolution_m,
                        (f64::from(z) + 0.5) * s.resolution_m,
                    );
                    let p_c = t_c_w * p_w;
                    let expected = (|| -> Option<f32> {
                        if p_c.z < s.min_range_m {
                            return Some(0.0);
                        }
                        let px = cam.project(&p_c)?;
                        if !cam.contains(&px) {
                            return Some(0.0);
                        }
                        let d =
                            f64::from(*depth.get(px.x.round() as usize, px.y.round() as usize)?);
                        if s.carve_beyond_max_range && d > s.max_range_m && d.is_finite() {
                            far_pixels += 1;
                            return Some(if p_c.z < s.max_range_m {
                                s.log_odds_miss
                            } else {
                                0.0
                            });
                        }
                        if !(d >= s.min_range_m && d <= s.max_range_m) {
                            return Some(0.0);
                        }
                        let band = s.occupied_band_m(d);
                        Some(if p_c.z < d - band {
                            s.log_odds_miss
                        } else if p_c.z <= d + band {
                            s.log_odds_hit
                        } else {
                            0.0
                        })
                    })()
                    .unwrap_or(0.0);
                    if frame.voxel_update([x, y, z]).to_bits() == expected.to_bits() {
                        agree += 1;
                    } else {
                        differ += 1;
                    }
                }
            }
        }
    }
    assert!(agree > 200_000, "{agree}");
    assert!(differ * 10_000 <= agree, "{differ} of {agree} differ");
    assert!(
        far_pixels > 1000,
        "returns beyond the range were exercised: {far_pixels}"
    );
}

/// The coarse tests never claim more than the per-voxel model gives.
#[test]
fn cube_classification_is_conservative() {
    let s = settings(false);
    let cam = small_camera();
    let mut counts: HashMap<&str, usize> = HashMap::new();
    for (depth, t) in render(true, 3) {
        let frame = Frame::new(&s, &depth, &cam, &t).unwrap();
        for b in frame.candidate_blocks_all() {
            let kind = frame.classify(b.map(|v| v * 8), 8);
            let updates: Vec<f32> = (0..BLOCK_VOXELS)
                .map(|i| {
                    let (x, y, z) = (i % 8, (i / 8) % 8, i / 64);
                    frame.voxel_update([
                        b[0] * 8 + x as i32,
                        b[1] * 8 + y as i32,
                        b[2] * 8 + z as i32,
                    ])
                })
                .collect();
            match kind {
                CubeKind::Skip => {
                    assert!(updates.iter().all(|u| *u == 0.0), "{b:?}");
                    *counts.entry("skip").or_default() += 1;
                }
                CubeKind::AllMiss => {
                    assert!(updates.iter().all(|u| *u < 0.0), "{b:?}");
                    *counts.entry("miss").or_default() += 1;
                }
                CubeKind::Mixed => *counts.entry("mixed").or_default() += 1,
            }
        }
    }
    assert!(
        counts["skip"] > 1000 && counts["miss"] >= 10 && counts["mixed"] > 100,
        "{counts:?}"
    );
}

fn snapshot(map: &OccupancyMap) -> HashMap<BlockIndex, [f32; BLOCK_VOXELS]> {
    map.blocks.iter().map(|(k, b)| (*k, b.values())).collect()
}

#[test]
fn changed_block_sets_are_exact() {
    let frames = render(true, 4);
    let mut map = OccupancyMap::new(settings(true)).unwrap();
    let cam = small_camera();
    let mut revisions = vec![map.revision()];
    let mut snapshots = vec![snapshot(&map)];
    // Integrating the same frame twice checks that clamped, unchanged blocks are not reported.
    for (depth, t) in frames
        .iter()
        .chain(frames.iter().take(1))
        .chain(frames.iter().take(1))
    {
        let before = snapshot(&map);
        let report = map.integrate(depth, &cam, t).unwrap();
        let after = snapshot(&map);
        let keys: HashSet<BlockIndex> = before.keys().chain(after.keys()).copied().collect();
        let zero = [0.0f32; BLOCK_VOXELS];
        let diff: HashSet<BlockIndex> = keys
            .into_iter()
            .filter(|k| {
                let (a, b) = (
                    before.get(k).unwrap_or(&zero),
                    after.get(k).unwrap_or(&zero),
                );
                a.iter()
                    .zip(b.iter())
                    .any(|(x, y)| x.to_bits() != y.to_bits())
            })
            .collect();
        let reported: HashSet<BlockIndex> = report.changed_blocks.iter().copied().collect();
        assert_eq!(reported.len(), report.changed_blocks.len(), "each once");
        assert_eq!(reported, diff);
        let mut since = Vec::new();
        map.changed_blocks_since(revisions[revisions.len() - 1], &mut since);
        assert_eq!(since.iter().copied().collect::<HashSet<_>>(), diff);
        revisions.push(map.revision());
        snapshots.push(after);
    }
    // Changes since any older revision are the union of the diffs.
    let last = snapshots.len() - 1;
    for (k, rev) in revisions.iter().enumerate() {
        let zero = [0.0f32; BLOCK_VOXELS];
        let expected: HashSet<BlockIndex> = snapshots[last]
            .iter()
            .filter(|(b, v)| {
                (k..last).any(|j| {
                    let a = snapshots[j].get(*b).unwrap_or(&zero);
                    let c = snapshots[j + 1].get(*b).unwrap_or(&zero);
                    a.iter()
                        .zip(c.iter())
                        .any(|(x, y)| x.to_bits() != y.to_bits())
                }) && v.len() == BLOCK_VOXELS
            })
            .map(|(b, _)| *b)
            .collect();
        let got: HashSet<BlockIndex> = map.blocks_changed_since(*rev).collect();
        assert_eq!(got, expected, "since revision {rev}");
    }
    let mut all = Vec::new();
    map.changed_blocks_since(0, &mut all);
    assert_eq!(all.len(), map.block_count());
}

#[test]
fn invalid_pixels_carry_no_information() {
    let cam = small_camera();
    let t = poses()[0];
    let mut map = OccupancyMap::new(settings(true)).unwrap();
    for bad in [0.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -1.0, 0.05] {
        let depth = DepthImage::new(cam.width, cam.height, bad);
        let report = map.integrate(&depth, &cam, &t).unwrap();
        assert!(report.changed_blocks.is_empty(), "{bad}");
    }
    // Beyond the range, without carving: no information either.
    let mut no_carve = OccupancyMap::new(MapSettings {
        carve_beyond_max_range: false,
        ..settings(true)
    })
    .unwrap();
    for far in [4.5, 1e9] {
        let depth = DepthImage::new(cam.width, cam.height, far);
        assert!(
            no_carve
                .integrate(&depth, &cam, &t)
                .unwrap()
                .changed_blocks
                .is_empty()
        );
    }
    assert_eq!(map.revision(), 0);
    assert_eq!(map.block_count(), 0);
    // Errors, not panics, on bad inputs.
    let depth = DepthImage::new(10, 10, 1.0);
    assert!(map.integrate(&depth, &cam, &t).is_err());
    let mut nan_pose = t;
    nan_pose.translation.vector.x = f64::NAN;
    let depth = DepthImage::new(cam.width, cam.height, 1.0);
    assert!(map.integrate(&depth, &cam, &nan_pose).is_err());
    let mut distorted = cam;
    distorted.distortion.k1 = 0.1;
    assert!(map.integrate(&depth, &distorted, &t).is_err());
}

/// A frame of returns beyond the range marks exactly the frustum up to the range free, and
/// nothing else: checked voxel by voxel against the analytic frustum.
#[test]
fn returns_beyond_the_range_carve_the_frustum_up_to_the_range() {
    let s = settings(false);
    let cam = small_camera();
    let t = poses()[0];
    let depth = DepthImage::new(cam.width, cam.height, 9.0);
    let mut map = OccupancyMap::new(s).unwrap();
    let report = map.integrate(&depth, &cam, &t).unwrap();
    assert!(report.blocks_updated_coarse > 50, "{report:?}");
    let t_c_w = t.inverse();
    let (lo, hi) = ([-100, -100, -100], [100, 100, 120]);
    let (mut free, mut boundary) = (0usize, 0usize);
    for z in (lo[2]..=hi[2]).step_by(3) {
        for y in (lo[1]..=hi[1]).step_by(3) {
            for x in (lo[0]..=hi[0]).step_by(3) {
                let p_w = Point3::new(
                    (f64::from(x) + 0.5) * s.resolution_m,
                    (f64::from(y) + 0.5) * s.resolution_m,
                    (f64::from(z) + 0.5) * s.resolution_m,
                );
                let p_c = t_c_w * p_w;
                let in_frustum = p_c.z >= s.min_range_m
                    && p_c.z < s.max_range_m
                    && cam.project(&p_c).is_some_and(|px| cam.contains(&px));
                let expected = if in_frustum { s.log_odds_miss } else { 0.0 };
                let got = map.voxel_log_odds([x, y, z]);
                if got.to_bits() == expected.to_bits() {
                    free += usize::from(in_frustum);
                } else {
                    // Only float rounding at the frustum's faces may differ.
                    let near_face = (p_c.z - s.max_range_m).abs() < 1e-4
                        || (p_c.z - s.min_range_m).abs() < 1e-4
                        || cam.project(&p_c).is_some_and(|px| {
                            let (w, h) = (cam.width as f64, cam.height as f64);
                            let d = [px.x + 0.5, w - 0.5 - px.x, px.y + 0.5, h - 0.5 - px.y];
                            d.iter().any(|v| v.abs() < 1e-3)
                        });
                    assert!(near_face, "voxel {:?}: {got} vs {expected}", [x, y, z]);
                    boundary += 1;
                }
            }
        }
    }
    assert!(free > 10_000, "{free}");
    assert!(boundary * 1000 <= free, "{boundary}");
    // Nothing occupied: a far return places no surface.
    let mut blocks = Vec::new();
    map.observed_blocks(&mut blocks);
    assert!(!blocks.is_empty());
}

impl Frame {
    /// Every block of the frustum's bounding box (no super-block culling), for tests.
    fn candidate_blocks_all(&self) -> Vec<BlockIndex> {
        let (lo, hi) = self.voxel_range();
        let (bl, bh) = (crate::block_of_voxel(lo), crate::block_of_voxel(hi));
        let mut out = Vec::new();
        for z in bl[2]..=bh[2] {
            for y in bl[1]..=bh[1] {
                for x in bl[0]..=bh[0] {
                    out.push([x, y, z]);
                }
            }
        }
        out
    }
}
