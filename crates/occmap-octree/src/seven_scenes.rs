//! Integration of a 7-Scenes style depth folder ([`sensor_types::seven_scenes`]): 16-bit
//! millimetre depth PNGs with `0` and `65535` invalid, a 4 x 4 camera-to-world pose per frame.

use std::time::Instant;

use sensor_types::seven_scenes::{SevenScenes, SevenScenesFrame};

use crate::tum::FrameStats;
use crate::{MapError, OccupancyMap};

/// Integrates `frames` (of `seq`, in the given order) into `map`, calling
/// `progress(frames done, frames)` before each frame and once at the end.
pub fn integrate_seven_scenes(
    seq: &SevenScenes,
    frames: &[SevenScenesFrame],
    map: &mut OccupancyMap,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<FrameStats>, MapError> {
    let mut stats = Vec::with_capacity(frames.len());
    for frame in frames {
        progress(stats.len(), frames.len());
        let depth = seq.read_depth(frame)?;
        let start = Instant::now();
        let report = map.integrate(&depth, seq.camera(), &frame.t_w_c)?;
        stats.push(FrameStats {
            timestamp: frame.timestamp,
            integrate_ms: Some(start.elapsed().as_secs_f64() * 1e3),
            changed_blocks: report.changed_blocks.len(),
        });
    }
    progress(stats.len(), frames.len());
    Ok(stats)
}
