//! Horizontal slices of the occupancy and of the field, side by side, as in the paper's Fig. 3.

use std::path::Path;

use nalgebra::Point3;
use occmap_octree::{BLOCK_EDGE, Occupancy, OccupancySource};

use crate::error::TesdfError;
use crate::field::Tesdf;

/// Largest slice panel edge, pixels.
const MAX_PANEL_PIXELS: usize = 8192;
/// Pixels of white between the two panels.
const GAP_PIXELS: usize = 4;

/// The horizontal slice to draw: the square `[min_xy, max_xy]` at height `z_m`, sampled every
/// `pixel_m` metres (pixel centres). Image rows go from `max y` (top) to `min y` (bottom), so
/// the picture is a top view with x to the right and y up.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SliceSpec {
    /// Height of the slice, metres.
    pub z_m: f64,
    /// Lower corner `(x, y)`, metres.
    pub min_xy_m: [f64; 2],
    /// Upper corner `(x, y)`, metres.
    pub max_xy_m: [f64; 2],
    /// Pixel edge, metres.
    pub pixel_m: f64,
}

impl SliceSpec {
    /// The slice at `z_m` over the horizontal bounds of every observed block of `source`, one
    /// pixel per voxel; `None` when nothing is observed.
    pub fn around_observed(source: &impl OccupancySource, z_m: f64) -> Option<Self> {
        let mut blocks = Vec::new();
        source.observed_blocks(&mut blocks);
        let s = source.voxel_size_m();
        let edge = (BLOCK_EDGE as f64) * s;
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for b in &blocks {
            for k in 0..2 {
                lo[k] = lo[k].min(f64::from(b[k]) * edge);
                hi[k] = hi[k].max(f64::from(b[k] + 1) * edge);
            }
        }
        (lo[0] < hi[0]).then_some(Self {
            z_m,
            min_xy_m: lo,
            max_xy_m: hi,
            pixel_m: s,
        })
    }

    /// Panel size in pixels `(width, height)`, checked.
    fn panel_size(&self) -> Result<(usize, usize), TesdfError> {
        let bad = |why: &str| Err(TesdfError::InvalidSlice(why.to_owned()));
        if !(self.pixel_m.is_finite() && self.pixel_m > 0.0) {
            return bad("pixel size must be positive and finite");
        }
        if !self.z_m.is_finite() {
            return bad("height must be finite");
        }
        let mut size = [0usize; 2];
        for (k, size) in size.iter_mut().enumerate() {
            let extent = (self.max_xy_m[k] - self.min_xy_m[k]) / self.pixel_m;
            if !(extent.is_finite() && extent >= 1.0) {
                return bad("extent must be at least one pixel");
            }
            if extent.round() > MAX_PANEL_PIXELS as f64 {
                return bad("extent over 8192 pixels");
            }
            *size = extent.round() as usize;
        }
        Ok((size[0], size[1]))
    }
}

/// An 8-bit RGB picture, rows top to bottom.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `3 * width * height` bytes, `r g b` per pixel.
    pub rgb: Vec<u8>,
}

impl RgbImage {
    /// The colour of pixel `(x, y)`, or `None` outside.
    pub fn pixel(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = 3 * (x + self.width * y);
        Some([self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]])
    }

    /// Writes the picture as a PNG file.
    pub fn write_png(&self, path: impl AsRef<Path>) -> Result<(), TesdfError> {
        let path = path.as_ref();
        sensor_types::png_io::write_png_rgb8(path, self.width, self.height, &self.rgb).map_err(
            |e| TesdfError::Io {
                path: path.to_path_buf(),
                message: format!("writing: {e}"),
            },
        )
    }
}

/// Colour of a voxel class in the occupancy panel (Fig. 3 left): free blue, occupied red,
/// unknown white.
pub fn occupancy_colour(state: Occupancy) -> [u8; 3] {
    match state {
        Occupancy::Free => [70, 130, 220],
        Occupancy::Occupied => [210, 50, 40],
        Occupancy::Unknown => [255, 255, 255],
    }
}

/// Colour of a field value in the field panel (Fig. 3 right): white at zero, deepening to blue
/// at `+h_b` and to red at `-h_b`.
pub fn field_colour(h_m: f64, truncation_m: f64) -> [u8; 3] {
    let t = (h_m / truncation_m).clamp(-1.0, 1.0);
    let t = if t.is_nan() { -1.0 } else { t };
    let mix = |from: f64, to: f64, a: f64| (from + (to - from) * a).round() as u8;
    if t >= 0.0 {
        [
            mix(255.0, 20.0, t),
            mix(255.0, 70.0, t),
            mix(255.0, 180.0, t),
        ]
    } else {
        let a = -t;
        [
            mix(255.0, 180.0, a),
            mix(255.0, 20.0, a),
            mix(255.0, 20.0, a),
        ]
    }
}

/// The occupancy slice (left) and the field slice (right) side by side.
///
/// The occupancy panel reads `source` voxel by voxel; pass the source the field was updated
/// from, or the two panels will disagree.
pub fn render_slice(
    field: &Tesdf,
    source: &impl OccupancySource,
    spec: &SliceSpec,
) -> Result<RgbImage, TesdfError> {
    let (w, h) = spec.panel_size()?;
    let width = 2 * w + GAP_PIXELS;
    let mut rgb = vec![255u8; 3 * width * h];
    let s = source.voxel_size_m();
    if !(s.is_finite() && s > 0.0) {
        return Err(TesdfError::InvalidVoxelSize(s));
    }
    let vz = (spec.z_m / s).floor() as i32;
    let mut cursor = field.cursor();
    for row in 0..h {
        let y = spec.max_xy_m[1] - (row as f64 + 0.5) * spec.pixel_m;
        for col in 0..w {
            let x = spec.min_xy_m[0] + (col as f64 + 0.5) * spec.pixel_m;
            let voxel = [(x / s).floor() as i32, (y / s).floor() as i32, vz];
            let occ = occupancy_colour(source.voxel_occupancy(voxel));
            let value = cursor.sample(&Point3::new(x, y, spec.z_m)).h_m;
            let tes = field_colour(value, field.truncation_m());
            let left = 3 * (col + width * row);
            let right = 3 * (w + GAP_PIXELS + col + width * row);
            rgb[left..left + 3].copy_from_slice(&occ);
            rgb[right..right + 3].copy_from_slice(&tes);
        }
    }
    Ok(RgbImage {
        width,
        height: h,
        rgb,
    })
}

/// [`render_slice`] written to a PNG file.
pub fn write_slice_png(
    field: &Tesdf,
    source: &impl OccupancySource,
    spec: &SliceSpec,
    path: impl AsRef<Path>,
) -> Result<(), TesdfError> {
    render_slice(field, source, spec)?.write_png(path)
}
