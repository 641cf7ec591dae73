//! Estimator settings.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use sensor_types::{ImuNoise, PinholeCamera, StereoRig};

use crate::error::VioError;
use crate::factors::RobustLoss;

/// Settings of the [`crate::Estimator`]; validated by [`crate::Estimator::new`].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct EstimatorSettings {
    /// Stereo rig (intrinsics of both cameras and `t_l_r`).
    pub rig: StereoRig,
    /// Pose of the left camera in the body (IMU) frame.
    pub t_b_c: Isometry3<f64>,
    /// IMU noise densities and bias random walks.
    pub imu_noise: ImuNoise,
    /// Gravity magnitude, m/s^2 (world gravity `(0, 0, -g)`).
    pub gravity_m_s2: f64,
    /// Largest accepted time between consecutive IMU samples, ns.
    pub max_imu_gap_ns: i64,
    /// Standard deviation of a pixel measurement, px.
    pub pixel_sigma_px: f64,
    /// Robust loss on the whitened stereo residual.
    pub robust_loss: RobustLoss,
    /// Observations whose whitened 4-D residual exceeds this (standard deviations) after an
    /// update are removed as outliers.
    pub outlier_gate_sigma: f64,
    /// Keyframes in the sliding window (the newest non-keyframe frame comes on top).
    pub max_keyframes: usize,
    /// Most Levenberg-Marquardt iterations per update.
    pub max_iterations: usize,
    /// Optional wall-clock budget of one update's optimisation, s (checked between
    /// iterations), as OKVIS2 bounds its real-time optimisation. `None` (the default) bounds
    /// the work by `max_iterations` alone, so that the same data always gives the same
    /// estimate; a wall-clock budget makes results depend on the machine's speed.
    pub max_update_time_s: Option<f64>,
    /// A frame becomes a keyframe at the latest this long after the previous keyframe, s.
    pub keyframe_max_interval_s: f64,
    /// ... or when it moved this far from the previous keyframe, m.
    pub keyframe_min_translation_m: f64,
    /// ... or rotated this much, rad.
    pub keyframe_min_rotation_rad: f64,
    /// ... or when fewer than this fraction of its landmarks are seen by the previous keyframe.
    pub keyframe_covisibility_ratio: f64,
    /// Landmarks triangulated closer or further than these are ignored, m.
    pub min_depth_m: f64,
    /// See `min_depth_m`.
    pub max_depth_m: f64,
    /// Fewer observations than this in a frame make the estimate untrusted.
    pub min_observations: usize,
    /// A velocity standard deviation above this makes the estimate untrusted, m/s. (Velocity,
    /// not position: the absolute position and yaw are unobservable in VIO and their marginal
    /// variance grows with the distance flown even when the estimate is good.)
    pub max_velocity_std_m_s: f64,
    /// Bias magnitudes above these make the estimate untrusted.
    pub max_gyro_bias_rad_s: f64,
    /// See `max_gyro_bias_rad_s`, m/s^2.
    pub max_accel_bias_m_s2: f64,
    /// After an update, a newest IMU interval whose motion residual has a chi-square (9
    /// degrees of freedom, see [`crate::factors::ImuFactor::motion_chi2`]) above this disagrees with
    /// the images beyond noise: the accelerometer bias is released over it (it may jump, the
    /// images decide it) and the window optimised again, and that frame is not trusted.
    /// `f64::INFINITY` never releases it.
    pub imu_consistency_gate: f64,
    /// IMU history needed to initialise from standstill, s.
    pub standstill_duration_s: f64,
    /// Largest accelerometer standard deviation accepted as standstill, m/s^2.
    pub standstill_max_accel_std_m_s2: f64,
    /// Largest gyroscope standard deviation accepted as standstill, rad/s.
    pub standstill_max_gyro_std_rad_s: f64,
    /// Largest median image motion of the tracked landmarks over the standstill window
    /// accepted as standstill, px (the IMU cannot tell a constant velocity from rest).
    pub standstill_max_pixel_motion_px: f64,
    /// Span of the stereo frames used to initialise while moving (when no standstill is
    /// found), s.
    pub moving_init_duration_s: f64,
    /// Prior standard deviation of the velocity found by the initialisation while moving, m/s.
    pub moving_init_velocity_sigma_m_s: f64,
    /// Prior standard deviation of roll and pitch at initialisation, rad.
    pub init_tilt_sigma_rad: f64,
    /// Prior standard deviation of the initial velocity, m/s.
    pub init_velocity_sigma_m_s: f64,
    /// Prior standard deviation of the initial gyroscope bias, rad/s.
    pub init_gyro_bias_sigma_rad_s: f64,
    /// Prior standard deviation of the initial accelerometer bias, m/s^2.
    pub init_accel_bias_sigma_m_s2: f64,
}

impl Default for EstimatorSettings {
    /// A D455-like rectified stereo pair (95 mm baseline) looking forward along body +x,
    /// EuRoC-like IMU noise, an 8-keyframe window.
    fn default() -> Self {
        let r = Matrix3::from_columns(&[-Vector3::y(), -Vector3::z(), Vector3::x()]);
        Self {
            rig: StereoRig::rectified(PinholeCamera::d455_like(), 0.095),
            t_b_c: Isometry3::from_parts(
                Translation3::new(0.1, 0.0, 0.0),
                UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
            ),
            imu_noise: ImuNoise::default(),
            gravity_m_s2: 9.81,
            max_imu_gap_ns: 50_000_000,
            pixel_sigma_px: 1.0,
            robust_loss: RobustLoss::Cauchy(3.0),
            outlier_gate_sigma: 6.0,
            max_keyframes: 8,
            max_iterations: 6,
            max_update_time_s: None,
            keyframe_max_interval_s: 0.5,
            keyframe_min_translation_m: 0.3,
            keyframe_min_rotation_rad: 0.25,
            keyframe_covisibility_ratio: 0.6,
            min_depth_m: 0.2,
            max_depth_m: 30.0,
            min_observations: 10,
            max_velocity_std_m_s: 0.5,
            max_gyro_bias_rad_s: 0.2,
            max_accel_bias_m_s2: 1.5,
            imu_consistency_gate: 10.0,
            standstill_duration_s: 0.5,
            standstill_max_accel_std_m_s2: 0.3,
            standstill_max_gyro_std_rad_s: 0.05,
            standstill_max_pixel_motion_px: 2.0,
            moving_init_duration_s: 1.0,
            moving_init_velocity_sigma_m_s: 0.3,
            init_tilt_sigma_rad: 0.02,
            init_velocity_sigma_m_s: 0.02,
            init_gyro_bias_sigma_rad_s: 0.005,
            init_accel_bias_sigma_m_s2: 0.1,
        }
    }
}

fn positive(name: &'static str, value: f64) -> Result<(), VioError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(VioError::InvalidSetting {
            name,
            value,
            reason: "must be finite and > 0",
        })
    }
}

impl EstimatorSettings {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), VioError> {
        if let Some(budget) = self.max_update_time_s {
            positive("max_update_time_s", budget)?;
        }
        if self.imu_consistency_gate.is_nan() || self.imu_consistency_gate <= 0.0 {
            return Err(VioError::InvalidSetting {
                name: "imu_consistency_gate",
                value: self.imu_consistency_gate,
                reason: "must be > 0 (infinite: never released)",
            });
        }
        for (name, v) in [
            ("gravity_m_s2", self.gravity_m_s2),
            ("pixel_sigma_px", self.pixel_sigma_px),
            ("outlier_gate_sigma", self.outlier_gate_sigma),
            ("keyframe_max_interval_s", self.keyframe_max_interval_s),
            (
                "keyframe_min_translation_m",
                self.keyframe_min_translation_m,
            ),
            ("keyframe_min_rotation_rad", self.keyframe_min_rotation_rad),
            ("min_depth_m", self.min_depth_m),
            ("max_velocity_std_m_s", self.max_velocity_std_m_s),
            ("max_gyro_bias_rad_s", self.max_gyro_bias_rad_s),
            ("max_accel_bias_m_s2", self.max_accel_bias_m_s2),
            ("standstill_duration_s", self.standstill_duration_s),
            (
                "standstill_max_accel_std_m_s2",
                self.standstill_max_accel_std_m_s2,
            ),
            (
                "standstill_max_gyro_std_rad_s",
                self.standstill_max_gyro_std_rad_s,
            ),
            ("moving_init_duration_s", self.moving_init_duration_s),
            (
                "standstill_max_pixel_motion_px",
                self.standstill_max_pixel_motion_px,
            ),
            (
                "moving_init_velocity_sigma_m_s",
                self.moving_init_velocity_sigma_m_s,
            ),
            ("init_tilt_sigma_rad", self.init_tilt_sigma_rad),
            ("init_velocity_sigma_m_s", self.init_velocity_sigma_m_s),
            (
                "init_gyro_bias_sigma_rad_s",
                self.init_gyro_bias_sigma_rad_s,
            ),
            (
                "init_accel_bias_sigma_m_s2",
                self.init_accel_bias_sigma_m_s2,
            ),
            ("max_imu_gap_ns", self.max_imu_gap_ns as f64),
            (
                "imu_noise.gyro_noise_density",
                self.imu_noise.gyro_noise_density,
            ),
            (
                "imu_noise.accel_noise_density",
                self.imu_noise.accel_noise_density,
            ),
        ] {
            positive(name, v)?;
        }
        for (name, v) in [
            (
                "imu_noise.gyro_random_walk",
                self.imu_noise.gyro_random_walk,
            ),
            (
                "imu_noise.accel_random_walk",
                self.imu_noise.accel_random_walk,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(VioError::InvalidSetting {
                    name,
                    value: v,
                    reason: "must be finite and >= 0",
                });
            }
        }
        if self.max_depth_m.is_nan() || self.max_depth_m <= self.min_depth_m {
            return Err(VioError::InvalidSetting {
                name: "max_depth_m",
                value: self.max_depth_m,
                reason: "must exceed min_depth_m",
            });
        }
        if !(0.0..=1.0).contains(&self.keyframe_covisibility_ratio) {
            return Err(VioError::InvalidSetting {
                name: "keyframe_covisibility_ratio",
                value: self.keyframe_covisibility_ratio,
                reason: "must be in [0, 1]",
            });
        }
        if self.max_keyframes < 2 {
            return Err(VioError::InvalidSetting {
                name: "max_keyframes",
                value: self.max_keyframes as f64,
                reason: "must be >= 2",
            });
        }
        if self.max_iterations == 0 {
            return Err(VioError::InvalidSetting {
                name: "max_iterations",
                value: 0.0,
                reason: "must be >= 1",
            });
        }
        match self.robust_loss {
            RobustLoss::Huber(k) | RobustLoss::Cauchy(k) => positive("robust_loss", k)?,
            RobustLoss::None => {}
        }
        for cam in [&self.rig.left, &self.rig.right] {
            if cam.validate().is_err() {
                return Err(VioError::InvalidSetting {
                    name: "rig",
                    value: cam.fx,
                    reason: "camera intrinsics are invalid",
                });
            }
        }
        if self.rig.baseline_m().is_nan() || self.rig.baseline_m() <= 0.0 {
            return Err(VioError::InvalidSetting {
                name: "rig",
                value: self.rig.baseline_m(),
                reason: "stereo baseline must be > 0",
            });
        }
        Ok(())
    }
}
