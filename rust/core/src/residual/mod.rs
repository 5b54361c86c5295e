//! The photometric residual of DSO (paper eq. 4) and its exact Jacobians.
//!
//! A point hosted in frame h at pixel p with inverse depth ρ is observed in frame t at
//! `p' = π(R π⁻¹(p + o, 1) + t ρ)` for each offset `o` of the residual pattern. With affine
//! brightness parameters (a, b) per frame and exposure times e, the residual of one pattern pixel
//! is
//!
//! ```text
//! r = I_t[p'] − b_t − (e_t e^{a_t}) / (e_h e^{a_h}) · (I_h[p + o] − b_h)
//! ```
//!
//! weighted by the gradient weight `w = c² / (c² + |∇I_h(p + o)|²)` and robustified with the
//! Huber norm. This one implementation serves the frame tracker (single-pixel pattern on
//! dilated reference points), the epipolar search of immature points, the initializer and the
//! window optimizer (8-pixel pattern), so all of them agree on the model.
//!
//! Jacobians are exact for the continuous image model whose gradient the sampler returns (with
//! bilinear sampling of precomputed central-difference gradients, as DSO does, that is the usual
//! approximation). Pose derivatives are with respect to a left increment of the relative pose
//! `T_th ← exp(δ) T_th`, translation first.

use nalgebra::{Matrix3, Vector3};

use crate::camera::PinholeCamera;
use crate::geometry::Se3;
use crate::image::ImageLevel;

pub mod lanes;

/// DSO's 8-pixel residual pattern (spread over a 5×5 neighbourhood).
pub const PATTERN8: [[i32; 2]; 8] = [[0, -2], [-1, -1], [1, -1], [-2, 0], [0, 0], [2, 0], [-1, 1], [0, 2]];
/// A single-pixel pattern, used by the frame tracker on dilated reference points.
pub const PATTERN1: [[i32; 2]; 1] = [[0, 0]];
/// Largest pattern supported.
pub const MAX_PATTERN: usize = 8;

/// Anything that returns `[I, ∂I/∂u, ∂I/∂v]` at a continuous pixel position.
pub trait IntensitySampler {
    fn sample(&self, u: f64, v: f64) -> Option<[f64; 3]>;
    /// True when an intensity is clipped by the sensor (overexposed, see
    /// [`ImageLevel::clipping`]): such a sample carries no brightness to compare.
    fn is_clipped(&self, _intensity: f64) -> bool {
        false
    }
}

impl IntensitySampler for ImageLevel {
    #[inline]
    fn sample(&self, u: f64, v: f64) -> Option<[f64; 3]> {
        ImageLevel::sample(self, u, v)
    }
    #[inline]
    fn is_clipped(&self, intensity: f64) -> bool {
        ImageLevel::is_clipped(self, intensity)
    }
}

/// A level read without its clipping ([`ImageLevel::clipping`]): the initializer's view of its
/// first frame.
pub struct Unclipped<'a>(pub &'a ImageLevel);

impl IntensitySampler for Unclipped<'_> {
    #[inline]
    fn sample(&self, u: f64, v: f64) -> Option<[f64; 3]> {
        self.0.sample(u, v)
    }
}

/// Affine brightness parameters of one frame: intensities behave like `e^{−a}(I − b)`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AffineBrightness {
    pub a: f64,
    pub b: f64,
}

impl AffineBrightness {
    pub fn new(a: f64, b: f64) -> Self {
        AffineBrightness { a, b }
    }
}

/// The host → target brightness transfer of eq. 4: `I_t ≈ scale · (I_h − b_h) + b_t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BrightnessTransfer {
    pub scale: f64,
    pub host_b: f64,
    pub target_b: f64,
}

impl BrightnessTransfer {
    /// From the frames' affine parameters and exposure times (use 1.0 when unknown).
    pub fn new(host: AffineBrightness, host_exposure: f64, target: AffineBrightness, target_exposure: f64) -> Self {
        BrightnessTransfer {
            scale: (target.a - host.a).exp() * target_exposure / host_exposure,
            host_b: host.b,
            target_b: target.b,
        }
    }

    /// The identity transfer.
    pub fn identity() -> Self {
        BrightnessTransfer { scale: 1.0, host_b: 0.0, target_b: 0.0 }
    }

    /// Predicted target intensity of a host intensity.
    #[inline]
    pub fn apply(&self, host_intensity: f64) -> f64 {
        self.scale * (host_intensity - self.host_b) + self.target_b
    }
}

/// Huber's norm with threshold `k`, for fits of their own (loop alignment, vignetting): the
/// iteratively reweighted least-squares weight `min(1, k/|r|)` and the cost `r²/2` inside `k`,
/// `k(|r| − k/2)` outside.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Huber(pub f64);

impl Huber {
    #[inline]
    pub fn weight(&self, r: f64) -> f64 {
        let a = r.abs();
        if a <= self.0 { 1.0 } else { self.0 / a }
    }

    #[inline]
    pub fn cost(&self, r: f64) -> f64 {
        let a = r.abs();
        if a <= self.0 { 0.5 * a * a } else { self.0 * (a - 0.5 * self.0) }
    }
}

/// The robust cost of DSO: Huber norm (×2, so that it is r² inside the threshold) times the
/// gradient weight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustCost {
    /// Huber threshold in intensity units (DSO: 9).
    pub huber: f64,
    /// Constant c of the gradient weight `c² / (c² + |∇I|²)` (DSO: 50).
    pub gradient_c: f64,
}

impl Default for RobustCost {
    fn default() -> Self {
        RobustCost { huber: 9.0, gradient_c: 50.0 }
    }
}

impl RobustCost {
    /// Gradient weight of a host pixel with squared gradient `grad_sq`.
    #[inline]
    pub fn gradient_weight(&self, grad_sq: f64) -> f64 {
        let c2 = self.gradient_c * self.gradient_c;
        c2 / (c2 + grad_sq)
    }

    /// `(energy, irls_weight)` of a residual with gradient weight `w`: energy
    /// `w·‖r‖_γ` (Huber ×2) and the weight to use in the normal equations.
    #[inline]
    pub fn evaluate(&self, r: f64, w: f64) -> (f64, f64) {
        // min(1, γ/|r|) without a branch: inliers and outliers mix unpredictably.
        let hw = (self.huber / r.abs()).min(1.0);
        (w * hw * r * r * (2.0 - hw), w * hw)
    }

    /// The energy of [`Self::evaluate`] alone, without its division: `w·r²` inside the Huber
    /// threshold γ, `w·γ(2|r| − γ)` outside, as `w·c(2|r| − c)` with `c = min(|r|, γ)`. For
    /// energy-only sweeps (the epipolar search evaluates 8 pixels at every step of the line).
    #[inline]
    pub fn energy(&self, r: f64, w: f64) -> f64 {
        let a = r.abs();
        let c = a.min(self.huber);
        w * c * (2.0 * a - c)
    }
}

/// The host side of a point: the pattern's pixel offsets, host intensities and gradient
/// weights, all fixed once the point exists.
#[derive(Debug, Clone, PartialEq)]
pub struct HostPatch {
    pub u: f64,
    pub v: f64,
    pub len: usize,
    pub offsets: [[f64; 2]; MAX_PATTERN],
    pub intensity: [f64; MAX_PATTERN],
    pub weight: [f64; MAX_PATTERN],
}

impl HostPatch {
    /// Sample the pattern around (u, v) of a host image. `None` if any pattern pixel falls
    /// outside the image.
    pub fn new<S: IntensitySampler>(host: &S, u: f64, v: f64, pattern: &[[i32; 2]], cost: &RobustCost) -> Option<Self> {
        debug_assert!(pattern.len() <= MAX_PATTERN);
        let mut patch = HostPatch {
            u,
            v,
            len: pattern.len(),
            offsets: [[0.0; 2]; MAX_PATTERN],
            intensity: [0.0; MAX_PATTERN],
            weight: [0.0; MAX_PATTERN],
        };
        for (k, o) in pattern.iter().enumerate() {
            let (du, dv) = (o[0] as f64, o[1] as f64);
            // A clipped host pixel: the pattern could not be compared under a brightness change.
            let s = host.sample(u + du, v + dv).filter(|s| !host.is_clipped(s[0]))?;
            patch.offsets[k] = [du, dv];
            patch.intensity[k] = s[0];
            patch.weight[k] = cost.gradient_weight(s[1] * s[1] + s[2] * s[2]);
        }
        Some(patch)
    }

    /// A patch from known values (e.g. a tracker reference point at a coarse level).
    pub fn single(u: f64, v: f64, intensity: f64, weight: f64) -> Self {
        let mut p = HostPatch { u, v, len: 1, offsets: [[0.0; 2]; MAX_PATTERN], intensity: [0.0; MAX_PATTERN], weight: [0.0; MAX_PATTERN] };
        p.intensity[0] = intensity;
        p.weight[0] = weight;
        p
    }
}

/// Host-to-target geometry precomputed once per frame pair and pyramid level.
#[derive(Debug, Clone, Copy)]
pub struct PairGeometry {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    pub camera: PinholeCamera,
}

impl PairGeometry {
    /// From the relative pose `T_th` (host → target) and the camera of the level.
    pub fn new(t_th: &Se3, camera: &PinholeCamera) -> Self {
        PairGeometry { rotation: t_th.rotation.matrix(), translation: t_th.translation, camera: *camera }
    }

    /// Project host pixel (u, v) with inverse depth ρ: `(u', v', ρ')` in the target, where ρ'
    /// is the inverse depth in the target; `None` behind the target camera.
    #[inline]
    pub fn project(&self, u: f64, v: f64, idepth: f64) -> Option<(f64, f64, f64)> {
        let ray = self.camera.ray(u, v);
        let q = self.rotation * ray + self.translation * idepth;
        if q.z <= 1e-9 {
            return None;
        }
        let iz = 1.0 / q.z;
        Some((self.camera.fx * q.x * iz + self.camera.cx, self.camera.fy * q.y * iz + self.camera.cy, idepth * iz))
    }
}

/// One pattern pixel's residual.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PixelResidual {
    /// `I_t[p'] − transfer(I_h[p])`.
    pub residual: f64,
    /// Gradient weight of the host pixel.
    pub weight: f64,
    /// Projected position in the target.
    pub u: f64,
    pub v: f64,
    /// Target image gradient at the projected position.
    pub gradient: [f64; 2],
    /// Host intensity minus the host offset, `I_h − b_h` (used by the affine Jacobians).
    pub host_centered: f64,
}

/// Derivatives of one pattern pixel's residual.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PixelJacobian {
    /// With respect to a left increment of `T_th`, `(ρ, ω)` ordering.
    pub pose: [f64; 6],
    /// With respect to the point's inverse depth in the host.
    pub idepth: f64,
    /// With respect to `(a_h, b_h, a_t, b_t)`.
    pub affine: [f64; 4],
    /// With respect to `(fx, fy, cx, cy)` of the camera passed in [`PairGeometry`].
    pub intrinsics: [f64; 4],
}

/// Why a point could not be evaluated in a target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProjectionFailure {
    BehindCamera,
    OutOfImage,
    /// A pattern pixel's target sample is clipped ([`ImageLevel::clipping`]).
    Clipped,
}

/// The residuals (and optionally Jacobians) of a whole pattern.
#[derive(Debug, Clone, Copy)]
pub struct PatchResidual {
    pub len: usize,
    pub pixels: [PixelResidual; MAX_PATTERN],
    pub jacobians: [PixelJacobian; MAX_PATTERN],
    /// Inverse depth of the pattern centre in the target frame.
    pub target_idepth: f64,
    /// Projected pattern centre.
    pub center: [f64; 2],
}

impl PatchResidual {
    /// `(energy, irls_weights)` under a robust cost.
    pub fn energy(&self, cost: &RobustCost) -> f64 {
        self.pixels[..self.len].iter().map(|p| cost.evaluate(p.residual, p.weight).0).sum()
    }
}

/// Evaluate a host patch with inverse depth `idepth` in a target image. `margin` is the distance
/// in pixels that projections must keep from the image border. With `JAC`, Jacobians are filled.
#[inline]
pub fn evaluate_patch<S: IntensitySampler, const JAC: bool>(
    geometry: &PairGeometry,
    target: &S,
    patch: &HostPatch,
    idepth: f64,
    transfer: &BrightnessTransfer,
    margin: f64,
) -> Result<PatchResidual, ProjectionFailure> {
    evaluate_patch_fej::<S, JAC, JAC>(geometry, geometry, target, patch, idepth, transfer, margin)
}

/// As [`evaluate_patch`], with the geometric part of the Jacobians (d pixel / d pose, inverse
/// depth, intrinsics) evaluated at `jacobian_geometry` — the First-Estimate linearization point
/// of the window optimizer — while residuals and image gradients use `geometry`, the current
/// estimate. Keeping every frame's Jacobians at one linearization point keeps the gauge null
/// space of the energy intact across marginalization (DSO paper, section 2.3). Without
/// `INTRINSICS` the intrinsics' Jacobians stay zero and their share of the work is skipped (the
/// initializer, which does not estimate intrinsics, evaluates so).
///
/// Clipped target samples are kept here, unlike in [`patch_moments`]: this is the initializer's
/// evaluation, which ignores clipping (see `Initializer::new`).
#[inline]
pub fn evaluate_patch_fej<S: IntensitySampler, const JAC: bool, const INTRINSICS: bool>(
    geometry: &PairGeometry,
    jacobian_geometry: &PairGeometry,
    target: &S,
    patch: &HostPatch,
    idepth: f64,
    transfer: &BrightnessTransfer,
    margin: f64,
) -> Result<PatchResidual, ProjectionFailure> {
    let cam = &geometry.camera;
    let (r, t) = (&geometry.rotation, &geometry.translation);
    let mut out = PatchResidual {
        len: patch.len,
        pixels: [PixelResidual::default(); MAX_PATTERN],
        jacobians: [PixelJacobian::default(); MAX_PATTERN],
        target_idepth: 0.0,
        center: [0.0; 2],
    };
    for k in 0..patch.len {
        let (hu, hv) = (patch.u + patch.offsets[k][0], patch.v + patch.offsets[k][1]);
        let ray = cam.ray(hu, hv);
        let q = r * ray + t * idepth;
        if q.z <= 1e-9 {
            return Err(ProjectionFailure::BehindCamera);
        }
        let iz = 1.0 / q.z;
        let (un, vn) = (q.x * iz, q.y * iz);
        let (u, v) = (cam.fx * un + cam.cx, cam.fy * vn + cam.cy);
        if !cam.contains(u, v, margin) {
            return Err(ProjectionFailure::OutOfImage);
        }
        let s = target.sample(u, v).ok_or(ProjectionFailure::OutOfImage)?;
        let host_centered = patch.intensity[k] - transfer.host_b;
        let residual = s[0] - transfer.scale * host_centered - transfer.target_b;
        out.pixels[k] = PixelResidual { residual, weight: patch.weight[k], u, v, gradient: [s[1], s[2]], host_centered };
        if k == 0 || patch.offsets[k] == [0.0, 0.0] {
            out.target_idepth = idepth * iz;
            out.center = [u, v];
        }
        if JAC {
            let (gx, gy) = (s[1], s[2]);
            // d(u, v)/d(pose, ρ, intrinsics) at the First-Estimate point (DSO paper, eq. 8 ff.),
            // chained with the image gradient.
            let cj = center_jacobian(jacobian_geometry, hu, hv, idepth, INTRINSICS);
            let mut jac = PixelJacobian::default();
            for i in 0..6 {
                jac.pose[i] = gx * cj.pose[0][i] + gy * cj.pose[1][i];
            }
            jac.idepth = gx * cj.idepth[0] + gy * cj.idepth[1];
            // Brightness: r = I_t − scale·(I_h − b_h) − b_t with scale ∝ e^{a_t − a_h}.
            let sh = transfer.scale * host_centered;
            jac.affine = [sh, transfer.scale, -sh, -1.0];
            if INTRINSICS {
                for i in 0..4 {
                    jac.intrinsics[i] = gx * cj.intrinsics[0][i] + gy * cj.intrinsics[1][i];
                }
            }
            out.jacobians[k] = jac;
        }
    }
    Ok(out)
}

/// A host → target pair prepared for evaluating many points (the window's hot loop): the
/// current projection in pixel form, `x = K R K⁻¹ (u, v, 1)ᵀ + K t ρ`, `p' = (x₀, x₁) / x₂`, the
/// First-Estimate geometry for the Jacobians, the brightness transfer and the image bounds.
#[derive(Debug, Clone, Copy)]
pub struct PairProjection {
    krki: Matrix3<f64>,
    kt: Vector3<f64>,
    /// The First-Estimate geometry the Jacobians are evaluated at.
    pub fej: PairGeometry,
    pub transfer: BrightnessTransfer,
    /// Projections must land in `[lo, hi_u] × [lo, hi_v]` (the margin from the border).
    lo: f64,
    hi_u: f64,
    hi_v: f64,
}

impl PairProjection {
    pub fn new(current: &PairGeometry, fej: &PairGeometry, transfer: BrightnessTransfer, margin: f64) -> Self {
        let c = &current.camera;
        let k = c.k();
        let k_inv = Matrix3::new(1.0 / c.fx, 0.0, -c.cx / c.fx, 0.0, 1.0 / c.fy, -c.cy / c.fy, 0.0, 0.0, 1.0);
        PairProjection {
            krki: k * current.rotation * k_inv,
            kt: k * current.translation,
            fej: *fej,
            transfer,
            // Within the margin, all four bilinear neighbours exist (margin ≥ 0 ⇒ u ≤ w − 1).
            lo: margin.max(0.0),
            hi_u: c.width as f64 - 1.0 - margin.max(1e-3),
            hi_v: c.height as f64 - 1.0 - margin.max(1e-3),
        }
    }
}

/// The geometric Jacobian of a point's projection at its pattern centre, at the First-Estimate
/// linearization point: `d(u', v')/dδ` for a left increment of `T_th` (translation first),
/// `d(u', v')/dρ` and, when asked for, `d(u', v')/d(fx, fy, cx, cy)`. Rows are u' and v'.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CenterJacobian {
    pub pose: [[f64; 6]; 2],
    pub idepth: [f64; 2],
    pub intrinsics: [[f64; 4]; 2],
}

/// [`CenterJacobian`] of host pixel (u, v) with inverse depth ρ: d(u, v)/dδ for a left
/// increment of `T_th` (DSO paper, eq. 8 ff., written out), d(u, v)/dρ through
/// `q = R·ray + t·ρ`, and the intrinsics acting on both the host ray and the target projection.
#[inline]
pub fn center_jacobian(fej: &PairGeometry, u: f64, v: f64, idepth: f64, intrinsics: bool) -> CenterJacobian {
    let (r, t) = (&fej.rotation, &fej.translation);
    let (fx, fy) = (fej.camera.fx, fej.camera.fy);
    let ray = fej.camera.ray(u, v);
    let q = r * ray + t * idepth;
    let iz = 1.0 / q.z.max(1e-9);
    let (un, vn) = (q.x * iz, q.y * iz);
    let rho = idepth * iz;
    let mut j = CenterJacobian {
        pose: [
            [fx * rho, 0.0, -fx * rho * un, -fx * un * vn, fx * (1.0 + un * un), -fx * vn],
            [0.0, fy * rho, -fy * rho * vn, -fy * (1.0 + vn * vn), fy * un * vn, fy * un],
        ],
        idepth: [fx * (t.x - un * t.z) * iz, fy * (t.y - vn * t.z) * iz],
        intrinsics: [[0.0; 4]; 2],
    };
    if intrinsics {
        let (a, b) = (ray.x, ray.y);
        let c0: Vector3<f64> = r.column(0).into_owned();
        let c1: Vector3<f64> = r.column(1).into_owned();
        let duq = Vector3::new(fx * iz, 0.0, -fx * un * iz);
        let dvq = Vector3::new(0.0, fy * iz, -fy * vn * iz);
        let (du_c0, du_c1) = (duq.dot(&c0), duq.dot(&c1));
        let (dv_c0, dv_c1) = (dvq.dot(&c0), dvq.dot(&c1));
        let (da_dfx, da_dcx, db_dfy, db_dcy) = (-a / fx, -1.0 / fx, -b / fy, -1.0 / fy);
        j.intrinsics = [
            [un + du_c0 * da_dfx, du_c1 * db_dfy, 1.0 + du_c0 * da_dcx, du_c1 * db_dcy],
            [dv_c0 * da_dfx, vn + dv_c1 * db_dfy, dv_c0 * da_dcx, 1.0 + dv_c1 * db_dcy],
        ];
    }
    j
}

/// What the normal equations need from one patch residual, summed over its pattern pixels with
/// their IRLS weights `w`: DSO's form of the Gauss-Newton products. The geometric Jacobian
/// ([`CenterJacobian`]) is shared by the pattern; image gradients `g`, residuals `r` and the
/// brightness terms `sh = scale · (I_h − b_h)` are per pixel, so `Σ w JᵀJ` follows from these
/// moments exactly for that shared Jacobian.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PatchMoments {
    /// Robust energy of the pattern.
    pub energy: f64,
    /// `Σ w g gᵀ` as `(xx, xy, yy)`.
    pub gg: [f64; 3],
    /// `Σ w g r`.
    pub gr: [f64; 2],
    /// `Σ w g sh`.
    pub g_sh: [f64; 2],
    /// `Σ w g`.
    pub g: [f64; 2],
    /// `Σ w sh²`, `Σ w sh`, `Σ w`.
    pub sh_sh: f64,
    pub sh: f64,
    pub w: f64,
    /// `Σ w sh r`, `Σ w r`.
    pub sh_r: f64,
    pub r: f64,
    /// The brightness transfer's scale (the affine Jacobians' `∂r/∂b_h`).
    pub scale: f64,
}

impl PairProjection {
    /// Where the centre of a patch with inverse depth `idepth` lands in the target (`None`
    /// behind it).
    #[inline]
    pub fn project_center(&self, patch: &HostPatch, idepth: f64) -> Option<(f64, f64)> {
        let x = self.krki * Vector3::new(patch.u, patch.v, 1.0) + self.kt * idepth;
        (x.z > 1e-9).then(|| (x.x / x.z, x.y / x.z))
    }
}

/// Evaluate a patch in a target through a prepared pair: the energy and, with `JAC`, the
/// [`PatchMoments`]. Fails when the point is behind the target, a pattern pixel leaves the
/// bounds, or a pattern pixel's sample is clipped ([`ImageLevel::clipping`]).
///
/// Where the CPU has AVX2 this runs [`lanes::patch_moments`], which gives the same result bit
/// for bit; [`patch_moments_per_pixel`] is the definition.
#[inline]
pub fn patch_moments<const JAC: bool>(pair: &PairProjection, target: &ImageLevel, patch: &HostPatch, idepth: f64, cost: &RobustCost) -> Result<PatchMoments, ProjectionFailure> {
    #[cfg(target_arch = "x86_64")]
    if lanes::supports(target) {
        // SAFETY: `supports` checked the CPU and the level.
        return unsafe { lanes::patch_moments::<JAC>(pair, target, patch, idepth, cost) };
    }
    patch_moments_per_pixel::<JAC>(pair, target, patch, idepth, cost)
}

/// [`evaluate_patch_fej`] at the geometry it evaluates, without intrinsics, Jacobians with
/// `JAC`, as the initializer's alignment uses it: in AVX2 lanes where the CPU has them
/// ([`lanes::patch_residual`]: the same residuals and Jacobians bit for bit; a failing patch may
/// name another of its failures).
#[inline]
pub fn evaluate_patch_in_level<const JAC: bool>(geometry: &PairGeometry, target: &ImageLevel, patch: &HostPatch, idepth: f64, transfer: &BrightnessTransfer, margin: f64) -> Result<PatchResidual, ProjectionFailure> {
    #[cfg(target_arch = "x86_64")]
    if lanes::supports(target) && margin >= 0.0 && geometry.camera.width == target.width && geometry.camera.height == target.height {
        // SAFETY: `supports` checked the CPU and the level; the margin and the sizes as required.
        return unsafe { lanes::patch_residual::<JAC>(geometry, target, patch, idepth, transfer, margin) };
    }
    evaluate_patch_fej::<_, JAC, false>(geometry, geometry, target, patch, idepth, transfer, margin)
}

/// [`patch_moments`] pixel by pixel in double precision: the definition.
#[inline]
pub fn patch_moments_per_pixel<const JAC: bool>(pair: &PairProjection, target: &ImageLevel, patch: &HostPatch, idepth: f64, cost: &RobustCost) -> Result<PatchMoments, ProjectionFailure> {
    let x = pair.krki * Vector3::new(patch.u, patch.v, 1.0) + pair.kt * idepth;
    let (c0, c1) = (pair.krki.column(0), pair.krki.column(1));
    let tr = &pair.transfer;
    let n = patch.len;
    // Lane by lane over the whole pattern, so that each stage is a fixed-length loop the
    // compiler vectorizes: project every pixel, check them all, gather the samples, then the
    // residuals and moments. Lanes past `len` have zero offsets and weights and add nothing.
    let (mut us, mut vs) = ([0.0f64; MAX_PATTERN], [0.0f64; MAX_PATTERN]);
    let (mut behind, mut outside) = (false, false);
    for k in 0..MAX_PATTERN {
        let (du, dv) = (patch.offsets[k][0], patch.offsets[k][1]);
        let z = x.z + c0.z * du + c1.z * dv;
        let iz = 1.0 / z;
        let u = (x.x + c0.x * du + c1.x * dv) * iz;
        let v = (x.y + c0.y * du + c1.y * dv) * iz;
        us[k] = u;
        vs[k] = v;
        let live = k < n;
        behind |= live & (z <= 1e-9);
        outside |= live & !(u >= pair.lo && v >= pair.lo && u <= pair.hi_u && v <= pair.hi_v);
    }
    if behind {
        return Err(ProjectionFailure::BehindCamera);
    }
    if outside {
        return Err(ProjectionFailure::OutOfImage);
    }
    let mut samples = [[0.0f64; 3]; MAX_PATTERN];
    let mut clipped = false;
    for k in 0..n {
        samples[k] = target.sample_unchecked(us[k], vs[k]);
        clipped |= target.is_clipped(samples[k][0]);
    }
    if clipped {
        return Err(ProjectionFailure::Clipped);
    }
    let mut m = PatchMoments { scale: tr.scale, ..PatchMoments::default() };
    for k in 0..MAX_PATTERN {
        let s = samples[k];
        let sh = tr.scale * (patch.intensity[k] - tr.host_b);
        let r = s[0] - sh - tr.target_b;
        let (e, w) = cost.evaluate(r, patch.weight[k]);
        m.energy += e;
        if JAC {
            let (gx, gy) = (s[1], s[2]);
            let (wgx, wgy) = (w * gx, w * gy);
            m.gg[0] += wgx * gx;
            m.gg[1] += wgx * gy;
            m.gg[2] += wgy * gy;
            m.gr[0] += wgx * r;
            m.gr[1] += wgy * r;
            m.g_sh[0] += wgx * sh;
            m.g_sh[1] += wgy * sh;
            m.g[0] += wgx;
            m.g[1] += wgy;
            let wsh = w * sh;
            m.sh_sh += wsh * sh;
            m.sh += wsh;
            m.w += w;
            m.sh_r += wsh * r;
            m.r += w * r;
        }
    }
    Ok(m)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::So3;
    use nalgebra::Vector6;

    /// A continuous image with an exact gradient: a sum of Gaussian blobs whose amplitudes come
    /// from a textured pattern, i.e. a smoothed image. Lets finite differences of the residual
    /// be compared with the analytic Jacobians exactly.
    pub(crate) struct BlobImage {
        blobs: Vec<(f64, f64, f64)>,
        sigma: f64,
        width: f64,
        height: f64,
    }

    impl BlobImage {
        pub(crate) fn new(width: usize, height: usize, seed: u64) -> Self {
            let mut rng = crate::testing::TestRng::new(seed);
            let mut blobs = Vec::new();
            let step = 4.0;
            let mut y = -8.0;
            while y < height as f64 + 8.0 {
                let mut x = -8.0;
                while x < width as f64 + 8.0 {
                    let amp = 40.0 * (0.13 * x).sin() * (0.07 * y).cos() + rng.range(-30.0, 30.0);
                    blobs.push((x + rng.range(-1.5, 1.5), y + rng.range(-1.5, 1.5), amp));
                    x += step;
                }
                y += step;
            }
            BlobImage { blobs, sigma: 2.5, width: width as f64, height: height as f64 }
        }
    }

    impl IntensitySampler for BlobImage {
        fn sample(&self, u: f64, v: f64) -> Option<[f64; 3]> {
            if u < 0.0 || v < 0.0 || u > self.width - 1.0 || v > self.height - 1.0 {
                return None;
            }
            let s2 = self.sigma * self.sigma;
            let mut out = [120.0, 0.0, 0.0];
            for &(bx, by, a) in &self.blobs {
                let (dx, dy) = (u - bx, v - by);
                let d2 = dx * dx + dy * dy;
                if d2 > 120.0 * s2 {
                    continue;
                }
                let g = a * (-0.5 * d2 / s2).exp();
                out[0] += g;
                out[1] -= g * dx / s2;
                out[2] -= g * dy / s2;
            }
            Some(out)
        }
    }

    fn residuals(geom: &PairGeometry, img: &BlobImage, patch: &HostPatch, idepth: f64, tr: &BrightnessTransfer) -> Vec<f64> {
        let p = evaluate_patch::<_, false>(geom, img, patch, idepth, tr, 0.0).expect("projects");
        p.pixels[..p.len].iter().map(|x| x.residual).collect()
    }

    fn rel_err(a: f64, b: f64) -> f64 {
        (a - b).abs() / a.abs().max(b.abs()).max(1e-2)
    }

    #[test]
    fn jacobians_match_central_finite_differences() {
        let (w, h) = (160usize, 120usize);
        let host = BlobImage::new(w, h, 11);
        let target = BlobImage::new(w, h, 12);
        let cam = PinholeCamera::new(140.0, 135.0, 79.3, 60.1, w, h).unwrap();
        let cost = RobustCost::default();
        let mut rng = crate::testing::TestRng::new(5);
        let mut checked = 0;
        let mut worst: f64 = 0.0;
        for _ in 0..60 {
            let pose = Se3::new(So3::exp(&rng.vec3(0.05)), rng.vec3(0.2));
            let idepth = rng.range(0.2, 2.0);
            let (u, v) = (rng.range(30.0, 130.0), rng.range(25.0, 95.0));
            let host_aff = AffineBrightness::new(rng.range(-0.3, 0.3), rng.range(-10.0, 10.0));
            let tgt_aff = AffineBrightness::new(rng.range(-0.3, 0.3), rng.range(-10.0, 10.0));
            let (eh, et) = (rng.range(0.5, 2.0), rng.range(0.5, 2.0));
            let tr = BrightnessTransfer::new(host_aff, eh, tgt_aff, et);
            let patch = HostPatch::new(&host, u, v, &PATTERN8, &cost).unwrap();
            let geom = PairGeometry::new(&pose, &cam);
            let Ok(res) = evaluate_patch::<_, true>(&geom, &target, &patch, idepth, &tr, 2.0) else { continue };
            checked += 1;
            let hstep = 1e-6;
            let mut check = |name: &str, analytic: &dyn Fn(&PixelJacobian) -> f64, plus: Vec<f64>, minus: Vec<f64>, step: f64| {
                for k in 0..res.len {
                    let num = (plus[k] - minus[k]) / (2.0 * step);
                    let ana = analytic(&res.jacobians[k]);
                    let e = rel_err(num, ana);
                    worst = worst.max(e);
                    assert!(e < 1e-4, "{name} pixel {k}: analytic {ana}, numeric {num}");
                }
            };
            for i in 0..6 {
                let mut d = Vector6::zeros();
                d[i] = hstep;
                let gp = PairGeometry::new(&(Se3::exp(&d) * pose), &cam);
                let gm = PairGeometry::new(&(Se3::exp(&(-d)) * pose), &cam);
                check("pose", &|j| j.pose[i], residuals(&gp, &target, &patch, idepth, &tr), residuals(&gm, &target, &patch, idepth, &tr), hstep);
            }
            check("idepth", &|j| j.idepth, residuals(&geom, &target, &patch, idepth + hstep, &tr), residuals(&geom, &target, &patch, idepth - hstep, &tr), hstep);
            let affs = |i: usize, s: f64| {
                let (mut ha, mut ta) = (host_aff, tgt_aff);
                match i {
                    0 => ha.a += s,
                    1 => ha.b += s,
                    2 => ta.a += s,
                    _ => ta.b += s,
                }
                BrightnessTransfer::new(ha, eh, ta, et)
            };
            for i in 0..4 {
                check("affine", &|j| j.affine[i], residuals(&geom, &target, &patch, idepth, &affs(i, hstep)), residuals(&geom, &target, &patch, idepth, &affs(i, -hstep)), hstep);
            }
            for i in 0..4 {
                let cams = |s: f64| {
                    let mut c = cam;
                    match i {
                        0 => c.fx += s,
                        1 => c.fy += s,
                        2 => c.cx += s,
                        _ => c.cy += s,
                    }
                    PairGeometry::new(&pose, &c)
                };
                let step = 1e-5;
                check("intrinsics", &|j| j.intrinsics[i], residuals(&cams(step), &target, &patch, idepth, &tr), residuals(&cams(-step), &target, &patch, idepth, &tr), step);
            }
        }
        assert!(checked > 40, "only {checked} configurations projected inside the image");
        assert!(worst < 1e-4);
    }

    #[test]
    fn identity_pose_and_transfer_give_zero_residual() {
        let img = BlobImage::new(100, 80, 3);
        let cam = PinholeCamera::new(90.0, 90.0, 49.5, 39.5, 100, 80).unwrap();
        let cost = RobustCost::default();
        let patch = HostPatch::new(&img, 40.0, 30.0, &PATTERN8, &cost).unwrap();
        let geom = PairGeometry::new(&Se3::identity(), &cam);
        let res = evaluate_patch::<_, false>(&geom, &img, &patch, 0.7, &BrightnessTransfer::identity(), 2.0).unwrap();
        for p in &res.pixels[..8] {
            assert!(p.residual.abs() < 1e-9);
        }
        assert!((res.target_idepth - 0.7).abs() < 1e-12);
    }

    #[test]
    fn huber_energy_and_weights() {
        let c = RobustCost::default();
        let (e, w) = c.evaluate(3.0, 1.0);
        assert!((e - 9.0).abs() < 1e-12 && (w - 1.0).abs() < 1e-12);
        let (e, w) = c.evaluate(-18.0, 0.5);
        assert!((e - 0.5 * (2.0 * 9.0 * 18.0 - 81.0)).abs() < 1e-9);
        assert!((w - 0.25).abs() < 1e-12);
        assert!((c.gradient_weight(0.0) - 1.0).abs() < 1e-12);
        assert!((c.gradient_weight(2500.0) - 0.5).abs() < 1e-12);
        // The energy-only form agrees with evaluate's energy, on both sides of the threshold,
        // at it and at zero, and without a threshold.
        let plain = RobustCost { huber: f64::INFINITY, ..c };
        for r in [0.0, 1e-9, 3.0, -8.999, 9.0, -9.0, 9.001, 18.0, -1e6] {
            for cost in [c, plain] {
                let (e, _) = cost.evaluate(r, 0.7);
                assert!((cost.energy(r, 0.7) - e).abs() <= 1e-12 * e.max(1.0), "r {r}: {} vs {e}", cost.energy(r, 0.7));
            }
        }
        assert!(c.energy(f64::NAN, 1.0).is_nan());
    }

    #[test]
    fn projection_failures_are_reported() {
        let img = BlobImage::new(100, 80, 3);
        let cam = PinholeCamera::new(90.0, 90.0, 49.5, 39.5, 100, 80).unwrap();
        let patch = HostPatch::new(&img, 40.0, 30.0, &PATTERN8, &RobustCost::default()).unwrap();
        let tr = BrightnessTransfer::identity();
        let behind = PairGeometry::new(&Se3::new(So3::identity(), Vector3::new(0.0, 0.0, -5.0)), &cam);
        assert_eq!(evaluate_patch::<_, false>(&behind, &img, &patch, 1.0, &tr, 2.0).unwrap_err(), ProjectionFailure::BehindCamera);
        let aside = PairGeometry::new(&Se3::new(So3::identity(), Vector3::new(3.0, 0.0, 0.0)), &cam);
        assert_eq!(evaluate_patch::<_, false>(&aside, &img, &patch, 1.0, &tr, 2.0).unwrap_err(), ProjectionFailure::OutOfImage);
    }
}
