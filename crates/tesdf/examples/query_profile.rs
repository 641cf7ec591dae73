//! Query throughput on the map of `benches/tesdf_query.rs`, timed as the best of many short
//! runs: an estimate of the uncontended speed on a shared, loaded machine, where criterion's
//! means measure the load as much as the code. Same points, same baselines as the bench.
//!
//! ```text
//! cargo run --release -p tesdf --example query_profile
//! ```
#![allow(clippy::print_stdout)] // a command-line tool prints

#[path = "../tests/support/mod.rs"]
mod support;

use std::hint::black_box;
use std::time::Instant;

use nalgebra::Point3;
use support::workload;
use tesdf::{Tesdf, TesdfSettings};

/// Points per short run.
const CHUNK: usize = 5_000;

/// Best queries per second of `f` over runs of `CHUNK` points, cycling through `points`.
fn best_rate(points: &[Point3<f64>], runs: usize, mut f: impl FnMut(&[Point3<f64>]) -> f64) -> f64 {
    let mut best = f64::INFINITY;
    for r in 0..runs {
        let start = (r * CHUNK) % (points.len() - CHUNK);
        let chunk = &points[start..start + CHUNK];
        let t = Instant::now();
        black_box(f(chunk));
        best = best.min(t.elapsed().as_secs_f64());
    }
    CHUNK as f64 / best
}

/// TESDF query throughput on the bench's map, the best of many short runs (no options).
#[derive(clap::Parser)]
#[command(version)]
struct Args {}

fn main() -> Result<(), tesdf::TesdfError> {
    let Args {} = <Args as clap::Parser>::parse();
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let frames = 12;
    let maps = workload::maps(frames);
    let Some(last) = maps.last() else {
        return Ok(());
    };
    let mut field = Tesdf::new(TesdfSettings::default())?;
    field.update(last)?;
    let dense = workload::Dense::new(&field);
    let naive = workload::PerVoxel::new(&field);
    let (along, random, _, _) = workload::query_points(last, frames, 100_000);
    let runs = 2000;
    println!("queries per second, best of {runs} runs of {CHUNK} points (M/s):");
    for (name, points) in [("flight", &along), ("random", &random)] {
        let cursor = best_rate(points, runs, |pts| {
            let mut c = field.cursor();
            pts.iter()
                .map(|p| {
                    let s = c.sample(p);
                    s.h_m + s.gradient.x
                })
                .sum()
        });
        let vg = best_rate(points, runs, |pts| {
            pts.iter()
                .map(|p| {
                    let (h, g) = field.value_and_gradient(&p.coords);
                    h + g.x
                })
                .sum()
        });
        let d = best_rate(points, runs, |pts| {
            pts.iter()
                .map(|p| {
                    let (h, g) = dense.value_and_gradient(p);
                    h + g.x
                })
                .sum()
        });
        let n = best_rate(points, runs / 10, |pts| {
            pts.iter()
                .map(|p| {
                    let (h, g) = naive.value_and_gradient(p);
                    h + g.x
                })
                .sum()
        });
        println!(
            "{name}: cursor {:.1}, value_and_gradient {:.1}, dense grid {:.1}, per-voxel hash {:.2}; cursor / dense {:.2}",
            cursor * 1e-6,
            vg * 1e-6,
            d * 1e-6,
            n * 1e-6,
            cursor / d
        );
    }
    Ok(())
}
