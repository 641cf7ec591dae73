//! Times the field's updates on the map of `benches/tesdf_query.rs` (the depot, 12 frames of a
//! slow flight of a 640 x 480 depth camera at 0.05 m, 15 cm a frame): per frame the incremental
//! update, one thread and on the rayon pool, and a full computation; then the same flight
//! integrated by `occmap-octree`'s log-odds map (the map the pipeline really uses), and the
//! pipeline's motion (the same path at 1 m/s with depth at 15 Hz, 40 m depth range).
//!
//! With `--focused`, the focused update (`Tesdf::update_around` at the camera, what the
//! pipeline runs) along the pipeline's workload instead, per frame, with its statistics and the
//! blocks whose samples really changed; `--radius`, `--budget` and `--parallel` override the
//! defaults of `TesdfSettings`.
//!
//! ```text
//! cargo run --release -p tesdf --example update_profile [-- <frames>]
//! cargo run --release -p tesdf --example update_profile -- --focused [<frames>] [--radius M] [--budget N] [--parallel]
//! cargo run --release -p tesdf --example update_profile -- --help
//! ```
#![allow(clippy::print_stdout, clippy::print_stderr)] // a command-line tool prints

use clap::Parser;

#[path = "../tests/support/mod.rs"]
mod support;

use std::time::Instant;

use tesdf::{Tesdf, TesdfSettings};

/// CPU time of this thread (user + system), seconds, from `/proc/thread-self/stat` (Linux;
/// 10 ms ticks): unlike the wall clock, it does not count the time other processes run.
fn thread_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

/// One-thread CPU milliseconds per incremental update, over `rounds` passes through the frames.
fn cpu_ms_per_update<M: occmap_octree::OccupancySource>(
    maps: &[M],
    settings: TesdfSettings,
    rounds: usize,
) -> Option<f64> {
    let mut fields = Vec::new();
    let mut f = Tesdf::new(settings).ok()?;
    for m in maps {
        fields.push(f.clone());
        f.update(m).ok()?;
    }
    let mut n = 0;
    let mut cpu = 0.0;
    for _ in 0..rounds {
        for (k, m) in maps.iter().enumerate().skip(1) {
            let mut f = fields[k].clone();
            let t0 = thread_cpu_s()?;
            std::hint::black_box(f.update(m).ok()?);
            cpu += thread_cpu_s()? - t0;
            n += 1;
        }
    }
    Some(cpu * 1e3 / n as f64)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Per-frame incremental update times (ms) over the maps, with `settings`, repeated `reps`
/// times per frame from the previous frame's field (the best of the repeats).
fn incremental_ms<M: occmap_octree::OccupancySource + Clone>(
    maps: &[M],
    settings: TesdfSettings,
    reps: usize,
) -> Vec<f64> {
    let mut field = Tesdf::new(settings).unwrap_or_else(|e| panic!("{e}"));
    let _ = field.update(&maps[0]);
    let mut out = Vec::new();
    for m in &maps[1..] {
        let mut times = Vec::new();
        let mut next = field.clone();
        for _ in 0..reps {
            let mut f = field.clone();
            let t = Instant::now();
            let stats = f.update(m).unwrap_or_else(|e| panic!("{e}"));
            times.push(t.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(stats);
            next = f;
        }
        field = next;
        // The best of the repeats: the uncontended estimate on a shared machine.
        out.push(times.iter().copied().fold(f64::INFINITY, f64::min));
    }
    out
}

/// The per-frame figures of one workload.
fn profile<M: occmap_octree::OccupancySource + Clone>(name: &str, maps: &[M], cpu_rounds: usize) {
    println!("== {name}");
    let one = TesdfSettings {
        parallel: false,
        ..TesdfSettings::default()
    };
    let par = TesdfSettings::default();
    let frames = maps.len();
    let mut f = Tesdf::new(one).unwrap_or_else(|e| panic!("{e}"));
    let t = Instant::now();
    let stats = f
        .update(maps.last().unwrap_or_else(|| panic!("no frames")))
        .unwrap_or_else(|e| panic!("{e}"));
    println!(
        "full (1 thread): {:.1} ms, {stats:?}",
        t.elapsed().as_secs_f64() * 1e3
    );
    // Per-frame stats, and how many samples of the recomputed blocks really changed (what a
    // wavefront update touching only changed voxels would have to write).
    let mut g = Tesdf::new(one).unwrap_or_else(|e| panic!("{e}"));
    for (k, map) in maps.iter().enumerate().take(frames) {
        let before = g.clone();
        let s = g.update(map).unwrap_or_else(|e| panic!("{e}"));
        let mut changed_samples = 0usize;
        for (b, samples) in g.blocks() {
            changed_samples += match before.block_samples(b) {
                Some(old) => samples
                    .iter()
                    .zip(old.iter())
                    .filter(|(x, y)| x.to_bits() != y.to_bits())
                    .count(),
                None => samples.len(),
            };
        }
        println!(
            "frame {k}: changed {} class-changed {} recomputed {} regions {} voxels {} samples that changed {changed_samples}",
            s.reported_blocks,
            s.class_changed_blocks,
            s.recomputed_blocks,
            s.regions,
            s.region_voxels
        );
    }
    let (t1, tp) = (incremental_ms(maps, one, 7), incremental_ms(maps, par, 7));
    match cpu_ms_per_update(maps, one, cpu_rounds) {
        Some(ms) => println!("incremental per frame, 1 thread, CPU time (mean): {ms:.2} ms"),
        None => println!("no per-thread CPU clock here"),
    }
    println!(
        "incremental per frame (best of 7), 1 thread: median over frames {:.2} ms {:?}",
        median(t1.clone()),
        t1.iter()
            .map(|t| (t * 10.0).round() / 10.0)
            .collect::<Vec<_>>()
    );
    println!(
        "incremental per frame (best of 7), rayon:    median over frames {:.2} ms {:?}",
        median(tp.clone()),
        tp.iter()
            .map(|t| (t * 10.0).round() / 10.0)
            .collect::<Vec<_>>()
    );
}

/// The focused update ([`Tesdf::update_around`] at the camera) along a flight, one thread:
/// per frame the best of `reps` repeats from the previous frame's field, with its statistics.
fn profile_focused(
    name: &str,
    maps: &[occmap_octree::OccupancyMap],
    centres: &[nalgebra::Point3<f64>],
    settings: TesdfSettings,
    reps: usize,
) {
    println!("== {name}: update_around the camera, {settings:?}");
    let one = settings;
    let mut field = Tesdf::new(one).unwrap_or_else(|e| panic!("{e}"));
    let _ = field.update_around(&maps[0], &centres[0]);
    let mut times = Vec::new();
    for (k, (m, c)) in maps.iter().zip(centres).enumerate().skip(1) {
        let mut best = f64::INFINITY;
        let mut next = field.clone();
        let mut stats = tesdf::UpdateStats::default();
        for _ in 0..reps {
            let mut f = field.clone();
            let t = Instant::now();
            stats = f.update_around(m, c).unwrap_or_else(|e| panic!("{e}"));
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
            next = f;
        }
        // Blocks whose samples really changed (or appeared).
        let changed = next
            .blocks()
            .filter(|(b, samples)| {
                field.block_samples(*b).is_none_or(|old| {
                    samples
                        .iter()
                        .zip(old.iter())
                        .any(|(x, y)| x.to_bits() != y.to_bits())
                })
            })
            .count();
        field = next;
        times.push(best);
        println!(
            "frame {k}: {best:.2} ms, recomputed {} (changed {changed}) regions {} voxels {} pending {}",
            stats.recomputed_blocks, stats.regions, stats.region_voxels, stats.pending_blocks
        );
    }
    println!(
        "focused per frame (best of {reps}): median over frames {:.2} ms, max {:.2} ms",
        median(times.clone()),
        times.iter().copied().fold(0.0, f64::max)
    );
}

/// Time the distance field's updates on the bench's depot workload.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Depth frames of the flight [default: 12; 60 with --focused].
    frames: Option<usize>,
    /// The focused update (`Tesdf::update_around` at the camera, what the pipeline runs)
    /// along the pipeline's workload, per frame.
    #[arg(long)]
    focused: bool,
    /// With --focused: the focus radius, m [default: TesdfSettings'].
    #[arg(long, value_name = "M", requires = "focused")]
    radius: Option<f64>,
    /// With --focused: blocks beyond the radius updated per frame [default: TesdfSettings'].
    #[arg(long, value_name = "N", requires = "focused")]
    budget: Option<usize>,
    /// With --focused: on the rayon pool (else one thread).
    #[arg(long, requires = "focused")]
    parallel: bool,
}

fn main() {
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let args = Args::parse();
    if args.focused {
        let defaults = TesdfSettings::default();
        let settings = TesdfSettings {
            parallel: args.parallel,
            focus_radius_m: args.radius.unwrap_or(defaults.focus_radius_m),
            focus_block_budget: args.budget.unwrap_or(defaults.focus_block_budget),
            ..defaults
        };
        let frames = args.frames.unwrap_or(60);
        let poses = support::workload::path_poses(frames, support::workload::PIPELINE_STEP_M);
        let centres: Vec<_> = poses
            .iter()
            .map(|p| nalgebra::Point3::from(p.translation.vector))
            .collect();
        profile_focused(
            "pipeline: log-odds map, 1 m/s at 15 Hz (6.7 cm a frame), 40 m depth",
            &support::workload::pipeline_maps(frames),
            &centres,
            settings,
            7,
        );
        return;
    }
    let frames = args.frames.unwrap_or(12);
    profile(
        "bench map (last frame wins, 15 cm a frame)",
        &support::workload::maps(frames),
        6,
    );
    profile(
        "occmap-octree log-odds map (15 cm a frame, 6 m depth)",
        &support::workload::log_odds_maps(frames),
        10,
    );
    profile(
        "pipeline: log-odds map, 1 m/s at 15 Hz (6.7 cm a frame), 40 m depth",
        &support::workload::pipeline_maps(frames),
        10,
    );
}
