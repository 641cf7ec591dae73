//! Integration of a TUM RGB-D style depth folder: `depth.txt` (`timestamp file` per line),
//! `groundtruth.txt` (`timestamp tx ty tz qx qy qz qw`, camera poses `t_w_c`), 16-bit depth
//! PNGs in units of `1 / depth_scale` metres (5000 for TUM, 1000 for RealSense millimetres).

use std::path::Path;
use std::time::Instant;

use sensor_types::tum::{read_tum_file_list, read_tum_trajectory};
use sensor_types::{Image, PinholeCamera, StampedPose, Timestamp, png_io};

use crate::{MapError, OccupancyMap};

/// Options of [`integrate_tum_folder`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TumOptions {
    /// Depth PNG units per metre (5000 for TUM, 1000 for millimetres).
    pub depth_scale: f64,
    /// Focal length x, pixels.
    pub fx: f64,
    /// Focal length y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// A depth frame without a ground-truth pose within this time is skipped, seconds.
    pub max_pose_gap_s: f64,
}

impl Default for TumOptions {
    /// TUM fr1 depth intrinsics (the ROS default calibration) and scale.
    fn default() -> Self {
        Self {
            depth_scale: 5000.0,
            fx: 525.0,
            fy: 525.0,
            cx: 319.5,
            cy: 239.5,
            max_pose_gap_s: 0.02,
        }
    }
}

/// What happened to one depth frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameStats {
    /// The frame's timestamp.
    pub timestamp: Timestamp,
    /// Wall time of the integration, milliseconds (`None` if skipped for lack of a pose).
    pub integrate_ms: Option<f64>,
    /// Number of blocks the frame changed.
    pub changed_blocks: usize,
}

/// The pose at `t`, interpolated between the two nearest poses when they are at most
/// `max_gap_s` away (poses sorted by time).
fn pose_at(
    poses: &[StampedPose],
    t: Timestamp,
    max_gap_s: f64,
) -> Option<nalgebra::Isometry3<f64>> {
    let i = poses.partition_point(|p| p.timestamp < t);
    let after = poses.get(i);
    let before = i.checked_sub(1).and_then(|j| poses.get(j));
    match (before, after) {
        (Some(a), Some(b)) if b.timestamp.secs_since(a.timestamp) <= 2.0 * max_gap_s => {
            let span = b.timestamp.secs_since(a.timestamp);
            let s = if span > 0.0 {
                t.secs_since(a.timestamp) / span
            } else {
                0.0
            };
            Some(a.t_w_b.lerp_slerp(&b.t_w_b, s))
        }
        _ => [before, after]
            .into_iter()
            .flatten()
            .filter(|p| t.secs_since(p.timestamp).abs() <= max_gap_s)
            .min_by(|p, q| {
                t.secs_since(p.timestamp)
                    .abs()
                    .total_cmp(&t.secs_since(q.timestamp).abs())
            })
            .map(|p| p.t_w_b),
    }
}

/// Integrates every depth frame of a TUM folder into `map`; per-frame statistics in file
/// order.
pub fn integrate_tum_folder(
    folder: impl AsRef<Path>,
    options: &TumOptions,
    map: &mut OccupancyMap,
) -> Result<Vec<FrameStats>, MapError> {
    integrate_tum_folder_with_progress(folder, options, map, |_, _| {})
}

/// [`integrate_tum_folder`], calling `progress(frames done, frames in the folder)` before each
/// frame and once at the end (skipped frames count as done), e.g. to draw a progress bar.
pub fn integrate_tum_folder_with_progress(
    folder: impl AsRef<Path>,
    options: &TumOptions,
    map: &mut OccupancyMap,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<FrameStats>, MapError> {
    let folder = folder.as_ref();
    let frames = read_tum_file_list(folder.join("depth.txt"))?;
    let mut poses = read_tum_trajectory(folder.join("groundtruth.txt"))?;
    poses.sort_by_key(|p| p.timestamp);
    if !(options.depth_scale.is_finite() && options.depth_scale > 0.0) {
        return Err(MapError::InvalidSetting {
            name: "depth_scale",
            value: options.depth_scale,
            reason: "must be finite and > 0",
        });
    }
    let total = frames.len();
    let mut stats = Vec::with_capacity(total);
    for (timestamp, file) in frames {
        progress(stats.len(), total);
        let Some(t_w_c) = pose_at(&poses, timestamp, options.max_pose_gap_s) else {
            log::warn!(
                "no ground-truth pose near {}: frame skipped",
                timestamp.to_decimal_secs()
            );
            stats.push(FrameStats {
                timestamp,
                integrate_ms: None,
                changed_blocks: 0,
            });
            continue;
        };
        let raw = png_io::read_png_gray16(&folder.join(&file))?;
        let scale = (1.0 / options.depth_scale) as f32;
        let depth: Image<f32> = raw.map(|v| f32::from(*v) * scale);
        let camera = PinholeCamera::ideal(
            depth.width(),
            depth.height(),
            options.fx,
            options.fy,
            options.cx,
            options.cy,
        );
        let start = Instant::now();
        let report = map.integrate(&depth, &camera, &t_w_c)?;
        stats.push(FrameStats {
            timestamp,
            integrate_ms: Some(start.elapsed().as_secs_f64() * 1e3),
            changed_blocks: report.changed_blocks.len(),
        });
    }
    progress(stats.len(), total);
    Ok(stats)
}
