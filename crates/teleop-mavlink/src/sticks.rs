//! A ground station's sticks (`MANUAL_CONTROL`) turned into a position reference: the carrot of
//! the keyboard operator (`teleop_sim::KeyboardCarrot`), driven by stick deflections instead
//! of keys.

use nalgebra::Vector3;
use teleop_safety::PositionReference;

use crate::BridgeError;
use crate::frames::wrap_angle;

/// The sticks of one `MANUAL_CONTROL` message, each in [−1, 1] (MAVLink's −1000…1000 divided
/// by 1000; an axis marked invalid (`INT16_MAX`) reads 0).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Sticks {
    /// Forward (+) and back (−): MAVLink's `x` (pitch).
    pub forward: f64,
    /// Right (+) and left (−): MAVLink's `y` (roll).
    pub right: f64,
    /// Up (+) and down (−): MAVLink's `z` (thrust) about [`StickSettings::throttle_centre`].
    pub up: f64,
    /// Clockwise seen from above (+): MAVLink's `r` (yaw).
    pub yaw_clockwise: f64,
}

impl Sticks {
    /// The sticks of a `MANUAL_CONTROL` message's axes (`x`, `y`, `z`, `r`), with the throttle
    /// `z` centred at `throttle_centre` (500 for ground stations that send 0…1000, 0 for
    /// −1000…1000; full deflection is `1000 − throttle_centre` either way). Values beyond full
    /// deflection are clamped; `INT16_MAX` (invalid) reads centred.
    #[must_use]
    pub fn from_axes(x: i16, y: i16, z: i16, r: i16, throttle_centre: i16) -> Self {
        let axis = |v: i16| {
            if v == i16::MAX {
                0.0
            } else {
                (f64::from(v) / 1000.0).clamp(-1.0, 1.0)
            }
        };
        // Symmetric about the centre: 500 reads 0…1000 as full down…full up.
        let up = if z == i16::MAX {
            0.0
        } else {
            let c = f64::from(throttle_centre.clamp(-999, 999));
            ((f64::from(z) - c) / (1000.0 - c)).clamp(-1.0, 1.0)
        };
        Self {
            forward: axis(x),
            right: axis(y),
            up,
            yaw_clockwise: axis(r),
        }
    }
}

/// Settings of the stick carrot. `Default`: the keyboard operator's (`teleop_sim::
/// KeyboardSettings::default()`): 0.5 m/s horizontally and 0.3 m/s vertically at full
/// deflection, 45 °/s of yaw, a 1 m leash; a 5 % dead band, throttle centred at 500 (QGC).
#[derive(Clone, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct StickSettings {
    /// Horizontal speed of the carrot at full deflection, m/s (diagonals too: the planar
    /// deflection is clipped to the unit disc).
    pub speed_m_s: f64,
    /// Vertical speed at full deflection, m/s.
    pub climb_rate_m_s: f64,
    /// Yaw rate at full deflection, rad/s.
    pub yaw_rate_rad_s: f64,
    /// Deflections below this fraction of full read as centred (0…1).
    pub dead_band: f64,
    /// The throttle axis `z` reads centred at this value (500: a ground station sending
    /// 0…1000; 0: one sending −1000…1000).
    pub throttle_centre: i16,
    /// The carrot is kept at most this far from the vehicle, m.
    pub max_lead_m: f64,
}

impl Default for StickSettings {
    fn default() -> Self {
        Self {
            speed_m_s: 0.5,
            climb_rate_m_s: 0.3,
            yaw_rate_rad_s: std::f64::consts::FRAC_PI_4,
            dead_band: 0.05,
            throttle_centre: 500,
            max_lead_m: 1.0,
        }
    }
}

impl StickSettings {
    /// Checks the ranges documented on the fields.
    ///
    /// # Errors
    /// [`BridgeError::InvalidSetting`] naming the first field out of range.
    pub fn validate(&self) -> Result<(), BridgeError> {
        for (name, value) in [
            ("sticks.speed_m_s", self.speed_m_s),
            ("sticks.climb_rate_m_s", self.climb_rate_m_s),
            ("sticks.yaw_rate_rad_s", self.yaw_rate_rad_s),
            ("sticks.max_lead_m", self.max_lead_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(BridgeError::InvalidSetting {
                    name,
                    value,
                    requirement: "finite and > 0",
                });
            }
        }
        if !(0.0..1.0).contains(&self.dead_band) {
            return Err(BridgeError::InvalidSetting {
                name: "sticks.dead_band",
                value: self.dead_band,
                requirement: "in [0, 1)",
            });
        }
        if !(-999..=999).contains(&self.throttle_centre) {
            return Err(BridgeError::InvalidSetting {
                name: "sticks.throttle_centre",
                value: f64::from(self.throttle_centre),
                requirement: "in [-999, 999]",
            });
        }
        Ok(())
    }
}

/// The carrot the sticks move: a reference point and heading that move at the deflected
/// speeds in the heading's frame (forward along the heading, right across it, up along world
/// z; the heading turns with the yaw stick), kept within `max_lead_m` of the vehicle. The
/// sticks hold from the message that set them until the next one.
#[derive(Clone, Debug)]
pub struct StickCarrot {
    settings: StickSettings,
    position_w: Vector3<f64>,
    yaw_rad: f64,
    sticks: Sticks,
    t_s: f64,
}

impl StickCarrot {
    /// A carrot at `start`, sticks centred.
    #[must_use]
    pub fn new(settings: StickSettings, start: PositionReference) -> Self {
        Self {
            settings,
            position_w: start.position_w,
            yaw_rad: start.yaw_rad,
            sticks: Sticks::default(),
            t_s: f64::NAN,
        }
    }

    /// Puts the carrot on `reference` (the vehicle, when the operator comes back after a
    /// hold), sticks centred.
    pub fn reset(&mut self, reference: PositionReference) {
        self.position_w = reference.position_w;
        self.yaw_rad = reference.yaw_rad;
        self.sticks = Sticks::default();
        self.t_s = f64::NAN;
    }

    /// New sticks at `t_s` (the carrot first moves with the old ones up to `t_s`).
    pub fn set_sticks(&mut self, t_s: f64, sticks: Sticks) {
        self.advance(t_s);
        let band = |v: f64| {
            if v.abs() <= self.settings.dead_band {
                0.0
            } else {
                v
            }
        };
        self.sticks = Sticks {
            forward: band(sticks.forward),
            right: band(sticks.right),
            up: band(sticks.up),
            yaw_clockwise: band(sticks.yaw_clockwise),
        };
    }

    /// The reference at `t_s` for a vehicle at `vehicle_w`.
    pub fn reference(&mut self, t_s: f64, vehicle_w: &Vector3<f64>) -> PositionReference {
        self.advance(t_s);
        let lead = self.position_w - vehicle_w;
        let max_lead = self.settings.max_lead_m;
        if lead.norm() > max_lead {
            self.position_w = vehicle_w + lead * (max_lead / lead.norm());
        }
        PositionReference::new(self.position_w, self.yaw_rad)
    }

    fn advance(&mut self, t_s: f64) {
        if self.t_s.is_nan() {
            self.t_s = t_s;
        }
        let dt = t_s - self.t_s;
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        let s = &self.sticks;
        let (mut fwd, mut right) = (s.forward, s.right);
        let planar = fwd.hypot(right);
        if planar > 1.0 {
            fwd /= planar;
            right /= planar;
        }
        // Integrated at the mid heading of the step (exact for straight motion; the turn
        // within one tick is small).
        let omega = -s.yaw_clockwise * self.settings.yaw_rate_rad_s;
        let mid = self.yaw_rad + omega * dt / 2.0;
        let (c, sn) = (mid.cos(), mid.sin());
        let v = self.settings.speed_m_s;
        let step = Vector3::new(
            v * (fwd * c + right * sn),
            v * (fwd * sn - right * c),
            s.up * self.settings.climb_rate_m_s,
        ) * dt;
        self.position_w += step;
        self.yaw_rad = wrap_angle(self.yaw_rad + omega * dt);
        self.t_s = t_s;
    }
}

#[cfg(test)]
#[allow(clippy::float_cmp)] // exact by construction: n / 1000 for the n the tests pick
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

    fn carrot(yaw: f64) -> StickCarrot {
        StickCarrot::new(
            StickSettings {
                max_lead_m: 100.0,
                ..StickSettings::default()
            },
            PositionReference::new(Vector3::new(1.0, 2.0, 3.0), yaw),
        )
    }

    #[test]
    fn axes_scale_and_invalid_axes_read_centred() {
        let s = Sticks::from_axes(1000, -500, 1000, i16::MAX, 500);
        assert_eq!(
            s,
            Sticks {
                forward: 1.0,
                right: -0.5,
                up: 1.0,
                yaw_clockwise: 0.0
            }
        );
        assert_eq!(Sticks::from_axes(0, 0, 500, 0, 500), Sticks::default());
        assert_eq!(Sticks::from_axes(0, 0, 0, 0, 500).up, -1.0);
        assert_eq!(Sticks::from_axes(0, 0, -1000, 0, 0).up, -1.0);
        assert_eq!(
            Sticks::from_axes(i16::MIN, 0, i16::MAX, 0, 500).forward,
            -1.0
        );
    }

    #[test]
    fn forward_moves_along_the_heading_and_right_across_it() {
        // Heading π/2 (world y): forward is +y, right is +x.
        let start = Vector3::new(1.0, 2.0, 3.0);
        let mut c = carrot(FRAC_PI_2);
        c.set_sticks(
            0.0,
            Sticks {
                forward: 1.0,
                ..Sticks::default()
            },
        );
        let r = c.reference(2.0, &start);
        assert!((r.position_w - (start + Vector3::new(0.0, 1.0, 0.0))).norm() < 1e-9);
        c.set_sticks(
            2.0,
            Sticks {
                right: 1.0,
                up: -1.0,
                ..Sticks::default()
            },
        );
        let r = c.reference(3.0, &start);
        assert!((r.position_w - (start + Vector3::new(0.5, 1.0, -0.3))).norm() < 1e-9);
        // Diagonals move at the full speed, not √2 times it.
        c.set_sticks(
            3.0,
            Sticks {
                forward: 1.0,
                right: 1.0,
                ..Sticks::default()
            },
        );
        let before = c.reference(3.0, &start).position_w;
        let after = c.reference(4.0, &start).position_w;
        assert!(((after - before).norm() - 0.5).abs() < 1e-9);
    }

    #[test]
    fn the_yaw_stick_turns_clockwise_for_positive_r_and_the_dead_band_holds() {
        let mut c = carrot(0.0);
        c.set_sticks(
            0.0,
            Sticks {
                yaw_clockwise: 1.0,
                ..Sticks::default()
            },
        );
        let r = c.reference(1.0, &Vector3::zeros());
        assert!(
            (r.yaw_rad + FRAC_PI_4).abs() < 1e-12,
            "clockwise is yaw_w −: {}",
            r.yaw_rad
        );
        c.set_sticks(
            1.0,
            Sticks {
                forward: 0.04,
                yaw_clockwise: -0.049,
                ..Sticks::default()
            },
        );
        let before = c.reference(1.0, &Vector3::zeros());
        let after = c.reference(5.0, &Vector3::zeros());
        assert_eq!(before, after);
    }

    #[test]
    fn the_leash_keeps_the_carrot_near_the_vehicle() {
        let mut c = StickCarrot::new(
            StickSettings::default(),
            PositionReference::new(Vector3::zeros(), 0.0),
        );
        c.set_sticks(
            0.0,
            Sticks {
                forward: 1.0,
                ..Sticks::default()
            },
        );
        let r = c.reference(10.0, &Vector3::zeros());
        assert!((r.position_w - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-9);
    }
}
