//! Integrates a folder of depth frames with poses, TUM RGB-D or 7-Scenes layout, and writes
//! the map, a PLY mesh and per-frame timing; optionally checks the map against held-out frames.
//!
//! ```text
//! cargo run --release -p occmap-octree --example depth_integrate -- <folder> \
//!     [--depth-scale 5000] [--fx 525 --fy 525 --cx 319.5 --cy 239.5 | --intrinsics FILE] \
//!     [--resolution 0.05] [--max-range 5] [--noise-at-1m 0.0022] [--held-out] [--out DIR]
//! ```
//!
//! The layout is recognised: `depth.txt` + `groundtruth.txt` is TUM (16-bit PNGs in units of
//! `1 / depth-scale` m, poses interpolated at the frame times); `frame-XXXXXX.depth.png` +
//! `frame-XXXXXX.pose.txt` (in the folder or its `data/`) is 7-Scenes (millimetres, 0 and
//! 65535 invalid, 4 x 4 poses, `camera-intrinsics.txt` as a 3 x 3 matrix). `--intrinsics FILE`
//! reads `fx fy cx cy` on one line or a 3 x 3 matrix.
//!
//! With `--held-out` (7-Scenes layout), only the first half of the frames is integrated; the
//! map is rendered from every 5th pose of the second half and compared with those frames'
//! depth (`held_out.csv`: median, 90th percentile and median signed difference, coverage).

// A command-line tool reports to its terminal.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

use occmap_octree::seven_scenes::integrate_seven_scenes;
use occmap_octree::tum::{FrameStats, TumOptions, integrate_tum_folder_with_progress};
use occmap_octree::{MapSettings, OccupancyMap, compare_depth};
use sensor_types::seven_scenes::{SevenScenes, read_intrinsics};

/// Integrate a folder of depth frames with poses (TUM RGB-D: depth PNGs, `depth.txt`,
/// `groundtruth.txt`; or 7-Scenes: `frame-XXXXXX.depth.png` and `.pose.txt`) into an occupancy
/// map; writes the map (`map.occ`), its mesh (`mesh.ply`) and the time per frame
/// (`timing.csv`) to `--out`.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The folder (TUM or 7-Scenes layout, recognised by its files).
    folder: PathBuf,
    /// TUM layout: depth PNG units per metre (5000 for TUM, 1000 for millimetres).
    #[arg(long, default_value_t = TumOptions::default().depth_scale, value_parser = positive)]
    depth_scale: f64,
    /// TUM layout: focal length x, pixels [default: TUM fr1's 525].
    #[arg(long, value_parser = positive, conflicts_with = "intrinsics")]
    fx: Option<f64>,
    /// TUM layout: focal length y, pixels [default: 525].
    #[arg(long, value_parser = positive, conflicts_with = "intrinsics")]
    fy: Option<f64>,
    /// TUM layout: principal point x, pixels [default: 319.5].
    #[arg(long, value_parser = finite, conflicts_with = "intrinsics")]
    cx: Option<f64>,
    /// TUM layout: principal point y, pixels [default: 239.5].
    #[arg(long, value_parser = finite, conflicts_with = "intrinsics")]
    cy: Option<f64>,
    /// TUM layout: a file with `fx fy cx cy` on one line or a 3 x 3 intrinsic matrix.
    #[arg(long, value_name = "FILE")]
    intrinsics: Option<PathBuf>,
    /// Voxel size of the map, m.
    #[arg(long, default_value_t = MapSettings::default().resolution_m, value_parser = positive, value_name = "M")]
    resolution: f64,
    /// Depth beyond this is not placed as a surface, m.
    #[arg(long, default_value_t = MapSettings::default().max_range_m, value_parser = positive, value_name = "M")]
    max_range: f64,
    /// Depth noise standard deviation at 1 m (grows with depth squared), m [default: the
    /// map's D455-like 0.0022; a Kinect v1 has about 0.0016].
    #[arg(long, value_parser = nonnegative, value_name = "M")]
    noise_at_1m: Option<f64>,
    /// 7-Scenes layout: integrate the first half only and compare the map rendered from the
    /// second half's poses with their depth images (`held_out.csv`).
    #[arg(long)]
    held_out: bool,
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

fn nonnegative(v: &str) -> Result<f64, String> {
    match finite(v)? {
        x if x >= 0.0 => Ok(x),
        _ => Err("expected a number >= 0".into()),
    }
}

fn run() -> Result<(), String> {
    let args = Args::parse();
    let mut settings = MapSettings {
        resolution_m: args.resolution,
        max_range_m: args.max_range,
        ..MapSettings::default()
    };
    if let Some(sigma) = args.noise_at_1m {
        settings.noise_sigma_at_1m_m = sigma;
    }
    let (folder, out) = (args.folder.clone(), args.out.clone());
    let mut map = OccupancyMap::new(settings).map_err(|e| e.to_string())?;
    // Progress on stderr, hidden when it is not a terminal.
    let bar =
        indicatif::ProgressBar::with_draw_target(None, indicatif::ProgressDrawTarget::stderr());
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "integrating {bar:30} {pos}/{len} frames, {elapsed}",
    ) {
        bar.set_style(style);
    }
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let mut held_out_csv = None;
    let stats = if SevenScenes::is_seven_scenes(&folder) {
        let seq = SevenScenes::open(&folder).map_err(|e| e.to_string())?;
        let frames = seq.frames();
        let split = if args.held_out {
            frames.len() / 2
        } else {
            frames.len()
        };
        let stats = integrate_seven_scenes(&seq, &frames[..split], &mut map, progress)
            .map_err(|e| e.to_string())?;
        if args.held_out {
            held_out_csv = Some(held_out(&seq, &map, &frames[split..])?);
        }
        stats
    } else {
        if args.held_out {
            return Err("--held-out needs a 7-Scenes folder".into());
        }
        let defaults = TumOptions::default();
        let [fx, fy, cx, cy] = match &args.intrinsics {
            Some(path) => read_intrinsics(path).map_err(|e| e.to_string())?,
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
        integrate_tum_folder_with_progress(&folder, &options, &mut map, progress)
            .map_err(|e| e.to_string())?
    };
    bar.finish_and_clear();
    std::fs::create_dir_all(&out).map_err(|e| e.to_string())?;
    map.save_file(out.join("map.occ"))
        .map_err(|e| e.to_string())?;
    map.extract_mesh()
        .write_ply_file(out.join("mesh.ply"))
        .map_err(|e| e.to_string())?;
    write_timing(&stats, &out.join("timing.csv"))?;
    let mut times: Vec<f64> = stats.iter().filter_map(|s| s.integrate_ms).collect();
    times.sort_by(f64::total_cmp);
    let median = times.get(times.len() / 2).copied().unwrap_or(0.0);
    println!(
        "{} frames ({} integrated), median {median:.2} ms per frame; {} observed voxels, {:.1} MiB; wrote {}",
        stats.len(),
        times.len(),
        map.observed_voxel_count(),
        map.memory_bytes() as f64 / (1024.0 * 1024.0),
        out.display()
    );
    if let Some((csv, summary)) = held_out_csv {
        std::fs::write(out.join("held_out.csv"), csv).map_err(|e| e.to_string())?;
        println!("{summary}");
    }
    Ok(())
}

/// Renders the map from every 5th held-out pose and compares with the measured depth: the
/// CSV and a one-line summary.
fn held_out(
    seq: &SevenScenes,
    map: &OccupancyMap,
    frames: &[sensor_types::seven_scenes::SevenScenesFrame],
) -> Result<(String, String), String> {
    let mut csv = String::from("frame,median_abs_m,p90_abs_m,median_signed_m,coverage\n");
    let mut medians = Vec::new();
    for frame in frames.iter().step_by(5) {
        let measured = seq.read_depth(frame).map_err(|e| e.to_string())?;
        let rendered = map.render_depth(seq.camera(), &frame.t_w_c, map.settings().max_range_m, 1);
        let Some(a) = compare_depth(&rendered, &measured) else {
            continue;
        };
        let _ = writeln!(
            csv,
            "{},{:.4},{:.4},{:.4},{:.3}",
            frame.index,
            a.median_abs_m,
            a.p90_abs_m,
            a.median_signed_m,
            a.coverage()
        );
        medians.push(a.median_abs_m);
    }
    medians.sort_by(f64::total_cmp);
    let summary = match medians.get(medians.len() / 2) {
        Some(m) => format!(
            "held out: {} frames compared, median over frames of the median |rendered - measured| {:.1} mm (voxel {:.0} mm)",
            medians.len(),
            m * 1e3,
            map.settings().resolution_m * 1e3
        ),
        None => "held out: no frame had pixels to compare".into(),
    };
    Ok((csv, summary))
}

fn write_timing(stats: &[FrameStats], path: &std::path::Path) -> Result<(), String> {
    let mut csv = String::from("timestamp,integrate_ms,changed_blocks\n");
    for s in stats {
        let ms = s
            .integrate_ms
            .map_or(String::from("skipped"), |m| format!("{m:.3}"));
        let _ = writeln!(
            csv,
            "{},{ms},{}",
            s.timestamp.to_decimal_secs(),
            s.changed_blocks
        );
    }
    std::fs::write(path, csv).map_err(|e| format!("{}: {e}", path.display()))
}

fn main() -> ExitCode {
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("depth_integrate: {e}");
            ExitCode::FAILURE
        }
    }
}
