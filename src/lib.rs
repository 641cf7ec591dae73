//! `teleop-safety`: the on-board integration of the safe-teleoperation workspace.
//!
//! What a robot runs between its operator and its position controller: the perceptive safety
//! filter of the paper, wired from the workspace's crates. The robot's drivers feed it what a
//! robot has (IMU samples, stereo images or feature tracks, depth images, an estimate and its
//! health); at each filter tick [`SafetyPipeline::certify`] turns the operator's reference
//! into the reference to fly, or into a hold.
//!
//! - [`StateEstimator`]: where the state comes from ([`VioEstimator`]: the stereo VIO of
//!   `vio-core`; or the robot's own, e.g. its autopilot's EKF).
//! - [`Perception`]: the barrier `h(x)` the filter certifies against ([`MappedPerception`]:
//!   depth images into the occupancy map of `occmap-octree`, and its TESDF from `tesdf`; or
//!   any [`cbf_filter::Barrier`] the robot has, e.g. an analytic one).
//! - [`SafetyPipeline`]: the certification ([`FilterModel`]: the flight each reference causes,
//!   the default, or the paper's CBF QP), the vehicle's extent ([`VehicleExtent`]) and the
//!   fail-safe ([`FailSafe`]: hold when the estimate is untrusted or stale, the map stale, or
//!   the filter infeasible).
//!
//! The crate knows no simulator: `teleop-sim` drives it from simulated sensors, as a robot's
//! drivers would, and its normal dependencies hold no renderer, no collision geometry and no
//! terminal library.
//!
//! ```
//! use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
//! use sensor_types::{DepthImage, PinholeCamera};
//! use teleop_safety::{
//!     EstimatorHealth, MappedPerception, Perception, PerceptionSettings, PipelineSettings,
//!     PositionReference, SafetyPipeline, StateEstimate,
//! };
//!
//! // The robot stands at its take-off point; the map knows only the take-off area.
//! let start = Vector3::new(0.0, 0.0, 1.0);
//! let mut perception = MappedPerception::new(&start, PerceptionSettings::default())?;
//! // Its depth camera looks along world x and sees a wall 2 m ahead (depth in metres).
//! let camera = PinholeCamera::d455_like().scaled(0.25);
//! let depth = DepthImage::new(camera.width, camera.height, 2.0);
//! let look_along_x = UnitQuaternion::from_basis_unchecked(&[
//!     -Vector3::y(), -Vector3::z(), Vector3::x(),
//! ]);
//! let t_w_c = Isometry3::from_parts(Translation3::from(start), look_along_x);
//! perception.push_depth(0.0, &depth, &camera, &t_w_c)?;
//! // Its estimator says where it is.
//! let estimate = StateEstimate {
//!     position_w: start,
//!     velocity_w: Vector3::zeros(),
//!     q_w_b: UnitQuaternion::identity(),
//!     acceleration_w: None,
//!     based_on_s: 0.0,
//! };
//! let mut pipeline = SafetyPipeline::new(PipelineSettings::default())?;
//! // A reference 1 m ahead, in the free space the camera saw, flies as asked...
//! let ahead = PositionReference::new(start + Vector3::new(1.0, 0.0, 0.0), 0.0);
//! let d = pipeline.certify(0.0, &ahead, Some(&estimate), &EstimatorHealth::Trusted, &mut perception)?;
//! assert_eq!(d.applied_w, ahead.position_w);
//! // ...one through the wall stops short of it.
//! let through = PositionReference::new(start + Vector3::new(3.0, 0.0, 0.0), 0.0);
//! let d = pipeline.certify(1.0 / 60.0, &through, Some(&estimate), &EstimatorHealth::Trusted, &mut perception)?;
//! assert!(d.applied_w.x < 2.0 - 0.19 && d.applied_h_m >= 0.0);
//! # Ok::<(), teleop_safety::PipelineError>(())
//! ```

mod barriers;
mod certifier;
mod error;
mod estimation;
mod extent;
mod perception;
mod pipeline;
mod slam;
mod vio;

pub use barriers::TesdfBarrier;
pub use certifier::{FilterModel, TrajectorySettings};
pub use error::PipelineError;
pub use estimation::{EstimatorHealth, StateEstimate, StateEstimator};
pub use extent::VehicleExtent;
pub use perception::{MappedPerception, Perception, PerceptionSettings};
pub use pipeline::{Decision, FailSafe, MarginSource, PipelineSettings, SafetyPipeline};
pub use slam::GlobalMap;
pub use vio::{VioEstimator, VioThreading};

pub use cbf_filter;
pub use mav_model::PositionReference;

/// The README's examples, run as doc tests.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
