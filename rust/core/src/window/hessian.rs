//! Linearization of the window energy and accumulation of the normal equations.
//!
//! Per residual only the small relative problem is touched: each pattern pixel's Jacobian with
//! respect to the pair's relative pose, the two frames' affine parameters and the intrinsics
//! (14 numbers) is accumulated into that (host, target) pair's 14×14 block. Once all points are
//! done, every pair block is mapped onto the absolute frame variables with the adjoint
//! (`δξ_th = δξ_t − Ad(T_th) δξ_h`), which is where the per-pair sums pay off: the adjoint work
//! is per pair, not per residual.
//!
//! Accumulation runs over fixed chunks of points in parallel and reduces them in chunk order, so
//! results are bit-identical for any number of threads.

use nalgebra::{DMatrix, DVector, SMatrix, SVector};
use rayon::prelude::*;

use super::{robust_cost, Matrix8, PairState, PairTable, ResidualState, Vector8, Window, WindowOptions, WindowPoint, FRAME_DIM, INTRINSICS_DIM, PAIR_DIM};
use crate::residual::{center_jacobian, patch_moments, CenterJacobian, PatchMoments, RobustCost};

pub type PairMatrix = SMatrix<f64, PAIR_DIM, PAIR_DIM>;
pub type PairVector = SVector<f64, PAIR_DIM>;
pub type Vector4 = SVector<f64, INTRINSICS_DIM>;

/// Distance to the image border that window residuals keep.
pub const WINDOW_MARGIN: f64 = 2.0;

/// A symmetric matrix over the frame variables (8 per keyframe, optionally 4 intrinsics),
/// stored as 8×8 blocks that exist only where frames are connected, with its right-hand side.
#[derive(Debug, Clone)]
pub struct FrameSystem {
    pub frames: usize,
    pub intrinsics: bool,
    /// Upper-triangular blocks `(i, j)`, `i ≤ j`, at `i * frames + j`.
    blocks: Vec<Option<Box<Matrix8>>>,
    /// Frame-intrinsics coupling blocks.
    frame_intrinsics: Vec<SMatrix<f64, FRAME_DIM, INTRINSICS_DIM>>,
    intrinsics_block: SMatrix<f64, INTRINSICS_DIM, INTRINSICS_DIM>,
    pub g: Vec<Vector8>,
    pub g_intrinsics: Vector4,
}

impl FrameSystem {
    pub fn new(frames: usize, intrinsics: bool) -> Self {
        FrameSystem {
            frames,
            intrinsics,
            blocks: vec![None; frames * frames],
            frame_intrinsics: vec![SMatrix::zeros(); if intrinsics { frames } else { 0 }],
            intrinsics_block: SMatrix::zeros(),
            g: vec![Vector8::zeros(); frames],
            g_intrinsics: Vector4::zeros(),
        }
    }

    pub fn dim(&self) -> usize {
        self.frames * FRAME_DIM + if self.intrinsics { INTRINSICS_DIM } else { 0 }
    }

    /// Add `m` to block (i, j) (and so `mᵀ` to block (j, i)).
    pub fn add_block(&mut self, i: usize, j: usize, m: &Matrix8) {
        let (a, b, t) = if i <= j { (i, j, false) } else { (j, i, true) };
        let slot = self.blocks[a * self.frames + b].get_or_insert_with(|| Box::new(Matrix8::zeros()));
        if t {
            **slot += m.transpose();
        } else {
            **slot += m;
        }
    }

    /// Add the outer product `a bᵀ` to block (i, j) (and its transpose to (j, i)), in place.
    #[inline]
    pub fn add_outer(&mut self, i: usize, j: usize, a: &Vector8, b: &Vector8) {
        let (r, c, t) = if i <= j { (i, j, false) } else { (j, i, true) };
        let m = self.blocks[r * self.frames + c].get_or_insert_with(|| Box::new(Matrix8::zeros()));
        let (a, b) = if t { (b, a) } else { (a, b) };
        // Column by column over plain arrays (the matrix is column-major), which vectorizes;
        // nalgebra's indexed form did not.
        let (a, b): ([f64; FRAME_DIM], [f64; FRAME_DIM]) = ((*a).into(), (*b).into());
        let cells: &mut [f64; FRAME_DIM * FRAME_DIM] = m.as_mut_slice().try_into().expect("an 8x8 block");
        for col in 0..FRAME_DIM {
            for row in 0..FRAME_DIM {
                cells[col * FRAME_DIM + row] += a[row] * b[col];
            }
        }
    }

    pub fn block(&self, i: usize, j: usize) -> Matrix8 {
        let (a, b, t) = if i <= j { (i, j, false) } else { (j, i, true) };
        match &self.blocks[a * self.frames + b] {
            Some(m) if t => m.transpose(),
            Some(m) => **m,
            None => Matrix8::zeros(),
        }
    }

    pub fn has_block(&self, i: usize, j: usize) -> bool {
        let (a, b) = if i <= j { (i, j) } else { (j, i) };
        self.blocks[a * self.frames + b].is_some()
    }

    pub fn add_frame_intrinsics(&mut self, i: usize, m: &SMatrix<f64, FRAME_DIM, INTRINSICS_DIM>) {
        if self.intrinsics {
            self.frame_intrinsics[i] += m;
        }
    }

    pub fn add_intrinsics(&mut self, m: &SMatrix<f64, INTRINSICS_DIM, INTRINSICS_DIM>) {
        if self.intrinsics {
            self.intrinsics_block += m;
        }
    }

    /// Add another system of the same shape.
    pub fn merge(&mut self, other: &FrameSystem) {
        for (mine, theirs) in self.blocks.iter_mut().zip(&other.blocks) {
            if let Some(t) = theirs {
                match mine {
                    Some(m) => **m += **t,
                    None => *mine = Some(t.clone()),
                }
            }
        }
        for (a, b) in self.frame_intrinsics.iter_mut().zip(&other.frame_intrinsics) {
            *a += b;
        }
        self.intrinsics_block += other.intrinsics_block;
        for (a, b) in self.g.iter_mut().zip(&other.g) {
            *a += b;
        }
        self.g_intrinsics += other.g_intrinsics;
    }

    /// The full symmetric matrix and right-hand side.
    pub fn to_dense(&self) -> (DMatrix<f64>, DVector<f64>) {
        let n = self.dim();
        let mut h = DMatrix::zeros(n, n);
        for i in 0..self.frames {
            for j in i..self.frames {
                if let Some(m) = &self.blocks[i * self.frames + j] {
                    h.view_mut((i * FRAME_DIM, j * FRAME_DIM), (FRAME_DIM, FRAME_DIM)).copy_from(&**m);
                    if i != j {
                        h.view_mut((j * FRAME_DIM, i * FRAME_DIM), (FRAME_DIM, FRAME_DIM)).copy_from(&m.transpose());
                    }
                }
            }
        }
        let c0 = self.frames * FRAME_DIM;
        if self.intrinsics {
            for i in 0..self.frames {
                let m = &self.frame_intrinsics[i];
                h.view_mut((i * FRAME_DIM, c0), (FRAME_DIM, INTRINSICS_DIM)).copy_from(m);
                h.view_mut((c0, i * FRAME_DIM), (INTRINSICS_DIM, FRAME_DIM)).copy_from(&m.transpose());
            }
            h.view_mut((c0, c0), (INTRINSICS_DIM, INTRINSICS_DIM)).copy_from(&self.intrinsics_block);
        }
        let mut g = DVector::zeros(n);
        for i in 0..self.frames {
            g.rows_mut(i * FRAME_DIM, FRAME_DIM).copy_from(&self.g[i]);
        }
        if self.intrinsics {
            g.rows_mut(c0, INTRINSICS_DIM).copy_from(&self.g_intrinsics);
        }
        (h, g)
    }

    /// Multiply the whole system (every block and the gradient) by `k`.
    pub fn scale(&mut self, k: f64) {
        for m in self.blocks.iter_mut().flatten() {
            **m *= k;
        }
        for m in &mut self.frame_intrinsics {
            *m *= k;
        }
        self.intrinsics_block *= k;
        for g in &mut self.g {
            *g *= k;
        }
        self.g_intrinsics *= k;
    }

    /// Add a dense symmetric matrix and vector of this system's dimension (e.g. a prior).
    pub fn add_dense(&mut self, h: &DMatrix<f64>, g: &DVector<f64>) {
        let k = self.frames;
        for i in 0..k {
            for j in i..k {
                let m: Matrix8 = h.fixed_view::<FRAME_DIM, FRAME_DIM>(i * FRAME_DIM, j * FRAME_DIM).into_owned();
                if m.iter().any(|v| *v != 0.0) {
                    self.add_block(i, j, &m);
                }
            }
            self.g[i] += g.fixed_rows::<FRAME_DIM>(i * FRAME_DIM);
        }
        if self.intrinsics {
            let c0 = k * FRAME_DIM;
            for i in 0..k {
                self.frame_intrinsics[i] += h.fixed_view::<FRAME_DIM, INTRINSICS_DIM>(i * FRAME_DIM, c0);
            }
            self.intrinsics_block += h.fixed_view::<INTRINSICS_DIM, INTRINSICS_DIM>(c0, c0);
            self.g_intrinsics += g.fixed_rows::<INTRINSICS_DIM>(c0);
        }
    }
}

/// One point's share of the linearization: its inverse-depth Hessian and gradient, and its
/// coupling with the frame variables (`H_fp`, sparse over the frames that observe it; the
/// blocks are in [`Linearization::couplings`]).
#[derive(Debug, Clone, Default)]
pub struct PointLinearization {
    pub hpp: f64,
    pub gp: f64,
    /// Where this point's `(window index, 8-vector)` coupling blocks start in
    /// [`Linearization::couplings`], and how many there are (the host and each target with an
    /// inlier residual).
    pub coupling_start: usize,
    pub coupling_len: usize,
    pub coupling_intrinsics: Vector4,
    /// Residual pixels that contributed.
    pub pixels: usize,
}

/// The linearized window: the photometric frame system (before eliminating points), every
/// point's share, and the energy at the linearization point.
#[derive(Debug, Clone)]
pub struct Linearization {
    pub frames: FrameSystem,
    pub points: Vec<PointLinearization>,
    /// Every point's coupling blocks, point after point (one allocation, not one per point).
    pub couplings: Vec<(usize, Vector8)>,
    /// Photometric energy at this state (see [`photometric_energy`]), inverse-depth priors
    /// included: what the optimizer compares to accept or reject a step.
    pub energy: f64,
    pub pixels: usize,
    /// The energy of every residual of every point, in order (outliers too), `None` where it
    /// did not project into its target: what the outlier decisions look at.
    pub residual_energies: Vec<Option<f64>>,
}

impl Linearization {
    /// A point's coupling blocks `(window index, H_fp block)`.
    #[inline]
    pub fn coupling(&self, p: &PointLinearization) -> &[(usize, Vector8)] {
        &self.couplings[p.coupling_start..p.coupling_start + p.coupling_len]
    }
}

/// Per-chunk accumulator: pair blocks and point shares.
#[derive(Clone)]
struct ChunkAccumulator {
    pairs: Vec<Option<Box<(PairMatrix, PairVector)>>>,
    points: Vec<PointLinearization>,
    couplings: Vec<(usize, Vector8)>,
    residual_energies: Vec<Option<f64>>,
    energy: f64,
    pixels: usize,
}

/// Map a pair's z-space (relative pose, host affine, target affine, intrinsics) vector onto the
/// host and target frame variables: `(host 8-vector, target 8-vector, intrinsics)`.
#[inline]
pub(crate) fn split_pair_vector(v: &PairVector, adjoint: &nalgebra::Matrix6<f64>) -> (Vector8, Vector8, Vector4) {
    let pose: SVector<f64, 6> = v.fixed_rows::<6>(0).into_owned();
    let host_pose = -(adjoint.transpose() * pose);
    let mut host = Vector8::zeros();
    host.fixed_rows_mut::<6>(0).copy_from(&host_pose);
    host[6] = v[6];
    host[7] = v[7];
    let mut target = Vector8::zeros();
    target.fixed_rows_mut::<6>(0).copy_from(&pose);
    target[6] = v[8];
    target[7] = v[9];
    (host, target, v.fixed_rows::<4>(10).into_owned())
}

/// The 14×8 maps from a frame's variables to a pair's z-space, for the host and the target.
pub(crate) fn pair_maps(adjoint: &nalgebra::Matrix6<f64>) -> (SMatrix<f64, PAIR_DIM, FRAME_DIM>, SMatrix<f64, PAIR_DIM, FRAME_DIM>) {
    let mut ph = SMatrix::<f64, PAIR_DIM, FRAME_DIM>::zeros();
    ph.fixed_view_mut::<6, 6>(0, 0).copy_from(&(-adjoint));
    ph[(6, 6)] = 1.0;
    ph[(7, 7)] = 1.0;
    let mut pt = SMatrix::<f64, PAIR_DIM, FRAME_DIM>::zeros();
    pt.fixed_view_mut::<6, 6>(0, 0).copy_from(&nalgebra::Matrix6::identity());
    pt[(8, 6)] = 1.0;
    pt[(9, 7)] = 1.0;
    (ph, pt)
}

/// Number of points per accumulation chunk: fixed by the problem size alone (never by the
/// thread count), so the reduction order is reproducible; capped at 32 chunks.
pub(crate) fn chunk_size(points: usize) -> usize {
    points.div_ceil(32).max(256)
}

/// Energy a residual costs when it no longer projects into its target: the target's outlier
/// threshold, so that a step cannot lower the energy by pushing points out of view.
#[inline]
fn out_of_view_energy(window: &Window, target: usize, cost: &RobustCost) -> f64 {
    let th = window.keyframes[target].energy_threshold;
    if th.is_finite() {
        th
    } else {
        cost.evaluate(cost.huber * 3.0, 1.0).0 * 8.0
    }
}

/// Add one residual's Gauss-Newton products, from its pattern moments and the shared geometric
/// Jacobian, to its pair's z-space block `(H, g)`, to the point's coupling `b` (z-space,
/// `Σ w J_z J_ρ`) and to its depth terms.
#[inline]
pub(crate) fn add_residual(block: &mut (PairMatrix, PairVector), coupling: &mut PairVector, hpp: &mut f64, gp: &mut f64, m: &PatchMoments, jc: &CenterJacobian, intrinsics: bool) {
    if intrinsics {
        add_residual_with::<10>(block, coupling, hpp, gp, m, jc);
    } else {
        add_residual_with::<6>(block, coupling, hpp, gp, m, jc);
    }
}

/// [`add_residual`] with `N` geometric columns (6 pose, then 4 intrinsics when `N = 10`): a
/// constant count, so the loops unroll and every matrix index is a constant.
#[inline(always)]
fn add_residual_with<const N: usize>(block: &mut (PairMatrix, PairVector), coupling: &mut PairVector, hpp: &mut f64, gp: &mut f64, m: &PatchMoments, jc: &CenterJacobian) {
    // Geometric columns of the z-space: the relative pose (0..6) and the intrinsics (10..14),
    // each a 2-vector d(u', v')/dθ.
    let zi = |a: usize| if a < 6 { a } else { a + 4 };
    let cols: [[f64; 2]; N] = std::array::from_fn(|a| if a < 6 { [jc.pose[0][a], jc.pose[1][a]] } else { [jc.intrinsics[0][a - 6], jc.intrinsics[1][a - 6]] });
    let (h, g) = (&mut block.0, &mut block.1);
    let mm = |d: &[f64; 2]| [m.gg[0] * d[0] + m.gg[1] * d[1], m.gg[1] * d[0] + m.gg[2] * d[1]];
    let dot = |a: &[f64; 2], b: &[f64; 2]| a[0] * b[0] + a[1] * b[1];
    // Σ w ∂r/∂a ∂r/∂(geo) per affine column: ∂r/∂(a_h, b_h, a_t, b_t) = (sh, scale, −sh, −1).
    let s = m.scale;
    let aff = [m.g_sh, [s * m.g[0], s * m.g[1]], [-m.g_sh[0], -m.g_sh[1]], [-m.g[0], -m.g[1]]];
    let m_rho = mm(&jc.idepth);
    for a in 0..N {
        let md = mm(&cols[a]);
        for b in a..N {
            h[(zi(a), zi(b))] += dot(&cols[b], &md);
        }
        for (k, c) in aff.iter().enumerate() {
            let (r, col) = if a < 6 { (a, 6 + k) } else { (6 + k, zi(a)) };
            h[(r, col)] += dot(&cols[a], c);
        }
        g[zi(a)] += dot(&cols[a], &m.gr);
        coupling[zi(a)] += dot(&cols[a], &m_rho);
    }
    let haa = [[m.sh_sh, s * m.sh, -m.sh_sh, -m.sh], [0.0, s * s * m.w, -s * m.sh, -s * m.w], [0.0, 0.0, m.sh_sh, m.sh], [0.0, 0.0, 0.0, m.w]];
    for a in 0..4 {
        for b in a..4 {
            h[(6 + a, 6 + b)] += haa[a][b];
        }
        coupling[6 + a] += dot(&aff[a], &jc.idepth);
    }
    let ga = [m.sh_r, s * m.r, -m.sh_r, -m.r];
    for a in 0..4 {
        g[6 + a] += ga[a];
    }
    *hpp += dot(&jc.idepth, &m_rho);
    *gp += dot(&jc.idepth, &m.gr);
}

/// Prefetch the target pixels a point's residuals will read (see [`crate::image::ImageLevel::prefetch`]).
#[inline]
fn prefetch_residuals(window: &Window, pairs: &PairTable, lookup: &impl Fn(usize) -> Option<usize>, p: &WindowPoint) {
    let k = window.keyframes.len();
    let Some(hi) = lookup(p.host) else { return };
    for res in &p.residuals {
        if let Some(ti) = lookup(res.target).filter(|&ti| ti != hi) {
            if let Some((u, v)) = pairs[hi * k + ti].projection.project_center(&p.patch, p.idepth) {
                window.keyframes[ti].pyramid.level(0).prefetch(u, v, 2);
            }
        }
    }
}

/// Linearize every inlier residual of the window at its current state, with First-Estimate
/// Jacobians.
pub fn linearize(window: &Window, options: &WindowOptions) -> Linearization {
    linearize_points_with(window, &window.points, options, false)
}

/// [`linearize`], with every residual first classified by its energy at the current state
/// ([`Window::within_outlier_threshold`]) instead of by its stored state: the inliers by that
/// rule are linearized, and residuals that do not project count as out of bounds (no energy).
/// [`Linearization::residual_energies`] then gives, through
/// [`Window::apply_residual_energies`], exactly the states this linearization used.
pub fn linearize_classifying(window: &Window, options: &WindowOptions) -> Linearization {
    linearize_points_with(window, &window.points, options, true)
}

/// Linearize the inlier residuals of `points` (hosted in the window's keyframes), and evaluate
/// the energy of all their residuals.
///
/// Per residual, the pattern's pixels are projected with the current estimate and their
/// moments summed ([`patch_moments`]); the geometric Jacobian is the pattern centre's at the
/// First-Estimate point ([`center_jacobian`]), as in DSO, which makes the products per residual
/// instead of per pixel.
pub fn linearize_points(window: &Window, points: &[WindowPoint], options: &WindowOptions) -> Linearization {
    linearize_points_with(window, points, options, false)
}

fn linearize_points_with(window: &Window, points: &[WindowPoint], options: &WindowOptions, classify: bool) -> Linearization {
    let k = window.keyframes.len();
    let pairs = window.pair_geometry(WINDOW_MARGIN);
    let cost = robust_cost(options);
    let intrinsics = window.optimize_intrinsics;
    let lookup = window.index_by_id();
    let lookup = |id: usize| lookup.get(id).copied().flatten();
    let chunk = chunk_size(points.len());
    // Residuals plus one host share per point (capacities by what is there, not by K: the
    // global refinement has hundreds of keyframes and a handful of residuals per point).
    let slots = |points: &[WindowPoint]| points.iter().map(|p| p.residuals.len() + 1).sum::<usize>();
    let accumulate = |points: &[WindowPoint]| -> ChunkAccumulator {
        let n = slots(points);
        let mut acc = ChunkAccumulator {
            pairs: vec![None; pairs.len()],
            points: Vec::with_capacity(points.len()),
            couplings: Vec::with_capacity(n),
            residual_energies: Vec::with_capacity(n),
            energy: 0.0,
            pixels: 0,
        };
        for (n, p) in points.iter().enumerate() {
            // The next point's pattern neighbourhoods in its targets are fetched while this one
            // is evaluated: the first lookup of a residual otherwise waits on memory.
            if let Some(next) = points.get(n + 2) {
                prefetch_residuals(window, &pairs, &lookup, next);
            }
            let mut lin = PointLinearization { coupling_start: acc.couplings.len(), ..PointLinearization::default() };
            let Some(hi) = lookup(p.host) else {
                acc.residual_energies.extend(p.residuals.iter().map(|_| None));
                acc.points.push(lin);
                continue;
            };
            let mut host_coupling = Vector8::zeros();
            for res in &p.residuals {
                let Some(ti) = lookup(res.target).filter(|&ti| ti != hi) else {
                    acc.residual_energies.push(None);
                    continue;
                };
                let pair: &PairState = &pairs[hi * k + ti];
                let target = window.keyframes[ti].pyramid.level(0);
                if !classify && res.state != ResidualState::Inlier {
                    acc.residual_energies.push(patch_moments::<false>(&pair.projection, target, &p.patch, p.idepth, &cost).ok().map(|m| m.energy));
                    continue;
                }
                let Ok(m) = patch_moments::<true>(&pair.projection, target, &p.patch, p.idepth, &cost) else {
                    acc.residual_energies.push(None);
                    if !classify {
                        acc.energy += out_of_view_energy(window, ti, &cost);
                    }
                    continue;
                };
                acc.residual_energies.push(Some(m.energy));
                if classify && !window.within_outlier_threshold(hi, ti, m.energy) {
                    continue;
                }
                acc.energy += m.energy;
                acc.pixels += p.patch.len;
                lin.pixels += p.patch.len;
                let jc = center_jacobian(&pair.projection.fej, p.patch.u, p.patch.v, p.idepth, intrinsics);
                let block = acc.pairs[pairs.slot(hi * k + ti).expect("pairs of residuals are computed")].get_or_insert_with(|| Box::new((PairMatrix::zeros(), PairVector::zeros())));
                let mut b = PairVector::zeros();
                add_residual(block, &mut b, &mut lin.hpp, &mut lin.gp, &m, &jc, intrinsics);
                let (hc, tc, cc) = split_pair_vector(&b, &pair.host_adjoint);
                host_coupling += hc;
                acc.couplings.push((ti, tc));
                lin.coupling_intrinsics += cc;
            }
            if acc.couplings.len() > lin.coupling_start {
                acc.couplings.push((hi, host_coupling));
            }
            lin.coupling_len = acc.couplings.len() - lin.coupling_start;
            if let Some((target, weight)) = p.idepth_prior {
                lin.hpp += weight;
                lin.gp += weight * (p.idepth - target);
                acc.energy += p.prior_energy();
            }
            acc.points.push(lin);
        }
        acc
    };
    let parts: Vec<ChunkAccumulator> = if options.parallel && points.len() > chunk {
        points.par_chunks(chunk).map(accumulate).collect()
    } else {
        points.chunks(chunk).map(accumulate).collect()
    };
    // Ordered reduction of the pair blocks; point shares are concatenated in order.
    let mut pair_sum: Vec<Option<Box<(PairMatrix, PairVector)>>> = vec![None; pairs.len()];
    let mut point_lin: Vec<PointLinearization> = Vec::with_capacity(points.len());
    let n = slots(points);
    let mut couplings = Vec::with_capacity(n);
    let mut residual_energies = Vec::with_capacity(n);
    let (mut energy, mut pixels) = (0.0, 0);
    for part in parts {
        for (sum, p) in pair_sum.iter_mut().zip(part.pairs) {
            if let Some(p) = p {
                match sum {
                    Some(s) => {
                        s.0 += p.0;
                        s.1 += p.1;
                    }
                    None => *sum = Some(p),
                }
            }
        }
        let offset = couplings.len();
        point_lin.extend(part.points.into_iter().map(|mut p| {
            p.coupling_start += offset;
            p
        }));
        couplings.extend(part.couplings);
        residual_energies.extend(part.residual_energies);
        energy += part.energy;
        pixels += part.pixels;
    }
    let mut frames = FrameSystem::new(k, window.optimize_intrinsics);
    for h in 0..k {
        for t in 0..k {
            let Some(block) = pairs.slot(h * k + t).and_then(|s| pair_sum[s].as_ref()) else { continue };
            let (mut hz, gz) = (block.0, block.1);
            for a in 0..PAIR_DIM {
                for c in 0..a {
                    hz[(a, c)] = hz[(c, a)];
                }
            }
            stitch_pair(&mut frames, h, t, &hz, &gz, &pairs[h * k + t].host_adjoint);
        }
    }
    Linearization { frames, points: point_lin, couplings, energy, pixels, residual_energies }
}

/// Add one pair's z-space normal equations onto the frame system.
pub(crate) fn stitch_pair(frames: &mut FrameSystem, h: usize, t: usize, hz: &PairMatrix, gz: &PairVector, adjoint: &nalgebra::Matrix6<f64>) {
    let (ph, pt) = pair_maps(adjoint);
    let hph = hz * ph;
    let hpt = hz * pt;
    frames.add_block(h, h, &(ph.transpose() * hph));
    frames.add_block(t, t, &(pt.transpose() * hpt));
    frames.add_block(h, t, &(ph.transpose() * hpt));
    frames.g[h] += ph.transpose() * gz;
    frames.g[t] += pt.transpose() * gz;
    if frames.intrinsics {
        let hzc: SMatrix<f64, PAIR_DIM, INTRINSICS_DIM> = hz.fixed_view::<PAIR_DIM, INTRINSICS_DIM>(0, 10).into_owned();
        frames.add_frame_intrinsics(h, &(ph.transpose() * hzc));
        frames.add_frame_intrinsics(t, &(pt.transpose() * hzc));
        frames.add_intrinsics(&hz.fixed_view::<INTRINSICS_DIM, INTRINSICS_DIM>(10, 10).into_owned());
        frames.g_intrinsics += gz.fixed_rows::<INTRINSICS_DIM>(10);
    }
}

/// Energy of the window at its current state over the inlier residuals. A residual that no
/// longer projects into its target costs its target's outlier threshold, so that a step cannot
/// lower the energy by pushing points out of view.
pub fn photometric_energy(window: &Window, options: &WindowOptions) -> f64 {
    photometric_energy_of(window, &window.points, options)
}

/// [`photometric_energy`] of some points.
pub fn photometric_energy_of(window: &Window, points: &[WindowPoint], options: &WindowOptions) -> f64 {
    let k = window.keyframes.len();
    let pairs = window.pair_geometry(WINDOW_MARGIN);
    let cost = robust_cost(options);
    let lookup = window.index_by_id();
    let lookup = |id: usize| lookup.get(id).copied().flatten();
    let chunk = chunk_size(points.len());
    let energy_of = |points: &[WindowPoint]| -> f64 {
        let mut e = 0.0;
        for (n, p) in points.iter().enumerate() {
            if let Some(next) = points.get(n + 2) {
                prefetch_residuals(window, &pairs, &lookup, next);
            }
            let Some(hi) = lookup(p.host) else { continue };
            e += p.prior_energy();
            for res in p.residuals.iter().filter(|r| r.state == ResidualState::Inlier) {
                let Some(ti) = lookup(res.target).filter(|&ti| ti != hi) else { continue };
                let target = window.keyframes[ti].pyramid.level(0);
                match patch_moments::<false>(&pairs[hi * k + ti].projection, target, &p.patch, p.idepth, &cost) {
                    Ok(m) => e += m.energy,
                    Err(_) => e += out_of_view_energy(window, ti, &cost),
                }
            }
        }
        e
    };
    let parts: Vec<f64> = if options.parallel && points.len() > chunk {
        points.par_chunks(chunk).map(energy_of).collect()
    } else {
        points.chunks(chunk).map(energy_of).collect()
    };
    parts.iter().sum()
}

/// The energy of every residual of every window point at the current state, in order (outliers
/// too), `None` where it does not project: [`Linearization::residual_energies`] without the
/// linearization.
pub fn residual_energies(window: &Window, options: &WindowOptions) -> Vec<Option<f64>> {
    residual_energies_to(window, options, None)
}

/// [`residual_energies`] of only the residuals that target keyframe id `target` (every
/// residual when `target` is `None`); the other residuals' entries are `None`.
pub fn residual_energies_to(window: &Window, options: &WindowOptions, target: Option<usize>) -> Vec<Option<f64>> {
    let k = window.keyframes.len();
    let pairs = window.pair_geometry(WINDOW_MARGIN);
    let cost = robust_cost(options);
    let lookup = window.index_by_id();
    let lookup = |id: usize| lookup.get(id).copied().flatten();
    let chunk = chunk_size(window.points.len());
    let energies_of = |points: &[WindowPoint]| -> Vec<Option<f64>> {
        let mut out = Vec::with_capacity(points.iter().map(|p| p.residuals.len()).sum());
        for (n, p) in points.iter().enumerate() {
            if let Some(next) = points.get(n + 2) {
                prefetch_residuals(window, &pairs, &lookup, next);
            }
            let hi = lookup(p.host);
            for res in &p.residuals {
                let e = match (hi, lookup(res.target)) {
                    (Some(hi), Some(ti)) if hi != ti && target.is_none_or(|t| t == res.target) => {
                        let target = window.keyframes[ti].pyramid.level(0);
                        patch_moments::<false>(&pairs[hi * k + ti].projection, target, &p.patch, p.idepth, &cost).ok().map(|m| m.energy)
                    }
                    _ => None,
                };
                out.push(e);
            }
        }
        out
    };
    let parts: Vec<Vec<Option<f64>>> = if options.parallel && window.points.len() > chunk {
        window.points.par_chunks(chunk).map(energies_of).collect()
    } else {
        window.points.chunks(chunk).map(energies_of).collect()
    };
    parts.concat()
}
