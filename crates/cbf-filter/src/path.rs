//! Certifying a reference by the path it makes the robot fly: a robot that holds a position
//! reference flies to it and stops there, so the reference is safe when that whole flight,
//! stop included, keeps the robot's collision envelope inside the safe set with a margin.
//!
//! This is the "gatekeeper" / backup-set pattern (Agrawal and Panagou, arXiv 2211.14361;
//! Singletary et al., arXiv 2201.04331) for a robot whose input is a position reference: the
//! backup manoeuvre of a reference is the flight to it, which ends at rest. The
//! [`Gatekeeper`] passes the operator's reference untouched when its flight certifies,
//! otherwise returns the certified reference closest to it along the segment from the
//! reference it flies now, or, when closer and its flight certifies, that point slid along the
//! boundary towards the operator's reference ([`PathCertifier::slide`]) or the operator's
//! reference moved out to the nearest place the robot could rest
//! ([`PathCertifier::project`]), and otherwise keeps that committed reference, whose flight
//! was certified when it was chosen.
//!
//! Where the robot will go is the caller's [`PathPredictor`] (for a quadrotor:
//! `mav_model::LoopPredictor`); how far the real robot may stray from the prediction is the
//! margin ([`PathSettings`]).
//!
//! ```
//! use cbf_filter::{Gatekeeper, GateStatus, PathPoint, PathSettings};
//! use nalgebra::{UnitQuaternion, Vector3};
//!
//! // A wall at x = 2: h = 2 - x (a distance field, safe where positive).
//! let wall = |p: &Vector3<f64>| (2.0 - p.x, Vector3::new(-1.0, 0.0, 0.0));
//! // A robot that flies straight to its reference at 1 m/s and stops there.
//! let mut position = Vector3::zeros();
//! let mut predictor = |r: &Vector3<f64>, path: &mut Vec<PathPoint>| {
//!     path.clear();
//!     let steps = ((r - position).norm() / 0.01).ceil() as usize;
//!     for k in 0..=steps {
//!         let s = k as f64 / steps.max(1) as f64;
//!         path.push(PathPoint {
//!             t_s: s * (r - position).norm(),
//!             position: position + (r - position) * s,
//!             rotation: UnitQuaternion::identity(),
//!         });
//!     }
//!     true // it comes to rest at r
//! };
//! // A point robot (one envelope point at its centre, offset 0.2 m: its radius).
//! let mut gate = Gatekeeper::new(PathSettings::default(), &[Vector3::zeros()], 0.2)?;
//! let safe = Vector3::new(1.0, 0.0, 0.0);
//! let v = gate.certify(&safe, &position, true, &[], &mut predictor, &wall)?;
//! assert_eq!((v.status, v.input), (GateStatus::Unchanged, safe));
//! // Through the wall: corrected to the farthest certified point of the segment.
//! let through = Vector3::new(4.0, 0.0, 0.0);
//! let v = gate.certify(&through, &position, true, &[], &mut predictor, &wall)?;
//! assert_eq!(v.status, GateStatus::Corrected);
//! assert!(v.input.x > 1.55 && v.input.x <= 2.0 - 0.2 - 0.1);
//! # Ok::<(), cbf_filter::FilterError>(())
//! ```

use nalgebra::{UnitQuaternion, Vector3};

use crate::{Barrier, FilterError};

/// Slack below zero by no more than this counts as zero (floating-point rounding), m.
const SLACK_TOLERANCE_M: f64 = 1e-9;

/// The longest step of [`PathCertifier::slide`], m.
const SLIDE_STEP_M: f64 = 0.25;

/// Gradient steps of [`PathCertifier::slide`]'s way back out to its clearance (its own:
/// [`PathSettings::projection_steps`] is the operator's reference's projection).
const SLIDE_PROJECTION_STEPS: usize = 4;

/// A projected reference aims this much beyond the clearance a resting robot needs, m (the
/// check adds the Lipschitz term of its last step).
const PROJECTION_EXTRA_M: f64 = 0.02;

/// One sample of a predicted path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PathPoint {
    /// Time since the start of the prediction, s.
    pub t_s: f64,
    /// Position of the robot's reference point (the origin of its envelope), m.
    pub position: Vector3<f64>,
    /// Attitude: turns the envelope's body-frame points into the world frame.
    pub rotation: UnitQuaternion<f64>,
}

/// How a prediction offered to a watcher ([`PathPredictor::predict_watched`]) ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Predicted {
    /// The whole flight was predicted; whether it came to rest at the reference.
    Complete {
        /// See [`PathPredictor::predict`]'s return value.
        settled: bool,
    },
    /// The watcher refused a sample and the prediction stopped there (the path ends with it).
    Stopped,
}

/// Where the robot will fly when it holds a reference: the caller's model of its closed loop.
///
/// Closures `FnMut(&Vector3<f64>, &mut Vec<PathPoint>) -> bool` implement it.
pub trait PathPredictor {
    /// Fills `path` (cleared first) with the predicted flight from now holding `reference`,
    /// in time order, consecutive samples close together (each a few centimetres); returns
    /// whether the flight came to rest at the reference within the prediction. A prediction
    /// that cannot be made (a non-finite reference) returns `false`.
    fn predict(&mut self, reference: &Vector3<f64>, path: &mut Vec<PathPoint>) -> bool;

    /// [`predict`](Self::predict), offering each sample to `watch` as it is made (the start
    /// first) and stopping at the first one `watch` refuses (`false`): the [`Gatekeeper`]
    /// stops a flight that has certainly failed. The default predicts the whole flight and
    /// offers nothing (a predictor that cannot stop early only loses the time it could have
    /// saved); a predictor that offers samples must offer every sample it puts in `path`.
    fn predict_watched(
        &mut self,
        reference: &Vector3<f64>,
        path: &mut Vec<PathPoint>,
        watch: &mut dyn FnMut(&PathPoint) -> bool,
    ) -> Predicted {
        let _ = watch;
        Predicted::Complete {
            settled: self.predict(reference, path),
        }
    }
}

impl<F> PathPredictor for F
where
    F: FnMut(&Vector3<f64>, &mut Vec<PathPoint>) -> bool,
{
    fn predict(&mut self, reference: &Vector3<f64>, path: &mut Vec<PathPoint>) -> bool {
        self(reference, path)
    }
}

/// Settings of a [`PathCertifier`] and [`Gatekeeper`]. `Default`: 0.1 m of margin at the
/// start of the path (the paper's `ε` in simulation: the estimator's error and the loop's
/// latency), growing by 0.06 m per second of prediction up to 0.2 m (the model's error); a
/// robot inside that margin may approach the boundary at 0.1 m/s down to 0.08 m, and comes to
/// rest at least 0.2 m inside; the
/// Lipschitz constant `√3` of a trilinear interpolant of distance samples, a search along
/// the segment to `2^-6` of its length, 4 projection steps and a slide of 12 steps.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct PathSettings {
    /// Margin `h − d` required at the start of the path, m.
    pub margin_m: f64,
    /// Growth of the margin per second of predicted time, m/s.
    pub margin_growth_m_s: f64,
    /// Largest margin, m.
    pub max_margin_m: f64,
    /// A robot already within the margin (the model erred, or the map grew towards it) may
    /// fly paths whose clearance shrinks from where it is by at most this rate, m/s ...
    pub approach_m_s: f64,
    /// ... down to this clearance `h − d` (or its own, if less), m. A robot outside the safe
    /// set (`h − d < 0`: the map grew into it) may fly paths that get no closer and end at
    /// least `recovery_m` clearer than it is.
    pub min_clearance_m: f64,
    /// See `min_clearance_m`, m.
    pub recovery_m: f64,
    /// Where the flight comes to rest, `h − d` must be at least this, whatever the start, m:
    /// the robot never parks closer (its sensors need the stand-off: a depth camera sees
    /// nothing nearer than its minimum range).
    pub rest_clearance_m: f64,
    /// A bound on `|h(a) − h(b)| / |a − b|` for the barrier; a sample with slack `s` covers
    /// every point within `s / lipschitz` of it, so the check reads the barrier only where
    /// the slack runs out. A distance field is 1-Lipschitz; trilinear interpolation of its
    /// samples changes by at most one sample spacing per spacing along each axis: `√3`.
    pub lipschitz: f64,
    /// Resolution of the search along the segment from the committed reference to the
    /// operator's when the operator's fails: the answer is within `2^-steps` of the segment's
    /// length of the farthest certified point (the search steps out from the committed end,
    /// doubling, then bisects: one flight when the committed reference is the boundary
    /// already, about `2 steps` when the boundary is far from it).
    pub search_steps: usize,
    /// Gradient steps that move the operator's reference out of the unsafe band, to the
    /// nearest place where a robot could rest (`h − d` up to the larger of
    /// `rest_clearance_m` and `max_margin_m`, plus 0.02 m), when its flight fails: the
    /// projected reference is flown instead of the segment's answer when its own flight
    /// certifies and it is closer to the operator's (`0`: no projection).
    pub projection_steps: usize,
    /// Steps of at most 0.25 m of the slide along the boundary from the segment's answer
    /// towards the operator's reference ([`PathCertifier::slide`]) when the operator's flight
    /// fails: where the operator pushes into a wall, the segment stops at the wall and the
    /// projection of a reference deep in it finds no gradient (`0`: no slide).
    pub slide_steps: usize,
}

impl Default for PathSettings {
    fn default() -> Self {
        Self {
            margin_m: 0.1,
            margin_growth_m_s: 0.06,
            max_margin_m: 0.2,
            approach_m_s: 0.1,
            min_clearance_m: 0.08,
            recovery_m: 0.02,
            rest_clearance_m: 0.2,
            lipschitz: 3f64.sqrt(),
            search_steps: 6,
            projection_steps: 4,
            slide_steps: 12,
        }
    }
}

impl PathSettings {
    /// Checks every field.
    ///
    /// # Errors
    /// [`FilterError::InvalidSetting`] naming the first field out of range.
    pub fn validate(&self) -> Result<(), FilterError> {
        let non_negative = |name, value: f64| {
            if value.is_finite() && value >= 0.0 {
                Ok(())
            } else {
                Err(FilterError::InvalidSetting {
                    name,
                    value,
                    requirement: "finite and >= 0",
                })
            }
        };
        non_negative("margin_m", self.margin_m)?;
        non_negative("margin_growth_m_s", self.margin_growth_m_s)?;
        non_negative("max_margin_m", self.max_margin_m)?;
        non_negative("approach_m_s", self.approach_m_s)?;
        non_negative("min_clearance_m", self.min_clearance_m)?;
        non_negative("recovery_m", self.recovery_m)?;
        non_negative("rest_clearance_m", self.rest_clearance_m)?;
        if self.max_margin_m < self.margin_m {
            return Err(FilterError::InvalidSetting {
                name: "max_margin_m",
                value: self.max_margin_m,
                requirement: ">= margin_m",
            });
        }
        if !(self.lipschitz.is_finite() && self.lipschitz >= 1.0) {
            return Err(FilterError::InvalidSetting {
                name: "lipschitz",
                value: self.lipschitz,
                requirement: "finite and >= 1",
            });
        }
        if self.projection_steps > 30 {
            return Err(FilterError::InvalidSetting {
                name: "projection_steps",
                value: self.projection_steps as f64,
                requirement: "<= 30",
            });
        }
        if self.slide_steps > 64 {
            return Err(FilterError::InvalidSetting {
                name: "slide_steps",
                value: self.slide_steps as f64,
                requirement: "at most 64",
            });
        }
        if self.search_steps > 30 {
            return Err(FilterError::InvalidSetting {
                name: "search_steps",
                value: self.search_steps as f64,
                requirement: "at most 30",
            });
        }
        Ok(())
    }

    /// The margin required at predicted time `t_s`, m.
    #[must_use]
    pub fn margin_at(&self, t_s: f64) -> f64 {
        (self.margin_m + self.margin_growth_m_s * t_s.max(0.0)).min(self.max_margin_m)
    }
}

/// The outcome of checking one predicted path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PathCheck {
    /// Every point of the path keeps the margin, and the path ends at rest.
    pub certified: bool,
    /// Smallest slack `min(h − d) − margin(t)` over the samples evaluated, m (negative at the
    /// first that failed; `-∞` for a path that does not end at rest or is empty). For a
    /// flight the [`Gatekeeper`] stopped early (at a sample below the clearance under which
    /// the whole path fails: [`PathCertifier::certain_failure_floor`]), the clearance of that
    /// sample minus the floor; for a reference it refused without a flight
    /// ([`PathCertifier::rest_fails_for_sure`]), the shortfall there.
    pub min_slack_m: f64,
    /// Predicted time of that sample, s (`+∞` for a reference refused without a flight).
    pub at_s: f64,
    /// Barrier evaluations made.
    pub evaluations: usize,
}

/// Checks predicted paths against a barrier with a collision envelope (see the module docs).
#[derive(Clone, Debug)]
pub struct PathCertifier {
    settings: PathSettings,
    body_points: Vec<Vector3<f64>>,
    offset_m: f64,
    /// The farthest envelope point from the origin, m ...
    radius_m: f64,
    /// ... and the nearest, m.
    inner_radius_m: f64,
}

impl PathCertifier {
    /// A certifier for an envelope of `body_points` (body frame, around the path's
    /// positions), each standing for the part of the robot within `offset_m` of it (the
    /// barrier must keep `h ≥ offset_m + margin` there).
    ///
    /// # Errors
    /// [`FilterError::EmptyEnvelope`], [`FilterError::NonFinite`] for a point or offset that
    /// is not finite (or a negative offset), or a settings error.
    pub fn new(
        settings: PathSettings,
        body_points: &[Vector3<f64>],
        offset_m: f64,
    ) -> Result<Self, FilterError> {
        settings.validate()?;
        if body_points.is_empty() {
            return Err(FilterError::EmptyEnvelope);
        }
        let finite_points = body_points.iter().all(|p| p.iter().all(|v| v.is_finite()));
        let valid_offset = offset_m.is_finite() && offset_m >= 0.0;
        if !(finite_points && valid_offset) {
            return Err(FilterError::NonFinite { what: "envelope" });
        }
        Ok(Self {
            settings,
            radius_m: body_points.iter().map(|p| p.norm()).fold(0.0, f64::max),
            inner_radius_m: body_points
                .iter()
                .map(|p| p.norm())
                .fold(f64::INFINITY, f64::min),
            body_points: body_points.to_vec(),
            offset_m,
        })
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &PathSettings {
        &self.settings
    }

    /// The envelope's offset `d`, m.
    #[must_use]
    pub fn offset_m(&self) -> f64 {
        self.offset_m
    }

    /// `min h − d` over the envelope at `position` turned by `rotation`, m (`-∞` when the
    /// barrier is not finite there).
    pub fn clearance(
        &self,
        position: &Vector3<f64>,
        rotation: &UnitQuaternion<f64>,
        barrier: &dyn Barrier<3>,
    ) -> f64 {
        // The envelope in the world frame, a chunk at a time on the stack, read together
        // ([`Barrier::min_value`]).
        const CHUNK: usize = 32;
        let turn = rotation.to_rotation_matrix();
        let mut points = [Vector3::zeros(); CHUNK];
        let mut worst = f64::INFINITY;
        for chunk in self.body_points.chunks(CHUNK) {
            for (w, e) in points.iter_mut().zip(chunk) {
                *w = position + turn * e;
            }
            let h = barrier.min_value(&points[..chunk.len()]);
            // (NaN from an override that lets it through counts as not finite too.)
            if !h.is_finite() {
                return f64::NEG_INFINITY;
            }
            worst = worst.min(h);
        }
        worst - self.offset_m
    }

    /// The clearance below which a sample at predicted time `t_s` fails
    /// [`check`](Self::check) (`with_margin`) or
    /// [`check_in_safe_set`](Self::check_in_safe_set), whatever the rest of its path, for a
    /// path whose first sample has clearance `first_m`: `min(margin(t), max(first_m −
    /// approach · t, min(first_m, min_clearance_m)))`, or `0` without the margin. (The check's
    /// bound at a sample is `min(margin(t), cap(t)) + λ g / 2` for the largest step `g ≥ 0`,
    /// the cap there only when `c₀ = first_m − λ g / 2` is below `margin_m`; and
    /// `cap(t) + λ g / 2 = max(first_m − approach · t, min(first_m, min_clearance_m + λ g /
    /// 2))`, at least the second term of the floor whatever `g`.) So a prediction may stop at
    /// the first such sample: the whole path would fail too.
    #[must_use]
    pub fn certain_failure_floor(&self, first_m: f64, t_s: f64, with_margin: bool) -> f64 {
        if with_margin {
            let s = &self.settings;
            let cap = (first_m - s.approach_m_s * t_s.max(0.0)).max(first_m.min(s.min_clearance_m));
            s.margin_at(t_s).min(cap)
        } else {
            0.0
        }
    }

    /// How far a robot resting at `reference` falls short of the rest clearance for sure, m:
    /// `Some(shortfall)` when `h(reference) + λ r − d` is below
    /// [`PathSettings::rest_clearance_m`], `r` the distance of the envelope's nearest point
    /// to its origin (whatever the attitude, that point lies within `r` of the reference,
    /// where `h` is at most `h(reference) + λ r`), so that [`check`](Self::check) fails
    /// every flight that comes to rest there (`−∞` where `h = −∞`); `None` otherwise, or
    /// where `h` is NaN or `+∞`. One barrier read.
    #[must_use]
    pub fn rest_fails_for_sure(
        &self,
        reference: &Vector3<f64>,
        barrier: &dyn Barrier<3>,
    ) -> Option<f64> {
        let bound = barrier.value(reference) + self.settings.lipschitz * self.inner_radius_m
            - self.offset_m;
        let short = bound - self.settings.rest_clearance_m;
        (short < -SLACK_TOLERANCE_M).then_some(short)
    }

    /// How far any envelope point moves between two samples: the translation plus the
    /// rotation's chord at the envelope's radius, `2 r sin(θ/2) ≤ 2 r |q_a ∓ q_b|` (the
    /// quaternion difference is `2 sin(θ/4)`; a few flops, where the angle costs an acos).
    fn moved(&self, a: &PathPoint, b: &PathPoint) -> f64 {
        let (qa, qb) = (a.rotation.coords, b.rotation.coords);
        let dq = (qa - qb).norm().min((qa + qb).norm());
        (a.position - b.position).norm() + 2.0 * self.radius_m * dq
    }

    /// `reference` moved along the barrier's gradient at the envelope's worst point until a
    /// robot resting there at `rotation` would keep `h − d ≥ target_m` (at most
    /// [`PathSettings::projection_steps`] steps of at most 0.25 m each): the nearest such
    /// place for a half-space, nearly so near a smooth surface. `None` where it gets there in
    /// no step (already clear) or not at all (the barrier is flat: deep inside an obstacle or
    /// unknown space, where a truncated field has no gradient; or not finite). The answer
    /// is a candidate only: its flight must still be checked.
    #[must_use]
    pub fn project(
        &self,
        reference: &Vector3<f64>,
        rotation: &UnitQuaternion<f64>,
        target_m: f64,
        barrier: &dyn Barrier<3>,
    ) -> Option<Vector3<f64>> {
        self.project_within(
            reference,
            rotation,
            target_m,
            barrier,
            self.settings.projection_steps,
        )
    }

    /// [`project`](Self::project) in at most `steps` steps.
    fn project_within(
        &self,
        reference: &Vector3<f64>,
        rotation: &UnitQuaternion<f64>,
        target_m: f64,
        barrier: &dyn Barrier<3>,
        steps: usize,
    ) -> Option<Vector3<f64>> {
        const MAX_STEP_M: f64 = 0.25;
        // Below this gradient norm the field is flat (truncated): no direction to go.
        const MIN_GRADIENT: f64 = 0.3;
        if steps == 0 || !reference.iter().all(|v| v.is_finite()) {
            return None;
        }
        let mut r = *reference;
        for step in 0..=steps {
            let worst = self.worst_point(&r, rotation, barrier)?;
            let deficit = target_m - (worst.0 - self.offset_m);
            if deficit <= SLACK_TOLERANCE_M {
                return (step > 0).then_some(r);
            }
            let norm = worst.1.norm();
            if step == steps || norm < MIN_GRADIENT {
                return None;
            }
            r += worst.1 / norm * (deficit / norm).min(MAX_STEP_M);
        }
        None
    }

    /// `h` and `∇h` at the envelope's point with the least `h` at `position` turned by
    /// `rotation`; `None` where either is not finite at a point.
    fn worst_point(
        &self,
        position: &Vector3<f64>,
        rotation: &UnitQuaternion<f64>,
        barrier: &dyn Barrier<3>,
    ) -> Option<(f64, Vector3<f64>)> {
        let mut worst = (f64::INFINITY, Vector3::zeros());
        for e in &self.body_points {
            let (h, g) = barrier.value_and_gradient(&(position + rotation * e));
            if !(h.is_finite() && g.iter().all(|v| v.is_finite())) {
                return None;
            }
            if h < worst.0 {
                worst = (h, g);
            }
        }
        Some(worst)
    }

    /// A slide from `from` towards `towards` along the boundary of the places where a robot
    /// resting at `rotation` keeps `h − d ≥ target_m`: `from` is first brought there if it
    /// lies short of it ([`project`](Self::project)); then, while a straight step towards
    /// `towards` (at most 0.25 m) would land short of the target, each step goes instead along
    /// the boundary (the part of the way on that does not go against the gradient: onto the
    /// boundary first, when `from` lies off it), projected back out where the boundary curves.
    /// It stops where the straight way on opens (the segment towards `towards` is the
    /// [`Gatekeeper`]'s search), when a step moves it less than 1 mm or would take it farther, after
    /// [`PathSettings::slide_steps`] steps, or where the projection finds no way out. Against
    /// a wall the operator pushes into, it reaches the resting place nearest the operator's
    /// reference (the projected gradient descent of the distance to it over the resting
    /// places), where the operator's reference itself may lie deeper than the field's
    /// truncation and have no gradient. `None` where `from` cannot be brought to the target
    /// or the barrier is not finite. The answer is a candidate only: its flight must still be
    /// checked.
    #[must_use]
    pub fn slide(
        &self,
        from: &Vector3<f64>,
        towards: &Vector3<f64>,
        rotation: &UnitQuaternion<f64>,
        target_m: f64,
        barrier: &dyn Barrier<3>,
    ) -> Option<Vector3<f64>> {
        const PROGRESS_M: f64 = 1e-3;
        if !(from.iter().chain(towards.iter()).all(|v| v.is_finite())) {
            return None;
        }
        let clear = |x: &Vector3<f64>| self.clearance(x, rotation, barrier);
        let at_target = |c: f64| c >= target_m - SLACK_TOLERANCE_M;
        let start = clear(from);
        if !start.is_finite() {
            return None;
        }
        let mut r = if at_target(start) {
            *from
        } else {
            self.project_within(from, rotation, target_m, barrier, SLIDE_PROJECTION_STEPS)?
        };
        let mut r_clear = clear(&r);
        for _ in 0..self.settings.slide_steps {
            let to_go = towards - r;
            let distance = to_go.norm();
            if distance < PROGRESS_M {
                break;
            }
            let step = |way: Vector3<f64>| r + way * (SLIDE_STEP_M / way.norm()).min(1.0);
            let trial = step(to_go);
            let c = clear(&trial);
            if !c.is_finite() {
                break;
            }
            let next = if at_target(c) {
                break;
            } else if r_clear > target_m + PROGRESS_M * 10.0 {
                // Not at the boundary yet: onto it.
                match self.project_within(
                    &trial,
                    rotation,
                    target_m,
                    barrier,
                    SLIDE_PROJECTION_STEPS,
                ) {
                    Some(p) => p,
                    None => break,
                }
            } else {
                // Along the boundary: the way on, less its part against the gradient here.
                let Some((_, g)) = self.worst_point(&r, rotation, barrier) else {
                    break;
                };
                let n = g.norm();
                if n < f64::MIN_POSITIVE {
                    break;
                }
                let normal = g / n;
                let along = to_go - normal * to_go.dot(&normal).min(0.0);
                if along.norm() < PROGRESS_M {
                    break;
                }
                let slid = step(along);
                let c = clear(&slid);
                if at_target(c) {
                    slid
                } else {
                    match self.project_within(
                        &slid,
                        rotation,
                        target_m,
                        barrier,
                        SLIDE_PROJECTION_STEPS,
                    ) {
                        Some(p) => p,
                        None => break,
                    }
                }
            };
            // (A slide along the boundary nears the goal only to second order: the step's
            // length is the progress; the distance must only not grow.)
            if (next - r).norm() < PROGRESS_M || (towards - next).norm() > distance {
                break;
            }
            r = next;
            r_clear = clear(&r);
        }
        Some(r)
    }

    /// Checks `path` (which `settled` says ends at rest): every point must keep
    /// `min h − d ≥ min(margin(t), max(c₀ − approach · t, min(c₀, min_clearance))) + λ g / 2`,
    /// `λ` the Lipschitz bound, `g` the largest move of an envelope point between consecutive
    /// samples (so that nothing between samples is missed) and `c₀` the clearance
    /// `min h − d − λ g / 2` at the path's start where that is less than `margin_m` (else no
    /// cap): a robot within the margin already (the model erred, or the map grew towards it)
    /// may still move away, along, or slowly closer, down to the floor; outside the safe set
    /// (`c₀ < 0`) the path must also end `recovery_m` clearer than it starts. The barrier
    /// is read at a sample only where the slack of the last sample read does not cover it;
    /// the check stops at the first sample that fails.
    pub fn check(&self, path: &[PathPoint], settled: bool, barrier: &dyn Barrier<3>) -> PathCheck {
        self.check_with(path, settled, barrier, true)
    }

    /// [`check`](Self::check) without the settings' margin (`h − d ≥ lipschitz · g / 2`
    /// only): whether the predicted flight stays in the safe set at all.
    pub fn check_in_safe_set(
        &self,
        path: &[PathPoint],
        settled: bool,
        barrier: &dyn Barrier<3>,
    ) -> PathCheck {
        self.check_with(path, settled, barrier, false)
    }

    fn check_with(
        &self,
        path: &[PathPoint],
        settled: bool,
        barrier: &dyn Barrier<3>,
        with_margin: bool,
    ) -> PathCheck {
        let fail = |at_s| PathCheck {
            certified: false,
            min_slack_m: f64::NEG_INFINITY,
            at_s,
            evaluations: 0,
        };
        let Some(last) = path.last() else {
            return fail(0.0);
        };
        if !settled {
            return fail(last.t_s);
        }
        let finite = |p: &PathPoint| {
            p.t_s.is_finite()
                && p.position.iter().all(|v| v.is_finite())
                && p.rotation.coords.iter().all(|v| v.is_finite())
        };
        if !path.iter().all(finite) {
            return fail(0.0);
        }
        let moved = |a: &PathPoint, b: &PathPoint| self.moved(a, b);
        let gap = path
            .windows(2)
            .map(|w| moved(&w[0], &w[1]))
            .fold(0.0, f64::max);
        if !gap.is_finite() {
            return fail(0.0);
        }
        let l = self.settings.lipschitz;
        let between = 0.5 * l * gap;
        let mut out = PathCheck {
            certified: true,
            min_slack_m: f64::INFINITY,
            at_s: 0.0,
            evaluations: 0,
        };
        // A robot already closer than the margin (the model erred, or the map grew) may fly
        // paths that approach the boundary from where it is at a bounded rate, down to a
        // floor (or its own clearance, if less; never below the safe set's edge).
        let s = &self.settings;
        let (c0, floor) = if with_margin {
            let first = &path[0];
            out.evaluations += self.body_points.len();
            let c0 = self.clearance(&first.position, &first.rotation, barrier) - between;
            if c0.is_nan() {
                out.certified = false;
                out.min_slack_m = f64::NEG_INFINITY;
                return out;
            }
            if c0 < s.margin_m {
                (c0, c0.min(s.min_clearance_m))
            } else {
                (f64::INFINITY, f64::INFINITY)
            }
        } else {
            (0.0, 0.0)
        };
        // The last sample read: (index, slack, margin there).
        let mut anchor: Option<(usize, f64, f64)> = None;
        for (i, p) in path.iter().enumerate() {
            let margin = if with_margin {
                let cap = (c0 - s.approach_m_s * p.t_s).max(floor);
                s.margin_at(p.t_s).min(cap) + between
            } else {
                between
            };
            if let Some((a, slack, margin_a)) = anchor
                && l * moved(&path[a], p) + (margin - margin_a) <= slack
            {
                continue;
            }
            let slack = self.clearance(&p.position, &p.rotation, barrier) - margin;
            out.evaluations += self.body_points.len();
            if slack < out.min_slack_m {
                out.min_slack_m = slack;
                out.at_s = p.t_s;
            }
            // NaN slack (a non-finite barrier) fails too; the tolerance absorbs the rounding of
            // the start's own slack, `clearance − ((clearance − b) + b)`.
            if slack.is_nan() || slack < -SLACK_TOLERANCE_M {
                out.certified = false;
                return out;
            }
            anchor = Some((i, slack, margin));
        }
        // Where it comes to rest: at least the rest clearance.
        if with_margin {
            let end = self.clearance(&last.position, &last.rotation, barrier) - between;
            out.evaluations += self.body_points.len();
            if end < s.rest_clearance_m {
                out.certified = false;
                out.min_slack_m = out.min_slack_m.min(end - s.rest_clearance_m);
                out.at_s = last.t_s;
                return out;
            }
        }
        // Outside the safe set already: only a flight that ends clearer than it starts.
        if c0 < 0.0 {
            let end = self.clearance(&last.position, &last.rotation, barrier) - between;
            out.evaluations += self.body_points.len();
            if end < c0 + s.recovery_m {
                out.certified = false;
                out.min_slack_m = out.min_slack_m.min(end - c0 - s.recovery_m);
                out.at_s = last.t_s;
            }
        }
        out
    }
}

/// The test a [`Gatekeeper`] runs on a flight while it is predicted: a sample whose clearance
/// is below [`PathCertifier::certain_failure_floor`] fails the flight for sure, and the
/// prediction stops there. Read with the check's Lipschitz cover (a sample within
/// `(c − floor) / λ` of the last one read, `c` its clearance, cannot be below the floor), so
/// a flight far from obstacles costs a few reads.
struct Watch<'a> {
    certifier: &'a PathCertifier,
    barrier: &'a dyn Barrier<3>,
    /// The clearance of the path's first sample (the floor's `first_m`).
    first: Option<f64>,
    /// The last sample read and its clearance.
    anchor: Option<(PathPoint, f64)>,
    /// The sample that failed for sure: its slack below the floor and its time.
    failed: Option<(f64, f64)>,
    evaluations: usize,
}

impl<'a> Watch<'a> {
    fn new(certifier: &'a PathCertifier, barrier: &'a dyn Barrier<3>) -> Self {
        Self {
            certifier,
            barrier,
            first: None,
            anchor: None,
            failed: None,
            evaluations: 0,
        }
    }

    /// Whether the flight may go on after `p`.
    fn offer(&mut self, p: &PathPoint) -> bool {
        let c = &self.certifier;
        let floor = |first| c.certain_failure_floor(first, p.t_s, true);
        if let (Some(first), Some((a, clearance))) = (self.first, &self.anchor)
            && c.settings.lipschitz * c.moved(a, p) <= clearance - floor(first)
        {
            return true;
        }
        let clearance = c.clearance(&p.position, &p.rotation, self.barrier);
        self.evaluations += c.body_points.len();
        // The floor from the clearance of the path's first sample (the check's `c₀` before
        // its Lipschitz term).
        let floor = floor(*self.first.get_or_insert(clearance));
        // A barrier that is not finite here is left to the check (which fails or covers it
        // exactly as without the watch).
        if !clearance.is_finite() {
            return true;
        }
        // (Twice the check's tolerance: the check's bound and the floor, equal in exact
        // arithmetic where the cap binds, may differ by a few rounding errors.)
        if clearance < floor - 2.0 * SLACK_TOLERANCE_M {
            self.failed = Some((clearance - floor, p.t_s));
            return false;
        }
        self.anchor = Some((*p, clearance));
        true
    }
}

/// `rotation` turned level: the heading alone.
fn level(rotation: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let (_, _, yaw) = rotation.euler_angles();
    UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)
}

/// Whether the [`Gatekeeper`] may stop a flight's prediction at a sample that fails for sure:
/// for candidates whose check only decides pass or fail; not where the slack of a failed check
/// is compared (the fallbacks) or the path is checked again (the committed reference).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Early {
    Stop,
    Never,
}

/// What the [`Gatekeeper`] made of a reference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GateStatus {
    /// The operator's reference certified: passed bit for bit.
    Unchanged,
    /// It did not; the input is the certified reference closest to it that was found.
    Corrected,
    /// Nothing new certified: the input is the committed reference (certified when it was
    /// chosen), which the robot keeps flying to and stops at.
    Committed,
    /// Not even the committed reference certifies from the current state (the map grew into
    /// its path, or the robot strayed from it), nor any fallback: the input is the candidate
    /// with the largest slack, and the caller's fail-safe should take over.
    NoSafeReference,
}

/// The verdict of [`Gatekeeper::certify`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GateVerdict {
    /// The reference to fly.
    pub input: Vector3<f64>,
    /// What happened.
    pub status: GateStatus,
    /// The check of the operator's own reference.
    pub operator: PathCheck,
    /// The check of the reference returned (equal to `operator` when unchanged).
    pub chosen: PathCheck,
    /// Paths predicted and checked.
    pub checks: usize,
    /// Barrier evaluations over all checks (the projection's few reads of the envelope are
    /// not counted).
    pub evaluations: usize,
}

/// Certifies operator references by their flights and keeps a committed one (see the module
/// docs for the pattern and an example).
#[derive(Clone, Debug)]
pub struct Gatekeeper {
    certifier: PathCertifier,
    path: Vec<PathPoint>,
    /// Whether the last prediction came to rest.
    settled: bool,
    /// Whether the operator's reference failed at the last certification.
    operator_failed: bool,
    /// The last answer of the search along a segment.
    last_answer: Option<Vector3<f64>>,
}

impl Gatekeeper {
    /// A gatekeeper with the envelope `body_points`, each standing for the robot within
    /// `offset_m` of it.
    ///
    /// # Errors
    /// As [`PathCertifier::new`].
    pub fn new(
        settings: PathSettings,
        body_points: &[Vector3<f64>],
        offset_m: f64,
    ) -> Result<Self, FilterError> {
        Ok(Self {
            certifier: PathCertifier::new(settings, body_points, offset_m)?,
            path: Vec::with_capacity(1024),
            settled: false,
            operator_failed: false,
            last_answer: None,
        })
    }

    /// The path checker.
    #[must_use]
    pub fn certifier(&self) -> &PathCertifier {
        &self.certifier
    }

    /// The last path predicted (of the last candidate checked; up to the sample where it
    /// failed for sure when its prediction was stopped there; empty when that candidate was
    /// refused without a flight, [`PathCertifier::rest_fails_for_sure`]).
    #[must_use]
    pub fn last_path(&self) -> &[PathPoint] {
        &self.path
    }

    fn check(
        &mut self,
        reference: &Vector3<f64>,
        predictor: &mut dyn PathPredictor,
        barrier: &dyn Barrier<3>,
        counts: &mut (usize, usize),
        early: Early,
    ) -> PathCheck {
        let finite = reference.iter().all(|v| v.is_finite());
        let settled = match early {
            Early::Never => finite && predictor.predict(reference, &mut self.path),
            Early::Stop if !finite => false,
            Early::Stop => {
                // A reference where no robot may rest fails without its flight.
                if let Some(short) = self.certifier.rest_fails_for_sure(reference, barrier) {
                    self.path.clear();
                    self.settled = false;
                    counts.1 += 1;
                    return PathCheck {
                        certified: false,
                        min_slack_m: short,
                        at_s: f64::INFINITY,
                        evaluations: 1,
                    };
                }
                let mut watch = Watch::new(&self.certifier, barrier);
                let outcome =
                    predictor.predict_watched(reference, &mut self.path, &mut |p| watch.offer(p));
                counts.1 += watch.evaluations;
                match (outcome, watch.failed) {
                    (Predicted::Complete { settled }, _) => settled,
                    (Predicted::Stopped, failed) => {
                        self.settled = false;
                        counts.0 += 1;
                        let (min_slack_m, at_s) = failed.unwrap_or((f64::NEG_INFINITY, 0.0));
                        return PathCheck {
                            certified: false,
                            min_slack_m,
                            at_s,
                            evaluations: watch.evaluations,
                        };
                    }
                }
            }
        };
        // The flight ends at rest at the reference itself (the prediction stops within its
        // settle distance): the reference is the last point checked.
        if settled && let Some(last) = self.path.last().copied() {
            self.path.push(PathPoint {
                position: *reference,
                ..last
            });
        }
        self.settled = settled;
        let check = self.certifier.check(&self.path, settled, barrier);
        counts.0 += 1;
        counts.1 += check.evaluations;
        check
    }

    /// The last path predicted checked again, without the margin.
    fn recheck_in_safe_set(
        &self,
        barrier: &dyn Barrier<3>,
        counts: &mut (usize, usize),
    ) -> PathCheck {
        let check = self
            .certifier
            .check_in_safe_set(&self.path, self.settled, barrier);
        counts.1 += check.evaluations;
        check
    }

    /// Predicts and checks the flight to one `reference` (a candidate of the caller's own,
    /// e.g. a CBF QP's correction that slides along a wall).
    pub fn check_reference(
        &mut self,
        reference: &Vector3<f64>,
        predictor: &mut dyn PathPredictor,
        barrier: &dyn Barrier<3>,
    ) -> PathCheck {
        let mut counts = (0, 0);
        self.check(reference, predictor, barrier, &mut counts, Early::Never)
    }

    /// The farthest certified point of the segment from `committed` (whose flight certified:
    /// `base`) towards `operator` (whose flight failed), as its fraction of the segment and
    /// its check (`0` and `base` when nothing beyond `committed` certifies).
    fn search_segment(
        &mut self,
        committed: &Vector3<f64>,
        operator: &Vector3<f64>,
        base: PathCheck,
        predictor: &mut dyn PathPredictor,
        barrier: &dyn Barrier<3>,
        counts: &mut (usize, usize),
    ) -> (f64, PathCheck) {
        let steps = self.certifier.settings.search_steps;
        if steps == 0 || !operator.iter().all(|v| v.is_finite()) {
            return (0.0, base);
        }
        let (mut lo, mut hi) = (0.0, 1.0);
        let mut best = base;
        // From the last search's answer, projected onto this segment (at 60 Hz the boundary
        // hardly moves between ticks: when the committed reference is that answer, the search
        // starts at the committed end, and one or two flights decide in a steady state),
        // stepping outwards or inwards with doubling steps until the boundary is bracketed,
        // then bisection down to the resolution, 2^-steps of the segment.
        let resolution = 0.5f64.powi(steps as i32);
        let segment = operator - committed;
        let mut probe = |f: f64, gate: &mut Self, counts: &mut (usize, usize)| {
            let candidate = committed + segment * f;
            gate.check(&candidate, predictor, barrier, counts, Early::Stop)
        };
        let along = self.last_answer.map_or(0.0, |a| {
            (a - committed).dot(&segment) / segment.norm_squared().max(f64::MIN_POSITIVE)
        });
        let anchor = (along.clamp(0.0, 1.0) / resolution).round() * resolution;
        let mut outwards = true;
        if anchor > 0.0 && anchor < 1.0 {
            let c = probe(anchor, self, counts);
            if c.certified {
                (lo, best) = (anchor, c);
            } else {
                (hi, outwards) = (anchor, false);
            }
        }
        let mut step = resolution;
        while hi - lo > step * (1.0 + 1e-9) {
            let f = if outwards { lo + step } else { hi - step };
            let c = probe(f, self, counts);
            match (c.certified, outwards) {
                (true, true) => (lo, best) = (f, c),
                (false, false) => hi = f,
                (true, false) => {
                    (lo, best) = (f, c);
                    break;
                }
                (false, true) => {
                    hi = f;
                    break;
                }
            }
            step *= 2.0;
        }
        while hi - lo > resolution * (1.0 + 1e-9) {
            let mid = 0.5 * (lo + hi);
            let c = probe(mid, self, counts);
            if c.certified {
                (lo, best) = (mid, c);
            } else {
                hi = mid;
            }
        }
        (lo, best)
    }

    /// Certifies `operator`: unchanged when its flight certifies; else the farthest certified
    /// point of the segment from `committed` (the reference flown now) towards it (searched
    /// from the last answer outwards, then by bisection, to [`PathSettings::search_steps`],
    /// when `committed` itself still certifies; [`GateStatus::Committed`] when
    /// nothing beyond it does), or instead, when nearer the operator's and its own flight
    /// certifies, that answer slid along the boundary towards it ([`PathCertifier::slide`],
    /// at the answer's clearance or the resting target, whichever is more) or the operator's
    /// reference projected out to where the robot could rest ([`PathCertifier::project`], level at the heading its flight
    /// ends with, or the committed reference's flight's when the operator's reference was
    /// refused without a flight) when that is closer to it and its own flight certifies (also
    /// tried, when `committed` fails, before keeping `committed`); else `committed` again
    /// ([`GateStatus::Committed`]) when it was certified when it was chosen
    /// (`committed_certified`: a hold or a start position was not) and its flight from here
    /// still stays in the safe set, margin aside (it was certified with the margin when it was
    /// chosen: the margin is for the model's error, and a robot that strays into it is still
    /// on a safe flight); else the first of `fallbacks` (e.g. where
    /// the robot stops braking now, where it is) that certifies; else
    /// [`GateStatus::NoSafeReference`] with the candidate of the largest slack. A non-finite
    /// operator reference is never certified.
    ///
    /// # Errors
    /// [`FilterError::NonFinite`] when `committed` is not finite.
    pub fn certify(
        &mut self,
        operator: &Vector3<f64>,
        committed: &Vector3<f64>,
        committed_certified: bool,
        fallbacks: &[Vector3<f64>],
        predictor: &mut dyn PathPredictor,
        barrier: &dyn Barrier<3>,
    ) -> Result<GateVerdict, FilterError> {
        if !committed.iter().all(|v| v.is_finite()) {
            return Err(FilterError::NonFinite {
                what: "committed reference",
            });
        }
        let mut counts = (0, 0);
        // The operator's flight is watched for a sure failure (and stopped there) only while
        // the operator's references fail: the watch's reads cost a flight that passes.
        let early = if self.operator_failed {
            Early::Stop
        } else {
            Early::Never
        };
        let op = self.check(operator, predictor, barrier, &mut counts, early);
        self.operator_failed = !op.certified;
        let verdict = |input, status, chosen, counts: (usize, usize)| GateVerdict {
            input,
            status,
            operator: op,
            chosen,
            checks: counts.0,
            evaluations: counts.1,
        };
        if op.certified {
            return Ok(verdict(*operator, GateStatus::Unchanged, op, counts));
        }
        // The attitude the operator's flight ended with (where it came to rest, or where its
        // prediction stopped at the sure failure); none when it was refused unflown.
        let op_end = self.path.last().map(|end| end.rotation);
        let s = &self.certifier.settings;
        let target = s.rest_clearance_m.max(s.max_margin_m) + PROJECTION_EXTRA_M;
        let base = self.check(committed, predictor, barrier, &mut counts, Early::Never);
        let base_end = self.path.last().map(|end| end.rotation);
        // The operator's reference moved out to where the robot could rest: level, at the
        // heading its own flight ended with (else the committed reference's flight's).
        let rest_rotation = op_end.or(base_end).map(|end| level(&end));
        let projected = rest_rotation
            .and_then(|rotation| self.certifier.project(operator, &rotation, target, barrier));
        if base.certified {
            let (lo, best) =
                self.search_segment(committed, operator, base, predictor, barrier, &mut counts);
            let input = committed + (operator - committed) * lo;
            // (A non-finite operator reference leaves nothing to start from.)
            self.last_answer = input.iter().all(|v| v.is_finite()).then_some(input);
            // Two candidates nearer the operator's reference than the segment's answer, the
            // nearer tried first, each flown when its own flight certifies: the operator's
            // reference projected out to where the robot could rest, and the segment's
            // answer slid along the boundary towards it (where the operator pushes into a
            // wall, the segment stops at the wall; a reference deeper in the wall than the
            // field's truncation has no gradient to project along).
            let gap = (input - operator).norm();
            // (Along the level of the segment's answer where that lies deeper inside than a
            // resting place needs: its flight certified, and one to a place beside it at the
            // same clearance differs least from it. Only where the segment is stuck at the
            // committed reference: while it makes way, the straight line towards the
            // operator's reference is the way on, and a slide off it may lead where no
            // straight flight towards the operator's certifies.)
            let slid = rest_rotation
                .filter(|_| lo == 0.0)
                .and_then(|rotation| {
                    let level = self.certifier.clearance(&input, &rotation, barrier);
                    let along = if level.is_finite() {
                        level.max(target)
                    } else {
                        target
                    };
                    self.certifier
                        .slide(&input, operator, &rotation, along, barrier)
                })
                .filter(|w| (w - operator).norm() < gap - PROJECTION_EXTRA_M);
            let mut candidates = [projected.filter(|p| (p - operator).norm() < gap), slid];
            if let [Some(a), Some(b)] = candidates
                && (b - operator).norm() < (a - operator).norm()
            {
                candidates.swap(0, 1);
            }
            for candidate in candidates.into_iter().flatten() {
                let c = self.check(&candidate, predictor, barrier, &mut counts, Early::Stop);
                if c.certified {
                    return Ok(verdict(candidate, GateStatus::Corrected, c, counts));
                }
            }
            return Ok(if lo > 0.0 {
                verdict(input, GateStatus::Corrected, best, counts)
            } else {
                verdict(*committed, GateStatus::Committed, base, counts)
            });
        }
        // A projected reference whose flight certifies is a certified flight from here: it
        // comes before keeping a committed reference that only stays in the safe set.
        if let Some(p) = projected {
            let c = self.check(&p, predictor, barrier, &mut counts, Early::Stop);
            if c.certified {
                return Ok(verdict(p, GateStatus::Corrected, c, counts));
            }
            // (The committed reference's path again, for the recheck below.)
            let _ = self.check(committed, predictor, barrier, &mut counts, Early::Never);
        }
        // (The last path predicted is the committed reference's.) Kept only if it was certified
        // when it was chosen.
        let keep = self.recheck_in_safe_set(barrier, &mut counts);
        if committed_certified && keep.certified {
            return Ok(verdict(*committed, GateStatus::Committed, keep, counts));
        }
        let mut best = (*committed, base);
        for f in fallbacks {
            if !f.iter().all(|v| v.is_finite()) {
                continue;
            }
            let c = self.check(f, predictor, barrier, &mut counts, Early::Never);
            if c.certified {
                return Ok(verdict(*f, GateStatus::Corrected, c, counts));
            }
            if c.min_slack_m > best.1.min_slack_m {
                best = (*f, c);
            }
        }
        Ok(verdict(best.0, GateStatus::NoSafeReference, best.1, counts))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A gatekeeper for a point robot of radius 0.2 m with `settings`.
    fn point_gate(settings: PathSettings) -> Gatekeeper {
        Gatekeeper::new(settings, &[Vector3::zeros()], 0.2).unwrap()
    }

    /// A robot that flies straight at 1 m/s to its reference, sampled every 1 cm.
    fn straight(from: Vector3<f64>) -> impl FnMut(&Vector3<f64>, &mut Vec<PathPoint>) -> bool {
        move |r: &Vector3<f64>, path: &mut Vec<PathPoint>| {
            path.clear();
            let length = (r - from).norm();
            let steps = (length / 0.01).ceil().max(1.0) as usize;
            for k in 0..=steps {
                let s = k as f64 / steps as f64;
                path.push(PathPoint {
                    t_s: s * length,
                    position: from + (r - from) * s,
                    rotation: UnitQuaternion::identity(),
                });
            }
            true
        }
    }

    /// Posts of radius 0.015 m (3 cm thick) on a grid, as a distance field.
    fn posts(p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        let centres = [(1.0, 0.0), (1.0, 0.5), (2.0, 0.25), (2.5, -0.3)];
        let mut best = f64::INFINITY;
        for (x, y) in centres {
            best = best.min(((p.x - x).powi(2) + (p.y - y).powi(2)).sqrt() - 0.015);
        }
        (best.min(0.5), Vector3::zeros())
    }

    #[test]
    fn a_certified_path_keeps_the_margin_everywhere_brute_force() {
        // Random straight paths among thin posts: whenever the check certifies, every
        // point of the path (sampled at 1 mm, far finer than the check reads) keeps the
        // margin; and a path whose finest samples all keep margin + the sampling term is
        // certified (no false alarm beyond the Lipschitz slack).
        let certifier =
            PathCertifier::new(PathSettings::default(), &[Vector3::zeros()], 0.1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut certified, mut refused) = (0, 0);
        let mut path = Vec::new();
        for _ in 0..2000 {
            let from = Vector3::new(
                rng.random_range(-1.0..0.5),
                rng.random_range(-1.0..1.0),
                0.0,
            );
            let to = Vector3::new(rng.random_range(0.5..3.5), rng.random_range(-1.0..1.0), 0.0);
            straight(from)(&to, &mut path);
            let check = certifier.check(&path, true, &posts);
            let length = (to - from).norm();
            let n = (length / 0.001).ceil() as usize;
            let worst = (0..=n)
                .map(|k| {
                    let s = k as f64 / n as f64;
                    posts(&(from + (to - from) * s)).0
                        - 0.1
                        - certifier.settings().margin_at(s * length)
                })
                .fold(f64::INFINITY, f64::min);
            // Where it comes to rest, the rest clearance.
            let rest = posts(&to).0 - 0.1 - certifier.settings().rest_clearance_m;
            if check.certified {
                certified += 1;
                assert!(worst >= -1e-9, "certified, but a point has slack {worst}");
                assert!(rest >= -1e-9, "certified, but it rests with slack {rest}");
            } else {
                refused += 1;
                // Refused only where the finest samples come within the sampling term.
                let between = 0.5 * 3f64.sqrt() * 0.01;
                assert!(
                    worst < between + 1e-3 || rest < between + 1e-3,
                    "refused with slack {worst}, {rest} at rest"
                );
            }
        }
        assert!(certified > 200 && refused > 200, "{certified} {refused}");
    }

    /// [`straight`] as a predictor that offers its samples to a watcher and counts the
    /// samples it made.
    struct Watched {
        from: Vector3<f64>,
        samples: usize,
    }

    impl PathPredictor for Watched {
        fn predict(&mut self, r: &Vector3<f64>, path: &mut Vec<PathPoint>) -> bool {
            straight(self.from)(r, path);
            self.samples += path.len();
            true
        }

        fn predict_watched(
            &mut self,
            r: &Vector3<f64>,
            path: &mut Vec<PathPoint>,
            watch: &mut dyn FnMut(&PathPoint) -> bool,
        ) -> Predicted {
            let mut full = Vec::new();
            straight(self.from)(r, &mut full);
            path.clear();
            for p in full {
                path.push(p);
                self.samples += 1;
                if !watch(&p) {
                    return Predicted::Stopped;
                }
            }
            Predicted::Complete { settled: true }
        }
    }

    #[test]
    fn stopping_a_flight_at_its_sure_failure_changes_no_verdict() {
        // Random robots among thin posts certify a random reference on two ticks (the second
        // from the first's answer, as at 60 Hz), with committed references and fallbacks:
        // the gatekeeper whose predictor stops a flight at its sure failure returns the same
        // reference and status as the one whose predictor flies every flight to its end, and
        // predicts fewer samples.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let settings = PathSettings::default();
        let (mut stopped_total, mut full_total, mut corrected) = (0, 0, 0);
        for _ in 0..1500 {
            let from = Vector3::new(
                rng.random_range(-1.0..0.6),
                rng.random_range(-1.0..1.0),
                0.0,
            );
            let operator =
                Vector3::new(rng.random_range(0.5..3.5), rng.random_range(-1.0..1.0), 0.0);
            let mut committed = from
                + Vector3::new(
                    rng.random_range(-0.2..0.3),
                    rng.random_range(-0.2..0.2),
                    0.0,
                );
            let mut certified_when_chosen = rng.random_bool(0.8);
            let fallbacks = [from];
            let mut full = Gatekeeper::new(settings, &[Vector3::zeros()], 0.1).unwrap();
            let mut early = full.clone();
            for _tick in 0..2 {
                let mut plain = Watched { from, samples: 0 };
                let a = full
                    .certify(
                        &operator,
                        &committed,
                        certified_when_chosen,
                        &fallbacks,
                        &mut |r: &Vector3<f64>, path: &mut Vec<PathPoint>| plain.predict(r, path),
                        &posts,
                    )
                    .unwrap();
                let mut watched = Watched { from, samples: 0 };
                let b = early
                    .certify(
                        &operator,
                        &committed,
                        certified_when_chosen,
                        &fallbacks,
                        &mut watched,
                        &posts,
                    )
                    .unwrap();
                assert_eq!(
                    (a.input, a.status),
                    (b.input, b.status),
                    "from {from} to {operator}"
                );
                assert_eq!(a.operator.certified, b.operator.certified);
                assert_eq!(a.checks, b.checks);
                corrected += usize::from(a.status != GateStatus::Unchanged);
                stopped_total += watched.samples;
                full_total += plain.samples;
                (committed, certified_when_chosen) =
                    (a.input, a.status != GateStatus::NoSafeReference);
            }
        }
        assert!(corrected > 600, "{corrected}");
        // (Straight flights through thin posts fail late: a few per cent fewer here; a
        // quadrotor's flights into a wall stop sooner, see `docs/performance.md`.)
        assert!(
            stopped_total < full_total * 97 / 100,
            "{stopped_total} of {full_total} samples"
        );
    }

    /// Brute force: a path with any sample below the sure-failure floor at its time fails the
    /// check, whatever its first clearance (inside or outside the margin, or the safe set).
    #[test]
    fn a_sample_below_the_floor_fails_the_whole_path() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let certifier =
            PathCertifier::new(PathSettings::default(), &[Vector3::zeros()], 0.1).unwrap();
        let (mut below, mut certified) = (0, 0);
        for _ in 0..3000 {
            let from = Vector3::new(
                rng.random_range(-1.0..1.5),
                rng.random_range(-1.0..1.0),
                0.0,
            );
            let to = Vector3::new(
                rng.random_range(-1.0..3.5),
                rng.random_range(-1.0..1.0),
                0.0,
            );
            let mut path = Vec::new();
            straight(from)(&to, &mut path);
            let clearance = |p: &PathPoint| certifier.clearance(&p.position, &p.rotation, &posts);
            let first = clearance(&path[0]);
            let fails_for_sure = path
                .iter()
                .any(|p| clearance(p) < certifier.certain_failure_floor(first, p.t_s, true) - 1e-9);
            let check = certifier.check(&path, true, &posts);
            if fails_for_sure {
                below += 1;
                assert!(!check.certified, "from {from} to {to}");
            }
            certified += usize::from(check.certified);
        }
        assert!(
            below > 500 && certified > 300,
            "{below} below, {certified} certified"
        );
    }

    /// Brute force: where a robot may rest for sure nowhere, it may rest at no attitude (a box
    /// envelope of 26 points, random references and attitudes among the posts).
    #[test]
    fn a_reference_refused_at_rest_fails_at_every_attitude() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut box_points = Vec::new();
        for i in -1..=1 {
            for j in -1..=1 {
                for k in -1..=1 {
                    if (i, j, k) != (0, 0, 0) {
                        box_points.push(Vector3::new(
                            0.19 * i as f64,
                            0.19 * j as f64,
                            0.12 * k as f64,
                        ));
                    }
                }
            }
        }
        let certifier = PathCertifier::new(PathSettings::default(), &box_points, 0.134).unwrap();
        let rest = certifier.settings().rest_clearance_m;
        let (mut refused, mut resting) = (0, 0);
        for _ in 0..2000 {
            let r = Vector3::new(rng.random_range(0.0..3.0), rng.random_range(-1.5..1.5), 0.0);
            let refused_here = certifier.rest_fails_for_sure(&r, &posts);
            refused += usize::from(refused_here.is_some());
            for _ in 0..20 {
                let q = UnitQuaternion::from_euler_angles(
                    rng.random_range(-0.6..0.6),
                    rng.random_range(-0.6..0.6),
                    rng.random_range(-3.2..3.2),
                );
                let c = certifier.clearance(&r, &q, &posts);
                if let Some(short) = refused_here {
                    assert!(
                        c < rest && c - rest <= short + 1e-12,
                        "{r} {q:?}: {c} {short}"
                    );
                }
                resting += usize::from(c >= rest);
            }
        }
        assert!(
            refused > 30 && resting > 5000,
            "{refused} refused, {resting} resting"
        );
    }

    #[test]
    fn reads_only_where_the_slack_runs_out() {
        let certifier =
            PathCertifier::new(PathSettings::default(), &[Vector3::zeros()], 0.1).unwrap();
        let open = |_: &Vector3<f64>| (0.5, Vector3::zeros());
        let mut path = Vec::new();
        straight(Vector3::zeros())(&Vector3::new(3.0, 0.0, 0.0), &mut path);
        let check = certifier.check(&path, true, &open);
        assert!(check.certified);
        // 301 samples; the slack (about 0.2-0.29 m) covers about 0.12-0.17 m of path each.
        assert!(check.evaluations < 40, "{}", check.evaluations);
        // Not at rest: refused.
        assert!(!certifier.check(&path, false, &open).certified);
        assert!(!certifier.check(&[], true, &open).certified);
    }

    #[test]
    fn the_gate_passes_corrects_commits_and_gives_up() {
        let wall = |p: &Vector3<f64>| ((2.0 - p.x).min(0.5), Vector3::new(-1.0, 0.0, 0.0));
        let mut gate = Gatekeeper::new(PathSettings::default(), &[Vector3::zeros()], 0.2).unwrap();
        let here = Vector3::zeros();
        let mut predictor = straight(here);
        let safe = Vector3::new(1.0, 0.3, 0.0);
        let v = gate
            .certify(&safe, &here, true, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!(
            (v.status, v.input, v.checks),
            (GateStatus::Unchanged, safe, 1)
        );
        // Through the wall: the farthest certified point of the segment, within 2^-6 of its
        // length of the true boundary, which is where the margin at that time runs out.
        let far = Vector3::new(6.0, 0.0, 0.0);
        let v = gate
            .certify(&far, &here, true, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!(v.status, GateStatus::Corrected);
        // Where it may rest: the rest clearance and the sampling term.
        let limit = 2.0 - 0.2 - 0.2 - 0.5 * 3f64.sqrt() * 0.01;
        assert!(
            v.input.x <= limit + 1e-9 && v.input.x > limit - 6.0 / 64.0,
            "{v:?}"
        );
        assert!(v.chosen.certified && !v.operator.certified);
        // The next ticks, each from the last answer (as at 60 Hz, the reference flown now):
        // the boundary is a step or two out, then the committed reference is the boundary
        // and one probe decides: it would rest too close to the wall. It and the operator's
        // reference (beyond the wall, which failed the tick before) are refused without their
        // flights (for a point robot the bound at rest is exact): one flight, the committed
        // reference's (the projection of (6, 0, 0) is out of reach). Bisection took 8 flights
        // a tick.
        let v2 = gate
            .certify(&far, &v.input, true, &[], &mut predictor, &wall)
            .unwrap();
        assert!(v2.checks < 8 && v2.input.x >= v.input.x, "{v2:?}");
        let v3 = gate
            .certify(&far, &v2.input, true, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!((v3.status, v3.checks), (GateStatus::Committed, 1), "{v3:?}");
        assert!(v3.operator.min_slack_m < -4.0 && v3.operator.evaluations == 1);
        assert!(v3.input.x <= limit + 1e-9, "{v3:?}");
        // NaN from the operator: never certified, the committed reference is kept.
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        let v = gate
            .certify(&nan, &safe, true, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!((v.status, v.input), (GateStatus::Committed, safe));
        // The committed reference is now beyond the wall (the map grew): the first fallback
        // that certifies.
        let beyond = Vector3::new(2.5, 0.0, 0.0);
        let stop = Vector3::new(0.5, 0.0, 0.0);
        let v = gate
            .certify(
                &far,
                &beyond,
                true,
                &[Vector3::new(5.0, 0.0, 0.0), stop],
                &mut predictor,
                &wall,
            )
            .unwrap();
        assert_eq!((v.status, v.input), (GateStatus::Corrected, stop));
        // Nothing certifies: the least bad, flagged.
        let boxed = |_: &Vector3<f64>| (-0.5, Vector3::zeros());
        let v = gate
            .certify(&far, &beyond, true, &[stop], &mut predictor, &boxed)
            .unwrap();
        assert_eq!(v.status, GateStatus::NoSafeReference);
        assert!(
            gate.certify(&far, &nan, true, &[], &mut predictor, &wall)
                .is_err()
        );
    }

    #[test]
    fn the_slide_follows_a_wall_to_the_resting_place_nearest_a_deep_reference() {
        // A wall at x = 2 as a TESDF sees it: truncated at ±0.5 m, so 1.5 m inside it the
        // field is flat and the projection finds no way out. The nearest place to (3.5, 1.5)
        // where a point robot of radius 0.2 keeps h − d ≥ 0.22 is (1.58, 1.5).
        let wall = |p: &Vector3<f64>| {
            let h = 2.0 - p.x;
            if h.abs() < 0.5 {
                (h, Vector3::new(-1.0, 0.0, 0.0))
            } else {
                (h.clamp(-0.5, 0.5), Vector3::zeros())
            }
        };
        let mut gate = Gatekeeper::new(PathSettings::default(), &[Vector3::zeros()], 0.2).unwrap();
        let id = UnitQuaternion::identity();
        let operator = Vector3::new(3.5, 1.5, 0.0);
        let nearest = Vector3::new(2.0 - 0.2 - 0.22, 1.5, 0.0);
        let slide = |from: &Vector3<f64>| gate.certifier().slide(from, &operator, &id, 0.22, &wall);
        assert_eq!(gate.certifier().project(&operator, &id, 0.22, &wall), None);
        // From a place near the wall (0.08 m off the boundary): onto it, then along it.
        let by_the_wall = Vector3::new(1.5, 0.0, 0.0);
        let w = slide(&by_the_wall).unwrap();
        assert!((w - nearest).norm() < 1e-9, "{w}");
        // From inside the band: first brought out to the target.
        let w = slide(&Vector3::new(1.9, 0.0, 0.0)).unwrap();
        assert!((w - nearest).norm() < 1e-9, "{w}");
        // From 1.1 m off the wall the straight way on is open: that is the segment's, and
        // the slide stays where it is.
        let off = Vector3::new(0.5, 0.5, 0.0);
        assert_eq!(slide(&off), Some(off));
        // Deep in the wall (flat), or not a point: nowhere.
        assert_eq!(slide(&Vector3::new(3.0, 0.0, 0.0)), None);
        assert_eq!(slide(&Vector3::new(f64::NAN, 0.0, 0.0)), None);
        // The gate flies it from the committed reference by the wall (the robot there). The
        // segment towards the operator's makes its way, and its answer is flown: (1.5625,
        // 0.047), short of the wall at its resolution (2^-6 of the segment: h − d = 0.2375 m
        // there), 2.4 m from the operator's.
        let mut predictor = straight(by_the_wall);
        let first = gate
            .certify(&operator, &by_the_wall, true, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!(first.status, GateStatus::Corrected);
        let answer = Vector3::new(1.5625, 0.046875, 0.0);
        assert!((first.input - answer).norm() < 1e-9, "{first:?}");
        // At the next tick, the robot there, the segment is stuck at the wall: the gate slides
        // at that clearance, to the analytic nearest place at it, (1.5625, 1.5), 1.94 m from
        // the operator's (1.75 cm farther than the nearest resting place).
        let mut predictor = straight(answer);
        let v = gate
            .certify(&operator, &answer, true, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!(v.status, GateStatus::Corrected);
        let at_its_level = Vector3::new(1.5625, 1.5, 0.0);
        assert!((v.input - at_its_level).norm() < 1e-9, "{v:?}");
        let by_the_wall = answer;
        // Its flight, brute force at 1 mm: the start's margin everywhere.
        for k in 0..=1000 {
            let x = by_the_wall + (v.input - by_the_wall) * (f64::from(k) / 1000.0);
            assert!(wall(&x).0 - 0.2 >= 0.1 - 1e-9, "{x}");
        }
        // Without the slide: the segment's answer.
        let mut no_slide = point_gate(PathSettings {
            slide_steps: 0,
            ..PathSettings::default()
        });
        let v0 = no_slide
            .certify(&operator, &by_the_wall, true, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!(v0.status, GateStatus::Committed, "{v0:?}");
        assert!(
            (v0.input - operator).norm() > (v.input - operator).norm() + 0.4,
            "{v0:?}"
        );
    }

    #[test]
    fn a_slide_ends_where_the_robot_could_rest_and_never_farther_brute_force() {
        // Random starts and goals among the thin posts and a wall (truncated): wherever a
        // slide ends, a robot resting there keeps the target clearance (checked on the
        // field itself), and a slide from a resting place ends no farther from the goal.
        let value = |q: &Vector3<f64>| posts(q).0.min((3.0 - q.x).clamp(-0.5, 0.5));
        let field = |p: &Vector3<f64>| {
            // The gradient by central differences (0 where the field is flat).
            let e = 1e-6;
            let g = Vector3::new(
                value(&(p + Vector3::x() * e)) - value(&(p - Vector3::x() * e)),
                value(&(p + Vector3::y() * e)) - value(&(p - Vector3::y() * e)),
                0.0,
            ) / (2.0 * e);
            (value(p), g)
        };
        let certifier =
            PathCertifier::new(PathSettings::default(), &[Vector3::zeros()], 0.05).unwrap();
        let id = UnitQuaternion::identity();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut ended, mut slid) = (0, 0);
        for _ in 0..4000 {
            let from = Vector3::new(
                rng.random_range(-1.0..2.8),
                rng.random_range(-1.0..1.0),
                0.0,
            );
            let to = Vector3::new(
                rng.random_range(-1.0..4.0),
                rng.random_range(-1.0..1.0),
                0.0,
            );
            let Some(w) = certifier.slide(&from, &to, &id, 0.1, &field) else {
                continue;
            };
            ended += 1;
            assert!(value(&w) - 0.05 >= 0.1 - 1e-9, "{from} -> {to}: {w}");
            if value(&from) - 0.05 >= 0.1 {
                assert!(
                    (w - to).norm() <= (from - to).norm() + 1e-9,
                    "{from} -> {to}: {w}"
                );
                slid += usize::from((w - from).norm() > 0.01);
            }
        }
        assert!(ended > 3000 && slid > 100, "{ended} {slid}");
    }

    #[test]
    fn a_reference_in_the_wall_is_projected_to_the_nearest_resting_place() {
        // A wall at x = 2 (an exact distance field, truncated at 0.5 m outside it as a TESDF
        // is). The nearest place to (2.5, 1) where a point robot of radius 0.2 keeps h − d ≥
        // 0.22 is (1.58, 1): the analytic projection onto the half-space x ≤ 2 − 0.2 − 0.22.
        let wall = |p: &Vector3<f64>| ((2.0 - p.x).min(0.5), Vector3::new(-1.0, 0.0, 0.0));
        let mut gate = Gatekeeper::new(PathSettings::default(), &[Vector3::zeros()], 0.2).unwrap();
        let here = Vector3::zeros();
        let operator = Vector3::new(2.5, 1.0, 0.0);
        let nearest = Vector3::new(2.0 - 0.2 - 0.22, 1.0, 0.0);
        let id = UnitQuaternion::identity();
        let p = gate
            .certifier()
            .project(&operator, &id, 0.22, &wall)
            .unwrap();
        assert!((p - nearest).norm() < 1e-9, "{p}");
        // Already clear: nothing to do; 1.5 m deep: out of reach of 4 steps of 0.25 m.
        assert_eq!(gate.certifier().project(&here, &id, 0.22, &wall), None);
        let deep = Vector3::new(3.5, 0.0, 0.0);
        assert_eq!(gate.certifier().project(&deep, &id, 0.22, &wall), None);
        // Not a point: nothing (the wall's `min` would hide the NaN from the barrier).
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        assert_eq!(gate.certifier().project(&nan, &id, 0.22, &wall), None);
        // Flat (deep in unknown space): no direction.
        let flat = |_: &Vector3<f64>| (-0.5, Vector3::zeros());
        assert_eq!(gate.certifier().project(&here, &id, 0.22, &flat), None);
        // The gate flies it: closer to the operator's than the segment's answer, whose
        // point (1.58, 0.63) is 0.99 m from it.
        let mut predictor = straight(here);
        let v = gate
            .certify(&operator, &here, true, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!(v.status, GateStatus::Corrected);
        assert!((v.input - nearest).norm() < 1e-9, "{v:?}");
        // Brute force: the straight flight to it keeps the start's margin, 1 mm steps.
        for k in 0..=1000 {
            let x = v.input * (f64::from(k) / 1000.0);
            assert!(wall(&x).0 - 0.2 >= 0.1, "{x}");
        }
        // A post on the way to the projected reference (but not on the segment): its flight
        // fails, so the segment's answer is flown (the segment makes its way: no slide).
        let post = |p: &Vector3<f64>| {
            let d = ((p.x - 0.79).powi(2) + (p.y - 0.5).powi(2)).sqrt() - 0.015;
            let (w, g) = wall(p);
            if d < w {
                let n = Vector3::new(p.x - 0.79, p.y - 0.5, 0.0);
                (d.min(0.5), n / n.norm().max(1e-12))
            } else {
                (w, g)
            }
        };
        let v = gate
            .certify(&operator, &here, true, &[], &mut predictor, &post)
            .unwrap();
        assert_eq!(v.status, GateStatus::Corrected);
        let direction = operator.normalize();
        assert!(
            (v.input - direction * v.input.norm()).norm() < 1e-9,
            "{v:?}"
        );
        // With no projection steps, the segment's answer; at the next ticks (the robot at the
        // reference flown), the segment creeps to the wall's resting clearance and, stuck
        // there, the answer slides along the wall to the operator's y.
        let mut slide_only = point_gate(PathSettings {
            projection_steps: 0,
            ..PathSettings::default()
        });
        let first = slide_only
            .certify(&operator, &here, true, &[], &mut predictor, &wall)
            .unwrap();
        assert!(
            (first.input - direction * first.input.norm()).norm() < 1e-9,
            "{first:?}"
        );
        let mut flown = first.input;
        for _ in 0..10 {
            let mut from_there = straight(flown);
            flown = slide_only
                .certify(&operator, &flown, true, &[], &mut from_there, &wall)
                .unwrap()
                .input;
        }
        assert!((flown.y - operator.y).abs() < 1e-9, "{flown}");
        assert!((flown.x - nearest.x).abs() < 0.03, "{flown}");
        // With neither, the segment's answer.
        let mut segment_only = point_gate(PathSettings {
            projection_steps: 0,
            slide_steps: 0,
            ..PathSettings::default()
        });
        let v = segment_only
            .certify(&operator, &here, true, &[], &mut predictor, &wall)
            .unwrap();
        assert!(
            (v.input - direction * v.input.norm()).norm() < 1e-9,
            "{v:?}"
        );
    }

    #[test]
    fn inside_the_margin_the_robot_may_move_away_but_not_closer_or_park() {
        // A wall at x = 2 (truncated field), offset 0.2: the robot at x = 1.75 has a
        // clearance of 0.05, inside the 0.1 m margin.
        let wall = |p: &Vector3<f64>| ((2.0 - p.x).min(0.5), Vector3::new(-1.0, 0.0, 0.0));
        let certifier =
            PathCertifier::new(PathSettings::default(), &[Vector3::zeros()], 0.2).unwrap();
        let here = Vector3::new(1.75, 0.0, 0.0);
        let mut path = Vec::new();
        let mut fly = |to: Vector3<f64>| {
            straight(here)(&to, &mut path);
            certifier.check(&path, true, &wall).certified
        };
        assert!(fly(Vector3::new(1.0, 0.0, 0.0)), "away");
        // Along the wall, the flight is no closer but ends where the vehicle may not park.
        assert!(
            !fly(Vector3::new(1.75, 1.0, 0.0)),
            "along, parking within the rest clearance"
        );
        assert!(fly(Vector3::new(1.55, 1.0, 0.0)), "along and out");
        // Closer: at most 0.1 m/s of approach, not below the floor... and this is beyond it.
        assert!(
            !fly(Vector3::new(1.78, 0.0, 0.0)),
            "closer, below the floor"
        );
        // Outside the safe set (the map grew past it): only a flight that ends clearer.
        let inside = Vector3::new(1.9, 0.0, 0.0);
        let mut back = Vec::new();
        straight(inside)(&Vector3::new(1.5, 0.0, 0.0), &mut back);
        assert!(certifier.check(&back, true, &wall).certified, "recovers");
        straight(inside)(&Vector3::new(1.9, 0.5, 0.0), &mut back);
        assert!(
            !certifier.check(&back, true, &wall).certified,
            "stays outside"
        );
        // Deep in unknown space (a flat field): nothing certifies.
        let unknown = |_: &Vector3<f64>| (-0.5, Vector3::zeros());
        assert!(!certifier.check(&back, true, &unknown).certified);
    }

    #[test]
    fn only_a_reference_certified_when_chosen_is_kept() {
        // The robot 0.05 m from a wall (inside the margin and the rest clearance), flying to
        // where it is: that flight stays in the safe set but does not certify.
        let wall = |p: &Vector3<f64>| ((2.0 - p.x).min(0.5), Vector3::new(-1.0, 0.0, 0.0));
        let here = Vector3::new(1.75, 0.0, 0.0);
        let far = Vector3::new(6.0, 0.0, 0.0);
        let mut predictor = straight(here);
        let mut gate = Gatekeeper::new(PathSettings::default(), &[Vector3::zeros()], 0.2).unwrap();
        let v = gate
            .certify(&far, &here, true, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!((v.status, v.input), (GateStatus::Committed, here));
        // A hold or a start position was never certified: not kept.
        let v = gate
            .certify(&far, &here, false, &[], &mut predictor, &wall)
            .unwrap();
        assert_eq!(v.status, GateStatus::NoSafeReference);
        // With a fallback that moves away, that one.
        let away = Vector3::new(1.4, 0.0, 0.0);
        let v = gate
            .certify(&far, &here, false, &[away], &mut predictor, &wall)
            .unwrap();
        assert_eq!((v.status, v.input), (GateStatus::Corrected, away));
    }

    #[test]
    fn a_path_with_a_non_finite_point_never_certifies() {
        let certifier =
            PathCertifier::new(PathSettings::default(), &[Vector3::zeros()], 0.1).unwrap();
        // A barrier that says 0.5 (free) even at NaN, as `min`-based closures do.
        let lenient = |p: &Vector3<f64>| (0.5f64.min(p.x), Vector3::zeros());
        let mut path = Vec::new();
        straight(Vector3::new(0.6, 0.0, 0.0))(&Vector3::new(1.0, 0.0, 0.0), &mut path);
        assert!(certifier.check(&path, true, &lenient).certified);
        path[3].position.y = f64::NAN;
        assert!(!certifier.check(&path, true, &lenient).certified);
    }

    #[test]
    fn a_barrier_that_is_not_finite_at_the_start_never_certifies() {
        let certifier =
            PathCertifier::new(PathSettings::default(), &[Vector3::zeros()], 0.1).unwrap();
        // Free (h = 2 - x) everywhere but at the start of the path, where it is NaN or ±∞.
        for at_start in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let barrier = move |p: &Vector3<f64>| {
                let h = if p.norm() < 1e-12 {
                    at_start
                } else {
                    2.0 - p.x
                };
                (h, Vector3::new(-1.0, 0.0, 0.0))
            };
            let mut path = Vec::new();
            straight(Vector3::zeros())(&Vector3::new(0.5, 0.0, 0.0), &mut path);
            let with_margin = certifier.check(&path, true, &barrier);
            assert!(!with_margin.certified, "{at_start}: {with_margin:?}");
            let in_safe_set = certifier.check_in_safe_set(&path, true, &barrier);
            assert!(!in_safe_set.certified, "{at_start}: {in_safe_set:?}");
            // Nor through the gatekeeper, watched or not (its second tick watches the
            // operator's flight, since the first failed).
            let mut gate =
                Gatekeeper::new(PathSettings::default(), &[Vector3::zeros()], 0.1).unwrap();
            for _ in 0..2 {
                let v = gate
                    .certify(
                        &Vector3::new(0.5, 0.0, 0.0),
                        &Vector3::zeros(),
                        true,
                        &[],
                        &mut straight(Vector3::zeros()),
                        &barrier,
                    )
                    .unwrap();
                assert!(!v.operator.certified, "{at_start}: {v:?}");
                assert_ne!(v.status, GateStatus::Unchanged);
            }
        }
    }

    #[test]
    fn settings_are_validated() {
        assert!(PathSettings::default().validate().is_ok());
        for bad in [
            PathSettings {
                margin_m: -0.1,
                ..PathSettings::default()
            },
            PathSettings {
                max_margin_m: 0.05,
                ..PathSettings::default()
            },
            PathSettings {
                lipschitz: 0.5,
                ..PathSettings::default()
            },
            PathSettings {
                search_steps: 31,
                ..PathSettings::default()
            },
            PathSettings {
                projection_steps: 31,
                ..PathSettings::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        assert!(PathCertifier::new(PathSettings::default(), &[], 0.1).is_err());
        assert!(
            PathCertifier::new(PathSettings::default(), &[Vector3::zeros()], f64::NAN).is_err()
        );
    }
}
