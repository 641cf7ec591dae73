//! The bridge without its sockets: MAVLink messages in (with their receive times), the
//! messages to send out at each filter tick. [`crate::run`] wires it to the links.

use mavlink::MavHeader;
use mavlink::dialects::common::{
    self, MavAutopilot, MavFrame, MavMessage, MavModeFlag, MavSeverity, MavState, MavType,
    PositionTargetTypemask,
};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use teleop_safety::{
    Decision, EstimatorHealth, Perception, PositionReference, SafetyPipeline, StateEstimate,
};

use crate::frames::{
    ned_from_frd, ned_from_world, ned_yaw_from_world, world_attitude_from_ned, world_from_ned,
    world_yaw_from_ned,
};
use crate::obstacle::{SECTOR_DEG, sector_distances_cm};
use crate::settings::{BridgeSettings, HOLD_ENDED_TEXT, Hold, LinkRole};
use crate::sticks::{StickCarrot, Sticks};
use crate::{BridgeError, Counters};

/// What one filter tick decided and sends.
#[derive(Clone, Debug)]
#[must_use]
pub struct Tick {
    /// The pipeline's decision (`None` before the autopilot sent any state: nothing is sent).
    pub decision: Option<Decision>,
    /// Why the vehicle is held, if it is.
    pub hold: Option<Hold>,
    /// The messages to send, with their links.
    pub messages: Vec<(LinkRole, MavMessage)>,
}

#[derive(Clone, Copy, Debug)]
enum OperatorInput {
    Sticks,
    Setpoint(PositionReference),
}

/// The state the autopilot reported, kept as received.
#[derive(Clone, Copy, Debug, Default)]
struct AutopilotState {
    heartbeat_s: Option<f64>,
    odometry: Option<StateEstimate>,
    odometry_failed: bool,
    local_position: Option<(f64, Vector3<f64>, Vector3<f64>)>,
    attitude: Option<(f64, UnitQuaternion<f64>)>,
}

/// The MAVLink bridge's logic: the autopilot's state and the operator's input in, the
/// certified setpoint (and obstacle distances, status texts, heartbeats) out.
pub struct Bridge {
    settings: BridgeSettings,
    pipeline: SafetyPipeline,
    carrot: StickCarrot,
    /// The newest sticks.
    sticks: Sticks,
    /// Whether the operator's input flew at the last tick.
    operator_active: bool,
    autopilot: AutopilotState,
    operator_s: Option<f64>,
    operator_input: Option<OperatorInput>,
    /// The operator hold's reference, latched when the hold began.
    held_reference: Option<PositionReference>,
    last_hold: Option<Hold>,
    /// When the hold's text is said again.
    hold_text_due_s: f64,
    /// Whether the ground station has been heard from.
    gcs_heard: bool,
    /// The heading of the last setpoint sent.
    last_yaw_rad: Option<f64>,
    next_heartbeat_s: f64,
    next_obstacle_s: f64,
    boot_s: f64,
    counters: Counters,
}

impl Bridge {
    /// A bridge with the given settings; `t0_s` is the bridge's boot time on its clock (the
    /// `time_boot_ms` of what it sends counts from it).
    ///
    /// # Errors
    /// The settings' and the pipeline's settings errors.
    pub fn new(settings: BridgeSettings, t0_s: f64) -> Result<Self, BridgeError> {
        settings.validate()?;
        Ok(Self {
            pipeline: SafetyPipeline::new(settings.pipeline.clone())?,
            carrot: StickCarrot::new(
                settings.sticks.clone(),
                PositionReference::new(Vector3::zeros(), 0.0),
            ),
            sticks: Sticks::default(),
            operator_active: false,
            autopilot: AutopilotState::default(),
            operator_s: None,
            operator_input: None,
            held_reference: None,
            last_hold: None,
            last_yaw_rad: None,
            hold_text_due_s: t0_s,
            gcs_heard: false,
            next_heartbeat_s: t0_s,
            next_obstacle_s: t0_s,
            boot_s: t0_s,
            counters: Counters::default(),
            settings,
        })
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &BridgeSettings {
        &self.settings
    }

    /// What was received and what became of it.
    #[must_use]
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The decoder's counts are kept here too.
    pub fn counters_mut(&mut self) -> &mut Counters {
        &mut self.counters
    }

    /// One decoded message, received at `t_s`. Messages are told apart by their sender's
    /// ids, whichever link they came over (a router may bring the ground station's over the
    /// autopilot's link). Messages from other systems or components, those addressed to
    /// another system and those the bridge has no use for are counted and dropped; values
    /// that are not finite are dropped too.
    pub fn handle(&mut self, t_s: f64, header: &MavHeader, message: &MavMessage) {
        let s = &self.settings;
        let from_autopilot = header.system_id == u32::from(s.autopilot_system_id)
            && header.component_id == s.autopilot_component_id;
        let from_gcs = header.system_id == u32::from(s.gcs_system_id);
        let for_vehicle = |target: u8| target == s.autopilot_system_id || target == s.system_id;
        if from_gcs && !self.gcs_heard {
            // A ground station heard for the first time hears the hold at the next tick.
            self.gcs_heard = true;
            self.hold_text_due_s = f64::NEG_INFINITY;
        }
        let used = match message {
            MavMessage::HEARTBEAT(_) if from_autopilot => {
                self.autopilot.heartbeat_s = Some(t_s);
                true
            }
            MavMessage::ODOMETRY(m) if from_autopilot => self.odometry(t_s, m),
            MavMessage::LOCAL_POSITION_NED(m) if from_autopilot => {
                let p = Vector3::new(f64::from(m.x), f64::from(m.y), f64::from(m.z));
                let v = Vector3::new(f64::from(m.vx), f64::from(m.vy), f64::from(m.vz));
                let ok = finite(&p) && finite(&v);
                if ok {
                    self.autopilot.local_position =
                        Some((t_s, world_from_ned(&p), world_from_ned(&v)));
                }
                ok
            }
            MavMessage::ATTITUDE(m) if from_autopilot => {
                let q = UnitQuaternion::from_euler_angles(
                    f64::from(m.roll),
                    f64::from(m.pitch),
                    f64::from(m.yaw),
                );
                let ok = [m.roll, m.pitch, m.yaw].iter().all(|a| a.is_finite());
                if ok {
                    self.autopilot.attitude = Some((t_s, world_attitude_from_ned(&q)));
                }
                ok
            }
            MavMessage::MANUAL_CONTROL(m) if from_gcs && for_vehicle(m.target) => {
                let sticks = Sticks::from_axes(m.x, m.y, m.z, m.r, s.sticks.throttle_centre);
                self.operator_s = Some(t_s);
                if matches!(self.operator_input, Some(OperatorInput::Setpoint(_))) {
                    // From setpoints to sticks: the carrot starts on the vehicle.
                    self.operator_active = false;
                }
                self.operator_input = Some(OperatorInput::Sticks);
                self.sticks = sticks;
                // While the operator flies the carrot, it moves from now with these sticks;
                // otherwise it starts on the vehicle at the next tick, with them.
                if self.operator_active {
                    self.carrot.set_sticks(t_s, sticks);
                }
                true
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(m)
                if from_gcs && for_vehicle(m.target_system) =>
            {
                self.gcs_setpoint(t_s, m)
            }
            MavMessage::HEARTBEAT(_) if from_gcs => true,
            _ if !(from_autopilot || from_gcs) => {
                self.counters.other_system += 1;
                return;
            }
            MavMessage::MANUAL_CONTROL(_) | MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) => {
                // Addressed to another system.
                self.counters.other_system += 1;
                return;
            }
            _ => {
                self.counters.unused += 1;
                return;
            }
        };
        if used {
            self.counters.used += 1;
        } else {
            self.counters.unused += 1;
        }
    }

    fn odometry(&mut self, t_s: f64, m: &common::ODOMETRY_DATA) -> bool {
        let p = Vector3::new(f64::from(m.x), f64::from(m.y), f64::from(m.z));
        let v = Vector3::new(f64::from(m.vx), f64::from(m.vy), f64::from(m.vz));
        let q = Quaternion::new(
            f64::from(m.q[0]),
            f64::from(m.q[1]),
            f64::from(m.q[2]),
            f64::from(m.q[3]),
        );
        if !(finite(&p) && finite(&v) && q.coords.iter().all(|c| c.is_finite()))
            || q.norm() < 0.5
            || m.frame_id != MavFrame::MAV_FRAME_LOCAL_NED
        {
            return false;
        }
        let q_ned_frd = UnitQuaternion::from_quaternion(q);
        let v_ned = match m.child_frame_id {
            MavFrame::MAV_FRAME_BODY_FRD => ned_from_frd(&q_ned_frd, &v),
            MavFrame::MAV_FRAME_LOCAL_NED => v,
            _ => return false,
        };
        self.autopilot.odometry = Some(StateEstimate {
            position_w: world_from_ned(&p),
            velocity_w: world_from_ned(&v_ned),
            q_w_b: world_attitude_from_ned(&q_ned_frd),
            acceleration_w: None,
            based_on_s: t_s,
        });
        self.autopilot.odometry_failed = m.quality < 0;
        true
    }

    fn gcs_setpoint(&mut self, t_s: f64, m: &common::SET_POSITION_TARGET_LOCAL_NED_DATA) -> bool {
        let p = Vector3::new(f64::from(m.x), f64::from(m.y), f64::from(m.z));
        let position_ignored = m.type_mask.intersects(
            PositionTargetTypemask::POSITION_TARGET_TYPEMASK_X_IGNORE
                | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Y_IGNORE
                | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Z_IGNORE,
        );
        if m.coordinate_frame != MavFrame::MAV_FRAME_LOCAL_NED || position_ignored || !finite(&p) {
            return false;
        }
        let yaw_w = if m
            .type_mask
            .contains(PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE)
            || !m.yaw.is_finite()
        {
            None
        } else {
            Some(world_yaw_from_ned(f64::from(m.yaw)))
        };
        let yaw_rad = yaw_w
            .or_else(|| self.estimate().map(|e| e.q_w_b.euler_angles().2))
            .unwrap_or(0.0);
        self.operator_s = Some(t_s);
        self.operator_input = Some(OperatorInput::Setpoint(PositionReference::new(
            world_from_ned(&p),
            yaw_rad,
        )));
        true
    }

    /// The autopilot's newest state in our world frame: its `ODOMETRY`, or else its
    /// `LOCAL_POSITION_NED` with its `ATTITUDE` (as old as the older of the two).
    #[must_use]
    pub fn estimate(&self) -> Option<StateEstimate> {
        let a = &self.autopilot;
        let from_parts = match (a.local_position, a.attitude) {
            (Some((tp, p, v)), Some((tq, q))) => Some(StateEstimate {
                position_w: p,
                velocity_w: v,
                q_w_b: q,
                acceleration_w: None,
                based_on_s: tp.min(tq),
            }),
            _ => None,
        };
        match (a.odometry, from_parts) {
            (Some(o), Some(p)) => Some(if o.based_on_s >= p.based_on_s { o } else { p }),
            (o, p) => o.or(p),
        }
    }

    /// Whether the autopilot's state can be trusted at `t_s`: its heartbeat is recent and its
    /// odometry does not say it failed.
    #[must_use]
    pub fn health(&self, t_s: f64) -> EstimatorHealth {
        match self.autopilot.heartbeat_s {
            None => EstimatorHealth::Untrusted("no autopilot heartbeat yet".into()),
            Some(h) if t_s - h > self.settings.heartbeat_timeout_s => {
                EstimatorHealth::Untrusted("autopilot heartbeat lost".into())
            }
            _ if self.autopilot.odometry_failed => {
                EstimatorHealth::Untrusted("autopilot odometry failed (quality -1)".into())
            }
            _ => EstimatorHealth::Trusted,
        }
    }

    fn autopilot_lost(&self, t_s: f64) -> bool {
        self.autopilot
            .heartbeat_s
            .is_none_or(|h| t_s - h > self.settings.heartbeat_timeout_s)
    }

    /// One filter tick at `t_s`: the operator's reference (the stick carrot, or the ground
    /// station's setpoint; a hold where the vehicle was when the operator went quiet),
    /// certified against `perception`; the setpoint to send, and the obstacle distances,
    /// status texts and heartbeat due. Before the autopilot sent a state (one younger than the
    /// pipeline's `max_state_age_s`, for the first setpoint) nothing is certified and no
    /// setpoint is sent (there is nowhere known to hold).
    ///
    /// # Errors
    /// The pipeline's errors (non-finite data).
    pub fn tick(&mut self, t_s: f64, perception: &mut dyn Perception) -> Result<Tick, BridgeError> {
        let mut messages = Vec::new();
        if t_s >= self.next_heartbeat_s {
            self.next_heartbeat_s = next_due(
                self.next_heartbeat_s,
                t_s,
                1.0 / self.settings.heartbeat_rate_hz,
            );
            let hb = self.heartbeat();
            messages.push((LinkRole::Autopilot, hb.clone()));
            messages.push((LinkRole::GroundStation, hb));
        }
        // Before the first setpoint there is nothing to hold but the state itself: none is
        // made from a state older than the pipeline allows.
        let max_age_s = self.settings.pipeline.max_state_age_s;
        let Some(estimate) = self
            .estimate()
            .filter(|e| self.last_yaw_rad.is_some() || t_s - e.based_on_s <= max_age_s)
        else {
            return Ok(Tick {
                decision: None,
                hold: None,
                messages,
            });
        };
        let health = self.health(t_s);
        let fresh = self
            .operator_s
            .is_some_and(|t| t_s - t <= self.settings.operator_timeout_s);
        let estimated_yaw = estimate.q_w_b.euler_angles().2;
        let reference = if fresh {
            if !self.operator_active {
                // The operator (back) at the sticks: the carrot starts on the vehicle.
                let yaw = self.last_yaw_rad.unwrap_or(estimated_yaw);
                self.carrot
                    .reset(PositionReference::new(estimate.position_w, yaw));
                self.carrot.set_sticks(t_s, self.sticks);
                self.operator_active = true;
            }
            self.held_reference = None;
            match self.operator_input {
                Some(OperatorInput::Setpoint(r)) => r,
                _ => self.carrot.reference(t_s, &estimate.position_w),
            }
        } else {
            self.operator_active = false;
            *self.held_reference.get_or_insert_with(|| {
                PositionReference::new(
                    estimate.position_w,
                    self.last_yaw_rad.unwrap_or(estimated_yaw),
                )
            })
        };
        let decision =
            self.pipeline
                .certify(t_s, &reference, Some(&estimate), &health, perception)?;
        self.last_yaw_rad = Some(decision.applied_yaw_rad);
        let hold = if self.autopilot_lost(t_s) {
            Some(Hold::AutopilotLost)
        } else if let Some(f) = decision.fail_safe {
            Some(Hold::Pipeline(f))
        } else if !fresh {
            Some(if self.operator_s.is_some() {
                Hold::OperatorLost
            } else {
                Hold::NoOperator
            })
        } else {
            None
        };
        let repeat_due = hold.is_some() && t_s >= self.hold_text_due_s;
        if hold != self.last_hold || repeat_due {
            self.hold_text_due_s = t_s + self.settings.hold_text_repeat_s;
            let (severity, text) = match hold {
                Some(h) => (MavSeverity::MAV_SEVERITY_WARNING, h.text()),
                None => (MavSeverity::MAV_SEVERITY_INFO, HOLD_ENDED_TEXT),
            };
            let st = status_text(severity, text);
            messages.push((LinkRole::GroundStation, st.clone()));
            messages.push((LinkRole::Autopilot, st));
            self.last_hold = hold;
        }
        messages.push((LinkRole::Autopilot, self.setpoint(t_s, &decision)));
        if let Some(o) = &self.settings.obstacle
            && t_s >= self.next_obstacle_s
        {
            self.next_obstacle_s = next_due(self.next_obstacle_s, t_s, 1.0 / o.rate_hz);
            let distances = sector_distances_cm(&*perception, &estimate.position_w, o);
            messages.push((
                LinkRole::Autopilot,
                MavMessage::OBSTACLE_DISTANCE(common::OBSTACLE_DISTANCE_DATA {
                    time_usec: self.since_boot_us(t_s),
                    distances,
                    min_distance: o.min_distance_cm(),
                    max_distance: o.max_distance_cm(),
                    sensor_type: common::MavDistanceSensor::MAV_DISTANCE_SENSOR_UNKNOWN,
                    increment: SECTOR_DEG as u8,
                    increment_f: SECTOR_DEG as f32,
                    angle_offset: 0.0,
                    frame: MavFrame::MAV_FRAME_LOCAL_NED,
                }),
            ));
        }
        Ok(Tick {
            decision: Some(decision),
            hold,
            messages,
        })
    }

    fn since_boot_us(&self, t_s: f64) -> u64 {
        ((t_s - self.boot_s).max(0.0) * 1e6) as u64
    }

    /// The certified reference as `SET_POSITION_TARGET_LOCAL_NED` (position and yaw; the
    /// velocities, accelerations and yaw rate ignored).
    fn setpoint(&self, t_s: f64, decision: &Decision) -> MavMessage {
        let p = ned_from_world(&decision.applied_w);
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(common::SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: (self.since_boot_us(t_s) / 1000) as u32,
            target_system: self.settings.autopilot_system_id,
            target_component: self.settings.autopilot_component_id,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            type_mask: setpoint_type_mask(),
            x: p.x as f32,
            y: p.y as f32,
            z: p.z as f32,
            yaw: ned_yaw_from_world(decision.applied_yaw_rad) as f32,
            ..Default::default()
        })
    }

    fn heartbeat(&self) -> MavMessage {
        MavMessage::HEARTBEAT(common::HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }
}

/// The type mask of our setpoints: position and yaw flown, velocity, acceleration and yaw
/// rate ignored.
#[must_use]
pub fn setpoint_type_mask() -> PositionTargetTypemask {
    PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VY_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VZ_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AX_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AY_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
}

/// A `STATUSTEXT` (cut to its 50 bytes).
#[must_use]
pub fn status_text(severity: MavSeverity, text: &str) -> MavMessage {
    let mut bytes = [0u8; 50];
    for (b, c) in bytes.iter_mut().zip(text.bytes()) {
        *b = c;
    }
    MavMessage::STATUSTEXT(common::STATUSTEXT_DATA {
        severity,
        text: bytes.into(),
        id: 0,
        chunk_seq: 0,
    })
}

/// The next time a message of `period_s` is due after the one due at `due_s` went out at
/// `t_s`: on the schedule (so the rate is kept on average between ticks), or a period from now
/// when far behind it.
fn next_due(due_s: f64, t_s: f64, period_s: f64) -> f64 {
    if due_s + period_s > t_s - period_s {
        due_s + period_s
    } else {
        t_s + period_s
    }
}

fn finite(v: &Vector3<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}
