//! Preintegration and IMU propagation on the real EuRoC V1_01 IMU stream against its ground
//! truth (vicon2gt state with biases). Skips with a message when the excerpt is missing, and
//! fails then if `CI=true`.

// Tests may unwrap: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use sensor_types::GroundTruthState;
use vio_core::{Estimator, EstimatorSettings, NavState, Preintegration};

mod euroc_data;
use euroc_data::dataset;

/// The state of a 17-column ground-truth row (V1_01's has velocity and biases).
fn nav(g: &GroundTruthState) -> NavState {
    NavState {
        timestamp: g.timestamp,
        t_w_b: g.t_w_b,
        velocity_w: g.velocity_m_s.expect("V1_01's ground truth has velocities"),
        gyro_bias: g.gyro_bias_rad_s.expect("and biases"),
        accel_bias: g.accel_bias_m_s2.expect("and biases"),
    }
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn half_second_windows_match_ground_truth() {
    let Some(ds) = dataset() else { return };
    let noise = ds.imu_calibration.map(|c| c.noise).unwrap_or_default();
    let gt = &ds.ground_truth;
    assert!(
        gt.len() > 2000 && ds.imu.len() > 20_000,
        "the full 145 s stream"
    );
    let (mut pos, mut rot, mut nees) = (Vec::new(), Vec::new(), Vec::new());
    // Non-overlapping 0.5 s windows (10 ground-truth rows at 20 Hz).
    let mut i = 0;
    while i + 10 < gt.len() {
        let (a, b) = (&gt[i], &gt[i + 10]);
        i += 10;
        let Ok(pre) = Preintegration::between(
            &ds.imu,
            a.timestamp,
            b.timestamp,
            nav(a).gyro_bias,
            nav(a).accel_bias,
            noise,
            20_000_000,
        ) else {
            continue;
        };
        let pred = pre.predict(&nav(a), 9.81);
        let e_p = pred.t_w_b.translation.vector - b.t_w_b.translation.vector;
        pos.push(e_p.norm());
        rot.push(pred.t_w_b.rotation.angle_to(&b.t_w_b.rotation));
        // Position NEES in the start body frame (noise-only covariance: ignores the ground
        // truth's own error).
        let cov_p = pre.covariance().fixed_view::<3, 3>(6, 6).into_owned();
        let e_b = a.t_w_b.rotation.inverse() * e_p;
        if let Some(inv) = cov_p.try_inverse() {
            nees.push((e_b.transpose() * inv * e_b)[(0, 0)]);
        }
    }
    let n = pos.len();
    let (p50, p95) = (percentile(&mut pos, 0.5), percentile(&mut pos, 0.95));
    let (r50, r95) = (percentile(&mut rot, 0.5), percentile(&mut rot, 0.95));
    let nees50 = percentile(&mut nees, 0.5);
    println!(
        "EuRoC V1_01, {n} windows of 0.5 s: position error median {p50:.4} m, p95 {p95:.4} m; rotation error median {r50:.5} rad, p95 {r95:.5} rad; median position NEES {nees50:.2}"
    );
    assert!(n > 250, "{n} windows");
    assert!(p50 < 0.012 && p95 < 0.02, "position {p50} {p95}");
    assert!(r50 < 0.002 && r95 < 0.004, "rotation {r50} {r95}");
}

#[test]
fn propagation_over_the_excerpt() {
    let Some(ds) = dataset() else { return };
    let noise = ds.imu_calibration.map(|c| c.noise).unwrap_or_default();
    let gt = &ds.ground_truth;
    let mut est = Estimator::new(EstimatorSettings {
        imu_noise: noise,
        ..EstimatorSettings::default()
    })
    .unwrap();
    let start = gt[0];
    est.initialize(nav(&start));
    let end = start.timestamp + sensor_types::Timestamp::from_secs_f64(4.75);
    let mut worst = (0.0f64, 0.0f64);
    let mut k = 1;
    for s in ds.imu.iter().filter(|s| {
        s.timestamp >= start.timestamp - sensor_types::Timestamp::from_nanos(5_000_000)
            && s.timestamp <= end + sensor_types::Timestamp::from_nanos(5_000_000)
    }) {
        est.push_imu(*s).unwrap();
        while k < gt.len() && gt[k].timestamp <= s.timestamp {
            let p = est.state_at(gt[k].timestamp).unwrap();
            let e = (p.t_w_b.translation.vector - gt[k].t_w_b.translation.vector).norm();
            let r = p.t_w_b.rotation.angle_to(&gt[k].t_w_b.rotation);
            if gt[k].timestamp <= end {
                worst = (worst.0.max(e), worst.1.max(r));
            }
            k += 1;
        }
    }
    println!(
        "EuRoC V1_01 IMU-only propagation over 4.75 s from the true state: worst position error {:.3} m, rotation {:.4} rad",
        worst.0, worst.1
    );
    assert!(k > 90, "ground truth rows checked: {k}");
    // IMU-only dead reckoning: the error grows with t^2 (measured 0.67 m, 0.005 rad).
    assert!(worst.0 < 1.0 && worst.1 < 0.01, "{worst:?}");
}
