//! Pyramidal Lucas-Kanade tracking (inverse compositional, translation with a brightness
//! offset: patches are compared after removing their means), and the affine alignment of a
//! track with its anchor patch ([`Template::track_affine`]).

use nalgebra::{Matrix2, Matrix6, Vector6};

use super::pyramid::{FloatImage, Pyramid, to_level};

/// Largest supported `half_window`.
pub const MAX_HALF: usize = 15;

/// Settings of the tracker.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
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

/// A patch to track at one pyramid level: its values, gradients and inverse structure
/// tensor (the inverse-compositional Gauss-Newton reuses them at every iteration).
#[derive(Clone, Debug, PartialEq)]
pub struct Template {
    half: usize,
    values: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    mean: f32,
    /// Inverse of the structure tensor: `(i00, i01, i11)`.
    inv: (f32, f32, f32),
    /// The affine system of [`Self::track_affine`], when made by [`Self::anchor`].
    affine: Option<Box<AffineSystem>>,
}

/// The steepest-descent images (offsets scaled to [-1, 1]) and the inverse Hessian of the
/// six-parameter affine alignment of one template.
#[derive(Clone, Debug, PartialEq)]
struct AffineSystem {
    sd: Vec<[f32; 6]>,
    h_inv: Matrix6<f64>,
}

/// The result of [`Template::track_affine`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AffineResult {
    /// Position of the template's centre in the target image, pixels.
    pub x: f32,
    /// See `x`.
    pub y: f32,
    /// The linear part of the warp, template offsets to target offsets.
    pub a: Matrix2<f64>,
    /// Final mean absolute residual, gray levels (patch means removed).
    pub residual: f32,
}

/// Why [`Template::align`] gave up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum AlignFailure {
    /// The window left the image.
    Outside,
    /// The iteration diverged (non-finite).
    Diverged,
}

impl Template {
    /// The `(2 half + 1)^2` patch of `image` centred at `(x, y)` (pixel coordinates of that
    /// image); `None` near the border or when the smaller eigenvalue of the structure tensor
    /// (per pixel) is below `min_eigenvalue`.
    #[must_use]
    pub fn new(
        image: &FloatImage,
        x: f32,
        y: f32,
        half: usize,
        min_eigenvalue: f32,
    ) -> Option<Self> {
        let mut t = Self::empty(half);
        let mut scratch = Vec::new();
        t.fill(image, x, y, min_eigenvalue, &mut scratch)
            .then_some(t)
    }

    /// A template of half size `half` (clamped to `1..=MAX_HALF`) holding no patch yet.
    fn empty(half: usize) -> Self {
        Self {
            half: half.clamp(1, MAX_HALF),
            values: Vec::new(),
            gx: Vec::new(),
            gy: Vec::new(),
            mean: 0.0,
            inv: (0.0, 0.0, 0.0),
            affine: None,
        }
    }

    /// Makes this the patch of `image` at `(x, y)` (as [`Self::new`]), reusing its buffers
    /// and `scratch`; `false` (and the template unusable) where [`Self::new`] gives `None`.
    fn fill(
        &mut self,
        image: &FloatImage,
        x: f32,
        y: f32,
        min_eigenvalue: f32,
        scratch: &mut Vec<f32>,
    ) -> bool {
        let half = self.half;
        self.affine = None;
        if !(x.is_finite() && y.is_finite() && image.window_inside(x, y, half as f32 + 1.0)) {
            return false;
        }
        let side = 2 * half + 1;
        let n = side * side;
        // Gradients by central differences on a patch one pixel larger.
        let big = half + 1;
        let bside = 2 * big + 1;
        scratch.resize(bside * bside, 0.0);
        let ext = &mut scratch[..bside * bside];
        if !image.patch(x, y, big, ext) {
            return false;
        }
        for buffer in [&mut self.values, &mut self.gx, &mut self.gy] {
            buffer.resize(n, 0.0);
        }
        // Row by row, then the sums in the same order as pixel by pixel.
        for (v, ((values, gx), gy)) in self
            .values
            .chunks_exact_mut(side)
            .zip(self.gx.chunks_exact_mut(side))
            .zip(self.gy.chunks_exact_mut(side))
            .enumerate()
        {
            let row = (v + 1) * bside;
            let (up, mid, down) = (
                &ext[row - bside + 1..row - bside + 1 + side],
                &ext[row..row + side + 2],
                &ext[row + bside + 1..row + bside + 1 + side],
            );
            values.copy_from_slice(&mid[1..=side]);
            for (u, g) in gx.iter_mut().enumerate() {
                *g = 0.5 * (mid[u + 2] - mid[u]);
            }
            for ((g, &d), &a) in gy.iter_mut().zip(down).zip(up) {
                *g = 0.5 * (d - a);
            }
        }
        let (mut sxx, mut sxy, mut syy, mut mean) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
        for ((&c, &gxv), &gyv) in self.values.iter().zip(&self.gx).zip(&self.gy) {
            mean += c;
            sxx += gxv * gxv;
            sxy += gxv * gyv;
            syy += gyv * gyv;
        }
        self.mean = mean / n as f32;
        let det = sxx * syy - sxy * sxy;
        let min_eig = 0.5 * (sxx + syy - ((sxx - syy).powi(2) + 4.0 * sxy * sxy).sqrt());
        if min_eig / (n as f32) < min_eigenvalue || det <= 0.0 {
            return false;
        }
        self.inv = (syy / det, -sxy / det, sxx / det);
        true
    }

    /// As [`Self::new`], with the affine system of [`Self::track_affine`] computed once (a
    /// track's anchor is aligned with every later frame).
    #[must_use]
    pub fn anchor(
        image: &FloatImage,
        x: f32,
        y: f32,
        half: usize,
        min_eigenvalue: f32,
    ) -> Option<Self> {
        let mut t = Self::new(image, x, y, half, min_eigenvalue)?;
        t.affine = Some(Box::new(t.affine_system()?));
        Some(t)
    }

    fn affine_system(&self) -> Option<AffineSystem> {
        let half = self.half as i32;
        let side = 2 * self.half + 1;
        let scale = 1.0 / half.max(1) as f32;
        let mut h = Matrix6::<f64>::zeros();
        let mut sd = Vec::with_capacity(self.values.len());
        for k in 0..self.values.len() {
            let u = ((k % side) as i32 - half) as f32 * scale;
            let v = ((k / side) as i32 - half) as f32 * scale;
            let (gx, gy) = (self.gx[k], self.gy[k]);
            let j = [gx * u, gx * v, gy * u, gy * v, gx, gy];
            let jd = Vector6::from_fn(|i, _| f64::from(j[i]));
            h += jd * jd.transpose();
            sd.push(j);
        }
        Some(AffineSystem {
            sd,
            h_inv: h.try_inverse()?,
        })
    }

    /// Aligns the template with `target` starting at `(cx, cy)` (that image's pixels);
    /// returns the position and the final mean absolute residual (gray levels, patch means
    /// removed).
    fn align(
        &self,
        target: &FloatImage,
        mut cx: f32,
        mut cy: f32,
        s: &KltSettings,
        patch: &mut Vec<f32>,
    ) -> Result<(f32, f32, f32), AlignFailure> {
        let n = self.values.len();
        patch.resize(n, 0.0);
        let (i00, i01, i11) = self.inv;
        let mut residual = f32::INFINITY;
        for _ in 0..s.max_iterations {
            if !target.window_inside(cx, cy, self.half as f32)
                || !target.patch(cx, cy, self.half, &mut patch[..n])
            {
                return Err(AlignFailure::Outside);
            }
            let mean_i = patch[..n].iter().sum::<f32>() / n as f32;
            let (mut bx, mut by, mut abs_sum) = (0.0f32, 0.0f32, 0.0f32);
            for (((&p, &v), &gx), &gy) in patch[..n]
                .iter()
                .zip(&self.values)
                .zip(&self.gx)
                .zip(&self.gy)
            {
                let e = (p - mean_i) - (v - self.mean);
                bx += gx * e;
                by += gy * e;
                abs_sum += e.abs();
            }
            residual = abs_sum / n as f32;
            let (sx, sy) = (i00 * bx + i01 * by, i01 * bx + i11 * by);
            cx -= sx;
            cy -= sy;
            if !(cx.is_finite() && cy.is_finite()) {
                return Err(AlignFailure::Diverged);
            }
            if sx * sx + sy * sy < s.min_step_px * s.min_step_px {
                break;
            }
        }
        Ok((cx, cy, residual))
    }

    /// Aligns the template with `target` under an affine warp (the template's offset `u`
    /// lands at `(x, y) + a u`), from the guess `(gx, gy)` and `a`: inverse compositional
    /// Gauss-Newton on the six parameters, patch means removed. An affine warp models how a
    /// patch of a slanted surface shears and scales as the camera moves, which a shift alone
    /// cannot follow without a bias. `None` when the window leaves the image, the template's
    /// affine system is singular, or the iteration diverges.
    #[must_use]
    pub fn track_affine(
        &self,
        target: &FloatImage,
        gx: f32,
        gy: f32,
        a: &Matrix2<f64>,
        s: &KltSettings,
    ) -> Option<AffineResult> {
        let computed;
        let sys = match &self.affine {
            Some(sys) => sys.as_ref(),
            None => {
                computed = self.affine_system()?;
                &computed
            }
        };
        let half = self.half as i32;
        let side = 2 * self.half + 1;
        let n = side * side;
        let scale = 1.0 / f64::from(half.max(1));
        let (mut cx, mut cy) = (f64::from(gx), f64::from(gy));
        let mut a = *a;
        let mut residual = f32::INFINITY;
        let mut patch = vec![0.0f32; n];
        for _ in 0..s.max_iterations {
            if !(cx.is_finite() && cy.is_finite() && a.iter().all(|v| v.is_finite())) {
                return None;
            }
            // The warped window must stay inside the image.
            let reach = f64::from(half) * (a.row(0).abs().sum().max(a.row(1).abs().sum()));
            if !target.window_inside(cx as f32, cy as f32, reach as f32 + 1.0) {
                return None;
            }
            let (fx, fy) = (cx as f32, cy as f32);
            let (a00, a01, a10, a11) = (
                a[(0, 0)] as f32,
                a[(0, 1)] as f32,
                a[(1, 0)] as f32,
                a[(1, 1)] as f32,
            );
            let sum = target.warped_patch(fx, fy, [a00, a01, a10, a11], self.half, &mut patch[..n]);
            let mean_i = sum / n as f32;
            let mut b = [0.0f32; 6];
            let mut abs_sum = 0.0f32;
            for ((&p, &v), j) in patch[..n].iter().zip(&self.values).zip(&sys.sd) {
                let e = (p - mean_i) - (v - self.mean);
                for (bi, ji) in b.iter_mut().zip(j) {
                    *bi += ji * e;
                }
                abs_sum += e.abs();
            }
            residual = abs_sum / n as f32;
            let d = sys.h_inv * Vector6::from_fn(|i, _| f64::from(b[i]));
            // Compose with the inverse of the increment (offsets were scaled by `scale`).
            let dm = Matrix2::new(d[0], d[1], d[2], d[3]) * scale;
            let inv = (Matrix2::identity() + dm).try_inverse()?;
            a *= inv;
            let dt = a * nalgebra::Vector2::new(d[4], d[5]);
            cx -= dt.x;
            cy -= dt.y;
            if dt.norm_squared() < f64::from(s.min_step_px * s.min_step_px) && dm.norm() < 1e-3 {
                break;
            }
        }
        (cx.is_finite() && cy.is_finite()).then_some(AffineResult {
            x: cx as f32,
            y: cy as f32,
            a,
            residual,
        })
    }

    /// Tracks this (level-0) template into the level-0 image `target` from the guess
    /// `(gx, gy)`, without a pyramid (the guess must be within about a pixel). Returns the
    /// result whatever its residual (the caller decides); `None` when the window leaves the
    /// image or the iteration diverges.
    #[must_use]
    pub fn track(
        &self,
        target: &FloatImage,
        gx: f32,
        gy: f32,
        s: &KltSettings,
    ) -> Option<KltResult> {
        if !(gx.is_finite() && gy.is_finite()) {
            return None;
        }
        self.align(target, gx, gy, s, &mut Vec::new())
            .ok()
            .map(|(x, y, residual)| KltResult { x, y, residual })
    }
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
    // The current estimate as an offset from the reference point, in level-0 pixels.
    let (mut dx, mut dy) = (gx - x, gy - y);
    let mut residual = f32::INFINITY;
    // One template and one set of buffers for all levels.
    let mut template = Template::empty(s.half_window);
    let (mut ext, mut patch) = (Vec::new(), Vec::new());
    for level in (0..n_levels).rev() {
        let r_img = &reference.levels()[level];
        let t_img = &target.levels()[level];
        let scale = (1u32 << level) as f32;
        let (rx, ry) = (to_level(x, level), to_level(y, level));
        if !template.fill(r_img, rx, ry, s.min_eigenvalue, &mut ext) {
            if level == 0 {
                return None;
            }
            continue;
        }
        match template.align(t_img, rx + dx / scale, ry + dy / scale, s, &mut patch) {
            Ok((cx, cy, r)) => {
                dx = (cx - rx) * scale;
                dy = (cy - ry) * scale;
                residual = r;
            }
            // Too close to the border at this coarse level: go on at the finer ones.
            Err(AlignFailure::Outside) if level > 0 => {}
            Err(_) => return None,
        }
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

    /// A smooth, non-periodic, multi-scale texture of Gaussian blobs (2 - 20 px) sampled at `(x - sx, y - sy)`: the
    /// same scene shifted by `(sx, sy)` pixels.
    fn texture(w: usize, h: usize, sx: f32, sy: f32) -> FloatImage {
        texture_mapped(w, h, |x, y| (x - sx, y - sy))
    }

    /// The texture of [`texture`] sampled at `map(x, y)` for pixel `(x, y)`.
    fn texture_mapped(w: usize, h: usize, map: impl Fn(f32, f32) -> (f32, f32)) -> FloatImage {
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
            .map(|i| {
                let (x, y) = map((i % w) as f32, (i / w) as f32);
                f(x, y)
            })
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
    fn affine_alignment_recovers_a_known_warp() {
        // Target pixel p shows the reference at c0 + a^-1 (p - c1).
        let a = Matrix2::new(1.08, 0.12, -0.05, 0.93);
        let a_inv = a.try_inverse().unwrap();
        let (c0, c1) = ((100.0f64, 80.0f64), (101.3f64, 79.4f64));
        let reference = texture(200, 160, 0.0, 0.0);
        let target = texture_mapped(200, 160, |x, y| {
            let q = a_inv * nalgebra::Vector2::new(f64::from(x) - c1.0, f64::from(y) - c1.1);
            ((c0.0 + q.x) as f32, (c0.1 + q.y) as f32)
        });
        let s = KltSettings::default();
        let t = Template::new(&reference, c0.0 as f32, c0.1 as f32, 7, s.min_eigenvalue).unwrap();
        let r = t
            .track_affine(&target, 101.7, 79.0, &Matrix2::identity(), &s)
            .unwrap();
        assert!(
            (f64::from(r.x) - c1.0).abs() < 0.03 && (f64::from(r.y) - c1.1).abs() < 0.03,
            "{r:?}"
        );
        assert!((r.a - a).abs().max() < 0.01, "{:?} vs {a:?}", r.a);
        // A shift alone is biased by the same warp, or fails.
        let shift = t.track(&target, 101.7, 79.0, &s);
        assert!(shift.is_none_or(|r| {
            r.residual
                > 2.0
                    * t.track_affine(&target, 101.7, 79.0, &Matrix2::identity(), &s)
                        .unwrap()
                        .residual
        }));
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
