//! What the filter's barrier is built from: the robot's depth images, placed with the state
//! estimate, integrated into the occupancy map, and the TESDF derived from it (the paper's
//! pipeline).

use std::sync::atomic::{AtomicU64, Ordering};

use cbf_filter::Barrier;
use nalgebra::{Isometry3, Point3, Vector3};
use occmap_octree::{MapSettings, OccupancyMap};
use sensor_types::{DepthImage, PinholeCamera};
use tesdf::{SampleStatus, Tesdf, TesdfSettings};

use crate::PipelineError;

/// A barrier that updates itself from the robot's depth images as the flight goes on.
pub trait Perception: Barrier<3> {
    /// One depth image taken at `t_s` by the undistorted pinhole `camera` at the pose `t_w_c`
    /// (camera to world, from the state estimate). The robot's depth driver (or a simulator
    /// standing in for it) calls it as frames arrive; a barrier that does not map (an
    /// analytic one) ignores it, the default.
    ///
    /// # Errors
    /// A map or field error (image size, distortion, non-finite pose).
    fn push_depth(
        &mut self,
        _t_s: f64,
        _depth: &DepthImage,
        _camera: &PinholeCamera,
        _t_w_c: &Isometry3<f64>,
    ) -> Result<(), PipelineError> {
        Ok(())
    }

    /// Called at every filter tick before the barrier is read there, with the operator's
    /// reference: the filter reads the barrier around the vehicle and around that reference. A
    /// barrier that keeps part of itself out of date (the mapped TESDF, updated around the
    /// camera) brings the part around `point_w` up to date; the default does nothing.
    fn prepare_reads(&mut self, _point_w: &Vector3<f64>) {}

    /// Time of the newest sensor data in the barrier, s; `None` for a barrier that does not
    /// age (an analytic one). The fail-safe holds the vehicle when it is too old.
    fn last_update_s(&self) -> Option<f64> {
        None
    }
}

/// Settings of [`MappedPerception`]. `Default`: a 0.05 m map, `h_b = 0.5` m, and the upright
/// cylinder of radius 1.2 m and half height 0.7 m around the start marked free (the take-off
/// area is known to be clear: the vehicle was put there).
#[derive(Clone, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct PerceptionSettings {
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
            map: MapSettings::default(),
            tesdf: TesdfSettings::default(),
            start_free_radius_m: 1.2,
            start_free_half_height_m: 0.7,
        }
    }
}

/// The paper's perception: depth images are integrated into the occupancy map at the
/// *estimated* camera pose ([`Perception::push_depth`]), the TESDF is updated from it, and the
/// filter's barrier is the TESDF (free space positive; occupied and unknown space negative).
///
/// The field is updated around the camera ([`Tesdf::update_around`]): every block within
/// [`TesdfSettings::focus_radius_m`] of it is exact after each frame, farther blocks whose
/// samples changed wait and read as unknown; before each filter tick the part around the
/// operator's reference is brought up to date too ([`Perception::prepare_reads`],
/// [`Tesdf::refresh_around`]). The barrier counts the evaluations that still fell on an
/// out-of-date block ([`MappedPerception::pending_reads`]; asserted 0 in the flights of
/// `tests/pipeline.rs`) and the farthest evaluation from the camera
/// ([`MappedPerception::farthest_read_m`]).
pub struct MappedPerception {
    map: OccupancyMap,
    field: Tesdf,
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

impl MappedPerception {
    /// An empty map (all unknown) but for the take-off cylinder around `start_w`.
    ///
    /// # Errors
    /// The map's and the field's settings errors.
    pub fn new(
        start_w: &Vector3<f64>,
        settings: PerceptionSettings,
    ) -> Result<Self, PipelineError> {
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
        Ok(Self {
            map,
            field,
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
}

impl Barrier<3> for MappedPerception {
    fn value_and_gradient(&self, x: &Vector3<f64>) -> (f64, Vector3<f64>) {
        let p = Point3::from(*x);
        let sample = self.field.sample(&p);
        if sample.status == SampleStatus::Pending {
            self.pending_reads.fetch_add(1, Ordering::Relaxed);
        }
        self.note_farthest((p - self.focus).norm());
        (sample.h_m, sample.gradient)
    }

    /// The same values as point by point, through one cursor of the field (the envelope's
    /// points mostly share a block: one look-up instead of one each), the counters updated
    /// once.
    fn min_value(&self, points: &[Vector3<f64>]) -> f64 {
        let mut cursor = self.field.cursor();
        let mut worst = f64::INFINITY;
        let mut pending = 0;
        let mut farthest_sq = 0.0f64;
        for x in points {
            let p = Point3::from(*x);
            let sample = cursor.sample(&p);
            if sample.status == SampleStatus::Pending {
                pending += 1;
            }
            // (NaN, from a point that is not finite, is skipped by `max`.)
            farthest_sq = farthest_sq.max((p - self.focus).norm_squared());
            if !sample.h_m.is_finite() {
                worst = f64::NEG_INFINITY;
            }
            worst = worst.min(sample.h_m);
        }
        if pending > 0 {
            self.pending_reads.fetch_add(pending, Ordering::Relaxed);
        }
        self.note_farthest(farthest_sq.sqrt());
        worst
    }
}

impl MappedPerception {
    /// Keeps `d` (m) as the farthest read if it is (a load first: the read-modify-write only
    /// when it grows).
    fn note_farthest(&self, d: f64) {
        // Non-negative: the bits order as the numbers.
        if d.is_finite() && d.to_bits() > self.farthest_read_bits.load(Ordering::Relaxed) {
            self.farthest_read_bits
                .fetch_max(d.to_bits(), Ordering::Relaxed);
        }
    }
}

impl Perception for MappedPerception {
    fn push_depth(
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
        // A frame older than the newest (a late one) does not make the map older.
        self.last_frame_s = Some(self.last_frame_s.map_or(t_s, |last| last.max(t_s)));
        Ok(())
    }

    fn prepare_reads(&mut self, point_w: &Vector3<f64>) {
        self.field.refresh_around(&Point3::from(*point_w));
    }

    fn last_update_s(&self) -> Option<f64> {
        // Before the first frame the map is the take-off cylinder, as fresh as the start.
        Some(self.last_frame_s.unwrap_or(0.0))
    }
}
