//! On-manifold IMU preintegration (Forster et al., "On-Manifold Preintegration for Real-Time
//! Visual-Inertial Odometry", TRO 2017).
//!
//! Between two samples the measurements are averaged (trapezoid) and the accelerometer is
//! rotated with the mid-interval rotation, which keeps the discretisation error second order;
//! the covariance and the bias Jacobians are the exact first-order derivatives of this discrete
//! scheme.

use nalgebra::{Isometry3, Matrix3, Rotation3, SMatrix, Translation3, UnitQuaternion, Vector3};
use sensor_types::{ImuNoise, ImuSample, Timestamp};

use crate::error::VioError;
use crate::lie::{hat, so3_exp, so3_right_jacobian};
use crate::state::NavState;

/// 9x9 matrix over the preintegration error `(δφ, δv, δp)`.
pub type Matrix9 = SMatrix<f64, 9, 9>;

/// Gravity in the world frame (z up) for a gravity magnitude in m/s^2.
#[must_use]
pub fn gravity_w(gravity_m_s2: f64) -> Vector3<f64> {
    Vector3::new(0.0, 0.0, -gravity_m_s2)
}

/// Preintegrated IMU measurements between two instants, in the body frame of the first one.
///
/// The deltas are computed with a fixed linearisation bias (`gyro_bias`, `accel_bias`); for
/// another bias, [`Preintegration::corrected`] applies the first-order bias Jacobians instead of
/// integrating again.
#[derive(Clone, Debug, PartialEq)]
pub struct Preintegration {
    noise: ImuNoise,
    max_gap_ns: i64,
    gyro_bias: Vector3<f64>,
    accel_bias: Vector3<f64>,
    start: Option<Timestamp>,
    last: Option<ImuSample>,
    dt_s: f64,
    delta_r: Rotation3<f64>,
    delta_v: Vector3<f64>,
    delta_p: Vector3<f64>,
    covariance: Matrix9,
    d_r_d_bg: Matrix3<f64>,
    d_v_d_bg: Matrix3<f64>,
    d_v_d_ba: Matrix3<f64>,
    d_p_d_bg: Matrix3<f64>,
    d_p_d_ba: Matrix3<f64>,
}

/// Linear interpolation of two samples at `t` (between them).
#[must_use]
pub fn interpolate_sample(a: &ImuSample, b: &ImuSample, t: Timestamp) -> ImuSample {
    let span = (b.timestamp - a.timestamp).as_nanos();
    let s = if span > 0 {
        (t - a.timestamp).as_nanos() as f64 / span as f64
    } else {
        0.0
    };
    ImuSample {
        timestamp: t,
        gyro_rad_s: a.gyro_rad_s + (b.gyro_rad_s - a.gyro_rad_s) * s,
        accel_m_s2: a.accel_m_s2 + (b.accel_m_s2 - a.accel_m_s2) * s,
    }
}

impl Preintegration {
    /// An empty preintegration with linearisation biases, noise densities and the largest
    /// accepted time between consecutive samples.
    #[must_use]
    pub fn new(
        gyro_bias: Vector3<f64>,
        accel_bias: Vector3<f64>,
        noise: ImuNoise,
        max_gap_ns: i64,
    ) -> Self {
        Self {
            noise,
            max_gap_ns,
            gyro_bias,
            accel_bias,
            start: None,
            last: None,
            dt_s: 0.0,
            delta_r: Rotation3::identity(),
            delta_v: Vector3::zeros(),
            delta_p: Vector3::zeros(),
            covariance: Matrix9::zeros(),
            d_r_d_bg: Matrix3::zeros(),
            d_v_d_bg: Matrix3::zeros(),
            d_v_d_ba: Matrix3::zeros(),
            d_p_d_bg: Matrix3::zeros(),
            d_p_d_ba: Matrix3::zeros(),
        }
    }

    /// Preintegrates the sorted `samples` over `[start, end]`, interpolating at both ends.
    ///
    /// Errors when the samples do not cover the interval, when two consecutive samples used
    /// are more than `max_gap_ns` apart, or on out-of-order / non-finite samples.
    pub fn between(
        samples: &[ImuSample],
        start: Timestamp,
        end: Timestamp,
        gyro_bias: Vector3<f64>,
        accel_bias: Vector3<f64>,
        noise: ImuNoise,
        max_gap_ns: i64,
    ) -> Result<Self, VioError> {
        let mut pre = Self::new(gyro_bias, accel_bias, noise, max_gap_ns);
        let not_covered = VioError::NotCovered { start, end };
        if end < start {
            return Err(not_covered);
        }
        // Last sample at or before `start`.
        let first = samples.partition_point(|s| s.timestamp <= start);
        if first == 0 {
            return Err(not_covered);
        }
        let i0 = first - 1;
        let s0 = if samples[i0].timestamp == start {
            samples[i0]
        } else {
            let next = samples.get(i0 + 1).ok_or(not_covered.clone())?;
            pre.check_pair(&samples[i0], next)?;
            interpolate_sample(&samples[i0], next, start)
        };
        pre.push(&s0)?;
        let mut k = i0 + 1;
        while k < samples.len() && samples[k].timestamp < end {
            pre.push(&samples[k])?;
            k += 1;
        }
        if end > start {
            let after = samples.get(k).ok_or(not_covered)?;
            let s1 = if after.timestamp == end {
                *after
            } else {
                let before = pre.last.unwrap_or(s0);
                interpolate_sample(&before, after, end)
            };
            pre.check_pair(&pre.last.unwrap_or(s0), after)?;
            pre.push(&s1)?;
        }
        Ok(pre)
    }

    fn check_pair(&self, a: &ImuSample, b: &ImuSample) -> Result<(), VioError> {
        let dt = (b.timestamp - a.timestamp).as_nanos();
        if dt <= 0 {
            return Err(VioError::OutOfOrder {
                previous: a.timestamp,
                sample: b.timestamp,
            });
        }
        if dt > self.max_gap_ns {
            return Err(VioError::Gap {
                from: a.timestamp,
                to: b.timestamp,
                max_gap_ns: self.max_gap_ns,
            });
        }
        Ok(())
    }

    /// Adds a sample. The first sample only sets the start; each later one integrates the
    /// interval from the previous sample with the averaged measurements. Out-of-order samples,
    /// gaps and non-finite samples are rejected with an error and leave `self` unchanged.
    pub fn push(&mut self, sample: &ImuSample) -> Result<(), VioError> {
        let finite = sample.gyro_rad_s.iter().all(|x| x.is_finite())
            && sample.accel_m_s2.iter().all(|x| x.is_finite());
        if !finite {
            return Err(VioError::NonFinite(sample.timestamp));
        }
        let Some(prev) = self.last else {
            self.start = Some(sample.timestamp);
            self.last = Some(*sample);
            return Ok(());
        };
        self.check_pair(&prev, sample)?;
        let dt = sample.timestamp.secs_since(prev.timestamp);
        let gyro = (prev.gyro_rad_s + sample.gyro_rad_s) * 0.5;
        let accel = (prev.accel_m_s2 + sample.accel_m_s2) * 0.5;
        self.integrate_measurement(&gyro, &accel, dt);
        self.last = Some(*sample);
        Ok(())
    }

    /// Integrates one constant measurement over `dt_s` (low level: no time bookkeeping).
    pub fn integrate_measurement(
        &mut self,
        gyro_rad_s: &Vector3<f64>,
        accel_m_s2: &Vector3<f64>,
        dt_s: f64,
    ) {
        let omega = gyro_rad_s - self.gyro_bias;
        let a = accel_m_s2 - self.accel_bias;
        let d_r = so3_exp(&(omega * dt_s));
        let r_half = so3_exp(&(omega * (0.5 * dt_s)));
        let r_mid = self.delta_r * r_half;
        let jr_full = so3_right_jacobian(&(omega * dt_s));
        let jr_half = so3_right_jacobian(&(omega * (0.5 * dt_s)));
        let rm = *r_mid.matrix();
        let rm_a_hat = rm * hat(&a);
        let r_half_t = r_half.matrix().transpose();
        let dt2 = dt_s * dt_s;
        let a_mid = rm * a;

        // Bias Jacobians (position first: it uses the old velocity Jacobians).
        let m_g = -rm_a_hat * (r_half_t * self.d_r_d_bg - jr_half * (0.5 * dt_s));
        self.d_p_d_bg += self.d_v_d_bg * dt_s + m_g * (0.5 * dt2);
        self.d_p_d_ba += self.d_v_d_ba * dt_s - rm * (0.5 * dt2);
        self.d_v_d_bg += m_g * dt_s;
        self.d_v_d_ba -= rm * dt_s;
        self.d_r_d_bg = d_r.matrix().transpose() * self.d_r_d_bg - jr_full * dt_s;

        // Covariance propagation.
        let mut a_mat = Matrix9::identity();
        a_mat
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&d_r.matrix().transpose());
        a_mat
            .fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(-rm_a_hat * r_half_t * dt_s));
        a_mat
            .fixed_view_mut::<3, 3>(6, 0)
            .copy_from(&(-rm_a_hat * r_half_t * (0.5 * dt2)));
        a_mat
            .fixed_view_mut::<3, 3>(6, 3)
            .copy_from(&(Matrix3::identity() * dt_s));
        let mut b_g = SMatrix::<f64, 9, 3>::zeros();
        b_g.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(jr_full * dt_s));
        b_g.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(-rm_a_hat * jr_half * (0.5 * dt2)));
        b_g.fixed_view_mut::<3, 3>(6, 0)
            .copy_from(&(-rm_a_hat * jr_half * (0.25 * dt2 * dt_s)));
        let mut b_a = SMatrix::<f64, 9, 3>::zeros();
        b_a.fixed_view_mut::<3, 3>(3, 0).copy_from(&(rm * dt_s));
        b_a.fixed_view_mut::<3, 3>(6, 0)
            .copy_from(&(rm * (0.5 * dt2)));
        let var_g = self.noise.gyro_noise_density.powi(2) / dt_s.max(1e-12);
        let var_a = self.noise.accel_noise_density.powi(2) / dt_s.max(1e-12);
        self.covariance = a_mat * self.covariance * a_mat.transpose()
            + b_g * b_g.transpose() * var_g
            + b_a * b_a.transpose() * var_a;

        // The deltas.
        self.delta_p += self.delta_v * dt_s + a_mid * (0.5 * dt2);
        self.delta_v += a_mid * dt_s;
        self.delta_r = Rotation3::from_matrix_unchecked(self.delta_r.matrix() * d_r.matrix());
        self.delta_r.renormalize();
        self.dt_s += dt_s;
    }

    /// Composes `self` over `[t0, t1]` with `next` over `[t1, t2]` into one over `[t0, t2]`
    /// (same linearisation biases expected; `next`'s are ignored).
    #[must_use]
    pub fn compose(&self, next: &Self) -> Self {
        let r1 = *self.delta_r.matrix();
        let r2t = next.delta_r.matrix().transpose();
        let dt2 = next.dt_s;
        let mut a = Matrix9::identity();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&r2t);
        a.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&(-r1 * hat(&next.delta_v)));
        a.fixed_view_mut::<3, 3>(6, 0)
            .copy_from(&(-r1 * hat(&next.delta_p)));
        a.fixed_view_mut::<3, 3>(6, 3)
            .copy_from(&(Matrix3::identity() * dt2));
        let mut b = Matrix9::identity();
        b.fixed_view_mut::<3, 3>(3, 3).copy_from(&r1);
        b.fixed_view_mut::<3, 3>(6, 6).copy_from(&r1);
        let mut out = self.clone();
        out.covariance = a * self.covariance * a.transpose() + b * next.covariance * b.transpose();
        out.d_r_d_bg = r2t * self.d_r_d_bg + next.d_r_d_bg;
        out.d_v_d_bg = self.d_v_d_bg - r1 * hat(&next.delta_v) * self.d_r_d_bg + r1 * next.d_v_d_bg;
        out.d_v_d_ba = self.d_v_d_ba + r1 * next.d_v_d_ba;
        out.d_p_d_bg = self.d_p_d_bg + self.d_v_d_bg * dt2
            - r1 * hat(&next.delta_p) * self.d_r_d_bg
            + r1 * next.d_p_d_bg;
        out.d_p_d_ba = self.d_p_d_ba + self.d_v_d_ba * dt2 + r1 * next.d_p_d_ba;
        out.delta_p = self.delta_p + self.delta_v * dt2 + r1 * next.delta_p;
        out.delta_v = self.delta_v + r1 * next.delta_v;
        out.delta_r = self.delta_r * next.delta_r;
        out.dt_s = self.dt_s + next.dt_s;
        out.last = next.last;
        out
    }

    /// Integrated time, seconds.
    #[must_use]
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }
    /// Time of the first sample, if any.
    #[must_use]
    pub fn start(&self) -> Option<Timestamp> {
        self.start
    }
    /// Time of the last sample, if any.
    #[must_use]
    pub fn end(&self) -> Option<Timestamp> {
        self.last.map(|s| s.timestamp)
    }
    /// The last sample integrated.
    #[must_use]
    pub fn last_sample(&self) -> Option<ImuSample> {
        self.last
    }
    /// Preintegrated rotation `ΔR` (body at start → body at end) at the linearisation bias.
    #[must_use]
    pub fn delta_rotation(&self) -> Rotation3<f64> {
        self.delta_r
    }
    /// Preintegrated velocity change `Δv` (start body frame, gravity-free), m/s.
    #[must_use]
    pub fn delta_velocity(&self) -> Vector3<f64> {
        self.delta_v
    }
    /// Preintegrated position change `Δp` (start body frame, gravity-free), m.
    #[must_use]
    pub fn delta_position(&self) -> Vector3<f64> {
        self.delta_p
    }
    /// Covariance of `(δφ, δv, δp)`.
    #[must_use]
    pub fn covariance(&self) -> &Matrix9 {
        &self.covariance
    }
    /// Linearisation biases `(gyro_bias, accel_bias)`.
    #[must_use]
    pub fn linearisation_biases(&self) -> (Vector3<f64>, Vector3<f64>) {
        (self.gyro_bias, self.accel_bias)
    }
    /// Noise densities used.
    #[must_use]
    pub fn noise(&self) -> &ImuNoise {
        &self.noise
    }
    /// Bias Jacobians `(dR/dbg, dv/dbg, dv/dba, dp/dbg, dp/dba)`.
    #[must_use]
    pub fn bias_jacobians(&self) -> [Matrix3<f64>; 5] {
        [
            self.d_r_d_bg,
            self.d_v_d_bg,
            self.d_v_d_ba,
            self.d_p_d_bg,
            self.d_p_d_ba,
        ]
    }

    /// `(ΔR, Δv, Δp)` for other biases, to first order (no re-integration).
    #[must_use]
    pub fn corrected(
        &self,
        gyro_bias: &Vector3<f64>,
        accel_bias: &Vector3<f64>,
    ) -> (Rotation3<f64>, Vector3<f64>, Vector3<f64>) {
        let dbg = gyro_bias - self.gyro_bias;
        let dba = accel_bias - self.accel_bias;
        (
            self.delta_r * so3_exp(&(self.d_r_d_bg * dbg)),
            self.delta_v + self.d_v_d_bg * dbg + self.d_v_d_ba * dba,
            self.delta_p + self.d_p_d_bg * dbg + self.d_p_d_ba * dba,
        )
    }

    /// Predicts the state at the end from `start` (whose biases are applied to first order and
    /// carried over unchanged). The returned state has the end timestamp when known.
    #[must_use]
    pub fn predict(&self, start: &NavState, gravity_m_s2: f64) -> NavState {
        let (dr, dv, dp) = self.corrected(&start.gyro_bias, &start.accel_bias);
        let g = gravity_w(gravity_m_s2);
        let r_i = start.t_w_b.rotation;
        let dt = self.dt_s;
        let p =
            start.t_w_b.translation.vector + start.velocity_w * dt + g * (0.5 * dt * dt) + r_i * dp;
        let v = start.velocity_w + g * dt + r_i * dv;
        let r = r_i * UnitQuaternion::from_rotation_matrix(&dr);
        NavState {
            timestamp: self.end().unwrap_or(start.timestamp),
            t_w_b: Isometry3::from_parts(Translation3::from(p), r),
            velocity_w: v,
            gyro_bias: start.gyro_bias,
            accel_bias: start.accel_bias,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lie::so3_log;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use sim_sensors::{ImuSettings, ImuSimulator, LissajousTrajectory, Trajectory};

    const GAP: i64 = 50_000_000;

    fn samples(noise: ImuNoise, seconds: f64, seed: u64) -> Vec<ImuSample> {
        let settings = ImuSettings {
            noise,
            seed,
            ..ImuSettings::default()
        };
        ImuSimulator::new(settings).unwrap().simulate(
            &LissajousTrajectory::default(),
            Timestamp::ZERO,
            seconds,
        )
    }

    fn integrate_all(s: &[ImuSample], bg: Vector3<f64>, ba: Vector3<f64>) -> Preintegration {
        let mut p = Preintegration::new(bg, ba, ImuNoise::default(), GAP);
        for x in s {
            p.push(x).unwrap();
        }
        p
    }

    #[test]
    fn noise_free_reproduces_true_relative_motion() {
        let traj = LissajousTrajectory::default();
        let s = samples(ImuNoise::zero(), 2.0, 0);
        let pre = integrate_all(&s, Vector3::zeros(), Vector3::zeros());
        let t0 = traj.state_at(0.0);
        let start = NavState {
            timestamp: Timestamp::ZERO,
            t_w_b: t0.t_w_b,
            velocity_w: t0.velocity_m_s,
            gyro_bias: Vector3::zeros(),
            accel_bias: Vector3::zeros(),
        };
        let end = pre.predict(&start, 9.81);
        let t1 = traj.state_at(2.0);
        let dp = (end.t_w_b.translation.vector - t1.t_w_b.translation.vector).norm();
        let dr = end.t_w_b.rotation.angle_to(&t1.t_w_b.rotation);
        let dv = (end.velocity_w - t1.velocity_m_s).norm();
        assert!(dp < 1e-4 && dr < 1e-5 && dv < 1e-4, "{dp} {dr} {dv}");
        assert_eq!(end.timestamp, Timestamp::from_nanos(2_000_000_000));
        // Wrong gravity is caught: the test can fail.
        let wrong = pre.predict(&start, 9.0);
        assert!((wrong.t_w_b.translation.vector - t1.t_w_b.translation.vector).norm() > 1.0);
    }

    #[test]
    fn composition_over_split_intervals_equals_whole() {
        let s = samples(ImuNoise::default(), 1.0, 3);
        let bg = Vector3::new(0.01, -0.02, 0.005);
        let ba = Vector3::new(0.1, 0.05, -0.1);
        let whole = integrate_all(&s, bg, ba);
        let a = integrate_all(&s[..=80], bg, ba);
        let b = integrate_all(&s[80..], bg, ba);
        let c = a.compose(&b);
        assert!((c.dt_s() - whole.dt_s()).abs() < 1e-12);
        assert!(so3_log(&(c.delta_rotation().inverse() * whole.delta_rotation())).norm() < 1e-11);
        assert!((c.delta_velocity() - whole.delta_velocity()).norm() < 1e-11);
        assert!((c.delta_position() - whole.delta_position()).norm() < 1e-11);
        assert!(
            (c.covariance() - whole.covariance()).norm()
                < 1e-12 * whole.covariance().norm().max(1e-9) * 1e3
        );
        for (x, y) in c.bias_jacobians().iter().zip(whole.bias_jacobians().iter()) {
            assert!((x - y).norm() < 1e-10, "{x} {y}");
        }
        // `between` with interpolated ends equals splitting at the same instant.
        let t_mid = Timestamp::from_nanos(401_234_567);
        let end = Timestamp::from_nanos(1_000_000_000);
        let p1 =
            Preintegration::between(&s, Timestamp::ZERO, t_mid, bg, ba, ImuNoise::default(), GAP)
                .unwrap();
        let p2 = Preintegration::between(&s, t_mid, end, bg, ba, ImuNoise::default(), GAP).unwrap();
        let joined = p1.compose(&p2);
        assert!((joined.dt_s() - 1.0).abs() < 1e-12);
        // Interpolating at the split changes the discretisation slightly (one sub-step).
        let er = so3_log(&(joined.delta_rotation().inverse() * whole.delta_rotation())).norm();
        assert!(
            er < 1e-6,
            "{er} {} {} {:?} {:?}",
            joined.dt_s(),
            whole.dt_s(),
            p1.end(),
            p2.start()
        );
        assert!((joined.delta_position() - whole.delta_position()).norm() < 1e-5);
    }

    #[test]
    fn bias_jacobians_match_reintegration() {
        let s = samples(ImuNoise::default(), 1.0, 4);
        let bg = Vector3::new(0.002, -0.001, 0.003);
        let ba = Vector3::new(0.05, -0.02, 0.03);
        let pre = integrate_all(&s, bg, ba);
        let dbg = Vector3::new(0.003, -0.002, 0.001);
        let dba = Vector3::new(0.02, 0.03, -0.01);
        let re = integrate_all(&s, bg + dbg, ba + dba);
        let (r1, v1, p1) = pre.corrected(&(bg + dbg), &(ba + dba));
        // First-order correction error (second order in the bias change) ...
        let er = so3_log(&(r1.inverse() * re.delta_rotation())).norm();
        let ev = (v1 - re.delta_velocity()).norm();
        let ep = (p1 - re.delta_position()).norm();
        // ... much smaller than the change the correction accounts for.
        let cr = so3_log(&(pre.delta_rotation().inverse() * re.delta_rotation())).norm();
        let cv = (pre.delta_velocity() - re.delta_velocity()).norm();
        let cp = (pre.delta_position() - re.delta_position()).norm();
        assert!(er < 1e-6 && er < 1e-2 * cr, "rotation {er} vs change {cr}");
        assert!(ev < 1e-4 && ev < 2e-2 * cv, "velocity {ev} vs change {cv}");
        assert!(ep < 1e-4 && ep < 2e-2 * cp, "position {ep} vs change {cp}");
    }

    #[test]
    fn covariance_matches_monte_carlo() {
        // Same true motion, many white-noise realisations (no bias walk).
        let noise = ImuNoise {
            gyro_random_walk: 0.0,
            accel_random_walk: 0.0,
            gyro_noise_density: 2e-3,
            accel_noise_density: 2e-2,
        };
        let clean = samples(ImuNoise::zero(), 1.0, 0);
        let mut nominal = Preintegration::new(Vector3::zeros(), Vector3::zeros(), noise, GAP);
        for x in &clean {
            nominal.push(x).unwrap();
        }
        let runs = if cfg!(debug_assertions) { 300 } else { 2000 };
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut acc = Matrix9::zeros();
        let sd_g = noise.gyro_noise_density / (1.0f64 / 200.0).sqrt();
        let sd_a = noise.accel_noise_density / (1.0f64 / 200.0).sqrt();
        let mut normal = || sim_sensors::standard_normal(&mut rng);
        for _ in 0..runs {
            let mut p = Preintegration::new(Vector3::zeros(), Vector3::zeros(), noise, GAP);
            for x in &clean {
                let mut y = *x;
                y.gyro_rad_s += Vector3::new(normal(), normal(), normal()) * sd_g;
                y.accel_m_s2 += Vector3::new(normal(), normal(), normal()) * sd_a;
                p.push(&y).unwrap();
            }
            let e_r = so3_log(&(nominal.delta_rotation().inverse() * p.delta_rotation()));
            let e_v = p.delta_velocity() - nominal.delta_velocity();
            let e_p = p.delta_position() - nominal.delta_position();
            let mut e = nalgebra::SVector::<f64, 9>::zeros();
            e.fixed_rows_mut::<3>(0).copy_from(&e_r);
            e.fixed_rows_mut::<3>(3).copy_from(&e_v);
            e.fixed_rows_mut::<3>(6).copy_from(&e_p);
            acc += e * e.transpose();
        }
        let mc = acc / runs as f64;
        let cov = nominal.covariance();
        // Diagonal variances within the Monte-Carlo sampling error (chi2, ~sqrt(2/N)) plus
        // the trapezoid-averaging approximation.
        let tol = 4.0 * (2.0 / runs as f64).sqrt() + 0.05;
        for i in 0..9 {
            let ratio = mc[(i, i)] / cov[(i, i)];
            assert!(
                (ratio - 1.0).abs() < tol,
                "entry {i}: mc {} vs {} (ratio {ratio})",
                mc[(i, i)],
                cov[(i, i)]
            );
        }
        // The velocity-rotation cross-covariance has the right sign and size.
        let ratio = mc[(4, 0)] / cov[(4, 0)];
        assert!(
            cov[(4, 0)].abs() > 1e-3 * (cov[(4, 4)] * cov[(0, 0)]).sqrt()
                && (ratio - 1.0).abs() < 0.5
                || cov[(4, 0)].abs() <= 1e-3 * (cov[(4, 4)] * cov[(0, 0)]).sqrt(),
            "cross {ratio}"
        );
    }

    #[test]
    fn gaps_and_out_of_order_are_reported() {
        let s = samples(ImuNoise::default(), 0.2, 1);
        let mut p = Preintegration::new(
            Vector3::zeros(),
            Vector3::zeros(),
            ImuNoise::default(),
            6_000_000,
        );
        p.push(&s[0]).unwrap();
        p.push(&s[1]).unwrap();
        let before = p.clone();
        assert!(matches!(p.push(&s[0]), Err(VioError::OutOfOrder { .. })));
        assert!(matches!(p.push(&s[1]), Err(VioError::OutOfOrder { .. })));
        assert!(matches!(p.push(&s[3]), Err(VioError::Gap { .. })));
        let mut bad = s[2];
        bad.accel_m_s2.x = f64::NAN;
        assert!(matches!(p.push(&bad), Err(VioError::NonFinite(_))));
        assert_eq!(p, before);
        p.push(&s[2]).unwrap();
        // `between` refuses intervals it cannot cover or that hold a gap.
        let mut holey = s.clone();
        holey.remove(10);
        let t = |ms: i64| Timestamp::from_nanos(ms * 1_000_000);
        assert!(
            Preintegration::between(
                &holey,
                t(10),
                t(100),
                Vector3::zeros(),
                Vector3::zeros(),
                ImuNoise::default(),
                6_000_000
            )
            .is_err()
        );
        assert!(
            Preintegration::between(
                &s,
                t(10),
                t(100),
                Vector3::zeros(),
                Vector3::zeros(),
                ImuNoise::default(),
                6_000_000
            )
            .is_ok()
        );
        assert!(
            Preintegration::between(
                &s,
                t(-1),
                t(100),
                Vector3::zeros(),
                Vector3::zeros(),
                ImuNoise::default(),
                6_000_000
            )
            .is_err()
        );
        assert!(
            Preintegration::between(
                &s,
                t(10),
                t(300),
                Vector3::zeros(),
                Vector3::zeros(),
                ImuNoise::default(),
                6_000_000
            )
            .is_err()
        );
    }
}
