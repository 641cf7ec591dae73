//! TUM RGB-D / TUM-VI style text files: trajectories and file lists.
//!
//! - Trajectory: one pose per line, `timestamp tx ty tz qx qy qz qw` (seconds, metres,
//!   Hamilton quaternion, `t_w_b`), `#` comments allowed.
//! - File list (`depth.txt`, `rgb.txt`): `timestamp filename` per line.
//!
//! Timestamps are written with 9 decimals and parsed exactly (no float rounding), also in
//! scientific notation. The `parse_*` / `read_*` functions fail on a malformed line; their
//! `_with` variants skip it (with a warning, into a [`SkippedRow`] list) unless
//! [`ReadOptions::strict`].

use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use nalgebra::{Isometry3, Quaternion};

use crate::Timestamp;
use crate::error::DatasetError;
use crate::text::{ReadOptions, SkippedRow, parse_f64s, parse_rows, pose_from};

/// A timed pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StampedPose {
    /// Time.
    pub timestamp: Timestamp,
    /// Pose of the body in the world.
    pub t_w_b: Isometry3<f64>,
}

fn parse_ts(path: &Path, line: usize, s: &str) -> Result<Timestamp, DatasetError> {
    Timestamp::parse_decimal_secs(s).ok_or_else(|| {
        DatasetError::parse(path, line, format!("`{s}` is not a timestamp in seconds"))
    })
}

/// Parses a TUM trajectory text (`path` is only used in errors); a malformed line is an error.
pub fn parse_tum_trajectory(path: &Path, text: &str) -> Result<Vec<StampedPose>, DatasetError> {
    parse_tum_trajectory_with(path, text, ReadOptions::STRICT, &mut Vec::new())
}

/// [`parse_tum_trajectory`] under `options`: malformed lines skipped into `skipped` unless
/// strict.
pub fn parse_tum_trajectory_with(
    path: &Path,
    text: &str,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Vec<StampedPose>, DatasetError> {
    parse_rows(path, text, options, skipped, |line, content| {
        let f: Vec<&str> = content.split_whitespace().collect();
        if f.len() != 8 {
            return Err(DatasetError::parse(
                path,
                line,
                format!("expected 8 fields, found {}", f.len()),
            ));
        }
        let timestamp = parse_ts(path, line, f[0])?;
        let v: [f64; 7] = parse_f64s(path, line, &f[1..])?;
        Ok(StampedPose {
            timestamp,
            t_w_b: pose_from(
                path,
                line,
                [v[0], v[1], v[2]],
                Quaternion::new(v[6], v[3], v[4], v[5]),
            )?,
        })
    })
}

/// Formats a TUM trajectory.
#[must_use]
pub fn format_tum_trajectory(poses: &[StampedPose]) -> String {
    let mut s = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for p in poses {
        let t = p.t_w_b.translation.vector;
        let q = p.t_w_b.rotation.quaternion();
        let _ = writeln!(
            s,
            "{} {} {} {} {} {} {} {}",
            p.timestamp.to_decimal_secs(),
            t.x,
            t.y,
            t.z,
            q.i,
            q.j,
            q.k,
            q.w
        );
    }
    s
}

/// Reads a TUM trajectory file; a malformed line is an error.
pub fn read_tum_trajectory(path: impl AsRef<Path>) -> Result<Vec<StampedPose>, DatasetError> {
    read_tum_trajectory_with(path, ReadOptions::STRICT, &mut Vec::new())
}

/// [`read_tum_trajectory`] under `options`: malformed lines skipped into `skipped` unless
/// strict.
pub fn read_tum_trajectory_with(
    path: impl AsRef<Path>,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Vec<StampedPose>, DatasetError> {
    let path = path.as_ref();
    let text = fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    parse_tum_trajectory_with(path, &text, options, skipped)
}

/// Writes a TUM trajectory file.
pub fn write_tum_trajectory(
    path: impl AsRef<Path>,
    poses: &[StampedPose],
) -> Result<(), DatasetError> {
    let path = path.as_ref();
    fs::write(path, format_tum_trajectory(poses)).map_err(|e| DatasetError::io(path, e))
}

/// Parses a TUM file list (`timestamp filename`); a malformed line is an error.
pub fn parse_tum_file_list(
    path: &Path,
    text: &str,
) -> Result<Vec<(Timestamp, String)>, DatasetError> {
    parse_tum_file_list_with(path, text, ReadOptions::STRICT, &mut Vec::new())
}

/// [`parse_tum_file_list`] under `options`: malformed lines skipped into `skipped` unless
/// strict.
pub fn parse_tum_file_list_with(
    path: &Path,
    text: &str,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Vec<(Timestamp, String)>, DatasetError> {
    parse_rows(path, text, options, skipped, |line, content| {
        let f: Vec<&str> = content.split_whitespace().collect();
        if f.len() != 2 {
            return Err(DatasetError::parse(
                path,
                line,
                format!("expected `timestamp filename`, found {} fields", f.len()),
            ));
        }
        Ok((parse_ts(path, line, f[0])?, f[1].to_string()))
    })
}

/// Reads a TUM file list; a malformed line is an error.
pub fn read_tum_file_list(
    path: impl AsRef<Path>,
) -> Result<Vec<(Timestamp, String)>, DatasetError> {
    read_tum_file_list_with(path, ReadOptions::STRICT, &mut Vec::new())
}

/// [`read_tum_file_list`] under `options`.
pub fn read_tum_file_list_with(
    path: impl AsRef<Path>,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Vec<(Timestamp, String)>, DatasetError> {
    let path = path.as_ref();
    let text = fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    parse_tum_file_list_with(path, &text, options, skipped)
}

/// Writes a TUM file list (file names must not contain whitespace).
pub fn write_tum_file_list(
    path: impl AsRef<Path>,
    entries: &[(Timestamp, String)],
) -> Result<(), DatasetError> {
    let path = path.as_ref();
    let mut s = String::from("# timestamp filename\n");
    for (t, name) in entries {
        if name.is_empty() || name.contains(char::is_whitespace) {
            return Err(DatasetError::parse(
                path,
                0,
                format!("file name `{name}` is empty or has whitespace"),
            ));
        }
        let _ = writeln!(s, "{} {name}", t.to_decimal_secs());
    }
    fs::write(path, s).map_err(|e| DatasetError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use proptest::prelude::*;

    #[test]
    fn trajectory_round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let poses: Vec<StampedPose> = (0..20)
            .map(|i| StampedPose {
                timestamp: Timestamp::from_nanos(1_403_715_273_262_142_976 + i * 50_000_123),
                t_w_b: Isometry3::new(
                    Vector3::new(0.1 * i as f64, -2.0, 1.0 / 3.0),
                    Vector3::new(0.3, -0.1 * i as f64, 0.7),
                ),
            })
            .collect();
        let path = dir.path().join("traj.txt");
        write_tum_trajectory(&path, &poses).unwrap();
        let back = read_tum_trajectory(&path).unwrap();
        assert_eq!(back.len(), poses.len());
        for (a, b) in poses.iter().zip(&back) {
            assert_eq!(a.timestamp, b.timestamp);
            assert!((a.t_w_b.translation.vector - b.t_w_b.translation.vector).norm() == 0.0);
            assert!(a.t_w_b.rotation.angle_to(&b.t_w_b.rotation) < 1e-12);
        }
    }

    #[test]
    fn file_list_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let entries = vec![
            (
                Timestamp::from_nanos(1_000_000_001),
                "depth/1.png".to_string(),
            ),
            (
                Timestamp::from_nanos(2_500_000_000),
                "depth/2.png".to_string(),
            ),
        ];
        let path = dir.path().join("depth.txt");
        write_tum_file_list(&path, &entries).unwrap();
        assert_eq!(read_tum_file_list(&path).unwrap(), entries);
        assert!(write_tum_file_list(&path, &[(Timestamp::ZERO, "a b.png".into())]).is_err());
    }

    #[test]
    fn malformed_lines_give_line_numbers() {
        let p = Path::new("mem");
        let err =
            parse_tum_trajectory(p, "# c\n1.0 0 0 0 0 0 0 1\n2.0 0 0 x 0 0 0 1\n").unwrap_err();
        assert!(matches!(err, DatasetError::Parse { line: 3, .. }), "{err}");
        let err = parse_tum_trajectory(p, "1.0 0 0 0 0 0 0 0\n").unwrap_err();
        assert!(matches!(err, DatasetError::Parse { line: 1, .. }), "{err}");
        assert!(parse_tum_file_list(p, "1.0\n").is_err());
        assert!(read_tum_trajectory("/nonexistent/traj.txt").is_err());
    }

    proptest! {
        #[test]
        fn garbage_never_panics(s in "(.{0,30}\n){0,5}") {
            let _ = parse_tum_trajectory(Path::new("g"), &s);
            let _ = parse_tum_file_list(Path::new("g"), &s);
        }

        #[test]
        fn numeric_garbage_never_panics(v in proptest::collection::vec(proptest::num::f64::ANY, 8)) {
            let line: Vec<String> = v.iter().map(|x| x.to_string()).collect();
            let _ = parse_tum_trajectory(Path::new("g"), &line.join(" "));
        }
    }
}
