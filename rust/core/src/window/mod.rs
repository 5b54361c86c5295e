//! The sliding window of keyframes and the photometric bundle adjustment over it (DSO paper,
//! section 2.3 "Windowed Optimization").
//!
//! Variables: per keyframe a pose `T_kw` (world → camera; increments on the left) and affine
//! brightness (a, b); per active point one inverse depth in its host keyframe; optionally the
//! four pinhole intrinsics. The energy is the sum of the robust photometric residuals of every
//! point in every other keyframe it is observed in (8-pixel pattern), plus priors: weak ones on
//! the affine parameters, a strong one anchoring the first keyframe, and the marginalization
//! prior that summarizes everything that left the window.
//!
//! - [`hessian`]: linearization and accumulation of the normal equations;
//! - [`schur`]: elimination of the inverse depths and their back-substitution;
//! - [`solve`]: dense and sparse solves of the reduced camera system, gauge handling;
//! - [`marginalize`]: folding points and keyframes into the marginalization prior;
//! - [`optimize`]: the Levenberg-Marquardt loop.

pub mod hessian;
pub mod marginalize;
pub mod optimize;
pub mod schur;
pub mod solve;

use std::sync::Arc;

use nalgebra::SMatrix;

use crate::camera::PinholeCamera;
use crate::geometry::Se3;
use crate::image::Pyramid;
use crate::photometric::vignetting::BrightnessPair;
use crate::residual::{AffineBrightness, BrightnessTransfer, HostPatch, PairGeometry, PairProjection, RobustCost};

pub use marginalize::MarginalizationPrior;
pub use optimize::{optimize, OptimizationReport, WindowOptions};

/// Parameters per keyframe: SE(3) (6) and affine brightness (2).
pub const FRAME_DIM: usize = 8;
/// The least inverse depth a window step leaves a point (it stays positive; see `apply_step`).
pub const MIN_IDEPTH: f64 = 1e-6;
/// Pinhole intrinsics (fx, fy, cx, cy).
pub const INTRINSICS_DIM: usize = 4;
/// Parameters of one host-target pair of the residual Jacobian: relative pose (6), host affine
/// (2), target affine (2), intrinsics (4).
pub const PAIR_DIM: usize = 14;

pub type Vector8 = SMatrix<f64, 8, 1>;
pub type Matrix8 = SMatrix<f64, 8, 8>;

/// A keyframe in the window.
#[derive(Debug, Clone)]
pub struct Keyframe {
    /// Unique id (keyframes are numbered in creation order).
    pub id: usize,
    /// Index of the input frame it was made from.
    pub frame_index: usize,
    pub timestamp: f64,
    pub pyramid: Arc<Pyramid>,
    /// Exposure time (1.0 when unknown).
    pub exposure: f64,
    /// Current estimate of `T_kw`.
    pub pose: Se3,
    pub affine: AffineBrightness,
    /// First-Estimate linearization point: Jacobians of this frame's variables are evaluated
    /// here for its whole life in the window.
    pub pose_fej: Se3,
    pub affine_fej: AffineBrightness,
    /// Energy above which a residual observed in this keyframe is an outlier.
    pub energy_threshold: f64,
    /// The first keyframe of a map segment: its pose gets a strong prior (fixing the world
    /// frame).
    pub anchored: bool,
}

impl Keyframe {
    pub fn new(id: usize, frame_index: usize, timestamp: f64, pyramid: Arc<Pyramid>, exposure: f64, pose: Se3, affine: AffineBrightness) -> Self {
        Keyframe {
            id,
            frame_index,
            timestamp,
            pyramid,
            exposure,
            pose,
            affine,
            pose_fej: pose,
            affine_fej: affine,
            energy_threshold: f64::INFINITY,
            anchored: false,
        }
    }

    /// The state increment from the linearization point, `(log(T T₀⁻¹), a − a₀, b − b₀)`.
    pub fn delta(&self) -> Vector8 {
        let xi = (self.pose * self.pose_fej.inverse()).log();
        let mut d = Vector8::zeros();
        d.fixed_rows_mut::<6>(0).copy_from(&xi);
        d[6] = self.affine.a - self.affine_fej.a;
        d[7] = self.affine.b - self.affine_fej.b;
        d
    }
}

/// State of one point-in-target residual.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResidualState {
    /// Used in the optimization.
    Inlier,
    /// Energy above the target's threshold: ignored until re-checked.
    Outlier,
    /// Projects outside the target image (or behind it).
    OutOfBounds,
}

/// One point observed in one target keyframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointResidual {
    /// Target keyframe id.
    pub target: usize,
    pub state: ResidualState,
    /// Energy at the last evaluation.
    pub energy: f64,
}

/// An active point: an inverse depth in its host keyframe, observed in other keyframes.
#[derive(Debug, Clone)]
pub struct WindowPoint {
    /// Host keyframe id.
    pub host: usize,
    /// Pattern intensities and gradient weights in the host image (level 0).
    pub patch: HostPatch,
    pub idepth: f64,
    /// Inverse-depth Hessian (information) at the last linearization.
    pub idepth_hessian: f64,
    pub residuals: Vec<PointResidual>,
    /// Optional prior `(target, weight)` on the inverse depth (the initializer's depths are
    /// held this way while the first keyframes arrive).
    pub idepth_prior: Option<(f64, f64)>,
}

impl WindowPoint {
    pub fn new(host: usize, patch: HostPatch, idepth: f64) -> Self {
        WindowPoint { host, patch, idepth, idepth_hessian: 0.0, residuals: Vec::new(), idepth_prior: None }
    }

    /// Energy of the inverse-depth prior.
    pub fn prior_energy(&self) -> f64 {
        self.idepth_prior.map_or(0.0, |(t, w)| w * (self.idepth - t).powi(2))
    }

    /// Number of residuals currently used by the optimizer.
    pub fn inliers(&self) -> usize {
        self.residuals.iter().filter(|r| r.state == ResidualState::Inlier).count()
    }
}

/// The sliding window: keyframes (oldest first), active points and the marginalization prior.
#[derive(Debug, Clone)]
pub struct Window {
    pub camera: PinholeCamera,
    pub keyframes: Vec<Keyframe>,
    pub points: Vec<WindowPoint>,
    pub prior: MarginalizationPrior,
    /// Optimize the intrinsics too (off by default: calibrated cameras).
    pub optimize_intrinsics: bool,
    /// Linearization point of the intrinsics (when optimized).
    pub camera_fej: PinholeCamera,
}

impl Window {
    pub fn new(camera: PinholeCamera) -> Self {
        Window {
            camera,
            keyframes: Vec::new(),
            points: Vec::new(),
            prior: MarginalizationPrior::default(),
            optimize_intrinsics: false,
            camera_fej: camera,
        }
    }

    /// Window index of a keyframe id.
    pub fn index_of(&self, id: usize) -> Option<usize> {
        self.keyframes.iter().position(|k| k.id == id)
    }

    pub fn keyframe(&self, id: usize) -> Option<&Keyframe> {
        self.keyframes.iter().find(|k| k.id == id)
    }

    /// Window index by keyframe id (`None` for ids not in the window).
    pub fn index_by_id(&self) -> Vec<Option<usize>> {
        let max_id = self.keyframes.iter().map(|kf| kf.id).max().unwrap_or(0);
        let mut v = vec![None; max_id + 1];
        for (i, kf) in self.keyframes.iter().enumerate() {
            v[kf.id] = Some(i);
        }
        v
    }

    /// Whether a residual of this energy between window keyframes `host` and `target` (window
    /// indices) is an inlier: at most the larger of the two keyframes' outlier thresholds, a
    /// keyframe without a threshold yet not constraining.
    #[inline]
    pub fn within_outlier_threshold(&self, host: usize, target: usize, energy: f64) -> bool {
        let known = |t: f64| if t.is_finite() { t } else { 0.0 };
        let th = known(self.keyframes[host].energy_threshold).max(known(self.keyframes[target].energy_threshold));
        !(th > 0.0 && energy > th)
    }

    /// Give every residual its energy, in window order, and the state that follows from it:
    /// out of bounds without one, else inlier or outlier by [`Self::within_outlier_threshold`].
    pub fn apply_residual_energies(&mut self, energies: &[Option<f64>]) {
        let index_of = self.index_by_id();
        let lookup = |id: usize| index_of.get(id).copied().flatten();
        let mut e = energies.iter();
        let mut points = std::mem::take(&mut self.points);
        for p in points.iter_mut() {
            let hi = lookup(p.host);
            for r in p.residuals.iter_mut() {
                match (e.next().copied().flatten(), hi, lookup(r.target)) {
                    (Some(energy), Some(hi), Some(ti)) => {
                        r.energy = energy;
                        r.state = if self.within_outlier_threshold(hi, ti, energy) { ResidualState::Inlier } else { ResidualState::Outlier };
                    }
                    _ => r.state = ResidualState::OutOfBounds,
                }
            }
        }
        self.points = points;
    }

    /// Number of variables of the reduced (frame) system.
    pub fn frame_system_dim(&self) -> usize {
        self.keyframes.len() * FRAME_DIM + if self.optimize_intrinsics { INTRINSICS_DIM } else { 0 }
    }

    /// Residual geometry of the (host, target) pairs, by window indices `h * K + t`: the
    /// current projection with the First-Estimate geometry for the Jacobians and the brightness
    /// transfer, and the adjoint that maps host increments to relative ones. A sliding window
    /// uses nearly every pair and gets them all; a large problem (the global refinement: K²
    /// pairs, few of them observed) only those some point's residual needs.
    pub(crate) fn pair_geometry(&self, margin: f64) -> PairTable {
        let k = self.keyframes.len();
        let needed: Option<Vec<bool>> = (k > DENSE_PAIR_TABLE_MAX_FRAMES).then(|| {
            let lookup = self.index_by_id();
            let lookup = |id: usize| lookup.get(id).copied().flatten();
            let mut needed = vec![false; k * k];
            for p in &self.points {
                let Some(h) = lookup(p.host) else { continue };
                for r in &p.residuals {
                    if let Some(t) = lookup(r.target) {
                        needed[h * k + t] = true;
                    }
                }
            }
            needed
        });
        let mut index = Vec::with_capacity(k * k);
        let mut states = Vec::with_capacity(if needed.is_some() { 0 } else { k * k });
        for (hi, h) in self.keyframes.iter().enumerate() {
            for (ti, t) in self.keyframes.iter().enumerate() {
                if needed.as_ref().is_some_and(|n| !n[hi * k + ti]) {
                    index.push(u32::MAX);
                    continue;
                }
                let rel = t.pose * h.pose.inverse();
                let rel_fej = t.pose_fej * h.pose_fej.inverse();
                let current = PairGeometry::new(&rel, &self.camera);
                let fej = PairGeometry::new(&rel_fej, &self.camera_fej);
                let transfer = BrightnessTransfer::new(h.affine, h.exposure, t.affine, t.exposure);
                index.push(states.len() as u32);
                states.push(PairState { projection: PairProjection::new(&current, &fej, transfer, margin), host_adjoint: rel_fej.adjoint() });
            }
        }
        PairTable { index, states }
    }
}

impl Window {
    /// A point's mean pattern brightness in its host and in each keyframe where it is an inlier,
    /// at the current geometry: the vignetting estimator's equations
    /// (`photometric::vignetting::estimate`). `slot` numbers the keyframes for the estimator
    /// (`None`: not counted); `point` tells the point's pairs from others'.
    pub fn brightness_pairs(&self, camera: &PinholeCamera, p: &WindowPoint, slot: impl Fn(usize) -> Option<usize>, point: usize, out: &mut Vec<BrightnessPair>) {
        let (Some(hi), Some(host)) = (self.index_of(p.host), slot(p.host)) else { return };
        let patch = &p.patch;
        let offsets = &patch.offsets[..patch.len];
        let host_intensity = patch.intensity[..patch.len].iter().sum::<f64>() / patch.len as f64;
        let in_world = self.keyframes[hi].pose.inverse().transform(&camera.back_project(patch.u, patch.v, 1.0 / p.idepth));
        for r in p.residuals.iter().filter(|r| r.state == ResidualState::Inlier) {
            let (Some(ti), Some(target)) = (self.index_of(r.target), slot(r.target)) else { continue };
            let kf = &self.keyframes[ti];
            let Some(x) = camera.project(&kf.pose.transform(&in_world)) else { continue };
            let level = kf.pyramid.level(0);
            let Some(target_sum) = offsets.iter().map(|o| level.sample_intensity(x.x + o[0], x.y + o[1])).sum::<Option<f64>>() else { continue };
            out.push(BrightnessPair {
                host,
                target,
                host_pixel: [patch.u, patch.v],
                target_pixel: [x.x, x.y],
                host_intensity,
                target_intensity: target_sum / offsets.len() as f64,
                point,
            });
        }
    }
}

/// Above this many keyframes, [`Window::pair_geometry`] computes only the pairs in use.
const DENSE_PAIR_TABLE_MAX_FRAMES: usize = 32;

/// The pair states of one linearization, indexed `h * K + t` (see [`Window::pair_geometry`]).
pub(crate) struct PairTable {
    index: Vec<u32>,
    states: Vec<PairState>,
}

impl PairTable {
    /// Pairs computed.
    pub fn len(&self) -> usize {
        self.states.len()
    }

    /// The compact slot of pair `h * K + t` (`None` when it was not computed).
    #[inline]
    pub fn slot(&self, pair: usize) -> Option<usize> {
        let i = self.index[pair];
        (i != u32::MAX).then_some(i as usize)
    }
}

impl std::ops::Index<usize> for PairTable {
    type Output = PairState;

    #[inline]
    fn index(&self, pair: usize) -> &PairState {
        &self.states[self.index[pair] as usize]
    }
}

/// Precomputed per-pair quantities of one linearization.
#[derive(Debug, Clone)]
pub(crate) struct PairState {
    pub projection: PairProjection,
    /// `Ad(T_th)` at the linearization point: `δξ_th = δξ_t − Ad · δξ_h`.
    pub host_adjoint: nalgebra::Matrix6<f64>,
}

/// Photometric model shared by the window's evaluations.
pub(crate) fn robust_cost(options: &WindowOptions) -> RobustCost {
    RobustCost { huber: options.huber_threshold, gradient_c: options.gradient_weight_c }
}

#[cfg(test)]
mod tests;
