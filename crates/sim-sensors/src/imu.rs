//! IMU simulation from true motion: white noise, bias random walk, gravity.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sensor_types::{ImuNoise, ImuSample, Timestamp};

use crate::error::SettingsError;

/// The true motion of the body at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrueState {
    /// Pose of the body in the world.
    pub t_w_b: Isometry3<f64>,
    /// Velocity in the world frame, m/s.
    pub velocity_m_s: Vector3<f64>,
    /// Kinematic acceleration in the world frame (without gravity), m/s^2.
    pub accel_m_s2: Vector3<f64>,
    /// Angular velocity of the body w.r.t. the world, in the body frame, rad/s.
    pub angular_velocity_rad_s: Vector3<f64>,
}

/// A motion that can be queried at any time (seconds from its start).
pub trait Trajectory {
    /// The true state at time `t_s`.
    fn state_at(&self, t_s: f64) -> TrueState;
}

impl<F: Fn(f64) -> TrueState> Trajectory for F {
    fn state_at(&self, t_s: f64) -> TrueState {
        self(t_s)
    }
}

/// A smooth analytic test trajectory: a 3D Lissajous position
/// `p = center + A .* sin(w .* t + phase)` and Z-Y-X Euler angles
/// `(roll, pitch, yaw) = E .* sin(we .* t)` (`R = Rz(yaw) Ry(pitch) Rx(roll)`), with exact
/// velocity, acceleration and body angular velocity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LissajousTrajectory {
    /// Centre of the motion, metres.
    pub center_m: Point3<f64>,
    /// Position amplitudes, metres.
    pub amplitude_m: Vector3<f64>,
    /// Position angular frequencies, rad/s.
    pub omega_rad_s: Vector3<f64>,
    /// Position phases, rad.
    pub phase_rad: Vector3<f64>,
    /// Roll, pitch, yaw amplitudes, rad.
    pub euler_amplitude_rad: Vector3<f64>,
    /// Roll, pitch, yaw angular frequencies, rad/s.
    pub euler_omega_rad_s: Vector3<f64>,
}

impl Default for LissajousTrajectory {
    /// About 2 m excursions at 0.5 - 1 m/s, +-0.3 rad roll/pitch, +-1.2 rad yaw.
    fn default() -> Self {
        Self {
            center_m: Point3::new(0.0, 0.0, 1.5),
            amplitude_m: Vector3::new(2.0, 1.5, 0.5),
            omega_rad_s: Vector3::new(0.5, 0.7, 0.9),
            phase_rad: Vector3::new(0.0, 0.5, 1.0),
            euler_amplitude_rad: Vector3::new(0.3, 0.25, 1.2),
            euler_omega_rad_s: Vector3::new(1.1, 0.9, 0.4),
        }
    }
}

impl Trajectory for LissajousTrajectory {
    fn state_at(&self, t: f64) -> TrueState {
        let arg = self.omega_rad_s * t + self.phase_rad;
        let a = self.amplitude_m;
        let w = self.omega_rad_s;
        let p = self.center_m.coords + a.component_mul(&arg.map(f64::sin));
        let v = a.component_mul(&w).component_mul(&arg.map(f64::cos));
        let acc = -a
            .component_mul(&w)
            .component_mul(&w)
            .component_mul(&arg.map(f64::sin));
        let e_arg = self.euler_omega_rad_s * t;
        let e = self.euler_amplitude_rad.component_mul(&e_arg.map(f64::sin));
        let e_dot = self
            .euler_amplitude_rad
            .component_mul(&self.euler_omega_rad_s)
            .component_mul(&e_arg.map(f64::cos));
        let (roll, pitch, yaw) = (e.x, e.y, e.z);
        let (dr, dp, dy) = (e_dot.x, e_dot.y, e_dot.z);
        let omega_b = Vector3::new(
            dr - dy * pitch.sin(),
            dp * roll.cos() + dy * roll.sin() * pitch.cos(),
            -dp * roll.sin() + dy * roll.cos() * pitch.cos(),
        );
        TrueState {
            t_w_b: Isometry3::from_parts(
                Translation3::from(p),
                UnitQuaternion::from_euler_angles(roll, pitch, yaw),
            ),
            velocity_m_s: v,
            accel_m_s2: acc,
            angular_velocity_rad_s: omega_b,
        }
    }
}

/// Settings of the [`ImuSimulator`]. The IMU frame is the body frame.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct ImuSettings {
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Noise densities and random walks (default: EuRoC ADIS16448).
    pub noise: ImuNoise,
    /// Magnitude of gravity, m/s^2 (world gravity is `(0, 0, -gravity_m_s2)`).
    pub gravity_m_s2: f64,
    /// Initial gyroscope bias, rad/s.
    pub initial_gyro_bias_rad_s: Vector3<f64>,
    /// Initial accelerometer bias, m/s^2.
    pub initial_accel_bias_m_s2: Vector3<f64>,
    /// RNG seed.
    pub seed: u64,
}

impl Default for ImuSettings {
    fn default() -> Self {
        Self {
            rate_hz: 200.0,
            noise: ImuNoise::default(),
            gravity_m_s2: 9.81,
            initial_gyro_bias_rad_s: Vector3::zeros(),
            initial_accel_bias_m_s2: Vector3::zeros(),
            seed: 0,
        }
    }
}

/// Turns true motion into IMU samples.
///
/// Discrete model per sample (`dt = 1 / rate_hz`): `gyro = w_b + b_g + n_g`,
/// `accel = R_wb^T (a_w - g_w) + b_a + n_a`, white noise std `density / sqrt(dt)`, then the
/// biases take a random-walk step of std `random_walk * sqrt(dt)`.
#[derive(Clone, Debug)]
pub struct ImuSimulator {
    settings: ImuSettings,
    rng: ChaCha8Rng,
    gyro_bias: Vector3<f64>,
    accel_bias: Vector3<f64>,
}

impl ImuSimulator {
    /// A simulator; fails on a non-positive rate or negative/non-finite noise parameters.
    pub fn new(settings: ImuSettings) -> Result<Self, SettingsError> {
        if !(settings.rate_hz.is_finite() && settings.rate_hz > 0.0) {
            return Err(SettingsError::Invalid {
                name: "rate_hz",
                value: settings.rate_hz,
                reason: "must be finite and > 0",
            });
        }
        let n = settings.noise;
        for (name, value) in [
            ("gyro_noise_density", n.gyro_noise_density),
            ("gyro_random_walk", n.gyro_random_walk),
            ("accel_noise_density", n.accel_noise_density),
            ("accel_random_walk", n.accel_random_walk),
            ("gravity_m_s2", settings.gravity_m_s2),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(SettingsError::Invalid {
                    name,
                    value,
                    reason: "must be finite and >= 0",
                });
            }
        }
        Ok(Self {
            rng: ChaCha8Rng::seed_from_u64(settings.seed),
            gyro_bias: settings.initial_gyro_bias_rad_s,
            accel_bias: settings.initial_accel_bias_m_s2,
            settings,
        })
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &ImuSettings {
        &self.settings
    }

    /// Current `(gyro, accel)` biases (the ones the next sample will carry).
    #[must_use]
    pub fn biases(&self) -> (Vector3<f64>, Vector3<f64>) {
        (self.gyro_bias, self.accel_bias)
    }

    fn normal3(&mut self) -> Vector3<f64> {
        let rng = &mut self.rng;
        Vector3::new(
            standard_normal(rng),
            standard_normal(rng),
            standard_normal(rng),
        )
    }

    /// One sample of the true state `truth` at `timestamp`; advances the bias random walk.
    pub fn sample(&mut self, truth: &TrueState, timestamp: Timestamp) -> ImuSample {
        let dt = 1.0 / self.settings.rate_hz;
        let n = self.settings.noise;
        let g_w = Vector3::new(0.0, 0.0, -self.settings.gravity_m_s2);
        let specific_force_b = truth.t_w_b.rotation.inverse() * (truth.accel_m_s2 - g_w);
        let gyro = truth.angular_velocity_rad_s
            + self.gyro_bias
            + self.normal3() * (n.gyro_noise_density / dt.sqrt());
        let accel = specific_force_b
            + self.accel_bias
            + self.normal3() * (n.accel_noise_density / dt.sqrt());
        let (dbg, dba) = (self.normal3(), self.normal3());
        self.gyro_bias += dbg * (n.gyro_random_walk * dt.sqrt());
        self.accel_bias += dba * (n.accel_random_walk * dt.sqrt());
        ImuSample {
            timestamp,
            gyro_rad_s: gyro,
            accel_m_s2: accel,
        }
    }

    /// Samples `trajectory` at the IMU rate from `t0` for `duration_s` seconds; sample `k` is
    /// at `t0 + k / rate_hz` (trajectory time `k / rate_hz`).
    pub fn simulate(
        &mut self,
        trajectory: &impl Trajectory,
        t0: Timestamp,
        duration_s: f64,
    ) -> Vec<ImuSample> {
        let count = (duration_s * self.settings.rate_hz).floor().max(0.0) as usize + 1;
        (0..count)
            .map(|k| {
                let t_s = k as f64 / self.settings.rate_hz;
                let truth = trajectory.state_at(t_s);
                self.sample(&truth, t0 + Timestamp::from_secs_f64(t_s))
            })
            .collect()
    }
}

/// One sample of the standard normal distribution (Box-Muller, the cosine branch), from two
/// uniform draws of `rng` in this order: `1 − u` (in `(0, 1]`, so the logarithm is finite),
/// then `u`. The one normal sampler of the simulators and of the tests that simulate noise;
/// the same seed gives the same numbers.
pub fn standard_normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trajectory_derivatives_match_finite_differences() {
        let traj = LissajousTrajectory::default();
        let h = 1e-5;
        for &t in &[0.0, 1.3, 4.7, 9.9] {
            let s = traj.state_at(t);
            let (a, b) = (traj.state_at(t - h), traj.state_at(t + h));
            let v_num = (b.t_w_b.translation.vector - a.t_w_b.translation.vector) / (2.0 * h);
            assert!((v_num - s.velocity_m_s).norm() < 1e-8);
            let a_num = (b.velocity_m_s - a.velocity_m_s) / (2.0 * h);
            assert!((a_num - s.accel_m_s2).norm() < 1e-8);
            // Body angular velocity: R(t)^T R(t + h) ~ exp(w h).
            let dr = a.t_w_b.rotation.inverse() * b.t_w_b.rotation;
            let w_num = dr.scaled_axis() / (2.0 * h);
            assert!(
                (w_num - s.angular_velocity_rad_s).norm() < 1e-7,
                "{w_num} vs {}",
                s.angular_velocity_rad_s
            );
        }
    }

    /// Strapdown integration of the samples (second order: midpoint rotation, trapezoidal
    /// velocity), from the true initial state.
    fn integrate(
        samples: &[ImuSample],
        start: &TrueState,
        rate_hz: f64,
        g: f64,
    ) -> (Isometry3<f64>, Vector3<f64>) {
        let dt = 1.0 / rate_hz;
        let g_w = Vector3::new(0.0, 0.0, -g);
        let mut r = start.t_w_b.rotation;
        let mut v = start.velocity_m_s;
        let mut p = start.t_w_b.translation.vector;
        for w in samples.windows(2) {
            let (m0, m1) = (&w[0], &w[1]);
            let w_mid = (m0.gyro_rad_s + m1.gyro_rad_s) / 2.0;
            // Second-order correction of the midpoint rule for a varying rate.
            let w_corr = w_mid + (m0.gyro_rad_s.cross(&m1.gyro_rad_s)) * (dt / 12.0);
            let r1 = r * UnitQuaternion::from_scaled_axis(w_corr * dt);
            let a0 = r * m0.accel_m_s2 + g_w;
            let a1 = r1 * m1.accel_m_s2 + g_w;
            p += v * dt + (a0 * 2.0 + a1) * (dt * dt / 6.0);
            v += (a0 + a1) * (dt / 2.0);
            r = r1;
        }
        (Isometry3::from_parts(Translation3::from(p), r), v)
    }

    #[test]
    fn integrating_noise_free_samples_reproduces_the_trajectory() {
        let traj = LissajousTrajectory::default();
        let settings = ImuSettings {
            noise: ImuNoise::zero(),
            ..ImuSettings::default()
        };
        let mut imu = ImuSimulator::new(settings).unwrap();
        let samples = imu.simulate(&traj, Timestamp::ZERO, 10.0);
        assert_eq!(samples.len(), 2001);
        let (pose, v) = integrate(
            &samples,
            &traj.state_at(0.0),
            settings.rate_hz,
            settings.gravity_m_s2,
        );
        let truth = traj.state_at(10.0);
        let dp = (pose.translation.vector - truth.t_w_b.translation.vector).norm();
        let dr = pose.rotation.angle_to(&truth.t_w_b.rotation);
        let dv = (v - truth.velocity_m_s).norm();
        eprintln!(
            "10 s strapdown error: position {dp:.2e} m, rotation {dr:.2e} rad, velocity {dv:.2e} m/s"
        );
        assert!(dp < 1e-3, "{dp}");
        assert!(dr < 1e-5, "{dr}");
        assert!(dv < 3e-4, "{dv}");
        // Gravity is really in the samples: integrating with the wrong gravity drifts far.
        let (wrong, _) = integrate(&samples, &traj.state_at(0.0), settings.rate_hz, 0.0);
        assert!((wrong.translation.vector - truth.t_w_b.translation.vector).norm() > 100.0);
    }

    fn std_dev(xs: &[f64]) -> f64 {
        let n = xs.len() as f64;
        let m = xs.iter().sum::<f64>() / n;
        (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    }

    #[test]
    fn white_noise_matches_density() {
        let noise = ImuNoise {
            gyro_random_walk: 0.0,
            accel_random_walk: 0.0,
            ..ImuNoise::default()
        };
        let settings = ImuSettings {
            noise,
            seed: 9,
            ..ImuSettings::default()
        };
        let mut imu = ImuSimulator::new(settings).unwrap();
        let rest = |_t: f64| TrueState {
            t_w_b: Isometry3::identity(),
            velocity_m_s: Vector3::zeros(),
            accel_m_s2: Vector3::zeros(),
            angular_velocity_rad_s: Vector3::zeros(),
        };
        let s = imu.simulate(&rest, Timestamp::ZERO, 300.0);
        let sqrt_rate = settings.rate_hz.sqrt();
        for axis in 0..3 {
            let g: Vec<f64> = s.iter().map(|m| m.gyro_rad_s[axis]).collect();
            let a: Vec<f64> = s.iter().map(|m| m.accel_m_s2[axis]).collect();
            let (sg, sa) = (std_dev(&g), std_dev(&a));
            assert!(
                (sg / (noise.gyro_noise_density * sqrt_rate) - 1.0).abs() < 0.1,
                "gyro {axis}: {sg}"
            );
            assert!(
                (sa / (noise.accel_noise_density * sqrt_rate) - 1.0).abs() < 0.1,
                "accel {axis}: {sa}"
            );
        }
        // Gravity: at rest, level, the accelerometer reads +g on z.
        let mean_az = s.iter().map(|m| m.accel_m_s2.z).sum::<f64>() / s.len() as f64;
        assert!((mean_az - 9.81).abs() < 1e-3);
    }

    #[test]
    fn bias_random_walk_matches_density() {
        let noise = ImuNoise {
            gyro_noise_density: 0.0,
            accel_noise_density: 0.0,
            ..ImuNoise::default()
        };
        let settings = ImuSettings {
            noise,
            seed: 10,
            ..ImuSettings::default()
        };
        let mut imu = ImuSimulator::new(settings).unwrap();
        let rest = |_t: f64| TrueState {
            t_w_b: Isometry3::identity(),
            velocity_m_s: Vector3::zeros(),
            accel_m_s2: Vector3::zeros(),
            angular_velocity_rad_s: Vector3::zeros(),
        };
        let s = imu.simulate(&rest, Timestamp::ZERO, 300.0);
        let sqrt_dt = (1.0 / settings.rate_hz).sqrt();
        for axis in 0..3 {
            let dg: Vec<f64> = s
                .windows(2)
                .map(|w| w[1].gyro_rad_s[axis] - w[0].gyro_rad_s[axis])
                .collect();
            let da: Vec<f64> = s
                .windows(2)
                .map(|w| w[1].accel_m_s2[axis] - w[0].accel_m_s2[axis])
                .collect();
            assert!((std_dev(&dg) / (noise.gyro_random_walk * sqrt_dt) - 1.0).abs() < 0.1);
            assert!((std_dev(&da) / (noise.accel_random_walk * sqrt_dt) - 1.0).abs() < 0.1);
        }
        // Over the run the bias wanders like rw * sqrt(T): check it moved, and by a sane amount.
        let (bg, _) = imu.biases();
        assert!(bg.norm() > 0.0 && bg.norm() < 10.0 * noise.gyro_random_walk * 300f64.sqrt());
    }

    #[test]
    fn seeded_and_validated() {
        let traj = LissajousTrajectory::default();
        let a = ImuSimulator::new(ImuSettings {
            seed: 1,
            ..ImuSettings::default()
        })
        .unwrap()
        .simulate(&traj, Timestamp::ZERO, 1.0);
        let b = ImuSimulator::new(ImuSettings {
            seed: 1,
            ..ImuSettings::default()
        })
        .unwrap()
        .simulate(&traj, Timestamp::ZERO, 1.0);
        let c = ImuSimulator::new(ImuSettings {
            seed: 2,
            ..ImuSettings::default()
        })
        .unwrap()
        .simulate(&traj, Timestamp::ZERO, 1.0);
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a[1].timestamp, Timestamp::from_nanos(5_000_000));
        assert!(
            ImuSimulator::new(ImuSettings {
                rate_hz: 0.0,
                ..ImuSettings::default()
            })
            .is_err()
        );
        assert!(
            ImuSimulator::new(ImuSettings {
                noise: ImuNoise {
                    gyro_noise_density: -1.0,
                    ..ImuNoise::default()
                },
                ..ImuSettings::default()
            })
            .is_err()
        );
    }
}
