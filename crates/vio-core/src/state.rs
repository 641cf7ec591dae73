//! The navigation state.

use nalgebra::{Isometry3, Translation3, Vector3};
use sensor_types::Timestamp;

use crate::lie::so3_exp;

/// Dimension of the error state of one [`NavState`], `(δθ, δp, δv, δb_g, δb_a)`.
pub(crate) const STATE_DIM: usize = 15;

/// The full state of the body at one instant: pose, velocity and IMU biases.
///
/// Error-state convention (used by the factors and the estimator): the 15-vector
/// `(δθ, δp, δv, δb_g, δb_a)` acts as `R ← R Exp(δθ)`, `p ← p + δp`, `v ← v + δv`,
/// `b ← b + δb` (position and velocity in the world frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NavState {
    /// Time of the state.
    pub timestamp: Timestamp,
    /// Pose of the body (IMU) frame in the world, `p_w = t_w_b * p_b`.
    pub t_w_b: Isometry3<f64>,
    /// Velocity of the body in the world frame, m/s.
    pub velocity_w: Vector3<f64>,
    /// Gyroscope bias, rad/s.
    pub gyro_bias: Vector3<f64>,
    /// Accelerometer bias, m/s^2.
    pub accel_bias: Vector3<f64>,
}

impl NavState {
    /// A state at rest at the origin with zero biases.
    #[must_use]
    pub fn identity(timestamp: Timestamp) -> Self {
        Self {
            timestamp,
            t_w_b: Isometry3::identity(),
            velocity_w: Vector3::zeros(),
            gyro_bias: Vector3::zeros(),
            accel_bias: Vector3::zeros(),
        }
    }

    /// Applies a 15-dimensional error-state increment (see the type docs).
    #[must_use]
    pub fn boxplus(&self, delta: &[f64; STATE_DIM]) -> Self {
        let v = |i: usize| Vector3::new(delta[i], delta[i + 1], delta[i + 2]);
        let r =
            self.t_w_b.rotation * nalgebra::UnitQuaternion::from_rotation_matrix(&so3_exp(&v(0)));
        let p = self.t_w_b.translation.vector + v(3);
        Self {
            timestamp: self.timestamp,
            t_w_b: Isometry3::from_parts(Translation3::from(p), r),
            velocity_w: self.velocity_w + v(6),
            gyro_bias: self.gyro_bias + v(9),
            accel_bias: self.accel_bias + v(12),
        }
    }

    /// The error-state increment `d` with `other.boxplus(d) == self`.
    #[must_use]
    pub fn boxminus(&self, other: &Self) -> [f64; STATE_DIM] {
        let dr = (other.t_w_b.rotation.inverse() * self.t_w_b.rotation).scaled_axis();
        let dp = self.t_w_b.translation.vector - other.t_w_b.translation.vector;
        let dv = self.velocity_w - other.velocity_w;
        let dbg = self.gyro_bias - other.gyro_bias;
        let dba = self.accel_bias - other.accel_bias;
        let mut out = [0.0; STATE_DIM];
        for (k, part) in [dr, dp, dv, dbg, dba].iter().enumerate() {
            out[3 * k..3 * k + 3].copy_from_slice(part.as_slice());
        }
        out
    }

    /// The pose with its timestamp (for TUM files and trajectory evaluation).
    #[must_use]
    pub fn to_stamped_pose(&self) -> sensor_types::StampedPose {
        sensor_types::StampedPose {
            timestamp: self.timestamp,
            t_w_b: self.t_w_b,
        }
    }

    /// True when every component is finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.t_w_b.translation.vector.iter().all(|x| x.is_finite())
            && self.t_w_b.rotation.coords.iter().all(|x| x.is_finite())
            && self.velocity_w.iter().all(|x| x.is_finite())
            && self.gyro_bias.iter().all(|x| x.is_finite())
            && self.accel_bias.iter().all(|x| x.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxplus_boxminus_round_trip() {
        let s = NavState {
            timestamp: Timestamp::ZERO,
            t_w_b: Isometry3::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.3, -0.2, 1.0)),
            velocity_w: Vector3::new(0.1, 0.2, 0.3),
            gyro_bias: Vector3::new(0.01, 0.0, -0.01),
            accel_bias: Vector3::new(0.1, -0.1, 0.05),
        };
        let mut d = [0.0; STATE_DIM];
        for (i, x) in d.iter_mut().enumerate() {
            *x = 0.05 * (i as f64 - 7.0);
        }
        let t = s.boxplus(&d);
        let back = t.boxminus(&s);
        for i in 0..STATE_DIM {
            assert!(
                (back[i] - d[i]).abs() < 1e-12,
                "{i}: {} vs {}",
                back[i],
                d[i]
            );
        }
        assert!(t.is_finite());
    }
}
