//! A Sim(3) pose graph: keyframe poses tied by relative constraints, solved by
//! Levenberg–Marquardt on the manifold with faer's sparse Cholesky.
//!
//! Monocular odometry drifts in scale as well as in pose, so the nodes are similarities
//! `S_k` (world to keyframe camera) and each edge measures `Z_ij ≈ S_j · S_i⁻¹` (keyframe i's
//! camera to keyframe j's). Consecutive keyframes give edges from the window's estimates; a
//! loop gives one from place recognition (with the scale ratio the two maps disagree by).
//!
//! **Residual and Jacobians.** `r_ij = log(Z_ij⁻¹ · S_j · S_i⁻¹)`, with increments on the left,
//! `S ← exp(δ) S`. Writing `T = S_j S_i⁻¹`,
//! `exp(δ_j) T exp(−δ_i) = exp(δ_j − Ad_T δ_i) T`, so to first order
//! `r(δ) = r + J_l⁻¹(r) · Ad(Z⁻¹) · (δ_j − Ad_T δ_i)` with `J_l⁻¹(r) ≈ I − ½ ad(r)`.
//! The first keyframe is held fixed: that removes the 7-DoF gauge (a similarity of the whole
//! graph leaves every residual unchanged).
//!
//! The normal equations are block-sparse (one 7×7 block per node and per edge); they are
//! assembled as a faer `SparseColMat` and factored with faer's sparse Cholesky. A dense solve
//! of the same system is kept as the reference ([`PoseGraph::solve_dense_step`], used in tests).

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt as SparseLlt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use crate::error::{Error, Result};
use crate::geometry::{hat, Matrix7, Sim3, Vector7};

/// One relative constraint `Z_ij ≈ S_j S_i⁻¹` with its information (inverse covariance) in the
/// residual's tangent coordinates `(ρ, ω, σ)`.
#[derive(Debug, Clone, Copy)]
pub struct Constraint {
    pub from: usize,
    pub to: usize,
    pub measurement: Sim3,
    pub information: Matrix7,
}

/// Options of [`PoseGraph::optimize`].
#[derive(Debug, Clone, Copy)]
pub struct PoseGraphOptions {
    pub max_iterations: usize,
    /// Stop when the relative cost decrease of an accepted step falls below this.
    pub tolerance: f64,
    pub initial_lambda: f64,
}

impl Default for PoseGraphOptions {
    fn default() -> Self {
        PoseGraphOptions { max_iterations: 50, tolerance: 1e-10, initial_lambda: 1e-4 }
    }
}

/// What an optimization did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseGraphReport {
    pub initial_cost: f64,
    pub final_cost: f64,
    pub iterations: usize,
}

/// Nodes (world-to-camera similarities) and constraints.
#[derive(Debug, Clone, Default)]
pub struct PoseGraph {
    pub poses: Vec<Sim3>,
    pub constraints: Vec<Constraint>,
    /// Nodes held at their value (at least the first, for the gauge).
    pub fixed: Vec<bool>,
}

/// The Sim(3) small adjoint `ad(x)` in `(ρ, ω, σ)` order: `[[ω× + σI, ρ×, −ρ], [0, ω×, 0], [0, 0, 0]]`.
fn sim3_ad(x: &Vector7) -> Matrix7 {
    let rho = Vector3::new(x[0], x[1], x[2]);
    let omega = Vector3::new(x[3], x[4], x[5]);
    let mut ad = Matrix7::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&(hat(&omega) + Matrix3::identity() * x[6]));
    ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&hat(&rho));
    ad.fixed_view_mut::<3, 1>(0, 6).copy_from(&(-rho));
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&hat(&omega));
    ad
}

/// Residual of a constraint and its Jacobians with respect to the left increments of both ends
/// (`z_inv`: the measurement's inverse).
fn linearize(z_inv: &Sim3, s_i: &Sim3, s_j: &Sim3) -> (Vector7, Matrix7, Matrix7) {
    let t = *s_j * s_i.inverse();
    let r = (*z_inv * t).log();
    let jr = (Matrix7::identity() - sim3_ad(&r) * 0.5) * z_inv.adjoint();
    (r, -jr * t.adjoint(), jr)
}

impl PoseGraph {
    /// A graph over `poses` with the first node fixed.
    pub fn new(poses: Vec<Sim3>) -> Self {
        let mut fixed = vec![false; poses.len()];
        if let Some(f) = fixed.first_mut() {
            *f = true;
        }
        PoseGraph { poses, constraints: Vec::new(), fixed }
    }

    pub fn add(&mut self, from: usize, to: usize, measurement: Sim3, information: Matrix7) {
        self.constraints.push(Constraint { from, to, measurement, information });
    }

    /// `½ Σ rᵀ Λ r` over the constraints.
    pub fn cost(&self) -> f64 {
        self.cost_with(&self.inverses(), &self.poses)
    }

    /// The cost with the measurements' inverses at hand.
    fn cost_with(&self, inverses: &[Sim3], poses: &[Sim3]) -> f64 {
        self.constraints
            .iter()
            .zip(inverses)
            .map(|(c, z_inv)| {
                let r = (*z_inv * poses[c.to] * poses[c.from].inverse()).log();
                0.5 * (r.transpose() * c.information * r)[(0, 0)]
            })
            .sum()
    }

    /// The residual of every constraint at the current poses.
    pub fn residuals(&self) -> Vec<Vector7> {
        self.constraints
            .iter()
            .map(|c| (c.measurement.inverse() * self.poses[c.to] * self.poses[c.from].inverse()).log())
            .collect()
    }

    fn check(&self) -> Result<()> {
        let n = self.poses.len();
        if self.fixed.len() != n {
            return Err(Error::input(format!("pose graph: {} fixed flags for {} nodes", self.fixed.len(), n)));
        }
        if !self.fixed.iter().any(|&f| f) && n > 0 {
            return Err(Error::input("pose graph: fix at least one node (the gauge)"));
        }
        for c in &self.constraints {
            if c.from >= n || c.to >= n || c.from == c.to {
                return Err(Error::input(format!("pose graph: constraint {} → {} for {} nodes", c.from, c.to, n)));
            }
        }
        Ok(())
    }

    /// Column offset of each free node in the system (`None` for fixed ones), and its size.
    fn layout(&self) -> (Vec<Option<usize>>, usize) {
        let mut next = 0;
        let offsets = self
            .fixed
            .iter()
            .map(|&f| {
                if f {
                    None
                } else {
                    next += 7;
                    Some(next - 7)
                }
            })
            .collect();
        (offsets, next)
    }

    /// Gauss–Newton blocks: `(i, j) → 7×7` for free nodes `i ≥ j`, and the gradient.
    fn normal_equations(&self, inverses: &[Sim3], offsets: &[Option<usize>], dim: usize) -> (Vec<((usize, usize), Matrix7)>, DVector<f64>) {
        let mut blocks: std::collections::BTreeMap<(usize, usize), Matrix7> = Default::default();
        let mut g = DVector::zeros(dim);
        for (c, z_inv) in self.constraints.iter().zip(inverses) {
            let (r, ji, jj) = linearize(z_inv, &self.poses[c.from], &self.poses[c.to]);
            let ends = [(offsets[c.from], ji), (offsets[c.to], jj)];
            for (oa, ja) in &ends {
                let Some(oa) = oa else { continue };
                // Jᵀ Λ once per end: the gradient and both of its blocks reuse it.
                let weighted = ja.transpose() * c.information;
                let ga = weighted * r;
                for k in 0..7 {
                    g[oa + k] += ga[k];
                }
                for (ob, jb) in &ends {
                    let Some(ob) = ob else { continue };
                    if oa >= ob {
                        *blocks.entry((*oa, *ob)).or_insert_with(Matrix7::zeros) += weighted * jb;
                    }
                }
            }
        }
        (blocks.into_iter().collect(), g)
    }

    fn inverses(&self) -> Vec<Sim3> {
        self.constraints.iter().map(|c| c.measurement.inverse()).collect()
    }

    fn apply(&self, offsets: &[Option<usize>], step: &DVector<f64>) -> Vec<Sim3> {
        self.poses
            .iter()
            .zip(offsets)
            .map(|(s, o)| match o {
                Some(o) => Sim3::exp(&Vector7::from_fn(|k, _| step[o + k])) * *s,
                None => *s,
            })
            .collect()
    }

    /// The LM step `(H + λ diag(H)) δ = −g` by faer's sparse Cholesky.
    fn sparse_step(blocks: &[((usize, usize), Matrix7)], g: &DVector<f64>, lambda: f64, symbolic: &mut Option<SymbolicLlt<usize>>) -> Result<DVector<f64>> {
        let n = g.len();
        let mut triplets = Vec::with_capacity(blocks.len() * 28);
        for ((oi, oj), b) in blocks {
            for c in 0..7 {
                for r in 0..7 {
                    let (row, col) = (oi + r, oj + c);
                    if row < col {
                        continue;
                    }
                    let mut v = b[(r, c)];
                    if row == col {
                        v += lambda * v.abs() + 1e-12;
                    }
                    triplets.push(Triplet::new(row, col, v));
                }
            }
        }
        let mat = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets)
            .map_err(|e| Error::numerical(format!("pose graph system: {e:?}")))?;
        if symbolic.is_none() {
            *symbolic = Some(
                SymbolicLlt::try_new(mat.symbolic(), Side::Lower)
                    .map_err(|e| Error::numerical(format!("pose graph symbolic Cholesky: {e:?}")))?,
            );
        }
        let sym = symbolic.clone().expect("set above");
        let llt = SparseLlt::try_new_with_symbolic(sym, mat.as_ref(), Side::Lower)
            .map_err(|e| Error::numerical(format!("pose graph Cholesky: {e:?}")))?;
        let rhs = Mat::<f64>::from_fn(n, 1, |i, _| -g[i]);
        let x = llt.solve(&rhs);
        Ok(DVector::from_fn(n, |i, _| x[(i, 0)]))
    }

    /// The same step by a dense Cholesky of the whole matrix: the reference for the sparse one.
    pub fn solve_dense_step(&self, lambda: f64) -> Result<DVector<f64>> {
        self.check()?;
        let (offsets, dim) = self.layout();
        let (blocks, g) = self.normal_equations(&self.inverses(), &offsets, dim);
        let mut h = DMatrix::zeros(dim, dim);
        for ((oi, oj), b) in &blocks {
            h.view_mut((*oi, *oj), (7, 7)).copy_from(b);
            if oi != oj {
                h.view_mut((*oj, *oi), (7, 7)).copy_from(&b.transpose());
            }
        }
        for k in 0..dim {
            h[(k, k)] += lambda * h[(k, k)].abs() + 1e-12;
        }
        let chol = h.cholesky().ok_or_else(|| Error::numerical("pose graph: dense system not positive definite"))?;
        Ok(chol.solve(&(-g)))
    }

    /// The same step by the sparse solver (exposed for the dense-versus-sparse test).
    pub fn solve_sparse_step(&self, lambda: f64) -> Result<DVector<f64>> {
        self.check()?;
        let (offsets, dim) = self.layout();
        let (blocks, g) = self.normal_equations(&self.inverses(), &offsets, dim);
        Self::sparse_step(&blocks, &g, lambda, &mut None)
    }

    /// Levenberg–Marquardt until the cost stops decreasing; the poses are updated in place.
    pub fn optimize(&mut self, options: &PoseGraphOptions) -> Result<PoseGraphReport> {
        self.check()?;
        let initial_cost = self.cost();
        let (offsets, dim) = self.layout();
        let mut report = PoseGraphReport { initial_cost, final_cost: initial_cost, iterations: 0 };
        if dim == 0 || self.constraints.is_empty() {
            return Ok(report);
        }
        let mut lambda = options.initial_lambda;
        let mut cost = initial_cost;
        let mut symbolic = None;
        let inverses = self.inverses();
        for _ in 0..options.max_iterations {
            report.iterations += 1;
            let (blocks, g) = self.normal_equations(&inverses, &offsets, dim);
            let mut accepted = false;
            // Raise the damping until a step lowers the cost (a few tries at most).
            for _ in 0..10 {
                let step = Self::sparse_step(&blocks, &g, lambda, &mut symbolic)?;
                if !step.iter().all(|v| v.is_finite()) {
                    lambda *= 10.0;
                    continue;
                }
                let poses = self.apply(&offsets, &step);
                let new_cost = self.cost_with(&inverses, &poses);
                if new_cost <= cost {
                    self.poses = poses;
                    let decrease = (cost - new_cost) / cost.max(f64::MIN_POSITIVE);
                    cost = new_cost;
                    lambda = (lambda * 0.3).max(1e-9);
                    accepted = decrease > options.tolerance;
                    break;
                }
                lambda *= 10.0;
            }
            if !accepted {
                break;
            }
        }
        report.final_cost = cost;
        Ok(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::So3;
    use crate::testing::TestRng;

    fn random_sim3(rng: &mut TestRng, t: f64, r: f64, s: f64) -> Sim3 {
        Sim3::new(rng.range(-s, s).exp(), So3::exp(&rng.vec3(r)), rng.vec3(t))
    }

    /// A circle of `n` keyframes (world to camera), the camera turning once around.
    fn circle(n: usize) -> Vec<Sim3> {
        (0..n)
            .map(|k| {
                let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                let r_wc = So3::exp(&Vector3::new(0.0, a, 0.0));
                let c = Vector3::new(3.0 * a.cos(), 0.0, 3.0 * a.sin());
                let s_wc = Sim3::new(1.0, r_wc, c);
                s_wc.inverse()
            })
            .collect()
    }

    fn relative(a: &Sim3, b: &Sim3) -> Sim3 {
        *b * a.inverse()
    }

    #[test]
    fn the_jacobians_match_finite_differences() {
        let mut rng = TestRng::new(3);
        for _ in 0..5 {
            let (si, sj) = (random_sim3(&mut rng, 2.0, 1.0, 0.3), random_sim3(&mut rng, 2.0, 1.0, 0.3));
            let c = Constraint { from: 0, to: 1, measurement: relative(&si, &sj) * random_sim3(&mut rng, 0.1, 0.1, 0.05), information: Matrix7::identity() };
            let (r0, ji, jj) = linearize(&c.measurement.inverse(), &si, &sj);
            let h = 1e-6;
            for k in 0..7 {
                let d = Vector7::from_fn(|m, _| if m == k { h } else { 0.0 });
                let ri = (c.measurement.inverse() * sj * (Sim3::exp(&d) * si).inverse()).log();
                let rj = (c.measurement.inverse() * (Sim3::exp(&d) * sj) * si.inverse()).log();
                let (ni, nj) = ((ri - r0) / h, (rj - r0) / h);
                // First-order J_l⁻¹: exact up to O(|r|²) for the small residuals a graph has.
                assert!((ni - ji.column(k)).norm() < 2e-2 * (1.0 + ni.norm()), "from {k}: {ni} vs {}", ji.column(k));
                assert!((nj - jj.column(k)).norm() < 2e-2 * (1.0 + nj.norm()), "to {k}: {nj} vs {}", jj.column(k));
            }
        }
    }

    #[test]
    fn the_sparse_step_equals_the_dense_solve() {
        let truth = circle(12);
        let mut rng = TestRng::new(11);
        let mut graph = PoseGraph::new(truth.iter().map(|s| random_sim3(&mut rng, 0.2, 0.1, 0.05) * *s).collect());
        graph.poses[0] = truth[0];
        for k in 0..11 {
            graph.add(k, k + 1, relative(&truth[k], &truth[k + 1]), Matrix7::identity() * (1.0 + k as f64));
        }
        graph.add(11, 0, relative(&truth[11], &truth[0]), Matrix7::identity() * 5.0);
        graph.add(3, 9, relative(&truth[3], &truth[9]), Matrix7::identity() * 2.0);
        for lambda in [0.0, 1e-3, 1.0] {
            let dense = graph.solve_dense_step(lambda).unwrap();
            let sparse = graph.solve_sparse_step(lambda).unwrap();
            assert_eq!(dense.len(), 77);
            let err = (&dense - &sparse).norm() / dense.norm();
            assert!(err < 1e-10, "λ = {lambda}: relative difference {err}");
        }
    }

    #[test]
    fn a_drifted_graph_is_restored_by_an_exact_loop_constraint() {
        // Odometry with a small bias per edge (rotation, translation and scale drift) accumulates
        // into a large error at the end of the circle; the loop edge (exact) pulls it back.
        let n = 40;
        let truth = circle(n);
        let bias = Sim3::new(1.01_f64, So3::exp(&Vector3::new(0.002, 0.004, -0.003)), Vector3::new(0.01, -0.005, 0.008));
        let mut odometry = vec![truth[0]];
        let mut measurements = Vec::new();
        for k in 0..n - 1 {
            let z = relative(&truth[k], &truth[k + 1]) * bias;
            measurements.push(z);
            odometry.push(z * odometry[k]);
        }
        let drift = |poses: &[Sim3]| -> f64 {
            poses.iter().zip(&truth).map(|(p, t)| (p.inverse().translation - t.inverse().translation).norm()).fold(0.0, f64::max)
        };
        let before = drift(&odometry);
        assert!(before > 0.5, "the test needs real drift, got {before}");
        let mut graph = PoseGraph::new(odometry);
        for (k, z) in measurements.iter().enumerate() {
            graph.add(k, k + 1, *z, Matrix7::identity());
        }
        // Two exact loop constraints: the last keyframes against the first ones.
        graph.add(n - 1, 0, relative(&truth[n - 1], &truth[0]), Matrix7::identity() * 100.0);
        graph.add(n - 2, 1, relative(&truth[n - 2], &truth[1]), Matrix7::identity() * 100.0);
        let report = graph.optimize(&PoseGraphOptions::default()).unwrap();
        assert!(report.final_cost < report.initial_cost * 0.05, "{report:?}");
        let after = drift(&graph.poses);
        assert!(after < 0.25 * before, "largest position error {before} → {after}");
        // The end of the loop meets its start.
        let closing = (graph.poses[n - 1].inverse().translation - truth[n - 1].inverse().translation).norm();
        assert!(closing < 0.05, "loop end off by {closing}");
    }

    #[test]
    fn exact_constraints_are_a_fixed_point_and_bad_graphs_are_refused() {
        let truth = circle(6);
        let mut graph = PoseGraph::new(truth.clone());
        for k in 0..5 {
            graph.add(k, k + 1, relative(&truth[k], &truth[k + 1]), Matrix7::identity());
        }
        let report = graph.optimize(&PoseGraphOptions::default()).unwrap();
        assert!(report.final_cost < 1e-20);
        for (p, t) in graph.poses.iter().zip(&truth) {
            assert!((p.log() - t.log()).norm() < 1e-9);
        }
        let mut bad = graph.clone();
        bad.add(2, 9, Sim3::identity(), Matrix7::identity());
        assert!(matches!(bad.optimize(&PoseGraphOptions::default()), Err(Error::InvalidInput(_))));
        let mut free = graph.clone();
        free.fixed = vec![false; 6];
        assert!(matches!(free.optimize(&PoseGraphOptions::default()), Err(Error::InvalidInput(_))));
    }
}
