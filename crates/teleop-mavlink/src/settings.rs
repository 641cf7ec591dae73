//! The bridge's settings, its links' roles and its holds.

use teleop_safety::{FailSafe, PipelineSettings};

use crate::BridgeError;
use crate::obstacle::ObstacleSettings;
use crate::sticks::StickSettings;

/// `MAV_COMP_ID_ONBOARD_COMPUTER`: our default component id.
pub const ONBOARD_COMPUTER_COMPONENT_ID: u8 = 191;

/// Settings of a [`Bridge`](crate::Bridge). `Default`: we are system 1, component 191 (an onboard computer
/// beside PX4's autopilot, system 1 component 1); the ground station is system 255; setpoints
/// at 30 Hz; the operator is lost after 0.5 s without `MANUAL_CONTROL` or a setpoint, the
/// autopilot after 3 s without a heartbeat; the safety pipeline's defaults (a state at most
/// 0.1 s old).
#[derive(Clone, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct BridgeSettings {
    /// Our system id (the vehicle's, as a companion computer on it).
    pub system_id: u8,
    /// Our component id (191: `MAV_COMP_ID_ONBOARD_COMPUTER`).
    pub component_id: u8,
    /// The autopilot's system id: its heartbeat and state are listened to, the setpoints
    /// addressed to it; `MANUAL_CONTROL` must target it (or us).
    pub autopilot_system_id: u8,
    /// The autopilot's component id (1: `MAV_COMP_ID_AUTOPILOT1`).
    pub autopilot_component_id: u8,
    /// The ground station's system id (255 for QGroundControl and MAVProxy).
    pub gcs_system_id: u8,
    /// Setpoints a second, Hz (PX4 leaves offboard mode below 2 Hz; ≥ 20 Hz here).
    pub rate_hz: f64,
    /// Hold when neither `MANUAL_CONTROL` nor a setpoint came from the ground station for
    /// this long, s.
    pub operator_timeout_s: f64,
    /// Hold (the estimate is untrusted) when the autopilot's heartbeat is this old, s.
    pub heartbeat_timeout_s: f64,
    /// Our heartbeats a second, Hz.
    pub heartbeat_rate_hz: f64,
    /// While a hold lasts, its `STATUSTEXT` is said again this often, s (and at once when the
    /// ground station is first heard from).
    pub hold_text_repeat_s: f64,
    /// The stick carrot.
    pub sticks: StickSettings,
    /// `OBSTACLE_DISTANCE` to the autopilot; `None` sends none.
    pub obstacle: Option<ObstacleSettings>,
    /// The safety pipeline ([`BridgeSettings::pipeline_at`] the setpoint rate).
    pub pipeline: PipelineSettings,
}

impl Default for BridgeSettings {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: ONBOARD_COMPUTER_COMPONENT_ID,
            autopilot_system_id: 1,
            autopilot_component_id: 1,
            gcs_system_id: 255,
            rate_hz: 30.0,
            operator_timeout_s: 0.5,
            heartbeat_timeout_s: 3.0,
            heartbeat_rate_hz: 1.0,
            hold_text_repeat_s: 5.0,
            sticks: StickSettings::default(),
            obstacle: Some(ObstacleSettings::default()),
            pipeline: Self::pipeline_at(30.0),
        }
    }
}

impl BridgeSettings {
    /// The pipeline's defaults for setpoints at `rate_hz`: a new setpoint reaches the
    /// controller a tick later, so the certification's prediction flies the previous one for
    /// a tick first (`trajectory.latency_s = 1 / rate_hz`; add the link's own delay to it if
    /// it is known).
    #[must_use]
    pub fn pipeline_at(rate_hz: f64) -> PipelineSettings {
        let mut p = PipelineSettings::default();
        p.trajectory.latency_s = 1.0 / rate_hz;
        p
    }

    /// Checks the ranges documented on the fields (the pipeline's are checked when it is
    /// made).
    ///
    /// # Errors
    /// [`BridgeError::InvalidSetting`] naming the first field out of range.
    pub fn validate(&self) -> Result<(), BridgeError> {
        if !(self.rate_hz.is_finite() && (20.0..=1000.0).contains(&self.rate_hz)) {
            return Err(BridgeError::InvalidSetting {
                name: "rate_hz",
                value: self.rate_hz,
                requirement: "in [20, 1000] Hz",
            });
        }
        for (name, value) in [
            ("operator_timeout_s", self.operator_timeout_s),
            ("heartbeat_timeout_s", self.heartbeat_timeout_s),
            ("heartbeat_rate_hz", self.heartbeat_rate_hz),
            ("hold_text_repeat_s", self.hold_text_repeat_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(BridgeError::InvalidSetting {
                    name,
                    value,
                    requirement: "finite and > 0",
                });
            }
        }
        self.sticks.validate()?;
        if let Some(o) = &self.obstacle {
            o.validate()?;
        }
        Ok(())
    }
}

/// Which link a message came from or goes to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinkRole {
    /// The autopilot's link.
    Autopilot,
    /// The ground station's link.
    GroundStation,
}

/// Why the bridge holds the vehicle instead of flying the operator's reference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Hold {
    /// No `MANUAL_CONTROL` or setpoint from the ground station yet.
    NoOperator,
    /// None for [`BridgeSettings::operator_timeout_s`].
    OperatorLost,
    /// The autopilot's heartbeat is older than [`BridgeSettings::heartbeat_timeout_s`].
    AutopilotLost,
    /// The safety pipeline's fail-safe (a stale state, a stale map, an infeasible tick, an
    /// untrusted estimate).
    Pipeline(FailSafe),
}

impl Hold {
    /// The `STATUSTEXT` said when this hold begins.
    #[must_use]
    pub fn text(&self) -> &'static str {
        match self {
            Self::NoOperator => "teleop: hold, no operator yet",
            Self::OperatorLost => "teleop: hold, operator link lost",
            Self::AutopilotLost => "teleop: hold, autopilot heartbeat lost",
            Self::Pipeline(FailSafe::StateStale) => "teleop: hold, autopilot state stale",
            Self::Pipeline(FailSafe::EstimatorUntrusted) => "teleop: hold, state untrusted",
            Self::Pipeline(FailSafe::MapStale) => "teleop: hold, depth map stale",
            Self::Pipeline(FailSafe::Infeasible) => "teleop: hold, no safe reference",
        }
    }
}

/// The `STATUSTEXT` said when a hold ends.
pub const HOLD_ENDED_TEXT: &str = "teleop: hold ended";
