//! The keyboard operator in closed loop, with a scripted key sequence instead of a person (no
//! terminal): the vehicle goes where the keys say, the filter keeps it off a wall the person
//! flies at, and Quit ends the flight. The simulator's ground truth judges.

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use nalgebra::{Point3, Vector3};
use sim_sensors::{Object, World};
use teleop_sim::{
    Flight, FlightReport, FlightSettings, GroundTruthBarrier, GroundTruthState, KeyCommand,
    KeyInput, KeyboardOperator, KeyboardSettings, Reference, ScriptedKeys, fly_live, live_run_s,
};

const START: Vector3<f64> = Vector3::new(0.0, 0.0, 1.0);

fn start() -> Reference {
    Reference {
        position_w: START,
        yaw_rad: 0.0,
    }
}

fn settings(filtered: bool) -> FlightSettings {
    let mut settings = FlightSettings {
        start_w: START,
        ..FlightSettings::default()
    };
    if !filtered {
        settings.pipeline.filter = None;
    }
    settings
}

/// A key held from `from` to `to` as a terminal with release events reports it (press,
/// repeats at 30 Hz after 0.5 s, release).
fn held(keys: ScriptedKeys, command: KeyCommand, from: f64, to: f64) -> ScriptedKeys {
    keys.held(command, from, to, 0.5, 30.0)
        .with(to, KeyInput::release(command))
}

/// Flies the keys with `fly_live` in its runs, for at most `max_s`.
fn fly_keys(
    world: &World,
    keys: ScriptedKeys,
    keyboard: KeyboardSettings,
    filtered: bool,
    max_s: f64,
) -> (FlightReport, Vector3<f64>, f64) {
    let mut operator = KeyboardOperator::new(keyboard, start(), keys).unwrap();
    let link = operator.link();
    let mut barrier = GroundTruthBarrier::new(world, 0.5);
    let flight_settings = settings(filtered);
    let run_s = live_run_s(&flight_settings);
    let mut flight = Flight::new(world, flight_settings).unwrap();
    let report = fly_live(
        &mut flight,
        &mut operator,
        &link,
        &mut barrier,
        &mut GroundTruthState::new(),
        max_s,
        run_s,
    )
    .unwrap();
    let state = flight.state();
    let yaw = state.q_w_b.euler_angles().2;
    (report, state.position_w, yaw)
}

/// Open space: a box far away, so that the world is not empty.
fn open_world() -> World {
    World::new(vec![Object::cuboid(
        Point3::new(30.0, 30.0, 1.0),
        Vector3::new(0.5, 0.5, 0.5),
        0.0,
        0,
    )])
    .unwrap()
}

#[test]
fn the_vehicle_goes_where_the_keys_say() {
    // Turn left for 1 s, fly forward for 3 s at half speed, climb for 1 s, then wait.
    let world = open_world();
    let keyboard = KeyboardSettings {
        speed_m_s: 0.5,
        ..KeyboardSettings::default()
    };
    let (v, omega, climb) = (
        keyboard.speed_m_s,
        keyboard.yaw_rate_rad_s,
        keyboard.climb_rate_m_s,
    );
    let mut keys = held(ScriptedKeys::default(), KeyCommand::YawLeft, 0.5, 1.5);
    keys = held(keys, KeyCommand::Forward, 2.0, 5.0);
    keys = held(keys, KeyCommand::Up, 6.0, 7.0);
    let (report, position, yaw) = fly_keys(&world, keys, keyboard.clone(), true, 12.0);
    let psi = omega * 1.0;
    let expected = START + v * 3.0 * Vector3::new(psi.cos(), psi.sin(), 0.0) + Vector3::z() * climb;
    println!("at {position:?}, yaw {yaw}, expected {expected:?}, yaw {psi}");
    println!("{:?}", report.summary);
    assert!((report.sim_time_s - 12.0).abs() < 1e-9);
    // The carrot kept up (the leash never pulled it back) and the vehicle settled on it.
    let lead = report
        .ticks
        .iter()
        .map(|t| (t.teleop_w - t.position_w).norm())
        .fold(0.0, f64::max);
    assert!(lead < keyboard.max_lead_m - 0.05, "lead {lead}");
    let last = report.ticks.last().unwrap();
    assert!((last.teleop_w - expected).norm() < 1e-9, "{last:?}");
    assert!((position - expected).norm() < 0.05, "{position:?}");
    assert!((yaw - psi).abs() < 0.05, "{yaw} vs {psi}");
    // Open space: nothing to correct, nothing unsafe.
    let s = &report.summary;
    assert_eq!(s.collision_steps, 0);
    assert_eq!(s.unsafe_teleop_references, 0, "{s:?}");
    assert!(s.mean_correction_m < 0.05, "{s:?}");
    assert!(
        (s.distance_m - (v * 3.0 + climb)).abs() < 0.2,
        "distance {} vs {}",
        s.distance_m,
        v * 3.0 + climb
    );
}

/// A wall 2 m ahead of the start (its face at x = 2.5).
fn wall_world() -> World {
    World::new(vec![Object::cuboid(
        Point3::new(3.0, 0.0, 1.0),
        Vector3::new(0.5, 2.0, 1.0),
        0.0,
        0,
    )])
    .unwrap()
}

#[test]
fn flying_at_a_wall_the_filter_stops_the_vehicle_and_quit_ends_the_flight() {
    let world = wall_world();
    // Forward at full speed for 6 s (into the wall), then quit at 7 s.
    let keys = || {
        held(ScriptedKeys::default(), KeyCommand::Forward, 0.0, 6.0)
            .with(7.0, KeyInput::press(KeyCommand::Quit))
    };
    let keyboard = KeyboardSettings::default();
    let (report, position, _) = fly_keys(&world, keys(), keyboard.clone(), true, 60.0);
    let s = &report.summary;
    println!("filtered: {s:?}, at {position:?}");
    // Quit ended it within one run of the key, long before the 60 s limit.
    let run_s = live_run_s(&settings(true));
    assert!(report.sim_time_s >= 7.0 && report.sim_time_s <= 7.0 + run_s + 1e-9);
    assert_eq!(s.collision_steps, 0, "{s:?}");
    assert!(s.min_clearance_bound_m >= 0.0, "{s:?}");
    assert!(
        s.unsafe_teleop_references > 0,
        "the person flew at the wall: {s:?}"
    );
    assert_eq!(s.unsafe_applied_references, 0, "{s:?}");
    // The vehicle got near the wall (within the barrier's reach) but not through it.
    assert!(position.x > 1.5 && position.x < 2.5, "{position:?}");
    // The carrot waited on its leash in front of the vehicle.
    for t in &report.ticks {
        assert!((t.teleop_w - t.position_w).norm() <= keyboard.max_lead_m + 1e-9);
    }
    // After Quit the reference holds where the vehicle was.
    let after: Vec<_> = report.ticks.iter().filter(|t| t.t_s > 7.0).collect();
    assert!(!after.is_empty());
    for t in &after {
        assert_eq!(t.teleop_w, after[0].teleop_w);
    }

    // Without the filter the same keys crash into the wall.
    let (report, _, _) = fly_keys(&world, keys(), keyboard, false, 60.0);
    let s = &report.summary;
    println!("raw: {s:?}");
    assert!(s.collision_steps > 0, "{s:?}");
}

#[test]
fn flying_in_runs_is_the_same_flight_as_one_run() {
    // fly_live's runs and their merged report against one uninterrupted run_with.
    let world = wall_world();
    let keys = || {
        let k = held(ScriptedKeys::default(), KeyCommand::Forward, 0.0, 5.0);
        held(k, KeyCommand::Left, 2.0, 3.0)
    };
    let (live, _, _) = fly_keys(&world, keys(), KeyboardSettings::default(), true, 6.0);
    let mut operator = KeyboardOperator::new(KeyboardSettings::default(), start(), keys()).unwrap();
    let mut barrier = GroundTruthBarrier::new(&world, 0.5);
    let mut flight = Flight::new(&world, settings(true)).unwrap();
    let once = flight.run(&mut operator, &mut barrier, 6.0).unwrap();
    // The same ticks (up to the rounding of the runs' start times, 1e-15 s).
    assert_eq!(live.ticks.len(), once.ticks.len());
    for (a, b) in live.ticks.iter().zip(&once.ticks) {
        assert!((a.t_s - b.t_s).abs() < 1e-9, "{a:?} vs {b:?}");
        for (x, y) in [
            (a.position_w, b.position_w),
            (a.teleop_w, b.teleop_w),
            (a.applied_w, b.applied_w),
        ] {
            assert!((x - y).norm() < 1e-9, "{a:?} vs {b:?}");
        }
        assert!((a.h_m - b.h_m).abs() < 1e-9 && (a.clearance_m - b.clearance_m).abs() < 1e-9);
        assert_eq!(
            (a.status, a.fail_safe, a.collided),
            (b.status, b.fail_safe, b.collided)
        );
    }
    let (a, b) = (&live.summary, &once.summary);
    assert!((a.distance_m - b.distance_m).abs() < 1e-9);
    assert!((a.mean_correction_m - b.mean_correction_m).abs() < 1e-9);
    assert!(a.mean_correction_m > 0.0, "the wall corrected something");
    let same = |x: &teleop_sim::FlightSummary| {
        (
            x.unsafe_teleop_references,
            x.unsafe_applied_references,
            x.unsafe_teleop_ticks,
            x.unsafe_applied_ticks,
            x.fail_safe_ticks,
            x.fail_safe,
            x.collision_steps,
        )
    };
    assert_eq!(same(a), same(b));
    for (x, y) in [
        (a.h_min_m, b.h_min_m),
        (a.min_clearance_bound_m, b.min_clearance_bound_m),
        (a.position_error_rms_m, b.position_error_rms_m),
        (a.position_error_max_m, b.position_error_max_m),
    ] {
        assert!((x - y).abs() < 1e-9, "{a:?} vs {b:?}");
    }
    assert!((live.sim_time_s - once.sim_time_s).abs() < 1e-9);
}

#[test]
fn in_the_depot_the_mapped_filter_stops_a_person_at_the_wall_they_turned_to() {
    // The paper's pipeline (depth camera -> map -> TESDF) with the true state: the person
    // turns round (4 s of Q, 180°: the camera looks at the hall's end wall, 5 m behind the
    // start) and flies at it for 16 s (the vehicle makes about 0.3 m/s under the 0.2 m step
    // bound; the carrot waits on its leash). Ground truth judges.
    use sim_sensors::worlds;
    use teleop_safety::{MappedPerception, PerceptionSettings};
    let world = worlds::depot();
    let keyboard = KeyboardSettings::default();
    let turn_s = std::f64::consts::PI / keyboard.yaw_rate_rad_s;
    let keys = || {
        let k = held(
            ScriptedKeys::default(),
            KeyCommand::YawLeft,
            0.5,
            0.5 + turn_s,
        );
        held(k, KeyCommand::Forward, 1.0 + turn_s, 17.0 + turn_s)
    };
    let fly = |filtered: bool| {
        let mut operator = KeyboardOperator::new(keyboard.clone(), start(), keys()).unwrap();
        let link = operator.link();
        let mut perception = MappedPerception::new(&START, PerceptionSettings::default()).unwrap();
        let mut flight_settings = settings(filtered);
        let camera = &mut flight_settings.depth_camera;
        camera.camera = camera.camera.scaled(0.5);
        camera.rate_hz = 10.0;
        let run_s = live_run_s(&flight_settings);
        let mut flight = Flight::new(&world, flight_settings).unwrap();
        let report = fly_live(
            &mut flight,
            &mut operator,
            &link,
            &mut perception,
            &mut GroundTruthState::new(),
            18.0 + turn_s,
            run_s,
        )
        .unwrap();
        let yaw = flight.state().q_w_b.euler_angles().2;
        (report, flight.state().position_w, yaw)
    };
    let (report, position, yaw) = fly(true);
    let s = &report.summary;
    println!("filtered: {s:?}, at {position:?}, yaw {yaw}");
    // Turned round and flew towards the wall (x = -5) ...
    assert!(yaw.abs() > 3.0, "yaw {yaw}");
    assert!(position.x < -3.5, "{position:?}");
    // (the filter may slide it along the wall a little)
    assert!(position.y.abs() < 1.0, "{position:?}");
    // ... without touching it.
    assert_eq!(s.collision_steps, 0, "{s:?}");
    assert!(s.min_clearance_bound_m >= 0.0, "{s:?}");
    assert!(position.x > -5.0 + 0.3, "{position:?}");
    assert!(
        s.unsafe_teleop_references > 0,
        "the carrot went into the wall: {s:?}"
    );
    assert_eq!(s.unsafe_applied_references, 0, "{s:?}");

    let (report, position, _) = fly(false);
    let s = &report.summary;
    println!("raw: {s:?}, at {position:?}");
    assert!(s.collision_steps > 0, "{s:?}");
}

#[test]
fn a_fail_safe_hold_across_runs_keeps_the_heading() {
    // The person turns to 90°; then the estimator is untrusted for a while (the fail-safe
    // holds) across several of fly_live's runs. The hold keeps the heading the vehicle has.
    struct Flaky {
        truth: GroundTruthState,
        t_s: f64,
    }
    impl teleop_sim::SimulatedEstimator for Flaky {
        fn push_truth(&mut self, t_s: f64, truth: &mav_model::QuadrotorState) {
            self.t_s = t_s;
            self.truth.push_truth(t_s, truth);
        }
    }
    impl teleop_safety::StateEstimator for Flaky {
        fn estimate(&self, t_s: f64) -> Option<teleop_safety::StateEstimate> {
            self.truth.estimate(t_s)
        }
        fn health(&self) -> teleop_safety::EstimatorHealth {
            if self.t_s >= 4.0 {
                teleop_safety::EstimatorHealth::Untrusted("test".into())
            } else {
                teleop_safety::EstimatorHealth::Trusted
            }
        }
    }
    let world = open_world();
    let keyboard = KeyboardSettings::default();
    let turn_s = std::f64::consts::FRAC_PI_2 / keyboard.yaw_rate_rad_s;
    let keys = held(
        ScriptedKeys::default(),
        KeyCommand::YawLeft,
        0.5,
        0.5 + turn_s,
    );
    let mut operator = KeyboardOperator::new(keyboard, start(), keys).unwrap();
    let link = operator.link();
    let mut barrier = GroundTruthBarrier::new(&world, 0.5);
    let flight_settings = settings(true);
    let run_s = live_run_s(&flight_settings);
    let mut flight = Flight::new(&world, flight_settings).unwrap();
    let mut estimator = Flaky {
        truth: GroundTruthState::new(),
        t_s: 0.0,
    };
    let report = fly_live(
        &mut flight,
        &mut operator,
        &link,
        &mut barrier,
        &mut estimator,
        6.0,
        run_s,
    )
    .unwrap();
    assert!(report.summary.fail_safe.estimator_untrusted >= 10);
    let yaw = flight.state().q_w_b.euler_angles().2;
    assert!(
        (yaw - std::f64::consts::FRAC_PI_2).abs() < 0.02,
        "yaw {yaw} after the hold"
    );
}
