//! The Gaussian priors on the window's frames: the initial prior that fixes the gauge (and
//! bounds velocity and biases) when the window opens, and the priors that marginalisation
//! leaves on the remaining frames; their cost and their part of the normal equations.

use faer::Mat;
use nalgebra::{Matrix3, Vector3};
use sensor_types::Timestamp;

use super::Estimator;
use super::linear::add_block;
use crate::state::{NavState, STATE_DIM};

/// A Gaussian prior in information form on some frames' error states:
/// cost `δ^T H δ - 2 b^T δ` with `δ = x ⊟ x_lin` stacked in frame order.
#[derive(Clone, Debug)]
pub(super) struct Prior {
    pub(super) stamps: Vec<Timestamp>,
    pub(super) lin: Vec<NavState>,
    pub(super) h: Mat<f64>,
    pub(super) b: Vec<f64>,
}

impl Estimator {
    /// The prior on the first state of a new window: roll and pitch loosely, yaw and
    /// position tightly (the gauge), velocity (`velocity_sigma_m_s`) and biases loosely.
    pub(super) fn initial_prior(&self, s: &NavState, velocity_sigma_m_s: f64) -> Prior {
        let st = &self.settings;
        let mut h = Mat::<f64>::zeros(STATE_DIM, STATE_DIM);
        // Roll/pitch loosely, yaw and position tightly (the gauge), velocity and biases loosely.
        let u = s.t_w_b.rotation.inverse() * Vector3::z();
        let uu = u * u.transpose();
        let yaw_sigma = 1e-4f64;
        let h_rot =
            (Matrix3::identity() - uu) / st.init_tilt_sigma_rad.powi(2) + uu / yaw_sigma.powi(2);
        add_block(&mut h, 0, 0, &h_rot);
        let diag = |sigma: f64| Matrix3::identity() / sigma.powi(2);
        add_block(&mut h, 3, 3, &diag(1e-4));
        add_block(&mut h, 6, 6, &diag(velocity_sigma_m_s));
        add_block(&mut h, 9, 9, &diag(st.init_gyro_bias_sigma_rad_s));
        add_block(&mut h, 12, 12, &diag(st.init_accel_bias_sigma_m_s2));
        Prior {
            stamps: vec![s.timestamp],
            lin: vec![*s],
            h,
            b: vec![0.0; STATE_DIM],
        }
    }

    /// The stacked error `δ = x ⊟ x_lin` of the prior's frames at `states`; `None` when one
    /// of its frames is not in the window.
    pub(super) fn prior_delta(&self, p: &Prior, states: &[NavState]) -> Option<Vec<f64>> {
        let mut d = Vec::with_capacity(STATE_DIM * p.stamps.len());
        for (stamp, lin) in p.stamps.iter().zip(&p.lin) {
            let k = self.frame_index(*stamp)?;
            d.extend_from_slice(&states[k].boxminus(lin));
        }
        Some(d)
    }

    /// The prior's cost `δ^T H δ - 2 b^T δ` at `states` (`None`: not applicable, see
    /// [`Estimator::prior_delta`]).
    pub(super) fn prior_cost(&self, p: &Prior, states: &[NavState]) -> Option<f64> {
        let d = self.prior_delta(p, states)?;
        let mut hd = 0.0;
        for i in 0..d.len() {
            let mut row = 0.0;
            for (j, dj) in d.iter().enumerate() {
                row += p.h[(i, j)] * dj;
            }
            hd += d[i] * row - 2.0 * p.b[i] * d[i];
        }
        Some(hd)
    }

    /// Adds the prior, linearised at `states`, to the window's normal equations `h`, `b`
    /// (nothing when it is not applicable).
    pub(super) fn add_prior(
        &self,
        h: &mut Mat<f64>,
        b: &mut [f64],
        p: &Prior,
        states: &[NavState],
    ) {
        let Some(d) = self.prior_delta(p, states) else {
            return;
        };
        let idx: Vec<usize> = p
            .stamps
            .iter()
            .filter_map(|s| self.frame_index(*s))
            .collect();
        for (a, &ka) in idx.iter().enumerate() {
            for qa in 0..STATE_DIM {
                let ra = STATE_DIM * a + qa;
                let mut hd = 0.0;
                for (c, &kc) in idx.iter().enumerate() {
                    for qc in 0..STATE_DIM {
                        let v = p.h[(ra, STATE_DIM * c + qc)];
                        h[(STATE_DIM * ka + qa, STATE_DIM * kc + qc)] += v;
                        hd += v * d[STATE_DIM * c + qc];
                    }
                }
                b[STATE_DIM * ka + qa] += p.b[ra] - hd;
            }
        }
    }
}
