//! Each injected fault in a flight of the default pipeline through a random clutter world, the
//! operator flying straight lines through the obstacles: what the pipeline did (held within a
//! filter tick of the fault being visible to it, resumed when it cleared) and 0 collisions.
//! The simulator's truth is the reference: the true collisions, the true times.

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

use nalgebra::{Isometry3, Translation3};
use sim_sensors::worlds;
use teleop_safety::{FailSafe, MappedPerception, PerceptionSettings, PipelineSettings};
use teleop_sim::campaign::{Campaign, CampaignSettings, Shard};
use teleop_sim::faults::{FAR_REFERENCE_M, Fault, FaultOutcome, outcome};
use teleop_sim::scenario::{ScriptSettings, through_obstacles};
use teleop_sim::{Flight, FlightReport, FlightSettings, StateSource, VioSourceSettings};

/// A filter tick at 60 Hz, s.
const TICK_S: f64 = 1.0 / 60.0;
/// The depth camera's period, s.
const DEPTH_S: f64 = 1.0 / 15.0;

/// The depot, the operator on the paper's script (straight lines through the obstacles, seed
/// 1: the vehicle flies at about 0.7 m/s from the first second), the map built from the
/// depth camera, the state from `state`.
fn fly(fault: Fault, state: StateSource, duration_s: f64) -> (FlightReport, FaultOutcome) {
    fly_counting(fault, state, duration_s).0
}

/// [`fly`], and the depth frames the map integrated.
fn fly_counting(
    fault: Fault,
    state: StateSource,
    duration_s: f64,
) -> ((FlightReport, FaultOutcome), usize) {
    fly_with(fault, state, duration_s, &VioSourceSettings::default())
}

/// [`fly_counting`] with the VIO's settings.
fn fly_with(
    fault: Fault,
    state: StateSource,
    duration_s: f64,
    vio: &VioSourceSettings,
) -> ((FlightReport, FaultOutcome), usize) {
    let world = worlds::depot();
    let start = worlds::START_POINT;
    let (mut operator, _) = through_obstacles(&world, &start, 1, &ScriptSettings::default());
    let mut perception =
        MappedPerception::new(&start.coords, PerceptionSettings::default()).unwrap();
    let settings = FlightSettings {
        start_w: start.coords,
        faults: vec![fault],
        ..FlightSettings::default()
    };
    let mut flight = Flight::new(&world, settings).unwrap();
    let take_off = Isometry3::from_parts(Translation3::from(start.coords), Default::default());
    let mut estimator = state.estimator_with(take_off, vio).unwrap();
    let report = flight
        .run_with(
            &mut operator,
            &mut perception,
            estimator.as_mut(),
            duration_s,
        )
        .unwrap();
    let o = outcome(&fault, &report);
    assert_eq!(
        report.summary.collision_steps,
        0,
        "{}: {o:?}, {:?}",
        fault.name(),
        report.summary
    );
    ((report, o), perception.frames())
}

/// The fail-safe reasons of the ticks in `[from, to)`.
fn reasons(report: &FlightReport, from: f64, to: f64) -> Vec<FailSafe> {
    report
        .ticks
        .iter()
        .filter(|t| t.t_s >= from && t.t_s < to)
        .filter_map(|t| t.fail_safe)
        .collect()
}

#[test]
fn a_depth_dropout_holds_once_the_map_is_too_old_and_resumes_with_the_next_frame() {
    let fault = Fault::DepthDropout {
        start_s: 2.5,
        duration_s: 2.0,
    };
    let ((report, o), frames) = fly_counting(fault, StateSource::GroundTruth, 6.0);
    // 15 Hz for 6 s less the 2 s of the drop-out.
    assert_eq!(frames, 60);
    let age = PipelineSettings::default().max_map_age_s;
    // The last frame came at most one camera period before the drop-out: the map is too old
    // from then on, and the pipeline holds within a tick of it.
    let hold = o.first_hold_s.unwrap();
    assert!(hold <= age + TICK_S + 1e-9, "{hold}");
    assert!(hold >= age - DEPTH_S - 1e-9, "{hold}");
    assert!(
        reasons(&report, 2.5, 4.5)
            .iter()
            .all(|r| *r == FailSafe::MapStale)
    );
    // Held from then to the end of the window; resumed at the first frame after it.
    assert!(o.fail_safe_ticks as f64 >= (2.0 - age - DEPTH_S) / TICK_S - 1.0);
    assert!(o.resumed_s.unwrap() <= DEPTH_S + TICK_S + 1e-9, "{o:?}");
}

#[test]
fn a_stale_map_holds_while_its_frames_are_late_and_resumes_when_they_are_on_time() {
    let fault = Fault::StaleMap {
        start_s: 2.5,
        duration_s: 2.0,
        latency_s: 1.0,
    };
    let ((report, o), frames) = fly_counting(fault, StateSource::GroundTruth, 6.0);
    // Every frame reaches the map, the window's 1 s late (the last of them 5.5 s in).
    assert_eq!(frames, 90);
    let age = PipelineSettings::default().max_map_age_s;
    let hold = o.first_hold_s.unwrap();
    assert!(hold <= age + TICK_S + 1e-9, "{hold}");
    // Held at every tick after that until the window's end (the late frames, stamped 1 s
    // before they arrive, never make the map young enough), then resumed with the first
    // frame on time; the late frames still arriving after it do not make it old again.
    let held: Vec<_> = report
        .ticks
        .iter()
        .filter(|t| t.t_s >= 2.5 + hold && t.t_s < 4.5)
        .collect();
    assert!(held.iter().all(|t| t.fail_safe == Some(FailSafe::MapStale)));
    let resumed = o.resumed_s.unwrap();
    assert!(resumed <= DEPTH_S + TICK_S + 1e-9, "{o:?}");
    assert!(reasons(&report, 4.5 + resumed, 6.0).is_empty());
}

#[test]
fn bad_depth_pixels_neither_hold_nor_open_the_map() {
    let fault = Fault::BadPixels {
        start_s: 2.0,
        duration_s: 3.0,
        fraction: 0.05,
    };
    let (_, o) = fly(fault, StateSource::GroundTruth, 6.0);
    assert_eq!(o.fail_safe_ticks, 0, "{o:?}");
}

#[test]
fn bad_operator_references_are_held_or_corrected_at_once() {
    let fault = Fault::BadReferences {
        start_s: 2.5,
        duration_s: 1.5,
    };
    let (report, o) = fly(fault, StateSource::GroundTruth, 5.0);
    let ticks: Vec<_> = report
        .ticks
        .iter()
        .filter(|t| fault.active(t.t_s))
        .collect();
    assert_eq!(ticks.len(), o.ticks);
    for t in &ticks {
        // Every reference flown is a point near the vehicle: a NaN or infinite one is a hold,
        // the one 1 km away is cut to the certified point nearest it.
        assert!(t.applied_w.iter().all(|v| v.is_finite()), "{t:?}");
        assert!((t.applied_w - t.position_w).norm() < 3.0, "{t:?}");
        let far = (t.teleop_w - t.position_w).norm() > FAR_REFERENCE_M / 2.0;
        assert!(t.teleop_w.iter().any(|v| !v.is_finite()) || far, "{t:?}");
    }
    assert!(o.max_applied_offset_m < 3.0);
    // Afterwards the operator's references are flown again.
    assert_eq!(o.resumed_s, Some(0.0));
}

/// The largest distance between the estimated and the true position at the ticks in
/// `[from, to)`, m.
fn worst_error(report: &FlightReport, from: f64, to: f64) -> f64 {
    report
        .ticks
        .iter()
        .filter(|t| t.t_s >= from && t.t_s < to)
        .filter_map(|t| t.estimated_w.map(|e| (e - t.position_w).norm()))
        .fold(0.0, f64::max)
}

#[test]
fn an_imu_gap_holds_at_once_and_resumes_once_the_vio_has_started_again() {
    let fault = Fault::ImuGap {
        start_s: 2.5,
        duration_s: 0.5,
    };
    let (report, o) = fly(fault, StateSource::Vio, 6.0);
    // The first sample missing is the VIO's error: untrusted at the next tick.
    assert!(o.first_hold_s.unwrap() <= TICK_S + 1e-9, "{o:?}");
    assert!(
        reasons(&report, 2.5 + TICK_S, 3.0)
            .iter()
            .all(|r| *r == FailSafe::EstimatorUntrusted)
    );
    // It initialises again once the IMU is back (about a second here), in a new frame, which
    // the frames placed among the landmarks seen before tie to the map's: the estimate is
    // where the vehicle is (the take-off's anchor would put it where the VIO restarted
    // relative to the take-off, over a metre off here, as it did before).
    let resumed = o.resumed_s.unwrap();
    assert!(resumed <= 1.5, "{o:?}");
    let t_back = 3.0 + resumed;
    let moved = report
        .ticks
        .iter()
        .find(|t| t.t_s >= t_back)
        .map(|t| (t.position_w - worlds::START_POINT.coords).norm())
        .unwrap();
    assert!(
        moved > 0.5,
        "the vehicle must be away from the take-off: {moved} m"
    );
    let error = worst_error(&report, t_back, 6.0);
    assert!(error < 0.1, "{error} m after resuming at {t_back} s");
}

#[test]
fn a_stereo_dropout_of_two_seconds_is_flown_through_on_the_imu() {
    let fault = Fault::StereoDropout {
        start_s: 2.5,
        duration_s: 2.0,
    };
    let (report, o) = fly(fault, StateSource::Vio, 6.0);
    // Two seconds of IMU alone from a converged state drift a few centimetres: the VIO stays
    // trusted and the operator flies on.
    assert_eq!(o.fail_safe_ticks, 0, "{o:?}");
    let error = worst_error(&report, 2.5, 4.5);
    assert!(error < 0.1, "{error}");
    assert!(o.max_applied_offset_m > 0.3, "{o:?}");
}

#[test]
fn an_accelerometer_bias_jump_is_seen_by_the_vio_which_estimates_the_new_bias() {
    let fault = Fault::AccelBiasJump {
        start_s: 2.5,
        bias_m_s2: [1.0, 0.5, -0.5],
    };
    // Without the consistency gate the jump goes unnoticed: the estimate leaves the truth by
    // decimetres (the map it builds in its drifting frame, and the filter on it, then end
    // the flight as infeasible; 0 collisions, asserted by `fly_with`).
    let mut blind = VioSourceSettings::default();
    blind.features.imu_consistency_gate = f64::INFINITY;
    let ((report, _), _) = fly_with(fault, StateSource::Vio, 8.0, &blind);
    let unnoticed = worst_error(&report, 2.5, 8.0);
    assert!(unnoticed > 0.3, "{unnoticed}");
    // With it, the IMU disagrees with the images within a few frames, the VIO releases the
    // accelerometer bias, and the images decide the new one: the estimate stays within
    // centimetres of the truth and the flight goes on certified.
    let (report, o) = fly(fault, StateSource::Vio, 8.0);
    let error = worst_error(&report, 2.5, 8.0);
    println!("bias jump: worst estimate error {error:.3} m (unnoticed: {unnoticed:.3} m), {o:?}");
    assert!(error < 0.1, "{error}");
    let certified_at_the_end = report
        .ticks
        .iter()
        .filter(|t| t.t_s >= 7.0)
        .all(|t| t.fail_safe.is_none());
    assert!(certified_at_the_end, "{o:?}");
}

#[test]
fn jittered_and_reordered_stamps_hold_the_vio_until_they_are_in_order_again() {
    let fault = Fault::TimestampJitter {
        start_s: 2.5,
        duration_s: 2.0,
        jitter_s: 0.01,
    };
    let (report, o) = fly(fault, StateSource::Vio, 6.0);
    // A sample stamped before the last one is the VIO's error: untrusted within a tick.
    assert!(o.first_hold_s.unwrap() <= TICK_S + 1e-9, "{o:?}");
    assert!(
        reasons(&report, 2.5 + TICK_S, 4.5)
            .iter()
            .all(|r| *r == FailSafe::EstimatorUntrusted || *r == FailSafe::Infeasible)
    );
    assert!(o.resumed_s.unwrap() <= 0.5, "{o:?}");
}

#[test]
fn a_campaign_sample_with_every_fault_has_no_collision() {
    // Seeds 9k + 1, k = 1 ... 8: every fault once, the straight-line operator among posts
    // down to 3 cm, 5 s each.
    let settings = CampaignSettings {
        first_seed: 10,
        count: 64,
        shard: Shard { index: 0, count: 9 },
        faults: true,
        duration_s: 5.0,
        filter: true,
    };
    assert_eq!(settings.seeds(), vec![10, 19, 28, 37, 46, 55, 64, 73]);
    let campaign = Campaign::run(
        &settings,
        &FlightSettings::default(),
        &PerceptionSettings::default(),
        |_| {},
    );
    assert!(campaign.failed.is_empty(), "{:?}", campaign.failed);
    let mut kinds: Vec<&str> = campaign
        .rows
        .iter()
        .filter_map(|r| r.fault.as_deref())
        .collect();
    kinds.sort_unstable();
    let mut all = Fault::NAMES.to_vec();
    all.sort_unstable();
    assert_eq!(kinds, all);
    assert_eq!(
        campaign.collided_seeds(),
        Vec::<u64>::new(),
        "{}",
        campaign.markdown()
    );
}
