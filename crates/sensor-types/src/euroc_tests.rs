//! Tests of the EuRoC reader/writer, against the real excerpt and synthetic round trips.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Vector3};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::euroc::{
    parse_camera_yaml, parse_ground_truth_csv, parse_image_csv, parse_imu_csv, parse_imu_yaml,
};
use crate::*;

/// The shared real excerpt, or `None` (with a note) when it is absent; fails under `CI=true`.
fn euroc_excerpt() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/euroc_v1_01_micro");
    if dir.join("mav0").is_dir() {
        return Some(dir);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "CI=true but the EuRoC excerpt is missing at {}",
        dir.display()
    );
    eprintln!("SKIPPED: EuRoC excerpt not found at {}", dir.display());
    None
}

const CAM_YAML: &str = "%YAML:1.0\nsensor_type: camera\nT_BS:\n  cols: 4\n  rows: 4\n  data: [1.0, 0.0, 0.0, 0.1,\n         0.0, 1.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,\n         0.0, 0.0, 0.0, 1.0]\nrate_hz: 20\nresolution: [752, 480]\ncamera_model: pinhole\nintrinsics: [458.654, 457.296, 367.215, 248.375]\ndistortion_model: radial-tangential\ndistortion_coefficients: [-0.28, 0.07, 0.0002, 1.7e-05]\n";

#[test]
fn reads_the_real_euroc_excerpt() {
    let Some(dir) = euroc_excerpt() else { return };
    let ds = EurocDataset::read(&dir).unwrap();
    let cam0 = ds.cam0.as_ref().unwrap();
    let cam1 = ds.cam1.as_ref().unwrap();
    // cam1 lists images beyond the excerpt: those rows are skipped, not an error.
    let listed_cam1 = std::fs::read_to_string(dir.join("mav0/cam1/data.csv"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .count();
    let png_cam1 = std::fs::read_dir(dir.join("mav0/cam1/data"))
        .unwrap()
        .count();
    assert_eq!(cam1.skipped_missing, listed_cam1 - png_cam1);
    assert_eq!(cam1.skipped_missing, 4);
    assert_eq!(cam0.skipped_missing, 0);
    assert_eq!(ds.stereo_pairs().len(), 95);
    assert_eq!(ds.imu.len(), 29_120);
    // Ground truth at 20 Hz over the sequence; first row at the first image.
    assert!(ds.ground_truth.len() > 2000);
    assert_eq!(ds.ground_truth[0].timestamp, cam0.frames[0].timestamp);
    let dt = ds.ground_truth[1]
        .timestamp
        .secs_since(ds.ground_truth[0].timestamp);
    assert!((dt - 0.05).abs() < 1e-3, "{dt}");
    // IMU at 200 Hz, monotonic.
    assert!(ds.imu.windows(2).all(|w| w[1].timestamp > w[0].timestamp));
    let span = ds.imu[ds.imu.len() - 1]
        .timestamp
        .secs_since(ds.imu[0].timestamp);
    assert!((span - 29_119.0 / 200.0).abs() < 0.1, "{span}");
    // Calibration.
    let c0 = cam0.calibration.as_ref().unwrap();
    assert_eq!((c0.camera.width, c0.camera.height), (752, 480));
    assert!(
        (c0.camera.fx - 458.654).abs() < 1e-12
            && (c0.camera.distortion.k1 + 0.28340811).abs() < 1e-12
    );
    let rig = ds.stereo_rig().unwrap();
    // The VI-sensor baseline is about 11 cm, almost along the left camera's x axis.
    assert!(
        (rig.baseline_m() - 0.11).abs() < 0.005,
        "{}",
        rig.baseline_m()
    );
    assert!(rig.t_l_r.translation.vector.x.abs() > 0.99 * rig.baseline_m());
    let imu = ds.imu_calibration.as_ref().unwrap();
    assert!((imu.noise.gyro_noise_density - 1.6968e-4).abs() < 1e-12);
    assert!((imu.noise.accel_random_walk - 3.0e-3).abs() < 1e-12);
    assert!((imu.rate_hz - 200.0).abs() < 1e-12);
    // Images load at the calibrated size and are not blank.
    let img = cam0.load(0).unwrap().unwrap();
    assert_eq!((img.width(), img.height()), (752, 480));
    let mean =
        img.as_slice().iter().map(|&v| f64::from(v)).sum::<f64>() / img.as_slice().len() as f64;
    assert!(mean > 10.0 && mean < 245.0);
    assert!(cam0.load(cam0.frames.len()).unwrap().is_none());
}

#[test]
fn real_excerpt_write_read_round_trip() {
    let Some(dir) = euroc_excerpt() else { return };
    let ds = EurocDataset::read(&dir).unwrap();
    let out = tempfile::tempdir().unwrap();
    let mut w = EurocWriter::create(out.path()).unwrap();
    let (c0, c1) = (ds.cam0.as_ref().unwrap(), ds.cam1.as_ref().unwrap());
    w.set_camera_calibration(CameraId::Cam0, c0.calibration.clone().unwrap());
    w.set_camera_calibration(CameraId::Cam1, c1.calibration.clone().unwrap());
    w.set_imu_calibration(ds.imu_calibration.clone().unwrap());
    for &(t, i, j) in ds.stereo_pairs().iter().take(3) {
        w.add_image(CameraId::Cam0, t, &c0.load(i).unwrap().unwrap())
            .unwrap();
        w.add_image(CameraId::Cam1, t, &c1.load(j).unwrap().unwrap())
            .unwrap();
    }
    ds.imu.iter().for_each(|m| w.add_imu(*m));
    ds.ground_truth.iter().for_each(|g| w.add_ground_truth(*g));
    w.finish().unwrap();
    let back = EurocDataset::read(out.path()).unwrap();
    assert_eq!(back.imu, ds.imu);
    assert_eq!(back.imu_calibration, ds.imu_calibration);
    for (a, b) in [(&back.cam0, c0), (&back.cam1, c1)] {
        let (a, b) = (
            a.as_ref().unwrap().calibration.as_ref().unwrap(),
            b.calibration.as_ref().unwrap(),
        );
        assert_eq!(a.camera, b.camera);
        assert!((a.rate_hz - b.rate_hz).abs() < 1e-12);
        assert!((a.t_b_c.to_homogeneous() - b.t_b_c.to_homogeneous()).norm() < 1e-12);
    }
    assert_eq!(back.stereo_pairs().len(), 3);
    assert_eq!(
        back.cam1.as_ref().unwrap().load(2).unwrap(),
        c1.load(ds.stereo_pairs()[2].2).unwrap()
    );
    assert_eq!(back.ground_truth.len(), ds.ground_truth.len());
    for (a, b) in ds.ground_truth.iter().zip(&back.ground_truth) {
        assert_eq!(a.timestamp, b.timestamp);
        assert!((a.t_w_b.translation.vector - b.t_w_b.translation.vector).norm() == 0.0);
        assert!(a.t_w_b.rotation.angle_to(&b.t_w_b.rotation) < 1e-9);
        assert_eq!(a.velocity_m_s, b.velocity_m_s);
    }
}

#[test]
fn synthetic_round_trip_and_missing_images() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let out = tempfile::tempdir().unwrap();
    let mut w = EurocWriter::create(out.path()).unwrap();
    let cam = PinholeCamera {
        distortion: RadialTangential {
            k1: -0.1,
            k2: 0.01,
            p1: 1e-4,
            p2: -2e-5,
        },
        ..PinholeCamera::d455_like()
    };
    let calib = CameraCalibration {
        camera: cam,
        t_b_c: Isometry3::new(Vector3::new(0.1, 0.0, -0.02), Vector3::new(-1.2, 0.1, 0.3)),
        rate_hz: 20.0,
    };
    w.set_camera_calibration(CameraId::Cam0, calib.clone());
    w.set_depth_calibration(calib.clone());
    let mut images = Vec::new();
    let mut depths = Vec::new();
    for k in 0..3 {
        let t = Timestamp::from_nanos(1_000_000_000 + k * 50_000_000);
        let img = Image::from_vec(16, 8, (0..128).map(|_| rng.random::<u8>()).collect()).unwrap();
        let depth = Image::from_vec(
            16,
            8,
            (0..128)
                .map(|i| {
                    if i % 7 == 0 {
                        0.0
                    } else if i % 11 == 0 {
                        20.0 // beyond what 16 bits hold at the default scale
                    } else {
                        rng.random_range(0.3f32..6.0)
                    }
                })
                .collect(),
        )
        .unwrap();
        w.add_image(CameraId::Cam0, t, &img).unwrap();
        w.add_depth(t, &depth).unwrap();
        images.push(img);
        depths.push(depth);
    }
    let samples: Vec<ImuSample> = (0..50)
        .map(|k| ImuSample {
            timestamp: Timestamp::from_nanos(k * 5_000_000),
            gyro_rad_s: Vector3::new(rng.random(), rng.random(), -rng.random::<f64>()),
            accel_m_s2: Vector3::new(rng.random(), 9.81, rng.random::<f64>() * 1e-7),
        })
        .collect();
    samples.iter().for_each(|s| w.add_imu(*s));
    w.finish().unwrap();
    let ds = EurocDataset::read(out.path()).unwrap();
    assert_eq!(ds.imu, samples);
    let cam0 = ds.cam0.as_ref().unwrap();
    assert_eq!(cam0.calibration.as_ref().unwrap().camera, cam);
    let t_back = cam0.calibration.as_ref().unwrap().t_b_c;
    assert!((t_back.to_homogeneous() - calib.t_b_c.to_homogeneous()).norm() < 1e-12);
    for (k, img) in images.iter().enumerate() {
        assert_eq!(cam0.load(k).unwrap().as_ref(), Some(img));
    }
    let depth = ds.depth.as_ref().unwrap();
    assert!((depth.depth_scale - euroc::DEFAULT_DEPTH_SCALE).abs() < 1e-12);
    for (k, d) in depths.iter().enumerate() {
        let back = depth.load(k).unwrap().unwrap();
        for (a, b) in d.as_slice().iter().zip(back.as_slice()) {
            if f64::from(*a) * euroc::DEFAULT_DEPTH_SCALE > f64::from(u16::MAX) {
                // Not representable: written invalid, not clamped to a fake surface.
                assert!(b.abs() < 1e-12, "{a} came back as {b}");
                continue;
            }
            assert!(
                (a - b).abs() <= 0.5 / euroc::DEFAULT_DEPTH_SCALE as f32 + 1e-6,
                "{a} vs {b}"
            );
            assert_eq!(*a == 0.0, *b == 0.0);
        }
    }
    // A listed image that disappears is skipped with a warning.
    std::fs::remove_file(&cam0.frames[1].path).unwrap();
    let ds2 = EurocDataset::read(out.path()).unwrap();
    assert_eq!(ds2.cam0.as_ref().unwrap().frames.len(), 2);
    assert_eq!(ds2.cam0.as_ref().unwrap().skipped_missing, 1);
    // A corrupt PNG is an error, not a panic.
    std::fs::write(&cam0.frames[0].path, b"\x89PNG garbage").unwrap();
    assert!(matches!(
        ds2.cam0.as_ref().unwrap().load(0),
        Err(DatasetError::Png { .. })
    ));
    // Not a dataset.
    assert!(matches!(
        EurocDataset::read(out.path().join("mav0/cam0")),
        Err(DatasetError::NotADataset { .. })
    ));
}

#[test]
fn malformed_files_give_specific_errors() {
    let p = Path::new("x");
    assert!(matches!(
        parse_imu_csv(p, "#h\n1,2,3\n"),
        Err(DatasetError::Parse { line: 2, .. })
    ));
    assert!(matches!(
        parse_imu_csv(p, "1,0,0,0,0,0,nan\n"),
        Err(DatasetError::Parse { line: 1, .. })
    ));
    assert!(matches!(
        parse_imu_csv(p, "1.5,0,0,0,0,0,0\n"),
        Err(DatasetError::Parse { line: 1, .. })
    ));
    assert!(matches!(
        parse_image_csv(p, "12,../../etc/passwd\n"),
        Err(DatasetError::Parse { .. })
    ));
    assert!(matches!(
        parse_ground_truth_csv(p, "1,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0\n"),
        Err(DatasetError::Parse { .. })
    ));
    assert!(parse_camera_yaml(p, CAM_YAML).is_ok());
    assert!(matches!(
        parse_camera_yaml(p, "%YAML:1.0\n: : [\n"),
        Err(DatasetError::Yaml { .. })
    ));
    assert!(matches!(
        parse_camera_yaml(
            p,
            &CAM_YAML.replace("intrinsics: [458.654, ", "intrinsics: [")
        ),
        Err(DatasetError::BadField {
            field: "intrinsics",
            ..
        })
    ));
    assert!(matches!(
        parse_camera_yaml(p, &CAM_YAML.replace("data: [1.0,", "data: [2.0,")),
        Err(DatasetError::InvalidCalibration { .. })
    ));
    assert!(matches!(
        parse_camera_yaml(p, &CAM_YAML.replace("458.654", "-458.654")),
        Err(DatasetError::InvalidCalibration { .. })
    ));
    assert!(matches!(
        parse_camera_yaml(p, &CAM_YAML.replace("[752, 480]", "[752.5, 480]")),
        Err(DatasetError::BadField {
            field: "resolution",
            ..
        })
    ));
    assert!(matches!(
        parse_imu_yaml(p, CAM_YAML),
        Err(DatasetError::BadField {
            field: "gyroscope_noise_density",
            ..
        })
    ));
    assert!(matches!(
        parse_camera_yaml(p, "- a\n- b\n"),
        Err(DatasetError::Yaml { .. })
    ));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn garbage_csv_never_panics(s in "([0-9a-z,.\\-# ]{0,40}\n){0,6}") {
        let p = Path::new("g");
        let _ = parse_imu_csv(p, &s);
        let _ = parse_ground_truth_csv(p, &s);
        let _ = parse_image_csv(p, &s);
    }

    #[test]
    fn mutated_yaml_never_panics(pos in 0usize..CAM_YAML.len(), len in 0usize..20, junk in "[\\[\\]{}:,\\-a-z0-9 \n%]{0,10}") {
        let mut s: String = CAM_YAML.to_string();
        let start = pos.min(s.len());
        let end = (start + len).min(s.len());
        if s.is_char_boundary(start) && s.is_char_boundary(end) {
            s.replace_range(start..end, &junk);
        }
        let _ = parse_camera_yaml(Path::new("g"), &s);
        let _ = parse_imu_yaml(Path::new("g"), &s);
    }

    #[test]
    fn arbitrary_text_yaml_never_panics(s in ".{0,200}") {
        let _ = parse_camera_yaml(Path::new("g"), &s);
    }
}

#[test]
fn distortion_coefficients_without_a_model_name_are_read() {
    let p = Path::new("cam0/sensor.yaml");
    let without_model = CAM_YAML.replace("distortion_model: radial-tangential\n", "");
    let with = parse_camera_yaml(p, CAM_YAML).unwrap();
    let without = parse_camera_yaml(p, &without_model).unwrap();
    assert_eq!(with.camera.distortion, without.camera.distortion);
    assert!(without.camera.distortion.k1 < -0.27);
}

/// The shared moving excerpt (8-column ground truth), or `None` with a note; fails under
/// `CI=true`.
fn moving_excerpt() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/euroc_mh01_moving");
    if dir.join("mav0").is_dir() {
        return Some(dir);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "CI=true but the moving EuRoC excerpt is missing at {}",
        dir.display()
    );
    eprintln!(
        "SKIPPED: moving EuRoC excerpt not found at {}",
        dir.display()
    );
    None
}

#[test]
fn reads_the_moving_excerpt_with_its_8_column_ground_truth() {
    let Some(dir) = moving_excerpt() else { return };
    let ds = EurocDataset::read_with(&dir, ReadOptions::STRICT).unwrap();
    assert!(ds.skipped.is_empty());
    assert_eq!(ds.stereo_pairs().len(), 138);
    assert_eq!(ds.imu.len(), 1771);
    assert_eq!(ds.ground_truth.len(), 1771);
    let g = &ds.ground_truth[0];
    assert_eq!(
        g.timestamp,
        Timestamp::from_nanos(1_403_636_587_763_560_000)
    );
    assert!(g.velocity_m_s.is_none() && g.gyro_bias_rad_s.is_none());
    // Quaternions given to 6 decimals come out normalised.
    assert!((g.t_w_b.rotation.quaternion().norm() - 1.0).abs() < 1e-12);
    // Written back, the pose-only ground truth stays 8 columns and reads the same.
    let out = tempfile::tempdir().unwrap();
    let mut w = EurocWriter::create(out.path()).unwrap();
    ds.ground_truth.iter().for_each(|g| w.add_ground_truth(*g));
    w.finish().unwrap();
    let text =
        std::fs::read_to_string(out.path().join("mav0/state_groundtruth_estimate0/data.csv"))
            .unwrap();
    assert_eq!(text.lines().nth(1).unwrap().split(',').count(), 8);
    let back = EurocDataset::read_with(out.path(), ReadOptions::STRICT).unwrap();
    assert_eq!(back.ground_truth.len(), 1771);
    assert_eq!(back.ground_truth[5].timestamp, ds.ground_truth[5].timestamp);
}

/// A small dataset as text files in `dir`, returned with its `mav0`.
fn write_files(dir: &Path, files: &[(&str, &str)]) -> PathBuf {
    for (name, text) in files {
        let path = dir.join("mav0").join(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }
    dir.join("mav0")
}

#[test]
fn real_world_variants_are_read() {
    // CRLF, trailing commas, a timestamp in scientific notation, a 17-column ground truth,
    // Leica positions.
    let dir = tempfile::tempdir().unwrap();
    let imu = "#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\r\n\
               1403636587763560000,0.1,0.2,0.3,9.8,0.0,0.1,\r\n\
               1.40363658776856e18,0.1,0.2,0.3,9.8,0.0,0.1\r\n";
    let gt = "#t,px,py,pz,qw,qx,qy,qz,vx,vy,vz,bgx,bgy,bgz,bax,bay,baz\n\
              1000,1,2,3,1,0,0,0,0,0,0,0,0,0,0,0,0\n\
              2000,1,2,3,0.7071068,0.7071068,0,0,0.5,0,0,0.01,0,0,0,0,0.1\n";
    let leica = "#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m]\n1000,4.5,1.5,0.25\n";
    write_files(
        dir.path(),
        &[
            ("imu0/data.csv", imu),
            ("state_groundtruth_estimate0/data.csv", gt),
            ("leica0/data.csv", leica),
        ],
    );
    let ds = EurocDataset::read_with(dir.path(), ReadOptions::STRICT).unwrap();
    assert_eq!(ds.imu.len(), 2);
    assert_eq!(
        ds.imu[1].timestamp,
        Timestamp::from_nanos(1_403_636_587_768_560_000)
    );
    assert!((ds.imu[0].accel_m_s2.z - 0.1).abs() < 1e-15);
    assert_eq!(ds.ground_truth.len(), 2);
    assert_eq!(ds.ground_truth[0].velocity_m_s, Some(Vector3::zeros()));
    assert_eq!(
        ds.ground_truth[1].velocity_m_s,
        Some(Vector3::new(0.5, 0.0, 0.0))
    );
    assert_eq!(
        ds.ground_truth[1].accel_bias_m_s2,
        Some(Vector3::new(0.0, 0.0, 0.1))
    );
    assert!((ds.ground_truth[1].t_w_b.rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
    assert_eq!(ds.leica.len(), 1);
    assert_eq!(ds.leica[0].position_m, Vector3::new(4.5, 1.5, 0.25));
}

#[test]
fn malformed_rows_are_skipped_and_counted_or_fail_when_strict() {
    let dir = tempfile::tempdir().unwrap();
    // Line 3 is truncated, line 4 a stray header, line 6 has a word for a number.
    let imu = "#timestamp,w,w,w,a,a,a\n\
               1000,0,0,0,9.8,0,0\n\
               2000,0,0,0,9.8\n\
               timestamp,w_x,w_y,w_z,a_x,a_y,a_z\n\
               3000,0,0,0,9.8,0,0\n\
               4000,0,zero,0,9.8,0,0\n\
               5000,0,0,0,9.8,0,0\n";
    let cam = "#timestamp,filename\n1000,1000.png\n2000\n";
    let mav0 = write_files(
        dir.path(),
        &[("imu0/data.csv", imu), ("cam0/data.csv", cam)],
    );
    std::fs::create_dir_all(mav0.join("cam0/data")).unwrap();
    crate::png_io::write_png_gray8(&mav0.join("cam0/data/1000.png"), &Image::new(4, 3, 9u8))
        .unwrap();
    let ds = EurocDataset::read(dir.path()).unwrap();
    let times: Vec<i64> = ds.imu.iter().map(|s| s.timestamp.as_nanos()).collect();
    assert_eq!(times, vec![1000, 3000, 5000]);
    assert_eq!(ds.cam0.as_ref().unwrap().frames.len(), 1);
    let lines: Vec<(String, usize)> = ds
        .skipped
        .iter()
        .map(|s| {
            (
                s.path.file_name().unwrap().to_string_lossy().into_owned(),
                s.line,
            )
        })
        .collect();
    assert_eq!(lines.len(), 4, "{:?}", ds.skipped);
    assert!(ds.skipped.iter().all(|s| s.path.ends_with("data.csv")));
    let imu_lines: Vec<usize> = ds
        .skipped
        .iter()
        .filter(|s| s.path.parent().unwrap().ends_with("imu0"))
        .map(|s| s.line)
        .collect();
    assert_eq!(imu_lines, vec![3, 4, 6]);
    assert!(ds.skipped.iter().any(|s| s.reason.contains("expected 7")));
    // Strict: the first bad line is the error, naming file and line.
    let err = EurocDataset::read_with(dir.path(), ReadOptions::STRICT)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("data.csv:3:") || err.contains("data.csv:3"),
        "{err}"
    );
}

#[test]
fn tum_files_are_read_leniently_too() {
    use crate::tum::{parse_tum_trajectory, parse_tum_trajectory_with};
    let p = Path::new("traj.txt");
    let text = "# t x y z qx qy qz qw\r\n\
                1.5 0 0 0 0 0 0 1\r\n\
                2.0 0 0\r\n\
                2.5e0 1 0 0 0 0 0 1\r\n";
    assert!(parse_tum_trajectory(p, text).is_err());
    let mut skipped = Vec::new();
    let poses = parse_tum_trajectory_with(p, text, ReadOptions::default(), &mut skipped).unwrap();
    assert_eq!(poses.len(), 2);
    assert_eq!(poses[1].timestamp, Timestamp::from_nanos(2_500_000_000));
    assert_eq!(skipped.len(), 1);
    assert_eq!(skipped[0].line, 3);
}

#[test]
fn a_ground_truth_file_keeps_one_layout_and_a_bom_is_not_a_row() {
    use crate::euroc::parse_ground_truth_csv_with;
    let p = Path::new("gt.csv");
    // A 17-column file with one row cut after 8 fields and one with two trailing commas.
    let full = "1,0,0,0,1,0,0,0,0.1,0,0,0,0,0,0,0,0";
    let text = format!("\u{feff}#t,...\n{full}\n2,0,0,0,1,0,0,0\n{full},,\n");
    let mut skipped = Vec::new();
    let rows = parse_ground_truth_csv_with(p, &text, ReadOptions::default(), &mut skipped).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(skipped.len(), 1);
    assert_eq!(skipped[0].line, 3);
    assert!(
        skipped[0].reason.contains("expected 17"),
        "{:?}",
        skipped[0]
    );
    // A pose-only file: 17 fields later are as wrong.
    let text = format!("1,0,0,0,1,0,0,0\n{full}\n");
    assert!(parse_ground_truth_csv(p, &text).is_err());
    assert_eq!(
        parse_ground_truth_csv(p, "1,0,0,0,1,0,0,0,\n")
            .unwrap()
            .len(),
        1
    );
}
