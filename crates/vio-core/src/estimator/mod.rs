//! The sliding-window visual-inertial estimator.
//!
//! This module holds the public types and the public methods; each concern of the update
//! lives in a submodule (all are `impl Estimator` blocks on the one state below):
//!
//! - [`imu`]: the IMU buffer and the preintegrated factors between frames;
//! - [`startup`]: the start, from a standstill or while moving, and the initial prior;
//! - [`window`]: the frames of the window, their observations and landmarks, the keyframe
//!   choice;
//! - [`prior`]: the Gaussian priors that marginalisation leaves on the window;
//! - [`linear`]: the normal equations of the window (the dense Hessian assembly);
//! - [`solver`]: the cost and Levenberg-Marquardt on the landmark Schur complement;
//! - [`marginalize`]: marginalisation of the oldest keyframe into a prior;
//! - [`covariance`] and [`health`]: the newest state's covariance and the health verdict.

mod covariance;
mod health;
mod imu;
mod linear;
mod marginalize;
mod prior;
mod solver;
mod startup;
mod window;

use std::collections::BTreeMap;
// Ordered maps throughout: sums over landmarks must not depend on a per-process hash seed.
use std::time::Instant;

use nalgebra::{Point2, Point3};
use sensor_types::{ImuSample, Timestamp};

use crate::error::VioError;
use crate::factors::{ImuFactor, Matrix15};
use crate::init::PendingFrame;
use crate::preintegration::Preintegration;
use crate::settings::EstimatorSettings;
use crate::state::NavState;

use self::prior::Prior;
use self::window::Frame;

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
    /// The newest IMU interval disagreed with the images beyond
    /// [`EstimatorSettings::imu_consistency_gate`] (an accelerometer bias jump): its bias was
    /// released and the window optimised again.
    ImuInconsistent {
        /// The chi-square of the interval's motion residual before the release.
        chi2: f64,
    },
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

/// `state` propagated with the IMU `samples` (time order) to `t`, with `settings`' noise,
/// gravity and gap limit: the estimator's IMU-rate output ([`Estimator::state_at`]), for
/// whoever keeps a solution and the samples since. `None` for `t` before the state or
/// outside the samples.
#[must_use]
pub fn propagate(
    state: &NavState,
    samples: &[ImuSample],
    t: Timestamp,
    settings: &EstimatorSettings,
) -> Option<NavState> {
    if t == state.timestamp {
        return Some(*state);
    }
    let pre = Preintegration::between(
        samples,
        state.timestamp,
        t,
        state.gyro_bias,
        state.accel_bias,
        settings.imu_noise,
        settings.max_imu_gap_ns,
    )
    .ok()?;
    let mut out = pre.predict(state, settings.gravity_m_s2);
    out.timestamp = t;
    Some(out)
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
    /// Whether the initialisation has warned that the IMU does not reach the frames (once).
    warned_imu_behind: bool,
    /// World frames opened so far (see [`Estimator::epoch`]).
    epoch: u64,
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
            warned_imu_behind: false,
            epoch: 0,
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

    /// The window's landmarks (world points) by the id their observations carry, in id
    /// order.
    pub fn landmarks(&self) -> impl Iterator<Item = (u64, Point3<f64>)> + '_ {
        self.landmarks.iter().map(|(&id, &p)| (id, p))
    }

    /// The world frame the states are in: a count that grows each time the estimator opens a
    /// new one (each initialisation, each restart after an IMU gap). States and landmarks of
    /// different epochs are in different frames (each gravity-aligned, its origin and yaw
    /// where that initialisation put them); 0 before the first.
    #[must_use]
    pub fn epoch(&self) -> u64 {
        self.epoch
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

    /// Forgets the window and starts again: initialising from the next standstill, in a new
    /// world frame (a new [`epoch`](Self::epoch)); the IMU buffer is kept. For a caller that
    /// finds the solution inconsistent with what it knows (e.g. its gravity against a map's).
    pub fn restart(&mut self) {
        let imu = std::mem::take(&mut self.imu);
        self.reset();
        self.imu = imu;
    }

    /// Forgets everything (window, priors, IMU, pending frames): back to initialising, in a
    /// new world frame.
    fn reset(&mut self) {
        self.epoch += 1;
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

    /// The newest optimised state propagated with the buffered IMU to `t` (the IMU-rate /
    /// controller-rate output). `None` before initialisation, for `t` before the newest
    /// optimised state or after the newest IMU sample.
    #[must_use]
    pub fn state_at(&self, t: Timestamp) -> Option<NavState> {
        propagate(&self.newest_state()?, &self.imu, t, &self.settings)
    }

    /// Starts from a known state (e.g. after a standstill detected elsewhere, or ground truth
    /// in tests), clearing the window. The next stereo frame becomes the first keyframe.
    pub fn initialize(&mut self, state: NavState) {
        self.initialize_with_velocity_sigma(state, self.settings.init_velocity_sigma_m_s);
    }

    /// Adds a stereo frame of feature observations at `timestamp` and runs one bounded
    /// optimisation of the window. The IMU must have been pushed up to a sample at or after
    /// `timestamp` (a recording whose IMU and camera clocks do not put a sample exactly on the
    /// frame needs the next one).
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
        if self.frames.is_empty() && !self.start_from_standstill(timestamp, observations)? {
            return self.try_moving_init(started, outcome);
        }
        let Some(new) = self.open_frame(timestamp)? else {
            return Ok(outcome);
        };
        self.attach_observations(new.index, observations);
        self.refresh_preintegrations()?;

        // Optimise.
        let (iterations, c0, mut c1, mut solved) = self.optimize(started);
        outcome.iterations = iterations;
        outcome.initial_cost = c0;
        self.remove_outliers();
        // The IMU against the images: a jump of the accelerometer bias shows as a newest
        // interval far outside its noise; release the bias there and solve again.
        let mut inconsistent = self.release_inconsistent_bias();
        if inconsistent.is_some() {
            let (more, _, cost, ok) = self.optimize(started);
            outcome.iterations += more;
            (c1, solved) = (cost, ok);
            self.remove_outliers();
            // Trusted again if the released bias explains the IMU.
            let after = self.newest_motion_chi2();
            log::debug!("after the release: motion chi2 {after:.1}");
            if after <= self.settings.imu_consistency_gate {
                inconsistent = None;
            }
        }
        outcome.final_cost = c1;
        outcome.observations_used = self.frames.last().map_or(0, |f| f.observations.len());

        // Keyframe decision and marginalisation.
        (outcome.keyframe, outcome.marginalised) = self.close_frame(new.first);
        self.drop_unobserved_landmarks();
        self.newest_covariance = self.compute_newest_covariance();
        self.status = match inconsistent {
            Some(chi2) if solved => {
                EstimatorStatus::Unreliable(UnreliableReason::ImuInconsistent { chi2 })
            }
            _ => self.assess(solved, outcome.observations_used),
        };
        outcome.status = self.status;
        outcome.update_time_s = started.elapsed().as_secs_f64();
        self.prune_imu();
        Ok(outcome)
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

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
            EstimatorSettings {
                imu_consistency_gate: f64::NAN,
                ..EstimatorSettings::default()
            },
            EstimatorSettings {
                imu_consistency_gate: 0.0,
                ..EstimatorSettings::default()
            },
        ];
        // An infinite gate is allowed: the bias is never released.
        assert!(
            Estimator::new(EstimatorSettings {
                imu_consistency_gate: f64::INFINITY,
                ..EstimatorSettings::default()
            })
            .is_ok()
        );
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
        // A 0.2 s hole: reported, and the estimator restarts instead of integrating across it,
        // in a new world frame.
        let epoch = e.epoch();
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
        assert!(e.epoch() > epoch, "{} -> {}", epoch, e.epoch());
        assert_eq!(e.landmarks().count(), 0);
        // Asked to, it starts again too, keeping its IMU (a state is propagated from it once
        // it has initialised again).
        let epoch = e.epoch();
        e.restart();
        assert_eq!(e.epoch(), epoch + 1);
        assert_eq!(e.status(), EstimatorStatus::Initializing);
        assert!(e.newest_state().is_none());
        assert!(e.push_imu(at_rest(1_205_000_000)).is_ok());
    }
}
