//! Physical parameters of the vehicles, with their sources.

use nalgebra::{Matrix4, Vector3, Vector4};

use crate::MavModelError;

/// Gravitational acceleration, m/s^2 (standard value rounded as the workspace's convention).
pub const GRAVITY_M_S2: f64 = 9.81;

/// Gravity in the world frame (z up): `(0, 0, -9.81)` m/s^2.
#[must_use]
pub fn gravity_w() -> Vector3<f64> {
    Vector3::new(0.0, 0.0, -GRAVITY_M_S2)
}

/// Body box of the RMF-Owl-like vehicle, metres (x, y, z), centred on the body origin.
/// Source: Petris et al., ICUAS 2022, and the paper (0.38 x 0.38 x 0.24 m).
pub const RMF_OWL_BODY_BOX_M: [f64; 3] = [0.38, 0.38, 0.24];

/// Body box of the Holybro-S500-like vehicle, metres (x, y, z), centred on the body origin.
/// Source: the paper (its real MAV "measures 0.8 x 0.8 x 0.4 m", propellers included).
pub const HOLYBRO_S500_BODY_BOX_M: [f64; 3] = [0.8, 0.8, 0.4];

/// Physical parameters of a quadrotor in the X configuration.
///
/// Body frame `B`: x forward, y left, z up (FLU), origin at the centre of mass. Rotors are
/// numbered as in PX4's quad-X: 1 front-right (counter-clockwise seen from above), 2 rear-left
/// (CCW), 3 front-left (clockwise), 4 rear-right (CW). Each rotor `i` spinning at `w_i` rad/s
/// produces a thrust `thrust_coefficient * w_i^2` along body z and a drag torque
/// `torque_coefficient * w_i^2` about body z, opposite to its spin.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default = "VehicleParams::rmf_owl", deny_unknown_fields)
)]
pub struct VehicleParams {
    /// Total mass, kg.
    pub mass_kg: f64,
    /// Diagonal of the inertia tensor about the centre of mass in `B`, kg m^2.
    pub inertia_kg_m2: Vector3<f64>,
    /// Distance from the centre of mass to each rotor axis, m.
    pub arm_length_m: f64,
    /// Rotor thrust coefficient `k_f`, N / (rad/s)^2.
    pub thrust_coefficient_n_s2_rad2: f64,
    /// Rotor drag-torque coefficient `k_m`, N m / (rad/s)^2.
    pub torque_coefficient_n_m_s2_rad2: f64,
    /// Time constant of the first-order lag from commanded to actual rotor speed, s.
    pub motor_time_constant_s: f64,
    /// Largest rotor speed, rad/s.
    pub max_rotor_speed_rad_s: f64,
    /// Linear aerodynamic drag per body axis: force `-d_i v_i` in `B`, N s/m.
    pub drag_coefficient_n_s_m: Vector3<f64>,
    /// Size of the body box (x, y, z) for collision checks, m.
    pub body_box_m: Vector3<f64>,
}

impl VehicleParams {
    /// An RMF-Owl-like vehicle: the paper's simulated MAV.
    ///
    /// | value | source |
    /// |---|---|
    /// | body box 0.38 x 0.38 x 0.24 m | Petris et al. ICUAS 2022; the paper |
    /// | mass 1.45 kg | assumption (our reading of Petris et al., not re-checked) |
    /// | arm 0.179 m | assumption: 5 in (0.127 m) propellers inside the 0.38 m box |
    /// | `k_f` 1.25e-6 N/(rad/s)^2, max 2600 rad/s | assumption: 8.45 N per rotor, thrust/weight 2.4 |
    /// | `k_m` = 0.016 m x `k_f` | assumption: typical of small propellers |
    /// | motor time constant 0.02 s | assumption |
    /// | inertia (0.010, 0.010, 0.018) kg m^2 | assumption: mass concentrated near the centre |
    /// | drag (0.2, 0.2, 0.3) N s/m | assumption |
    #[must_use]
    pub fn rmf_owl() -> Self {
        let k_f = 1.25e-6;
        Self {
            mass_kg: 1.45,
            inertia_kg_m2: Vector3::new(0.010, 0.010, 0.018),
            arm_length_m: 0.179,
            thrust_coefficient_n_s2_rad2: k_f,
            torque_coefficient_n_m_s2_rad2: 0.016 * k_f,
            motor_time_constant_s: 0.02,
            max_rotor_speed_rad_s: 2600.0,
            drag_coefficient_n_s_m: Vector3::new(0.2, 0.2, 0.3),
            body_box_m: Vector3::from(RMF_OWL_BODY_BOX_M),
        }
    }

    /// A Holybro-S500-like vehicle: the paper's real MAV (S500 frame, D455, Jetson Orin).
    ///
    /// | value | source |
    /// |---|---|
    /// | body box 0.8 x 0.8 x 0.4 m | the paper |
    /// | arm 0.24 m | Holybro S500 V2 public spec: 480 mm wheelbase |
    /// | mass 2.0 kg | assumption: frame kit with 2216-class motors and 10 in propellers, 4S battery, Jetson Orin, D455 |
    /// | max rotor speed 1100 rad/s, motor time constant 0.025 s | assumption: the values of PX4's SITL Iris model (10 in propellers) |
    /// | `k_f` 8.0e-6 N/(rad/s)^2 | assumption: 9.7 N per rotor, thrust/weight 2.0 |
    /// | `k_m` = 0.016 m x `k_f` | assumption |
    /// | inertia (0.035, 0.035, 0.065) kg m^2 | assumption: PX4 SITL Iris scaled to 2 kg |
    /// | drag (0.3, 0.3, 0.4) N s/m | assumption |
    #[must_use]
    pub fn holybro_s500() -> Self {
        let k_f = 8.0e-6;
        Self {
            mass_kg: 2.0,
            inertia_kg_m2: Vector3::new(0.035, 0.035, 0.065),
            arm_length_m: 0.24,
            thrust_coefficient_n_s2_rad2: k_f,
            torque_coefficient_n_m_s2_rad2: 0.016 * k_f,
            motor_time_constant_s: 0.025,
            max_rotor_speed_rad_s: 1100.0,
            drag_coefficient_n_s_m: Vector3::new(0.3, 0.3, 0.4),
            body_box_m: Vector3::from(HOLYBRO_S500_BODY_BOX_M),
        }
    }

    /// Checks every value; returns the first that is out of range.
    ///
    /// # Errors
    /// [`MavModelError::InvalidSetting`] naming the field, or
    /// [`MavModelError::SingularAllocation`].
    pub fn validate(&self) -> Result<(), MavModelError> {
        positive("mass_kg", self.mass_kg)?;
        for &v in self.inertia_kg_m2.iter() {
            positive("inertia_kg_m2", v)?;
        }
        positive("arm_length_m", self.arm_length_m)?;
        positive(
            "thrust_coefficient_n_s2_rad2",
            self.thrust_coefficient_n_s2_rad2,
        )?;
        positive(
            "torque_coefficient_n_m_s2_rad2",
            self.torque_coefficient_n_m_s2_rad2,
        )?;
        positive("motor_time_constant_s", self.motor_time_constant_s)?;
        positive("max_rotor_speed_rad_s", self.max_rotor_speed_rad_s)?;
        for &v in self.drag_coefficient_n_s_m.iter() {
            non_negative("drag_coefficient_n_s_m", v)?;
        }
        for &v in self.body_box_m.iter() {
            positive("body_box_m", v)?;
        }
        if self.max_total_thrust_n() <= self.weight_n() {
            return Err(MavModelError::InvalidSetting {
                name: "max_rotor_speed_rad_s",
                value: self.max_rotor_speed_rad_s,
                reason: "the rotors at full speed must lift more than the weight",
            });
        }
        self.allocation_matrix()
            .try_inverse()
            .map(|_| ())
            .ok_or(MavModelError::SingularAllocation)
    }

    /// Weight `m g`, N.
    #[must_use]
    pub fn weight_n(&self) -> f64 {
        self.mass_kg * GRAVITY_M_S2
    }

    /// Thrust of one rotor at full speed, N.
    #[must_use]
    pub fn max_rotor_thrust_n(&self) -> f64 {
        self.thrust_coefficient_n_s2_rad2 * self.max_rotor_speed_rad_s.powi(2)
    }

    /// Thrust of all four rotors at full speed, N.
    #[must_use]
    pub fn max_total_thrust_n(&self) -> f64 {
        4.0 * self.max_rotor_thrust_n()
    }

    /// The rotor speed at which four equal rotors carry the weight: `sqrt(m g / (4 k_f))`, rad/s.
    #[must_use]
    pub fn hover_rotor_speed_rad_s(&self) -> f64 {
        (self.weight_n() / (4.0 * self.thrust_coefficient_n_s2_rad2)).sqrt()
    }

    /// Rotor axis positions in `B` (x, y; z = 0), in rotor order 1..4, m.
    #[must_use]
    pub fn rotor_positions_b(&self) -> [Vector3<f64>; 4] {
        let a = self.arm_length_m * std::f64::consts::FRAC_1_SQRT_2;
        [
            Vector3::new(a, -a, 0.0),
            Vector3::new(-a, a, 0.0),
            Vector3::new(a, a, 0.0),
            Vector3::new(-a, -a, 0.0),
        ]
    }

    /// Spin direction of each rotor seen from above: `+1` counter-clockwise, `-1` clockwise.
    /// A CCW rotor's drag torque on the body points along `-z`.
    #[must_use]
    pub fn rotor_spins(&self) -> Vector4<f64> {
        Vector4::new(1.0, 1.0, -1.0, -1.0)
    }

    /// The matrix that maps rotor thrusts `f` (N) to `(T, tau_x, tau_y, tau_z)` (N, N m).
    #[must_use]
    pub fn allocation_matrix(&self) -> Matrix4<f64> {
        let r = self.rotor_positions_b();
        let s = self.rotor_spins();
        let ratio = self.torque_coefficient_n_m_s2_rad2 / self.thrust_coefficient_n_s2_rad2;
        Matrix4::from_fn(|row, i| match row {
            0 => 1.0,
            1 => r[i].y,
            2 => -r[i].x,
            _ => -s[i] * ratio,
        })
    }
}

pub(crate) fn positive(name: &'static str, value: f64) -> Result<(), MavModelError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(MavModelError::InvalidSetting {
            name,
            value,
            reason: "must be finite and > 0",
        })
    }
}

pub(crate) fn non_negative(name: &'static str, value: f64) -> Result<(), MavModelError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(MavModelError::InvalidSetting {
            name,
            value,
            reason: "must be finite and >= 0",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_lift_their_weight() {
        for p in [VehicleParams::rmf_owl(), VehicleParams::holybro_s500()] {
            p.validate().unwrap();
            let tw = p.max_total_thrust_n() / p.weight_n();
            assert!((1.5..4.0).contains(&tw), "thrust/weight {tw}");
            // Hover speed by hand: four rotors of k_f w^2 carry m g.
            let w = p.hover_rotor_speed_rad_s();
            let thrust = 4.0 * p.thrust_coefficient_n_s2_rad2 * w * w;
            assert!((thrust - p.mass_kg * 9.81).abs() < 1e-9);
        }
    }

    #[test]
    fn body_boxes_are_the_papers() {
        let owl = VehicleParams::rmf_owl().body_box_m;
        let s500 = VehicleParams::holybro_s500().body_box_m;
        assert_eq!(owl, Vector3::new(0.38, 0.38, 0.24));
        assert_eq!(s500, Vector3::new(0.8, 0.8, 0.4));
    }

    #[test]
    fn allocation_signs() {
        let p = VehicleParams::rmf_owl();
        let m = p.allocation_matrix();
        // Rotor 3 (front-left, clockwise): thrust at +y gives +tau_x (y f), at +x gives
        // -tau_y (nose up), and a clockwise rotor pushes the body counter-clockwise (+tau_z).
        let f3 = Vector4::new(0.0, 0.0, 1.0, 0.0);
        let w = m * f3;
        assert!(w[1] > 0.0 && w[2] < 0.0 && w[3] > 0.0);
    }

    #[test]
    fn validation_rejects_bad_values() {
        let mut p = VehicleParams::rmf_owl();
        p.mass_kg = f64::NAN;
        assert!(matches!(
            p.validate(),
            Err(MavModelError::InvalidSetting {
                name: "mass_kg",
                ..
            })
        ));
        let mut p = VehicleParams::rmf_owl();
        p.mass_kg = 100.0;
        assert!(p.validate().is_err());
    }
}
