//! Marginalization: what leaves the window becomes a Gaussian prior on what stays (DSO paper,
//! section 2.3 "Marginalization").
//!
//! A quadratic model `E(Δ) ≈ 2 bᵀΔ + Δᵀ H Δ` of the removed residuals is kept over the frames'
//! increments `Δ` from their First-Estimate linearization points. Points are marginalized
//! first: their residuals are linearized (with FEJ), the point's depth is eliminated by the
//! Schur complement and the result is added to the prior. A keyframe is then eliminated from
//! the prior itself by the Schur complement. Because every Jacobian of a frame is evaluated at
//! the frame's one linearization point, the prior has the same gauge null space as the
//! photometric energy: it never makes the unobservable world frame and scale observable.

use nalgebra::{DMatrix, DVector};

use super::hessian::{linearize_points, FrameSystem};
use super::optimize::add_frame_priors;
use super::schur::reduce;
use super::solve::{pseudo_inverse_solve, ConditioningScales};
use super::{ResidualState, Window, WindowOptions, WindowPoint, FRAME_DIM, INTRINSICS_DIM};

/// The marginalization prior over the keyframes still in the window.
#[derive(Debug, Clone, Default)]
pub struct MarginalizationPrior {
    /// Keyframe ids of the prior's 8-blocks, in order.
    pub ids: Vec<usize>,
    /// Information matrix (8 per frame, then 4 intrinsics when `intrinsics`).
    pub h: DMatrix<f64>,
    /// Linear term at the linearization points.
    pub b: DVector<f64>,
    pub intrinsics: bool,
}

impl MarginalizationPrior {
    /// Diagnostics: (min, max) eigenvalue of the conditioned information matrix and the norm
    /// of the conditioned linear term outside its range.
    pub fn diagnostics(&self, scales: &ConditioningScales) -> (f64, f64, f64) {
        let n = self.h.nrows();
        if n == 0 {
            return (0.0, 0.0, 0.0);
        }
        let s = scales.diagonal(self.ids.len(), self.intrinsics);
        let h = DMatrix::from_fn(n, n, |i, j| s[i] * self.h[(i, j)] * s[j]);
        let b = DVector::from_fn(n, |i, _| s[i] * self.b[i]);
        let eig = nalgebra::SymmetricEigen::new(h);
        let max = eig.eigenvalues.amax();
        let mut outside = 0.0;
        for (k, &l) in eig.eigenvalues.iter().enumerate() {
            if l.abs() < 1e-9 * max {
                outside += eig.eigenvectors.column(k).dot(&b).powi(2);
            }
        }
        (eig.eigenvalues.min(), max, outside.sqrt())
    }

    pub fn is_empty(&self) -> bool {
        self.h.nrows() == 0 || self.h.iter().all(|v| *v == 0.0)
    }

    /// Keep the prior exactly gauge-free and positive semidefinite. With First-Estimate
    /// Jacobians it is so in exact arithmetic; in floating point, thousands of Schur updates
    /// whose entries span twelve orders of magnitude leave small components along the gauge and
    /// tiny negative eigenvalues — and a linear term along a direction without curvature makes
    /// the energy unbounded below, which the optimizer would then chase. So, in conditioned
    /// coordinates: project `H` and `b` off the gauge directions of the window's linearization
    /// points, clamp negative eigenvalues to zero, and drop `b` where `H` has no curvature.
    pub fn sanitize(&mut self, window: &Window, scales: &ConditioningScales) {
        let n = self.h.nrows();
        if n == 0 {
            return;
        }
        let s = scales.diagonal(self.ids.len(), self.intrinsics);
        let mut h = DMatrix::from_fn(n, n, |i, j| s[i] * self.h[(i, j)] * s[j]);
        let mut b = DVector::from_fn(n, |i, _| s[i] * self.b[i]);
        // Gauge directions in the prior's layout, conditioned.
        let mut basis = DMatrix::zeros(n, 7);
        for (p, id) in self.ids.iter().enumerate() {
            let Some(kf) = window.keyframe(*id) else { continue };
            let ad = kf.pose_fej.adjoint();
            let t = kf.pose_fej.translation;
            let o = p * FRAME_DIM;
            for r in 0..6 {
                for c in 0..6 {
                    basis[(o + r, c)] = -ad[(r, c)] / s[o + r];
                }
            }
            for r in 0..3 {
                basis[(o + r, 6)] = t[r] / s[o + r];
            }
        }
        let qr = basis.clone().qr();
        let q = qr.q();
        // Keep only well-defined directions (a frame without translation has no scale part).
        let rdiag = qr.r().diagonal();
        let rmax = rdiag.amax().max(1e-300);
        let cols: Vec<usize> = (0..7).filter(|&c| rdiag[c].abs() > 1e-9 * rmax).collect();
        let q = q.select_columns(&cols);
        let proj = DMatrix::identity(n, n) - &q * q.transpose();
        h = &proj * h * &proj;
        b = &proj * b;
        let eig = nalgebra::SymmetricEigen::new((&h + h.transpose()) * 0.5);
        let max = eig.eigenvalues.amax().max(1e-300);
        let mut hc = DMatrix::zeros(n, n);
        let mut bc = DVector::zeros(n);
        for (k, &l) in eig.eigenvalues.iter().enumerate() {
            let v = eig.eigenvectors.column(k);
            if l > 1e-12 * max {
                hc += v * v.transpose() * l;
                bc += v * v.dot(&b);
            }
        }
        self.h = DMatrix::from_fn(n, n, |i, j| hc[(i, j)] / (s[i] * s[j]));
        self.b = DVector::from_fn(n, |i, _| bc[i] / s[i]);
    }

    fn frame_dim(&self) -> usize {
        self.ids.len() * FRAME_DIM
    }

    /// Make sure the prior has a block for keyframe `id` (zero information), and the
    /// intrinsics block when needed.
    fn ensure(&mut self, id: usize, intrinsics: bool) {
        if self.h.nrows() == 0 && intrinsics {
            self.intrinsics = true;
            self.h = DMatrix::zeros(INTRINSICS_DIM, INTRINSICS_DIM);
            self.b = DVector::zeros(INTRINSICS_DIM);
        }
        if self.ids.contains(&id) {
            return;
        }
        let old_f = self.frame_dim();
        let extra = if self.intrinsics { INTRINSICS_DIM } else { 0 };
        let n = old_f + FRAME_DIM + extra;
        let mut h = DMatrix::zeros(n, n);
        let mut b = DVector::zeros(n);
        if self.h.nrows() > 0 {
            // Frames keep their place; the intrinsics block moves to the end.
            let map = |i: usize| if i < old_f { i } else { i + FRAME_DIM };
            for i in 0..self.h.nrows() {
                b[map(i)] = self.b[i];
                for j in 0..self.h.ncols() {
                    h[(map(i), map(j))] = self.h[(i, j)];
                }
            }
        }
        self.ids.push(id);
        self.h = h;
        self.b = b;
    }

    /// Index of each window keyframe in the prior (None if absent).
    fn layout(&self, window: &Window) -> Vec<Option<usize>> {
        window.keyframes.iter().map(|k| self.ids.iter().position(|&id| id == k.id)).collect()
    }

    /// The prior's increment vector `Δ` at the window's current state.
    fn deltas(&self, window: &Window) -> DVector<f64> {
        let mut d = DVector::zeros(self.h.nrows());
        for (p, id) in self.ids.iter().enumerate() {
            if let Some(kf) = window.keyframe(*id) {
                d.fixed_rows_mut::<FRAME_DIM>(p * FRAME_DIM).copy_from(&kf.delta());
            }
        }
        if self.intrinsics {
            let o = self.frame_dim();
            let (c, c0) = (&window.camera, &window.camera_fej);
            d[o] = c.fx - c0.fx;
            d[o + 1] = c.fy - c0.fy;
            d[o + 2] = c.cx - c0.cx;
            d[o + 3] = c.cy - c0.cy;
        }
        d
    }

    /// The prior's energy at the window's current state: `2 bᵀΔ + Δᵀ H Δ`.
    pub fn energy(&self, window: &Window) -> f64 {
        if self.h.nrows() == 0 {
            return 0.0;
        }
        let d = self.deltas(window);
        2.0 * self.b.dot(&d) + d.dot(&(&self.h * &d))
    }

    /// Add the prior's share of the normal equations at the current state (`H`, `b + H Δ`) to a
    /// window frame system.
    pub fn add_to(&self, window: &Window, sys: &mut FrameSystem) {
        if self.h.nrows() == 0 {
            return;
        }
        let layout = self.layout(window);
        let d = self.deltas(window);
        let grad = &self.b + &self.h * &d;
        let n = window.frame_system_dim();
        let mut h = DMatrix::zeros(n, n);
        let mut g = DVector::zeros(n);
        let map = self.window_map(window, &layout);
        for (pi, wi) in map.iter().enumerate() {
            let Some(wi) = wi else { continue };
            g[*wi] = grad[pi];
            for (pj, wj) in map.iter().enumerate() {
                if let Some(wj) = wj {
                    h[(*wi, *wj)] = self.h[(pi, pj)];
                }
            }
        }
        sys.add_dense(&h, &g);
    }

    /// For every prior row, the row of the window system it belongs to.
    fn window_map(&self, window: &Window, layout: &[Option<usize>]) -> Vec<Option<usize>> {
        let mut map = vec![None; self.h.nrows()];
        for (wi, p) in layout.iter().enumerate() {
            if let Some(p) = p {
                for r in 0..FRAME_DIM {
                    map[p * FRAME_DIM + r] = Some(wi * FRAME_DIM + r);
                }
            }
        }
        if self.intrinsics && window.optimize_intrinsics {
            let (o, w) = (self.frame_dim(), window.keyframes.len() * FRAME_DIM);
            for r in 0..INTRINSICS_DIM {
                map[o + r] = Some(w + r);
            }
        }
        map
    }

    /// Fold a quadratic model given at the window's current state (window layout: `H`, gradient
    /// `g`) into the prior, re-expressed around the linearization points: `b += g − H Δ`.
    pub fn absorb(&mut self, window: &Window, sys: &FrameSystem) {
        let (h, g) = sys.to_dense();
        for kf in &window.keyframes {
            self.ensure(kf.id, window.optimize_intrinsics);
        }
        let layout = self.layout(window);
        let map = self.window_map(window, &layout);
        // Window row → prior row.
        let mut inverse = vec![usize::MAX; h.nrows()];
        for (pi, wi) in map.iter().enumerate() {
            if let Some(wi) = wi {
                inverse[*wi] = pi;
            }
        }
        let d = self.deltas(window);
        for wi in 0..h.nrows() {
            let pi = inverse[wi];
            if pi == usize::MAX {
                continue;
            }
            let mut hd = 0.0;
            for wj in 0..h.ncols() {
                let pj = inverse[wj];
                if pj == usize::MAX {
                    continue;
                }
                self.h[(pi, pj)] += h[(wi, wj)];
                hd += h[(wi, wj)] * d[pj];
            }
            self.b[pi] += g[wi] - hd;
        }
    }

    /// Eliminate keyframe `id` from the prior by the Schur complement. The frame's block is
    /// inverted in conditioned coordinates (`scales`): its entries span many orders of magnitude
    /// (rotations vs. brightness offsets), and a pseudo-inverse in raw units would discard real
    /// information as if it were numerical noise.
    pub fn marginalize_frame(&mut self, id: usize, scales: &ConditioningScales) {
        let Some(p) = self.ids.iter().position(|&i| i == id) else { return };
        let n = self.h.nrows();
        let keep: Vec<usize> = (0..n).filter(|&i| i / FRAME_DIM != p || i >= self.frame_dim()).collect();
        let gone: Vec<usize> = (p * FRAME_DIM..(p + 1) * FRAME_DIM).collect();
        let hkk = self.h.select_rows(&keep).select_columns(&keep);
        let hkg = self.h.select_rows(&keep).select_columns(&gone);
        let hgg = self.h.select_rows(&gone).select_columns(&gone);
        let bk = self.b.select_rows(&keep);
        let bg = self.b.select_rows(&gone);
        // H_gg⁺ [H_gk | b_g], column by column.
        let mut rhs = DMatrix::zeros(FRAME_DIM, keep.len() + 1);
        rhs.view_mut((0, 0), (FRAME_DIM, keep.len())).copy_from(&hkg.transpose());
        rhs.column_mut(keep.len()).copy_from(&bg);
        let sg = scales.diagonal(1, false);
        let hgg_scaled = DMatrix::from_fn(FRAME_DIM, FRAME_DIM, |i, j| sg[i] * hgg[(i, j)] * sg[j]);
        let mut sol = DMatrix::zeros(FRAME_DIM, keep.len() + 1);
        for c in 0..rhs.ncols() {
            let r = DVector::from_fn(FRAME_DIM, |i, _| sg[i] * rhs[(i, c)]);
            let y = pseudo_inverse_solve(&hgg_scaled, &r);
            sol.set_column(c, &y.component_mul(&sg));
        }
        let mut h = hkk - &hkg * sol.view((0, 0), (FRAME_DIM, keep.len()));
        // Keep it exactly symmetric.
        h = (&h + h.transpose()) * 0.5;
        let b = bk - &hkg * sol.column(keep.len());
        self.ids.remove(p);
        self.h = h;
        self.b = b;
    }
}

/// Marginalize the points at `indices` (ascending) into the prior and remove them from the
/// window; returns the removed points.
pub fn marginalize_points(window: &mut Window, indices: &[usize], options: &WindowOptions) -> Vec<WindowPoint> {
    if indices.is_empty() {
        return Vec::new();
    }
    let selected: Vec<WindowPoint> = indices.iter().map(|&i| window.points[i].clone()).collect();
    let lin = linearize_points(window, &selected, options);
    let mut reduced = reduce(&lin, 0.0, options.parallel);
    if options.marginalization_weight != 1.0 {
        reduced.scale(options.marginalization_weight);
    }
    let mut prior = std::mem::take(&mut window.prior);
    prior.absorb(window, &reduced);
    prior.sanitize(window, &options.scales);
    if crate::diagnostics::enabled() {
        eprintln!("  marg {} points: prior {:?} |b| {:.3e}", indices.len(), prior.diagnostics(&options.scales), prior.b.norm());
    }
    window.prior = prior;
    remove_points(window, indices)
}

/// Remove the points at `indices` (ascending) from the window, returning them; the others keep
/// their order.
pub fn remove_points(window: &mut Window, indices: &[usize]) -> Vec<WindowPoint> {
    let mut remove = vec![false; window.points.len()];
    for &i in indices {
        remove[i] = true;
    }
    let mut out = Vec::with_capacity(indices.len());
    let mut kept = Vec::with_capacity(window.points.len() - indices.len());
    for (p, r) in std::mem::take(&mut window.points).into_iter().zip(remove) {
        if r {
            out.push(p);
        } else {
            kept.push(p);
        }
    }
    window.points = kept;
    out
}

/// What marginalizing a keyframe produced.
#[derive(Debug, Clone, Default)]
pub struct MarginalizedKeyframe {
    /// Its points that were well constrained (folded into the prior): they belong in the map.
    pub points: Vec<WindowPoint>,
    /// Points of the keyframe that were dropped (badly constrained or outliers).
    pub dropped: usize,
}

/// Marginalize keyframe `id`: its points first (well-constrained ones into the prior, the others
/// dropped), then residuals of other points observed in it are dropped, its own priors are
/// folded in, and the frame is eliminated from the prior.
pub fn marginalize_keyframe(window: &mut Window, id: usize, options: &WindowOptions, min_idepth_hessian: f64) -> MarginalizedKeyframe {
    let Some(fi) = window.index_of(id) else { return MarginalizedKeyframe::default() };
    // Fading memory (`Settings::marginalization_forgetting`): the information gathered so far
    // counts less than what this keyframe brings.
    if options.marginalization_forgetting != 1.0 {
        window.prior.h *= options.marginalization_forgetting;
        window.prior.b *= options.marginalization_forgetting;
    }
    let mut keep_marg = Vec::new();
    let mut drop = Vec::new();
    for (i, p) in window.points.iter().enumerate() {
        if p.host == id {
            if p.idepth_hessian >= min_idepth_hessian && p.inliers() > 0 {
                keep_marg.push(i);
            } else {
                drop.push(i);
            }
        }
    }
    // Marginalize the good points (their residuals include those into other frames).
    let points = marginalize_points(window, &keep_marg, options);
    // Drop the rest (indices shift after the removal above; recompute).
    let drop_idx: Vec<usize> = window.points.iter().enumerate().filter(|(_, p)| p.host == id).map(|(i, _)| i).collect();
    let dropped = remove_points(window, &drop_idx).len();
    debug_assert_eq!(dropped, drop.len());
    for p in &mut window.points {
        p.residuals.retain(|r| r.target != id);
    }
    // The frame's affine priors become part of the marginalization prior. Its anchor does not:
    // the anchor only fixes the gauge while the frame is in the window (the solver projects the
    // gauge out afterwards). Folded in, its weight would condition the prior on this frame's
    // pose instead of marginalizing it, with entries ~1e8 beside ~1 costing eight digits before
    // `sanitize` projected the gauge out again.
    let mut own = FrameSystem::new(window.keyframes.len(), window.optimize_intrinsics);
    add_frame_priors(window, &mut own, options, Some(fi), false);
    let mut prior = std::mem::take(&mut window.prior);
    prior.absorb(window, &own);
    prior.marginalize_frame(id, &options.scales);
    window.keyframes.remove(fi);
    prior.sanitize(window, &options.scales);
    if crate::diagnostics::enabled() {
        eprintln!("  marg frame {id}: prior {:?}", prior.diagnostics(&options.scales));
    }
    window.prior = prior;
    MarginalizedKeyframe { points, dropped }
}

/// Points with no inlier residual left.
pub fn points_without_observations(window: &Window) -> Vec<usize> {
    window
        .points
        .iter()
        .enumerate()
        .filter(|(_, p)| !p.residuals.iter().any(|r| r.state == ResidualState::Inlier))
        .map(|(i, _)| i)
        .collect()
}
