//! The estimator on a simulated flight: noisy IMU (with biases) and noisy stereo observations
//! of random landmarks with outliers, against the simulator's truth.

// Tests may unwrap: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

mod common;

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sensor_types::{StampedPose, Timestamp};
use sim_sensors::{ImuSettings, Trajectory};
use vio_core::eval::{Alignment, ate, rpe};
use vio_core::{Estimator, EstimatorSettings, EstimatorStatus, UnreliableReason};

struct FlightResult {
    estimate: Vec<StampedPose>,
    truth: Vec<StampedPose>,
    propagated: Vec<StampedPose>,
    distance_m: f64,
    gyro_bias_error: f64,
    accel_bias_error: f64,
    initial_accel_bias_error: f64,
    statuses: Vec<EstimatorStatus>,
    max_update_s: f64,
}

fn fly(duration_s: f64, landmark_count: usize, max_per_frame: usize, seed: u64) -> FlightResult {
    let traj = common::flight();
    let imu_settings = ImuSettings {
        seed,
        initial_gyro_bias_rad_s: Vector3::new(0.004, -0.003, 0.002),
        initial_accel_bias_m_s2: Vector3::new(0.08, -0.06, 0.05),
        ..ImuSettings::default()
    };
    let run = common::simulate_imu(&traj, imu_settings, duration_s);
    let points = common::landmarks(landmark_count, seed + 1);
    let noise = common::ObservationNoise {
        pixel_sigma_px: 0.5,
        outlier_fraction: 0.02,
        max_per_frame,
    };
    let settings = EstimatorSettings {
        pixel_sigma_px: 0.7,
        ..EstimatorSettings::default()
    };
    let mut est = Estimator::new(settings).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 2);
    let frame_ns = 100_000_000i64; // 10 Hz stereo
    let controller_ns = 16_666_667i64; // 60 Hz queries
    let mut res = FlightResult {
        estimate: vec![],
        truth: vec![],
        propagated: vec![],
        distance_m: 0.0,
        gyro_bias_error: 0.0,
        accel_bias_error: 0.0,
        initial_accel_bias_error: imu_settings.initial_accel_bias_m_s2.norm(),
        statuses: vec![],
        max_update_s: 0.0,
    };
    let mut next_imu = 0;
    let mut next_query = 0i64;
    let frames = (duration_s * 1e9) as i64 / frame_ns;
    let mut last_p: Option<Vector3<f64>> = None;
    for k in 0..=frames {
        let t = Timestamp::from_nanos(k * frame_ns);
        while next_imu < run.samples.len() && run.samples[next_imu].timestamp <= t {
            est.push_imu(run.samples[next_imu]).unwrap();
            next_imu += 1;
            // 60 Hz controller queries between frames.
            let now = run.samples[next_imu - 1].timestamp;
            while next_query * controller_ns <= now.as_nanos() {
                let q = Timestamp::from_nanos(next_query * controller_ns);
                if let Some(s) = est.state_at(q)
                    && est.status().is_trusted()
                {
                    res.propagated.push(StampedPose {
                        timestamp: q,
                        t_w_b: s.t_w_b,
                    });
                }
                next_query += 1;
            }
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
        let out = est.push_stereo(t, &obs).unwrap();
        res.statuses.push(out.status);
        res.max_update_s = res.max_update_s.max(out.update_time_s);
        if out.status.is_trusted() {
            let s = est.newest_state().unwrap();
            res.estimate.push(StampedPose {
                timestamp: t,
                t_w_b: s.t_w_b,
            });
            let idx = (t.as_nanos() / 5_000_000) as usize;
            res.gyro_bias_error = (s.gyro_bias - run.gyro_bias[idx]).norm();
            res.accel_bias_error = (s.accel_bias - run.accel_bias[idx]).norm();
        }
        let p = truth.t_w_b.translation.vector;
        if let Some(lp) = last_p {
            res.distance_m += (p - lp).norm();
        }
        last_p = Some(p);
    }
    let mut q = 0i64;
    while q * controller_ns <= (duration_s * 1e9) as i64 {
        let t = q as f64 * controller_ns as f64 * 1e-9;
        res.truth.push(StampedPose {
            timestamp: Timestamp::from_nanos(q * controller_ns),
            t_w_b: traj.state_at(t).t_w_b,
        });
        q += 1;
    }
    // Truth at the frame times too (for the association).
    for k in 0..=frames {
        let t = Timestamp::from_nanos(k * frame_ns);
        res.truth.push(StampedPose {
            timestamp: t,
            t_w_b: traj.state_at(t.as_secs_f64()).t_w_b,
        });
    }
    res.truth.sort_by_key(|p| p.timestamp);
    res.truth.dedup_by_key(|p| p.timestamp);
    res
}

#[test]
fn simulated_flight_meets_accuracy_bounds() {
    // Debug builds fly a shorter, sparser run; release flies 60 s as the issue asks.
    let (duration, lms, per_frame) = if cfg!(debug_assertions) {
        (8.0, 200, 30)
    } else {
        (60.0, 700, 120)
    };
    let r = fly(duration, lms, per_frame, 21);
    let trusted = r.statuses.iter().filter(|s| s.is_trusted()).count();
    let ate4 = ate(&r.estimate, &r.truth, Alignment::PositionYaw, 1000).unwrap();
    let ate6 = ate(&r.estimate, &r.truth, Alignment::Se3, 1000).unwrap();
    let rpe1 = rpe(&r.estimate, &r.truth, 1.0, 1000).unwrap();
    // The 60 Hz output, aligned with the keyframe-rate alignment.
    let mut worst_60hz = 0.0f64;
    let mut sq = 0.0;
    for p in &r.propagated {
        let k = r.truth.partition_point(|t| t.timestamp < p.timestamp);
        let t = r.truth[k];
        assert_eq!(t.timestamp, p.timestamp);
        let e = ((ate4.alignment * p.t_w_b).translation.vector - t.t_w_b.translation.vector).norm();
        worst_60hz = worst_60hz.max(e);
        sq += e * e;
    }
    let rmse_60hz = (sq / r.propagated.len() as f64).sqrt();
    println!(
        "{duration} s flight, {:.1} m: ATE(4-DoF) {:.4} m = {:.3} %, ATE(SE3) {:.4} m, rot {:.4} rad, RPE(1 s) {:.4} m / {:.4} rad, 60 Hz RMSE {rmse_60hz:.4} m (max {worst_60hz:.4}), bias errors gyro {:.5} rad/s accel {:.4} m/s2, trusted {trusted}/{} frames, slowest update {:.1} ms",
        r.distance_m,
        ate4.rmse_m,
        100.0 * ate4.rmse_m / r.distance_m,
        ate6.rmse_m,
        ate6.rotation_rmse_rad,
        rpe1.translation_rmse_m,
        rpe1.rotation_rmse_rad,
        r.gyro_bias_error,
        r.accel_bias_error,
        r.statuses.len(),
        r.max_update_s * 1e3,
    );
    // Everything after initialisation (0.5 s of standstill IMU) is trusted: no failure.
    let untrusted: Vec<_> = r
        .statuses
        .iter()
        .filter(|s| !matches!(s, EstimatorStatus::Initializing | EstimatorStatus::Tracking))
        .collect();
    assert!(untrusted.is_empty(), "{untrusted:?}");
    assert!(
        trusted + 6 >= r.statuses.len(),
        "{trusted} of {}",
        r.statuses.len()
    );
    // The bound is 0.5 % of the distance; measured 0.19 % (8 s) and 0.013 % (60 s).
    let (ate_fraction, rpe_m, rpe_rad) = if cfg!(debug_assertions) {
        (0.004, 0.03, 0.01)
    } else {
        (0.001, 0.015, 0.004)
    };
    assert!(
        ate4.rmse_m < ate_fraction * r.distance_m,
        "ATE {} m over {} m",
        ate4.rmse_m,
        r.distance_m
    );
    assert!(
        rpe1.translation_rmse_m < rpe_m && rpe1.rotation_rmse_rad < rpe_rad,
        "{rpe1:?}"
    );
    // The 60 Hz propagated output adds little to the drift of the optimised states.
    assert!(
        rmse_60hz < ate4.rmse_m + 0.02 && worst_60hz < ate4.max_m + 0.05,
        "60 Hz output {rmse_60hz} / {worst_60hz}"
    );
    assert!(
        r.gyro_bias_error < 0.002,
        "gyro bias error {}",
        r.gyro_bias_error
    );
    assert!(
        r.accel_bias_error < 0.5 * r.initial_accel_bias_error,
        "accel bias error {} (initially {})",
        r.accel_bias_error,
        r.initial_accel_bias_error
    );
}

#[test]
fn starved_estimator_is_flagged() {
    let traj = common::flight();
    let run = common::simulate_imu(&traj, ImuSettings::default(), 3.0);
    let settings = EstimatorSettings::default();
    let mut est = Estimator::new(settings).unwrap();
    let points = common::landmarks(200, 5);
    let noise = common::ObservationNoise {
        pixel_sigma_px: 0.5,
        outlier_fraction: 0.0,
        max_per_frame: 40,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut next = 0;
    let mut last = EstimatorStatus::Initializing;
    let mut was_trusted = false;
    for k in 0..=25 {
        let t = Timestamp::from_nanos(k * 100_000_000);
        while next < run.samples.len() && run.samples[next].timestamp <= t {
            est.push_imu(run.samples[next]).unwrap();
            next += 1;
        }
        // Features until 1.5 s, then none: the camera is blind.
        let obs = if k <= 15 {
            common::observe(
                &settings.rig,
                &traj.state_at(t.as_secs_f64()).t_w_b,
                &settings.t_b_c,
                &points,
                &noise,
                &mut rng,
            )
        } else {
            vec![]
        };
        last = est.push_stereo(t, &obs).unwrap().status;
        if k == 15 {
            was_trusted = last.is_trusted();
        }
    }
    assert!(was_trusted, "tracking before the blackout");
    assert!(
        matches!(
            last,
            EstimatorStatus::Unreliable(UnreliableReason::TooFewObservations { count: 0, .. })
        ),
        "{last:?}"
    );
}

#[test]
fn standstill_initialisation_finds_gravity_and_gyro_bias() {
    let traj = common::flight();
    let bg = Vector3::new(0.01, -0.02, 0.005);
    let run = common::simulate_imu(
        &traj,
        ImuSettings {
            initial_gyro_bias_rad_s: bg,
            seed: 3,
            ..ImuSettings::default()
        },
        1.0,
    );
    let mut est = Estimator::new(EstimatorSettings::default()).unwrap();
    // Not enough history yet: still initialising.
    for s in &run.samples[..40] {
        est.push_imu(*s).unwrap();
    }
    assert_eq!(
        est.push_stereo(Timestamp::from_nanos(195_000_000), &[])
            .unwrap()
            .status,
        EstimatorStatus::Initializing
    );
    for s in &run.samples[40..] {
        est.push_imu(*s).unwrap();
    }
    let _ = est
        .push_stereo(Timestamp::from_nanos(1_000_000_000), &[])
        .unwrap();
    let s = est.newest_state().unwrap();
    let truth = traj.state_at(1.0).t_w_b.rotation;
    // Gravity direction (roll/pitch): compare the world z axis seen in the body frame.
    let z_est = s.t_w_b.rotation.inverse() * Vector3::z();
    let z_true = truth.inverse() * Vector3::z();
    assert!(
        z_est.angle(&z_true) < 2e-3,
        "tilt error {}",
        z_est.angle(&z_true)
    );
    assert!((s.gyro_bias - bg).norm() < 1e-3, "{}", s.gyro_bias);
    assert!(est.state_at(Timestamp::from_nanos(1_000_000_000)).is_some());
    assert!(
        est.state_at(Timestamp::from_nanos(2_000_000_000)).is_none(),
        "no IMU there yet"
    );
}

#[test]
fn the_same_seed_gives_the_same_estimate() {
    // No wall-clock budget by default: the estimate depends on the data alone.
    let a = fly(3.0, 120, 25, 9);
    let b = fly(3.0, 120, 25, 9);
    assert_eq!(a.estimate.len(), b.estimate.len());
    for (p, q) in a.estimate.iter().zip(&b.estimate) {
        assert_eq!(p.timestamp, q.timestamp);
        assert_eq!(p.t_w_b.translation.vector, q.t_w_b.translation.vector);
    }
}
