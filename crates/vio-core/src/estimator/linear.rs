//! The normal equations of the window: the dense Hessian `H` and right-hand side `b` over
//! the frames' error states, assembled from the IMU factors, the priors and the
//! reprojection terms, with each landmark's 3x3 block kept apart for the Schur complement.
//! The building blocks are shared with the marginalisation, which assembles the same terms
//! for the factors touching the oldest frame.

use std::collections::BTreeMap;

use faer::Mat;
use nalgebra::{Matrix3, Point3, SMatrix, Vector3};

use super::Estimator;
use crate::factors::{ImuFactor, StereoResidual};
use crate::state::{NavState, STATE_DIM};

/// One landmark's part of the linear system.
pub(super) struct LandmarkBlock {
    pub(super) id: u64,
    pub(super) h_ll: Matrix3<f64>,
    pub(super) b_l: Vector3<f64>,
    /// (frame index, d/d pose (6x3) block `J_pose^T W J_l`).
    pub(super) h_xl: Vec<(usize, SMatrix<f64, 6, 3>)>,
}

/// The normal equations `H dx = b` over frames (`h`, `b`) and the landmark blocks (sorted
/// by id).
pub(super) struct Linear {
    pub(super) h: Mat<f64>,
    pub(super) b: Vec<f64>,
    pub(super) landmarks: Vec<LandmarkBlock>,
}

/// Adds one weighted reprojection term (frame `k`, landmark `id`, weight `w`) to the pose
/// block of the normal equations `h`, `b` and to the landmark's block, for the Schur
/// complement over landmarks.
pub(super) fn accumulate_observation(
    h: &mut Mat<f64>,
    b: &mut [f64],
    by_lm: &mut BTreeMap<u64, LandmarkBlock>,
    k: usize,
    id: u64,
    r: &StereoResidual,
    w: f64,
) {
    let jp = r.jacobian_pose;
    let jl = r.jacobian_landmark;
    add_block(h, STATE_DIM * k, STATE_DIM * k, &(jp.transpose() * jp * w));
    let gp = jp.transpose() * r.residual * w;
    for q in 0..6 {
        b[STATE_DIM * k + q] -= gp[q];
    }
    let blk = by_lm.entry(id).or_insert_with(|| LandmarkBlock {
        id,
        h_ll: Matrix3::zeros(),
        b_l: Vector3::zeros(),
        h_xl: Vec::new(),
    });
    blk.h_ll += jl.transpose() * jl * w;
    blk.b_l -= jl.transpose() * r.residual * w;
    blk.h_xl.push((k, jp.transpose() * jl * w));
}

/// Adds the block `b` to `m` at row `r0`, column `c0`.
pub(super) fn add_block<const R: usize, const C: usize>(
    m: &mut Mat<f64>,
    r0: usize,
    c0: usize,
    b: &SMatrix<f64, R, C>,
) {
    for j in 0..C {
        for i in 0..R {
            m[(r0 + i, c0 + j)] += b[(i, j)];
        }
    }
}

/// Subtracts landmark `l`'s Schur-complement term `H_xl H_ll⁻¹ H_lx` (`inv` = the inverse of
/// its, possibly damped, `H_ll`) from the lower triangle of `s`, and, with `rhs`,
/// `H_xl H_ll⁻¹ b_l` from the right-hand side. Only the lower triangle: the Cholesky that
/// follows reads nothing else. `h_xl` is in frame order, so `kc >= ka` for the later
/// entries.
pub(super) fn subtract_landmark_lower(
    s: &mut Mat<f64>,
    mut rhs: Option<&mut Mat<f64>>,
    l: &LandmarkBlock,
    inv: &Matrix3<f64>,
) {
    for (ia, (ka, ba)) in l.h_xl.iter().enumerate() {
        let bai = ba * inv;
        if let Some(rhs) = rhs.as_deref_mut() {
            let g = bai * l.b_l;
            for q in 0..6 {
                rhs[(STATE_DIM * ka + q, 0)] -= g[q];
            }
        }
        for (kc, bc) in &l.h_xl[ia..] {
            let m = bai * bc.transpose();
            for i in 0..6 {
                for j in 0..6 {
                    s[(STATE_DIM * kc + j, STATE_DIM * ka + i)] -= m[(i, j)];
                }
            }
        }
    }
}

impl Estimator {
    /// Adds IMU factor `f` (between frames `k` and `k + 1`), linearised at `states`, to the
    /// normal equations `h`, `b`.
    pub(super) fn add_imu_factor(
        &self,
        h: &mut Mat<f64>,
        b: &mut [f64],
        k: usize,
        f: &ImuFactor,
        states: &[NavState],
    ) {
        let r = f.evaluate(&states[k], &states[k + 1]);
        let info = self.imu_information(k, f);
        let jti = r.jacobian_i.transpose() * info;
        let jtj = r.jacobian_j.transpose() * info;
        let (i0, j0) = (STATE_DIM * k, STATE_DIM * (k + 1));
        add_block(h, i0, i0, &(jti * r.jacobian_i));
        add_block(h, i0, j0, &(jti * r.jacobian_j));
        add_block(h, j0, i0, &(jtj * r.jacobian_i));
        add_block(h, j0, j0, &(jtj * r.jacobian_j));
        let gi = jti * r.residual;
        let gj = jtj * r.residual;
        for q in 0..STATE_DIM {
            b[i0 + q] -= gi[q];
            b[j0 + q] -= gj[q];
        }
    }

    /// Builds the normal equations `H dx = b` (b = -gradient / 2) over frames and landmarks.
    pub(super) fn linearize(
        &self,
        states: &[NavState],
        landmarks: &BTreeMap<u64, Point3<f64>>,
    ) -> Linear {
        let n = STATE_DIM * states.len();
        let mut h = Mat::<f64>::zeros(n, n);
        let mut b = vec![0.0; n];
        for (k, f) in self.imu_factors.iter().enumerate() {
            self.add_imu_factor(&mut h, &mut b, k, f, states);
        }
        for p in &self.priors {
            self.add_prior(&mut h, &mut b, p, states);
        }
        // Landmarks.
        let mut by_lm: BTreeMap<u64, LandmarkBlock> = BTreeMap::new();
        let w0 = 1.0 / self.settings.pixel_sigma_px.powi(2);
        for (k, fr) in self.frames.iter().enumerate() {
            for (id, f) in &fr.observations {
                let Some(pt) = landmarks.get(id) else {
                    continue;
                };
                let Some((r, _, w)) = self.reprojection(&states[k], pt, f) else {
                    continue;
                };
                accumulate_observation(&mut h, &mut b, &mut by_lm, k, *id, &r, w * w0);
            }
        }
        let mut lms: Vec<LandmarkBlock> = by_lm.into_values().collect();
        lms.sort_by_key(|l| l.id);
        Linear {
            h,
            b,
            landmarks: lms,
        }
    }
}
