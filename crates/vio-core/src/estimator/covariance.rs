//! The marginal covariance of the newest state: the inverse of the window's Hessian with the
//! landmarks eliminated (no damping), read off at the newest frame's block.

use faer::Mat;
use faer::linalg::solvers::Solve;
use nalgebra::Matrix3;

use super::Estimator;
use super::linear::subtract_landmark_lower;
use crate::factors::Matrix15;
use crate::state::{NavState, STATE_DIM};

impl Estimator {
    /// The covariance of the newest state's error at the current estimate; `None` when the
    /// system is singular or the result is not finite.
    pub(super) fn compute_newest_covariance(&self) -> Option<Matrix15> {
        let states: Vec<NavState> = self.frames.iter().map(|f| f.state).collect();
        let lin = self.linearize(&states, &self.landmarks);
        let n = lin.b.len();
        // Schur complement without damping: reuse the solver with lambda 0 to build S.
        let mut s = lin.h.clone();
        for l in &lin.landmarks {
            let Some(inv) = (l.h_ll + Matrix3::identity() * 1e-9).try_inverse() else {
                continue;
            };
            // Lower triangle only, as in `solve` (the Cholesky reads nothing else).
            subtract_landmark_lower(&mut s, None, l, &inv);
        }
        for i in 0..n {
            s[(i, i)] += 1e-12;
        }
        let llt = s.llt(faer::Side::Lower).ok()?;
        let off = n - STATE_DIM;
        let mut e = Mat::<f64>::zeros(n, STATE_DIM);
        for q in 0..STATE_DIM {
            e[(off + q, q)] = 1.0;
        }
        let x = llt.solve(&e);
        let cov = Matrix15::from_fn(|i, j| x[(off + i, j)]);
        cov.iter().all(|v| v.is_finite()).then_some(cov)
    }
}
