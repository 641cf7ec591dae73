//! A RealSense D455-like depth camera, by ray casting through the world's BVH.

use nalgebra::Isometry3;
use sensor_types::{DepthImage, Image, PinholeCamera};

use crate::convert::pose_from_isometry;
use crate::error::{SettingsError, check_setting};
use crate::fast::{TiledRays, View, render_tiles};
use crate::raster::{RowRng, for_each_row, pixel_rays};
use crate::world::World;

/// Noise stream of the depth camera, apart from the stereo camera's (which uses `2 k` and
/// `2 k + 1` for frame `k`), so that the two sensors' noise is independent for the same seed.
const DEPTH_NOISE_STREAM: u64 = 1 << 63;

/// Settings of the [`DepthCamera`].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct DepthSettings {
    /// Nearest valid depth, metres.
    pub min_range_m: f64,
    /// Farthest valid depth, metres: farther returns (and rays that hit nothing) are `0`.
    /// Independent of any map's integration range; a longer range simulates far returns
    /// (see the crate docs).
    pub max_range_m: f64,
    /// Depth noise standard deviation at 1 m, metres; it grows with the square of the depth,
    /// `sigma(z) = noise_sigma_at_1m_m * z^2`, as for active stereo (subpixel error
    /// `sigma_d` gives `sigma_z = z^2 sigma_d / (f b)`; D455: 0.08 px / (386 px * 0.095 m)).
    pub noise_sigma_at_1m_m: f64,
    /// A pixel is invalid (0) when a 4-neighbour's true depth differs from its own by more
    /// than this fraction of its depth (depth discontinuities, like stereo matching).
    pub discontinuity_ratio: f64,
    /// Seed of the noise.
    pub seed: u64,
    /// Render rows in parallel on the rayon pool.
    pub parallel: bool,
}

impl Default for DepthSettings {
    fn default() -> Self {
        Self {
            min_range_m: 0.3,
            max_range_m: 6.0,
            noise_sigma_at_1m_m: 0.08 / (386.0 * 0.095),
            discontinuity_ratio: 0.05,
            seed: 0,
            parallel: true,
        }
    }
}

impl DepthSettings {
    /// No noise, otherwise default.
    #[must_use]
    pub fn noise_free() -> Self {
        Self {
            noise_sigma_at_1m_m: 0.0,
            ..Self::default()
        }
    }

    /// Checks every setting (as [`DepthCamera::new`] does).
    pub fn validate(&self) -> Result<(), SettingsError> {
        let check = check_setting;
        check(
            "min_range_m",
            self.min_range_m,
            self.min_range_m.is_finite() && self.min_range_m >= 0.0,
            "must be finite and >= 0",
        )?;
        check(
            "max_range_m",
            self.max_range_m,
            self.max_range_m.is_finite() && self.max_range_m > self.min_range_m,
            "must be finite and > min_range_m",
        )?;
        check(
            "noise_sigma_at_1m_m",
            self.noise_sigma_at_1m_m,
            self.noise_sigma_at_1m_m.is_finite() && self.noise_sigma_at_1m_m >= 0.0,
            "must be finite and >= 0",
        )?;
        check(
            "discontinuity_ratio",
            self.discontinuity_ratio,
            self.discontinuity_ratio > 0.0,
            "must be > 0 (use infinity to disable)",
        )
    }
}

/// A depth camera: renders depth along the optical axis (metres, `0.0` = invalid).
///
/// ```
/// use nalgebra::{Isometry3, Point3, Vector3};
/// use sensor_types::PinholeCamera;
/// use sim_sensors::{DepthCamera, DepthSettings, Object, World};
/// // A wall 3 m in front of a camera looking along world +z.
/// let world = World::new(vec![Object::cuboid(Point3::new(0.0, 0.0, 3.5), Vector3::new(10.0, 10.0, 0.5), 0.0, 0)]).unwrap();
/// let mut cam = DepthCamera::new(PinholeCamera::d455_like().scaled(0.1), DepthSettings::noise_free()).unwrap();
/// let depth = cam.render(&world, &Isometry3::identity());
/// assert!(depth.as_slice().iter().all(|&z| (z - 3.0).abs() < 1e-5));
/// ```
#[derive(Clone, Debug)]
pub struct DepthCamera {
    camera: PinholeCamera,
    settings: DepthSettings,
    rays: TiledRays,
    frame: u64,
}

impl DepthCamera {
    /// A depth camera with the given intrinsics (distortion allowed) and settings.
    pub fn new(camera: PinholeCamera, settings: DepthSettings) -> Result<Self, SettingsError> {
        camera.validate()?;
        settings.validate()?;
        Ok(Self {
            rays: TiledRays::new(pixel_rays(&camera), camera.width),
            camera,
            settings,
            frame: 0,
        })
    }

    /// The D455-like default: 640 x 480, fx = fy = 386 px, default settings.
    #[must_use]
    pub fn d455() -> Self {
        let camera = PinholeCamera::d455_like();
        let settings = DepthSettings::default();
        Self {
            rays: TiledRays::new(pixel_rays(&camera), camera.width),
            camera,
            settings,
            frame: 0,
        }
    }

    /// The intrinsics.
    #[must_use]
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &DepthSettings {
        &self.settings
    }

    /// Renders the next frame (noise drawn from the seed and an internal frame counter).
    pub fn render(&mut self, world: &World, t_w_c: &Isometry3<f64>) -> DepthImage {
        let img = self.render_frame(world, t_w_c, self.frame);
        self.frame += 1;
        img
    }

    /// Renders frame number `frame_index` (reproducible: same index, same noise).
    #[must_use]
    pub fn render_frame(
        &self,
        world: &World,
        t_w_c: &Isometry3<f64>,
        frame_index: u64,
    ) -> DepthImage {
        let truth = self.render_true_depth(world, t_w_c);
        let (w, h) = (self.camera.width, self.camera.height);
        let s = &self.settings;
        let (min_z, max_z) = (s.min_range_m as f32, s.max_range_m as f32);
        let ratio = s.discontinuity_ratio as f32;
        let sigma1 = s.noise_sigma_at_1m_m as f32;
        let mut out = vec![0.0f32; w * h];
        let t = truth.as_slice();
        for_each_row(&mut out, w, s.parallel, |y, row| {
            // Each row draws its own noise stream, one sample per pixel in order (valid or
            // not), so rows can be rendered in any order or in parallel with the same result,
            // and a pixel's noise does not depend on the range or masking of the others.
            let mut rng = RowRng::new(s.seed, frame_index | DEPTH_NOISE_STREAM, y as u64);
            let (above, rest) = t.split_at(y * w);
            let Some(here) = rest.get(..w) else { return };
            let prev = y.checked_sub(1).and_then(|_| above.get(above.len() - w..));
            let next = rest.get(w..2 * w);
            for (x, px) in row.iter_mut().enumerate() {
                let g = if sigma1 > 0.0 { rng.normal() } else { 0.0 };
                let z = here[x];
                if !(z >= min_z && z <= max_z) {
                    continue;
                }
                let jump = |o: f32| (o - z).abs() > ratio * z;
                if (x > 0 && jump(here[x - 1]))
                    || (x + 1 < w && jump(here[x + 1]))
                    || prev.is_some_and(|p| jump(p[x]))
                    || next.is_some_and(|n| jump(n[x]))
                {
                    continue;
                }
                *px = if sigma1 > 0.0 {
                    let noisy = z + sigma1 * z * z * g;
                    if noisy > 0.0 { noisy } else { 0.0 }
                } else {
                    z
                };
            }
        });
        Image::from_vec(w, h, out).unwrap_or_else(|_| Image::new(w, h, 0.0))
    }

    /// The exact depth of every pixel (no noise, no range or discontinuity masking; `0.0`
    /// where nothing is hit within `max_range_m + 1 m`): the ground truth of a frame.
    #[must_use]
    pub fn render_true_depth(&self, world: &World, t_w_c: &Isometry3<f64>) -> DepthImage {
        let (w, h) = (self.camera.width, self.camera.height);
        let pose = pose_from_isometry(t_w_c);
        let max_toi = (self.settings.max_range_m + 1.0) as f32;
        let mut out = vec![0.0f32; w * h];
        let view = View::new(world, &pose, &self.rays, max_toi);
        render_tiles(
            &view,
            &self.rays,
            &mut out,
            self.settings.parallel,
            false,
            |_, hits, px| {
                for (l, p) in px.iter_mut().enumerate() {
                    *p = if hits.is_hit(l) { hits.toi[l] } else { 0.0 };
                }
            },
        );
        Image::from_vec(w, h, out).unwrap_or_else(|_| Image::new(w, h, 0.0))
    }
}
