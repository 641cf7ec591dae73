//! Flies the estimator through the built-in worlds (depot, forest, bridge) with simulated IMU
//! and landmark observations, and prints accuracy, consistency and timing.
//!
//! `cargo run -p vio-core --features sim --release --example world_flights -- [seconds] [standstill|moving] [seed]`

#![allow(clippy::print_stdout)] // a command-line tool prints

use vio_core::sim::{FlightSettings, StartMode, WorldFlight, run_flight};

/// Fly the estimator through the built-in worlds with simulated IMU samples and landmark
/// observations; print accuracy, consistency and timing.
#[derive(Debug, clap::Parser)]
#[command(version)]
struct Args {
    /// Simulated seconds of each flight.
    #[arg(default_value_t = 60.0)]
    seconds: f64,
    /// How the estimator starts: from a standstill, or from the true state while moving.
    #[arg(default_value = "standstill", value_parser = ["standstill", "moving"])]
    start: String,
    /// Seed of the IMU noise and the tracker.
    #[arg(default_value_t = 1)]
    seed: u64,
}

fn main() -> Result<(), vio_core::VioError> {
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let args = <Args as clap::Parser>::parse();
    let duration_s = args.seconds;
    let start = match args.start.as_str() {
        "moving" => StartMode::Moving,
        _ => FlightSettings::default().start,
    };
    let seed = args.seed;
    for flight in WorldFlight::all() {
        let settings = FlightSettings {
            duration_s,
            start,
            seed,
            ..FlightSettings::default()
        };
        let r = run_flight(&flight, &settings)?;
        if std::env::var_os("NEES_SERIES").is_some() {
            for (t, p, q) in r.nees_series.iter().step_by(20) {
                println!("  {t:6.2} s  NEES pos {p:8.2} rot {q:8.2}");
            }
        }
        println!(
            "{:7} {:5.0} s {:6.1} m: ATE {:.4} m ({:.3} %), RPE(1 s) {:.4} m / {:.4} rad, 60 Hz RMSE {:.4} m (max {:.4}), vel {:.4} m/s, propagation {:.4} m, NEES pos {:.2} rot {:.2}, trusted {}/{} failures {}, init {:.2} s (tilt {:.4} rad, vel {:.3} m/s), bias err {:.5} rad/s {:.4} m/s2, {:.0} features, update mean {:.1} ms max {:.1} ms",
            r.world,
            duration_s,
            r.distance_m,
            r.ate_m,
            100.0 * r.ate_m / r.distance_m.max(1e-9),
            r.rpe_1s_m,
            r.rpe_1s_rad,
            r.controller_rmse_m,
            r.controller_max_m,
            r.controller_velocity_rmse_m_s,
            r.propagation_rmse_m,
            r.nees_position,
            r.nees_rotation,
            r.trusted_frames,
            r.frames_after_init,
            r.failures,
            r.init_time_s,
            r.init_tilt_error_rad,
            r.init_velocity_error_m_s,
            r.gyro_bias_error_rad_s,
            r.accel_bias_error_m_s2,
            r.mean_features,
            r.mean_update_s * 1e3,
            r.max_update_s * 1e3,
        );
    }
    Ok(())
}
