//! Bench: pose-graph optimisation of 500 keyframes (issue 25's 50 ms target): five laps of a
//! 12 m x 6 m rectangle, a keyframe every 0.35 m, odometry edges with a steady drift and
//! noise, a loop edge from every fifth keyframe of laps 2-5 to the keyframe of lap 1 nearest
//! it (about 80 loop edges), solved from the drifted odometry.

#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)] // bench set-up code

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vio_core::posegraph::{EdgeKind, PoseGraph, PoseGraphSettings};

/// The true pose at arc length `s` along the rectangle (heading along the path).
fn truth(s: f64) -> Isometry3<f64> {
    let (w, h) = (12.0, 6.0);
    let s = s.rem_euclid(2.0 * (w + h));
    let (x, y, yaw) = if s < w {
        (s, 0.0, 0.0)
    } else if s < w + h {
        (w, s - w, std::f64::consts::FRAC_PI_2)
    } else if s < 2.0 * w + h {
        (w - (s - w - h), h, std::f64::consts::PI)
    } else {
        (0.0, h - (s - 2.0 * w - h), -std::f64::consts::FRAC_PI_2)
    };
    Isometry3::from_parts(
        Translation3::new(x, y, 1.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

fn graph(n: usize) -> PoseGraph {
    let step = 0.35;
    let lap = 2.0 * 18.0;
    let mut rng = ChaCha8Rng::seed_from_u64(25);
    let truths: Vec<_> = (0..n).map(|k| truth(k as f64 * step)).collect();
    let info = Matrix6::from_diagonal(&Vector6::new(1e4, 1e4, 1e4, 2e3, 2e3, 2e3));
    let bias = Isometry3::new(Vector3::new(0.004, 0.002, 0.0), Vector3::z() * 0.002);
    let mut g = PoseGraph::new(PoseGraphSettings::default());
    let mut pose = truths[0];
    g.add_pose(pose);
    for k in 1..n {
        let noise = Isometry3::new(
            Vector3::from_fn(|_, _| rng.random_range(-0.01..0.01)),
            Vector3::from_fn(|_, _| rng.random_range(-0.005..0.005)),
        );
        let m = truths[k - 1].inverse() * truths[k] * bias * noise;
        pose *= m;
        g.add_pose(pose);
        g.add_edge(k - 1, k, m, info, EdgeKind::Odometry).unwrap();
    }
    let per_lap = (lap / step) as usize;
    for k in (per_lap..n).step_by(5) {
        let j = k % per_lap;
        g.add_edge(j, k, truths[j].inverse() * truths[k], info, EdgeKind::Loop)
            .unwrap();
    }
    g
}

fn bench(c: &mut Criterion) {
    let g = graph(500);
    // The bench times a solve that works: the drift at the end falls from metres to
    // centimetres.
    {
        let mut solved = g.clone();
        solved.optimize().unwrap();
        let end = |g: &PoseGraph| {
            (g.poses()[499].translation.vector - truth(499.0 * 0.35).translation.vector).norm()
        };
        assert!(
            end(&g) > 1.0 && end(&solved) < 0.2,
            "{} → {}",
            end(&g),
            end(&solved)
        );
    }
    let loops = g
        .edges()
        .iter()
        .filter(|e| e.kind == EdgeKind::Loop)
        .count();
    c.bench_function(
        &format!("pose graph 500 keyframes {loops} loop edges"),
        |b| {
            b.iter_batched(
                || g.clone(),
                |mut g| g.optimize().unwrap(),
                BatchSize::SmallInput,
            );
        },
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
