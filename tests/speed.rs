//! Transparent at speed (issue 15): through the mapped pipeline, the trajectory certification
//! lets the vehicle fly as fast as the operator asks where the map allows it, and stops it
//! before a wall and at the edge of the known space. Ground truth judges.

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use sim_sensors::{World, worlds};
use teleop_safety::{MappedPerception, PerceptionSettings, VioEstimator};
use teleop_sim::{
    Flight, FlightReport, FlightSettings, GroundTruthState, ScriptedOperator, SimulatedEstimator,
};

/// The open aisle of the depot along x at `y = -2.3`, between the pallets of the middle and
/// the shelf row at `y = -3.5`: nothing comes within 0.5 m of it at flight height from
/// `x = -1` to `x = 24.5`, 0.5 m before the end wall's face (checked by
/// [`the_aisle_is_open`]). The route reaches it from the start by a first leg of 3 m, then
/// runs down it along x.
const AISLE_Y: f64 = -2.3;
const AISLE_ENTRY: Vector3<f64> = Vector3::new(2.0, AISLE_Y, 1.0);
const HEADING: Vector3<f64> = Vector3::new(1.0, 0.0, 0.0);

fn down_the_aisle(to_x: f64) -> Vec<Vector3<f64>> {
    vec![
        worlds::START_POINT.coords,
        AISLE_ENTRY,
        Vector3::new(to_x, AISLE_Y, 1.0),
    ]
}

#[test]
fn the_aisle_is_open() {
    let world = worlds::depot();
    for k in 0..=1275 {
        let p = Point3::new(-1.0 + 0.02 * f64::from(k), AISLE_Y, 1.0);
        assert!(world.distance(&p) >= 0.5, "{p}: {}", world.distance(&p));
    }
    // And the first leg from the start.
    for k in 0..=100 {
        let p = worlds::START_POINT
            + (AISLE_ENTRY - worlds::START_POINT.coords) * (f64::from(k) / 100.0);
        assert!(world.distance(&p) >= 0.5, "{p}: {}", world.distance(&p));
    }
}

fn fly(
    world: &World,
    operator: &mut ScriptedOperator,
    estimator: &mut dyn SimulatedEstimator,
    duration_s: f64,
) -> FlightReport {
    let start = worlds::START_POINT.coords;
    let mut perception = MappedPerception::new(&start, PerceptionSettings::default()).unwrap();
    // The default 640 x 480 depth camera at 15 Hz: at 320 x 240 the map 2-4 m ahead is too
    // sparse for references that far to certify.
    let settings = FlightSettings {
        start_w: start,
        ..FlightSettings::default()
    };
    let mut flight = Flight::new(world, settings).unwrap();
    let report = flight
        .run_with(operator, &mut perception, estimator, duration_s)
        .unwrap();
    assert_eq!(perception.pending_reads(), 0);
    report
}

/// The vehicle's mean speed along the route between `from_s` and `to_s`.
fn speed_along(report: &FlightReport, direction: &Vector3<f64>, from_s: f64, to_s: f64) -> f64 {
    let at = |t: f64| {
        report
            .ticks
            .iter()
            .find(|k| k.t_s >= t)
            .map(|k| k.position_w)
            .unwrap()
    };
    let to_s = to_s.min(report.ticks.last().map_or(0.0, |k| k.t_s));
    (at(to_s) - at(from_s)).dot(direction) / (to_s - from_s)
}

/// Down the aisle at `speed_m_s` with the VIO state: once on the aisle and up to speed (from
/// 4.5 s: 0.5 s of initialisation, the first leg, the turn into the aisle, catching up with
/// the reference), the vehicle keeps
/// at least 90 % of the operator's speed (the issue asks for 80 %; measured in release: 1.50
/// m/s of 1.5, 2.00 of 2; the references 2 m ahead pass untouched), no collision.
fn straight_route_with_the_vio(speed_m_s: f64) {
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let mut operator = ScriptedOperator::new(down_the_aisle(24.0), speed_m_s).with_lead(2.0);
    let take_off = Isometry3::from_parts(Translation3::from(start), Default::default());
    let mut vio = VioEstimator::new(vio_core::EstimatorSettings::default(), take_off).unwrap();
    // 8 m down the aisle at the operator's speed.
    let cruise_s = 8.0 / speed_m_s;
    let report = fly(&world, &mut operator, &mut vio, 4.5 + cruise_s);
    let s = &report.summary;
    let v = speed_along(&report, &HEADING, 4.5, 4.5 + cruise_s);
    println!("{speed_m_s} m/s: flew at {v:.2} m/s; {s:?}");
    assert_eq!(s.collision_steps, 0, "{s:?}");
    assert!(v >= 0.9 * speed_m_s, "{v} m/s of {speed_m_s}");
    assert_eq!(s.unsafe_applied_references, 0, "{s:?}");
    // Transparent as well as fast: on the aisle the operator's reference is flown as it is.
    assert!(
        s.free_space_untouched_ticks as f64 >= 0.95 * s.free_space_ticks as f64,
        "{s:?}"
    );
}

#[test]
fn down_the_aisle_at_1_5_m_s_the_vehicle_keeps_the_operators_speed() {
    straight_route_with_the_vio(1.5);
}

#[test]
fn down_the_aisle_at_2_m_s_the_vehicle_keeps_the_operators_speed() {
    straight_route_with_the_vio(2.0);
}

#[test]
fn at_3_m_s_straight_at_a_wall_the_vehicle_stops_before_it() {
    // Down the aisle and on into the end wall (its face at x = 25), at 3 m/s with the
    // reference 3 m ahead, for 12 s (the wall is reached after about 9 s).
    let world = worlds::depot();
    let mut operator = ScriptedOperator::new(down_the_aisle(30.0), 3.0).with_lead(3.0);
    let report = fly(&world, &mut operator, &mut GroundTruthState::new(), 12.0);
    let s = &report.summary;
    println!("wall at 3 m/s: {s:?}");
    assert_eq!(s.collision_steps, 0, "{s:?}");
    assert!(s.min_clearance_bound_m > 0.0, "{s:?}");
    assert_eq!(s.unsafe_applied_references, 0, "{s:?}");
    // It got there fast, and stopped: the last second without motion.
    let v_max = report
        .ticks
        .windows(2)
        .map(|w| (w[1].position_w - w[0].position_w).norm() * 60.0)
        .fold(0.0, f64::max);
    assert!(v_max > 2.7, "top speed {v_max} m/s");
    // It stopped before the wall: no progress along the line in the last second (it may
    // slide along the wall, towards where the operator pushes), short of the wall.
    let last = report.ticks.last().unwrap();
    let second_before = &report.ticks[report.ticks.len() - 60];
    let progress = (last.position_w - second_before.position_w).dot(&HEADING);
    assert!(progress < 0.05, "still advancing: {progress} m in 1 s");
    let x = last.position_w.x;
    assert!(x > 23.0 && x < 25.0, "stopped at x = {x}");
}

#[test]
fn turning_at_speed_into_unseen_space_the_vehicle_stops_at_the_edge_of_the_known_space() {
    // 6 m down the aisle at 3 m/s with the reference 1.5 m ahead, then a right angle to the
    // left: into space the forward camera has not seen until it turns.
    let world = worlds::depot();
    let mut waypoints = down_the_aisle(8.0);
    waypoints.push(Vector3::new(8.0, AISLE_Y + 6.0, 1.0));
    let mut operator = ScriptedOperator::new(waypoints, 3.0).with_lead(1.5);
    let report = fly(&world, &mut operator, &mut GroundTruthState::new(), 10.0);
    let s = &report.summary;
    println!("turn at 3 m/s: {s:?}");
    assert_eq!(s.collision_steps, 0, "{s:?}");
    // Never outside the map's safe set at a filter tick, and every applied reference inside.
    assert!(s.h_min_m > -0.02, "{s:?}");
    assert_eq!(s.unsafe_applied_references, 0, "{s:?}");
    assert!(
        s.unsafe_teleop_references > 0,
        "the operator did ask for unseen space"
    );
    // It did get to the corner.
    assert!(s.distance_m > 8.0, "{s:?}");
}
