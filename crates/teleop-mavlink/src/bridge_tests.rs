//! The bridge without sockets: what it makes of each message, against truths stated in
//! MAVLink's own terms.
#![allow(clippy::unwrap_used, clippy::float_cmp)]

use std::f64::consts::FRAC_PI_2;

use mavlink::MavHeader;
use mavlink::dialects::common::{self, MavFrame, MavMessage};
use nalgebra::Vector3;
use teleop_safety::{EstimatorHealth, FailSafe, Perception};

use crate::{Bridge, BridgeSettings, Hold, LinkRole, SECTORS};

/// A wall 2 m east of the world origin (world x is east).
struct EastWall;
impl teleop_safety::cbf_filter::Barrier<3> for EastWall {
    fn value_and_gradient(&self, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        (2.0 - p.x, -Vector3::x())
    }
}
impl Perception for EastWall {}

fn header(system_id: u32, component_id: u8) -> MavHeader {
    MavHeader {
        system_id,
        component_id,
        sequence: 0,
    }
}

const AP: MavHeader = MavHeader {
    system_id: 1,
    component_id: 1,
    sequence: 0,
};
const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(common::HEARTBEAT_DATA::default())
}

fn odometry(ned: [f32; 3], yaw_ned: f32) -> common::ODOMETRY_DATA {
    common::ODOMETRY_DATA {
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        x: ned[0],
        y: ned[1],
        z: ned[2],
        q: [(yaw_ned / 2.0).cos(), 0.0, 0.0, (yaw_ned / 2.0).sin()],
        quality: 100,
        ..Default::default()
    }
}

fn setpoints(
    messages: &[(LinkRole, MavMessage)],
) -> Vec<common::SET_POSITION_TARGET_LOCAL_NED_DATA> {
    messages
        .iter()
        .filter_map(|(link, m)| match m {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) => {
                assert_eq!(*link, LinkRole::Autopilot);
                Some(s.clone())
            }
            _ => None,
        })
        .collect()
}

#[test]
fn nothing_is_certified_before_the_first_state_but_the_heartbeat_goes_out() {
    let mut b = Bridge::new(BridgeSettings::default(), 0.0).unwrap();
    b.handle(0.0, &AP, &heartbeat());
    let tick = b.tick(0.0, &mut EastWall).unwrap();
    assert!(tick.decision.is_none() && setpoints(&tick.messages).is_empty());
    let beats: Vec<_> = tick
        .messages
        .iter()
        .filter_map(|(l, m)| match m {
            MavMessage::HEARTBEAT(h) => Some((*l, h.mavtype)),
            _ => None,
        })
        .collect();
    assert_eq!(beats.len(), 2, "to both links");
    assert!(
        beats
            .iter()
            .all(|(_, t)| *t == common::MavType::MAV_TYPE_ONBOARD_CONTROLLER)
    );
    // The next heartbeat is a second later.
    let tick = b.tick(0.5, &mut EastWall).unwrap();
    assert!(
        !tick
            .messages
            .iter()
            .any(|(_, m)| matches!(m, MavMessage::HEARTBEAT(_)))
    );
}

#[test]
fn local_position_and_attitude_make_the_state_as_old_as_the_older() {
    let mut b = Bridge::new(BridgeSettings::default(), 0.0).unwrap();
    let lp = common::LOCAL_POSITION_NED_DATA {
        x: 3.0,
        y: 1.0,
        z: -2.0,
        vx: 0.5,
        ..Default::default()
    };
    let att = common::ATTITUDE_DATA {
        yaw: FRAC_PI_2 as f32,
        ..Default::default()
    };
    b.handle(1.0, &AP, &MavMessage::LOCAL_POSITION_NED(lp));
    assert!(b.estimate().is_none(), "no attitude yet");
    b.handle(1.2, &AP, &MavMessage::ATTITUDE(att));
    let e = b.estimate().unwrap();
    // 3 m north, 1 m east, 2 m up; 0.5 m/s north; facing east (world x).
    assert_eq!(e.position_w, Vector3::new(1.0, 3.0, 2.0));
    assert_eq!(e.velocity_w, Vector3::new(0.0, 0.5, 0.0));
    assert!((e.q_w_b * Vector3::x() - Vector3::x()).norm() < 1e-6);
    assert_eq!(e.based_on_s, 1.0);
}

#[test]
fn odometry_velocity_in_the_body_or_the_local_frame_is_the_same_world_velocity() {
    let mut b = Bridge::new(BridgeSettings::default(), 0.0).unwrap();
    // Facing east, 1 m/s forward = 1 m/s east.
    let mut m = odometry([0.0, 0.0, -1.0], FRAC_PI_2 as f32);
    m.vx = 1.0;
    b.handle(0.0, &AP, &MavMessage::ODOMETRY(m.clone()));
    let body = b.estimate().unwrap().velocity_w;
    m.child_frame_id = MavFrame::MAV_FRAME_LOCAL_NED;
    m.vx = 0.0;
    m.vy = 1.0;
    b.handle(0.1, &AP, &MavMessage::ODOMETRY(m));
    let local = b.estimate().unwrap().velocity_w;
    assert!((body - Vector3::x()).norm() < 1e-6, "{body}");
    assert!((local - Vector3::x()).norm() < 1e-6, "{local}");
    assert_eq!(
        b.estimate().unwrap().position_w,
        Vector3::new(0.0, 0.0, 1.0)
    );
}

#[test]
fn failed_odometry_and_a_silent_autopilot_are_untrusted_and_hold() {
    let mut b = Bridge::new(BridgeSettings::default(), 0.0).unwrap();
    b.handle(0.0, &AP, &heartbeat());
    let mut m = odometry([0.0, 0.0, -1.0], 0.0);
    b.handle(0.0, &AP, &MavMessage::ODOMETRY(m.clone()));
    assert_eq!(b.health(0.0), EstimatorHealth::Trusted);
    m.quality = -1;
    b.handle(0.05, &AP, &MavMessage::ODOMETRY(m.clone()));
    let tick = b.tick(0.05, &mut EastWall).unwrap();
    assert_eq!(
        tick.hold,
        Some(Hold::Pipeline(FailSafe::EstimatorUntrusted))
    );
    m.quality = 100;
    b.handle(3.5, &AP, &MavMessage::ODOMETRY(m));
    let tick = b.tick(3.5, &mut EastWall).unwrap();
    assert_eq!(
        tick.hold,
        Some(Hold::AutopilotLost),
        "the heartbeat is 3.5 s old"
    );
    let texts: Vec<_> = tick
        .messages
        .iter()
        .filter_map(|(_, m)| match m {
            MavMessage::STATUSTEXT(t) => Some(String::from_utf8_lossy(&t.text[..]).into_owned()),
            _ => None,
        })
        .collect();
    assert!(
        texts.iter().all(|t| t.contains("heartbeat lost")) && texts.len() == 2,
        "{texts:?}"
    );
}

#[test]
fn other_systems_and_other_targets_are_counted_and_ignored() {
    let mut b = Bridge::new(BridgeSettings::default(), 0.0).unwrap();
    let sticks = |target| {
        MavMessage::MANUAL_CONTROL(common::MANUAL_CONTROL_DATA {
            target,
            x: 1000,
            z: 500,
            ..Default::default()
        })
    };
    b.handle(0.0, &header(42, 1), &sticks(1));
    b.handle(0.0, &GCS, &sticks(7));
    // The autopilot's system, another component (a camera); a GCS message on the autopilot's
    // link from a system that is no GCS of ours.
    b.handle(0.0, &header(1, 100), &heartbeat());
    b.handle(
        0.0,
        &header(3, 1),
        &MavMessage::ODOMETRY(odometry([0.0; 3], 0.0)),
    );
    // A message we have no use for, from the autopilot.
    b.handle(
        0.0,
        &AP,
        &MavMessage::SYSTEM_TIME(common::SYSTEM_TIME_DATA::default()),
    );
    let c = *b.counters();
    assert_eq!((c.other_system, c.unused, c.used), (4, 1, 0), "{c:?}");
    assert!(b.estimate().is_none());
    assert!(b.health(0.0) != EstimatorHealth::Trusted);
}

#[test]
fn obstacle_distances_see_the_east_wall_at_ten_hertz() {
    let mut b = Bridge::new(BridgeSettings::default(), 0.0).unwrap();
    let mut sent = Vec::new();
    for k in 0..30 {
        let t = f64::from(k) / 30.0;
        b.handle(t, &AP, &heartbeat());
        b.handle(
            t,
            &AP,
            &MavMessage::ODOMETRY(odometry([0.0, 0.5, -1.0], 0.0)),
        );
        let tick = b.tick(t, &mut EastWall).unwrap();
        for (link, m) in tick.messages {
            if let MavMessage::OBSTACLE_DISTANCE(o) = m {
                assert_eq!(link, LinkRole::Autopilot);
                sent.push(o);
            }
        }
    }
    assert!((9..=11).contains(&sent.len()), "{} in 1 s", sent.len());
    let o = &sent[0];
    assert_eq!(o.frame, MavFrame::MAV_FRAME_LOCAL_NED);
    assert_eq!((o.increment, o.increment_f, o.angle_offset), (5, 5.0, 0.0));
    assert_eq!(o.distances.len(), SECTORS);
    // 0.5 m east of the origin: the wall is 1.5 m to the east (bearing 90°, sector 18).
    assert!(
        (i32::from(o.distances[18]) - 150).abs() <= 5,
        "{:?}",
        o.distances
    );
    assert_eq!(o.distances[54], o.max_distance + 1, "west is clear");
}

#[test]
fn a_hold_is_said_when_it_begins_again_every_five_seconds_and_when_it_ends() {
    let mut b = Bridge::new(BridgeSettings::default(), 0.0).unwrap();
    let sticks = MavMessage::MANUAL_CONTROL(common::MANUAL_CONTROL_DATA {
        target: 1,
        z: 500,
        ..Default::default()
    });
    let mut said = Vec::new();
    for k in 0..=360 {
        let t = f64::from(k) / 30.0;
        b.handle(t, &AP, &heartbeat());
        b.handle(
            t,
            &AP,
            &MavMessage::ODOMETRY(odometry([0.0, 0.0, -1.0], 0.0)),
        );
        if t >= 11.0 {
            b.handle(t, &GCS, &sticks);
        }
        let tick = b.tick(t, &mut EastWall).unwrap();
        for (link, m) in tick.messages {
            if let (LinkRole::GroundStation, MavMessage::STATUSTEXT(st)) = (link, m) {
                let text = String::from_utf8_lossy(&st.text[..])
                    .trim_end_matches('\0')
                    .to_owned();
                said.push((t, text));
            }
        }
    }
    let times: Vec<f64> = said
        .iter()
        .map(|(t, _)| (t * 10.0).round() / 10.0)
        .collect();
    assert_eq!(times, [0.0, 5.0, 10.0, 11.0], "{said:?}");
    // A ground station first heard during a hold hears it at the next tick.
    let mut b = Bridge::new(BridgeSettings::default(), 0.0).unwrap();
    let mut texts_at = Vec::new();
    for k in 0..60 {
        let t = f64::from(k) / 30.0;
        b.handle(t, &AP, &heartbeat());
        b.handle(
            t,
            &AP,
            &MavMessage::ODOMETRY(odometry([0.0, 0.0, -1.0], 0.0)),
        );
        if k == 40 {
            b.handle(t, &GCS, &heartbeat());
        }
        let tick = b.tick(t, &mut EastWall).unwrap();
        let to_gcs = |(l, m): &(LinkRole, MavMessage)| {
            *l == LinkRole::GroundStation && matches!(m, MavMessage::STATUSTEXT(_))
        };
        if tick.messages.iter().any(to_gcs) {
            texts_at.push(k);
        }
    }
    assert_eq!(texts_at, [0, 40]);
    assert!(
        said[..3]
            .iter()
            .all(|(_, s)| s == "teleop: hold, no operator yet"),
        "{said:?}"
    );
    assert_eq!(said[3].1, crate::HOLD_ENDED_TEXT);
}
