#![doc = include_str!("../README.md")]

mod barrier;
mod clarabel_qp;
mod error;
mod filter;
mod model;
pub mod path;
pub mod qp;
mod settings;

pub use barrier::Barrier;
pub use error::FilterError;
pub use filter::{ConstraintReport, FilterStatus, Filtered, SafetyFilter};
pub use model::LinearModel;
pub use path::{
    GateStatus, GateVerdict, Gatekeeper, PathCertifier, PathCheck, PathPoint, PathPredictor,
    PathSettings, Predicted,
};
pub use settings::{FilterSettings, InputBounds, SettleConstraint, SolverKind};
