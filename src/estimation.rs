//! Where the pipeline's state comes from: a state estimator fed by timestamped sensor data
//! (the VIO of `vio-core` on a robot), or the simulator's ground truth.

use mav_model::QuadrotorState;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use sensor_types::{ImuSample, StereoRig, Timestamp};
use sim_sensors::StereoFrame;
use vio_core::StereoObservation;

use crate::PipelineError;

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
    /// The estimate of a true state (what a perfect estimator gives).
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

/// A state estimator fed by timestamped sensor data. The simulator calls the `push_*` methods
/// at the sensors' rates; the pipeline calls [`estimate`](Self::estimate) at the controller rate.
pub trait StateEstimator {
    /// Whether the simulator should produce IMU samples for it.
    fn wants_imu(&self) -> bool {
        false
    }
    /// Whether the simulator should render stereo frames for it (expensive).
    fn wants_stereo(&self) -> bool {
        false
    }
    /// The stereo rig and its pose in the body frame (left camera to body) if the estimator
    /// takes stereo feature observations ([`push_features`](Self::push_features)); the
    /// simulator then runs a feature tracker for it.
    fn feature_camera(&self) -> Option<(StereoRig, Isometry3<f64>)> {
        None
    }
    /// One IMU sample.
    ///
    /// # Errors
    /// An estimator failure that is not a health status (e.g. invalid settings).
    fn push_imu(&mut self, _sample: &ImuSample) -> Result<(), PipelineError> {
        Ok(())
    }
    /// One stereo frame seen by the left camera at `t`.
    ///
    /// # Errors
    /// As [`push_imu`](Self::push_imu).
    fn push_stereo(&mut self, _t: Timestamp, _frame: &StereoFrame) -> Result<(), PipelineError> {
        Ok(())
    }
    /// The stereo feature observations of the frame taken at `t` (from an image frontend, or
    /// in simulation from a feature tracker over the true geometry).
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
    /// Simulation only: the true state at `t_s` (ground-truth sources use it; an estimator
    /// must ignore it).
    fn push_truth(&mut self, _t_s: f64, _truth: &QuadrotorState) {}
    /// The state at `t_s`, if there is one.
    fn estimate(&self, t_s: f64) -> Option<StateEstimate>;
    /// Whether [`estimate`](Self::estimate) can be trusted.
    fn health(&self) -> EstimatorHealth;
}

/// The simulator's true state as the estimate (`--state ground-truth`): isolates control and
/// mapping from estimation error.
#[derive(Clone, Debug, Default)]
pub struct GroundTruthState {
    last: Option<StateEstimate>,
}

/// The acceleration between two estimates by the difference of their velocities (`None`
/// when they are not apart in time).
fn differenced(before: &StateEstimate, now: &StateEstimate) -> Option<Vector3<f64>> {
    let dt = now.based_on_s - before.based_on_s;
    (dt > 0.0 && dt.is_finite()).then(|| (now.velocity_w - before.velocity_w) / dt)
}

impl GroundTruthState {
    /// No state until the first [`push_truth`](StateEstimator::push_truth).
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }
}

impl StateEstimator for GroundTruthState {
    /// The true state; its acceleration is the velocity's change since the previous call
    /// (what an IMU-rate estimator gives, half a tick late).
    fn push_truth(&mut self, t_s: f64, truth: &QuadrotorState) {
        let mut now = StateEstimate::exact(t_s, truth);
        now.acceleration_w = self.last.as_ref().and_then(|b| differenced(b, &now));
        self.last = Some(now);
    }

    fn estimate(&self, _t_s: f64) -> Option<StateEstimate> {
        self.last
    }

    fn health(&self) -> EstimatorHealth {
        if self.last.is_some() {
            EstimatorHealth::Trusted
        } else {
            EstimatorHealth::Untrusted("no state yet".into())
        }
    }
}
