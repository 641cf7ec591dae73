//! Flies the image odometry with loop closure along the built-in worlds' closed routes
//! (rendered stereo, the IMU's noise raised), checks every accepted closure against the
//! simulator's truth, and prints the odometry's and the loop-corrected trajectory's ATE.
//! With `--out DIR`, writes per world the keyframes' truth, odometry and global trajectories
//! (TUM), the accepted closures (CSV) and their errors against the truth (CSV).
//!
//! `cargo run --release -p vio-core --features sim --example loop_flights -- --seconds 180`

#![allow(clippy::print_stdout)] // a command-line tool prints

use std::path::PathBuf;

use sensor_types::StampedPose;
use sensor_types::tum::format_tum_trajectory;
use vio_core::sim::WorldFlight;
use vio_core::sim::loops::{LoopFlightReport, LoopFlightSettings, fly_loops};
use vio_core::slam::closures_csv;

/// Fly the image odometry with loop closure along the built-in worlds' closed routes and
/// report drift, closures and their errors against the truth.
#[derive(Debug, clap::Parser)]
#[command(version)]
struct Args {
    /// Simulated seconds of each flight (after 2 s of rest and ramp).
    #[arg(long, default_value_t = 180.0)]
    seconds: f64,
    /// The IMU's white-noise densities as a multiple of EuRoC's.
    #[arg(long, default_value_t = 30.0)]
    imu_noise_scale: f64,
    /// The IMU's bias random walks as a multiple of EuRoC's (at 20x the accelerometer bias
    /// leaves the estimator's plausible range within 3 minutes).
    #[arg(long, default_value_t = 10.0)]
    imu_bias_walk_scale: f64,
    /// Seed of the image noise and the IMU.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The worlds to fly.
    #[arg(long, value_delimiter = ',', default_value = "depot,forest,bridge",
          value_parser = ["depot", "forest", "bridge"])]
    worlds: Vec<String>,
    /// Directory for `<world>_{truth,odometry,global}.tum`, `<world>_closures.csv` and
    /// `<world>_closure_errors.csv`.
    #[arg(long)]
    out: Option<PathBuf>,
}

fn tum(poses: impl Iterator<Item = StampedPose>) -> String {
    format_tum_trajectory(&poses.collect::<Vec<_>>())
}

fn write(dir: &std::path::Path, r: &LoopFlightReport) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let part = |f: fn(&vio_core::sim::loops::KeyframePoses) -> nalgebra::Isometry3<f64>| {
        tum(r.trajectory.iter().map(|k| StampedPose {
            timestamp: k.timestamp,
            t_w_b: f(k),
        }))
    };
    std::fs::write(
        dir.join(format!("{}_truth.tum", r.world)),
        part(|k| k.truth),
    )?;
    std::fs::write(
        dir.join(format!("{}_odometry.tum", r.world)),
        part(|k| k.odometry),
    )?;
    std::fs::write(
        dir.join(format!("{}_global.tum", r.world)),
        part(|k| k.global),
    )?;
    let closures: Vec<_> = r.closures.iter().map(|c| c.closure).collect();
    std::fs::write(
        dir.join(format!("{}_closures.csv", r.world)),
        closures_csv(&closures),
    )?;
    let mut csv = String::from("query,matched,error_m,error_deg,true_distance_m\n");
    for c in &r.closures {
        csv.push_str(&format!(
            "{},{},{:.4},{:.3},{:.3}\n",
            c.closure.query,
            c.closure.matched,
            c.error_m,
            c.error_rad.to_degrees(),
            c.true_distance_m
        ));
    }
    std::fs::write(dir.join(format!("{}_closure_errors.csv", r.world)), csv)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let args = <Args as clap::Parser>::parse();
    let settings = LoopFlightSettings {
        duration_s: args.seconds,
        imu_noise_scale: args.imu_noise_scale,
        imu_bias_walk_scale: args.imu_bias_walk_scale,
        seed: args.seed,
        ..LoopFlightSettings::default()
    };
    for flight in WorldFlight::all() {
        if !args.worlds.iter().any(|w| w == flight.name) {
            continue;
        }
        let started = std::time::Instant::now();
        let r = fly_loops(&flight, &settings)?;
        let pct = |v: &[f64], q: f64| {
            v.get(((v.len() as f64 - 1.0) * q).round() as usize)
                .map_or(f64::NAN, |x| x * 1e3)
        };
        let worst = r.closures.iter().map(|c| c.error_m).fold(0.0, f64::max);
        println!(
            "{:7} {:4.0} s {:6.1} m: {} keyframes, {} revisits, {} closures ({} false, worst {:.3} m; precision {:.2}, closures per revisit {:.2}); ATE odometry {:.3} m (max {:.3}), global {:.3} m ({:.1}x lower); keyframe median {:.1} ms p95 {:.1} ms; optimise median {:.1} ms max {:.1} ms; {:.0} s wall",
            r.world,
            args.seconds,
            r.distance_m,
            r.keyframes,
            r.revisits,
            r.closures.len(),
            r.false_closures(),
            worst,
            1.0 - r.false_closures() as f64 / r.closures.len().max(1) as f64,
            r.closures.len() as f64 / r.revisits.max(1) as f64,
            r.odometry_ate_m,
            r.odometry_max_m,
            r.global_ate_m,
            r.odometry_ate_m / r.global_ate_m,
            pct(&r.keyframe_times_s, 0.5),
            pct(&r.keyframe_times_s, 0.95),
            pct(&r.optimize_times_s, 0.5),
            pct(&r.optimize_times_s, 1.0),
            started.elapsed().as_secs_f64()
        );
        if let Some(dir) = &args.out {
            write(dir, &r)?;
        }
    }
    Ok(())
}
