//! The bridge's errors.

use teleop_safety::PipelineError;

/// What can go wrong in the bridge. Traffic from outside (malformed frames, bad CRCs, unknown
/// messages, other systems) is never an error: it is counted ([`crate::Counters`]) and
/// ignored.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// A setting out of its documented range.
    #[error("setting {name} = {value} is invalid: must be {requirement}")]
    InvalidSetting {
        /// The setting's name.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        requirement: &'static str,
    },
    /// A link address that does not parse.
    #[error("invalid link address {address:?}: {reason}")]
    Address {
        /// The address as given.
        address: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A socket or device error.
    #[error("link I/O: {0}")]
    Io(#[from] std::io::Error),
    /// The safety pipeline failed (non-finite data, invalid settings).
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    /// The depth source failed.
    #[error("depth source: {0}")]
    Depth(String),
}
