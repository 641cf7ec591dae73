//! The `euroc` example as a user runs it: `--help` exits 0, a bad command line exits 2, and a
//! dataset with a listed image missing runs with the reader's warning on stderr.

// Test code: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::path::PathBuf;
use std::process::Command;

use nalgebra::{Isometry3, Vector3};
use sensor_types::{
    CameraCalibration, CameraId, EurocWriter, Image, ImuCalibration, ImuNoise, ImuSample,
    PinholeCamera, Timestamp,
};

/// The example's binary, which `cargo test` builds beside the test binaries. A test run that
/// did not build it (`cargo test --test euroc_cli` alone) skips, except in CI.
fn example() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let path = exe
        .parent()?
        .parent()?
        .join("examples")
        .join(format!("euroc{}", std::env::consts::EXE_SUFFIX));
    if path.is_file() {
        return Some(path);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "{} was not built",
        path.display()
    );
    eprintln!(
        "skipped: {} was not built (run `cargo test -p vio-core`)",
        path.display()
    );
    None
}

#[test]
fn help_and_a_bad_command_line() {
    let Some(exe) = example() else { return };
    let help = Command::new(&exe).arg("--help").output().unwrap();
    assert_eq!(help.status.code(), Some(0));
    let text = String::from_utf8_lossy(&help.stdout);
    for option in [
        "--out",
        "--timing",
        "--strict",
        "--ground-truth-out",
        "--figure",
        "--loop-closure",
        "<FOLDER>",
        "[default: traj.txt]",
    ] {
        assert!(text.contains(option), "{option} missing:\n{text}");
    }
    let bad = Command::new(&exe).arg("--frobnicate").output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--frobnicate"));
    let missing = Command::new(&exe).output().unwrap();
    assert_eq!(missing.status.code(), Some(2), "no folder given");
}

#[test]
fn a_missing_image_is_a_warning_on_stderr_not_a_failure() {
    let Some(exe) = example() else { return };
    let dir = tempfile::tempdir().unwrap();
    let mut w = EurocWriter::create(dir.path()).unwrap();
    let camera = PinholeCamera::d455_like().scaled(0.25);
    for (id, x) in [(CameraId::Cam0, 0.0), (CameraId::Cam1, 0.095)] {
        w.set_camera_calibration(
            id,
            CameraCalibration {
                camera,
                t_b_c: Isometry3::translation(x, 0.0, 0.0),
                rate_hz: 20.0,
            },
        );
    }
    w.set_imu_calibration(ImuCalibration {
        noise: ImuNoise::default(),
        t_b_s: Isometry3::identity(),
        rate_hz: 200.0,
    });
    for k in 0..200 {
        w.add_imu(ImuSample {
            timestamp: Timestamp::from_nanos(k * 5_000_000),
            gyro_rad_s: Vector3::zeros(),
            accel_m_s2: Vector3::new(0.0, 0.0, 9.81),
        });
    }
    let image = Image::new(camera.width, camera.height, 100u8);
    for k in 1..=10 {
        let t = Timestamp::from_nanos(k * 50_000_000);
        w.add_image(CameraId::Cam0, t, &image).unwrap();
        w.add_image(CameraId::Cam1, t, &image).unwrap();
    }
    w.finish().unwrap();
    // One listed image is gone.
    let gone = dir.path().join("mav0/cam0/data/250000000.png");
    std::fs::remove_file(&gone).unwrap();
    let out = dir.path().join("traj.txt");
    let loops = dir.path().join("loops");
    let run = Command::new(&exe)
        .arg(dir.path())
        .arg("--out")
        .arg(&out)
        .arg("--loop-closure")
        .arg(&loops)
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    assert!(
        stderr.contains("250000000.png") && stderr.contains("missing; skipped"),
        "the reader's warning: {stderr}"
    );
    assert!(out.is_file());
    // The loop closer's files, written with their headers even when nothing closed.
    let closures = std::fs::read_to_string(loops.join("loop_closures.csv")).unwrap();
    assert!(closures.starts_with("query,matched,"), "{closures}");
    assert!(loops.join("global.tum").is_file());
}
