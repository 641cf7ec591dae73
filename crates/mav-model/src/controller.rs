//! A PX4-style cascaded controller: position P -> velocity PID -> thrust vector and attitude
//! setpoint -> attitude P on the quaternion error -> body-rate PID -> mixer.

use nalgebra::{Matrix3, Matrix4, Quaternion, Rotation3, UnitQuaternion, Vector3, Vector4};

use crate::params::{non_negative, positive};
use crate::{GRAVITY_M_S2, MavModelError, QuadrotorState, VehicleParams};

/// Gains and limits of the cascade. Defaults follow PX4's multicopter defaults where the
/// structure is the same (noted per field), retuned where our loop rates differ.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct ControllerSettings {
    /// Rate of [`PositionController::update`] calls, which run the attitude and rate loops,
    /// Hz. Default 1000 Hz (the dynamics rate).
    pub rate_hz: f64,
    /// Rate of the position and velocity loops, Hz. Default 60 Hz (the paper's rate). The
    /// position loop runs on the call whose time is nearest each multiple of its period.
    pub position_rate_hz: f64,
    /// Position P gain per world axis, 1/s (PX4 `MPC_XY_P` 0.95, `MPC_Z_P` 1.0; ours is
    /// stiffer so a 1 m step settles in under 3 s).
    pub position_gain_1_s: Vector3<f64>,
    /// Velocity P gain, 1/s (PX4 `MPC_XY_VEL_P_ACC` 1.8, `MPC_Z_VEL_P_ACC` 4).
    pub velocity_p_gain_1_s: Vector3<f64>,
    /// Velocity I gain, 1/s^2 (PX4 `MPC_XY_VEL_I_ACC` 0.4, `MPC_Z_VEL_I_ACC` 2).
    pub velocity_i_gain_1_s2: Vector3<f64>,
    /// Velocity D gain on the measured acceleration, dimensionless (PX4 `MPC_XY_VEL_D_ACC` 0.2).
    pub velocity_d_gain: Vector3<f64>,
    /// Clamp on each component of the velocity integral term, m/s^2.
    pub velocity_integral_limit_m_s2: f64,
    /// Horizontal speed limit, m/s (PX4 `MPC_XY_VEL_MAX` is 12; indoor teleoperation: 3).
    pub max_velocity_xy_m_s: f64,
    /// Climb speed limit, m/s (PX4 `MPC_Z_VEL_MAX_UP` 3; ours 2).
    pub max_velocity_up_m_s: f64,
    /// Descent speed limit, m/s (PX4 `MPC_Z_VEL_MAX_DN` 1.5).
    pub max_velocity_down_m_s: f64,
    /// Horizontal acceleration limit, m/s^2 (PX4 `MPC_ACC_HOR_MAX` 5).
    pub max_acceleration_xy_m_s2: f64,
    /// Upward acceleration limit, m/s^2 (PX4 `MPC_ACC_UP_MAX` 4).
    pub max_acceleration_up_m_s2: f64,
    /// Downward acceleration limit, m/s^2 (PX4 `MPC_ACC_DOWN_MAX` 3).
    pub max_acceleration_down_m_s2: f64,
    /// Largest tilt of the thrust vector from vertical, rad (PX4 `MPC_TILTMAX_AIR` 45 deg).
    pub max_tilt_rad: f64,
    /// Smallest collective thrust, as a fraction of the vehicle's full thrust (PX4 `MPC_THR_MIN` 0.12).
    pub min_thrust_ratio: f64,
    /// Largest collective thrust, as a fraction of full thrust (PX4 `MPC_THR_MAX` 1.0).
    pub max_thrust_ratio: f64,
    /// Attitude P gain (roll, pitch, yaw), 1/s (PX4 `MC_ROLL_P`, `MC_PITCH_P` 6.5, `MC_YAW_P` 2.8).
    pub attitude_gain_1_s: Vector3<f64>,
    /// Body-rate setpoint limits (roll, pitch, yaw), rad/s (PX4 220, 220, 200 deg/s).
    pub max_rate_rad_s: Vector3<f64>,
    /// Body-rate P gain, in angular acceleration per rate error, 1/s.
    pub rate_p_gain_1_s: Vector3<f64>,
    /// Body-rate I gain, 1/s^2.
    pub rate_i_gain_1_s2: Vector3<f64>,
    /// Body-rate D gain on the measured angular acceleration, dimensionless.
    pub rate_d_gain: Vector3<f64>,
    /// Clamp on each component of the rate integral term, rad/s^2.
    pub rate_integral_limit_rad_s2: f64,
    /// Rotor speed floor while armed, as a fraction of the largest rotor speed (idle).
    pub idle_rotor_speed_ratio: f64,
}

impl Default for ControllerSettings {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            position_rate_hz: 60.0,
            position_gain_1_s: Vector3::new(1.8, 1.8, 2.0),
            velocity_p_gain_1_s: Vector3::new(4.0, 4.0, 5.0),
            velocity_i_gain_1_s2: Vector3::new(0.4, 0.4, 1.0),
            velocity_d_gain: Vector3::new(0.2, 0.2, 0.0),
            velocity_integral_limit_m_s2: 3.0,
            max_velocity_xy_m_s: 3.0,
            max_velocity_up_m_s: 2.0,
            max_velocity_down_m_s: 1.5,
            max_acceleration_xy_m_s2: 5.0,
            max_acceleration_up_m_s2: 4.0,
            max_acceleration_down_m_s2: 3.0,
            max_tilt_rad: 45f64.to_radians(),
            min_thrust_ratio: 0.12,
            max_thrust_ratio: 1.0,
            attitude_gain_1_s: Vector3::new(6.5, 6.5, 2.8),
            max_rate_rad_s: Vector3::new(
                220f64.to_radians(),
                220f64.to_radians(),
                200f64.to_radians(),
            ),
            rate_p_gain_1_s: Vector3::new(25.0, 25.0, 20.0),
            rate_i_gain_1_s2: Vector3::new(10.0, 10.0, 1.0),
            rate_d_gain: Vector3::new(0.02, 0.02, 0.0),
            rate_integral_limit_rad_s2: 20.0,
            idle_rotor_speed_ratio: 0.1,
        }
    }
}

impl ControllerSettings {
    /// Checks every value; returns the first out of range.
    ///
    /// # Errors
    /// [`MavModelError::InvalidSetting`] naming the field.
    pub fn validate(&self) -> Result<(), MavModelError> {
        positive("rate_hz", self.rate_hz)?;
        positive("position_rate_hz", self.position_rate_hz)?;
        if self.position_rate_hz > self.rate_hz {
            return Err(MavModelError::InvalidSetting {
                name: "position_rate_hz",
                value: self.position_rate_hz,
                reason: "must not exceed rate_hz",
            });
        }
        let vectors: [(&'static str, &Vector3<f64>, bool); 9] = [
            ("position_gain_1_s", &self.position_gain_1_s, true),
            ("velocity_p_gain_1_s", &self.velocity_p_gain_1_s, true),
            ("velocity_i_gain_1_s2", &self.velocity_i_gain_1_s2, false),
            ("velocity_d_gain", &self.velocity_d_gain, false),
            ("attitude_gain_1_s", &self.attitude_gain_1_s, true),
            ("max_rate_rad_s", &self.max_rate_rad_s, true),
            ("rate_p_gain_1_s", &self.rate_p_gain_1_s, true),
            ("rate_i_gain_1_s2", &self.rate_i_gain_1_s2, false),
            ("rate_d_gain", &self.rate_d_gain, false),
        ];
        for (name, v, strict) in vectors {
            for &c in v.iter() {
                if strict {
                    positive(name, c)?;
                } else {
                    non_negative(name, c)?;
                }
            }
        }
        non_negative(
            "velocity_integral_limit_m_s2",
            self.velocity_integral_limit_m_s2,
        )?;
        positive("max_velocity_xy_m_s", self.max_velocity_xy_m_s)?;
        positive("max_velocity_up_m_s", self.max_velocity_up_m_s)?;
        positive("max_velocity_down_m_s", self.max_velocity_down_m_s)?;
        positive("max_acceleration_xy_m_s2", self.max_acceleration_xy_m_s2)?;
        positive("max_acceleration_up_m_s2", self.max_acceleration_up_m_s2)?;
        positive(
            "max_acceleration_down_m_s2",
            self.max_acceleration_down_m_s2,
        )?;
        if self.max_acceleration_down_m_s2 >= GRAVITY_M_S2 {
            return Err(MavModelError::InvalidSetting {
                name: "max_acceleration_down_m_s2",
                value: self.max_acceleration_down_m_s2,
                reason: "must be below g (the thrust vector must point up)",
            });
        }
        in_range("max_tilt_rad", self.max_tilt_rad, 1e-3, 85f64.to_radians())?;
        in_range("min_thrust_ratio", self.min_thrust_ratio, 0.0, 1.0)?;
        in_range("max_thrust_ratio", self.max_thrust_ratio, 0.0, 1.0)?;
        if self.min_thrust_ratio >= self.max_thrust_ratio {
            return Err(MavModelError::InvalidSetting {
                name: "min_thrust_ratio",
                value: self.min_thrust_ratio,
                reason: "must be below max_thrust_ratio",
            });
        }
        non_negative(
            "rate_integral_limit_rad_s2",
            self.rate_integral_limit_rad_s2,
        )?;
        in_range(
            "idle_rotor_speed_ratio",
            self.idle_rotor_speed_ratio,
            0.0,
            0.5,
        )
    }
}

fn in_range(name: &'static str, value: f64, lo: f64, hi: f64) -> Result<(), MavModelError> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(MavModelError::InvalidSetting {
            name,
            value,
            reason: "out of its documented range",
        })
    }
}

/// What the operator (or the safety filter) asks for: a position and a heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionReference {
    /// Reference position in the world frame, m.
    pub position_w: Vector3<f64>,
    /// Reference heading (yaw about world z), rad.
    pub yaw_rad: f64,
}

impl PositionReference {
    /// A reference at `position_w` with heading `yaw_rad`.
    #[must_use]
    pub fn new(position_w: Vector3<f64>, yaw_rad: f64) -> Self {
        Self {
            position_w,
            yaw_rad,
        }
    }
}

/// Which limits the mixer hit on the last call (for anti-windup and for diagnostics).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MixerSaturation {
    /// Roll/pitch torque had to be scaled down: even at the collective that fits best, the
    /// differential did not fit between idle and full thrust.
    pub roll_pitch: bool,
    /// Yaw torque had to be scaled down (it has the lowest priority).
    pub yaw: bool,
    /// The collective thrust was moved to make room for roll/pitch.
    pub thrust: bool,
}

/// The intermediate setpoints of the last update, for logging and tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerSetpoints {
    /// Velocity setpoint of the position loop, world frame, m/s.
    pub velocity_w: Vector3<f64>,
    /// Acceleration setpoint of the velocity loop after limits, world frame, m/s^2.
    pub acceleration_w: Vector3<f64>,
    /// Collective thrust setpoint, N.
    pub thrust_n: f64,
    /// Attitude setpoint.
    pub q_w_b: UnitQuaternion<f64>,
    /// Body-rate setpoint, rad/s.
    pub angular_velocity_b: Vector3<f64>,
    /// Torque setpoint before the mixer, N m.
    pub torque_b: Vector3<f64>,
    /// Rotor thrusts after the mixer, N.
    pub rotor_thrusts_n: Vector4<f64>,
    /// What the mixer saturated.
    pub saturation: MixerSaturation,
}

/// The cascaded position controller.
///
/// Call [`update`](Self::update) at `rate_hz`; every call runs the attitude and rate loops,
/// and the position/velocity loops run at `position_rate_hz` (sample and hold of the
/// reference). The output is the rotor speed command for [`crate::Quadrotor::step`].
#[derive(Debug, Clone)]
pub struct PositionController {
    settings: ControllerSettings,
    mass_kg: f64,
    inertia: Matrix3<f64>,
    thrust_coefficient: f64,
    allocation_inv: Matrix4<f64>,
    min_rotor_thrust_n: f64,
    max_rotor_thrust_n: f64,
    max_total_thrust_n: f64,
    dt_s: f64,
    position_period_s: f64,
    // Loop state.
    initialised: bool,
    position_phase_s: f64,
    since_position_s: f64,
    velocity_integral: Vector3<f64>,
    previous_velocity_w: Vector3<f64>,
    rate_integral: Vector3<f64>,
    previous_rate_b: Vector3<f64>,
    yaw_sp_rad: f64,
    setpoints: ControllerSetpoints,
}

impl PositionController {
    /// A controller for the vehicle `params`.
    ///
    /// # Errors
    /// [`MavModelError::InvalidSetting`] or [`MavModelError::SingularAllocation`].
    pub fn new(
        settings: ControllerSettings,
        params: &VehicleParams,
    ) -> Result<Self, MavModelError> {
        settings.validate()?;
        params.validate()?;
        let allocation_inv = params
            .allocation_matrix()
            .try_inverse()
            .ok_or(MavModelError::SingularAllocation)?;
        let max_rotor_thrust_n = params.max_rotor_thrust_n();
        let min_rotor_thrust_n = max_rotor_thrust_n * settings.idle_rotor_speed_ratio.powi(2);
        let hover = UnitQuaternion::identity();
        Ok(Self {
            mass_kg: params.mass_kg,
            inertia: Matrix3::from_diagonal(&params.inertia_kg_m2),
            thrust_coefficient: params.thrust_coefficient_n_s2_rad2,
            allocation_inv,
            min_rotor_thrust_n,
            max_rotor_thrust_n,
            max_total_thrust_n: params.max_total_thrust_n(),
            dt_s: 1.0 / settings.rate_hz,
            position_period_s: 1.0 / settings.position_rate_hz,
            initialised: false,
            position_phase_s: 0.0,
            since_position_s: 0.0,
            velocity_integral: Vector3::zeros(),
            previous_velocity_w: Vector3::zeros(),
            rate_integral: Vector3::zeros(),
            previous_rate_b: Vector3::zeros(),
            yaw_sp_rad: 0.0,
            setpoints: ControllerSetpoints {
                velocity_w: Vector3::zeros(),
                acceleration_w: Vector3::zeros(),
                thrust_n: params.weight_n(),
                q_w_b: hover,
                angular_velocity_b: Vector3::zeros(),
                torque_b: Vector3::zeros(),
                rotor_thrusts_n: Vector4::repeat(params.weight_n() / 4.0),
                saturation: MixerSaturation::default(),
            },
            settings,
        })
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &ControllerSettings {
        &self.settings
    }

    /// The setpoints of the last update.
    #[must_use]
    pub fn setpoints(&self) -> &ControllerSetpoints {
        &self.setpoints
    }

    /// Forgets integrators and timing, as after a re-arm.
    pub fn reset(&mut self) {
        self.initialised = false;
        self.velocity_integral = Vector3::zeros();
        self.rate_integral = Vector3::zeros();
        self.position_phase_s = 0.0;
        self.since_position_s = 0.0;
    }

    /// One controller tick (period `1 / rate_hz`): returns the rotor speed command, rad/s.
    ///
    /// # Errors
    /// [`MavModelError::NonFiniteState`] or [`MavModelError::NonFiniteReference`]; the
    /// controller's internal state is left unchanged.
    pub fn update(
        &mut self,
        state: &QuadrotorState,
        reference: &PositionReference,
    ) -> Result<Vector4<f64>, MavModelError> {
        if !state.is_finite() {
            return Err(MavModelError::NonFiniteState);
        }
        if !(reference.position_w.iter().all(|v| v.is_finite()) && reference.yaw_rad.is_finite()) {
            return Err(MavModelError::NonFiniteReference);
        }
        if !self.initialised {
            self.previous_velocity_w = state.velocity_w;
            self.previous_rate_b = state.angular_velocity_b;
            self.run_position_loop(state, reference, self.position_period_s);
            self.initialised = true;
            self.position_phase_s = 0.0;
            self.since_position_s = 0.0;
        } else if self.position_phase_s + 0.5 * self.dt_s >= self.position_period_s {
            let elapsed = self.since_position_s;
            self.run_position_loop(state, reference, elapsed);
            self.position_phase_s -= self.position_period_s;
            self.since_position_s = 0.0;
        }
        let cmd = self.run_attitude_and_rate_loops(state);
        self.position_phase_s += self.dt_s;
        self.since_position_s += self.dt_s;
        Ok(cmd)
    }

    /// Position P and velocity PID; sets the thrust and attitude setpoints.
    fn run_position_loop(
        &mut self,
        state: &QuadrotorState,
        reference: &PositionReference,
        dt: f64,
    ) {
        let s = &self.settings;
        // Position P, then velocity limits (horizontal norm, separate up/down).
        // The error is clipped to a large finite range first, so that references far away
        // (up to f64::MAX) keep every intermediate value finite.
        let pos_err = (reference.position_w - state.position_w).map(|e| e.clamp(-1e9, 1e9));
        let mut vel_sp = s.position_gain_1_s.component_mul(&pos_err);
        limit_xy(&mut vel_sp, s.max_velocity_xy_m_s);
        vel_sp.z = vel_sp
            .z
            .clamp(-s.max_velocity_down_m_s, s.max_velocity_up_m_s);

        // Velocity PID with the D term on the measured acceleration.
        let err = vel_sp - state.velocity_w;
        let accel_meas = (state.velocity_w - self.previous_velocity_w) / dt;
        self.previous_velocity_w = state.velocity_w;
        let acc_unsat = s.velocity_p_gain_1_s.component_mul(&err) + self.velocity_integral
            - s.velocity_d_gain.component_mul(&accel_meas);
        let mut acc_sp = acc_unsat;
        limit_xy(&mut acc_sp, s.max_acceleration_xy_m_s2);
        acc_sp.z = acc_sp
            .z
            .clamp(-s.max_acceleration_down_m_s2, s.max_acceleration_up_m_s2);

        // Specific force f = a - g (z up): tilt-prioritised limits. Vertical first, within the
        // collective range; then the horizontal part within the tilt limit and the thrust left.
        let t_min = s.min_thrust_ratio * self.max_total_thrust_n / self.mass_kg;
        let t_max = s.max_thrust_ratio * self.max_total_thrust_n / self.mass_kg;
        let mut force = acc_sp + Vector3::new(0.0, 0.0, GRAVITY_M_S2);
        force.z = force.z.clamp(t_min, t_max);
        let xy_max = (force.z * s.max_tilt_rad.tan())
            .min((t_max * t_max - force.z * force.z).max(0.0).sqrt());
        limit_xy(&mut force, xy_max);
        let acc_final = force - Vector3::new(0.0, 0.0, GRAVITY_M_S2);

        // Anti-windup: integrate an axis only when its output is not limited in the direction
        // that the error pushes it.
        for i in 0..3 {
            let excess = acc_unsat[i] - acc_final[i];
            let limited = excess.abs() > 1e-9 && excess.signum() == err[i].signum();
            if !limited {
                let lim = s.velocity_integral_limit_m_s2;
                self.velocity_integral[i] = (self.velocity_integral[i]
                    + s.velocity_i_gain_1_s2[i] * err[i] * dt)
                    .clamp(-lim, lim);
            }
        }

        self.yaw_sp_rad = reference.yaw_rad;
        let z_b = force.normalize();
        self.setpoints.velocity_w = vel_sp;
        self.setpoints.acceleration_w = acc_final;
        self.setpoints.thrust_n = self.mass_kg * force.norm();
        self.setpoints.q_w_b = attitude_from_thrust_direction(&z_b, self.yaw_sp_rad);
    }

    /// Attitude P on the quaternion error (tilt first, yaw weighted), body-rate PID, mixer.
    fn run_attitude_and_rate_loops(&mut self, state: &QuadrotorState) -> Vector4<f64> {
        let s = &self.settings;
        let q = state.q_w_b;
        let qd = self.setpoints.q_w_b;
        let gains = s.attitude_gain_1_s;
        let yaw_w = (gains.z / gains.x.max(1e-9)).clamp(0.0, 1.0);

        // Reduced attitude: the rotation that aligns the thrust axes, ignoring yaw.
        let e_z = q * Vector3::z();
        let e_z_d = qd * Vector3::z();
        let qd_red = match UnitQuaternion::rotation_between(&e_z, &e_z_d) {
            Some(r) if r.i.abs() < 1.0 - 1e-5 && r.j.abs() < 1.0 - 1e-5 => r * q,
            _ => qd,
        };
        // Mix in the yaw part with weight yaw_w.
        let mut q_mix = (qd_red.inverse() * qd).into_inner();
        if q_mix.w < 0.0 {
            q_mix = -q_mix;
        }
        let w = q_mix.w.clamp(-1.0, 1.0);
        let k = q_mix.k.clamp(-1.0, 1.0);
        let yaw_part = UnitQuaternion::new_normalize(Quaternion::new(
            (yaw_w * w.acos()).cos(),
            0.0,
            0.0,
            (yaw_w * k.asin()).sin(),
        ));
        let qd_mixed = qd_red * yaw_part;
        let mut qe = (q.inverse() * qd_mixed).into_inner();
        if qe.w < 0.0 {
            qe = -qe;
        }
        let eq = qe.imag() * 2.0;
        let mut gain = gains;
        if yaw_w > 1e-4 {
            gain.z /= yaw_w;
        }
        let mut rate_sp = eq.component_mul(&gain);
        for i in 0..3 {
            rate_sp[i] = rate_sp[i].clamp(-s.max_rate_rad_s[i], s.max_rate_rad_s[i]);
        }

        // Body-rate PID in angular acceleration, then torque with gyroscopic compensation.
        let omega = state.angular_velocity_b;
        let err = rate_sp - omega;
        let omega_dot = (omega - self.previous_rate_b) / self.dt_s;
        self.previous_rate_b = omega;
        let alpha = s.rate_p_gain_1_s.component_mul(&err) + self.rate_integral
            - s.rate_d_gain.component_mul(&omega_dot);
        let torque = self.inertia * alpha + omega.cross(&(self.inertia * omega));

        let (thrusts, saturation) = self.mix(self.setpoints.thrust_n, &torque);

        // Rate anti-windup: freeze the integrators of a saturated group.
        let lim = s.rate_integral_limit_rad_s2;
        for i in 0..3 {
            let frozen = if i < 2 {
                saturation.roll_pitch
            } else {
                saturation.yaw
            };
            if !frozen {
                self.rate_integral[i] = (self.rate_integral[i]
                    + s.rate_i_gain_1_s2[i] * err[i] * self.dt_s)
                    .clamp(-lim, lim);
            }
        }

        self.setpoints.angular_velocity_b = rate_sp;
        self.setpoints.torque_b = torque;
        self.setpoints.rotor_thrusts_n = thrusts;
        self.setpoints.saturation = saturation;
        thrusts.map(|f| (f / self.thrust_coefficient).max(0.0).sqrt())
    }

    /// Rotor thrusts for a collective and a torque, keeping roll/pitch first, then the
    /// collective, then yaw, all within `[idle, full]` thrust per rotor.
    fn mix(&self, thrust_n: f64, torque_b: &Vector3<f64>) -> (Vector4<f64>, MixerSaturation) {
        let (f_min, f_max) = (self.min_rotor_thrust_n, self.max_rotor_thrust_n);
        let span = f_max - f_min;
        let mut sat = MixerSaturation::default();
        let m = &self.allocation_inv;
        let mut rp = m.column(1) * torque_b.x + m.column(2) * torque_b.y;
        let yaw = m.column(3) * torque_b.z;
        let collective = thrust_n / 4.0;

        let (rp_min, rp_max) = (rp.min(), rp.max());
        let col = if rp_max - rp_min > span {
            sat.roll_pitch = true;
            sat.thrust = true;
            rp *= span / (rp_max - rp_min);
            f_min - rp.min()
        } else {
            let lo = f_min - rp_min;
            let hi = f_max - rp_max;
            let c = collective.clamp(lo, hi);
            sat.thrust = (c - collective).abs() > 1e-9;
            c
        };
        let base = rp.add_scalar(col);
        // Largest share of the yaw torque that fits.
        let mut k: f64 = 1.0;
        for i in 0..4 {
            let (u, y) = (base[i], yaw[i]);
            if y > 1e-12 {
                k = k.min((f_max - u) / y);
            } else if y < -1e-12 {
                k = k.min((f_min - u) / y);
            }
        }
        let k = k.clamp(0.0, 1.0);
        sat.yaw = k < 1.0 - 1e-9;
        let f = (base + yaw * k).map(|v| v.clamp(f_min, f_max));
        (f, sat)
    }
}

/// Scales the horizontal part of `v` down to at most `max` (the root only where it is over).
#[inline]
pub(crate) fn limit_xy(v: &mut Vector3<f64>, max: f64) {
    let n2 = v.x * v.x + v.y * v.y;
    if n2 > max * max {
        let scale = max / n2.sqrt();
        v.x *= scale;
        v.y *= scale;
    }
}

/// The attitude whose body z is `z_b` (unit, pointing up) and whose heading is `yaw_rad`.
pub(crate) fn attitude_from_thrust_direction(
    z_b: &Vector3<f64>,
    yaw_rad: f64,
) -> UnitQuaternion<f64> {
    let y_c = Vector3::new(-yaw_rad.sin(), yaw_rad.cos(), 0.0);
    let mut x_b = y_c.cross(z_b);
    if x_b.norm_squared() < 1e-12 {
        x_b = Vector3::new(yaw_rad.cos(), yaw_rad.sin(), 0.0);
    }
    let x_b = x_b.normalize();
    let y_b = z_b.cross(&x_b);
    let r = Matrix3::from_columns(&[x_b, y_b, *z_b]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn controller(params: &VehicleParams) -> PositionController {
        PositionController::new(ControllerSettings::default(), params).unwrap()
    }

    #[test]
    fn mixer_reproduces_feasible_wrenches_exactly() {
        let params = VehicleParams::rmf_owl();
        let c = controller(&params);
        let torque = Vector3::new(0.05, -0.03, 0.01);
        let (f, sat) = c.mix(params.weight_n(), &torque);
        assert_eq!(sat, MixerSaturation::default());
        let wrench = params.allocation_matrix() * f;
        assert!((wrench[0] - params.weight_n()).abs() < 1e-9);
        assert!((wrench.fixed_rows::<3>(1) - torque).norm() < 1e-9);
    }

    #[test]
    fn mixer_gives_up_yaw_before_roll_and_pitch() {
        let params = VehicleParams::holybro_s500();
        let c = controller(&params);
        let torque = Vector3::new(0.5, 0.2, 50.0);
        let (f, sat) = c.mix(params.weight_n(), &torque);
        assert!(sat.yaw && !sat.roll_pitch);
        let wrench = params.allocation_matrix() * f;
        assert!((wrench.fixed_rows::<2>(1) - torque.xy()).norm() < 1e-9);
        assert!(wrench[3] > 0.0 && wrench[3] < torque.z);
        let max = params.max_rotor_thrust_n();
        assert!(
            f.iter()
                .all(|&v| v >= c.min_rotor_thrust_n - 1e-12 && v <= max + 1e-12)
        );
    }

    #[test]
    fn mixer_moves_the_collective_to_keep_roll_authority() {
        let params = VehicleParams::rmf_owl();
        let c = controller(&params);
        // Full collective plus a roll torque: the collective gives way, the roll is kept.
        let torque = Vector3::new(0.3, 0.0, 0.0);
        let (f, sat) = c.mix(params.max_total_thrust_n(), &torque);
        assert!(sat.thrust && !sat.roll_pitch);
        let wrench = params.allocation_matrix() * f;
        assert!((wrench[1] - torque.x).abs() < 1e-9);
        assert!(wrench[0] < params.max_total_thrust_n());
        // An impossible roll torque is scaled, never exceeding the rotor range.
        let (f, sat) = c.mix(params.weight_n(), &Vector3::new(1e3, 1e3, 0.0));
        assert!(sat.roll_pitch);
        assert!(f.iter().all(|&v| v <= params.max_rotor_thrust_n() + 1e-12));
    }

    #[test]
    fn attitude_from_thrust_direction_has_that_axis_and_heading() {
        for yaw in [-3.0, -1.0, 0.0, 0.7, 2.5] {
            let z = Vector3::new(0.3, -0.2, 1.0).normalize();
            let q = attitude_from_thrust_direction(&z, yaw);
            assert!((q * Vector3::z() - z).norm() < 1e-12);
            // The body x axis projected on the ground points along the heading.
            let x = q * Vector3::x();
            let heading = x.y.atan2(x.x);
            let d = (heading - yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            assert!(d.abs() < 0.1, "yaw {yaw} heading {heading}");
        }
    }

    #[test]
    fn settings_validation() {
        ControllerSettings::default().validate().unwrap();
        let bad = [
            ControllerSettings {
                max_tilt_rad: 2.0,
                ..ControllerSettings::default()
            },
            ControllerSettings {
                rate_hz: f64::NAN,
                ..ControllerSettings::default()
            },
            ControllerSettings {
                position_rate_hz: 2000.0,
                ..ControllerSettings::default()
            },
            ControllerSettings {
                min_thrust_ratio: 0.9,
                max_thrust_ratio: 0.5,
                ..ControllerSettings::default()
            },
            ControllerSettings {
                max_acceleration_down_m_s2: 12.0,
                ..ControllerSettings::default()
            },
            ControllerSettings {
                velocity_i_gain_1_s2: Vector3::new(-1.0, 0.0, 0.0),
                ..ControllerSettings::default()
            },
        ];
        for s in bad {
            assert!(
                matches!(s.validate(), Err(MavModelError::InvalidSetting { .. })),
                "{s:?}"
            );
        }
    }
}
