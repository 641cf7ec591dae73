//! The on-board part of the system: what a robot runs between its operator and its position
//! controller. It takes the state estimate and the barrier (built from the robot's own
//! sensors) and turns each operator reference into the reference to fly, or into a hold.

use cbf_filter::{FilterSettings, FilterStatus};
use mav_model::{PositionReference, PredictorStart};
use nalgebra::Vector3;

use crate::certifier::{Certifier, FilterModel, TrajectorySettings};
use crate::estimation::{EstimatorHealth, StateEstimate};
use crate::{Perception, PipelineError, VehicleExtent};

/// Where the filter's noise bound `ε` comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub enum MarginSource {
    /// A fixed bound in metres (the paper: 0.1 m in simulation).
    Fixed(f64),
    /// The online identifier's residual quantile (see `mav_model::ClosedLoopIdentifier`).
    Identified,
}

/// Why the fail-safe held the vehicle at a filter tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FailSafe {
    /// The filter found no input satisfying every constraint.
    Infeasible,
    /// The estimator's health said the state cannot be trusted (or there is none).
    EstimatorUntrusted,
    /// The state estimate was older than `max_state_age_s`.
    StateStale,
    /// The map was older than `max_map_age_s`.
    MapStale,
}

/// Settings of a [`SafetyPipeline`]. `Default`: references certified by the flight they
/// cause ([`FilterModel::Trajectory`] with [`TrajectorySettings::default`]: the RMF-Owl's
/// closed loop, 0.1 m of margin growing to 0.2 m along the predicted path, a sliding CBF QP
/// candidate within 0.2 m of the vehicle), 26 envelope points on the RMF-Owl's body box, a
/// state at most 0.1 s and a map at most 0.5 s old. The paper's filter is `filter_model:
/// FilterModel::Position` (3-state model at 6 Hz, `ε = 0.1 m`, `p₁ = 0.45`, `p₂ = 10⁻³`, here
/// with 4 refinements, references within `max_reference_step_m` (0.2 m) of the vehicle and
/// `settle_margin_m` (0.1 m) inside the safe set).
#[derive(Clone, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct PipelineSettings {
    /// The filter; `None` passes the operator's references through (the filter still runs in
    /// the shadow, so its verdicts can be counted).
    #[cfg_attr(feature = "serde", serde(with = "or_off"))]
    pub filter: Option<FilterSettings>,
    /// The closed-loop model the filter certifies with.
    pub filter_model: FilterModel,
    /// The flight prediction and margins of [`FilterModel::Trajectory`].
    pub trajectory: TrajectorySettings,
    /// Filter ticks between an identification sample and the state it predicts (1 for
    /// [`FilterModel::Position`], the horizon in ticks for [`FilterModel::Lookahead`]).
    pub identification_lag_ticks: usize,
    /// Largest distance of a certified reference from the vehicle per axis, m.
    pub max_reference_step_m: f64,
    /// Where `ε` comes from.
    pub margin: MarginSource,
    /// How the vehicle's size enters.
    pub extent: VehicleExtent,
    /// The vehicle's body box (x, y, z), m.
    pub body_box_m: Vector3<f64>,
    /// Hold when the state estimate is older than this, s.
    pub max_state_age_s: f64,
    /// Hold when the barrier's newest data is older than this, s.
    pub max_map_age_s: f64,
    /// The certified reference must itself be a safe place to hold: `h − d ≥` this at every
    /// envelope point placed at the reference, m ([`cbf_filter::SettleConstraint`]). The CBF
    /// condition alone speaks of the next state only and certifies references beyond a wall;
    /// a vehicle that holds one (its estimator lost track or went stale) flies into the wall.
    /// The margin yields to the CBF condition where both cannot hold (a gap narrower than the
    /// envelope plus twice the margin), down to 0: a certified reference is always in the
    /// safe set. `None` is the paper's filter.
    #[cfg_attr(feature = "serde", serde(with = "or_off"))]
    pub settle_margin_m: Option<f64>,
}

impl Default for PipelineSettings {
    fn default() -> Self {
        Self {
            filter: Some(FilterSettings {
                max_refinements: 4,
                ..FilterSettings::default()
            }),
            filter_model: FilterModel::Trajectory,
            trajectory: TrajectorySettings::default(),
            identification_lag_ticks: 1,
            max_reference_step_m: 0.2,
            margin: MarginSource::Fixed(0.1),
            extent: VehicleExtent::default(),
            body_box_m: Vector3::from(mav_model::RMF_OWL_BODY_BOX_M),
            max_state_age_s: 0.1,
            max_map_age_s: 0.5,
            settle_margin_m: Some(0.1),
        }
    }
}

/// An `Option` in a configuration file: the value, or the string `"off"` for `None` (which TOML
/// cannot otherwise say). `PipelineSettings::filter` is the filter's settings as a table or
/// `"off"`; `PipelineSettings::settle_margin_m` a margin in metres or `"off"` (the paper's
/// filter).
#[cfg(feature = "serde")]
mod or_off {
    use std::fmt;
    use std::marker::PhantomData;

    use serde::de::{self, IntoDeserializer, MapAccess, Visitor};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub(super) fn serialize<T: Serialize, S: Serializer>(
        value: &Option<T>,
        serializer: S,
    ) -> Result<S::Ok, S::Error> {
        match value {
            Some(v) => v.serialize(serializer),
            None => serializer.serialize_str("off"),
        }
    }

    /// Hands every form but the string `"off"` to `T` (so its own errors, an unknown key of a
    /// table for one, reach the user unchanged).
    struct OrOff<T>(PhantomData<T>);

    impl<'de, T: Deserialize<'de>> Visitor<'de> for OrOff<T> {
        type Value = Option<T>;

        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a value or \"off\"")
        }

        fn visit_str<E: de::Error>(self, v: &str) -> Result<Self::Value, E> {
            if v == "off" {
                Ok(None)
            } else {
                T::deserialize(v.into_deserializer()).map(Some)
            }
        }

        fn visit_bool<E: de::Error>(self, v: bool) -> Result<Self::Value, E> {
            T::deserialize(v.into_deserializer()).map(Some)
        }

        fn visit_f64<E: de::Error>(self, v: f64) -> Result<Self::Value, E> {
            T::deserialize(v.into_deserializer()).map(Some)
        }

        fn visit_i64<E: de::Error>(self, v: i64) -> Result<Self::Value, E> {
            T::deserialize(v.into_deserializer()).map(Some)
        }

        fn visit_u64<E: de::Error>(self, v: u64) -> Result<Self::Value, E> {
            T::deserialize(v.into_deserializer()).map(Some)
        }

        fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
            T::deserialize(de::value::MapAccessDeserializer::new(map)).map(Some)
        }
    }

    pub(super) fn deserialize<'de, T: Deserialize<'de>, D: Deserializer<'de>>(
        deserializer: D,
    ) -> Result<Option<T>, D::Error> {
        deserializer.deserialize_any(OrOff(PhantomData))
    }
}

/// What the pipeline made of one operator reference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    /// The reference to send to the position controller.
    pub applied_w: Vector3<f64>,
    /// The heading to send with it (the operator's, or the last one sent while the
    /// fail-safe holds), rad.
    pub applied_yaw_rad: f64,
    /// The filter's verdict (`None` without a state estimate).
    pub status: Option<FilterStatus>,
    /// Why the vehicle is held, if it is.
    pub fail_safe: Option<FailSafe>,
    /// `min h − d` over the envelope at the estimated state, m (NaN without an estimate).
    pub h_m: f64,
    /// `min h − d` over the envelope at the operator's reference, m.
    pub teleop_h_m: f64,
    /// `min h − d` over the envelope at the applied reference, m.
    pub applied_h_m: f64,
    /// Whether the operator's reference violated the CBF condition (robust margin included).
    pub teleop_violates_cbf: bool,
    /// Whether the applied reference is certified (the filter found it feasible and applied
    /// it, or it needed no change).
    pub certified: bool,
}

/// The perceptive safety filter between an operator and a position controller.
///
/// Feed the estimator and the perception with the robot's sensor data as it comes (they are
/// yours: any [`StateEstimator`](crate::StateEstimator) and [`Perception`]); at each filter
/// tick call [`certify`](Self::certify) with the operator's reference and send
/// [`Decision::applied_w`] to the controller.
///
/// ```
/// use nalgebra::{Isometry3, Vector3};
/// use teleop_safety::{
///     EstimatorHealth, MappedPerception, Perception, PerceptionSettings, PipelineSettings,
///     PositionReference, SafetyPipeline, StateEstimate,
/// };
///
/// // The map knows only the free take-off area around the start.
/// let start = Vector3::new(0.0, 0.0, 1.0);
/// let mut perception = MappedPerception::new(&start, PerceptionSettings::default())?;
/// // Each reference is certified by the flight it causes (the default).
/// let mut pipeline = SafetyPipeline::new(PipelineSettings::default())?;
/// let estimate = StateEstimate {
///     position_w: start,
///     velocity_w: Vector3::zeros(),
///     q_w_b: Default::default(),
///     acceleration_w: None,
///     based_on_s: 0.0,
/// };
/// // A step inside the known free space flies as asked, bit for bit...
/// let near = PositionReference::new(start + Vector3::new(0.4, 0.0, 0.0), 0.0);
/// let d = pipeline.certify(0.0, &near, Some(&estimate), &EstimatorHealth::Trusted, &mut perception)?;
/// assert_eq!(d.applied_w, near.position_w);
/// // ...a reference into unknown space is not.
/// let far = PositionReference::new(start + Vector3::new(3.0, 0.0, 0.0), 0.0);
/// let d = pipeline.certify(0.1, &far, Some(&estimate), &EstimatorHealth::Trusted, &mut perception)?;
/// // It stops at the farthest point it can reach and stop at inside the known take-off area.
/// assert!((d.applied_w - start).norm() < 1.2);
/// assert!(d.teleop_h_m < 0.0 && d.applied_h_m >= 0.0);
/// # Ok::<(), teleop_safety::PipelineError>(())
/// ```
pub struct SafetyPipeline {
    certifier: Certifier,
    settings: PipelineSettings,
    last_applied: Option<Vector3<f64>>,
    last_yaw_rad: Option<f64>,
    /// Whether `last_applied` was certified when it was applied (a hold, a start position or
    /// an infeasible tick's fallback was not).
    last_certified: bool,
    /// Whether the last tick was a map-stale or infeasible hold: its reference
    /// (`last_applied`) is then where the hold stays.
    holding: bool,
}

impl SafetyPipeline {
    /// A pipeline with the given settings.
    ///
    /// # Errors
    /// [`PipelineError::InvalidSetting`] for a non-positive step bound, age limit or body box,
    /// a negative fixed `ε`, and the filter's own settings errors.
    pub fn new(settings: PipelineSettings) -> Result<Self, PipelineError> {
        for (name, value) in [
            ("max_reference_step_m", settings.max_reference_step_m),
            ("max_state_age_s", settings.max_state_age_s),
            ("max_map_age_s", settings.max_map_age_s),
            ("body_box_m", settings.body_box_m.min()),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(PipelineError::InvalidSetting {
                    name,
                    value,
                    requirement: "finite and > 0",
                });
            }
        }
        if let MarginSource::Fixed(eps) = settings.margin
            && !(eps.is_finite() && eps >= 0.0)
        {
            return Err(PipelineError::InvalidSetting {
                name: "margin",
                value: eps,
                requirement: "finite and >= 0",
            });
        }
        if let Some(m) = settings.settle_margin_m
            && !(m.is_finite() && m >= 0.0)
        {
            return Err(PipelineError::InvalidSetting {
                name: "settle_margin_m",
                value: m,
                requirement: "finite and >= 0",
            });
        }
        let (points, d) = settings.extent.points(&(settings.body_box_m / 2.0));
        let filter_settings = FilterSettings {
            margin_m: d,
            ..settings.filter.unwrap_or_default()
        };
        Ok(Self {
            certifier: Certifier::new(
                settings.filter_model,
                filter_settings,
                settings.margin,
                settings.identification_lag_ticks,
                points,
                settings.settle_margin_m,
                &settings.trajectory,
            )?,
            settings,
            last_applied: None,
            last_yaw_rad: None,
            last_certified: false,
            holding: false,
        })
    }

    /// The position and heading to hold while there is no state estimate yet (e.g. where the
    /// vehicle was put down); afterwards the pipeline holds its last applied reference.
    #[must_use]
    pub fn with_hold(mut self, position_w: Vector3<f64>, yaw_rad: f64) -> Self {
        self.last_applied = Some(position_w);
        self.last_yaw_rad = Some(yaw_rad);
        self
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &PipelineSettings {
        &self.settings
    }

    /// Certifies the operator's reference at time `t_s`, given the newest state estimate and
    /// its health, against the barrier of `perception` (first brought up to date around the
    /// reference: [`Perception::prepare_reads`]). Holds the last applied reference when
    /// the estimate is untrusted or stale; holds the vehicle where it believed it was when the
    /// hold began when the map is stale; when the filter is infeasible, flies its
    /// least-violating input if that is clearer of the unsafe set than the hold, else holds;
    /// without any estimate it holds the last applied reference (or the one given to
    /// [`with_hold`](Self::with_hold); the operator's reference when the filter is off).
    ///
    /// # Errors
    /// A filter or identification error on non-finite data; [`PipelineError::NothingToHold`]
    /// without an estimate, a previous reference or a hold position. Infeasible ticks are not
    /// errors.
    pub fn certify(
        &mut self,
        t_s: f64,
        reference: &PositionReference,
        estimate: Option<&StateEstimate>,
        health: &EstimatorHealth,
        perception: &mut dyn Perception,
    ) -> Result<Decision, PipelineError> {
        let filtering = self.settings.filter.is_some();
        // A reference with a non-finite coordinate says nothing of where to go: it is held as
        // a request to hold (the last reference handed on), filtered or not; a non-finite
        // heading keeps the last one.
        let finite_reference = reference.position_w.iter().all(|x| x.is_finite());
        let reference = &PositionReference::new(
            if finite_reference {
                reference.position_w
            } else {
                match (self.last_applied, estimate.filter(|e| e.is_finite())) {
                    (Some(last), _) => last,
                    (None, Some(e)) => e.position_w,
                    (None, None) => return Err(PipelineError::NothingToHold),
                }
            },
            if reference.yaw_rad.is_finite() {
                reference.yaw_rad
            } else {
                self.last_yaw_rad
                    .or(estimate
                        .filter(|e| e.is_finite())
                        .map(|e| e.q_w_b.euler_angles().2))
                    .unwrap_or(0.0)
            },
        );
        let reference_w = &reference.position_w;
        // A hold keeps the heading (the operator's is as uncertified as the rest of it).
        let held_yaw = self.last_yaw_rad.unwrap_or(reference.yaw_rad);
        // A non-finite estimate is no estimate.
        let Some(estimate) = estimate.filter(|e| e.is_finite()) else {
            let applied = match (filtering, self.last_applied) {
                (false, _) => *reference_w,
                (true, Some(last)) => last,
                (true, None) => return Err(PipelineError::NothingToHold),
            };
            let fail_safe = filtering.then_some(FailSafe::EstimatorUntrusted);
            let yaw = if fail_safe.is_some() {
                held_yaw
            } else {
                reference.yaw_rad
            };
            // Holding the last reference keeps its certification; the operator's unfiltered
            // reference has none.
            self.last_certified &= filtering && self.last_applied == Some(applied);
            self.last_applied = Some(applied);
            self.last_yaw_rad = Some(yaw);
            return Ok(Decision {
                applied_w: applied,
                applied_yaw_rad: yaw,
                status: None,
                fail_safe,
                h_m: f64::NAN,
                teleop_h_m: f64::NAN,
                applied_h_m: f64::NAN,
                teleop_violates_cbf: false,
                certified: false,
            });
        };
        // Without a heading held yet, a hold keeps the estimated one.
        let held_yaw = self
            .last_yaw_rad
            .unwrap_or_else(|| estimate.q_w_b.euler_angles().2);
        // The barrier is read around the vehicle and around the reference: a perception that
        // keeps part of itself out of date brings the reference's part up to date first.
        perception.prepare_reads(reference_w);
        let perception: &dyn Perception = perception;
        let state = estimate.as_vehicle_state();
        let verdict = if self.certifier.predicts_paths() {
            let start = PredictorStart {
                position_w: estimate.position_w,
                velocity_w: estimate.velocity_w,
                q_w_b: estimate.q_w_b,
                acceleration_w: estimate.acceleration_w,
            };
            let committed = self.last_applied.unwrap_or(estimate.position_w);
            self.certifier.certify_path(
                &start,
                reference,
                &committed,
                self.last_certified,
                perception,
                self.settings.max_reference_step_m,
            )?
        } else {
            self.certifier.certify(
                &state,
                reference_w,
                perception,
                self.settings.max_reference_step_m,
            )?
        };
        let map_age = perception.last_update_s().map(|t| t_s - t);
        let reason = if *health != EstimatorHealth::Trusted {
            Some(FailSafe::EstimatorUntrusted)
        // A NaN age (a NaN time) is stale.
        } else if (t_s - estimate.based_on_s).is_nan()
            || t_s - estimate.based_on_s > self.settings.max_state_age_s
        {
            Some(FailSafe::StateStale)
        } else if map_age.is_some_and(|a| a.is_nan() || a > self.settings.max_map_age_s) {
            Some(FailSafe::MapStale)
        } else if matches!(verdict.status, FilterStatus::Infeasible { .. }) {
            Some(FailSafe::Infeasible)
        } else {
            None
        };
        // A map-stale or infeasible hold holds where the vehicle believed it was when the hold
        // began; re-reading the estimate every tick would chase the vehicle's own drift.
        let hold = match (self.holding, self.last_applied) {
            (true, Some(latched)) => latched,
            _ => estimate.position_w,
        };
        let (applied, fail_safe) = match (filtering, reason) {
            (false, _) => (*reference_w, None),
            // Infeasible: no reference meets every condition. The filter's least-violating one
            // leads towards where they can be met again (out of a corner the map grew into);
            // fly it when it is clearer of the unsafe set than the hold, else hold.
            (true, Some(FailSafe::Infeasible)) => {
                if self.certifier.envelope_h(&verdict.input, perception)
                    > self.certifier.envelope_h(&hold, perception)
                {
                    // The hold moves with it (it is the last reference flown), not staying
                    // at a point the vehicle has left.
                    (verdict.input, Some(FailSafe::Infeasible))
                } else {
                    (hold, Some(FailSafe::Infeasible))
                }
            }
            // An estimate that cannot be trusted cannot say where to hold: keep the last
            // reference sent (certified with a trusted estimate, or the hold or recovery that
            // followed it), as the position controller keeps flying on its own state. A later
            // hold latches anew (the estimate may have jumped meanwhile).
            (true, Some(r @ (FailSafe::EstimatorUntrusted | FailSafe::StateStale))) => {
                (self.last_applied.unwrap_or(estimate.position_w), Some(r))
            }
            // Map stale: hold.
            (true, Some(r)) => (hold, Some(r)),
            (true, None) => (verdict.input, None),
        };
        self.holding = matches!(fail_safe, Some(FailSafe::MapStale | FailSafe::Infeasible));
        self.certifier.record(&state, &applied)?;
        let yaw = if fail_safe.is_some() {
            held_yaw
        } else {
            reference.yaw_rad
        };
        let certified = filtering && fail_safe.is_none() && verdict.status.is_certified();
        // The last reference held again (an untrusted or stale estimate) keeps its
        // certification; any other hold or fallback has none.
        let kept = self.last_applied == Some(applied)
            && matches!(
                fail_safe,
                Some(FailSafe::EstimatorUntrusted | FailSafe::StateStale)
            );
        self.last_certified = certified || (kept && self.last_certified);
        self.last_applied = Some(applied);
        self.last_yaw_rad = Some(yaw);
        Ok(Decision {
            applied_w: applied,
            applied_yaw_rad: yaw,
            status: Some(verdict.status),
            fail_safe,
            h_m: verdict.h_m,
            teleop_h_m: self.certifier.envelope_h(reference_w, perception),
            applied_h_m: self.certifier.envelope_h(&applied, perception),
            teleop_violates_cbf: verdict.teleop_unsafe,
            certified,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cbf_filter::Barrier;
    use nalgebra::UnitQuaternion;

    /// Free space is the ball of radius `r` around the origin, as a truncated distance field
    /// sees it (`h = r − |p|` within ±0.5, flat beyond); `stale_after_s`: the map's newest
    /// data is from time 0 and ages from then on.
    struct Ball {
        r: f64,
        fresh: bool,
    }

    impl Barrier<3> for Ball {
        fn value_and_gradient(&self, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
            let n = p.norm();
            let h = self.r - n;
            if h.abs() >= 0.5 || n == 0.0 {
                (h.clamp(-0.5, 0.5), Vector3::zeros())
            } else {
                (h, -p / n)
            }
        }
    }

    impl Perception for Ball {
        fn last_update_s(&self) -> Option<f64> {
            Some(if self.fresh { f64::INFINITY } else { 0.0 })
        }
    }

    fn r(p: Vector3<f64>) -> PositionReference {
        PositionReference::new(p, 0.0)
    }

    fn at(p: Vector3<f64>, t_s: f64) -> StateEstimate {
        StateEstimate {
            position_w: p,
            velocity_w: Vector3::zeros(),
            q_w_b: UnitQuaternion::identity(),
            acceleration_w: None,
            based_on_s: t_s,
        }
    }

    /// `min h − d` over the default envelope placed at `p`, from the analytic field.
    fn envelope_clearance(ball: &Ball, settings: &PipelineSettings, p: &Vector3<f64>) -> f64 {
        let (points, d) = settings.extent.points(&(settings.body_box_m / 2.0));
        points
            .iter()
            .map(|o| ball.value_and_gradient(&(p + o)).0)
            .fold(f64::INFINITY, f64::min)
            - d
    }

    #[test]
    fn a_certified_reference_is_a_safe_place_to_hold() {
        let mut ball = Ball {
            r: 1.2,
            fresh: true,
        };
        let trusted = EstimatorHealth::Trusted;
        let mut worst = [f64::INFINITY; 2];
        for (k, settle) in [None, Some(0.1)].into_iter().enumerate() {
            let settings = PipelineSettings {
                filter_model: FilterModel::Position,
                settle_margin_m: settle,
                max_reference_step_m: 1.0,
                ..PipelineSettings::default()
            };
            let mut pipeline = SafetyPipeline::new(settings.clone()).unwrap();
            // A slow position loop (20 % of the gap per filter period): the online
            // identification learns it while the operator steps back and forth in the middle
            // (60 samples replace the prior), then the operator pushes through the wall.
            let mut p = Vector3::zeros();
            for i in 0..160 {
                let t = f64::from(i) / 6.0;
                let reference = match i {
                    0..80 if (i / 6) % 2 == 0 => Vector3::new(-0.3, -0.1, 0.05),
                    0..80 => Vector3::new(0.3, 0.1, -0.05),
                    _ => Vector3::new(3.0, 0.1, 0.0),
                };
                let d = pipeline
                    .certify(t, &r(reference), Some(&at(p, t)), &trusted, &mut ball)
                    .unwrap();
                assert!(d.certified, "{d:?}");
                let clearance = envelope_clearance(&ball, &settings, &d.applied_w);
                assert!((clearance - d.applied_h_m).abs() < 1e-12);
                if i >= 80 {
                    worst[k] = worst[k].min(clearance);
                }
                p += 0.2 * (d.applied_w - p);
            }
        }
        // The CBF alone sends references the vehicle could not hold; with the settle
        // constraint every one keeps 0.1 m (to the refinements' tolerance).
        assert!(worst[0] < 0.05, "{worst:?}");
        assert!(worst[1] >= 0.1 - 2e-3, "{worst:?}");
    }

    #[test]
    fn a_map_stale_hold_stays_where_it_began() {
        let mut ball = Ball {
            r: 2.0,
            fresh: true,
        };
        let mut pipeline = SafetyPipeline::new(PipelineSettings::default()).unwrap();
        let trusted = EstimatorHealth::Trusted;
        let target = Vector3::new(0.1, 0.0, 0.0);
        let d = pipeline
            .certify(
                0.0,
                &r(target),
                Some(&at(Vector3::zeros(), 0.0)),
                &trusted,
                &mut ball,
            )
            .unwrap();
        assert!(d.certified && d.fail_safe.is_none());
        // The map goes stale; the vehicle drifts 2 cm a tick: the hold stays put.
        ball.fresh = false;
        let start = Vector3::new(0.05, 0.0, 0.0);
        for i in 0..5 {
            let t = 1.0 + f64::from(i) / 6.0;
            let p = start + Vector3::new(0.02 * f64::from(i), 0.0, 0.0);
            let d = pipeline
                .certify(t, &r(target), Some(&at(p, t)), &trusted, &mut ball)
                .unwrap();
            assert_eq!(d.fail_safe, Some(FailSafe::MapStale));
            assert_eq!(d.applied_w, start);
        }
        // Fresh again: certified; a new stale spell holds where it begins.
        ball.fresh = true;
        let d = pipeline
            .certify(2.0, &r(target), Some(&at(target, 2.0)), &trusted, &mut ball)
            .unwrap();
        assert!(d.fail_safe.is_none());
        ball.fresh = false;
        let p = Vector3::new(0.0, 0.3, 0.0);
        let d = pipeline
            .certify(3.0, &r(target), Some(&at(p, 3.0)), &trusted, &mut ball)
            .unwrap();
        assert_eq!((d.fail_safe, d.applied_w), (Some(FailSafe::MapStale), p));
    }

    #[test]
    fn an_untrusted_spell_ends_a_latched_hold() {
        let mut ball = Ball {
            r: 2.0,
            fresh: false,
        };
        let mut pipeline = SafetyPipeline::new(PipelineSettings::default()).unwrap();
        let trusted = EstimatorHealth::Trusted;
        let lost = EstimatorHealth::Untrusted("lost".into());
        let target = Vector3::new(0.1, 0.0, 0.0);
        let p0 = Vector3::new(0.05, 0.0, 0.0);
        let d = pipeline
            .certify(1.0, &r(target), Some(&at(p0, 1.0)), &trusted, &mut ball)
            .unwrap();
        assert_eq!((d.fail_safe, d.applied_w), (Some(FailSafe::MapStale), p0));
        // Untrusted: the last reference is held...
        let d = pipeline
            .certify(1.2, &r(target), Some(&at(p0, 1.2)), &lost, &mut ball)
            .unwrap();
        assert_eq!(
            (d.fail_safe, d.applied_w),
            (Some(FailSafe::EstimatorUntrusted), p0)
        );
        // ...and the next map-stale hold latches where the (re-initialised) estimate is.
        let p1 = Vector3::new(-0.2, 0.1, 0.0);
        let d = pipeline
            .certify(1.4, &r(target), Some(&at(p1, 1.4)), &trusted, &mut ball)
            .unwrap();
        assert_eq!((d.fail_safe, d.applied_w), (Some(FailSafe::MapStale), p1));
        ball.fresh = true;
        assert!(
            pipeline
                .certify(1.6, &r(target), Some(&at(p1, 1.6)), &trusted, &mut ball)
                .unwrap()
                .certified
        );
    }

    #[test]
    fn an_infeasible_tick_flies_the_clearer_of_hold_and_least_violating_input() {
        // A ball smaller than the vehicle's envelope: no reference satisfies every point.
        // (The QP filters' least-violating input; the trajectory certification falls back on
        // where the vehicle stops.)
        let mut ball = Ball {
            r: 0.3,
            fresh: true,
        };
        let settings = PipelineSettings {
            filter_model: FilterModel::Position,
            ..PipelineSettings::default()
        };
        let mut pipeline = SafetyPipeline::new(settings.clone()).unwrap();
        let trusted = EstimatorHealth::Trusted;
        let x = Vector3::new(0.15, 0.0, 0.0);
        let d = pipeline
            .certify(
                0.0,
                &r(Vector3::new(1.0, 0.0, 0.0)),
                Some(&at(x, 0.0)),
                &trusted,
                &mut ball,
            )
            .unwrap();
        assert_eq!(d.fail_safe, Some(FailSafe::Infeasible));
        assert!(!d.certified);
        // Off-centre: the least-violating input leads back towards the centre, clearer than
        // holding at x.
        assert!(d.applied_w != x);
        assert!(
            envelope_clearance(&ball, &settings, &d.applied_w)
                > envelope_clearance(&ball, &settings, &x)
        );
    }

    /// The two optional keys as a file says them: the value, or `"off"`; anything else an error
    /// that names what is wrong.
    #[cfg(feature = "serde")]
    #[test]
    fn optional_settings_read_and_write_as_a_value_or_off() {
        let defaults = PipelineSettings::default();
        let off = PipelineSettings {
            filter: None,
            settle_margin_m: None,
            ..defaults.clone()
        };
        for settings in [&defaults, &off] {
            let text = toml::to_string(settings).unwrap();
            let back: PipelineSettings = toml::from_str(&text).unwrap();
            assert_eq!(&back, settings, "{text}");
        }
        let text = toml::to_string(&off).unwrap();
        assert!(text.contains("filter = \"off\"") && text.contains("settle_margin_m = \"off\""));
        // An integer margin is a margin in metres.
        let s: PipelineSettings = toml::from_str("settle_margin_m = 1").unwrap();
        assert_eq!(s.settle_margin_m, Some(1.0));
        // Not "off" and not a number; an unknown key inside the filter's table (named).
        let e = toml::from_str::<PipelineSettings>("settle_margin_m = \"of\"").unwrap_err();
        assert!(e.to_string().contains("string \"of\""), "{e}");
        let e = toml::from_str::<PipelineSettings>("[filter]\nmargin = 0.1\n").unwrap_err();
        assert!(e.to_string().contains("unknown field `margin`"), "{e}");
        let e = toml::from_str::<PipelineSettings>("filter = 3").unwrap_err();
        assert!(e.to_string().contains("integer"), "{e}");
    }
}

/// `certify` on arbitrary inputs: never a panic, never a non-finite reference handed on.
#[cfg(test)]
mod properties {
    use super::*;
    use cbf_filter::Barrier;
    use nalgebra::UnitQuaternion;
    use proptest::prelude::*;

    /// The free ball of radius 1.5 m around the origin as a truncated distance field.
    struct Ball;

    impl Barrier<3> for Ball {
        fn value_and_gradient(&self, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
            let n = p.norm();
            let h = 1.5 - n;
            if h.is_nan() || h.abs() >= 0.5 || n == 0.0 {
                (h.clamp(-0.5, 0.5), Vector3::zeros())
            } else {
                (h, -p / n)
            }
        }
    }

    impl Perception for Ball {
        fn last_update_s(&self) -> Option<f64> {
            Some(f64::INFINITY)
        }
    }

    /// Mostly ordinary numbers, often the ones that break things.
    fn number() -> BoxedStrategy<f64> {
        prop_oneof![
            6 => -2.0..2.0f64,
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => Just(f64::NEG_INFINITY),
            1 => Just(1000.0),
            1 => Just(-1e300),
            1 => any::<f64>(),
        ]
        .boxed()
    }

    fn vector() -> BoxedStrategy<Vector3<f64>> {
        (number(), number(), number())
            .prop_map(|(x, y, z)| Vector3::new(x, y, z))
            .boxed()
    }

    /// Position, velocity, attitude (scaled axis), acceleration, time of the estimate.
    type RawEstimate = (
        Vector3<f64>,
        Vector3<f64>,
        Vector3<f64>,
        Option<Vector3<f64>>,
        f64,
    );

    #[derive(Clone, Debug)]
    struct Tick {
        reference: Vector3<f64>,
        yaw_rad: f64,
        estimate: Option<RawEstimate>,
        trusted: bool,
    }

    fn tick() -> BoxedStrategy<Tick> {
        (
            vector(),
            number(),
            proptest::option::weighted(
                0.8,
                (
                    vector(),
                    vector(),
                    vector(),
                    proptest::option::of(vector()),
                    number(),
                ),
            ),
            proptest::bool::weighted(0.8),
        )
            .prop_map(|(reference, yaw_rad, estimate, trusted)| Tick {
                reference,
                yaw_rad,
                estimate,
                trusted,
            })
            .boxed()
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        #[test]
        fn certify_never_panics_nor_hands_on_a_non_finite_reference(
            ticks in proptest::collection::vec(tick(), 1..10),
            model in 0..3usize,
            hold in proptest::bool::ANY,
        ) {
            let filter_model = [
                FilterModel::Trajectory,
                FilterModel::Position,
                FilterModel::LOOKAHEAD,
            ][model];
            let settings = PipelineSettings {
                filter_model,
                ..PipelineSettings::default()
            };
            let mut pipeline = SafetyPipeline::new(settings).unwrap();
            if hold {
                pipeline = pipeline.with_hold(Vector3::zeros(), 0.0);
            }
            for (k, t) in ticks.iter().enumerate() {
                let t_s = k as f64 / 60.0;
                let estimate = t.estimate.map(|(p, v, axis, a, based)| StateEstimate {
                    position_w: p,
                    velocity_w: v,
                    q_w_b: UnitQuaternion::from_scaled_axis(axis),
                    acceleration_w: a,
                    based_on_s: if based.is_finite() { t_s } else { based },
                });
                let health = if t.trusted {
                    EstimatorHealth::Trusted
                } else {
                    EstimatorHealth::Untrusted("lost".into())
                };
                let reference = PositionReference::new(t.reference, t.yaw_rad);
                // An error is allowed (non-finite data, nothing to hold); a panic is not, and
                // a reference handed on is finite.
                if let Ok(d) = pipeline.certify(t_s, &reference, estimate.as_ref(), &health, &mut Ball) {
                    prop_assert!(
                        d.applied_w.iter().all(|x| x.is_finite()) && d.applied_yaw_rad.is_finite(),
                        "tick {k}: {d:?} from {t:?}"
                    );
                }
            }
        }
    }
}
