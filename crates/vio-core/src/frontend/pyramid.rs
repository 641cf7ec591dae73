//! Float images and image pyramids for tracking.
//!
//! Pixel convention as in `sensor_types::PinholeCamera`: the centre of the top-left pixel is
//! `(0, 0)`. Level `l + 1` averages 2 x 2 blocks of level `l`, so a point `x` at level `l` is
//! at `(x + 0.5) / 2 - 0.5` at level `l + 1`.

use sensor_types::{GrayImage, Image};

/// A row-major `f32` image (a `sensor_types::Image<f32>` with the samplers tracking needs).
#[derive(Clone, Debug, PartialEq)]
pub struct FloatImage {
    image: Image<f32>,
}

impl FloatImage {
    /// Converts an 8-bit image.
    #[must_use]
    pub fn from_gray(image: &GrayImage) -> Self {
        Self {
            image: image.map(|&v| f32::from(v)),
        }
    }

    /// An image from a row-major buffer; `None` if the length is not `width * height`.
    #[must_use]
    pub fn from_vec(width: usize, height: usize, data: Vec<f32>) -> Option<Self> {
        Image::from_vec(width, height, data)
            .ok()
            .map(|image| Self { image })
    }

    /// Width in pixels.
    #[must_use]
    pub fn width(&self) -> usize {
        self.image.width()
    }

    /// Height in pixels.
    #[must_use]
    pub fn height(&self) -> usize {
        self.image.height()
    }

    /// The pixel buffer.
    #[must_use]
    pub fn as_slice(&self) -> &[f32] {
        self.image.as_slice()
    }

    /// Pixel `(x, y)`; `0.0` outside.
    #[must_use]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.image.get(x, y).copied().unwrap_or(0.0)
    }

    /// `true` if a window of half-size `half` around `(x, y)` can be sampled bilinearly.
    #[must_use]
    pub fn window_inside(&self, x: f32, y: f32, half: f32) -> bool {
        x - half >= 0.0
            && y - half >= 0.0
            && x + half < (self.width() as f32 - 1.0)
            && y + half < (self.height() as f32 - 1.0)
    }

    /// Bilinear sample at `(x, y)`; the caller checks [`Self::window_inside`] (outside, the
    /// nearest border pixel is used, so this never panics).
    #[must_use]
    pub fn bilinear(&self, x: f32, y: f32) -> f32 {
        let (w, h) = (self.width(), self.height());
        if w < 2 || h < 2 || !(x.is_finite() && y.is_finite()) {
            return self.at(0, 0);
        }
        let x = x.clamp(0.0, (w - 1) as f32 - 1e-3);
        let y = y.clamp(0.0, (h - 1) as f32 - 1e-3);
        let (x0, y0) = (x.floor(), y.floor());
        let (ax, ay) = (x - x0, y - y0);
        let i = y0 as usize * w + x0 as usize;
        let d = self.image.as_slice();
        let top = d[i] + ax * (d[i + 1] - d[i]);
        let bottom = d[i + w] + ax * (d[i + w + 1] - d[i + w]);
        top + ay * (bottom - top)
    }

    /// Samples the `(2 half + 1)^2` patch centred at `(x, y)` (row-major into `out`) by
    /// bilinear interpolation; all taps share the same weights. `false` (and `out` untouched)
    /// when the patch is not inside the image (see [`Self::window_inside`]) or `out` is too
    /// short.
    pub fn patch(&self, x: f32, y: f32, half: usize, out: &mut [f32]) -> bool {
        let side = 2 * half + 1;
        if !self.window_inside(x, y, half as f32) || out.len() < side * side {
            return false;
        }
        let (x0, y0) = (x - half as f32, y - half as f32);
        let (ix, iy) = (x0 as usize, y0 as usize);
        let (ax, ay) = (x0 - ix as f32, y0 - iy as f32);
        let (w00, w01, w10, w11) = (
            (1.0 - ax) * (1.0 - ay),
            ax * (1.0 - ay),
            (1.0 - ax) * ay,
            ax * ay,
        );
        let (w, d) = (self.width(), self.image.as_slice());
        for (r, row_out) in out.chunks_exact_mut(side).take(side).enumerate() {
            let top = &d[(iy + r) * w + ix..(iy + r) * w + ix + side + 1];
            let bottom = &d[(iy + r + 1) * w + ix..(iy + r + 1) * w + ix + side + 1];
            for (c, o) in row_out.iter_mut().enumerate() {
                *o = w00 * top[c] + w01 * top[c + 1] + w10 * bottom[c] + w11 * bottom[c + 1];
            }
        }
        true
    }

    /// Samples the `(2 half + 1)^2` patch whose offset `(u, v)` from its centre lands at
    /// `(x + a0 u + a1 v, y + a2 u + a3 v)` (row-major into `out`, bilinear, the same numbers
    /// as [`Self::bilinear`] at each of those points); returns the sum of the samples. The
    /// caller keeps the warped window inside (see [`Self::window_inside`] with the warp's
    /// reach plus one pixel); a sample outside is read at the nearest border pixel, as
    /// [`Self::bilinear`] does, and a non-finite input gives a patch of pixel `(0, 0)`. Fast for
    /// `half` up to [`super::klt::MAX_HALF`] (larger patches are sampled tap by tap).
    pub fn warped_patch(&self, x: f32, y: f32, a: [f32; 4], half: usize, out: &mut [f32]) -> f32 {
        let (w, h) = (self.width(), self.height());
        let side = 2 * half + 1;
        let inside = w >= 2
            && h >= 2
            && half <= super::klt::MAX_HALF
            && [x, y, a[0], a[1], a[2], a[3]].iter().all(|v| v.is_finite())
            && {
                let reach = half as f32 * (a[0].abs() + a[1].abs()).max(a[2].abs() + a[3].abs());
                // Half a pixel of margin against the rounding of the sample coordinates.
                self.window_inside(x, y, reach + 0.5)
            };
        if !inside {
            let mut sum = 0.0;
            for (k, o) in out.iter_mut().take(side * side).enumerate() {
                let u = ((k % side) as i32 - half as i32) as f32;
                let v = ((k / side) as i32 - half as i32) as f32;
                *o = self.bilinear(x + a[0] * u + a[1] * v, y + a[2] * u + a[3] * v);
                sum += *o;
            }
            return sum;
        }
        let d = self.image.as_slice();
        // `x + a0 u` and `y + a2 u` per column, once (the same sums, in the same order).
        let mut columns = [(0.0f32, 0.0f32); 2 * super::klt::MAX_HALF + 1];
        for (c, col) in columns.iter_mut().take(side).enumerate() {
            let u = (c as i32 - half as i32) as f32;
            *col = (x + a[0] * u, y + a[2] * u);
        }
        let mut sum = 0.0f32;
        for (r, row_out) in out.chunks_exact_mut(side).take(side).enumerate() {
            let v = (r as i32 - half as i32) as f32;
            let (bx, by) = (a[1] * v, a[3] * v);
            for (o, &(cx, cy)) in row_out.iter_mut().zip(&columns) {
                let (sx, sy) = (cx + bx, cy + by);
                // Inside the window every coordinate is above 0 and below the last pixel
                // less a margin: truncation is the floor, `bilinear`'s clamp does nothing,
                // and `i + w + 1` is in the image.
                let (x0, y0) = (sx as usize, sy as usize);
                let (ax, ay) = (sx - x0 as f32, sy - y0 as f32);
                let i = y0 * w + x0;
                let top = d[i] + ax * (d[i + 1] - d[i]);
                let bottom = d[i + w] + ax * (d[i + w + 1] - d[i + w]);
                *o = top + ay * (bottom - top);
                sum += *o;
            }
        }
        sum
    }

    /// The image at half resolution (2 x 2 block means; an odd last row/column is dropped).
    #[must_use]
    pub fn half(&self) -> Self {
        let (w, h) = (self.width() / 2, self.height() / 2);
        let (src, stride) = (self.image.as_slice(), self.width());
        let mut image = Image::new(w, h, 0.0f32);
        for (y, out) in image
            .as_mut_slice()
            .chunks_exact_mut(w.max(1))
            .take(h)
            .enumerate()
        {
            let r0 = &src[2 * y * stride..];
            let r1 = &src[(2 * y + 1) * stride..];
            for (x, o) in out.iter_mut().enumerate() {
                *o = 0.25 * (r0[2 * x] + r0[2 * x + 1] + r1[2 * x] + r1[2 * x + 1]);
            }
        }
        Self { image }
    }
}

/// An image pyramid, level 0 at full resolution.
#[derive(Clone, Debug, PartialEq)]
pub struct Pyramid {
    levels: Vec<FloatImage>,
}

impl Pyramid {
    /// Builds up to `levels` levels (fewer when the image gets smaller than 16 pixels).
    #[must_use]
    pub fn new(image: &GrayImage, levels: usize) -> Self {
        Self::from_float(FloatImage::from_gray(image), levels)
    }

    /// Builds a pyramid from a float image.
    #[must_use]
    pub fn from_float(image: FloatImage, levels: usize) -> Self {
        let mut out = vec![image];
        while out.len() < levels.max(1) {
            let Some(last) = out.last() else { break };
            if last.width() < 32 || last.height() < 32 {
                break;
            }
            let next = last.half();
            out.push(next);
        }
        Self { levels: out }
    }

    /// The levels, finest first.
    #[must_use]
    pub fn levels(&self) -> &[FloatImage] {
        &self.levels
    }

    /// Level 0.
    #[must_use]
    pub fn base(&self) -> &FloatImage {
        &self.levels[0]
    }
}

/// A level-0 coordinate at `level`.
#[must_use]
pub fn to_level(x: f32, level: usize) -> f32 {
    let s = (1u32 << level) as f32;
    (x + 0.5) / s - 0.5
}

/// A coordinate at `level` back at level 0.
#[must_use]
pub fn from_level(x: f32, level: usize) -> f32 {
    let s = (1u32 << level) as f32;
    (x + 0.5) * s - 0.5
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_is_exact_on_a_linear_ramp() {
        // I(x, y) = 2x + 3y: bilinear interpolation reproduces it exactly.
        let (w, h) = (20, 10);
        let data = (0..w * h)
            .map(|i| 2.0 * (i % w) as f32 + 3.0 * (i / w) as f32)
            .collect();
        let img = FloatImage::from_vec(w, h, data).unwrap();
        for &(x, y) in &[(3.25f32, 4.5f32), (0.0, 0.0), (17.9, 8.1)] {
            assert!((img.bilinear(x, y) - (2.0 * x + 3.0 * y)).abs() < 1e-4);
        }
        assert!(img.window_inside(5.0, 5.0, 3.0));
        let mut patch = [0.0f32; 49];
        assert!(img.patch(5.3, 4.6, 3, &mut patch));
        for (k, v) in patch.iter().enumerate() {
            let (u, w) = (5.3 + (k % 7) as f32 - 3.0, 4.6 + (k / 7) as f32 - 3.0);
            assert!((v - img.bilinear(u, w)).abs() < 1e-3, "{k}");
        }
        assert!(!img.patch(1.0, 4.6, 3, &mut patch));
        assert!(!img.window_inside(2.0, 5.0, 3.0));
    }

    #[test]
    fn warped_patch_is_bilinear_at_every_warped_offset() {
        // A non-linear image, so that any other interpolation would differ.
        let (w, h) = (100, 90);
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                (x * 0.7).sin() * 50.0 + (y * y * 0.005) + 100.0
            })
            .collect();
        let img = FloatImage::from_vec(w, h, data).unwrap();
        let warps = [
            [1.0f32, 0.0, 0.0, 1.0],
            [1.1, 0.2, -0.15, 0.9],
            [0.6, -0.4, 0.5, 1.7],
        ];
        // Centres well inside (fast path), at the border and outside (clamped path), and
        // non-finite; half sizes up to beyond `MAX_HALF` (tap by tap).
        let centres = [
            (50.3f32, 44.7f32),
            (6.1, 6.2),
            (98.5, 2.0),
            (-3.0, 150.0),
            (f32::NAN, 3.0),
        ];
        for half in [3usize, 5, super::super::klt::MAX_HALF + 1] {
            let side = 2 * half + 1;
            let mut patch = vec![0.0f32; side * side];
            for a in warps {
                for &(x, y) in &centres {
                    let sum = img.warped_patch(x, y, a, half, &mut patch);
                    let mut expected_sum = 0.0f32;
                    for (k, &v) in patch.iter().enumerate() {
                        let u = (k % side) as f32 - half as f32;
                        let r = (k / side) as f32 - half as f32;
                        let e = img.bilinear(x + a[0] * u + a[1] * r, y + a[2] * u + a[3] * r);
                        expected_sum += e;
                        assert_eq!(
                            v.to_bits(),
                            e.to_bits(),
                            "half {half}, warp {a:?} at {x} {y}, tap {k}"
                        );
                    }
                    assert_eq!(sum.to_bits(), expected_sum.to_bits());
                }
            }
        }
    }

    #[test]
    fn half_resolution_keeps_the_pixel_convention() {
        // A ramp in x: the level-1 value at level-1 coordinate u equals the level-0 ramp at
        // from_level(u, 1).
        let (w, h) = (64, 40);
        let data = (0..w * h).map(|i| (i % w) as f32).collect();
        let p = Pyramid::from_float(FloatImage::from_vec(w, h, data).unwrap(), 3);
        assert_eq!(p.levels().len(), 2); // 32 x 20 is too small to halve again
        let l1 = &p.levels()[1];
        for u in [3usize, 10, 20] {
            assert!((l1.at(u, 5) - from_level(u as f32, 1)).abs() < 1e-5);
        }
        assert!((to_level(from_level(7.3, 2), 2) - 7.3).abs() < 1e-5);
    }
}
