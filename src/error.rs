//! The integration crate's error type.

/// What can go wrong while wiring or running the closed loop.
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
    /// A simulated sensor's settings were rejected.
    #[error("sensor: {0}")]
    Sensor(#[from] sim_sensors::SettingsError),
    /// The occupancy map failed.
    #[error("occupancy map: {0}")]
    Map(#[from] occmap_octree::MapError),
    /// The distance field failed.
    #[error("distance field: {0}")]
    Field(#[from] tesdf::TesdfError),
    /// A reference file could not be read.
    #[error("reference file {path}: {reason}")]
    ReferenceFile {
        /// The file.
        path: String,
        /// What is wrong, with the line number where it applies.
        reason: String,
    },
    /// An output file (CSV, JSON, PNG, PLY) could not be written.
    #[error("cannot write {path}: {reason}")]
    Output {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
    /// No state estimate, no previous reference and no hold position: nothing is safe to send.
    #[error("no state estimate and nothing to hold (see SafetyPipeline::with_hold)")]
    NothingToHold,
    /// The state estimator was set up wrongly.
    #[error("state estimator: {0}")]
    Estimator(String),
}
