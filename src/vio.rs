//! The VIO of `vio-core` as the pipeline's state estimator.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use sensor_types::{GrayImage, ImuSample, StereoRig, Timestamp};
use vio_core::{
    Estimator, EstimatorSettings, NavState, StereoObservation, VioSettings, VisualInertialOdometry,
    lie::yaw_of,
};

use crate::PipelineError;
use crate::estimation::{EstimatorHealth, StateEstimate, StateEstimator};

/// `vio-core`'s visual-inertial odometry as the pipeline's state: the sliding-window estimator
/// fed by IMU samples and either stereo feature observations ([`VioEstimator::new`], through
/// [`push_features`](StateEstimator::push_features)) or stereo images through the image
/// frontend ([`VioEstimator::from_images`], through
/// [`push_stereo`](StateEstimator::push_stereo)).
///
/// The estimator initialises itself while the vehicle stands at its known take-off pose;
/// its world frame is then anchored there (position and yaw; gravity fixes the rest), as a
/// map frame is anchored at the take-off pad. Until it tracks, the pipeline holds the vehicle.
pub struct VioEstimator {
    source: Source,
    take_off_w: Isometry3<f64>,
    /// Estimator world → pipeline world, fixed at the first trusted state.
    gauge: Option<Isometry3<f64>>,
    last_imu: Option<Timestamp>,
    /// The newest IMU sample's specific force, body frame, m/s².
    last_specific_force: Option<Vector3<f64>>,
    error: Option<String>,
}

enum Source {
    Features(Box<Estimator>),
    Images(Box<VisualInertialOdometry>),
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
        let estimator =
            Estimator::new(settings).map_err(|e| PipelineError::Estimator(e.to_string()))?;
        Ok(Self {
            source: Source::Features(Box::new(estimator)),
            take_off_w,
            gauge: None,
            last_imu: None,
            last_specific_force: None,
            error: None,
        })
    }

    /// The odometry of stereo images (the image frontend and the estimator), anchored at
    /// `take_off_w`. The rig and camera pose of `settings.estimator` must be the cameras'.
    ///
    /// # Errors
    /// [`PipelineError::Estimator`] for invalid settings.
    pub fn from_images(
        settings: VioSettings,
        take_off_w: Isometry3<f64>,
    ) -> Result<Self, PipelineError> {
        let vio = VisualInertialOdometry::new(settings)
            .map_err(|e| PipelineError::Estimator(e.to_string()))?;
        Ok(Self {
            source: Source::Images(Box::new(vio)),
            take_off_w,
            gauge: None,
            last_imu: None,
            last_specific_force: None,
            error: None,
        })
    }

    /// The wrapped estimator.
    #[must_use]
    pub fn estimator(&self) -> &Estimator {
        match &self.source {
            Source::Features(e) => e,
            Source::Images(v) => v.estimator(),
        }
    }

    /// The stereo rig and its pose in the body frame (left camera to body) when the estimator
    /// takes feature observations ([`VioEstimator::new`]); `None` when it takes images
    /// ([`VioEstimator::from_images`]). Tells the robot's drivers (or a simulator) what to feed.
    #[must_use]
    pub fn feature_rig(&self) -> Option<(StereoRig, Isometry3<f64>)> {
        match &self.source {
            Source::Features(e) => {
                let s = e.settings();
                Some((s.rig, s.t_b_c))
            }
            Source::Images(_) => None,
        }
    }

    fn after_frame(&mut self) {
        if self.gauge.is_none()
            && self.estimator().status().is_trusted()
            && let Some(state) = self.estimator().newest_state()
        {
            self.anchor(&state);
        }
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
    fn push_imu(&mut self, sample: &ImuSample) -> Result<(), PipelineError> {
        self.last_imu = Some(sample.timestamp);
        // A rejected sample (gap, out of order) is the estimator's health, not a crash.
        let result = match &mut self.source {
            Source::Features(e) => e.push_imu(*sample),
            Source::Images(v) => v.push_imu(*sample),
        };
        match result {
            Ok(_) => self.last_specific_force = Some(sample.accel_m_s2),
            Err(e) => self.error = Some(e.to_string()),
        }
        Ok(())
    }

    fn push_features(
        &mut self,
        t: Timestamp,
        observations: &[StereoObservation],
    ) -> Result<(), PipelineError> {
        let Source::Features(estimator) = &mut self.source else {
            return Ok(());
        };
        match estimator.push_stereo(t, observations) {
            Ok(_) => {
                self.error = None;
                self.after_frame();
            }
            Err(e) => self.error = Some(e.to_string()),
        }
        Ok(())
    }

    fn push_stereo(
        &mut self,
        t: Timestamp,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<(), PipelineError> {
        let Source::Images(vio) = &mut self.source else {
            return Ok(());
        };
        let outcome = vio.push_stereo_images(t, left, right);
        self.error = (!outcome.warnings.is_empty()).then(|| format!("{:?}", outcome.warnings));
        self.after_frame();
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
        let state = self.estimator().state_at(t)?;
        let t_w_b = gauge * state.t_w_b;
        // The newest specific force, bias-corrected, in the world frame, plus gravity.
        let acceleration_w = self
            .last_specific_force
            .map(|f| t_w_b.rotation * (f - state.accel_bias) + mav_model::gravity_w());
        Some(StateEstimate {
            position_w: t_w_b.translation.vector,
            velocity_w: gauge.rotation * state.velocity_w,
            q_w_b: t_w_b.rotation,
            acceleration_w,
            based_on_s: self
                .last_imu
                .map_or(f64::NEG_INFINITY, Timestamp::as_secs_f64),
        })
    }

    fn health(&self) -> EstimatorHealth {
        if let Some(e) = &self.error {
            return EstimatorHealth::Untrusted(e.clone());
        }
        let status = self.estimator().status();
        match (self.gauge, status.is_trusted()) {
            (Some(_), true) => EstimatorHealth::Trusted,
            _ => EstimatorHealth::Untrusted(format!("{status:?}")),
        }
    }
}
