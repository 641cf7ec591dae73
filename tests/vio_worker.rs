//! The VIO on its worker thread against the same VIO solved inline, fed the same flight's
//! data: the solutions are the same bit for bit, and between a frame and its solution the
//! estimate is the previous solution propagated with the IMU (recomputed here from the raw
//! samples with `vio-core`'s preintegration).

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use std::cell::RefCell;

use nalgebra::{Isometry3, Translation3};
use sensor_types::{GrayImage, ImuSample, Timestamp};
use sim_sensors::worlds;
use teleop_safety::{
    EstimatorHealth, PipelineError, StateEstimate, StateEstimator, VioEstimator, VioThreading,
};
use teleop_sim::{
    EstimatorInputs, Flight, FlightSettings, GroundTruthBarrier, RandomOperator, SimulatedEstimator,
};
use vio_core::{EstimatorSettings, NavState, Preintegration, StereoObservation};

#[derive(Debug, Default)]
struct Counts {
    /// Estimates while the worker had a frame, equal to the propagated previous solution.
    in_flight: usize,
    /// Estimates with the solution back, equal to the inline VIO's.
    solved: usize,
    /// In-flight estimates that differ from the inline one (the latency is visible).
    differ: usize,
}

/// Feeds one flight's data to an inline VIO (whose estimate the flight flies) and to one on
/// the worker, and checks the worker's estimates at every controller tick.
struct Twin {
    inline: VioEstimator,
    worker: VioEstimator,
    imu: Vec<ImuSample>,
    /// The inline VIO's newest solution before the newest frame.
    before_frame: Option<NavState>,
    settings: EstimatorSettings,
    counts: RefCell<Counts>,
}

impl Twin {
    fn new(threading: VioThreading) -> Self {
        let take_off = Isometry3::from_parts(
            Translation3::from(worlds::START_POINT.coords),
            Default::default(),
        );
        let settings = EstimatorSettings::default();
        Self {
            inline: VioEstimator::new(settings, take_off).unwrap(),
            worker: VioEstimator::new(settings, take_off)
                .unwrap()
                .with_threading(threading)
                .unwrap(),
            imu: Vec::new(),
            before_frame: None,
            settings,
            counts: RefCell::default(),
        }
    }

    /// The previous solution propagated to `t` with every sample received, in the pipeline's
    /// world.
    fn propagated(&self, t_s: f64) -> Option<Isometry3<f64>> {
        let s = self.before_frame?;
        let last = self.imu.last()?.timestamp;
        let t = Timestamp::from_secs_f64(t_s).min(last);
        let state = if t == s.timestamp {
            s
        } else {
            Preintegration::between(
                &self.imu,
                s.timestamp,
                t,
                s.gyro_bias,
                s.accel_bias,
                self.settings.imu_noise,
                self.settings.max_imu_gap_ns,
            )
            .ok()?
            .predict(&s, self.settings.gravity_m_s2)
        };
        Some(self.worker.gauge()? * state.t_w_b)
    }
}

impl StateEstimator for Twin {
    fn push_imu(&mut self, sample: &ImuSample) -> Result<(), PipelineError> {
        self.imu.push(*sample);
        self.inline.push_imu(sample)?;
        self.worker.push_imu(sample)
    }

    fn push_features(
        &mut self,
        t: Timestamp,
        observations: &[StereoObservation],
    ) -> Result<(), PipelineError> {
        self.before_frame = self.inline.estimator().and_then(|e| e.newest_state());
        self.inline.push_features(t, observations)?;
        self.worker.push_features(t, observations)
    }

    fn push_stereo(
        &mut self,
        _: Timestamp,
        _: &GrayImage,
        _: &GrayImage,
    ) -> Result<(), PipelineError> {
        unreachable!("a feature VIO is not given images")
    }

    fn estimate(&self, t_s: f64) -> Option<StateEstimate> {
        let inline = self.inline.estimate(t_s);
        let worker = self.worker.estimate(t_s);
        let mut counts = self.counts.borrow_mut();
        // The anchor is fixed once; the worker's comes with the first trusted solution back.
        if self.worker.gauge().is_some() {
            assert_eq!(self.worker.gauge(), self.inline.gauge(), "at {t_s} s");
        }
        if self.worker.estimator().is_some() {
            assert_eq!(self.worker.gauge(), self.inline.gauge(), "at {t_s} s");
            assert_eq!(worker, inline, "at {t_s} s");
            counts.solved += 1;
        } else if let Some(w) = &worker {
            let expected = self.propagated(t_s).expect("a propagated state");
            assert_eq!(w.t_w_b(), expected, "at {t_s} s");
            counts.in_flight += 1;
            counts.differ += usize::from(Some(w) != inline.as_ref());
        }
        inline
    }

    fn health(&self) -> EstimatorHealth {
        self.inline.health()
    }
}

impl SimulatedEstimator for Twin {
    fn inputs(&self) -> EstimatorInputs {
        self.inline.inputs()
    }
}

fn fly(twin: &mut Twin, duration_s: f64) {
    let world = worlds::depot();
    let settings = FlightSettings {
        start_w: worlds::START_POINT.coords,
        seed: 3,
        ..FlightSettings::default()
    };
    let mut perception = GroundTruthBarrier::new(&world, 0.5);
    let mut operator = RandomOperator::new(3, 1.5, 1.0);
    let mut flight = Flight::new(&world, settings).unwrap();
    let report = flight
        .run_with(&mut operator, &mut perception, twin, duration_s)
        .unwrap();
    assert!(report.summary.distance_m > 1.0, "{:?}", report.summary);
}

#[test]
fn the_worker_solves_as_inline_and_propagates_the_previous_solution_meanwhile() {
    // 20 ms: the solution is back within the next controller tick but one (60 Hz), so both
    // kinds of estimates occur.
    let mut twin = Twin::new(VioThreading::Worker { latency_s: 0.02 });
    fly(&mut twin, 6.0);
    let counts = twin.counts.into_inner();
    println!("{counts:?}");
    assert!(counts.solved > 100 && counts.in_flight > 100, "{counts:?}");
    assert!(counts.differ > 50, "{counts:?}");
    // The last frame's solution, waited for, is the inline one.
    twin.worker.sync().unwrap();
    let newest = |v: &VioEstimator| v.estimator().and_then(|e| e.newest_state());
    assert_eq!(newest(&twin.worker), newest(&twin.inline));
    assert!(newest(&twin.inline).is_some());
}

#[test]
fn solved_when_ready_the_call_sequence_and_so_the_solutions_are_the_inline_ones() {
    let mut twin = Twin::new(VioThreading::WorkerWhenReady);
    fly(&mut twin, 4.0);
    let counts = twin.counts.into_inner();
    println!("{counts:?}");
    assert!(counts.solved + counts.in_flight > 100, "{counts:?}");
    twin.worker.sync().unwrap();
    let newest = |v: &VioEstimator| v.estimator().and_then(|e| e.newest_state());
    assert_eq!(newest(&twin.worker), newest(&twin.inline));
    assert_eq!(twin.worker.health(), twin.inline.health());
}

#[test]
fn a_negative_or_non_finite_latency_is_refused() {
    let take_off = Isometry3::identity();
    for latency_s in [-0.01, f64::NAN, f64::INFINITY] {
        let result = VioEstimator::new(EstimatorSettings::default(), take_off)
            .unwrap()
            .with_threading(VioThreading::Worker { latency_s });
        let Err(e) = result else {
            panic!("{latency_s} accepted")
        };
        assert!(e.to_string().contains("latency"), "{e}");
    }
}
