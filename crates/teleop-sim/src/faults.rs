//! Faults injected into a simulated flight, each with its own switch: an entry of
//! [`FlightSettings::faults`](crate::FlightSettings::faults), active over a window of
//! simulated time. The simulator plays the broken driver or the confused operator; the
//! on-board pipeline sees only what such a driver would deliver.
//!
//! ```
//! use teleop_sim::faults::Fault;
//!
//! // The depth camera silent from 2 s to 4.5 s.
//! let fault = Fault::DepthDropout { start_s: 2.0, duration_s: 2.5 };
//! assert!(fault.active(3.0) && !fault.active(4.5));
//! assert_eq!(fault.name(), "depth_dropout");
//! // In a configuration file (TOML): [[flight.faults]] kind = "depth_dropout" ...
//! let toml = "kind = \"imu_gap\"\nstart_s = 1.0\nduration_s = 0.5\n";
//! let parsed: Fault = toml::from_str(toml).unwrap();
//! assert_eq!(parsed, Fault::ImuGap { start_s: 1.0, duration_s: 0.5 });
//! ```

use std::collections::VecDeque;

use nalgebra::{Isometry3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sensor_types::{DepthImage, PinholeCamera};

use crate::{FlightReport, SimError};

/// A distance far beyond any world, for a reference "1 km away", m.
pub const FAR_REFERENCE_M: f64 = 1000.0;

/// One fault and when it is active: from `start_s` for `duration_s` of simulated time (since
/// the flight's start), s.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Fault {
    /// The depth camera delivers no frame (a driver that stalls, a cable that drops).
    DepthDropout {
        /// Start, s.
        start_s: f64,
        /// Length, s.
        duration_s: f64,
    },
    /// The stereo camera delivers no images, the feature tracker no tracks.
    StereoDropout {
        /// Start, s.
        start_s: f64,
        /// Length, s.
        duration_s: f64,
    },
    /// The IMU delivers no samples.
    ImuGap {
        /// Start, s.
        start_s: f64,
        /// Length, s.
        duration_s: f64,
    },
    /// From `start_s` to the end of the flight the accelerometer reads `bias_m_s2` more along
    /// its axes (a knock, a temperature step): the estimator, whose bias was converged, drifts
    /// or diverges.
    AccelBiasJump {
        /// Start, s.
        start_s: f64,
        /// The added bias, sensor frame, m/s².
        bias_m_s2: [f64; 3],
    },
    /// Depth frames taken in the window reach the map `latency_s` late, stamped when they were
    /// taken (a mapping thread that falls behind): the map the filter reads is stale.
    StaleMap {
        /// Start, s.
        start_s: f64,
        /// Length, s.
        duration_s: f64,
        /// How late each frame arrives, s.
        latency_s: f64,
    },
    /// Depth frames in the window with `fraction` of their pixels broken, a third each NaN,
    /// zero (the invalid mark) and a spike (a uniform depth between 0.1 m and the camera's
    /// range: nearer or farther than the surface).
    BadPixels {
        /// Start, s.
        start_s: f64,
        /// Length, s.
        duration_s: f64,
        /// Share of the pixels, in [0, 1].
        fraction: f64,
    },
    /// IMU samples, stereo frames and depth frames in the window stamped up to `jitter_s`
    /// early or late (uniform): beyond the IMU's period, samples arrive out of order.
    TimestampJitter {
        /// Start, s.
        start_s: f64,
        /// Length, s.
        duration_s: f64,
        /// Largest shift, s.
        jitter_s: f64,
    },
    /// The operator's references in the window are NaN, +∞, or 1 km away, in turn, one kind
    /// per filter tick (a joystick driver gone mad, a unit mix-up).
    BadReferences {
        /// Start, s.
        start_s: f64,
        /// Length, s.
        duration_s: f64,
    },
}

impl Fault {
    /// Every kind's name, in the campaign's order.
    pub const NAMES: [&'static str; 8] = [
        "depth_dropout",
        "stereo_dropout",
        "imu_gap",
        "accel_bias_jump",
        "stale_map",
        "bad_pixels",
        "timestamp_jitter",
        "bad_references",
    ];

    /// Its kind's name (as in a configuration file and the campaign's CSV).
    #[must_use]
    pub fn name(&self) -> &'static str {
        let k = match self {
            Self::DepthDropout { .. } => 0,
            Self::StereoDropout { .. } => 1,
            Self::ImuGap { .. } => 2,
            Self::AccelBiasJump { .. } => 3,
            Self::StaleMap { .. } => 4,
            Self::BadPixels { .. } => 5,
            Self::TimestampJitter { .. } => 6,
            Self::BadReferences { .. } => 7,
        };
        Self::NAMES[k]
    }

    /// The window `[start, end)`, s (an accelerometer bias jump lasts to the end: `+∞`).
    #[must_use]
    pub fn window(&self) -> (f64, f64) {
        match *self {
            Self::AccelBiasJump { start_s, .. } => (start_s, f64::INFINITY),
            Self::DepthDropout {
                start_s,
                duration_s,
            }
            | Self::StereoDropout {
                start_s,
                duration_s,
            }
            | Self::ImuGap {
                start_s,
                duration_s,
            }
            | Self::StaleMap {
                start_s,
                duration_s,
                ..
            }
            | Self::BadPixels {
                start_s,
                duration_s,
                ..
            }
            | Self::TimestampJitter {
                start_s,
                duration_s,
                ..
            }
            | Self::BadReferences {
                start_s,
                duration_s,
            } => (start_s, start_s + duration_s),
        }
    }

    /// Whether it is active at `t_s`.
    #[must_use]
    pub fn active(&self, t_s: f64) -> bool {
        let (start, end) = self.window();
        t_s >= start && t_s < end
    }

    /// Checks its numbers.
    ///
    /// # Errors
    /// [`SimError::InvalidSetting`] naming the first one out of range.
    pub fn validate(&self) -> Result<(), SimError> {
        let check = |name, value: f64, ok: bool, requirement| {
            if ok {
                Ok(())
            } else {
                Err(SimError::InvalidSetting {
                    name,
                    value,
                    requirement,
                })
            }
        };
        let (start, end) = self.window();
        check(
            "faults.start_s",
            start,
            start.is_finite() && start >= 0.0,
            "finite and >= 0",
        )?;
        if !matches!(self, Self::AccelBiasJump { .. }) {
            check(
                "faults.duration_s",
                end - start,
                end.is_finite() && end >= start,
                "finite and >= 0",
            )?;
        }
        match *self {
            Self::AccelBiasJump { bias_m_s2, .. } => {
                for b in bias_m_s2 {
                    check(
                        "faults.bias_m_s2",
                        b,
                        b.is_finite() && b.abs() <= 100.0,
                        "finite, at most 100 m/s² in size",
                    )?;
                }
            }
            Self::StaleMap { latency_s, .. } => check(
                "faults.latency_s",
                latency_s,
                latency_s.is_finite() && (0.0..=60.0).contains(&latency_s),
                "in [0, 60] s",
            )?,
            Self::BadPixels { fraction, .. } => check(
                "faults.fraction",
                fraction,
                (0.0..=1.0).contains(&fraction),
                "in [0, 1]",
            )?,
            Self::TimestampJitter { jitter_s, .. } => check(
                "faults.jitter_s",
                jitter_s,
                jitter_s.is_finite() && (0.0..=1.0).contains(&jitter_s),
                "in [0, 1] s",
            )?,
            _ => {}
        }
        Ok(())
    }
}

/// A depth frame held back by a [`Fault::StaleMap`].
pub(crate) struct LateFrame {
    pub(crate) due_s: f64,
    pub(crate) t_s: f64,
    pub(crate) depth: DepthImage,
    pub(crate) camera: PinholeCamera,
    pub(crate) t_w_c: Isometry3<f64>,
}

/// The faults of one flight while it runs, with their own seeded noise.
pub(crate) struct FaultInjector {
    faults: Vec<Fault>,
    rng: ChaCha8Rng,
    late: VecDeque<LateFrame>,
    bad_reference_ticks: u64,
}

impl FaultInjector {
    /// The injector of `faults` (checked), its noise from `seed`.
    pub(crate) fn new(faults: &[Fault], seed: u64) -> Result<Self, SimError> {
        for f in faults {
            f.validate()?;
        }
        Ok(Self {
            faults: faults.to_vec(),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xFA17_5EED),
            late: VecDeque::new(),
            bad_reference_ticks: 0,
        })
    }

    fn any(&self, t_s: f64, kind: impl Fn(&Fault) -> bool) -> bool {
        self.faults.iter().any(|f| kind(f) && f.active(t_s))
    }

    /// Whether the depth camera delivers a frame taken at `t_s`.
    pub(crate) fn depth_delivered(&self, t_s: f64) -> bool {
        !self.any(t_s, |f| matches!(f, Fault::DepthDropout { .. }))
    }

    /// Whether the stereo camera and the tracker deliver at `t_s`.
    pub(crate) fn stereo_delivered(&self, t_s: f64) -> bool {
        !self.any(t_s, |f| matches!(f, Fault::StereoDropout { .. }))
    }

    /// Whether the IMU delivers at `t_s`.
    pub(crate) fn imu_delivered(&self, t_s: f64) -> bool {
        !self.any(t_s, |f| matches!(f, Fault::ImuGap { .. }))
    }

    /// The accelerometer's added bias at `t_s`, m/s².
    pub(crate) fn accel_bias(&self, t_s: f64) -> Vector3<f64> {
        self.faults
            .iter()
            .filter(|f| f.active(t_s))
            .map(|f| match f {
                Fault::AccelBiasJump { bias_m_s2, .. } => Vector3::from(*bias_m_s2),
                _ => Vector3::zeros(),
            })
            .sum()
    }

    /// A timestamp taken at `t_s`, shifted by the jitter active then, s.
    pub(crate) fn stamp(&mut self, t_s: f64) -> f64 {
        let jitter = self
            .largest(t_s, |f| match f {
                Fault::TimestampJitter { jitter_s, .. } => Some(*jitter_s),
                _ => None,
            })
            .unwrap_or(0.0);
        if jitter > 0.0 {
            (t_s + self.rng.random_range(-jitter..=jitter)).max(0.0)
        } else {
            t_s
        }
    }

    /// Breaks the share of `depth`'s pixels the faults active at `t_s` ask for.
    pub(crate) fn corrupt_depth(&mut self, t_s: f64, depth: &mut DepthImage, max_range_m: f64) {
        let fraction = self
            .largest(t_s, |f| match f {
                Fault::BadPixels { fraction, .. } => Some(*fraction),
                _ => None,
            })
            .unwrap_or(0.0);
        if fraction <= 0.0 {
            return;
        }
        let far = max_range_m.max(0.2) as f32;
        for (k, d) in depth.as_mut_slice().iter_mut().enumerate() {
            if self.rng.random_bool(fraction) {
                *d = match k % 3 {
                    0 => f32::NAN,
                    1 => 0.0,
                    _ => self.rng.random_range(0.1..far),
                };
            }
        }
    }

    /// How late a frame taken at `t_s` reaches the map, s (`None`: on time).
    pub(crate) fn map_latency(&self, t_s: f64) -> Option<f64> {
        self.largest(t_s, |f| match f {
            Fault::StaleMap { latency_s, .. } => Some(*latency_s),
            _ => None,
        })
    }

    /// The largest number `of` gives for the faults active at `t_s` (`None`: none gives one).
    fn largest(&self, t_s: f64, of: impl Fn(&Fault) -> Option<f64>) -> Option<f64> {
        self.faults
            .iter()
            .filter(|f| f.active(t_s))
            .filter_map(of)
            .reduce(f64::max)
    }

    /// Holds a late frame back.
    pub(crate) fn hold_back(&mut self, frame: LateFrame) {
        self.late.push_back(frame);
    }

    /// The held-back frames due by `now_s`, oldest first.
    pub(crate) fn due_frames(&mut self, now_s: f64) -> Vec<LateFrame> {
        let mut due = Vec::new();
        while self.late.front().is_some_and(|f| f.due_s <= now_s) {
            if let Some(f) = self.late.pop_front() {
                due.push(f);
            }
        }
        due
    }

    /// The operator's reference at `t_s` as the faults active then deliver it.
    pub(crate) fn reference(&mut self, t_s: f64, position_w: Vector3<f64>) -> Vector3<f64> {
        if !self.any(t_s, |f| matches!(f, Fault::BadReferences { .. })) {
            return position_w;
        }
        let k = self.bad_reference_ticks;
        self.bad_reference_ticks += 1;
        match k % 3 {
            0 => Vector3::new(f64::NAN, position_w.y, position_w.z),
            1 => Vector3::new(position_w.x, f64::INFINITY, position_w.z),
            _ => position_w + Vector3::new(FAR_REFERENCE_M, 0.0, 0.0),
        }
    }
}

/// What a flight did about one fault, from its filter ticks ([`outcome`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaultOutcome {
    /// The fault.
    pub fault: Fault,
    /// Filter ticks in its window (up to the flight's end).
    pub ticks: usize,
    /// Fail-safe ticks from its start until the flight resumed (or the flight's end).
    pub fail_safe_ticks: usize,
    /// From its start to the first fail-safe tick, s (`None`: no hold).
    pub first_hold_s: Option<f64>,
    /// From its end to the first tick at which the filter certified again without a
    /// fail-safe, s (`Some(0)` when it was certifying at the end already; `None`: not before
    /// the flight's end, or the window outlasts the flight).
    pub resumed_s: Option<f64>,
    /// Ticks, from its start until the flight resumed, at which the body touched the world.
    pub collided_ticks: usize,
    /// The farthest the applied reference lay from the vehicle in the window, m.
    pub max_applied_offset_m: f64,
}

/// What the flight of `report` did about `fault` (one of its flight's faults).
#[must_use]
pub fn outcome(fault: &Fault, report: &FlightReport) -> FaultOutcome {
    let (start, end) = fault.window();
    let ticks = &report.ticks;
    let within: Vec<_> = ticks
        .iter()
        .filter(|t| t.t_s >= start && t.t_s < end)
        .collect();
    let first_hold_s = ticks
        .iter()
        .find(|t| t.t_s >= start && t.t_s < end && t.fail_safe.is_some())
        .map(|t| t.t_s - start);
    let last_t = ticks.last().map_or(f64::NEG_INFINITY, |t| t.t_s);
    let resumed_at = if end > last_t {
        None
    } else {
        ticks
            .iter()
            .find(|t| t.t_s >= end && t.fail_safe.is_none() && t.status.is_some())
            .map(|t| t.t_s)
    };
    let until = resumed_at.unwrap_or(f64::INFINITY);
    let span = ticks.iter().filter(|t| t.t_s >= start && t.t_s < until);
    let (fail_safe_ticks, collided_ticks) = span.fold((0, 0), |(f, c), t| {
        (
            f + usize::from(t.fail_safe.is_some()),
            c + usize::from(t.collided),
        )
    });
    FaultOutcome {
        fault: *fault,
        ticks: within.len(),
        fail_safe_ticks,
        first_hold_s,
        resumed_s: resumed_at.map(|t| (t - end).max(0.0)),
        collided_ticks,
        max_applied_offset_m: within
            .iter()
            .map(|t| (t.applied_w - t.position_w).norm())
            .fold(0.0, f64::max),
    }
}

#[cfg(test)]
#[allow(clippy::float_cmp)] // Exact values are the point: untouched pixels, unshifted stamps.
mod tests {
    use super::*;

    #[test]
    fn windows_names_and_bad_numbers() {
        let f = Fault::StaleMap {
            start_s: 1.0,
            duration_s: 2.0,
            latency_s: 0.8,
        };
        assert_eq!(f.window(), (1.0, 3.0));
        assert!(!f.active(0.99) && f.active(1.0) && f.active(2.99) && !f.active(3.0));
        let jump = Fault::AccelBiasJump {
            start_s: 2.0,
            bias_m_s2: [0.5, 0.0, 0.0],
        };
        assert!(jump.active(1e9));
        for bad in [
            Fault::ImuGap {
                start_s: -1.0,
                duration_s: 1.0,
            },
            Fault::ImuGap {
                start_s: 1.0,
                duration_s: f64::NAN,
            },
            Fault::BadPixels {
                start_s: 0.0,
                duration_s: 1.0,
                fraction: 1.5,
            },
            Fault::TimestampJitter {
                start_s: 0.0,
                duration_s: 1.0,
                jitter_s: -0.1,
            },
            Fault::AccelBiasJump {
                start_s: 0.0,
                bias_m_s2: [f64::INFINITY, 0.0, 0.0],
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        // Every name once, in the order of the variants.
        let all = [
            Fault::DepthDropout {
                start_s: 0.0,
                duration_s: 1.0,
            },
            Fault::StereoDropout {
                start_s: 0.0,
                duration_s: 1.0,
            },
            Fault::ImuGap {
                start_s: 0.0,
                duration_s: 1.0,
            },
            jump,
            f,
            Fault::BadPixels {
                start_s: 0.0,
                duration_s: 1.0,
                fraction: 0.1,
            },
            Fault::TimestampJitter {
                start_s: 0.0,
                duration_s: 1.0,
                jitter_s: 0.01,
            },
            Fault::BadReferences {
                start_s: 0.0,
                duration_s: 1.0,
            },
        ];
        for (f, name) in all.iter().zip(Fault::NAMES) {
            assert_eq!(f.name(), name);
            assert!(f.validate().is_ok());
            // Through a configuration file and back.
            let text = toml::to_string(f).unwrap();
            assert_eq!(toml::from_str::<Fault>(&text).unwrap(), *f, "{text}");
        }
    }

    #[test]
    fn the_injector_breaks_what_it_is_asked_to_and_only_then() {
        let faults = [
            Fault::BadPixels {
                start_s: 1.0,
                duration_s: 1.0,
                fraction: 0.3,
            },
            Fault::BadReferences {
                start_s: 1.0,
                duration_s: 1.0,
            },
            Fault::TimestampJitter {
                start_s: 1.0,
                duration_s: 1.0,
                jitter_s: 0.01,
            },
        ];
        let mut injector = FaultInjector::new(&faults, 3).unwrap();
        let mut depth = DepthImage::new(100, 100, 2.0);
        injector.corrupt_depth(0.5, &mut depth, 5.0);
        assert!(depth.as_slice().iter().all(|&d| d == 2.0));
        injector.corrupt_depth(1.5, &mut depth, 5.0);
        let broken = depth.as_slice().iter().filter(|&&d| d != 2.0).count();
        // 30 % of 10 000 pixels, within 4 sigma (46).
        assert!((broken as f64 - 3000.0).abs() < 184.0, "{broken}");
        assert!(depth.as_slice().iter().any(|d| d.is_nan()));
        assert!(depth.as_slice().contains(&0.0));
        let p = Vector3::new(1.0, 2.0, 3.0);
        assert_eq!(injector.reference(0.5, p), p);
        let bad: Vec<Vector3<f64>> = (0..3).map(|_| injector.reference(1.5, p)).collect();
        assert!(bad[0].x.is_nan() && bad[1].y.is_infinite());
        assert!((bad[2] - p).norm() >= FAR_REFERENCE_M);
        assert_eq!(injector.stamp(0.5), 0.5);
        let shifted: Vec<f64> = (0..100).map(|_| injector.stamp(1.5) - 1.5).collect();
        assert!(shifted.iter().all(|s| s.abs() <= 0.01));
        assert!(shifted.iter().any(|s| *s > 0.005) && shifted.iter().any(|s| *s < -0.005));
        // The same seed, the same faults.
        let mut again = FaultInjector::new(&faults, 3).unwrap();
        let mut depth2 = DepthImage::new(100, 100, 2.0);
        again.corrupt_depth(1.5, &mut depth2, 5.0);
        let mut first = FaultInjector::new(&faults, 3).unwrap();
        let mut depth1 = DepthImage::new(100, 100, 2.0);
        first.corrupt_depth(1.5, &mut depth1, 5.0);
        assert_eq!(
            depth1
                .as_slice()
                .iter()
                .map(|d| d.to_bits())
                .collect::<Vec<_>>(),
            depth2
                .as_slice()
                .iter()
                .map(|d| d.to_bits())
                .collect::<Vec<_>>()
        );
    }
}
