//! Query and update throughput of the field on a depot map built from simulated depth frames
//! (0.05 m voxels, 640 x 480 D455-like frames), against a dense `Vec<f32>` grid with the same
//! trilinear interpolation (the practical limit) and a naive per-voxel hash look-up.
#![allow(
    missing_docs,
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::print_stderr
)] // bench harness: reports the map it measures on

#[path = "../crates/tesdf/tests/support/mod.rs"]
mod support;

use std::hint::black_box;
use std::time::Duration;

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::{Point3, Vector3};
use occmap_octree::OccupancySource;
use support::workload;
use tesdf::{Tesdf, TesdfSettings};
/// Frames of the flight (fewer in debug builds).
const FRAMES: usize = if cfg!(debug_assertions) { 2 } else { 12 };
const QUERIES: usize = 100_000;
/// Frames of the focused-update flight, and how many of them (the start) are not measured.
const FOCUS_FRAMES: usize = if cfg!(debug_assertions) { 3 } else { 60 };
const FOCUS_SKIP: usize = if cfg!(debug_assertions) { 1 } else { 15 };

fn bench(c: &mut Criterion) {
    let maps = workload::maps(FRAMES);
    let last = maps.last().unwrap();
    let mut field = Tesdf::new(TesdfSettings::default()).unwrap();
    field.update(last).unwrap();
    let dense = workload::Dense::new(&field);
    let naive = workload::PerVoxel::new(&field);

    let (along, random, lo, hi) = workload::query_points(last, FRAMES, QUERIES);
    let mut observed = Vec::new();
    last.observed_blocks(&mut observed);
    eprintln!(
        "map: {} observed blocks, {} stored field blocks, bounds {:?}..{:?} blocks, dense grid {:?} ({} MB)",
        observed.len(),
        field.stored_blocks(),
        lo,
        hi,
        dense.dims,
        dense.values.len() * 4 / 1_000_000
    );

    let mut g = c.benchmark_group("tesdf_query");
    g.throughput(Throughput::Elements(QUERIES as u64));
    for (name, points) in [("flight", &along), ("random", &random)] {
        g.bench_function(format!("{name}/cursor"), |b| {
            b.iter(|| {
                let mut cursor = field.cursor();
                let mut acc = 0.0;
                for p in points.iter() {
                    let s = cursor.sample(p);
                    acc += s.h_m + s.gradient.x;
                }
                black_box(acc)
            })
        });
        g.bench_function(format!("{name}/value_and_gradient"), |b| {
            b.iter(|| {
                let mut acc = 0.0;
                for p in points.iter() {
                    let (h, grad) = field.value_and_gradient(&p.coords);
                    acc += h + grad.x;
                }
                black_box(acc)
            })
        });
        g.bench_function(format!("{name}/dense_grid"), |b| {
            b.iter(|| {
                let mut acc = 0.0;
                for p in points.iter() {
                    let (h, grad) = dense.value_and_gradient(p);
                    acc += h + grad.x;
                }
                black_box(acc)
            })
        });
        g.bench_function(format!("{name}/per_voxel_hash"), |b| {
            b.iter(|| {
                let mut acc = 0.0;
                for p in points.iter() {
                    let (h, grad) = naive.value_and_gradient(p);
                    acc += h + grad.x;
                }
                black_box(acc)
            })
        });
    }
    // A collision envelope: 64 points on a 0.4 m box around each flight point (1000 boxes).
    let envelope: Vec<Vector3<f64>> = (0..64)
        .map(|i| {
            Vector3::new(
                f64::from(i & 3) - 1.5,
                f64::from((i >> 2) & 3) - 1.5,
                f64::from(i >> 4) - 1.5,
            ) * (0.4 / 3.0)
        })
        .collect();
    let centres: Vec<Point3<f64>> = along.iter().step_by(100).copied().collect();
    g.throughput(Throughput::Elements(
        (centres.len() * envelope.len()) as u64,
    ));
    g.bench_function("envelope/min_sample", |b| {
        let mut pts = vec![Point3::origin(); envelope.len()];
        b.iter(|| {
            let mut acc = 0.0;
            for c in &centres {
                for (p, e) in pts.iter_mut().zip(&envelope) {
                    *p = c + e;
                }
                acc += field.min_sample(&pts).map_or(0.0, |(_, s)| s.h_m);
            }
            black_box(acc)
        })
    });
    g.finish();

    let mut u = c.benchmark_group("tesdf_update");
    u.sample_size(10);
    u.bench_function("full/depot_flight", |b| {
        b.iter(|| {
            let mut f = Tesdf::new(TesdfSettings::default()).unwrap();
            black_box(f.update(last).unwrap())
        })
    });
    // Incremental: the field after frame k - 1, updated with the map after frame k; chunks on
    // the rayon pool (the default) and on one thread. First the bench map above (15 cm a
    // frame, "last frame wins"), then the pipeline's workload: the same path at the closed
    // loop's 1 m/s with depth at 15 Hz (6.7 cm a frame), 40 m depth range, integrated by
    // `occmap-octree`'s log-odds map with its default settings.
    let pipeline = workload::pipeline_maps(FRAMES);
    for (name, parallel, pipe) in [
        ("incremental/per_frame", true, false),
        ("incremental/per_frame_one_thread", false, false),
        ("pipeline_1m_s_15hz/per_frame", true, true),
        ("pipeline_1m_s_15hz/per_frame_one_thread", false, true),
    ] {
        let settings = TesdfSettings {
            parallel,
            ..TesdfSettings::default()
        };
        let mut before = Vec::new();
        let mut f = Tesdf::new(settings).unwrap();
        let n = maps.len();
        for k in 0..n {
            before.push(f.clone());
            let stats = if pipe {
                f.update(&pipeline[k])
            } else {
                f.update(&maps[k])
            }
            .unwrap();
            if parallel {
                eprintln!("{name} frame update: {stats:?}");
            }
        }
        let mut k = 1;
        u.bench_function(name, |b| {
            b.iter_batched(
                || {
                    k = k % (n - 1) + 1;
                    (before[k].clone(), k)
                },
                |(mut f, k)| {
                    black_box(if pipe {
                        f.update(&pipeline[k]).unwrap()
                    } else {
                        f.update(&maps[k]).unwrap()
                    })
                },
                BatchSize::LargeInput,
            )
        });
    }
    // Focused (`update_around` the camera, the default radius and extra blocks: what the
    // pipeline runs after each depth frame) on a longer flight of the pipeline's workload, so
    // that the frames measured (from the 16th on) are past the start, where everything is new.
    let poses = workload::path_poses(FOCUS_FRAMES, workload::PIPELINE_STEP_M);
    let focused = workload::pipeline_maps(FOCUS_FRAMES);
    for (name, parallel) in [
        ("pipeline_1m_s_15hz/focused_per_frame", true),
        ("pipeline_1m_s_15hz/focused_per_frame_one_thread", false),
    ] {
        let settings = TesdfSettings {
            parallel,
            ..TesdfSettings::default()
        };
        let centre = |k: usize| Point3::from(poses[k].translation.vector);
        let mut before = Vec::new();
        let mut f = Tesdf::new(settings).unwrap();
        let mut recomputed = Vec::new();
        for (k, map) in focused.iter().enumerate() {
            before.push(f.clone());
            let stats = f.update_around(map, &centre(k)).unwrap();
            if k >= FOCUS_SKIP {
                recomputed.push(stats.recomputed_blocks);
            }
        }
        recomputed.sort_unstable();
        eprintln!(
            "{name}: blocks recomputed per measured frame, median {} (max {}); {} pending at the end",
            recomputed.get(recomputed.len() / 2).copied().unwrap_or(0),
            recomputed.last().copied().unwrap_or(0),
            f.pending_blocks()
        );
        let first = FOCUS_SKIP.min(FOCUS_FRAMES - 1);
        let mut k = first;
        u.bench_function(name, |b| {
            b.iter_batched(
                || {
                    k = if k + 1 < FOCUS_FRAMES { k + 1 } else { first };
                    (before[k].clone(), k)
                },
                |(mut f, k)| black_box(f.update_around(&focused[k], &centre(k)).unwrap()),
                BatchSize::LargeInput,
            )
        });
    }
    u.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
