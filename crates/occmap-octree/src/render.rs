//! The map seen from a camera: depth images rendered by ray casting, and their agreement with
//! measured depth. This is how a map is checked against frames it has not integrated: render
//! the map from a held-out frame's pose and compare with that frame's depth image.

use nalgebra::{Isometry3, Point2};
use rayon::prelude::*;
use sensor_types::{DepthImage, Image, PinholeCamera};

use crate::map::OccupancyMap;

/// How a rendered depth image agrees with a measured one ([`compare_depth`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthAgreement {
    /// Pixels valid in both images (both `> 0` and finite).
    pub compared: usize,
    /// Pixels valid in the measured image.
    pub measured: usize,
    /// Median of `|rendered - measured|` over the compared pixels, metres.
    pub median_abs_m: f64,
    /// 90th percentile of `|rendered - measured|`, metres.
    pub p90_abs_m: f64,
    /// Median of `rendered - measured` (negative: the map's surfaces are nearer), metres.
    pub median_signed_m: f64,
}

impl DepthAgreement {
    /// The fraction of measured pixels the map renders (`compared / measured`, 0 when nothing
    /// was measured).
    #[must_use]
    pub fn coverage(&self) -> f64 {
        if self.measured == 0 {
            0.0
        } else {
            self.compared as f64 / self.measured as f64
        }
    }
}

fn valid(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// Compares `rendered` with `measured` at the pixels valid in both (images of different sizes
/// compare nothing). `None` when no pixel is valid in both.
#[must_use]
pub fn compare_depth(rendered: &DepthImage, measured: &DepthImage) -> Option<DepthAgreement> {
    if (rendered.width(), rendered.height()) != (measured.width(), measured.height()) {
        return None;
    }
    let mut measured_n = 0;
    let mut diffs: Vec<f64> = Vec::new();
    for (r, m) in rendered.as_slice().iter().zip(measured.as_slice()) {
        if valid(*m) {
            measured_n += 1;
            if valid(*r) {
                diffs.push(f64::from(*r) - f64::from(*m));
            }
        }
    }
    if diffs.is_empty() {
        return None;
    }
    let quantile = |v: &mut Vec<f64>, q: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * q).round() as usize]
    };
    let median_signed_m = quantile(&mut diffs, 0.5);
    let mut abs: Vec<f64> = diffs.iter().map(|d| d.abs()).collect();
    Some(DepthAgreement {
        compared: diffs.len(),
        measured: measured_n,
        median_abs_m: quantile(&mut abs, 0.5),
        p90_abs_m: quantile(&mut abs, 0.9),
        median_signed_m,
    })
}

impl OccupancyMap {
    /// The depth image a camera at `t_w_c` would see of the map's surfaces: at every
    /// `stride`-th pixel in x and y (the others `0.0`, as are pixels whose ray meets nothing
    /// within `max_range_m`), the depth along the optical axis of the first occupied voxel on
    /// the ray through the pixel's centre. Unknown space is transparent, as it is to a mesh of
    /// the map: a held-out view's camera may stand where no frame saw free space.
    ///
    /// The surface is placed `occupied_band_min_m` beyond where the ray enters the occupied
    /// voxel: the sensor model ([`MapSettings`](crate::MapSettings)) marks occupied the band
    /// from `band(d)` in front of a measured surface, and `band(d)` is that minimum at the
    /// ranges where the depth noise is smaller. A ray that starts in an occupied voxel renders
    /// nothing.
    #[must_use]
    pub fn render_depth(
        &self,
        camera: &PinholeCamera,
        t_w_c: &Isometry3<f64>,
        max_range_m: f64,
        stride: usize,
    ) -> DepthImage {
        let stride = stride.max(1);
        let (w, h) = (camera.width, camera.height);
        let origin = t_w_c.translation.vector.into();
        let offset = self.settings.occupied_band_min_m;
        let rows: Vec<Vec<f32>> = (0..h)
            .into_par_iter()
            .map(|y| {
                let mut row = vec![0.0f32; w];
                if y % stride != 0 {
                    return row;
                }
                for (x, out) in row.iter_mut().enumerate().step_by(stride) {
                    let Some(ray_c) = camera.unproject(&Point2::new(x as f64, y as f64)) else {
                        continue;
                    };
                    // `ray_c` has z = 1: a distance s along the unit ray is depth s / |ray_c|.
                    let norm = ray_c.norm();
                    let dir = t_w_c.rotation * (ray_c / norm);
                    if let Some(hit) = self.cast_ray(&origin, &dir, max_range_m * norm, false)
                        && hit.distance_m > 0.0
                    {
                        *out = ((hit.distance_m + offset) / norm) as f32;
                    }
                }
                row
            })
            .collect();
        Image::from_vec(w, h, rows.concat()).unwrap_or_else(|_| Image::new(w, h, 0.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::MapSettings;

    #[test]
    fn a_wall_is_rendered_where_it_was_measured() {
        // A camera at the origin looking along +z at a wall 2 m away, integrated 5 times.
        let camera = PinholeCamera::d455_like().scaled(0.125);
        let depth = DepthImage::new(camera.width, camera.height, 2.0);
        let mut map = OccupancyMap::new(MapSettings::default()).unwrap();
        for _ in 0..5 {
            map.integrate(&depth, &camera, &Isometry3::identity())
                .unwrap();
        }
        // Seen from 0.3 m to the side, 0.2 m nearer: the wall is at depth 1.8 m.
        let pose = Isometry3::translation(0.3, 0.0, 0.2);
        let rendered = map.render_depth(&camera, &pose, 5.0, 1);
        let truth = DepthImage::new(camera.width, camera.height, 1.8);
        let a = compare_depth(&rendered, &truth).unwrap();
        assert!(a.coverage() > 0.5, "{a:?}");
        // The occupied band starts within a voxel of 1.95 m; the surface is 0.05 m beyond it.
        assert!(a.median_abs_m < 0.026, "{a:?}");
        // Every other pixel with a stride of 2.
        let sparse = map.render_depth(&camera, &pose, 5.0, 2);
        for (i, (s, d)) in sparse
            .as_slice()
            .iter()
            .zip(rendered.as_slice())
            .enumerate()
        {
            let (x, y) = (i % camera.width, i / camera.width);
            let expected = if x % 2 == 0 && y % 2 == 0 { *d } else { 0.0 };
            assert_eq!(s.to_bits(), expected.to_bits());
        }
        // Beyond the range, or facing away: nothing.
        let near = map.render_depth(&camera, &pose, 1.0, 1);
        assert!(near.as_slice().iter().all(|d| *d == 0.0));
        let away = Isometry3::rotation(nalgebra::Vector3::y() * std::f64::consts::PI);
        let back = map.render_depth(&camera, &away, 5.0, 1);
        assert!(back.as_slice().iter().all(|d| *d == 0.0));
    }

    #[test]
    fn agreement_counts_only_pixels_valid_in_both() {
        let r = Image::from_vec(4, 1, vec![1.0, 0.0, 2.5, f32::NAN]).unwrap();
        let m = Image::from_vec(4, 1, vec![1.1, 1.0, 2.0, 3.0]).unwrap();
        let a = compare_depth(&r, &m).unwrap();
        assert_eq!((a.compared, a.measured), (2, 4));
        assert!((a.coverage() - 0.5).abs() < 1e-12);
        assert!((a.p90_abs_m - 0.5).abs() < 1e-6, "{a:?}");
        assert!(compare_depth(&Image::new(4, 1, 0.0), &m).is_none());
        assert!(compare_depth(&Image::new(3, 1, 1.0), &m).is_none());
    }
}
