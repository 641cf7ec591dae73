//! A rectified stereo pair of grayscale IR cameras rendering world-anchored textures.

use glam::{BVec4A, Vec3, Vec4};
use nalgebra::{Isometry3, Translation3, Vector3};
use sensor_types::{DepthImage, GrayImage, Image, PinholeCamera, StereoRig};

use crate::convert::pose_from_isometry;
use crate::error::{SettingsError, check_setting};
use crate::fast::{LANES, PacketHits, TiledRays, View, render_tiles};
use crate::raster::{RowRng, for_each_row, pixel_rays};
use crate::world::World;

/// Settings of the [`StereoCamera`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoSettings {
    /// Distance between the optical centres along the left camera's x axis, metres.
    pub baseline_m: f64,
    /// Side of the texture's coarse cells in the world, metres.
    pub texture_cell_m: f64,
    /// Ambient light fraction (0 - 1); the rest is Lambertian from `light_dir_w`.
    pub ambient: f64,
    /// Direction towards the light in the world frame (need not be unit).
    pub light_dir_w: Vector3<f64>,
    /// Standard deviation of additive image noise, gray levels.
    pub noise_sigma_gray: f64,
    /// Gray level where no surface is hit.
    pub background_gray: u8,
    /// Sub-frames averaged for motion blur (1 = none); see [`StereoCamera::render_blurred`].
    pub motion_blur_samples: usize,
    /// Farthest rendered surface, metres.
    pub max_range_m: f64,
    /// Seed of the image noise.
    pub seed: u64,
    /// Render rows in parallel on the rayon pool.
    pub parallel: bool,
}

impl Default for StereoSettings {
    fn default() -> Self {
        Self {
            baseline_m: 0.095,
            texture_cell_m: 0.1,
            ambient: 0.35,
            light_dir_w: Vector3::new(0.3, 0.2, 1.0),
            noise_sigma_gray: 2.0,
            background_gray: 20,
            motion_blur_samples: 1,
            max_range_m: 30.0,
            seed: 0,
            parallel: true,
        }
    }
}

impl StereoSettings {
    /// Checks every setting (as [`StereoCamera::new`] does).
    pub fn validate(&self) -> Result<(), SettingsError> {
        let check = |name, value: f64, ok: bool| check_setting(name, value, ok, "out of range");
        check(
            "baseline_m",
            self.baseline_m,
            self.baseline_m.is_finite() && self.baseline_m > 0.0,
        )?;
        check(
            "texture_cell_m",
            self.texture_cell_m,
            self.texture_cell_m.is_finite() && self.texture_cell_m > 1e-4,
        )?;
        check("ambient", self.ambient, (0.0..=1.0).contains(&self.ambient))?;
        check(
            "noise_sigma_gray",
            self.noise_sigma_gray,
            self.noise_sigma_gray.is_finite() && self.noise_sigma_gray >= 0.0,
        )?;
        check(
            "max_range_m",
            self.max_range_m,
            self.max_range_m.is_finite() && self.max_range_m > 0.0,
        )?;
        check(
            "light_dir_w",
            self.light_dir_w.norm(),
            self.light_dir_w.norm() > 0.0 && self.light_dir_w.iter().all(|v| v.is_finite()),
        )
    }
}

/// One rendered stereo pair with the left camera's exact depth (0 = nothing hit).
#[derive(Clone, Debug, PartialEq)]
pub struct StereoFrame {
    /// Left image.
    pub left: GrayImage,
    /// Right image.
    pub right: GrayImage,
    /// Depth along the left camera's z axis, aligned with the left image, metres.
    pub depth: DepthImage,
}

/// `v.round().clamp(0.0, 255.0) as u8` without the libm call of `round` (same value for
/// every `f32`: halves away from zero, NaN to 0), and without branches (with image noise the
/// rounding direction is random, and a branch on it mispredicts half the time).
#[inline]
pub(crate) fn round_to_u8(v: f32) -> u8 {
    // Negative values round to 0 or below and end at 0 either way; NaN stays NaN and
    // converts to 0.
    let c = v.clamp(0.0, 255.0);
    let i = c as i32;
    let frac = c - i as f32;
    (i + i32::from(frac >= 0.5)).min(255) as u8
}

/// Offset of the texture lattices, in cells: their planes lie at `(k - LATTICE_PHASE)` cells
/// (`2 - golden ratio`), so that no face at a round coordinate (a multiple of a hundredth of
/// a cell) lies on one, where the cell, and the texture, would be decided by the last bit of
/// the hit point and flicker between frames.
pub(crate) const LATTICE_PHASE: f32 = 0.381_966;

/// `2^23 + 2^22`: adding it to an `f32` of magnitude below `2^22` rounds it to an integer
/// held in the low mantissa bits of the sum. A lattice coordinate `x` (unit cells,
/// boundaries at the integers) has the cell key `bits((x - 1/2) + ROUND_MAGIC)`: the bits of
/// `round(x - 1/2)`, i.e. `floor(x)` (mod `2^22`) except exactly on a boundary, which rounds
/// to the even side; two additions and no conversion, SIMD-friendly.
const ROUND_MAGIC: f32 = 12_582_912.0;

/// murmur3's 32-bit finaliser of a spatial hash of the keys `(x, y, z)` (three odd
/// multipliers) under `salt`.
#[inline(always)]
fn cell_hash(x: u32, y: u32, z: u32, salt: u32) -> u32 {
    let mut h = x.wrapping_mul(0x8DA6_B343)
        ^ y.wrapping_mul(0xD816_3841)
        ^ z.wrapping_mul(0xCB1A_B31F)
        ^ salt;
    h ^= h >> 16;
    h = h.wrapping_mul(0x85EB_CA6B);
    h ^= h >> 13;
    h = h.wrapping_mul(0xC2B2_AE35);
    h ^ (h >> 16)
}

/// [`cell_hash`] as a uniform value in `[0, 1)`.
#[cfg(test)]
fn cell_value(x: u32, y: u32, z: u32, salt: u32) -> f32 {
    (cell_hash(x, y, z, salt) >> 8) as f32 * (1.0 / (1u32 << 24) as f32)
}

/// The albedo from the texture's Weyl number `texture_id * WEYL` (its brightness
/// `0.2 + 0.3 * frac(texture_id / phi)`, well spread for consecutive ids) and the two cell
/// values.
#[cfg(test)]
fn mix_albedo(weyl: u32, coarse: f32, fine: f32) -> f32 {
    let base = (weyl >> 8) as f32 * (0.3 / (1u32 << 24) as f32) + 0.2;
    (base + coarse * 0.45 + fine * 0.2 - 0.1).clamp(0.02, 1.0)
}

/// Salts of the coarse and the fine lattice.
const COARSE_SALT: u32 = 0x5BD1_E995;
const FINE_SALT: u32 = 0x1B87_3593;
/// `2^32 / golden ratio`.
const WEYL: u32 = 0x9E37_79B9;

/// Albedo (0 - 1) of a world point on a surface: hashed gray cells at two scales (`cell_m`
/// and `cell_m / 3`), anchored to world coordinates so features are stable as the camera
/// moves. The point is moved a quarter cell into the surface, and the lattices are offset
/// by [`LATTICE_PHASE`], so that cell boundaries never coincide with an axis-aligned face.
///
/// The reference definition; the renderer evaluates it with [`albedo_lanes`].
#[cfg(test)]
pub(crate) fn albedo(p_w: Vec3, normal: Vec3, texture_id: u32, cell_m: f32) -> f32 {
    let q = p_w - normal * (0.25 * cell_m);
    let weyl = texture_id.wrapping_mul(WEYL);
    let cell = |scale: f32, salt: u32| {
        let key = |x: f32| ((x * scale + LATTICE_PHASE - 0.5) + ROUND_MAGIC).to_bits();
        cell_value(key(q.x), key(q.y), key(q.z), weyl ^ salt)
    };
    mix_albedo(
        weyl,
        cell(1.0 / cell_m, COARSE_SALT),
        cell(3.0 / cell_m, FINE_SALT),
    )
}

/// The texture lattices' constants for a cell size (computed once per frame).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Lattice {
    inv_coarse: f32,
    inv_fine: f32,
    inset: f32,
}

impl Lattice {
    /// The lattices of coarse cells of `cell_m` metres.
    pub(crate) fn new(cell_m: f32) -> Self {
        Self {
            inv_coarse: 1.0 / cell_m,
            inv_fine: 3.0 / cell_m,
            inset: 0.25 * cell_m,
        }
    }
}

/// [`albedo`] of [`LANES`] points given by coordinate (`p_w[axis]`, lane-wise), in `f32`
/// and `u32` lanes that the compiler keeps in SIMD registers. Bit-identical to [`albedo`].
#[inline]
pub(crate) fn albedo_lanes(
    p_w: &[Vec4; 3],
    normal: &[Vec4; 3],
    texture_id: &[u32; LANES],
    lattice: &Lattice,
) -> Vec4 {
    let Lattice {
        inv_coarse,
        inv_fine,
        inset,
    } = *lattice;
    // Cell keys, [lattice][axis][lane]: the float stage in Vec4 lanes, then the bits.
    let mut keys = [[[0u32; LANES]; 3]; 2];
    for axis in 0..3 {
        let q = p_w[axis] - normal[axis] * inset;
        for (lattice, scale) in [inv_coarse, inv_fine].into_iter().enumerate() {
            let c = ((q * scale + LATTICE_PHASE - 0.5) + ROUND_MAGIC).to_array();
            for l in 0..LANES {
                keys[lattice][axis][l] = c[l].to_bits();
            }
        }
    }
    let mut weyl = [0u32; LANES];
    for l in 0..LANES {
        weyl[l] = texture_id[l].wrapping_mul(WEYL);
    }
    let value = |k: &[[u32; LANES]; 3], salt: u32| -> Vec4 {
        let mut h = [0.0f32; LANES];
        for l in 0..LANES {
            h[l] = (cell_hash(k[0][l], k[1][l], k[2][l], weyl[l] ^ salt) >> 8) as f32;
        }
        Vec4::from_array(h) * (1.0 / (1u32 << 24) as f32)
    };
    let (c, f) = (value(&keys[0], COARSE_SALT), value(&keys[1], FINE_SALT));
    let base = Vec4::new(
        (weyl[0] >> 8) as f32,
        (weyl[1] >> 8) as f32,
        (weyl[2] >> 8) as f32,
        (weyl[3] >> 8) as f32,
    ) * (0.3 / (1u32 << 24) as f32)
        + 0.2;
    (base + c * 0.45 + f * 0.2 - 0.1).clamp(Vec4::splat(0.02), Vec4::ONE)
}

/// A rectified stereo IR camera: two identical undistorted cameras, the right one
/// `baseline_m` along the left's +x.
///
/// ```
/// use nalgebra::{Point3, Vector3};
/// use sensor_types::PinholeCamera;
/// use sim_sensors::{Object, StereoCamera, StereoSettings, World, look_at};
/// let world = World::new(vec![Object::cuboid(Point3::new(3.5, 0.0, 0.0), Vector3::new(0.5, 9.0, 9.0), 0.0, 1)]).unwrap();
/// let cam = StereoCamera::new(PinholeCamera::d455_like().scaled(0.1), StereoSettings::default()).unwrap();
/// let frame = cam.render_frame(&world, &look_at(&Point3::origin(), &Point3::new(1.0, 0.0, 0.0)), 0);
/// assert!((frame.depth.get(32, 24).unwrap() - 3.0).abs() < 1e-5);
/// ```
#[derive(Clone, Debug)]
pub struct StereoCamera {
    rig: StereoRig,
    settings: StereoSettings,
    rays: TiledRays,
    frame: u64,
}

impl StereoCamera {
    /// A stereo camera; the camera's distortion is ignored (the images are rectified).
    pub fn new(camera: PinholeCamera, settings: StereoSettings) -> Result<Self, SettingsError> {
        camera.validate()?;
        settings.validate()?;
        let rectified = PinholeCamera {
            distortion: sensor_types::RadialTangential::default(),
            ..camera
        };
        Ok(Self {
            rig: StereoRig::rectified(rectified, settings.baseline_m),
            rays: TiledRays::new(pixel_rays(&rectified), rectified.width),
            settings,
            frame: 0,
        })
    }

    /// D455-like: 640 x 480, fx = fy = 386 px, 95 mm baseline.
    #[must_use]
    pub fn d455() -> Self {
        let camera = PinholeCamera::d455_like();
        let settings = StereoSettings::default();
        Self {
            rig: StereoRig::rectified(camera, settings.baseline_m),
            rays: TiledRays::new(pixel_rays(&camera), camera.width),
            settings,
            frame: 0,
        }
    }

    /// The rig (left camera, right camera, `t_l_r`).
    #[must_use]
    pub fn rig(&self) -> &StereoRig {
        &self.rig
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &StereoSettings {
        &self.settings
    }

    /// Renders the next frame (noise from the seed and an internal frame counter).
    pub fn render(&mut self, world: &World, t_w_l: &Isometry3<f64>) -> StereoFrame {
        let f = self.render_frame(world, t_w_l, self.frame);
        self.frame += 1;
        f
    }

    /// The images of the next frame, as [`Self::render`] gives them, without the depth (which
    /// a VIO does not read: the pair costs less).
    pub fn render_images(
        &mut self,
        world: &World,
        t_w_l: &Isometry3<f64>,
    ) -> (GrayImage, GrayImage) {
        let f = self.render_exposure(world, t_w_l, t_w_l, self.frame, false);
        self.frame += 1;
        (f.left, f.right)
    }

    /// Renders frame number `frame_index` at pose `t_w_l` of the left camera, without blur.
    #[must_use]
    pub fn render_frame(
        &self,
        world: &World,
        t_w_l: &Isometry3<f64>,
        frame_index: u64,
    ) -> StereoFrame {
        self.render_blurred(world, t_w_l, t_w_l, frame_index)
    }

    /// Renders a frame whose exposure moves from `t_w_l_start` to `t_w_l_end`, averaging
    /// `motion_blur_samples` sub-frames; the depth is that of sub-frame `n / 2` (the middle of
    /// the exposure for an odd `n`; for an even `n` the one just after it).
    #[must_use]
    pub fn render_blurred(
        &self,
        world: &World,
        t_w_l_start: &Isometry3<f64>,
        t_w_l_end: &Isometry3<f64>,
        frame_index: u64,
    ) -> StereoFrame {
        self.render_exposure(world, t_w_l_start, t_w_l_end, frame_index, true)
    }

    /// [`Self::render_blurred`]; the depth is left empty (0 x 0) unless `with_depth`.
    fn render_exposure(
        &self,
        world: &World,
        t_w_l_start: &Isometry3<f64>,
        t_w_l_end: &Isometry3<f64>,
        frame_index: u64,
        with_depth: bool,
    ) -> StereoFrame {
        let n = self.settings.motion_blur_samples.max(1);
        let cam = &self.rig.left;
        let (w, h) = (cam.width, cam.height);
        let mut acc_l = vec![0.0f32; w * h];
        let mut acc_r = vec![0.0f32; w * h];
        let mut depth = if with_depth {
            vec![0.0f32; w * h]
        } else {
            Vec::new()
        };
        let mid = n / 2;
        let t_l_r = Isometry3::from_parts(
            Translation3::new(self.settings.baseline_m, 0.0, 0.0),
            nalgebra::UnitQuaternion::identity(),
        );
        for k in 0..n {
            let s = if n == 1 {
                0.5
            } else {
                k as f64 / (n - 1) as f64
            };
            let t_w_l = t_w_l_start.lerp_slerp(t_w_l_end, s);
            self.shade(
                world,
                &t_w_l,
                &mut acc_l,
                (k == mid && with_depth).then_some(&mut depth[..]),
            );
            self.shade(world, &(t_w_l * t_l_r), &mut acc_r, None);
        }
        let parallel = self.settings.parallel;
        let to_u8 = |acc: Vec<f32>, stream: u64| -> GrayImage {
            let sigma = self.settings.noise_sigma_gray as f32;
            let seed = self.settings.seed;
            let stream = frame_index.wrapping_mul(2).wrapping_add(stream);
            let mut data = vec![0u8; acc.len()];
            let inv_n = 1.0 / n as f32;
            for_each_row(&mut data, w, parallel, |y, row| {
                let start = y * w;
                let Some(acc) = acc.get(start..start + row.len()) else {
                    return;
                };
                if sigma > 0.0 {
                    let mut rng = RowRng::new(seed, stream, y as u64);
                    for (px, &v) in row.iter_mut().zip(acc) {
                        *px = round_to_u8(v * inv_n + sigma * rng.normal());
                    }
                } else {
                    for (px, &v) in row.iter_mut().zip(acc) {
                        *px = round_to_u8(v * inv_n);
                    }
                }
            });
            Image::from_vec(w, h, data).unwrap_or_else(|_| Image::new(w, h, 0))
        };
        StereoFrame {
            left: to_u8(acc_l, 0),
            right: to_u8(acc_r, 1),
            depth: if with_depth {
                Image::from_vec(w, h, depth).unwrap_or_else(|_| Image::new(w, h, 0.0))
            } else {
                Image::new(0, 0, 0.0)
            },
        }
    }

    /// Adds the shaded, noise-free intensity (0 - 255) seen from `t_w_c` to `acc`, and writes
    /// the depth if asked.
    fn shade(
        &self,
        world: &World,
        t_w_c: &Isometry3<f64>,
        acc: &mut [f32],
        depth: Option<&mut [f32]>,
    ) {
        let pose = pose_from_isometry(t_w_c);
        let s = &self.settings;
        let light = Vec3::new(
            s.light_dir_w.x as f32,
            s.light_dir_w.y as f32,
            s.light_dir_w.z as f32,
        )
        .normalize_or_zero();
        let (ambient, cell, max_toi, bg) = (
            s.ambient as f32,
            s.texture_cell_m as f32,
            s.max_range_m as f32,
            f32::from(s.background_gray),
        );
        let view = View::new(world, &pose, &self.rays, max_toi);
        let lattice = Lattice::new(cell);
        // Shades a packet: (intensity, depth) lane-wise.
        let shade_packet = |hits: &PacketHits| -> (Vec4, Vec4) {
            let a = albedo_lanes(&hits.point, &hits.normal, &hits.texture, &lattice);
            let [nx, ny, nz] = hits.normal;
            let lambert = (nx * light.x + ny * light.y + nz * light.z).max(Vec4::ZERO);
            let lit = a * 255.0 * (lambert * (1.0 - ambient) + ambient);
            let m = hits.mask;
            let hit = BVec4A::new(m & 1 != 0, m & 2 != 0, m & 4 != 0, m & 8 != 0);
            (
                Vec4::select(hit, lit, Vec4::splat(bg)),
                Vec4::select(hit, hits.toi, Vec4::ZERO),
            )
        };
        let shade_run = |hits: &PacketHits, out: &mut [(f32, f32)]| {
            let (v, z) = shade_packet(hits);
            for (l, o) in out.iter_mut().enumerate().take(LANES) {
                *o = (v[l], z[l]);
            }
        };
        match depth {
            Some(depth) => {
                let mut both: Vec<(f32, f32)> = vec![(0.0, 0.0); acc.len()];
                render_tiles(
                    &view,
                    &self.rays,
                    &mut both,
                    s.parallel,
                    true,
                    |_, hits, px| shade_run(hits, px),
                );
                for ((a, d), (v, z)) in acc.iter_mut().zip(depth.iter_mut()).zip(both) {
                    *a += v;
                    *d = z;
                }
            }
            None => {
                render_tiles(&view, &self.rays, acc, s.parallel, true, |_, hits, px| {
                    let (v, _) = shade_packet(hits);
                    for (l, a) in px.iter_mut().enumerate().take(LANES) {
                        *a += v[l];
                    }
                });
            }
        }
    }
}
