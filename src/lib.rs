//! `teleop-safety`: the thin integration crate of the safe-teleoperation workspace.
//!
//! It wires the workspace's crates into the closed loop of the perceptive safety filter
//! (operator → safety filter → position controller → vehicle → sensors → VIO and map →
//! TESDF → safety filter). The algorithms live in the crates under `crates/`; this crate holds
//! only wiring, rates, operators and metrics (see `docs/architecture.md`).
//!
//! This increment flies the vehicle with its true state against a barrier handed in by the
//! caller: [`GroundTruthBarrier`] is the world's exact distance, as a perfect map would give
//! it. The perception pipeline (VIO, occupancy map, TESDF) becomes another barrier source.
//!
//! ```
//! use nalgebra::Vector3;
//! use teleop_safety::{Flight, FlightSettings, GroundTruthBarrier, ScriptedOperator};
//! use sim_sensors::{Object, World};
//! use nalgebra::Point3;
//!
//! // A wall 2 m ahead; the operator flies straight at it for 3 s.
//! let world = World::new(vec![Object::cuboid(
//!     Point3::new(3.0, 0.0, 1.0), Vector3::new(0.5, 2.0, 1.0), 0.0, 0)])?;
//! let mut operator = ScriptedOperator::new(
//!     vec![Vector3::new(0.0, 0.0, 1.0), Vector3::new(5.0, 0.0, 1.0)], 1.5);
//! let mut barrier = GroundTruthBarrier::new(&world, 0.5);
//! let mut flight = Flight::new(&world, FlightSettings::default())?;
//! let report = flight.run(&mut operator, &mut barrier, 3.0)?;
//! assert_eq!(report.summary.collision_steps, 0);
//! assert!(report.summary.unsafe_teleop_ticks > 0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod barriers;
mod certifier;
mod error;
mod estimation;
mod extent;
pub mod figures;
mod flight;
mod keyboard;
mod operator;
mod oracle;
mod perception;
mod pipeline;
pub mod record;
pub mod scenario;
mod vio;

pub use barriers::TesdfBarrier;
pub use certifier::{FilterModel, TrajectorySettings};
pub use error::PipelineError;
pub use estimation::{EstimatorHealth, GroundTruthState, StateEstimate, StateEstimator};
pub use extent::VehicleExtent;
pub use flight::{
    FREE_SPACE_CLEARANCE_M, FailSafe, FailSafeCounts, Flight, FlightReport, FlightSettings,
    FlightSummary, MarginSource, TickRecord,
};
pub use keyboard::{
    KeyCommand, KeyInput, KeyKind, KeySource, KeyboardCarrot, KeyboardError, KeyboardLink,
    KeyboardOperator, KeyboardSettings, KeyboardStatus, ScriptedKeys, fly_live, live_run_s,
};
#[cfg(feature = "keyboard")]
pub use keyboard::{TerminalKeys, key_input};
pub use operator::{Operator, RandomOperator, Reference, ReplayOperator, ScriptedOperator};
pub use oracle::GroundTruthBarrier;
pub use perception::{MappedPerception, Perception, PerceptionSettings};
pub use pipeline::{Decision, PipelineSettings, SafetyPipeline};
pub use vio::VioEstimator;

pub use cbf_filter;
pub use mav_model::PositionReference;
