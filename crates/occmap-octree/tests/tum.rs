//! A tiny TUM folder rendered by sim-sensors, integrated through the example's code path,
//! equals integrating the same frames directly (up to the 16-bit depth quantisation).

// Tests unwrap: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::Point3;
use occmap_octree::tum::{TumOptions, integrate_tum_folder, integrate_tum_folder_with_progress};
use occmap_octree::{MapSettings, OccupancyMap};
use sensor_types::tum::{write_tum_file_list, write_tum_trajectory};
use sensor_types::{Image, PinholeCamera, StampedPose, Timestamp, png_io};
use sim_sensors::{DepthCamera, DepthSettings, look_at, worlds};

#[test]
fn a_rendered_tum_folder_integrates_like_the_frames_themselves() {
    let dir = tempfile::tempdir().unwrap();
    let camera = PinholeCamera::d455_like().scaled(0.125);
    let cam = DepthCamera::new(camera, DepthSettings::default()).unwrap();
    let world = worlds::depot();
    std::fs::create_dir_all(dir.path().join("depth")).unwrap();
    let (mut files, mut poses) = (Vec::new(), Vec::new());
    let mut direct = OccupancyMap::new(MapSettings::default()).unwrap();
    for i in 0..4 {
        let t = look_at(
            &Point3::new(0.3 * f64::from(i), 0.0, 1.2),
            &Point3::new(4.0, 0.5 * f64::from(i), 0.5),
        );
        let depth = cam.render_frame(&world, &t, i as u64);
        // 16-bit PNG in units of 1/5000 m, as TUM stores it.
        let raw: Image<u16> = depth.map(|d| (f64::from(*d) * 5000.0).round().min(65535.0) as u16);
        let name = format!("depth/{i}.png");
        png_io::write_png_gray16(&dir.path().join(&name), &raw).unwrap();
        let stamp = Timestamp::from_nanos(1_000_000_000 + i64::from(i) * 33_333_333);
        files.push((stamp, name));
        // Ground truth at the frame time and 5 ms later (interpolation is exercised).
        poses.push(StampedPose {
            timestamp: stamp,
            t_w_b: t,
        });
        poses.push(StampedPose {
            timestamp: Timestamp::from_nanos(stamp.as_nanos() + 5_000_000),
            t_w_b: t,
        });
        let quantised = raw.map(|v| f32::from(*v) * (1.0 / 5000.0) as f32);
        let _ = direct.integrate(&quantised, &camera, &t).unwrap();
    }
    // One frame without a pose nearby is skipped.
    files.push((Timestamp::from_nanos(9_000_000_000), "depth/0.png".into()));
    write_tum_file_list(dir.path().join("depth.txt"), &files).unwrap();
    write_tum_trajectory(dir.path().join("groundtruth.txt"), &poses).unwrap();
    let options = TumOptions {
        depth_scale: 5000.0,
        fx: camera.fx,
        fy: camera.fy,
        cx: camera.cx,
        cy: camera.cy,
        ..TumOptions::default()
    };
    let mut map = OccupancyMap::new(MapSettings::default()).unwrap();
    let stats = integrate_tum_folder(dir.path(), &options, &mut map).unwrap();
    assert_eq!(stats.len(), 5);
    assert!(
        stats[..4]
            .iter()
            .all(|s| s.integrate_ms.is_some() && s.changed_blocks > 0)
    );
    assert!(stats[4].integrate_ms.is_none());
    assert_eq!(map, direct);
    // The progress counts every frame, the skipped one too, against the folder's total.
    let mut calls = Vec::new();
    let mut again = OccupancyMap::new(MapSettings::default()).unwrap();
    integrate_tum_folder_with_progress(dir.path(), &options, &mut again, |done, total| {
        calls.push((done, total));
    })
    .unwrap();
    assert_eq!(calls, (0..=5).map(|k| (k, 5)).collect::<Vec<_>>());
    assert_eq!(again, direct);
    // Missing files are errors.
    assert!(integrate_tum_folder(dir.path().join("nope"), &options, &mut map).is_err());
}
