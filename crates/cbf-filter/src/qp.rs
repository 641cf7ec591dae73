//! The quadratic program behind the filter, and the two solvers that answer it.
//!
//! Every safety-filter tick is a Euclidean projection of the nominal input onto a polyhedron:
//!
//! ```text
//! minimise    ½ ‖u − u₀‖²
//! subject to  nᵢᵀ u ≥ bᵢ          (i = 1 … k, one row per barrier constraint)
//!             l ≤ u ≤ h           (optional box bounds, components may be infinite)
//! ```
//!
//! [`ActiveSetSolver`] answers it exactly with the dual active-set method of Goldfarb and Idnani
//! (Math. Programming 27, 1983), specialised to an identity Hessian: it starts from the
//! unconstrained optimum `u₀` (so a safe input comes back bit for bit), adds the most violated
//! constraint at each step while keeping the dual feasible, and needs no allocation once its
//! buffers have grown to the problem size. [`ClarabelSolver`] hands the same problem to the
//! Clarabel interior-point solver; it is slower, and serves as the general path and as the
//! reference in tests.
//!
//! When the constraints cannot all hold (say, the envelope points of a vehicle wedged in a gap
//! narrower than itself), both solvers return the input that minimises the worst violation
//! `max(0, maxᵢ bᵢ − nᵢᵀ u)` over the box, and among those the one closest to `u₀`, with
//! [`QpStatus::Infeasible`] saying by how much.
//!
//! ```
//! use cbf_filter::qp::{ActiveSetSolver, QpProblem, QpSolution, QpSolver, QpStatus};
//! use nalgebra::Vector2;
//!
//! // Project (2, 2) onto the half-plane x + y <= 2, written as -x - y >= -2.
//! let rows = [Vector2::new(-1.0, -1.0)];
//! let rhs = [-2.0];
//! let problem = QpProblem::new(Vector2::new(2.0, 2.0), &rows, &rhs, None)?;
//! let mut solver = ActiveSetSolver::new();
//! let mut solution = QpSolution::new();
//! solver.solve(&problem, &mut solution)?;
//! assert_eq!(solution.status, QpStatus::Optimal);
//! assert!((solution.u - Vector2::new(1.0, 1.0)).norm() < 1e-12);
//! assert!((solution.multipliers[0] - 1.0).abs() < 1e-12);
//! # Ok::<(), cbf_filter::FilterError>(())
//! ```

use nalgebra::SVector;

use crate::{FilterError, InputBounds};

/// One instance of the projection problem. It borrows its data, so building it costs nothing.
#[derive(Clone, Copy, Debug)]
pub struct QpProblem<'a, const M: usize> {
    target: SVector<f64, M>,
    rows: &'a [SVector<f64, M>],
    rhs: &'a [f64],
    bounds: Option<&'a InputBounds<M>>,
}

impl<'a, const M: usize> QpProblem<'a, M> {
    /// The problem `min ½‖u − target‖²` s.t. `rows[i]ᵀ u ≥ rhs[i]` and `u` within `bounds`.
    ///
    /// # Errors
    /// [`FilterError::DimensionMismatch`] when `rows` and `rhs` differ in length,
    /// [`FilterError::NonFinite`] when any number is NaN or infinite.
    pub fn new(
        target: SVector<f64, M>,
        rows: &'a [SVector<f64, M>],
        rhs: &'a [f64],
        bounds: Option<&'a InputBounds<M>>,
    ) -> Result<Self, FilterError> {
        if rows.len() != rhs.len() {
            return Err(FilterError::DimensionMismatch {
                rows: rows.len(),
                rhs: rhs.len(),
            });
        }
        if !all_finite(&target) {
            return Err(FilterError::NonFinite { what: "QP target" });
        }
        if !rows.iter().all(all_finite) {
            return Err(FilterError::NonFinite {
                what: "constraint row",
            });
        }
        if !finite_slice(rhs) {
            return Err(FilterError::NonFinite {
                what: "constraint right-hand side",
            });
        }
        Ok(Self {
            target,
            rows,
            rhs,
            bounds,
        })
    }

    /// The point being projected.
    pub fn target(&self) -> &SVector<f64, M> {
        &self.target
    }

    /// The constraint rows `nᵢ`.
    pub fn rows(&self) -> &[SVector<f64, M>] {
        self.rows
    }

    /// The right-hand sides `bᵢ`.
    pub fn rhs(&self) -> &[f64] {
        self.rhs
    }

    /// The box bounds, if any.
    pub fn bounds(&self) -> Option<&InputBounds<M>> {
        self.bounds
    }

    /// Number of general (non-box) constraints.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// `true` when there is no general constraint.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The worst violation `max(0, maxᵢ bᵢ − nᵢᵀ u)` of the general constraints at `u`.
    pub fn worst_violation(&self, u: &SVector<f64, M>) -> f64 {
        self.rows
            .iter()
            .zip(self.rhs)
            .map(|(n, b)| b - n.dot(u))
            .fold(0.0, f64::max)
    }

    /// `target` clamped into the box (the box alone is always feasible).
    pub(crate) fn clamped_target(&self) -> SVector<f64, M> {
        match self.bounds {
            Some(bounds) => bounds.clamp(&self.target),
            None => self.target,
        }
    }
}

/// How a solve ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum QpStatus {
    /// The target itself satisfies every constraint; `u` is the target, bit for bit.
    Unconstrained,
    /// Some constraints are active; `u` is the exact projection.
    Optimal,
    /// No input satisfies every constraint together with the box. `u` minimises the worst
    /// violation (over the box), then the distance to the target; `worst_violation` is that
    /// smallest possible violation, in the units of the constraints.
    Infeasible {
        /// `max(0, maxᵢ bᵢ − nᵢᵀ u)` at the returned `u`.
        worst_violation: f64,
    },
}

/// The answer of a solver; reused across solves so that the hot path does not allocate.
#[derive(Clone, Debug, PartialEq)]
pub struct QpSolution<const M: usize> {
    /// The solution.
    pub u: SVector<f64, M>,
    /// How the solve ended.
    pub status: QpStatus,
    /// Lagrange multiplier of each general constraint (`≥ 0`; positive only when active).
    pub multipliers: Vec<f64>,
    /// Multipliers of the lower box bounds.
    pub lower_multipliers: SVector<f64, M>,
    /// Multipliers of the upper box bounds.
    pub upper_multipliers: SVector<f64, M>,
    /// Iterations the solver took (active-set changes, or interior-point iterations).
    pub iterations: usize,
}

impl<const M: usize> Default for QpSolution<M> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const M: usize> QpSolution<M> {
    /// An empty solution, to be filled by a solver.
    pub fn new() -> Self {
        Self {
            u: SVector::zeros(),
            status: QpStatus::Unconstrained,
            multipliers: Vec::new(),
            lower_multipliers: SVector::zeros(),
            upper_multipliers: SVector::zeros(),
            iterations: 0,
        }
    }

    /// The largest violation of the Karush-Kuhn-Tucker conditions of a feasible problem at this
    /// solution: primal feasibility, and, relative to `1 + max λ` (multipliers grow without
    /// bound as constraints approach linear dependence), stationarity
    /// `u − u₀ − Σ λᵢ nᵢ − λₗ + λₕ = 0`, dual feasibility `λ ≥ 0` and complementarity
    /// `λᵢ (nᵢᵀ u − bᵢ) = 0`. Tests use it as an independent check of any solver's answer.
    pub fn kkt_residual(&self, problem: &QpProblem<'_, M>) -> f64 {
        let scale = 1.0
            + self
                .multipliers
                .iter()
                .chain(self.lower_multipliers.iter())
                .chain(self.upper_multipliers.iter())
                .fold(0.0, |m: f64, l| m.max(l.abs()));
        let mut gradient = self.u - problem.target;
        let mut worst: f64 = 0.0;
        let mut primal: f64 = 0.0;
        for ((n, b), lambda) in problem.rows.iter().zip(problem.rhs).zip(&self.multipliers) {
            gradient -= n * *lambda;
            let slack = n.dot(&self.u) - b;
            primal = primal.max(-slack);
            worst = worst.max(-lambda).max((lambda * slack).abs());
        }
        if let Some(bounds) = problem.bounds {
            for j in 0..M {
                let (lo, hi) = (bounds.lower()[j], bounds.upper()[j]);
                let (ml, mh) = (self.lower_multipliers[j], self.upper_multipliers[j]);
                gradient[j] += mh - ml;
                worst = worst.max(-ml).max(-mh);
                if lo.is_finite() {
                    let slack = self.u[j] - lo;
                    primal = primal.max(-slack);
                    worst = worst.max((ml * slack).abs());
                } else {
                    worst = worst.max(ml.abs());
                }
                if hi.is_finite() {
                    let slack = hi - self.u[j];
                    primal = primal.max(-slack);
                    worst = worst.max((mh * slack).abs());
                } else {
                    worst = worst.max(mh.abs());
                }
            }
        }
        primal.max(worst.max(gradient.amax()) / scale)
    }

    fn reset(&mut self, problem: &QpProblem<'_, M>) {
        self.u = problem.target;
        self.status = QpStatus::Unconstrained;
        self.multipliers.clear();
        self.multipliers.resize(problem.len(), 0.0);
        self.lower_multipliers = SVector::zeros();
        self.upper_multipliers = SVector::zeros();
        self.iterations = 0;
    }
}

/// A solver of [`QpProblem`]s. Both of this crate's solvers implement it, so the filter (and a
/// user) can switch between them without touching anything else.
pub trait QpSolver<const M: usize> {
    /// Solve `problem` into `solution` (whose buffers are reused).
    ///
    /// # Errors
    /// [`FilterError::SolverFailure`] when the solver cannot answer (an iteration limit, a
    /// numerical breakdown); `solution` then holds the best input found, which satisfies the box.
    fn solve(
        &mut self,
        problem: &QpProblem<'_, M>,
        solution: &mut QpSolution<M>,
    ) -> Result<(), FilterError>;
}

/// Goldfarb-Idnani dual active-set solver for the projection problem; exact and allocation-free
/// once warmed up. See the [module docs](self).
#[derive(Clone, Debug)]
pub struct ActiveSetSolver<const M: usize> {
    /// A constraint counts as satisfied when `nᵢᵀ u − bᵢ ≥ −tol (1 + |bᵢ|)`.
    feasibility_tolerance: f64,
    /// Every constraint of the current problem, flattened: the general rows first (the only ones
    /// the fallback relaxes), then the finite box bounds as `±e_j`.
    constraints: Vec<Constraint<M>>,
    /// Number of general rows at the front of `constraints`.
    general: usize,
    /// `in_working_set[i]` for every constraint.
    in_working_set: Vec<bool>,
    /// Working set: indices into `constraints`.
    active: [usize; M],
    /// Multipliers of the working set.
    lambda: [f64; M],
    /// Orthonormal basis of the span of the working set's normals (first `q` columns).
    basis: [SVector<f64, M>; M],
    /// Upper triangular factor: `normal(active[j]) = Σ_{i ≤ j} r[i][j] basis[i]`.
    r: [[f64; M]; M],
    /// Number of constraints in the working set.
    q: usize,
    u: SVector<f64, M>,
}

impl<const M: usize> Default for ActiveSetSolver<M> {
    fn default() -> Self {
        Self::new()
    }
}

/// The outcome of one active-set run on a (possibly relaxed) problem.
enum Run {
    Feasible { iterations: usize },
    Infeasible { iterations: usize },
}

/// Where a flattened constraint came from.
#[derive(Clone, Copy, Debug)]
enum Origin {
    Row(usize),
    Lower(usize),
    Upper(usize),
}

/// One constraint `normalᵀ u ≥ rhs`, with what the inner loop needs precomputed.
#[derive(Clone, Copy, Debug)]
struct Constraint<const M: usize> {
    normal: SVector<f64, M>,
    rhs: f64,
    /// `‖normal‖`.
    norm: f64,
    /// `feasibility_tolerance · (1 + |rhs|)`.
    tolerance: f64,
    origin: Origin,
}

/// Relative size below which a step direction counts as zero (the new normal is dependent on
/// the working set's).
const DEPENDENCE_TOLERANCE: f64 = 1e-10;
/// Largest number of bisection steps of the infeasible fallback (the bracket halves each step).
const MAX_BISECTIONS: usize = 200;

impl<const M: usize> ActiveSetSolver<M> {
    /// A solver with the default feasibility tolerance (`1e-11`, relative to `1 + |bᵢ|`).
    pub fn new() -> Self {
        Self {
            feasibility_tolerance: 1e-11,
            constraints: Vec::new(),
            general: 0,
            in_working_set: Vec::new(),
            active: [0; M],
            lambda: [0.0; M],
            basis: [SVector::zeros(); M],
            r: [[0.0; M]; M],
            q: 0,
            u: SVector::zeros(),
        }
    }

    /// A solver that counts `nᵢᵀ u − bᵢ ≥ −tolerance (1 + |bᵢ|)` as satisfied.
    ///
    /// # Errors
    /// [`FilterError::InvalidSetting`] unless `tolerance` is finite and in `[0, 1e-3]`.
    pub fn with_tolerance(tolerance: f64) -> Result<Self, FilterError> {
        if !(0.0..=1e-3).contains(&tolerance) {
            return Err(FilterError::InvalidSetting {
                name: "feasibility_tolerance",
                value: tolerance,
                requirement: "finite, in [0, 1e-3]",
            });
        }
        Ok(Self {
            feasibility_tolerance: tolerance,
            ..Self::new()
        })
    }

    /// Flattens the problem's rows and finite bounds into `self.constraints`.
    fn load(&mut self, problem: &QpProblem<'_, M>) {
        let tol = self.feasibility_tolerance;
        self.constraints.clear();
        for (i, (normal, rhs)) in problem.rows.iter().zip(problem.rhs).enumerate() {
            self.constraints.push(Constraint {
                normal: *normal,
                rhs: *rhs,
                norm: normal.norm(),
                tolerance: tol * (1.0 + rhs.abs()),
                origin: Origin::Row(i),
            });
        }
        self.general = self.constraints.len();
        if let Some(bounds) = problem.bounds {
            for j in 0..M {
                let axis = |sign: f64| {
                    let mut e = SVector::zeros();
                    e[j] = sign;
                    e
                };
                let (lo, hi) = (bounds.lower()[j], bounds.upper()[j]);
                if lo.is_finite() {
                    self.constraints.push(Constraint {
                        normal: axis(1.0),
                        rhs: lo,
                        norm: 1.0,
                        tolerance: tol * (1.0 + lo.abs()),
                        origin: Origin::Lower(j),
                    });
                }
                if hi.is_finite() {
                    self.constraints.push(Constraint {
                        normal: axis(-1.0),
                        rhs: -hi,
                        norm: 1.0,
                        tolerance: tol * (1.0 + hi.abs()),
                        origin: Origin::Upper(j),
                    });
                }
            }
        }
        self.in_working_set.clear();
        self.in_working_set.resize(self.constraints.len(), false);
        self.q = 0;
    }

    /// Right-hand side of constraint `index`, general rows relaxed by `relax`.
    fn rhs(&self, index: usize, relax: f64) -> f64 {
        let c = &self.constraints[index];
        if index < self.general {
            c.rhs - relax
        } else {
            c.rhs
        }
    }

    /// The most violated constraint outside the working set at `self.u`, scored by its
    /// distance in `u` space.
    fn most_violated(&self, relax: f64) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64, f64)> = None;
        for (index, c) in self.constraints.iter().enumerate() {
            let b = self.rhs(index, relax);
            let slack = c.normal.dot(&self.u) - b;
            if slack >= -c.tolerance || self.in_working_set[index] {
                continue;
            }
            // A zero row cannot be satisfied by any step: rank it first, so that infeasibility
            // is found at once.
            let score = if c.norm > 0.0 {
                slack / c.norm
            } else {
                f64::NEG_INFINITY
            };
            if best.is_none_or(|(_, s, _)| score < s) {
                best = Some((index, score, slack));
            }
        }
        best.map(|(index, _, slack)| (index, slack))
    }

    /// Rebuild the orthonormal basis and `r` from the working set (after a drop).
    fn refactor(&mut self) {
        for column in 0..self.q {
            let n = self.constraints[self.active[column]].normal;
            let (v, coefficients) = self.orthogonalise(&n, column);
            for (i, c) in coefficients.iter().enumerate().take(column) {
                self.r[i][column] = *c;
            }
            let norm = v.norm();
            self.r[column][column] = norm;
            self.basis[column] = if norm > 0.0 { v / norm } else { v };
        }
    }

    /// `n` minus its projection onto the first `columns` basis vectors (Gram-Schmidt, twice for
    /// numerical orthogonality), and the coefficients of that projection.
    fn orthogonalise(&self, n: &SVector<f64, M>, columns: usize) -> (SVector<f64, M>, [f64; M]) {
        let mut v = *n;
        let mut coefficients = [0.0; M];
        if columns == 0 {
            return (v, coefficients);
        }
        for _ in 0..2 {
            for (i, c) in coefficients.iter_mut().enumerate().take(columns) {
                let d = self.basis[i].dot(&v);
                v -= self.basis[i] * d;
                *c += d;
            }
        }
        (v, coefficients)
    }

    fn drop_constraint(&mut self, position: usize) {
        self.in_working_set[self.active[position]] = false;
        for j in position..self.q - 1 {
            self.active[j] = self.active[j + 1];
            self.lambda[j] = self.lambda[j + 1];
        }
        self.q -= 1;
        self.refactor();
    }

    /// One Goldfarb-Idnani run from `target`, on the loaded problem with general rows relaxed
    /// by `relax`. Leaves the iterate, working set and multipliers in `self`.
    fn run(&mut self, target: &SVector<f64, M>, relax: f64) -> Result<Run, FilterError> {
        self.u = *target;
        for j in 0..self.q {
            self.in_working_set[self.active[j]] = false;
        }
        self.q = 0;
        let max_iterations = 10 * self.constraints.len() + 50;
        let mut iterations = 0;

        while let Some((p, mut slack)) = self.most_violated(relax) {
            let n_p = self.constraints[p].normal;
            let n_norm = self.constraints[p].norm;
            let b_p = self.rhs(p, relax);
            let mut lambda_p = 0.0;
            loop {
                iterations += 1;
                if iterations > max_iterations {
                    return Err(FilterError::SolverFailure {
                        solver: "active-set",
                        reason: "iteration limit reached (cycling on a degenerate problem)",
                    });
                }
                // Step direction in the primal (z) and in the working set's multipliers (−r).
                let (z, d) = self.orthogonalise(&n_p, self.q);
                let mut r = [0.0; M];
                for j in (0..self.q).rev() {
                    let mut s = d[j];
                    for (l, r_l) in r.iter().enumerate().take(self.q).skip(j + 1) {
                        s -= self.r[j][l] * r_l;
                    }
                    r[j] = s / self.r[j][j];
                }
                // Partial step: the largest dual step that keeps every multiplier >= 0.
                let mut partial = f64::INFINITY;
                let mut leaving = None;
                for (j, (r_j, lambda_j)) in r.iter().zip(&self.lambda).take(self.q).enumerate() {
                    if *r_j > 1e-14 * n_norm.max(1.0) {
                        let ratio = lambda_j / r_j;
                        if ratio < partial {
                            partial = ratio;
                            leaving = Some(j);
                        }
                    }
                }
                // Full step: the primal step that makes constraint p hold with equality.
                // (Clamped at zero: after a partial step the constraint may already hold to
                // rounding, and then joins the working set with a zero step, keeping its
                // multiplier and so the stationarity u − u₀ = Σ λ n.)
                let zz = z.norm_squared();
                let full = if zz.sqrt() > DEPENDENCE_TOLERANCE * n_norm {
                    (-slack).max(0.0) / zz
                } else {
                    f64::INFINITY
                };
                let step = partial.min(full);
                if step == f64::INFINITY {
                    return Ok(Run::Infeasible { iterations });
                }
                if full.is_finite() {
                    self.u += z * step;
                }
                for (lambda, r_j) in self.lambda.iter_mut().zip(&r).take(self.q) {
                    *lambda = (*lambda - step * r_j).max(0.0);
                }
                lambda_p += step;
                if full <= partial {
                    // Constraint p joins the working set.
                    let norm = zz.sqrt();
                    let column = self.q;
                    for (i, d_i) in d.iter().enumerate().take(column) {
                        self.r[i][column] = *d_i;
                    }
                    self.r[column][column] = norm;
                    self.basis[column] = z / norm;
                    self.active[column] = p;
                    self.lambda[column] = lambda_p;
                    self.in_working_set[p] = true;
                    self.q += 1;
                    break;
                }
                // Otherwise a constraint leaves the working set and p is tried again.
                if let Some(position) = leaving {
                    self.drop_constraint(position);
                }
                slack = n_p.dot(&self.u) - b_p;
            }
        }
        Ok(Run::Feasible { iterations })
    }

    fn export(&self, problem: &QpProblem<'_, M>, solution: &mut QpSolution<M>) {
        // Box bounds hold to the tolerance; clamping makes them hold exactly (moving `u` by at
        // most the tolerance).
        solution.u = match problem.bounds {
            Some(bounds) => bounds.clamp(&self.u),
            None => self.u,
        };
        solution.multipliers.iter_mut().for_each(|m| *m = 0.0);
        solution.lower_multipliers = SVector::zeros();
        solution.upper_multipliers = SVector::zeros();
        for (&index, &lambda) in self.active[..self.q].iter().zip(&self.lambda) {
            match self.constraints[index].origin {
                Origin::Row(i) => solution.multipliers[i] = lambda,
                Origin::Lower(j) => solution.lower_multipliers[j] = lambda,
                Origin::Upper(j) => solution.upper_multipliers[j] = lambda,
            }
        }
    }

    /// The infeasible fallback: the smallest relaxation `t` of the general rows for which the
    /// problem is feasible, found by bisection on the exact feasibility test of the active-set
    /// run, then the projection onto the problem relaxed by that `t`.
    fn fallback(
        &mut self,
        problem: &QpProblem<'_, M>,
        solution: &mut QpSolution<M>,
    ) -> Result<(), FilterError> {
        let clamped = problem.clamped_target();
        // At the clamped target every relaxed row holds with t = its worst violation.
        let mut hi = problem.worst_violation(&clamped);
        let mut lo = 0.0;
        let mut iterations = solution.iterations;
        let mut feasible_at_hi = false;
        for _ in 0..4 {
            match self.run(problem.target(), hi)? {
                Run::Feasible { iterations: it } => {
                    iterations += it;
                    feasible_at_hi = true;
                    break;
                }
                Run::Infeasible { iterations: it } => {
                    iterations += it;
                    hi = hi * 2.0 + 1e-12;
                }
            }
        }
        if !feasible_at_hi {
            // Numerically hopeless: the clamped target is a valid, bounded answer.
            solution.u = clamped;
            solution.multipliers.iter_mut().for_each(|m| *m = 0.0);
            solution.status = QpStatus::Infeasible {
                worst_violation: problem.worst_violation(&clamped),
            };
            solution.iterations = iterations;
            return Ok(());
        }
        for _ in 0..MAX_BISECTIONS {
            if hi - lo <= 1e-13 * (1.0 + hi) {
                break;
            }
            let mid = 0.5 * (lo + hi);
            match self.run(problem.target(), mid)? {
                Run::Feasible { iterations: it } => {
                    iterations += it;
                    hi = mid;
                }
                Run::Infeasible { iterations: it } => {
                    iterations += it;
                    lo = mid;
                }
            }
        }
        match self.run(problem.target(), hi)? {
            Run::Feasible { iterations: it } => iterations += it,
            Run::Infeasible { .. } => {
                return Err(FilterError::SolverFailure {
                    solver: "active-set",
                    reason: "relaxed problem lost feasibility during the fallback",
                });
            }
        }
        self.export(problem, solution);
        solution.status = QpStatus::Infeasible {
            worst_violation: problem.worst_violation(&solution.u),
        };
        solution.iterations = iterations;
        Ok(())
    }
}

impl<const M: usize> QpSolver<M> for ActiveSetSolver<M> {
    fn solve(
        &mut self,
        problem: &QpProblem<'_, M>,
        solution: &mut QpSolution<M>,
    ) -> Result<(), FilterError> {
        solution.reset(problem);
        self.load(problem);
        let result = self.run(problem.target(), 0.0);
        match result {
            Ok(Run::Feasible { iterations }) => {
                solution.iterations = iterations;
                if iterations == 0 {
                    // Nothing was violated: the target comes back untouched.
                    return Ok(());
                }
                self.export(problem, solution);
                solution.status = QpStatus::Optimal;
                Ok(())
            }
            Ok(Run::Infeasible { iterations }) => {
                solution.iterations = iterations;
                self.fallback(problem, solution)
            }
            Err(error) => {
                solution.u = problem.clamped_target();
                Err(error)
            }
        }
    }
}

#[inline]
pub(crate) fn all_finite<const M: usize>(v: &SVector<f64, M>) -> bool {
    finite_slice(v.as_slice())
}

/// `true` when every value is finite.
#[inline]
pub(crate) fn finite_slice(values: &[f64]) -> bool {
    values.iter().all(|v| v.is_finite())
}

pub use crate::clarabel_qp::ClarabelSolver;

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Vector2, Vector3};

    fn solve<const M: usize>(problem: &QpProblem<'_, M>) -> QpSolution<M> {
        let mut solver = ActiveSetSolver::new();
        let mut solution = QpSolution::new();
        solver.solve(problem, &mut solution).unwrap();
        solution
    }

    #[test]
    fn feasible_target_comes_back_bit_for_bit() {
        let rows = [Vector2::new(1.0, 0.0)];
        let rhs = [-1.0];
        let target = Vector2::new(0.1 + 0.2, -7.25);
        let problem = QpProblem::new(target, &rows, &rhs, None).unwrap();
        let solution = solve(&problem);
        assert_eq!(solution.status, QpStatus::Unconstrained);
        assert_eq!(solution.u.as_slice(), target.as_slice());
        assert_eq!(solution.iterations, 0);
    }

    #[test]
    fn projection_onto_a_corner_activates_both_faces() {
        // u0 = (2, 3) projected onto {x <= 1, y <= 1}: the corner (1, 1).
        let rows = [Vector2::new(-1.0, 0.0), Vector2::new(0.0, -1.0)];
        let rhs = [-1.0, -1.0];
        let problem = QpProblem::new(Vector2::new(2.0, 3.0), &rows, &rhs, None).unwrap();
        let solution = solve(&problem);
        assert_eq!(solution.status, QpStatus::Optimal);
        assert!((solution.u - Vector2::new(1.0, 1.0)).norm() < 1e-14);
        assert!((solution.multipliers[0] - 1.0).abs() < 1e-14);
        assert!((solution.multipliers[1] - 2.0).abs() < 1e-14);
        assert!(solution.kkt_residual(&problem) < 1e-14);
    }

    /// The projection by brute force: the closest feasible point among the equality-constrained
    /// projections onto every subset of at most `M` constraints.
    fn brute_force<const M: usize>(problem: &QpProblem<'_, M>) -> Option<SVector<f64, M>> {
        use nalgebra::{DMatrix, DVector};
        let k = problem.len();
        let mut best: Option<SVector<f64, M>> = None;
        for mask in 0u32..(1 << k) {
            let subset: Vec<usize> = (0..k).filter(|i| mask & (1 << i) != 0).collect();
            if subset.len() > M {
                continue;
            }
            let n = DMatrix::from_fn(M, subset.len(), |r, c| problem.rows()[subset[c]][r]);
            let b = DVector::from_fn(subset.len(), |i, _| {
                problem.rhs()[subset[i]] - problem.rows()[subset[i]].dot(problem.target())
            });
            let u = if subset.is_empty() {
                *problem.target()
            } else {
                let Some(lambda) = (n.transpose() * &n).lu().solve(&b) else {
                    continue;
                };
                let step = &n * lambda;
                problem.target() + SVector::<f64, M>::from_iterator(step.iter().copied())
            };
            let feasible = problem
                .rows()
                .iter()
                .zip(problem.rhs())
                .all(|(row, rhs)| row.dot(&u) >= rhs - 1e-9);
            let closer =
                best.is_none_or(|b| (u - problem.target()).norm() < (b - problem.target()).norm());
            if feasible && closer {
                best = Some(u);
            }
        }
        best
    }

    #[test]
    fn matches_brute_force_on_random_small_problems() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut optimal = 0;
        for trial in 0..3000 {
            let k = rng.random_range(1..=6);
            // A point known to be feasible keeps most instances feasible, so the brute force
            // has an answer; the target is elsewhere.
            let inside = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let rows: Vec<Vector3<f64>> = (0..k)
                .map(|_| Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)))
                .collect();
            let rhs: Vec<f64> = rows
                .iter()
                .map(|n| n.dot(&inside) - rng.random_range(0.0..0.5))
                .collect();
            let target = Vector3::from_fn(|_, _| rng.random_range(-3.0..3.0));
            let problem = QpProblem::new(target, &rows, &rhs, None).unwrap();
            let solution = solve(&problem);
            let expected = brute_force(&problem).expect("feasible by construction");
            assert!(
                (solution.u - expected).norm() < 1e-9,
                "trial {trial}: {:?} vs brute force {:?}",
                solution.u,
                expected
            );
            assert!(solution.kkt_residual(&problem) < 1e-9, "trial {trial}");
            if solution.status == QpStatus::Optimal {
                optimal += 1;
            }
        }
        assert!(
            optimal > 1000,
            "too few instances had active constraints: {optimal}"
        );
    }

    #[test]
    fn box_bounds_clip_and_report_multipliers() {
        let bounds = InputBounds::new(Vector3::repeat(-1.0), Vector3::repeat(1.0)).unwrap();
        let problem =
            QpProblem::new(Vector3::new(3.0, 0.5, -2.0), &[], &[], Some(&bounds)).unwrap();
        let solution = solve(&problem);
        assert_eq!(solution.status, QpStatus::Optimal);
        assert!((solution.u - Vector3::new(1.0, 0.5, -1.0)).norm() < 1e-15);
        assert!((solution.upper_multipliers[0] - 2.0).abs() < 1e-15);
        assert!((solution.lower_multipliers[2] - 1.0).abs() < 1e-15);
        assert!(solution.kkt_residual(&problem) < 1e-14);
    }

    #[test]
    fn infinite_bound_components_are_absent() {
        let bounds = InputBounds::new(
            Vector2::new(f64::NEG_INFINITY, 0.0),
            Vector2::new(1.0, f64::INFINITY),
        )
        .unwrap();
        let problem = QpProblem::new(Vector2::new(-5.0, 5.0), &[], &[], Some(&bounds)).unwrap();
        let solution = solve(&problem);
        assert_eq!(solution.status, QpStatus::Unconstrained);
        assert_eq!(solution.u, Vector2::new(-5.0, 5.0));
    }

    #[test]
    fn parallel_conflicting_constraints_minimise_the_worst_violation() {
        // x >= 1 and -x >= 1 (x <= -1): the best compromise is x = 0, violating both by 1.
        let rows = [Vector2::new(1.0, 0.0), Vector2::new(-1.0, 0.0)];
        let rhs = [1.0, 1.0];
        let problem = QpProblem::new(Vector2::new(0.7, 2.0), &rows, &rhs, None).unwrap();
        let solution = solve(&problem);
        let QpStatus::Infeasible { worst_violation } = solution.status else {
            panic!("expected infeasible, got {:?}", solution.status);
        };
        assert!((worst_violation - 1.0).abs() < 1e-9);
        // The free coordinate stays at the target: closest among the minimisers.
        assert!((solution.u - Vector2::new(0.0, 2.0)).norm() < 1e-9);
    }

    #[test]
    fn a_zero_row_with_positive_rhs_is_infeasible_and_leaves_the_target() {
        let rows = [Vector3::zeros()];
        let rhs = [0.25];
        let target = Vector3::new(1.0, 2.0, 3.0);
        let problem = QpProblem::new(target, &rows, &rhs, None).unwrap();
        let solution = solve(&problem);
        let QpStatus::Infeasible { worst_violation } = solution.status else {
            panic!("expected infeasible");
        };
        assert!((worst_violation - 0.25).abs() < 1e-12);
        assert!((solution.u - target).norm() < 1e-12);
    }

    #[test]
    fn a_constraint_against_the_box_is_infeasible_and_the_box_holds() {
        let bounds = InputBounds::new(Vector2::repeat(-1.0), Vector2::repeat(1.0)).unwrap();
        let rows = [Vector2::new(1.0, 1.0)];
        let rhs = [3.0]; // x + y >= 3 while x, y <= 1: best is (1, 1), violation 1.
        let problem = QpProblem::new(Vector2::zeros(), &rows, &rhs, Some(&bounds)).unwrap();
        let solution = solve(&problem);
        let QpStatus::Infeasible { worst_violation } = solution.status else {
            panic!("expected infeasible");
        };
        assert!((worst_violation - 1.0).abs() < 1e-9);
        assert!((solution.u - Vector2::new(1.0, 1.0)).norm() < 1e-9);
    }

    #[test]
    fn dependent_constraints_do_not_break_the_factorisation() {
        // The same face three times, scaled differently.
        let rows = [
            Vector2::new(1.0, 1.0),
            Vector2::new(2.0, 2.0),
            Vector2::new(0.5, 0.5),
        ];
        let rhs = [1.0, 2.0, 0.5];
        let problem = QpProblem::new(Vector2::new(-1.0, 0.0), &rows, &rhs, None).unwrap();
        let solution = solve(&problem);
        assert_eq!(solution.status, QpStatus::Optimal);
        assert!((solution.u - Vector2::new(0.0, 1.0)).norm() < 1e-12);
        assert!(solution.kkt_residual(&problem) < 1e-12);
    }

    #[test]
    fn bad_problems_are_errors() {
        let rows = [Vector2::new(1.0, f64::NAN)];
        assert!(QpProblem::new(Vector2::zeros(), &rows, &[0.0], None).is_err());
        let rows = [Vector2::new(1.0, 0.0)];
        assert!(QpProblem::new(Vector2::zeros(), &rows, &[], None).is_err());
        assert!(QpProblem::new(Vector2::new(f64::INFINITY, 0.0), &rows, &[0.0], None).is_err());
    }
}
