//! Residuals of the estimator with their analytic Jacobians.
//!
//! Error-state order of a keyframe (columns of the Jacobians): `(δθ, δp, δv, δb_g, δb_a)`, see
//! [`NavState`].

use nalgebra::{Isometry3, Matrix2x3, Matrix3, Point2, Point3, SMatrix, SVector, Vector2};
use sensor_types::{PinholeCamera, StereoRig};

use crate::lie::{hat, so3_exp, so3_log, so3_right_jacobian, so3_right_jacobian_inverse};
use crate::preintegration::{Preintegration, gravity_w};
use crate::state::{NavState, STATE_DIM};

/// A 15x15 matrix over one keyframe's error state (or the IMU residual); 15 is `STATE_DIM`,
/// the error-state dimension of a [`NavState`].
pub type Matrix15 = SMatrix<f64, STATE_DIM, STATE_DIM>;
/// A 15-vector (`STATE_DIM`).
pub type Vector15 = SVector<f64, STATE_DIM>;

/// Residual and Jacobians of an IMU factor between keyframes `i` and `j`.
#[derive(Clone, Debug, PartialEq)]
pub struct ImuResidual {
    /// `(e_R, e_v, e_p, e_bg, e_ba)`.
    pub residual: Vector15,
    /// d residual / d state i.
    pub jacobian_i: Matrix15,
    /// d residual / d state j.
    pub jacobian_j: Matrix15,
}

/// The IMU factor: preintegrated motion between two keyframes plus the bias random walk.
#[derive(Clone, Debug, PartialEq)]
pub struct ImuFactor {
    /// The preintegrated measurements from keyframe i to keyframe j.
    pub preintegration: Preintegration,
    /// Gravity magnitude, m/s^2.
    pub gravity_m_s2: f64,
    /// The accelerometer bias may change freely over this interval (a jump was seen: the
    /// IMU disagreed with the images beyond the gate of
    /// [`crate::EstimatorSettings::imu_consistency_gate`]): its random-walk information is
    /// scaled by [`RELEASED_BIAS_WEIGHT`].
    pub accel_bias_released: bool,
}

/// The weight of a released accelerometer bias's random walk (see
/// [`ImuFactor::accel_bias_released`]): small enough that the images, not the walk, decide
/// the bias after a jump; not zero, so the system stays well posed.
pub const RELEASED_BIAS_WEIGHT: f64 = 1e-8;

impl ImuFactor {
    /// The chi-square of the motion part `(e_R, e_v, e_p)` of the residual between `i` and
    /// `j` under its preintegration covariance (9 degrees of freedom): how far the IMU
    /// disagrees with the states the images support.
    #[must_use]
    pub fn motion_chi2(&self, i: &NavState, j: &NavState) -> f64 {
        let r = self.evaluate(i, j).residual;
        let info = self.information();
        let m = r.fixed_rows::<9>(0);
        (m.transpose() * info.fixed_view::<9, 9>(0, 0) * m)[(0, 0)]
    }

    /// Residual `(Log(ΔR^T R_i^T R_j), R_i^T(v_j - v_i - g dt) - Δv, R_i^T(p_j - p_i - v_i dt - g dt²/2) - Δp,
    /// b_gj - b_gi, b_aj - b_ai)` with the bias-corrected deltas, and its Jacobians.
    #[must_use]
    pub fn evaluate(&self, i: &NavState, j: &NavState) -> ImuResidual {
        let pre = &self.preintegration;
        let dt = pre.dt_s();
        let g = gravity_w(self.gravity_m_s2);
        let (dr, dv, dp) = pre.corrected(&i.gyro_bias, &i.accel_bias);
        let [jr_bg, jv_bg, jv_ba, jp_bg, jp_ba] = pre.bias_jacobians();
        let (bg_lin, _) = pre.linearisation_biases();
        let r_i = *i.t_w_b.rotation.to_rotation_matrix().matrix();
        let r_j = *j.t_w_b.rotation.to_rotation_matrix().matrix();
        let r_it = r_i.transpose();
        let rot_err =
            nalgebra::Rotation3::from_matrix_unchecked(dr.matrix().transpose() * r_it * r_j);
        let e_r = so3_log(&rot_err);
        let dv_w = j.velocity_w - i.velocity_w - g * dt;
        let dp_w = j.t_w_b.translation.vector
            - i.t_w_b.translation.vector
            - i.velocity_w * dt
            - g * (0.5 * dt * dt);
        let e_v = r_it * dv_w - dv;
        let e_p = r_it * dp_w - dp;
        let e_bg = j.gyro_bias - i.gyro_bias;
        let e_ba = j.accel_bias - i.accel_bias;
        let mut residual = Vector15::zeros();
        for (k, part) in [e_r, e_v, e_p, e_bg, e_ba].iter().enumerate() {
            residual.fixed_rows_mut::<3>(3 * k).copy_from(part);
        }
        let jri = so3_right_jacobian_inverse(&e_r);
        let id = Matrix3::identity();
        let mut ji = Matrix15::zeros();
        let mut jj = Matrix15::zeros();
        let set = |m: &mut Matrix15, row: usize, col: usize, b: Matrix3<f64>| {
            m.fixed_view_mut::<3, 3>(3 * row, 3 * col).copy_from(&b);
        };
        // Columns: 0 θ, 1 p, 2 v, 3 bg, 4 ba. Rows: 0 R, 1 v, 2 p, 3 bg, 4 ba.
        set(&mut ji, 0, 0, -jri * r_j.transpose() * r_i);
        let dbg = i.gyro_bias - bg_lin;
        set(
            &mut ji,
            0,
            3,
            -jri * so3_exp(&e_r).matrix().transpose() * so3_right_jacobian(&(jr_bg * dbg)) * jr_bg,
        );
        set(&mut ji, 1, 0, hat(&(r_it * dv_w)));
        set(&mut ji, 1, 2, -r_it);
        set(&mut ji, 1, 3, -jv_bg);
        set(&mut ji, 1, 4, -jv_ba);
        set(&mut ji, 2, 0, hat(&(r_it * dp_w)));
        set(&mut ji, 2, 1, -r_it);
        set(&mut ji, 2, 2, -r_it * dt);
        set(&mut ji, 2, 3, -jp_bg);
        set(&mut ji, 2, 4, -jp_ba);
        set(&mut ji, 3, 3, -id);
        set(&mut ji, 4, 4, -id);
        set(&mut jj, 0, 0, jri);
        set(&mut jj, 1, 2, r_it);
        set(&mut jj, 2, 1, r_it);
        set(&mut jj, 3, 3, id);
        set(&mut jj, 4, 4, id);
        ImuResidual {
            residual,
            jacobian_i: ji,
            jacobian_j: jj,
        }
    }

    /// Information (inverse covariance) of the residual: the preintegration covariance for
    /// `(e_R, e_v, e_p)` and the bias random walk over the interval for the bias rows.
    #[must_use]
    pub fn information(&self) -> Matrix15 {
        let pre = &self.preintegration;
        let dt = pre.dt_s().max(1e-6);
        let noise = pre.noise();
        let mut cov = Matrix15::zeros();
        cov.fixed_view_mut::<9, 9>(0, 0).copy_from(pre.covariance());
        let floor = 1e-14;
        for k in 0..3 {
            cov[(9 + k, 9 + k)] = (noise.gyro_random_walk.powi(2) * dt).max(floor);
            cov[(12 + k, 12 + k)] = (noise.accel_random_walk.powi(2) * dt).max(floor);
            if self.accel_bias_released {
                cov[(12 + k, 12 + k)] /= RELEASED_BIAS_WEIGHT;
            }
        }
        for k in 0..9 {
            cov[(k, k)] += floor;
        }
        let sym = (cov + cov.transpose()) * 0.5;
        sym.cholesky()
            .map(|c| c.inverse())
            .unwrap_or_else(|| Matrix15::identity() / floor)
    }
}

/// A robust loss on the whitened residual norm `s` (residual in standard deviations), applied
/// as an iteratively re-weighted least-squares weight.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum RobustLoss {
    /// Plain least squares.
    None,
    /// Huber with threshold `k` (standard deviations).
    Huber(f64),
    /// Cauchy with scale `k` (standard deviations).
    Cauchy(f64),
}

impl RobustLoss {
    /// The IRLS weight for a whitened residual norm `s`.
    #[must_use]
    pub fn weight(&self, s: f64) -> f64 {
        match *self {
            Self::None => 1.0,
            Self::Huber(k) => {
                if s <= k {
                    1.0
                } else {
                    k / s
                }
            }
            Self::Cauchy(k) => 1.0 / (1.0 + (s / k).powi(2)),
        }
    }

    /// The robust cost `rho(s^2)` (for reporting).
    #[must_use]
    pub fn cost(&self, s: f64) -> f64 {
        match *self {
            Self::None => s * s,
            Self::Huber(k) => {
                if s <= k {
                    s * s
                } else {
                    2.0 * k * s - k * k
                }
            }
            Self::Cauchy(k) => k * k * (1.0 + (s / k).powi(2)).ln(),
        }
    }
}

/// Residual and Jacobians of a stereo reprojection factor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoResidual {
    /// Predicted minus measured pixels, `(left u, left v, right u, right v)`.
    pub residual: SVector<f64, 4>,
    /// d residual / d `(δθ, δp)` of the keyframe.
    pub jacobian_pose: SMatrix<f64, 4, 6>,
    /// d residual / d landmark (world point).
    pub jacobian_landmark: SMatrix<f64, 4, 3>,
}

/// Pixel of `p_c` and the Jacobian d pixel / d `p_c` (pinhole with radial-tangential
/// distortion). `None` behind or too close to the camera.
#[must_use]
pub fn project_with_jacobian(
    camera: &PinholeCamera,
    p_c: &Point3<f64>,
    min_depth_m: f64,
) -> Option<(Point2<f64>, Matrix2x3<f64>)> {
    if p_c.z.is_nan() || p_c.z <= min_depth_m {
        return None;
    }
    let px = camera.project(p_c)?;
    let iz = 1.0 / p_c.z;
    let xn = Vector2::new(p_c.x * iz, p_c.y * iz);
    let d = camera.distortion.distort_jacobian(xn);
    let dn = Matrix2x3::new(iz, 0.0, -xn.x * iz, 0.0, iz, -xn.y * iz);
    let k = nalgebra::Matrix2::new(camera.fx, 0.0, 0.0, camera.fy);
    Some((px, k * d * dn))
}

/// A stereo observation of a world point from a keyframe.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoFactor {
    /// Measured left pixel.
    pub left_px: Point2<f64>,
    /// Measured right pixel.
    pub right_px: Point2<f64>,
}

impl StereoFactor {
    /// Evaluates the reprojection residual for body pose `t_w_b`, left camera extrinsics
    /// `t_b_c` and world point `point_w`. `None` when the point is behind either camera.
    #[must_use]
    pub fn evaluate(
        &self,
        rig: &StereoRig,
        t_b_c: &Isometry3<f64>,
        t_w_b: &Isometry3<f64>,
        point_w: &Point3<f64>,
        min_depth_m: f64,
    ) -> Option<StereoResidual> {
        let r_wb = *t_w_b.rotation.to_rotation_matrix().matrix();
        let p_b = t_w_b.inverse_transform_point(point_w);
        let t_c_b = t_b_c.inverse();
        let r_cb = *t_c_b.rotation.to_rotation_matrix().matrix();
        let p_l = t_c_b * p_b;
        let t_r_l = rig.t_l_r.inverse();
        let r_rl = *t_r_l.rotation.to_rotation_matrix().matrix();
        let p_r = t_r_l * p_l;
        let (px_l, j_l) = project_with_jacobian(&rig.left, &p_l, min_depth_m)?;
        let (px_r, j_r) = project_with_jacobian(&rig.right, &p_r, min_depth_m)?;
        let d_pl_d_theta = r_cb * hat(&p_b.coords);
        let d_pl_d_pw = r_cb * r_wb.transpose();
        let mut residual = SVector::<f64, 4>::zeros();
        residual
            .fixed_rows_mut::<2>(0)
            .copy_from(&(px_l - self.left_px));
        residual
            .fixed_rows_mut::<2>(2)
            .copy_from(&(px_r - self.right_px));
        let mut jp = SMatrix::<f64, 4, 6>::zeros();
        let mut jl = SMatrix::<f64, 4, 3>::zeros();
        for (row, jac, r) in [(0, j_l, Matrix3::identity()), (2, j_r, r_rl)] {
            jp.fixed_view_mut::<2, 3>(row, 0)
                .copy_from(&(jac * r * d_pl_d_theta));
            jp.fixed_view_mut::<2, 3>(row, 3)
                .copy_from(&(-jac * r * d_pl_d_pw));
            jl.fixed_view_mut::<2, 3>(row, 0)
                .copy_from(&(jac * r * d_pl_d_pw));
        }
        Some(StereoResidual {
            residual,
            jacobian_pose: jp,
            jacobian_landmark: jl,
        })
    }
}

/// Triangulates a stereo observation into the left camera frame (midpoint of the two rays).
/// `None` for parallel or diverging rays, or a depth outside `(min_depth_m, max_depth_m)`.
#[must_use]
pub fn triangulate_stereo(
    rig: &StereoRig,
    left_px: &Point2<f64>,
    right_px: &Point2<f64>,
    min_depth_m: f64,
    max_depth_m: f64,
) -> Option<Point3<f64>> {
    let f_l = rig.left.unproject(left_px)?;
    let f_r = rig.t_l_r.rotation * rig.right.unproject(right_px)?;
    let c_r = rig.t_l_r.translation.vector;
    // Solve [f_l, -f_r] [a, b]^T = c_r in least squares.
    let a11 = f_l.dot(&f_l);
    let a12 = -f_l.dot(&f_r);
    let a22 = f_r.dot(&f_r);
    let b1 = f_l.dot(&c_r);
    let b2 = -f_r.dot(&c_r);
    let det = a11 * a22 - a12 * a12;
    if det.abs() < 1e-12 {
        return None;
    }
    let a = (b1 * a22 - a12 * b2) / det;
    let b = (a11 * b2 - a12 * b1) / det;
    if a <= 0.0 || b <= 0.0 {
        return None;
    }
    let p = (f_l * a + (c_r + f_r * b)) * 0.5;
    (p.z > min_depth_m && p.z < max_depth_m).then(|| Point3::from(p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use sensor_types::{ImuNoise, ImuSample, Timestamp};

    fn state(seed: f64) -> NavState {
        NavState {
            timestamp: Timestamp::ZERO,
            t_w_b: Isometry3::new(
                Vector3::new(1.0, -0.5, 2.0) * seed,
                Vector3::new(0.3, -0.4, 0.8) * seed,
            ),
            velocity_w: Vector3::new(0.5, -0.2, 0.1) * seed,
            gyro_bias: Vector3::new(0.01, -0.02, 0.015) * seed,
            accel_bias: Vector3::new(0.1, 0.05, -0.08) * seed,
        }
    }

    fn perturb(s: &NavState, k: usize, h: f64) -> NavState {
        let mut d = [0.0; STATE_DIM];
        d[k] = h;
        s.boxplus(&d)
    }

    fn imu_factor() -> ImuFactor {
        let mut pre = Preintegration::new(
            Vector3::new(0.005, -0.01, 0.01),
            Vector3::new(0.05, 0.0, -0.05),
            ImuNoise::default(),
            50_000_000,
        );
        for k in 0..60 {
            let t = k as f64 * 0.005;
            pre.push(&ImuSample {
                timestamp: Timestamp::from_nanos(k * 5_000_000),
                gyro_rad_s: Vector3::new(0.3 * (2.0 * t).sin(), 0.5, -0.2 + t),
                accel_m_s2: Vector3::new(1.0 + t, -0.5, 9.81 + (3.0 * t).cos()),
            })
            .unwrap();
        }
        ImuFactor {
            preintegration: pre,
            gravity_m_s2: 9.81,
            accel_bias_released: false,
        }
    }

    #[test]
    fn imu_jacobians_match_finite_differences() {
        let f = imu_factor();
        let i = state(1.0);
        // j near the prediction so the residual is small but not zero.
        let j = perturb(&f.preintegration.predict(&i, 9.81), 4, 0.05).boxplus(&[
            0.02, -0.01, 0.03, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0, 0.01, 0.0,
        ]);
        let r = f.evaluate(&i, &j);
        let h = 1e-6;
        for k in 0..STATE_DIM {
            let num_i = (f.evaluate(&perturb(&i, k, h), &j).residual
                - f.evaluate(&perturb(&i, k, -h), &j).residual)
                / (2.0 * h);
            let num_j = (f.evaluate(&i, &perturb(&j, k, h)).residual
                - f.evaluate(&i, &perturb(&j, k, -h)).residual)
                / (2.0 * h);
            assert!(
                (num_i - r.jacobian_i.column(k)).norm() < 1e-5,
                "i column {k}: {num_i} vs {}",
                r.jacobian_i.column(k)
            );
            assert!(
                (num_j - r.jacobian_j.column(k)).norm() < 1e-5,
                "j column {k}: {num_j} vs {}",
                r.jacobian_j.column(k)
            );
        }
        // At the prediction the motion residual vanishes.
        let exact = f.evaluate(&i, &f.preintegration.predict(&i, 9.81));
        assert!(exact.residual.norm() < 1e-9, "{}", exact.residual);
        let info = f.information();
        assert!(info.iter().all(|x| x.is_finite()) && info[(0, 0)] > 0.0);
    }

    fn euroc_rig() -> StereoRig {
        let cam = crate::test_rigs::euroc_cam0();
        StereoRig {
            left: cam,
            right: cam,
            t_l_r: Isometry3::from_parts(
                Translation3::new(0.11, 0.001, -0.002),
                UnitQuaternion::from_euler_angles(0.002, -0.003, 0.001),
            ),
        }
    }

    fn t_b_c() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.1, 0.02, -0.01),
            UnitQuaternion::from_euler_angles(-1.57, 0.05, -1.55),
        )
    }

    #[test]
    fn stereo_jacobians_match_finite_differences() {
        let rig = euroc_rig();
        let t_w_b = Isometry3::new(Vector3::new(0.5, 0.2, 1.0), Vector3::new(0.05, -0.1, 0.3));
        let t_w_c = t_w_b * t_b_c();
        let point = t_w_c * Point3::new(0.4, -0.3, 3.0);
        let f = StereoFactor {
            left_px: Point2::new(400.0, 200.0),
            right_px: Point2::new(350.0, 201.0),
        };
        let r = f.evaluate(&rig, &t_b_c(), &t_w_b, &point, 0.1).unwrap();
        let h = 1e-6;
        let s = NavState {
            t_w_b,
            ..NavState::identity(Timestamp::ZERO)
        };
        for k in 0..6 {
            let plus = perturb(&s, k, h).t_w_b;
            let minus = perturb(&s, k, -h).t_w_b;
            let num = (f
                .evaluate(&rig, &t_b_c(), &plus, &point, 0.1)
                .unwrap()
                .residual
                - f.evaluate(&rig, &t_b_c(), &minus, &point, 0.1)
                    .unwrap()
                    .residual)
                / (2.0 * h);
            assert!(
                (num - r.jacobian_pose.column(k)).norm() < 1e-4,
                "pose {k}: {num} vs {}",
                r.jacobian_pose.column(k)
            );
        }
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = h;
            let num = (f
                .evaluate(&rig, &t_b_c(), &t_w_b, &(point + d), 0.1)
                .unwrap()
                .residual
                - f.evaluate(&rig, &t_b_c(), &t_w_b, &(point - d), 0.1)
                    .unwrap()
                    .residual)
                / (2.0 * h);
            assert!(
                (num - r.jacobian_landmark.column(k)).norm() < 1e-4,
                "landmark {k}"
            );
        }
        // Behind the camera: no residual.
        let behind = t_w_c * Point3::new(0.0, 0.0, -2.0);
        assert!(f.evaluate(&rig, &t_b_c(), &t_w_b, &behind, 0.1).is_none());
    }

    #[test]
    fn triangulation_recovers_the_point() {
        let rig = euroc_rig();
        for p in [
            Point3::new(0.3, -0.2, 2.0),
            Point3::new(-1.0, 0.5, 6.0),
            Point3::new(0.0, 0.0, 0.5),
        ] {
            let l = rig.left.project(&p).unwrap();
            let r = rig.right.project(&(rig.t_l_r.inverse() * p)).unwrap();
            let q = triangulate_stereo(&rig, &l, &r, 0.1, 50.0).unwrap();
            assert!((q - p).norm() < 1e-6 * p.z.max(1.0), "{p} -> {q}");
        }
        // Swapped pixels diverge: no point.
        let p = Point3::new(0.3, -0.2, 2.0);
        let l = rig.left.project(&p).unwrap();
        let r = rig.right.project(&(rig.t_l_r.inverse() * p)).unwrap();
        assert!(triangulate_stereo(&rig, &r, &l, 0.1, 50.0).is_none());
    }

    #[test]
    fn robust_weights() {
        assert!((RobustLoss::Huber(1.0).weight(0.5) - 1.0).abs() < 1e-15);
        assert!((RobustLoss::Huber(1.0).weight(4.0) - 0.25).abs() < 1e-15);
        assert!(RobustLoss::Cauchy(1.0).weight(10.0) < 0.01);
        assert!((RobustLoss::None.weight(100.0) - 1.0).abs() < 1e-15);
        assert!(RobustLoss::Huber(1.0).cost(3.0) < RobustLoss::None.cost(3.0));
    }
}
