#![doc = include_str!("../README.md")]

pub mod campaign;
mod drivers;
mod error;
pub mod faults;
pub mod figures;
mod flight;
mod keyboard;
mod metrics;
mod operator;
mod oracle;
pub mod record;
pub mod scenario;
mod sensors;
pub mod table1;

pub use drivers::{
    EstimatorInputs, GroundTruthState, IMAGE_VIO_LATENCY_S, SimulatedEstimator,
    SimulatedPerception, StateSource, VioSourceSettings,
};
pub use error::SimError;
pub use flight::{Flight, FlightSettings};
pub use keyboard::{
    KeyCommand, KeyInput, KeyKind, KeySource, KeyboardCarrot, KeyboardError, KeyboardLink,
    KeyboardOperator, KeyboardSettings, KeyboardStatus, ScriptedKeys, fly_live, live_run_s,
};
pub use metrics::{
    FREE_SPACE_CLEARANCE_M, FailSafeCounts, FlightReport, FlightSummary, TickRecord,
};
pub use operator::{Operator, RandomOperator, Reference, ReplayOperator, ScriptedOperator};
pub use oracle::GroundTruthBarrier;
pub use sensors::DepthCameraSettings;
