//! The field against a brute-force EDT of the same classification and against the exact
//! distance of ground-truth shapes.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a failed unwrap is a failed test

mod support;

use nalgebra::{Point3, Rotation3, Vector3};
use occmap_octree::{BlockMapSource, Occupancy, OccupancySource, VoxelIndex};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use support::{Dense, centre, classify_box, reach_voxels, sorted_offsets};
use tesdf::{SampleStatus, Tesdf, TesdfSettings};

/// A random map: a free box with occupied boxes and voxels, unknown holes, and one block
/// left all unknown, over negative and positive indices.
fn random_map(seed: u64, s: f64, lo: i32, hi: i32) -> BlockMapSource {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut map = BlockMapSource::new(s);
    classify_box(&mut map, [lo; 3], [hi; 3], |_| Occupancy::Free);
    let random_box = |rng: &mut ChaCha8Rng, state: Occupancy, map: &mut BlockMapSource| {
        let a: VoxelIndex = [0; 3].map(|_| rng.random_range(lo..=hi));
        let size: VoxelIndex = [0; 3].map(|_| rng.random_range(0..6));
        let b = [0, 1, 2].map(|k| (a[k] + size[k]).min(hi));
        classify_box(map, a, b, |_| state);
    };
    for _ in 0..8 {
        random_box(&mut rng, Occupancy::Occupied, &mut map);
    }
    for _ in 0..4 {
        random_box(&mut rng, Occupancy::Unknown, &mut map);
    }
    for _ in 0..30 {
        let v: VoxelIndex = [0; 3].map(|_| rng.random_range(lo..=hi));
        map.set_voxel(v, Occupancy::Occupied);
    }
    // A whole block back to unknown: the source reports it unobserved.
    classify_box(&mut map, [0; 3], [7; 3], |_| Occupancy::Unknown);
    map
}

fn field_of(map: &BlockMapSource, truncation_m: f64) -> Tesdf {
    let mut field = Tesdf::new(TesdfSettings {
        truncation_m,
        ..TesdfSettings::default()
    })
    .unwrap();
    field.update(map).unwrap();
    field
}

#[test]
fn equals_a_brute_force_edt_at_every_voxel_centre() {
    for seed in 0..3 {
        let (s, hb, lo, hi) = (0.1, 0.3, -9, 14);
        let map = random_map(seed, s, lo, hi);
        let field = field_of(&map, hb);
        let reach = reach_voxels(s, hb);
        let dense = Dense::new(&map, [lo - 1; 3], [hi + 1; 3]);
        let offsets = sorted_offsets(reach);
        let mut checked = 0;
        for z in lo - reach..=hi + reach {
            for y in lo - reach..=hi + reach {
                for x in lo - reach..=hi + reach {
                    let want = dense.brute_force_value([x, y, z], &offsets, hb);
                    let got = field.voxel_value([x, y, z]);
                    assert_eq!(
                        got.to_bits(),
                        want.to_bits(),
                        "seed {seed} voxel {x} {y} {z}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 30_000);
    }
}

#[test]
fn equals_a_brute_force_edt_with_the_paper_settings() {
    // 0.05 m voxels, h_b = 0.5 m: a margin of 11 voxels, regions over several chunks.
    let (s, hb, lo, hi) = (0.05, 0.5, -20, 44);
    let map = random_map(7, s, lo, hi);
    let field = field_of(&map, hb);
    let reach = reach_voxels(s, hb);
    let dense = Dense::new(&map, [lo - 1; 3], [hi + 1; 3]);
    let offsets = sorted_offsets(reach);
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut truncated = 0;
    for _ in 0..3000 {
        let v: VoxelIndex = [0; 3].map(|_| rng.random_range(lo - reach..=hi + reach));
        let want = dense.brute_force_value(v, &offsets, hb);
        assert_eq!(
            field.voxel_value(v).to_bits(),
            want.to_bits(),
            "voxel {v:?}"
        );
        truncated += usize::from(want.abs().to_bits() == (hb as f32).to_bits());
    }
    // Both truncated and untruncated samples were checked.
    assert!(truncated > 100 && truncated < 2900, "{truncated}");
}

#[test]
fn equals_a_brute_force_edt_with_a_wide_truncation() {
    // h_b / s = 20: squared distances up to 443 no longer fit the 8-bit lanes; the 16-bit
    // transform runs, on one thread and on the pool.
    let (s, hb, lo, hi) = (0.1, 2.0, -9, 30);
    let map = random_map(11, s, lo, hi);
    let reach = reach_voxels(s, hb);
    let dense = Dense::new(&map, [lo - 1; 3], [hi + 1; 3]);
    let offsets = sorted_offsets(reach);
    for parallel in [false, true] {
        let mut field = Tesdf::new(TesdfSettings {
            truncation_m: hb,
            parallel,
            ..TesdfSettings::default()
        })
        .unwrap();
        field.update(&map).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut far = 0;
        for _ in 0..600 {
            let v: VoxelIndex = [0; 3].map(|_| rng.random_range(lo - reach..=hi + reach));
            let want = dense.brute_force_value(v, &offsets, hb);
            assert_eq!(
                field.voxel_value(v).to_bits(),
                want.to_bits(),
                "voxel {v:?}, parallel {parallel}"
            );
            // Untruncated samples beyond the reach of the 8-bit lanes (15 voxels).
            far += usize::from(want.abs() > 1.6 && want.abs() < 2.0);
        }
        assert!(far > 10, "{far}");
    }
}

#[test]
fn free_is_positive_unsafe_is_negative_and_zero_is_on_the_faces() {
    let (s, hb) = (0.1, 0.5);
    let map = random_map(3, s, -9, 14);
    let field = field_of(&map, hb);
    let mut crossings = 0;
    for z in -12..=17 {
        for y in -12..=17 {
            for x in -12..=17 {
                let v = [x, y, z];
                let free = map.voxel_occupancy(v) == Occupancy::Free;
                let h = field.voxel_value(v);
                assert_eq!(h > 0.0, free, "{v:?}: {h}");
                assert!(h != 0.0 && h.abs() <= hb as f32);
                // Across a face to a voxel of the other class: +s/2, -s/2, zero on the face.
                let n = [x + 1, y, z];
                if (map.voxel_occupancy(n) == Occupancy::Free) != free {
                    crossings += 1;
                    assert!((h.abs() - 0.05).abs() < 1e-7);
                    let face = Point3::new(
                        (f64::from(x) + 1.0) * s,
                        (f64::from(y) + 0.5) * s,
                        (f64::from(z) + 0.5) * s,
                    );
                    let sample = field.sample(&face);
                    assert!(sample.h_m.abs() < 1e-7, "{v:?}: {}", sample.h_m);
                    assert_eq!(sample.status, SampleStatus::Mapped);
                }
            }
        }
    }
    assert!(crossings > 500);
}

/// Errors of the samples against a shape whose exact signed distance is `d` (positive
/// outside), after classifying the voxel centres of the box `lo ..= hi` by the sign of `d` and
/// leaving the rest unknown. Only centres at least `h_b` from the unknown outside are checked.
#[derive(Debug, Default)]
struct Errors {
    /// Largest `|h(c) - clamp(d(c))|`, metres.
    worst: f64,
    /// Largest amount by which `|h|` falls short of `|clamp(d)|`, metres: the proven bound says
    /// at most `s / 2`.
    worst_short: f64,
    /// Largest `|h - d|` among the centres for which `keep(c)` holds.
    worst_kept: f64,
    checked: usize,
}

fn errors_against_truth(
    s: f64,
    hb: f64,
    lo: i32,
    hi: i32,
    distance: impl Fn(&Point3<f64>) -> f64,
    keep: impl Fn(&Point3<f64>) -> bool,
) -> Errors {
    let mut map = BlockMapSource::new(s);
    classify_box(&mut map, [lo; 3], [hi; 3], |c| {
        if distance(c) < 0.0 {
            Occupancy::Occupied
        } else {
            Occupancy::Free
        }
    });
    let field = field_of(&map, hb);
    let inner = (hb / s).ceil() as i32 + 1;
    let mut e = Errors::default();
    for z in lo + inner..=hi - inner {
        for y in lo + inner..=hi - inner {
            for x in lo + inner..=hi - inner {
                let c = centre([x, y, z], s);
                let truth = distance(&c).clamp(-hb, hb);
                let got = f64::from(field.voxel_value([x, y, z]));
                let err = (got - truth).abs();
                e.worst = e.worst.max(err);
                e.worst_short = e.worst_short.max(truth.abs() - got.abs());
                if keep(&c) {
                    e.worst_kept = e.worst_kept.max(err);
                }
                e.checked += 1;
            }
        }
    }
    e
}

// The bound, for centres classified by the sign of the true distance `d`: take a free centre
// `c` and its nearest unsafe centre `q` (inside the shape). The segment `c q` crosses the
// surface, so `d(c) <= |c - q|`, i.e. `h(c) = s (|c - q| - 1/2) >= d(c) - s/2`; likewise for an
// unsafe centre and its nearest free centre. Truncation keeps it. So `|h|` never falls short
// of `|d|` by more than half a voxel, anywhere (`worst_short`, asserted for every shape).
// The other side, `|h| <= |d| + s/2`, needs the lattice to sample the surface: it holds
// where the surface is smooth at the voxel scale (spheres, the axis-aligned depot), and fails
// by up to about 0.85 voxel next to sharp edges and corners at angles to the grid, which the
// classification by centres erodes (the rotated box below, asserted separately).

#[test]
fn within_half_a_voxel_of_a_sphere() {
    let s = 0.05;
    for (c, r) in [
        (Vector3::new(0.013, -0.021, 0.007), 0.43),
        (Vector3::new(0.1, 0.05, -0.05), 0.17),
    ] {
        let e = errors_against_truth(s, 0.5, -24, 24, |p| (p.coords - c).norm() - r, |_| true);
        eprintln!("sphere r = {r}: {e:?} (voxel {s})");
        assert!(
            e.worst <= 0.5 * s + 1e-6 && e.worst_short <= 0.5 * s + 1e-6,
            "{e:?}"
        );
        assert!(e.checked > 15_000);
    }
}

#[test]
fn a_rotated_box_is_within_half_a_voxel_away_from_its_edges() {
    let s = 0.05;
    let rot = Rotation3::from_euler_angles(0.3, -0.5, 0.9);
    let half = Vector3::new(0.35, 0.25, 0.2);
    let centre_m = Vector3::new(0.02, -0.03, 0.01);
    let local = |p: &Point3<f64>| rot.inverse() * (p.coords - centre_m);
    let box_distance = |p: &Point3<f64>| {
        let d = local(p).abs() - half;
        d.map(|v| v.max(0.0)).norm() + d.max().min(0.0)
    };
    // Centres whose nearest surface point lies on a face at least 2 voxels from every edge:
    // at most one coordinate of the local position is beyond (or within 2 s of) the face.
    let away_from_edges = |p: &Point3<f64>| {
        let q = local(p).abs() - half;
        q.iter().filter(|&&v| v > -2.0 * s).count() <= 1
    };
    let e = errors_against_truth(s, 0.5, -24, 24, box_distance, away_from_edges);
    eprintln!("rotated box: {e:?} (voxel {s})");
    assert!(e.worst_short <= 0.5 * s + 1e-6, "{e:?}");
    assert!(e.worst_kept <= 0.5 * s + 1e-6, "{e:?}");
    assert!(e.worst <= 0.9 * s, "{e:?}");
}

#[test]
fn within_half_a_voxel_of_a_simulated_world() {
    // The start area of the depot: floor, crates, shelves (sim-sensors' exact distance).
    let world = sim_sensors::worlds::depot();
    let s = 0.05;
    let offset = Vector3::new(2.0, 1.0, 0.6);
    let e = errors_against_truth(s, 0.5, -20, 20, |p| world.distance(&(p + offset)), |_| true);
    eprintln!("depot: {e:?} (voxel {s})");
    // parry's distances are f32.
    assert!(
        e.worst <= 0.5 * s + 1e-4 && e.worst_short <= 0.5 * s + 1e-4,
        "{e:?}"
    );
}
