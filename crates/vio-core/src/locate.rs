//! A stereo frame's pose from known world points (3D-2D): how a VIO that has lost its
//! frame is placed again among the landmarks it knew (`teleop-safety`'s `VioEstimator` after
//! a restart).

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use sensor_types::StereoRig;

use crate::factors::StereoFactor;

/// What [`stereo_pose`] found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseFit {
    /// The body pose, world frame.
    pub t_w_b: Isometry3<f64>,
    /// Observations whose reprojection is within `3 σ` in both images.
    pub inliers: usize,
    /// Their RMS reprojection error, pixels.
    pub rms_px: f64,
}

/// The body pose that best reprojects known world points into a stereo frame (3D-2D):
/// Gauss-Newton on the stereo reprojection error ([`StereoFactor`]) from `initial`, Huber
/// at `2 σ`, `σ = pixel_sigma_px`; `None` when it does not converge to at least
/// `min_inliers` observations within `3 σ` (and half of them). Far points fix the rotation
/// as well as near ones (a pixel is a direction), so it holds where a 3D-3D fit of stereo
/// depths fails. For a frame near `initial` (a tracked one), not for a pose found from
/// nothing.
#[must_use]
pub fn stereo_pose(
    rig: &StereoRig,
    t_b_c: &Isometry3<f64>,
    observations: &[(StereoFactor, Point3<f64>)],
    initial: &Isometry3<f64>,
    pixel_sigma_px: f64,
    min_inliers: usize,
) -> Option<PoseFit> {
    let sigma = pixel_sigma_px.max(1e-3);
    let huber = 2.0 * sigma;
    let mut t_w_b = *initial;
    for _ in 0..15 {
        let mut h = Matrix6::zeros();
        let mut b = Vector6::zeros();
        for (factor, p_w) in observations {
            let Some(r) = factor.evaluate(rig, t_b_c, &t_w_b, p_w, 0.05) else {
                continue;
            };
            let norm = r.residual.norm();
            let w = if norm <= huber { 1.0 } else { huber / norm };
            h += r.jacobian_pose.transpose() * r.jacobian_pose * w;
            b += r.jacobian_pose.transpose() * r.residual * w;
        }
        let step = h.cholesky()?.solve(&(-b));
        if !step.iter().all(|x| x.is_finite()) {
            return None;
        }
        let dtheta = Vector3::new(step[0], step[1], step[2]);
        let dp = Vector3::new(step[3], step[4], step[5]);
        let r = t_w_b.rotation * UnitQuaternion::from_scaled_axis(dtheta);
        t_w_b = Isometry3::from_parts(Translation3::from(t_w_b.translation.vector + dp), r);
        if dtheta.norm() < 1e-7 && dp.norm() < 1e-6 {
            break;
        }
    }
    let (mut count, mut sum) = (0usize, 0.0);
    for (factor, p_w) in observations {
        if let Some(r) = factor.evaluate(rig, t_b_c, &t_w_b, p_w, 0.05) {
            let e = r.residual;
            if e.fixed_rows::<2>(0).norm() <= 3.0 * sigma
                && e.fixed_rows::<2>(2).norm() <= 3.0 * sigma
            {
                count += 1;
                sum += e.norm_squared() / 2.0;
            }
        }
    }
    if count < min_inliers.max(3) || 2 * count < observations.len() {
        return None;
    }
    Some(PoseFit {
        t_w_b,
        inliers: count,
        rms_px: (sum / count as f64).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use nalgebra::{Matrix3, Rotation3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn the_stereo_pose_is_found_from_a_nearby_guess_through_wrong_matches() {
        use sensor_types::PinholeCamera;
        let rig = StereoRig::rectified(PinholeCamera::d455_like(), 0.095);
        // The camera looking along the body's x (camera z forward, x right, y down).
        let t_b_c = Isometry3::from_parts(
            Translation3::new(0.1, 0.0, 0.0),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
                0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
            ))),
        );
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for case in 0..10 {
            let truth = Isometry3::new(
                Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    1.0,
                ),
                Vector3::z() * rng.random_range(-3.0..3.0),
            );
            let t_w_c = truth * t_b_c;
            // Points 1-15 m ahead of the camera, seen in both images with 0.5 px noise; one
            // in five matched to the wrong point.
            let mut obs = Vec::new();
            while obs.len() < 80 {
                let p_c = Point3::new(
                    rng.random_range(-4.0..4.0),
                    rng.random_range(-3.0..3.0),
                    rng.random_range(1.0..15.0),
                );
                let p_r = rig.t_l_r.inverse() * p_c;
                let (Some(l), Some(r)) = (rig.left.project(&p_c), rig.right.project(&p_r)) else {
                    continue;
                };
                let noise = |rng: &mut ChaCha8Rng| {
                    nalgebra::Vector2::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5))
                };
                let factor = StereoFactor {
                    left_px: l + noise(&mut rng),
                    right_px: r + noise(&mut rng),
                };
                let p_w = if obs.len() % 5 == 0 {
                    t_w_c * Point3::new(p_c.y, p_c.x, p_c.z + 1.0)
                } else {
                    t_w_c * p_c
                };
                obs.push((factor, p_w));
            }
            let guess = Isometry3::new(
                truth.translation.vector + Vector3::new(0.15, -0.1, 0.05),
                truth.rotation.scaled_axis() + Vector3::new(0.03, -0.02, 0.05),
            );
            let fit = stereo_pose(&rig, &t_b_c, &obs, &guess, 0.5, 12)
                .unwrap_or_else(|| panic!("case {case}"));
            let dt = (fit.t_w_b.translation.vector - truth.translation.vector).norm();
            let dr = fit.t_w_b.rotation.angle_to(&truth.rotation);
            assert!(
                dt < 0.03 && dr < 0.003,
                "case {case}: {dt} m, {dr} rad, {fit:?}"
            );
            assert!(fit.inliers >= 60, "case {case}: {fit:?}");
            // All matches wrong: no pose.
            let wrong: Vec<_> = obs
                .iter()
                .map(|(f, p)| (*f, Point3::new(p.y, p.x, p.z + 2.0)))
                .collect();
            assert!(stereo_pose(&rig, &t_b_c, &wrong, &guess, 0.5, 12).is_none());
        }
    }
}
