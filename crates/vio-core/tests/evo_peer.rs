//! `vio_core::eval` against evo (Grupp, "evo: Python package for the evaluation of odometry
//! and SLAM", github.com/MichaelGrupp/evo), a real peer, on the same TUM files: the ATE after
//! SE(3) Umeyama alignment and the RPE over 1 s (all pairs), translation and rotation.
//!
//! Needs `TELEOP_PYTHON`, a Python with `evo` (`.ci/run` makes that venv from PyPI): without
//! it the test says it skips, and fails when `CI=true`.

// Tests unwrap and report: a failure is a test failure.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stderr)]

use std::process::Command;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sensor_types::tum::{read_tum_trajectory, write_tum_trajectory};
use sensor_types::{StampedPose, Timestamp};
use vio_core::eval::{Alignment, ate, rpe};

/// evo's figures for the two files: ATE translation RMSE (m) and rotation RMSE (rad) after
/// SE(3) alignment, RPE translation RMSE (m) and rotation RMSE (rad) over `delta` frames,
/// all pairs.
const EVO_SCRIPT: &str = r#"
import sys
from evo.tools import file_interface
from evo.core import metrics, sync
ref = file_interface.read_tum_trajectory_file(sys.argv[1])
est = file_interface.read_tum_trajectory_file(sys.argv[2])
delta = int(sys.argv[3])
ref, est = sync.associate_trajectories(ref, est, max_diff=0.001)
est.align(ref, correct_scale=False)
out = []
for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_rad):
    ape = metrics.APE(relation)
    ape.process_data((ref, est))
    out.append(ape.get_statistic(metrics.StatisticsType.rmse))
for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_rad):
    rpe = metrics.RPE(relation, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=True)
    rpe.process_data((ref, est))
    out.append(rpe.get_statistic(metrics.StatisticsType.rmse))
print(" ".join(repr(float(v)) for v in out))
"#;

/// A Python with evo, or `None` (with the reason) when there is none.
fn python_with_evo() -> Option<String> {
    let ci = std::env::var("CI").as_deref() == Ok("true");
    let Ok(python) = std::env::var("TELEOP_PYTHON") else {
        assert!(
            !ci,
            "CI=true but TELEOP_PYTHON is not set: .ci/run makes the venv with evo"
        );
        eprintln!("skipped: TELEOP_PYTHON (a Python with evo) is not set");
        return None;
    };
    let ok = Command::new(&python)
        .args(["-c", "import evo.core.metrics"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(!ci, "CI=true but {python} cannot import evo");
        eprintln!("skipped: {python} cannot import evo");
        return None;
    }
    Some(python)
}

/// 20 Hz ground truth along a 3-D curve with turns, and an estimate in another frame with a
/// random-walk drift in position and rotation.
fn trajectories(seed: u64) -> (Vec<StampedPose>, Vec<StampedPose>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let frame = Isometry3::from_parts(
        Translation3::new(1.5, -0.7, 0.3),
        UnitQuaternion::from_euler_angles(0.1, -0.2, 1.1),
    );
    let (mut drift_p, mut drift_r) = (Vector3::zeros(), Vector3::zeros());
    let mut truth = Vec::new();
    let mut estimate = Vec::new();
    for k in 0..300 {
        let t = f64::from(k) * 0.05;
        let p = Vector3::new(
            2.0 * (0.3 * t).sin(),
            1.5 * (0.2 * t).cos(),
            0.5 * (0.5 * t).sin(),
        );
        let q = UnitQuaternion::from_euler_angles(0.2 * (0.7 * t).sin(), 0.1 * t.cos(), 0.4 * t);
        let timestamp = Timestamp::from_nanos(1_000_000_000 + i64::from(k) * 50_000_000);
        let t_w_b = Isometry3::from_parts(Translation3::from(p), q);
        truth.push(StampedPose { timestamp, t_w_b });
        for i in 0..3 {
            drift_p[i] += rng.random_range(-0.002..0.002);
            drift_r[i] += rng.random_range(-0.0005..0.0005);
        }
        let noisy = Isometry3::from_parts(
            Translation3::from(p + drift_p),
            UnitQuaternion::from_scaled_axis(drift_r) * q,
        );
        estimate.push(StampedPose {
            timestamp,
            t_w_b: frame * noisy,
        });
    }
    (truth, estimate)
}

#[test]
fn eval_agrees_with_evo_on_the_same_files() {
    let Some(python) = python_with_evo() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    for seed in [1, 2, 3] {
        let (truth, estimate) = trajectories(seed);
        let (gt_path, est_path) = (dir.path().join("gt.txt"), dir.path().join("est.txt"));
        write_tum_trajectory(&gt_path, &truth).unwrap();
        write_tum_trajectory(&est_path, &estimate).unwrap();
        // Both read the files, not our values in memory.
        let (gt, est) = (
            read_tum_trajectory(&gt_path).unwrap(),
            read_tum_trajectory(&est_path).unwrap(),
        );
        let a = ate(&est, &gt, Alignment::Se3, 1_000_000).unwrap();
        // 1 s at 20 Hz: 20 frames (the timestamps are exactly 50 ms apart).
        let r = rpe(&est, &gt, 1.0, 1_000_000).unwrap();
        let output = Command::new(&python)
            .args(["-c", EVO_SCRIPT])
            .arg(&gt_path)
            .arg(&est_path)
            .arg("20")
            .output()
            .unwrap();
        assert!(
            output.status.success(),
            "evo failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        let evo: Vec<f64> = String::from_utf8_lossy(&output.stdout)
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect();
        let ours = [
            a.rmse_m,
            a.rotation_rmse_rad,
            r.translation_rmse_m,
            r.rotation_rmse_rad,
        ];
        eprintln!("seed {seed}: ours {ours:?}, evo {evo:?}");
        assert_eq!(evo.len(), 4);
        // The ATE and RPE are millimetres here: agreement within 1e-9 (m, rad; the issue
        // asks 0.1 mm) is agreement of the definitions, association and alignment included.
        assert!(a.rmse_m > 0.005 && r.translation_rmse_m > 0.001, "{ours:?}");
        for (k, (o, e)) in ours.iter().zip(&evo).enumerate() {
            assert!((o - e).abs() < 1e-9, "figure {k}: ours {o}, evo {e}");
        }
        assert_eq!(r.pairs, 280);
    }
}
