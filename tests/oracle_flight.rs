//! The closed loop with the true state and the ground-truth barrier: the safety filter on a
//! simulated 6-DoF quadrotor under its PX4-style controller, in the built-in worlds. Collisions
//! are checked against the true geometry at the dynamics rate (1.2 kHz).

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cbf_filter::FilterStatus;
use nalgebra::{Point3, Vector3};
use sim_sensors::{Object, World, worlds};
use teleop_safety::{FilterModel, MarginSource, PipelineSettings};
use teleop_sim::{
    Flight, FlightReport, FlightSettings, GroundTruthBarrier, Operator, RandomOperator,
    ScriptedOperator,
};

fn fly(
    world: &World,
    operator: &mut dyn Operator,
    filtered: bool,
    margin: MarginSource,
    duration_s: f64,
) -> FlightReport {
    fly_with(
        world,
        operator,
        filtered,
        margin,
        FilterModel::Position,
        duration_s,
    )
}

fn fly_with(
    world: &World,
    operator: &mut dyn Operator,
    filtered: bool,
    margin: MarginSource,
    filter_model: FilterModel,
    duration_s: f64,
) -> FlightReport {
    let settings = FlightSettings {
        pipeline: PipelineSettings {
            filter: if filtered {
                PipelineSettings::default().filter
            } else {
                None
            },
            margin,
            filter_model,
            ..PipelineSettings::default()
        },
        start_w: worlds::START_POINT.coords,
        ..FlightSettings::default()
    };
    let mut barrier = GroundTruthBarrier::new(world, 0.5);
    let mut flight = Flight::new(world, settings).unwrap();
    flight.run(operator, &mut barrier, duration_s).unwrap()
}

/// A straight line from the start through the first obstacle a ray meets, ending 2 m past it.
fn line_through_an_obstacle(world: &World) -> ScriptedOperator {
    let start = worlds::START_POINT;
    for k in 0..16 {
        let angle = f64::from(k) * std::f64::consts::TAU / 16.0;
        let direction = Vector3::new(angle.cos(), angle.sin(), 0.0);
        if let Some(hit) = world.cast_ray(&start, &direction, 8.0)
            && hit.toi > 2.0
        {
            let end = start + direction * (hit.toi + 2.0);
            return ScriptedOperator::new(vec![start.coords, end.coords], 1.0);
        }
    }
    panic!("no obstacle between 2 and 8 m of the start");
}

#[test]
fn a_wall_ahead_stops_the_vehicle_short() {
    let world = World::new(vec![Object::cuboid(
        Point3::new(3.0, 0.0, 1.0),
        Vector3::new(0.5, 2.0, 1.0),
        0.0,
        0,
    )])
    .unwrap();
    for speed in [0.5, 1.5] {
        let script = || {
            ScriptedOperator::new(
                vec![Vector3::new(0.0, 0.0, 1.0), Vector3::new(5.0, 0.0, 1.0)],
                speed,
            )
        };
        for margin in [MarginSource::Fixed(0.1), MarginSource::Identified] {
            let with = fly(&world, &mut script(), true, margin, 12.0);
            assert_eq!(
                with.summary.collision_steps, 0,
                "{speed} m/s, {margin:?}: {:?}",
                with.summary
            );
            assert!(with.summary.unsafe_teleop_ticks > 10);
            assert_eq!(
                with.summary.unsafe_applied_ticks,
                with.summary.fail_safe_ticks
            );
        }
        let without = fly(&world, &mut script(), false, MarginSource::Fixed(0.1), 12.0);
        assert!(
            without.summary.collision_steps > 0,
            "{speed} m/s: {:?}",
            without.summary
        );
        assert!(without.summary.h_min_m < -0.2);
    }
}

#[test]
fn scripted_lines_through_the_built_in_worlds_never_collide() {
    for (name, world) in [
        ("depot", worlds::depot()),
        ("forest", worlds::forest()),
        ("bridge", worlds::bridge()),
    ] {
        let with = fly(
            &world,
            &mut line_through_an_obstacle(&world),
            true,
            MarginSource::Fixed(0.1),
            12.0,
        );
        assert_eq!(
            with.summary.collision_steps, 0,
            "{name}: {:?}",
            with.summary
        );
        assert!(
            with.summary.unsafe_teleop_ticks > 0,
            "{name}: the line must be unsafe"
        );
        let without = fly(
            &world,
            &mut line_through_an_obstacle(&world),
            false,
            MarginSource::Fixed(0.1),
            12.0,
        );
        assert!(
            without.summary.collision_steps > 0,
            "{name}: {:?}",
            without.summary
        );
    }
}

#[test]
fn a_random_operator_in_the_depot_never_collides() {
    let world = worlds::depot();
    let mut operator = RandomOperator::new(17, 2.5, 1.0);
    let report = fly(&world, &mut operator, true, MarginSource::Fixed(0.1), 30.0);
    assert_eq!(report.summary.collision_steps, 0, "{:?}", report.summary);
    assert!(
        report.summary.unsafe_teleop_ticks > 5,
        "{:?}",
        report.summary
    );
    // The same seed gives the same flight, bit for bit.
    let again = fly(
        &world,
        &mut RandomOperator::new(17, 2.5, 1.0),
        true,
        MarginSource::Fixed(0.1),
        30.0,
    );
    assert_eq!(report.summary, again.summary);
}

#[test]
fn in_open_free_space_the_reference_is_untouched() {
    // A single small box far away: nothing within the truncation distance of the path.
    let world = World::new(vec![Object::cuboid(
        Point3::new(20.0, 20.0, 1.0),
        Vector3::new(0.5, 0.5, 0.5),
        0.0,
        0,
    )])
    .unwrap();
    let mut operator = ScriptedOperator::new(
        vec![
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.6, 0.4, 1.2),
            Vector3::new(0.0, 0.8, 1.0),
        ],
        0.25,
    );
    let report = fly(&world, &mut operator, true, MarginSource::Fixed(0.1), 8.0);
    for tick in &report.ticks {
        assert_eq!(
            tick.status,
            Some(FilterStatus::Unchanged),
            "at {} s",
            tick.t_s
        );
        assert_eq!(tick.applied_w, tick.teleop_w);
    }
    assert!(report.summary.mean_correction_m.abs() < 1e-15);
}

#[test]
fn the_lookahead_filter_at_60_hz_never_collides_either() {
    // The 6-state model over a 0.5 s horizon, certified at every controller tick.
    let lookahead = FilterModel::LOOKAHEAD;
    for (name, world) in [
        ("depot", worlds::depot()),
        ("forest", worlds::forest()),
        ("bridge", worlds::bridge()),
    ] {
        let mut operator = line_through_an_obstacle(&world);
        let report = fly_with(
            &world,
            &mut operator,
            true,
            MarginSource::Fixed(0.1),
            lookahead,
            12.0,
        );
        assert_eq!(
            report.summary.collision_steps, 0,
            "{name}: {:?}",
            report.summary
        );
        assert!(report.summary.unsafe_teleop_ticks > 0, "{name}");
        // One record per controller tick.
        assert_eq!(report.ticks.len(), 720);
    }
    let world = worlds::depot();
    let report = fly_with(
        &world,
        &mut RandomOperator::new(17, 2.5, 1.0),
        true,
        MarginSource::Fixed(0.1),
        lookahead,
        30.0,
    );
    assert_eq!(
        report.summary.collision_steps, 0,
        "random: {:?}",
        report.summary
    );
}
