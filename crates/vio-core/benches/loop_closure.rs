//! Bench: one keyframe through the loop closer (its descriptors, the place query, the
//! geometric verification of up to three candidates, the graph's bookkeeping; issue 25's
//! 5 ms target) against 500 keyframes of the depot flight's closed route, rendered; and the
//! optimisation that follows a closure.

#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)] // bench set-up code

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use nalgebra::Isometry3;
use sensor_types::{GrayImage, PinholeCamera, Timestamp};
use sim_sensors::{StereoCamera, StereoSettings, Trajectory, forward_camera_t_b_c};
use vio_core::frontend::describe::{Describer, DescriptorSettings};
use vio_core::frontend::pyramid::FloatImage;
use vio_core::frontend::{Feature, Frontend, FrontendSettings, MotionPrior};
use vio_core::sim::WorldFlight;
use vio_core::slam::{LoopCloser, SlamSettings};

struct View {
    t: Timestamp,
    t_w_b: Isometry3<f64>,
    left: GrayImage,
    features: Vec<Feature>,
}

/// Keyframes of the depot flight, spaced as the closer spaces them (the truth as odometry).
fn views(n: usize) -> (Vec<View>, LoopCloser) {
    let flight = WorldFlight::depot();
    let mut camera =
        StereoCamera::new(PinholeCamera::d455_like(), StereoSettings::default()).unwrap();
    let t_b_c = forward_camera_t_b_c(0.1);
    let mut frontend = Frontend::new(*camera.rig(), FrontendSettings::default());
    let closer = LoopCloser::new(*camera.rig(), t_b_c, SlamSettings::default());
    let mut out = Vec::new();
    let mut last: Option<Isometry3<f64>> = None;
    let mut t_s = 0.0;
    while out.len() < n {
        t_s += 0.05;
        let t_w_b = flight.trajectory.state_at(t_s).t_w_b;
        if !closer.settings().keyframe_due(last.as_ref(), &t_w_b) {
            continue;
        }
        last = Some(t_w_b);
        let frame = camera.render(&flight.world, &(t_w_b * t_b_c));
        frontend.reset();
        let features = frontend
            .process(&frame.left, &frame.right, &MotionPrior::identity())
            .unwrap()
            .features;
        out.push(View {
            t: Timestamp::from_secs_f64(t_s),
            t_w_b,
            left: frame.left,
            features,
        });
    }
    (out, closer)
}

fn bench(c: &mut Criterion) {
    let n = 500;
    let (views, mut closer) = views(n + 1);
    let mut closures = 0;
    for v in &views[..n] {
        let added = closer
            .add_keyframe(v.t, v.t_w_b, &v.left, &v.features)
            .unwrap();
        closures += usize::from(added.closure.is_some());
    }
    // The next keyframe revisits the route (the flight has flown it before).
    let q = &views[n];
    let probe = closer
        .clone()
        .add_keyframe(q.t, q.t_w_b, &q.left, &q.features)
        .unwrap();
    assert!(probe.counts.candidates > 0, "{probe:?}");
    // Where one keyframe's time goes (median of 30 calls), printed beside the figures.
    let mut parts: Vec<[f64; 4]> = (0..30)
        .map(|_| {
            let t = closer
                .clone()
                .add_keyframe(q.t, q.t_w_b, &q.left, &q.features)
                .unwrap()
                .timing;
            [t.describe_s, t.query_s, t.verify_s, t.total_s]
        })
        .collect();
    parts.sort_by(|a, b| a[3].total_cmp(&b[3]));
    let [d, qy, v, total] = parts[15].map(|x| x * 1e3);
    #[allow(clippy::print_stderr)]
    {
        eprintln!(
            "one keyframe: describe {d:.2} ms, query {qy:.2} ms, verify {v:.2} ms ({} of {} candidates refused), total {total:.2} ms",
            probe.counts.unverified + probe.counts.gated,
            probe.counts.candidates.min(closer.settings().candidates)
        );
    }
    c.bench_function(
        &format!(
            "loop closer: one keyframe against {n} ({} landmarks, {} candidates, closure {})",
            probe.landmarks,
            probe.counts.candidates,
            probe.closure.is_some()
        ),
        |b| {
            b.iter_batched_ref(
                || closer.clone(),
                |c| std::hint::black_box(c.add_keyframe(q.t, q.t_w_b, &q.left, &q.features)),
                BatchSize::LargeInput,
            );
        },
    );
    c.bench_function(
        &format!(
            "loop closer: describe one keyframe's {} features",
            q.features.len()
        ),
        |b| {
            b.iter(|| {
                let image = FloatImage::from_gray(&q.left);
                let describer = Describer::new(&image, DescriptorSettings::default());
                let described = q
                    .features
                    .iter()
                    .filter_map(|f| describer.describe(f.left_px.x as f32, f.left_px.y as f32))
                    .count();
                std::hint::black_box(described)
            });
        },
    );
    // (The inputs are dropped outside the timing: a closer of 500 keyframes takes a while
    // to free.)
    c.bench_function(
        &format!("loop closer: optimise the graph of {n} keyframes, {closures} closures"),
        |b| {
            b.iter_batched_ref(
                || closer.clone(),
                |c| std::hint::black_box(c.optimize()),
                BatchSize::LargeInput,
            );
        },
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
