//! A closed-loop flight: operator → safety filter → PX4-style controller → quadrotor, in a
//! simulated world, with the paper's metrics and ground-truth collision checks.

use std::time::Instant;

use mav_model::{
    ClosedLoop, ControllerSettings, DynamicsSettings, PositionReference, QuadrotorState,
    VehicleParams,
};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use sensor_types::Timestamp;
use sim_sensors::{BodyBox, ImuSettings, StereoCamera, World};
use teleop_safety::{
    FilterModel, PipelineSettings, SafetyPipeline, StateEstimate, TrajectorySettings,
};

use crate::faults::Fault;
use crate::metrics::Metrics;
use crate::sensors::{DepthCameraSettings, Sensors, whole_ratio};
use crate::{
    FlightReport, GroundTruthState, Operator, SimError, SimulatedEstimator, SimulatedPerception,
};

/// Settings of a [`Flight`]. `Default` is the paper's simulation (an RMF-Owl, position loop at
/// 60 Hz) with every reference certified at every controller tick by the flight it causes
/// ([`FilterModel::Trajectory`]). The paper's filter is `pipeline.filter_model:
/// FilterModel::Position` with `filter_rate_hz: 6.0` (`ε = 0.1 m`, `p₁ = 0.45`, `p₂ =
/// 10⁻³`, plus what this workspace adds to it: up to 4 sequential-QP refinements, a 0.2 m
/// bound on the reference step and references that keep 0.1 m themselves);
/// [`FilterModel::LOOKAHEAD`] the 6-state look-ahead QP at every tick.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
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
    /// The simulated IMU (used when the estimator takes IMU data).
    pub imu: ImuSettings,
    /// The simulated depth camera (used when the perception maps).
    pub depth_camera: DepthCameraSettings,
    /// Stereo frames per second (rendered, or tracked as features, when the estimator takes
    /// them), Hz.
    pub stereo_rate_hz: f64,
    /// Landmarks per square metre of the world's surfaces for the simulated feature tracker.
    pub landmarks_per_m2: f64,
    /// Seed of the simulated IMU and feature tracker (the depth camera's noise has its own, in
    /// `depth_camera.depth`) and of the faults' noise.
    pub seed: u64,
    /// Faults injected into the sensors and the operator's references, each over its own
    /// window ([`Fault`]); none by default.
    pub faults: Vec<Fault>,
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
            depth_camera: DepthCameraSettings::default(),
            stereo_rate_hz: 20.0,
            landmarks_per_m2: 32.0,
            seed: 1,
            faults: Vec::new(),
        }
    }
}

/// A closed-loop flight in a simulated world: the vehicle and its sensors are simulated; the
/// on-board part (estimator, perception, filter, fail-safe) sees only the sensor data.
///
/// Per controller tick: the true state to a ground-truth estimator, the depth frame due
/// (rendered at the true pose, placed with the *estimated* one), the operator's reference and
/// the certification (at every tick or at `filter_rate_hz`), then the dynamics steps, each
/// followed by the IMU samples and stereo frames the estimator takes.
pub struct Flight<'w> {
    world: &'w World,
    settings: FlightSettings,
    vehicle: ClosedLoop,
    pipeline: SafetyPipeline,
    body: BodyBox,
    body_radius_m: f64,
    steps_per_tick: usize,
    ticks_per_filter: usize,
    sensors: Sensors,
    progress: Option<Box<dyn FnMut(f64) + 'w>>,
}

impl<'w> Flight<'w> {
    /// A vehicle hovering at `settings.start_w` in `world`.
    ///
    /// # Errors
    /// [`SimError::InvalidSetting`] for rates that do not divide, and the errors of the
    /// vehicle, sensor and pipeline constructors.
    pub fn new(world: &'w World, settings: FlightSettings) -> Result<Self, SimError> {
        let invalid = |name, value, requirement| SimError::InvalidSetting {
            name,
            value,
            requirement,
        };
        let steps_per_tick = whole_ratio(settings.dynamics_rate_hz / settings.control_rate_hz)
            .ok_or(invalid(
                "dynamics_rate_hz",
                settings.dynamics_rate_hz,
                "a whole multiple of control_rate_hz",
            ))?;
        let filter_ratio = match settings.pipeline.filter_model {
            FilterModel::Position => settings.control_rate_hz / settings.filter_rate_hz,
            FilterModel::Lookahead { .. } | FilterModel::Trajectory => 1.0,
        };
        let ticks_per_filter = whole_ratio(filter_ratio).ok_or(invalid(
            "filter_rate_hz",
            settings.filter_rate_hz,
            "control_rate_hz divided by a whole number",
        ))?;
        // Certification ticks between an identification sample and the state it predicts.
        let lag = match settings.pipeline.filter_model {
            FilterModel::Position | FilterModel::Trajectory => 1.0,
            FilterModel::Lookahead { horizon_s } => horizon_s * settings.control_rate_hz,
        };
        let lag_ticks = whole_ratio(lag).ok_or(invalid(
            "horizon_s",
            lag / settings.control_rate_hz,
            "a whole number (>= 1) of control ticks",
        ))?;
        let sensors = Sensors::new(
            settings.dynamics_rate_hz,
            &settings.imu,
            settings.stereo_rate_hz,
            &settings.depth_camera,
            settings.landmarks_per_m2,
            settings.seed,
            &settings.faults,
        )?;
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
            identification_lag_ticks: lag_ticks as usize,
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
            steps_per_tick: steps_per_tick as usize,
            ticks_per_filter: ticks_per_filter as usize,
            sensors,
            progress: None,
            settings,
        })
    }

    /// Calls `progress` with the fraction of the flight done, once per simulated second.
    #[must_use]
    pub fn with_progress(mut self, progress: impl FnMut(f64) + 'w) -> Self {
        self.progress = Some(Box::new(progress));
        self
    }

    /// The stereo camera to render for estimators that take images, mounted at `t_b_l`
    /// (left camera in the body frame). Without it, such an estimator gets the D455-like
    /// default 0.1 m ahead of the body origin.
    #[must_use]
    pub fn with_stereo_camera(mut self, camera: StereoCamera, t_b_l: Isometry3<f64>) -> Self {
        self.sensors.set_stereo_camera(camera, t_b_l);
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
        perception: &mut dyn SimulatedPerception,
        duration_s: f64,
    ) -> Result<FlightReport, SimError> {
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
        perception: &mut dyn SimulatedPerception,
        estimator: &mut dyn SimulatedEstimator,
        duration_s: f64,
    ) -> Result<FlightReport, SimError> {
        let wall = Instant::now();
        let control_period_s = 1.0 / self.settings.control_rate_hz;
        let dt_s = 1.0 / self.settings.dynamics_rate_hz;
        let ticks = (duration_s.max(0.0) / control_period_s).round() as usize;
        let mut metrics = Metrics::new(ticks / self.ticks_per_filter + 1);
        let inputs = estimator.inputs();
        self.sensors.prepare(self.world, &inputs, &*perception)?;
        let mut step = (self.vehicle.time_s() / dt_s).round() as u64;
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
            self.sensors.at_tick(
                self.world,
                t_s,
                &true_t_w_b,
                estimated_t_w_b.as_ref(),
                &mut *perception,
            )?;
            if tick % self.ticks_per_filter == 0 {
                let mut reference = operator.reference(t_s, &truth.position_w);
                reference.position_w = self.sensors.faults.reference(t_s, reference.position_w);
                let decision = self.pipeline.certify(
                    t_s,
                    &PositionReference::new(reference.position_w, reference.yaw_rad),
                    estimate.as_ref(),
                    &estimator.health(),
                    &mut *perception,
                )?;
                // A hold holds the heading too (the pipeline says which).
                command = PositionReference::new(decision.applied_w, decision.applied_yaw_rad);
                let filtering = self.settings.pipeline.filter.is_some();
                metrics.filter_tick(
                    t_s,
                    &truth,
                    estimate.as_ref(),
                    &reference,
                    &decision,
                    filtering,
                );
            }
            let mut collided = false;
            let mut clearance = f64::INFINITY;
            for _ in 0..self.steps_per_tick {
                let before = self.vehicle.state().position_w;
                let state = *self.vehicle.step(&command)?;
                step += 1;
                metrics.summary.distance_m += (state.position_w - before).norm();
                let t_w_b =
                    Isometry3::from_parts(Translation3::from(state.position_w), state.q_w_b);
                if self.world.collides(&self.body, &t_w_b) {
                    collided = true;
                    metrics.summary.collision_steps += 1;
                }
                clearance = clearance
                    .min(self.world.distance(&Point3::from(state.position_w)) - self.body_radius_m);
                let now = Timestamp::from_secs_f64(step as f64 * dt_s);
                self.sensors.after_step(
                    self.world, step, now, dt_s, &t_w_b, &state, &inputs, estimator,
                )?;
            }
            metrics.after_tick(collided, clearance);
        }
        let summary = metrics.finish();
        Ok(FlightReport {
            ticks: metrics.records,
            summary,
            sim_time_s: ticks as f64 * control_period_s,
            wall_time_s: wall.elapsed().as_secs_f64(),
        })
    }

    /// The vehicle's state now.
    pub fn state(&self) -> &QuadrotorState {
        self.vehicle.state()
    }
}
