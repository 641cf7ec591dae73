//! Where the pipeline's state comes from: a state estimator fed by the robot's timestamped
//! sensor data (the VIO of `vio-core`, or the robot's own).

use mav_model::QuadrotorState;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use sensor_types::{GrayImage, ImuSample, Timestamp};
use vio_core::StereoObservation;

use crate::PipelineError;
use crate::slam::GlobalMap;

/// The state the filter and the map use, as the estimator gives it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateEstimate {
    /// Position of the body origin, world frame, m.
    pub position_w: Vector3<f64>,
    /// Velocity, world frame, m/s.
    pub velocity_w: Vector3<f64>,
    /// Attitude (body to world).
    pub q_w_b: UnitQuaternion<f64>,
    /// Acceleration, world frame, m/s² (from the IMU: specific force less the bias, turned
    /// into the world frame, plus gravity), if the estimator gives one; the path prediction
    /// of the certification starts from it.
    pub acceleration_w: Option<Vector3<f64>>,
    /// Time of the newest data the estimate rests on, s (for the staleness check).
    pub based_on_s: f64,
}

impl StateEstimate {
    /// A full vehicle state taken as the estimate, with no acceleration (a source that
    /// measures the whole state, such as motion capture or a simulator's truth).
    #[must_use]
    pub fn exact(t_s: f64, truth: &QuadrotorState) -> Self {
        Self {
            position_w: truth.position_w,
            velocity_w: truth.velocity_w,
            q_w_b: truth.q_w_b,
            acceleration_w: None,
            based_on_s: t_s,
        }
    }

    /// Whether every number of the estimate is finite (the acceleration when given; the time
    /// may be anything, its age is checked on its own). A non-finite estimate says nothing of
    /// where the vehicle is: the pipeline treats it as no estimate.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
        finite(&self.position_w)
            && finite(&self.velocity_w)
            && self.q_w_b.coords.iter().all(|x| x.is_finite())
            && self.acceleration_w.as_ref().is_none_or(finite)
    }

    /// The body pose.
    #[must_use]
    pub fn t_w_b(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.position_w), self.q_w_b)
    }

    /// As a vehicle state (rotor speeds and rates zero), for the filter's models.
    #[must_use]
    pub(crate) fn as_vehicle_state(&self) -> QuadrotorState {
        let mut s = QuadrotorState::at_rest(self.position_w, 0.0);
        s.velocity_w = self.velocity_w;
        s.q_w_b = self.q_w_b;
        s
    }
}

/// Whether the estimate can be trusted.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum EstimatorHealth {
    /// Tracking.
    Trusted,
    /// Not initialised yet, or lost: the pipeline holds the vehicle.
    Untrusted(String),
}

/// A state estimator fed by the robot's timestamped sensor data. The robot's drivers (or a
/// simulator standing in for them) call the `push_*` methods as the data arrives; the
/// caller of the pipeline asks for [`estimate`](Self::estimate) and
/// [`health`](Self::health) when it certifies (a simulated flight asks at every controller
/// tick). An estimator that fuses its data elsewhere (an autopilot's EKF, motion
/// capture) implements only those two; the `push_*` methods ignore data by default.
pub trait StateEstimator {
    /// One IMU sample.
    ///
    /// # Errors
    /// An estimator failure that is not a health status (e.g. invalid settings).
    fn push_imu(&mut self, _sample: &ImuSample) -> Result<(), PipelineError> {
        Ok(())
    }
    /// One stereo pair taken at `t` (rectified or not, as the estimator's rig describes).
    ///
    /// # Errors
    /// As [`push_imu`](Self::push_imu).
    fn push_stereo(
        &mut self,
        _t: Timestamp,
        _left: &GrayImage,
        _right: &GrayImage,
    ) -> Result<(), PipelineError> {
        Ok(())
    }
    /// The stereo feature observations of the frame taken at `t` (from an image frontend
    /// that runs elsewhere, e.g. on the camera).
    ///
    /// # Errors
    /// As [`push_imu`](Self::push_imu).
    fn push_features(
        &mut self,
        _t: Timestamp,
        _observations: &[StereoObservation],
    ) -> Result<(), PipelineError> {
        Ok(())
    }
    /// The state at `t_s`, if there is one.
    fn estimate(&self, t_s: f64) -> Option<StateEstimate>;
    /// Whether [`estimate`](Self::estimate) can be trusted.
    fn health(&self) -> EstimatorHealth;
    /// The loop-corrected map published beside the estimate by an estimator that closes
    /// loops (a SLAM); `None` (the default) for an odometry. The pipeline never reads it: its
    /// corrections would move the vehicle within a map built in the estimate's frame.
    fn global_map(&self) -> Option<&GlobalMap> {
        None
    }
}
