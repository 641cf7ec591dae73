//! Settings of the filter and box bounds on its input.

use nalgebra::{SMatrix, SVector};

use crate::FilterError;

/// Which QP solver answers each tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(deny_unknown_fields)
)]
pub enum SolverKind {
    /// The exact, allocation-free dual active-set solver ([`ActiveSetSolver`](crate::qp::ActiveSetSolver)).
    #[default]
    ActiveSet,
    /// The Clarabel interior-point solver ([`ClarabelSolver`](crate::qp::ClarabelSolver)).
    Clarabel,
}

/// Settings of a [`SafetyFilter`](crate::SafetyFilter). `Default` gives the paper's values.
///
/// The slopes shape the discrete-time CBF condition `Δh ≥ −γ(h̃) h̃` with `h̃ = h − d`:
/// inside the safe set (`h̃ ≥ 0`) `h̃` may shrink by at most the fraction `p1` per step; outside
/// (`h̃ < 0`) it must *grow* by at least `p2 |h̃|`. (The paper's eq. 4 prints `α = p₂` for
/// `h < 0`, which would let `h` decrease there; its text asks for recovery, which is what this
/// crate implements.)
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct FilterSettings {
    /// Largest fraction of the safety margin `h̃` that may be used up in one step, in `(0, 1]`.
    /// Paper: 0.45.
    pub p1: f64,
    /// Smallest fraction of `|h̃|` to be recovered per step outside the safe set, in `[0, 1]`.
    /// Paper: 1e-3.
    pub p2: f64,
    /// Offset `d ≥ 0` of the barrier, in the units of `h` (metres for a distance field): the
    /// filter keeps `h ≥ d`, e.g. `d` = the vehicle's radius when the envelope is its centre.
    pub margin_m: f64,
    /// Which solver answers the QP.
    pub solver: SolverKind,
    /// Sequential-QP refinements beyond the linearisation: after each solve, the true barrier
    /// is evaluated at every predicted envelope point `A x + B u + oᵢ`; where the linearised
    /// answer violates the condition there, the barrier is linearised again at that point, the
    /// new cut is added, and the QP solved again, at most this many times. `0` (the default,
    /// the paper's filter) turns it off.
    pub max_refinements: usize,
}

impl Default for FilterSettings {
    fn default() -> Self {
        Self {
            p1: 0.45,
            p2: 1e-3,
            margin_m: 0.0,
            solver: SolverKind::ActiveSet,
            max_refinements: 0,
        }
    }
}

impl FilterSettings {
    /// Checks every field against its documented range.
    ///
    /// # Errors
    /// [`FilterError::InvalidSetting`] naming the first bad field.
    pub fn validate(&self) -> Result<(), FilterError> {
        let check = |name, value: f64, ok: bool, requirement| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(FilterError::InvalidSetting {
                    name,
                    value,
                    requirement,
                })
            }
        };
        check("p1", self.p1, self.p1 > 0.0 && self.p1 <= 1.0, "in (0, 1]")?;
        check("p2", self.p2, (0.0..=1.0).contains(&self.p2), "in [0, 1]")?;
        check(
            "margin_m",
            self.margin_m,
            self.margin_m >= 0.0,
            "finite and >= 0",
        )?;
        let refinements = self.max_refinements as f64;
        check(
            "max_refinements",
            refinements,
            self.max_refinements <= 64,
            "at most 64",
        )
    }
}

/// Box bounds `lower ≤ u ≤ upper` on the filter's input (components may be infinite).
///
/// ```
/// use cbf_filter::InputBounds;
/// use nalgebra::Vector3;
///
/// // A reference at most 1 m from the current position in every axis.
/// let bounds = InputBounds::around(&Vector3::new(2.0, 0.0, 1.0), 1.0)?;
/// assert_eq!(bounds.clamp(&Vector3::new(5.0, 0.5, -3.0)), Vector3::new(3.0, 0.5, 0.0));
/// # Ok::<(), cbf_filter::FilterError>(())
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InputBounds<const M: usize> {
    lower: SVector<f64, M>,
    upper: SVector<f64, M>,
}

impl<const M: usize> InputBounds<M> {
    /// Bounds `lower ≤ u ≤ upper`; `±∞` leaves a side open.
    ///
    /// # Errors
    /// [`FilterError::InvalidBounds`] when a component is NaN, `lower > upper`, or a side is
    /// closed at the wrong infinity (`lower = +∞` or `upper = −∞`).
    pub fn new(lower: SVector<f64, M>, upper: SVector<f64, M>) -> Result<Self, FilterError> {
        for component in 0..M {
            let (lo, hi) = (lower[component], upper[component]);
            if lo.is_nan()
                || hi.is_nan()
                || lo > hi
                || lo == f64::INFINITY
                || hi == f64::NEG_INFINITY
            {
                return Err(FilterError::InvalidBounds {
                    component,
                    lower: lo,
                    upper: hi,
                });
            }
        }
        Ok(Self { lower, upper })
    }

    /// The cube of half-width `half_width` around `center`.
    ///
    /// # Errors
    /// [`FilterError::InvalidBounds`] for a negative or NaN `half_width` or a non-finite centre.
    pub fn around(center: &SVector<f64, M>, half_width: f64) -> Result<Self, FilterError> {
        if !center.iter().all(|c| c.is_finite()) {
            return Err(FilterError::NonFinite {
                what: "bounds centre",
            });
        }
        Self::new(
            center.map(|c| c - half_width),
            center.map(|c| c + half_width),
        )
    }

    /// Lower bounds.
    pub fn lower(&self) -> &SVector<f64, M> {
        &self.lower
    }

    /// Upper bounds.
    pub fn upper(&self) -> &SVector<f64, M> {
        &self.upper
    }

    /// `u` clamped into the box.
    pub fn clamp(&self, u: &SVector<f64, M>) -> SVector<f64, M> {
        SVector::from_fn(|i, _| u[i].clamp(self.lower[i], self.upper[i]))
    }

    /// `true` when `u` lies in the box.
    pub fn contains(&self, u: &SVector<f64, M>) -> bool {
        (0..M).all(|i| self.lower[i] <= u[i] && u[i] <= self.upper[i])
    }
}

/// A constraint on where the vehicle comes to rest if the certified input is held: the settled
/// state `x∞ = S u` (e.g. `S = I` for a position reference and a position state) must have
/// `h − d ≥ margin_m` at every envelope point.
///
/// The CBF condition alone speaks of the next state only: a position reference may lie beyond
/// a wall as long as the vehicle, one step later, is still clear of it. A vehicle that then
/// holds that reference (e.g. because its estimator stopped being trusted) flies into the wall.
/// With this constraint every certified reference is also a safe place to hold. It is linearised
/// like the CBF rows and refined at `S u` like them ([`FilterSettings::max_refinements`]).
///
/// ```
/// use cbf_filter::{FilterSettings, LinearModel, SafetyFilter, SettleConstraint};
/// use nalgebra::{Matrix3, Vector3};
///
/// let wall = |p: &Vector3<f64>| (1.0 - p.x, Vector3::new(-1.0, 0.0, 0.0));
/// // A slow position loop: 10 % of the gap to the reference closed per filter period.
/// let model = LinearModel::new(Matrix3::identity() * 0.9, Matrix3::identity() * 0.1, 0.1)?;
/// let mut filter = SafetyFilter::new(FilterSettings::default())?;
/// let x = Vector3::new(0.5, 0.0, 1.0);
/// let far = Vector3::new(4.0, 0.0, 1.0);
/// // The CBF alone lets the reference pass the wall (the next state stays clear: u_x = 1.75)...
/// assert!((filter.filter(&x, &far, &wall, &model)?.input.x - 1.75).abs() < 1e-12);
/// // ...the settle constraint keeps the reference itself 0.1 m in front of it.
/// filter.set_settle_constraint(Some(SettleConstraint::identity(0.1)?));
/// let out = filter.filter(&x, &far, &wall, &model)?;
/// assert!((out.input.x - 0.9).abs() < 1e-12);
/// assert!(out.settled_min_h.is_some_and(|h| h >= 0.1 - 1e-12));
/// # Ok::<(), cbf_filter::FilterError>(())
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SettleConstraint<const N: usize, const M: usize> {
    /// The settled state as a linear function of the held input, `x∞ = S u`.
    pub settle: SMatrix<f64, N, M>,
    /// Smallest `h − d` required at the settled state, in the units of `h` (m), `≥ 0`.
    pub margin_m: f64,
}

impl<const N: usize, const M: usize> SettleConstraint<N, M> {
    /// A validated constraint.
    ///
    /// # Errors
    /// [`FilterError::NonFinite`] for a non-finite `S`, [`FilterError::InvalidSetting`] for a
    /// negative or non-finite margin.
    pub fn new(settle: SMatrix<f64, N, M>, margin_m: f64) -> Result<Self, FilterError> {
        if !settle.iter().all(|v| v.is_finite()) {
            return Err(FilterError::NonFinite {
                what: "settle map S",
            });
        }
        if !(margin_m.is_finite() && margin_m >= 0.0) {
            return Err(FilterError::InvalidSetting {
                name: "settle margin_m",
                value: margin_m,
                requirement: "finite and >= 0",
            });
        }
        Ok(Self { settle, margin_m })
    }
}

impl<const N: usize> SettleConstraint<N, N> {
    /// `S = I`: the input is the state the vehicle settles at (a position reference).
    ///
    /// # Errors
    /// As [`new`](Self::new), for the margin.
    pub fn identity(margin_m: f64) -> Result<Self, FilterError> {
        Self::new(SMatrix::identity(), margin_m)
    }
}
