//! The whole pipeline, closed loop, in the depot: the paper's scripted operator flies straight
//! through an obstacle and on into unmapped space; the depth camera builds the map, the TESDF
//! follows, the filter certifies every reference. Ground truth decides what happened.

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use nalgebra::{Isometry3, Translation3, Vector3};
use sim_sensors::{World, worlds};
use teleop_safety::{
    MappedPerception, PerceptionSettings, StateEstimator, VioEstimator, VioThreading,
};
use teleop_sim::scenario::{ScriptSettings, through_obstacles};
use teleop_sim::{
    DepthCameraSettings, EstimatorInputs, Flight, FlightReport, FlightSettings, GroundTruthState,
    Operator, ScriptedOperator, SimulatedEstimator,
};

fn settings(filtered: bool) -> FlightSettings {
    let mut settings = FlightSettings {
        start_w: worlds::START_POINT.coords,
        // The 640 x 480 depth camera at 10 Hz: fewer frames keep the debug-mode test
        // affordable; at 320 x 240 the map beyond the take-off area is too sparse for the
        // references the trajectory certification lets through (at 160 x 120 for any).
        depth_camera: DepthCameraSettings {
            rate_hz: 10.0,
            ..DepthCameraSettings::default()
        },
        ..FlightSettings::default()
    };
    if !filtered {
        settings.pipeline.filter = None;
    }
    settings
}

fn fly(
    world: &World,
    operator: &mut dyn Operator,
    estimator: &mut dyn SimulatedEstimator,
    filtered: bool,
    duration_s: f64,
) -> FlightReport {
    let start = worlds::START_POINT.coords;
    let mut perception = MappedPerception::new(&start, PerceptionSettings::default()).unwrap();
    let mut flight = Flight::new(world, settings(filtered)).unwrap();
    let report = flight
        .run_with(operator, &mut perception, estimator, duration_s)
        .unwrap();
    // The field is exact within its focus radius of the camera and of the operator's
    // reference: no read fell on an out-of-date block (which reads as unknown).
    assert_eq!(perception.pending_reads(), 0);
    report
}

#[test]
fn the_filter_keeps_the_depot_flight_collision_free_and_without_it_the_vehicle_crashes() {
    let world = worlds::depot();
    let script = ScriptSettings::default();
    let (mut operator, _) = through_obstacles(&world, &worlds::START_POINT, 1, &script);
    let with = fly(
        &world,
        &mut operator,
        &mut GroundTruthState::new(),
        true,
        20.0,
    );
    let s = &with.summary;
    println!("filtered: {s:?}");
    assert_eq!(s.collision_steps, 0, "{s:?}");
    assert!(s.min_clearance_bound_m >= 0.0, "{s:?}");
    assert!(
        s.unsafe_teleop_ticks > 0,
        "the script must be unsafe: {s:?}"
    );
    assert!(s.distance_m > 2.0, "the vehicle must get somewhere: {s:?}");
    // The vehicle stays in the map's safe set, and so does every reference it is sent.
    assert!(s.h_min_m >= 0.0, "{s:?}");
    assert_eq!(s.unsafe_applied_references, 0, "{s:?}");
    assert!(s.unsafe_teleop_references > 0, "{s:?}");

    let (mut operator, _) = through_obstacles(&world, &worlds::START_POINT, 1, &script);
    let without = fly(
        &world,
        &mut operator,
        &mut GroundTruthState::new(),
        false,
        20.0,
    );
    let s = &without.summary;
    println!("raw: {s:?}");
    assert!(s.collision_steps > 0, "{s:?}");
    assert!(s.unsafe_teleop_ticks > 0, "{s:?}");
    assert!(s.unsafe_applied_references > 0, "{s:?}");
    assert!(s.h_min_m < 0.0, "{s:?}");
}

#[test]
fn with_the_vio_state_the_depot_flight_stays_collision_free() {
    // The estimate is the VIO's (IMU + simulated stereo features), the map is built with it;
    // ground truth judges.
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let (mut operator, _) =
        through_obstacles(&world, &worlds::START_POINT, 1, &ScriptSettings::default());
    let take_off = Isometry3::from_parts(Translation3::from(start), Default::default());
    let mut vio = VioEstimator::new(vio_core::EstimatorSettings::default(), take_off).unwrap();
    let report = fly(&world, &mut operator, &mut vio, true, 20.0);
    let s = &report.summary;
    println!("vio: {s:?}");
    assert_eq!(s.collision_steps, 0, "{s:?}");
    assert!(s.min_clearance_bound_m >= 0.0, "{s:?}");
    assert_eq!(s.unsafe_applied_references, 0, "{s:?}");
    assert!(s.distance_m > 2.0, "{s:?}");
    // The VIO initialises at the take-off (the vehicle is held meanwhile) and then tracks:
    // untrusted for less than 1 s of filter ticks (60 Hz).
    assert!(s.fail_safe.estimator_untrusted > 0, "{s:?}");
    assert!(s.fail_safe.estimator_untrusted < 60, "{s:?}");
    assert!(s.position_error_rms_m < 0.05, "{s:?}");
    assert!(s.position_error_max_m < 0.15, "{s:?}");
}

#[test]
fn with_the_vio_on_rendered_stereo_images_the_loop_closes_too() {
    // The image frontend of vio-core on the simulated stereo camera's images, on its worker
    // thread with the harness's modelled latency (as `--state vio-images` flies it).
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let (mut operator, _) =
        through_obstacles(&world, &worlds::START_POINT, 1, &ScriptSettings::default());
    let take_off = Isometry3::from_parts(Translation3::from(start), Default::default());
    let mut vio = VioEstimator::from_images(vio_core::VioSettings::default(), take_off)
        .unwrap()
        .with_threading(VioThreading::Worker {
            latency_s: teleop_sim::IMAGE_VIO_LATENCY_S,
        })
        .unwrap();
    let report = fly(&world, &mut operator, &mut vio, true, 8.0);
    let s = &report.summary;
    println!("vio-images: {s:?}");
    assert_eq!(s.collision_steps, 0, "{s:?}");
    assert!(s.distance_m > 1.0, "{s:?}");
    // Untrusted for less than 1 s of filter ticks (60 Hz).
    assert!(s.fail_safe.estimator_untrusted < 60, "{s:?}");
    assert!(s.position_error_rms_m < 0.05, "{s:?}");
}

#[test]
fn in_known_free_space_the_reference_is_untouched() {
    // Slow small moves inside the free start region (within the 0.2 m step bound of the
    // vehicle): nothing to correct.
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let mut operator = ScriptedOperator::new(
        vec![
            start,
            start + Vector3::new(0.3, 0.2, 0.1),
            start + Vector3::new(-0.2, 0.3, 0.0),
            start,
        ],
        0.1,
    );
    let report = fly(
        &world,
        &mut operator,
        &mut GroundTruthState::new(),
        true,
        12.0,
    );
    for tick in &report.ticks {
        assert_eq!(tick.applied_w, tick.teleop_w, "at {} s", tick.t_s);
    }
    assert_eq!(report.summary.fail_safe_ticks, 0);
    assert_eq!(report.summary.collision_steps, 0);
}

#[test]
fn without_a_state_estimate_the_vehicle_is_held() {
    // An estimator that never has a state: every tick is a fail-safe, and the vehicle stays.
    struct Blind;
    impl StateEstimator for Blind {
        fn estimate(&self, _t_s: f64) -> Option<teleop_safety::StateEstimate> {
            None
        }
        fn health(&self) -> teleop_safety::EstimatorHealth {
            teleop_safety::EstimatorHealth::Untrusted("blind".into())
        }
    }
    impl SimulatedEstimator for Blind {}
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let mut operator = ScriptedOperator::new(vec![start, start + Vector3::x() * 3.0], 1.0);
    let report = fly(&world, &mut operator, &mut Blind, true, 3.0);
    assert_eq!(report.summary.fail_safe_ticks, report.ticks.len());
    assert_eq!(
        report.summary.fail_safe.estimator_untrusted,
        report.ticks.len()
    );
    let end = report.ticks.last().unwrap().position_w;
    assert!((end - start).norm() < 0.05, "moved to {end:?}");
}

#[test]
fn imu_samples_keep_their_rate_across_consecutive_runs() {
    // A flight driven one controller tick at a time (1/60 s, not a whole number of IMU
    // periods) still samples the IMU every 5 ms, and a hovering vehicle's accelerometer reads
    // gravity.
    #[derive(Default)]
    struct Recorder(Vec<sensor_types::ImuSample>);
    impl SimulatedEstimator for Recorder {
        fn inputs(&self) -> EstimatorInputs {
            EstimatorInputs {
                imu: true,
                ..EstimatorInputs::default()
            }
        }
    }
    impl StateEstimator for Recorder {
        fn push_imu(
            &mut self,
            sample: &sensor_types::ImuSample,
        ) -> Result<(), teleop_safety::PipelineError> {
            self.0.push(*sample);
            Ok(())
        }
        fn estimate(&self, _t_s: f64) -> Option<teleop_safety::StateEstimate> {
            None
        }
        fn health(&self) -> teleop_safety::EstimatorHealth {
            teleop_safety::EstimatorHealth::Untrusted("recording".into())
        }
    }
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let settings = FlightSettings {
        imu: sim_sensors::ImuSettings {
            noise: sensor_types::ImuNoise {
                gyro_noise_density: 0.0,
                accel_noise_density: 0.0,
                gyro_random_walk: 0.0,
                accel_random_walk: 0.0,
            },
            ..sim_sensors::ImuSettings::default()
        },
        ..settings(true)
    };
    let mut flight = Flight::new(&world, settings).unwrap();
    let mut barrier = teleop_sim::GroundTruthBarrier::new(&world, 0.5);
    let mut operator = ScriptedOperator::new(vec![start], 0.0);
    let mut recorder = Recorder::default();
    for _ in 0..30 {
        flight
            .run_with(&mut operator, &mut barrier, &mut recorder, 1.0 / 60.0)
            .unwrap();
    }
    let samples = &recorder.0;
    assert_eq!(samples.len(), 100, "0.5 s at 200 Hz");
    for pair in samples.windows(2) {
        let dt_ns = pair[1].timestamp.as_nanos() - pair[0].timestamp.as_nanos();
        assert!((dt_ns - 5_000_000).abs() <= 1, "{dt_ns} ns");
    }
    for s in samples {
        assert!(
            (s.accel_m_s2 - Vector3::new(0.0, 0.0, 9.81)).norm() < 0.05,
            "{s:?}"
        );
    }
}
