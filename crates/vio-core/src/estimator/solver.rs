//! The optimisation of the window: the total cost, the damped linear solve with the
//! landmarks eliminated by the Schur complement, and Levenberg-Marquardt over both.

use std::collections::BTreeMap;
use std::time::Instant;

use faer::Mat;
use faer::linalg::solvers::Solve;
use nalgebra::{Point3, SVector, Vector3};

use super::Estimator;
use super::linear::{Linear, subtract_landmark_lower};
use crate::state::{NavState, STATE_DIM};

impl Estimator {
    /// The total cost at the given states and landmarks.
    pub(super) fn cost(&self, states: &[NavState], landmarks: &BTreeMap<u64, Point3<f64>>) -> f64 {
        let mut c = 0.0;
        for (k, f) in self.imu_factors.iter().enumerate() {
            let r = f.evaluate(&states[k], &states[k + 1]).residual;
            c += (r.transpose() * self.imu_information(k, f) * r)[(0, 0)];
        }
        for p in &self.priors {
            if let Some(hd) = self.prior_cost(p, states) {
                c += hd;
            }
        }
        for (k, fr) in self.frames.iter().enumerate() {
            for (id, f) in &fr.observations {
                let Some(pt) = landmarks.get(id) else {
                    continue;
                };
                match f.evaluate(
                    &self.settings.rig,
                    &self.settings.t_b_c,
                    &states[k].t_w_b,
                    pt,
                    0.05,
                ) {
                    Some(r) => {
                        c += self
                            .settings
                            .robust_loss
                            .cost(r.residual.norm() / self.settings.pixel_sigma_px)
                    }
                    None => c += self.settings.robust_loss.cost(1e3),
                }
            }
        }
        c
    }

    /// Solves the damped system with the landmark Schur complement; returns (dx, dl).
    pub(super) fn solve(&self, lin: &Linear, lambda: f64) -> Option<(Vec<f64>, Vec<Vector3<f64>>)> {
        let n = lin.b.len();
        let mut s = lin.h.clone();
        for i in 0..n {
            s[(i, i)] += lambda * s[(i, i)].max(1e-6) + 1e-9;
        }
        let mut rhs = Mat::<f64>::zeros(n, 1);
        for i in 0..n {
            rhs[(i, 0)] = lin.b[i];
        }
        let mut inv_ll = Vec::with_capacity(lin.landmarks.len());
        for l in &lin.landmarks {
            let mut hll = l.h_ll;
            for i in 0..3 {
                hll[(i, i)] += lambda * hll[(i, i)].max(1e-9) + 1e-9;
            }
            let inv = hll.try_inverse()?;
            subtract_landmark_lower(&mut s, Some(&mut rhs), l, &inv);
            inv_ll.push(inv);
        }
        let llt = s.llt(faer::Side::Lower).ok()?;
        let x = llt.solve(&rhs);
        let dx: Vec<f64> = (0..n).map(|i| x[(i, 0)]).collect();
        if dx.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let dl = lin
            .landmarks
            .iter()
            .zip(&inv_ll)
            .map(|(l, inv)| {
                let mut r = l.b_l;
                for (k, bk) in &l.h_xl {
                    let xk = SVector::<f64, 6>::from_fn(|q, _| dx[STATE_DIM * k + q]);
                    r -= bk.transpose() * xk;
                }
                inv * r
            })
            .collect();
        Some((dx, dl))
    }

    /// Levenberg-Marquardt; returns (iterations, initial cost, final cost, solved).
    pub(super) fn optimize(&mut self, started: Instant) -> (usize, f64, f64, bool) {
        let mut states: Vec<NavState> = self.frames.iter().map(|f| f.state).collect();
        let mut lms = self.landmarks.clone();
        let c0 = self.cost(&states, &lms);
        let mut cost = c0;
        let mut lambda = 1e-4;
        let mut iterations = 0;
        let mut solved = true;
        while iterations < self.settings.max_iterations {
            if iterations > 0
                && self
                    .settings
                    .max_update_time_s
                    .is_some_and(|budget| started.elapsed().as_secs_f64() > budget)
            {
                break;
            }
            iterations += 1;
            let lin = self.linearize(&states, &lms);
            let mut accepted = false;
            for _ in 0..6 {
                let Some((dx, dl)) = self.solve(&lin, lambda) else {
                    lambda *= 10.0;
                    continue;
                };
                let new_states: Vec<NavState> = states
                    .iter()
                    .enumerate()
                    .map(|(k, s)| {
                        let mut d = [0.0; STATE_DIM];
                        d.copy_from_slice(&dx[STATE_DIM * k..STATE_DIM * (k + 1)]);
                        s.boxplus(&d)
                    })
                    .collect();
                let mut new_lms = lms.clone();
                for (l, d) in lin.landmarks.iter().zip(&dl) {
                    if let Some(p) = new_lms.get_mut(&l.id) {
                        *p += d;
                    }
                }
                let new_cost = self.cost(&new_states, &new_lms);
                if new_cost.is_finite() && new_cost <= cost {
                    let step = dx.iter().map(|v| v * v).sum::<f64>().sqrt();
                    let rel = (cost - new_cost) / cost.max(1e-12);
                    states = new_states;
                    lms = new_lms;
                    cost = new_cost;
                    lambda = (lambda * 0.3).max(1e-8);
                    accepted = true;
                    if step < 1e-7 || rel < 1e-7 {
                        iterations = self.settings.max_iterations;
                    }
                    break;
                }
                lambda *= 8.0;
            }
            if !accepted {
                if lambda > 1e3 && cost > 0.0 && iterations == 1 {
                    solved = self.solve(&lin, 1e-3).is_some();
                }
                break;
            }
        }
        for (f, s) in self.frames.iter_mut().zip(&states) {
            f.state = *s;
        }
        self.landmarks = lms;
        (iterations, c0, cost, solved)
    }
}
