#![doc = include_str!("../README.md")]

mod error;
mod estimator;
pub mod eval;
pub mod factors;
pub mod frontend;
mod init;
pub mod lie;
pub mod locate;
pub mod place;
pub mod posegraph;
pub mod preintegration;
mod settings;
#[cfg(feature = "sim")]
pub mod sim;
pub mod slam;
mod state;
#[cfg(test)]
mod test_rigs;

pub use error::VioError;
pub use estimator::{
    Estimator, EstimatorStatus, StereoObservation, UnreliableReason, UpdateOutcome, propagate,
};
pub use factors::RobustLoss;
pub use frontend::{FrameOutcome, FrameWarning, VioSettings, VisualInertialOdometry};
pub use preintegration::Preintegration;
pub use settings::EstimatorSettings;
pub use state::NavState;
