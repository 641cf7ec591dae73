//! The stereo-inertial odometry on the real EuRoC V1_01 excerpt (95 stereo pairs, the vehicle
//! at rest on the ground): it initialises within the first second, tracks every frame, and
//! drifts less than 2 cm and 0.5 degrees in yaw against the ground truth. Skips with a
//! message when the excerpt is missing, and fails then if `CI=true`.

// Tests may unwrap: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use sensor_types::Timestamp;
use vio_core::{VioSettings, VisualInertialOdometry};

mod euroc_data;
use euroc_data::dataset;

fn percentile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn yaw(q: &nalgebra::UnitQuaternion<f64>) -> f64 {
    q.euler_angles().2
}

#[allow(clippy::print_stdout)]
#[test]
fn euroc_v1_01_excerpt_at_rest() {
    let Some(ds) = dataset() else { return };
    let settings = VioSettings::from_euroc(&ds).unwrap();
    let mut vio = VisualInertialOdometry::new(settings).unwrap();
    let pairs = ds.stereo_pairs();
    assert_eq!(pairs.len(), 95);
    let (cam0, cam1) = (ds.cam0.as_ref().unwrap(), ds.cam1.as_ref().unwrap());
    let t_first = pairs[0].0;
    let mut imu = ds.imu.iter().peekable();
    let mut estimates = Vec::new();
    let mut depths = Vec::new();
    let mut init_time = None;
    let mut times = Vec::new();
    for &(t, i0, i1) in &pairs {
        while let Some(s) = imu.next_if(|s| s.timestamp <= t) {
            vio.push_imu(*s).unwrap();
        }
        let out = vio.push_stereo_png(t, &cam0.frames[i0].path, &cam1.frames[i1].path);
        assert!(out.warnings.is_empty(), "{t}: {:?}", out.warnings);
        if out.status.is_trusted() && init_time.is_none() {
            init_time = Some(t.secs_since(t_first));
        }
        if init_time.is_some() {
            assert!(
                out.is_trusted(),
                "frame at {t} not tracked: {:?}",
                out.status
            );
            let f = out.frontend.as_ref().unwrap();
            depths.extend(f.features.iter().filter_map(|f| f.point_c.map(|p| p.z)));
            estimates.push(vio.state_at(t).unwrap());
        }
        times.push(out.total_time_s);
    }
    let init_time = init_time.expect("never initialised");
    assert!(init_time < 1.0, "initialised after {init_time} s");
    assert_eq!(estimates.len(), 95 - (init_time * 20.0).round() as usize);

    // Drift: the estimated motion from the first tracked frame against the ground truth's,
    // both expressed relative to their own first pose.
    let gt_at = |t: Timestamp| {
        ds.ground_truth
            .iter()
            .min_by_key(|g| (g.timestamp - t).as_nanos().abs())
            .unwrap()
    };
    let (e0, g0) = (estimates[0], gt_at(estimates[0].timestamp));
    let (mut worst_p, mut worst_yaw) = (0.0f64, 0.0f64);
    for e in &estimates {
        let g = gt_at(e.timestamp);
        assert!((g.timestamp - e.timestamp).as_nanos().abs() < 5_000_000);
        let de = e0.t_w_b.inverse() * e.t_w_b;
        let dg = g0.t_w_b.inverse() * g.t_w_b;
        worst_p = worst_p.max((de.translation.vector - dg.translation.vector).norm());
        let ye = yaw(&(e.t_w_b.rotation * e0.t_w_b.rotation.inverse()));
        let yg = yaw(&(g.t_w_b.rotation * g0.t_w_b.rotation.inverse()));
        worst_yaw = worst_yaw.max((ye - yg).abs());
    }
    let n = depths.len();
    println!(
        "EuRoC V1_01 excerpt: initialised after {init_time:.2} s, {} frames tracked; drift {:.4} m, yaw {:.3} deg; \
         stereo depths ({n} feature-frames): p5 {:.2} m, p25 {:.2}, median {:.2}, p75 {:.2}, p95 {:.2}, max {:.2}; \
         frame time median {:.1} ms (debug or release as built)",
        estimates.len(),
        worst_p,
        worst_yaw.to_degrees(),
        percentile(&depths, 0.05),
        percentile(&depths, 0.25),
        percentile(&depths, 0.5),
        percentile(&depths, 0.75),
        percentile(&depths, 0.95),
        percentile(&depths, 1.0),
        percentile(&times, 0.5) * 1e3,
    );
    assert!(worst_p < 0.02, "position drift {worst_p} m");
    assert!(
        worst_yaw.to_degrees() < 0.5,
        "yaw drift {} deg",
        worst_yaw.to_degrees()
    );
    // Plausible depths for a room of about 8 x 8 m seen from its floor (independent truth:
    // the Vicon room's size), and enough features per frame.
    assert!(n > 50 * estimates.len(), "{n} stereo features");
    let median = percentile(&depths, 0.5);
    assert!((1.0..8.0).contains(&median), "median depth {median}");
    assert!(percentile(&depths, 0.95) < 15.0);
}
