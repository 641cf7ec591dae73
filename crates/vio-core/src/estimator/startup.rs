//! How the estimator starts: frames are buffered until the IMU and the images agree on a
//! standstill (gravity gives roll and pitch, the mean gyro the gyroscope bias), or until the
//! buffered frames span enough motion for the initialisation while moving
//! ([`crate::init`]); then the window opens with an initial prior.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Instant;

use nalgebra::{Point2, UnitQuaternion, Vector3};
use sensor_types::{ImuSample, Timestamp};

use super::window::Frame;
use super::{Estimator, EstimatorStatus, StereoObservation, UpdateOutcome};
use crate::error::VioError;
use crate::init::{self, PendingFrame};
use crate::state::NavState;

impl Estimator {
    /// Clears the window and opens it at `state` with the initial prior (velocity standard
    /// deviation `velocity_sigma_m_s`); the IMU buffer is kept.
    pub(super) fn initialize_with_velocity_sigma(
        &mut self,
        state: NavState,
        velocity_sigma_m_s: f64,
    ) {
        let imu = std::mem::take(&mut self.imu);
        self.reset();
        self.imu = imu;
        self.frames.push(Frame {
            state,
            observations: Vec::new(),
            seen: BTreeSet::new(),
            keyframe: true,
        });
        self.priors
            .push(self.initial_prior(&state, velocity_sigma_m_s));
        self.status = EstimatorStatus::Tracking;
    }

    /// Before initialisation: buffers the frame and initialises from a standstill if the
    /// IMU (and, when the frame has observations, the images) show one. `Ok(true)` when the
    /// window is open now; a frame not after the buffered ones is an error.
    pub(super) fn start_from_standstill(
        &mut self,
        timestamp: Timestamp,
        observations: &[StereoObservation],
    ) -> Result<bool, VioError> {
        if let Some(last) = self.pending.last()
            && timestamp <= last.timestamp
        {
            return Err(VioError::FrameOutOfOrder {
                newest: last.timestamp,
                frame: timestamp,
            });
        }
        self.pending.push(PendingFrame {
            timestamp,
            observations: observations.to_vec(),
        });
        let still = match self.standstill_state(timestamp) {
            // Without observations in this frame, the IMU alone decides.
            Some(s) if observations.is_empty() => Some(s),
            Some(s) => match self.visually_still() {
                Some(true) => Some(s),
                _ => None,
            },
            None => None,
        };
        match still {
            Some(s) => {
                log::info!("initialised from standstill at {timestamp} ns");
                self.initialize(s);
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// Tries to initialise from the IMU history before `t`: at standstill, gravity gives roll
    /// and pitch and the mean gyro gives the gyroscope bias; yaw and position are zero.
    fn standstill_state(&self, t: Timestamp) -> Option<NavState> {
        let from = t - Timestamp::from_secs_f64(self.settings.standstill_duration_s);
        let window: Vec<&ImuSample> = self
            .imu
            .iter()
            .filter(|s| s.timestamp >= from && s.timestamp <= t)
            .collect();
        let first = window.first()?;
        let span = t.secs_since(first.timestamp);
        if span < 0.9 * self.settings.standstill_duration_s || window.len() < 10 {
            return None;
        }
        let n = window.len() as f64;
        let mean_a = window.iter().map(|s| s.accel_m_s2).sum::<Vector3<f64>>() / n;
        let mean_g = window.iter().map(|s| s.gyro_rad_s).sum::<Vector3<f64>>() / n;
        let std = |f: &dyn Fn(&ImuSample) -> Vector3<f64>, m: Vector3<f64>| {
            (window
                .iter()
                .map(|s| (f(s) - m).norm_squared())
                .sum::<f64>()
                / n)
                .sqrt()
        };
        let sa = std(&|s| s.accel_m_s2, mean_a);
        let sg = std(&|s| s.gyro_rad_s, mean_g);
        if sa > self.settings.standstill_max_accel_std_m_s2
            || sg > self.settings.standstill_max_gyro_std_rad_s
        {
            return None;
        }
        let r = UnitQuaternion::rotation_between(&mean_a, &Vector3::z())?;
        let state = NavState {
            timestamp: t,
            t_w_b: nalgebra::Isometry3::from_parts(nalgebra::Translation3::identity(), r),
            velocity_w: Vector3::zeros(),
            gyro_bias: mean_g,
            accel_bias: Vector3::zeros(),
        };
        log::debug!("IMU at standstill at {t} ns (accel std {sa:.3}, gyro std {sg:.4})");
        Some(state)
    }

    /// Whether the buffered frames confirm the standstill: the median image motion of the
    /// landmarks tracked from the oldest buffered frame of the standstill window to the
    /// newest is below `standstill_max_pixel_motion_px`. (A constant velocity looks like
    /// rest to the IMU.) `None` when the frames cannot tell: no landmark tracked across them.
    fn visually_still(&self) -> Option<bool> {
        let newest = self.pending.last()?;
        let from = newest.timestamp - Timestamp::from_secs_f64(self.settings.standstill_duration_s);
        let oldest = self
            .pending
            .iter()
            .find(|f| f.timestamp >= from && f.timestamp < newest.timestamp)?;
        let old: BTreeMap<u64, Point2<f64>> = oldest
            .observations
            .iter()
            .map(|o| (o.landmark_id, o.left_px))
            .collect();
        let mut motion: Vec<f64> = newest
            .observations
            .iter()
            .filter_map(|o| old.get(&o.landmark_id).map(|p| (o.left_px - p).norm()))
            .filter(|d| d.is_finite())
            .collect();
        if motion.is_empty() {
            return None;
        }
        motion.sort_by(f64::total_cmp);
        let median = motion[motion.len() / 2];
        Some(median <= self.settings.standstill_max_pixel_motion_px)
    }

    /// Tries the initialisation while moving once the buffered
    /// frames span `moving_init_duration_s`; on success the buffered frames are replayed
    /// through the estimator (one longer update), otherwise the window slides.
    pub(super) fn try_moving_init(
        &mut self,
        started: Instant,
        mut outcome: UpdateOutcome,
    ) -> Result<UpdateOutcome, VioError> {
        self.status = EstimatorStatus::Initializing;
        outcome.status = self.status;
        let span = |p: &[PendingFrame]| match (p.first(), p.last()) {
            (Some(a), Some(b)) => b.timestamp.secs_since(a.timestamp),
            _ => 0.0,
        };
        let st = &self.settings;
        let duration = st.moving_init_duration_s;
        let keep = duration.max(st.standstill_duration_s);
        while self.pending.len() > 2 && span(&self.pending[1..]) >= keep {
            self.pending.remove(0);
        }
        let n = self.pending.len();
        let Some(start) = (0..n).rev().find(|&k| span(&self.pending[k..]) >= duration) else {
            return Ok(outcome);
        };
        // The IMU must reach the newest frame (a sample at or after it) for the frames to be
        // preintegrated; say so (once) rather than wait in silence.
        let imu_reaches = match (self.pending.last(), self.imu.last()) {
            (Some(newest), Some(imu)) => imu.timestamp >= newest.timestamp,
            _ => false,
        };
        if !imu_reaches {
            if !self.warned_imu_behind {
                log::warn!(
                    "initialisation waits: the IMU ({}) does not reach the frame at {} ns; push the IMU up to a sample at or after each frame (said once)",
                    self.imu.last().map_or("no sample".to_string(), |s| format!(
                        "newest sample {} ns",
                        s.timestamp
                    )),
                    self.pending.last().map_or(0, |f| f.timestamp.as_nanos())
                );
                self.warned_imu_behind = true;
            }
            return Ok(outcome);
        }
        let Some(state) = init::initialise_moving(st, &self.imu, &self.pending[start..]) else {
            return Ok(outcome);
        };
        let pending = self.pending.split_off(start);
        self.pending.clear();
        self.initialize_with_velocity_sigma(state, self.settings.moving_init_velocity_sigma_m_s);
        let mut last = outcome;
        for f in pending {
            last = self.push_stereo(f.timestamp, &f.observations)?;
        }
        last.update_time_s = started.elapsed().as_secs_f64();
        Ok(last)
    }
}
