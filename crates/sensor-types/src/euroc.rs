//! EuRoC/ASL dataset folders: reader and writer.
//!
//! Layout (`root/mav0/...`):
//! - `cam0/`, `cam1/`: `data.csv` (`#timestamp [ns],filename`), `data/<ts>.png` (8-bit gray),
//!   `sensor.yaml` (`T_BS`, `resolution`, `intrinsics` fu fv cu cv, `distortion_coefficients`).
//! - `imu0/`: `data.csv` (ts, gyro xyz rad/s, accel xyz m/s^2), `sensor.yaml` (noise densities).
//! - `state_groundtruth_estimate0/data.csv`: ts, p xyz, q wxyz, v xyz, gyro bias, accel bias
//!   (17 columns), or ts, p xyz, q wxyz only (8 columns, as some published copies have it).
//! - `leica0/data.csv`: ts, p xyz of the Leica prism (EuRoC's Vicon-less sequences), if present.
//! - `depth/` (our extension, like a camera): 16-bit PNGs, value = depth_m * `depth_scale_factor`
//!   (in its `sensor.yaml`, default 5000 as in TUM RGB-D), 0 = invalid.
//!
//! Rows whose image file is missing are skipped with a `log` warning, not an error. Malformed
//! rows (a truncated line, a stray header, a number that is not one) are too, unless
//! [`ReadOptions::strict`]; [`EurocDataset::skipped`] lists them. Lines may end in CRLF, rows in
//! a trailing comma, and nanosecond timestamps may be written in scientific notation (read
//! exactly).

use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Vector3};

use crate::camera::{PinholeCamera, RadialTangential, StereoRig};
use crate::error::DatasetError;
use crate::image::{DepthImage, GrayImage, Image};
use crate::imu::{ImuNoise, ImuSample};
use crate::png_io;
use crate::text::{
    ReadOptions, SkippedRow, csv_fields, csv_fields_of, parse_f64s, parse_ns, parse_rows, pose_from,
};
use crate::{Timestamp, yaml};

/// Default scale of depth PNGs: one unit = 0.2 mm (TUM RGB-D convention).
pub const DEFAULT_DEPTH_SCALE: f64 = 5000.0;

/// A camera's calibration as in an EuRoC `sensor.yaml`.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraCalibration {
    /// Intrinsics and distortion.
    pub camera: PinholeCamera,
    /// Pose of the camera in the body frame (`T_BS`, `p_b = t_b_c * p_c`).
    pub t_b_c: Isometry3<f64>,
    /// Frame rate, Hz.
    pub rate_hz: f64,
}

/// An IMU's calibration as in an EuRoC `sensor.yaml`.
#[derive(Clone, Debug, PartialEq)]
pub struct ImuCalibration {
    /// Noise densities and random walks.
    pub noise: ImuNoise,
    /// Pose of the IMU in the body frame (`T_BS`).
    pub t_b_s: Isometry3<f64>,
    /// Sample rate, Hz.
    pub rate_hz: f64,
}

/// One listed image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ImageEntry {
    /// Capture time.
    pub timestamp: Timestamp,
    /// Absolute path of the PNG.
    pub path: PathBuf,
}

/// A camera folder: calibration (if `sensor.yaml` exists) and the frames whose PNG exists.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraStream {
    /// Calibration, when the folder has a `sensor.yaml`.
    pub calibration: Option<CameraCalibration>,
    /// Frames in file order, only those whose image exists.
    pub frames: Vec<ImageEntry>,
    /// Rows of `data.csv` skipped because the image file is missing.
    pub skipped_missing: usize,
}

impl CameraStream {
    /// Loads frame `index` as an 8-bit image; `Ok(None)` if the index is out of range.
    pub fn load(&self, index: usize) -> Result<Option<GrayImage>, DatasetError> {
        self.frames
            .get(index)
            .map(|f| png_io::read_png_gray8(&f.path))
            .transpose()
    }
}

/// The depth folder of our simulated datasets.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthStream {
    /// Calibration of the depth camera, when present.
    pub calibration: Option<CameraCalibration>,
    /// Depth units per metre in the PNGs.
    pub depth_scale: f64,
    /// Frames whose image exists.
    pub frames: Vec<ImageEntry>,
    /// Rows skipped because the image file is missing.
    pub skipped_missing: usize,
}

impl DepthStream {
    /// Loads frame `index` as depth in metres (0 = invalid); `Ok(None)` if out of range.
    pub fn load(&self, index: usize) -> Result<Option<DepthImage>, DatasetError> {
        let Some(f) = self.frames.get(index) else {
            return Ok(None);
        };
        let raw = png_io::read_png_gray16(&f.path)?;
        let scale = self.depth_scale;
        Ok(Some(raw.map(|&v| (f64::from(v) / scale) as f32)))
    }
}

/// One ground-truth state (EuRoC `state_groundtruth_estimate0`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundTruthState {
    /// Time.
    pub timestamp: Timestamp,
    /// Pose of the body in the world (`p_w = t_w_b * p_b`).
    pub t_w_b: Isometry3<f64>,
    /// Velocity in the world frame, m/s (`None` in an 8-column file).
    pub velocity_m_s: Option<Vector3<f64>>,
    /// Gyroscope bias, rad/s (`None` in an 8-column file).
    pub gyro_bias_rad_s: Option<Vector3<f64>>,
    /// Accelerometer bias, m/s^2 (`None` in an 8-column file).
    pub accel_bias_m_s2: Option<Vector3<f64>>,
}

/// One position of the Leica laser tracker's prism (EuRoC `leica0`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LeicaPosition {
    /// Time.
    pub timestamp: Timestamp,
    /// The prism's position in the tracker's frame, m.
    pub position_m: Vector3<f64>,
}

/// An EuRoC/ASL dataset read from disk. Sensors whose folder is absent are `None` / empty.
#[derive(Clone, Debug, PartialEq)]
pub struct EurocDataset {
    /// The `mav0` folder.
    pub mav0: PathBuf,
    /// Left camera.
    pub cam0: Option<CameraStream>,
    /// Right camera.
    pub cam1: Option<CameraStream>,
    /// Depth camera (simulated datasets).
    pub depth: Option<DepthStream>,
    /// IMU samples in file order.
    pub imu: Vec<ImuSample>,
    /// IMU calibration, when `imu0/sensor.yaml` exists.
    pub imu_calibration: Option<ImuCalibration>,
    /// Ground truth states.
    pub ground_truth: Vec<GroundTruthState>,
    /// Leica prism positions, when `leica0/` exists.
    pub leica: Vec<LeicaPosition>,
    /// Rows skipped as malformed (never any under [`ReadOptions::strict`]); rows whose image is
    /// missing are counted in [`CameraStream::skipped_missing`] instead.
    pub skipped: Vec<SkippedRow>,
}

fn read_text(path: &Path) -> Result<String, DatasetError> {
    fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))
}

/// Parses a camera `sensor.yaml`.
pub fn parse_camera_yaml(path: &Path, text: &str) -> Result<CameraCalibration, DatasetError> {
    let doc = yaml::load(path, text)?;
    let t_b_c = yaml::t_bs(path, &doc)?;
    let res = yaml::f64_list(path, &doc, "resolution", 2)?;
    let k = yaml::f64_list(path, &doc, "intrinsics", 4)?;
    let d = match yaml::str_field(&doc, "distortion_model").as_deref() {
        // Coefficients are read whenever they are given, with or without the model's name
        // (radial-tangential is the only model the camera type holds).
        None | Some("radial-tangential" | "radtan" | "plumb_bob") => {
            if yaml::has_field(&doc, "distortion_coefficients") {
                yaml::f64_list(path, &doc, "distortion_coefficients", 4)?
            } else {
                vec![0.0; 4]
            }
        }
        Some(other) => {
            return Err(DatasetError::InvalidCalibration {
                path: path.to_path_buf(),
                message: format!("unsupported distortion model `{other}`"),
            });
        }
    };
    if let Some(model) = yaml::str_field(&doc, "camera_model")
        && model != "pinhole"
    {
        return Err(DatasetError::InvalidCalibration {
            path: path.to_path_buf(),
            message: format!("unsupported camera model `{model}`"),
        });
    }
    let dim = |v: f64| {
        if (1.0..=1e6).contains(&v) && v.fract() == 0.0 {
            Some(v as usize)
        } else {
            None
        }
    };
    let (Some(width), Some(height)) = (dim(res[0]), dim(res[1])) else {
        return Err(DatasetError::BadField {
            path: path.to_path_buf(),
            field: "resolution",
        });
    };
    let camera = PinholeCamera {
        width,
        height,
        fx: k[0],
        fy: k[1],
        cx: k[2],
        cy: k[3],
        distortion: RadialTangential {
            k1: d[0],
            k2: d[1],
            p1: d[2],
            p2: d[3],
        },
    };
    camera
        .validate()
        .map_err(|e| DatasetError::InvalidCalibration {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    let rate_hz = yaml::opt_f64_field(path, &doc, "rate_hz")?.unwrap_or(0.0);
    Ok(CameraCalibration {
        camera,
        t_b_c,
        rate_hz,
    })
}

/// Parses an IMU `sensor.yaml`.
pub fn parse_imu_yaml(path: &Path, text: &str) -> Result<ImuCalibration, DatasetError> {
    let doc = yaml::load(path, text)?;
    let t_b_s = yaml::t_bs(path, &doc)?;
    let noise = ImuNoise {
        gyro_noise_density: yaml::f64_field(path, &doc, "gyroscope_noise_density")?,
        gyro_random_walk: yaml::f64_field(path, &doc, "gyroscope_random_walk")?,
        accel_noise_density: yaml::f64_field(path, &doc, "accelerometer_noise_density")?,
        accel_random_walk: yaml::f64_field(path, &doc, "accelerometer_random_walk")?,
    };
    let rate_hz = yaml::f64_field(path, &doc, "rate_hz")?;
    Ok(ImuCalibration {
        noise,
        t_b_s,
        rate_hz,
    })
}

/// Parses an image list `data.csv` (`timestamp,filename`), without checking files; a
/// malformed row is an error.
pub fn parse_image_csv(path: &Path, text: &str) -> Result<Vec<(Timestamp, String)>, DatasetError> {
    parse_image_csv_with(path, text, ReadOptions::STRICT, &mut Vec::new())
}

/// [`parse_image_csv`] under `options`: malformed rows skipped into `skipped` unless strict.
pub fn parse_image_csv_with(
    path: &Path,
    text: &str,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Vec<(Timestamp, String)>, DatasetError> {
    parse_rows(path, text, options, skipped, |line, content| {
        let f = csv_fields(path, line, content, 2)?;
        let ts = parse_ns(path, line, f[0])?;
        if f[1].is_empty() || f[1].contains("..") || f[1].starts_with('/') {
            return Err(DatasetError::parse(
                path,
                line,
                format!("bad image file name `{}`", f[1]),
            ));
        }
        Ok((ts, f[1].to_string()))
    })
}

/// Parses an IMU `data.csv`; a malformed row is an error.
pub fn parse_imu_csv(path: &Path, text: &str) -> Result<Vec<ImuSample>, DatasetError> {
    parse_imu_csv_with(path, text, ReadOptions::STRICT, &mut Vec::new())
}

/// [`parse_imu_csv`] under `options`: malformed rows skipped into `skipped` unless strict.
pub fn parse_imu_csv_with(
    path: &Path,
    text: &str,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Vec<ImuSample>, DatasetError> {
    parse_rows(path, text, options, skipped, |line, content| {
        let f = csv_fields(path, line, content, 7)?;
        let timestamp = parse_ns(path, line, f[0])?;
        let v: [f64; 6] = parse_f64s(path, line, &f[1..])?;
        Ok(ImuSample {
            timestamp,
            gyro_rad_s: Vector3::new(v[0], v[1], v[2]),
            accel_m_s2: Vector3::new(v[3], v[4], v[5]),
        })
    })
}

/// Parses a ground-truth `data.csv`: 17 columns (orientation as w, x, y, z, then velocity and
/// biases) or 8 (pose only), the same in every row (the first good row decides); a malformed
/// row is an error. Quaternions are normalised.
pub fn parse_ground_truth_csv(
    path: &Path,
    text: &str,
) -> Result<Vec<GroundTruthState>, DatasetError> {
    parse_ground_truth_csv_with(path, text, ReadOptions::STRICT, &mut Vec::new())
}

/// [`parse_ground_truth_csv`] under `options`: malformed rows skipped into `skipped` unless
/// strict.
pub fn parse_ground_truth_csv_with(
    path: &Path,
    text: &str,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Vec<GroundTruthState>, DatasetError> {
    // The first good row says which layout the file has; a row of the other (a 17-column
    // row cut after 8 fields) is malformed.
    let mut columns: Option<usize> = None;
    parse_rows(path, text, options, skipped, |line, content| {
        let allowed: &[usize] = match columns {
            Some(17) => &[17],
            Some(_) => &[8],
            None => &[17, 8],
        };
        let f = csv_fields_of(path, line, content, allowed)?;
        let timestamp = parse_ns(path, line, f[0])?;
        let p: [f64; 7] = parse_f64s(path, line, &f[1..8])?;
        let t_w_b = pose_from(
            path,
            line,
            [p[0], p[1], p[2]],
            Quaternion::new(p[3], p[4], p[5], p[6]),
        )?;
        let (velocity_m_s, gyro_bias_rad_s, accel_bias_m_s2) = if f.len() == 17 {
            let m: [f64; 9] = parse_f64s(path, line, &f[8..])?;
            (
                Some(Vector3::new(m[0], m[1], m[2])),
                Some(Vector3::new(m[3], m[4], m[5])),
                Some(Vector3::new(m[6], m[7], m[8])),
            )
        } else {
            (None, None, None)
        };
        columns = Some(f.len());
        Ok(GroundTruthState {
            timestamp,
            t_w_b,
            velocity_m_s,
            gyro_bias_rad_s,
            accel_bias_m_s2,
        })
    })
}

/// Parses a Leica `leica0/data.csv` (`timestamp, p x, p y, p z`) under `options`.
pub fn parse_leica_csv_with(
    path: &Path,
    text: &str,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Vec<LeicaPosition>, DatasetError> {
    parse_rows(path, text, options, skipped, |line, content| {
        let f = csv_fields(path, line, content, 4)?;
        let timestamp = parse_ns(path, line, f[0])?;
        let p: [f64; 3] = parse_f64s(path, line, &f[1..])?;
        Ok(LeicaPosition {
            timestamp,
            position_m: Vector3::new(p[0], p[1], p[2]),
        })
    })
}

fn read_image_list(
    dir: &Path,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<(Vec<ImageEntry>, usize), DatasetError> {
    let csv = dir.join("data.csv");
    let rows = parse_image_csv_with(&csv, &read_text(&csv)?, options, skipped)?;
    let mut frames = Vec::with_capacity(rows.len());
    let mut skipped = 0;
    for (timestamp, name) in rows {
        let path = dir.join("data").join(&name);
        if path.is_file() {
            frames.push(ImageEntry { timestamp, path });
        } else {
            log::warn!(
                "{}: image {name} listed at {timestamp} is missing; skipped",
                csv.display()
            );
            skipped += 1;
        }
    }
    Ok((frames, skipped))
}

fn read_camera(
    dir: &Path,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Option<CameraStream>, DatasetError> {
    if !dir.is_dir() {
        return Ok(None);
    }
    let yaml_path = dir.join("sensor.yaml");
    let calibration = if yaml_path.is_file() {
        Some(parse_camera_yaml(&yaml_path, &read_text(&yaml_path)?)?)
    } else {
        None
    };
    let (frames, skipped_missing) = read_image_list(dir, options, skipped)?;
    Ok(Some(CameraStream {
        calibration,
        frames,
        skipped_missing,
    }))
}

fn read_depth(
    dir: &Path,
    options: ReadOptions,
    skipped: &mut Vec<SkippedRow>,
) -> Result<Option<DepthStream>, DatasetError> {
    if !dir.is_dir() {
        return Ok(None);
    }
    let yaml_path = dir.join("sensor.yaml");
    let (calibration, depth_scale) = if yaml_path.is_file() {
        let text = read_text(&yaml_path)?;
        let calib = parse_camera_yaml(&yaml_path, &text)?;
        let doc = yaml::load(&yaml_path, &text)?;
        let scale = yaml::opt_f64_field(&yaml_path, &doc, "depth_scale_factor")?
            .unwrap_or(DEFAULT_DEPTH_SCALE);
        if scale <= 0.0 {
            return Err(DatasetError::BadField {
                path: yaml_path,
                field: "depth_scale_factor",
            });
        }
        (Some(calib), scale)
    } else {
        (None, DEFAULT_DEPTH_SCALE)
    };
    let (frames, skipped_missing) = read_image_list(dir, options, skipped)?;
    Ok(Some(DepthStream {
        calibration,
        depth_scale,
        frames,
        skipped_missing,
    }))
}

impl EurocDataset {
    /// Reads a dataset from `path` (the folder holding `mav0/`, or `mav0/` itself), skipping
    /// malformed rows with a warning ([`Self::skipped`] lists them).
    pub fn read(path: impl AsRef<Path>) -> Result<Self, DatasetError> {
        Self::read_with(path, ReadOptions::default())
    }

    /// [`Self::read`] under `options` (`ReadOptions::STRICT`: a malformed row is an error).
    pub fn read_with(path: impl AsRef<Path>, options: ReadOptions) -> Result<Self, DatasetError> {
        let path = path.as_ref();
        let mut skipped = Vec::new();
        let mav0 = if path.join("mav0").is_dir() {
            path.join("mav0")
        } else if path.file_name().is_some_and(|n| n == "mav0") && path.is_dir() {
            path.to_path_buf()
        } else {
            return Err(DatasetError::NotADataset {
                path: path.to_path_buf(),
            });
        };
        let cam0 = read_camera(&mav0.join("cam0"), options, &mut skipped)?;
        let cam1 = read_camera(&mav0.join("cam1"), options, &mut skipped)?;
        let depth = read_depth(&mav0.join("depth"), options, &mut skipped)?;
        let imu_dir = mav0.join("imu0");
        let (imu, imu_calibration) = if imu_dir.is_dir() {
            let csv = imu_dir.join("data.csv");
            let samples = parse_imu_csv_with(&csv, &read_text(&csv)?, options, &mut skipped)?;
            let y = imu_dir.join("sensor.yaml");
            let calib = if y.is_file() {
                Some(parse_imu_yaml(&y, &read_text(&y)?)?)
            } else {
                None
            };
            (samples, calib)
        } else {
            (Vec::new(), None)
        };
        let gt_csv = mav0.join("state_groundtruth_estimate0").join("data.csv");
        let ground_truth = if gt_csv.is_file() {
            parse_ground_truth_csv_with(&gt_csv, &read_text(&gt_csv)?, options, &mut skipped)?
        } else {
            Vec::new()
        };
        let leica_csv = mav0.join("leica0").join("data.csv");
        let leica = if leica_csv.is_file() {
            parse_leica_csv_with(&leica_csv, &read_text(&leica_csv)?, options, &mut skipped)?
        } else {
            Vec::new()
        };
        if !skipped.is_empty() {
            log::warn!(
                "{}: {} malformed rows skipped",
                mav0.display(),
                skipped.len()
            );
        }
        Ok(Self {
            mav0,
            cam0,
            cam1,
            depth,
            imu,
            imu_calibration,
            ground_truth,
            leica,
            skipped,
        })
    }

    /// Stereo pairs: timestamps present (with an existing image) in both `cam0` and `cam1`,
    /// as `(timestamp, index in cam0, index in cam1)`.
    #[must_use]
    pub fn stereo_pairs(&self) -> Vec<(Timestamp, usize, usize)> {
        let (Some(c0), Some(c1)) = (&self.cam0, &self.cam1) else {
            return Vec::new();
        };
        let mut out = Vec::new();
        let mut j = 0;
        let mut right: Vec<(Timestamp, usize)> = c1
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| (f.timestamp, i))
            .collect();
        right.sort();
        let mut left: Vec<(Timestamp, usize)> = c0
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| (f.timestamp, i))
            .collect();
        left.sort();
        for (t, i) in left {
            while j < right.len() && right[j].0 < t {
                j += 1;
            }
            if j < right.len() && right[j].0 == t {
                out.push((t, i, right[j].1));
            }
        }
        out
    }

    /// The stereo rig from both cameras' calibrations, when both exist.
    #[must_use]
    pub fn stereo_rig(&self) -> Option<StereoRig> {
        let l = self.cam0.as_ref()?.calibration.as_ref()?;
        let r = self.cam1.as_ref()?.calibration.as_ref()?;
        Some(StereoRig::from_body_poses(
            l.camera, &l.t_b_c, r.camera, &r.t_b_c,
        ))
    }
}

/// Which camera folder an image goes to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraId {
    /// `cam0` (left).
    Cam0,
    /// `cam1` (right).
    Cam1,
}

/// Writes an EuRoC/ASL folder incrementally: images are written as they come, CSV and YAML
/// files by [`EurocWriter::finish`].
///
/// ```
/// use sensor_types::{CameraId, EurocDataset, EurocWriter, Image, Timestamp};
/// let dir = std::env::temp_dir().join(format!("euroc-doc-{}", std::process::id()));
/// let mut w = EurocWriter::create(&dir).unwrap();
/// w.add_image(CameraId::Cam0, Timestamp::from_nanos(1), &Image::new(8, 4, 128u8)).unwrap();
/// w.finish().unwrap();
/// let ds = EurocDataset::read(&dir).unwrap();
/// assert_eq!(ds.cam0.unwrap().frames.len(), 1);
/// std::fs::remove_dir_all(&dir).unwrap();
/// ```
#[derive(Debug)]
pub struct EurocWriter {
    mav0: PathBuf,
    cam_calibration: [Option<CameraCalibration>; 2],
    cam_rows: [Vec<Timestamp>; 2],
    depth_calibration: Option<CameraCalibration>,
    depth_rows: Vec<Timestamp>,
    depth_scale: f64,
    imu_calibration: Option<ImuCalibration>,
    imu: Vec<ImuSample>,
    ground_truth: Vec<GroundTruthState>,
}

fn create_dir(path: &Path) -> Result<(), DatasetError> {
    fs::create_dir_all(path).map_err(|e| DatasetError::io(path, e))
}

fn write_file(path: &Path, text: &str) -> Result<(), DatasetError> {
    fs::write(path, text).map_err(|e| DatasetError::io(path, e))
}

fn camera_yaml(comment: &str, c: &CameraCalibration, extra: &str) -> String {
    let cam = &c.camera;
    let d = &cam.distortion;
    format!(
        "%YAML:1.0\nsensor_type: camera\ncomment: {comment}\n\n{}\nrate_hz: {}\nresolution: [{}, {}]\ncamera_model: pinhole\nintrinsics: [{}, {}, {}, {}] #fu, fv, cu, cv\ndistortion_model: radial-tangential\ndistortion_coefficients: [{}, {}, {}, {}]\n{extra}",
        yaml::write_t_bs(&c.t_b_c),
        yaml::num(c.rate_hz),
        cam.width,
        cam.height,
        yaml::num(cam.fx),
        yaml::num(cam.fy),
        yaml::num(cam.cx),
        yaml::num(cam.cy),
        yaml::num(d.k1),
        yaml::num(d.k2),
        yaml::num(d.p1),
        yaml::num(d.p2),
    )
}

fn image_csv(rows: &[Timestamp]) -> String {
    let mut s = String::from("#timestamp [ns],filename\n");
    for t in rows {
        let _ = writeln!(s, "{t},{t}.png");
    }
    s
}

impl EurocWriter {
    /// Starts a dataset at `root` (creates `root/mav0`).
    pub fn create(root: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let mav0 = root.as_ref().join("mav0");
        create_dir(&mav0)?;
        Ok(Self {
            mav0,
            cam_calibration: [None, None],
            cam_rows: [Vec::new(), Vec::new()],
            depth_calibration: None,
            depth_rows: Vec::new(),
            depth_scale: DEFAULT_DEPTH_SCALE,
            imu_calibration: None,
            imu: Vec::new(),
            ground_truth: Vec::new(),
        })
    }

    /// The `mav0` folder being written.
    #[must_use]
    pub fn mav0(&self) -> &Path {
        &self.mav0
    }

    /// Sets a camera's calibration (written as its `sensor.yaml`).
    pub fn set_camera_calibration(&mut self, camera: CameraId, calibration: CameraCalibration) {
        self.cam_calibration[camera as usize] = Some(calibration);
    }

    /// Sets the depth camera's calibration.
    pub fn set_depth_calibration(&mut self, calibration: CameraCalibration) {
        self.depth_calibration = Some(calibration);
    }

    /// Sets the IMU calibration.
    pub fn set_imu_calibration(&mut self, calibration: ImuCalibration) {
        self.imu_calibration = Some(calibration);
    }

    /// Writes a grayscale image of a camera.
    pub fn add_image(
        &mut self,
        camera: CameraId,
        timestamp: Timestamp,
        image: &GrayImage,
    ) -> Result<(), DatasetError> {
        let name = match camera {
            CameraId::Cam0 => "cam0",
            CameraId::Cam1 => "cam1",
        };
        let dir = self.mav0.join(name).join("data");
        create_dir(&dir)?;
        png_io::write_png_gray8(&dir.join(format!("{timestamp}.png")), image)?;
        self.cam_rows[camera as usize].push(timestamp);
        Ok(())
    }

    /// Writes a depth image (metres; non-finite, negative or 0 = invalid; clamped to the
    /// 16-bit range).
    pub fn add_depth(
        &mut self,
        timestamp: Timestamp,
        depth: &DepthImage,
    ) -> Result<(), DatasetError> {
        let dir = self.mav0.join("depth").join("data");
        create_dir(&dir)?;
        let scale = self.depth_scale;
        let raw: Image<u16> = depth.map(|&d| {
            let units = f64::from(d) * scale;
            // Depths the 16-bit format cannot hold are written invalid (0), not clamped to a
            // fake surface at 65535 / scale.
            if d.is_finite() && d > 0.0 && units.round() <= f64::from(u16::MAX) {
                units.round() as u16
            } else {
                0
            }
        });
        png_io::write_png_gray16(&dir.join(format!("{timestamp}.png")), &raw)?;
        self.depth_rows.push(timestamp);
        Ok(())
    }

    /// Queues an IMU sample.
    pub fn add_imu(&mut self, sample: ImuSample) {
        self.imu.push(sample);
    }

    /// Queues a ground-truth state.
    pub fn add_ground_truth(&mut self, state: GroundTruthState) {
        self.ground_truth.push(state);
    }

    /// Writes the CSV and YAML files.
    pub fn finish(self) -> Result<(), DatasetError> {
        for (i, name) in ["cam0", "cam1"].iter().enumerate() {
            if self.cam_rows[i].is_empty() && self.cam_calibration[i].is_none() {
                continue;
            }
            let dir = self.mav0.join(name);
            create_dir(&dir.join("data"))?;
            write_file(&dir.join("data.csv"), &image_csv(&self.cam_rows[i]))?;
            if let Some(c) = &self.cam_calibration[i] {
                write_file(
                    &dir.join("sensor.yaml"),
                    &camera_yaml(&format!("simulated {name}"), c, ""),
                )?;
            }
        }
        if !self.depth_rows.is_empty() || self.depth_calibration.is_some() {
            let dir = self.mav0.join("depth");
            create_dir(&dir.join("data"))?;
            write_file(&dir.join("data.csv"), &image_csv(&self.depth_rows))?;
            if let Some(c) = &self.depth_calibration {
                let extra = format!(
                    "depth_scale_factor: {} # units per metre in the 16-bit PNGs\n",
                    yaml::num(self.depth_scale)
                );
                write_file(
                    &dir.join("sensor.yaml"),
                    &camera_yaml("simulated depth camera (aligned with cam0)", c, &extra),
                )?;
            }
        }
        if !self.imu.is_empty() || self.imu_calibration.is_some() {
            let dir = self.mav0.join("imu0");
            create_dir(&dir)?;
            let mut s = String::from(
                "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n",
            );
            for m in &self.imu {
                let (g, a) = (m.gyro_rad_s, m.accel_m_s2);
                let _ = writeln!(
                    s,
                    "{},{},{},{},{},{},{}",
                    m.timestamp, g.x, g.y, g.z, a.x, a.y, a.z
                );
            }
            write_file(&dir.join("data.csv"), &s)?;
            if let Some(c) = &self.imu_calibration {
                let n = &c.noise;
                let y = format!(
                    "%YAML:1.0\nsensor_type: imu\ncomment: simulated IMU\n\n{}rate_hz: {}\n\ngyroscope_noise_density: {}     # [ rad / s / sqrt(Hz) ]\ngyroscope_random_walk: {}       # [ rad / s^2 / sqrt(Hz) ]\naccelerometer_noise_density: {}  # [ m / s^2 / sqrt(Hz) ]\naccelerometer_random_walk: {}    # [ m / s^3 / sqrt(Hz) ]\n",
                    yaml::write_t_bs(&c.t_b_s),
                    yaml::num(c.rate_hz),
                    yaml::num(n.gyro_noise_density),
                    yaml::num(n.gyro_random_walk),
                    yaml::num(n.accel_noise_density),
                    yaml::num(n.accel_random_walk),
                );
                write_file(&dir.join("sensor.yaml"), &y)?;
            }
        }
        if !self.ground_truth.is_empty() {
            let dir = self.mav0.join("state_groundtruth_estimate0");
            create_dir(&dir)?;
            // 17 columns when every state has its velocity and biases, else the pose only.
            let full = self.ground_truth.iter().all(|g| {
                g.velocity_m_s.is_some()
                    && g.gyro_bias_rad_s.is_some()
                    && g.accel_bias_m_s2.is_some()
            });
            let mut s = String::from(
                "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []",
            );
            if full {
                s.push_str(", v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]");
            }
            s.push('\n');
            for g in &self.ground_truth {
                let p = g.t_w_b.translation.vector;
                let q = g.t_w_b.rotation.quaternion();
                let _ = write!(
                    s,
                    "{},{},{},{},{},{},{},{}",
                    g.timestamp, p.x, p.y, p.z, q.w, q.i, q.j, q.k
                );
                if let (true, Some(v), Some(bg), Some(ba)) =
                    (full, g.velocity_m_s, g.gyro_bias_rad_s, g.accel_bias_m_s2)
                {
                    for c in [v, bg, ba] {
                        let _ = write!(s, ",{},{},{}", c.x, c.y, c.z);
                    }
                }
                s.push('\n');
            }
            write_file(&dir.join("data.csv"), &s)?;
            write_file(
                &dir.join("sensor.yaml"),
                &format!(
                    "%YAML:1.0\nsensor_type: visual-inertial\ncomment: simulator ground truth\n\n{}",
                    yaml::write_t_bs(&Isometry3::identity())
                ),
            )?;
        }
        Ok(())
    }
}
