//! The bridge over 127.0.0.1 against a fake autopilot and a fake ground station written
//! here with the MAVLink definitions alone: the setpoint stream's rate, the NED signs, the hold
//! on operator link loss and on a stale or lost autopilot, foreign traffic ignored.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use mavlink::MavHeader;
use mavlink::dialects::common::{self, MavFrame, MavMessage};
use nalgebra::Vector3;
use teleop_mavlink::{
    Bridge, BridgeSettings, Counters, FrameDecoder, NoDepth, RunReport, UdpLink, encode,
};
use teleop_safety::Perception;

/// Free space: the inside of a 6 m ball around the world origin (`h` its distance to the
/// ball's surface), so that every reference in these tests passes untouched.
struct Room;
impl teleop_safety::cbf_filter::Barrier<3> for Room {
    fn value_and_gradient(&self, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        let n = p.norm().max(1e-9);
        (6.0 - n, -p / n)
    }
}
impl Perception for Room {}

/// A setpoint as the autopilot received it (NED) and when.
#[derive(Clone, Copy, Debug)]
struct Received {
    t_s: f64,
    ned: [f32; 3],
    yaw: f32,
}

/// What the fake ground station does at a time.
#[derive(Clone, Copy, Debug)]
enum Operator {
    Silent,
    Sticks { x: i16, y: i16, z: i16, r: i16 },
    Setpoint { ned: [f32; 3], yaw: f32 },
}

struct Script {
    /// The ground station's input over time.
    operator: fn(f64) -> Operator,
    /// The autopilot sends `ODOMETRY` until then, s.
    odometry_until_s: f64,
    /// And its heartbeat until then, s.
    heartbeat_until_s: f64,
    /// The run's length, s.
    duration_s: f64,
    /// Foreign traffic (another system's sticks, broken frames) every tick of the gcs.
    intruder: bool,
}

struct Outcome {
    setpoints: Vec<Received>,
    texts: Vec<(f64, String)>,
    report: RunReport,
}

const START_NED: [f64; 3] = [1.0, 2.0, -1.5];
const START_YAW_NED: f64 = 0.0;
const TAU_S: f64 = 0.2;

fn header(system_id: u8, component_id: u8) -> MavHeader {
    MavHeader {
        system_id: u32::from(system_id),
        component_id,
        sequence: 0,
    }
}

/// Flies `script`: the bridge (Room barrier, no depth) in a thread, the fake autopilot (a
/// first-order vehicle following the setpoints) and ground station here.
fn fly(settings: BridgeSettings, script: &Script) -> Outcome {
    let timeout = Duration::from_millis(20);
    let ap_link = UdpLink::open(&"udpin:127.0.0.1:0".parse().unwrap(), timeout).unwrap();
    let gcs_link = UdpLink::open(&"udpin:127.0.0.1:0".parse().unwrap(), timeout).unwrap();
    let ap_addr = ap_link.local_addr().unwrap();
    let gcs_addr = gcs_link.local_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let duration = Duration::from_secs_f64(script.duration_s);
    let bridge_thread = {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || {
            let mut bridge = Bridge::new(settings, 0.0).unwrap();
            teleop_mavlink::run(
                &mut bridge,
                &ap_link,
                Some(&gcs_link),
                &mut Room,
                &mut NoDepth,
                &stop,
                Some(duration),
            )
            .unwrap()
        })
    };
    let ap = UdpSocket::bind("127.0.0.1:0").unwrap();
    let gcs = UdpSocket::bind("127.0.0.1:0").unwrap();
    ap.set_nonblocking(true).unwrap();
    gcs.set_nonblocking(true).unwrap();
    let (ap_h, gcs_h, intruder_h) = (header(1, 1), header(255, 190), header(42, 1));
    let mut p = Vector3::from(START_NED);
    let mut yaw = START_YAW_NED;
    let mut target: Option<(Vector3<f64>, f64)> = None;
    let mut setpoints = Vec::new();
    let mut texts = Vec::new();
    let mut decoder = FrameDecoder::new();
    let mut counts = Counters::default();
    let start = Instant::now();
    let (mut next_odom, mut next_hb, mut next_gcs, mut last) = (0.0, 0.0, 0.0, 0.0);
    let mut next_gcs_hb = 0.0;
    let mut buf = [0u8; 2048];
    while start.elapsed().as_secs_f64() < script.duration_s {
        let t = start.elapsed().as_secs_f64();
        while let Ok(n) = ap.recv(&mut buf) {
            for f in decoder.decode_datagram(&buf[..n], &mut counts) {
                if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(m) = f.message {
                    assert_eq!(m.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
                    assert_eq!((m.target_system, m.target_component), (1, 1));
                    assert_eq!((f.header.system_id, f.header.component_id), (1, 191));
                    setpoints.push(Received {
                        t_s: t,
                        ned: [m.x, m.y, m.z],
                        yaw: m.yaw,
                    });
                    target = Some((
                        Vector3::new(f64::from(m.x), f64::from(m.y), f64::from(m.z)),
                        f64::from(m.yaw),
                    ));
                }
            }
        }
        while let Ok(n) = gcs.recv(&mut buf) {
            for f in decoder.decode_datagram(&buf[..n], &mut counts) {
                if let MavMessage::STATUSTEXT(m) = f.message {
                    let text: Vec<u8> = m.text.iter().copied().take_while(|&b| b != 0).collect();
                    texts.push((t, String::from_utf8_lossy(&text).into_owned()));
                }
            }
        }
        // The vehicle: first order towards the setpoint.
        let dt = t - last;
        last = t;
        if let Some((sp, sp_yaw)) = target {
            p += (sp - p) * (dt / TAU_S).min(1.0);
            yaw += (sp_yaw - yaw) * (dt / TAU_S).min(1.0);
        }
        let send = |sock: &UdpSocket, to, h, m: &MavMessage| {
            let _ = sock.send_to(&encode(h, m), to);
        };
        if t < script.heartbeat_until_s && t >= next_hb {
            next_hb += 0.25;
            send(
                &ap,
                ap_addr,
                ap_h,
                &MavMessage::HEARTBEAT(common::HEARTBEAT_DATA::default()),
            );
        }
        if t >= next_gcs_hb {
            // The ground station's own heartbeat, as a ground station sends it.
            next_gcs_hb += 1.0;
            send(
                &gcs,
                gcs_addr,
                gcs_h,
                &MavMessage::HEARTBEAT(common::HEARTBEAT_DATA::default()),
            );
        }
        if t < script.odometry_until_s && t >= next_odom {
            next_odom += 0.02;
            let q = [(yaw / 2.0).cos() as f32, 0.0, 0.0, (yaw / 2.0).sin() as f32];
            let odom = common::ODOMETRY_DATA {
                frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
                child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                x: p.x as f32,
                y: p.y as f32,
                z: p.z as f32,
                q,
                quality: 100,
                ..Default::default()
            };
            send(&ap, ap_addr, ap_h, &MavMessage::ODOMETRY(odom));
        }
        if t >= next_gcs {
            next_gcs += 0.05;
            match (script.operator)(t) {
                Operator::Silent => {}
                Operator::Sticks { x, y, z, r } => {
                    let m = common::MANUAL_CONTROL_DATA {
                        target: 1,
                        x,
                        y,
                        z,
                        r,
                        ..Default::default()
                    };
                    send(&gcs, gcs_addr, gcs_h, &MavMessage::MANUAL_CONTROL(m));
                }
                Operator::Setpoint { ned, yaw } => {
                    let m = common::SET_POSITION_TARGET_LOCAL_NED_DATA {
                        target_system: 1,
                        target_component: 1,
                        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
                        type_mask: teleop_mavlink::setpoint_type_mask(),
                        x: ned[0],
                        y: ned[1],
                        z: ned[2],
                        yaw,
                        ..Default::default()
                    };
                    send(
                        &gcs,
                        gcs_addr,
                        gcs_h,
                        &MavMessage::SET_POSITION_TARGET_LOCAL_NED(m),
                    );
                }
            }
            if script.intruder {
                // Another system's sticks, full back and down; a frame with a broken CRC;
                // bytes that are no frame.
                let m = common::MANUAL_CONTROL_DATA {
                    target: 1,
                    x: -1000,
                    z: 0,
                    ..Default::default()
                };
                let frame = encode(intruder_h, &MavMessage::MANUAL_CONTROL(m));
                let _ = gcs.send_to(&frame, gcs_addr);
                let mut broken = frame.clone();
                let last = broken.len() - 1;
                broken[last] ^= 0x5A;
                let _ = gcs.send_to(&broken, gcs_addr);
                let _ = gcs.send_to(b"\x00\x01\x02 not mavlink", gcs_addr);
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let report = bridge_thread.join().unwrap();
    Outcome {
        setpoints,
        texts,
        report,
    }
}

fn settings() -> BridgeSettings {
    BridgeSettings {
        obstacle: None,
        ..BridgeSettings::default()
    }
}

fn between(o: &Outcome, from_s: f64, to_s: f64) -> Vec<Received> {
    o.setpoints
        .iter()
        .copied()
        .filter(|s| s.t_s >= from_s && s.t_s < to_s)
        .collect()
}

fn rate_hz(s: &[Received]) -> f64 {
    (s.len() - 1) as f64 / (s[s.len() - 1].t_s - s[0].t_s)
}

#[test]
fn setpoints_stream_at_the_filter_rate_and_a_gcs_setpoint_passes_untouched() {
    // The ground station asks for a point 0.3 m north, 0.2 m east and 0.2 m up, yaw 0.5.
    let script = Script {
        operator: |t| {
            if t < 0.5 {
                Operator::Silent
            } else {
                Operator::Setpoint {
                    ned: [1.3, 2.2, -1.7],
                    yaw: 0.5,
                }
            }
        },
        odometry_until_s: f64::INFINITY,
        heartbeat_until_s: f64::INFINITY,
        duration_s: 2.0,
        intruder: true,
    };
    let o = fly(settings(), &script);
    let all = between(&o, 0.2, 2.0);
    let rate = rate_hz(&all);
    let max_gap = all
        .windows(2)
        .map(|w| w[1].t_s - w[0].t_s)
        .fold(0.0, f64::max);
    println!(
        "setpoint rate {rate:.1} Hz, largest gap {max_gap:.3} s, {:?}",
        o.report.counters
    );
    assert!(rate >= 25.0, "{rate} Hz");
    assert!(max_gap < 0.2, "{max_gap} s");
    // Before the operator: holding where the vehicle is (NED in, NED out).
    let early = between(&o, 0.1, 0.45);
    assert!(!early.is_empty());
    for s in &early {
        assert!((f64::from(s.ned[2]) - START_NED[2]).abs() < 1e-5, "{s:?}");
        assert!((f64::from(s.ned[0]) - START_NED[0]).abs() < 1e-5, "{s:?}");
    }
    // The ground station's setpoint, both frame conversions on its way: untouched.
    let late = between(&o, 0.8, 2.0);
    assert!(!late.is_empty());
    for s in &late {
        for (got, want) in s.ned.iter().zip([1.3f32, 2.2, -1.7]) {
            assert!((got - want).abs() < 1e-5, "{s:?}");
        }
        assert!((s.yaw - 0.5).abs() < 1e-5, "{s:?}");
    }
    // The intruder's sticks were ignored (they would have flown backwards), its broken frames
    // and garbage counted.
    let c = o.report.counters;
    assert!(
        c.other_system >= 20 && c.bad_crc >= 20 && c.malformed >= 20,
        "{c:?}"
    );
    assert!(
        o.texts.iter().any(|(_, t)| t.contains("no operator yet")),
        "{:?}",
        o.texts
    );
    assert!(
        o.texts.iter().any(|(_, t)| t.contains("hold ended")),
        "{:?}",
        o.texts
    );
}

#[test]
fn sticks_move_the_setpoint_with_ned_signs_up_is_negative_z() {
    // Facing north (NED yaw 0): forward stick is +x_ned, right stick +y_ned, throttle up is
    // −z_ned, the yaw stick (clockwise +) turns NED yaw +.
    let script = Script {
        operator: |t| match t {
            t if t < 0.3 => Operator::Silent,
            t if t < 1.0 => Operator::Sticks {
                x: 1000,
                y: 0,
                z: 500,
                r: 0,
            },
            t if t < 1.7 => Operator::Sticks {
                x: 0,
                y: 1000,
                z: 1000,
                r: 0,
            },
            _ => Operator::Sticks {
                x: 0,
                y: 0,
                z: 500,
                r: 1000,
            },
        },
        odometry_until_s: f64::INFINITY,
        heartbeat_until_s: f64::INFINITY,
        duration_s: 2.4,
        intruder: false,
    };
    let o = fly(settings(), &script);
    let at = |t: f64| *o.setpoints.iter().rev().find(|s| s.t_s <= t).unwrap();
    let (a, b, c, d) = (at(0.35), at(0.95), at(1.65), at(2.35));
    println!("{a:?}\n{b:?}\n{c:?}\n{d:?}");
    // Forward: north, 0.5 m/s for about 0.6 s.
    assert!(b.ned[0] - a.ned[0] > 0.15, "{a:?} {b:?}");
    assert!((b.ned[1] - a.ned[1]).abs() < 0.02 && (b.ned[2] - a.ned[2]).abs() < 0.02);
    // Right and up: east, and z decreasing.
    assert!(c.ned[1] - b.ned[1] > 0.15, "{b:?} {c:?}");
    assert!(c.ned[2] - b.ned[2] < -0.1, "{b:?} {c:?}");
    // Clockwise: the NED yaw grows, 45°/s.
    assert!(d.yaw - c.yaw > 0.3, "{c:?} {d:?}");
}

#[test]
fn the_vehicle_holds_when_the_operator_link_is_lost() {
    let script = Script {
        operator: |t| {
            if t < 1.2 {
                Operator::Sticks {
                    x: 1000,
                    y: 0,
                    z: 500,
                    r: 0,
                }
            } else {
                Operator::Silent
            }
        },
        odometry_until_s: f64::INFINITY,
        heartbeat_until_s: f64::INFINITY,
        duration_s: 2.6,
        intruder: false,
    };
    let o = fly(settings(), &script);
    // Moving while the sticks come...
    let moving = between(&o, 0.3, 1.2);
    assert!(
        moving[moving.len() - 1].ned[0] - moving[0].ned[0] > 0.2,
        "{moving:?}"
    );
    // ...held still from 0.5 s after the last one (plus a tick), where the vehicle was.
    let held = between(&o, 1.2 + 0.5 + 0.1, 2.6);
    assert!(held.len() > 15);
    assert!(
        held.iter()
            .all(|s| s.ned == held[0].ned && s.yaw == held[0].yaw),
        "{held:?}"
    );
    let lost = o
        .texts
        .iter()
        .find(|(_, t)| t.contains("operator link lost"));
    let (t_lost, _) = lost.unwrap_or_else(|| panic!("{:?}", o.texts));
    println!(
        "operator lost said {:.3} s after the last sticks",
        t_lost - 1.2
    );
    assert!(
        *t_lost > 1.2 + 0.45 && *t_lost < 1.2 + 0.5 + 0.25,
        "{t_lost}"
    );
}

#[test]
fn stale_state_and_a_lost_autopilot_hold_the_last_certified_setpoint() {
    let script = Script {
        operator: |t| {
            if t < 0.2 {
                Operator::Silent
            } else {
                Operator::Sticks {
                    x: 1000,
                    y: 0,
                    z: 500,
                    r: 0,
                }
            }
        },
        odometry_until_s: 1.0,
        heartbeat_until_s: 1.5,
        duration_s: 2.6,
        intruder: false,
    };
    let s = BridgeSettings {
        heartbeat_timeout_s: 0.5,
        ..settings()
    };
    let o = fly(s, &script);
    // The last state arrived just before 1.0 s; the pipeline allows 0.1 s: nothing after
    // 1.1 s (plus a tick) may differ from what was sent then, though the sticks still push.
    let fresh = between(&o, 0.9, 1.0 + 0.1 + 0.04);
    let after = between(&o, 1.0 + 0.1 + 0.05, 2.6);
    assert!(!fresh.is_empty() && after.len() > 20);
    assert!(after.iter().all(|s| s.ned == after[0].ned), "{after:?}");
    // What is held is a setpoint certified while the state was fresh, and the sticks had
    // moved the vehicle on by then.
    assert!(
        fresh.iter().any(|s| s.ned == after[0].ned),
        "{fresh:?} {:?}",
        after[0]
    );
    assert!(
        after[0].ned[0] > START_NED[0] as f32 + 0.2,
        "{:?}",
        after[0]
    );
    let said = |what: &str| {
        o.texts
            .iter()
            .find(|(_, t)| t.contains(what))
            .map(|(t, _)| *t)
    };
    let stale = said("state stale").unwrap_or_else(|| panic!("{:?}", o.texts));
    let lost = said("heartbeat lost").unwrap_or_else(|| panic!("{:?}", o.texts));
    println!("stale said at {stale:.3} s, heartbeat lost at {lost:.3} s");
    assert!(stale > 1.0 && stale < 1.25, "{stale}");
    // The last heartbeat went out at 1.25 s at the latest; lost 0.5 s later.
    assert!(lost > 1.5 && lost < 2.1, "{lost}");
}
