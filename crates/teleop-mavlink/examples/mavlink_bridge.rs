//! The MAVLink bridge on UDP links: the pilot's sticks (or a ground station's setpoints) in,
//! certified setpoints to the autopilot out. Depth from a depth camera simulated in a
//! built-in world at the pose the autopilot reports (software in the loop), or none.
//!
//! ```text
//! cargo run --release -p teleop-mavlink --example mavlink_bridge -- \
//!     --autopilot udpin:0.0.0.0:14540 --gcs udpin:0.0.0.0:14551 --world depot
//! ```
#![allow(clippy::print_stdout)]

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use nalgebra::Vector3;
use teleop_mavlink::frames::world_from_ned;
use teleop_mavlink::{
    Address, Bridge, BridgeError, BridgeSettings, DepthSource, NoDepth, SimulatedDepth,
    SimulatedDepthSettings,
};
use teleop_safety::{MappedPerception, PerceptionSettings};

/// The world the simulated depth camera renders.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum WorldChoice {
    /// No depth camera: the map knows the take-off area only (the vehicle stays in it).
    None,
    /// The warehouse hall (30 x 20 x 8 m; the take-off point W (0, 0, 1) = NED (0, 0, -1)).
    Depot,
    /// The forest.
    Forest,
    /// The bridge.
    Bridge,
}

/// The safety pipeline between a ground station and a PX4 / ArduPilot autopilot over
/// MAVLink 2. Runs until killed (or for --duration-s).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The autopilot's link: udpin:HOST:PORT (listen; PX4 SITL sends its onboard link to
    /// 14540), udpout:HOST:PORT (send there) or serial:DEVICE:BAUD (e.g.
    /// serial:/dev/ttyAMA0:921600, the autopilot's TELEM port).
    #[arg(long, default_value = "udpin:0.0.0.0:14540")]
    autopilot: Address,
    /// The ground station's link (an address as for --autopilot); "none" when the ground
    /// station's messages come over the autopilot's link (routed by the autopilot or
    /// mavlink-router).
    #[arg(long, default_value = "udpin:0.0.0.0:14551")]
    gcs: String,
    /// Our system id (the vehicle's).
    #[arg(long, default_value_t = 1)]
    system_id: u8,
    /// Our component id (191: MAV_COMP_ID_ONBOARD_COMPUTER).
    #[arg(long, default_value_t = 191)]
    component_id: u8,
    /// The autopilot's system id.
    #[arg(long, default_value_t = 1)]
    autopilot_system_id: u8,
    /// The autopilot's component id.
    #[arg(long, default_value_t = 1)]
    autopilot_component_id: u8,
    /// The ground station's system id.
    #[arg(long, default_value_t = 255)]
    gcs_system_id: u8,
    /// Setpoints a second, Hz (at least 20).
    #[arg(long, default_value_t = 30.0)]
    rate_hz: f64,
    /// Hold after this long without MANUAL_CONTROL or a setpoint from the ground station, s.
    #[arg(long, default_value_t = 0.5)]
    operator_timeout_s: f64,
    /// Hold after this long without the autopilot's heartbeat, s.
    #[arg(long, default_value_t = 3.0)]
    heartbeat_timeout_s: f64,
    /// The carrot's horizontal speed at full stick, m/s.
    #[arg(long, default_value_t = 0.5)]
    speed_m_s: f64,
    /// The ground station's throttle centre (500 for 0…1000, 0 for −1000…1000).
    #[arg(long, default_value_t = 500)]
    throttle_centre: i16,
    /// Where the vehicle takes off, local NED, m (x,y,z): the free take-off area (1.2 m
    /// radius, 0.7 m half height) is marked around it. Hover there before offboard mode.
    #[arg(long, value_parser = parse_ned, default_value = "0,0,-1")]
    take_off_ned: [f64; 3],
    /// The simulated depth camera's world (software in the loop).
    #[arg(long, value_enum, default_value = "depot")]
    world: WorldChoice,
    /// The simulated depth camera's resolution, a fraction of 640 x 480.
    #[arg(long, default_value_t = 0.25)]
    camera_scale: f64,
    /// Stop after this long, s (default: run until killed).
    #[arg(long)]
    duration_s: Option<f64>,
}

/// `x,y,z` in metres.
fn parse_ned(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|c| c.trim().parse::<f64>().map_err(|e| format!("{c:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!("expected x,y,z in metres, got {s:?}")),
    }
}

fn main() -> Result<(), BridgeError> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let args = Args::parse();
    let mut settings = BridgeSettings {
        system_id: args.system_id,
        component_id: args.component_id,
        autopilot_system_id: args.autopilot_system_id,
        autopilot_component_id: args.autopilot_component_id,
        gcs_system_id: args.gcs_system_id,
        rate_hz: args.rate_hz,
        operator_timeout_s: args.operator_timeout_s,
        heartbeat_timeout_s: args.heartbeat_timeout_s,
        pipeline: BridgeSettings::pipeline_at(args.rate_hz),
        ..BridgeSettings::default()
    };
    settings.sticks.speed_m_s = args.speed_m_s;
    settings.sticks.throttle_centre = args.throttle_centre;
    let mut bridge = Bridge::new(settings, 0.0)?;
    let take_off_ned = Vector3::from(args.take_off_ned);
    let mut perception = MappedPerception::new(
        &world_from_ned(&take_off_ned),
        PerceptionSettings::default(),
    )?;
    let world = match args.world {
        WorldChoice::None => None,
        WorldChoice::Depot => Some(sim_sensors::worlds::depot()),
        WorldChoice::Forest => Some(sim_sensors::worlds::forest()),
        WorldChoice::Bridge => Some(sim_sensors::worlds::bridge()),
    };
    let mut depth: Box<dyn DepthSource> = match world {
        None => Box::new(NoDepth),
        Some(w) => {
            let defaults = SimulatedDepthSettings::default();
            let full = sensor_types::PinholeCamera::d455_like();
            Box::new(SimulatedDepth::new(
                w,
                SimulatedDepthSettings {
                    camera: full.scaled(args.camera_scale),
                    ..defaults
                },
            )?)
        }
    };
    let timeout = Duration::from_millis(50);
    let autopilot = teleop_mavlink::open(&args.autopilot, timeout)?;
    let gcs = match args.gcs.as_str() {
        "none" => None,
        a => Some(teleop_mavlink::open(&a.parse()?, timeout)?),
    };
    let stop = AtomicBool::new(false);
    let report = teleop_mavlink::run(
        &mut bridge,
        autopilot.as_ref(),
        gcs.as_deref(),
        &mut perception,
        depth.as_mut(),
        &stop,
        args.duration_s.map(Duration::from_secs_f64),
    )?;
    println!("{report:#?}");
    Ok(())
}
