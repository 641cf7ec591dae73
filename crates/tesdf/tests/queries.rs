//! Queries: interpolation, the analytic gradient, unknown space, batches, never panicking.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a failed unwrap is a failed test

mod support;

use nalgebra::{Point3, Vector3};
use occmap_octree::{BlockMapSource, Occupancy};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use support::classify_box;
use tesdf::{SampleStatus, Tesdf, TesdfError, TesdfSettings};

const S: f64 = 0.05;

/// A free cube of 2.8 m (voxels -28 ..= 27) around a sphere obstacle of radius 0.3 m.
fn sphere_field() -> (BlockMapSource, Tesdf) {
    let mut map = BlockMapSource::new(S);
    classify_box(&mut map, [-28; 3], [27; 3], |c| {
        if c.coords.norm() < 0.3 {
            Occupancy::Occupied
        } else {
            Occupancy::Free
        }
    });
    let mut field = Tesdf::new(TesdfSettings::default()).unwrap();
    field.update(&map).unwrap();
    (map, field)
}

/// A point whose fractional voxel-centre coordinates lie in `[0.05, 0.95]` (inside a cell,
/// away from the faces where the interpolant's gradient jumps).
fn inside_a_cell(rng: &mut ChaCha8Rng, half_extent_m: f64) -> Point3<f64> {
    let mut coord = || {
        let cell = (rng.random_range(-half_extent_m..half_extent_m) / S - 0.5).floor();
        (cell + 0.5 + rng.random_range(0.05..0.95)) * S
    };
    Point3::new(coord(), coord(), coord())
}

#[test]
fn the_gradient_is_the_derivative_of_the_interpolant() {
    let (_, field) = sphere_field();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let eps = 1e-4 * S;
    for _ in 0..2000 {
        let p = inside_a_cell(&mut rng, 1.2);
        let s = field.sample(&p);
        for k in 0..3 {
            let mut e = Vector3::zeros();
            e[k] = eps;
            let fd = (field.h(&(p + e)) - field.h(&(p - e))) / (2.0 * eps);
            assert!(
                (fd - s.gradient[k]).abs() < 1e-4,
                "{p} axis {k}: {fd} vs {}",
                s.gradient[k]
            );
        }
    }
}

/// `|grad h|` at random points inside cells, binned by the analytic signed distance `d` to the
/// ground-truth surface (bin `k`: `k s <= d < (k + 1) s`, negative inside), for the points of
/// `keep`.
fn gradient_norms_by_distance(
    field: &Tesdf,
    seed: u64,
    half_extent_m: f64,
    distance: impl Fn(&Point3<f64>) -> f64,
    keep: impl Fn(&Point3<f64>) -> bool,
) -> std::collections::BTreeMap<i32, Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut bins = std::collections::BTreeMap::<i32, Vec<f64>>::new();
    for _ in 0..40_000 {
        let p = inside_a_cell(&mut rng, half_extent_m);
        let d = distance(&p);
        if keep(&p) && d.abs() < 0.5 - 2.0 * S {
            let k = (d / S).floor() as i32;
            bins.entry(k)
                .or_default()
                .push(field.sample(&p).gradient.norm());
        }
    }
    bins
}

/// Fraction of `v` within 10 % of 1.
fn within_10_percent(v: &[f64]) -> f64 {
    v.iter().filter(|n| (**n - 1.0).abs() <= 0.1).count() as f64 / v.len() as f64
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The gradient criterion, as it holds for a field sampled from a voxel classification: the
/// samples are exact distances to lattice points (the centres of the boundary voxels), so the
/// field has kinks along their Voronoi faces, dense within a few voxels of a surface that is
/// not aligned with the grid (the classification is a staircase there); across a kink the
/// trilinear gradient averages directions. Measured against the analytic distance `d`:
/// * `|d| >= 4 s` (up to the truncation): within 10 % of 1 at >= 99.5 % of the points;
/// * `2 s <= |d| < 4 s`: at >= 80 %;
/// * `|d| < 2 s`: median within 10 % of 1, all within [0.3, 1.7].
fn assert_gradient_criterion(bins: &std::collections::BTreeMap<i32, Vec<f64>>, what: &str) {
    let collect = |range: &dyn Fn(i32) -> bool| -> Vec<f64> {
        bins.iter()
            .filter(|(k, _)| range(**k))
            .flat_map(|(_, v)| v.iter().copied())
            .collect()
    };
    let far = collect(&|k| !(-4..4).contains(&k));
    let mid = collect(&|k| (2..4).contains(&k) || (-4..-2).contains(&k));
    let near = collect(&|k| (-2..2).contains(&k));
    assert!(
        far.len() > 1000 && mid.len() > 300 && near.len() > 300,
        "{what}"
    );
    assert!(
        within_10_percent(&far) >= 0.995,
        "{what}: far {}",
        within_10_percent(&far)
    );
    assert!(
        within_10_percent(&mid) >= 0.8,
        "{what}: mid {}",
        within_10_percent(&mid)
    );
    assert!(
        (median(&near) - 1.0).abs() <= 0.1,
        "{what}: near median {}",
        median(&near)
    );
    assert!(
        near.iter().all(|n| (0.3..=1.7).contains(n)),
        "{what}: near range"
    );
}

#[test]
fn the_gradient_has_unit_length_away_from_the_surface_and_vanishes_where_truncated() {
    let (_, field) = sphere_field();
    // Free side of the sphere (the inside of the obstacle is only a few voxels deep), away
    // from the cube's faces (unknown beyond).
    let inner = |p: &Point3<f64>| p.coords.abs().max() < 1.4 - 0.5 - 2.0 * S;
    let bins = gradient_norms_by_distance(
        &field,
        2,
        1.35,
        |p| p.coords.norm() - 0.3,
        |p| inner(p) && p.coords.norm() > 0.3,
    );
    assert_gradient_criterion(&bins, "sphere");

    // Direction: always roughly away from the obstacle, never flat; truncated: flat.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut flat = 0;
    for _ in 0..6000 {
        let p = inside_a_cell(&mut rng, 1.35);
        let (s, r) = (field.sample(&p), p.coords.norm());
        if !inner(&p) || r < 0.12 {
            continue;
        }
        let d = r - 0.3;
        if d.abs() < 0.5 - 2.0 * S {
            let n = s.gradient.norm();
            assert!(
                s.gradient.dot(&p.coords) > 0.2 * n * r,
                "{p}: {}",
                s.gradient
            );
        }
        if d > 0.5 + 2.0 * S {
            assert_eq!(s.h_m.to_bits(), 0.5f64.to_bits());
            assert_eq!(s.gradient, Vector3::zeros());
            flat += 1;
        }
    }
    assert!(flat > 50, "{flat}");
}

#[test]
fn the_gradient_criterion_holds_on_both_sides_of_a_tilted_plane() {
    // Occupied beyond a plane of a generic orientation through the free cube.
    let n = Vector3::new(0.3, 0.5, 0.8).normalize();
    let offset = 0.013;
    let mut map = BlockMapSource::new(S);
    classify_box(&mut map, [-28; 3], [27; 3], |c| {
        if c.coords.dot(&n) > offset {
            Occupancy::Occupied
        } else {
            Occupancy::Free
        }
    });
    let mut field = Tesdf::new(TesdfSettings::default()).unwrap();
    field.update(&map).unwrap();
    let inner = |p: &Point3<f64>| p.coords.abs().max() < 1.4 - 0.5 - 2.0 * S;
    let bins = gradient_norms_by_distance(&field, 4, 1.35, |p| offset - p.coords.dot(&n), inner);
    assert_gradient_criterion(&bins, "tilted plane");
    // The gradient points away from the plane, on both sides.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..2000 {
        let p = inside_a_cell(&mut rng, 0.8);
        let g = field.sample(&p).gradient;
        let d = offset - p.coords.dot(&n);
        if d.abs() < 0.5 - 2.0 * S && d.abs() > S {
            assert!(-g.dot(&n) > 0.5 * g.norm(), "{p}: {g}");
        }
    }
}

#[test]
fn the_interpolant_reproduces_the_centre_samples() {
    let (_, field) = sphere_field();
    for v in [[0, 0, 9], [-3, 4, 1], [20, -20, 5], [7, 7, 7], [-1, -1, -1]] {
        let c = support::centre(v, S);
        assert!(
            (field.h(&c) - f64::from(field.voxel_value(v))).abs() < 1e-9,
            "{v:?}"
        );
    }
}

#[test]
fn unknown_space_is_minus_h_b_with_zero_gradient() {
    let (_, field) = sphere_field();
    for p in [Point3::new(30.0, 0.0, 0.0), Point3::new(-2.0, -2.0, -2.0)] {
        let s = field.sample(&p);
        assert_eq!(
            (s.h_m, s.gradient, s.status),
            (-0.5, Vector3::zeros(), SampleStatus::Unmapped)
        );
    }
    let empty = Tesdf::new(TesdfSettings::default()).unwrap();
    let s = empty.sample(&Point3::origin());
    assert_eq!((s.h_m, s.status), (-0.5, SampleStatus::Unmapped));
    assert_eq!(
        empty.value_and_gradient(&Vector3::zeros()),
        (-0.5, Vector3::zeros())
    );
}

#[test]
fn batches_equal_single_queries_and_find_the_minimum() {
    let (_, field) = sphere_field();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let points: Vec<Point3<f64>> = (0..500).map(|_| inside_a_cell(&mut rng, 1.5)).collect();
    let batch = field.sample_batch(&points);
    let mut cursor = field.cursor();
    for (p, b) in points.iter().zip(&batch) {
        assert_eq!(*b, field.sample(p));
        assert_eq!(*b, cursor.sample(p));
        let (h, g) = field.value_and_gradient(&p.coords);
        assert_eq!((h, g), (b.h_m, b.gradient));
    }
    let (i, min) = field.min_sample(&points).unwrap();
    assert!(batch.iter().all(|s| s.h_m >= min.h_m));
    assert_eq!(batch[i], min);
    assert!(field.min_sample(&[]).is_none());
}

#[test]
fn settings_are_validated() {
    for bad in [0.0, -0.5, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            Tesdf::new(TesdfSettings {
                truncation_m: bad,
                ..TesdfSettings::default()
            }),
            Err(TesdfError::InvalidTruncation(_))
        ));
    }
    let mut field = Tesdf::new(TesdfSettings {
        truncation_m: 0.04,
        ..TesdfSettings::default()
    })
    .unwrap();
    let map = BlockMapSource::new(0.05);
    assert!(matches!(
        field.update(&map),
        Err(TesdfError::TruncationBelowVoxel { .. })
    ));
    let mut field = Tesdf::new(TesdfSettings::default()).unwrap();
    for bad in [0.0, -1.0, f64::NAN] {
        assert!(matches!(
            field.update(&BlockMapSource::new(bad)),
            Err(TesdfError::InvalidVoxelSize(_))
        ));
    }
}

fn coordinate() -> impl Strategy<Value = f64> {
    prop_oneof![
        -3.0..3.0f64,
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(f64::MAX),
        Just(-1e300),
        Just(1e9),
        any::<f64>(),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, rng_seed: proptest::test_runner::RngSeed::Fixed(7), ..ProptestConfig::default() })]

    #[test]
    fn queries_never_panic_and_stay_in_range(x in coordinate(), y in coordinate(), z in coordinate()) {
        thread_local! { static FIELD: Tesdf = sphere_field().1; }
        FIELD.with(|field| {
            let p = Point3::new(x, y, z);
            let s = field.sample(&p);
            prop_assert!(s.h_m.is_finite() && s.h_m.abs() <= 0.5);
            prop_assert!(s.gradient.iter().all(|g| g.is_finite()));
            if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                prop_assert_eq!(s.status, SampleStatus::NotFinite);
                prop_assert_eq!(s.h_m.to_bits(), (-0.5f64).to_bits());
                prop_assert_eq!(s.gradient, Vector3::zeros());
            }
            Ok(())
        })?;
    }
}
