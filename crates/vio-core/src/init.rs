//! Stereo-inertial initialisation while moving.
//!
//! Over a short window of stereo frames (about a second):
//! 1. stereo visual odometry in the first body frame `b0`: landmarks are triangulated
//!    metrically where first seen, and each frame's pose is found by robust Gauss-Newton on
//!    the stereo reprojection residuals of the landmarks seen before;
//! 2. the gyroscope bias from the visual rotations against the preintegrated ones
//!    (`Log(ΔR_0k^T R_0k) ≈ J_bg δb_g`, linear least squares);
//! 3. gravity and the initial velocity in `b0` from the visual positions against the
//!    preintegrated ones, `p_k = v_0 t_k + g t_k²/2 + Δp_0k` (linear least squares, 6
//!    unknowns; the metric stereo scale makes it well posed without a scale unknown), then
//!    gravity scaled to its known magnitude and the velocity solved again.
//!
//! The result is the state of the first frame in a world whose z axis is against gravity
//! (yaw and position zero), with the velocity and gyroscope bias; the accelerometer bias
//! stays zero (over one second it is indistinguishable from a tilt) and is left to the
//! estimator.

use std::collections::BTreeMap;

use nalgebra::{
    Isometry3, Matrix3, Point3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3,
};
use sensor_types::{ImuSample, Timestamp};

use crate::estimator::StereoObservation;
use crate::factors::{StereoFactor, triangulate_stereo};
use crate::lie::{so3_exp, so3_log};
use crate::preintegration::Preintegration;
use crate::settings::EstimatorSettings;
use crate::state::NavState;

/// A frame waiting for the initialisation.
#[derive(Clone, Debug)]
pub(crate) struct PendingFrame {
    pub(crate) timestamp: Timestamp,
    pub(crate) observations: Vec<StereoObservation>,
}

/// Body pose of one frame in `b0` by robust Gauss-Newton on the landmarks `map` (in `b0`).
fn track(
    st: &EstimatorSettings,
    map: &BTreeMap<u64, Point3<f64>>,
    obs: &[StereoObservation],
    guess: Isometry3<f64>,
) -> Option<(Isometry3<f64>, usize)> {
    let mut pose = guess;
    let mut inliers = 0;
    for _ in 0..10 {
        let mut h = SMatrix::<f64, 6, 6>::zeros();
        let mut g = SVector::<f64, 6>::zeros();
        inliers = 0;
        for o in obs {
            let Some(p) = map.get(&o.landmark_id) else {
                continue;
            };
            let f = StereoFactor {
                left_px: o.left_px,
                right_px: o.right_px,
            };
            let Some(r) = f.evaluate(&st.rig, &st.t_b_c, &pose, p, 0.05) else {
                continue;
            };
            let s = r.residual.norm() / st.pixel_sigma_px;
            if s < st.outlier_gate_sigma {
                inliers += 1;
            }
            let w = st.robust_loss.weight(s) / st.pixel_sigma_px.powi(2);
            h += r.jacobian_pose.transpose() * r.jacobian_pose * w;
            g += r.jacobian_pose.transpose() * r.residual * w;
        }
        let dx = (h + SMatrix::<f64, 6, 6>::identity() * 1e-9)
            .cholesky()?
            .solve(&(-g));
        let rot = pose.rotation
            * UnitQuaternion::from_rotation_matrix(&so3_exp(&dx.fixed_rows::<3>(0).into_owned()));
        let t = pose.translation.vector + dx.fixed_rows::<3>(3);
        pose = Isometry3::from_parts(Translation3::from(t), rot);
        if dx.norm() < 1e-8 {
            break;
        }
    }
    Some((pose, inliers))
}

/// The initial state at `frames[0]`, or `None` when the window does not support one (too
/// few tracked landmarks, IMU not covering the window, implausible gravity).
pub(crate) fn initialise_moving(
    st: &EstimatorSettings,
    imu: &[ImuSample],
    frames: &[PendingFrame],
) -> Option<NavState> {
    let first = frames.first()?;
    let t0 = first.timestamp;
    let min_tracked = st.min_observations.max(6);
    // 1. Visual odometry in b0.
    let mut map: BTreeMap<u64, Point3<f64>> = BTreeMap::new();
    let mut poses: Vec<Isometry3<f64>> = Vec::with_capacity(frames.len());
    for (k, fr) in frames.iter().enumerate() {
        let pose = if k == 0 {
            Isometry3::identity()
        } else {
            // Constant-velocity guess, rotation from the gyro.
            let prev = poses[k - 1];
            let pre = Preintegration::between(
                imu,
                frames[k - 1].timestamp,
                fr.timestamp,
                Vector3::zeros(),
                Vector3::zeros(),
                st.imu_noise,
                st.max_imu_gap_ns,
            )
            .ok()?;
            let step = if k >= 2 {
                prev.translation.vector - poses[k - 2].translation.vector
            } else {
                Vector3::zeros()
            };
            let guess = Isometry3::from_parts(
                Translation3::from(prev.translation.vector + step),
                prev.rotation * UnitQuaternion::from_rotation_matrix(&pre.delta_rotation()),
            );
            let (pose, inliers) = track(st, &map, &fr.observations, guess)?;
            if inliers < min_tracked {
                return None;
            }
            pose
        };
        let t_w_c = pose * st.t_b_c;
        for o in &fr.observations {
            if map.contains_key(&o.landmark_id) {
                continue;
            }
            if let Some(p_c) = triangulate_stereo(
                &st.rig,
                &o.left_px,
                &o.right_px,
                st.min_depth_m,
                st.max_depth_m,
            ) {
                map.insert(o.landmark_id, t_w_c * p_c);
            }
        }
        poses.push(pose);
    }
    if poses.len() < 3 {
        return None;
    }
    // 2. Gyroscope bias.
    let pre0 = |bg: Vector3<f64>, t: Timestamp| {
        Preintegration::between(
            imu,
            t0,
            t,
            bg,
            Vector3::zeros(),
            st.imu_noise,
            st.max_imu_gap_ns,
        )
        .ok()
    };
    let mut jtj = Matrix3::zeros();
    let mut jte = Vector3::zeros();
    for (fr, pose) in frames.iter().zip(&poses).skip(1) {
        let pre = pre0(Vector3::zeros(), fr.timestamp)?;
        let [j_r, ..] = pre.bias_jacobians();
        let e = so3_log(&(pre.delta_rotation().inverse() * pose.rotation.to_rotation_matrix()));
        jtj += j_r.transpose() * j_r;
        jte += j_r.transpose() * e;
    }
    let bg = (jtj + Matrix3::identity() * 1e-9).try_inverse()? * jte;
    if !bg.iter().all(|x| x.is_finite()) || bg.norm() > st.max_gyro_bias_rad_s {
        return None;
    }
    // 3. Gravity and velocity in b0.
    let rows: Vec<(f64, Vector3<f64>)> = frames
        .iter()
        .zip(&poses)
        .skip(1)
        .map(|(fr, pose)| {
            let pre = pre0(bg, fr.timestamp)?;
            Some((pre.dt_s(), pose.translation.vector - pre.delta_position()))
        })
        .collect::<Option<_>>()?;
    let mut a = SMatrix::<f64, 6, 6>::zeros();
    let mut b = SVector::<f64, 6>::zeros();
    for (t, y) in &rows {
        // y = v0 t + g t²/2 (per axis): design row [t I, t²/2 I].
        let c = [*t, 0.5 * t * t];
        for i in 0..2 {
            for j in 0..2 {
                for q in 0..3 {
                    a[(3 * i + q, 3 * j + q)] += c[i] * c[j];
                }
            }
            for q in 0..3 {
                b[3 * i + q] += c[i] * y[q];
            }
        }
    }
    let x = a.cholesky()?.solve(&b);
    let g_b0 = Vector3::new(x[3], x[4], x[5]);
    let g = st.gravity_m_s2;
    if !(g_b0.norm() > 0.85 * g && g_b0.norm() < 1.15 * g) {
        log::debug!(
            "moving initialisation: implausible gravity {:.3}",
            g_b0.norm()
        );
        return None;
    }
    let g_b0 = g_b0.normalize() * g;
    let (mut tt, mut ty) = (0.0, Vector3::zeros());
    for (t, y) in &rows {
        tt += t * t;
        ty += (y - g_b0 * (0.5 * t * t)) * *t;
    }
    if tt <= 0.0 {
        return None;
    }
    let v_b0 = ty / tt;
    // World: z against gravity, yaw and position zero.
    let r_w_b0 = UnitQuaternion::rotation_between(&g_b0, &-Vector3::z())?;
    let state = NavState {
        timestamp: t0,
        t_w_b: Isometry3::from_parts(Translation3::identity(), r_w_b0),
        velocity_w: r_w_b0 * v_b0,
        gyro_bias: bg,
        accel_bias: Vector3::zeros(),
    };
    log::info!(
        "initialised while moving at {t0} ns over {} frames ({:.2} m/s)",
        frames.len(),
        v_b0.norm()
    );
    state.is_finite().then_some(state)
}
