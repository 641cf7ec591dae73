//! Loop closure during a closed-loop flight (`--state slam`): the filter flies on the
//! odometry, so a closure, however it moves the loop-corrected map published beside it,
//! leaves the state the filter sees and the barrier it certifies against exactly as the same
//! flight without loop closure has them: continuous, with no jump beyond the odometry's own.
//!
//! Two image-VIO flights of 21 s (about 100 s of two cores): behind `--ignored`, run by
//! `.ci/run` (`cargo test --test slam_flight -- --ignored`).

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use nalgebra::{Isometry3, Translation3, Vector3};
use sim_sensors::worlds;
use teleop_safety::{MappedPerception, PerceptionSettings};
use teleop_sim::{
    DepthCameraSettings, Flight, FlightReport, FlightSettings, ScriptedOperator, StateSource,
    VioSourceSettings,
};

/// Back and forth in front of the take-off point (the vehicle turns to face its way): the
/// second way out revisits the first.
fn fly(source: StateSource, duration_s: f64) -> (FlightReport, Option<teleop_safety::GlobalMap>) {
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let settings = FlightSettings {
        start_w: start,
        depth_camera: DepthCameraSettings {
            rate_hz: 10.0,
            ..DepthCameraSettings::default()
        },
        ..FlightSettings::default()
    };
    let ahead = start + Vector3::new(2.0, 0.0, 0.0);
    let mut operator =
        ScriptedOperator::new(vec![start, ahead, start, ahead, start, ahead], 0.4).with_lead(1.0);
    let mut vio = VioSourceSettings::default();
    // Revisits 5 s apart count (the flight is short).
    vio.slam.exclude_recent_s = 5.0;
    let take_off = Isometry3::from_parts(Translation3::from(start), Default::default());
    let mut estimator = source.estimator_with(take_off, &vio).unwrap();
    let mut perception = MappedPerception::new(&start, PerceptionSettings::default()).unwrap();
    let mut flight = Flight::new(&world, settings).unwrap();
    let report = flight
        .run_with(
            &mut operator,
            &mut perception,
            estimator.as_mut(),
            duration_s,
        )
        .unwrap();
    let map = estimator.global_map().cloned();
    (report, map)
}

#[test]
#[ignore = "two image-VIO flights, ~100 s: cargo test --test slam_flight -- --ignored"]
fn a_loop_closure_leaves_the_filters_state_and_barrier_as_the_odometry_has_them() {
    // The two flights side by side (each is its own world, nothing is shared).
    let duration = 21.0;
    let ((odometry, none), (slam, map)) = std::thread::scope(|s| {
        let a = s.spawn(|| fly(StateSource::VioImages, duration));
        let b = fly(StateSource::Slam, duration);
        (a.join().unwrap(), b)
    });
    assert!(none.is_none());
    let map = map.unwrap();
    println!(
        "{} keyframes, {} closures, correction {:.4} m; odometry: {:?}",
        map.keyframes.len(),
        map.closures.len(),
        map.t_world_odom.translation.vector.norm(),
        odometry.summary
    );
    // Closures happened during the flight (else the rest proves nothing).
    assert!(
        !map.closures.is_empty(),
        "no closure in {} keyframes",
        map.keyframes.len()
    );
    assert_eq!(slam.ticks.len(), odometry.ticks.len());
    for (a, b) in slam.ticks.iter().zip(&odometry.ticks) {
        assert_eq!(a.estimated_w, b.estimated_w, "t = {} s", a.t_s);
        assert_eq!(a.h_m.to_bits(), b.h_m.to_bits(), "t = {} s", a.t_s);
        assert_eq!(a.applied_w, b.applied_w, "t = {} s", a.t_s);
        assert_eq!(a.fail_safe, b.fail_safe, "t = {} s", a.t_s);
    }
    let s = &slam.summary;
    assert_eq!(s.collision_steps, 0, "{s:?}");
    assert!(s.distance_m > 4.0, "{s:?}");
    // The largest step of the estimate between filter ticks is the odometry's own, and small.
    let step = slam
        .ticks
        .windows(2)
        .filter_map(|w| Some((w[1].estimated_w? - w[0].estimated_w?).norm()))
        .fold(0.0, f64::max);
    assert!(step < 0.05, "the estimate jumped {step} m between ticks");
}
