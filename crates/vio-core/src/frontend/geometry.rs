//! Stereo triangulation with sanity checks, and RANSAC of the frame-to-frame rigid motion
//! from stereo points with the 3-point (Kabsch/Horn) minimal solver.

use nalgebra::{Isometry3, Matrix3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
use sensor_types::{PinholeCamera, StereoRig};

use crate::factors::triangulate_stereo;

/// Triangulates a stereo match under the rig's calibrated (distorted, unrectified) geometry;
/// the point is in the left camera frame. `None` unless its depth lies in
/// `[min_depth_m, max_depth_m]` and it reprojects within `max_reprojection_px` in both
/// images (a match off the epipolar curve fails this).
#[must_use]
pub fn triangulate(
    rig: &StereoRig,
    left_px: &Point2<f64>,
    right_px: &Point2<f64>,
    min_depth_m: f64,
    max_depth_m: f64,
    max_reprojection_px: f64,
) -> Option<Point3<f64>> {
    let p = triangulate_stereo(rig, left_px, right_px, min_depth_m, max_depth_m)?;
    let l = rig.left.project(&p)?;
    let r = rig.right.project(&(rig.t_l_r.inverse() * p))?;
    ((l - left_px).norm() <= max_reprojection_px && (r - right_px).norm() <= max_reprojection_px)
        .then_some(p)
}

/// The rigid motion `T` minimising `sum w_i |dst_i - T src_i|^2` (Kabsch/Umeyama without
/// scale); `None` for fewer than 3 points or a degenerate (collinear) set.
#[must_use]
pub fn kabsch(src: &[Point3<f64>], dst: &[Point3<f64>], weights: &[f64]) -> Option<Isometry3<f64>> {
    if src.len() < 3 || src.len() != dst.len() || weights.len() != src.len() {
        return None;
    }
    let wsum: f64 = weights.iter().sum();
    if wsum.is_nan() || wsum <= 0.0 {
        return None;
    }
    let mut cs = Vector3::zeros();
    let mut cd = Vector3::zeros();
    for ((s, d), w) in src.iter().zip(dst).zip(weights) {
        cs += s.coords * *w;
        cd += d.coords * *w;
    }
    cs /= wsum;
    cd /= wsum;
    let mut h = Matrix3::zeros();
    for ((s, d), w) in src.iter().zip(dst).zip(weights) {
        h += (d.coords - cd) * (s.coords - cs).transpose() * *w;
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    // Degenerate when the second singular value vanishes (collinear points).
    let mut sv: Vec<f64> = svd.singular_values.iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    if sv[1] <= 1e-9 * sv[0].max(1e-300) {
        return None;
    }
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * v_t;
    let rot = UnitQuaternion::from_matrix(&r);
    let t = cd - rot * cs;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

/// One frame-to-frame correspondence of a track seen in stereo in both frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Correspondence {
    /// Stereo point in the previous left camera frame.
    pub p0: Point3<f64>,
    /// Stereo point in the current left camera frame.
    pub p1: Point3<f64>,
    /// Left pixel in the previous frame.
    pub px0: Point2<f64>,
    /// Left pixel in the current frame.
    pub px1: Point2<f64>,
}

/// The outcome of [`ransac_rigid`].
#[derive(Clone, Debug, PartialEq)]
pub struct RansacResult {
    /// Motion `T_c1_c0` (previous left camera to current left camera), refined on the inliers.
    pub t_c1_c0: Isometry3<f64>,
    /// Inlier flag per correspondence.
    pub inliers: Vec<bool>,
}

/// A small deterministic generator (SplitMix64) for RANSAC samples.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator from a seed.
    #[must_use]
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A uniform index below `n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        ((u128::from(self.next_u64()) * n as u128) >> 64) as usize
    }
}

/// Squared reprojection error of a correspondence under `t_c1_c0` in both directions, px^2
/// (the larger one); infinite when a point falls behind a camera.
fn error2(
    camera: &PinholeCamera,
    t: &Isometry3<f64>,
    t_inv: &Isometry3<f64>,
    c: &Correspondence,
) -> f64 {
    let fwd = camera
        .project(&(t * c.p0))
        .map(|p| (p - c.px1).norm_squared());
    let bwd = camera
        .project(&(t_inv * c.p1))
        .map(|p| (p - c.px0).norm_squared());
    match (fwd, bwd) {
        (Some(a), Some(b)) => a.max(b),
        _ => f64::INFINITY,
    }
}

/// RANSAC of the rigid motion between two stereo frames: 3-point Kabsch hypotheses scored by
/// the reprojection error of each stereo point into the other frame's left image (which
/// tolerates the large depth uncertainty of far points), then a refit on the inliers weighted
/// by inverse squared depth. `None` for fewer than 3 correspondences or when no hypothesis
/// has 3 inliers.
#[must_use]
pub fn ransac_rigid(
    camera: &PinholeCamera,
    correspondences: &[Correspondence],
    threshold_px: f64,
    iterations: usize,
    seed: u64,
) -> Option<RansacResult> {
    let n = correspondences.len();
    if n < 3 {
        return None;
    }
    let th2 = threshold_px * threshold_px;
    let mut rng = SplitMix64::new(seed);
    let mut best: Option<(usize, f64, Isometry3<f64>)> = None;
    let ones = [1.0; 3];
    for _ in 0..iterations.max(1) {
        let i = rng.below(n);
        let mut j = rng.below(n);
        let mut k = rng.below(n);
        if n > 3 {
            while j == i {
                j = rng.below(n);
            }
            while k == i || k == j {
                k = rng.below(n);
            }
        } else {
            (j, k) = (1, 2);
        }
        let i = if n == 3 { 0 } else { i };
        let c = [correspondences[i], correspondences[j], correspondences[k]];
        let Some(t) = kabsch(
            &[c[0].p0, c[1].p0, c[2].p0],
            &[c[0].p1, c[1].p1, c[2].p1],
            &ones,
        ) else {
            continue;
        };
        let t_inv = t.inverse();
        let (mut count, mut cost) = (0usize, 0.0f64);
        for c in correspondences {
            let e = error2(camera, &t, &t_inv, c);
            if e <= th2 {
                count += 1;
                cost += e;
            } else {
                cost += th2;
            }
        }
        if best.is_none_or(|(bc, bcost, _)| count > bc || (count == bc && cost < bcost)) {
            best = Some((count, cost, t));
        }
    }
    let (count, _, mut t) = best?;
    if count < 3 {
        return None;
    }
    let mut inliers = vec![false; n];
    for _ in 0..2 {
        let t_inv = t.inverse();
        for (flag, c) in inliers.iter_mut().zip(correspondences) {
            *flag = error2(camera, &t, &t_inv, c) <= th2;
        }
        let (mut src, mut dst, mut w) = (Vec::new(), Vec::new(), Vec::new());
        for (c, _) in correspondences.iter().zip(&inliers).filter(|(_, f)| **f) {
            src.push(c.p0);
            dst.push(c.p1);
            w.push(1.0 / (c.p0.z * c.p1.z).max(1e-6));
        }
        match kabsch(&src, &dst, &w) {
            Some(refit) => t = refit,
            None => break,
        }
    }
    let t_inv = t.inverse();
    for (flag, c) in inliers.iter_mut().zip(correspondences) {
        *flag = error2(camera, &t, &t_inv, c) <= th2;
    }
    Some(RansacResult {
        t_c1_c0: t,
        inliers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn euroc_rig() -> StereoRig {
        StereoRig {
            left: crate::test_rigs::euroc_cam0(),
            right: crate::test_rigs::euroc_cam1(),
            t_l_r: crate::test_rigs::euroc_t_l_r(),
        }
    }

    fn project_pair(rig: &StereoRig, p: &Point3<f64>) -> (Point2<f64>, Point2<f64>) {
        let l = rig.left.project(p).unwrap();
        let r = rig.right.project(&(rig.t_l_r.inverse() * p)).unwrap();
        (l, r)
    }

    #[test]
    fn triangulation_recovers_known_points_under_distortion() {
        let rig = euroc_rig();
        for p in [
            Point3::new(0.3, -0.2, 1.5),
            Point3::new(-1.2, 0.6, 3.0),
            Point3::new(2.0, 1.0, 8.0),
            Point3::new(-0.5, -0.4, 0.8),
        ] {
            let (l, r) = project_pair(&rig, &p);
            let q = triangulate(&rig, &l, &r, 0.2, 30.0, 0.5).unwrap();
            assert!((q - p).norm() < 1e-6 * p.z, "{p} -> {q}");
        }
    }

    #[test]
    fn triangulation_rejects_off_epipolar_and_out_of_range() {
        let rig = euroc_rig();
        let p = Point3::new(0.3, -0.2, 2.5);
        let (l, r) = project_pair(&rig, &p);
        // 4 px off the epipolar curve (vertically, the baseline is horizontal).
        assert!(triangulate(&rig, &l, &Point2::new(r.x, r.y + 4.0), 0.2, 30.0, 1.0).is_none());
        // Depth outside the accepted range.
        assert!(triangulate(&rig, &l, &r, 3.0, 30.0, 1.0).is_none());
        // A right pixel further right than the left one: negative disparity, behind.
        assert!(triangulate(&rig, &l, &Point2::new(l.x + 30.0, r.y), 0.2, 30.0, 1.0).is_none());
    }

    #[test]
    fn kabsch_recovers_a_known_motion() {
        let t = Isometry3::new(Vector3::new(0.1, -0.3, 0.05), Vector3::new(0.05, -0.1, 0.2));
        let src: Vec<Point3<f64>> = (0..6)
            .map(|i| Point3::new(i as f64 * 0.3 - 1.0, (i * i) as f64 * 0.1, 2.0 + i as f64))
            .collect();
        let dst: Vec<Point3<f64>> = src.iter().map(|p| t * p).collect();
        let est = kabsch(&src, &dst, &[1.0; 6]).unwrap();
        assert!((est.translation.vector - t.translation.vector).norm() < 1e-9);
        assert!(est.rotation.angle_to(&t.rotation) < 1e-9);
        // Collinear points do not fix the rotation about their line.
        let line: Vec<Point3<f64>> = (0..4).map(|i| Point3::new(i as f64, 0.0, 1.0)).collect();
        assert!(kabsch(&line, &line, &[1.0; 4]).is_none());
    }

    #[test]
    fn ransac_finds_the_motion_and_flags_known_outliers() {
        let rig = euroc_rig();
        let cam = rig.left;
        let t_c1_c0 = Isometry3::new(
            Vector3::new(0.04, -0.01, 0.08),
            Vector3::new(0.01, 0.03, -0.02),
        );
        let mut rng = SplitMix64::new(7);
        let mut u = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let mut corr = Vec::new();
        let mut truth = Vec::new();
        for i in 0..80 {
            let z = 1.0 + 7.0 * u();
            let p0 = Point3::new((u() - 0.5) * z, (u() - 0.5) * 0.8 * z, z);
            let p1 = t_c1_c0 * p0;
            let px0 = cam.project(&p0).unwrap();
            let px1 = cam.project(&p1).unwrap();
            // Stereo depth noise (grows with z^2), pixel noise.
            let noisy = |p: Point3<f64>, e: f64| Point3::from(p.coords * (1.0 + e * p.z * 0.01));
            let mut c = Correspondence {
                p0: noisy(p0, u() - 0.5),
                p1: noisy(p1, u() - 0.5),
                px0: px0 + nalgebra::Vector2::new(u() - 0.5, u() - 0.5) * 0.4,
                px1: px1 + nalgebra::Vector2::new(u() - 0.5, u() - 0.5) * 0.4,
            };
            // Every fifth track jumped to another feature: 12-40 px off.
            let outlier = i % 5 == 0;
            if outlier {
                let d = 12.0 + 28.0 * u();
                c.px1 += nalgebra::Vector2::new(d, -d * 0.5);
                c.p1 = rig.left.unproject_depth(&c.px1, c.p1.z).unwrap();
            }
            corr.push(c);
            truth.push(!outlier);
        }
        let res = ransac_rigid(&cam, &corr, 2.0, 100, 1).unwrap();
        assert_eq!(res.inliers, truth);
        assert!((res.t_c1_c0.translation.vector - t_c1_c0.translation.vector).norm() < 0.01);
        assert!(res.t_c1_c0.rotation.angle_to(&t_c1_c0.rotation) < 0.002);
        // Same seed, same answer.
        assert_eq!(ransac_rigid(&cam, &corr, 2.0, 100, 1), Some(res));
        assert!(ransac_rigid(&cam, &corr[..2], 2.0, 100, 1).is_none());
    }
}
