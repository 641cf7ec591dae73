//! Our world frame `W` (z up) and MAVLink's local NED frame, and our body frame `B` (x forward,
//! y left, z up) and MAVLink's body FRD frame (x forward, y right, z down).
//!
//! The mapping (a proper rotation, its own inverse):
//!
//! ```text
//! x_ned = y_w      y_ned = x_w      z_ned = −z_w      yaw_ned = π/2 − yaw_w
//! ```
//!
//! so `W` is ENU when the autopilot's local frame is NED: world x points east, world y north,
//! world z up, and a heading of 0 in `W` (facing east, along world x) is a NED yaw of π/2.
//! Body axes: `x_frd = x_b`, `y_frd = −y_b`, `z_frd = −z_b`.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// `R_ned_w`: world coordinates into NED coordinates (symmetric, its own inverse).
fn ned_from_w() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

/// `R_b_frd`: FRD body coordinates into our body coordinates (its own inverse).
fn b_from_frd() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0))
}

/// A position or velocity in our world frame, in NED.
#[must_use]
pub fn ned_from_world(v_w: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v_w.y, v_w.x, -v_w.z)
}

/// A position or velocity in NED, in our world frame.
#[must_use]
pub fn world_from_ned(v_ned: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v_ned.y, v_ned.x, -v_ned.z)
}

/// A heading in our world frame (counter-clockwise from world x, seen from above), as a NED
/// yaw (clockwise from north), rad in (−π, π].
#[must_use]
pub fn ned_yaw_from_world(yaw_w_rad: f64) -> f64 {
    wrap_angle(FRAC_PI_2 - yaw_w_rad)
}

/// A NED yaw as a heading in our world frame, rad in (−π, π].
#[must_use]
pub fn world_yaw_from_ned(yaw_ned_rad: f64) -> f64 {
    wrap_angle(FRAC_PI_2 - yaw_ned_rad)
}

/// An attitude given as FRD body to NED (MAVLink's `ODOMETRY.q`, `ATTITUDE`'s angles), as our
/// body to world: `q_w_b = R_w_ned · q_ned_frd · R_frd_b`.
#[must_use]
pub fn world_attitude_from_ned(q_ned_frd: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let r = ned_from_w() * q_ned_frd.to_rotation_matrix().into_inner() * b_from_frd();
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r))
}

/// Our body to world attitude, as FRD body to NED.
#[must_use]
pub fn ned_attitude_from_world(q_w_b: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let r = ned_from_w() * q_w_b.to_rotation_matrix().into_inner() * b_from_frd();
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r))
}

/// A vector in the FRD body frame (e.g. `ODOMETRY`'s velocity with `child_frame_id =
/// MAV_FRAME_BODY_FRD`), in NED, given the attitude FRD body to NED.
#[must_use]
pub fn ned_from_frd(q_ned_frd: &UnitQuaternion<f64>, v_frd: &Vector3<f64>) -> Vector3<f64> {
    q_ned_frd * v_frd
}

/// `angle` in (−π, π].
#[must_use]
pub(crate) fn wrap_angle(angle: f64) -> f64 {
    let a = (angle + PI).rem_euclid(TAU) - PI;
    if a <= -PI { a + TAU } else { a }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_4;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn up_is_negative_z_and_the_horizontal_axes_swap() {
        // Independent truth: W is ENU. 1 m up is z_ned = −1; 1 m east (world x) is y_ned = 1;
        // 1 m north (world y) is x_ned = 1.
        assert_eq!(ned_from_world(&Vector3::z()), Vector3::new(0.0, 0.0, -1.0));
        assert_eq!(ned_from_world(&Vector3::x()), Vector3::new(0.0, 1.0, 0.0));
        assert_eq!(ned_from_world(&Vector3::y()), Vector3::new(1.0, 0.0, 0.0));
        let p = Vector3::new(1.5, -2.25, 3.0);
        assert_eq!(world_from_ned(&ned_from_world(&p)), p);
        assert_eq!(ned_from_world(&world_from_ned(&p)), p);
    }

    #[test]
    fn yaw_facing_east_is_a_quarter_turn_in_ned_and_both_ways_agree() {
        // Facing world x (east): NED yaw π/2. Facing world y (north): NED yaw 0. Facing west:
        // −π/2. Turning left (counter-clockwise, yaw_w +) is turning NED yaw −.
        assert!(close(ned_yaw_from_world(0.0), FRAC_PI_2));
        assert!(close(ned_yaw_from_world(FRAC_PI_2), 0.0));
        assert!(close(ned_yaw_from_world(PI), -FRAC_PI_2));
        assert!(ned_yaw_from_world(0.1) < ned_yaw_from_world(0.0));
        for k in -12..=12 {
            let yaw = f64::from(k) * FRAC_PI_4 / 1.5;
            let back = world_yaw_from_ned(ned_yaw_from_world(yaw));
            assert!(close(wrap_angle(back - yaw), 0.0), "{yaw} -> {back}");
        }
    }

    #[test]
    fn attitudes_map_the_body_axes_as_the_frames_say() {
        // A NED yaw of ψ: the FRD forward axis points at (cos ψ, sin ψ, 0) in NED.
        for yaw_ned in [0.0, 0.3, FRAC_PI_2, -2.0, PI] {
            let q_ned_frd = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_ned);
            let q_w_b = world_attitude_from_ned(&q_ned_frd);
            // Our body x is forward: it is the FRD forward axis, in world coordinates.
            let forward_w = q_w_b * Vector3::x();
            let forward_ned = Vector3::new(yaw_ned.cos(), yaw_ned.sin(), 0.0);
            assert!((forward_w - world_from_ned(&forward_ned)).norm() < 1e-12);
            // Our body z is up.
            assert!((q_w_b * Vector3::z() - Vector3::z()).norm() < 1e-12);
            // Its heading is the yaw mapping's.
            assert!(close(
                wrap_angle(q_w_b.euler_angles().2 - world_yaw_from_ned(yaw_ned)),
                0.0
            ));
            // And back.
            let again = ned_attitude_from_world(&q_w_b);
            assert!(again.angle_to(&q_ned_frd) < 1e-12);
        }
        // A roll to the right in FRD (positive roll, right wing down): our body y (left)
        // tilts up.
        let q_ned_frd = UnitQuaternion::from_euler_angles(0.2, 0.0, 0.0);
        let left_w = world_attitude_from_ned(&q_ned_frd) * Vector3::y();
        assert!(left_w.z > 0.19);
    }

    #[test]
    fn body_frd_velocity_turns_into_ned_with_the_attitude() {
        // Facing east (NED yaw π/2), 1 m/s forward is 1 m/s east: y_ned = 1.
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, FRAC_PI_2);
        let v = ned_from_frd(&q, &Vector3::x());
        assert!((v - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }
}
