//! Marginalisation of the oldest keyframe: the factors touching it (its IMU factor, the
//! priors on it, and every landmark it observes with all their observations) are assembled
//! like in [`super::linear`], the landmarks and then the frame are eliminated by the Schur
//! complement, and what is left becomes a prior on the remaining frames.

use std::collections::{BTreeMap, BTreeSet};

use faer::Mat;
use faer::linalg::solvers::Solve;
use nalgebra::Matrix3;

use super::Estimator;
use super::linear::{LandmarkBlock, accumulate_observation, add_block};
use super::prior::Prior;
use crate::state::{NavState, STATE_DIM};

impl Estimator {
    /// Marginalises the oldest frame and every landmark it observes (with all their
    /// observations by the other frames) into a prior on the remaining frames: the Schur
    /// complement on the information form.
    pub(super) fn marginalize_oldest(&mut self) {
        if self.frames.len() < 2 {
            return;
        }
        let states: Vec<NavState> = self.frames.iter().map(|f| f.state).collect();
        let n = STATE_DIM * states.len();
        // The system of the factors touching frame 0.
        let mut h = Mat::<f64>::zeros(n, n);
        let mut b = vec![0.0; n];
        self.add_imu_factor(&mut h, &mut b, 0, &self.imu_factors[0], &states);
        let oldest_stamp = states[0].timestamp;
        let (touching, keep): (Vec<Prior>, Vec<Prior>) = std::mem::take(&mut self.priors)
            .into_iter()
            .partition(|p| p.stamps.contains(&oldest_stamp));
        for p in &touching {
            self.add_prior(&mut h, &mut b, p, &states);
        }
        self.marginalize_landmarks_of_oldest(&mut h, &mut b, &states);
        let Some((hp, bp)) = schur_out_oldest(&h, &b) else {
            log::warn!(
                "marginalisation: singular block; dropping the oldest frame without a prior"
            );
            self.priors = keep;
            self.drop_oldest();
            return;
        };
        self.priors = keep;
        self.priors.push(Prior {
            stamps: states[1..].iter().map(|s| s.timestamp).collect(),
            lin: states[1..].to_vec(),
            h: hp,
            b: bp,
        });
        self.drop_oldest();
    }

    /// Every landmark frame 0 observes is marginalised with it, together with all its
    /// observations in the window (the exact Schur complement: no information is dropped
    /// and none is counted twice): their terms are added to `h`, `b`, the landmarks are
    /// eliminated, and they leave the window. A later observation of the same id starts a
    /// new landmark.
    fn marginalize_landmarks_of_oldest(
        &mut self,
        h: &mut Mat<f64>,
        b: &mut [f64],
        states: &[NavState],
    ) {
        let marg: BTreeSet<u64> = self.frames[0]
            .observations
            .iter()
            .map(|(id, _)| *id)
            .filter(|id| self.landmarks.contains_key(id))
            .collect();
        let w0 = 1.0 / self.settings.pixel_sigma_px.powi(2);
        let mut by_lm: BTreeMap<u64, LandmarkBlock> = BTreeMap::new();
        for (k, fr) in self.frames.iter().enumerate() {
            for (id, f) in &fr.observations {
                if !marg.contains(id) {
                    continue;
                }
                let Some(pt) = self.landmarks.get(id) else {
                    continue;
                };
                let Some((r, _, w)) = self.reprojection(&states[k], pt, f) else {
                    continue;
                };
                accumulate_observation(h, b, &mut by_lm, k, *id, &r, w * w0);
            }
        }
        for l in by_lm.values() {
            let Some(inv) = (l.h_ll + Matrix3::identity() * 1e-9).try_inverse() else {
                continue;
            };
            for (ka, ba) in &l.h_xl {
                let m = ba * inv;
                let g = m * l.b_l;
                for q in 0..6 {
                    b[STATE_DIM * ka + q] -= g[q];
                }
                for (kc, bc) in &l.h_xl {
                    add_block(h, STATE_DIM * ka, STATE_DIM * kc, &(-(m * bc.transpose())));
                }
            }
        }
        for fr in &mut self.frames {
            fr.observations.retain(|(id, _)| !marg.contains(id));
        }
        for id in &marg {
            self.landmarks.remove(id);
        }
    }
}

/// Eliminates the first frame's error state from `h`, `b` (the Schur complement on the
/// information form, symmetrised): the prior on the remaining frames. `None` when the
/// frame's block is singular.
fn schur_out_oldest(h: &Mat<f64>, b: &[f64]) -> Option<(Mat<f64>, Vec<f64>)> {
    let nr = b.len() - STATE_DIM;
    let mut h00 = Mat::<f64>::zeros(STATE_DIM, STATE_DIM);
    for i in 0..STATE_DIM {
        for j in 0..STATE_DIM {
            h00[(i, j)] = h[(i, j)];
        }
        h00[(i, i)] += 1e-9;
    }
    let mut rhs = Mat::<f64>::zeros(STATE_DIM, nr + 1);
    for i in 0..STATE_DIM {
        for j in 0..nr {
            rhs[(i, j)] = h[(i, STATE_DIM + j)];
        }
        rhs[(i, nr)] = b[i];
    }
    let llt = h00.llt(faer::Side::Lower).ok()?;
    let x = llt.solve(&rhs);
    let mut hp = Mat::<f64>::zeros(nr, nr);
    let mut bp = vec![0.0; nr];
    for i in 0..nr {
        for j in 0..nr {
            let mut acc = h[(STATE_DIM + i, STATE_DIM + j)];
            for q in 0..STATE_DIM {
                acc -= h[(STATE_DIM + i, q)] * x[(q, j)];
            }
            hp[(i, j)] = acc;
        }
        let mut acc = b[STATE_DIM + i];
        for q in 0..STATE_DIM {
            acc -= h[(STATE_DIM + i, q)] * x[(q, nr)];
        }
        bp[i] = acc;
    }
    // Symmetrise.
    for i in 0..nr {
        for j in 0..i {
            let v = 0.5 * (hp[(i, j)] + hp[(j, i)]);
            hp[(i, j)] = v;
            hp[(j, i)] = v;
        }
    }
    Some((hp, bp))
}
