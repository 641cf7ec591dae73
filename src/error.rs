//! The on-board pipeline's error type.

/// What can go wrong while setting up or running the on-board pipeline.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A setting is out of its documented range.
    #[error("invalid setting `{name}` = {value}: must be {requirement}")]
    InvalidSetting {
        /// The field.
        name: &'static str,
        /// The rejected value.
        value: f64,
        /// What it must satisfy.
        requirement: &'static str,
    },
    /// The safety filter failed (not an infeasible tick, which is a status).
    #[error("safety filter: {0}")]
    Filter(#[from] cbf_filter::FilterError),
    /// The vehicle model failed.
    #[error("vehicle model: {0}")]
    Vehicle(#[from] mav_model::MavModelError),
    /// The occupancy map failed.
    #[error("occupancy map: {0}")]
    Map(#[from] occmap_octree::MapError),
    /// The distance field failed.
    #[error("distance field: {0}")]
    Field(#[from] tesdf::TesdfError),
    /// No state estimate, no previous reference and no hold position: nothing is safe to send.
    #[error("no state estimate and nothing to hold (see SafetyPipeline::with_hold)")]
    NothingToHold,
    /// The state estimator was set up wrongly.
    #[error("state estimator: {0}")]
    Estimator(String),
}
