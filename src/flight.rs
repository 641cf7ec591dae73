//! A closed-loop flight: operator → safety filter → PX4-style controller → quadrotor, in a
//! simulated world, with the paper's metrics and ground-truth collision checks.

use std::time::Instant;

use cbf_filter::FilterStatus;
use mav_model::{
    ClosedLoop, ControllerSettings, DynamicsSettings, PositionReference, QuadrotorState,
    VehicleParams,
};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use sensor_types::Timestamp;
use sim_sensors::{BodyBox, ImuSettings, ImuSimulator, StereoCamera, TrueState, World};

use crate::certifier::{FilterModel, TrajectorySettings};
use crate::estimation::{GroundTruthState, StateEstimate, StateEstimator};
use crate::{Operator, Perception, PipelineError, PipelineSettings, SafetyPipeline};

/// Where the filter's noise bound `ε` comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MarginSource {
    /// A fixed bound in metres (the paper: 0.1 m in simulation).
    Fixed(f64),
    /// The online identifier's residual quantile (see `mav_model::ClosedLoopIdentifier`).
    Identified,
}

/// Settings of a [`Flight`]. `Default` is the paper's simulation (an RMF-Owl, position loop at
/// 60 Hz) with every reference certified at every controller tick by the flight it causes
/// ([`FilterModel::Trajectory`]). The paper's filter is `pipeline.filter_model:
/// FilterModel::Position` with `filter_rate_hz: 6.0` (`ε = 0.1 m`, `p₁ = 0.45`, `p₂ =
/// 10⁻³`, plus what this workspace adds to it: up to 4 sequential-QP refinements, a 0.2 m
/// bound on the reference step and references that keep 0.1 m themselves);
/// [`FilterModel::LOOKAHEAD`] the 6-state look-ahead QP at every tick.
#[derive(Clone, Debug)]
pub struct FlightSettings {
    /// The vehicle.
    pub vehicle: VehicleParams,
    /// Rate of the position loop, Hz.
    pub control_rate_hz: f64,
    /// Rate of the operator and the safety filter with [`FilterModel::Position`], Hz;
    /// `control_rate_hz` divided by a whole number. The certified reference is held between
    /// filter ticks. (With [`FilterModel::Lookahead`] the filter runs at every control tick.)
    pub filter_rate_hz: f64,
    /// Rate of the dynamics and of the inner (attitude, rate) loops, Hz; a whole multiple of
    /// `control_rate_hz`. Collisions are checked at this rate.
    pub dynamics_rate_hz: f64,
    /// The on-board pipeline's settings: the filter (`filter: None` flies the operator's
    /// references unfiltered, the filter still running in the shadow to count the unsafe
    /// ones), its model, margins, extent and fail-safe ages. The flight sets the parts that
    /// describe its own vehicle and loop: `trajectory.vehicle` and `trajectory.controller`,
    /// `body_box_m`, and `identification_lag_ticks` (one filter period).
    pub pipeline: PipelineSettings,
    /// Where the vehicle starts (hovering), world frame, m.
    pub start_w: Vector3<f64>,
    /// The simulated IMU (used when the estimator asks for IMU data).
    pub imu: ImuSettings,
    /// Stereo frames per second (rendered, or tracked as features, when the estimator asks
    /// for them), Hz.
    pub stereo_rate_hz: f64,
    /// Landmarks per square metre of the world's surfaces for the simulated feature tracker.
    pub landmarks_per_m2: f64,
    /// Seed of the simulated IMU and feature tracker.
    pub seed: u64,
}

impl Default for FlightSettings {
    fn default() -> Self {
        Self {
            vehicle: VehicleParams::rmf_owl(),
            control_rate_hz: 60.0,
            filter_rate_hz: 6.0,
            dynamics_rate_hz: 1200.0,
            pipeline: PipelineSettings::default(),
            start_w: Vector3::new(0.0, 0.0, 1.0),
            imu: ImuSettings::default(),
            stereo_rate_hz: 20.0,
            landmarks_per_m2: 32.0,
            seed: 1,
        }
    }
}

/// Why the fail-safe held the vehicle at a filter tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FailSafe {
    /// The filter found no input satisfying every constraint.
    Infeasible,
    /// The estimator's health said the state cannot be trusted (or there is none).
    EstimatorUntrusted,
    /// The state estimate was older than `max_state_age_s`.
    StateStale,
    /// The map was older than `max_map_age_s`.
    MapStale,
}

/// How often each fail-safe reason occurred, in filter ticks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FailSafeCounts {
    /// [`FailSafe::Infeasible`].
    pub infeasible: usize,
    /// [`FailSafe::EstimatorUntrusted`].
    pub estimator_untrusted: usize,
    /// [`FailSafe::StateStale`].
    pub state_stale: usize,
    /// [`FailSafe::MapStale`].
    pub map_stale: usize,
}

impl FailSafeCounts {
    fn count(&mut self, reason: FailSafe) {
        match reason {
            FailSafe::Infeasible => self.infeasible += 1,
            FailSafe::EstimatorUntrusted => self.estimator_untrusted += 1,
            FailSafe::StateStale => self.state_stale += 1,
            FailSafe::MapStale => self.map_stale += 1,
        }
    }

    /// All fail-safe ticks.
    #[must_use]
    pub fn total(&self) -> usize {
        self.infeasible + self.estimator_untrusted + self.state_stale + self.map_stale
    }
}

/// One filter tick of a flight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickRecord {
    /// Time since the start, s.
    pub t_s: f64,
    /// True position at the tick, m.
    pub position_w: Vector3<f64>,
    /// The estimated position the filter used (`None` without an estimate), m.
    pub estimated_w: Option<Vector3<f64>>,
    /// The operator's reference.
    pub teleop_w: Vector3<f64>,
    /// The reference sent to the controller.
    pub applied_w: Vector3<f64>,
    /// The barrier at the vehicle's envelope, `min h − d`, m (NaN without an estimate).
    pub h_m: f64,
    /// `min h − d` of the envelope placed at the operator's reference, m: negative when the
    /// reference itself is unsafe (NaN without an estimate).
    pub teleop_h_m: f64,
    /// The same at the applied reference, m.
    pub applied_h_m: f64,
    /// `‖applied − teleop‖`, m.
    pub correction_m: f64,
    /// The filter's verdict on the operator's reference (`None` when it could not run).
    pub status: Option<FilterStatus>,
    /// Why the vehicle was held, if it was.
    pub fail_safe: Option<FailSafe>,
    /// Smallest true clearance bound of the body (centre distance − circumscribed radius)
    /// until the next filter tick, m.
    pub clearance_m: f64,
    /// Whether the body box touched the world before the next filter tick.
    pub collided: bool,
}

/// The paper's Table I metrics of one flight, plus ground truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightSummary {
    /// Distance travelled by the vehicle, m (`d`), summed over the dynamics steps.
    pub distance_m: f64,
    /// Filter ticks whose operator reference lies outside the safe set of the filter's
    /// barrier (`min h − d < 0` over the envelope at the reference): the paper's `N_c` of the
    /// teleop input, "time steps with unsafe actions" (a vehicle at that reference collides
    /// with the map's occupied or unknown space).
    pub unsafe_teleop_references: usize,
    /// The same for the applied reference: the paper's `N_c` of the filtered input.
    pub unsafe_applied_references: usize,
    /// Filter ticks whose operator reference violated the (stricter) CBF condition, robust
    /// margin included (a reference only clipped by the step bound does not count).
    pub unsafe_teleop_ticks: usize,
    /// Filter ticks whose *applied* reference violated it (the ticks the filter could not
    /// certify, the teleop count without the filter).
    pub unsafe_applied_ticks: usize,
    /// Smallest `h − d` of the filter's barrier at the filter ticks, m (`h_min`; the
    /// mapped TESDF when mapping, not the truth: see `min_clearance_bound_m` for that).
    pub h_min_m: f64,
    /// Mean correction `‖δu‖` over the ticks, m.
    pub mean_correction_m: f64,
    /// Filter ticks at which the operator's reference was in the safe set (`min h − d ≥ 0`
    /// over the envelope placed there).
    pub safe_teleop_ticks: usize,
    /// Mean correction over those ticks, m: what the filter changed of references it could
    /// have flown as they were, apart from where their flights led (`mean_correction_m` also
    /// counts the ticks at which the operator pushed into an obstacle or unknown space).
    pub mean_correction_safe_teleop_m: f64,
    /// Filter ticks at which the vehicle and the operator's reference were both at least
    /// [`FREE_SPACE_CLEARANCE_M`] inside the safe set (`min h − d` over the envelope): the
    /// ticks at which a transparent filter leaves the reference alone.
    pub free_space_ticks: usize,
    /// Those of them at which the applied reference was the operator's, bit for bit.
    pub free_space_untouched_ticks: usize,
    /// Filter ticks at which the fail-safe held the vehicle.
    pub fail_safe_ticks: usize,
    /// The same, by reason.
    pub fail_safe: FailSafeCounts,
    /// Dynamics steps at which the body box intersected the true geometry.
    pub collision_steps: usize,
    /// Smallest true distance from the vehicle's centre to the geometry, minus the body's
    /// circumscribed radius, over the dynamics steps: a lower bound on the true clearance of
    /// the body, m.
    pub min_clearance_bound_m: f64,
    /// Root mean square of the estimated position's error at the filter ticks, m.
    pub position_error_rms_m: f64,
    /// Largest error of the estimated position at the filter ticks, m.
    pub position_error_max_m: f64,
}

/// How far inside the safe set (`min h − d`, m) the vehicle and the operator's reference must
/// both be for a tick to count in [`FlightSummary::free_space_ticks`].
pub const FREE_SPACE_CLEARANCE_M: f64 = 0.3;

impl FlightSummary {
    /// The fraction of the free-space ticks at which the reference passed untouched (NaN
    /// without any).
    #[must_use]
    pub fn transparency(&self) -> f64 {
        self.free_space_untouched_ticks as f64 / self.free_space_ticks as f64
    }
}

/// A flight and its record.
#[derive(Clone, Debug)]
pub struct FlightReport {
    /// One record per filter tick.
    pub ticks: Vec<TickRecord>,
    /// The metrics.
    pub summary: FlightSummary,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Wall-clock time of the run, s (not part of the deterministic results).
    pub wall_time_s: f64,
}

impl FlightReport {
    /// Simulated seconds per wall-clock second (≥ 1: faster than real time).
    #[must_use]
    pub fn real_time_factor(&self) -> f64 {
        self.sim_time_s / self.wall_time_s.max(1e-9)
    }

    /// The fraction of the filter ticks at which the operator's reference was in the safe set
    /// ([`FlightSummary::safe_teleop_ticks`]; 0 without ticks).
    #[must_use]
    pub fn safe_teleop_share(&self) -> f64 {
        self.summary.safe_teleop_ticks as f64 / self.ticks.len().max(1) as f64
    }
}

/// A closed-loop flight in a simulated world: the vehicle and its sensors are simulated; the
/// on-board part (estimator, perception, filter, fail-safe) sees only the sensor data.
///
/// Per controller tick: the operator's reference, the depth frame due (integrated with the
/// *estimated* pose), the filter (at every tick or at `filter_rate_hz`), then the dynamics
/// steps, with the IMU samples and stereo frames the estimator asks for.
pub struct Flight<'w> {
    world: &'w World,
    settings: FlightSettings,
    vehicle: ClosedLoop,
    pipeline: SafetyPipeline,
    body: BodyBox,
    body_radius_m: f64,
    steps_per_tick: usize,
    ticks_per_filter: usize,
    steps_per_imu: usize,
    steps_per_stereo: usize,
    imu: ImuSimulator,
    stereo: Option<StereoCamera>,
    t_b_l: Isometry3<f64>,
    progress: Option<Box<dyn FnMut(f64) + 'w>>,
    tracker: Option<vio_core::sim::SimulatedTracker>,
    /// Velocity at the last IMU sample (the next one reports the mean acceleration since).
    imu_velocity: Vector3<f64>,
}

impl<'w> Flight<'w> {
    /// A vehicle hovering at `settings.start_w` in `world`.
    ///
    /// # Errors
    /// [`PipelineError::InvalidSetting`] for rates that do not divide, and the errors of the
    /// vehicle and filter constructors.
    pub fn new(world: &'w World, settings: FlightSettings) -> Result<Self, PipelineError> {
        let whole =
            |ratio: f64| ratio.is_finite() && ratio >= 1.0 && (ratio - ratio.round()).abs() < 1e-9;
        let ratio = settings.dynamics_rate_hz / settings.control_rate_hz;
        if !whole(ratio) {
            return Err(PipelineError::InvalidSetting {
                name: "dynamics_rate_hz",
                value: settings.dynamics_rate_hz,
                requirement: "a whole multiple of control_rate_hz",
            });
        }
        let filter_ratio = match settings.pipeline.filter_model {
            FilterModel::Position => settings.control_rate_hz / settings.filter_rate_hz,
            FilterModel::Lookahead { .. } | FilterModel::Trajectory => 1.0,
        };
        if !whole(filter_ratio) {
            return Err(PipelineError::InvalidSetting {
                name: "filter_rate_hz",
                value: settings.filter_rate_hz,
                requirement: "control_rate_hz divided by a whole number",
            });
        }
        let imu_ratio = settings.dynamics_rate_hz / settings.imu.rate_hz;
        if !whole(imu_ratio) {
            return Err(PipelineError::InvalidSetting {
                name: "imu.rate_hz",
                value: settings.imu.rate_hz,
                requirement: "dynamics_rate_hz divided by a whole number",
            });
        }
        let stereo_ratio = settings.dynamics_rate_hz / settings.stereo_rate_hz;
        if !whole(stereo_ratio) {
            return Err(PipelineError::InvalidSetting {
                name: "stereo_rate_hz",
                value: settings.stereo_rate_hz,
                requirement: "dynamics_rate_hz divided by a whole number",
            });
        }
        // Certification ticks between an identification sample and the state it predicts.
        let lag = match settings.pipeline.filter_model {
            FilterModel::Position | FilterModel::Trajectory => 1.0,
            FilterModel::Lookahead { horizon_s } => horizon_s * settings.control_rate_hz,
        };
        if !whole(lag) {
            return Err(PipelineError::InvalidSetting {
                name: "horizon_s",
                value: lag / settings.control_rate_hz,
                requirement: "a whole number (>= 1) of control ticks",
            });
        }
        // The step bound, the age limits and the margin are checked by `SafetyPipeline::new`.
        let start = QuadrotorState::hover(settings.start_w, 0.0, &settings.vehicle);
        let controller = ControllerSettings {
            rate_hz: settings.dynamics_rate_hz,
            position_rate_hz: settings.control_rate_hz,
            ..ControllerSettings::default()
        };
        let vehicle = ClosedLoop::new(
            settings.vehicle.clone(),
            DynamicsSettings {
                rate_hz: settings.dynamics_rate_hz,
                ..DynamicsSettings::default()
            },
            controller.clone(),
            start,
        )?;
        let half_extents_m = settings.vehicle.body_box_m / 2.0;
        let body_radius_m = half_extents_m.norm();
        let pipeline = SafetyPipeline::new(PipelineSettings {
            trajectory: TrajectorySettings {
                vehicle: settings.vehicle.clone(),
                controller,
                ..settings.pipeline.trajectory.clone()
            },
            identification_lag_ticks: lag.round() as usize,
            body_box_m: settings.vehicle.body_box_m,
            ..settings.pipeline.clone()
        })?
        .with_hold(settings.start_w, 0.0);
        Ok(Self {
            world,
            vehicle,
            pipeline,
            body: BodyBox { half_extents_m },
            body_radius_m,
            steps_per_tick: ratio.round() as usize,
            ticks_per_filter: filter_ratio.round() as usize,
            steps_per_imu: imu_ratio.round() as usize,
            steps_per_stereo: stereo_ratio.round() as usize,
            imu: ImuSimulator::new(ImuSettings {
                seed: settings.seed,
                ..settings.imu
            })?,
            stereo: None,
            t_b_l: sim_sensors::forward_camera_t_b_c(0.1),
            progress: None,
            tracker: None,
            imu_velocity: Vector3::zeros(),
            settings,
        })
    }

    /// Calls `progress` with the fraction of the flight done, once per simulated second.
    #[must_use]
    pub fn with_progress(mut self, progress: impl FnMut(f64) + 'w) -> Self {
        self.progress = Some(Box::new(progress));
        self
    }

    /// The stereo camera to render for estimators that ask for images, mounted at `t_b_l`
    /// (left camera in the body frame). Without it, a stereo-hungry estimator gets the
    /// D455-like default 0.1 m ahead of the body origin.
    #[must_use]
    pub fn with_stereo_camera(mut self, camera: StereoCamera, t_b_l: Isometry3<f64>) -> Self {
        self.stereo = Some(camera);
        self.t_b_l = t_b_l;
        self
    }

    /// Flies `duration_s` seconds with the true state as the estimate (see
    /// [`run_with`](Self::run_with)).
    ///
    /// # Errors
    /// As [`run_with`](Self::run_with).
    pub fn run(
        &mut self,
        operator: &mut dyn Operator,
        perception: &mut dyn Perception,
        duration_s: f64,
    ) -> Result<FlightReport, PipelineError> {
        self.run_with(
            operator,
            perception,
            &mut GroundTruthState::new(),
            duration_s,
        )
    }

    /// Flies `duration_s` seconds with references from `operator`, the filter seeing the
    /// barrier of `perception` and the state of `estimator`.
    ///
    /// # Errors
    /// A filter, vehicle, perception or estimator error (non-finite data, sensor failures);
    /// infeasible ticks and untrusted estimates are not errors but fail-safe ticks.
    pub fn run_with(
        &mut self,
        operator: &mut dyn Operator,
        perception: &mut dyn Perception,
        estimator: &mut dyn StateEstimator,
        duration_s: f64,
    ) -> Result<FlightReport, PipelineError> {
        let wall = Instant::now();
        let control_period_s = 1.0 / self.settings.control_rate_hz;
        let dt_s = 1.0 / self.settings.dynamics_rate_hz;
        let ticks = (duration_s.max(0.0) / control_period_s).round() as usize;
        let mut records = Vec::with_capacity(ticks / self.ticks_per_filter + 1);
        let mut summary = FlightSummary {
            distance_m: 0.0,
            unsafe_teleop_references: 0,
            unsafe_applied_references: 0,
            unsafe_teleop_ticks: 0,
            unsafe_applied_ticks: 0,
            h_min_m: f64::INFINITY,
            mean_correction_m: 0.0,
            safe_teleop_ticks: 0,
            mean_correction_safe_teleop_m: 0.0,
            free_space_ticks: 0,
            free_space_untouched_ticks: 0,
            fail_safe_ticks: 0,
            fail_safe: FailSafeCounts::default(),
            collision_steps: 0,
            min_clearance_bound_m: f64::INFINITY,
            position_error_rms_m: 0.0,
            position_error_max_m: 0.0,
        };
        let mut error_sq_sum = 0.0;
        let mut estimated_ticks = 0usize;
        if estimator.wants_stereo() && self.stereo.is_none() {
            self.stereo = Some(StereoCamera::d455());
        }
        let (want_imu, want_stereo) = (estimator.wants_imu(), estimator.wants_stereo());
        let feature_camera = estimator.feature_camera();
        if feature_camera.is_some() && self.tracker.is_none() {
            let points = vio_core::sim::surface_points(
                self.world,
                self.settings.landmarks_per_m2,
                self.settings.seed,
            );
            self.tracker = Some(vio_core::sim::SimulatedTracker::new(
                points,
                vio_core::sim::TrackerSettings::default(),
                self.settings.seed.wrapping_add(1),
            ));
        }
        let start_step = (self.vehicle.time_s() / dt_s).round() as u64;
        let mut step = start_step;
        // Until the first filter tick; a hold there keeps the vehicle's heading (a run that
        // continues a flight starts turned).
        let mut command = PositionReference::new(
            self.vehicle.state().position_w,
            self.vehicle.state().q_w_b.euler_angles().2,
        );
        let t0 = step as f64 * dt_s;
        let ticks_per_second = self.settings.control_rate_hz.round().max(1.0) as usize;
        for tick in 0..ticks {
            let t_s = t0 + tick as f64 * control_period_s;
            if tick % ticks_per_second == 0
                && let Some(progress) = self.progress.as_mut()
            {
                progress(tick as f64 / ticks as f64);
            }
            let truth = *self.vehicle.state();
            estimator.push_truth(t_s, &truth);
            let estimate = estimator.estimate(t_s);
            let true_t_w_b =
                Isometry3::from_parts(Translation3::from(truth.position_w), truth.q_w_b);
            let estimated_t_w_b = estimate.as_ref().map(StateEstimate::t_w_b);
            perception.sense(t_s, &true_t_w_b, estimated_t_w_b.as_ref())?;
            if tick % self.ticks_per_filter == 0 {
                let reference = operator.reference(t_s, &truth.position_w);
                let (record, applied) = self.filter_tick(
                    t_s,
                    &truth,
                    estimate.as_ref(),
                    &*estimator,
                    &reference,
                    &mut *perception,
                    &mut summary,
                )?;
                if let Some(e) = &record.estimated_w {
                    let err = (e - truth.position_w).norm();
                    error_sq_sum += err * err;
                    estimated_ticks += 1;
                    summary.position_error_max_m = summary.position_error_max_m.max(err);
                }
                // A hold holds the heading too (the pipeline says which).
                command = PositionReference::new(applied.0, applied.1);
                records.push(record);
            }
            let mut collided = false;
            let mut clearance = f64::INFINITY;
            for _ in 0..self.steps_per_tick {
                let before = self.vehicle.state().position_w;
                let state = *self.vehicle.step(&command)?;
                step += 1;
                summary.distance_m += (state.position_w - before).norm();
                let t_w_b =
                    Isometry3::from_parts(Translation3::from(state.position_w), state.q_w_b);
                if self.world.collides(&self.body, &t_w_b) {
                    collided = true;
                    summary.collision_steps += 1;
                }
                clearance = clearance
                    .min(self.world.distance(&Point3::from(state.position_w)) - self.body_radius_m);
                // Sensor times on the global step count, so that consecutive runs continue
                // the same sampling.
                let k = step;
                let now = Timestamp::from_secs_f64(step as f64 * dt_s);
                if want_imu && k.is_multiple_of(self.steps_per_imu as u64) {
                    // The mean acceleration over the IMU period integrates to the true velocity
                    // change, as a real accelerometer's (filtered) output does.
                    let period = self.steps_per_imu as f64 * dt_s;
                    let truth = TrueState {
                        t_w_b,
                        velocity_m_s: state.velocity_w,
                        accel_m_s2: (state.velocity_w - self.imu_velocity) / period,
                        angular_velocity_rad_s: state.angular_velocity_b,
                    };
                    self.imu_velocity = state.velocity_w;
                    let sample = self.imu.sample(&truth, now);
                    estimator.push_imu(&sample)?;
                }
                if want_stereo
                    && k.is_multiple_of(self.steps_per_stereo as u64)
                    && let Some(camera) = self.stereo.as_mut()
                {
                    let frame = camera.render(self.world, &(t_w_b * self.t_b_l));
                    estimator.push_stereo(now, &frame)?;
                }
                if let (Some((rig, t_b_c)), Some(tracker)) =
                    (&feature_camera, self.tracker.as_mut())
                    && k.is_multiple_of(self.steps_per_stereo as u64)
                {
                    let observations = tracker.observe(self.world, rig, &t_w_b, t_b_c);
                    estimator.push_features(now, &observations)?;
                }
            }
            summary.min_clearance_bound_m = summary.min_clearance_bound_m.min(clearance);
            if let Some(last) = records.last_mut() {
                last.collided |= collided;
                last.clearance_m = last.clearance_m.min(clearance);
            }
        }
        if !records.is_empty() {
            summary.mean_correction_m /= records.len() as f64;
        }
        if summary.safe_teleop_ticks > 0 {
            summary.mean_correction_safe_teleop_m /= summary.safe_teleop_ticks as f64;
        }
        if estimated_ticks > 0 {
            summary.position_error_rms_m = (error_sq_sum / estimated_ticks as f64).sqrt();
        }
        Ok(FlightReport {
            ticks: records,
            summary,
            sim_time_s: ticks as f64 * control_period_s,
            wall_time_s: wall.elapsed().as_secs_f64(),
        })
    }

    /// One certification by the on-board pipeline, and its metrics.
    #[allow(clippy::too_many_arguments)]
    fn filter_tick(
        &mut self,
        t_s: f64,
        truth: &QuadrotorState,
        estimate: Option<&StateEstimate>,
        estimator: &dyn StateEstimator,
        reference: &crate::Reference,
        perception: &mut dyn Perception,
        summary: &mut FlightSummary,
    ) -> Result<(TickRecord, (Vector3<f64>, f64)), PipelineError> {
        let filtering = self.settings.pipeline.filter.is_some();
        let decision = self.pipeline.certify(
            t_s,
            &PositionReference::new(reference.position_w, reference.yaw_rad),
            estimate,
            &estimator.health(),
            perception,
        )?;
        if let Some(reason) = decision.fail_safe {
            summary.fail_safe.count(reason);
            summary.fail_safe_ticks += 1;
        }
        if decision.teleop_violates_cbf {
            summary.unsafe_teleop_ticks += 1;
        }
        let applied_violates = if filtering {
            !decision.certified
        } else {
            decision.teleop_violates_cbf
        };
        summary.unsafe_applied_ticks += usize::from(applied_violates);
        summary.unsafe_teleop_references += usize::from(decision.teleop_h_m < 0.0);
        summary.unsafe_applied_references += usize::from(decision.applied_h_m < 0.0);
        if decision.h_m.is_finite() {
            summary.h_min_m = summary.h_min_m.min(decision.h_m);
        }
        let correction_m = (decision.applied_w - reference.position_w).norm();
        if decision.h_m >= FREE_SPACE_CLEARANCE_M && decision.teleop_h_m >= FREE_SPACE_CLEARANCE_M {
            summary.free_space_ticks += 1;
            let same = decision
                .applied_w
                .iter()
                .zip(reference.position_w.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits());
            summary.free_space_untouched_ticks += usize::from(same);
        }
        summary.mean_correction_m += correction_m;
        if decision.teleop_h_m >= 0.0 {
            summary.safe_teleop_ticks += 1;
            summary.mean_correction_safe_teleop_m += correction_m;
        }
        let record = TickRecord {
            t_s,
            position_w: truth.position_w,
            estimated_w: estimate.map(|e| e.position_w),
            teleop_w: reference.position_w,
            applied_w: decision.applied_w,
            h_m: decision.h_m,
            teleop_h_m: decision.teleop_h_m,
            applied_h_m: decision.applied_h_m,
            correction_m,
            status: decision.status,
            fail_safe: decision.fail_safe,
            clearance_m: f64::INFINITY,
            collided: false,
        };
        Ok((record, (decision.applied_w, decision.applied_yaw_rad)))
    }

    /// The vehicle's state now.
    pub fn state(&self) -> &QuadrotorState {
        self.vehicle.state()
    }
}
