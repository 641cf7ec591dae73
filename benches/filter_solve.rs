//! Time of one safety-filter tick (constraint assembly + QP solve), for collision envelopes of
//! k = 1, 8 and 26 points with box bounds on the reference step, on the exact active-set path
//! and the Clarabel path, over the same instances; and of one tick of the trajectory
//! certification (`cbf_filter::Gatekeeper` with `mav_model::LoopPredictor`, 26 points), for a
//! reference that passes and one that is corrected.
//!
//! `cargo bench --bench filter_solve`; figures in `docs/performance.md`.

// Bench code: a panic is a failed bench, and it reports on stdout.
#![allow(clippy::unwrap_used, clippy::print_stdout)]

use cbf_filter::{
    FilterSettings, FilterStatus, Filtered, GateStatus, Gatekeeper, InputBounds, LinearModel,
    PathPoint, PathSettings, SafetyFilter, SolverKind,
};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use mav_model::{
    ControllerSettings, LoopPredictor, PositionReference, PredictorSettings, PredictorStart,
    VehicleParams,
};
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

type V3 = Vector3<f64>;

/// A 6 x 4 x 3 m hall with a pillar: the distance to the nearest surface (walls, floor,
/// ceiling, the pillar's ball), safe inside. Analytic, so the bench measures the filter only.
fn hall(p: &V3) -> (f64, V3) {
    let mut best = (p.x + 3.0, V3::x());
    for candidate in [
        (3.0 - p.x, -V3::x()),
        (p.y + 2.0, V3::y()),
        (2.0 - p.y, -V3::y()),
        (p.z, V3::z()),
        (3.0 - p.z, -V3::z()),
    ] {
        if candidate.0 < best.0 {
            best = candidate;
        }
    }
    let pillar = p - V3::new(1.0, 0.5, 1.5);
    let r = pillar.norm().max(1e-9);
    if r - 0.6 < best.0 {
        best = (r - 0.6, pillar / r);
    }
    best
}

/// Envelope offsets on the RMF-Owl-sized body box (0.38 x 0.38 x 0.24 m): its centre (k = 1),
/// its corners (k = 8), or the 26 points of the 3 x 3 x 3 grid on its surface (k = 26).
fn envelope(k: usize) -> Vec<V3> {
    let half = V3::new(0.19, 0.19, 0.12);
    match k {
        1 => vec![V3::zeros()],
        8 => (0..8)
            .map(|i| {
                let s = |bit: usize| if i & bit == 0 { -1.0 } else { 1.0 };
                V3::new(s(1) * half.x, s(2) * half.y, s(4) * half.z)
            })
            .collect(),
        _ => {
            let mut points = Vec::new();
            for i in -1..=1 {
                for j in -1..=1 {
                    for l in -1..=1 {
                        if (i, j, l) != (0, 0, 0) {
                            points.push(V3::new(
                                f64::from(i) * half.x,
                                f64::from(j) * half.y,
                                f64::from(l) * half.z,
                            ));
                        }
                    }
                }
            }
            points
        }
    }
}

/// Seeded (state, operator reference) pairs near the walls and the pillar, most of them unsafe.
fn instances() -> Vec<(V3, V3)> {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    (0..256)
        .map(|_| {
            let x = V3::new(
                rng.random_range(-2.6..2.6),
                rng.random_range(-1.6..1.6),
                rng.random_range(0.4..2.6),
            );
            if hall(&x).0 < 0.3 {
                // Keep the vehicle itself safe: move it towards the hall's centre.
                let x = x * 0.7 + V3::new(0.0, 0.0, 0.45);
                let u = x + V3::from_fn(|_, _| rng.random_range(-1.5..1.5));
                return (x, u);
            }
            let u = x + V3::from_fn(|_, _| rng.random_range(-1.5..1.5));
            (x, u)
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let model =
        LinearModel::new(Matrix3::identity() * 0.55, Matrix3::identity() * 0.45, 0.1).unwrap();
    let cases = instances();
    let mut group = c.benchmark_group("filter_solve");
    for k in [1, 8, 26] {
        for (name, solver) in [
            ("active_set", SolverKind::ActiveSet),
            ("clarabel", SolverKind::Clarabel),
        ] {
            let settings = FilterSettings {
                solver,
                ..FilterSettings::default()
            };
            let mut filter = SafetyFilter::new(settings)
                .unwrap()
                .with_envelope(&envelope(k))
                .unwrap();
            let mut out = Filtered::default();
            let mut i = 0;
            group.bench_function(BenchmarkId::new(name, k), |b| {
                b.iter(|| {
                    let (x, u) = &cases[i % cases.len()];
                    i += 1;
                    filter.set_input_bounds(Some(InputBounds::around(x, 1.0).unwrap()));
                    filter
                        .filter_into(black_box(x), black_box(u), &hall, &model, &mut out)
                        .unwrap();
                    black_box(out.input)
                });
            });
        }
    }

    // The infeasible fallback: the 26-point envelope wedged in a slot 0.3 m wide (narrower
    // than the 0.38 m body), so the solver bisects for the least worst violation.
    let slot = |p: &V3| {
        if p.y >= 0.0 {
            (0.15 - p.y, -V3::y())
        } else {
            (0.15 + p.y, V3::y())
        }
    };
    for (name, solver) in [
        ("active_set_infeasible", SolverKind::ActiveSet),
        ("clarabel_infeasible", SolverKind::Clarabel),
    ] {
        let settings = FilterSettings {
            solver,
            ..FilterSettings::default()
        };
        let mut filter = SafetyFilter::new(settings)
            .unwrap()
            .with_envelope(&envelope(26))
            .unwrap();
        let x = V3::new(0.0, 0.01, 1.0);
        filter.set_input_bounds(Some(InputBounds::around(&x, 1.0).unwrap()));
        let u = V3::new(0.5, 0.3, 1.0);
        let mut out = Filtered::default();
        filter.filter_into(&x, &u, &slot, &model, &mut out).unwrap();
        assert!(matches!(out.status, FilterStatus::Infeasible { .. }));
        group.bench_function(BenchmarkId::new(name, 26), |b| {
            b.iter(|| {
                filter
                    .filter_into(black_box(&x), black_box(&u), &slot, &model, &mut out)
                    .unwrap();
                black_box(out.input)
            });
        });
    }
    group.finish();

    // How many instances each envelope actually corrects (printed once, for the record).
    for k in [1, 8, 26] {
        let mut filter = SafetyFilter::new(FilterSettings::default())
            .unwrap()
            .with_envelope(&envelope(k))
            .unwrap();
        let (mut corrected, mut infeasible) = (0, 0);
        for (x, u) in &cases {
            filter.set_input_bounds(Some(InputBounds::around(x, 1.0).unwrap()));
            match filter.filter(x, u, &hall, &model).unwrap().status {
                FilterStatus::Corrected => corrected += 1,
                FilterStatus::Infeasible { .. } => infeasible += 1,
                FilterStatus::Unchanged => {}
            }
        }
        println!(
            "k = {k}: {corrected} of {} instances corrected, {infeasible} infeasible",
            cases.len()
        );
    }
}

/// One tick of the trajectory certification in the hall (truncated at 0.5 m like a TESDF),
/// the vehicle moving at 1.5 m/s along x: a reference 1.5 m ahead in free space (passes, one
/// flight predicted and checked) and one beyond the far wall (corrected: the flights of the
/// operator's and the committed reference and of the search along the segment, which starts
/// from the last tick's answer: the same tick repeated is the steady state of a 60 Hz loop
/// with a steady reference).
fn trajectory(c: &mut Criterion) {
    let hall_truncated = |p: &V3| {
        let (h, g) = hall(p);
        if h >= 0.5 { (0.5, V3::zeros()) } else { (h, g) }
    };
    let params = VehicleParams::rmf_owl();
    let predictor = LoopPredictor::new(
        &params,
        &ControllerSettings::default(),
        PredictorSettings::default(),
    )
    .unwrap();
    let start = PredictorStart {
        position_w: V3::new(-2.0, -1.0, 1.5),
        velocity_w: V3::new(1.5, 0.0, 0.0),
        q_w_b: Default::default(),
        acceleration_w: Some(V3::zeros()),
    };
    let committed = V3::new(-1.0, -1.0, 1.5);
    let mut paths = |r: &V3, path: &mut Vec<PathPoint>| {
        path.clear();
        let reference = PositionReference::new(*r, 0.0);
        let lead = PositionReference::new(committed, 0.0);
        predictor
            .predict_streamed(&start, Some((&lead, 1.0 / 60.0)), &reference, |s| {
                path.push(PathPoint {
                    t_s: s.t_s,
                    position: s.position_w,
                    rotation: s.q_w_b,
                });
                true
            })
            .is_ok_and(|end| end.settled)
    };
    let mut gate = Gatekeeper::new(PathSettings::default(), &envelope(26), 0.134).unwrap();
    let free = V3::new(-0.5, -1.0, 1.5);
    let wall = V3::new(4.0, -1.0, 1.5);
    let mut group = c.benchmark_group("trajectory_tick");
    let mut tick = |gate: &mut Gatekeeper, reference: &V3| {
        gate.certify(
            reference,
            &committed,
            true,
            &[],
            &mut paths,
            &hall_truncated,
        )
        .unwrap()
    };
    for (name, reference, expected) in [
        ("passes", free, GateStatus::Unchanged),
        ("corrected", wall, GateStatus::Corrected),
    ] {
        let first = tick(&mut gate, &reference);
        let v = tick(&mut gate, &reference);
        assert_eq!((first.status, v.status), (expected, expected), "{v:?}");
        assert_eq!(first.input, v.input);
        let path = gate.last_path();
        println!(
            "trajectory {name}: {} flights checked, {} barrier reads; the last flight {} samples, {:.2} s",
            v.checks,
            v.evaluations,
            path.len(),
            path.last().map_or(0.0, |p| p.t_s)
        );
        group.bench_function(name, |b| {
            b.iter(|| black_box(tick(&mut gate, black_box(&reference)).input));
        });
    }
    group.finish();
}

criterion_group!(benches, bench, trajectory);
criterion_main!(benches);
