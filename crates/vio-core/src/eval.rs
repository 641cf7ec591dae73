//! Trajectory evaluation: absolute trajectory error after Umeyama alignment (SE(3) or
//! position + yaw) and relative pose error. Trajectories are `sensor_types::StampedPose`
//! lists, read and written as TUM files with [`sensor_types::tum`]. [`top_down_svg`] draws an
//! aligned estimate over the truth.

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use sensor_types::{StampedPose, Timestamp};

use crate::error::VioError;

/// How the estimate is aligned to the truth before the ATE.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Alignment {
    /// Rotation and translation (6 DoF).
    Se3,
    /// Translation and yaw only (4 DoF, the unobservable directions of VIO).
    PositionYaw,
}

/// Absolute trajectory error.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AteResult {
    /// RMSE of the aligned positions, m.
    pub rmse_m: f64,
    /// Largest aligned position error, m.
    pub max_m: f64,
    /// RMSE of the aligned rotations, rad.
    pub rotation_rmse_rad: f64,
    /// The alignment applied to the estimate (`p_truth ~ alignment * p_estimate`).
    pub alignment: Isometry3<f64>,
    /// Matched poses.
    pub matched: usize,
}

/// Relative pose error over a fixed time offset.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RpeResult {
    /// RMSE of the relative translation error, m.
    pub translation_rmse_m: f64,
    /// RMSE of the relative rotation error, rad.
    pub rotation_rmse_rad: f64,
    /// Pairs evaluated.
    pub pairs: usize,
}

/// Pairs `(estimate, truth)` whose timestamps are within `max_dt_ns` (nearest truth pose).
#[must_use]
pub fn associate(
    estimate: &[StampedPose],
    truth: &[StampedPose],
    max_dt_ns: i64,
) -> Vec<(StampedPose, StampedPose)> {
    let mut out = Vec::new();
    for e in estimate {
        let k = truth.partition_point(|t| t.timestamp < e.timestamp);
        let best = [k.checked_sub(1), Some(k)]
            .into_iter()
            .flatten()
            .filter_map(|i| truth.get(i))
            .min_by_key(|t| (t.timestamp - e.timestamp).as_nanos().abs());
        if let Some(t) = best
            && (t.timestamp - e.timestamp).as_nanos().abs() <= max_dt_ns
        {
            out.push((*e, *t));
        }
    }
    out
}

fn centroid(p: &[Vector3<f64>]) -> Vector3<f64> {
    p.iter().sum::<Vector3<f64>>() / p.len().max(1) as f64
}

/// The rigid transform `T` minimising `sum |dst_i - T src_i|^2` (Umeyama without scale).
#[must_use]
pub fn umeyama_se3(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Isometry3<f64>> {
    if src.len() != dst.len() || src.len() < 3 {
        return None;
    }
    let (ms, md) = (centroid(src), centroid(dst));
    let mut cov = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        cov += (d - md) * (s - ms).transpose();
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * v_t;
    let rot = UnitQuaternion::from_matrix(&r);
    let t = md - rot * ms;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

/// The translation + yaw transform minimising `sum |dst_i - T src_i|^2`.
#[must_use]
pub fn umeyama_position_yaw(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Isometry3<f64>> {
    if src.len() != dst.len() || src.len() < 2 {
        return None;
    }
    let (ms, md) = (centroid(src), centroid(dst));
    let (mut sin, mut cos) = (0.0, 0.0);
    for (s, d) in src.iter().zip(dst) {
        let (a, b) = (s - ms, d - md);
        cos += a.x * b.x + a.y * b.y;
        sin += a.x * b.y - a.y * b.x;
    }
    let yaw = sin.atan2(cos);
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    Some(Isometry3::from_parts(
        Translation3::from(md - rot * ms),
        rot,
    ))
}

/// ATE of `estimate` against `truth` after the given alignment.
pub fn ate(
    estimate: &[StampedPose],
    truth: &[StampedPose],
    alignment: Alignment,
    max_dt_ns: i64,
) -> Result<AteResult, VioError> {
    let pairs = associate(estimate, truth, max_dt_ns);
    let too_few = VioError::TooFewPoses {
        needed: 3,
        got: pairs.len(),
    };
    if pairs.len() < 3 {
        return Err(too_few);
    }
    let src: Vec<Vector3<f64>> = pairs
        .iter()
        .map(|(e, _)| e.t_w_b.translation.vector)
        .collect();
    let dst: Vec<Vector3<f64>> = pairs
        .iter()
        .map(|(_, t)| t.t_w_b.translation.vector)
        .collect();
    let a = match alignment {
        Alignment::Se3 => umeyama_se3(&src, &dst),
        Alignment::PositionYaw => umeyama_position_yaw(&src, &dst),
    }
    .ok_or(too_few)?;
    let (mut se, mut max, mut sr) = (0.0, 0.0f64, 0.0);
    for (e, t) in &pairs {
        let aligned = a * e.t_w_b;
        let d = (aligned.translation.vector - t.t_w_b.translation.vector).norm();
        se += d * d;
        max = max.max(d);
        sr += aligned.rotation.angle_to(&t.t_w_b.rotation).powi(2);
    }
    let n = pairs.len() as f64;
    Ok(AteResult {
        rmse_m: (se / n).sqrt(),
        max_m: max,
        rotation_rmse_rad: (sr / n).sqrt(),
        alignment: a,
        matched: pairs.len(),
    })
}

/// RPE over pose pairs `delta_s` apart (the first estimate pose at least `delta_s` later).
pub fn rpe(
    estimate: &[StampedPose],
    truth: &[StampedPose],
    delta_s: f64,
    max_dt_ns: i64,
) -> Result<RpeResult, VioError> {
    let pairs = associate(estimate, truth, max_dt_ns);
    let delta = Timestamp::from_secs_f64(delta_s);
    let (mut st, mut sr, mut n) = (0.0, 0.0, 0usize);
    for (i, (e0, t0)) in pairs.iter().enumerate() {
        let j = i + pairs[i..].partition_point(|(e, _)| e.timestamp - e0.timestamp < delta);
        let Some((e1, t1)) = pairs.get(j) else { break };
        let de = e0.t_w_b.inverse() * e1.t_w_b;
        let dt = t0.t_w_b.inverse() * t1.t_w_b;
        let err = dt.inverse() * de;
        st += err.translation.vector.norm_squared();
        sr += err.rotation.angle().powi(2);
        n += 1;
    }
    if n == 0 {
        return Err(VioError::TooFewPoses {
            needed: 2,
            got: pairs.len(),
        });
    }
    Ok(RpeResult {
        translation_rmse_m: (st / n as f64).sqrt(),
        rotation_rmse_rad: (sr / n as f64).sqrt(),
        pairs: n,
    })
}

/// A top-down figure (x right, y up, one scale for both) of the truth (grey) and of the
/// estimate after `alignment` (blue), as a standalone SVG document: the two paths, a frame
/// with ticks and their values in metres, a legend and `title`. SVG draws its text with the
/// viewer's fonts, so no font ships with it (the harness's PNG figures carry their own).
#[must_use]
pub fn top_down_svg(
    truth: &[StampedPose],
    estimate: &[StampedPose],
    alignment: &Isometry3<f64>,
    title: &str,
) -> String {
    use std::fmt::Write as _;
    let xy = |p: &Vector3<f64>| (p.x, p.y);
    let t: Vec<(f64, f64)> = truth
        .iter()
        .map(|s| xy(&s.t_w_b.translation.vector))
        .collect();
    let e: Vec<(f64, f64)> = estimate
        .iter()
        .map(|s| xy(&(alignment * s.t_w_b).translation.vector))
        .collect();
    let all = || {
        t.iter()
            .chain(&e)
            .filter(|(x, y)| x.is_finite() && y.is_finite())
    };
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (x, y) in all() {
        (x0, x1, y0, y1) = (x0.min(*x), x1.max(*x), y0.min(*y), y1.max(*y));
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    // A square plot: the larger extent, 5 % either side.
    let span = (x1 - x0).max(y1 - y0).max(1e-3) * 1.1;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (lo_x, lo_y) = (cx - span / 2.0, cy - span / 2.0);
    let (size, margin) = (480.0, 70.0);
    let px = |x: f64| margin + (x - lo_x) / span * size;
    let py = |y: f64| margin + size - (y - lo_y) / span * size;
    let mut svg = String::new();
    let w = size + 2.0 * margin;
    let _ = writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="13">"#,
        h = w + 20.0
    );
    let _ = writeln!(svg, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        svg,
        r#"<text x="{}" y="30" text-anchor="middle" font-size="15">{}</text>"#,
        w / 2.0,
        title.replace('&', "&amp;").replace('<', "&lt;")
    );
    let _ = writeln!(
        svg,
        r#"<rect x="{margin}" y="{margin}" width="{size}" height="{size}" fill="none" stroke="black"/>"#
    );
    // Ticks at a round step giving 4 to 10 of them.
    let step = [
        0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0,
    ]
    .into_iter()
    .find(|s| span / s <= 10.0)
    .unwrap_or(span / 5.0);
    let mut k = (lo_x / step).ceil();
    while k * step <= lo_x + span {
        let x = px(k * step);
        let _ = writeln!(
            svg,
            r#"<line x1="{x:.1}" y1="{b}" x2="{x:.1}" y2="{t}" stroke="black"/><text x="{x:.1}" y="{l}" text-anchor="middle">{v:.2}</text>"#,
            b = margin + size,
            t = margin + size - 6.0,
            l = margin + size + 18.0,
            v = k * step
        );
        k += 1.0;
    }
    let mut k = (lo_y / step).ceil();
    while k * step <= lo_y + span {
        let y = py(k * step);
        let _ = writeln!(
            svg,
            r#"<line x1="{margin}" y1="{y:.1}" x2="{r}" y2="{y:.1}" stroke="black"/><text x="{l}" y="{ty:.1}" text-anchor="end">{v:.2}</text>"#,
            r = margin + 6.0,
            l = margin - 6.0,
            ty = y + 4.0,
            v = k * step
        );
        k += 1.0;
    }
    let _ = writeln!(
        svg,
        r#"<text x="{}" y="{}" text-anchor="middle">x [m]</text><text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">y [m]</text>"#,
        w / 2.0,
        margin + size + 40.0,
        margin + size / 2.0,
        margin + size / 2.0
    );
    for (points, colour, width, label, row) in [
        (&t, "#888888", 3.0, "ground truth", 0.0),
        (&e, "#1f5fbf", 1.5, "estimate, aligned", 1.0),
    ] {
        let mut d = String::new();
        for (x, y) in points
            .iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
        {
            let _ = write!(d, "{:.2},{:.2} ", px(*x), py(*y));
        }
        let _ = writeln!(
            svg,
            r#"<polyline fill="none" stroke="{colour}" stroke-width="{width}" points="{}"/>"#,
            d.trim_end()
        );
        let ly = margin + 18.0 + 18.0 * row;
        let _ = writeln!(
            svg,
            r#"<line x1="{a}" y1="{ly}" x2="{b}" y2="{ly}" stroke="{colour}" stroke-width="{width}"/><text x="{tx}" y="{ty}">{label}</text>"#,
            a = margin + 12.0,
            b = margin + 40.0,
            tx = margin + 46.0,
            ty = ly + 4.0
        );
    }
    svg.push_str("</svg>\n");
    svg
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn traj(n: usize, rng: &mut ChaCha8Rng) -> Vec<StampedPose> {
        (0..n)
            .map(|k| StampedPose {
                timestamp: Timestamp::from_nanos(k as i64 * 50_000_000),
                t_w_b: Isometry3::new(
                    Vector3::new(
                        rng.random_range(-3.0..3.0),
                        rng.random_range(-3.0..3.0),
                        rng.random_range(0.0..2.0),
                    ),
                    Vector3::new(
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-3.0..3.0),
                    ),
                ),
            })
            .collect()
    }

    #[test]
    fn alignment_recovers_a_known_transform() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let truth = traj(50, &mut rng);
        let t_se3 = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.3, -0.2, 1.1));
        let t_yaw = Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.0, 0.0, -2.0));
        for (t, al) in [(t_se3, Alignment::Se3), (t_yaw, Alignment::PositionYaw)] {
            let est: Vec<StampedPose> = truth
                .iter()
                .map(|p| StampedPose {
                    timestamp: p.timestamp,
                    t_w_b: t.inverse() * p.t_w_b,
                })
                .collect();
            let r = ate(&est, &truth, al, 1000).unwrap();
            assert!(
                r.rmse_m < 1e-9 && r.rotation_rmse_rad < 1e-9,
                "{al:?}: {r:?}"
            );
            assert_eq!(r.matched, 50);
            let rp = rpe(&est, &truth, 0.2, 1000).unwrap();
            assert!(rp.translation_rmse_m < 1e-9);
        }
        // A tilt cannot be removed by the 4-DoF alignment: the error is seen.
        let est: Vec<StampedPose> = truth
            .iter()
            .map(|p| StampedPose {
                timestamp: p.timestamp,
                t_w_b: t_se3.inverse() * p.t_w_b,
            })
            .collect();
        assert!(
            ate(&est, &truth, Alignment::PositionYaw, 1000)
                .unwrap()
                .rmse_m
                > 0.1
        );
    }

    #[test]
    fn known_errors_are_measured() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let truth = traj(40, &mut rng);
        // Alternating +-0.1 m along x: RMSE 0.1 m after alignment (the mean is zero).
        let est: Vec<StampedPose> = truth
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let s = if k % 2 == 0 { 0.1 } else { -0.1 };
                StampedPose {
                    timestamp: p.timestamp,
                    t_w_b: Isometry3::translation(s, 0.0, 0.0) * p.t_w_b,
                }
            })
            .collect();
        let r = ate(&est, &truth, Alignment::PositionYaw, 1000).unwrap();
        assert!((r.rmse_m - 0.1).abs() < 0.01, "{r:?}");
        assert!(ate(&est[..2], &truth, Alignment::Se3, 1000).is_err());
        assert!(associate(&est, &truth, -1).is_empty());
    }

    #[test]
    fn tum_round_trip_keeps_the_error() {
        use sensor_types::tum::{format_tum_trajectory, parse_tum_trajectory};
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let truth = traj(30, &mut rng);
        let est: Vec<StampedPose> = truth
            .iter()
            .map(|p| StampedPose {
                timestamp: p.timestamp,
                t_w_b: Isometry3::translation(0.0, 0.05, 0.0) * p.t_w_b,
            })
            .collect();
        let text = format_tum_trajectory(&est);
        let back = parse_tum_trajectory(std::path::Path::new("mem"), &text).unwrap();
        let a = ate(&est, &truth, Alignment::Se3, 0).unwrap();
        let b = ate(&back, &truth, Alignment::Se3, 0).unwrap();
        assert!((a.rmse_m - b.rmse_m).abs() < 1e-9 && b.matched == 30);
        let s = crate::NavState {
            t_w_b: est[3].t_w_b,
            ..crate::NavState::identity(est[3].timestamp)
        };
        assert_eq!(s.to_stamped_pose(), est[3]);
    }

    #[test]
    fn the_top_down_figure_draws_both_paths_where_they_are() {
        let pose = |k: i64, x: f64, y: f64| StampedPose {
            timestamp: Timestamp::from_nanos(k),
            t_w_b: Isometry3::translation(x, y, 0.3),
        };
        let truth: Vec<StampedPose> = (0..5).map(|k| pose(k, k as f64 * 0.5, 0.0)).collect();
        let estimate: Vec<StampedPose> = (0..5).map(|k| pose(k, 0.0, k as f64 * 0.5)).collect();
        // The estimate turned by -90° about z lands on the truth.
        let align = Isometry3::rotation(Vector3::z() * -std::f64::consts::FRAC_PI_2);
        let svg = top_down_svg(&truth, &estimate, &align, "a <test> & more");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("a &lt;test> &amp; more"));
        let lines: Vec<Vec<(f64, f64)>> = svg
            .lines()
            .filter_map(|l| l.split("points=\"").nth(1))
            .map(|p| {
                p.split('"')
                    .next()
                    .unwrap_or("")
                    .split_whitespace()
                    .map(|xy| {
                        let (x, y) = xy.split_once(',').unwrap();
                        (x.parse().unwrap(), y.parse().unwrap())
                    })
                    .collect()
            })
            .collect();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[0].len(), 5);
        // Aligned, the two paths coincide; x grows to the right, and the path is horizontal.
        for (a, b) in lines[0].iter().zip(&lines[1]) {
            assert!(
                (a.0 - b.0).abs() < 0.02 && (a.1 - b.1).abs() < 0.02,
                "{a:?} {b:?}"
            );
        }
        assert!(lines[0][4].0 > lines[0][0].0 + 400.0);
        assert!((lines[0][4].1 - lines[0][0].1).abs() < 1e-9);
    }
}
