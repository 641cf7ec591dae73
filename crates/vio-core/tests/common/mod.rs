//! Shared simulation for the integration tests: a flight that starts at rest, random
//! landmarks, stereo observations with pixel noise and outliers, and the IMU with its true
//! biases.

// Test support shared by several test crates: not every crate uses every item, and the
// set-up may unwrap.
#![allow(
    dead_code,
    unreachable_pub,
    missing_docs,
    clippy::unwrap_used,
    clippy::expect_used
)]

use nalgebra::{Isometry3, Point2, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sensor_types::{ImuSample, StereoRig, Timestamp};
use sim_sensors::{ImuSettings, ImuSimulator, LissajousTrajectory, Trajectory};
use vio_core::StereoObservation;

/// The default Lissajous flight, at rest for `rest_s`, then ramping its speed up over `ramp_s`.
pub type RestThenFly = vio_core::sim::RestThenFly<LissajousTrajectory>;

pub fn flight() -> RestThenFly {
    RestThenFly {
        inner: LissajousTrajectory::default(),
        rest_s: 1.0,
        ramp_s: 2.0,
    }
}

/// IMU samples and the biases each one carries.
pub struct ImuRun {
    pub samples: Vec<ImuSample>,
    pub gyro_bias: Vec<Vector3<f64>>,
    pub accel_bias: Vec<Vector3<f64>>,
}

pub fn simulate_imu(traj: &impl Trajectory, settings: ImuSettings, duration_s: f64) -> ImuRun {
    let mut imu = ImuSimulator::new(settings).unwrap();
    let n = (duration_s * settings.rate_hz).floor() as usize + 1;
    let mut run = ImuRun {
        samples: Vec::new(),
        gyro_bias: Vec::new(),
        accel_bias: Vec::new(),
    };
    for k in 0..n {
        let t = k as f64 / settings.rate_hz;
        let (bg, ba) = imu.biases();
        run.samples
            .push(imu.sample(&traj.state_at(t), Timestamp::from_secs_f64(t)));
        run.gyro_bias.push(bg);
        run.accel_bias.push(ba);
    }
    run
}

/// Landmarks on a cylinder wall around the flight (the camera always sees some of it).
pub fn landmarks(count: usize, seed: u64) -> Vec<Point3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let r: f64 = rng.random_range(5.0..8.0);
            Point3::new(r * a.cos(), r * a.sin(), rng.random_range(-1.0..4.0))
        })
        .collect()
}

pub struct ObservationNoise {
    pub pixel_sigma_px: f64,
    pub outlier_fraction: f64,
    pub max_per_frame: usize,
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    sim_sensors::standard_normal(rng)
}

/// Projects the landmarks through the rig at the true pose, with pixel noise and outliers.
pub fn observe(
    rig: &StereoRig,
    t_w_b: &Isometry3<f64>,
    t_b_c: &Isometry3<f64>,
    points: &[Point3<f64>],
    noise: &ObservationNoise,
    rng: &mut ChaCha8Rng,
) -> Vec<StereoObservation> {
    let t_c_w = (t_w_b * t_b_c).inverse();
    let t_r_l = rig.t_l_r.inverse();
    let mut out = Vec::new();
    for (id, p) in points.iter().enumerate() {
        let p_l = t_c_w * p;
        if p_l.z < 0.3 || p_l.z > 20.0 {
            continue;
        }
        let p_r = t_r_l * p_l;
        let (Some(l), Some(r)) = (rig.left.project(&p_l), rig.right.project(&p_r)) else {
            continue;
        };
        if !rig.left.contains(&l) || !rig.right.contains(&r) {
            continue;
        }
        let mut n = |s: f64| normal(rng) * s;
        let sigma = noise.pixel_sigma_px;
        let mut left = Point2::new(l.x + n(sigma), l.y + n(sigma));
        let right = Point2::new(r.x + n(sigma), r.y + n(sigma));
        if rng.random::<f64>() < noise.outlier_fraction {
            left.x += rng.random_range(15.0..40.0) * if rng.random::<bool>() { 1.0 } else { -1.0 };
            left.y += rng.random_range(-20.0..20.0);
        }
        out.push(StereoObservation {
            landmark_id: id as u64,
            left_px: left,
            right_px: right,
        });
        if out.len() >= noise.max_per_frame {
            break;
        }
    }
    out
}
