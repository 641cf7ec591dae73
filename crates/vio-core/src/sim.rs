//! Simulated input for the estimator from `sim-sensors` geometry (cargo feature `sim`, on by
//! default): landmarks sampled on the surfaces of a [`World`], a simulated feature tracker that
//! reports the visible ones as true stereo projections with pixel noise and outliers, IMU
//! runs with their true biases, collision-free flights in the built-in worlds, and a flight
//! runner that feeds an [`Estimator`] at the pipeline's rates and scores it against the truth.
//!
//! ```
//! use vio_core::sim::{FlightSettings, WorldFlight, run_flight};
//! let flight = WorldFlight::depot();
//! let report = run_flight(&flight, &FlightSettings { duration_s: 4.0, ..FlightSettings::default() })?;
//! assert!(report.ate_m < 0.05, "{report:?}");
//! # Ok::<(), vio_core::VioError>(())
//! ```

pub mod loops;

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sensor_types::{ImuSample, StampedPose, StereoRig, Timestamp};
pub use sim_sensors::{ImuSettings, LissajousTrajectory, Trajectory, TrueState, World};
use sim_sensors::{ImuSimulator, ShapeKind};

use crate::error::VioError;
use crate::estimator::{Estimator, EstimatorStatus, StereoObservation};
use crate::eval::{Alignment, ate, rpe};
use crate::lie::yaw_of;
use crate::settings::EstimatorSettings;
use crate::state::NavState;

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    sim_sensors::standard_normal(rng)
}

/// One surface patch of an object, in the object frame.
#[derive(Clone, Copy, Debug)]
enum Patch {
    /// A rectangle `origin + u * a + v * b`, `u, v` in `[0, 1]`.
    Rect {
        origin: Point3<f64>,
        a: Vector3<f64>,
        b: Vector3<f64>,
    },
    /// The side of a z-cylinder.
    Side { radius: f64, half_height: f64 },
    /// A disc at height `z`.
    Disc { radius: f64, z: f64 },
    /// A sphere centred at `(0, 0, z)`.
    Ball { radius: f64, z: f64 },
    /// A triangle.
    Tri([Point3<f64>; 3]),
}

impl Patch {
    fn area(&self) -> f64 {
        use std::f64::consts::PI;
        match *self {
            Self::Rect { a, b, .. } => a.cross(&b).norm(),
            Self::Side {
                radius,
                half_height,
            } => 2.0 * PI * radius * 2.0 * half_height,
            Self::Disc { radius, .. } => PI * radius * radius,
            Self::Ball { radius, .. } => 4.0 * PI * radius * radius,
            Self::Tri([p, q, r]) => 0.5 * (q - p).cross(&(r - p)).norm(),
        }
    }

    fn sample(&self, rng: &mut ChaCha8Rng) -> Point3<f64> {
        let u: f64 = rng.random();
        let v: f64 = rng.random();
        let tau = std::f64::consts::TAU;
        match *self {
            Self::Rect { origin, a, b } => origin + a * u + b * v,
            Self::Side {
                radius,
                half_height,
            } => {
                let t = u * tau;
                Point3::new(
                    radius * t.cos(),
                    radius * t.sin(),
                    (2.0 * v - 1.0) * half_height,
                )
            }
            Self::Disc { radius, z } => {
                let (r, t) = (radius * u.sqrt(), v * tau);
                Point3::new(r * t.cos(), r * t.sin(), z)
            }
            Self::Ball { radius, z } => {
                let d = Vector3::new(normal(rng), normal(rng), normal(rng));
                let d = if d.norm() > 1e-9 {
                    d.normalize()
                } else {
                    Vector3::z()
                };
                Point3::new(0.0, 0.0, z) + d * radius
            }
            Self::Tri([p, q, r]) => {
                let (u, v) = if u + v > 1.0 {
                    (1.0 - u, 1.0 - v)
                } else {
                    (u, v)
                };
                p + (q - p) * u + (r - p) * v
            }
        }
    }
}

fn patches(shape: &ShapeKind) -> Vec<Patch> {
    match shape {
        ShapeKind::Box { half_extents_m: h } => {
            let mut out = Vec::with_capacity(6);
            for axis in 0..3 {
                let (i, j) = ((axis + 1) % 3, (axis + 2) % 3);
                let mut a = Vector3::zeros();
                a[i] = 2.0 * h[i];
                let mut b = Vector3::zeros();
                b[j] = 2.0 * h[j];
                for sign in [-1.0, 1.0] {
                    let mut o = -h;
                    o[axis] = sign * h[axis];
                    out.push(Patch::Rect {
                        origin: Point3::from(o),
                        a,
                        b,
                    });
                }
            }
            out
        }
        ShapeKind::Cylinder {
            radius_m,
            half_height_m,
        } => vec![
            Patch::Side {
                radius: *radius_m,
                half_height: *half_height_m,
            },
            Patch::Disc {
                radius: *radius_m,
                z: *half_height_m,
            },
            Patch::Disc {
                radius: *radius_m,
                z: -*half_height_m,
            },
        ],
        ShapeKind::Sphere { radius_m } => vec![Patch::Ball {
            radius: *radius_m,
            z: 0.0,
        }],
        ShapeKind::Capsule {
            radius_m,
            half_height_m,
        } => vec![
            Patch::Side {
                radius: *radius_m,
                half_height: *half_height_m,
            },
            // Both end caps as whole balls: the halves inside the side are never visible.
            Patch::Ball {
                radius: *radius_m,
                z: *half_height_m,
            },
            Patch::Ball {
                radius: *radius_m,
                z: -*half_height_m,
            },
        ],
        ShapeKind::Mesh {
            vertices_m,
            triangles,
        } => triangles
            .iter()
            .filter_map(|t| {
                let p = |k: u32| vertices_m.get(k as usize).copied();
                Some(Patch::Tri([p(t[0])?, p(t[1])?, p(t[2])?]))
            })
            .collect(),
    }
}

/// Total surface area of the world's objects, m^2 (hidden faces included).
#[must_use]
pub fn surface_area(world: &World) -> f64 {
    world
        .objects()
        .iter()
        .flat_map(|o| patches(&o.shape))
        .map(|p| p.area())
        .sum()
}

/// Points sampled uniformly (by area) on the surfaces of every object of `world`, about
/// `points_per_m2` per square metre (faces hidden inside other objects get points too; the
/// [`SimulatedTracker`] never reports them because they are occluded). Seeded.
#[must_use]
pub fn surface_points(world: &World, points_per_m2: f64, seed: u64) -> Vec<Point3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut all: Vec<(Isometry3<f64>, Patch)> = Vec::new();
    let mut cumulative = Vec::new();
    let mut total = 0.0;
    for o in world.objects() {
        for p in patches(&o.shape) {
            let a = p.area();
            if a.is_finite() && a > 0.0 {
                total += a;
                cumulative.push(total);
                all.push((o.t_w_o, p));
            }
        }
    }
    if !(points_per_m2.is_finite() && points_per_m2 > 0.0) || all.is_empty() {
        return Vec::new();
    }
    let count = (total * points_per_m2).round() as usize;
    (0..count)
        .filter_map(|_| {
            let x = rng.random::<f64>() * total;
            let k = cumulative.partition_point(|c| *c < x).min(all.len() - 1);
            let (t_w_o, patch) = all.get(k)?;
            Some(t_w_o * patch.sample(&mut rng))
        })
        .collect()
}

/// Settings of the [`SimulatedTracker`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerSettings {
    /// Standard deviation of the pixel noise, px (each coordinate of both images).
    pub pixel_sigma_px: f64,
    /// Fraction of observations whose left pixel is replaced by a wrong match.
    pub outlier_fraction: f64,
    /// A wrong match is this many pixels off horizontally, at least, px.
    pub outlier_min_px: f64,
    /// ... and at most, px.
    pub outlier_max_px: f64,
    /// Most features reported per frame (tracks are kept first, new ones fill up).
    pub max_features: usize,
    /// Nearest reported depth, m.
    pub min_depth_m: f64,
    /// Farthest reported depth, m.
    pub max_depth_m: f64,
    /// Pixels this close to an image border are not reported, px.
    pub border_px: f64,
}

impl Default for TrackerSettings {
    fn default() -> Self {
        Self {
            pixel_sigma_px: 0.5,
            outlier_fraction: 0.02,
            outlier_min_px: 15.0,
            outlier_max_px: 40.0,
            max_features: 120,
            min_depth_m: 0.3,
            max_depth_m: 20.0,
            border_px: 4.0,
        }
    }
}

/// A simulated feature tracker over known 3-D points: what a stereo frontend would report,
/// from the true geometry.
///
/// A point is visible when it is in front of both cameras within the depth range, projects
/// inside both images (with a border) and the world's ray cast from each camera centre does
/// not hit anything before it. Visible points that were tracked in the previous frame keep
/// their track id; points that were lost and seen again get a new id, as a real tracker would
/// give them.
#[derive(Clone, Debug)]
pub struct SimulatedTracker {
    points: Vec<Point3<f64>>,
    settings: TrackerSettings,
    rng: ChaCha8Rng,
    /// Point index -> track id of the tracks alive in the previous frame.
    tracks: BTreeMap<usize, u64>,
    next_id: u64,
}

impl SimulatedTracker {
    /// A tracker over `points` (world frame), seeded.
    #[must_use]
    pub fn new(points: Vec<Point3<f64>>, settings: TrackerSettings, seed: u64) -> Self {
        Self {
            points,
            settings,
            rng: ChaCha8Rng::seed_from_u64(seed),
            tracks: BTreeMap::new(),
            next_id: 0,
        }
    }

    /// The points.
    #[must_use]
    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// The true point behind a track id reported by the last [`SimulatedTracker::observe`].
    #[must_use]
    pub fn point_of_track(&self, track_id: u64) -> Option<Point3<f64>> {
        self.tracks
            .iter()
            .find(|(_, id)| **id == track_id)
            .and_then(|(k, _)| self.points.get(*k).copied())
    }

    /// Exact pixels of point `k` in both images, if visible.
    fn project(
        &self,
        world: &World,
        rig: &StereoRig,
        t_w_l: &Isometry3<f64>,
        k: usize,
        occlusion: bool,
    ) -> Option<(Point2<f64>, Point2<f64>)> {
        let s = &self.settings;
        let p_w = self.points.get(k)?;
        let p_l = t_w_l.inverse_transform_point(p_w);
        if !(p_l.z >= s.min_depth_m && p_l.z <= s.max_depth_m) {
            return None;
        }
        let t_w_r = t_w_l * rig.t_l_r;
        let p_r = t_w_r.inverse_transform_point(p_w);
        if p_r.z < s.min_depth_m {
            return None;
        }
        let l = rig.left.project(&p_l)?;
        let r = rig.right.project(&p_r)?;
        let inside = |cam: &sensor_types::PinholeCamera, px: &Point2<f64>| {
            px.x >= s.border_px
                && px.y >= s.border_px
                && px.x <= cam.width as f64 - s.border_px
                && px.y <= cam.height as f64 - s.border_px
        };
        if !inside(&rig.left, &l) || !inside(&rig.right, &r) {
            return None;
        }
        if occlusion {
            for origin in [t_w_l.translation.vector, t_w_r.translation.vector] {
                let o = Point3::from(origin);
                let d = p_w - o;
                let dist = d.norm();
                if dist < 1e-6 {
                    return None;
                }
                // A hit clearly before the point occludes it (the point's own surface is hit
                // at `dist`, within the ray caster's f32 precision).
                let tol = 0.01 + 1e-4 * dist;
                if world
                    .cast_ray(&o, &(d / dist), dist - tol)
                    .is_some_and(|h| h.toi < dist - tol)
                {
                    return None;
                }
            }
        }
        Some((l, r))
    }

    /// The observations of the frame taken at body pose `t_w_b` with left-camera extrinsics
    /// `t_b_c`: visible tracked points first, then new visible points picked at random,
    /// with pixel noise and outliers.
    pub fn observe(
        &mut self,
        world: &World,
        rig: &StereoRig,
        t_w_b: &Isometry3<f64>,
        t_b_c: &Isometry3<f64>,
    ) -> Vec<StereoObservation> {
        let t_w_l = t_w_b * t_b_c;
        let max = self.settings.max_features;
        let mut kept: Vec<(usize, u64, Point2<f64>, Point2<f64>)> = Vec::new();
        let previous = std::mem::take(&mut self.tracks);
        for (k, id) in &previous {
            if kept.len() >= max {
                break;
            }
            if let Some((l, r)) = self.project(world, rig, &t_w_l, *k, true) {
                kept.push((*k, *id, l, r));
            }
        }
        if kept.len() < max {
            // Candidates in the view frustum (cheap), then the occlusion test in random order
            // until the frame is full.
            let mut candidates: Vec<usize> = (0..self.points.len())
                .filter(|k| !previous.contains_key(k))
                .filter(|k| self.project(world, rig, &t_w_l, *k, false).is_some())
                .collect();
            // Fisher-Yates, seeded.
            for i in (1..candidates.len()).rev() {
                let j = self.rng.random_range(0..=i);
                candidates.swap(i, j);
            }
            for k in candidates {
                if kept.len() >= max {
                    break;
                }
                if let Some((l, r)) = self.project(world, rig, &t_w_l, k, true) {
                    kept.push((k, self.next_id, l, r));
                    self.next_id += 1;
                }
            }
        }
        let s = self.settings;
        let mut out = Vec::with_capacity(kept.len());
        for (k, id, l, r) in kept {
            self.tracks.insert(k, id);
            let rng = &mut self.rng;
            let mut left = Point2::new(
                l.x + normal(rng) * s.pixel_sigma_px,
                l.y + normal(rng) * s.pixel_sigma_px,
            );
            let right = Point2::new(
                r.x + normal(rng) * s.pixel_sigma_px,
                r.y + normal(rng) * s.pixel_sigma_px,
            );
            if rng.random::<f64>() < s.outlier_fraction {
                let off = if s.outlier_max_px > s.outlier_min_px {
                    rng.random_range(s.outlier_min_px..s.outlier_max_px)
                } else {
                    s.outlier_min_px
                };
                left.x += if rng.random::<bool>() { off } else { -off };
                left.y += rng.random_range(-0.5..0.5) * s.outlier_max_px;
            }
            out.push(StereoObservation {
                landmark_id: id,
                left_px: left,
                right_px: right,
            });
        }
        out
    }
}

/// IMU samples with the biases each one carries.
#[derive(Clone, Debug, Default)]
pub struct ImuRun {
    /// The samples, `rate_hz` apart from time 0.
    pub samples: Vec<ImuSample>,
    /// True gyroscope bias of each sample, rad/s.
    pub gyro_bias: Vec<Vector3<f64>>,
    /// True accelerometer bias of each sample, m/s^2.
    pub accel_bias: Vec<Vector3<f64>>,
}

/// Simulates the IMU along `trajectory` from time 0 for `duration_s`.
pub fn simulate_imu(
    trajectory: &impl Trajectory,
    settings: ImuSettings,
    duration_s: f64,
) -> Result<ImuRun, VioError> {
    let mut imu = ImuSimulator::new(settings).map_err(|_| VioError::InvalidSetting {
        name: "imu",
        value: settings.rate_hz,
        reason: "the IMU simulator rejected its settings",
    })?;
    let n = (duration_s * settings.rate_hz).floor().max(0.0) as usize + 1;
    let mut run = ImuRun::default();
    for k in 0..n {
        let t = k as f64 / settings.rate_hz;
        let (bg, ba) = imu.biases();
        run.samples
            .push(imu.sample(&trajectory.state_at(t), Timestamp::from_secs_f64(t)));
        run.gyro_bias.push(bg);
        run.accel_bias.push(ba);
    }
    Ok(run)
}

/// A trajectory that rests for `rest_s`, then ramps its speed up smoothly over `ramp_s` (a
/// time warp with continuous velocity and acceleration), for standstill initialisation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RestThenFly<T> {
    /// The motion after the ramp.
    pub inner: T,
    /// Rest at the start, s.
    pub rest_s: f64,
    /// Speed-up time, s.
    pub ramp_s: f64,
}

impl<T> RestThenFly<T> {
    /// Trajectory time `s(t)` and its first two derivatives.
    fn warp(&self, t: f64) -> (f64, f64, f64) {
        let u = (t - self.rest_s) / self.ramp_s.max(1e-9);
        if u <= 0.0 {
            (0.0, 0.0, 0.0)
        } else if u < 1.0 {
            let s = self.ramp_s * (u.powi(3) - 0.5 * u.powi(4));
            let ds = 3.0 * u * u - 2.0 * u.powi(3);
            let dds = (6.0 * u - 6.0 * u * u) / self.ramp_s;
            (s, ds, dds)
        } else {
            (
                0.5 * self.ramp_s + (t - self.rest_s - self.ramp_s),
                1.0,
                0.0,
            )
        }
    }
}

impl<T: Trajectory> Trajectory for RestThenFly<T> {
    fn state_at(&self, t: f64) -> TrueState {
        let (s, ds, dds) = self.warp(t);
        let x = self.inner.state_at(s);
        TrueState {
            t_w_b: x.t_w_b,
            velocity_m_s: x.velocity_m_s * ds,
            accel_m_s2: x.accel_m_s2 * ds * ds + x.velocity_m_s * dds,
            angular_velocity_rad_s: x.angular_velocity_rad_s * ds,
        }
    }
}

impl RestThenFly<LissajousTrajectory> {
    /// The gentle flight around the start point (centre `(0, 0, 1.2)` m) that the image
    /// frontend's tests, bench and diagnostics fly: at rest for 1 s (standstill
    /// initialisation), then ramping up over 1 s into a Lissajous figure (amplitudes 1.0 /
    /// 0.8 / 0.3 m) with ±0.5 rad of yaw.
    pub fn gentle() -> Self {
        Self {
            inner: LissajousTrajectory {
                center_m: Point3::new(0.0, 0.0, 1.2),
                amplitude_m: Vector3::new(1.0, 0.8, 0.3),
                omega_rad_s: Vector3::new(0.5, 0.7, 0.9),
                phase_rad: Vector3::zeros(),
                euler_amplitude_rad: Vector3::new(0.1, 0.1, 0.5),
                euler_omega_rad_s: Vector3::new(1.1, 0.9, 0.4),
            },
            rest_s: 1.0,
            ramp_s: 1.0,
        }
    }
}

/// A world with a collision-free flight through it (a Lissajous figure that keeps at least
/// [`WorldFlight::min_clearance_m`] from every object, checked in the tests).
#[derive(Clone, Debug)]
pub struct WorldFlight {
    /// Name of the world.
    pub name: &'static str,
    /// The geometry.
    pub world: World,
    /// The motion (trajectory time 0 is the flight's start).
    pub trajectory: LissajousTrajectory,
}

impl WorldFlight {
    /// Clearance every built-in flight keeps from the geometry, m.
    pub const fn min_clearance_m() -> f64 {
        0.4
    }

    /// The depot hall: over the open floor in front of the shelf rows, facing into the hall.
    #[must_use]
    pub fn depot() -> Self {
        Self {
            name: "depot",
            world: World::depot(),
            trajectory: LissajousTrajectory {
                center_m: Point3::new(-1.8, 0.0, 2.0),
                amplitude_m: Vector3::new(2.0, 3.0, 0.6),
                omega_rad_s: Vector3::new(0.5, 0.4, 0.9),
                phase_rad: Vector3::new(0.0, 0.5, 1.0),
                euler_amplitude_rad: Vector3::new(0.25, 0.2, 0.9),
                euler_omega_rad_s: Vector3::new(1.1, 0.9, 0.3),
            },
        }
    }

    /// The forest: in the clearing around the start, among the trunks.
    #[must_use]
    pub fn forest() -> Self {
        Self {
            name: "forest",
            world: World::forest(),
            trajectory: LissajousTrajectory {
                center_m: Point3::new(0.0, 0.0, 1.6),
                amplitude_m: Vector3::new(1.0, 0.9, 0.4),
                omega_rad_s: Vector3::new(0.9, 1.1, 0.8),
                phase_rad: Vector3::new(0.0, 0.5, 1.0),
                euler_amplitude_rad: Vector3::new(0.25, 0.2, 1.2),
                euler_omega_rad_s: Vector3::new(1.1, 0.9, 0.4),
            },
        }
    }

    /// The bridge: up and down the gap between the walls, under the deck and back.
    #[must_use]
    pub fn bridge() -> Self {
        Self {
            name: "bridge",
            world: World::bridge(),
            trajectory: LissajousTrajectory {
                center_m: Point3::new(9.0, 0.0, 1.75),
                amplitude_m: Vector3::new(7.0, 2.0, 0.2),
                omega_rad_s: Vector3::new(0.25, 0.6, 0.8),
                phase_rad: Vector3::new(-std::f64::consts::FRAC_PI_2, 0.0, 1.0),
                euler_amplitude_rad: Vector3::new(0.2, 0.15, 0.7),
                euler_omega_rad_s: Vector3::new(1.1, 0.9, 0.3),
            },
        }
    }

    /// The three built-in flights.
    #[must_use]
    pub fn all() -> Vec<Self> {
        vec![Self::depot(), Self::forest(), Self::bridge()]
    }
}

/// How [`run_flight`] starts the estimator.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StartMode {
    /// The vehicle rests for `rest_s`, then speeds up over `ramp_s`; the estimator
    /// initialises itself from the standstill.
    Standstill {
        /// Rest, s.
        rest_s: f64,
        /// Speed-up, s.
        ramp_s: f64,
    },
    /// The flight is in motion from the first sample; the estimator initialises itself
    /// while moving.
    Moving,
}

/// Settings of [`run_flight`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightSettings {
    /// Flight time, s.
    pub duration_s: f64,
    /// Stereo frame rate, Hz.
    pub camera_rate_hz: f64,
    /// Controller query rate of `state_at`, Hz.
    pub controller_rate_hz: f64,
    /// The IMU (rate, noise, initial biases; its seed is overridden by `seed`).
    pub imu: ImuSettings,
    /// The simulated tracker.
    pub tracker: TrackerSettings,
    /// Landmark density on the world's surfaces, per m^2.
    pub points_per_m2: f64,
    /// The estimator.
    pub estimator: EstimatorSettings,
    /// How the flight starts.
    pub start: StartMode,
    /// Seed of every random stream of the run.
    pub seed: u64,
}

impl Default for FlightSettings {
    /// 60 s, 20 Hz stereo, 60 Hz queries, a 200 Hz EuRoC-grade IMU with initial biases,
    /// 0.5 px noise and 2 % outliers, standstill start.
    fn default() -> Self {
        Self {
            duration_s: 60.0,
            camera_rate_hz: 20.0,
            controller_rate_hz: 60.0,
            imu: ImuSettings {
                initial_gyro_bias_rad_s: Vector3::new(0.004, -0.003, 0.002),
                initial_accel_bias_m_s2: Vector3::new(0.08, -0.06, 0.05),
                ..ImuSettings::default()
            },
            tracker: TrackerSettings::default(),
            points_per_m2: 4.0,
            estimator: EstimatorSettings {
                pixel_sigma_px: 0.5,
                ..EstimatorSettings::default()
            },
            start: StartMode::Standstill {
                rest_s: 1.0,
                ramp_s: 2.0,
            },
            seed: 1,
        }
    }
}

/// What [`run_flight`] measured.
#[derive(Clone, Debug, Default)]
pub struct FlightReport {
    /// Name of the world.
    pub world: &'static str,
    /// Distance flown, m.
    pub distance_m: f64,
    /// ATE RMSE of the optimised frame states after position+yaw alignment, m.
    pub ate_m: f64,
    /// RMSE of the 60 Hz `state_at` positions against the truth (same alignment), m.
    pub controller_rmse_m: f64,
    /// Largest 60 Hz position error, m.
    pub controller_max_m: f64,
    /// RMSE of the 60 Hz `state_at` velocity against the truth (the alignment's yaw applied), m/s.
    pub controller_velocity_rmse_m_s: f64,
    /// RMSE of the 60 Hz positions relative to the frame state each was propagated from,
    /// compared with the same relative motion of the truth: what the IMU propagation adds, m.
    pub propagation_rmse_m: f64,
    /// RPE over 1 s: translation, m.
    pub rpe_1s_m: f64,
    /// RPE over 1 s: rotation, rad.
    pub rpe_1s_rad: f64,
    /// Mean NEES of the newest frame's position (dimension 3) over the trusted frames, with
    /// the gauge (yaw and position) of the estimator's initial state.
    pub nees_position: f64,
    /// Mean NEES of the newest frame's rotation (dimension 3).
    pub nees_rotation: f64,
    /// Per trusted frame: `(time s, position NEES, rotation NEES)`.
    pub nees_series: Vec<(f64, f64, f64)>,
    /// At the first trusted frame: angle between the estimated and the true gravity
    /// direction in the body frame, rad.
    pub init_tilt_error_rad: f64,
    /// At the first trusted frame: velocity error (in the body frame), m/s.
    pub init_velocity_error_m_s: f64,
    /// Frames whose estimate was trusted / all frames after initialisation.
    pub trusted_frames: usize,
    /// See `trusted_frames`.
    pub frames_after_init: usize,
    /// Frames flagged unreliable after initialisation.
    pub failures: usize,
    /// Time of the first trusted frame, s.
    pub init_time_s: f64,
    /// Final gyroscope bias error, rad/s.
    pub gyro_bias_error_rad_s: f64,
    /// Final accelerometer bias error, m/s^2.
    pub accel_bias_error_m_s2: f64,
    /// Mean landmark observations per frame given to the estimator.
    pub mean_features: f64,
    /// Slowest update, s.
    pub max_update_s: f64,
    /// Mean update time, s.
    pub mean_update_s: f64,
}

/// Gauge of the estimator's world: maps estimator-world quantities to the truth's world.
fn gauge(est: &NavState, truth: &Isometry3<f64>) -> Isometry3<f64> {
    let yaw = yaw_of(&truth.rotation) - yaw_of(&est.t_w_b.rotation);
    let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    Isometry3::from_parts(
        Translation3::from(truth.translation.vector - r * est.t_w_b.translation.vector),
        r,
    )
}

/// Flies `flight` with the simulated IMU and tracker, feeding a new [`Estimator`] at the
/// pipeline's rates (IMU at `imu.rate_hz`, stereo at `camera_rate_hz`, `state_at` at
/// `controller_rate_hz` between frames), and scores it against the truth.
pub fn run_flight(flight: &WorldFlight, s: &FlightSettings) -> Result<FlightReport, VioError> {
    match s.start {
        StartMode::Standstill { rest_s, ramp_s } => {
            let traj = RestThenFly {
                inner: flight.trajectory,
                rest_s,
                ramp_s,
            };
            run_on(flight, &traj, s)
        }
        StartMode::Moving => run_on(flight, &flight.trajectory, s),
    }
}

fn run_on(
    flight: &WorldFlight,
    traj: &impl Trajectory,
    s: &FlightSettings,
) -> Result<FlightReport, VioError> {
    let imu_settings = ImuSettings {
        seed: s.seed,
        ..s.imu
    };
    let run = simulate_imu(traj, imu_settings, s.duration_s)?;
    let points = surface_points(&flight.world, s.points_per_m2, s.seed.wrapping_add(1));
    let mut tracker = SimulatedTracker::new(points, s.tracker, s.seed.wrapping_add(2));
    let mut est = Estimator::new(s.estimator)?;
    let rig = s.estimator.rig;
    let t_b_c = s.estimator.t_b_c;
    let frame_ns = (1e9 / s.camera_rate_hz).round() as i64;
    let query_ns = 1e9 / s.controller_rate_hz;
    let imu_dt = 1.0 / imu_settings.rate_hz;
    let mut report = FlightReport {
        world: flight.name,
        ..FlightReport::default()
    };
    let mut estimate = Vec::new();
    let mut truth_poses = Vec::new();
    let mut controller_sq = 0.0;
    let mut velocity_sq = 0.0;
    let mut propagation_sq = 0.0;
    let mut controller_n = 0usize;
    let mut nees = (0.0, 0.0, 0usize);
    let mut gauge_w: Option<Isometry3<f64>> = None;
    let mut features = 0usize;
    let mut total_update = 0.0;
    let mut next_imu = 0usize;
    let mut next_query = 0i64;
    let mut controller: Vec<(Timestamp, NavState, NavState)> = Vec::new();
    let frames = (s.duration_s * 1e9) as i64 / frame_ns;
    let mut last_p: Option<Vector3<f64>> = None;
    let mut initialised = false;
    for k in 0..=frames {
        let t = Timestamp::from_nanos(k * frame_ns);
        while let Some(sample) = run.samples.get(next_imu).filter(|x| x.timestamp <= t) {
            // A gap restarts the estimator and is reported through its status.
            let _ = est.push_imu(*sample);
            next_imu += 1;
            loop {
                let q = Timestamp::from_nanos((next_query as f64 * query_ns).round() as i64);
                if q > sample.timestamp {
                    break;
                }
                next_query += 1;
                if let (Some(x), Some(base)) = (est.state_at(q), est.newest_state())
                    && est.status().is_trusted()
                {
                    controller.push((q, x, base));
                }
            }
        }
        let truth = traj.state_at(t.as_secs_f64());
        let obs = tracker.observe(&flight.world, &rig, &truth.t_w_b, &t_b_c);
        features += obs.len();
        let out = est.push_stereo(t, &obs)?;
        total_update += out.update_time_s;
        report.max_update_s = report.max_update_s.max(out.update_time_s);
        if initialised || !matches!(out.status, EstimatorStatus::Initializing) {
            if !initialised {
                report.init_time_s = t.as_secs_f64();
            }
            initialised = true;
            report.frames_after_init += 1;
        }
        if matches!(out.status, EstimatorStatus::Unreliable(_)) {
            report.failures += 1;
        }
        let p = truth.t_w_b.translation.vector;
        if let Some(lp) = last_p {
            report.distance_m += (p - lp).norm();
        }
        last_p = Some(p);
        if !out.status.is_trusted() {
            continue;
        }
        let Some(x) = est.newest_state() else {
            continue;
        };
        report.trusted_frames += 1;
        estimate.push(x.to_stamped_pose());
        truth_poses.push(StampedPose {
            timestamp: t,
            t_w_b: truth.t_w_b,
        });
        if gauge_w.is_none() {
            let z_est = x.t_w_b.rotation.inverse() * Vector3::z();
            let z_true = truth.t_w_b.rotation.inverse() * Vector3::z();
            report.init_tilt_error_rad = z_est.angle(&z_true);
            report.init_velocity_error_m_s = (x.t_w_b.rotation.inverse() * x.velocity_w
                - truth.t_w_b.rotation.inverse() * truth.velocity_m_s)
                .norm();
        }
        // The estimator's gauge is its initial state (yaw and position held by the initial
        // prior): the oldest state of the window at the first trusted frame.
        let g = *gauge_w.get_or_insert_with(|| {
            let w0 = est.window_states().first().copied().unwrap_or(x);
            gauge(&w0, &traj.state_at(w0.timestamp.as_secs_f64()).t_w_b)
        });
        if let Some(cov) = est.newest_covariance() {
            // Truth in the estimator's world; error = truth ⊟ estimate.
            let t_est_w = g.inverse() * truth.t_w_b;
            let e_r = (x.t_w_b.rotation.inverse() * t_est_w.rotation).scaled_axis();
            let e_p = t_est_w.translation.vector - x.t_w_b.translation.vector;
            let p_cov = cov.fixed_view::<3, 3>(3, 3).into_owned();
            let r_cov = cov.fixed_view::<3, 3>(0, 0).into_owned();
            if let (Some(pi), Some(ri)) = (p_cov.try_inverse(), r_cov.try_inverse()) {
                let np = (e_p.transpose() * pi * e_p)[(0, 0)];
                let nr = (e_r.transpose() * ri * e_r)[(0, 0)];
                report.nees_series.push((t.as_secs_f64(), np, nr));
                nees.0 += np;
                nees.1 += nr;
                nees.2 += 1;
            }
        }
        let idx = ((t.as_secs_f64() / imu_dt).round() as usize).min(run.gyro_bias.len() - 1);
        report.gyro_bias_error_rad_s = (x.gyro_bias - run.gyro_bias[idx]).norm();
        report.accel_bias_error_m_s2 = (x.accel_bias - run.accel_bias[idx]).norm();
    }
    let ate4 = ate(&estimate, &truth_poses, Alignment::PositionYaw, 1000)?;
    report.ate_m = ate4.rmse_m;
    if let Ok(r) = rpe(&estimate, &truth_poses, 1.0, 1000) {
        report.rpe_1s_m = r.translation_rmse_m;
        report.rpe_1s_rad = r.rotation_rmse_rad;
    }
    let a = ate4.alignment;
    for (q, x, base) in &controller {
        let tq = traj.state_at(q.as_secs_f64());
        let tb = traj.state_at(base.timestamp.as_secs_f64());
        let e = ((a * x.t_w_b).translation.vector - tq.t_w_b.translation.vector).norm();
        controller_sq += e * e;
        report.controller_max_m = report.controller_max_m.max(e);
        velocity_sq += (a.rotation * x.velocity_w - tq.velocity_m_s).norm_squared();
        // Propagated motion in the base frame's body axes vs the truth's.
        let d_est = base
            .t_w_b
            .inverse_transform_point(&Point3::from(x.t_w_b.translation.vector));
        let d_true = tb
            .t_w_b
            .inverse_transform_point(&Point3::from(tq.t_w_b.translation.vector));
        propagation_sq += (d_est - d_true).norm_squared();
        controller_n += 1;
    }
    let n = controller_n.max(1) as f64;
    report.controller_rmse_m = (controller_sq / n).sqrt();
    report.controller_velocity_rmse_m_s = (velocity_sq / n).sqrt();
    report.propagation_rmse_m = (propagation_sq / n).sqrt();
    if nees.2 > 0 {
        report.nees_position = nees.0 / nees.2 as f64;
        report.nees_rotation = nees.1 / nees.2 as f64;
    }
    let frames_total = (frames + 1) as f64;
    report.mean_features = features as f64 / frames_total;
    report.mean_update_s = total_update / frames_total;
    Ok(report)
}
