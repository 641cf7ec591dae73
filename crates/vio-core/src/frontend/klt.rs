//! Pyramidal Lucas-Kanade tracking (inverse compositional, translation with a brightness
//! offset: patches are compared after removing their means).

use super::pyramid::{Pyramid, to_level};

/// Largest supported `half_window`.
pub const MAX_HALF: usize = 15;

/// Settings of the tracker.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KltSettings {
    /// Half side of the square patch, pixels (patch side `2 half + 1`; at most [`MAX_HALF`]).
    pub half_window: usize,
    /// Most Gauss-Newton iterations per pyramid level.
    pub max_iterations: usize,
    /// Iterations stop when the update is smaller than this, pixels.
    pub min_step_px: f32,
    /// A track whose final mean absolute residual exceeds this is lost, gray levels.
    pub max_residual: f32,
    /// A patch whose structure tensor's smaller eigenvalue (per pixel) is below this cannot
    /// be tracked, gray levels^2.
    pub min_eigenvalue: f32,
}

impl Default for KltSettings {
    fn default() -> Self {
        Self {
            half_window: 5,
            max_iterations: 30,
            min_step_px: 0.01,
            max_residual: 20.0,
            min_eigenvalue: 2.0,
        }
    }
}

/// The result of tracking one point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KltResult {
    /// Position in the target image, level-0 pixels.
    pub x: f32,
    /// See `x`.
    pub y: f32,
    /// Final mean absolute residual, gray levels.
    pub residual: f32,
}

/// Tracks the point `(x, y)` of `reference` into `target`, starting from the guess
/// `(gx, gy)`, over the pyramid levels `0..levels` (coarsest first). `None` when the point
/// leaves the image, the patch has no texture, or the residual stays too large.
#[must_use]
#[allow(clippy::too_many_arguments)]
pub fn track(
    reference: &Pyramid,
    target: &Pyramid,
    x: f32,
    y: f32,
    gx: f32,
    gy: f32,
    levels: usize,
    s: &KltSettings,
) -> Option<KltResult> {
    if !(x.is_finite() && y.is_finite() && gx.is_finite() && gy.is_finite()) {
        return None;
    }
    let n_levels = levels
        .min(reference.levels().len())
        .min(target.levels().len())
        .max(1);
    let half = s.half_window.clamp(1, MAX_HALF) as i32;
    let side = (2 * half + 1) as usize;
    let n = side * side;
    let mut tmpl = vec![0.0f32; n];
    let mut tgx = vec![0.0f32; n];
    let mut tgy = vec![0.0f32; n];
    let mut ext = [0.0f32; (2 * MAX_HALF + 3) * (2 * MAX_HALF + 3)];
    let mut patch = [0.0f32; (2 * MAX_HALF + 1) * (2 * MAX_HALF + 1)];
    // The current estimate as an offset from the reference point, in level-0 pixels.
    let (mut dx, mut dy) = (gx - x, gy - y);
    let mut residual = f32::INFINITY;
    for level in (0..n_levels).rev() {
        let r_img = &reference.levels()[level];
        let t_img = &target.levels()[level];
        let scale = (1u32 << level) as f32;
        let (rx, ry) = (to_level(x, level), to_level(y, level));
        if !r_img.window_inside(rx, ry, half as f32 + 1.0) {
            if level == 0 {
                return None;
            }
            continue;
        }
        // Template and its gradients (central differences on a patch one pixel larger).
        let big = half as usize + 1;
        let bside = 2 * big + 1;
        if !r_img.patch(rx, ry, big, &mut ext[..bside * bside]) {
            if level == 0 {
                return None;
            }
            continue;
        }
        let (mut sxx, mut sxy, mut syy) = (0.0f32, 0.0f32, 0.0f32);
        let mut mean_t = 0.0f32;
        let mut k = 0;
        for v in 1..=side {
            for u in 1..=side {
                let c = ext[v * bside + u];
                let gxv = 0.5 * (ext[v * bside + u + 1] - ext[v * bside + u - 1]);
                let gyv = 0.5 * (ext[(v + 1) * bside + u] - ext[(v - 1) * bside + u]);
                tmpl[k] = c;
                tgx[k] = gxv;
                tgy[k] = gyv;
                mean_t += c;
                sxx += gxv * gxv;
                sxy += gxv * gyv;
                syy += gyv * gyv;
                k += 1;
            }
        }
        mean_t /= n as f32;
        let det = sxx * syy - sxy * sxy;
        let min_eig = 0.5 * (sxx + syy - ((sxx - syy).powi(2) + 4.0 * sxy * sxy).sqrt());
        if min_eig / (n as f32) < s.min_eigenvalue || det <= 0.0 {
            if level == 0 {
                return None;
            }
            continue;
        }
        let (i00, i01, i11) = (syy / det, -sxy / det, sxx / det);
        let (mut ox, mut oy) = (dx / scale, dy / scale);
        for _ in 0..s.max_iterations {
            let (cx, cy) = (rx + ox, ry + oy);
            if !t_img.window_inside(cx, cy, half as f32) {
                if level == 0 {
                    return None;
                }
                // Too close to the border at this coarse level: go on at the finer ones.
                break;
            }
            if !t_img.patch(cx, cy, half as usize, &mut patch[..n]) {
                return None;
            }
            let mean_i = patch[..n].iter().sum::<f32>() / n as f32;
            let (mut bx, mut by, mut abs_sum) = (0.0f32, 0.0f32, 0.0f32);
            for k in 0..n {
                let e = (patch[k] - mean_i) - (tmpl[k] - mean_t);
                bx += tgx[k] * e;
                by += tgy[k] * e;
                abs_sum += e.abs();
            }
            residual = abs_sum / n as f32;
            let (sx, sy) = (i00 * bx + i01 * by, i01 * bx + i11 * by);
            ox -= sx;
            oy -= sy;
            if !(ox.is_finite() && oy.is_finite()) {
                return None;
            }
            if sx * sx + sy * sy < s.min_step_px * s.min_step_px {
                break;
            }
        }
        dx = ox * scale;
        dy = oy * scale;
    }
    (residual <= s.max_residual).then_some(KltResult {
        x: x + dx,
        y: y + dy,
        residual,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frontend::pyramid::FloatImage;

    /// A smooth, non-periodic, multi-scale texture of Gaussian blobs (2 - 20 px) sampled at `(x - sx, y - sy)`: the
    /// same scene shifted by `(sx, sy)` pixels.
    fn texture(w: usize, h: usize, sx: f32, sy: f32) -> FloatImage {
        let mut rng = crate::frontend::geometry::SplitMix64::new(3);
        let mut u = || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        let blobs: Vec<(f32, f32, f32, f32)> = (0..(w * h / 60))
            .map(|_| {
                (
                    u() * w as f32,
                    u() * h as f32,
                    2.0 * 10f32.powf(u()),
                    120.0 * (u() - 0.5),
                )
            })
            .collect();
        let f = |x: f32, y: f32| {
            let mut v = 128.0;
            for &(bx, by, s, a) in &blobs {
                let d2 = (x - bx).powi(2) + (y - by).powi(2);
                if d2 < 16.0 * s * s {
                    v += a * (-d2 / (2.0 * s * s)).exp();
                }
            }
            v
        };
        let data = (0..w * h)
            .map(|i| f((i % w) as f32 - sx, (i / w) as f32 - sy))
            .collect();
        FloatImage::from_vec(w, h, data).unwrap()
    }

    #[test]
    fn recovers_known_subpixel_and_large_shifts() {
        let base = texture(320, 240, 0.0, 0.0);
        // Track where a detector would put features: the best-textured spots of the centre.
        let gray = sensor_types::GrayImage::from_vec(
            320,
            240,
            base.as_slice()
                .iter()
                .map(|v| v.clamp(0.0, 255.0) as u8)
                .collect(),
        )
        .unwrap();
        let mut spots: Vec<(f32, f32, f32)> = (0..12)
            .flat_map(|i| (0..8).map(move |j| (110 + 9 * i, 85 + 9 * j)))
            .map(|(x, y)| {
                let score = crate::frontend::detect::shi_tomasi(&gray, x, y, 5);
                (score, x as f32 + 0.3, y as f32 - 0.2)
            })
            .collect();
        spots.sort_by(|a, b| b.0.total_cmp(&a.0));
        let points: Vec<(f32, f32)> = spots.iter().take(5).map(|s| (s.1, s.2)).collect();
        let reference = Pyramid::from_float(base, 4);
        for &(sx, sy) in &[(0.3f32, -0.45f32), (2.7, 1.2), (-13.4, 9.6), (21.25, -17.5)] {
            let target = Pyramid::from_float(texture(320, 240, sx, sy), 4);
            for &(x, y) in &points {
                let r = track(&reference, &target, x, y, x, y, 4, &KltSettings::default())
                    .unwrap_or_else(|| panic!("lost shift {sx} {sy} at {x} {y}"));
                let (ex, ey) = (r.x - (x + sx), r.y - (y + sy));
                assert!(
                    ex.abs() < 0.05 && ey.abs() < 0.05,
                    "shift {sx} {sy} at {x} {y}: error {ex} {ey}"
                );
            }
        }
    }

    #[test]
    fn brightness_offset_does_not_bias_the_shift() {
        let reference = Pyramid::from_float(texture(200, 160, 0.0, 0.0), 3);
        let brighter = texture(200, 160, 1.6, -0.8);
        let data = brighter.as_slice().iter().map(|v| v + 25.0).collect();
        let target = Pyramid::from_float(FloatImage::from_vec(200, 160, data).unwrap(), 3);
        let r = track(
            &reference,
            &target,
            100.0,
            80.0,
            100.0,
            80.0,
            3,
            &KltSettings::default(),
        )
        .unwrap();
        assert!(
            (r.x - 101.6).abs() < 0.05 && (r.y - 79.2).abs() < 0.05,
            "{r:?}"
        );
    }

    #[test]
    fn flat_patches_and_points_outside_are_lost() {
        let flat = Pyramid::from_float(FloatImage::from_vec(100, 80, vec![90.0; 8000]).unwrap(), 3);
        assert!(
            track(
                &flat,
                &flat,
                50.0,
                40.0,
                50.0,
                40.0,
                3,
                &KltSettings::default()
            )
            .is_none()
        );
        let tex = Pyramid::from_float(texture(100, 80, 0.0, 0.0), 3);
        assert!(track(&tex, &tex, 1.0, 40.0, 1.0, 40.0, 3, &KltSettings::default()).is_none());
        assert!(
            track(
                &tex,
                &tex,
                50.0,
                40.0,
                250.0,
                40.0,
                3,
                &KltSettings::default()
            )
            .is_none()
        );
        assert!(
            track(
                &tex,
                &tex,
                f32::NAN,
                40.0,
                50.0,
                40.0,
                3,
                &KltSettings::default()
            )
            .is_none()
        );
    }
}
