//! Solving the reduced camera system, and the monocular gauge.
//!
//! The system is conditioned by DSO's scales (translation 0.5, rotation 1, a 10, b 1000, focal
//! lengths and principal point 50): `x = S y`, `(S H S) y = −S g`. It is solved either densely
//! (faer LLT on the whole matrix: best for the 5–7 keyframes of the sliding window) or sparsely
//! (faer's supernodal sparse Cholesky on the 8×8-block pattern of connected keyframes, with the
//! symbolic analysis reused while the pattern stays the same: best for long windows, where
//! distant keyframes share no points). `SolverChoice::Auto` picks by a threshold measured in
//! `benchmarks/`.
//!
//! **Gauge.** A monocular photometric energy does not change when the world frame moves or
//! scales (7 degrees of freedom). Left alone, a solver may drift along these directions; the
//! step is therefore projected onto the complement of the gauge null space, computed at the
//! First-Estimate linearization point (where the Jacobians are evaluated, so the null space is
//! exact).

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt as SparseLlt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use nalgebra::{DMatrix, DVector};

use super::hessian::FrameSystem;
use super::{Window, FRAME_DIM, INTRINSICS_DIM};
use crate::error::{Error, Result};

/// Which linear solver runs the reduced system.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolverChoice {
    Dense,
    Sparse,
    /// Sparse from `sparse_min_frames` keyframes on, dense below.
    Auto,
}

/// Conditioning scales of the frame variables (and intrinsics).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConditioningScales {
    pub translation: f64,
    pub rotation: f64,
    pub affine_a: f64,
    pub affine_b: f64,
    pub focal: f64,
    pub principal_point: f64,
}

impl Default for ConditioningScales {
    fn default() -> Self {
        ConditioningScales { translation: 0.5, rotation: 1.0, affine_a: 10.0, affine_b: 1000.0, focal: 50.0, principal_point: 50.0 }
    }
}

impl ConditioningScales {
    /// The diagonal of S for a system of `frames` keyframes (plus intrinsics).
    pub fn diagonal(&self, frames: usize, intrinsics: bool) -> DVector<f64> {
        let n = frames * FRAME_DIM + if intrinsics { INTRINSICS_DIM } else { 0 };
        let mut s = DVector::zeros(n);
        for f in 0..frames {
            let o = f * FRAME_DIM;
            for k in 0..3 {
                s[o + k] = self.translation;
                s[o + 3 + k] = self.rotation;
            }
            s[o + 6] = self.affine_a;
            s[o + 7] = self.affine_b;
        }
        if intrinsics {
            let o = frames * FRAME_DIM;
            s[o] = self.focal;
            s[o + 1] = self.focal;
            s[o + 2] = self.principal_point;
            s[o + 3] = self.principal_point;
        }
        s
    }
}

/// The solver with its cached sparse symbolic factorization.
#[derive(Debug, Clone)]
pub struct ReducedSolver {
    pub choice: SolverChoice,
    pub sparse_min_frames: usize,
    symbolic: Option<(Vec<(usize, usize)>, usize, SymbolicLlt<usize>)>,
    /// Whether the last solve used the sparse path.
    pub last_was_sparse: bool,
    /// How many times the cached symbolic analysis was reused.
    pub symbolic_reuses: usize,
}

impl ReducedSolver {
    pub fn new(choice: SolverChoice, sparse_min_frames: usize) -> Self {
        // The reduced systems are small: faer's own threading only adds overhead and makes
        // results depend on the thread count.
        faer::set_global_parallelism(faer::Par::Seq);
        ReducedSolver { choice, sparse_min_frames, symbolic: None, last_was_sparse: false, symbolic_reuses: 0 }
    }

    /// Solve `H x = −g` for the frame increment (in unscaled units).
    pub fn solve(&mut self, sys: &FrameSystem, scales: &DVector<f64>) -> Result<DVector<f64>> {
        let sparse = match self.choice {
            SolverChoice::Dense => false,
            SolverChoice::Sparse => true,
            SolverChoice::Auto => sys.frames >= self.sparse_min_frames,
        };
        self.last_was_sparse = sparse;
        let y = if sparse { self.solve_sparse(sys, scales)? } else { solve_dense_scaled(sys, scales)? };
        Ok(y.component_mul(scales))
    }

    fn solve_sparse(&mut self, sys: &FrameSystem, scales: &DVector<f64>) -> Result<DVector<f64>> {
        let n = sys.dim();
        let c0 = sys.frames * FRAME_DIM;
        let mut pattern = Vec::new();
        let mut triplets: Vec<Triplet<usize, usize, f64>> = Vec::new();
        // Lower triangle only (faer reads the side it is told).
        for j in 0..sys.frames {
            for i in j..sys.frames {
                if !sys.has_block(i, j) {
                    continue;
                }
                pattern.push((i, j));
                let b = sys.block(i, j);
                for c in 0..FRAME_DIM {
                    for r in 0..FRAME_DIM {
                        let (row, col) = (i * FRAME_DIM + r, j * FRAME_DIM + c);
                        if row >= col {
                            triplets.push(Triplet::new(row, col, scales[row] * b[(r, c)] * scales[col]));
                        }
                    }
                }
            }
        }
        if sys.intrinsics {
            let (h, _) = sys.to_dense();
            for row in c0..n {
                for col in 0..=row {
                    triplets.push(Triplet::new(row, col, scales[row] * h[(row, col)] * scales[col]));
                }
            }
        }
        let mat = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets)
            .map_err(|e| Error::numerical(format!("sparse reduced system: {e:?}")))?;
        let reuse = matches!(&self.symbolic, Some((p, d, _)) if *p == pattern && *d == n);
        if !reuse {
            let sym = SymbolicLlt::try_new(mat.symbolic(), Side::Lower)
                .map_err(|e| Error::numerical(format!("sparse symbolic Cholesky failed: {e:?}")))?;
            self.symbolic = Some((pattern, n, sym));
        } else {
            self.symbolic_reuses += 1;
        }
        let sym = self.symbolic.as_ref().map(|s| s.2.clone()).expect("set above");
        let g = |i: usize| if i < c0 { sys.g[i / FRAME_DIM][i % FRAME_DIM] } else { sys.g_intrinsics[i - c0] };
        let rhs = Mat::<f64>::from_fn(n, 1, |i, _| -scales[i] * g(i));
        match SparseLlt::try_new_with_symbolic(sym, mat.as_ref(), Side::Lower) {
            Ok(llt) => {
                let x = llt.solve(&rhs);
                let out = DVector::from_fn(n, |i, _| x[(i, 0)]);
                if out.iter().all(|v| v.is_finite()) {
                    return Ok(out);
                }
                dense_fallback(sys, scales)
            }
            // Not positive definite (e.g. a frame without constraints): the dense path has the
            // eigenvalue fallback.
            Err(_) => dense_fallback(sys, scales),
        }
    }
}

/// Largest system the dense path takes when the sparse factorization fails (its eigenvalue
/// fallback is cubic; beyond this a large problem reports the failure instead).
const DENSE_FALLBACK_MAX_DIM: usize = 2400;

fn dense_fallback(sys: &FrameSystem, scales: &DVector<f64>) -> Result<DVector<f64>> {
    if sys.dim() > DENSE_FALLBACK_MAX_DIM {
        return Err(Error::numerical(format!("the sparse reduced system ({} variables) is not positive definite", sys.dim())));
    }
    solve_dense_scaled(sys, scales)
}

/// Dense solve of the scaled system; falls back to a pseudo-inverse when it is not positive
/// definite.
fn solve_dense_scaled(sys: &FrameSystem, scales: &DVector<f64>) -> Result<DVector<f64>> {
    let (h, g) = sys.to_dense();
    let n = h.nrows();
    let hs = DMatrix::from_fn(n, n, |i, j| scales[i] * h[(i, j)] * scales[j]);
    let gs = DVector::from_fn(n, |i, _| -scales[i] * g[i]);
    solve_symmetric(&hs, &gs)
}

/// Solve a symmetric system `H x = b` with faer's dense LLT, or with an eigenvalue
/// pseudo-inverse when H is not positive definite.
pub fn solve_symmetric(h: &DMatrix<f64>, b: &DVector<f64>) -> Result<DVector<f64>> {
    let n = h.nrows();
    if h.iter().chain(b.iter()).any(|v| !v.is_finite()) {
        return Err(Error::numerical("the window's normal equations contain NaN or infinity"));
    }
    let m = Mat::<f64>::from_fn(n, n, |i, j| h[(i, j)]);
    let rhs = Mat::<f64>::from_fn(n, 1, |i, _| b[i]);
    if let Ok(llt) = m.llt(Side::Lower) {
        let x = llt.solve(&rhs);
        let out = DVector::from_fn(n, |i, _| x[(i, 0)]);
        if out.iter().all(|v| v.is_finite()) {
            return Ok(out);
        }
    }
    Ok(pseudo_inverse_solve(h, b))
}

/// `H⁺ b` through the symmetric eigen-decomposition, dropping eigenvalues below a relative
/// tolerance.
pub fn pseudo_inverse_solve(h: &DMatrix<f64>, b: &DVector<f64>) -> DVector<f64> {
    let eig = nalgebra::SymmetricEigen::new(h.clone());
    let max = eig.eigenvalues.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let tol = max * 1e-12;
    let coeffs = eig.eigenvectors.transpose() * b;
    let mut x = DVector::zeros(h.nrows());
    for (k, &l) in eig.eigenvalues.iter().enumerate() {
        if l > tol {
            x += eig.eigenvectors.column(k) * (coeffs[k] / l);
        }
    }
    x
}

/// The 7 gauge directions of the frame variables at the linearization point, as columns:
/// six for a change of world frame (`δξ_i = −Ad(T_iw) η`, identical for every keyframe) and
/// one for a change of scale (`δξ_i = (t_i, 0)`, translations grow; depths shrink with them and
/// are eliminated).
pub fn gauge_basis(window: &Window) -> DMatrix<f64> {
    let n = window.frame_system_dim();
    let mut basis = DMatrix::zeros(n, 7);
    for (i, kf) in window.keyframes.iter().enumerate() {
        let ad = kf.pose_fej.adjoint();
        let o = i * FRAME_DIM;
        for c in 0..6 {
            for r in 0..6 {
                basis[(o + r, c)] = -ad[(r, c)];
            }
        }
        let t = kf.pose_fej.translation;
        for r in 0..3 {
            basis[(o + r, 6)] = t[r];
        }
    }
    basis
}

/// Remove the components of a frame increment along the gauge directions, measured in the
/// conditioned coordinates `y = S⁻¹ x`.
pub fn project_out_gauge(delta: &DVector<f64>, basis: &DMatrix<f64>, scales: &DVector<f64>) -> DVector<f64> {
    let y = delta.component_div(scales);
    let mut ns = basis.clone();
    for (r, mut row) in ns.row_iter_mut().enumerate() {
        row /= scales[r];
    }
    // Drop gauge directions that vanish (e.g. scale with all translations zero).
    let gram = ns.transpose() * &ns;
    let coeff = pseudo_inverse_solve(&gram, &(ns.transpose() * &y));
    let projected = y - ns * coeff;
    projected.component_mul(scales)
}
