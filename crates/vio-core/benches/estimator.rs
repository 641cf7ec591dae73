//! Benches: preintegration of 1 s of 200 Hz IMU, and one estimator update with a full window
//! (8 keyframes, ~150 landmarks in view).

#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)] // bench set-up code

#[path = "../tests/common/mod.rs"]
mod common;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sensor_types::{ImuNoise, Timestamp};
use sim_sensors::{ImuSettings, Trajectory};
use vio_core::{Estimator, EstimatorSettings, Preintegration};

fn preintegration(c: &mut Criterion) {
    let traj = common::flight();
    let run = common::simulate_imu(&traj, ImuSettings::default(), 5.0);
    let samples = &run.samples[400..=600];
    c.bench_function("preintegrate 1 s of 200 Hz IMU", |b| {
        b.iter(|| {
            let mut p = Preintegration::new(
                nalgebra::Vector3::zeros(),
                nalgebra::Vector3::zeros(),
                ImuNoise::default(),
                50_000_000,
            );
            for s in samples {
                p.push(s).unwrap();
            }
            std::hint::black_box(p.dt_s())
        });
    });
}

fn estimator_update(c: &mut Criterion) {
    let traj = common::flight();
    let settings = EstimatorSettings::default();
    let duration_s = 8.0;
    let run = common::simulate_imu(&traj, ImuSettings::default(), duration_s);
    let points = common::landmarks(if cfg!(debug_assertions) { 300 } else { 700 }, 3);
    let noise = common::ObservationNoise {
        pixel_sigma_px: 0.5,
        outlier_fraction: 0.01,
        max_per_frame: 150,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut est = Estimator::new(settings).unwrap();
    let frame_dt_ns = 100_000_000i64;
    let last_frame = (duration_s * 10.0) as i64 - 1;
    let mut next_imu = 0;
    let mut bench_frame = None;
    for k in 0..=last_frame {
        let t = Timestamp::from_nanos(k * frame_dt_ns);
        while next_imu < run.samples.len() && run.samples[next_imu].timestamp <= t {
            est.push_imu(run.samples[next_imu]).unwrap();
            next_imu += 1;
        }
        let truth = traj.state_at(t.as_secs_f64());
        let obs = common::observe(
            &settings.rig,
            &truth.t_w_b,
            &settings.t_b_c,
            &points,
            &noise,
            &mut rng,
        );
        if k == last_frame {
            bench_frame = Some((t, obs));
        } else {
            let _ = est.push_stereo(t, &obs).unwrap();
        }
    }
    let (t, obs) = bench_frame.unwrap();
    let keyframes = est.window_states().len();
    let landmarks = est.landmark_count();
    c.bench_function(
        &format!(
            "estimator update ({keyframes} frames, {landmarks} landmarks, {} obs)",
            obs.len()
        ),
        |b| {
            b.iter_batched(
                || est.clone(),
                |mut e| std::hint::black_box(e.push_stereo(t, &obs).unwrap().final_cost),
                BatchSize::SmallInput,
            );
        },
    );
}

/// One update in the depot world at 20 Hz stereo with the simulated tracker (120 features on
/// the world's surfaces), after 8 s of flight.
fn estimator_update_depot(c: &mut Criterion) {
    use vio_core::sim::{
        RestThenFly, SimulatedTracker, TrackerSettings, WorldFlight, simulate_imu, surface_points,
    };
    let flight = WorldFlight::depot();
    let traj = RestThenFly {
        inner: flight.trajectory,
        rest_s: 1.0,
        ramp_s: 2.0,
    };
    let settings = EstimatorSettings {
        pixel_sigma_px: 0.5,
        ..EstimatorSettings::default()
    };
    let duration_s = 8.0;
    let run = simulate_imu(&traj, ImuSettings::default(), duration_s).unwrap();
    let mut tracker = SimulatedTracker::new(
        surface_points(&flight.world, 4.0, 1),
        TrackerSettings::default(),
        2,
    );
    let mut est = Estimator::new(settings).unwrap();
    let frame_dt_ns = 50_000_000i64;
    let last_frame = (duration_s * 20.0) as i64 - 1;
    let mut next_imu = 0;
    let mut bench_frame = None;
    for k in 0..=last_frame {
        let t = Timestamp::from_nanos(k * frame_dt_ns);
        while next_imu < run.samples.len() && run.samples[next_imu].timestamp <= t {
            est.push_imu(run.samples[next_imu]).unwrap();
            next_imu += 1;
        }
        let truth = traj.state_at(t.as_secs_f64());
        let obs = tracker.observe(&flight.world, &settings.rig, &truth.t_w_b, &settings.t_b_c);
        if k == last_frame {
            bench_frame = Some((t, obs));
        } else {
            let _ = est.push_stereo(t, &obs).unwrap();
        }
    }
    let (t, obs) = bench_frame.unwrap();
    let keyframes = est.window_states().len();
    let landmarks = est.landmark_count();
    c.bench_function(
        &format!(
            "estimator update, depot ({keyframes} frames, {landmarks} landmarks, {} obs)",
            obs.len()
        ),
        |b| {
            b.iter_batched(
                || est.clone(),
                |mut e| std::hint::black_box(e.push_stereo(t, &obs).unwrap().final_cost),
                BatchSize::SmallInput,
            );
        },
    );
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = preintegration, estimator_update, estimator_update_depot
}
criterion_main!(benches);
