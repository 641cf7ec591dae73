//! A stereo frame's pose from known points (3D-2D): how a VIO that has lost its frame is
//! placed again among the landmarks it knew (`teleop-safety`'s `VioEstimator` after a
//! restart, [`stereo_pose`] from a nearby guess), and how a loop closure is verified
//! ([`stereo_pose_ransac`], from no guess).

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};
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

/// One match for [`stereo_pose_ransac`]: a known point and the frame's stereo observation of
/// it, with the frame's own stereo-triangulated point (body frame) for the hypotheses.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoMatch {
    /// The frame's observation (left and right pixels).
    pub factor: StereoFactor,
    /// The observed point triangulated from the frame's stereo pair, frame's body frame.
    pub point_b: Point3<f64>,
    /// The known point, reference frame (the world for a relocalisation, another keyframe's
    /// body frame for a loop closure).
    pub point_ref: Point3<f64>,
}

/// Settings of [`stereo_pose_ransac`].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct RansacSettings {
    /// Three-point hypotheses drawn (deterministically: the same matches give the same pose).
    pub hypotheses: usize,
    /// Pixel noise σ, px: an inlier reprojects within `3 σ` in both images.
    pub pixel_sigma_px: f64,
    /// Fewest inliers for a pose.
    pub min_inliers: usize,
    /// Fewest inliers as a fraction of the matches.
    pub min_inlier_ratio: f64,
}

impl Default for RansacSettings {
    fn default() -> Self {
        Self {
            hypotheses: 200,
            pixel_sigma_px: 1.0,
            min_inliers: 25,
            min_inlier_ratio: 0.3,
        }
    }
}

/// The rigid motion `T` with `to ≈ T · from` in least squares (Kabsch: the SVD of the
/// cross-covariance about the centroids, a reflection turned into a rotation).
fn kabsch(
    pairs: impl Iterator<Item = (Point3<f64>, Point3<f64>)> + Clone,
) -> Option<Isometry3<f64>> {
    let n = pairs.clone().count();
    if n < 3 {
        return None;
    }
    let nf = n as f64;
    let from_c = pairs.clone().map(|p| p.0.coords).sum::<Vector3<f64>>() / nf;
    let to_c = pairs.clone().map(|p| p.1.coords).sum::<Vector3<f64>>() / nf;
    let mut h = Matrix3::zeros();
    for (f, t) in pairs {
        h += (f.coords - from_c) * (t.coords - to_c).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    if !r.iter().all(|x| x.is_finite()) {
        return None;
    }
    let r = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Some(Isometry3::from_parts(
        Translation3::from(to_c - r * from_c),
        r,
    ))
}

/// The body pose of a stereo frame in the reference frame of known points, from no guess:
/// RANSAC over three-point rigid fits of the frame's own stereo points to the known ones
/// (Kabsch; as many as a 0.999 chance of one all-inlier sample needs at the best ratio
/// found, at most `hypotheses`), each hypothesis scored by the stereo reprojection of the known points (a pixel
/// test, fair to far points whose stereo depth is poor), the best refined by [`stereo_pose`]
/// on its inliers. `None` unless at least `min_inliers` matches, and `min_inlier_ratio` of
/// them, reproject within `3 σ` in both images at the refined pose.
#[must_use]
pub fn stereo_pose_ransac(
    rig: &StereoRig,
    t_b_c: &Isometry3<f64>,
    matches: &[StereoMatch],
    settings: &RansacSettings,
) -> Option<PoseFit> {
    let n = matches.len();
    let needed = settings
        .min_inliers
        .max(3)
        .max((settings.min_inlier_ratio * n as f64).ceil() as usize);
    if n < needed {
        return None;
    }
    let bound = 3.0 * settings.pixel_sigma_px.max(1e-3);
    // The stereo reprojection test without the factor's Jacobians (the hypotheses' scoring
    // is the verification's inner loop).
    let (t_c_b, t_r_l) = (t_b_c.inverse(), rig.t_l_r.inverse());
    let inlier = |t: &Isometry3<f64>, m: &StereoMatch| {
        let p_l = t_c_b * t.inverse_transform_point(&m.point_ref);
        if p_l.z < 0.05 {
            return false;
        }
        let near = |px: Option<nalgebra::Point2<f64>>, seen: &nalgebra::Point2<f64>| {
            px.is_some_and(|px| (px - seen).norm() <= bound)
        };
        near(rig.left.project(&p_l), &m.factor.left_px)
            && near(rig.right.project(&(t_r_l * p_l)), &m.factor.right_px)
    };
    let count = |t: &Isometry3<f64>| matches.iter().filter(|m| inlier(t, m)).count();
    // Hypotheses from the nearer half of the points (at least 12): stereo depth error grows
    // with the square of the depth, and three far points give a pose metres off.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| {
        matches[a]
            .point_b
            .coords
            .norm_squared()
            .total_cmp(&matches[b].point_b.coords.norm_squared())
    });
    order.truncate((n / 2).max(12).min(n));
    let m = order.len() as u64;
    let mut state = 0x5EED_0F71_u64 ^ n as u64;
    let mut best: Option<(usize, Isometry3<f64>)> = None;
    // Hypotheses until one of three all-inlier samples has been drawn with probability
    // 0.999 at the best inlier ratio so far (the standard adaptive bound), at most
    // `hypotheses`.
    let mut enough = settings.hypotheses;
    for drawn in 0..settings.hypotheses {
        if drawn >= enough {
            break;
        }
        let mut pick = || order[(crate::frontend::describe::splitmix64(&mut state) % m) as usize];
        let (i, j, k) = (pick(), pick(), pick());
        if i == j || j == k || i == k {
            continue;
        }
        let (a, b, c) = (matches[i].point_b, matches[j].point_b, matches[k].point_b);
        // Three points spanning a triangle of less than ~5 cm sides fix no rotation.
        if (b - a).cross(&(c - a)).norm() < 2.5e-3 {
            continue;
        }
        let Some(t) = kabsch(
            [i, j, k]
                .iter()
                .map(|&q| (matches[q].point_b, matches[q].point_ref)),
        ) else {
            continue;
        };
        let c = count(&t);
        if best.is_none_or(|(b, _)| c > b) {
            best = Some((c, t));
            let w = c as f64 / n as f64;
            let all_in = w.powi(3).clamp(1e-12, 1.0 - 1e-12);
            enough = enough.min(((1e-3f64).ln() / (1.0 - all_in).ln()).ceil() as usize);
        }
    }
    let (_, hypothesis) = best?;
    let inliers: Vec<(StereoFactor, Point3<f64>)> = matches
        .iter()
        .filter(|m| inlier(&hypothesis, m))
        .map(|m| (m.factor, m.point_ref))
        .collect();
    let fit = stereo_pose(
        rig,
        t_b_c,
        &inliers,
        &hypothesis,
        settings.pixel_sigma_px,
        settings.min_inliers,
    )?;
    let inliers = count(&fit.t_w_b);
    (inliers >= needed).then_some(PoseFit { inliers, ..fit })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use nalgebra::{Matrix3, Rotation3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The D455-like rig, its left camera looking along the body's x (camera z forward, x
    /// right, y down) 0.1 m ahead of the body origin.
    fn rig_and_mount() -> (StereoRig, Isometry3<f64>) {
        use sensor_types::PinholeCamera;
        let rig = StereoRig::rectified(PinholeCamera::d455_like(), 0.095);
        let t_b_c = Isometry3::from_parts(
            Translation3::new(0.1, 0.0, 0.0),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
                0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
            ))),
        );
        (rig, t_b_c)
    }

    /// A random point up to `max_depth_m` ahead of the left camera (camera frame) and its
    /// stereo observation with ±0.5 px of noise, if both cameras see it.
    fn seen_point(
        rig: &StereoRig,
        rng: &mut ChaCha8Rng,
        max_depth_m: f64,
    ) -> Option<(Point3<f64>, StereoFactor)> {
        let p_c = Point3::new(
            rng.random_range(-4.0..4.0),
            rng.random_range(-3.0..3.0),
            rng.random_range(1.0..max_depth_m),
        );
        let p_r = rig.t_l_r.inverse() * p_c;
        let (l, r) = (rig.left.project(&p_c)?, rig.right.project(&p_r)?);
        let mut noise =
            || nalgebra::Vector2::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5));
        Some((
            p_c,
            StereoFactor {
                left_px: l + noise(),
                right_px: r + noise(),
            },
        ))
    }

    #[test]
    fn the_stereo_pose_is_found_from_a_nearby_guess_through_wrong_matches() {
        let (rig, t_b_c) = rig_and_mount();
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
                let Some((p_c, factor)) = seen_point(&rig, &mut rng, 15.0) else {
                    continue;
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

    #[test]
    fn the_stereo_pose_is_found_from_no_guess_through_many_wrong_matches() {
        let (rig, t_b_c) = rig_and_mount();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let settings = RansacSettings::default();
        for case in 0..10 {
            // Anywhere within 5 m, any heading, tilted up to 0.3 rad.
            let truth = Isometry3::new(
                Vector3::from_fn(|_, _| rng.random_range(-5.0..5.0)),
                Vector3::new(
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-3.1..3.1),
                ),
            );
            let t_ref_c = truth * t_b_c;
            // 100 matches, 4 in 10 to a wrong point; the frame's own stereo points carry a
            // depth error growing with the square of the depth.
            let mut matches = Vec::new();
            while matches.len() < 100 {
                let Some((p_c, factor)) = seen_point(&rig, &mut rng, 12.0) else {
                    continue;
                };
                let depth_error = rng.random_range(-0.01..0.01) * p_c.z * p_c.z;
                let point_b = t_b_c * (p_c * (1.0 + depth_error / p_c.z));
                let wrong = matches.len() % 10 < 4;
                let point_ref = if wrong {
                    t_ref_c
                        * Point3::new(
                            rng.random_range(-4.0..4.0),
                            rng.random_range(-3.0..3.0),
                            rng.random_range(1.0..12.0),
                        )
                } else {
                    t_ref_c * p_c
                };
                matches.push(StereoMatch {
                    factor,
                    point_b,
                    point_ref,
                });
            }
            let fit = stereo_pose_ransac(&rig, &t_b_c, &matches, &settings)
                .unwrap_or_else(|| panic!("case {case}"));
            let dt = (fit.t_w_b.translation.vector - truth.translation.vector).norm();
            let dr = fit.t_w_b.rotation.angle_to(&truth.rotation);
            assert!(
                dt < 0.03 && dr < 0.003,
                "case {case}: {dt} m, {dr} rad, {fit:?}"
            );
            assert!((55..=62).contains(&fit.inliers), "case {case}: {fit:?}");
            // The same again: the same answer (deterministic draws).
            assert_eq!(
                stereo_pose_ransac(&rig, &t_b_c, &matches, &settings),
                Some(fit)
            );
            // Only wrong matches: no pose.
            let wrong: Vec<_> = matches
                .iter()
                .enumerate()
                .map(|(i, m)| StereoMatch {
                    point_ref: matches[(i * 37 + 11) % matches.len()].point_ref,
                    ..*m
                })
                .collect();
            assert!(stereo_pose_ransac(&rig, &t_b_c, &wrong, &settings).is_none());
        }
    }
}
