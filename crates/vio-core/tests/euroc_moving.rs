//! The image odometry on real hand-held motion: EuRoC MH_01's moving excerpt
//! (`../shared/data/euroc_mh01_moving`, 138 stereo pairs, 3.0 m of path, up to 16.5° of
//! rotation, an 8-column ground truth), and on a damaged copy of it. Skips with a message when
//! the data is absent, fails then if `CI=true`.

// Tests unwrap and report: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::{Path, PathBuf};

use sensor_types::{EurocDataset, StampedPose};
use vio_core::eval::{Alignment, ate};
use vio_core::{VioSettings, VisualInertialOdometry};

fn folder() -> Option<PathBuf> {
    let root =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/euroc_mh01_moving");
    if root.join("mav0").is_dir() {
        return Some(root);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "CI=true but the moving EuRoC excerpt is missing at {}",
        root.display()
    );
    eprintln!(
        "skipped: moving EuRoC excerpt not found at {}",
        root.display()
    );
    None
}

/// What a run gave: per stereo pair (time since the first pair, trusted), and the trajectory.
struct Run {
    frames: Vec<(f64, bool)>,
    trajectory: Vec<StampedPose>,
}

/// Runs the odometry over the dataset as the `euroc` example does: the IMU pushed up to the
/// first sample at or after each frame, then the frame.
fn run(ds: &EurocDataset) -> Run {
    let settings = VioSettings::from_euroc(ds).unwrap();
    let mut vio = VisualInertialOdometry::new(settings).unwrap();
    let (cam0, cam1) = (ds.cam0.as_ref().unwrap(), ds.cam1.as_ref().unwrap());
    let pairs = ds.stereo_pairs();
    let t0 = pairs[0].0;
    let mut imu = ds.imu.iter().peekable();
    let (mut frames, mut trajectory) = (Vec::new(), Vec::new());
    for &(t, i0, i1) in &pairs {
        while let Some(s) = imu.next_if(|s| s.timestamp <= t) {
            let _ = vio.push_imu(*s);
        }
        if let Some(s) = imu.next() {
            let _ = vio.push_imu(*s);
        }
        let out = vio.push_stereo_png(t, &cam0.frames[i0].path, &cam1.frames[i1].path);
        frames.push((t.secs_since(t0), out.is_trusted()));
        if let Some(s) = vio.state_at(t) {
            trajectory.push(StampedPose {
                timestamp: t,
                t_w_b: s.t_w_b,
            });
        }
    }
    Run { frames, trajectory }
}

fn ground_truth(ds: &EurocDataset) -> Vec<StampedPose> {
    ds.ground_truth
        .iter()
        .map(|g| StampedPose {
            timestamp: g.timestamp,
            t_w_b: g.t_w_b,
        })
        .collect()
}

#[test]
fn initialises_in_motion_and_tracks_every_later_frame_within_2_cm() {
    let Some(root) = folder() else { return };
    let ds = EurocDataset::read(&root).unwrap();
    let r = run(&ds);
    let first = r
        .frames
        .iter()
        .position(|(_, ok)| *ok)
        .expect("never tracked");
    let (t_init, _) = r.frames[first];
    let lost = r.frames[first..].iter().filter(|(_, ok)| !ok).count();
    // The ground truth is rounded to 10 µs: matched within 5 ms.
    let a = ate(&r.trajectory, &ground_truth(&ds), Alignment::Se3, 5_000_000).unwrap();
    let b = ate(
        &r.trajectory,
        &ground_truth(&ds),
        Alignment::PositionYaw,
        5_000_000,
    )
    .unwrap();
    eprintln!(
        "initialised {t_init:.2} s into the images (frame {first}), {lost} later frames not tracked; ATE SE(3) {:.4} m (max {:.4}) over {} poses, position + yaw {:.4} m",
        a.rmse_m, a.max_m, a.matched, b.rmse_m
    );
    assert!(t_init <= 1.0 + 1e-3, "initialised {t_init} s in");
    assert_eq!(lost, 0);
    assert_eq!(a.matched, r.frames.len() - first);
    assert!(a.rmse_m <= 0.02, "ATE {} m", a.rmse_m);
}

/// Copies `mav0` of `from` into `to` (files only, as they are).
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

#[test]
fn a_damaged_copy_gives_warnings_and_a_trajectory_for_the_usable_frames() {
    let Some(root) = folder() else { return };
    let dir = tempfile::tempdir().unwrap();
    let mav0 = dir.path().join("mav0");
    copy_tree(&root.join("mav0"), &mav0);
    let clean = EurocDataset::read(&root).unwrap();
    let names: Vec<PathBuf> = clean
        .cam0
        .as_ref()
        .unwrap()
        .frames
        .iter()
        .map(|f| f.path.clone())
        .collect();
    let file = |p: &Path| mav0.join("cam0/data").join(p.file_name().unwrap());
    // Two left images missing, one right image (2 s in, long before the IMU gap) truncated to
    // half its bytes.
    std::fs::remove_file(file(&names[60])).unwrap();
    std::fs::remove_file(file(&names[61])).unwrap();
    let right = mav0.join("cam1/data").join(names[40].file_name().unwrap());
    let bytes = std::fs::read(&right).unwrap();
    std::fs::write(&right, &bytes[..bytes.len() / 2]).unwrap();
    // The IMU: 0.2 s cut out after 4 s of images, a garbage line and a stray header.
    let imu_csv = mav0.join("imu0/data.csv");
    let text = std::fs::read_to_string(&imu_csv).unwrap();
    let t0 = clean.stereo_pairs()[0].0.as_nanos();
    let mut out = String::new();
    for (k, line) in text.lines().enumerate() {
        let t: Option<i64> = line.split(',').next().and_then(|f| f.parse().ok());
        if t.is_some_and(|t| (t0 + 4_000_000_000..t0 + 4_200_000_000).contains(&t)) {
            continue;
        }
        out.push_str(line);
        out.push('\n');
        if k == 500 {
            out.push_str("1403636590263560000,0.1,0.2,garbage\n");
        }
        if k == 700 {
            out.push_str("timestamp,w_x,w_y,w_z,a_x,a_y,a_z\n");
        }
    }
    std::fs::write(&imu_csv, out).unwrap();

    let ds = EurocDataset::read(dir.path()).unwrap();
    assert_eq!(ds.skipped.len(), 2, "{:?}", ds.skipped);
    assert!(ds.skipped.iter().all(|s| s.path.ends_with("imu0/data.csv")));
    assert_eq!(ds.cam0.as_ref().unwrap().skipped_missing, 2);
    assert_eq!(ds.stereo_pairs().len(), 136);
    let r = run(&ds);
    let tracked = r.frames.iter().filter(|(_, ok)| *ok).count();
    let after_gap = r.frames.iter().filter(|(t, ok)| *ok && *t > 4.2).count();
    eprintln!(
        "{} pairs, {tracked} tracked ({after_gap} after the IMU gap), {} poses",
        r.frames.len(),
        r.trajectory.len()
    );
    // The pair whose right image is truncated is not trusted, and the ones around it are.
    assert!(!r.frames[40].1);
    assert!(r.frames[39].1 && r.frames[41].1, "{:?}", &r.frames[38..43]);
    // Tracked before the damage, and again after the gap once re-initialised.
    assert!(r.frames.iter().filter(|(t, ok)| *ok && *t < 2.9).count() > 30);
    assert!(after_gap > 10, "{after_gap} frames tracked after the gap");
    let a = ate(&r.trajectory, &ground_truth(&ds), Alignment::Se3, 5_000_000).unwrap();
    eprintln!("ATE SE(3) over the usable frames {:.4} m", a.rmse_m);
    assert!(a.rmse_m.is_finite());
}
