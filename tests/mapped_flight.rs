//! The closed loop with the paper's perception and the true pose: depth frames → occupancy map
//! → TESDF → safety filter → controller → quadrotor. Collisions are checked against the true
//! geometry at the dynamics rate.

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use nalgebra::{Isometry3, Vector3};
use sensor_types::PinholeCamera;
use sim_sensors::{DepthCamera, World, worlds};
use teleop_safety::{MappedPerception, Perception, PerceptionSettings};
use teleop_sim::{DepthCameraSettings, Flight, FlightReport, FlightSettings, ScriptedOperator};

/// A 160 x 120 camera at 10 Hz keeps the debug-mode test fast.
fn depth_camera() -> DepthCameraSettings {
    DepthCameraSettings {
        camera: PinholeCamera::d455_like().scaled(0.25),
        rate_hz: 10.0,
        ..DepthCameraSettings::default()
    }
}

/// One depth frame of the test's camera taken by a body at `t_w_b`, placed at that pose.
fn take_frame(world: &World, perception: &mut MappedPerception, t_w_b: &Isometry3<f64>) {
    let s = depth_camera();
    let mut camera = DepthCamera::new(s.camera, s.depth).unwrap();
    let t_w_c = t_w_b * sensor_types::forward_camera_t_b_c(s.offset_m);
    let depth = camera.render(world, &t_w_c);
    perception
        .push_depth(0.0, &depth, camera.camera(), &t_w_c)
        .unwrap();
}

fn fly(
    world: &World,
    waypoints: Vec<Vector3<f64>>,
    filtered: bool,
    duration_s: f64,
) -> (FlightReport, usize) {
    let start = worlds::START_POINT.coords;
    let mut settings = FlightSettings {
        start_w: start,
        depth_camera: depth_camera(),
        ..FlightSettings::default()
    };
    if !filtered {
        settings.pipeline.filter = None;
    }
    let mut perception = MappedPerception::new(&start, PerceptionSettings::default()).unwrap();
    let mut operator = ScriptedOperator::new(waypoints, 1.0);
    let mut flight = Flight::new(world, settings).unwrap();
    let report = flight
        .run(&mut operator, &mut perception, duration_s)
        .unwrap();
    (report, perception.frames())
}

#[test]
fn what_the_field_calls_safe_is_truly_free() {
    // After the first frames, every point the TESDF puts inside the safe set (h > 0) must be
    // free in the true world, at least h − one voxel away from any surface.
    use cbf_filter::Barrier;
    use nalgebra::{Point3, Translation3};
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let mut perception = MappedPerception::new(&start, PerceptionSettings::default()).unwrap();
    let pose = Isometry3::from_parts(Translation3::from(start), Default::default());
    take_frame(&world, &mut perception, &pose);
    assert_eq!(perception.frames(), 1);
    let (mut safe, mut unsafe_points) = (0, 0);
    for i in 0..60 {
        for j in -30..=30 {
            for k in 0..20 {
                let p = Vector3::new(f64::from(i) * 0.1, f64::from(j) * 0.1, f64::from(k) * 0.1);
                let h = perception.value(&p);
                if h > 0.0 {
                    safe += 1;
                    let truth = world.distance(&Point3::from(p));
                    assert!(truth > h - 0.05, "{p:?}: h = {h}, true distance {truth}");
                } else {
                    unsafe_points += 1;
                }
            }
        }
    }
    assert!(
        safe > 500 && unsafe_points > 500,
        "{safe} safe, {unsafe_points} unsafe"
    );
}

#[test]
fn unknown_space_is_not_entered() {
    // Backwards, where the forward camera has never looked: the map there is unknown, so the
    // filter must not let the vehicle go, although nothing is there to collide with.
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let behind = start - Vector3::x() * 3.0;
    let (report, _) = fly(&world, vec![start, behind], true, 5.0);
    // It may use the start region it knows to be free, but not go beyond it.
    let known_free = PerceptionSettings::default().start_free_radius_m;
    for tick in &report.ticks {
        let gone = (tick.position_w - start).xy().norm();
        assert!(
            gone < known_free,
            "went {gone} m from the start, into unknown space"
        );
    }
    assert!(report.summary.unsafe_teleop_ticks > 0);
    // The operator asked the impossible: the floor of the mean correction is the mean of how
    // far its references were outside the safe set, and the filter corrected at least that
    // much (up to the trilinear field's Lipschitz constant, √3).
    let s = &report.summary;
    let n = report.ticks.len() as f64;
    let floor = report
        .ticks
        .iter()
        .map(|t| (-t.teleop_h_m).max(0.0))
        .sum::<f64>()
        / n;
    assert!(floor > 0.005, "{floor}");
    assert!((s.correction_floor_m - floor).abs() < 1e-9, "{s:?}");
    assert!(
        s.mean_correction_m * 3f64.sqrt() >= s.correction_floor_m,
        "{s:?}"
    );
}

#[test]
fn reads_beyond_the_focus_radius_are_counted_and_read_as_unknown_until_completed() {
    use cbf_filter::Barrier;
    use nalgebra::Translation3;
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let mut settings = PerceptionSettings::default();
    // A small radius and no budget: what the camera sees beyond 0.5 m waits.
    settings.tesdf.focus_radius_m = 0.5;
    settings.tesdf.focus_block_budget = 0;
    let mut perception = MappedPerception::new(&start, settings).unwrap();
    let pose = Isometry3::from_parts(Translation3::from(start), Default::default());
    take_frame(&world, &mut perception, &pose);
    assert!(perception.field().pending_blocks() > 0);
    // 2 m ahead of the camera, in the free space it has just observed.
    let ahead = start + Vector3::new(2.0, 0.0, 0.0);
    let (h, grad) = perception.value_and_gradient(&ahead);
    assert_eq!(
        (h, grad),
        (-0.5, Vector3::zeros()),
        "pending reads as unknown"
    );
    assert_eq!(perception.pending_reads(), 1);
    assert!(perception.farthest_read_m() > 1.8);
    // Completed, the same point is free and the count stays.
    perception.complete_field().unwrap();
    assert_eq!(perception.field().pending_blocks(), 0);
    assert!(perception.value(&ahead) > 0.0);
    assert_eq!(perception.pending_reads(), 1);
}

/// The envelope read at once (one cursor, the counters once) gives what reading it point by
/// point gives: the same smallest value, the same pending reads and farthest read.
#[test]
fn an_envelope_read_at_once_equals_its_points_read_one_by_one() {
    use cbf_filter::Barrier;
    use nalgebra::Translation3;
    use rand::{Rng, SeedableRng};
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let mut settings = PerceptionSettings::default();
    // Pending blocks beyond 1 m of the camera, unknown space beyond what it saw.
    settings.tesdf.focus_radius_m = 1.0;
    settings.tesdf.focus_block_budget = 0;
    let pose = Isometry3::from_parts(Translation3::from(start), Default::default());
    let mut at_once = MappedPerception::new(&start, settings.clone()).unwrap();
    let mut one_by_one = MappedPerception::new(&start, settings).unwrap();
    take_frame(&world, &mut at_once, &pose);
    take_frame(&world, &mut one_by_one, &pose);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let mut kinds = [0usize; 3];
    for round in 0..400 {
        let centre = start
            + Vector3::new(
                rng.random_range(0.0..3.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.4..0.4),
            );
        let mut points: Vec<Vector3<f64>> = (0..26)
            .map(|_| {
                centre
                    + Vector3::new(
                        rng.random_range(-0.2..0.2),
                        rng.random_range(-0.2..0.2),
                        rng.random_range(-0.15..0.15),
                    )
            })
            .collect();
        if round % 50 == 0 {
            points[7].y = f64::NAN;
        }
        let want = points
            .iter()
            .map(|p| one_by_one.value(p))
            .fold(f64::INFINITY, f64::min);
        let got = at_once.min_value(&points);
        assert_eq!(got.to_bits(), want.to_bits(), "{centre}");
        kinds[usize::from(got > -0.5) + usize::from(got > 0.0)] += 1;
    }
    assert_eq!(at_once.pending_reads(), one_by_one.pending_reads());
    assert!(at_once.pending_reads() > 100, "{}", at_once.pending_reads());
    assert_eq!(
        at_once.farthest_read_m().to_bits(),
        one_by_one.farthest_read_m().to_bits()
    );
    // Unknown or pending, near an obstacle, and free envelopes all met.
    assert!(kinds.iter().all(|&k| k >= 5), "{kinds:?}");
    assert!(at_once.min_value(&[]) == f64::INFINITY);
}

#[test]
fn certify_brings_the_field_up_to_date_around_the_reference() {
    use nalgebra::Translation3;
    use teleop_safety::{EstimatorHealth, PipelineSettings, SafetyPipeline, StateEstimate};
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let mut settings = PerceptionSettings::default();
    // A small radius and no budget: what the camera sees beyond 0.5 m waits.
    settings.tesdf.focus_radius_m = 0.5;
    settings.tesdf.focus_block_budget = 0;
    let pose = Isometry3::from_parts(Translation3::from(start), Default::default());
    let estimate = StateEstimate {
        position_w: start,
        velocity_w: Vector3::zeros(),
        q_w_b: Default::default(),
        acceleration_w: None,
        based_on_s: 0.0,
    };
    // 2 m ahead, in the free space the first frame observes.
    let reference = start + Vector3::new(2.0, 0.0, 0.0);
    let certify = |perception: &mut MappedPerception| {
        let mut pipeline = SafetyPipeline::new(PipelineSettings::default()).unwrap();
        pipeline
            .certify(
                0.0,
                &mav_model::PositionReference::new(reference, 0.0),
                Some(&estimate),
                &EstimatorHealth::Trusted,
                perception,
            )
            .unwrap()
    };
    let mut perception = MappedPerception::new(&start, settings.clone()).unwrap();
    take_frame(&world, &mut perception, &pose);
    let at = nalgebra::Point3::from(reference);
    assert_eq!(
        perception.field().sample(&at).status,
        tesdf::SampleStatus::Pending
    );
    let refreshed = certify(&mut perception);
    assert_eq!(
        perception.field().sample(&at).status,
        tesdf::SampleStatus::Mapped
    );
    // (Unknown there would give -h_b - d: -0.5 m minus the body's radius.)
    assert!(refreshed.teleop_h_m > -0.5, "{refreshed:?}");
    // The same as with the whole field up to date.
    let mut complete = MappedPerception::new(&start, settings).unwrap();
    take_frame(&world, &mut complete, &pose);
    complete.complete_field().unwrap();
    let exact = certify(&mut complete);
    assert_eq!(refreshed.teleop_h_m.to_bits(), exact.teleop_h_m.to_bits());
}
