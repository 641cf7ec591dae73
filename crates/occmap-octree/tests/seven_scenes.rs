//! The map of real Kinect depth (7-Scenes, `../shared/data/7scenes_depth`) checked against
//! frames it has not integrated: the first half of the frames is integrated, the map is
//! rendered from poses of the second half and compared with their depth images.
//!
//! Skips with a message where the data is absent (a user's clone); fails when `CI=true`.

// Tests unwrap: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::PathBuf;

use occmap_octree::seven_scenes::integrate_seven_scenes;
use occmap_octree::{MapSettings, OccupancyMap, compare_depth};
use sensor_types::seven_scenes::SevenScenes;

fn folder() -> Option<PathBuf> {
    let folder =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/7scenes_depth");
    if folder.is_dir() {
        return Some(folder);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "CI=true but {} is missing",
        folder.display()
    );
    eprintln!(
        "skipped: {} is absent (it is beside the checkout in CI)",
        folder.display()
    );
    None
}

/// Kinect v1 depth noise: about 1.5 mm at 1 m growing with the square of the depth
/// (Khoshelham and Elberink, "Accuracy and Resolution of Kinect Depth Data", Sensors 2012:
/// a standard deviation of about 4 cm at 5 m, i.e. 1.6e-3 m at 1 m).
fn kinect_settings() -> MapSettings {
    MapSettings {
        noise_sigma_at_1m_m: 1.6e-3,
        ..MapSettings::default()
    }
}

#[test]
fn the_map_of_the_first_half_agrees_with_the_held_out_second_half() {
    let Some(folder) = folder() else { return };
    let seq = SevenScenes::open(&folder).unwrap();
    let (first, second) = seq.frames().split_at(seq.frames().len() / 2);
    let mut map = OccupancyMap::new(kinect_settings()).unwrap();
    integrate_seven_scenes(&seq, first, &mut map, |_, _| {}).unwrap();
    let res = map.settings().resolution_m;
    let (mut medians, mut coverages) = (Vec::new(), Vec::new());
    // Every 10th held-out frame, every 4th pixel in x and y.
    for frame in second.iter().step_by(10) {
        let measured = seq.read_depth(frame).unwrap();
        let rendered = map.render_depth(seq.camera(), &frame.t_w_c, 4.0, 4);
        let mut sparse = measured.clone();
        for (i, d) in sparse.as_mut_slice().iter_mut().enumerate() {
            let (x, y) = (i % seq.camera().width, i / seq.camera().width);
            if x % 4 != 0 || y % 4 != 0 {
                *d = 0.0;
            }
        }
        let a = compare_depth(&rendered, &sparse).unwrap();
        eprintln!(
            "frame {}: median |diff| {:.3} m, p90 {:.3} m, signed {:+.3} m, coverage {:.2}",
            frame.index,
            a.median_abs_m,
            a.p90_abs_m,
            a.median_signed_m,
            a.coverage()
        );
        medians.push(a.median_abs_m);
        coverages.push(a.coverage());
    }
    medians.sort_by(f64::total_cmp);
    let median = medians[medians.len() / 2];
    eprintln!("median over held-out frames {median:.4} m (voxel {res} m)");
    assert!(
        median <= res,
        "median |rendered - measured| {median} m > one voxel"
    );
}
