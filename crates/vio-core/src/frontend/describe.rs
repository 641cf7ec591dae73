//! Binary descriptors of corners for place recognition: 256-bit steered BRIEF after ORB
//! (Rublee et al., "ORB: an efficient alternative to SIFT or SURF", ICCV 2011): the corner's
//! orientation from the intensity centroid of a disc around it, then 256 comparisons of
//! smoothed intensities at point pairs of a fixed pattern turned by that orientation. Two
//! views of one point differ in few bits whatever the camera's roll; different points in about
//! half of them.
//!
//! ```
//! use vio_core::frontend::describe::{Describer, DescriptorSettings};
//! use vio_core::frontend::pyramid::FloatImage;
//!
//! // A smooth texture: every corner region differs from the others.
//! let (w, h) = (96, 96);
//! let data: Vec<f32> = (0..w * h)
//!     .map(|i| {
//!         let (x, y) = ((i % w) as f32, (i / w) as f32);
//!         128.0 + 60.0 * (x * 0.31).sin() * (y * 0.17).cos() + 40.0 * (x * 0.07 + y * 0.23).sin()
//!     })
//!     .collect();
//! let image = FloatImage::from_vec(w, h, data).unwrap();
//! let describer = Describer::new(&image, DescriptorSettings::default());
//! let a = describer.describe(40.0, 40.0).unwrap();
//! assert_eq!(a.distance(&a), 0);
//! let b = describer.describe(60.0, 50.0).unwrap();
//! assert!(a.distance(&b) > 40);
//! // Too near the border for the pattern: none.
//! assert!(describer.describe(3.0, 40.0).is_none());
//! ```

use std::sync::OnceLock;

use crate::frontend::pyramid::FloatImage;

/// Bits of a [`Descriptor`].
pub const DESCRIPTOR_BITS: usize = 256;

/// A 256-bit binary descriptor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Descriptor(pub [u64; DESCRIPTOR_BITS / 64]);

impl Descriptor {
    /// The Hamming distance: the number of bits that differ (0-256).
    #[must_use]
    pub fn distance(&self, other: &Self) -> u32 {
        self.0
            .iter()
            .zip(&other.0)
            .map(|(a, b)| (a ^ b).count_ones())
            .sum()
    }
}

/// Settings of [`Describer`]. `Default`: ORB's (a 31-pixel patch, 5 x 5 smoothing).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct DescriptorSettings {
    /// Radius of the disc the orientation is measured on and of the pattern, pixels.
    pub radius_px: usize,
    /// Half side of the box each compared intensity is averaged over, pixels (2: 5 x 5).
    pub smoothing_half_px: usize,
}

impl Default for DescriptorSettings {
    fn default() -> Self {
        Self {
            radius_px: 15,
            smoothing_half_px: 2,
        }
    }
}

/// Describes corners of one image: its integral image, built once, gives every smoothed
/// intensity in four reads.
#[derive(Clone, Debug)]
pub struct Describer<'a> {
    image: &'a FloatImage,
    /// `(width + 1) x (height + 1)` prefix sums.
    integral: Vec<f64>,
    settings: DescriptorSettings,
}

impl<'a> Describer<'a> {
    /// A describer of `image`.
    #[must_use]
    pub fn new(image: &'a FloatImage, settings: DescriptorSettings) -> Self {
        let (w, h) = (image.width(), image.height());
        let mut integral = vec![0.0; (w + 1) * (h + 1)];
        // Row by row on the raw buffers (the same sums in the same order as pixel by pixel).
        for (y, pixels) in image.as_slice().chunks_exact(w.max(1)).take(h).enumerate() {
            let (above, below) = integral.split_at_mut((y + 1) * (w + 1));
            let above = &above[y * (w + 1)..];
            let below = &mut below[..w + 1];
            let mut row = 0.0;
            for x in 0..w {
                row += f64::from(pixels[x]);
                below[x + 1] = above[x + 1] + row;
            }
        }
        Self {
            image,
            integral,
            settings,
        }
    }

    /// The intensity sum of the box of half side `half` around pixel `(x, y)` (inside): the
    /// descriptor compares boxes of one size, so their sums order as their means.
    fn box_sum(&self, x: usize, y: usize, half: usize) -> f64 {
        let w1 = self.image.width() + 1;
        let (x0, y0, x1, y1) = (x - half, y - half, x + half + 1, y + half + 1);
        self.integral[y1 * w1 + x1] - self.integral[y0 * w1 + x1] - self.integral[y1 * w1 + x0]
            + self.integral[y0 * w1 + x0]
    }

    /// The mean intensity of the box of half side `half` around pixel `(x, y)` (inside).
    #[cfg(test)]
    fn box_mean(&self, x: usize, y: usize, half: usize) -> f64 {
        self.box_sum(x, y, half) / ((2 * half + 1) * (2 * half + 1)) as f64
    }

    /// The corner's orientation (rad): the direction of the intensity centroid of the disc
    /// of `radius_px` around the pixel `(x, y)`.
    fn orientation(&self, x: usize, y: usize) -> f64 {
        let r = self.settings.radius_px as i64;
        let (w, pixels) = (self.image.width(), self.image.as_slice());
        let (mut m10, mut m01) = (0.0, 0.0);
        for dy in -r..=r {
            // The disc's half width on this row: the largest `dx` with `dx² + dy² <= r²`.
            let mut u = 0;
            while (u + 1) * (u + 1) + dy * dy <= r * r {
                u += 1;
            }
            // Inside: `describe` keeps the disc and its margin within the image.
            let start = (y as i64 + dy) as usize * w + x - u as usize;
            let Some(row) = pixels.get(start..=start + 2 * u as usize) else {
                continue;
            };
            for (k, &v) in row.iter().enumerate() {
                let (dx, v) = (k as i64 - u, f64::from(v));
                m10 += dx as f64 * v;
                m01 += dy as f64 * v;
            }
        }
        m01.atan2(m10)
    }

    /// The descriptor of the corner at pixel `(x, y)` (rounded to the nearest pixel); `None`
    /// when the turned pattern and its boxes would leave the image.
    #[must_use]
    pub fn describe(&self, x: f32, y: f32) -> Option<Descriptor> {
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
        let (r, half) = (self.settings.radius_px, self.settings.smoothing_half_px);
        // The pattern lies within `radius_px`; each box adds `half`, rounding one pixel.
        let margin = (r + half + 1) as f32;
        let (w, h) = (self.image.width() as f32, self.image.height() as f32);
        if x < margin || y < margin || x >= w - margin || y >= h - margin {
            return None;
        }
        let (cx, cy) = (x.round() as usize, y.round() as usize);
        let (sin, cos) = self.orientation(cx, cy).sin_cos();
        let scale = r as f64 / PATTERN_RADIUS;
        let at = |(px, py): (f64, f64)| -> f64 {
            let (px, py) = (px * scale, py * scale);
            // The nearest pixel: the turned point lies inside the image (the margin above),
            // so adding one half and truncating rounds it (without a call to `round`).
            let u = (cx as f64 + cos * px - sin * py + 0.5) as usize;
            let v = (cy as f64 + sin * px + cos * py + 0.5) as usize;
            self.box_sum(u, v, half)
        };
        let mut bits = [0u64; DESCRIPTOR_BITS / 64];
        for (i, (a, b)) in pattern().iter().enumerate() {
            if at(*a) < at(*b) {
                bits[i / 64] |= 1 << (i % 64);
            }
        }
        Some(Descriptor(bits))
    }
}

/// The radius the pattern is drawn within (scaled to `radius_px` when used), pixels.
const PATTERN_RADIUS: f64 = 13.0;

type Pair = ((f64, f64), (f64, f64));

/// The next value of a SplitMix64 stream (Steele et al., OOPSLA 2014): a fixed, portable
/// sequence for the patterns and keys that must be the same in every build.
pub(crate) fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The 256 point pairs: each point drawn from an isotropic normal of standard deviation
/// `PATTERN_RADIUS / 2.5` and redrawn until it lies within `PATTERN_RADIUS` (BRIEF's
/// "G II" sampling), from a fixed SplitMix64 stream, so every build compares the same pairs.
fn pattern() -> &'static [Pair; DESCRIPTOR_BITS] {
    static PATTERN: OnceLock<[Pair; DESCRIPTOR_BITS]> = OnceLock::new();
    PATTERN.get_or_init(|| {
        let mut state = 0x0B5E_55ED_u64;
        let mut uniform =
            move || ((splitmix64(&mut state) >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
        let sigma = PATTERN_RADIUS / 2.5;
        let mut point = move || loop {
            // Box-Muller.
            let (u1, u2) = (uniform(), uniform());
            let m = sigma * (-2.0 * u1.ln()).sqrt();
            let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
            let p = (m * c, m * s);
            if p.0.hypot(p.1) <= PATTERN_RADIUS {
                return p;
            }
        };
        std::array::from_fn(|_| (point(), point()))
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    /// A smooth random texture: a sum of seeded Gaussian blobs.
    fn texture(w: usize, h: usize, seed: u64) -> FloatImage {
        let mut state = seed;
        let mut next = move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (state >> 11) as f32 / (1u64 << 53) as f32
        };
        let blobs: Vec<(f32, f32, f32, f32)> = (0..400)
            .map(|_| {
                (
                    next() * w as f32,
                    next() * h as f32,
                    1.5 + 4.0 * next(),
                    next() * 2.0 - 1.0,
                )
            })
            .collect();
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let v: f32 = blobs
                    .iter()
                    .map(|(bx, by, s, a)| {
                        a * (-((x - bx).powi(2) + (y - by).powi(2)) / (2.0 * s * s)).exp()
                    })
                    .sum();
                128.0 + 60.0 * v
            })
            .collect();
        FloatImage::from_vec(w, h, data).unwrap()
    }

    /// `image` turned by `angle` about its centre (bilinear).
    fn rotated(image: &FloatImage, angle: f32) -> FloatImage {
        let (w, h) = (image.width(), image.height());
        let (c, s) = (angle.cos(), angle.sin());
        let (ox, oy) = (w as f32 / 2.0, h as f32 / 2.0);
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32 - ox, (i / w) as f32 - oy);
                // The source of the turned image's pixel: turned back.
                let (sx, sy) = (c * x + s * y + ox, -s * x + c * y + oy);
                image.bilinear(sx, sy)
            })
            .collect();
        FloatImage::from_vec(w, h, data).unwrap()
    }

    #[test]
    fn a_point_keeps_its_descriptor_under_roll_and_differs_from_the_others() {
        let (w, h) = (200, 200);
        let image = texture(w, h, 3);
        let base = Describer::new(&image, DescriptorSettings::default());
        let points: Vec<(f32, f32)> = (0..49)
            .map(|k| (70.0 + 10.0 * (k % 7) as f32, 70.0 + 10.0 * (k / 7) as f32))
            .collect();
        let originals: Vec<Descriptor> = points
            .iter()
            .map(|&(x, y)| base.describe(x, y).unwrap())
            .collect();
        for angle in [0.3f32, 1.2, 2.5, -1.9] {
            let turned = rotated(&image, angle);
            let other = Describer::new(&turned, DescriptorSettings::default());
            let (c, s) = (angle.cos(), angle.sin());
            let (mut same, mut matched) = (Vec::new(), 0);
            for (k, &(x, y)) in points.iter().enumerate() {
                let (dx, dy) = (x - 100.0, y - 100.0);
                let (tx, ty) = (c * dx - s * dy + 100.0, s * dx + c * dy + 100.0);
                let d = other.describe(tx, ty).unwrap();
                same.push(d.distance(&originals[k]));
                // The nearest of all the originals is its own.
                let nearest = (0..originals.len())
                    .min_by_key(|&j| d.distance(&originals[j]))
                    .unwrap();
                matched += usize::from(nearest == k);
            }
            same.sort_unstable();
            let median = same[same.len() / 2];
            assert!(
                median < 40,
                "angle {angle}: median {median} bits of 256, {same:?}"
            );
            assert!(matched >= 45, "angle {angle}: {matched} of 49 matched");
        }
        // Different points: about half the bits.
        let mut apart: Vec<u32> = Vec::new();
        for i in 0..originals.len() {
            for j in i + 1..originals.len() {
                apart.push(originals[i].distance(&originals[j]));
            }
        }
        apart.sort_unstable();
        let median = apart[apart.len() / 2];
        assert!((90..=166).contains(&median), "median {median}");
    }

    #[test]
    fn the_integral_image_gives_the_box_means_of_a_direct_sum() {
        let image = texture(40, 30, 9);
        let d = Describer::new(&image, DescriptorSettings::default());
        for (x, y, half) in [(5, 5, 2), (20, 14, 3), (37, 27, 2), (2, 2, 2)] {
            let mut sum = 0.0;
            for v in y - half..=y + half {
                for u in x - half..=x + half {
                    sum += f64::from(image.at(u, v));
                }
            }
            let direct = sum / ((2 * half + 1) * (2 * half + 1)) as f64;
            assert!((d.box_mean(x, y, half) - direct).abs() < 1e-9);
        }
        // Non-finite or outside: none.
        assert!(d.describe(f32::NAN, 10.0).is_none());
        assert!(d.describe(20.0, 29.0).is_none());
    }
}
