//! The stereo-inertial odometry on images rendered by `sim-sensors` (textured stereo + IMU)
//! in the built-in worlds, against the simulator's ground truth.

// Tests may unwrap: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

mod common;

use nalgebra::{Point3, Vector3};
use sensor_types::{PinholeCamera, StampedPose, Timestamp};
use sim_sensors::{
    ImuSettings, ImuSimulator, LissajousTrajectory, StereoCamera, StereoSettings, Trajectory,
    World, forward_camera_t_b_c,
};
use std::collections::BTreeMap;

use nalgebra::Point2;
use sensor_types::DepthImage;
use vio_core::eval::{Alignment, ate};
use vio_core::frontend::{Frontend, MotionPrior};
use vio_core::{VioSettings, VisualInertialOdometry};

pub struct SimRun {
    pub ate_rmse_m: f64,
    pub distance_m: f64,
    pub frames: usize,
    pub untrusted_after_init: usize,
    pub init_s: Option<f64>,
    pub median_frame_ms: f64,
}

/// On-CPU time of the calling thread, ns (Linux `/proc/thread-self/schedstat`).
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

/// A gentle flight around the start point: at rest for 1 s (standstill initialisation), then
/// ramping up into a Lissajous figure with yaw.
fn trajectory() -> vio_core::sim::RestThenFly<LissajousTrajectory> {
    vio_core::sim::RestThenFly::gentle()
}

#[allow(clippy::print_stdout)]
pub fn fly(world: &World, name: &str, duration_s: f64, seed: u64) -> SimRun {
    let traj = trajectory();
    let t_b_c = forward_camera_t_b_c(0.1);
    let mut stereo = StereoCamera::new(
        PinholeCamera::d455_like(),
        StereoSettings {
            seed,
            ..StereoSettings::default()
        },
    )
    .unwrap();
    let imu_settings = ImuSettings {
        seed: seed + 1,
        initial_gyro_bias_rad_s: Vector3::new(0.002, -0.001, 0.001),
        initial_accel_bias_m_s2: Vector3::new(0.02, -0.01, 0.02),
        ..ImuSettings::default()
    };
    let mut imu = ImuSimulator::new(imu_settings).unwrap();
    let mut settings = VioSettings::default();
    settings.estimator.rig = *stereo.rig();
    settings.estimator.t_b_c = t_b_c;
    settings.estimator.imu_noise = imu_settings.noise;
    // One thread, so that the frame times below are what one core costs.
    settings.frontend.parallel = false;
    let mut vio = VisualInertialOdometry::new(settings).unwrap();
    let (imu_hz, cam_every) = (200.0, 10); // 20 Hz stereo
    let n = (duration_s * imu_hz) as usize;
    let (mut estimate, mut truth) = (Vec::new(), Vec::new());
    let mut res = SimRun {
        ate_rmse_m: f64::NAN,
        distance_m: 0.0,
        frames: 0,
        untrusted_after_init: 0,
        init_s: None,
        median_frame_ms: 0.0,
    };
    let mut times = Vec::new();
    let mut last_p: Option<Vector3<f64>> = None;
    for k in 0..=n {
        let t_s = k as f64 / imu_hz;
        let t = Timestamp::from_secs_f64(t_s);
        let x = traj.state_at(t_s);
        vio.push_imu(imu.sample(&x, t)).unwrap();
        if k % cam_every != 0 {
            continue;
        }
        assert!(
            world.distance(&Point3::from(x.t_w_b.translation.vector)) > 0.3,
            "the flight leaves free space at {t_s} s"
        );
        let frame = stereo.render(world, &(x.t_w_b * t_b_c));
        let cpu0 = thread_cpu_ns();
        let out = vio.push_stereo_images(t, &frame.left, &frame.right);
        res.frames += 1;
        // On-CPU time of this thread when available (the machine is shared), else wall time.
        times.push(match (cpu0, thread_cpu_ns()) {
            (Some(a), Some(b)) => b.saturating_sub(a) as f64 * 1e-9,
            _ => out.total_time_s,
        });
        if out.status.is_trusted() && res.init_s.is_none() {
            res.init_s = Some(t_s);
        }
        if res.init_s.is_some() {
            if !out.is_trusted() {
                res.untrusted_after_init += 1;
            }
            if let Some(s) = vio.state_at(t) {
                estimate.push(s.to_stamped_pose());
                truth.push(StampedPose {
                    timestamp: t,
                    t_w_b: x.t_w_b,
                });
                let p = x.t_w_b.translation.vector;
                if let Some(q) = last_p {
                    res.distance_m += (p - q).norm();
                }
                last_p = Some(p);
            }
        }
    }
    times.sort_by(f64::total_cmp);
    res.median_frame_ms = times[times.len() / 2] * 1e3;
    if let Ok(a) = ate(&estimate, &truth, Alignment::PositionYaw, 1_000_000) {
        res.ate_rmse_m = a.rmse_m;
    }
    println!(
        "{name}, {duration_s} s: initialised at {:?} s, {} frames, {} untrusted after init, distance {:.2} m, ATE RMSE {:.4} m ({:.2} % of distance), median frame {:.1} ms on-CPU",
        res.init_s,
        res.frames,
        res.untrusted_after_init,
        res.distance_m,
        res.ate_rmse_m,
        100.0 * res.ate_rmse_m / res.distance_m,
        res.median_frame_ms
    );
    res
}

/// Depth at a sub-pixel position (bilinear in inverse depth, exact on a plane); `None` at a
/// depth edge (neighbours more than 3 % apart) or where nothing is hit.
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
    let lo = d.iter().copied().fold(f32::MAX, f32::min);
    let hi = d.iter().copied().fold(0.0f32, f32::max);
    if lo <= 0.0 || hi > 1.03 * lo {
        return None;
    }
    let (ax, ay) = (p.x - x0, p.y - y0);
    let inv = |v: f32| 1.0 / f64::from(v);
    let top = inv(d[0]) * (1.0 - ax) + inv(d[1]) * ax;
    let bottom = inv(d[2]) * (1.0 - ax) + inv(d[3]) * ax;
    Some(1.0 / (top * (1.0 - ay) + bottom * ay))
}

/// Temporal tracks against the renderer's ground truth: each track's pixel is compared with
/// the projection of the world point it was detected on (exact depth), over a 3 s flight.
/// Frame-to-frame KLT alone lets the error grow as a random walk (p90 3-6 px after 50
/// frames on this texture), a shift-only alignment with the anchor patch still drifts on
/// the slanted floor (p50 0.9, p90 3.3 px here); the affine alignment with the anchor gives
/// p50 0.35, p90 1.7 px (the tail: corners on occluding edges, which are not world points).
#[test]
fn tracks_stay_on_their_world_points() {
    let traj = trajectory();
    let t_b_c = forward_camera_t_b_c(0.1);
    let mut stereo = StereoCamera::new(
        PinholeCamera::d455_like(),
        StereoSettings {
            seed: 5,
            ..StereoSettings::default()
        },
    )
    .unwrap();
    let rig = *stereo.rig();
    let mut frontend = Frontend::new(rig, VioSettings::default().frontend);
    // The same frontend on one thread gives the same features, frame by frame.
    let mut serial = frontend.clone();
    serial.set_parallel(false);
    assert!(frontend.settings().parallel);
    let world = World::depot();
    let mut first: BTreeMap<u64, Option<Point3<f64>>> = BTreeMap::new();
    let mut previous: Option<nalgebra::Isometry3<f64>> = None;
    let mut old_errors = Vec::new();
    // From 1.5 s (moving) to 4.5 s: 60 frames.
    for k in 0..=60 {
        let t_w_c = traj.state_at(1.5 + 0.05 * f64::from(k)).t_w_b * t_b_c;
        let frame = stereo.render(&world, &t_w_c);
        let prior = previous.map_or(MotionPrior::identity(), |p| MotionPrior {
            t_c1_c0: t_w_c.inverse() * p,
            translation_known: true,
        });
        previous = Some(t_w_c);
        let out = frontend.process(&frame.left, &frame.right, &prior).unwrap();
        let one_thread = serial.process(&frame.left, &frame.right, &prior).unwrap();
        assert_eq!(
            out, one_thread,
            "frame {k}: the rayon pool changed the features"
        );
        for f in &out.features {
            let p_w = *first.entry(f.id).or_insert_with(|| {
                true_depth(&frame.depth, &f.left_px)
                    .and_then(|z| rig.left.unproject_depth(&f.left_px, z))
                    .map(|p| t_w_c * p)
            });
            if f.age >= 20
                && let Some(q) = p_w.and_then(|p| rig.left.project(&(t_w_c.inverse() * p)))
            {
                old_errors.push((q - f.left_px).norm());
            }
        }
    }
    old_errors.sort_by(f64::total_cmp);
    let n = old_errors.len();
    assert!(n > 500, "only {n} observations of tracks 20 frames old");
    let (p50, p90) = (old_errors[n / 2], old_errors[n * 9 / 10]);
    println!("tracks >= 20 frames old: {n} observations, error p50 {p50:.2} px, p90 {p90:.2} px");
    assert!(p50 < 0.5 && p90 < 2.5, "p50 {p50} px, p90 {p90} px");
}

#[test]
fn short_flight_in_the_depot() {
    let r = fly(&World::depot(), "depot", 5.0, 11);
    let init = r.init_s.expect("never initialised");
    assert!(init <= 1.0, "initialised at {init} s");
    assert_eq!(r.untrusted_after_init, 0);
    assert!(r.distance_m > 1.5, "distance {}", r.distance_m);
    assert!(
        r.ate_rmse_m < 0.005 * r.distance_m,
        "ATE {} m over {} m",
        r.ate_rmse_m,
        r.distance_m
    );
}

/// The 60 s flights of issue 8 in the three worlds (slow in debug: run with
/// `cargo test --release -p vio-core --features sim --test frontend_sim -- --ignored`).
#[test]
#[ignore]
fn sixty_second_flights_in_the_three_worlds() {
    let runs: Vec<(&str, SimRun)> = [
        ("depot", World::depot()),
        ("forest", World::forest()),
        ("bridge", World::bridge()),
    ]
    .iter()
    .map(|(name, world)| (*name, fly(world, name, 60.0, 21)))
    .collect();
    // Every world is flown and reported before any assertion.
    for (name, r) in &runs {
        assert!(
            r.init_s.is_some_and(|t| t <= 1.0),
            "{name}: init {:?}",
            r.init_s
        );
        assert_eq!(r.untrusted_after_init, 0, "{name}");
        assert!(
            r.ate_rmse_m < 0.005 * r.distance_m,
            "{name}: ATE {} m over {} m",
            r.ate_rmse_m,
            r.distance_m
        );
    }
}
