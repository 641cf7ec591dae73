//! The safety filter: builds the CBF constraints of every envelope point and solves the QP.

use nalgebra::{SMatrix, SVector};

use crate::qp::{
    ActiveSetSolver, ClarabelSolver, QpProblem, QpSolution, QpSolver, QpStatus, all_finite,
};
use crate::{
    Barrier, FilterError, FilterSettings, InputBounds, LinearModel, SettleConstraint, SolverKind,
};

/// What happened to the nominal input.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FilterStatus {
    /// The input already satisfied every constraint and is returned bit for bit.
    Unchanged,
    /// The input was unsafe and was replaced by the closest safe one.
    Corrected,
    /// No input satisfies every constraint. The returned input minimises the worst violation,
    /// then the distance to the nominal one; `worst_violation` (units of `h`, metres for a
    /// distance field) says by how much the CBF condition still fails. A vehicle should treat
    /// this as a fault (e.g. hold its last safe position).
    Infeasible {
        /// The smallest achievable worst violation of the linearised conditions.
        worst_violation: f64,
    },
}

impl FilterStatus {
    /// `true` unless [`Infeasible`](Self::Infeasible).
    pub fn is_certified(&self) -> bool {
        !matches!(self, FilterStatus::Infeasible { .. })
    }
}

/// The constraint of one envelope point, as built and as met.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConstraintReport {
    /// `h(x + oᵢ)` at the envelope point (before the offset `d`).
    pub h: f64,
    /// `‖∇h(x + oᵢ)‖`.
    pub gradient_norm: f64,
    /// The least change of `h̃ = h − d` the condition demands: `−p1 h̃` inside the safe set,
    /// `p2 |h̃|` outside.
    pub required_change: f64,
    /// `Cᵢ u − (c₁ + c₂)ᵢ` at the certified input: `≥ 0` when the linearised condition holds.
    pub margin: f64,
    /// The same at the nominal input: negative when it violated this constraint.
    pub nominal_margin: f64,
    /// Lagrange multiplier of the constraint (`> 0` only when it is active).
    pub multiplier: f64,
    /// `true` when the constraint is in the solver's active set at the solution.
    pub active: bool,
}

/// The outcome of one [`SafetyFilter::filter`] call.
#[derive(Clone, Debug, PartialEq)]
#[must_use = "the certified input is in `input`, and `status` says whether it could be certified"]
pub struct Filtered<const M: usize> {
    /// The certified input (the nominal one when [`FilterStatus::Unchanged`]).
    pub input: SVector<f64, M>,
    /// What happened.
    pub status: FilterStatus,
    /// One report per envelope point, in the envelope's order.
    pub constraints: Vec<ConstraintReport>,
    /// `‖input − u_nominal‖`.
    pub correction_norm: f64,
    /// `true` when a box bound is active at `input`.
    pub bounds_active: bool,
    /// Solver iterations, summed over refinements.
    pub iterations: usize,
    /// Refinement cuts added (see [`FilterSettings::max_refinements`]).
    pub refinements: usize,
    /// With refinement on: whether the *nonlinear* condition holds at every predicted envelope
    /// point, and, with a [`SettleConstraint`] in force, at every settled one (`None` when
    /// refinement is off or the problem is infeasible).
    pub nonlinear_satisfied: Option<bool>,
    /// See [`nominal_was_unsafe`](Self::nominal_was_unsafe).
    pub nominal_unsafe: bool,
    /// With a [`SettleConstraint`]: the smallest `h − d` over the envelope placed at the state
    /// the certified input settles at (`≥` the constraint's margin when it holds, up to what
    /// the refinements reach); `None` without one.
    pub settled_min_h: Option<f64>,
    /// `true` when the [`SettleConstraint`]'s margin could not be met together with the CBF
    /// condition and was lowered to 0 for this tick: the settled state need only stay in the
    /// safe set (`settled_min_h` says how much margin it has).
    pub settle_relaxed: bool,
}

impl<const M: usize> Default for Filtered<M> {
    fn default() -> Self {
        Self {
            input: SVector::zeros(),
            status: FilterStatus::Unchanged,
            constraints: Vec::new(),
            correction_norm: 0.0,
            bounds_active: false,
            iterations: 0,
            refinements: 0,
            nonlinear_satisfied: None,
            nominal_unsafe: false,
            settled_min_h: None,
            settle_relaxed: false,
        }
    }
}

impl<const M: usize> Filtered<M> {
    /// Indices (into the envelope) of the active constraints.
    pub fn active_constraints(&self) -> impl Iterator<Item = usize> + '_ {
        self.constraints
            .iter()
            .enumerate()
            .filter(|(_, c)| c.active)
            .map(|(i, _)| i)
    }

    /// `true` when the nominal input violated some envelope point's CBF condition: the
    /// linearised one, or, with refinement on, the true one at the predicted next state (as
    /// opposed to being changed only by the input bounds or the [`SettleConstraint`]).
    pub fn nominal_was_unsafe(&self) -> bool {
        self.nominal_unsafe
    }

    /// The smallest `h` over the envelope points.
    pub fn min_h(&self) -> f64 {
        self.constraints
            .iter()
            .map(|c| c.h)
            .fold(f64::INFINITY, f64::min)
    }
}

/// The discrete-time CBF safety filter. See the [crate docs](crate) for the problem it solves.
///
/// Build it once with [`new`](Self::new); call [`filter`](Self::filter) (or the
/// allocation-free [`filter_into`](Self::filter_into)) every tick.
#[derive(Clone, Debug)]
pub struct SafetyFilter<const N: usize, const M: usize> {
    settings: FilterSettings,
    envelope: Vec<SVector<f64, N>>,
    bounds: Option<InputBounds<M>>,
    settle: Option<SettleConstraint<N, M>>,
    /// Scratch: the settle constraint's rows, built with the envelope's.
    settle_rows: Vec<(SVector<f64, M>, f64)>,
    rows: Vec<SVector<f64, M>>,
    rhs: Vec<f64>,
    active_set: ActiveSetSolver<M>,
    clarabel: ClarabelSolver,
    solution: QpSolution<M>,
}

impl<const N: usize, const M: usize> SafetyFilter<N, M> {
    /// A filter with validated settings, an envelope of the single point `x` itself and no
    /// input bounds.
    ///
    /// # Errors
    /// [`FilterError::InvalidSetting`] when a setting is out of range.
    pub fn new(settings: FilterSettings) -> Result<Self, FilterError> {
        settings.validate()?;
        Ok(Self {
            settings,
            envelope: vec![SVector::zeros()],
            bounds: None,
            settle: None,
            settle_rows: Vec::new(),
            rows: Vec::new(),
            rhs: Vec::new(),
            active_set: ActiveSetSolver::new(),
            clarabel: ClarabelSolver::new(),
            solution: QpSolution::new(),
        })
    }

    /// The same filter with a collision envelope: one constraint per offset `oᵢ`, on the
    /// barrier at `x + oᵢ` (e.g. points on the vehicle's body; for a state that holds more
    /// than a position, the offsets are zero outside the position's components).
    ///
    /// # Errors
    /// [`FilterError::EmptyEnvelope`] or [`FilterError::NonFinite`].
    pub fn with_envelope(mut self, offsets: &[SVector<f64, N>]) -> Result<Self, FilterError> {
        self.set_envelope(offsets)?;
        Ok(self)
    }

    /// Replaces the collision envelope (reusing its memory), e.g. when the vehicle turns.
    ///
    /// # Errors
    /// As [`with_envelope`](Self::with_envelope); the old envelope is kept on error.
    pub fn set_envelope(&mut self, offsets: &[SVector<f64, N>]) -> Result<(), FilterError> {
        if offsets.is_empty() {
            return Err(FilterError::EmptyEnvelope);
        }
        if !offsets.iter().all(all_finite) {
            return Err(FilterError::NonFinite {
                what: "envelope offsets",
            });
        }
        self.envelope.clear();
        self.envelope.extend_from_slice(offsets);
        Ok(())
    }

    /// Sets (or, with `None`, removes) box bounds on the certified input, e.g.
    /// [`InputBounds::around`] the current position to cap the reference step.
    pub fn set_input_bounds(&mut self, bounds: Option<InputBounds<M>>) {
        self.bounds = bounds;
    }

    /// Sets (or, with `None`, removes) the [`SettleConstraint`]: the state the vehicle settles
    /// at while it holds the certified input must itself lie in the safe set, with a margin.
    pub fn set_settle_constraint(&mut self, settle: Option<SettleConstraint<N, M>>) {
        self.settle = settle;
    }

    /// The settle constraint, if set.
    pub fn settle_constraint(&self) -> Option<&SettleConstraint<N, M>> {
        self.settle.as_ref()
    }

    /// The settings.
    pub fn settings(&self) -> &FilterSettings {
        &self.settings
    }

    /// The envelope offsets.
    pub fn envelope(&self) -> &[SVector<f64, N>] {
        &self.envelope
    }

    /// The input bounds.
    pub fn input_bounds(&self) -> Option<&InputBounds<M>> {
        self.bounds.as_ref()
    }

    /// Certifies `u_nominal` at state `x`: the closest input to it for which every envelope point
    /// satisfies the linearised, noise-robust CBF condition (eq. 6 of the paper).
    ///
    /// # Errors
    /// [`FilterError::NonFinite`] for a NaN or infinite state, input or model;
    /// [`FilterError::NonFiniteBarrier`] when the barrier returns one;
    /// [`FilterError::SolverFailure`] if the solver breaks down. An infeasible problem is not
    /// an error (see [`FilterStatus::Infeasible`]).
    pub fn filter<B: Barrier<N> + ?Sized>(
        &mut self,
        x: &SVector<f64, N>,
        u_nominal: &SVector<f64, M>,
        barrier: &B,
        model: &LinearModel<N, M>,
    ) -> Result<Filtered<M>, FilterError> {
        let mut out = Filtered::default();
        self.filter_into(x, u_nominal, barrier, model, &mut out)?;
        Ok(out)
    }

    /// [`filter`](Self::filter) into an existing outcome, whose memory is reused: once the
    /// buffers have grown to the envelope's size, a tick with the active-set solver does not
    /// allocate.
    ///
    /// # Errors
    /// As [`filter`](Self::filter); `out` is left unspecified on error.
    pub fn filter_into<B: Barrier<N> + ?Sized>(
        &mut self,
        x: &SVector<f64, N>,
        u_nominal: &SVector<f64, M>,
        barrier: &B,
        model: &LinearModel<N, M>,
        out: &mut Filtered<M>,
    ) -> Result<(), FilterError> {
        self.filter_once(x, u_nominal, barrier, model, out)?;
        out.settle_relaxed = false;
        // The settle margin yields to the CBF condition, down to 0: where both cannot hold
        // together, the settled state need only stay in the safe set.
        if matches!(out.status, FilterStatus::Infeasible { .. })
            && let Some(settle) = self.settle
            && settle.margin_m > 0.0
        {
            self.settle = Some(SettleConstraint {
                margin_m: 0.0,
                ..settle
            });
            let again = self.filter_once(x, u_nominal, barrier, model, out);
            self.settle = Some(settle);
            again?;
            out.settle_relaxed = true;
        }
        Ok(())
    }

    fn filter_once<B: Barrier<N> + ?Sized>(
        &mut self,
        x: &SVector<f64, N>,
        u_nominal: &SVector<f64, M>,
        barrier: &B,
        model: &LinearModel<N, M>,
        out: &mut Filtered<M>,
    ) -> Result<(), FilterError> {
        if !all_finite(x) {
            return Err(FilterError::NonFinite { what: "state" });
        }
        if !all_finite(u_nominal) {
            return Err(FilterError::NonFinite {
                what: "nominal input",
            });
        }
        model.validate()?;

        // Eq. (6) for every envelope point:
        //   ∇hᵢᵀ B u ≥ ∇hᵢᵀ (I − A) x + required_changeᵢ + ‖∇hᵢ‖ ε.
        let drift = x - model.a * x;
        self.rows.clear();
        self.rhs.clear();
        self.settle_rows.clear();
        out.constraints.clear();
        for (point, offset) in self.envelope.iter().enumerate() {
            let (h, gradient) = barrier.value_and_gradient(&(x + offset));
            if !h.is_finite() || !all_finite(&gradient) {
                return Err(FilterError::NonFiniteBarrier { point });
            }
            let required_change = self.required_change(h);
            let gradient_norm = gradient.norm();
            self.rows.push(model.b.tr_mul(&gradient));
            self.rhs
                .push(gradient.dot(&drift) + required_change + gradient_norm * model.eps);
            if let Some(settle) = &self.settle {
                // h(S u + oᵢ) ≈ hᵢ + gᵢᵀ (S u − x) ≥ d + margin.
                self.settle_rows.push((
                    settle.settle.tr_mul(&gradient),
                    gradient.dot(x) - h + self.settings.margin_m + settle.margin_m,
                ));
            }
            out.constraints.push(ConstraintReport {
                h,
                gradient_norm,
                required_change,
                margin: 0.0,
                nominal_margin: 0.0,
                multiplier: 0.0,
                active: false,
            });
        }

        for (row, rhs) in &self.settle_rows {
            self.rows.push(*row);
            self.rhs.push(*rhs);
        }

        self.solve(u_nominal)?;
        out.iterations = self.solution.iterations;
        out.refinements = 0;
        out.nonlinear_satisfied = None;
        if self.settings.max_refinements > 0 {
            self.refine(x, u_nominal, barrier, model, out)?;
        }

        let solution = &self.solution;
        out.input = solution.u;
        out.status = match solution.status {
            QpStatus::Unconstrained => FilterStatus::Unchanged,
            QpStatus::Optimal => FilterStatus::Corrected,
            QpStatus::Infeasible { worst_violation } => {
                FilterStatus::Infeasible { worst_violation }
            }
        };
        if matches!(out.status, FilterStatus::Infeasible { .. }) {
            out.nonlinear_satisfied = None;
        }
        for (i, report) in out.constraints.iter_mut().enumerate() {
            report.margin = self.rows[i].dot(&solution.u) - self.rhs[i];
            report.nominal_margin = self.rows[i].dot(u_nominal) - self.rhs[i];
            report.multiplier = solution.multipliers[i];
            report.active = solution.multipliers[i] > 0.0;
        }
        out.nominal_unsafe = out.constraints.iter().any(|c| c.nominal_margin < -1e-9)
            || (self.settings.max_refinements > 0
                && self.nonlinear_violated(x, u_nominal, barrier, model, &out.constraints)?);
        out.bounds_active = solution.lower_multipliers.iter().any(|m| *m > 0.0)
            || solution.upper_multipliers.iter().any(|m| *m > 0.0);
        out.correction_norm = (solution.u - u_nominal).norm();
        out.settled_min_h = match &self.settle {
            Some(settle) => Some(self.settled_min_h(barrier, &settle.settle, &solution.u)?),
            None => None,
        };
        Ok(())
    }

    /// `min h − d` over the envelope placed at the settled state `S u`.
    fn settled_min_h<B: Barrier<N> + ?Sized>(
        &self,
        barrier: &B,
        settle: &SMatrix<f64, N, M>,
        u: &SVector<f64, M>,
    ) -> Result<f64, FilterError> {
        let settled = settle * u;
        let mut min = f64::INFINITY;
        for (point, offset) in self.envelope.iter().enumerate() {
            let h = barrier.value_and_gradient(&(settled + offset)).0;
            if !h.is_finite() {
                return Err(FilterError::NonFiniteBarrier { point });
            }
            min = min.min(h);
        }
        Ok(min - self.settings.margin_m)
    }

    /// The least change of `h̃ = h − d` that the CBF condition demands at a point with value `h`.
    pub fn required_change(&self, h: f64) -> f64 {
        let shifted = h - self.settings.margin_m;
        if shifted >= 0.0 {
            -self.settings.p1 * shifted
        } else {
            self.settings.p2 * -shifted
        }
    }

    fn solve(&mut self, u_nominal: &SVector<f64, M>) -> Result<(), FilterError> {
        let problem = QpProblem::new(*u_nominal, &self.rows, &self.rhs, self.bounds.as_ref())?;
        match self.settings.solver {
            SolverKind::ActiveSet => self.active_set.solve(&problem, &mut self.solution),
            SolverKind::Clarabel => self.clarabel.solve(&problem, &mut self.solution),
        }
    }

    /// Whether input `u` violates the true (nonlinear, noise-robust) condition at some
    /// predicted envelope point.
    fn nonlinear_violated<B: Barrier<N> + ?Sized>(
        &self,
        x: &SVector<f64, N>,
        u: &SVector<f64, M>,
        barrier: &B,
        model: &LinearModel<N, M>,
        constraints: &[ConstraintReport],
    ) -> Result<bool, FilterError> {
        let predicted = model.predict(x, u);
        for (point, (offset, report)) in self.envelope.iter().zip(constraints).enumerate() {
            if predicted_check(barrier, &(predicted + offset), model.eps, report, point)?.is_some()
            {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Sequential-QP refinement: cuts at the predicted envelope points until the nonlinear
    /// condition holds there, or the budget is spent.
    fn refine<B: Barrier<N> + ?Sized>(
        &mut self,
        x: &SVector<f64, N>,
        u_nominal: &SVector<f64, M>,
        barrier: &B,
        model: &LinearModel<N, M>,
        out: &mut Filtered<M>,
    ) -> Result<(), FilterError> {
        let points = self.envelope.len();
        let mut round = 0;
        loop {
            if matches!(self.solution.status, QpStatus::Infeasible { .. }) {
                return Ok(());
            }
            let u = self.solution.u;
            let predicted = model.predict(x, &u);
            let mut violated = false;
            for point in 0..points {
                let z = predicted + self.envelope[point];
                let report = out.constraints[point];
                let Some((h_next, gradient)) =
                    predicted_check(barrier, &z, model.eps, &report, point)?
                else {
                    continue;
                };
                violated = true;
                if round < self.settings.max_refinements {
                    let (z_cut, h_cut, g_cut) = cut_point(
                        barrier,
                        &(x + self.envelope[point]),
                        (z, h_next, gradient),
                        point,
                    )?;
                    // h(A x + B u' + oᵢ) ≈ h(z_c) + ∇h(z_c)ᵀ (z + B (u' − u) − z_c).
                    let row = model.b.tr_mul(&g_cut);
                    self.rhs.push(
                        row.dot(&u) - g_cut.dot(&(z - z_cut)) - h_cut
                            + report.h
                            + report.required_change
                            + g_cut.norm() * model.eps,
                    );
                    self.rows.push(row);
                    out.refinements += 1;
                }
            }
            if let Some(settle) = self.settle {
                let settled = settle.settle * u;
                let floor = self.settings.margin_m + settle.margin_m;
                for point in 0..points {
                    let z = settled + self.envelope[point];
                    let (h_s, gradient) = barrier.value_and_gradient(&z);
                    if !h_s.is_finite() || !all_finite(&gradient) {
                        return Err(FilterError::NonFiniteBarrier { point });
                    }
                    if h_s >= floor - 1e-9 * (1.0 + floor.abs()) {
                        continue;
                    }
                    violated = true;
                    if round < self.settings.max_refinements {
                        let (z_cut, h_cut, g_cut) = cut_point(
                            barrier,
                            &(x + self.envelope[point]),
                            (z, h_s, gradient),
                            point,
                        )?;
                        // h(S u' + oᵢ) ≈ h(z_c) + ∇h(z_c)ᵀ (S u' + oᵢ − z_c) ≥ d + margin.
                        self.rows.push(settle.settle.tr_mul(&g_cut));
                        self.rhs
                            .push(floor - h_cut + g_cut.dot(&(z_cut - self.envelope[point])));
                        out.refinements += 1;
                    }
                }
            }
            if !violated {
                out.nonlinear_satisfied = Some(true);
                return Ok(());
            }
            if round == self.settings.max_refinements {
                out.nonlinear_satisfied = Some(false);
                return Ok(());
            }
            round += 1;
            self.solve(u_nominal)?;
            out.iterations += self.solution.iterations;
        }
    }
}

/// A gradient below this norm is taken as a flat (truncated) field.
const FLAT_GRADIENT: f64 = 1e-12;

/// Where to linearise a cut for the point `z` (with its value and gradient), reached from
/// `start`: at `z` itself, or, where the field is flat there (a truncated, e.g. unknown,
/// region; a cut at `z` would read `0 ≥ deficit`), at the edge of the flat region on the way
/// from `start`, where the field still has a slope.
#[allow(clippy::type_complexity)]
fn cut_point<const N: usize, B: Barrier<N> + ?Sized>(
    barrier: &B,
    start: &SVector<f64, N>,
    at_z: (SVector<f64, N>, f64, SVector<f64, N>),
    point: usize,
) -> Result<(SVector<f64, N>, f64, SVector<f64, N>), FilterError> {
    if at_z.2.norm() < FLAT_GRADIENT {
        Ok(flat_edge(barrier, start, &at_z.0, point)?.unwrap_or(at_z))
    } else {
        Ok(at_z)
    }
}

/// The last point with a slope on the segment from `start` (where the field has a slope) to
/// `end` (where it is flat), by bisection: its position, value and gradient. `None` if the
/// field is flat at `start` too.
#[allow(clippy::type_complexity)]
fn flat_edge<const N: usize, B: Barrier<N> + ?Sized>(
    barrier: &B,
    start: &SVector<f64, N>,
    end: &SVector<f64, N>,
    point: usize,
) -> Result<Option<(SVector<f64, N>, f64, SVector<f64, N>)>, FilterError> {
    let eval = |z: &SVector<f64, N>| {
        let (h, g) = barrier.value_and_gradient(z);
        if h.is_finite() && all_finite(&g) {
            Ok((h, g))
        } else {
            Err(FilterError::NonFiniteBarrier { point })
        }
    };
    let (h0, g0) = eval(start)?;
    if g0.norm() < FLAT_GRADIENT {
        return Ok(None);
    }
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    let mut best = (*start, h0, g0);
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        let z = start + (end - start) * mid;
        let (h, g) = eval(&z)?;
        if g.norm() < FLAT_GRADIENT {
            hi = mid;
        } else {
            lo = mid;
            best = (z, h, g);
        }
    }
    Ok(Some(best))
}

/// The true condition at a predicted envelope point `z`: `None` when it holds, otherwise the
/// barrier's value and gradient there (for a cut). The worst disturbance lowers `h` by at most
/// `‖∇h‖ ε` (to first order).
fn predicted_check<const N: usize, B: Barrier<N> + ?Sized>(
    barrier: &B,
    z: &SVector<f64, N>,
    eps: f64,
    report: &ConstraintReport,
    point: usize,
) -> Result<Option<(f64, SVector<f64, N>)>, FilterError> {
    let (h_next, gradient) = barrier.value_and_gradient(z);
    if !h_next.is_finite() || !all_finite(&gradient) {
        return Err(FilterError::NonFiniteBarrier { point });
    }
    let achieved = h_next - gradient.norm() * eps - report.h;
    let tolerance = 1e-9 * (1.0 + report.h.abs());
    Ok((achieved < report.required_change - tolerance).then_some((h_next, gradient)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Vector2, Vector3};

    /// Safe where `x ≤ 1`: `h` is the distance to the wall.
    fn wall(p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        (1.0 - p.x, Vector3::new(-1.0, 0.0, 0.0))
    }

    fn lag_model(eps: f64) -> LinearModel<3, 3> {
        LinearModel::new(Matrix3::identity() * 0.6, Matrix3::identity() * 0.4, eps).unwrap()
    }

    #[test]
    fn a_correction_lands_exactly_on_the_condition() {
        let model = lag_model(0.1);
        let mut filter = SafetyFilter::new(FilterSettings::default()).unwrap();
        let x = Vector3::new(0.5, 0.0, 1.0);
        let out = filter
            .filter(&x, &Vector3::new(4.0, 2.0, 1.0), &wall, &model)
            .unwrap();
        assert_eq!(out.status, FilterStatus::Corrected);
        assert!(out.nominal_was_unsafe());
        assert_eq!(out.active_constraints().collect::<Vec<_>>(), vec![0]);
        // Analytic: h(x⁺) − ε ≥ (1 − p1) h with x⁺ = 0.6 x + 0.4 u:
        //   1 − 0.3 − 0.4 u_x − 0.1 ≥ 0.55 · 0.5   =>   u_x ≤ 0.8125.
        let expected_x = 0.8125;
        assert!((out.input.x - expected_x).abs() < 1e-12);
        // The other components are untouched.
        assert_eq!((out.input.y, out.input.z), (2.0, 1.0));
        assert!(out.constraints[0].margin.abs() < 1e-12);
        assert!((out.correction_norm - (4.0 - expected_x)).abs() < 1e-12);
    }

    #[test]
    fn recovery_outside_the_safe_set_is_required() {
        // The vehicle is 0.2 m past the wall and the operator asks it to stay. Perfect tracking,
        // no noise: Δh = h(u) − h(x).
        let model = LinearModel::perfect_tracking(0.0).unwrap();
        let settings = FilterSettings {
            p2: 0.1,
            ..FilterSettings::default()
        };
        let mut filter = SafetyFilter::new(settings).unwrap();
        let x = Vector3::new(1.2, 0.0, 1.0);
        let (h, _) = wall(&x);
        assert!(h < 0.0);
        // Under eq. (4) as printed (α = +p2 for h < 0) the condition Δh >= p2 h is met by
        // staying put, and even by drifting further away:
        let printed_condition = |u: &Vector3<f64>| wall(u).0 - h >= settings.p2 * h;
        assert!(printed_condition(&x));
        assert!(printed_condition(&Vector3::new(1.21, 0.0, 1.0)));
        // The filter implements the text: h must grow by p2 |h|.
        let out = filter.filter(&x, &x, &wall, &model).unwrap();
        assert_eq!(out.status, FilterStatus::Corrected);
        let change = wall(&out.input).0 - h;
        assert!(
            (change - settings.p2 * h.abs()).abs() < 1e-12,
            "Δh = {change}"
        );
        assert!(out.constraints[0].required_change > 0.0);
    }

    #[test]
    fn the_margin_keeps_h_above_d() {
        let model = LinearModel::perfect_tracking(0.0).unwrap();
        let settings = FilterSettings {
            margin_m: 0.3,
            p1: 1.0,
            ..FilterSettings::default()
        };
        let mut filter = SafetyFilter::new(settings).unwrap();
        // With p1 = 1 the whole margin above d may be used in one step: u stops at h = d.
        let out = filter
            .filter(
                &Vector3::zeros(),
                &Vector3::new(5.0, 0.0, 0.0),
                &wall,
                &model,
            )
            .unwrap();
        assert!((wall(&out.input).0 - 0.3).abs() < 1e-12);
    }

    #[test]
    fn envelope_points_each_get_a_constraint() {
        // A vehicle with points 0.2 m ahead and behind; only the front one meets the wall.
        let offsets = [Vector3::new(0.2, 0.0, 0.0), Vector3::new(-0.2, 0.0, 0.0)];
        let model = LinearModel::perfect_tracking(0.0).unwrap();
        let settings = FilterSettings {
            p1: 1.0,
            ..FilterSettings::default()
        };
        let mut filter = SafetyFilter::new(settings)
            .unwrap()
            .with_envelope(&offsets)
            .unwrap();
        let out = filter
            .filter(
                &Vector3::zeros(),
                &Vector3::new(5.0, 0.0, 0.0),
                &wall,
                &model,
            )
            .unwrap();
        assert_eq!(out.constraints.len(), 2);
        assert_eq!(out.active_constraints().collect::<Vec<_>>(), vec![0]);
        // The front point stops at the wall: centre at 0.8.
        assert!((out.input.x - 0.8).abs() < 1e-12);
        assert!((out.constraints[0].h - 0.8).abs() < 1e-12);
        assert!((out.constraints[1].h - 1.2).abs() < 1e-12);
    }

    #[test]
    fn bounds_cap_the_step() {
        let model = LinearModel::perfect_tracking(0.0).unwrap();
        let mut filter = SafetyFilter::new(FilterSettings::default()).unwrap();
        let x = Vector3::new(-3.0, 0.0, 0.0);
        filter.set_input_bounds(Some(InputBounds::around(&x, 0.5).unwrap()));
        let out = filter
            .filter(&x, &Vector3::new(0.0, 3.0, 0.0), &wall, &model)
            .unwrap();
        assert_eq!(out.status, FilterStatus::Corrected);
        assert!(out.bounds_active);
        assert_eq!(out.input, Vector3::new(-2.5, 0.5, 0.0));
        // That request also closed in on the wall faster than p1 allows ...
        assert!(out.nominal_was_unsafe());
        // ... this one runs along it: safe, and changed only by the step bound.
        let out = filter
            .filter(&x, &Vector3::new(-3.0, 3.0, 0.0), &wall, &model)
            .unwrap();
        assert_eq!(out.status, FilterStatus::Corrected);
        assert_eq!(out.input, Vector3::new(-3.0, 0.5, 0.0));
        assert!(!out.nominal_was_unsafe());
        assert!(out.constraints[0].nominal_margin > 0.0);
    }

    #[test]
    fn a_gap_narrower_than_the_vehicle_is_infeasible_not_nan() {
        // Walls at y = ±0.2; envelope points at y = ±0.3 are both outside, pulling apart.
        let corridor = |p: &Vector2<f64>| {
            if p.y >= 0.0 {
                (0.2 - p.y, Vector2::new(0.0, -1.0))
            } else {
                (0.2 + p.y, Vector2::new(0.0, 1.0))
            }
        };
        let model = LinearModel::perfect_tracking(0.0).unwrap();
        let offsets = [Vector2::new(0.0, 0.3), Vector2::new(0.0, -0.3)];
        let mut filter = SafetyFilter::new(FilterSettings::default())
            .unwrap()
            .with_envelope(&offsets)
            .unwrap();
        let teleop = Vector2::new(1.0, 0.05);
        let out = filter
            .filter(&Vector2::zeros(), &teleop, &corridor, &model)
            .unwrap();
        let FilterStatus::Infeasible { worst_violation } = out.status else {
            panic!("expected infeasible, got {:?}", out.status);
        };
        assert!(!out.status.is_certified());
        // Each point must gain p2·0.1 while the other loses what it gains: the best compromise
        // is to stay centred, violating both by p2·0.1.
        assert!((worst_violation - 1e-3 * 0.1).abs() < 1e-9);
        assert!(out.input.y.abs() < 1e-9);
        assert!(
            (out.input.x - 1.0).abs() < 1e-9,
            "the free direction follows the operator"
        );
    }

    #[test]
    fn unknown_space_with_a_flat_field_is_infeasible_and_keeps_the_input() {
        // Deep in unknown space the TESDF is −h_b with zero gradient: no input helps.
        let unknown = |_: &Vector3<f64>| (-0.5, Vector3::zeros());
        let model = lag_model(0.1);
        let mut filter = SafetyFilter::new(FilterSettings::default()).unwrap();
        let teleop = Vector3::new(1.0, 2.0, 3.0);
        let out = filter
            .filter(&Vector3::zeros(), &teleop, &unknown, &model)
            .unwrap();
        assert!(matches!(out.status, FilterStatus::Infeasible { .. }));
        assert_eq!(out.input, teleop);
    }

    /// A free ball of radius 1 in unknown space, as a truncated field sees it: `h = 1 − |p|`
    /// clamped to `±0.5`, flat (zero gradient) where clamped.
    fn free_ball(p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        let r = p.norm();
        let h = 1.0 - r;
        if h.abs() >= 0.5 || r == 0.0 {
            (h.clamp(-0.5, 0.5), Vector3::zeros())
        } else {
            (h, -p / r)
        }
    }

    #[test]
    fn a_prediction_into_a_flat_region_is_cut_at_its_edge() {
        // Sideways out of the ball: the linearisation (gradient along -x) sees no change of h,
        // the true field at the predicted point is flat.
        let model = LinearModel::new(Matrix3::zeros(), Matrix3::identity(), 0.0).unwrap();
        let x = Vector3::new(0.6, 0.0, 0.0);
        let teleop = Vector3::new(0.6, 3.0, 0.0);
        let settings = FilterSettings {
            max_refinements: 8,
            ..FilterSettings::default()
        };
        let mut filter = SafetyFilter::new(settings).unwrap();
        let out = filter.filter(&x, &teleop, &free_ball, &model).unwrap();
        assert!(out.nominal_was_unsafe());
        // A cut with the flat gradient would read 0 ≥ deficit: infeasible.
        assert!(out.status.is_certified(), "{:?}", out.status);
        assert_eq!(out.refinements, 8);
        // The true condition at the certified input, h(u) ≥ (1 − p1) h(x), up to what 8 cuts
        // on this concave field reach (cutting planes approach it from outside).
        let (h_u, _) = free_ball(&out.input);
        assert!(h_u >= 0.55 * 0.4 - 1e-4, "h(u) = {h_u}");
        // It still moves the way the operator asked.
        assert!(out.input.y > 0.3, "{:?}", out.input);
    }

    #[test]
    fn refinement_catches_what_the_linearisation_misses() {
        // Inside a room of radius 2 (a concave barrier), 0.1 m from the wall, the operator asks
        // for a 1 m tangential step: to first order h does not change, in truth it drops to
        // about −0.15.
        let room = |p: &Vector3<f64>| (2.0 - p.norm(), -p / p.norm());
        let model = LinearModel::perfect_tracking(0.0).unwrap();
        let x = Vector3::new(1.9, 0.0, 0.0);
        let teleop = Vector3::new(1.9, 1.0, 0.0);
        assert!(room(&teleop).0 < -0.1);

        let mut linear = SafetyFilter::new(FilterSettings::default()).unwrap();
        let out = linear.filter(&x, &teleop, &room, &model).unwrap();
        assert_eq!(out.status, FilterStatus::Unchanged);
        assert_eq!(out.nonlinear_satisfied, None);

        let settings = FilterSettings {
            max_refinements: 8,
            ..FilterSettings::default()
        };
        let mut refined = SafetyFilter::new(settings).unwrap();
        let out = refined.filter(&x, &teleop, &room, &model).unwrap();
        assert_eq!(out.status, FilterStatus::Corrected);
        assert_eq!(out.nonlinear_satisfied, Some(true));
        assert!(out.refinements >= 1);
        // The true condition holds at the next state: h⁺ ≥ (1 − p1) h.
        let h_next = room(&out.input).0;
        assert!(h_next >= (1.0 - 0.45) * 0.1 - 1e-9, "h⁺ = {h_next}");
        // And a safe request is still returned untouched with refinement on.
        let safe = Vector3::new(1.5, 0.1, 0.0);
        let out = refined.filter(&x, &safe, &room, &model).unwrap();
        assert_eq!(out.status, FilterStatus::Unchanged);
        assert_eq!(out.input, safe);
        assert_eq!(out.nonlinear_satisfied, Some(true));
    }

    #[test]
    fn the_settled_reference_keeps_its_margin_where_the_cbf_alone_passes_the_wall() {
        // A slow loop (10 % per period) in front of a wall at x = 1 with offset d = 0.1: the CBF
        // alone certifies a reference beyond the wall; held, it would fly the vehicle into it.
        let model =
            LinearModel::new(Matrix3::identity() * 0.9, Matrix3::identity() * 0.1, 0.05).unwrap();
        let settings = FilterSettings {
            margin_m: 0.1,
            ..FilterSettings::default()
        };
        let x = Vector3::new(0.3, 0.0, 1.0);
        let teleop = Vector3::new(5.0, 0.5, 1.0);
        let mut filter = SafetyFilter::new(settings).unwrap();
        let cbf_only = filter.filter(&x, &teleop, &wall, &model).unwrap();
        assert!(wall(&cbf_only.input).0 < 0.0, "{:?}", cbf_only.input);
        assert_eq!(cbf_only.settled_min_h, None);

        filter.set_settle_constraint(Some(SettleConstraint::identity(0.15).unwrap()));
        let out = filter.filter(&x, &teleop, &wall, &model).unwrap();
        assert_eq!(out.status, FilterStatus::Corrected);
        // Analytic: 1 − u_x − d ≥ 0.15 => u_x ≤ 0.75; y and z untouched.
        assert!((out.input.x - 0.75).abs() < 1e-12, "{:?}", out.input);
        assert_eq!((out.input.y, out.input.z), (0.5, 1.0));
        let settled = out.settled_min_h.unwrap();
        assert!((settled - 0.15).abs() < 1e-12, "{settled}");
        // The CBF condition still holds at the next state.
        let next = model.predict(&x, &out.input);
        assert!(wall(&next).0 - 0.1 - model.eps >= 0.55 * (wall(&x).0 - 0.1) - 1e-12);
    }

    #[test]
    fn the_settle_constraint_is_refined_on_a_curved_barrier() {
        // Inside a room of radius 2: a tangential reference 0.5 m from the wall is fine to first
        // order at x and far outside in truth. Checked against the true barrier at S u.
        let room = |p: &Vector3<f64>| (2.0 - p.norm(), -p / p.norm());
        let model =
            LinearModel::new(Matrix3::identity() * 0.9, Matrix3::identity() * 0.1, 0.0).unwrap();
        let x = Vector3::new(1.5, 0.0, 0.0);
        let teleop = Vector3::new(1.5, 2.0, 0.0);
        let margin = 0.2;
        let mut linear = SafetyFilter::new(FilterSettings::default()).unwrap();
        linear.set_settle_constraint(Some(SettleConstraint::identity(margin).unwrap()));
        let out = linear.filter(&x, &teleop, &room, &model).unwrap();
        assert!(out.settled_min_h.unwrap() < margin - 0.05, "{:?}", out);

        let settings = FilterSettings {
            max_refinements: 8,
            ..FilterSettings::default()
        };
        let mut refined = SafetyFilter::new(settings).unwrap();
        refined.set_settle_constraint(Some(SettleConstraint::identity(margin).unwrap()));
        let out = refined.filter(&x, &teleop, &room, &model).unwrap();
        assert!(out.status.is_certified());
        let h_settled = room(&out.input).0;
        assert!(h_settled >= margin - 1e-3, "h(u) = {h_settled}");
        assert_eq!(out.settled_min_h, Some(h_settled));
        // It still moves the way the operator asked.
        assert!(out.input.y > 0.5, "{:?}", out.input);
    }

    #[test]
    fn a_position_velocity_state_settles_at_the_reference() {
        // 6-state (position, velocity) with S = [I; 0]: the settled state is (u, 0), whatever
        // the state and a model that couples position and velocity.
        let mut a = nalgebra::SMatrix::<f64, 6, 6>::identity() * 0.9;
        for k in 0..3 {
            a[(k, k + 3)] = 0.05;
        }
        let model = LinearModel::<6, 3>::new(
            a,
            nalgebra::SMatrix::<f64, 6, 3>::from_fn(|r, c| if r == c { 0.1 } else { 0.0 }),
            0.0,
        )
        .unwrap();
        let wall6 = |p: &SVector<f64, 6>| {
            (
                1.0 - p[0],
                SVector::<f64, 6>::new(-1.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            )
        };
        let settle = SettleConstraint::new(
            nalgebra::SMatrix::<f64, 6, 3>::from_fn(|r, c| if r == c { 1.0 } else { 0.0 }),
            0.3,
        )
        .unwrap();
        let mut filter = SafetyFilter::<6, 3>::new(FilterSettings::default()).unwrap();
        filter.set_settle_constraint(Some(settle));
        let x = SVector::<f64, 6>::new(0.2, 0.0, 1.0, 0.5, 0.0, 0.0);
        let out = filter
            .filter(&x, &Vector3::new(3.0, 0.0, 1.0), &wall6, &model)
            .unwrap();
        // 1 − u_x ≥ 0.3.
        assert!((out.input.x - 0.7).abs() < 1e-12, "{:?}", out.input);
        assert!(!out.settle_relaxed);
        // The CBF condition at the next state holds too.
        let next = model.predict(&x, &out.input);
        assert!(wall6(&next).0 >= 0.55 * wall6(&x).0 - 1e-12);
    }

    #[test]
    fn the_settle_margin_yields_to_the_cbf_condition_down_to_zero() {
        // A corridor |y| < 0.2, the envelope ±0.05 across it: no reference keeps 0.2 m, but the
        // CBF condition is met by staying near the middle, where the settled state is still
        // inside the corridor.
        let corridor = |p: &Vector3<f64>| {
            let h = 0.2 - p.y.abs();
            (h, Vector3::new(0.0, -p.y.signum(), 0.0))
        };
        let model = LinearModel::perfect_tracking(0.0).unwrap();
        let envelope = [Vector3::new(0.0, 0.05, 0.0), Vector3::new(0.0, -0.05, 0.0)];
        let x = Vector3::new(0.0, 0.01, 1.0);
        let teleop = Vector3::new(0.5, 0.5, 1.0);
        let mut plain = SafetyFilter::new(FilterSettings::default())
            .unwrap()
            .with_envelope(&envelope)
            .unwrap();
        let cbf_only = plain.filter(&x, &teleop, &corridor, &model).unwrap();
        assert!(cbf_only.status.is_certified());
        let mut filter = plain.clone();
        filter.set_settle_constraint(Some(SettleConstraint::identity(0.2).unwrap()));
        let out = filter.filter(&x, &teleop, &corridor, &model).unwrap();
        assert!(out.settle_relaxed);
        // Here the CBF rows are the tighter ones: the same answer as without the constraint.
        assert_eq!((out.status, out.input), (cbf_only.status, cbf_only.input));
        let settled = out.settled_min_h.unwrap();
        assert!((0.0..0.2).contains(&settled), "{settled}");
        // A wide corridor needs no relaxing.
        let wide = |p: &Vector3<f64>| {
            let h = 1.0 - p.y.abs();
            (h, Vector3::new(0.0, -p.y.signum(), 0.0))
        };
        let out = filter.filter(&x, &teleop, &wide, &model).unwrap();
        assert!(!out.settle_relaxed);
        assert!(out.settled_min_h.unwrap() >= 0.2 - 1e-12);
    }

    #[test]
    fn a_bad_settle_constraint_is_an_error() {
        assert!(SettleConstraint::<3, 3>::identity(-0.1).is_err());
        assert!(SettleConstraint::<3, 3>::identity(f64::NAN).is_err());
        assert!(SettleConstraint::<3, 3>::new(Matrix3::identity() * f64::INFINITY, 0.1).is_err());
    }

    #[test]
    fn bad_input_is_an_error() {
        let model = lag_model(0.1);
        let mut filter = SafetyFilter::new(FilterSettings::default()).unwrap();
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        let ok = Vector3::zeros();
        assert_eq!(
            filter.filter(&nan, &ok, &wall, &model).unwrap_err(),
            FilterError::NonFinite { what: "state" }
        );
        assert!(filter.filter(&ok, &nan, &wall, &model).is_err());
        let broken = |_: &Vector3<f64>| (f64::NAN, Vector3::zeros());
        assert_eq!(
            filter.filter(&ok, &ok, &broken, &model).unwrap_err(),
            FilterError::NonFiniteBarrier { point: 0 }
        );
        let mut bad_model = model;
        bad_model.a[(0, 0)] = f64::INFINITY;
        assert!(filter.filter(&ok, &ok, &wall, &bad_model).is_err());
        bad_model = model;
        bad_model.eps = -0.1;
        assert!(filter.filter(&ok, &ok, &wall, &bad_model).is_err());
        assert_eq!(
            filter.set_envelope(&[]).unwrap_err(),
            FilterError::EmptyEnvelope
        );
        assert_eq!(
            filter.envelope().len(),
            1,
            "a failed update keeps the old envelope"
        );
    }

    #[test]
    fn settings_are_validated() {
        for settings in [
            FilterSettings {
                p1: 0.0,
                ..Default::default()
            },
            FilterSettings {
                p1: 1.5,
                ..Default::default()
            },
            FilterSettings {
                p2: -1e-3,
                ..Default::default()
            },
            FilterSettings {
                p2: f64::NAN,
                ..Default::default()
            },
            FilterSettings {
                margin_m: -0.1,
                ..Default::default()
            },
            FilterSettings {
                max_refinements: 1000,
                ..Default::default()
            },
        ] {
            assert!(matches!(
                SafetyFilter::<3, 3>::new(settings),
                Err(FilterError::InvalidSetting { .. })
            ));
        }
        let defaults = FilterSettings::default();
        assert_eq!(
            (defaults.p1, defaults.p2, defaults.margin_m),
            (0.45, 1e-3, 0.0)
        );
    }

    #[test]
    fn clarabel_path_gives_the_same_answer() {
        let model = lag_model(0.1);
        let offsets = [Vector3::new(0.2, 0.1, 0.0), Vector3::new(0.2, -0.1, 0.0)];
        let mut exact = SafetyFilter::new(FilterSettings::default())
            .unwrap()
            .with_envelope(&offsets)
            .unwrap();
        let mut ipm = SafetyFilter::new(FilterSettings {
            solver: SolverKind::Clarabel,
            ..FilterSettings::default()
        })
        .unwrap()
        .with_envelope(&offsets)
        .unwrap();
        let x = Vector3::new(0.3, 0.0, 0.0);
        let u = Vector3::new(3.0, -1.0, 0.5);
        let a = exact.filter(&x, &u, &wall, &model).unwrap();
        let b = ipm.filter(&x, &u, &wall, &model).unwrap();
        assert_eq!(a.status, b.status);
        assert!((a.input - b.input).norm() < 1e-8);
    }

    #[test]
    fn filter_into_reuses_the_outcome() {
        let model = lag_model(0.1);
        let mut filter = SafetyFilter::new(FilterSettings::default()).unwrap();
        let mut out = Filtered::default();
        for step in 0..3 {
            let x = Vector3::new(0.1 * step as f64, 0.0, 0.0);
            filter
                .filter_into(&x, &Vector3::new(3.0, 0.0, 0.0), &wall, &model, &mut out)
                .unwrap();
            assert_eq!(out.constraints.len(), 1);
            assert_eq!(out.status, FilterStatus::Corrected);
        }
    }
}
