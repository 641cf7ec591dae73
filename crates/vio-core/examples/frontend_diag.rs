//! Diagnostic of the image frontend on a rendered flight (the flight of `tests/frontend_sim`):
//! per frame the position error, the frontend's counts, and every stereo observation checked
//! against the simulator's ground truth (exact depth of every pixel): temporal drift of a
//! track (its pixel vs the projection of the world point where it was first seen) and the
//! stereo disparity error.
//!
//! `cargo run --release -p vio-core --features sim --example frontend_diag -- [depot|forest|bridge] [seconds] [seed] [raw|truth-stereo|truth-all] [every]`
//!
//! `truth-stereo` replaces each right pixel by the true one (left pixel + true depth);
//! `truth-all` also replaces the left pixel by the true projection of the track's first
//! world point: the estimator then sees the frontend's tracks without their errors.

#![allow(clippy::print_stdout, clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point2, Point3, Vector3};
use sensor_types::{DepthImage, PinholeCamera, StampedPose, Timestamp};
use sim_sensors::{
    ImuSettings, ImuSimulator, StereoCamera, StereoSettings, Trajectory, World,
    forward_camera_t_b_c,
};
use vio_core::eval::{Alignment, ate};
use vio_core::frontend::{Frontend, MotionPrior};
use vio_core::sim::RestThenFly;
use vio_core::{Estimator, NavState, StereoObservation, VioSettings, VisualInertialOdometry};

/// Depth at a sub-pixel position by bilinear interpolation of the inverse depth (exact on a
/// plane); `None` at a depth edge (neighbours more than 3 % apart) or where nothing is hit.
fn true_depth(depth: &DepthImage, p: &Point2<f64>) -> Option<f64> {
    let (x0, y0) = (p.x.floor(), p.y.floor());
    if x0 < 0.0 || y0 < 0.0 {
        return None;
    }
    let (ix, iy) = (x0 as usize, y0 as usize);
    let d = [
        *depth.get(ix, iy)?,
        *depth.get(ix + 1, iy)?,
        *depth.get(ix, iy + 1)?,
        *depth.get(ix + 1, iy + 1)?,
    ];
    let (lo, hi) = d
        .iter()
        .fold((f32::MAX, 0.0f32), |(a, b), &v| (a.min(v), b.max(v)));
    if lo <= 0.0 || hi > 1.03 * lo {
        return None;
    }
    let (ax, ay) = (p.x - x0, p.y - y0);
    let inv = |v: f32| 1.0 / f64::from(v);
    let top = inv(d[0]) * (1.0 - ax) + inv(d[1]) * ax;
    let bottom = inv(d[2]) * (1.0 - ax) + inv(d[3]) * ax;
    Some(1.0 / (top * (1.0 - ay) + bottom * ay))
}

/// On-CPU time of the calling thread, ns (Linux `/proc/thread-self/schedstat`).
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Diagnose the image frontend on a rendered flight against the simulator's ground truth.
#[derive(Debug, clap::Parser)]
#[command(version)]
struct Args {
    /// The world.
    #[arg(default_value = "depot", value_parser = ["depot", "forest", "bridge"])]
    world: String,
    /// Simulated seconds.
    #[arg(default_value_t = 20.0)]
    seconds: f64,
    /// Seed of the sensors' noise.
    #[arg(default_value_t = 21)]
    seed: u64,
    /// raw: the frontend's observations; truth-stereo: right pixels replaced by the true ones;
    /// truth-all: left pixels too (the estimator sees the tracks without their errors).
    #[arg(default_value = "raw", value_parser = ["raw", "truth-stereo", "truth-all"])]
    mode: String,
    /// Print every n-th frame.
    #[arg(default_value_t = 5)]
    every: usize,
}

fn main() {
    // The libraries' warnings on stderr (`RUST_LOG` chooses more or less).
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let args = <Args as clap::Parser>::parse();
    let name = args.world.as_str();
    let duration_s = args.seconds;
    let seed = args.seed;
    let mode = args.mode.as_str();
    let every = args.every.max(1);
    let world = match name {
        "forest" => World::forest(),
        "bridge" => World::bridge(),
        _ => World::depot(),
    };
    let traj = RestThenFly::gentle();
    let t_b_c = forward_camera_t_b_c(0.1);
    let mut stereo = StereoCamera::new(
        PinholeCamera::d455_like(),
        StereoSettings {
            seed,
            ..StereoSettings::default()
        },
    )
    .unwrap();
    let rig = *stereo.rig();
    let imu_settings = ImuSettings {
        seed: seed + 1,
        initial_gyro_bias_rad_s: Vector3::new(0.002, -0.001, 0.001),
        initial_accel_bias_m_s2: Vector3::new(0.02, -0.01, 0.02),
        ..ImuSettings::default()
    };
    let mut imu = ImuSimulator::new(imu_settings).unwrap();
    let mut settings = VioSettings::default();
    settings.estimator.rig = rig;
    settings.estimator.t_b_c = t_b_c;
    settings.estimator.imu_noise = imu_settings.noise;
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(v) = env("REANCHOR") {
        settings.frontend.reanchor_residual = v as f32;
    }
    if let Some(v) = env("CORR") {
        settings.frontend.max_anchor_correction_px = v;
    }
    if let Some(v) = env("HINTCHK") {
        settings.frontend.check_hinted_stereo = v > 0.0;
    }
    if let Some(v) = env("AFFIT") {
        settings.frontend.anchor_max_iterations = v as usize;
    }
    if let Some(v) = env("FB") {
        settings.frontend.max_forward_backward_px = v;
    }
    if let Some(v) = env("SIGMA") {
        settings.estimator.pixel_sigma_px = v;
    }
    let mut frontend = Frontend::new(rig, settings.frontend);
    let mut est = Estimator::new(settings.estimator).unwrap();
    // `vio`: the whole odometry as the tests run it (its own initialisation and prediction).
    let vio_mode = mode == "vio";
    let mut vio = VisualInertialOdometry::new(settings).unwrap();
    let mut align: Option<Isometry3<f64>> = None;
    let fx = rig.left.fx;
    let baseline = rig.baseline_m();

    let imu_hz = 200.0;
    let cam_every = 10;
    let n = (duration_s * imu_hz) as usize;
    let init_t = 1.0;
    let mut initialised = false;
    // Track id -> true world point where it was first seen (None: at a depth edge).
    let mut first_point: BTreeMap<u64, Option<Point3<f64>>> = BTreeMap::new();
    let mut previous_t_w_c: Option<Isometry3<f64>> = None;
    let (mut estimate, mut truth) = (Vec::new(), Vec::new());
    let mut worst = (0.0f64, 0.0f64);
    let mut fe_times: Vec<f64> = Vec::new();
    println!(
        "   t     err_m  feat stereo trk lost rej det ranc used | drift px p50 p90 max  >1px >2px edge | disp err p50 p90 max >0.5 >1 | new-lm depth err p90 max"
    );
    for k in 0..=n {
        let t_s = k as f64 / imu_hz;
        let t = Timestamp::from_secs_f64(t_s);
        let x = traj.state_at(t_s);
        let sample = imu.sample(&x, t);
        if vio_mode {
            vio.push_imu(sample).unwrap();
        } else {
            est.push_imu(sample).unwrap();
        }
        if k % cam_every != 0 {
            continue;
        }
        let t_w_c = x.t_w_b * t_b_c;
        let frame = stereo.render(&world, &t_w_c);
        if !initialised && !vio_mode && t_s >= init_t - 1e-9 {
            est.initialize(NavState {
                timestamp: t,
                t_w_b: x.t_w_b,
                velocity_w: x.velocity_m_s,
                gyro_bias: imu_settings.initial_gyro_bias_rad_s,
                accel_bias: Vector3::zeros(),
            });
            initialised = true;
        }
        // Motion prior from the ground truth (diagnostic: isolates tracking from prediction).
        let prior = match previous_t_w_c {
            Some(p) => MotionPrior {
                t_c1_c0: t_w_c.inverse() * p,
                translation_known: true,
            },
            None => MotionPrior::identity(),
        };
        previous_t_w_c = Some(t_w_c);
        let mut vio_used = 0;
        let ff = if vio_mode {
            let out = vio.push_stereo_images(t, &frame.left, &frame.right);
            vio_used = out.update.map_or(0, |u| u.observations_used);
            if out.is_trusted() && !initialised {
                initialised = true;
                if let Some(s) = vio.state_at(t) {
                    align = Some(x.t_w_b * s.t_w_b.inverse());
                }
            }
            out.frontend.unwrap()
        } else {
            let c0 = thread_cpu_ns();
            let ff = frontend.process(&frame.left, &frame.right, &prior).unwrap();
            if let (Some(a), Some(b)) = (c0, thread_cpu_ns()) {
                fe_times.push(b.saturating_sub(a) as f64 * 1e-6);
            }
            ff
        };
        let t_c_w = t_w_c.inverse();
        let (mut drift, mut disp, mut depth_err_new) = (Vec::new(), Vec::new(), Vec::new());
        let mut edge = 0;
        let dump = std::env::var("DUMP_AT")
            .ok()
            .and_then(|v| v.parse::<f64>().ok())
            .is_some_and(|d| (t_s - d).abs() < 1e-6);
        let mut obs = Vec::new();
        for f in &ff.features {
            let first = *first_point.entry(f.id).or_insert_with(|| {
                true_depth(&frame.depth, &f.left_px)
                    .and_then(|z| rig.left.unproject_depth(&f.left_px, z))
                    .map(|p| t_w_c * p)
            });
            let Some(r) = f.right_px else {
                continue;
            };
            let true_left = first.and_then(|p| rig.left.project(&(t_c_w * p)));
            match true_left {
                Some(q) => {
                    let d = (q - f.left_px).norm();
                    drift.push(d);
                    if dump && d > 2.0 {
                        println!(
                            "    id {} age {} drift {d:.2} px ({:+.2}, {:+.2}) at ({:.1}, {:.1}) depth {:?}",
                            f.id,
                            f.age,
                            f.left_px.x - q.x,
                            f.left_px.y - q.y,
                            f.left_px.x,
                            f.left_px.y,
                            true_depth(&frame.depth, &f.left_px)
                        );
                    }
                }
                None => edge += 1,
            }
            let z_now = true_depth(&frame.depth, &f.left_px);
            if let Some(z) = z_now {
                let true_disp = fx * baseline / z;
                let meas = f.left_px.x - r.x;
                disp.push((meas - true_disp).abs());
                if f.age == 1
                    && let Some(pc) = f.point_c
                {
                    depth_err_new.push((pc.z - z).abs() / z);
                }
            }
            let o = match mode {
                "truth-stereo" => z_now.map(|z| StereoObservation {
                    landmark_id: f.id,
                    left_px: f.left_px,
                    right_px: Point2::new(f.left_px.x - fx * baseline / z, f.left_px.y),
                }),
                "truth-all" => true_left.and_then(|q| {
                    let pc = t_c_w * first?;
                    let z = pc.z;
                    Some(StereoObservation {
                        landmark_id: f.id,
                        left_px: q,
                        right_px: Point2::new(q.x - fx * baseline / z, q.y),
                    })
                }),
                _ => Some(StereoObservation {
                    landmark_id: f.id,
                    left_px: f.left_px,
                    right_px: r,
                }),
            };
            obs.extend(o);
        }
        let used = if vio_mode {
            vio_used
        } else if initialised {
            est.push_stereo(t, &obs)
                .map(|u| u.observations_used)
                .unwrap_or(0)
        } else {
            0
        };
        let mut err = f64::NAN;
        let state = if vio_mode {
            vio.state_at(t)
        } else {
            est.state_at(t)
        };
        if initialised && let Some(s) = state {
            let p = align.map_or(s.t_w_b, |a| a * s.t_w_b).translation.vector;
            err = (p - x.t_w_b.translation.vector).norm();
            estimate.push(s.to_stamped_pose());
            truth.push(StampedPose {
                timestamp: t,
                t_w_b: x.t_w_b,
            });
            if err > worst.0 {
                worst = (err, t_s);
            }
        }
        let frame_no = k / cam_every;
        if frame_no % every == 0 || err > 0.3 {
            let st = ff.stats;
            let (d50, d90, dmax) = (
                percentile(&mut drift, 0.5),
                percentile(&mut drift, 0.9),
                percentile(&mut drift, 1.0),
            );
            let d1 = drift.iter().filter(|&&d| d > 1.0).count();
            let d2 = drift.iter().filter(|&&d| d > 2.0).count();
            let (e50, e90, emax) = (
                percentile(&mut disp, 0.5),
                percentile(&mut disp, 0.9),
                percentile(&mut disp, 1.0),
            );
            let e05 = disp.iter().filter(|&&d| d > 0.5).count();
            let e1 = disp.iter().filter(|&&d| d > 1.0).count();
            let (n90, nmax) = (
                percentile(&mut depth_err_new, 0.9),
                percentile(&mut depth_err_new, 1.0),
            );
            println!(
                "{t_s:6.2} {err:7.3} {:4} {:4} {:4} {:3} {:3} {:3} {:3} {used:4} | {d50:5.2} {d90:5.2} {dmax:6.2} {d1:3} {d2:3} {edge:3} | {e50:5.2} {e90:5.2} {emax:6.2} {e05:3} {e1:3} | {n90:5.3} {nmax:5.3}",
                ff.features.len(),
                st.stereo,
                st.tracked,
                st.lost,
                st.rejected,
                st.detected,
                st.reanchored,
            );
        }
    }
    let distance: f64 = truth
        .windows(2)
        .map(|w| (w[1].t_w_b.translation.vector - w[0].t_w_b.translation.vector).norm())
        .sum();
    if let Ok(a) = ate(&estimate, &truth, Alignment::PositionYaw, 1_000_000) {
        println!(
            "{name} {duration_s} s seed {seed} mode {mode}: distance {distance:.2} m, ATE {:.4} m = {:.3} %, worst error {:.3} m at {:.2} s, frontend median {:.1} ms on-CPU (raw and truth modes)",
            a.rmse_m,
            100.0 * a.rmse_m / distance,
            worst.0,
            worst.1,
            percentile(&mut fe_times, 0.5)
        );
    }
}
