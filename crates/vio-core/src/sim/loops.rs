//! Loop-closure flights: the stereo-inertial odometry on rendered stereo images along a
//! built-in [`WorldFlight`] with a [`LoopCloser`] beside it, every accepted closure checked
//! against the simulator's truth (issue 25's drift and false-closure checks).

use nalgebra::Isometry3;
use sensor_types::{PinholeCamera, StampedPose, Timestamp};
use sim_sensors::{
    ImuSettings, ImuSimulator, StereoCamera, StereoSettings, Trajectory, forward_camera_t_b_c,
};

use super::{RestThenFly, WorldFlight};
use crate::eval::{Alignment, ate};
use crate::slam::{LoopCloser, LoopClosure, SlamSettings};
use crate::{VioError, VioSettings, VisualInertialOdometry};

/// Settings of [`fly_loops`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopFlightSettings {
    /// Flight time after the 1 s rest and 1 s ramp, s.
    pub duration_s: f64,
    /// The IMU's white-noise densities (gyroscope and accelerometer) as a multiple of
    /// EuRoC's.
    pub imu_noise_scale: f64,
    /// The IMU's bias random walks as a multiple of EuRoC's. Kept lower than the densities:
    /// at 20x EuRoC's the simulated accelerometer bias walks past 1.5 m/s² within 3 minutes,
    /// which the estimator rightly refuses as implausible (`BiasOutOfRange`).
    pub imu_bias_walk_scale: f64,
    /// Stereo frames per second.
    pub camera_rate_hz: f64,
    /// Seed of the image noise and the IMU.
    pub seed: u64,
    /// The loop closer.
    pub slam: SlamSettings,
}

impl Default for LoopFlightSettings {
    fn default() -> Self {
        Self {
            duration_s: 180.0,
            imu_noise_scale: 30.0,
            imu_bias_walk_scale: 10.0,
            camera_rate_hz: 20.0,
            seed: 1,
            slam: SlamSettings::default(),
        }
    }
}

/// An accepted closure and its error against the truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CheckedClosure {
    /// The closure.
    pub closure: LoopClosure,
    /// `|t|` of `T_true⁻¹ T_closure` for the relative pose, m.
    pub error_m: f64,
    /// Its rotation angle, rad.
    pub error_rad: f64,
    /// The true distance between the two keyframes, m.
    pub true_distance_m: f64,
}

impl CheckedClosure {
    /// False by issue 25's bound: relative pose off by 0.1 m or 2° or more.
    #[must_use]
    pub fn is_false(&self) -> bool {
        self.error_m >= 0.1 || self.error_rad >= 2f64.to_radians()
    }
}

/// A keyframe's true, odometry and loop-corrected body poses.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyframePoses {
    /// Its time.
    pub timestamp: Timestamp,
    /// The simulator's pose, world frame.
    pub truth: Isometry3<f64>,
    /// The odometry's, odometry frame.
    pub odometry: Isometry3<f64>,
    /// The loop-corrected one (after the flight's last optimisation), world frame.
    pub global: Isometry3<f64>,
}

/// What [`fly_loops`] measured.
#[derive(Clone, Debug, PartialEq)]
pub struct LoopFlightReport {
    /// The world.
    pub world: &'static str,
    /// Stereo frames processed.
    pub frames: usize,
    /// Keyframes.
    pub keyframes: usize,
    /// Revisits: keyframes with an earlier keyframe (older than the closer's exclusion window)
    /// within 0.5 m and 20° in the truth: where a closure could be.
    pub revisits: usize,
    /// Accepted closures with their errors.
    pub closures: Vec<CheckedClosure>,
    /// Distance flown, m.
    pub distance_m: f64,
    /// ATE RMSE of the odometry's keyframe poses (position and yaw aligned), m.
    pub odometry_ate_m: f64,
    /// Largest aligned odometry position error at a keyframe, m.
    pub odometry_max_m: f64,
    /// ATE RMSE of the loop-corrected keyframe poses (same alignment), m.
    pub global_ate_m: f64,
    /// Keyframe poses.
    pub trajectory: Vec<KeyframePoses>,
    /// Wall time of keyframe additions (description, query, verification), s, sorted.
    pub keyframe_times_s: Vec<f64>,
    /// Wall time of the pose-graph optimisations, s, sorted.
    pub optimize_times_s: Vec<f64>,
}

impl LoopFlightReport {
    /// Closures whose relative pose is off by 0.1 m or 2° or more.
    #[must_use]
    pub fn false_closures(&self) -> usize {
        self.closures.iter().filter(|c| c.is_false()).count()
    }
}

/// Flies `flight` (after a 1 s rest for the standstill initialisation and a 1 s ramp) with
/// rendered stereo at `camera_rate_hz`, the IMU at 200 Hz with its noise densities and bias
/// random walks scaled from EuRoC's, the odometry on the images and a [`LoopCloser`] fed its keyframes
/// (optimised after each closure, inline: this runner measures, it does not fly).
///
/// # Errors
/// Invalid settings.
pub fn fly_loops(
    flight: &WorldFlight,
    s: &LoopFlightSettings,
) -> Result<LoopFlightReport, VioError> {
    let traj = RestThenFly {
        inner: flight.trajectory,
        rest_s: 1.0,
        ramp_s: 1.0,
    };
    let t_b_c = forward_camera_t_b_c(0.1);
    let mut stereo = StereoCamera::new(
        PinholeCamera::d455_like(),
        StereoSettings {
            seed: s.seed,
            ..StereoSettings::default()
        },
    )
    .map_err(|_| VioError::InvalidSetting {
        name: "stereo camera",
        value: f64::NAN,
        reason: "the stereo camera rejected its settings",
    })?;
    let mut noise = ImuSettings::default().noise;
    noise.gyro_noise_density *= s.imu_noise_scale;
    noise.gyro_random_walk *= s.imu_bias_walk_scale;
    noise.accel_noise_density *= s.imu_noise_scale;
    noise.accel_random_walk *= s.imu_bias_walk_scale;
    let imu_settings = ImuSettings {
        seed: s.seed.wrapping_add(1),
        noise,
        ..ImuSettings::default()
    };
    let mut imu = ImuSimulator::new(imu_settings).map_err(|_| VioError::InvalidSetting {
        name: "imu_noise_scale",
        value: s.imu_noise_scale,
        reason: "the IMU simulator rejected the scaled noise",
    })?;
    let mut settings = VioSettings::default();
    settings.estimator.rig = *stereo.rig();
    settings.estimator.t_b_c = t_b_c;
    settings.estimator.imu_noise = noise;
    let mut vio = VisualInertialOdometry::new(settings)?;
    let mut closer = LoopCloser::new(*stereo.rig(), t_b_c, s.slam);
    let imu_hz = imu_settings.rate_hz;
    let cam_every = (imu_hz / s.camera_rate_hz).round().max(1.0) as usize;
    let n = ((s.duration_s + 2.0) * imu_hz) as usize;
    let mut report = LoopFlightReport {
        world: flight.name,
        frames: 0,
        keyframes: 0,
        revisits: 0,
        closures: Vec::new(),
        distance_m: 0.0,
        odometry_ate_m: f64::NAN,
        odometry_max_m: f64::NAN,
        global_ate_m: f64::NAN,
        trajectory: Vec::new(),
        keyframe_times_s: Vec::new(),
        optimize_times_s: Vec::new(),
    };
    let mut truths: Vec<Isometry3<f64>> = Vec::new();
    let mut last_p: Option<nalgebra::Vector3<f64>> = None;
    for k in 0..=n {
        let t_s = k as f64 / imu_hz;
        let t = Timestamp::from_secs_f64(t_s);
        let x = traj.state_at(t_s);
        vio.push_imu(imu.sample(&x, t))?;
        if k % cam_every != 0 {
            continue;
        }
        let p = x.t_w_b.translation.vector;
        if let Some(q) = last_p {
            report.distance_m += (p - q).norm();
        }
        last_p = Some(p);
        let frame = stereo.render(&flight.world, &(x.t_w_b * t_b_c));
        let out = vio.push_stereo_images(t, &frame.left, &frame.right);
        report.frames += 1;
        let Some(features) = out.frontend.as_ref().filter(|_| out.is_trusted()) else {
            continue;
        };
        let Some(state) = vio.state_at(t) else {
            continue;
        };
        if !closer.wants_keyframe(&state.t_w_b) {
            continue;
        }
        let started = std::time::Instant::now();
        let Some(added) = closer.add_keyframe(t, state.t_w_b, &frame.left, &features.features)
        else {
            continue;
        };
        report
            .keyframe_times_s
            .push(started.elapsed().as_secs_f64());
        truths.push(x.t_w_b);
        if let Some(c) = added.closure {
            let truth = truths[c.matched].inverse() * truths[c.query];
            let e = truth.inverse() * c.t_matched_query;
            report.closures.push(CheckedClosure {
                closure: c,
                error_m: e.translation.vector.norm(),
                error_rad: e.rotation.angle(),
                true_distance_m: truth.translation.vector.norm(),
            });
            let started = std::time::Instant::now();
            closer.optimize();
            report
                .optimize_times_s
                .push(started.elapsed().as_secs_f64());
        }
    }
    closer.optimize();
    let odometry = closer.odometry_keyframes();
    let global = closer.global_keyframes();
    report.keyframes = odometry.len();
    let exclude_s = s.slam.exclude_recent_s;
    for (ti, pi) in odometry.iter().zip(&truths) {
        let revisit = odometry.iter().zip(&truths).any(|((tj, _), pj)| {
            let d = pj.inverse() * pi;
            tj.as_secs_f64() < ti.0.as_secs_f64() - exclude_s
                && d.translation.vector.norm() < 0.5
                && d.rotation.angle() < 20f64.to_radians()
        });
        report.revisits += usize::from(revisit);
    }
    let stamped = |v: &[(Timestamp, Isometry3<f64>)]| -> Vec<StampedPose> {
        v.iter()
            .map(|(t, p)| StampedPose {
                timestamp: *t,
                t_w_b: *p,
            })
            .collect()
    };
    let truth_stamped: Vec<StampedPose> = odometry
        .iter()
        .zip(&truths)
        .map(|((t, _), p)| StampedPose {
            timestamp: *t,
            t_w_b: *p,
        })
        .collect();
    if let Ok(a) = ate(
        &stamped(&odometry),
        &truth_stamped,
        Alignment::PositionYaw,
        1,
    ) {
        report.odometry_ate_m = a.rmse_m;
        report.odometry_max_m = a.max_m;
    }
    if let Ok(a) = ate(&stamped(&global), &truth_stamped, Alignment::PositionYaw, 1) {
        report.global_ate_m = a.rmse_m;
    }
    report.trajectory = odometry
        .iter()
        .zip(&global)
        .zip(&truths)
        .map(|(((t, o), (_, g)), tr)| KeyframePoses {
            timestamp: *t,
            truth: *tr,
            odometry: *o,
            global: *g,
        })
        .collect();
    report.keyframe_times_s.sort_by(f64::total_cmp);
    report.optimize_times_s.sort_by(f64::total_cmp);
    Ok(report)
}
