//! The safety filter together with the closed-loop model it uses, in the three forms the
//! flight supports: the certification of a reference by the predicted flight to it (the
//! default), the paper's position-only model over one filter period, and a
//! position-velocity model over a look-ahead horizon, evaluated at every controller tick.

use std::collections::VecDeque;

use cbf_filter::{
    Barrier, FilterSettings, FilterStatus, GateStatus, Gatekeeper, InputBounds, LinearModel,
    PathPoint, PathPredictor, PathSettings, Predicted, SafetyFilter, SettleConstraint,
};
use mav_model::{
    ControllerSettings, IdentifierSettings, LoopPredictor, PositionIdentifier, PositionReference,
    PositionVelocityIdentifier, PredictorSettings, PredictorStart, QuadrotorState, VehicleParams,
};
use nalgebra::{SVector, UnitQuaternion, Vector3};

use crate::{MarginSource, PipelineError};

/// Which closed-loop model the safety filter certifies references with.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub enum FilterModel {
    /// The flight the reference causes (the default): the vehicle's closed loop predicted
    /// from the estimated state flying to the reference until it comes to rest there
    /// ([`mav_model::LoopPredictor`]), every envelope point along that path kept a margin
    /// inside the safe set ([`cbf_filter::Gatekeeper`]); a reference that passes is flown
    /// untouched, at the operator's speed. Runs at every controller tick; the settings are
    /// [`PipelineSettings::trajectory`](crate::PipelineSettings::trajectory), and the step
    /// bound does not apply.
    Trajectory,
    /// The paper's eq. (1) with the position as the state (3-state), one filter period
    /// ahead; the filter runs at `FlightSettings::filter_rate_hz` and the certified reference
    /// is held in between.
    Position,
    /// Position and velocity as the state (6-state), `horizon_s` ahead with the reference
    /// held; the filter runs at every controller tick. The model sees the momentum, so the
    /// filter can run fast without its references running away.
    Lookahead {
        /// Prediction horizon, s (a whole number of controller ticks).
        horizon_s: f64,
    },
}

impl FilterModel {
    /// The look-ahead QP with the horizon its flights were validated with (Table I, the
    /// oracle flights): 0.5 s, 30 ticks at 60 Hz.
    pub const LOOKAHEAD: Self = Self::Lookahead { horizon_s: 0.5 };
}

/// What the filter made of one reference.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Verdict {
    pub(crate) input: Vector3<f64>,
    pub(crate) status: FilterStatus,
    /// `h − d` at the vehicle.
    pub(crate) h_m: f64,
    /// Whether the operator's reference violated the CBF condition (not merely the bounds).
    pub(crate) teleop_unsafe: bool,
}

/// `h` of the position part of a 6-state, with the gradient zero in the velocity part.
struct PositionPart<'a>(&'a dyn Barrier<3>);

impl Barrier<6> for PositionPart<'_> {
    fn value_and_gradient(&self, x: &SVector<f64, 6>) -> (f64, SVector<f64, 6>) {
        let (h, g) = self
            .0
            .value_and_gradient(&x.fixed_rows::<3>(0).into_owned());
        (h, SVector::<f64, 6>::new(g.x, g.y, g.z, 0.0, 0.0, 0.0))
    }
}

/// Settings of [`FilterModel::Trajectory`]. `Default`: the RMF-Owl flown by the default
/// PX4-style controller (position loop at 60 Hz), its predictor, the default path margins
/// (0.1 m growing 0.06 m/s to 0.2 m) and a latency of one 60 Hz tick.
#[derive(Clone, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct TrajectorySettings {
    /// The vehicle (its drag and thrust enter the prediction).
    pub vehicle: VehicleParams,
    /// The position controller flying the references (its gains and limits are the
    /// prediction's; on a real autopilot, its parameters).
    pub controller: ControllerSettings,
    /// The prediction.
    pub predictor: PredictorSettings,
    /// The margins and the search.
    pub path: PathSettings,
    /// The loop's latency: the previous reference is still flown this long before a new
    /// one takes effect, s.
    pub latency_s: f64,
}

impl Default for TrajectorySettings {
    fn default() -> Self {
        Self {
            vehicle: VehicleParams::rmf_owl(),
            controller: ControllerSettings::default(),
            predictor: PredictorSettings::default(),
            path: PathSettings::default(),
            latency_s: 1.0 / 60.0,
        }
    }
}

/// The loop predictor from one start, as the gatekeeper's path source.
struct LoopPaths<'a> {
    predictor: &'a LoopPredictor,
    start: PredictorStart,
    leading: Option<(PositionReference, f64)>,
    yaw_rad: f64,
}

impl PathPredictor for LoopPaths<'_> {
    fn predict(&mut self, reference: &Vector3<f64>, path: &mut Vec<PathPoint>) -> bool {
        // (Nothing refused: the whole flight.)
        matches!(
            self.predict_watched(reference, path, &mut |_| true),
            Predicted::Complete { settled: true }
        )
    }

    fn predict_watched(
        &mut self,
        reference: &Vector3<f64>,
        path: &mut Vec<PathPoint>,
        watch: &mut dyn FnMut(&PathPoint) -> bool,
    ) -> Predicted {
        path.clear();
        let reference = PositionReference::new(*reference, self.yaw_rad);
        let leading = self.leading.as_ref().map(|(r, d)| (r, *d));
        let outcome = self
            .predictor
            .predict_streamed(&self.start, leading, &reference, |s| {
                let p = PathPoint {
                    t_s: s.t_s,
                    position: s.position_w,
                    rotation: s.q_w_b,
                };
                path.push(p);
                watch(&p)
            });
        match outcome {
            Ok(end) if end.stopped => Predicted::Stopped,
            Ok(end) => Predicted::Complete {
                settled: end.settled,
            },
            Err(_) => Predicted::Complete { settled: false },
        }
    }
}

enum Kind {
    Trajectory {
        gate: Box<Gatekeeper>,
        predictor: Box<LoopPredictor>,
        latency_s: f64,
        /// The paper's CBF QP on the perfect-tracking model, within the step bound: a second
        /// candidate when the operator's reference fails, one that slides along the boundary
        /// (the search along the segment towards the operator's reference cannot).
        slide: Box<SafetyFilter<3, 3>>,
    },
    Position {
        filter: Box<SafetyFilter<3, 3>>,
        identifier: Box<PositionIdentifier>,
    },
    Lookahead {
        filter: Box<SafetyFilter<6, 3>>,
        identifier: Box<PositionVelocityIdentifier>,
    },
}

/// The filter, its model's identifier, and the samples waiting for their outcome.
pub(crate) struct Certifier {
    kind: Kind,
    margin: MarginSource,
    /// Certification ticks between a sample and its outcome.
    lag: usize,
    pending: VecDeque<(SVector<f64, 6>, Vector3<f64>)>,
    margin_m: f64,
    /// Body-frame envelope points.
    body_points: Vec<Vector3<f64>>,
    /// Their world-frame offsets at the current attitude (scratch).
    offsets: Vec<Vector3<f64>>,
    offsets6: Vec<SVector<f64, 6>>,
}

impl Certifier {
    /// `lag` is the number of `record` calls between a sample and the state it predicts;
    /// `body_points` the envelope in the body frame (`settings.margin_m` is their offset `d`);
    /// `settle_margin_m` the margin of the reference itself (a position reference settles the
    /// vehicle at it), `None` for none.
    pub(crate) fn new(
        model: FilterModel,
        settings: FilterSettings,
        margin: MarginSource,
        lag: usize,
        body_points: Vec<Vector3<f64>>,
        settle_margin_m: Option<f64>,
        trajectory: &TrajectorySettings,
    ) -> Result<Self, PipelineError> {
        let kind = match model {
            FilterModel::Trajectory => {
                if !(trajectory.latency_s.is_finite() && trajectory.latency_s >= 0.0) {
                    return Err(PipelineError::InvalidSetting {
                        name: "latency_s",
                        value: trajectory.latency_s,
                        requirement: "finite and >= 0",
                    });
                }
                Kind::Trajectory {
                    gate: Box::new(Gatekeeper::new(
                        trajectory.path,
                        &body_points,
                        settings.margin_m,
                    )?),
                    predictor: Box::new(LoopPredictor::new(
                        &trajectory.vehicle,
                        &trajectory.controller,
                        trajectory.predictor.clone(),
                    )?),
                    latency_s: trajectory.latency_s,
                    slide: Box::new(SafetyFilter::new(settings)?),
                }
            }
            FilterModel::Position => {
                let mut filter = Box::new(SafetyFilter::new(settings)?);
                if let Some(m) = settle_margin_m {
                    filter.set_settle_constraint(Some(SettleConstraint::identity(m)?));
                }
                Kind::Position {
                    filter,
                    identifier: Box::new(PositionIdentifier::new(IdentifierSettings::default())?),
                }
            }
            FilterModel::Lookahead { .. } => {
                let mut filter = Box::new(SafetyFilter::new(settings)?);
                if let Some(m) = settle_margin_m {
                    // The settled state of (position, velocity) under a held reference u: (u, 0).
                    let s = nalgebra::SMatrix::<f64, 6, 3>::from_fn(|r, c| f64::from(r == c));
                    filter.set_settle_constraint(Some(SettleConstraint::new(s, m)?));
                }
                Kind::Lookahead {
                    filter,
                    identifier: Box::new(PositionVelocityIdentifier::new(
                        IdentifierSettings::default(),
                    )?),
                }
            }
        };
        Ok(Self {
            kind,
            margin,
            lag: lag.max(1),
            pending: VecDeque::new(),
            margin_m: settings.margin_m,
            offsets: Vec::with_capacity(body_points.len()),
            offsets6: Vec::with_capacity(body_points.len()),
            body_points,
        })
    }

    /// Certifies `reference` at `state`, the certified input within `step_m` of the position,
    /// the envelope turned by the attitude `q_w_b`.
    pub(crate) fn certify(
        &mut self,
        state: &QuadrotorState,
        reference: &Vector3<f64>,
        barrier: &dyn Barrier<3>,
        step_m: f64,
    ) -> Result<Verdict, PipelineError> {
        let bounds = InputBounds::around(&state.position_w, step_m)?;
        let q_w_b: UnitQuaternion<f64> = state.q_w_b;
        crate::extent::world_offsets(&self.body_points, &q_w_b, &mut self.offsets);
        let margin = self.margin;
        let eps_of = |identified: f64| match margin {
            MarginSource::Fixed(eps) => eps,
            MarginSource::Identified => identified,
        };
        let out = match &mut self.kind {
            Kind::Trajectory { .. } => {
                return Err(PipelineError::InvalidSetting {
                    name: "filter_model",
                    value: f64::NAN,
                    requirement: "certify_path for FilterModel::Trajectory",
                });
            }
            Kind::Position { filter, identifier } => {
                let m = identifier.model();
                let model = LinearModel::new(m.a, m.b, eps_of(m.eps))?;
                filter.set_input_bounds(Some(bounds));
                filter.set_envelope(&self.offsets)?;
                filter.filter(&state.position_w, reference, barrier, &model)?
            }
            Kind::Lookahead { filter, identifier } => {
                let m = identifier.model();
                let model = LinearModel::new(m.a, m.b, eps_of(m.eps))?;
                filter.set_input_bounds(Some(bounds));
                self.offsets6.clear();
                self.offsets6.extend(
                    self.offsets
                        .iter()
                        .map(|o| SVector::<f64, 6>::new(o.x, o.y, o.z, 0.0, 0.0, 0.0)),
                );
                filter.set_envelope(&self.offsets6)?;
                let x = state.position_velocity_w();
                filter.filter(&x, reference, &PositionPart(barrier), &model)?
            }
        };
        Ok(Verdict {
            input: out.input,
            status: out.status,
            h_m: out.min_h() - self.margin_m,
            teleop_unsafe: out.nominal_was_unsafe(),
        })
    }

    /// Whether this certifier predicts flights ([`FilterModel::Trajectory`]).
    pub(crate) fn predicts_paths(&self) -> bool {
        matches!(self.kind, Kind::Trajectory { .. })
    }

    /// Certifies `reference` by the flight to it from `start` ([`FilterModel::Trajectory`]),
    /// `committed` the reference flown now (flown on for the latency first, and the base of
    /// the search when the operator's fails).
    pub(crate) fn certify_path(
        &mut self,
        start: &PredictorStart,
        reference: &PositionReference,
        committed: &Vector3<f64>,
        committed_certified: bool,
        barrier: &dyn Barrier<3>,
        step_m: f64,
    ) -> Result<Verdict, PipelineError> {
        crate::extent::world_offsets(&self.body_points, &start.q_w_b, &mut self.offsets);
        let Kind::Trajectory {
            gate,
            predictor,
            latency_s,
            slide,
        } = &mut self.kind
        else {
            return Err(PipelineError::InvalidSetting {
                name: "filter_model",
                value: f64::NAN,
                requirement: "FilterModel::Trajectory for certify_path",
            });
        };
        // Where braking now would stop (at the horizontal acceleration limit, after the
        // tilt's response), and where the vehicle is: the fallbacks when nothing else
        // certifies.
        let v = start.velocity_w;
        let limits = predictor.controller();
        let reach = v.norm() / (2.0 * limits.max_acceleration_xy_m_s2)
            + predictor.settings().tilt_response_time_s;
        let fallbacks = [start.position_w + v * reach, start.position_w];
        let mut paths = LoopPaths {
            predictor,
            start: *start,
            leading: (*latency_s > 0.0).then(|| {
                (
                    PositionReference::new(*committed, reference.yaw_rad),
                    *latency_s,
                )
            }),
            yaw_rad: reference.yaw_rad,
        };
        let mut out = gate.certify(
            &reference.position_w,
            committed,
            committed_certified,
            &fallbacks,
            &mut paths,
            barrier,
        )?;
        if out.status != GateStatus::Unchanged {
            // The sliding candidate: the CBF QP's correction within the step bound, flown
            // only if its own flight certifies and it is closer to the operator's reference.
            // (A candidate that cannot be built is skipped, never a failed tick.)
            let ready = InputBounds::around(&start.position_w, step_m)
                .map(|b| slide.set_input_bounds(Some(b)))
                .and_then(|()| slide.set_envelope(&self.offsets))
                .is_ok();
            let model = LinearModel::perfect_tracking(0.1);
            if ready
                && let Ok(model) = model
                && let Ok(qp) =
                    slide.filter(&start.position_w, &reference.position_w, barrier, &model)
                && qp.status.is_certified()
                && (qp.input - reference.position_w).norm()
                    < (out.input - reference.position_w).norm()
            {
                let check = gate.check_reference(&qp.input, &mut paths, barrier);
                if check.certified {
                    out.input = qp.input;
                    out.status = GateStatus::Corrected;
                    out.chosen = check;
                }
            }
        }
        let status = match out.status {
            GateStatus::Unchanged => FilterStatus::Unchanged,
            GateStatus::Corrected | GateStatus::Committed => FilterStatus::Corrected,
            GateStatus::NoSafeReference => FilterStatus::Infeasible {
                worst_violation: if out.chosen.min_slack_m.is_finite() {
                    (-out.chosen.min_slack_m).max(0.0)
                } else {
                    f64::MAX
                },
            },
        };
        let h_m = gate
            .certifier()
            .clearance(&start.position_w, &start.q_w_b, barrier);
        Ok(Verdict {
            input: out.input,
            status,
            h_m,
            teleop_unsafe: !out.operator.certified,
        })
    }

    /// `min h − d` over the envelope placed at `position` (at the attitude of the last
    /// `certify`): whether a vehicle at that reference would be in the safe set.
    pub(crate) fn envelope_h(&self, position: &Vector3<f64>, barrier: &dyn Barrier<3>) -> f64 {
        self.offsets
            .iter()
            .map(|o| barrier.value_and_gradient(&(position + o)).0)
            .fold(f64::INFINITY, f64::min)
            - self.margin_m
    }

    /// Records the state at a certification tick and the reference then applied; pairs it
    /// with the state `lag` records later as an identification sample.
    pub(crate) fn record(
        &mut self,
        state: &QuadrotorState,
        applied: &Vector3<f64>,
    ) -> Result<(), PipelineError> {
        let x = state.position_velocity_w();
        self.pending.push_back((x, *applied));
        if self.pending.len() > self.lag
            && let Some((x0, u0)) = self.pending.pop_front()
        {
            match &mut self.kind {
                Kind::Trajectory { .. } => {}
                Kind::Position { identifier, .. } => {
                    let p0 = x0.fixed_rows::<3>(0).into_owned();
                    identifier.observe(&p0, &u0, &state.position_w)?;
                }
                Kind::Lookahead { identifier, .. } => {
                    identifier.observe(&x0, &u0, &x)?;
                }
            }
        }
        Ok(())
    }
}
