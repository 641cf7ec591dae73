//! What the filter's barrier is built from: the simulated depth camera, the occupancy map and
//! the TESDF (the paper's pipeline), or the ground truth.

use std::sync::atomic::{AtomicU64, Ordering};

use cbf_filter::Barrier;
use nalgebra::{Isometry3, Point3, Vector3};
use occmap_octree::{MapSettings, OccupancyMap};
use sensor_types::{DepthImage, PinholeCamera};
use sim_sensors::{DepthCamera, DepthSettings, World};
use tesdf::{SampleStatus, Tesdf, TesdfSettings};

use crate::{GroundTruthBarrier, PipelineError};

/// A barrier that may update itself from the vehicle's sensors as the flight goes on.
pub trait Perception: Barrier<3> {
    /// Called at every controller tick (before the filter on filter ticks), with the time, the
    /// vehicle's true pose (the simulated sensors see the world from it) and the estimated
    /// pose (what the map must use; `None` while there is no estimate). An implementation
    /// takes its frames at its own rate.
    ///
    /// # Errors
    /// A sensor or map error.
    fn sense(
        &mut self,
        t_s: f64,
        true_t_w_b: &Isometry3<f64>,
        estimated_t_w_b: Option<&Isometry3<f64>>,
    ) -> Result<(), PipelineError>;

    /// Called at every filter tick before the barrier is read there, with the operator's
    /// reference: the filter reads the barrier around the vehicle and around that reference. A
    /// barrier that keeps part of itself out of date (the mapped TESDF, updated around the
    /// camera) brings the part around `point_w` up to date; the default does nothing.
    fn prepare_reads(&mut self, _point_w: &Vector3<f64>) {}

    /// Time of the newest sensor data in the barrier, s; `None` for a barrier that does not
    /// age (the ground truth). The fail-safe holds the vehicle when it is too old.
    fn last_update_s(&self) -> Option<f64> {
        None
    }
}

impl Perception for GroundTruthBarrier<'_> {
    fn sense(
        &mut self,
        _t_s: f64,
        _true_t_w_b: &Isometry3<f64>,
        _estimated_t_w_b: Option<&Isometry3<f64>>,
    ) -> Result<(), PipelineError> {
        Ok(())
    }
}

/// Settings of [`MappedPerception`]. `Default`: the paper's D455-like 640 x 480 depth camera
/// 0.1 m ahead of the body looking forward, 15 Hz, reporting returns up to 40 m (the map
/// places surfaces up to its own 5 m range and carves free space to 5 m along farther
/// returns), a 0.05 m map, `h_b = 0.5` m, and the upright cylinder of radius 1.2 m and
/// half height 0.7 m around the start marked free (the take-off area is known to be clear: the vehicle was put there).
#[derive(Clone, Debug)]
pub struct PerceptionSettings {
    /// The depth camera's intrinsics.
    pub camera: PinholeCamera,
    /// Its range and noise.
    pub depth: DepthSettings,
    /// Depth frames per second, Hz.
    pub depth_rate_hz: f64,
    /// Camera position ahead of the body origin along body x, m.
    pub camera_offset_m: f64,
    /// The occupancy map.
    pub map: MapSettings,
    /// The distance field.
    pub tesdf: TesdfSettings,
    /// Radius of the upright cylinder around the start that is marked free before the first
    /// frame, m (the take-off area the user knows to be clear; keep it clear of obstacles).
    pub start_free_radius_m: f64,
    /// Half height of that cylinder, m (keep it above the floor).
    pub start_free_half_height_m: f64,
}

impl Default for PerceptionSettings {
    fn default() -> Self {
        Self {
            camera: PinholeCamera::d455_like(),
            depth: DepthSettings {
                max_range_m: 40.0,
                ..DepthSettings::default()
            },
            depth_rate_hz: 15.0,
            camera_offset_m: 0.1,
            map: MapSettings::default(),
            tesdf: TesdfSettings::default(),
            start_free_radius_m: 1.2,
            start_free_half_height_m: 0.7,
        }
    }
}

/// The paper's perception: depth frames of the simulated camera (rendered at the true pose) are
/// integrated into the occupancy map at the *estimated* pose, the TESDF is updated from it,
/// and the filter's barrier is the TESDF (free space positive; occupied and unknown space
/// negative).
///
/// The field is updated around the camera ([`Tesdf::update_around`]): every block within
/// [`TesdfSettings::focus_radius_m`] of it is exact after each frame, farther blocks whose
/// samples changed wait and read as unknown; before each filter tick the part around the
/// operator's reference is brought up to date too ([`Perception::prepare_reads`],
/// [`Tesdf::refresh_around`]). The barrier counts the evaluations that still fell on an
/// out-of-date block ([`MappedPerception::pending_reads`]; asserted 0 in the flights of
/// `tests/pipeline.rs`) and the farthest evaluation from the camera
/// ([`MappedPerception::farthest_read_m`]).
pub struct MappedPerception<'w> {
    /// The simulated camera and the world it sees (`None` on a robot: depth comes in through
    /// [`MappedPerception::integrate_depth`]).
    sim: Option<(&'w World, DepthCamera)>,
    t_b_c: Isometry3<f64>,
    map: OccupancyMap,
    field: Tesdf,
    period_s: f64,
    next_frame_s: f64,
    frames: usize,
    last_frame_s: Option<f64>,
    /// Where the field was last updated around (the camera), world frame.
    focus: Point3<f64>,
    /// Barrier evaluations on pending blocks, and the farthest evaluation from `focus` (the
    /// bits of a non-negative `f64`, which order as the numbers do). Atomics, not cells, so
    /// that the perception stays `Sync` (the barrier is evaluated through `&self`).
    pending_reads: AtomicU64,
    farthest_read_bits: AtomicU64,
}

impl<'w> MappedPerception<'w> {
    /// An empty map (all unknown) but for the cylinder around `start_w`.
    ///
    /// # Errors
    /// [`PipelineError::InvalidSetting`] and the sensor, map and field constructors' errors.
    pub fn new(
        world: &'w World,
        start_w: &Vector3<f64>,
        settings: PerceptionSettings,
    ) -> Result<Self, PipelineError> {
        let camera = DepthCamera::new(settings.camera, settings.depth)?;
        let mut perception = Self::without_camera(start_w, settings)?;
        perception.sim = Some((world, camera));
        Ok(perception)
    }

    /// The map and the field without a simulated camera, for a robot's own depth images
    /// ([`integrate_depth`](Self::integrate_depth)); [`Perception::sense`] then does nothing.
    ///
    /// # Errors
    /// As [`new`](Self::new).
    pub fn without_camera(
        start_w: &Vector3<f64>,
        settings: PerceptionSettings,
    ) -> Result<Self, PipelineError> {
        if !(settings.depth_rate_hz.is_finite() && settings.depth_rate_hz > 0.0) {
            return Err(PipelineError::InvalidSetting {
                name: "depth_rate_hz",
                value: settings.depth_rate_hz,
                requirement: "finite and > 0",
            });
        }
        let mut map = OccupancyMap::new(settings.map)?;
        let radius = settings.start_free_radius_m.max(0.0);
        let s = settings.map.resolution_m;
        let half_height = settings.start_free_half_height_m.max(0.0);
        let cells = (radius / s).ceil() as i32;
        let cells_z = (half_height / s).ceil() as i32;
        let free = settings.map.log_odds_min;
        let center = Point3::from(*start_w);
        if let Some(c) = map.voxel_of_point(&center) {
            for dx in -cells..=cells {
                for dy in -cells..=cells {
                    for dz in -cells_z..=cells_z {
                        let v = [c[0] + dx, c[1] + dy, c[2] + dz];
                        let d = map.voxel_center(v) - center;
                        if d.xy().norm() <= radius && d.z.abs() <= half_height {
                            map.set_voxel_log_odds(v, free);
                        }
                    }
                }
            }
        }
        let mut field = Tesdf::new(settings.tesdf)?;
        field.update_around(&map, &center)?;
        let t_b_c = sim_sensors::forward_camera_t_b_c(settings.camera_offset_m);
        Ok(Self {
            sim: None,
            t_b_c,
            map,
            field,
            period_s: 1.0 / settings.depth_rate_hz,
            next_frame_s: 0.0,
            frames: 0,
            last_frame_s: None,
            focus: center,
            pending_reads: AtomicU64::new(0),
            farthest_read_bits: AtomicU64::new(0.0f64.to_bits()),
        })
    }

    /// The occupancy map built so far.
    pub fn map(&self) -> &OccupancyMap {
        &self.map
    }

    /// The distance field built so far (exact within the focus radius of the camera; see
    /// [`MappedPerception::complete_field`] for the rest).
    pub fn field(&self) -> &Tesdf {
        &self.field
    }

    /// Brings every pending block of the field up to date (e.g. before exporting a slice of
    /// the whole map): the field then equals a full recomputation.
    ///
    /// # Errors
    /// The field's errors.
    pub fn complete_field(&mut self) -> Result<(), PipelineError> {
        self.field.update(&self.map)?;
        Ok(())
    }

    /// Barrier evaluations that fell on a pending block of the field (read as unknown). A
    /// non-zero count means the filter looked farther than
    /// [`TesdfSettings::focus_radius_m`] from both the camera and the operator's reference:
    /// safe (unknown is unsafe) but more conservative than needed.
    pub fn pending_reads(&self) -> u64 {
        self.pending_reads.load(Ordering::Relaxed)
    }

    /// The largest distance between a barrier evaluation and the point the field was last
    /// updated around (the camera), m.
    pub fn farthest_read_m(&self) -> f64 {
        f64::from_bits(self.farthest_read_bits.load(Ordering::Relaxed))
    }

    /// Depth frames integrated so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Integrates a depth image taken at `t_s` by an undistorted pinhole `camera` at pose
    /// `t_w_c` (camera to world, from the state estimate) and updates the field.
    ///
    /// # Errors
    /// The map's and the field's errors (image size, distortion, non-finite pose).
    pub fn integrate_depth(
        &mut self,
        t_s: f64,
        depth: &DepthImage,
        camera: &PinholeCamera,
        t_w_c: &Isometry3<f64>,
    ) -> Result<(), PipelineError> {
        self.map.integrate(depth, camera, t_w_c)?;
        let focus = Point3::from(t_w_c.translation.vector);
        self.field.update_around(&self.map, &focus)?;
        self.focus = focus;
        self.frames += 1;
        self.last_frame_s = Some(t_s);
        Ok(())
    }
}

impl Barrier<3> for MappedPerception<'_> {
    fn value_and_gradient(&self, x: &Vector3<f64>) -> (f64, Vector3<f64>) {
        let p = Point3::from(*x);
        let sample = self.field.sample(&p);
        if sample.status == SampleStatus::Pending {
            self.pending_reads.fetch_add(1, Ordering::Relaxed);
        }
        let d = (p - self.focus).norm();
        if d.is_finite() {
            // Non-negative: the bits order as the numbers.
            self.farthest_read_bits
                .fetch_max(d.to_bits(), Ordering::Relaxed);
        }
        (sample.h_m, sample.gradient)
    }
}

impl Perception for MappedPerception<'_> {
    fn prepare_reads(&mut self, point_w: &Vector3<f64>) {
        self.field.refresh_around(&Point3::from(*point_w));
    }

    fn last_update_s(&self) -> Option<f64> {
        // Before the first frame the map is the start ball, as fresh as the start.
        Some(self.last_frame_s.unwrap_or(0.0))
    }

    fn sense(
        &mut self,
        t_s: f64,
        true_t_w_b: &Isometry3<f64>,
        estimated_t_w_b: Option<&Isometry3<f64>>,
    ) -> Result<(), PipelineError> {
        // Every frame due by now (at most one per call: the frame is taken at the current pose).
        if t_s + 1e-9 < self.next_frame_s {
            return Ok(());
        }
        self.next_frame_s += self.period_s
            * ((t_s - self.next_frame_s) / self.period_s).floor().max(0.0)
            + self.period_s;
        let Some(estimated) = estimated_t_w_b else {
            // A frame without a pose cannot be placed in the map.
            return Ok(());
        };
        let Some((world, camera)) = self.sim.as_mut() else {
            return Ok(());
        };
        let depth = camera.render(world, &(true_t_w_b * self.t_b_c));
        let intrinsics = *camera.camera();
        let t_w_c = estimated * self.t_b_c;
        self.integrate_depth(t_s, &depth, &intrinsics, &t_w_c)
    }
}
