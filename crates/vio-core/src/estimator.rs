//! The sliding-window visual-inertial estimator.

use std::collections::{BTreeMap, BTreeSet};
// Ordered maps throughout: sums over landmarks must not depend on a per-process hash seed.
use std::time::Instant;

use faer::Mat;
use faer::linalg::solvers::Solve;
use nalgebra::{Matrix3, Point2, Point3, SMatrix, SVector, UnitQuaternion, Vector3};
use sensor_types::{ImuSample, Timestamp};

use crate::error::VioError;
use crate::factors::triangulate_stereo;
use crate::factors::{ImuFactor, Matrix15, StereoFactor};
use crate::init::{self, PendingFrame};
use crate::preintegration::Preintegration;
use crate::settings::EstimatorSettings;
use crate::state::NavState;

/// One feature seen in both images of a stereo frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoObservation {
    /// Identifier of the landmark (the frontend's track id).
    pub landmark_id: u64,
    /// Pixel in the left image (distorted, as measured).
    pub left_px: Point2<f64>,
    /// Pixel in the right image.
    pub right_px: Point2<f64>,
}

/// Why the estimate cannot be trusted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum UnreliableReason {
    /// The newest frame had too few usable observations.
    TooFewObservations {
        /// Observations used.
        count: usize,
        /// Required.
        min: usize,
    },
    /// The velocity standard deviation of the newest state is too large.
    CovarianceTooLarge {
        /// Largest velocity standard deviation, m/s.
        velocity_std_m_s: f64,
    },
    /// A bias left its plausible range.
    BiasOutOfRange {
        /// Gyroscope bias magnitude, rad/s.
        gyro_bias_rad_s: f64,
        /// Accelerometer bias magnitude, m/s^2.
        accel_bias_m_s2: f64,
    },
    /// The linear solve failed at every damping.
    SolveFailed,
    /// The IMU stream had a gap; the estimator restarts.
    ImuGap,
}

/// Health of the estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EstimatorStatus {
    /// Waiting for a standstill (or an explicit initial state).
    Initializing,
    /// The estimate is usable.
    Tracking,
    /// The estimate must not be trusted; the pipeline should stop the vehicle.
    Unreliable(UnreliableReason),
}

impl EstimatorStatus {
    /// True only for [`EstimatorStatus::Tracking`].
    #[must_use]
    pub fn is_trusted(&self) -> bool {
        matches!(self, Self::Tracking)
    }
}

/// What one [`Estimator::push_stereo`] did.
#[must_use]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdateOutcome {
    /// Health after the update.
    pub status: EstimatorStatus,
    /// Levenberg-Marquardt iterations run.
    pub iterations: usize,
    /// Cost before and after the optimisation.
    pub initial_cost: f64,
    /// See `initial_cost`.
    pub final_cost: f64,
    /// Observations of the new frame in the optimisation.
    pub observations_used: usize,
    /// Whether the frame became a keyframe.
    pub keyframe: bool,
    /// Whether the oldest keyframe was marginalised.
    pub marginalised: bool,
    /// Wall time of the update, s.
    pub update_time_s: f64,
}

#[derive(Clone, Debug)]
struct Frame {
    state: NavState,
    observations: Vec<(u64, StereoFactor)>,
    /// Every landmark id the frame was given (for the covisibility test; observations of
    /// marginalised landmarks leave `observations` but stay here).
    seen: BTreeSet<u64>,
    keyframe: bool,
}

/// A Gaussian prior in information form on some frames' error states:
/// cost `δ^T H δ - 2 b^T δ` with `δ = x ⊟ x_lin` stacked in frame order.
#[derive(Clone, Debug)]
struct Prior {
    stamps: Vec<Timestamp>,
    lin: Vec<NavState>,
    h: Mat<f64>,
    b: Vec<f64>,
}

/// One landmark's part of the linear system.
struct LandmarkBlock {
    id: u64,
    h_ll: Matrix3<f64>,
    b_l: Vector3<f64>,
    /// (frame index, d/d pose (6x3) block `J_pose^T W J_l`).
    h_xl: Vec<(usize, SMatrix<f64, 6, 3>)>,
}

struct Linear {
    h: Mat<f64>,
    b: Vec<f64>,
    landmarks: Vec<LandmarkBlock>,
}

/// The sliding-window stereo-inertial estimator.
///
/// Landmarks are world points: with stereo every landmark is triangulated metrically in its
/// first frame, so the anchor-frame inverse depth that monocular systems need for
/// low-parallax points buys little, and world points need no re-anchoring when the anchor
/// keyframe is marginalised.
#[derive(Clone, Debug)]
pub struct Estimator {
    settings: EstimatorSettings,
    imu: Vec<ImuSample>,
    frames: Vec<Frame>,
    imu_factors: Vec<ImuFactor>,
    /// `imu_factors[k].information()`, refreshed with the factors (a 15x15 inverse each).
    imu_info: Vec<Matrix15>,
    landmarks: BTreeMap<u64, Point3<f64>>,
    priors: Vec<Prior>,
    status: EstimatorStatus,
    newest_covariance: Option<Matrix15>,
    /// Frames buffered for the initialisation while moving.
    pending: Vec<PendingFrame>,
}

/// Adds one weighted reprojection term (frame `k`, landmark `id`, weight `w`) to the pose
/// block of the normal equations `h`, `b` and to the landmark's block, for the Schur
/// complement over landmarks.
fn accumulate_observation(
    h: &mut Mat<f64>,
    b: &mut [f64],
    by_lm: &mut BTreeMap<u64, LandmarkBlock>,
    k: usize,
    id: u64,
    r: &crate::factors::StereoResidual,
    w: f64,
) {
    let jp = r.jacobian_pose;
    let jl = r.jacobian_landmark;
    add_block(h, 15 * k, 15 * k, &(jp.transpose() * jp * w));
    let gp = jp.transpose() * r.residual * w;
    for q in 0..6 {
        b[15 * k + q] -= gp[q];
    }
    let blk = by_lm.entry(id).or_insert_with(|| LandmarkBlock {
        id,
        h_ll: Matrix3::zeros(),
        b_l: Vector3::zeros(),
        h_xl: Vec::new(),
    });
    blk.h_ll += jl.transpose() * jl * w;
    blk.b_l -= jl.transpose() * r.residual * w;
    blk.h_xl.push((k, jp.transpose() * jl * w));
}

fn add_block<const R: usize, const C: usize>(
    m: &mut Mat<f64>,
    r0: usize,
    c0: usize,
    b: &SMatrix<f64, R, C>,
) {
    for j in 0..C {
        for i in 0..R {
            m[(r0 + i, c0 + j)] += b[(i, j)];
        }
    }
}

impl Estimator {
    /// A new, uninitialised estimator.
    pub fn new(settings: EstimatorSettings) -> Result<Self, VioError> {
        settings.validate()?;
        Ok(Self {
            settings,
            imu: Vec::new(),
            frames: Vec::new(),
            imu_factors: Vec::new(),
            imu_info: Vec::new(),
            landmarks: BTreeMap::new(),
            priors: Vec::new(),
            status: EstimatorStatus::Initializing,
            newest_covariance: None,
            pending: Vec::new(),
        })
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &EstimatorSettings {
        &self.settings
    }

    /// Current health.
    #[must_use]
    pub fn status(&self) -> EstimatorStatus {
        self.status
    }

    /// The newest optimised state, if initialised.
    #[must_use]
    pub fn newest_state(&self) -> Option<NavState> {
        self.frames.last().map(|f| f.state)
    }

    /// The states of the window (oldest first).
    #[must_use]
    pub fn window_states(&self) -> Vec<NavState> {
        self.frames.iter().map(|f| f.state).collect()
    }

    /// Number of landmarks in the window.
    #[must_use]
    pub fn landmark_count(&self) -> usize {
        self.landmarks.len()
    }

    /// Marginal covariance of the newest state's error `(δθ, δp, δv, δb_g, δb_a)` after the
    /// last update.
    #[must_use]
    pub fn newest_covariance(&self) -> Option<Matrix15> {
        self.newest_covariance
    }

    /// Buffers an IMU sample. Out-of-order and non-finite samples are rejected with an error.
    /// A gap longer than `max_imu_gap_ns` restarts the estimator (the sample is kept as the
    /// first of the new data) and is reported as [`VioError::Gap`].
    pub fn push_imu(&mut self, sample: ImuSample) -> Result<(), VioError> {
        let finite = sample
            .gyro_rad_s
            .iter()
            .chain(sample.accel_m_s2.iter())
            .all(|x| x.is_finite());
        if !finite {
            return Err(VioError::NonFinite(sample.timestamp));
        }
        if let Some(last) = self.imu.last().copied() {
            if sample.timestamp <= last.timestamp {
                return Err(VioError::OutOfOrder {
                    previous: last.timestamp,
                    sample: sample.timestamp,
                });
            }
            let gap = (sample.timestamp - last.timestamp).as_nanos();
            if gap > self.settings.max_imu_gap_ns {
                log::warn!("IMU gap of {gap} ns: restarting the estimator");
                self.reset();
                self.status = EstimatorStatus::Unreliable(UnreliableReason::ImuGap);
                self.imu.push(sample);
                return Err(VioError::Gap {
                    from: last.timestamp,
                    to: sample.timestamp,
                    max_gap_ns: self.settings.max_imu_gap_ns,
                });
            }
        }
        self.imu.push(sample);
        self.prune_imu();
        Ok(())
    }

    fn reset(&mut self) {
        self.imu.clear();
        self.frames.clear();
        self.imu_factors.clear();
        self.imu_info.clear();
        self.landmarks.clear();
        self.priors.clear();
        self.newest_covariance = None;
        self.pending.clear();
        self.status = EstimatorStatus::Initializing;
    }

    fn prune_imu(&mut self) {
        let keep_from = match self.frames.first() {
            Some(f) => f.state.timestamp,
            None => match self.imu.last() {
                Some(l) => {
                    let st = &self.settings;
                    let keep_s =
                        (st.standstill_duration_s * 2.0).max(st.moving_init_duration_s + 0.5) + 0.1;
                    l.timestamp - Timestamp::from_secs_f64(keep_s)
                }
                None => return,
            },
        };
        let idx = self.imu.partition_point(|s| s.timestamp < keep_from);
        // Keep one sample before `keep_from` for interpolation.
        if idx > 1 {
            self.imu.drain(..idx - 1);
        }
    }

    /// The newest optimised state propagated with the buffered IMU to `t` (the IMU-rate /
    /// controller-rate output). `None` before initialisation, for `t` before the newest
    /// optimised state or after the newest IMU sample.
    #[must_use]
    pub fn state_at(&self, t: Timestamp) -> Option<NavState> {
        let s = self.newest_state()?;
        if t == s.timestamp {
            return Some(s);
        }
        let pre = Preintegration::between(
            &self.imu,
            s.timestamp,
            t,
            s.gyro_bias,
            s.accel_bias,
            self.settings.imu_noise,
            self.settings.max_imu_gap_ns,
        )
        .ok()?;
        let mut out = pre.predict(&s, self.settings.gravity_m_s2);
        out.timestamp = t;
        Some(out)
    }

    /// Starts from a known state (e.g. after a standstill detected elsewhere, or ground truth
    /// in tests), clearing the window. The next stereo frame becomes the first keyframe.
    pub fn initialize(&mut self, state: NavState) {
        self.initialize_with_velocity_sigma(state, self.settings.init_velocity_sigma_m_s);
    }

    fn initialize_with_velocity_sigma(&mut self, state: NavState, velocity_sigma_m_s: f64) {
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

    fn initial_prior(&self, s: &NavState, velocity_sigma_m_s: f64) -> Prior {
        let st = &self.settings;
        let mut h = Mat::<f64>::zeros(15, 15);
        // Roll/pitch loosely, yaw and position tightly (the gauge), velocity and biases loosely.
        let u = s.t_w_b.rotation.inverse() * Vector3::z();
        let uu = u * u.transpose();
        let yaw_sigma = 1e-4f64;
        let h_rot =
            (Matrix3::identity() - uu) / st.init_tilt_sigma_rad.powi(2) + uu / yaw_sigma.powi(2);
        add_block(&mut h, 0, 0, &h_rot);
        let diag = |sigma: f64| Matrix3::identity() / sigma.powi(2);
        add_block(&mut h, 3, 3, &diag(1e-4));
        add_block(&mut h, 6, 6, &diag(velocity_sigma_m_s));
        add_block(&mut h, 9, 9, &diag(st.init_gyro_bias_sigma_rad_s));
        add_block(&mut h, 12, 12, &diag(st.init_accel_bias_sigma_m_s2));
        Prior {
            stamps: vec![s.timestamp],
            lin: vec![*s],
            h,
            b: vec![0.0; 15],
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

    fn preintegrate(&self, from: &NavState, to: Timestamp) -> Result<ImuFactor, VioError> {
        let pre = Preintegration::between(
            &self.imu,
            from.timestamp,
            to,
            from.gyro_bias,
            from.accel_bias,
            self.settings.imu_noise,
            self.settings.max_imu_gap_ns,
        )?;
        Ok(ImuFactor {
            preintegration: pre,
            gravity_m_s2: self.settings.gravity_m_s2,
        })
    }

    /// Adds a stereo frame of feature observations at `timestamp` (IMU up to it must have been
    /// pushed) and runs one bounded optimisation of the window.
    pub fn push_stereo(
        &mut self,
        timestamp: Timestamp,
        observations: &[StereoObservation],
    ) -> Result<UpdateOutcome, VioError> {
        let started = Instant::now();
        let mut outcome = UpdateOutcome {
            status: self.status,
            iterations: 0,
            initial_cost: 0.0,
            final_cost: 0.0,
            observations_used: 0,
            keyframe: false,
            marginalised: false,
            update_time_s: 0.0,
        };
        if self.frames.is_empty() {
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
                }
                None => return self.try_moving_init(started, outcome),
            }
        }
        let newest = self
            .frames
            .last()
            .map(|f| f.state.timestamp)
            .unwrap_or(timestamp);
        let first_frame = self.frames.len() == 1
            && self.frames[0].observations.is_empty()
            && self.frames[0].state.timestamp <= timestamp;
        if !first_frame && timestamp <= newest {
            return Err(VioError::FrameOutOfOrder {
                newest,
                frame: timestamp,
            });
        }
        // Drop a trailing non-keyframe: its observations are discarded, not marginalised.
        if self.frames.len() > 1 && self.frames.last().is_some_and(|f| !f.keyframe) {
            self.frames.pop();
            self.imu_factors.pop();
            self.imu_info.truncate(self.imu_factors.len());
        }
        let mut new_index = self.frames.len();
        if first_frame {
            // The initial state becomes the first keyframe (moved to the frame's time).
            let s = self.frames[0].state;
            if timestamp > s.timestamp {
                let f = self.preintegrate(&s, timestamp)?;
                let mut p = f.preintegration.predict(&s, self.settings.gravity_m_s2);
                p.timestamp = timestamp;
                self.frames[0].state = p;
                if let Some(prior) = self.priors.first_mut() {
                    prior.stamps[0] = timestamp;
                    prior.lin[0] = p;
                }
            }
            new_index = 0;
        } else {
            let Some(last) = self.frames.last().map(|f| f.state) else {
                return Ok(outcome);
            };
            let factor = match self.preintegrate(&last, timestamp) {
                Ok(f) => f,
                Err(e) => {
                    log::warn!(
                        "cannot preintegrate to the frame at {timestamp} ns: {e}; restarting"
                    );
                    self.reset();
                    self.status = EstimatorStatus::Unreliable(UnreliableReason::ImuGap);
                    return Err(e);
                }
            };
            let mut predicted = factor
                .preintegration
                .predict(&last, self.settings.gravity_m_s2);
            predicted.timestamp = timestamp;
            self.frames.push(Frame {
                state: predicted,
                observations: Vec::new(),
                seen: BTreeSet::new(),
                keyframe: false,
            });
            self.imu_info.truncate(self.imu_factors.len());
            self.imu_info.push(factor.information());
            self.imu_factors.push(factor);
        }
        // Observations: known landmarks are referenced, new ones triangulated.
        let state = self.frames[new_index].state;
        let t_w_c = state.t_w_b * self.settings.t_b_c;
        let mut seen = BTreeSet::new();
        let mut obs = Vec::with_capacity(observations.len());
        for o in observations {
            if !seen.insert(o.landmark_id) {
                continue;
            }
            let finite = [o.left_px.x, o.left_px.y, o.right_px.x, o.right_px.y]
                .iter()
                .all(|x| x.is_finite());
            if !finite {
                continue;
            }
            if !self.landmarks.contains_key(&o.landmark_id) {
                let Some(p_c) = triangulate_stereo(
                    &self.settings.rig,
                    &o.left_px,
                    &o.right_px,
                    self.settings.min_depth_m,
                    self.settings.max_depth_m,
                ) else {
                    continue;
                };
                self.landmarks.insert(o.landmark_id, t_w_c * p_c);
            }
            obs.push((
                o.landmark_id,
                StereoFactor {
                    left_px: o.left_px,
                    right_px: o.right_px,
                },
            ));
        }
        self.frames[new_index].observations = obs;
        self.frames[new_index].seen = seen;
        self.refresh_preintegrations()?;

        // Optimise.
        let (iterations, c0, c1, solved) = self.optimize(started);
        outcome.iterations = iterations;
        outcome.initial_cost = c0;
        outcome.final_cost = c1;
        self.remove_outliers();
        outcome.observations_used = self.frames.last().map_or(0, |f| f.observations.len());

        // Keyframe decision and marginalisation.
        let is_kf = first_frame || self.is_keyframe();
        if let Some(f) = self.frames.last_mut() {
            f.keyframe = is_kf;
        }
        outcome.keyframe = is_kf;
        if self.frames.iter().filter(|f| f.keyframe).count() > self.settings.max_keyframes {
            self.marginalize_oldest();
            outcome.marginalised = true;
        }
        self.drop_unobserved_landmarks();
        self.newest_covariance = self.compute_newest_covariance();
        self.status = self.assess(solved, outcome.observations_used);
        outcome.status = self.status;
        outcome.update_time_s = started.elapsed().as_secs_f64();
        self.prune_imu();
        Ok(outcome)
    }

    /// Tries the initialisation while moving once the buffered
    /// frames span `moving_init_duration_s`; on success the buffered frames are replayed
    /// through the estimator (one longer update), otherwise the window slides.
    fn try_moving_init(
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

    fn refresh_preintegrations(&mut self) -> Result<(), VioError> {
        for k in 0..self.imu_factors.len() {
            let s = self.frames[k].state;
            let (bg, ba) = self.imu_factors[k].preintegration.linearisation_biases();
            if (s.gyro_bias - bg).norm() > 0.005 || (s.accel_bias - ba).norm() > 0.05 {
                self.imu_factors[k] = self.preintegrate(&s, self.frames[k + 1].state.timestamp)?;
            }
        }
        self.imu_info = self
            .imu_factors
            .iter()
            .map(ImuFactor::information)
            .collect();
        Ok(())
    }

    fn is_keyframe(&self) -> bool {
        let Some(newest) = self.frames.last() else {
            return false;
        };
        let Some(last_kf) = self.frames.iter().rev().skip(1).find(|f| f.keyframe) else {
            return true;
        };
        let st = &self.settings;
        let dt = newest.state.timestamp.secs_since(last_kf.state.timestamp);
        let dp =
            (newest.state.t_w_b.translation.vector - last_kf.state.t_w_b.translation.vector).norm();
        let dr = newest
            .state
            .t_w_b
            .rotation
            .angle_to(&last_kf.state.t_w_b.rotation);
        let shared = newest.seen.intersection(&last_kf.seen).count();
        let ratio = if newest.seen.is_empty() {
            0.0
        } else {
            shared as f64 / newest.seen.len() as f64
        };
        dt >= st.keyframe_max_interval_s
            || dp >= st.keyframe_min_translation_m
            || dr >= st.keyframe_min_rotation_rad
            || ratio < st.keyframe_covisibility_ratio
    }

    /// The cached information of IMU factor `k` (computed when the cache is stale).
    fn imu_information(&self, k: usize, f: &ImuFactor) -> Matrix15 {
        match self.imu_info.get(k) {
            Some(i) if self.imu_info.len() == self.imu_factors.len() => *i,
            _ => f.information(),
        }
    }

    fn frame_index(&self, stamp: Timestamp) -> Option<usize> {
        self.frames.iter().position(|f| f.state.timestamp == stamp)
    }

    /// Whitened residual norm and weight of an observation.
    fn reprojection(
        &self,
        state: &NavState,
        point: &Point3<f64>,
        f: &StereoFactor,
    ) -> Option<(crate::factors::StereoResidual, f64, f64)> {
        let r = f.evaluate(
            &self.settings.rig,
            &self.settings.t_b_c,
            &state.t_w_b,
            point,
            0.05,
        )?;
        let s = r.residual.norm() / self.settings.pixel_sigma_px;
        Some((r, s, self.settings.robust_loss.weight(s)))
    }

    /// The total cost at the given states and landmarks.
    fn cost(&self, states: &[NavState], landmarks: &BTreeMap<u64, Point3<f64>>) -> f64 {
        let mut c = 0.0;
        for (k, f) in self.imu_factors.iter().enumerate() {
            let r = f.evaluate(&states[k], &states[k + 1]).residual;
            c += (r.transpose() * self.imu_information(k, f) * r)[(0, 0)];
        }
        for p in &self.priors {
            if let Some(d) = self.prior_delta(p, states) {
                let mut hd = 0.0;
                for i in 0..d.len() {
                    let mut row = 0.0;
                    for (j, dj) in d.iter().enumerate() {
                        row += p.h[(i, j)] * dj;
                    }
                    hd += d[i] * row - 2.0 * p.b[i] * d[i];
                }
                c += hd;
            }
        }
        for (k, fr) in self.frames.iter().enumerate() {
            for (id, f) in &fr.observations {
                let Some(pt) = landmarks.get(id) else {
                    continue;
                };
                match f.evaluate(
                    &self.settings.rig,
                    &self.settings.t_b_c,
                    &states[k].t_w_b,
                    pt,
                    0.05,
                ) {
                    Some(r) => {
                        c += self
                            .settings
                            .robust_loss
                            .cost(r.residual.norm() / self.settings.pixel_sigma_px)
                    }
                    None => c += self.settings.robust_loss.cost(1e3),
                }
            }
        }
        c
    }

    fn prior_delta(&self, p: &Prior, states: &[NavState]) -> Option<Vec<f64>> {
        let mut d = Vec::with_capacity(15 * p.stamps.len());
        for (stamp, lin) in p.stamps.iter().zip(&p.lin) {
            let k = self.frame_index(*stamp)?;
            d.extend_from_slice(&states[k].boxminus(lin));
        }
        Some(d)
    }

    /// Builds the normal equations `H dx = b` (b = -gradient / 2) over frames and landmarks.
    fn linearize(&self, states: &[NavState], landmarks: &BTreeMap<u64, Point3<f64>>) -> Linear {
        let n = 15 * states.len();
        let mut h = Mat::<f64>::zeros(n, n);
        let mut b = vec![0.0; n];
        for (k, f) in self.imu_factors.iter().enumerate() {
            let r = f.evaluate(&states[k], &states[k + 1]);
            let info = self.imu_information(k, f);
            let jti = r.jacobian_i.transpose() * info;
            let jtj = r.jacobian_j.transpose() * info;
            add_block(&mut h, 15 * k, 15 * k, &(jti * r.jacobian_i));
            add_block(&mut h, 15 * k, 15 * (k + 1), &(jti * r.jacobian_j));
            add_block(&mut h, 15 * (k + 1), 15 * k, &(jtj * r.jacobian_i));
            add_block(&mut h, 15 * (k + 1), 15 * (k + 1), &(jtj * r.jacobian_j));
            let gi = jti * r.residual;
            let gj = jtj * r.residual;
            for q in 0..15 {
                b[15 * k + q] -= gi[q];
                b[15 * (k + 1) + q] -= gj[q];
            }
        }
        for p in &self.priors {
            let Some(d) = self.prior_delta(p, states) else {
                continue;
            };
            let idx: Vec<usize> = p
                .stamps
                .iter()
                .filter_map(|s| self.frame_index(*s))
                .collect();
            for (a, &ka) in idx.iter().enumerate() {
                for qa in 0..15 {
                    let ra = 15 * a + qa;
                    let mut hd = 0.0;
                    for (c, &kc) in idx.iter().enumerate() {
                        for qc in 0..15 {
                            let v = p.h[(ra, 15 * c + qc)];
                            h[(15 * ka + qa, 15 * kc + qc)] += v;
                            hd += v * d[15 * c + qc];
                        }
                    }
                    b[15 * ka + qa] += p.b[ra] - hd;
                }
            }
        }
        // Landmarks.
        let mut by_lm: BTreeMap<u64, LandmarkBlock> = BTreeMap::new();
        let w0 = 1.0 / self.settings.pixel_sigma_px.powi(2);
        for (k, fr) in self.frames.iter().enumerate() {
            for (id, f) in &fr.observations {
                let Some(pt) = landmarks.get(id) else {
                    continue;
                };
                let Some((r, _, w)) = self.reprojection(&states[k], pt, f) else {
                    continue;
                };
                accumulate_observation(&mut h, &mut b, &mut by_lm, k, *id, &r, w * w0);
            }
        }
        let mut lms: Vec<LandmarkBlock> = by_lm.into_values().collect();
        lms.sort_by_key(|l| l.id);
        Linear {
            h,
            b,
            landmarks: lms,
        }
    }

    /// Solves the damped system with the landmark Schur complement; returns (dx, dl).
    fn solve(&self, lin: &Linear, lambda: f64) -> Option<(Vec<f64>, Vec<Vector3<f64>>)> {
        let n = lin.b.len();
        let mut s = lin.h.clone();
        for i in 0..n {
            s[(i, i)] += lambda * s[(i, i)].max(1e-6) + 1e-9;
        }
        let mut rhs = Mat::<f64>::zeros(n, 1);
        for i in 0..n {
            rhs[(i, 0)] = lin.b[i];
        }
        let mut inv_ll = Vec::with_capacity(lin.landmarks.len());
        for l in &lin.landmarks {
            let mut hll = l.h_ll;
            for i in 0..3 {
                hll[(i, i)] += lambda * hll[(i, i)].max(1e-9) + 1e-9;
            }
            let inv = hll.try_inverse()?;
            // Only the lower triangle: the Cholesky below reads nothing else. `h_xl` is in
            // frame order, so `kc >= ka` for the later entries.
            for (ia, (ka, ba)) in l.h_xl.iter().enumerate() {
                let bai = ba * inv;
                let g = bai * l.b_l;
                for q in 0..6 {
                    rhs[(15 * ka + q, 0)] -= g[q];
                }
                for (kc, bc) in &l.h_xl[ia..] {
                    let m = bai * bc.transpose();
                    for i in 0..6 {
                        for j in 0..6 {
                            s[(15 * kc + j, 15 * ka + i)] -= m[(i, j)];
                        }
                    }
                }
            }
            inv_ll.push(inv);
        }
        let llt = s.llt(faer::Side::Lower).ok()?;
        let x = llt.solve(&rhs);
        let dx: Vec<f64> = (0..n).map(|i| x[(i, 0)]).collect();
        if dx.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let dl = lin
            .landmarks
            .iter()
            .zip(&inv_ll)
            .map(|(l, inv)| {
                let mut r = l.b_l;
                for (k, bk) in &l.h_xl {
                    let xk = SVector::<f64, 6>::from_fn(|q, _| dx[15 * k + q]);
                    r -= bk.transpose() * xk;
                }
                inv * r
            })
            .collect();
        Some((dx, dl))
    }

    /// Levenberg-Marquardt; returns (iterations, initial cost, final cost, solved).
    fn optimize(&mut self, started: Instant) -> (usize, f64, f64, bool) {
        let mut states: Vec<NavState> = self.frames.iter().map(|f| f.state).collect();
        let mut lms = self.landmarks.clone();
        let c0 = self.cost(&states, &lms);
        let mut cost = c0;
        let mut lambda = 1e-4;
        let mut iterations = 0;
        let mut solved = true;
        while iterations < self.settings.max_iterations {
            if iterations > 0
                && self
                    .settings
                    .max_update_time_s
                    .is_some_and(|budget| started.elapsed().as_secs_f64() > budget)
            {
                break;
            }
            iterations += 1;
            let lin = self.linearize(&states, &lms);
            let mut accepted = false;
            for _ in 0..6 {
                let Some((dx, dl)) = self.solve(&lin, lambda) else {
                    lambda *= 10.0;
                    continue;
                };
                let new_states: Vec<NavState> = states
                    .iter()
                    .enumerate()
                    .map(|(k, s)| {
                        let mut d = [0.0; 15];
                        d.copy_from_slice(&dx[15 * k..15 * k + 15]);
                        s.boxplus(&d)
                    })
                    .collect();
                let mut new_lms = lms.clone();
                for (l, d) in lin.landmarks.iter().zip(&dl) {
                    if let Some(p) = new_lms.get_mut(&l.id) {
                        *p += d;
                    }
                }
                let new_cost = self.cost(&new_states, &new_lms);
                if new_cost.is_finite() && new_cost <= cost {
                    let step = dx.iter().map(|v| v * v).sum::<f64>().sqrt();
                    let rel = (cost - new_cost) / cost.max(1e-12);
                    states = new_states;
                    lms = new_lms;
                    cost = new_cost;
                    lambda = (lambda * 0.3).max(1e-8);
                    accepted = true;
                    if step < 1e-7 || rel < 1e-7 {
                        iterations = self.settings.max_iterations;
                    }
                    break;
                }
                lambda *= 8.0;
            }
            if !accepted {
                if lambda > 1e3 && cost > 0.0 && iterations == 1 {
                    solved = self.solve(&lin, 1e-3).is_some();
                }
                break;
            }
        }
        for (f, s) in self.frames.iter_mut().zip(&states) {
            f.state = *s;
        }
        self.landmarks = lms;
        (iterations, c0, cost, solved)
    }

    fn remove_outliers(&mut self) {
        let gate = self.settings.outlier_gate_sigma;
        let rig = self.settings.rig;
        let t_b_c = self.settings.t_b_c;
        let sigma = self.settings.pixel_sigma_px;
        let lms = &self.landmarks;
        for fr in &mut self.frames {
            let state = fr.state;
            fr.observations.retain(|(id, f)| {
                lms.get(id).is_some_and(|p| {
                    f.evaluate(&rig, &t_b_c, &state.t_w_b, p, 0.05)
                        .is_some_and(|r| r.residual.norm() / sigma <= gate)
                })
            });
        }
    }

    fn drop_unobserved_landmarks(&mut self) {
        let observed: BTreeSet<u64> = self
            .frames
            .iter()
            .flat_map(|f| f.observations.iter().map(|(id, _)| *id))
            .collect();
        self.landmarks.retain(|id, _| observed.contains(id));
    }

    /// Marginalises the oldest frame and every landmark it observes (with all their
    /// observations by the other frames) into a prior on the remaining frames: the Schur
    /// complement on the information form.
    fn marginalize_oldest(&mut self) {
        if self.frames.len() < 2 {
            return;
        }
        let states: Vec<NavState> = self.frames.iter().map(|f| f.state).collect();
        let n = 15 * states.len();
        // The system of the factors touching frame 0.
        let mut h = Mat::<f64>::zeros(n, n);
        let mut b = vec![0.0; n];
        {
            let f = &self.imu_factors[0];
            let r = f.evaluate(&states[0], &states[1]);
            let info = self.imu_information(0, f);
            let jti = r.jacobian_i.transpose() * info;
            let jtj = r.jacobian_j.transpose() * info;
            add_block(&mut h, 0, 0, &(jti * r.jacobian_i));
            add_block(&mut h, 0, 15, &(jti * r.jacobian_j));
            add_block(&mut h, 15, 0, &(jtj * r.jacobian_i));
            add_block(&mut h, 15, 15, &(jtj * r.jacobian_j));
            let gi = jti * r.residual;
            let gj = jtj * r.residual;
            for q in 0..15 {
                b[q] -= gi[q];
                b[15 + q] -= gj[q];
            }
        }
        let oldest_stamp = states[0].timestamp;
        let (touching, keep): (Vec<Prior>, Vec<Prior>) = std::mem::take(&mut self.priors)
            .into_iter()
            .partition(|p| p.stamps.contains(&oldest_stamp));
        for p in &touching {
            let Some(d) = self.prior_delta(p, &states) else {
                continue;
            };
            let idx: Vec<usize> = p
                .stamps
                .iter()
                .filter_map(|s| self.frame_index(*s))
                .collect();
            for (a, &ka) in idx.iter().enumerate() {
                for qa in 0..15 {
                    let mut hd = 0.0;
                    for (c, &kc) in idx.iter().enumerate() {
                        for qc in 0..15 {
                            let v = p.h[(15 * a + qa, 15 * c + qc)];
                            h[(15 * ka + qa, 15 * kc + qc)] += v;
                            hd += v * d[15 * c + qc];
                        }
                    }
                    b[15 * ka + qa] += p.b[15 * a + qa] - hd;
                }
            }
        }
        // Every landmark frame 0 observes is marginalised with it, together with all its
        // observations in the window (the exact Schur complement: no information is dropped
        // and none is counted twice). A later observation of the same id starts a new
        // landmark.
        let marg: BTreeSet<u64> = self.frames[0]
            .observations
            .iter()
            .map(|(id, _)| *id)
            .filter(|id| self.landmarks.contains_key(id))
            .collect();
        let w0 = 1.0 / self.settings.pixel_sigma_px.powi(2);
        let mut by_lm: BTreeMap<u64, LandmarkBlock> = BTreeMap::new();
        for (k, fr) in self.frames.iter().enumerate() {
            for (id, f) in &fr.observations {
                if !marg.contains(id) {
                    continue;
                }
                let Some(pt) = self.landmarks.get(id) else {
                    continue;
                };
                let Some((r, _, w)) = self.reprojection(&states[k], pt, f) else {
                    continue;
                };
                accumulate_observation(&mut h, &mut b, &mut by_lm, k, *id, &r, w * w0);
            }
        }
        for l in by_lm.values() {
            let Some(inv) = (l.h_ll + Matrix3::identity() * 1e-9).try_inverse() else {
                continue;
            };
            for (ka, ba) in &l.h_xl {
                let m = ba * inv;
                let g = m * l.b_l;
                for q in 0..6 {
                    b[15 * ka + q] -= g[q];
                }
                for (kc, bc) in &l.h_xl {
                    add_block(&mut h, 15 * ka, 15 * kc, &(-(m * bc.transpose())));
                }
            }
        }
        for fr in &mut self.frames {
            fr.observations.retain(|(id, _)| !marg.contains(id));
        }
        for id in &marg {
            self.landmarks.remove(id);
        }
        // Schur out frame 0.
        let nr = n - 15;
        let mut h00 = Mat::<f64>::zeros(15, 15);
        for i in 0..15 {
            for j in 0..15 {
                h00[(i, j)] = h[(i, j)];
            }
            h00[(i, i)] += 1e-9;
        }
        let mut rhs = Mat::<f64>::zeros(15, nr + 1);
        for i in 0..15 {
            for j in 0..nr {
                rhs[(i, j)] = h[(i, 15 + j)];
            }
            rhs[(i, nr)] = b[i];
        }
        let Ok(llt) = h00.llt(faer::Side::Lower) else {
            log::warn!(
                "marginalisation: singular block; dropping the oldest frame without a prior"
            );
            self.priors = keep;
            self.drop_oldest();
            return;
        };
        let x = llt.solve(&rhs);
        let mut hp = Mat::<f64>::zeros(nr, nr);
        let mut bp = vec![0.0; nr];
        for i in 0..nr {
            for j in 0..nr {
                let mut acc = h[(15 + i, 15 + j)];
                for q in 0..15 {
                    acc -= h[(15 + i, q)] * x[(q, j)];
                }
                hp[(i, j)] = acc;
            }
            let mut acc = b[15 + i];
            for q in 0..15 {
                acc -= h[(15 + i, q)] * x[(q, nr)];
            }
            bp[i] = acc;
        }
        // Symmetrise.
        for i in 0..nr {
            for j in 0..i {
                let v = 0.5 * (hp[(i, j)] + hp[(j, i)]);
                hp[(i, j)] = v;
                hp[(j, i)] = v;
            }
        }
        self.priors = keep;
        self.priors.push(Prior {
            stamps: states[1..].iter().map(|s| s.timestamp).collect(),
            lin: states[1..].to_vec(),
            h: hp,
            b: bp,
        });
        self.drop_oldest();
    }

    fn drop_oldest(&mut self) {
        self.frames.remove(0);
        if !self.imu_factors.is_empty() {
            self.imu_factors.remove(0);
        }
        if !self.imu_info.is_empty() {
            self.imu_info.remove(0);
        }
    }

    fn compute_newest_covariance(&self) -> Option<Matrix15> {
        let states: Vec<NavState> = self.frames.iter().map(|f| f.state).collect();
        let lin = self.linearize(&states, &self.landmarks);
        let n = lin.b.len();
        // Schur complement without damping: reuse the solver with lambda 0 to build S.
        let mut s = lin.h.clone();
        for l in &lin.landmarks {
            let Some(inv) = (l.h_ll + Matrix3::identity() * 1e-9).try_inverse() else {
                continue;
            };
            // Lower triangle only, as in `solve`.
            for (ia, (ka, ba)) in l.h_xl.iter().enumerate() {
                let bai = ba * inv;
                for (kc, bc) in &l.h_xl[ia..] {
                    let m = bai * bc.transpose();
                    for i in 0..6 {
                        for j in 0..6 {
                            s[(15 * kc + j, 15 * ka + i)] -= m[(i, j)];
                        }
                    }
                }
            }
        }
        for i in 0..n {
            s[(i, i)] += 1e-12;
        }
        let llt = s.llt(faer::Side::Lower).ok()?;
        let off = n - 15;
        let mut e = Mat::<f64>::zeros(n, 15);
        for q in 0..15 {
            e[(off + q, q)] = 1.0;
        }
        let x = llt.solve(&e);
        let cov = Matrix15::from_fn(|i, j| x[(off + i, j)]);
        cov.iter().all(|v| v.is_finite()).then_some(cov)
    }

    fn assess(&self, solved: bool, observations: usize) -> EstimatorStatus {
        let st = &self.settings;
        if !solved {
            return EstimatorStatus::Unreliable(UnreliableReason::SolveFailed);
        }
        if observations < st.min_observations {
            return EstimatorStatus::Unreliable(UnreliableReason::TooFewObservations {
                count: observations,
                min: st.min_observations,
            });
        }
        let Some(s) = self.newest_state() else {
            return EstimatorStatus::Initializing;
        };
        if !s.is_finite() {
            return EstimatorStatus::Unreliable(UnreliableReason::SolveFailed);
        }
        let (gb, ab) = (s.gyro_bias.norm(), s.accel_bias.norm());
        if gb > st.max_gyro_bias_rad_s || ab > st.max_accel_bias_m_s2 {
            return EstimatorStatus::Unreliable(UnreliableReason::BiasOutOfRange {
                gyro_bias_rad_s: gb,
                accel_bias_m_s2: ab,
            });
        }
        match self.newest_covariance {
            None => EstimatorStatus::Unreliable(UnreliableReason::SolveFailed),
            Some(c) => {
                let std = (6..9)
                    .map(|i| c[(i, i)].max(0.0).sqrt())
                    .fold(0.0, f64::max);
                if !std.is_finite() || std > st.max_velocity_std_m_s {
                    EstimatorStatus::Unreliable(UnreliableReason::CovarianceTooLarge {
                        velocity_std_m_s: std,
                    })
                } else {
                    EstimatorStatus::Tracking
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_rest(ns: i64) -> ImuSample {
        ImuSample {
            timestamp: Timestamp::from_nanos(ns),
            gyro_rad_s: Vector3::zeros(),
            accel_m_s2: Vector3::new(0.0, 0.0, 9.81),
        }
    }

    #[test]
    fn settings_are_validated() {
        assert!(Estimator::new(EstimatorSettings::default()).is_ok());
        let bad = [
            EstimatorSettings {
                pixel_sigma_px: 0.0,
                ..EstimatorSettings::default()
            },
            EstimatorSettings {
                max_keyframes: 1,
                ..EstimatorSettings::default()
            },
            EstimatorSettings {
                max_depth_m: 0.1,
                ..EstimatorSettings::default()
            },
            EstimatorSettings {
                gravity_m_s2: f64::NAN,
                ..EstimatorSettings::default()
            },
            EstimatorSettings {
                robust_loss: crate::RobustLoss::Huber(-1.0),
                ..EstimatorSettings::default()
            },
            EstimatorSettings {
                max_iterations: 0,
                ..EstimatorSettings::default()
            },
        ];
        for s in bad {
            assert!(
                matches!(Estimator::new(s), Err(VioError::InvalidSetting { .. })),
                "{s:?}"
            );
        }
    }

    #[test]
    fn imu_stream_errors_are_reported() {
        let mut e = Estimator::new(EstimatorSettings::default()).unwrap();
        for k in 0..=200 {
            e.push_imu(at_rest(k * 5_000_000)).unwrap();
        }
        assert!(matches!(
            e.push_imu(at_rest(5_000_000)),
            Err(VioError::OutOfOrder { .. })
        ));
        let mut nan = at_rest(1_005_000_000);
        nan.gyro_rad_s.x = f64::NAN;
        assert!(matches!(e.push_imu(nan), Err(VioError::NonFinite(_))));
        let _ = e
            .push_stereo(Timestamp::from_nanos(1_000_000_000), &[])
            .unwrap();
        assert!(e.newest_state().is_some());
        assert!(matches!(
            e.push_stereo(Timestamp::from_nanos(900_000_000), &[]),
            Err(VioError::FrameOutOfOrder { .. })
        ));
        // A 0.2 s hole: reported, and the estimator restarts instead of integrating across it.
        assert!(matches!(
            e.push_imu(at_rest(1_200_000_000)),
            Err(VioError::Gap { .. })
        ));
        assert_eq!(
            e.status(),
            EstimatorStatus::Unreliable(UnreliableReason::ImuGap)
        );
        assert!(
            e.newest_state().is_none()
                && e.state_at(Timestamp::from_nanos(1_200_000_000)).is_none()
        );
    }
}
