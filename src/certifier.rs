//! The safety filter together with the closed-loop model it uses, in the two forms the flight
//! supports: the paper's position-only model over one filter period, and a position-velocity
//! model over a look-ahead horizon, evaluated at every controller tick.

use std::collections::VecDeque;

use cbf_filter::{
    Barrier, FilterSettings, FilterStatus, InputBounds, LinearModel, SafetyFilter, SettleConstraint,
};
use mav_model::{
    IdentifierSettings, PositionIdentifier, PositionVelocityIdentifier, QuadrotorState,
};
use nalgebra::{SVector, UnitQuaternion, Vector3};

use crate::{MarginSource, PipelineError};

/// Which closed-loop model the safety filter certifies references with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FilterModel {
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

enum Kind {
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
    ) -> Result<Self, PipelineError> {
        let kind = match model {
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
            teleop_unsafe: out.teleop_was_unsafe(),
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
