//! Integrates a TUM-format depth folder and writes the map, a PLY mesh and per-frame timing.
//!
//! ```text
//! cargo run --release -p occmap-octree --example tum_integrate -- <folder> \
//!     [--depth-scale 5000] [--fx 525 --fy 525 --cx 319.5 --cy 239.5 | --intrinsics FILE] \
//!     [--resolution 0.05] [--max-range 5] [--out DIR]
//! ```
//!
//! `--intrinsics FILE` reads `fx fy cx cy` from the first non-comment line of FILE.

// A command-line tool reports to its terminal.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

use occmap_octree::tum::{TumOptions, integrate_tum_folder_with_progress};
use occmap_octree::{MapSettings, OccupancyMap};

/// Integrate a TUM-format depth folder (depth PNGs, `depth.txt`, `groundtruth.txt`) into an
/// occupancy map; writes the map (`map.occ`), its mesh (`mesh.ply`) and the time per frame
/// (`timing.csv`) to `--out`.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The TUM folder.
    folder: PathBuf,
    /// Depth PNG units per metre (5000 for TUM, 1000 for millimetres).
    #[arg(long, default_value_t = TumOptions::default().depth_scale, value_parser = positive)]
    depth_scale: f64,
    /// Focal length x, pixels [default: TUM fr1's 525].
    #[arg(long, value_parser = positive, conflicts_with = "intrinsics")]
    fx: Option<f64>,
    /// Focal length y, pixels [default: 525].
    #[arg(long, value_parser = positive, conflicts_with = "intrinsics")]
    fy: Option<f64>,
    /// Principal point x, pixels [default: 319.5].
    #[arg(long, value_parser = finite, conflicts_with = "intrinsics")]
    cx: Option<f64>,
    /// Principal point y, pixels [default: 239.5].
    #[arg(long, value_parser = finite, conflicts_with = "intrinsics")]
    cy: Option<f64>,
    /// A file whose first non-comment line is `fx fy cx cy` (pixels).
    #[arg(long, value_name = "FILE")]
    intrinsics: Option<PathBuf>,
    /// Voxel size of the map, m.
    #[arg(long, default_value_t = MapSettings::default().resolution_m, value_parser = positive, value_name = "M")]
    resolution: f64,
    /// Depth beyond this is not placed as a surface, m.
    #[arg(long, default_value_t = MapSettings::default().max_range_m, value_parser = positive, value_name = "M")]
    max_range: f64,
    /// The folder for the outputs (created if missing).
    #[arg(long, default_value = ".", value_name = "DIR")]
    out: PathBuf,
}

fn finite(v: &str) -> Result<f64, String> {
    v.parse::<f64>()
        .ok()
        .filter(|x| x.is_finite())
        .ok_or_else(|| "expected a finite number".into())
}

fn positive(v: &str) -> Result<f64, String> {
    match finite(v)? {
        x if x > 0.0 => Ok(x),
        _ => Err("expected a positive number".into()),
    }
}

/// `fx fy cx cy` from the first non-comment line of `path`.
fn read_intrinsics(path: &std::path::Path) -> Result<[f64; 4], String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let line = text
        .lines()
        .find(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
        .ok_or(format!("{}: no intrinsics line", path.display()))?;
    let v: Vec<f64> = line
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    match v[..] {
        [fx, fy, cx, cy] => Ok([fx, fy, cx, cy]),
        _ => Err(format!("{}: expected `fx fy cx cy`", path.display())),
    }
}

fn run() -> Result<(), String> {
    let args = Args::parse();
    let defaults = TumOptions::default();
    let [fx, fy, cx, cy] = match &args.intrinsics {
        Some(path) => read_intrinsics(path)?,
        None => [
            args.fx.unwrap_or(defaults.fx),
            args.fy.unwrap_or(defaults.fy),
            args.cx.unwrap_or(defaults.cx),
            args.cy.unwrap_or(defaults.cy),
        ],
    };
    let options = TumOptions {
        depth_scale: args.depth_scale,
        fx,
        fy,
        cx,
        cy,
        ..defaults
    };
    let settings = MapSettings {
        resolution_m: args.resolution,
        max_range_m: args.max_range,
        ..MapSettings::default()
    };
    let (folder, out) = (args.folder, args.out);
    let mut map = OccupancyMap::new(settings).map_err(|e| e.to_string())?;
    // Progress on stderr, hidden when it is not a terminal.
    let bar =
        indicatif::ProgressBar::with_draw_target(None, indicatif::ProgressDrawTarget::stderr());
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "integrating {bar:30} {pos}/{len} frames, {elapsed}",
    ) {
        bar.set_style(style);
    }
    let stats = integrate_tum_folder_with_progress(&folder, &options, &mut map, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })
    .map_err(|e| e.to_string())?;
    bar.finish_and_clear();
    std::fs::create_dir_all(&out).map_err(|e| e.to_string())?;
    map.save_file(out.join("map.occ"))
        .map_err(|e| e.to_string())?;
    map.extract_mesh()
        .write_ply_file(out.join("mesh.ply"))
        .map_err(|e| e.to_string())?;
    let mut csv = String::from("timestamp,integrate_ms,changed_blocks\n");
    let mut times: Vec<f64> = Vec::new();
    for s in &stats {
        let ms = s
            .integrate_ms
            .map_or(String::from("skipped"), |m| format!("{m:.3}"));
        csv.push_str(&format!(
            "{},{ms},{}\n",
            s.timestamp.to_decimal_secs(),
            s.changed_blocks
        ));
        times.extend(s.integrate_ms);
    }
    std::fs::write(out.join("timing.csv"), csv).map_err(|e| e.to_string())?;
    times.sort_by(f64::total_cmp);
    let median = times.get(times.len() / 2).copied().unwrap_or(0.0);
    println!(
        "{} frames ({} integrated), median {median:.2} ms per frame; {} observed voxels, {} bytes; wrote {}",
        stats.len(),
        times.len(),
        map.observed_voxel_count(),
        map.memory_bytes(),
        out.display()
    );
    Ok(())
}

fn main() -> ExitCode {
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tum_integrate: {e}");
            ExitCode::FAILURE
        }
    }
}
