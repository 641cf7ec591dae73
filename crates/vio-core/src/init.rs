//! Stereo-inertial initialisation while moving.
//!
//! Over a short window of stereo frames (about a second):
//! 1. stereo visual odometry in the first body frame `b0`: landmarks are triangulated
//!    metrically where first seen, and each frame's pose is found by robust Gauss-Newton on
//!    the stereo reprojection residuals of the landmarks seen before;
//! 2. gravity and the initial velocity in `b0` from the visual positions against the
//!    preintegrated ones, `p_k = v_0 t_k + g t_k²/2 + Δp_0k` (linear least squares, 6
//!    unknowns; the metric stereo scale makes it well posed without a scale unknown), then
//!    gravity scaled to its known magnitude and the velocity solved again.
//!
//! The result is the state of the first frame in a world whose z axis is against gravity
//! (yaw and position zero), with the velocity; the biases stay zero (over one second the
//! accelerometer bias is indistinguishable from a tilt, and the visual rotations do not pin
//! the gyroscope bias down better than its prior) and are left to the estimator, which also
//! refines gravity and velocity when the buffered frames are replayed through it.
//!
//! Accuracy of this first guess (tests below): the stereo VO with 0.5 px noise comes out about
//! 10 % short in translation (landmarks whose noisy depth came out too near dominate the
//! translation), which makes 0.01-0.02 rad of gravity direction and 0.1-0.3 m/s of velocity;
//! hence the prior `moving_init_velocity_sigma_m_s` of 0.3 m/s. After the replay the window
//! has them to 0.007-0.017 rad and 0.01-0.04 m/s (`tests/world_flights.rs`).

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3};
use sensor_types::{ImuSample, Timestamp};

use crate::estimator::StereoObservation;
use crate::factors::{StereoFactor, triangulate_stereo};
use crate::lie::so3_exp;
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
            let Some((pose, inliers)) = track(st, &map, &fr.observations, guess) else {
                log::debug!("moving initialisation: frame {k} could not be tracked");
                return None;
            };
            if inliers < min_tracked {
                log::debug!(
                    "moving initialisation: frame {k} has {inliers} inliers of {} observations ({} landmarks mapped), fewer than {min_tracked}",
                    fr.observations.len(),
                    map.len()
                );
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
    // 2. Gravity and velocity in b0. The gyroscope bias is left at zero: over one second
    // the visual rotations (errors of a few mrad) do not determine it better than its prior.
    let bg = Vector3::zeros();
    let pre0 = |t: Timestamp| {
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
    let rows: Vec<(f64, Vector3<f64>)> = frames
        .iter()
        .zip(&poses)
        .skip(1)
        .map(|(fr, pose)| {
            let pre = pre0(fr.timestamp)?;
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

#[cfg(all(test, feature = "sim"))]
#[allow(clippy::unwrap_used)] // test set-up: a failure is a test failure
mod tests {
    use super::*;
    use crate::sim::{
        ImuSettings, SimulatedTracker, TrackerSettings, Trajectory, WorldFlight, simulate_imu,
        surface_points,
    };

    /// The raw initialiser on the first second of a flight that is in motion from its start,
    /// against the simulator's truth at the first frame: (tilt error rad, velocity error m/s).
    fn initialise(flight: &WorldFlight, imu: ImuSettings, tracker: TrackerSettings) -> (f64, f64) {
        let st = EstimatorSettings {
            pixel_sigma_px: tracker.pixel_sigma_px.max(0.5),
            ..EstimatorSettings::default()
        };
        let run = simulate_imu(&flight.trajectory, imu, 1.5).unwrap();
        let mut tracker =
            SimulatedTracker::new(surface_points(&flight.world, 4.0, 11), tracker, 12);
        let frames: Vec<PendingFrame> = (0..=20)
            .map(|k| {
                let t = 0.05 * f64::from(k);
                let truth = flight.trajectory.state_at(t);
                PendingFrame {
                    timestamp: Timestamp::from_secs_f64(t),
                    observations: tracker.observe(&flight.world, &st.rig, &truth.t_w_b, &st.t_b_c),
                }
            })
            .collect();
        let s = initialise_moving(&st, &run.samples, &frames).unwrap();
        assert!(s.t_w_b.translation.vector.norm() == 0.0 && s.accel_bias.norm() == 0.0);
        let truth = flight.trajectory.state_at(0.0);
        assert!(truth.velocity_m_s.norm() > 0.5, "in motion");
        let z_est = s.t_w_b.rotation.inverse() * Vector3::z();
        let z_true = truth.t_w_b.rotation.inverse() * Vector3::z();
        let v_est = s.t_w_b.rotation.inverse() * s.velocity_w;
        let v_true = truth.t_w_b.rotation.inverse() * truth.velocity_m_s;
        (z_est.angle(&z_true), (v_est - v_true).norm())
    }

    #[test]
    fn exact_features_give_exact_gravity_and_velocity() {
        // Only the IMU noise remains (EuRoC-grade, 1 s).
        let exact = TrackerSettings {
            pixel_sigma_px: 0.0,
            outlier_fraction: 0.0,
            ..TrackerSettings::default()
        };
        for flight in WorldFlight::all() {
            let (tilt, dv) = initialise(&flight, ImuSettings::default(), exact);
            assert!(tilt < 0.002, "{}: tilt {tilt}", flight.name);
            assert!(dv < 0.01, "{}: velocity {dv}", flight.name);
        }
    }

    #[test]
    fn noisy_features_give_a_first_guess_within_its_prior() {
        let st = EstimatorSettings::default();
        for flight in WorldFlight::all() {
            let imu = ImuSettings {
                initial_gyro_bias_rad_s: nalgebra::Vector3::new(0.004, -0.003, 0.002),
                initial_accel_bias_m_s2: nalgebra::Vector3::new(0.08, -0.06, 0.05),
                seed: 5,
                ..ImuSettings::default()
            };
            let (tilt, dv) = initialise(&flight, imu, TrackerSettings::default());
            assert!(
                tilt < 1.5 * st.init_tilt_sigma_rad,
                "{}: tilt {tilt}",
                flight.name
            );
            assert!(
                dv < 1.5 * st.moving_init_velocity_sigma_m_s,
                "{}: velocity {dv}",
                flight.name
            );
        }
    }

    #[test]
    fn too_few_landmarks_give_no_initialisation() {
        let st = EstimatorSettings::default();
        let flight = WorldFlight::forest();
        let run = simulate_imu(&flight.trajectory, ImuSettings::default(), 1.5).unwrap();
        let frames: Vec<PendingFrame> = (0..=20)
            .map(|k| PendingFrame {
                timestamp: Timestamp::from_secs_f64(0.05 * f64::from(k)),
                observations: Vec::new(),
            })
            .collect();
        assert!(initialise_moving(&st, &run.samples, &frames).is_none());
    }
}
