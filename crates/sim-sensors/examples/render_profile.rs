//! Renders `n` frames of the render bench's depot view, for profilers (`perf stat`,
//! `perf record`): `render_profile [depth|stereo] [n] [one-thread|rayon]` (`--help`). Prints
//! wall time and the main thread's on-CPU time per frame (meaningful for the 1-core runs on a
//! shared machine).

#![allow(
    clippy::unwrap_used,
    clippy::print_stdout,
    reason = "profiling harness with known-valid settings; it reports on stdout"
)]

use std::hint::black_box;
use std::time::Instant;

use nalgebra::Point3;
use sim_sensors::{DepthCamera, DepthSettings, StereoCamera, StereoSettings, World, look_at};

/// On-CPU time of this thread, nanoseconds (Linux `schedstat`; 0 elsewhere).
fn cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

/// Renders `n` frames with `f`, then prints wall and on-CPU (this thread) times per frame.
fn measure(what: &str, n: u64, mut f: impl FnMut(u64)) {
    let mut cpu = Vec::new();
    let start = Instant::now();
    for k in 0..n {
        let c0 = cpu_ns();
        f(k);
        cpu.push((cpu_ns() - c0) as f64 * 1e-6);
    }
    let wall = start.elapsed().as_secs_f64() * 1e3 / n as f64;
    cpu.sort_by(f64::total_cmp);
    // The kernel may account on-CPU time by scheduler ticks (4 ms here): the mean over many
    // frames is then the meaningful figure.
    let mean = cpu.iter().sum::<f64>() / cpu.len() as f64;
    println!(
        "{what}: wall {wall:.2} ms/frame; this thread on CPU: mean {mean:.2}, min {:.2}, median {:.2} ms",
        cpu[0],
        cpu[cpu.len() / 2]
    );
}

/// Render frames of the render bench's depot view, for profilers.
#[derive(Debug, clap::Parser)]
#[command(version)]
struct Args {
    /// The camera.
    #[arg(default_value = "depth", value_parser = ["depth", "stereo"])]
    what: String,
    /// Frames to render.
    #[arg(default_value_t = 50)]
    n: u64,
    /// `rayon` renders rows on the rayon pool (else one thread).
    #[arg(default_value = "one-thread", value_parser = ["one-thread", "rayon"])]
    threads: String,
}

fn main() {
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let args = <Args as clap::Parser>::parse();
    let what = args.what.as_str();
    let n = args.n;
    let parallel = args.threads == "rayon";
    let world = World::depot();
    let t_w_c = look_at(&Point3::new(0.0, 0.0, 1.2), &Point3::new(10.0, 1.0, 1.0));
    match what {
        "stereo" => {
            let cam = StereoCamera::new(
                sensor_types::PinholeCamera::d455_like(),
                StereoSettings {
                    parallel,
                    ..StereoSettings::default()
                },
            )
            .unwrap();
            measure(what, n, |k| {
                black_box(cam.render_frame(&world, &t_w_c, k));
            });
        }
        _ => {
            let cam = DepthCamera::new(
                sensor_types::PinholeCamera::d455_like(),
                DepthSettings {
                    parallel,
                    ..DepthSettings::default()
                },
            )
            .unwrap();
            measure(what, n, |k| {
                black_box(cam.render_frame(&world, &t_w_c, k));
            });
        }
    }
}
