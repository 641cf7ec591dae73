//! Operators: where the position references come from.

use std::path::Path;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::SimError;

/// A position and heading reference, in the world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reference {
    /// Reference position, m.
    pub position_w: Vector3<f64>,
    /// Reference heading (yaw about world z), rad.
    pub yaw_rad: f64,
}

/// A source of references, asked once per filter tick.
pub trait Operator {
    /// The reference at time `t_s` (seconds since the start), given the vehicle's position.
    fn reference(&mut self, t_s: f64, position_w: &Vector3<f64>) -> Reference;
}

/// The paper's scripted operator: straight lines through the given waypoints at a constant
/// speed, regardless of what lies in between (obstacles, unmapped space). The heading points
/// along the current leg.
///
/// ```
/// use nalgebra::Vector3;
/// use teleop_sim::{Operator, ScriptedOperator};
///
/// let mut op = ScriptedOperator::new(vec![Vector3::zeros(), Vector3::new(4.0, 0.0, 0.0)], 2.0);
/// let r = op.reference(1.0, &Vector3::zeros());
/// assert!((r.position_w - Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-12);
/// assert_eq!(op.reference(10.0, &Vector3::zeros()).position_w, Vector3::new(4.0, 0.0, 0.0));
/// ```
#[derive(Clone, Debug)]
pub struct ScriptedOperator {
    waypoints: Vec<Vector3<f64>>,
    speed_m_s: f64,
    lead_m: Option<f64>,
    progress_m: f64,
    patience_s: Option<f64>,
    /// Script time starts here (a new path starts its clock anew).
    t_start_s: f64,
    /// Progress and time of the last advance, for the patience.
    advanced: (f64, f64),
}

impl ScriptedOperator {
    /// Lines through `waypoints` at `speed_m_s` (non-positive or non-finite speeds stop at the
    /// first waypoint; no waypoint means the origin).
    pub fn new(waypoints: Vec<Vector3<f64>>, speed_m_s: f64) -> Self {
        let waypoints = if waypoints.is_empty() {
            vec![Vector3::zeros()]
        } else {
            waypoints
        };
        let speed_m_s = if speed_m_s.is_finite() {
            speed_m_s.max(0.0)
        } else {
            0.0
        };
        Self {
            waypoints,
            speed_m_s,
            lead_m: None,
            progress_m: 0.0,
            patience_s: None,
            t_start_s: 0.0,
            advanced: (0.0, 0.0),
        }
    }

    /// Keeps the reference at most `lead_m` along the path ahead of the vehicle's progress
    /// (its nearest point on the path, which never goes back), as a person holding the stick
    /// towards the goal does; the reference still moves at most at the script's speed.
    /// Non-finite or negative leads are ignored.
    #[must_use]
    pub fn with_lead(mut self, lead_m: f64) -> Self {
        self.lead_m = (lead_m.is_finite() && lead_m >= 0.0).then_some(lead_m);
        self
    }

    /// With a lead: when the vehicle has not advanced 0.1 m along the path for `patience_s`
    /// (the filter keeps it out of an obstacle or unknown space), the operator gives up the
    /// current leg and flies from where the vehicle is straight to the waypoint after the
    /// leg's end, as a person steering around would. Non-finite or non-positive values are
    /// ignored.
    #[must_use]
    pub fn with_patience(mut self, patience_s: f64) -> Self {
        self.patience_s = (patience_s.is_finite() && patience_s > 0.0).then_some(patience_s);
        self
    }

    /// The waypoints of the current path (changed by the patience).
    #[must_use]
    pub fn waypoints(&self) -> &[Vector3<f64>] {
        &self.waypoints
    }

    /// The index of the leg that contains `along`.
    fn leg_of(&self, along: f64) -> usize {
        let mut start = 0.0;
        for (k, leg) in self.waypoints.windows(2).enumerate() {
            let length = (leg[1] - leg[0]).norm();
            if along < start + length {
                return k;
            }
            start += length;
        }
        self.waypoints.len().saturating_sub(2)
    }

    /// Total length of the script, m.
    pub fn length_m(&self) -> f64 {
        self.waypoints
            .windows(2)
            .map(|w| (w[1] - w[0]).norm())
            .sum()
    }

    /// The point `along` metres down the path, and the heading of its leg.
    fn point_at(&self, mut along: f64) -> Reference {
        let mut yaw_rad = 0.0;
        for leg in self.waypoints.windows(2) {
            let delta = leg[1] - leg[0];
            let length = delta.norm();
            if length > 0.0 {
                yaw_rad = delta.y.atan2(delta.x);
            }
            if along <= length && length > 0.0 {
                return Reference {
                    position_w: leg[0] + delta * (along.max(0.0) / length),
                    yaw_rad,
                };
            }
            along -= length;
        }
        Reference {
            position_w: self.waypoints[self.waypoints.len() - 1],
            yaw_rad,
        }
    }

    /// The arc length of the path point nearest to `x` within `[lo, hi]` (legs clipped).
    fn nearest_along(&self, x: &Vector3<f64>, lo: f64, hi: f64) -> f64 {
        let (mut best, mut best_d) = (lo, f64::INFINITY);
        let mut start = 0.0;
        for leg in self.waypoints.windows(2) {
            let delta = leg[1] - leg[0];
            let length = delta.norm();
            if length > 0.0 && start + length >= lo && start <= hi {
                let t = ((x - leg[0]).dot(&delta) / (length * length)).clamp(0.0, 1.0);
                let along = (start + t * length).clamp(lo, hi);
                let d = (self.point_at(along).position_w - x).norm();
                if d < best_d {
                    (best, best_d) = (along, d);
                }
            }
            start += length;
        }
        best
    }
}

impl Operator for ScriptedOperator {
    fn reference(&mut self, t_s: f64, position_w: &Vector3<f64>) -> Reference {
        let along = (self.speed_m_s * (t_s - self.t_start_s).max(0.0)).max(0.0);
        match self.lead_m {
            None => self.point_at(along),
            Some(lead) => {
                let reach = self.progress_m + lead;
                let nearest = self.nearest_along(position_w, self.progress_m, reach);
                self.progress_m = self.progress_m.max(nearest).min(along);
                if self.progress_m > self.advanced.0 + 0.1 {
                    self.advanced = (self.progress_m, t_s);
                }
                let stalled = self.patience_s.is_some_and(|p| t_s - self.advanced.1 > p);
                let end = self.length_m();
                if stalled && self.progress_m + lead < end {
                    // Give up this leg: from here straight to the waypoint after its end.
                    let leg = self.leg_of(self.progress_m);
                    let mut next: Vec<Vector3<f64>> = vec![*position_w];
                    next.extend(self.waypoints.iter().skip(leg + 2));
                    if next.len() < 2 {
                        next.push(*position_w);
                    }
                    self.waypoints = next;
                    self.progress_m = 0.0;
                    self.t_start_s = t_s;
                    self.advanced = (0.0, t_s);
                    return self.reference(t_s, position_w);
                }
                self.point_at(along.min(self.progress_m + lead))
            }
        }
    }
}

/// A seeded adversarial operator: every `hold_s` seconds it jumps its reference to a random
/// point within `reach_m` of the vehicle (so often into obstacles or unknown space).
#[derive(Clone, Debug)]
pub struct RandomOperator {
    rng: ChaCha8Rng,
    reach_m: f64,
    hold_s: f64,
    next_change_s: f64,
    current: Reference,
}

impl RandomOperator {
    /// An operator with its own seeded generator.
    pub fn new(seed: u64, reach_m: f64, hold_s: f64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            reach_m: if reach_m.is_finite() {
                reach_m.abs()
            } else {
                1.0
            },
            hold_s: if hold_s.is_finite() && hold_s > 0.0 {
                hold_s
            } else {
                1.0
            },
            next_change_s: 0.0,
            current: Reference {
                position_w: Vector3::zeros(),
                yaw_rad: 0.0,
            },
        }
    }
}

impl Operator for RandomOperator {
    fn reference(&mut self, t_s: f64, position_w: &Vector3<f64>) -> Reference {
        if t_s >= self.next_change_s {
            let reach = self.reach_m;
            let offset = Vector3::from_fn(|_, _| self.rng.random_range(-reach..=reach));
            self.current = Reference {
                position_w: position_w + offset,
                yaw_rad: self
                    .rng
                    .random_range(-std::f64::consts::PI..std::f64::consts::PI),
            };
            self.next_change_s = t_s + self.hold_s;
        }
        self.current
    }
}

/// Replays a recorded CSV of references, holding each until the next: `t_s,x,y,z[,yaw_rad]` a
/// line (`#` comments and one header line allowed), or a flight's `ticks.csv`
/// ([`record::write_ticks_csv`](crate::record::write_ticks_csv), recognised by its header),
/// whose operator references (`teleop_x`, `teleop_y`, `teleop_z`, `teleop_yaw_rad`) it flies
/// again. Times must not decrease.
#[derive(Clone, Debug)]
pub struct ReplayOperator {
    samples: Vec<(f64, Reference)>,
    /// A sample counts from this long before its time: half the precision its times were
    /// written with (a `ticks.csv` rounds them to 0.1 ms, so a tick's own reference may carry
    /// a time up to 0.05 ms after the tick).
    early_s: f64,
}

impl ReplayOperator {
    /// Reads a CSV file.
    ///
    /// # Errors
    /// [`SimError::ReferenceFile`] when it cannot be read or a line is malformed.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, SimError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| SimError::ReferenceFile {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_csv(&text).map_err(|reason| SimError::ReferenceFile {
            path: path.display().to_string(),
            reason,
        })
    }

    /// Parses CSV text; the error names the offending line.
    ///
    /// # Errors
    /// A message when a line is malformed, a number is not finite, times decrease, or there is
    /// no sample.
    pub fn from_csv(text: &str) -> Result<Self, String> {
        let first = text
            .lines()
            .map(str::trim)
            .find(|l| !l.is_empty() && !l.starts_with('#'));
        // A ticks.csv: its header starts as ours does (older files lack later columns).
        let ticks_prefix = crate::record::TICKS_CSV_HEADER
            .split(',')
            .take(10)
            .collect::<Vec<_>>()
            .join(",");
        if let Some(header) = first
            && header.starts_with(&ticks_prefix)
        {
            return Self::from_ticks_csv(header, text);
        }
        let mut samples: Vec<(f64, Reference)> = Vec::new();
        // One header line is allowed: the first line that is neither empty nor a comment.
        let mut header_allowed = true;
        for (number, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            let parsed: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
            let header = std::mem::replace(&mut header_allowed, false);
            let values = match parsed {
                Ok(values) => values,
                Err(_) if header => continue,
                Err(e) => return Err(format!("line {}: {e}", number + 1)),
            };
            if !(values.len() == 4 || values.len() == 5) {
                return Err(format!(
                    "line {}: expected t_s,x,y,z[,yaw_rad], got {} fields",
                    number + 1,
                    values.len()
                ));
            }
            if values.iter().any(|v| !v.is_finite()) {
                return Err(format!("line {}: non-finite value", number + 1));
            }
            if samples.last().is_some_and(|(t, _)| values[0] < *t) {
                return Err(format!("line {}: time goes backwards", number + 1));
            }
            samples.push((
                values[0],
                Reference {
                    position_w: Vector3::new(values[1], values[2], values[3]),
                    yaw_rad: values.get(4).copied().unwrap_or(0.0),
                },
            ));
        }
        if samples.is_empty() {
            return Err("no reference in the file".into());
        }
        Ok(Self {
            samples,
            early_s: 0.0,
        })
    }

    /// The operator's references of a `ticks.csv` whose header line is `header`.
    fn from_ticks_csv(header: &str, text: &str) -> Result<Self, String> {
        let names: Vec<&str> = header.split(',').map(str::trim).collect();
        let column = |name: &str| {
            names
                .iter()
                .position(|n| *n == name)
                .ok_or_else(|| format!("ticks.csv without a `{name}` column"))
        };
        // A file written before the heading was recorded: heading 0 (along world x).
        let yaw = column("teleop_yaw_rad").ok();
        if yaw.is_none() {
            log::warn!("ticks.csv without a teleop_yaw_rad column: the headings replay as 0");
        }
        let columns = [
            column("t_s")?,
            column("teleop_x")?,
            column("teleop_y")?,
            column("teleop_z")?,
        ];
        let mut samples: Vec<(f64, Reference)> = Vec::new();
        let mut header_seen = false;
        for (number, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            if !header_seen {
                header_seen = true;
                continue;
            }
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            if fields.len() != names.len() {
                return Err(format!(
                    "line {}: expected {} fields as in the header, got {}",
                    number + 1,
                    names.len(),
                    fields.len()
                ));
            }
            let mut v = [0.0; 5];
            for (value, &c) in v.iter_mut().zip(columns.iter().chain(yaw.iter())) {
                *value = fields[c]
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| {
                        format!(
                            "line {}: `{}` is not a finite number",
                            number + 1,
                            fields[c]
                        )
                    })?;
            }
            if samples.last().is_some_and(|(t, _)| v[0] < *t) {
                return Err(format!("line {}: time goes backwards", number + 1));
            }
            samples.push((
                v[0],
                Reference {
                    position_w: Vector3::new(v[1], v[2], v[3]),
                    yaw_rad: v[4],
                },
            ));
        }
        if samples.is_empty() {
            return Err("no tick in the file".into());
        }
        Ok(Self {
            samples,
            early_s: 0.5e-4,
        })
    }

    /// Time of the last reference, s.
    #[must_use]
    pub fn duration_s(&self) -> f64 {
        self.samples.last().map_or(0.0, |(t, _)| *t)
    }
}

impl Operator for ReplayOperator {
    fn reference(&mut self, t_s: f64, _position_w: &Vector3<f64>) -> Reference {
        let index = self
            .samples
            .partition_point(|(t, _)| *t - self.early_s <= t_s);
        self.samples[index.saturating_sub(1)].1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lead_keeps_the_reference_near_a_stopped_vehicle() {
        let line = vec![Vector3::zeros(), Vector3::new(10.0, 0.0, 0.0)];
        let mut op = ScriptedOperator::new(line, 1.0).with_lead(0.5);
        // The vehicle stays at the start: the reference waits 0.5 m ahead.
        for k in 0..50 {
            let r = op.reference(f64::from(k) * 0.2, &Vector3::zeros());
            assert!(r.position_w.x <= 0.5 + 1e-12, "{r:?}");
        }
        // The vehicle moves on: the reference follows, 0.5 m ahead of it.
        for k in 1..=30 {
            let x = f64::from(k) * 0.1;
            let r = op.reference(10.0 + f64::from(k) * 0.1, &Vector3::new(x, 0.2, 0.0));
            assert!((r.position_w.x - (x + 0.5)).abs() < 1e-12, "{k}: {r:?}");
        }
        // Progress never goes back.
        let r = op.reference(13.2, &Vector3::new(1.0, 0.0, 0.0));
        assert!((r.position_w.x - 3.5).abs() < 1e-12, "{r:?}");
        // And the reference never outruns the script's speed.
        let mut fresh =
            ScriptedOperator::new(vec![Vector3::zeros(), Vector3::x() * 10.0], 1.0).with_lead(5.0);
        assert!((fresh.reference(1.0, &Vector3::zeros()).position_w.x - 1.0).abs() < 1e-12);
    }

    #[test]
    fn patience_gives_up_a_blocked_leg_for_the_next_waypoint() {
        let a = Vector3::zeros();
        let b = Vector3::new(5.0, 0.0, 0.0);
        let c = Vector3::new(5.0, 5.0, 0.0);
        let d = Vector3::new(0.0, 5.0, 0.0);
        let mut op = ScriptedOperator::new(vec![a, b, c, d], 1.0)
            .with_lead(0.5)
            .with_patience(2.0);
        // Blocked at x = 1 (a wall): after 2 s without progress the operator turns to `c`.
        let stuck = Vector3::new(1.0, 0.0, 0.0);
        let mut t = 0.0;
        while t < 3.5 {
            let x = if t < 1.0 {
                Vector3::new(t, 0.0, 0.0)
            } else {
                stuck
            };
            let _ = op.reference(t, &x);
            t += 0.1;
        }
        assert_eq!(op.waypoints(), &[stuck, c, d]);
        // The reference now leads from the vehicle towards c.
        let r = op.reference(3.6, &stuck);
        let towards_c = (c - stuck).normalize();
        assert!((r.position_w - stuck).dot(&towards_c) > 0.0);
        assert!((r.position_w - stuck).norm() <= 0.5 + 1e-9);
    }

    #[test]
    fn scripted_lines_follow_the_waypoints() {
        let mut op = ScriptedOperator::new(
            vec![
                Vector3::zeros(),
                Vector3::new(2.0, 0.0, 0.0),
                Vector3::new(2.0, 2.0, 0.0),
            ],
            1.0,
        );
        assert!((op.length_m() - 4.0).abs() < 1e-12);
        let r = op.reference(3.0, &Vector3::zeros());
        assert!((r.position_w - Vector3::new(2.0, 1.0, 0.0)).norm() < 1e-12);
        assert!((r.yaw_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(
            op.reference(100.0, &Vector3::zeros()).position_w,
            Vector3::new(2.0, 2.0, 0.0)
        );
    }

    #[test]
    fn random_operator_is_seeded_and_bounded() {
        let mut a = RandomOperator::new(3, 2.0, 0.5);
        let mut b = RandomOperator::new(3, 2.0, 0.5);
        let p = Vector3::new(1.0, 1.0, 1.0);
        for k in 0..50 {
            let t = f64::from(k) * 0.1;
            let (ra, rb) = (a.reference(t, &p), b.reference(t, &p));
            assert_eq!(ra, rb);
            assert!((ra.position_w - p).amax() <= 2.0);
        }
    }

    #[test]
    fn replay_holds_each_sample_and_rejects_bad_files() {
        let mut op = ReplayOperator::from_csv("t,x,y,z\n0,0,0,1\n1.5,1,0,1,0.5\n").unwrap();
        assert_eq!(
            op.reference(1.0, &Vector3::zeros()).position_w,
            Vector3::new(0.0, 0.0, 1.0)
        );
        let r = op.reference(2.0, &Vector3::zeros());
        assert_eq!((r.position_w.x, r.yaw_rad), (1.0, 0.5));
        assert!((op.reference(-1.0, &Vector3::zeros()).position_w.z - 1.0).abs() < 1e-12);
        for bad in [
            "",
            "0,1,2\n",
            "0,0,0,0\n1,0,x,0\n",
            "1,0,0,0\n0,0,0,0\n",
            "0,0,0,inf\n",
            // A second header, or a header after a sample.
            "t,x,y,z\nt,x,y,z\n0,0,0,1\n",
            "0,0,0,1\nt,x,y,z\n1,0,0,1\n",
        ] {
            assert!(ReplayOperator::from_csv(bad).is_err(), "{bad:?}");
        }
        // Comments may come before the header.
        let commented =
            ReplayOperator::from_csv("# a route\n\nt,x,y,z\n0,0,0,1\n2,1,0,1\n").unwrap();
        assert!((commented.duration_s() - 2.0).abs() < 1e-12);
        assert!(ReplayOperator::from_file("/nonexistent/refs.csv").is_err());
    }
}
