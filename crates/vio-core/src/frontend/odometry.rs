//! [`VisualInertialOdometry`]: the frontend and the estimator behind one entry point.

use std::path::Path;
use std::time::Instant;

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point2, UnitQuaternion, Vector3};
use sensor_types::{EurocDataset, GrayImage, ImuSample, Timestamp};

use super::{Frontend, FrontendError, FrontendFrame, FrontendSettings, MotionPrior};
use crate::error::VioError;
use crate::estimator::{Estimator, EstimatorStatus, UpdateOutcome};
use crate::settings::EstimatorSettings;
use crate::state::NavState;

/// Settings of the [`VisualInertialOdometry`].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct VioSettings {
    /// The estimator (its `rig` and `t_b_c` are the frontend's calibration too).
    pub estimator: EstimatorSettings,
    /// The image frontend.
    pub frontend: FrontendSettings,
    /// Fewer stereo features than this in a frame raise [`FrameWarning::LowTexture`].
    pub min_stereo_features: usize,
    /// Vision-confirmed standstill: while the estimator waits for its (IMU-only) standstill
    /// test, which vibration of running motors can fail, the odometry initialises it itself
    /// when the tracked features moved less than this over the last
    /// `estimator.standstill_duration_s` (median over tracks), px.
    pub standstill_max_motion_px: f64,
    /// ... with at least this many tracks seen over that whole time.
    pub standstill_min_tracks: usize,
}

impl Default for VioSettings {
    /// The estimator's defaults, but with the pixel standard deviation of KLT tracks
    /// (0.5 px: sub-pixel tracking, measured on rendered flights) instead of 1 px.
    fn default() -> Self {
        Self {
            estimator: EstimatorSettings {
                pixel_sigma_px: 0.5,
                ..EstimatorSettings::default()
            },
            frontend: FrontendSettings::default(),
            min_stereo_features: 15,
            standstill_max_motion_px: 0.5,
            standstill_min_tracks: 20,
        }
    }
}

impl VioSettings {
    /// Settings with the calibration of an EuRoC-format dataset (`cam0`/`cam1` intrinsics,
    /// distortion and extrinsics, the IMU noise when given); `None` when a camera
    /// calibration is missing.
    #[must_use]
    pub fn from_euroc(dataset: &EurocDataset) -> Option<Self> {
        let rig = dataset.stereo_rig()?;
        let t_b_c = dataset.cam0.as_ref()?.calibration.as_ref()?.t_b_c;
        let mut s = Self::default();
        s.estimator.rig = rig;
        s.estimator.t_b_c = t_b_c;
        if let Some(imu) = &dataset.imu_calibration {
            s.estimator.imu_noise = imu.noise;
        }
        Some(s)
    }
}

/// A problem with one frame's input; the frame is then reported untrusted.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameWarning {
    /// An image could not be read (missing file, corrupt PNG); the frame was skipped.
    ImageUnreadable {
        /// The reader's message.
        message: String,
    },
    /// The images do not match the calibration; the frame was skipped.
    BadImage(FrontendError),
    /// The frame is not later than the previous one; it was skipped.
    OutOfOrder,
    /// Too few stereo features (a textureless or dark view).
    LowTexture {
        /// Stereo features found.
        stereo_features: usize,
    },
    /// IMU samples were rejected or had a gap since the previous frame.
    Imu(VioError),
    /// The estimator refused the frame (e.g. no IMU up to its time).
    Estimator(VioError),
}

/// What one stereo frame did.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameOutcome {
    /// Time of the frame.
    pub timestamp: Timestamp,
    /// Health of the estimator after the frame.
    pub status: EstimatorStatus,
    /// Input problems of this frame.
    pub warnings: Vec<FrameWarning>,
    /// The frontend's output (`None` when the images were not processed).
    pub frontend: Option<FrontendFrame>,
    /// The estimator's update (`None` when it did not run).
    pub update: Option<UpdateOutcome>,
    /// Wall time of the frontend, s.
    pub frontend_time_s: f64,
    /// Wall time of the whole frame (frontend and estimator), s.
    pub total_time_s: f64,
}

impl FrameOutcome {
    /// True when the estimator is tracking and this frame had no input problem.
    #[must_use]
    pub fn is_trusted(&self) -> bool {
        self.status.is_trusted() && self.warnings.is_empty()
    }
}

/// Stereo visual-inertial odometry: stereo images and IMU in, state out.
///
/// Push IMU samples as they come ([`Self::push_imu`]) and each stereo pair once the IMU
/// covers its time ([`Self::push_stereo_images`] or [`Self::push_stereo_png`]); query the
/// state at any time up to the newest IMU sample with [`Self::state_at`]. Bad input (missing
/// or corrupt images, IMU gaps, textureless frames) gives a warning in the log and in the
/// [`FrameOutcome`], never a panic.
#[derive(Clone, Debug)]
pub struct VisualInertialOdometry {
    settings: VioSettings,
    frontend: Frontend,
    estimator: Estimator,
    /// IMU samples since shortly before the previous frame (gyro prediction).
    recent_imu: Vec<ImuSample>,
    /// The previous processed frame: its time and the estimated state then.
    previous: Option<(Timestamp, Option<NavState>)>,
    pending: Vec<FrameWarning>,
    /// IMU and feature positions over the last standstill duration (vision-confirmed init).
    imu_history: Vec<ImuSample>,
    track_history: Vec<(Timestamp, BTreeMap<u64, Point2<f64>>)>,
}

impl VisualInertialOdometry {
    /// A new odometry; fails on invalid estimator settings.
    pub fn new(settings: VioSettings) -> Result<Self, VioError> {
        Ok(Self {
            frontend: Frontend::new(settings.estimator.rig, settings.frontend),
            estimator: Estimator::new(settings.estimator)?,
            settings,
            recent_imu: Vec::new(),
            previous: None,
            pending: Vec::new(),
            imu_history: Vec::new(),
            track_history: Vec::new(),
        })
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &VioSettings {
        &self.settings
    }

    /// The estimator (window states, landmarks, covariance).
    #[must_use]
    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    /// Current health.
    #[must_use]
    pub fn status(&self) -> EstimatorStatus {
        self.estimator.status()
    }

    /// The state at `t` (the newest optimised state propagated with the IMU); `None` before
    /// initialisation or outside the buffered IMU.
    #[must_use]
    pub fn state_at(&self, t: Timestamp) -> Option<NavState> {
        self.estimator.state_at(t)
    }

    /// Starts from a known state (see [`Estimator::initialize`]).
    pub fn initialize(&mut self, state: NavState) {
        self.estimator.initialize(state);
    }

    /// Forgets the estimator's window and starts again (see [`Estimator::restart`]); the
    /// tracks go on.
    pub fn restart(&mut self) {
        self.estimator.restart();
    }

    /// Adds an IMU sample. A rejected sample or a gap is logged, returned, and reported as a
    /// warning with the next frame.
    pub fn push_imu(&mut self, sample: ImuSample) -> Result<(), VioError> {
        match self.estimator.push_imu(sample) {
            Ok(()) => {
                self.recent_imu.push(sample);
                self.imu_history.push(sample);
                let keep_s = 2.0 * self.settings.estimator.standstill_duration_s + 0.2;
                let from = sample.timestamp - Timestamp::from_secs_f64(keep_s);
                let k = self.imu_history.partition_point(|s| s.timestamp < from);
                self.imu_history.drain(..k);
                Ok(())
            }
            Err(e) => {
                log::warn!("IMU sample at {} ns: {e}", sample.timestamp);
                if matches!(e, VioError::Gap { .. }) {
                    // The estimator restarted; its sample is kept.
                    self.recent_imu.clear();
                    self.recent_imu.push(sample);
                    self.imu_history.clear();
                    self.imu_history.push(sample);
                }
                self.pending.push(FrameWarning::Imu(e.clone()));
                Err(e)
            }
        }
    }

    /// Reads a stereo pair of 8-bit PNGs and processes it; an unreadable image skips the
    /// frame with [`FrameWarning::ImageUnreadable`].
    pub fn push_stereo_png(&mut self, t: Timestamp, left: &Path, right: &Path) -> FrameOutcome {
        let read = |p: &Path| sensor_types::png_io::read_png_gray8(p).map_err(|e| e.to_string());
        match (read(left), read(right)) {
            (Ok(l), Ok(r)) => self.push_stereo_images(t, &l, &r),
            (Err(message), _) | (_, Err(message)) => {
                log::warn!("stereo frame at {t} ns skipped: {message}");
                self.skipped(t, FrameWarning::ImageUnreadable { message })
            }
        }
    }

    fn skipped(&mut self, t: Timestamp, warning: FrameWarning) -> FrameOutcome {
        let mut warnings = std::mem::take(&mut self.pending);
        warnings.push(warning);
        FrameOutcome {
            timestamp: t,
            status: self.estimator.status(),
            warnings,
            frontend: None,
            update: None,
            frontend_time_s: 0.0,
            total_time_s: 0.0,
        }
    }

    /// The motion of the left camera from the previous frame to `t`: the estimator's
    /// prediction when it is tracking, else the integrated gyro (rotation only).
    fn motion_prior(&self, t: Timestamp) -> MotionPrior {
        let Some((t0, state0)) = self.previous else {
            return MotionPrior::identity();
        };
        let t_b_c = self.settings.estimator.t_b_c;
        let to_camera = |t_b0_b1: Isometry3<f64>| (t_b_c.inverse() * t_b0_b1 * t_b_c).inverse();
        if let (Some(s0), true) = (state0, self.estimator.status().is_trusted())
            && let Some(s1) = self.estimator.state_at(t)
        {
            return MotionPrior {
                t_c1_c0: to_camera(s0.t_w_b.inverse() * s1.t_w_b),
                translation_known: true,
            };
        }
        let bias = state0.map(|s| s.gyro_bias).unwrap_or_default();
        let mut r = UnitQuaternion::identity();
        for w in self.recent_imu.windows(2) {
            let (a, b) = (w[0].timestamp.max(t0), w[1].timestamp.min(t));
            if b <= a {
                continue;
            }
            let dt = b.secs_since(a);
            r *= UnitQuaternion::from_scaled_axis((w[0].gyro_rad_s - bias) * dt);
        }
        MotionPrior {
            t_c1_c0: to_camera(Isometry3::from_parts(Default::default(), r)),
            translation_known: false,
        }
    }

    fn remember_tracks(&mut self, t: Timestamp, frame: &FrontendFrame) {
        let from =
            t - Timestamp::from_secs_f64(self.settings.estimator.standstill_duration_s + 0.1);
        self.track_history.retain(|(s, _)| *s >= from);
        self.track_history.push((
            t,
            frame.features.iter().map(|f| (f.id, f.left_px)).collect(),
        ));
    }

    /// Initialises the estimator at `t` when the images show a standstill over the last
    /// `standstill_duration_s`: gravity direction from the mean accelerometer, gyro bias from
    /// the mean gyro (as the estimator's own standstill test, without its vibration limits).
    fn try_vision_standstill_init(&mut self, t: Timestamp) {
        let st = &self.settings;
        let duration = st.estimator.standstill_duration_s;
        let Some((t_old, oldest)) = self.track_history.first() else {
            return;
        };
        if t.secs_since(*t_old) < 0.9 * duration {
            return;
        }
        // Median displacement from the oldest frame, worst over the frames since.
        let mut worst = 0.0f64;
        for (_, frame) in &self.track_history[1..] {
            let mut d: Vec<f64> = oldest
                .iter()
                .filter_map(|(id, p)| frame.get(id).map(|q| (q - p).norm()))
                .collect();
            if d.len() < st.standstill_min_tracks {
                return;
            }
            d.sort_by(f64::total_cmp);
            worst = worst.max(d[d.len() / 2]);
        }
        if worst > st.standstill_max_motion_px {
            return;
        }
        let from = t - Timestamp::from_secs_f64(duration);
        let window: Vec<&ImuSample> = self
            .imu_history
            .iter()
            .filter(|s| s.timestamp >= from && s.timestamp <= t)
            .collect();
        let covered = window
            .first()
            .is_some_and(|f| t.secs_since(f.timestamp) >= 0.9 * duration)
            && window
                .last()
                .is_some_and(|l| t.secs_since(l.timestamp) < 0.02);
        if window.len() < 10 || !covered {
            return;
        }
        let n = window.len() as f64;
        let mean_a = window.iter().map(|s| s.accel_m_s2).sum::<Vector3<f64>>() / n;
        let mean_g = window.iter().map(|s| s.gyro_rad_s).sum::<Vector3<f64>>() / n;
        if (mean_a.norm() - st.estimator.gravity_m_s2).abs() > 0.5
            || mean_g.norm() > st.estimator.max_gyro_bias_rad_s
        {
            return;
        }
        let Some(r) = UnitQuaternion::rotation_between(&mean_a, &Vector3::z()) else {
            return;
        };
        log::info!(
            "vision-confirmed standstill at {t} ns (median feature motion {worst:.2} px): initialising"
        );
        self.estimator.initialize(NavState {
            timestamp: t,
            t_w_b: Isometry3::from_parts(Default::default(), r),
            velocity_w: Vector3::zeros(),
            gyro_bias: mean_g,
            accel_bias: Vector3::zeros(),
        });
    }

    /// Processes a stereo pair at `t` (the IMU should have been pushed up to a sample at or
    /// after `t`).
    pub fn push_stereo_images(
        &mut self,
        t: Timestamp,
        left: &GrayImage,
        right: &GrayImage,
    ) -> FrameOutcome {
        let started = Instant::now();
        if self.previous.is_some_and(|(t0, _)| t <= t0) {
            log::warn!("stereo frame at {t} ns is not after the previous one: skipped");
            return self.skipped(t, FrameWarning::OutOfOrder);
        }
        let prior = self.motion_prior(t);
        let frame = match self.frontend.process(left, right, &prior) {
            Ok(f) => f,
            Err(e) => {
                log::warn!("stereo frame at {t} ns skipped: {e}");
                return self.skipped(t, FrameWarning::BadImage(e));
            }
        };
        let frontend_time_s = started.elapsed().as_secs_f64();
        let mut warnings = std::mem::take(&mut self.pending);
        if frame.stats.stereo < self.settings.min_stereo_features {
            log::warn!(
                "stereo frame at {t} ns: only {} stereo features",
                frame.stats.stereo
            );
            warnings.push(FrameWarning::LowTexture {
                stereo_features: frame.stats.stereo,
            });
        }
        self.remember_tracks(t, &frame);
        if self.estimator.status() == EstimatorStatus::Initializing {
            self.try_vision_standstill_init(t);
        }
        let observations = frame.observations();
        let update = match self.estimator.push_stereo(t, &observations) {
            Ok(u) => Some(u),
            Err(e) => {
                log::warn!("estimator refused the frame at {t} ns: {e}");
                warnings.push(FrameWarning::Estimator(e));
                None
            }
        };
        self.previous = Some((
            t,
            self.estimator.newest_state().filter(|s| s.timestamp == t),
        ));
        // Keep the IMU from the last sample at or before this frame.
        let keep = self
            .recent_imu
            .partition_point(|s| s.timestamp <= t)
            .saturating_sub(1);
        self.recent_imu.drain(..keep);
        FrameOutcome {
            timestamp: t,
            status: self.estimator.status(),
            warnings,
            frontend: Some(frame),
            update,
            frontend_time_s,
            total_time_s: started.elapsed().as_secs_f64(),
        }
    }
}
