//! `OBSTACLE_DISTANCE` from the barrier: 72 sectors of 5° around the vehicle, in the
//! horizontal plane at its height, each the distance to the barrier's unsafe set (occupied
//! *or unknown* space, as the filter sees it), so PX4's Collision Prevention can use our map.

use nalgebra::Vector3;
use teleop_safety::cbf_filter::Barrier;

use crate::BridgeError;
use crate::frames::world_from_ned;

/// Sectors of `OBSTACLE_DISTANCE`.
pub const SECTORS: usize = 72;
/// Width of one sector, degrees (clockwise from north, sector 0 centred on north).
pub const SECTOR_DEG: f64 = 360.0 / SECTORS as f64;

/// Settings of the obstacle distances. `Default`: 10 Hz, 0.2-5 m (the map's range), rays
/// marched in steps of at least 0.05 m (the map's resolution).
#[derive(Clone, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct ObstacleSettings {
    /// Messages a second, Hz.
    pub rate_hz: f64,
    /// The smallest distance reported, m (`min_distance`).
    pub min_distance_m: f64,
    /// The largest distance looked at, m (`max_distance`; a clear sector reads this + 1 cm).
    pub max_distance_m: f64,
    /// The smallest step of a ray, m (steps are `max(h, this)`: `h` is a distance bound).
    pub min_step_m: f64,
}

impl Default for ObstacleSettings {
    fn default() -> Self {
        Self {
            rate_hz: 10.0,
            min_distance_m: 0.2,
            max_distance_m: 5.0,
            min_step_m: 0.05,
        }
    }
}

impl ObstacleSettings {
    /// Checks the ranges documented on the fields.
    ///
    /// # Errors
    /// [`BridgeError::InvalidSetting`] naming the first field out of range.
    pub fn validate(&self) -> Result<(), BridgeError> {
        for (name, value) in [
            ("obstacle.rate_hz", self.rate_hz),
            ("obstacle.max_distance_m", self.max_distance_m),
            ("obstacle.min_step_m", self.min_step_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(BridgeError::InvalidSetting {
                    name,
                    value,
                    requirement: "finite and > 0",
                });
            }
        }
        if !(self.min_distance_m >= 0.0 && self.min_distance_m < self.max_distance_m)
            || self.max_distance_m > 655.0
        {
            return Err(BridgeError::InvalidSetting {
                name: "obstacle.min_distance_m",
                value: self.min_distance_m,
                requirement: "in [0, max_distance_m), max_distance_m at most 655 m",
            });
        }
        Ok(())
    }

    /// `min_distance` in cm.
    #[must_use]
    pub fn min_distance_cm(&self) -> u16 {
        to_cm(self.min_distance_m)
    }

    /// `max_distance` in cm.
    #[must_use]
    pub fn max_distance_cm(&self) -> u16 {
        to_cm(self.max_distance_m)
    }
}

fn to_cm(m: f64) -> u16 {
    (m * 100.0).round().clamp(0.0, f64::from(u16::MAX - 1)) as u16
}

/// The distance in cm along each of the 72 sectors (sector `k` points at the NED bearing
/// `k · 5°`, clockwise from north) from `position_w` to the first point where the barrier is
/// not positive; `max_distance + 1` where none is within `max_distance_m`; `min_distance`
/// for one closer than `min_distance_m`.
#[must_use]
pub fn sector_distances_cm(
    barrier: &dyn Barrier<3>,
    position_w: &Vector3<f64>,
    settings: &ObstacleSettings,
) -> [u16; SECTORS] {
    let mut out = [settings.max_distance_cm().saturating_add(1); SECTORS];
    for (k, slot) in out.iter_mut().enumerate() {
        let bearing = (k as f64 * SECTOR_DEG).to_radians();
        let dir_w = world_from_ned(&Vector3::new(bearing.cos(), bearing.sin(), 0.0));
        let mut t = 0.0;
        while t <= settings.max_distance_m {
            let h = barrier.value(&(position_w + dir_w * t));
            if h <= 0.0 || h.is_nan() {
                *slot = to_cm(t.max(settings.min_distance_m));
                break;
            }
            t += h.max(settings.min_step_m);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wall_to_the_east_is_seen_in_the_east_sectors_only() {
        // World x is east. A wall at x = 2 (h = 2 − x, a true distance).
        let wall = |p: &Vector3<f64>| (2.0 - p.x, Vector3::new(-1.0, 0.0, 0.0));
        let s = ObstacleSettings::default();
        let d = sector_distances_cm(&wall, &Vector3::new(0.0, 0.0, 1.0), &s);
        // East is the NED bearing 90°: sector 18.
        assert!((i32::from(d[18]) - 200).abs() <= 5, "{}", d[18]);
        // 45° off east (sectors 9 and 27): 2 / cos 45° = 2.83 m.
        assert!((i32::from(d[9]) - 283).abs() <= 5, "{}", d[9]);
        assert!((i32::from(d[27]) - 283).abs() <= 5, "{}", d[27]);
        // North, west and south see nothing within 5 m.
        for k in [0, 36, 54] {
            assert_eq!(d[k], 501, "sector {k}");
        }
    }

    #[test]
    fn inside_the_unsafe_set_every_sector_reads_the_minimum() {
        let unknown = |_: &Vector3<f64>| (-0.5, Vector3::zeros());
        let s = ObstacleSettings::default();
        let d = sector_distances_cm(&unknown, &Vector3::zeros(), &s);
        assert!(d.iter().all(|&c| c == 20));
    }
}
