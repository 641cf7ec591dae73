//! Pose-graph optimisation over SE(3) keyframe poses: odometry edges between consecutive
//! keyframes, loop edges from place recognition, solved by Levenberg-Marquardt on faer's
//! sparse Cholesky. This is the global, loop-corrected trajectory a SLAM publishes beside its
//! odometry (see [`crate::slam`]); it never runs inside the sliding window.
//!
//! An edge `i → j` measures `T_ij = T_i⁻¹ T_j`. Its residual is `(Log(ΔR_ijᵀ R_iᵀ R_j),
//! R_iᵀ(p_j − p_i) − Δp_ij)` (rotation first, as the estimator's factors), weighted by the
//! edge's 6×6 information. Loop edges are robust (Cauchy on the whitened residual), so one
//! wrong closure pulls a little instead of bending the whole trajectory. The first pose is
//! held fixed (the gauge: the world frame is the odometry's at the start).
//!
//! ```
//! use nalgebra::{Isometry3, Matrix6, Vector3};
//! use vio_core::posegraph::{EdgeKind, PoseGraph, PoseGraphSettings};
//!
//! // A square of four 1 m sides, turning 90° at each corner; the odometry drifts by 2 cm
//! // each side and the loop edge says the fourth corner is where the start was.
//! let drifted = Isometry3::new(Vector3::new(1.0, 0.02, 0.0), Vector3::z() * std::f64::consts::FRAC_PI_2);
//! let mut graph = PoseGraph::new(PoseGraphSettings::default());
//! let mut pose = Isometry3::identity();
//! graph.add_pose(pose);
//! for i in 0..4 {
//!     pose *= drifted;
//!     graph.add_pose(pose);
//!     graph.add_edge(i, i + 1, drifted, Matrix6::identity(), EdgeKind::Odometry).unwrap();
//! }
//! graph.add_edge(4, 0, Isometry3::identity(), Matrix6::identity() * 100.0, EdgeKind::Loop).unwrap();
//! let before = graph.pose(4).unwrap().translation.vector.norm();
//! let report = graph.optimize().unwrap();
//! assert!(report.final_cost < report.initial_cost);
//! let after = graph.pose(4).unwrap().translation.vector.norm();
//! assert!(after < before / 5.0, "{before} m → {after} m");
//! ```

use std::collections::BTreeMap;

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use nalgebra::{Isometry3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector6};

use crate::lie::{hat, so3_exp, so3_log, so3_right_jacobian_inverse};

/// What an edge is: odometry edges are trusted as given, loop edges are robust.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EdgeKind {
    /// Between consecutive keyframes, from the odometry.
    Odometry,
    /// From a verified place recognition (Cauchy-weighted).
    Loop,
}

/// One relative-pose measurement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseEdge {
    /// The pose the measurement is expressed in.
    pub from: usize,
    /// The pose measured.
    pub to: usize,
    /// `T_from⁻¹ T_to` as measured.
    pub measurement: Isometry3<f64>,
    /// Information of the residual `(rotation, translation)`, 1/rad² and 1/m² on the diagonal.
    pub information: Matrix6<f64>,
    /// Odometry or loop.
    pub kind: EdgeKind,
}

/// Settings of [`PoseGraph::optimize`].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct PoseGraphSettings {
    /// Levenberg-Marquardt iterations at most.
    pub max_iterations: usize,
    /// Scale of the Cauchy kernel on loop edges, in whitened units (σ): a loop edge whose
    /// whitened residual norm is `c` gets half the weight.
    pub loop_kernel: f64,
    /// Stop when the cost falls by less than this fraction in an iteration.
    pub relative_tolerance: f64,
}

impl Default for PoseGraphSettings {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            loop_kernel: 3.0,
            relative_tolerance: 1e-6,
        }
    }
}

/// A bad edge for [`PoseGraph::add_edge`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PoseGraphError {
    /// An end of the edge is not a pose of the graph.
    #[error("edge {from} → {to}: the graph has {poses} poses")]
    UnknownPose {
        /// The edge's first pose.
        from: usize,
        /// The edge's second pose.
        to: usize,
        /// Poses in the graph.
        poses: usize,
    },
    /// An edge from a pose to itself.
    #[error("edge from pose {0} to itself")]
    SelfEdge(usize),
    /// The measurement or the information has a non-finite entry, or the information is not
    /// symmetric positive definite.
    #[error("edge {from} → {to}: non-finite measurement or information not positive definite")]
    BadMeasurement {
        /// The edge's first pose.
        from: usize,
        /// The edge's second pose.
        to: usize,
    },
}

/// What [`PoseGraph::optimize`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OptimizeReport {
    /// Iterations run (accepted or not).
    pub iterations: usize,
    /// Robust cost before, `½ Σ ρ(rᵀ Ω r)`.
    pub initial_cost: f64,
    /// Robust cost after.
    pub final_cost: f64,
}

/// The normal equations' lower-triangle 6×6 blocks keyed `(row pose, column pose)`.
type Blocks = BTreeMap<(usize, usize), Matrix6<f64>>;

/// SE(3) poses and relative-pose edges (see the module docs).
#[derive(Clone, Debug)]
pub struct PoseGraph {
    settings: PoseGraphSettings,
    poses: Vec<Isometry3<f64>>,
    edges: Vec<PoseEdge>,
}

/// `t` moved by `d = (δθ, δp)`: the rotation perturbed on the right, the position in the
/// world (the parameterisation of the Jacobians below).
fn retract(t: &Isometry3<f64>, d: &Vector6<f64>) -> Isometry3<f64> {
    let dtheta = nalgebra::Vector3::new(d[0], d[1], d[2]);
    let dp = nalgebra::Vector3::new(d[3], d[4], d[5]);
    let r = t.rotation.to_rotation_matrix() * so3_exp(&dtheta);
    Isometry3::from_parts(
        Translation3::from(t.translation.vector + dp),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// One edge's residual and its Jacobians with respect to `(δθ_i, δp_i)` and `(δθ_j, δp_j)`
/// (rotations perturbed on the right, positions in the world).
fn linearize(
    t_i: &Isometry3<f64>,
    t_j: &Isometry3<f64>,
    measurement: &Isometry3<f64>,
) -> (Vector6<f64>, Matrix6<f64>, Matrix6<f64>) {
    let r_i = *t_i.rotation.to_rotation_matrix().matrix();
    let r_j = *t_j.rotation.to_rotation_matrix().matrix();
    let dr = *measurement.rotation.to_rotation_matrix().matrix();
    let e = Rotation3::from_matrix_unchecked(dr.transpose() * r_i.transpose() * r_j);
    let e_r = so3_log(&e);
    let d = t_j.translation.vector - t_i.translation.vector;
    let e_p = r_i.transpose() * d - measurement.translation.vector;
    let jri = so3_right_jacobian_inverse(&e_r);
    let mut ji = Matrix6::zeros();
    let mut jj = Matrix6::zeros();
    ji.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-jri * r_j.transpose() * r_i));
    jj.fixed_view_mut::<3, 3>(0, 0).copy_from(&jri);
    ji.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&hat(&(r_i.transpose() * d)));
    ji.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(-r_i.transpose()));
    jj.fixed_view_mut::<3, 3>(3, 3).copy_from(&r_i.transpose());
    let mut r = Vector6::zeros();
    r.fixed_rows_mut::<3>(0).copy_from(&e_r);
    r.fixed_rows_mut::<3>(3).copy_from(&e_p);
    (r, ji, jj)
}

impl PoseGraph {
    /// An empty graph.
    #[must_use]
    pub fn new(settings: PoseGraphSettings) -> Self {
        Self {
            settings,
            poses: Vec::new(),
            edges: Vec::new(),
        }
    }

    /// Adds a pose (its initial value) and returns its index. The first is held fixed.
    pub fn add_pose(&mut self, pose: Isometry3<f64>) -> usize {
        self.poses.push(pose);
        self.poses.len() - 1
    }

    /// Adds the measurement `T_from⁻¹ T_to = measurement`.
    ///
    /// # Errors
    /// An unknown pose, a self edge or a bad measurement; the graph is unchanged then.
    pub fn add_edge(
        &mut self,
        from: usize,
        to: usize,
        measurement: Isometry3<f64>,
        information: Matrix6<f64>,
        kind: EdgeKind,
    ) -> Result<(), PoseGraphError> {
        let poses = self.poses.len();
        if from >= poses || to >= poses {
            return Err(PoseGraphError::UnknownPose { from, to, poses });
        }
        if from == to {
            return Err(PoseGraphError::SelfEdge(from));
        }
        let finite = measurement.translation.vector.iter().all(|x| x.is_finite())
            && measurement.rotation.coords.iter().all(|x| x.is_finite())
            && information.iter().all(|x| x.is_finite());
        let symmetric = (information - information.transpose()).amax() <= 1e-9 * information.amax();
        if !finite || !symmetric || information.cholesky().is_none() {
            return Err(PoseGraphError::BadMeasurement { from, to });
        }
        self.edges.push(PoseEdge {
            from,
            to,
            measurement,
            information,
            kind,
        });
        Ok(())
    }

    /// The poses, in the order added.
    #[must_use]
    pub fn poses(&self) -> &[Isometry3<f64>] {
        &self.poses
    }

    /// Pose `i`.
    #[must_use]
    pub fn pose(&self, i: usize) -> Option<&Isometry3<f64>> {
        self.poses.get(i)
    }

    /// The edges, in the order added.
    #[must_use]
    pub fn edges(&self) -> &[PoseEdge] {
        &self.edges
    }

    /// The whitened squared norm `rᵀ Ω r` of edge `k` at the current poses.
    #[must_use]
    pub fn edge_chi2(&self, k: usize) -> Option<f64> {
        let e = self.edges.get(k)?;
        let (r, _, _) = linearize(&self.poses[e.from], &self.poses[e.to], &e.measurement);
        Some((r.transpose() * e.information * r)[(0, 0)])
    }

    /// The robust weight and cost of a whitened squared norm for an edge kind.
    fn robust(&self, kind: EdgeKind, chi2: f64) -> (f64, f64) {
        match kind {
            EdgeKind::Odometry => (1.0, 0.5 * chi2),
            EdgeKind::Loop => {
                let c2 = self.settings.loop_kernel.max(1e-6).powi(2);
                (1.0 / (1.0 + chi2 / c2), 0.5 * c2 * (chi2 / c2).ln_1p())
            }
        }
    }

    fn cost(&self, poses: &[Isometry3<f64>]) -> f64 {
        self.edges
            .iter()
            .map(|e| {
                let (r, _, _) = linearize(&poses[e.from], &poses[e.to], &e.measurement);
                self.robust(e.kind, (r.transpose() * e.information * r)[(0, 0)])
                    .1
            })
            .sum()
    }

    /// The normal equations `H δ = −b` over poses `1..n` (pose 0 held), as 6×6 blocks of the
    /// lower triangle keyed `(row, column)` and the gradient.
    fn normal_equations(&self) -> (Blocks, Vec<Vector6<f64>>) {
        let n = self.poses.len();
        let mut blocks = Blocks::new();
        let mut gradient = vec![Vector6::zeros(); n];
        for i in 1..n {
            // Every pose gets a diagonal block, so the pattern holds all of them.
            blocks.insert((i, i), Matrix6::zeros());
        }
        for e in &self.edges {
            let (r, ji, jj) = linearize(&self.poses[e.from], &self.poses[e.to], &e.measurement);
            let chi2 = (r.transpose() * e.information * r)[(0, 0)];
            let (w, _) = self.robust(e.kind, chi2);
            let omega = e.information * w;
            for (a, ja) in [(e.from, &ji), (e.to, &jj)] {
                if a == 0 {
                    continue;
                }
                gradient[a] += ja.transpose() * omega * r;
                for (c, jc) in [(e.from, &ji), (e.to, &jj)] {
                    if c == 0 || c > a {
                        continue;
                    }
                    *blocks.entry((a, c)).or_insert_with(Matrix6::zeros) +=
                        ja.transpose() * omega * jc;
                }
            }
        }
        (blocks, gradient)
    }

    /// True when every pose is joined to the first by edges.
    fn connected(&self) -> bool {
        let n = self.poses.len();
        let mut neighbours = vec![Vec::new(); n];
        for e in &self.edges {
            neighbours[e.from].push(e.to);
            neighbours[e.to].push(e.from);
        }
        let mut seen = vec![false; n];
        let mut stack = vec![0];
        seen[0] = true;
        while let Some(i) = stack.pop() {
            for &j in &neighbours[i] {
                if !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        seen.iter().all(|&s| s)
    }

    /// Levenberg-Marquardt over all poses but the first; returns the costs before and after.
    /// `None` when the graph has fewer than two poses, a pose no edge joins to the first, or
    /// the system cannot be factored.
    pub fn optimize(&mut self) -> Option<OptimizeReport> {
        let n = self.poses.len();
        if n < 2 || !self.connected() {
            return None;
        }
        let dim = 6 * (n - 1);
        let initial_cost = self.cost(&self.poses);
        let mut cost = initial_cost;
        let mut lambda = 1e-4;
        let mut symbolic: Option<SymbolicLlt<usize>> = None;
        let mut iterations = 0;
        while iterations < self.settings.max_iterations {
            iterations += 1;
            let (blocks, gradient) = self.normal_equations();
            let mut rhs = Mat::<f64>::zeros(dim, 1);
            for (i, g) in gradient.iter().enumerate().skip(1) {
                for k in 0..6 {
                    rhs[(6 * (i - 1) + k, 0)] = -g[k];
                }
            }
            // Damped steps until one lowers the cost (or the damping gives up).
            let mut accepted = false;
            while lambda < 1e10 {
                let mut triplets = Vec::with_capacity(blocks.len() * 36);
                for (&(a, c), h) in &blocks {
                    for r in 0..6 {
                        for col in 0..6 {
                            if a == c && col > r {
                                continue;
                            }
                            let mut v = h[(r, col)];
                            if a == c && r == col {
                                v += lambda * (h[(r, r)].abs() + 1e-9);
                            }
                            triplets.push(Triplet::new(6 * (a - 1) + r, 6 * (c - 1) + col, v));
                        }
                    }
                }
                let matrix =
                    SparseColMat::<usize, f64>::try_new_from_triplets(dim, dim, &triplets).ok()?;
                if symbolic.is_none() {
                    symbolic = SymbolicLlt::try_new(matrix.symbolic(), Side::Lower).ok();
                }
                let llt =
                    Llt::try_new_with_symbolic(symbolic.clone()?, matrix.as_ref(), Side::Lower);
                let Ok(llt) = llt else {
                    lambda *= 10.0;
                    continue;
                };
                let step = llt.solve(&rhs);
                let candidate: Vec<Isometry3<f64>> = self
                    .poses
                    .iter()
                    .enumerate()
                    .map(|(i, p)| {
                        if i == 0 {
                            return *p;
                        }
                        let o = 6 * (i - 1);
                        retract(p, &Vector6::from_fn(|k, _| step[(o + k, 0)]))
                    })
                    .collect();
                let new_cost = self.cost(&candidate);
                if new_cost.is_finite() && new_cost <= cost {
                    self.poses = candidate;
                    let dropped = cost - new_cost;
                    cost = new_cost;
                    lambda = (lambda / 3.0).max(1e-9);
                    accepted = dropped > self.settings.relative_tolerance * cost.max(1e-300);
                    break;
                }
                lambda *= 4.0;
            }
            if !accepted {
                break;
            }
        }
        Some(OptimizeReport {
            iterations,
            initial_cost,
            final_cost: cost,
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use nalgebra::Vector3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn the_jacobians_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20 {
            let mut random = || {
                Isometry3::new(
                    Vector3::from_fn(|_, _| rng.random_range(-2.0..2.0)),
                    Vector3::from_fn(|_, _| rng.random_range(-1.5..1.5)),
                )
            };
            let (t_i, t_j, m) = (random(), random(), random());
            let (r0, ji, jj) = linearize(&t_i, &t_j, &m);
            let h = 1e-6;
            for k in 0..6 {
                let mut d = Vector6::zeros();
                d[k] = h;
                let (ri, _, _) = linearize(&retract(&t_i, &d), &t_j, &m);
                let (rj, _, _) = linearize(&t_i, &retract(&t_j, &d), &m);
                let (ni, nj) = ((ri - r0) / h, (rj - r0) / h);
                assert!(
                    (ni - ji.column(k)).amax() < 1e-4,
                    "i col {k}: {ni} vs {}",
                    ji.column(k)
                );
                assert!(
                    (nj - jj.column(k)).amax() < 1e-4,
                    "j col {k}: {nj} vs {}",
                    jj.column(k)
                );
            }
        }
    }

    /// A ring of `n` poses around a circle, the truth.
    fn ring(n: usize) -> Vec<Isometry3<f64>> {
        (0..n)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / n as f64;
                Isometry3::new(
                    Vector3::new(5.0 * a.cos(), 5.0 * a.sin(), 0.3 * (3.0 * a).sin()),
                    Vector3::z() * (a + std::f64::consts::FRAC_PI_2),
                )
            })
            .collect()
    }

    #[test]
    fn exact_measurements_give_back_the_truth_from_a_drifted_start() {
        let truth = ring(40);
        let mut graph = PoseGraph::new(PoseGraphSettings::default());
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (k, t) in truth.iter().enumerate() {
            let noise = if k == 0 {
                Vector6::zeros()
            } else {
                Vector6::from_fn(|_, _| rng.random_range(-0.05..0.05))
            };
            graph.add_pose(retract(t, &noise));
        }
        for k in 0..truth.len() {
            let j = (k + 1) % truth.len();
            let kind = if j == 0 {
                EdgeKind::Loop
            } else {
                EdgeKind::Odometry
            };
            graph
                .add_edge(
                    k,
                    j,
                    truth[k].inverse() * truth[j],
                    Matrix6::identity(),
                    kind,
                )
                .unwrap();
        }
        let report = graph.optimize().unwrap();
        assert!(report.final_cost < 1e-16, "{report:?}");
        for (t, p) in truth.iter().zip(graph.poses()) {
            assert!((t.translation.vector - p.translation.vector).norm() < 1e-7);
            assert!(t.rotation.angle_to(&p.rotation) < 1e-8);
        }
    }

    /// Odometry with a steady drift around the ring plus loop edges at the closures: the
    /// optimum is the weighted least-squares answer, which for a single loop spreads the
    /// loop's error along it; the end's error falls by more than 10x.
    #[test]
    fn a_loop_edge_takes_the_drift_out_and_a_wrong_one_is_held_down() {
        let truth = ring(60);
        let n = truth.len();
        let bias = Isometry3::new(Vector3::new(0.01, 0.004, -0.002), Vector3::z() * 0.003);
        let mut graph = PoseGraph::new(PoseGraphSettings::default());
        let mut pose = truth[0];
        graph.add_pose(pose);
        let mut measured = Vec::new();
        for k in 1..n {
            let m = truth[k - 1].inverse() * truth[k] * bias;
            pose *= m;
            graph.add_pose(pose);
            measured.push(m);
        }
        let info = Matrix6::from_diagonal(&Vector6::new(1e4, 1e4, 1e4, 1e3, 1e3, 1e3));
        for (k, m) in measured.iter().enumerate() {
            graph
                .add_edge(k, k + 1, *m, info, EdgeKind::Odometry)
                .unwrap();
        }
        let end_error = |g: &PoseGraph| {
            (g.poses()[n - 1].translation.vector - truth[n - 1].translation.vector).norm()
        };
        let drifted = end_error(&graph);
        assert!(drifted > 0.3, "{drifted}");
        graph
            .add_edge(
                n - 1,
                0,
                truth[n - 1].inverse() * truth[0],
                info * 10.0,
                EdgeKind::Loop,
            )
            .unwrap();
        // A wrong closure: pose 30 said to be 2 m from where pose 10 is.
        let wrong = truth[10].inverse() * truth[30] * Isometry3::translation(2.0, 0.0, 0.0);
        let mut with_wrong = graph.clone();
        let mut quadratic = graph.clone();
        quadratic.settings.loop_kernel = 1e6;
        graph.optimize().unwrap();
        let corrected = end_error(&graph);
        assert!(corrected < drifted / 10.0, "{drifted} → {corrected}");
        with_wrong
            .add_edge(10, 30, wrong, info * 10.0, EdgeKind::Loop)
            .unwrap();
        with_wrong.optimize().unwrap();
        quadratic
            .add_edge(10, 30, wrong, info * 10.0, EdgeKind::Loop)
            .unwrap();
        quadratic.optimize().unwrap();
        let worst_of = |g: &PoseGraph| {
            g.poses()
                .iter()
                .zip(graph.poses())
                .map(|(a, b)| (a.translation.vector - b.translation.vector).norm())
                .fold(0.0, f64::max)
        };
        let worst = worst_of(&with_wrong);
        assert!(worst_of(&quadratic) > 0.5, "{}", worst_of(&quadratic));
        // Without the kernel the wrong edge would move poses by metres; with it, centimetres.
        assert!(worst < 0.1, "the wrong closure moved a pose {worst} m");
        assert!(with_wrong.edge_chi2(with_wrong.edges().len() - 1).unwrap() > 1e3);
    }

    #[test]
    fn bad_edges_are_refused_and_leave_the_graph_unchanged() {
        let mut graph = PoseGraph::new(PoseGraphSettings::default());
        graph.add_pose(Isometry3::identity());
        graph.add_pose(Isometry3::translation(1.0, 0.0, 0.0));
        let id = Isometry3::identity();
        let info = Matrix6::identity();
        assert_eq!(
            graph.add_edge(0, 2, id, info, EdgeKind::Odometry),
            Err(PoseGraphError::UnknownPose {
                from: 0,
                to: 2,
                poses: 2
            })
        );
        assert_eq!(
            graph.add_edge(1, 1, id, info, EdgeKind::Loop),
            Err(PoseGraphError::SelfEdge(1))
        );
        let mut nan = id;
        nan.translation.vector.x = f64::NAN;
        assert!(graph.add_edge(0, 1, nan, info, EdgeKind::Odometry).is_err());
        assert!(graph.add_edge(0, 1, id, -info, EdgeKind::Odometry).is_err());
        assert!(graph.edges().is_empty());
        // A pose no edge reaches: nothing to solve for it.
        assert!(graph.optimize().is_none());
    }
}
