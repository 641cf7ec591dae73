//! The simulated sensors of a flight and their schedules: the IMU, the stereo camera (rendered
//! images or tracked features) and the depth camera. Each pushes its data into the on-board
//! objects when it is due, as the robot's drivers would.

use nalgebra::{Isometry3, Vector3};
use sensor_types::{PinholeCamera, Timestamp};
use sim_sensors::{
    DepthCamera, DepthSettings, ImuSettings, ImuSimulator, SettingsError, StereoCamera, TrueState,
    World,
};
use vio_core::sim::{SimulatedTracker, TrackerSettings};

use crate::faults::{Fault, FaultInjector, LateFrame};
use crate::{EstimatorInputs, SimError, SimulatedEstimator, SimulatedPerception};

/// The simulated depth camera of a flight, rendered for a perception that maps
/// ([`SimulatedPerception::wants_depth`]). `Default`: the paper's D455-like 640 x 480 depth
/// camera 0.1 m ahead of the body looking forward, 15 Hz, reporting returns up to 40 m (the
/// map places surfaces up to its own 5 m range and carves free space to 5 m along farther
/// returns).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthCameraSettings {
    /// The camera's intrinsics.
    pub camera: PinholeCamera,
    /// Its range and noise.
    pub depth: DepthSettings,
    /// Frames per second, Hz.
    pub rate_hz: f64,
    /// Camera position ahead of the body origin along body x, m.
    pub offset_m: f64,
}

impl Default for DepthCameraSettings {
    fn default() -> Self {
        Self {
            camera: PinholeCamera::d455_like(),
            depth: DepthSettings {
                max_range_m: 40.0,
                ..DepthSettings::default()
            },
            rate_hz: 15.0,
            offset_m: 0.1,
        }
    }
}

/// The sensors of one simulated vehicle. The IMU, the stereo camera and the feature tracker
/// run on the dynamics steps (their times on the global step count, so that consecutive runs
/// continue the same sampling); the depth camera on the controller ticks. The schedules and
/// the cameras' noise streams belong to the flight: consecutive runs of one flight continue
/// them, a new flight starts them again.
pub(crate) struct Sensors {
    steps_per_imu: u64,
    steps_per_stereo: u64,
    imu: ImuSimulator,
    /// Velocity at the last IMU sample (the next one reports the mean acceleration since).
    imu_velocity: Vector3<f64>,
    stereo: Option<StereoCamera>,
    t_b_l: Isometry3<f64>,
    tracker: Option<SimulatedTracker>,
    landmarks_per_m2: f64,
    seed: u64,
    depth_settings: DepthCameraSettings,
    depth: Option<DepthCamera>,
    t_b_d: Isometry3<f64>,
    depth_period_s: f64,
    next_depth_s: f64,
    /// The flight's faults (the operator's too: the flight asks it for references).
    pub(crate) faults: FaultInjector,
}

impl Sensors {
    /// The sensors at the given dynamics rate.
    ///
    /// # Errors
    /// [`SimError::InvalidSetting`] for rates that do not divide the dynamics rate, and the
    /// IMU's settings errors.
    pub(crate) fn new(
        dynamics_rate_hz: f64,
        imu: &ImuSettings,
        stereo_rate_hz: f64,
        depth: &DepthCameraSettings,
        landmarks_per_m2: f64,
        seed: u64,
        faults: &[Fault],
    ) -> Result<Self, SimError> {
        let steps_per_imu =
            whole_ratio(dynamics_rate_hz / imu.rate_hz).ok_or(SimError::InvalidSetting {
                name: "imu.rate_hz",
                value: imu.rate_hz,
                requirement: "dynamics_rate_hz divided by a whole number",
            })?;
        let steps_per_stereo =
            whole_ratio(dynamics_rate_hz / stereo_rate_hz).ok_or(SimError::InvalidSetting {
                name: "stereo_rate_hz",
                value: stereo_rate_hz,
                requirement: "dynamics_rate_hz divided by a whole number",
            })?;
        // The camera is built when a perception first wants it; its settings are checked now.
        depth.camera.validate().map_err(SettingsError::from)?;
        depth.depth.validate()?;
        if !(depth.rate_hz.is_finite() && depth.rate_hz > 0.0) {
            return Err(SimError::InvalidSetting {
                name: "depth_camera.rate_hz",
                value: depth.rate_hz,
                requirement: "finite and > 0",
            });
        }
        Ok(Self {
            steps_per_imu,
            steps_per_stereo,
            imu: ImuSimulator::new(ImuSettings { seed, ..*imu })?,
            imu_velocity: Vector3::zeros(),
            stereo: None,
            t_b_l: sim_sensors::forward_camera_t_b_c(0.1),
            tracker: None,
            landmarks_per_m2,
            seed,
            depth_settings: depth.clone(),
            depth: None,
            t_b_d: sim_sensors::forward_camera_t_b_c(depth.offset_m),
            depth_period_s: 1.0 / depth.rate_hz,
            next_depth_s: 0.0,
            faults: FaultInjector::new(faults, seed)?,
        })
    }

    /// The stereo camera to render, mounted at `t_b_l` (left camera in the body frame).
    pub(crate) fn set_stereo_camera(&mut self, camera: StereoCamera, t_b_l: Isometry3<f64>) {
        self.stereo = Some(camera);
        self.t_b_l = t_b_l;
    }

    /// Sets up what `inputs` and `perception` need that is not there yet: a D455-like
    /// stereo camera for images, the tracker and its landmarks for features, the depth
    /// camera for a mapping perception.
    ///
    /// # Errors
    /// The depth camera's settings errors.
    pub(crate) fn prepare(
        &mut self,
        world: &World,
        inputs: &EstimatorInputs,
        perception: &dyn SimulatedPerception,
    ) -> Result<(), SimError> {
        if inputs.stereo_images && self.stereo.is_none() {
            self.stereo = Some(StereoCamera::d455());
        }
        if inputs.features.is_some() && self.tracker.is_none() {
            let points = vio_core::sim::surface_points(world, self.landmarks_per_m2, self.seed);
            self.tracker = Some(SimulatedTracker::new(
                points,
                TrackerSettings::default(),
                self.seed.wrapping_add(1),
            ));
        }
        if perception.wants_depth() && self.depth.is_none() {
            let s = &self.depth_settings;
            self.depth = Some(DepthCamera::new(s.camera, s.depth)?);
        }
        Ok(())
    }

    /// At a controller tick: the frames a stale map held back that are due by `t_s`, then the
    /// depth frame due by `t_s`, if any (at most one per call: the frame is taken at the
    /// current pose), rendered at the true pose and placed in the map at the estimated one,
    /// as the faults active then deliver it (dropped, broken pixels, a shifted stamp, late).
    /// A frame without an estimated pose cannot be placed and is dropped.
    ///
    /// # Errors
    /// The perception's map and field errors.
    pub(crate) fn at_tick(
        &mut self,
        world: &World,
        t_s: f64,
        true_t_w_b: &Isometry3<f64>,
        estimated_t_w_b: Option<&Isometry3<f64>>,
        perception: &mut dyn SimulatedPerception,
    ) -> Result<(), SimError> {
        for late in self.faults.due_frames(t_s + 1e-9) {
            perception.push_depth(late.t_s, &late.depth, &late.camera, &late.t_w_c)?;
        }
        let Some(camera) = self.depth.as_mut() else {
            return Ok(());
        };
        if t_s + 1e-9 < self.next_depth_s {
            return Ok(());
        }
        self.next_depth_s += self.depth_period_s
            * ((t_s - self.next_depth_s) / self.depth_period_s)
                .floor()
                .max(0.0)
            + self.depth_period_s;
        let Some(estimated) = estimated_t_w_b else {
            return Ok(());
        };
        if !self.faults.depth_delivered(t_s) {
            return Ok(());
        }
        let mut depth = camera.render(world, &(true_t_w_b * self.t_b_d));
        let intrinsics = *camera.camera();
        self.faults
            .corrupt_depth(t_s, &mut depth, self.depth_settings.depth.max_range_m);
        let stamp = self.faults.stamp(t_s);
        let t_w_c = estimated * self.t_b_d;
        if let Some(latency) = self.faults.map_latency(t_s) {
            self.faults.hold_back(LateFrame {
                due_s: t_s + latency,
                t_s: stamp,
                depth,
                camera: intrinsics,
                t_w_c,
            });
        } else {
            perception.push_depth(stamp, &depth, &intrinsics, &t_w_c)?;
        }
        Ok(())
    }

    /// After dynamics step `step` (global count) at `now`, with the vehicle at `t_w_b`: the
    /// IMU sample, the stereo images and the feature observations due, as `inputs` asks.
    ///
    /// # Errors
    /// The estimator's errors.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn after_step(
        &mut self,
        world: &World,
        step: u64,
        now: Timestamp,
        dt_s: f64,
        t_w_b: &Isometry3<f64>,
        state: &mav_model::QuadrotorState,
        inputs: &EstimatorInputs,
        estimator: &mut dyn SimulatedEstimator,
    ) -> Result<(), SimError> {
        if inputs.imu && step.is_multiple_of(self.steps_per_imu) {
            // The mean acceleration over the IMU period integrates to the true velocity
            // change, as a real accelerometer's (filtered) output does.
            let period = self.steps_per_imu as f64 * dt_s;
            let truth = TrueState {
                t_w_b: *t_w_b,
                velocity_m_s: state.velocity_w,
                accel_m_s2: (state.velocity_w - self.imu_velocity) / period,
                angular_velocity_rad_s: state.angular_velocity_b,
            };
            self.imu_velocity = state.velocity_w;
            // (Sampled in a gap too, so that the noise after it is the same.)
            let mut sample = self.imu.sample(&truth, now);
            let t = now.as_secs_f64();
            if self.faults.imu_delivered(t) {
                sample.accel_m_s2 += self.faults.accel_bias(t);
                sample.timestamp = jittered(&mut self.faults, now);
                estimator.push_imu(&sample)?;
            }
        }
        let stereo_due = step.is_multiple_of(self.steps_per_stereo)
            && self.faults.stereo_delivered(now.as_secs_f64());
        if inputs.stereo_images
            && stereo_due
            && let Some(camera) = self.stereo.as_mut()
        {
            let (left, right) = camera.render_images(world, &(t_w_b * self.t_b_l));
            let stamp = jittered(&mut self.faults, now);
            estimator.push_stereo(stamp, &left, &right)?;
        }
        if let (Some((rig, t_b_c)), Some(tracker)) = (&inputs.features, self.tracker.as_mut())
            && stereo_due
        {
            let observations = tracker.observe(world, rig, t_w_b, t_b_c);
            let stamp = jittered(&mut self.faults, now);
            estimator.push_features(stamp, &observations)?;
        }
        Ok(())
    }
}

/// `now` as the timestamp faults active then deliver.
fn jittered(faults: &mut FaultInjector, now: Timestamp) -> Timestamp {
    let t = now.as_secs_f64();
    let stamp = faults.stamp(t);
    // (Bit for bit: without jitter the stamp is the sample time itself, not its round trip
    // through seconds.)
    if stamp.to_bits() == t.to_bits() {
        now
    } else {
        Timestamp::from_secs_f64(stamp)
    }
}

/// `ratio` as a whole number ≥ 1, if it is one (to 1e-9).
pub(crate) fn whole_ratio(ratio: f64) -> Option<u64> {
    (ratio.is_finite() && ratio >= 1.0 && (ratio - ratio.round()).abs() < 1e-9)
        .then(|| ratio.round() as u64)
}
