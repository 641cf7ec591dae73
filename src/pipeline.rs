//! The on-board part of the system: what a robot runs between its operator and its position
//! controller. It takes the state estimate and the barrier (built from the robot's own
//! sensors) and turns each operator reference into the reference to fly, or into a hold.

use cbf_filter::{FilterSettings, FilterStatus};
use nalgebra::Vector3;

use crate::certifier::{Certifier, FilterModel};
use crate::estimation::{EstimatorHealth, StateEstimate};
use crate::{FailSafe, MarginSource, Perception, PipelineError, VehicleExtent};

/// Settings of a [`SafetyPipeline`]. `Default`: the paper's filter (3-state model at 6 Hz,
/// `ε = 0.1 m`, `p₁ = 0.45`, `p₂ = 10⁻³`) with 4 refinements, 26 envelope points on the
/// RMF-Owl's body box, references within 0.2 m of the vehicle, a state at most 0.1 s and a
/// map at most 0.5 s old.
#[derive(Clone, Debug)]
pub struct PipelineSettings {
    /// The filter; `None` passes the operator's references through (the filter still runs in
    /// the shadow, so its verdicts can be counted).
    pub filter: Option<FilterSettings>,
    /// The closed-loop model the filter certifies with.
    pub filter_model: FilterModel,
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
}

impl Default for PipelineSettings {
    fn default() -> Self {
        Self {
            filter: Some(FilterSettings {
                max_refinements: 4,
                ..FilterSettings::default()
            }),
            filter_model: FilterModel::Position,
            identification_lag_ticks: 1,
            max_reference_step_m: 0.2,
            margin: MarginSource::Fixed(0.1),
            extent: VehicleExtent::default(),
            body_box_m: Vector3::from(mav_model::RMF_OWL_BODY_BOX_M),
            max_state_age_s: 0.1,
            max_map_age_s: 0.5,
        }
    }
}

/// What the pipeline made of one operator reference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    /// The reference to send to the position controller.
    pub applied_w: Vector3<f64>,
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
///     SafetyPipeline, StateEstimate,
/// };
///
/// // The map knows only the free take-off area around the start.
/// let start = Vector3::new(0.0, 0.0, 1.0);
/// let perception = MappedPerception::without_camera(&start, PerceptionSettings::default())?;
/// let mut pipeline = SafetyPipeline::new(PipelineSettings::default())?;
/// let estimate = StateEstimate {
///     position_w: start,
///     velocity_w: Vector3::zeros(),
///     q_w_b: Default::default(),
///     based_on_s: 0.0,
/// };
/// // A small step inside the known free space flies as asked...
/// let near = start + Vector3::new(0.1, 0.0, 0.0);
/// let d = pipeline.certify(0.0, &near, Some(&estimate), &EstimatorHealth::Trusted, &perception)?;
/// assert_eq!(d.applied_w, near);
/// // ...a reference into unknown space is not.
/// let far = start + Vector3::new(3.0, 0.0, 0.0);
/// let d = pipeline.certify(0.1, &far, Some(&estimate), &EstimatorHealth::Trusted, &perception)?;
/// assert!((d.applied_w - far).norm() > 2.5);
/// assert!(d.teleop_h_m < 0.0 && d.applied_h_m >= 0.0);
/// # Ok::<(), teleop_safety::PipelineError>(())
/// ```
pub struct SafetyPipeline {
    certifier: Certifier,
    settings: PipelineSettings,
    last_applied: Option<Vector3<f64>>,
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
            )?,
            settings,
            last_applied: None,
        })
    }

    /// The position to hold while there is no state estimate yet (e.g. where the vehicle was
    /// put down); afterwards the pipeline holds its last applied reference.
    #[must_use]
    pub fn with_hold(mut self, position_w: Vector3<f64>) -> Self {
        self.last_applied = Some(position_w);
        self
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &PipelineSettings {
        &self.settings
    }

    /// Certifies the operator's reference at time `t_s`, given the newest state estimate and
    /// its health, against the barrier of `perception`. Holds the last applied reference when
    /// the estimate is untrusted or stale; holds the vehicle where it believes it is when the
    /// map is stale or the filter is infeasible (when that position is itself outside the safe set, the filter's
    /// least-violating input instead, which leads back in); without any estimate it holds the last applied reference (or the one given
    /// to [`with_hold`](Self::with_hold); the operator's reference when the filter is off).
    ///
    /// # Errors
    /// A filter or identification error on non-finite data; [`PipelineError::NothingToHold`]
    /// without an estimate, a previous reference or a hold position. Infeasible ticks are not
    /// errors.
    pub fn certify(
        &mut self,
        t_s: f64,
        reference_w: &Vector3<f64>,
        estimate: Option<&StateEstimate>,
        health: &EstimatorHealth,
        perception: &dyn Perception,
    ) -> Result<Decision, PipelineError> {
        let filtering = self.settings.filter.is_some();
        let Some(estimate) = estimate else {
            let applied = match (filtering, self.last_applied) {
                (false, _) => *reference_w,
                (true, Some(last)) => last,
                (true, None) => return Err(PipelineError::NothingToHold),
            };
            let fail_safe = filtering.then_some(FailSafe::EstimatorUntrusted);
            self.last_applied = Some(applied);
            return Ok(Decision {
                applied_w: applied,
                status: None,
                fail_safe,
                h_m: f64::NAN,
                teleop_h_m: f64::NAN,
                applied_h_m: f64::NAN,
                teleop_violates_cbf: false,
                certified: false,
            });
        };
        let state = estimate.as_vehicle_state();
        let verdict = self.certifier.certify(
            &state,
            reference_w,
            perception,
            self.settings.max_reference_step_m,
        )?;
        let map_age = perception.last_update_s().map(|t| t_s - t);
        let reason = if *health != EstimatorHealth::Trusted {
            Some(FailSafe::EstimatorUntrusted)
        } else if t_s - estimate.based_on_s > self.settings.max_state_age_s {
            Some(FailSafe::StateStale)
        } else if map_age.is_some_and(|a| a > self.settings.max_map_age_s) {
            Some(FailSafe::MapStale)
        } else if matches!(verdict.status, FilterStatus::Infeasible { .. }) {
            Some(FailSafe::Infeasible)
        } else {
            None
        };
        let (applied, fail_safe) = match (filtering, reason) {
            (false, _) => (*reference_w, None),
            // Infeasible outside the safe set (the map grew into the vehicle's envelope):
            // holding there holds an unsafe position; the filter's least-violating input
            // leads back in.
            (true, Some(FailSafe::Infeasible))
                if self.certifier.envelope_h(&estimate.position_w, perception) < 0.0
                    && self.certifier.envelope_h(&verdict.input, perception)
                        > self.certifier.envelope_h(&estimate.position_w, perception) =>
            {
                (verdict.input, Some(FailSafe::Infeasible))
            }
            // An estimate that cannot be trusted cannot say where to hold: keep the last
            // reference sent (certified with a trusted estimate), as the position controller
            // keeps flying on its own state.
            (true, Some(r @ (FailSafe::EstimatorUntrusted | FailSafe::StateStale))) => {
                (self.last_applied.unwrap_or(estimate.position_w), Some(r))
            }
            // Fail-safe: hold where the vehicle believes it is.
            (true, Some(r)) => (estimate.position_w, Some(r)),
            (true, None) => (verdict.input, None),
        };
        self.certifier.record(&state, &applied)?;
        self.last_applied = Some(applied);
        Ok(Decision {
            applied_w: applied,
            status: Some(verdict.status),
            fail_safe,
            h_m: verdict.h_m,
            teleop_h_m: self.certifier.envelope_h(reference_w, perception),
            applied_h_m: self.certifier.envelope_h(&applied, perception),
            teleop_violates_cbf: verdict.teleop_unsafe,
            certified: filtering && fail_safe.is_none() && verdict.status.is_certified(),
        })
    }
}
