//! The harness's error type.

use teleop_safety::PipelineError;

/// What can go wrong while setting up or flying a simulated flight.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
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
    /// The on-board pipeline failed (not a fail-safe tick, which is a status).
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    /// The simulated vehicle failed.
    #[error("vehicle model: {0}")]
    Vehicle(#[from] mav_model::MavModelError),
    /// A simulated sensor's settings were rejected.
    #[error("sensor: {0}")]
    Sensor(#[from] sim_sensors::SettingsError),
    /// A reference file could not be read.
    #[error("reference file {path}: {reason}")]
    ReferenceFile {
        /// The file.
        path: String,
        /// What is wrong, with the line number where it applies.
        reason: String,
    },
    /// A campaign's CSV could not be read back (`--merge`).
    #[error("campaign file {path}: {reason}")]
    CampaignFile {
        /// The file.
        path: String,
        /// What is wrong, with the line number where it applies.
        reason: String,
    },
    /// A figure could not be drawn.
    #[error("figure: {0}")]
    Figure(String),
    /// An output file (CSV, JSON, PNG, PLY) could not be written.
    #[error("cannot write {path}: {reason}")]
    Output {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}
