//! One controller tick of the closed loop (1/60 s of simulated flight: the filter, 20 dynamics
//! steps at 1.2 kHz with ground-truth collision checks, and the sensors due), in the depot with
//! a seeded random operator:
//! - `oracle`: the ground-truth barrier (no perception), the paper's 6 Hz position model;
//! - `mapped`: the depth camera at 15 Hz (640 x 480), the occupancy map and the TESDF, so a
//!   depth frame every fourth tick (the figure is the mean over ticks);
//! - `lookahead`: the ground-truth barrier with the 6-state model at every tick.
//!
//! `cargo bench --bench loop_step`. The real-time budget of a tick is 16.7 ms.

#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use sim_sensors::worlds;
use teleop_safety::{
    FilterModel, Flight, FlightSettings, GroundTruthBarrier, MappedPerception, PerceptionSettings,
    RandomOperator,
};

fn ticks(c: &mut Criterion) {
    let world = worlds::depot();
    let start = worlds::START_POINT.coords;
    let tick_s = 1.0 / 60.0;
    let mut group = c.benchmark_group("controller_tick");
    group.sample_size(20);

    for (name, model) in [
        ("oracle", FilterModel::Position),
        ("lookahead", FilterModel::Lookahead { horizon_s: 0.5 }),
    ] {
        let settings = FlightSettings {
            start_w: start,
            filter_model: model,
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
    let mut perception =
        MappedPerception::new(&world, &start, PerceptionSettings::default()).unwrap();
    let mut operator = RandomOperator::new(3, 2.0, 1.5);
    group.bench_function("mapped", |b| {
        b.iter(|| flight.run(&mut operator, &mut perception, tick_s).unwrap());
    });
    group.finish();
}

criterion_group!(benches, ticks);
criterion_main!(benches);
