//! One controller tick of the closed loop (1/60 s of simulated flight: the filter, 20 dynamics
//! steps at 1.2 kHz with ground-truth collision checks, and the sensors due), in the depot with
//! a seeded random operator:
//! - `oracle`: the ground-truth barrier (no perception), the paper's 6 Hz position model;
//! - `mapped`: the depth camera at 15 Hz (640 x 480), the occupancy map and the TESDF, so a
//!   depth frame every fourth tick (the figure is the mean over ticks);
//! - `lookahead`: the ground-truth barrier with the 6-state model at every tick;
//! - `trajectory`: the ground-truth barrier with the default certification of every reference
//!   by its predicted flight (the `mapped` case flies the default too).
//!
//! And one certification alone (`certify_mapped/*`: `SafetyPipeline::certify` with the
//! default trajectory certification on the mapped TESDF of a 4 s depot flight, the vehicle
//! moving at about 1 m/s): its last reference, 1 m ahead in free space (it passes; held, and
//! moving: alternating with one 1 cm beside it), and one through the wall ahead (corrected).
//!
//! `cargo bench --bench loop_step`. The real-time budget of a tick is 16.7 ms.

#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;
use sim_sensors::worlds;
use teleop_safety::{
    EstimatorHealth, FilterModel, MappedPerception, PerceptionSettings, PipelineSettings,
    PositionReference, SafetyPipeline, StateEstimate,
};
use teleop_sim::{Flight, FlightSettings, GroundTruthBarrier, RandomOperator, ScriptedOperator};

fn ticks(c: &mut Criterion) {
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let tick_s = 1.0 / 60.0;
    let mut group = c.benchmark_group("controller_tick");
    group.sample_size(20);

    for (name, model) in [
        ("oracle", FilterModel::Position),
        ("lookahead", FilterModel::LOOKAHEAD),
        ("trajectory", FilterModel::Trajectory),
    ] {
        let settings = FlightSettings {
            start_w: start,
            pipeline: PipelineSettings {
                filter_model: model,
                ..PipelineSettings::default()
            },
            ..FlightSettings::default()
        };
        let mut flight = Flight::new(&world, settings).unwrap();
        let mut barrier = GroundTruthBarrier::new(&world, 0.5);
        let mut operator = RandomOperator::new(3, 2.0, 1.5);
        group.bench_function(name, |b| {
            b.iter(|| flight.run(&mut operator, &mut barrier, tick_s).unwrap());
        });
    }

    let settings = FlightSettings {
        start_w: start,
        ..FlightSettings::default()
    };
    let mut flight = Flight::new(&world, settings).unwrap();
    let mut perception = MappedPerception::new(&start, PerceptionSettings::default()).unwrap();
    let mut operator = RandomOperator::new(3, 2.0, 1.5);
    group.bench_function("mapped", |b| {
        b.iter(|| flight.run(&mut operator, &mut perception, tick_s).unwrap());
    });
    group.finish();
}

fn certify(c: &mut Criterion) {
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    // Out over the open floor along 22.5° at 1 m/s for 4 s, mapping as it goes (the first
    // obstacle near this line, a shelf post 0.09 m from it, is 7.6 m down it).
    let heading = Vector3::new(0.923_879_5, 0.382_683_4, 0.0);
    let mut operator =
        ScriptedOperator::new(vec![start, start + heading * 13.0], 1.0).with_lead(1.0);
    let mut perception = MappedPerception::new(&start, PerceptionSettings::default()).unwrap();
    let mut flight = Flight::new(
        &world,
        FlightSettings {
            start_w: start,
            ..FlightSettings::default()
        },
    )
    .unwrap();
    let report = flight.run(&mut operator, &mut perception, 4.0).unwrap();
    let t_s = report.sim_time_s;
    let state = *flight.state();
    let estimate = StateEstimate::exact(t_s, &state);
    let yaw = state.q_w_b.euler_angles().2;
    let mut group = c.benchmark_group("certify_mapped");
    // The operator's last reference of the flight (1 m ahead, flown untouched), and one 12 m
    // ahead, through the wall.
    let last = report.ticks.last().unwrap();
    assert_eq!(last.applied_w, last.teleop_w);
    // `passes_moving`: the passing reference and one 1 cm beside it in turn, so that no tick
    // repeats the last one's reference (the field's refresh around it is not skipped).
    let beside = last.teleop_w + Vector3::new(0.0, 0.0, 0.01);
    for (name, targets, unchanged) in [
        ("passes", [last.teleop_w; 2], true),
        ("passes_moving", [last.teleop_w, beside], true),
        ("corrected", [state.position_w + heading * 12.0; 2], false),
    ] {
        let references = targets.map(|t| PositionReference::new(t, yaw));
        let mut pipeline = SafetyPipeline::new(PipelineSettings::default())
            .unwrap()
            .with_hold(state.position_w, yaw);
        let mut k = 0usize;
        let mut tick = |pipeline: &mut SafetyPipeline| {
            k += 1;
            let reference = &references[k % 2];
            let d = pipeline
                .certify(
                    t_s,
                    reference,
                    Some(&estimate),
                    &EstimatorHealth::Trusted,
                    &mut perception,
                )
                .unwrap();
            (d, reference.position_w)
        };
        for _ in 0..2 {
            let (d, r) = tick(&mut pipeline);
            assert_eq!(d.applied_w == r, unchanged, "{d:?}");
        }
        // The same pipeline certifies again and again, as at 60 Hz with a steady reference.
        group.bench_function(name, |b| b.iter(|| tick(&mut pipeline)));
    }
    group.finish();
}

criterion_group!(benches, ticks, certify);
criterion_main!(benches);
