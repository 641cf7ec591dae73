//! End to end against an independent MAVLink peer: `tests/pymavlink_peer.py` (pymavlink)
//! plays a first-order autopilot and a ground station whose sticks push the vehicle into the
//! simulated depot's back wall; the bridge flies with the mapped TESDF from a depth camera
//! rendered in the depot at the pose the peer reports. The peer asserts the rate, the
//! untouched open-space setpoint, no collision with the world's boxes, and the hold when the
//! sticks stop; here the bridge's counts of the peer's broken traffic are checked.
//!
//! Needs `TELEOP_PYTHON` (a Python with pymavlink; `.ci/run` makes one): without it the test
//! says so and passes, unless `CI=true`.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::print_stdout,
    clippy::print_stderr
)]

use std::fmt::Write as _;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use sim_sensors::{ShapeKind, World};
use teleop_mavlink::frames::{ned_from_world, ned_yaw_from_world};
use teleop_mavlink::{Bridge, BridgeSettings, SimulatedDepth, SimulatedDepthSettings, UdpLink};
use teleop_safety::{MappedPerception, PerceptionSettings};

/// The world's boxes and upright cylinders as JSON, in the world frame W.
fn world_json(world: &World) -> String {
    let mut out = String::from("[");
    for o in world.objects() {
        let c = o.t_w_o.translation.vector;
        let yaw = o.t_w_o.rotation.euler_angles().2;
        let entry = match &o.shape {
            ShapeKind::Box { half_extents_m: h } => format!(
                r#"{{"kind":"box","center_w":[{},{},{}],"half_extents_m":[{},{},{}],"yaw_w_rad":{}}}"#,
                c.x, c.y, c.z, h.x, h.y, h.z, yaw
            ),
            ShapeKind::Cylinder {
                radius_m,
                half_height_m,
            } => format!(
                r#"{{"kind":"cylinder","center_w":[{},{},{}],"radius_m":{},"half_height_m":{}}}"#,
                c.x, c.y, c.z, radius_m, half_height_m
            ),
            other => panic!("the peer knows boxes and cylinders, not {other:?}"),
        };
        if out.len() > 1 {
            out.push(',');
        }
        let _ = write!(out, "{entry}");
    }
    out.push(']');
    out
}

#[test]
fn a_pymavlink_autopilot_and_ground_station_fly_into_the_depot_wall_and_stop_short() {
    let Ok(python) = std::env::var("TELEOP_PYTHON") else {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI=true but TELEOP_PYTHON is not set: .ci/run makes the pymavlink venv"
        );
        eprintln!("skipped: TELEOP_PYTHON (a Python with pymavlink) is not set");
        return;
    };
    // The take-off point: 1.5 m in front of the depot's back wall (x_w = -5), facing it.
    let start_w = Vector3::new(-3.5, 0.0, 1.0);
    let yaw_w = std::f64::consts::PI;
    let world = sim_sensors::worlds::depot();
    let dir = tempfile::tempdir().unwrap();
    let world_path = dir.path().join("depot.json");
    std::fs::write(&world_path, world_json(&world)).unwrap();

    let timeout = Duration::from_millis(20);
    let ap_link = UdpLink::open(&"udpin:127.0.0.1:0".parse().unwrap(), timeout).unwrap();
    let gcs_link = UdpLink::open(&"udpin:127.0.0.1:0".parse().unwrap(), timeout).unwrap();
    let (ap_port, gcs_port) = (
        ap_link.local_addr().unwrap().port(),
        gcs_link.local_addr().unwrap().port(),
    );
    let stop = Arc::new(AtomicBool::new(false));
    let bridge = {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || {
            let mut bridge = Bridge::new(BridgeSettings::default(), 0.0).unwrap();
            let mut perception =
                MappedPerception::new(&start_w, PerceptionSettings::default()).unwrap();
            let mut depth = SimulatedDepth::new(world, SimulatedDepthSettings::default()).unwrap();
            teleop_mavlink::run(
                &mut bridge,
                &ap_link,
                Some(&gcs_link),
                &mut perception,
                &mut depth,
                &stop,
                Some(Duration::from_secs(30)),
            )
            .unwrap()
        })
    };
    let start_ned = ned_from_world(&start_w);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/pymavlink_peer.py");
    let began = Instant::now();
    let mut child = Command::new(&python)
        .arg(script)
        .args(["--autopilot-port", &ap_port.to_string()])
        .args(["--gcs-port", &gcs_port.to_string()])
        .arg("--world")
        .arg(&world_path)
        .arg("--start-ned")
        .args([start_ned.x, start_ned.y, start_ned.z].map(|v| v.to_string()))
        .args(["--start-yaw-ned", &ned_yaw_from_world(yaw_w).to_string()])
        .args(["--wall-y-ned", "-5.0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run {python}: {e}"));
    // Bounded: the script runs 10 s.
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if began.elapsed() > Duration::from_secs(40) {
            let _ = child.kill();
            stop.store(true, Ordering::Relaxed);
            panic!("the pymavlink peer did not finish within 40 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    stop.store(true, Ordering::Relaxed);
    let report = bridge.join().unwrap();
    let output = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    println!("peer: {stdout}");
    println!("peer stderr: {}", String::from_utf8_lossy(&output.stderr));
    println!("bridge: {report:?}");
    assert!(status.success(), "the peer failed: {stdout}");
    // The peer's broken traffic, every second: counted, none of it used.
    let c = report.counters;
    assert!(
        c.bad_crc >= 5 && c.malformed >= 5 && c.unknown_message >= 5,
        "{c:?}"
    );
    assert!(c.other_system >= 50, "the intruder's sticks: {c:?}");
    assert!(report.depth_frames >= 100, "{report:?}");
}
