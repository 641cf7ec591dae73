//! Microsoft 7-Scenes style depth folders: `frame-XXXXXX.depth.png` (16-bit millimetres, `0`
//! and `65535` invalid) beside `frame-XXXXXX.pose.txt` (a 4 x 4 camera-to-world matrix, row
//! major, metres), and the depth intrinsics.
//!
//! ```no_run
//! use sensor_types::seven_scenes::SevenScenes;
//! let seq = SevenScenes::open("../shared/data/7scenes_depth")?;
//! let first = &seq.frames()[0];
//! let depth = seq.read_depth(first)?; // metres, invalid pixels 0.0
//! let centre = nalgebra::Point2::new(320.0, 240.0);
//! let world_point = seq.camera().unproject_depth(&centre, 2.0).map(|p| first.t_w_c * p);
//! # Ok::<(), sensor_types::DatasetError>(())
//! ```
//!
//! The frames may sit in the folder itself or in its `data/` subfolder (both layouts are in
//! use). The intrinsics come from `camera-intrinsics.txt` in either place, as a 3 x 3 matrix
//! or as `fx fy cx cy` on one line ([`read_intrinsics`]); without that file the commonly used
//! 7-Scenes depth intrinsics (fx = fy = 585, cx = 320, cy = 240) are taken, with a warning.
//! Frames are numbered at the Kinect's 30 Hz, so a frame's timestamp is its number / 30 s.

use std::fs;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::error::DatasetError;
use crate::text::{data_lines, parse_f64};
use crate::{DepthImage, PinholeCamera, Timestamp, png_io};

/// The 16-bit depth the 7-Scenes PNGs use for "invalid", besides `0`.
pub const INVALID_DEPTH_MM: u16 = u16::MAX;

/// The depth intrinsics commonly used with 7-Scenes (fx, fy, cx, cy in pixels).
pub const DEFAULT_INTRINSICS: [f64; 4] = [585.0, 585.0, 320.0, 240.0];

/// One depth frame of a [`SevenScenes`] folder.
#[derive(Clone, Debug, PartialEq)]
pub struct SevenScenesFrame {
    /// The frame's number, from its file name.
    pub index: u32,
    /// `index / 30` s.
    pub timestamp: Timestamp,
    /// The depth PNG.
    pub depth_path: PathBuf,
    /// Camera-to-world pose, the file's rotation made orthonormal (the nearest rotation).
    pub t_w_c: Isometry3<f64>,
    /// How far the file's rotation part was from a rotation (largest entry of `R^T R - I`).
    pub orthonormality_error: f64,
}

/// A 7-Scenes style depth folder: frames sorted by number, poses read, intrinsics known.
#[derive(Clone, Debug)]
pub struct SevenScenes {
    camera: PinholeCamera,
    frames: Vec<SevenScenesFrame>,
}

/// The intrinsics `[fx, fy, cx, cy]` (pixels) in a text file: either a 3 x 3 matrix
/// `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` over three lines, or `fx fy cx cy` on one line.
/// `#` comments and blank lines are ignored; a matrix with skew or a last row other than
/// `0 0 1` is an error.
pub fn read_intrinsics(path: impl AsRef<Path>) -> Result<[f64; 4], DatasetError> {
    let path = path.as_ref();
    let text = fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    parse_intrinsics(path, &text)
}

/// [`read_intrinsics`] on text already read (`path` is only used in errors).
pub fn parse_intrinsics(path: &Path, text: &str) -> Result<[f64; 4], DatasetError> {
    let mut rows: Vec<(usize, Vec<f64>)> = Vec::new();
    for (line, content) in data_lines(text) {
        let values = content
            .split_whitespace()
            .map(|f| parse_f64(path, line, f))
            .collect::<Result<Vec<f64>, _>>()?;
        rows.push((line, values));
    }
    let k = match rows.as_slice() {
        [(_, one)] if one.len() == 4 => [one[0], one[1], one[2], one[3]],
        [(_, r0), (_, r1), (l2, r2)] if r0.len() == 3 && r1.len() == 3 && r2.len() == 3 => {
            if !near(&[r0[1], r1[0]], &[0.0, 0.0]) {
                return Err(DatasetError::parse(
                    path,
                    1,
                    "the intrinsic matrix has skew or off-diagonal focal terms; only pinhole \
                     matrices [[fx 0 cx] [0 fy cy] [0 0 1]] are supported",
                ));
            }
            if !near(r2, &[0.0, 0.0, 1.0]) {
                return Err(DatasetError::parse(
                    path,
                    *l2,
                    format!("the intrinsic matrix's last row is {r2:?}, expected 0 0 1"),
                ));
            }
            [r0[0], r1[1], r0[2], r1[2]]
        }
        _ => {
            let line = rows.first().map_or(1, |(l, _)| *l);
            return Err(DatasetError::parse(
                path,
                line,
                format!(
                    "expected `fx fy cx cy` on one line or a 3 x 3 matrix, found {} lines of {:?} numbers",
                    rows.len(),
                    rows.iter().map(|(_, r)| r.len()).collect::<Vec<_>>()
                ),
            ));
        }
    };
    if !(k[0] > 0.0 && k[1] > 0.0) {
        return Err(DatasetError::parse(
            path,
            1,
            format!("focal lengths {} and {} must be positive", k[0], k[1]),
        ));
    }
    Ok(k)
}

/// Parses a 4 x 4 camera-to-world matrix (row major, 16 numbers over any lines; `path` is only
/// used in errors), making its rotation orthonormal. Returns the pose and how far the rotation
/// part was from a rotation (largest entry of `R^T R - I`). Errors: not 16 finite numbers, a
/// last row other than `0 0 0 1`, or a rotation part that is not within 0.05 of a proper
/// rotation.
pub fn parse_pose_matrix(path: &Path, text: &str) -> Result<(Isometry3<f64>, f64), DatasetError> {
    let mut v = Vec::with_capacity(16);
    for (line, content) in data_lines(text) {
        for f in content.split_whitespace() {
            v.push(parse_f64(path, line, f)?);
        }
    }
    if v.len() != 16 {
        return Err(DatasetError::parse(
            path,
            1,
            format!("expected a 4 x 4 matrix (16 numbers), found {}", v.len()),
        ));
    }
    let last = [v[12], v[13], v[14], v[15]];
    if !near(&last, &[0.0, 0.0, 0.0, 1.0]) {
        return Err(DatasetError::parse(
            path,
            4,
            format!("the pose's last row is {last:?}, expected 0 0 0 1"),
        ));
    }
    let m = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let error = (m.transpose() * m - Matrix3::identity()).abs().max();
    if !(error < 0.05 && m.determinant() > 0.0) {
        return Err(DatasetError::parse(
            path,
            1,
            format!(
                "the pose's rotation part is not a rotation (R^T R - I up to {error:.3}, det {:.3})",
                m.determinant()
            ),
        ));
    }
    // The nearest rotation (nalgebra's iteration towards the polar factor, from the identity).
    let r = Rotation3::from_matrix_eps(&m, 1e-12, 100, Rotation3::identity());
    let pose = Isometry3::from_parts(
        Translation3::from(Vector3::new(v[3], v[7], v[11])),
        UnitQuaternion::from_rotation_matrix(&r),
    );
    Ok((pose, error))
}

/// Entry by entry within 1e-9 (a file's `0` may be written `0.000000e+00` or `-0`).
fn near(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-9)
}

/// `frame-XXXXXX.depth.png` → `XXXXXX`.
fn frame_number(name: &str) -> Option<u32> {
    name.strip_prefix("frame-")?
        .strip_suffix(".depth.png")?
        .parse()
        .ok()
}

impl SevenScenes {
    /// Whether `folder` (or its `data/`) holds 7-Scenes depth frames.
    #[must_use]
    pub fn is_seven_scenes(folder: impl AsRef<Path>) -> bool {
        let folder = folder.as_ref();
        [folder.to_path_buf(), folder.join("data")]
            .iter()
            .filter_map(|d| fs::read_dir(d).ok())
            .flatten()
            .filter_map(Result::ok)
            .any(|e| frame_number(&e.file_name().to_string_lossy()).is_some())
    }

    /// Opens a folder: lists the depth frames, reads every pose and the intrinsics. A frame
    /// whose pose file is missing is an error naming it (a pose is what places the frame).
    pub fn open(folder: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let folder = folder.as_ref();
        // The frames' folder: `data/` when it holds frames, else the folder itself.
        let holds_frames = |d: &Path| {
            fs::read_dir(d).is_ok_and(|entries| {
                entries
                    .filter_map(Result::ok)
                    .any(|e| frame_number(&e.file_name().to_string_lossy()).is_some())
            })
        };
        let data = if holds_frames(&folder.join("data")) {
            folder.join("data")
        } else {
            folder.to_path_buf()
        };
        let mut numbered: Vec<(u32, PathBuf)> = fs::read_dir(&data)
            .map_err(|e| DatasetError::io(&data, e))?
            .filter_map(Result::ok)
            .filter_map(|e| frame_number(&e.file_name().to_string_lossy()).map(|n| (n, e.path())))
            .collect();
        if numbered.is_empty() {
            return Err(DatasetError::parse(
                &data,
                0,
                "no `frame-XXXXXX.depth.png` files: not a 7-Scenes folder",
            ));
        }
        numbered.sort();
        let mut frames = Vec::with_capacity(numbered.len());
        for (index, depth_path) in numbered {
            // The pose file beside it, named as it is (however many digits).
            let name = depth_path
                .file_name()
                .map(|n| n.to_string_lossy().replace(".depth.png", ".pose.txt"))
                .unwrap_or_default();
            let pose_path = data.join(name);
            let text =
                fs::read_to_string(&pose_path).map_err(|e| DatasetError::io(&pose_path, e))?;
            let (t_w_c, orthonormality_error) = parse_pose_matrix(&pose_path, &text)?;
            frames.push(SevenScenesFrame {
                index,
                timestamp: Timestamp::from_nanos(i64::from(index) * 1_000_000_000 / 30),
                depth_path,
                t_w_c,
                orthonormality_error,
            });
        }
        let intrinsics = [
            folder.join("camera-intrinsics.txt"),
            data.join("camera-intrinsics.txt"),
        ]
        .into_iter()
        .find(|p| p.is_file());
        let [fx, fy, cx, cy] = match intrinsics {
            Some(path) => read_intrinsics(path)?,
            None => {
                log::warn!(
                    "{}: no camera-intrinsics.txt, using the usual 7-Scenes depth intrinsics {:?}",
                    folder.display(),
                    DEFAULT_INTRINSICS
                );
                DEFAULT_INTRINSICS
            }
        };
        // The image size from the first frame's header.
        let first = png_io::read_png_gray16(&frames[0].depth_path)?;
        let camera = PinholeCamera::ideal(first.width(), first.height(), fx, fy, cx, cy);
        Ok(Self { camera, frames })
    }

    /// The depth camera (the first frame's size, the folder's intrinsics, no distortion).
    #[must_use]
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// The frames, by number.
    #[must_use]
    pub fn frames(&self) -> &[SevenScenesFrame] {
        &self.frames
    }

    /// A frame's depth in metres; `0` and [`INVALID_DEPTH_MM`] become `0.0` (invalid). A frame
    /// of another size than the first is an error.
    pub fn read_depth(&self, frame: &SevenScenesFrame) -> Result<DepthImage, DatasetError> {
        let raw = png_io::read_png_gray16(&frame.depth_path)?;
        if (raw.width(), raw.height()) != (self.camera.width, self.camera.height) {
            return Err(DatasetError::parse(
                &frame.depth_path,
                0,
                format!(
                    "{} x {} pixels where the first frame has {} x {}",
                    raw.width(),
                    raw.height(),
                    self.camera.width,
                    self.camera.height
                ),
            ));
        }
        Ok(millimetres_to_metres(&raw))
    }
}

/// 16-bit millimetres to metres, `0` and [`INVALID_DEPTH_MM`] to `0.0` (invalid).
#[must_use]
pub fn millimetres_to_metres(raw: &crate::Image<u16>) -> DepthImage {
    raw.map(|v| match *v {
        0 | INVALID_DEPTH_MM => 0.0,
        mm => f32::from(mm) * 1e-3,
    })
}

#[cfg(test)]
// Exact comparisons: the values are parsed from short decimal literals the tests write.
#[allow(clippy::float_cmp)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("k.txt")
    }

    #[test]
    fn intrinsics_as_a_matrix_or_one_line() {
        let m = "585 0 320\n0 586 240\n0 0 1\n";
        assert_eq!(
            parse_intrinsics(p(), m).unwrap(),
            [585.0, 586.0, 320.0, 240.0]
        );
        let tab = "5.850000e+02\t0.0\t3.2e2\n0\t585\t240\n0\t0\t1\n";
        assert_eq!(
            parse_intrinsics(p(), tab).unwrap(),
            [585.0, 585.0, 320.0, 240.0]
        );
        let line = "# fx fy cx cy\n525 525 319.5 239.5\n";
        assert_eq!(
            parse_intrinsics(p(), line).unwrap(),
            [525.0, 525.0, 319.5, 239.5]
        );
        for bad in [
            "585 1 320\n0 585 240\n0 0 1\n",
            "585 0 320\n0 585 240\n0 0 2\n",
            "585 0 320\n0 585 240\n",
            "585 585 320\n",
            "-585 585 320 240\n",
            "585 0 x\n0 585 240\n0 0 1\n",
            "",
        ] {
            let err = parse_intrinsics(p(), bad).unwrap_err().to_string();
            assert!(err.starts_with("k.txt:"), "{bad:?}: {err}");
        }
    }

    #[test]
    fn a_pose_matrix_is_made_orthonormal() {
        // A rotation of 0.3 rad about z with a 2e-4 perturbation, as 7-Scenes files have.
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.3);
        let m = r.matrix() + Matrix3::new(2e-4, 0.0, 0.0, 0.0, -1e-4, 0.0, 0.0, 0.0, 0.0);
        let text = format!(
            "{} {} {} 1.5\n{} {} {} -2\n{} {} {} 0.25\n0 0 0 1\n",
            m[(0, 0)],
            m[(0, 1)],
            m[(0, 2)],
            m[(1, 0)],
            m[(1, 1)],
            m[(1, 2)],
            m[(2, 0)],
            m[(2, 1)],
            m[(2, 2)]
        );
        let (pose, err) = parse_pose_matrix(p(), &text).unwrap();
        assert!(err > 1e-4 && err < 5e-4, "{err}");
        let q = pose.rotation.to_rotation_matrix();
        assert!(
            (q.matrix().transpose() * q.matrix() - Matrix3::identity())
                .abs()
                .max()
                < 1e-12
        );
        assert!(q.angle_to(&r) < 3e-4);
        assert_eq!(pose.translation.vector, Vector3::new(1.5, -2.0, 0.25));
        for bad in [
            "1 0 0 0\n0 1 0 0\n0 0 1 0\n",
            "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n",
            "1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n",
            "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
            "1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n",
        ] {
            assert!(parse_pose_matrix(p(), bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn both_invalid_values_become_invalid_depth() {
        let raw = crate::Image::from_vec(4, 1, vec![0, 1234, INVALID_DEPTH_MM, 65534]).unwrap();
        let d = millimetres_to_metres(&raw);
        assert_eq!(d.get(0, 0), Some(&0.0));
        assert!((d.get(1, 0).unwrap() - 1.234).abs() < 1e-6);
        assert_eq!(d.get(2, 0), Some(&0.0));
        assert!((d.get(3, 0).unwrap() - 65.534).abs() < 1e-3);
    }

    #[test]
    fn a_folder_is_opened_in_either_layout() {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        fs::create_dir(&data).unwrap();
        for (i, mm) in [(4u32, 1500u16), (2, 2000)] {
            let img =
                crate::Image::from_vec(3, 2, vec![mm, 0, INVALID_DEPTH_MM, mm, mm, mm]).unwrap();
            png_io::write_png_gray16(&data.join(format!("frame-{i:06}.depth.png")), &img).unwrap();
            fs::write(
                data.join(format!("frame-{i:06}.pose.txt")),
                format!("1 0 0 {i}\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"),
            )
            .unwrap();
        }
        // No intrinsics file: the usual ones.
        let seq = SevenScenes::open(dir.path()).unwrap();
        assert!(SevenScenes::is_seven_scenes(dir.path()));
        assert_eq!(seq.frames().len(), 2);
        assert_eq!(seq.frames()[0].index, 2);
        assert_eq!(
            seq.frames()[1].timestamp,
            Timestamp::from_nanos(133_333_333)
        );
        assert_eq!(seq.frames()[1].t_w_c.translation.vector.x, 4.0);
        assert_eq!((seq.camera().width, seq.camera().height), (3, 2));
        assert_eq!(seq.camera().fx, 585.0);
        let d = seq.read_depth(&seq.frames()[0]).unwrap();
        assert_eq!(d.get(1, 0), Some(&0.0));
        assert_eq!(d.get(2, 0), Some(&0.0));
        assert!((d.get(0, 1).unwrap() - 2.0).abs() < 1e-6);
        // The intrinsics file in the folder itself wins; frames in the folder work too.
        fs::write(
            dir.path().join("camera-intrinsics.txt"),
            "500 0 1\n0 510 1\n0 0 1\n",
        )
        .unwrap();
        assert_eq!(SevenScenes::open(dir.path()).unwrap().camera().fy, 510.0);
        let flat = SevenScenes::open(&data).unwrap();
        assert_eq!(flat.frames().len(), 2);
        // A missing pose names its file.
        fs::remove_file(data.join("frame-000004.pose.txt")).unwrap();
        let err = SevenScenes::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains("frame-000004.pose.txt"), "{err}");
        assert!(!SevenScenes::is_seven_scenes(dir.path().join("nothing")));
    }

    /// The shared real frames, when present (CI has them; a user's clone does not).
    #[test]
    fn the_real_folder_is_read() {
        let folder =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/7scenes_depth");
        if !folder.is_dir() {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "CI=true but {} is missing",
                folder.display()
            );
            eprintln!(
                "skipped: {} is absent (it is beside the checkout in CI)",
                folder.display()
            );
            return;
        }
        let seq = SevenScenes::open(&folder).unwrap();
        assert_eq!(seq.frames().len(), 300);
        assert_eq!(seq.frames()[0].index, 200);
        assert_eq!(seq.frames()[299].index, 798);
        let c = seq.camera();
        assert_eq!(
            [c.fx, c.fy, c.cx, c.cy, c.width as f64, c.height as f64],
            [585.0, 585.0, 320.0, 240.0, 640.0, 480.0]
        );
        let worst = seq
            .frames()
            .iter()
            .map(|f| f.orthonormality_error)
            .fold(0.0, f64::max);
        assert!(worst > 1e-5 && worst < 1e-3, "{worst}");
        // frame-000234 holds 12 pixels at 65535: all invalid once read.
        let f = seq.frames().iter().find(|f| f.index == 234).unwrap();
        let raw = png_io::read_png_gray16(&f.depth_path).unwrap();
        let n_invalid_raw = raw
            .as_slice()
            .iter()
            .filter(|v| **v == INVALID_DEPTH_MM)
            .count();
        assert_eq!(n_invalid_raw, 12);
        let d = seq.read_depth(f).unwrap();
        assert!(d.as_slice().iter().all(|v| *v < 3.7));
        // The TUM poses file agrees with the matrices.
        let tum = crate::tum::read_tum_trajectory(folder.join("poses.txt")).unwrap();
        assert_eq!(tum.len(), 300);
        for (a, b) in tum.iter().zip(seq.frames()) {
            assert!((a.timestamp.secs_since(b.timestamp)).abs() < 1e-6);
            assert!((a.t_w_b.translation.vector - b.t_w_c.translation.vector).norm() < 1e-7);
            assert!(a.t_w_b.rotation.angle_to(&b.t_w_c.rotation) < 5e-4);
        }
    }
}
