//! The VIO of `vio-core` as the pipeline's state estimator.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use sensor_types::{ImuSample, StereoRig, Timestamp};
use vio_core::{Estimator, EstimatorSettings, NavState, StereoObservation, lie::yaw_of};

use crate::PipelineError;
use crate::estimation::{EstimatorHealth, StateEstimate, StateEstimator};

/// `vio-core`'s sliding-window visual-inertial estimator, fed by IMU samples and stereo
/// feature observations (in simulation from `vio_core::sim::SimulatedTracker`: true
/// projections of surface landmarks with pixel noise, outliers and occlusion).
///
/// The estimator initialises itself while the vehicle stands at its known take-off pose;
/// its world frame is then anchored there (position and yaw; gravity fixes the rest), as a
/// map frame is anchored at the take-off pad. Until it tracks, the pipeline holds the vehicle.
pub struct VioEstimator {
    estimator: Estimator,
    take_off_w: Isometry3<f64>,
    /// Estimator world → pipeline world, fixed at the first trusted state.
    gauge: Option<Isometry3<f64>>,
    last_imu: Option<Timestamp>,
    error: Option<String>,
}

impl VioEstimator {
    /// An estimator with `settings`, anchored at the take-off pose `take_off_w` (body to
    /// world).
    ///
    /// # Errors
    /// [`PipelineError::Estimator`] for invalid settings.
    pub fn new(
        settings: EstimatorSettings,
        take_off_w: Isometry3<f64>,
    ) -> Result<Self, PipelineError> {
        Ok(Self {
            estimator: Estimator::new(settings)
                .map_err(|e| PipelineError::Estimator(e.to_string()))?,
            take_off_w,
            gauge: None,
            last_imu: None,
            error: None,
        })
    }

    /// The wrapped estimator.
    #[must_use]
    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    fn anchor(&mut self, state: &NavState) {
        // Yaw and position from the take-off pose; the estimator's gravity is already up.
        let yaw = yaw_of(&self.take_off_w.rotation) - yaw_of(&state.t_w_b.rotation);
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        let t = self.take_off_w.translation.vector - r * state.t_w_b.translation.vector;
        self.gauge = Some(Isometry3::from_parts(Translation3::from(t), r));
    }
}

impl StateEstimator for VioEstimator {
    fn wants_imu(&self) -> bool {
        true
    }

    fn feature_camera(&self) -> Option<(StereoRig, Isometry3<f64>)> {
        let s = self.estimator.settings();
        Some((s.rig, s.t_b_c))
    }

    fn push_imu(&mut self, sample: &ImuSample) -> Result<(), PipelineError> {
        self.last_imu = Some(sample.timestamp);
        // A rejected sample (gap, out of order) is the estimator's health, not a crash.
        if let Err(e) = self.estimator.push_imu(*sample) {
            self.error = Some(e.to_string());
        }
        Ok(())
    }

    fn push_features(
        &mut self,
        t: Timestamp,
        observations: &[StereoObservation],
    ) -> Result<(), PipelineError> {
        match self.estimator.push_stereo(t, observations) {
            Ok(_) => {
                self.error = None;
                if self.gauge.is_none()
                    && self.estimator.status().is_trusted()
                    && let Some(state) = self.estimator.newest_state()
                {
                    self.anchor(&state);
                }
            }
            Err(e) => self.error = Some(e.to_string()),
        }
        Ok(())
    }

    fn estimate(&self, t_s: f64) -> Option<StateEstimate> {
        let gauge = self.gauge?;
        // Propagated with the IMU up to its newest sample, not beyond (a query a few
        // nanoseconds after it, by rounding, gets that sample's state).
        let mut t = Timestamp::from_secs_f64(t_s);
        if let Some(last) = self.last_imu
            && t > last
        {
            t = last;
        }
        let state = self.estimator.state_at(t)?;
        let t_w_b = gauge * state.t_w_b;
        Some(StateEstimate {
            position_w: t_w_b.translation.vector,
            velocity_w: gauge.rotation * state.velocity_w,
            q_w_b: t_w_b.rotation,
            based_on_s: self
                .last_imu
                .map_or(f64::NEG_INFINITY, Timestamp::as_secs_f64),
        })
    }

    fn health(&self) -> EstimatorHealth {
        if let Some(e) = &self.error {
            return EstimatorHealth::Untrusted(e.clone());
        }
        match (self.gauge, self.estimator.status().is_trusted()) {
            (Some(_), true) => EstimatorHealth::Trusted,
            _ => EstimatorHealth::Untrusted(format!("{:?}", self.estimator.status())),
        }
    }
}
