//! IMU samples and noise parameters.

use nalgebra::Vector3;

use crate::Timestamp;

/// One IMU measurement: angular rate and specific force in the IMU (sensor) frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuSample {
    /// When the sample was taken.
    pub timestamp: Timestamp,
    /// Angular rate of the sensor w.r.t. the world, in the sensor frame, rad/s.
    pub gyro_rad_s: Vector3<f64>,
    /// Specific force (acceleration minus gravity) in the sensor frame, m/s^2.
    /// At rest with z up this reads about `(0, 0, +9.81)`.
    pub accel_m_s2: Vector3<f64>,
}

/// Continuous-time IMU noise model (Kalibr/EuRoC convention).
///
/// White noise of density `n` gives a discrete standard deviation `n / sqrt(dt)`;
/// a bias random walk of density `b` gives a per-step bias increment of std `b * sqrt(dt)`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct ImuNoise {
    /// Gyroscope white noise density, rad/s/sqrt(Hz).
    pub gyro_noise_density: f64,
    /// Gyroscope bias random walk density, rad/s^2/sqrt(Hz).
    pub gyro_random_walk: f64,
    /// Accelerometer white noise density, m/s^2/sqrt(Hz).
    pub accel_noise_density: f64,
    /// Accelerometer bias random walk density, m/s^3/sqrt(Hz).
    pub accel_random_walk: f64,
}

impl Default for ImuNoise {
    /// The EuRoC VI-sensor ADIS16448 values (`mav0/imu0/sensor.yaml`).
    fn default() -> Self {
        Self {
            gyro_noise_density: 1.6968e-4,
            gyro_random_walk: 1.9393e-5,
            accel_noise_density: 2.0e-3,
            accel_random_walk: 3.0e-3,
        }
    }
}

impl ImuNoise {
    /// No noise at all.
    #[must_use]
    pub fn zero() -> Self {
        Self {
            gyro_noise_density: 0.0,
            gyro_random_walk: 0.0,
            accel_noise_density: 0.0,
            accel_random_walk: 0.0,
        }
    }
}
