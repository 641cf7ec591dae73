//! Runs the stereo-inertial odometry on an EuRoC-format folder and writes the trajectory
//! (TUM format) and per-frame timing.
//!
//! ```text
//! cargo run --release -p vio-core --example euroc -- <folder> --out traj.txt [--timing timing.csv]
//! cargo run --release -p vio-core --example euroc -- --help
//! ```
//!
//! Prints the median / p90 / max processing time per stereo frame, the frames tracked, the
//! malformed rows skipped (`--strict` makes one an error), and, when the folder has ground
//! truth (17 or 8 columns), the ATE after an SE(3) and after a position + yaw alignment and the
//! RPE over 1 s.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

use sensor_types::{EurocDataset, StampedPose};
use vio_core::eval::{Alignment, ate, rpe};
use vio_core::{VioSettings, VisualInertialOdometry};

/// Run the stereo-inertial odometry of vio-core on an EuRoC (ASL) folder: writes the
/// trajectory (TUM format) and, on request, the time taken per stereo frame, the ground truth
/// as TUM, a top-down figure and the loop-corrected keyframes with the loop closures; prints the timing summary, the malformed rows skipped and,
/// when the folder has ground truth, the ATE after SE(3) and after position + yaw alignment
/// and the RPE over 1 s.
/// Warnings (skipped rows, missing images, IMU gaps) go to stderr; RUST_LOG=info for more.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The dataset folder (the one holding `mav0/`, or `mav0/` itself).
    folder: PathBuf,
    /// Where to write the estimated trajectory (TUM: `t x y z qx qy qz qw`, seconds).
    #[arg(long, default_value = "traj.txt", value_name = "FILE")]
    out: PathBuf,
    /// Where to write the per-frame timing (CSV, milliseconds).
    #[arg(long, value_name = "FILE")]
    timing: Option<PathBuf>,
    /// Stop at the first malformed row of a CSV file instead of skipping it with a warning.
    #[arg(long)]
    strict: bool,
    /// Also write the dataset's ground truth as a TUM trajectory (for other tools: e.g.
    /// `evo_ape tum GT traj.txt -a`).
    #[arg(long, value_name = "FILE")]
    ground_truth_out: Option<PathBuf>,
    /// Draw the estimate, SE(3)-aligned, over the ground truth, seen from above (SVG).
    #[arg(long, value_name = "FILE.svg")]
    figure: Option<PathBuf>,
    /// Close loops beside the odometry (vio_core::slam::LoopCloser, inline) and write into
    /// this folder `global.tum` (the loop-corrected keyframes, TUM) and `loop_closures.csv`
    /// (the accepted closures: keyframes, times, relative pose, inliers).
    #[arg(long, value_name = "DIR")]
    loop_closure: Option<PathBuf>,
}

/// On-CPU time of the calling thread, ns (Linux `/proc/thread-self/schedstat`): what one
/// core costs, independent of other processes sharing the machine.
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[allow(clippy::print_stdout, clippy::print_stderr)]
fn run() -> Result<(), String> {
    let args = Args::parse();
    let options = sensor_types::ReadOptions {
        strict: args.strict,
    };
    let ds = EurocDataset::read_with(&args.folder, options).map_err(|e| e.to_string())?;
    let settings =
        VioSettings::from_euroc(&ds).ok_or("the dataset has no cam0/cam1 calibration")?;
    let mut vio = VisualInertialOdometry::new(settings).map_err(|e| e.to_string())?;
    let mut closer = args.loop_closure.as_ref().map(|_| {
        vio_core::slam::LoopCloser::new(
            settings.estimator.rig,
            settings.estimator.t_b_c,
            vio_core::slam::SlamSettings::default(),
        )
    });
    let (Some(cam0), Some(cam1)) = (ds.cam0.as_ref(), ds.cam1.as_ref()) else {
        return Err("the dataset has no cam0/cam1".into());
    };
    let pairs = ds.stereo_pairs();
    let mut imu = ds.imu.iter().peekable();
    let mut trajectory = Vec::new();
    let mut timing =
        vec!["timestamp_ns,frontend_ms,total_ms,total_cpu_ms,stereo_features,status".to_string()];
    let (mut totals, mut fronts, mut cpus) = (Vec::new(), Vec::new(), Vec::new());
    let (mut tracked, mut warnings) = (0usize, 0usize);
    // Progress on stderr, hidden when it is not a terminal.
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(pairs.len() as u64),
        indicatif::ProgressDrawTarget::stderr(),
    );
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "odometry {bar:30} {pos}/{len} stereo frames, {elapsed}",
    ) {
        bar.set_style(style);
    }
    for &(t, i0, i1) in &pairs {
        bar.inc(1);
        // The IMU up to the first sample at or after the frame, so that it covers the frame's
        // time (a real recording's clocks need not put a sample exactly on it; MH_01's are
        // 10 µs apart from its images).
        while let Some(s) = imu.next_if(|s| s.timestamp <= t) {
            // Rejected samples and gaps are logged and reported with the next frame.
            let _ = vio.push_imu(*s);
        }
        if let Some(s) = imu.next() {
            let _ = vio.push_imu(*s);
        }
        // Images are read outside the timed part (as a camera driver would deliver them).
        let images = (cam0.load(i0), cam1.load(i1));
        let cpu0 = thread_cpu_ns();
        let (out, left) = match images {
            (Ok(Some(l)), Ok(Some(r))) => (vio.push_stereo_images(t, &l, &r), Some(l)),
            // Unreadable: the odometry reports it (warning and health).
            _ => (
                vio.push_stereo_png(t, &cam0.frames[i0].path, &cam1.frames[i1].path),
                None,
            ),
        };
        let cpu_ms = match (cpu0, thread_cpu_ns()) {
            (Some(a), Some(b)) => b.saturating_sub(a) as f64 * 1e-6,
            _ => f64::NAN,
        };
        if !out.warnings.is_empty() {
            warnings += 1;
            bar.suspend(|| eprintln!("{t}: {:?}", out.warnings));
        }
        if out.frontend.is_some() {
            totals.push(out.total_time_s);
            fronts.push(out.frontend_time_s);
            cpus.push(cpu_ms * 1e-3);
        }
        let stereo = out.frontend.as_ref().map_or(0, |f| f.stats.stereo);
        timing.push(format!(
            "{},{:.3},{:.3},{cpu_ms:.3},{stereo},{:?}",
            t.as_nanos(),
            out.frontend_time_s * 1e3,
            out.total_time_s * 1e3,
            out.status
        ));
        if out.is_trusted() {
            tracked += 1;
            // A trusted frame far enough from the last keyframe is the loop closer's next.
            if let (Some(closer), Some(left), Some(frame), Some(s)) = (
                closer.as_mut(),
                left.as_ref(),
                out.frontend.as_ref(),
                vio.state_at(t),
            ) && closer.wants_keyframe(&s.t_w_b)
                && let Some(added) = closer.add_keyframe(t, s.t_w_b, left, &frame.features)
                && added.closure.is_some()
            {
                closer.optimize();
            }
        }
        if let Some(s) = vio.state_at(t) {
            trajectory.push(StampedPose {
                timestamp: t,
                t_w_b: s.t_w_b,
            });
        }
    }
    bar.finish_and_clear();
    sensor_types::tum::write_tum_trajectory(&args.out, &trajectory).map_err(|e| e.to_string())?;
    if let (Some(dir), Some(closer)) = (&args.loop_closure, closer.as_mut()) {
        closer.optimize();
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let global: Vec<StampedPose> = closer
            .global_keyframes()
            .into_iter()
            .map(|(timestamp, t_w_b)| StampedPose { timestamp, t_w_b })
            .collect();
        sensor_types::tum::write_tum_trajectory(dir.join("global.tum"), &global)
            .map_err(|e| e.to_string())?;
        let csv = vio_core::slam::closures_csv(closer.closures());
        std::fs::write(dir.join("loop_closures.csv"), csv)
            .map_err(|e| format!("{}: {e}", dir.display()))?;
        println!(
            "loop closure: {} keyframes, {} closures; global.tum and loop_closures.csv in {}",
            closer.keyframe_count(),
            closer.closures().len(),
            dir.display()
        );
    }
    if let Some(path) = &args.timing {
        let mut f = std::fs::File::create(path).map_err(|e| e.to_string())?;
        writeln!(f, "{}", timing.join("\n")).map_err(|e| e.to_string())?;
    }
    println!(
        "{} stereo frames, {tracked} tracked, {warnings} with warnings; trajectory of {} poses written to {}",
        pairs.len(),
        trajectory.len(),
        args.out.display()
    );
    if !ds.skipped.is_empty() {
        println!(
            "{} malformed rows skipped (first: {}:{}: {})",
            ds.skipped.len(),
            ds.skipped[0].path.display(),
            ds.skipped[0].line,
            ds.skipped[0].reason
        );
    }
    println!(
        "time per stereo frame (frontend + estimator), wall: median {:.1} ms, p90 {:.1} ms, max {:.1} ms; frontend alone median {:.1} ms",
        percentile(&totals, 0.5) * 1e3,
        percentile(&totals, 0.9) * 1e3,
        percentile(&totals, 1.0) * 1e3,
        percentile(&fronts, 0.5) * 1e3,
    );
    println!(
        "on-CPU time per stereo frame (one thread): median {:.1} ms, p90 {:.1} ms, max {:.1} ms",
        percentile(&cpus, 0.5) * 1e3,
        percentile(&cpus, 0.9) * 1e3,
        percentile(&cpus, 1.0) * 1e3,
    );
    if !ds.ground_truth.is_empty() {
        let gt: Vec<StampedPose> = ds
            .ground_truth
            .iter()
            .map(|g| StampedPose {
                timestamp: g.timestamp,
                t_w_b: g.t_w_b,
            })
            .collect();
        if let Some(path) = &args.ground_truth_out {
            sensor_types::tum::write_tum_trajectory(path, &gt).map_err(|e| e.to_string())?;
        }
        for (alignment, name) in [
            (Alignment::Se3, "SE(3)"),
            (Alignment::PositionYaw, "position + yaw"),
        ] {
            match ate(&trajectory, &gt, alignment, 5_000_000) {
                Ok(a) => {
                    println!(
                        "ATE ({name} aligned, {} poses): RMSE {:.6} m, max {:.6} m",
                        a.matched, a.rmse_m, a.max_m
                    );
                    if let (Some(path), Alignment::Se3) = (&args.figure, alignment) {
                        // The truth over the estimate's time span.
                        let span = |p: &&StampedPose| match (trajectory.first(), trajectory.last())
                        {
                            (Some(a), Some(b)) => {
                                p.timestamp >= a.timestamp && p.timestamp <= b.timestamp
                            }
                            _ => false,
                        };
                        let truth: Vec<StampedPose> = gt.iter().filter(span).copied().collect();
                        let title = format!(
                            "{}: ATE {:.1} mm over {} poses",
                            args.folder
                                .file_name()
                                .map_or(String::new(), |n| n.to_string_lossy().into_owned()),
                            a.rmse_m * 1e3,
                            a.matched
                        );
                        let svg =
                            vio_core::eval::top_down_svg(&truth, &trajectory, &a.alignment, &title);
                        std::fs::write(path, svg)
                            .map_err(|e| format!("{}: {e}", path.display()))?;
                    }
                }
                Err(e) => println!("ATE ({name}) not computed: {e}"),
            }
        }
        match rpe(&trajectory, &gt, 1.0, 5_000_000) {
            Ok(r) => println!(
                "RPE over 1 s ({} pairs): translation RMSE {:.6} m, rotation RMSE {:.4} deg",
                r.pairs,
                r.translation_rmse_m,
                r.rotation_rmse_rad.to_degrees()
            ),
            Err(e) => println!("RPE not computed: {e}"),
        }
    }
    Ok(())
}

#[allow(clippy::print_stderr)]
fn main() -> ExitCode {
    // Warnings and worse by default (skipped rows, missing images); RUST_LOG for more.
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
