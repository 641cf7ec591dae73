//! The estimator in the built-in `sim-sensors` worlds: landmarks on the world's surfaces,
//! the simulated tracker (visibility by the world's ray cast), the simulated IMU, against the
//! simulator's truth. Also checks of the generator itself against independent truths (the
//! world's distance field, the depth renderer).

#![cfg(feature = "sim")]
// Tests may unwrap: a failure is a test failure.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    missing_docs,
    clippy::print_stdout
)]

use nalgebra::Point3;
use sim_sensors::{DepthCamera, DepthSettings};
use vio_core::EstimatorSettings;
use vio_core::sim::{
    FlightReport, FlightSettings, SimulatedTracker, StartMode, TrackerSettings, Trajectory,
    WorldFlight, run_flight, surface_area, surface_points,
};

fn print(r: &FlightReport, duration_s: f64) {
    println!(
        "{} {duration_s} s {:.1} m: ATE {:.4} m ({:.3} %), RPE(1 s) {:.4} m / {:.4} rad, 60 Hz RMSE {:.4} m (max {:.4}), vel {:.4} m/s, propagation {:.5} m, NEES pos {:.2} rot {:.2}, trusted {}/{} failures {}, init {:.2} s tilt {:.4} rad vel {:.3} m/s, bias err {:.5} / {:.4}, {:.0} features, update mean {:.1} ms",
        r.world,
        r.distance_m,
        r.ate_m,
        100.0 * r.ate_m / r.distance_m,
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
    );
}

#[test]
fn built_in_flights_keep_clear_of_the_geometry() {
    for f in WorldFlight::all() {
        let mut min = f64::INFINITY;
        for k in 0..=1200 {
            let p = f
                .trajectory
                .state_at(k as f64 * 0.05)
                .t_w_b
                .translation
                .vector;
            min = min.min(f.world.distance(&Point3::from(p)));
        }
        assert!(
            min > WorldFlight::min_clearance_m(),
            "{}: clearance {min} m",
            f.name
        );
    }
}

#[test]
fn surface_points_lie_on_the_surfaces() {
    let f = WorldFlight::bridge();
    let density = 0.5;
    let pts = surface_points(&f.world, density, 3);
    let expected = surface_area(&f.world) * density;
    assert!(
        (pts.len() as f64 - expected).abs() < 1.0,
        "{} vs {expected}",
        pts.len()
    );
    // The world's exact distance field: every sample is on some object's boundary.
    for p in pts.iter().step_by(7) {
        let d = f.world.distance(p);
        assert!(d.abs() < 1e-6 || d <= 0.0, "{p} is {d} m off the surfaces");
        assert!(d > -1e-6 || f.world.closest_point(p).is_some());
    }
    assert_eq!(pts, surface_points(&f.world, density, 3), "seeded");
}

#[test]
fn tracker_reports_visible_points_and_keeps_tracks() {
    let f = WorldFlight::depot();
    let settings = EstimatorSettings::default();
    let mut tracker = SimulatedTracker::new(
        surface_points(&f.world, 4.0, 5),
        TrackerSettings {
            pixel_sigma_px: 0.0,
            outlier_fraction: 0.0,
            max_features: 150,
            ..TrackerSettings::default()
        },
        6,
    );
    let pose = f.trajectory.state_at(0.0).t_w_b;
    let obs = tracker.observe(&f.world, &settings.rig, &pose, &settings.t_b_c);
    assert_eq!(obs.len(), 150, "the depot wall and floor fill the frame");
    // Independent truth: the depth renderer's true depth at the observed pixel.
    let t_w_c = pose * settings.t_b_c;
    let depth_settings = DepthSettings {
        max_range_m: 40.0,
        ..DepthSettings::noise_free()
    };
    let depth = DepthCamera::new(settings.rig.left, depth_settings)
        .unwrap()
        .render_true_depth(&f.world, &t_w_c);
    let mut matched = 0;
    for o in &obs {
        let p_w = tracker.point_of_track(o.landmark_id).unwrap();
        let p_c = t_w_c.inverse_transform_point(&p_w);
        let px = settings.rig.left.project(&p_c).unwrap();
        assert!((px - o.left_px).norm() < 1e-9, "noise-free pixel");
        let (x, y) = (px.x.floor() as usize, px.y.floor() as usize);
        let around: Vec<f64> = (0..3)
            .flat_map(|dy| (0..3).map(move |dx| (dx, dy)))
            .filter_map(|(dx, dy)| {
                depth.get((x + dx).saturating_sub(1), (y + dy).saturating_sub(1))
            })
            .map(|z| f64::from(*z))
            .filter(|z| *z > 0.0)
            .collect();
        let tol = 0.05 + 0.01 * p_c.z;
        let nearest = around.iter().copied().fold(f64::INFINITY, f64::min);
        let farthest = around.iter().copied().fold(0.0f64, f64::max);
        // Never behind the surfaces rendered at its pixel and all neighbours (occlusion).
        assert!(
            p_c.z < farthest + tol,
            "occluded point reported: {} m behind {farthest} m",
            p_c.z
        );
        if p_c.z > nearest - tol {
            matched += 1;
        }
    }
    assert!(matched * 20 >= obs.len() * 19, "{matched} of {}", obs.len());
    // A small step later most tracks continue with the same ids.
    let pose2 = f.trajectory.state_at(0.05).t_w_b;
    let obs2 = tracker.observe(&f.world, &settings.rig, &pose2, &settings.t_b_c);
    let kept = obs2
        .iter()
        .filter(|o| obs.iter().any(|p| p.landmark_id == o.landmark_id))
        .count();
    assert!(kept * 10 >= obs.len() * 8, "{kept} tracks kept");
}

/// Bounds shared by the short (normal test) and full (ignored) flights.
fn check(r: &FlightReport, ate_fraction: f64, nees_max: f64, controller_m: f64) {
    assert_eq!(r.failures, 0, "{r:?}");
    assert_eq!(r.trusted_frames, r.frames_after_init, "no untrusted frame");
    assert!(
        r.ate_m < ate_fraction * r.distance_m,
        "{}: ATE {} m over {} m",
        r.world,
        r.ate_m,
        r.distance_m
    );
    assert!(
        r.nees_position < nees_max && r.nees_rotation < nees_max,
        "{}: NEES {} / {}",
        r.world,
        r.nees_position,
        r.nees_rotation
    );
    // Not absurdly under-confident either (a consistent 3-D NEES averages 3).
    assert!(
        r.nees_position > 0.3 && r.nees_rotation > 0.3,
        "{}: NEES {} / {}",
        r.world,
        r.nees_position,
        r.nees_rotation
    );
    assert!(
        r.controller_rmse_m < controller_m,
        "{}: 60 Hz RMSE {}",
        r.world,
        r.controller_rmse_m
    );
    assert!(
        r.propagation_rmse_m < 0.002,
        "{}: {}",
        r.world,
        r.propagation_rmse_m
    );
    assert!(r.controller_velocity_rmse_m_s < 0.03, "{}", r.world);
}

#[test]
fn short_flights_in_every_world() {
    let duration_s = 12.0;
    for f in WorldFlight::all() {
        let r = run_flight(
            &f,
            &FlightSettings {
                duration_s,
                ..FlightSettings::default()
            },
        )
        .unwrap();
        print(&r, duration_s);
        assert!(r.init_time_s < 1.0, "standstill found");
        check(&r, 0.002, 8.0, 0.03);
        assert!(
            r.gyro_bias_error_rad_s < 0.001,
            "{}",
            r.gyro_bias_error_rad_s
        );
    }
}

#[test]
fn initialisation_while_moving_in_every_world() {
    let duration_s = 6.0;
    for f in WorldFlight::all() {
        let r = run_flight(
            &f,
            &FlightSettings {
                duration_s,
                start: StartMode::Moving,
                ..FlightSettings::default()
            },
        )
        .unwrap();
        print(&r, duration_s);
        let v0 = f.trajectory.state_at(0.0).velocity_m_s.norm();
        assert!(v0 > 0.5, "{}: starts at {v0} m/s", f.name);
        // The moving initialisation needs `moving_init_duration_s` (1 s) of frames.
        assert!(r.init_time_s <= 1.2, "{}: {}", f.name, r.init_time_s);
        // The accelerometer bias (0.11 m/s^2) alone tilts the apparent gravity by 0.011 rad.
        assert!(
            r.init_tilt_error_rad < 0.03,
            "{}: {}",
            f.name,
            r.init_tilt_error_rad
        );
        assert!(
            r.init_velocity_error_m_s < 0.1,
            "{}: {}",
            f.name,
            r.init_velocity_error_m_s
        );
        check(&r, 0.003, 8.0, 0.03);
    }
}

#[test]
fn initialisation_while_moving_with_a_large_gyro_bias() {
    // 0.1 rad/s, mostly about z as MH_01's (5.7° a second of apparent rotation): the moving
    // initialisation takes the gyro bias as zero, the window then estimates it.
    let bias = nalgebra::Vector3::<f64>::new(0.02, -0.03, 0.093);
    assert!((bias.norm() - 0.1).abs() < 0.001);
    let duration_s = 6.0;
    for f in WorldFlight::all() {
        let mut settings = FlightSettings {
            duration_s,
            start: StartMode::Moving,
            ..FlightSettings::default()
        };
        settings.imu.initial_gyro_bias_rad_s = bias;
        let r = run_flight(&f, &settings).unwrap();
        print(&r, duration_s);
        assert!(r.init_time_s <= 1.0 + 1e-6, "{}: {}", f.name, r.init_time_s);
        assert!(
            r.ate_m < 0.005 * r.distance_m,
            "{}: ATE {} m over {} m",
            f.name,
            r.ate_m,
            r.distance_m
        );
        assert!(
            r.gyro_bias_error_rad_s < 0.01,
            "{}: {}",
            f.name,
            r.gyro_bias_error_rad_s
        );
        check(&r, 0.005, 8.0, 0.03);
    }
}

#[test]
#[ignore = "60 s in each world, twice: about two minutes in release (cargo test --release -- --ignored)"]
fn full_flights_in_every_world() {
    let duration_s = 60.0;
    for start in [FlightSettings::default().start, StartMode::Moving] {
        for f in WorldFlight::all() {
            let r = run_flight(
                &f,
                &FlightSettings {
                    start,
                    ..FlightSettings::default()
                },
            )
            .unwrap();
            print(&r, duration_s);
            check(&r, 0.001, 6.0, 0.05);
        }
    }
}

/// Flies `duration_s` of the bridge flight through an estimator with `max_keyframes`,
/// every frame a keyframe; the newest covariance at the end.
fn covariance_after(max_keyframes: usize, duration_s: f64) -> vio_core::factors::Matrix15 {
    use sensor_types::Timestamp;
    use vio_core::Estimator;
    use vio_core::sim::{ImuSettings, simulate_imu};
    let f = WorldFlight::bridge();
    let settings = EstimatorSettings {
        pixel_sigma_px: 0.5,
        max_keyframes,
        keyframe_max_interval_s: 0.01,
        max_iterations: 10,
        ..EstimatorSettings::default()
    };
    let run = simulate_imu(&f.trajectory, ImuSettings::default(), duration_s + 0.1).unwrap();
    let mut tracker = SimulatedTracker::new(
        surface_points(&f.world, 2.0, 7),
        TrackerSettings {
            outlier_fraction: 0.0,
            max_features: 40,
            ..TrackerSettings::default()
        },
        8,
    );
    let mut est = Estimator::new(settings).unwrap();
    let mut next = 0;
    let frames = (duration_s * 10.0) as i64;
    for k in 0..=frames {
        let t = Timestamp::from_nanos(k * 100_000_000);
        while next < run.samples.len() && run.samples[next].timestamp <= t {
            est.push_imu(run.samples[next]).unwrap();
            next += 1;
        }
        let truth = f.trajectory.state_at(t.as_secs_f64());
        if k == 0 {
            // A known start (the truth), so that both runs share the same prior.
            est.initialize(vio_core::NavState {
                timestamp: t,
                t_w_b: truth.t_w_b,
                velocity_w: truth.velocity_m_s,
                gyro_bias: nalgebra::Vector3::zeros(),
                accel_bias: nalgebra::Vector3::zeros(),
            });
        }
        let obs = tracker.observe(&f.world, &settings.rig, &truth.t_w_b, &settings.t_b_c);
        let out = est.push_stereo(t, &obs).unwrap();
        assert!(out.status.is_trusted(), "{out:?}");
    }
    est.newest_covariance().unwrap()
}

#[test]
fn marginalisation_is_never_over_confident() {
    // Independent truth: the same 3 s with every frame kept in the window (31 keyframes, no
    // marginalisation at all). An exact marginalisation keeps the information on the newest
    // state up to relinearisation; the landmarks re-started after their first observer left
    // lose some (the window does not know a re-started track is the same point), the more the
    // shorter the window. So the window's variances are at least the batch's, and approach
    // them as the window grows.
    let batch = covariance_after(40, 3.0);
    let var =
        |c: &vio_core::factors::Matrix15, k: usize| (k..k + 3).map(|i| c[(i, i)]).sum::<f64>();
    let mut previous = [f64::INFINITY; 3];
    for w in [5, 10, 20] {
        let c = covariance_after(w, 3.0);
        for (q, (name, k)) in [("rotation", 0), ("position", 3), ("velocity", 6)]
            .into_iter()
            .enumerate()
        {
            let ratio = var(&c, k) / var(&batch, k);
            println!("{w} keyframes, {name}: window / batch variance {ratio:.3}");
            assert!(ratio > 0.95, "{w}, {name}: over-confident ({ratio})");
            assert!(
                ratio < previous[q] * 1.05,
                "{w}, {name}: {ratio} after {}",
                previous[q]
            );
            assert!(w < 20 || ratio < 1.6, "{w}, {name}: {ratio}");
            previous[q] = ratio;
        }
    }
}
