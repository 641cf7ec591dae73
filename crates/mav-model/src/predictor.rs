//! Where the closed loop will fly: a fast prediction of the vehicle's path towards a held
//! position reference, for certifying references by the flight they cause.
//!
//! The [`LoopPredictor`] runs the [`PositionController`](crate::PositionController)'s outer
//! loops exactly as the controller does (position P, velocity limits, velocity PID, the
//! acceleration, tilt and thrust limits, at `position_rate_hz`) on a point mass, and replaces
//! the attitude loop, the rate loop and the motors by one first-order lag of the achieved
//! acceleration behind its setpoint (the tilt's lag with a jerk limit, then the rate loop's;
//! the thrust's), with the plant's linear drag. A
//! prediction of 2 s costs tens of microseconds, two to three orders of magnitude less than the
//! 6-DoF [`ClosedLoop`](crate::ClosedLoop) it stands in for; how far it is from that loop is
//! measured by the tests beside it (and bounded there: see [`PredictorSettings`]).

use nalgebra::{UnitQuaternion, Vector3};

use crate::controller::limit_xy;
use crate::params::positive;
use crate::{
    ControllerSettings, GRAVITY_M_S2, MavModelError, PositionReference, QuadrotorState,
    VehicleParams,
};

/// Settings of a [`LoopPredictor`]. `Default`: fitted to the RMF-Owl with the default
/// [`ControllerSettings`] (see the tests of this module for the fit and the error bound).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct PredictorSettings {
    /// Time constant of the horizontal acceleration's response to the velocity loop's
    /// setpoint (the vehicle tilts: the attitude and rate loops and the motors together), s.
    pub tilt_response_time_s: f64,
    /// Time constant of the vertical acceleration's response (the collective thrust: the
    /// motors), s.
    pub thrust_response_time_s: f64,
    /// Time constant of a second lag in series with the tilt's (the rate loop and the
    /// motors), s; 0 for none.
    pub rate_response_time_s: f64,
    /// Largest rate of change of the horizontal acceleration while the vehicle tilts, m/s³
    /// (about g times the attitude loop's largest body rate).
    pub max_jerk_m_s3: f64,
    /// Integration steps per position-loop period (the path has a sample at each).
    pub substeps: usize,
    /// The vehicle counts as settled at the reference within this distance of it, m ...
    pub settle_distance_m: f64,
    /// ... and below this speed, m/s.
    pub settle_speed_m_s: f64,
    /// A prediction that has not settled after this long ends unsettled, s.
    pub max_duration_s: f64,
}

impl Default for PredictorSettings {
    fn default() -> Self {
        Self {
            tilt_response_time_s: 0.08,
            thrust_response_time_s: 0.03,
            rate_response_time_s: 0.04,
            max_jerk_m_s3: 37.0,
            substeps: 4,
            settle_distance_m: 0.02,
            settle_speed_m_s: 0.05,
            max_duration_s: 8.0,
        }
    }
}

impl PredictorSettings {
    /// Checks every value; returns the first out of range.
    ///
    /// # Errors
    /// [`MavModelError::InvalidSetting`] naming the field.
    pub fn validate(&self) -> Result<(), MavModelError> {
        positive("tilt_response_time_s", self.tilt_response_time_s)?;
        positive("thrust_response_time_s", self.thrust_response_time_s)?;
        if !(self.rate_response_time_s.is_finite() && self.rate_response_time_s >= 0.0) {
            return Err(MavModelError::InvalidSetting {
                name: "rate_response_time_s",
                value: self.rate_response_time_s,
                reason: "must be finite and >= 0",
            });
        }
        positive("max_jerk_m_s3", self.max_jerk_m_s3)?;
        if self.substeps == 0 || self.substeps > 64 {
            return Err(MavModelError::InvalidSetting {
                name: "substeps",
                value: self.substeps as f64,
                reason: "must be 1 to 64",
            });
        }
        positive("settle_distance_m", self.settle_distance_m)?;
        positive("settle_speed_m_s", self.settle_speed_m_s)?;
        positive("max_duration_s", self.max_duration_s)
    }
}

/// Where a prediction starts: what a state estimator knows of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictorStart {
    /// Position, world frame, m.
    pub position_w: Vector3<f64>,
    /// Velocity, world frame, m/s.
    pub velocity_w: Vector3<f64>,
    /// Attitude (body to world).
    pub q_w_b: UnitQuaternion<f64>,
    /// Acceleration, world frame, m/s² (an IMU's specific force, bias-corrected, turned into
    /// the world frame, plus gravity); `None`: the thrust along the body z axis at the weight
    /// (no vertical acceleration).
    pub acceleration_w: Option<Vector3<f64>>,
}

impl PredictorStart {
    /// The start of a simulated vehicle's true state, its acceleration from the rotors'
    /// thrust, the drag and gravity as the plant computes them.
    #[must_use]
    pub fn of_state(state: &QuadrotorState, params: &VehicleParams) -> Self {
        let thrust_n = params.thrust_coefficient_n_s2_rad2
            * state
                .rotor_speeds_rad_s
                .map(|w| w.max(0.0) * w.max(0.0))
                .sum();
        let v_b = state.q_w_b.inverse_transform_vector(&state.velocity_w);
        let drag_b = -params.drag_coefficient_n_s_m.component_mul(&v_b);
        let force_b = Vector3::new(0.0, 0.0, thrust_n) + drag_b;
        Self {
            position_w: state.position_w,
            velocity_w: state.velocity_w,
            q_w_b: state.q_w_b,
            acceleration_w: Some(crate::gravity_w() + state.q_w_b * force_b / params.mass_kg),
        }
    }

    /// Position, velocity and attitude of `state`, without an acceleration.
    #[must_use]
    pub fn kinematic(state: &QuadrotorState) -> Self {
        Self {
            position_w: state.position_w,
            velocity_w: state.velocity_w,
            q_w_b: state.q_w_b,
            acceleration_w: None,
        }
    }

    fn is_finite(&self) -> bool {
        self.position_w.iter().all(|v| v.is_finite())
            && self.velocity_w.iter().all(|v| v.is_finite())
            && self.q_w_b.coords.iter().all(|v| v.is_finite())
            && self
                .acceleration_w
                .is_none_or(|a| a.iter().all(|v| v.is_finite()))
    }
}

/// One sample of a predicted path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictedState {
    /// Time since the start of the prediction, s.
    pub t_s: f64,
    /// Position, world frame, m.
    pub position_w: Vector3<f64>,
    /// Velocity, world frame, m/s.
    pub velocity_w: Vector3<f64>,
    /// Attitude (thrust direction from the commanded acceleration, and the heading).
    pub q_w_b: UnitQuaternion<f64>,
}

/// How a prediction ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictionEnd {
    /// The vehicle came to rest at the reference (within the settle distance and speed).
    pub settled: bool,
    /// The caller's `keep_going` stopped the prediction ([`LoopPredictor::predict_while`]).
    pub stopped: bool,
    /// Predicted time, s.
    pub duration_s: f64,
}

/// The point-mass prediction of the closed loop (see the module docs).
///
/// ```
/// use mav_model::{
///     ControllerSettings, LoopPredictor, PositionReference, PredictorSettings, PredictorStart,
///     QuadrotorState, VehicleParams,
/// };
/// use nalgebra::Vector3;
///
/// let params = VehicleParams::rmf_owl();
/// let predictor =
///     LoopPredictor::new(&params, &ControllerSettings::default(), PredictorSettings::default())?;
/// let start = QuadrotorState::hover(Vector3::new(0.0, 0.0, 1.0), 0.0, &params);
/// let goal = PositionReference::new(Vector3::new(2.0, 0.0, 1.0), 0.0);
/// let mut path = Vec::new();
/// let end = predictor.predict(&PredictorStart::of_state(&start, &params), None, &goal, &mut path)?;
/// assert!(end.settled);
/// let last = path.last().unwrap();
/// assert!((last.position_w - goal.position_w).norm() < 0.02);
/// # Ok::<(), mav_model::MavModelError>(())
/// ```
#[derive(Debug, Clone)]
pub struct LoopPredictor {
    controller: ControllerSettings,
    settings: PredictorSettings,
    /// Linear drag over mass, 1/s.
    drag_1_s: Vector3<f64>,
    /// Collective specific-force range, m/s².
    thrust_range_m_s2: (f64, f64),
}

impl LoopPredictor {
    /// A predictor of `params` flown by a [`PositionController`](crate::PositionController)
    /// with `controller`.
    ///
    /// # Errors
    /// [`MavModelError::InvalidSetting`] for any setting out of range.
    pub fn new(
        params: &VehicleParams,
        controller: &ControllerSettings,
        settings: PredictorSettings,
    ) -> Result<Self, MavModelError> {
        params.validate()?;
        controller.validate()?;
        settings.validate()?;
        let full = params.max_total_thrust_n() / params.mass_kg;
        Ok(Self {
            thrust_range_m_s2: (
                controller.min_thrust_ratio * full,
                controller.max_thrust_ratio * full,
            ),
            drag_1_s: params.drag_coefficient_n_s_m / params.mass_kg,
            controller: controller.clone(),
            settings,
        })
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &PredictorSettings {
        &self.settings
    }

    /// The controller settings the prediction mirrors.
    #[must_use]
    pub fn controller(&self) -> &ControllerSettings {
        &self.controller
    }

    /// Predicts the flight from `start` holding `reference` until the vehicle settles there
    /// or `max_duration_s` passes, after `leading` (a reference still being flown for a
    /// while first: the loop's latency) if given. `path` is cleared and filled with the start
    /// and one sample per substep.
    ///
    /// The velocity integral starts where it holds the drag of the start velocity; the
    /// achieved acceleration starts at the start's (or, without one, where the start
    /// attitude points the weight's thrust).
    ///
    /// # Errors
    /// [`MavModelError::NonFiniteState`] or [`MavModelError::NonFiniteReference`]; `path` is
    /// then empty.
    pub fn predict(
        &self,
        start: &PredictorStart,
        leading: Option<(&PositionReference, f64)>,
        reference: &PositionReference,
        path: &mut Vec<PredictedState>,
    ) -> Result<PredictionEnd, MavModelError> {
        self.predict_while(start, leading, reference, path, |_| true)
    }

    /// [`predict`](Self::predict), handing each sample to `keep_going` as it is pushed (the
    /// start first) and stopping after the first for which it returns `false` (then
    /// [`PredictionEnd::stopped`], not settled): a caller that checks the flight as it is
    /// predicted stops a flight that has failed.
    ///
    /// # Errors
    /// As [`predict`](Self::predict).
    pub fn predict_while(
        &self,
        start: &PredictorStart,
        leading: Option<(&PositionReference, f64)>,
        reference: &PositionReference,
        path: &mut Vec<PredictedState>,
        mut keep_going: impl FnMut(&PredictedState) -> bool,
    ) -> Result<PredictionEnd, MavModelError> {
        path.clear();
        self.predict_streamed(start, leading, reference, |sample| {
            path.push(*sample);
            keep_going(sample)
        })
    }

    /// [`predict_while`](Self::predict_while) without keeping the path: each sample goes to
    /// `keep_going` alone (for a caller that keeps the samples in a form of its own, or only
    /// checks them).
    ///
    /// # Errors
    /// As [`predict`](Self::predict); `keep_going` then saw no sample.
    pub fn predict_streamed(
        &self,
        start: &PredictorStart,
        leading: Option<(&PositionReference, f64)>,
        reference: &PositionReference,
        mut keep_going: impl FnMut(&PredictedState) -> bool,
    ) -> Result<PredictionEnd, MavModelError> {
        if !start.is_finite() {
            return Err(MavModelError::NonFiniteState);
        }
        let finite = |r: &PositionReference| {
            r.position_w.iter().all(|v| v.is_finite()) && r.yaw_rad.is_finite()
        };
        if !finite(reference) || leading.is_some_and(|(r, d)| !finite(r) || !d.is_finite()) {
            return Err(MavModelError::NonFiniteReference);
        }
        let c = &self.controller;
        let s = &self.settings;
        let period = 1.0 / c.position_rate_hz;
        // Substeps while the vehicle moves; one step a period once it is slow and near the
        // reference (the samples are then millimetres apart, and the lags exact at any step).
        let fine = Step::new(s, period / s.substeps as f64);
        let coarse = Step::new(s, period);
        let tan_tilt = c.max_tilt_rad.tan();
        let g = Vector3::new(0.0, 0.0, GRAVITY_M_S2);

        let mut p = start.position_w;
        let mut v = start.velocity_w;
        let z_b = start.q_w_b * Vector3::z();
        // The commanded (thrust) acceleration: the achieved one plus the drag it overcomes;
        // without a measurement, thrust along the body z at the weight.
        let mut a_cmd = match start.acceleration_w {
            Some(a) => a + self.drag_1_s.component_mul(&v),
            None if z_b.z > 0.1 => Vector3::new(
                GRAVITY_M_S2 * z_b.x / z_b.z,
                GRAVITY_M_S2 * z_b.y / z_b.z,
                0.0,
            ),
            None => Vector3::zeros(),
        };
        let mut a_att = a_cmd;
        let (_, _, mut yaw) = start.q_w_b.euler_angles();
        let mut integral: Vector3<f64> = self.drag_1_s.component_mul(&v).map(|x| {
            x.clamp(
                -c.velocity_integral_limit_m_s2,
                c.velocity_integral_limit_m_s2,
            )
        });
        let mut previous_v = v;
        let mut t = 0.0;
        // The heading, then the shortest tilt from the heading's frame to the thrust axis (a
        // few flops, where the controller's own construction costs a matrix to quaternion):
        // the same thrust axis; its body x is twisted about it from the controller's by up to
        // 4° at 30° of tilt (1.6 cm at the RMF-Owl's box corners, inside the margin).
        // `heading`: the yaw's half-angle and full-angle sines and cosines.
        // (One root for the thrust's norm, one for the quaternion's, one division.)
        let attitude = |a: &Vector3<f64>, heading: &Heading| {
            let f = a + g;
            let n2 = f.norm_squared();
            if n2.is_nan() || n2 <= 1e-18 {
                return UnitQuaternion::from_euler_angles(0.0, 0.0, heading.yaw);
            }
            let n = n2.sqrt();
            // The thrust in the heading's frame (whose z is the world's).
            let (sy, cy) = heading.full;
            let (fx, fy) = (cy * f.x + sy * f.y, -sy * f.x + cy * f.y);
            // The tilt: the shortest rotation from z to the thrust axis, `(n + f_z, −f_y,
            // f_x, 0)` before its normalisation. The thrust points up (its vertical part is
            // at least the controller's minimum thrust), so `n + f_z > 0` and the tilt is a
            // rotation.
            let w = (n + f.z).max(1e-9 * n);
            let (x, y) = (-fy, fx);
            // The heading `(c, 0, 0, s)` times the tilt, normalised.
            let (s, c) = heading.half;
            let inv = 1.0 / (w * w + x * x + y * y).sqrt();
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
                c * w * inv,
                (c * x - s * y) * inv,
                (c * y + s * x) * inv,
                s * w * inv,
            ))
        };
        let mut heading = Heading::new(yaw);
        let first = PredictedState {
            t_s: 0.0,
            position_w: p,
            velocity_w: v,
            q_w_b: attitude(&a_cmd, &heading),
        };
        let stop = |t: f64| PredictionEnd {
            settled: false,
            stopped: true,
            duration_s: t,
        };
        if !keep_going(&first) {
            return Ok(stop(0.0));
        }
        let lead_s = leading.map_or(0.0, |(_, d)| d.max(0.0));
        let max_t = s.max_duration_s + lead_s;
        loop {
            let current = match leading {
                Some((r, _)) if t + 0.5 * fine.h < lead_s => r,
                _ => reference,
            };
            // The outer loops, as PositionController::run_position_loop computes them.
            let pos_err = (current.position_w - p).map(|e| e.clamp(-1e9, 1e9));
            let mut vel_sp = c.position_gain_1_s.component_mul(&pos_err);
            limit_xy(&mut vel_sp, c.max_velocity_xy_m_s);
            vel_sp.z = vel_sp
                .z
                .clamp(-c.max_velocity_down_m_s, c.max_velocity_up_m_s);
            let err = vel_sp - v;
            let accel_meas = (v - previous_v) / period;
            previous_v = v;
            let acc_unsat = c.velocity_p_gain_1_s.component_mul(&err) + integral
                - c.velocity_d_gain.component_mul(&accel_meas);
            let mut acc_sp = acc_unsat;
            limit_xy(&mut acc_sp, c.max_acceleration_xy_m_s2);
            acc_sp.z = acc_sp
                .z
                .clamp(-c.max_acceleration_down_m_s2, c.max_acceleration_up_m_s2);
            let (t_min, t_max) = self.thrust_range_m_s2;
            let mut force = acc_sp + g;
            force.z = force.z.clamp(t_min, t_max);
            let xy_max =
                (force.z * tan_tilt).min((t_max * t_max - force.z * force.z).max(0.0).sqrt());
            limit_xy(&mut force, xy_max);
            let acc_final = force - g;
            for i in 0..3 {
                let excess = acc_unsat[i] - acc_final[i];
                let limited = excess.abs() > 1e-9 && excess.signum() == err[i].signum();
                if !limited {
                    let lim = c.velocity_integral_limit_m_s2;
                    integral[i] = (integral[i] + c.velocity_i_gain_1_s2[i] * err[i] * period)
                        .clamp(-lim, lim);
                }
            }
            // The inner loops as a lag, the plant with its drag.
            let slow = v.norm_squared() < 0.09
                && (current.position_w - p).norm_squared() < 0.04
                && a_cmd.norm_squared() < 1.0;
            let (n, st) = if slow {
                (1, &coarse)
            } else {
                (s.substeps, &fine)
            };
            let h = st.h;
            for _ in 0..n {
                // Horizontal: the attitude loop's lag, then the rate loop's; vertical: the
                // motors'.
                let mut step = (acc_final - a_att).component_mul(&st.gain);
                limit_xy(&mut step, st.jerk);
                a_att += step;
                let mut a_next = a_att + (a_cmd - a_att) * st.decay_rate;
                a_next.z = a_att.z;
                let a_mid = 0.5 * (a_cmd + a_next);
                a_cmd = a_next;
                let accel = a_mid - self.drag_1_s.component_mul(&v);
                let v_next = v + accel * h;
                p += 0.5 * (v + v_next) * h;
                v = v_next;
                let yaw_err = wrap_angle(current.yaw_rad - yaw);
                if yaw_err != 0.0 {
                    let yaw_rate = (c.attitude_gain_1_s.z * yaw_err)
                        .clamp(-c.max_rate_rad_s.z, c.max_rate_rad_s.z);
                    yaw = wrap_angle(yaw + yaw_rate * h);
                    heading = Heading::new(yaw);
                }
                t += h;
                let sample = PredictedState {
                    t_s: t,
                    position_w: p,
                    velocity_w: v,
                    q_w_b: attitude(&a_cmd, &heading),
                };
                if !keep_going(&sample) {
                    return Ok(stop(t));
                }
            }
            let settled = t >= lead_s
                && (p - reference.position_w).norm() <= s.settle_distance_m
                && v.norm() <= s.settle_speed_m_s;
            if settled || t >= max_t {
                return Ok(PredictionEnd {
                    settled,
                    stopped: false,
                    duration_s: t,
                });
            }
        }
    }
}

/// One integration step of the lags.
struct Step {
    h: f64,
    /// `1 − e^{−h/τ}` of the tilt (x, y) and the thrust (z).
    gain: Vector3<f64>,
    decay_rate: f64,
    jerk: f64,
}

impl Step {
    fn new(s: &PredictorSettings, h: f64) -> Self {
        let tilt = 1.0 - (-h / s.tilt_response_time_s).exp();
        Self {
            h,
            gain: Vector3::new(tilt, tilt, 1.0 - (-h / s.thrust_response_time_s).exp()),
            decay_rate: if s.rate_response_time_s > 0.0 {
                (-h / s.rate_response_time_s).exp()
            } else {
                0.0
            },
            jerk: s.max_jerk_m_s3 * h,
        }
    }
}

/// A heading with its sines and cosines.
struct Heading {
    yaw: f64,
    half: (f64, f64),
    full: (f64, f64),
}

impl Heading {
    fn new(yaw: f64) -> Self {
        Self {
            yaw,
            half: (0.5 * yaw).sin_cos(),
            full: yaw.sin_cos(),
        }
    }
}

/// `a` wrapped into `(-π, π]`.
fn wrap_angle(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w + std::f64::consts::TAU
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ClosedLoop, DynamicsSettings};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn predictor(params: &VehicleParams) -> LoopPredictor {
        LoopPredictor::new(
            params,
            &ControllerSettings::default(),
            PredictorSettings::default(),
        )
        .unwrap()
    }

    /// The full 6-DoF loop at 1.2 kHz, flown from `state` holding `reference` for
    /// `duration_s`, sampled at the prediction's sample times.
    fn fly(
        lp: &mut ClosedLoop,
        reference: &PositionReference,
        duration_s: f64,
        every_s: f64,
    ) -> Vec<Vector3<f64>> {
        let mut out = vec![lp.state().position_w];
        let n = (duration_s / every_s).round() as usize;
        for _ in 0..n {
            out.push(lp.run(reference, every_s).unwrap().position_w);
        }
        out
    }

    fn closed_loop(params: &VehicleParams, start: QuadrotorState) -> ClosedLoop {
        ClosedLoop::new(
            params.clone(),
            DynamicsSettings {
                rate_hz: 1200.0,
                ..DynamicsSettings::default()
            },
            ControllerSettings {
                rate_hz: 1200.0,
                ..ControllerSettings::default()
            },
            start,
        )
        .unwrap()
    }

    /// Largest distance from the full loop's path to the predicted path over the first
    /// `duration_s` (and when it occurred), from a vehicle first flown `warmup` towards `r0` (so that it starts
    /// moving and tilted), then holding `r1`.
    fn worst_error(
        params: &VehicleParams,
        r0: &PositionReference,
        warmup_s: f64,
        r1: &PositionReference,
        duration_s: f64,
    ) -> (f64, f64) {
        let start = QuadrotorState::hover(Vector3::new(0.0, 0.0, 1.0), 0.0, params);
        let mut lp = closed_loop(params, start);
        lp.run(r0, warmup_s).unwrap();
        let start = *lp.state();
        let pred = predictor(params);
        let mut path = Vec::new();
        pred.predict(
            &PredictorStart::of_state(&start, params),
            None,
            r1,
            &mut path,
        )
        .unwrap();
        let every = 1.0 / 60.0;
        let truth = fly(&mut lp, r1, duration_s, every);
        let mut worst = 0.0f64;
        let mut worst_t = 0.0;
        for (k, p) in truth.iter().enumerate() {
            let e = path
                .iter()
                .map(|q| (q.position_w - p).norm())
                .fold(f64::INFINITY, f64::min);
            if e > worst {
                worst = e;
                worst_t = k as f64 * every;
            }
        }
        (worst, worst_t)
    }

    #[test]
    fn a_step_from_hover_stays_within_6_cm_of_the_predicted_path() {
        let params = VehicleParams::rmf_owl();
        let hover = PositionReference::new(Vector3::new(0.0, 0.0, 1.0), 0.0);
        for goal in [
            Vector3::new(1.0, 0.0, 1.0),
            Vector3::new(3.0, 1.0, 1.0),
            Vector3::new(0.0, -2.0, 1.5),
            Vector3::new(0.5, 0.5, 0.4),
        ] {
            let r = PositionReference::new(goal, 0.0);
            let (e, t) = worst_error(&params, &hover, 0.5, &r, 4.0);
            assert!(e < 0.06, "goal {goal:?}: {e} m at {t} s");
        }
    }

    /// Largest distance from a point of the full loop's path to the predicted path (the
    /// one-sided Hausdorff distance: what a check of the predicted path's neighbourhood must
    /// cover) and largest time-aligned distance, over `cases` moving, tilted starts (the
    /// loop flown 0.3-1.5 s towards a random reference within `reach_m`) towards a second
    /// random reference within `reach_m` of where the vehicle then is, for 3 s.
    fn moving_start_errors(reach_m: f64, cases: usize, seed: u64) -> (f64, f64) {
        let params = VehicleParams::rmf_owl();
        let pred = predictor(&params);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let random_ref = |rng: &mut ChaCha8Rng, around: Vector3<f64>| {
            let d = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.3..0.3),
            ) * reach_m;
            PositionReference::new(around + d, rng.random_range(-0.5..0.5))
        };
        let (mut spatial, mut aligned) = (0.0f64, 0.0f64);
        let mut path = Vec::new();
        for _ in 0..cases {
            let r0 = random_ref(&mut rng, Vector3::new(0.0, 0.0, 1.0));
            let warmup = rng.random_range(0.3..1.5);
            let start = QuadrotorState::hover(Vector3::new(0.0, 0.0, 1.0), 0.0, &params);
            let mut lp = closed_loop(&params, start);
            lp.run(&r0, warmup).unwrap();
            let start = *lp.state();
            let r1 = random_ref(&mut rng, start.position_w);
            pred.predict(
                &PredictorStart::of_state(&start, &params),
                None,
                &r1,
                &mut path,
            )
            .unwrap();
            let truth = fly(&mut lp, &r1, 3.0, 1.0 / 60.0);
            for (k, p) in truth.iter().enumerate() {
                let nearest = path
                    .iter()
                    .map(|q| (q.position_w - p).norm())
                    .fold(f64::INFINITY, f64::min);
                spatial = spatial.max(nearest);
                if let Some(q) = path.get(k * 4) {
                    aligned = aligned.max((q.position_w - p).norm());
                }
            }
        }
        (spatial, aligned)
    }

    /// What the certification's margins rest on (docs/safety.md): the true path stays
    /// within 0.07 m of the predicted one for references up to 1 m (per axis, 0.3 m
    /// vertically) from a moving, tilted vehicle with heading changes up to 0.5 rad (0.057 m
    /// measured over 200 cases), within 0.18 m up to 2 m (0.151 m); time-aligned errors are
    /// larger (0.084 and 0.31 m: the vehicle is a little ahead or behind on nearly the same
    /// path).
    #[test]
    fn from_moving_starts_the_path_stays_near_the_prediction() {
        let (spatial, aligned) = moving_start_errors(1.0, 200, 15);
        assert!(spatial < 0.07, "{spatial}");
        assert!(aligned < 0.10, "{aligned}");
        let (spatial, _) = moving_start_errors(2.0, 100, 16);
        assert!(spatial < 0.18, "{spatial}");
    }

    #[test]
    fn the_predicted_attitude_has_the_thrust_axis_and_the_heading() {
        let params = VehicleParams::rmf_owl();
        let pred = predictor(&params);
        let start = QuadrotorState::hover(Vector3::new(0.0, 0.0, 1.0), 0.4, &params);
        let goal = PositionReference::new(Vector3::new(2.0, -1.0, 1.5), -2.0);
        let mut path = Vec::new();
        pred.predict(
            &PredictorStart::of_state(&start, &params),
            None,
            &goal,
            &mut path,
        )
        .unwrap();
        for w in path.windows(2).skip(1) {
            // The thrust axis points along the commanded acceleration plus gravity: tilted
            // towards the acceleration, which the velocity change shows.
            let z = w[1].q_w_b * Vector3::z();
            assert!(z.z > 0.5, "{z:?}");
            let x = w[1].q_w_b * Vector3::x();
            let heading = x.y.atan2(x.x);
            let reference = attitude_from(&z, heading);
            assert!((reference * Vector3::z() - z).norm() < 1e-9);
        }
        let last = path.last().unwrap();
        let x = last.q_w_b * Vector3::x();
        assert!((x.y.atan2(x.x) - (-2.0)).abs() < 0.02, "{x:?}");
        assert!((last.q_w_b * Vector3::z() - Vector3::z()).norm() < 0.02);
    }

    fn attitude_from(z: &Vector3<f64>, yaw: f64) -> UnitQuaternion<f64> {
        crate::controller::attitude_from_thrust_direction(z, yaw)
    }

    #[test]
    fn the_leading_reference_is_flown_first() {
        let params = VehicleParams::rmf_owl();
        let pred = predictor(&params);
        let start = QuadrotorState::hover(Vector3::new(0.0, 0.0, 1.0), 0.0, &params);
        let back = PositionReference::new(Vector3::new(-2.0, 0.0, 1.0), 0.0);
        let ahead = PositionReference::new(Vector3::new(2.0, 0.0, 1.0), 0.0);
        let mut path = Vec::new();
        let end = pred
            .predict(
                &PredictorStart::of_state(&start, &params),
                Some((&back, 0.5)),
                &ahead,
                &mut path,
            )
            .unwrap();
        assert!(end.settled);
        // First it moves back, then it settles ahead.
        let at_half = path.iter().find(|s| s.t_s >= 0.5).unwrap();
        assert!(at_half.position_w.x < -0.05, "{at_half:?}");
        assert!((path.last().unwrap().position_w.x - 2.0).abs() < 0.02);
    }

    #[test]
    fn a_watched_prediction_stops_after_the_first_refused_sample_and_is_a_prefix() {
        let params = VehicleParams::rmf_owl();
        let pred = predictor(&params);
        let start = PredictorStart::of_state(
            &QuadrotorState::hover(Vector3::new(0.0, 0.0, 1.0), 0.0, &params),
            &params,
        );
        let goal = PositionReference::new(Vector3::new(3.0, 0.0, 1.0), 0.0);
        let mut whole = Vec::new();
        let end = pred.predict(&start, None, &goal, &mut whole).unwrap();
        assert!(end.settled && !end.stopped);
        // Stop at the first sample past x = 1 m: the samples handed over are the path's, in
        // order, and the path ends with the refused one.
        let (mut offered, mut part) = (Vec::new(), Vec::new());
        let end = pred
            .predict_while(&start, None, &goal, &mut part, |s| {
                offered.push(*s);
                s.position_w.x <= 1.0
            })
            .unwrap();
        assert!(end.stopped && !end.settled);
        assert_eq!(offered, part);
        assert_eq!(part[..], whole[..part.len()]);
        assert!(part.last().unwrap().position_w.x > 1.0);
        assert!(part[part.len() - 2].position_w.x <= 1.0);
        assert!((end.duration_s - part.last().unwrap().t_s).abs() < 1e-12);
        // Refusing the start stops at once.
        let end = pred
            .predict_while(&start, None, &goal, &mut part, |_| false)
            .unwrap();
        assert!(end.stopped && part.len() == 1 && end.duration_s.abs() < 1e-15);
        // Streamed, nothing kept: the same samples and the same end as the whole prediction.
        let mut streamed = Vec::new();
        let end_streamed = pred
            .predict_streamed(&start, None, &goal, |s| {
                streamed.push(*s);
                true
            })
            .unwrap();
        assert_eq!(streamed, whole);
        assert_eq!(
            end_streamed,
            pred.predict(&start, None, &goal, &mut part).unwrap()
        );
        let nan = PositionReference::new(Vector3::new(f64::NAN, 0.0, 0.0), 0.0);
        let mut seen = 0;
        assert!(
            pred.predict_streamed(&start, None, &nan, |_| {
                seen += 1;
                true
            })
            .is_err()
        );
        assert_eq!(seen, 0);
    }

    #[test]
    fn bad_input_is_an_error_and_leaves_no_path() {
        let params = VehicleParams::rmf_owl();
        let pred = predictor(&params);
        let start = QuadrotorState::hover(Vector3::zeros(), 0.0, &params);
        let mut path = vec![];
        let nan = PositionReference::new(Vector3::new(f64::NAN, 0.0, 0.0), 0.0);
        assert_eq!(
            pred.predict(
                &PredictorStart::of_state(&start, &params),
                None,
                &nan,
                &mut path
            ),
            Err(MavModelError::NonFiniteReference)
        );
        assert!(path.is_empty());
        let mut bad = start;
        bad.velocity_w.x = f64::INFINITY;
        let ok = PositionReference::new(Vector3::zeros(), 0.0);
        assert_eq!(
            pred.predict(
                &PredictorStart::of_state(&bad, &params),
                None,
                &ok,
                &mut path
            ),
            Err(MavModelError::NonFiniteState)
        );
        // A reference far away: finite samples, unsettled at the horizon, at the speed limit.
        let far = PositionReference::new(Vector3::new(1e6, 0.0, 0.0), 0.0);
        let end = pred
            .predict(
                &PredictorStart::of_state(&start, &params),
                None,
                &far,
                &mut path,
            )
            .unwrap();
        assert!(!end.settled);
        let last = path.last().unwrap();
        assert!(last.velocity_w.norm() <= 3.05 && last.position_w.x.is_finite());
        let bad_settings = PredictorSettings {
            substeps: 0,
            ..PredictorSettings::default()
        };
        assert!(LoopPredictor::new(&params, &ControllerSettings::default(), bad_settings).is_err());
    }
}
