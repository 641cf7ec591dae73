//! Records a simulated run as an EuRoC/ASL folder readable by `sensor_types::EurocDataset`.

use std::path::Path;

use nalgebra::Isometry3;
use sensor_types::{
    CameraCalibration, CameraId, DatasetError, EurocWriter, GroundTruthState, ImuCalibration,
    PinholeCamera, Timestamp,
};

use sensor_types::forward_camera_t_b_c;

use crate::depth::{DepthCamera, DepthSettings};
use crate::error::SettingsError;
use crate::imu::{ImuSettings, ImuSimulator, Trajectory};
use crate::stereo::{StereoCamera, StereoSettings};
use crate::world::World;

/// Errors of [`record_run`].
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// Writing the dataset failed.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// A sensor setting is invalid.
    #[error(transparent)]
    Settings(#[from] SettingsError),
}

/// Settings of a recorded run.
#[derive(Clone, Debug, PartialEq)]
pub struct RecorderSettings {
    /// Length of the run, seconds.
    pub duration_s: f64,
    /// Timestamp of the run's start.
    pub start: Timestamp,
    /// Stereo and depth frame rate, Hz.
    pub camera_rate_hz: f64,
    /// Intrinsics of the left IR camera (the depth camera uses the same, aligned).
    pub camera: PinholeCamera,
    /// Pose of the left camera in the body (= IMU) frame.
    pub t_b_c: Isometry3<f64>,
    /// IMU settings (rate, noise, seed).
    pub imu: ImuSettings,
    /// Depth camera settings.
    pub depth: DepthSettings,
    /// Stereo camera settings.
    pub stereo: StereoSettings,
}

impl Default for RecorderSettings {
    fn default() -> Self {
        Self {
            duration_s: 10.0,
            start: Timestamp::ZERO,
            camera_rate_hz: 20.0,
            camera: PinholeCamera::d455_like(),
            t_b_c: forward_camera_t_b_c(0.1),
            imu: ImuSettings::default(),
            depth: DepthSettings::default(),
            stereo: StereoSettings::default(),
        }
    }
}

/// What [`record_run`] wrote.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RecordSummary {
    /// Stereo pairs (and depth frames) written.
    pub frames: usize,
    /// IMU samples (and ground-truth rows) written.
    pub imu_samples: usize,
}

/// Flies `trajectory` (body = IMU frame) through `world` and writes `root/mav0/` with `cam0`,
/// `cam1`, `depth`, `imu0`, `state_groundtruth_estimate0` and their `sensor.yaml` files.
pub fn record_run(
    root: &Path,
    world: &World,
    trajectory: &impl Trajectory,
    settings: &RecorderSettings,
) -> Result<RecordSummary, RecordError> {
    if !(settings.duration_s.is_finite() && settings.duration_s >= 0.0) {
        return Err(SettingsError::Invalid {
            name: "duration_s",
            value: settings.duration_s,
            reason: "must be finite and >= 0",
        }
        .into());
    }
    if !(settings.camera_rate_hz.is_finite() && settings.camera_rate_hz > 0.0) {
        return Err(SettingsError::Invalid {
            name: "camera_rate_hz",
            value: settings.camera_rate_hz,
            reason: "must be finite and > 0",
        }
        .into());
    }
    let mut imu = ImuSimulator::new(settings.imu)?;
    let mut depth_cam = DepthCamera::new(settings.camera, settings.depth)?;
    let mut stereo = StereoCamera::new(settings.camera, settings.stereo)?;
    let rig = *stereo.rig();
    let mut w = EurocWriter::create(root)?;
    let cam_calib = |camera: PinholeCamera, t_b_c: Isometry3<f64>| CameraCalibration {
        camera,
        t_b_c,
        rate_hz: settings.camera_rate_hz,
    };
    w.set_camera_calibration(CameraId::Cam0, cam_calib(rig.left, settings.t_b_c));
    w.set_camera_calibration(
        CameraId::Cam1,
        cam_calib(rig.right, settings.t_b_c * rig.t_l_r),
    );
    w.set_depth_calibration(cam_calib(*depth_cam.camera(), settings.t_b_c));
    w.set_imu_calibration(ImuCalibration {
        noise: settings.imu.noise,
        t_b_s: Isometry3::identity(),
        rate_hz: settings.imu.rate_hz,
    });

    let imu_count = (settings.duration_s * settings.imu.rate_hz).floor() as usize + 1;
    for k in 0..imu_count {
        let t_s = k as f64 / settings.imu.rate_hz;
        let ts = settings.start + Timestamp::from_secs_f64(t_s);
        let truth = trajectory.state_at(t_s);
        let (bg, ba) = imu.biases();
        w.add_ground_truth(GroundTruthState {
            timestamp: ts,
            t_w_b: truth.t_w_b,
            velocity_m_s: Some(truth.velocity_m_s),
            gyro_bias_rad_s: Some(bg),
            accel_bias_m_s2: Some(ba),
        });
        w.add_imu(imu.sample(&truth, ts));
    }
    let frame_count = (settings.duration_s * settings.camera_rate_hz).floor() as usize + 1;
    for k in 0..frame_count {
        let t_s = k as f64 / settings.camera_rate_hz;
        let ts = settings.start + Timestamp::from_secs_f64(t_s);
        let t_w_c = trajectory.state_at(t_s).t_w_b * settings.t_b_c;
        let frame = stereo.render(world, &t_w_c);
        w.add_image(CameraId::Cam0, ts, &frame.left)?;
        w.add_image(CameraId::Cam1, ts, &frame.right)?;
        w.add_depth(ts, &depth_cam.render(world, &t_w_c))?;
    }
    w.finish()?;
    log::info!(
        "recorded {frame_count} frames and {imu_count} IMU samples to {}",
        root.display()
    );
    Ok(RecordSummary {
        frames: frame_count,
        imu_samples: imu_count,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imu::LissajousTrajectory;
    use nalgebra::{Point3, Vector3};
    use sensor_types::EurocDataset;

    #[test]
    fn recorded_run_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let world = World::depot();
        let traj = LissajousTrajectory {
            center_m: Point3::new(0.0, 0.0, 1.2),
            amplitude_m: Vector3::new(0.3, 0.2, 0.1),
            ..LissajousTrajectory::default()
        };
        let settings = RecorderSettings {
            duration_s: 0.5,
            start: Timestamp::from_nanos(1_000_000_000),
            camera: PinholeCamera::d455_like().scaled(0.25),
            ..RecorderSettings::default()
        };
        let summary = record_run(dir.path(), &world, &traj, &settings).unwrap();
        assert_eq!(
            summary,
            RecordSummary {
                frames: 11,
                imu_samples: 101
            }
        );
        let ds = EurocDataset::read(dir.path()).unwrap();
        assert_eq!(ds.stereo_pairs().len(), 11);
        assert_eq!(ds.imu.len(), 101);
        assert_eq!(ds.ground_truth.len(), 101);
        assert_eq!(ds.depth.as_ref().unwrap().frames.len(), 11);
        let rig = ds.stereo_rig().unwrap();
        assert!((rig.baseline_m() - 0.095).abs() < 1e-9);
        assert!((rig.t_l_r.translation.vector - Vector3::new(0.095, 0.0, 0.0)).norm() < 1e-9);
        let imu = ds.imu_calibration.unwrap();
        assert!(
            (imu.noise.accel_noise_density - settings.imu.noise.accel_noise_density).abs() < 1e-15
        );
        // Ground truth matches the trajectory; timestamps share the camera clock.
        let g = &ds.ground_truth[40];
        assert_eq!(g.timestamp, Timestamp::from_nanos(1_200_000_000));
        let truth = traj.state_at(0.2);
        assert!((g.t_w_b.translation.vector - truth.t_w_b.translation.vector).norm() < 1e-12);
        assert_eq!(ds.cam0.as_ref().unwrap().frames[4].timestamp, g.timestamp);
        // The stored depth back-projects onto the world surfaces (within noise + quantisation).
        let depth = ds.depth.as_ref().unwrap().load(4).unwrap().unwrap();
        let calib = ds.depth.as_ref().unwrap().calibration.clone().unwrap();
        let t_w_c = g.t_w_b * calib.t_b_c;
        let (mut n, mut sum) = (0usize, 0.0);
        for (u, v, &z) in depth.enumerate_pixels() {
            if z > 0.0 {
                let p = t_w_c
                    * calib
                        .camera
                        .unproject_depth(&nalgebra::Point2::new(u as f64, v as f64), f64::from(z))
                        .unwrap();
                sum += world.distance(&p).abs() / (f64::from(z) * f64::from(z));
                n += 1;
            }
        }
        assert!(n > 1000);
        // Mean |d| / z^2 is about sigma_1m * sqrt(2 / pi) for Gaussian noise.
        let expected = settings.depth.noise_sigma_at_1m_m * (2.0 / std::f64::consts::PI).sqrt();
        assert!(
            sum / (n as f64) < 1.5 * expected,
            "{} vs {expected}",
            sum / n as f64
        );
    }
}
