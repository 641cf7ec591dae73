//! What the simulator feeds the on-board objects, as a robot's drivers would.
//!
//! The on-board traits ([`StateEstimator`], [`Perception`]) speak only of what a robot has.
//! A simulated flight must also know which sensors to simulate for them (an IMU and stereo
//! images are expensive to render and useless to the ground truth), and the ground-truth
//! estimator must be told the truth. The two traits here add exactly that, on the harness
//! side; they are implemented for the on-board types and for the harness's own.

use mav_model::QuadrotorState;
use nalgebra::{Isometry3, Vector3};
use sensor_types::StereoRig;
use teleop_safety::{
    EstimatorHealth, MappedPerception, Perception, StateEstimate, StateEstimator, VioEstimator,
    VioThreading,
};
use vio_core::slam::SlamSettings;
use vio_core::{EstimatorSettings, VioSettings};

use crate::SimError;

/// The simulated sensors a state estimator takes.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EstimatorInputs {
    /// IMU samples.
    pub imu: bool,
    /// Rendered stereo image pairs (expensive).
    pub stereo_images: bool,
    /// Stereo feature observations from the simulated tracker, for this rig mounted at this
    /// pose (left camera to body).
    pub features: Option<(StereoRig, Isometry3<f64>)>,
}

/// A state estimator as the simulator drives it.
pub trait SimulatedEstimator: StateEstimator {
    /// The simulated sensors to run for it (none by default).
    fn inputs(&self) -> EstimatorInputs {
        EstimatorInputs::default()
    }
    /// The true state at `t_s`, at every controller tick (ground-truth sources use it; an
    /// estimator must ignore it, the default).
    fn push_truth(&mut self, _t_s: f64, _truth: &QuadrotorState) {}
}

impl SimulatedEstimator for VioEstimator {
    fn inputs(&self) -> EstimatorInputs {
        let features = self.feature_rig();
        EstimatorInputs {
            imu: true,
            stereo_images: features.is_none(),
            features,
        }
    }
}

/// A barrier as the simulator drives it.
pub trait SimulatedPerception: Perception {
    /// Whether the simulator should render depth images for it (none by default).
    fn wants_depth(&self) -> bool {
        false
    }
}

impl SimulatedPerception for MappedPerception {
    fn wants_depth(&self) -> bool {
        true
    }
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
    /// No state until the first [`push_truth`](SimulatedEstimator::push_truth).
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }
}

impl StateEstimator for GroundTruthState {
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

impl SimulatedEstimator for GroundTruthState {
    /// The true state; its acceleration is the velocity's change since the previous call
    /// (what an IMU-rate estimator gives, half a tick late).
    fn push_truth(&mut self, t_s: f64, truth: &QuadrotorState) {
        let mut now = StateEstimate::exact(t_s, truth);
        now.acceleration_w = self.last.as_ref().and_then(|b| differenced(b, &now));
        self.last = Some(now);
    }
}

/// The on-board VIO's settings for each [`StateSource`] that runs it. `Default`: each
/// estimator's own defaults (1 px of pixel noise for the simulated feature tracks, 0.5 px for
/// the KLT tracks of the image frontend); the feature VIO solved inline, the image VIO on its
/// worker thread with [`IMAGE_VIO_LATENCY_S`] of modelled latency.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VioSourceSettings {
    /// [`StateSource::Vio`]: the estimator on simulated feature tracks.
    pub features: EstimatorSettings,
    /// [`StateSource::VioImages`]: the image frontend and its estimator.
    pub images: VioSettings,
    /// Where [`StateSource::Vio`] solves its frames.
    pub features_threading: VioThreading,
    /// Where [`StateSource::VioImages`] and [`StateSource::Slam`] solve their frames.
    pub images_threading: VioThreading,
    /// [`StateSource::Slam`]: the loop closer beside the image VIO.
    pub slam: SlamSettings,
}

/// The image VIO's modelled answer time in simulated flights, s: one period of the 20 Hz
/// stereo camera, the budget of its frontend and estimator (about 20 ms of one core here,
/// `docs/performance.md`). A frame's solution is used from the next frame on; until then the
/// previous one, propagated with the IMU, as on a robot whose VIO runs on its own thread.
pub const IMAGE_VIO_LATENCY_S: f64 = 0.05;

impl Default for VioSourceSettings {
    fn default() -> Self {
        Self {
            features: EstimatorSettings::default(),
            images: VioSettings::default(),
            features_threading: VioThreading::Inline,
            images_threading: VioThreading::Worker {
                latency_s: IMAGE_VIO_LATENCY_S,
            },
            slam: SlamSettings::default(),
        }
    }
}

/// Where a simulated flight's state comes from (`--state` of `examples/teleop_depot`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StateSource {
    /// `vio-core`'s estimator on simulated stereo feature tracks and IMU samples.
    Vio,
    /// The same VIO behind its image frontend, on rendered stereo images (slower).
    VioImages,
    /// [`StateSource::VioImages`] with loop closure beside it
    /// ([`VioEstimator::with_loop_closure`]): the filter flies on the odometry, the
    /// loop-corrected map is published beside it.
    Slam,
    /// The true state ([`GroundTruthState`]).
    GroundTruth,
}

impl StateSource {
    /// Its name on the command line and in the records: `vio`, `vio-images`, `slam`,
    /// `ground-truth`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Vio => "vio",
            Self::VioImages => "vio-images",
            Self::Slam => "slam",
            Self::GroundTruth => "ground-truth",
        }
    }

    /// The source of a name (see [`name`](Self::name)).
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        [Self::Vio, Self::VioImages, Self::Slam, Self::GroundTruth]
            .into_iter()
            .find(|s| s.name() == name)
    }

    /// A new estimator of this kind with its default settings, the VIO anchored at the
    /// take-off pose `take_off_w` (body to world).
    ///
    /// # Errors
    /// The estimator's settings errors.
    pub fn estimator(
        self,
        take_off_w: Isometry3<f64>,
    ) -> Result<Box<dyn SimulatedEstimator>, SimError> {
        self.estimator_with(take_off_w, &VioSourceSettings::default())
    }

    /// [`estimator`](Self::estimator) with the VIO's settings: `vio.features` for
    /// [`StateSource::Vio`], `vio.images` for [`StateSource::VioImages`] (and `vio.slam` with
    /// it for [`StateSource::Slam`]); the true state has
    /// none.
    ///
    /// # Errors
    /// The estimator's settings errors, naming the setting.
    pub fn estimator_with(
        self,
        take_off_w: Isometry3<f64>,
        vio: &VioSourceSettings,
    ) -> Result<Box<dyn SimulatedEstimator>, SimError> {
        Ok(match self {
            Self::Vio => Box::new(
                VioEstimator::new(vio.features, take_off_w)?
                    .with_threading(vio.features_threading)?,
            ),
            Self::VioImages => Box::new(
                VioEstimator::from_images(vio.images, take_off_w)?
                    .with_threading(vio.images_threading)?,
            ),
            Self::Slam => Box::new(
                VioEstimator::from_images(vio.images, take_off_w)?
                    .with_threading(vio.images_threading)?
                    .with_loop_closure(vio.slam)?,
            ),
            Self::GroundTruth => Box::new(GroundTruthState::new()),
        })
    }
}
