//! The keyboard operator: a person flies the vehicle with keys.
//!
//! The person steers a reference point, the "carrot", with keys; the vehicle follows it
//! through the safety filter like any other operator's reference. Three parts:
//!
//! - [`KeyboardCarrot`]: the key-to-reference logic, pure (no terminal, no clock): key inputs
//!   with their times in, the reference at a time out. Motion keys move the carrot at a speed
//!   in the frame of its heading; a held key is a stream of repeat events, and a key without
//!   a release event stops after a timeout (most terminals report no releases).
//! - [`KeyboardOperator`]: an [`Operator`](crate::Operator) that feeds a carrot from a
//!   [`KeySource`]: a script ([`ScriptedKeys`], for tests and demos) or a terminal (the
//!   application's, in `examples/teleop_depot/terminal.rs`, which also paces the flight to
//!   the wall clock, so that a person can fly it).
//! - [`fly_live`]: flies a [`Flight`] in short runs until the person quits (or a longest
//!   duration), one report for the whole flight; it hands each run's last filter tick to the
//!   operator's status line through a [`KeyboardLink`].
//!
//! ```
//! use nalgebra::Vector3;
//! use teleop_sim::{KeyCommand, KeyInput, KeyboardCarrot, KeyboardSettings, Reference};
//!
//! let start = Reference { position_w: Vector3::new(0.0, 0.0, 1.0), yaw_rad: 0.0 };
//! let settings = KeyboardSettings { speed_m_s: 1.0, max_lead_m: 10.0, ..Default::default() };
//! let mut carrot = KeyboardCarrot::new(settings, start);
//! // Forward held from t = 0 to 2 s: a press, the terminal's repeats, a release.
//! carrot.key(0.0, KeyInput::press(KeyCommand::Forward));
//! for k in 1..=40 {
//!     carrot.key(0.05 * f64::from(k), KeyInput::repeat(KeyCommand::Forward));
//! }
//! carrot.key(2.0, KeyInput::release(KeyCommand::Forward));
//! let r = carrot.reference(3.0, &Vector3::new(1.5, 0.0, 1.0));
//! assert!((r.position_w - Vector3::new(2.0, 0.0, 1.0)).norm() < 1e-12);
//! ```
//!
//! The terminal itself (raw mode, a reader thread, pacing, the status line) belongs to the
//! application, not to this crate: a harness that tests and campaigns link needs no terminal
//! library.

mod carrot;
mod live;
mod operator;

pub use carrot::{KeyCommand, KeyInput, KeyKind, KeyboardCarrot, KeyboardSettings};
pub use live::{fly_live, live_run_s};
pub use operator::{KeySource, KeyboardLink, KeyboardOperator, KeyboardStatus, ScriptedKeys};

use crate::SimError;

/// What can go wrong with the keyboard operator.
#[derive(Debug, thiserror::Error)]
pub enum KeyboardError {
    /// A setting is out of its documented range.
    #[error("invalid keyboard setting `{name}` = {value}: must be {requirement}")]
    InvalidSetting {
        /// The field.
        name: &'static str,
        /// The rejected value.
        value: f64,
        /// What it must satisfy.
        requirement: &'static str,
    },
    /// The standard input is not a terminal (a pipe, a file, CI): nobody can fly.
    #[error(
        "the keyboard operator needs a terminal: the standard input is not one \
         (run it from an interactive shell, not from a pipe or CI)"
    )]
    NotATerminal,
    /// The terminal could not be set up or read.
    #[error("terminal: {0}")]
    Terminal(String),
    /// The flight itself failed.
    #[error(transparent)]
    Flight(#[from] SimError),
}
