//! Map settings: resolution, log-odds sensor model, depth range and noise.

use crate::MapError;

/// Settings of an [`OccupancyMap`](crate::OccupancyMap): resolution, the log-odds update of
/// the sensor model, the valid depth range and the depth noise that widens the occupied band.
///
/// The per-voxel sensor model: a voxel whose centre is at depth `z` (along the optical axis)
/// and projects onto a pixel of valid measured depth `d` gets
/// - `log_odds_miss` if `z < d - band(d)` (observed free),
/// - `log_odds_hit` if `d - band(d) <= z <= d + band(d)` (the occupied band),
/// - nothing if `z > d + band(d)` (behind the surface), or if the pixel is invalid,
///
/// and, with `carve_beyond_max_range`, a pixel whose depth is finite but beyond `max_range_m`
/// gives `log_odds_miss` to voxels with `z < max_range_m` and nothing beyond,
///
/// with `band(d) = max(occupied_band_min_m, occupied_band_sigmas * noise_sigma_at_1m_m * d^2)`,
/// and the result clamped to `[log_odds_min, log_odds_max]`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct MapSettings {
    /// Edge of a finest-level voxel, metres.
    pub resolution_m: f64,
    /// Log-odds added to a voxel in the occupied band (> 0).
    pub log_odds_hit: f32,
    /// Log-odds added to a voxel observed free (< 0).
    pub log_odds_miss: f32,
    /// Lower clamp of a voxel's log-odds (< 0).
    pub log_odds_min: f32,
    /// Upper clamp of a voxel's log-odds (> 0).
    pub log_odds_max: f32,
    /// Depths below this are invalid, and voxels nearer than this to the camera plane are not
    /// updated, metres.
    pub min_range_m: f64,
    /// Depths above this are not integrated as surfaces, metres (see
    /// `carve_beyond_max_range` for what they say about free space).
    pub max_range_m: f64,
    /// Whether a finite depth beyond `max_range_m` marks the ray free up to `max_range_m`
    /// (the surface is too far to be placed, but nothing is nearer). Without it such pixels
    /// carry no information, and a camera looking down a long aisle maps no free space.
    pub carve_beyond_max_range: bool,
    /// Depth noise standard deviation at 1 m, metres; `sigma(d) = noise_sigma_at_1m_m * d^2`.
    pub noise_sigma_at_1m_m: f64,
    /// Half-width of the occupied band in standard deviations of the depth noise.
    pub occupied_band_sigmas: f64,
    /// Smallest half-width of the occupied band, metres.
    pub occupied_band_min_m: f64,
    /// Integrate blocks in parallel on the rayon pool.
    pub parallel: bool,
}

impl Default for MapSettings {
    fn default() -> Self {
        Self {
            resolution_m: 0.05,
            // OctoMap's defaults: P(hit) = 0.7, P(miss) = 0.4, clamped to [0.12, 0.97].
            log_odds_hit: 0.85,
            log_odds_miss: -0.4,
            log_odds_min: -2.0,
            log_odds_max: 3.5,
            min_range_m: 0.1,
            max_range_m: 5.0,
            carve_beyond_max_range: true,
            // RealSense D455-like active stereo (0.08 px subpixel error, 386 px, 9.5 cm).
            noise_sigma_at_1m_m: 0.08 / (386.0 * 0.095),
            occupied_band_sigmas: 3.0,
            occupied_band_min_m: 0.05,
            parallel: true,
        }
    }
}

impl MapSettings {
    /// Checks every field; the map constructors call it.
    pub fn validate(&self) -> Result<(), MapError> {
        fn check(
            name: &'static str,
            value: f64,
            ok: bool,
            reason: &'static str,
        ) -> Result<(), MapError> {
            if ok {
                Ok(())
            } else {
                Err(MapError::InvalidSetting {
                    name,
                    value,
                    reason,
                })
            }
        }
        let r = self.resolution_m;
        check(
            "resolution_m",
            r,
            r.is_finite() && (1e-4..=100.0).contains(&r),
            "must be in [1e-4, 100] metres",
        )?;
        let hit = f64::from(self.log_odds_hit);
        check(
            "log_odds_hit",
            hit,
            hit.is_finite() && hit > 0.0,
            "must be finite and > 0",
        )?;
        let miss = f64::from(self.log_odds_miss);
        check(
            "log_odds_miss",
            miss,
            miss.is_finite() && miss < 0.0,
            "must be finite and < 0",
        )?;
        let lo = f64::from(self.log_odds_min);
        check(
            "log_odds_min",
            lo,
            lo.is_finite() && lo < 0.0,
            "must be finite and < 0",
        )?;
        let hi = f64::from(self.log_odds_max);
        check(
            "log_odds_max",
            hi,
            hi.is_finite() && hi > 0.0,
            "must be finite and > 0",
        )?;
        check(
            "min_range_m",
            self.min_range_m,
            self.min_range_m.is_finite() && self.min_range_m >= 0.0,
            "must be finite and >= 0",
        )?;
        check(
            "max_range_m",
            self.max_range_m,
            self.max_range_m.is_finite()
                && self.max_range_m > self.min_range_m
                && self.max_range_m <= 1e4,
            "must be finite, > min_range_m and <= 1e4",
        )?;
        check(
            "noise_sigma_at_1m_m",
            self.noise_sigma_at_1m_m,
            self.noise_sigma_at_1m_m.is_finite() && self.noise_sigma_at_1m_m >= 0.0,
            "must be finite and >= 0",
        )?;
        check(
            "occupied_band_sigmas",
            self.occupied_band_sigmas,
            self.occupied_band_sigmas.is_finite() && self.occupied_band_sigmas >= 0.0,
            "must be finite and >= 0",
        )?;
        check(
            "occupied_band_min_m",
            self.occupied_band_min_m,
            self.occupied_band_min_m.is_finite() && self.occupied_band_min_m > 0.0,
            "must be finite and > 0",
        )?;
        // The frustum culling relies on `d - band(d)` growing with `d` over the depth range.
        let slope = 2.0 * self.occupied_band_sigmas * self.noise_sigma_at_1m_m * self.max_range_m;
        check(
            "noise_sigma_at_1m_m",
            self.noise_sigma_at_1m_m,
            slope < 0.9,
            "the occupied band must grow slower than the depth up to max_range_m \
             (2 * occupied_band_sigmas * noise_sigma_at_1m_m * max_range_m < 0.9)",
        )
    }

    /// Half-width of the occupied band at measured depth `depth_m`, metres.
    #[must_use]
    pub fn occupied_band_m(&self, depth_m: f64) -> f64 {
        (self.occupied_band_sigmas * self.noise_sigma_at_1m_m * depth_m * depth_m)
            .max(self.occupied_band_min_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_bad_values_are_named() {
        assert!(MapSettings::default().validate().is_ok());
        let bad = [
            MapSettings {
                resolution_m: 0.0,
                ..Default::default()
            },
            MapSettings {
                resolution_m: f64::NAN,
                ..Default::default()
            },
            MapSettings {
                log_odds_hit: -1.0,
                ..Default::default()
            },
            MapSettings {
                log_odds_miss: 0.0,
                ..Default::default()
            },
            MapSettings {
                log_odds_min: 1.0,
                ..Default::default()
            },
            MapSettings {
                log_odds_max: 0.0,
                ..Default::default()
            },
            MapSettings {
                max_range_m: 0.05,
                ..Default::default()
            },
            MapSettings {
                occupied_band_min_m: 0.0,
                ..Default::default()
            },
            MapSettings {
                noise_sigma_at_1m_m: 1.0,
                ..Default::default()
            },
        ];
        let names = [
            "resolution_m",
            "resolution_m",
            "log_odds_hit",
            "log_odds_miss",
            "log_odds_min",
            "log_odds_max",
            "max_range_m",
            "occupied_band_min_m",
            "noise_sigma_at_1m_m",
        ];
        for (s, want) in bad.iter().zip(names) {
            match s.validate() {
                Err(MapError::InvalidSetting { name, .. }) => assert_eq!(name, want),
                other => panic!("{want}: expected an invalid setting, got {other:?}"),
            }
        }
    }

    #[test]
    fn the_band_grows_with_depth_noise() {
        let s = MapSettings::default();
        assert!((s.occupied_band_m(0.5) - 0.05).abs() < 1e-12);
        let far = s.occupied_band_m(5.0);
        assert!((far - 3.0 * s.noise_sigma_at_1m_m * 25.0).abs() < 1e-12 && far > 0.05);
    }
}
