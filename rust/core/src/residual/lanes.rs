//! [`super::patch_moments`] with the eight pattern pixels in AVX2 lanes, bit for bit.
//!
//! The window's linearization, its energy passes, marginalization and activation all evaluate
//! patches through `patch_moments`, one residual at a time. Its definition works pixel by pixel
//! in double precision: eight projections, eight bilinear samples, eight Huber weights and the
//! moment sums. Here the eight pixels are lanes: the projections in two 4-lane double vectors,
//! the bilinear cells in one 8-lane integer vector, the twelve neighbour values (four per
//! channel of the interleaved `[I, ∂I/∂x, ∂I/∂y]` level) gathered at once and interpolated in
//! single precision, as the definition's sampler does, then each pixel's residual, weight and
//! moment terms in double vectors.
//!
//! Every operation is the definition's, in its order and precision: no fused multiply-add, the
//! same f32 interpolation, and the moment terms summed pixel after pixel in scalar code. So the
//! result is identical to the definition's, not merely close, and switching paths changes no
//! trajectory. The gain is in the projections, samples and terms, which are most of the work.

#[cfg(target_arch = "x86_64")]
use super::{BrightnessTransfer, HostPatch, PairGeometry, PairProjection, PatchMoments, PatchResidual, PixelJacobian, PixelResidual, ProjectionFailure, RobustCost, MAX_PATTERN};
use crate::image::ImageLevel;

/// Whether [`patch_moments`] can take this target: the CPU has AVX2 (checked once) and the
/// level's float offsets fit the gathers' 32-bit indices. Every projection is clamped into the
/// level before it is read, so no bound on the pair is needed.
#[inline]
pub fn supports(target: &ImageLevel) -> bool {
    crate::cpu::has_avx2_fma() && target.width >= 2 && target.height >= 2 && 3 * (target.width * target.height + target.width + 1) < i32::MAX as usize
}

/// Eight bilinear lookups in an `[I, ∂I/∂x, ∂I/∂y]` level, as `ImageLevel::sample_unchecked`
/// takes them: the cells as in `ImageLevel::clamped_cell` (x0 = trunc(u) clamped to
/// [0, w − 2]: positions inside the level keep their cell and the others' reads stay inside),
/// the fractions (u − x0) rounded to f32, and each channel interpolated in single precision in
/// the definition's order.
#[cfg(target_arch = "x86_64")]
struct Bilinear8 {
    /// Float index of each cell's top-left value.
    index: std::arch::x86_64::__m256i,
    weights: [std::arch::x86_64::__m256; 4],
}

#[cfg(target_arch = "x86_64")]
impl Bilinear8 {
    /// The cells of positions `(u, v)`, lanes 0-3 in the first halves, 4-7 in the second.
    ///
    /// # Safety
    /// The CPU must have AVX2 and [`supports`] must hold for `target`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn new(target: &ImageLevel, u: [std::arch::x86_64::__m256d; 2], v: [std::arch::x86_64::__m256d; 2]) -> Self {
        use std::arch::x86_64::*;
        let (w, hgt) = (target.width as i32, target.height as i32);
        let cell = |c: __m256d, max: i32| -> (__m128i, __m128) {
            // Clamped to [−1, 2³⁰] first, which leaves the clamped cell of every input
            // unchanged and keeps the conversion in range.
            let c0 = _mm256_cvttpd_epi32(_mm256_min_pd(_mm256_max_pd(c, _mm256_set1_pd(-1.0)), _mm256_set1_pd(1073741824.0)));
            let c0 = _mm_min_epi32(_mm_max_epi32(c0, _mm_setzero_si128()), _mm_set1_epi32(max));
            (c0, _mm256_cvtpd_ps(_mm256_sub_pd(c, _mm256_cvtepi32_pd(c0))))
        };
        let ((x_lo, fx_lo), (x_hi, fx_hi)) = (cell(u[0], w - 2), cell(u[1], w - 2));
        let ((y_lo, fy_lo), (y_hi, fy_hi)) = (cell(v[0], hgt - 2), cell(v[1], hgt - 2));
        let (x0, y0) = (_mm256_set_m128i(x_hi, x_lo), _mm256_set_m128i(y_hi, y_lo));
        let (fx, fy) = (_mm256_set_m128(fx_hi, fx_lo), _mm256_set_m128(fy_hi, fy_lo));
        let w11 = _mm256_mul_ps(fx, fy);
        let w10 = _mm256_sub_ps(fx, w11);
        let w01 = _mm256_sub_ps(fy, w11);
        let w00 = _mm256_add_ps(_mm256_sub_ps(_mm256_sub_ps(_mm256_set1_ps(1.0), fx), fy), w11);
        let index = _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(y0, _mm256_set1_epi32(w)), x0), _mm256_set1_epi32(3));
        Bilinear8 { index, weights: [w00, w10, w01, w11] }
    }

    /// Channel `c` (0: intensity, 1, 2: the gradient) at the eight positions: the definition's
    /// products and sums, in its order, (w00·a + w10·b) + w01·c, + w11·d.
    ///
    /// # Safety
    /// The CPU must have AVX2, `self` must come from `target` and `c` be 0, 1 or 2.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn channel(&self, target: &ImageLevel, c: isize) -> std::arch::x86_64::__m256 {
        use std::arch::x86_64::*;
        let [w00, w10, w01, w11] = self.weights;
        let (i, below) = (self.index, 3 * target.width as isize);
        // SAFETY: each cell's top-left corner is at most (w − 2, h − 2), so its four pixels are
        // inside the level, and their float indices fit an i32 (`supports`).
        unsafe {
            let p = (target.data.as_ptr() as *const f32).offset(c);
            let a = _mm256_i32gather_ps::<4>(p, i);
            let b = _mm256_i32gather_ps::<4>(p.offset(3), i);
            let cc = _mm256_i32gather_ps::<4>(p.offset(below), i);
            let d = _mm256_i32gather_ps::<4>(p.offset(below + 3), i);
            let top = _mm256_add_ps(_mm256_mul_ps(w00, a), _mm256_mul_ps(w10, b));
            _mm256_add_ps(_mm256_add_ps(top, _mm256_mul_ps(w01, cc)), _mm256_mul_ps(w11, d))
        }
    }
}

/// [`super::patch_moments`] in lanes. The caller checks [`supports`].
///
/// # Safety
/// The CPU must have AVX2 and FMA, and [`supports`] must hold for `target`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub unsafe fn patch_moments<const JAC: bool>(pair: &PairProjection, target: &ImageLevel, patch: &HostPatch, idepth: f64, cost: &RobustCost) -> Result<PatchMoments, ProjectionFailure> {
    use std::arch::x86_64::*;
    let x = pair.krki * nalgebra::Vector3::new(patch.u, patch.v, 1.0) + pair.kt * idepth;
    let (c0, c1) = (pair.krki.column(0), pair.krki.column(1));
    let n = patch.len;
    let du: [f64; MAX_PATTERN] = std::array::from_fn(|k| patch.offsets[k][0]);
    let dv: [f64; MAX_PATTERN] = std::array::from_fn(|k| patch.offsets[k][1]);
    let set = _mm256_set1_pd;
    // Projections, half by half: z = x_z + c0_z·du + c1_z·dv, u = (x_x + c0_x·du + c1_x·dv)·(1/z).
    let (mut us, mut vs) = ([_mm256_setzero_pd(); 2], [_mm256_setzero_pd(); 2]);
    let (mut behind, mut outside, mut live_bits) = (0i32, 0i32, 0i32);
    let (lo, hi_u, hi_v) = (set(pair.lo), set(pair.hi_u), set(pair.hi_v));
    for h in 0..2 {
        // SAFETY: lanes 4h..4h + 4 of eight-element arrays.
        let (a, b) = unsafe { (_mm256_loadu_pd(du.as_ptr().add(4 * h)), _mm256_loadu_pd(dv.as_ptr().add(4 * h))) };
        let along = |x0: f64, k0: f64, k1: f64| _mm256_add_pd(_mm256_add_pd(set(x0), _mm256_mul_pd(set(k0), a)), _mm256_mul_pd(set(k1), b));
        let z = along(x.z, c0.z, c1.z);
        let iz = _mm256_div_pd(set(1.0), z);
        let u = _mm256_mul_pd(along(x.x, c0.x, c1.x), iz);
        let v = _mm256_mul_pd(along(x.y, c0.y, c1.y), iz);
        // Lanes at or past the pattern's length take no part (the definition's `k < n`).
        let live = (((1i32 << n) - 1) >> (4 * h)) & 0xf;
        live_bits |= live << (4 * h);
        behind |= _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LE_OQ>(z, set(1e-9))) & live;
        let inside = _mm256_and_pd(
            _mm256_and_pd(_mm256_cmp_pd::<_CMP_GE_OQ>(u, lo), _mm256_cmp_pd::<_CMP_GE_OQ>(v, lo)),
            _mm256_and_pd(_mm256_cmp_pd::<_CMP_LE_OQ>(u, hi_u), _mm256_cmp_pd::<_CMP_LE_OQ>(v, hi_v)),
        );
        outside |= !_mm256_movemask_pd(inside) & live;
        us[h] = u;
        vs[h] = v;
    }
    if behind != 0 {
        return Err(ProjectionFailure::BehindCamera);
    }
    if outside != 0 {
        return Err(ProjectionFailure::OutOfImage);
    }
    // SAFETY: the CPU has AVX2 (this function's contract) and `supports` holds.
    let sampler = unsafe { Bilinear8::new(target, us, vs) };
    // SAFETY: as above.
    let channel = |c: isize| unsafe { sampler.channel(target, c) };
    // Energy-only evaluations need no gradients.
    let intensity = channel(0);
    // A clipped sample of a live lane fails the patch, as in the definition.
    if _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(intensity, _mm256_set1_ps(target.clipping))) & live_bits != 0 {
        return Err(ProjectionFailure::Clipped);
    }
    let (gx, gy) = if JAC { (channel(1), channel(2)) } else { (_mm256_setzero_ps(), _mm256_setzero_ps()) };
    let tr = &pair.transfer;
    let (scale, host_b, target_b, huber) = (set(tr.scale), set(tr.host_b), set(tr.target_b), set(cost.huber));
    // Per-pixel terms, stored lane by lane and summed pixel after pixel below.
    const TERMS: usize = 15;
    let mut terms = [[0.0f64; MAX_PATTERN]; TERMS];
    for h in 0..2 {
        let half = |x: __m256| if h == 0 { _mm256_cvtps_pd(_mm256_castps256_ps128(x)) } else { _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(x)) };
        let (s0, sgx, sgy) = (half(intensity), half(gx), half(gy));
        // SAFETY: lanes 4h..4h + 4 of eight-element arrays.
        let (ih, wh) = unsafe { (_mm256_loadu_pd(patch.intensity.as_ptr().add(4 * h)), _mm256_loadu_pd(patch.weight.as_ptr().add(4 * h))) };
        let sh = _mm256_mul_pd(scale, _mm256_sub_pd(ih, host_b));
        let r = _mm256_sub_pd(_mm256_sub_pd(s0, sh), target_b);
        // `RobustCost::evaluate`: hw = min(γ/|r|, 1) (1 where that is NaN, as f64::min),
        // energy w·hw·r·r·(2 − hw), weight w·hw.
        let abs_r = _mm256_andnot_pd(set(-0.0), r);
        let hw = _mm256_min_pd(_mm256_div_pd(huber, abs_r), set(1.0));
        let whw = _mm256_mul_pd(wh, hw);
        let e = _mm256_mul_pd(_mm256_mul_pd(_mm256_mul_pd(whw, r), r), _mm256_sub_pd(set(2.0), hw));
        let mut out = [e; TERMS];
        if JAC {
            let (wgx, wgy) = (_mm256_mul_pd(whw, sgx), _mm256_mul_pd(whw, sgy));
            let wsh = _mm256_mul_pd(whw, sh);
            out = [
                e,
                _mm256_mul_pd(wgx, sgx),
                _mm256_mul_pd(wgx, sgy),
                _mm256_mul_pd(wgy, sgy),
                _mm256_mul_pd(wgx, r),
                _mm256_mul_pd(wgy, r),
                _mm256_mul_pd(wgx, sh),
                _mm256_mul_pd(wgy, sh),
                wgx,
                wgy,
                _mm256_mul_pd(wsh, sh),
                wsh,
                whw,
                _mm256_mul_pd(wsh, r),
                _mm256_mul_pd(whw, r),
            ];
        }
        let used = if JAC { TERMS } else { 1 };
        for (t, v) in terms.iter_mut().zip(&out).take(used) {
            // SAFETY: lanes 4h..4h + 4 of an eight-element array.
            unsafe { _mm256_storeu_pd(t.as_mut_ptr().add(4 * h), *v) };
        }
    }
    // Pixel after pixel, from zero, as the definition sums (its lanes past `len` add exact
    // zeros: weight 0); only live lanes are added here, which gives the same sums.
    let sum = |t: &[f64; MAX_PATTERN]| {
        let mut s = 0.0;
        for (k, v) in t.iter().enumerate() {
            if live_bits & (1 << k) != 0 {
                s += v;
            }
        }
        s
    };
    let mut m = PatchMoments { scale: tr.scale, energy: sum(&terms[0]), ..PatchMoments::default() };
    if JAC {
        m.gg = [sum(&terms[1]), sum(&terms[2]), sum(&terms[3])];
        m.gr = [sum(&terms[4]), sum(&terms[5])];
        m.g_sh = [sum(&terms[6]), sum(&terms[7])];
        m.g = [sum(&terms[8]), sum(&terms[9])];
        m.sh_sh = sum(&terms[10]);
        m.sh = sum(&terms[11]);
        m.w = sum(&terms[12]);
        m.sh_r = sum(&terms[13]);
        m.r = sum(&terms[14]);
    }
    Ok(m)
}

/// [`super::evaluate_patch_fej`]`::<_, JAC, false>(geometry, geometry, …)` in lanes: the
/// residual and (with `JAC`) the pose, inverse-depth and affine Jacobians of every pattern
/// pixel, at the geometry the residuals are evaluated at (the initializer's alignment, which
/// ignores clipping). The
/// eight pixels are lanes of the definition's ray-form projection and of its per-pixel
/// [`super::center_jacobian`], in its operations and order; only the kind of a failure can
/// differ (a patch both behind the target and outside it reports `BehindCamera`).
///
/// # Safety
/// The CPU must have AVX2 and FMA, [`supports`] must hold for `target`, `margin ≥ 0`, and the
/// geometry's camera must have the target's size.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub unsafe fn patch_residual<const JAC: bool>(geometry: &PairGeometry, target: &ImageLevel, patch: &HostPatch, idepth: f64, transfer: &BrightnessTransfer, margin: f64) -> Result<PatchResidual, ProjectionFailure> {
    use std::arch::x86_64::*;
    let cam = &geometry.camera;
    let (r, t) = (&geometry.rotation, &geometry.translation);
    let n = patch.len;
    let set = _mm256_set1_pd;
    let du: [f64; MAX_PATTERN] = std::array::from_fn(|k| patch.offsets[k][0]);
    let dv: [f64; MAX_PATTERN] = std::array::from_fn(|k| patch.offsets[k][1]);
    let (fx, fy, cx, cy) = (set(cam.fx), set(cam.fy), set(cam.cx), set(cam.cy));
    let (lo, hi_u, hi_v) = (set(margin), set(cam.width as f64 - 1.0 - margin), set(cam.height as f64 - 1.0 - margin));
    // Per half: u, v, 1/z, un, vn.
    let mut proj = [[_mm256_setzero_pd(); 5]; 2];
    let (mut behind, mut outside) = (0i32, 0i32);
    for h in 0..2 {
        // SAFETY: lanes 4h..4h + 4 of eight-element arrays.
        let (a, b) = unsafe { (_mm256_loadu_pd(du.as_ptr().add(4 * h)), _mm256_loadu_pd(dv.as_ptr().add(4 * h))) };
        // The host pixel, its ray ((u − cx) / fx, (v − cy) / fy, 1) and q = R·ray + t·ρ, the
        // matrix product column by column as nalgebra forms it.
        let (hu, hv) = (_mm256_add_pd(set(patch.u), a), _mm256_add_pd(set(patch.v), b));
        let (rx, ry) = (_mm256_div_pd(_mm256_sub_pd(hu, cx), fx), _mm256_div_pd(_mm256_sub_pd(hv, cy), fy));
        let row = |i: usize, ti: f64| {
            let m = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(set(r[(i, 0)]), rx), _mm256_mul_pd(set(r[(i, 1)]), ry)), _mm256_mul_pd(set(r[(i, 2)]), set(1.0)));
            _mm256_add_pd(m, set(ti * idepth))
        };
        let (qx, qy, qz) = (row(0, t.x), row(1, t.y), row(2, t.z));
        // Lanes at or past the pattern's length take no part (the definition's `k < n`).
        let live = (((1i32 << n) - 1) >> (4 * h)) & 0xf;
        behind |= _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LE_OQ>(qz, set(1e-9))) & live;
        let iz = _mm256_div_pd(set(1.0), qz);
        let (un, vn) = (_mm256_mul_pd(qx, iz), _mm256_mul_pd(qy, iz));
        let u = _mm256_add_pd(_mm256_mul_pd(fx, un), cx);
        let v = _mm256_add_pd(_mm256_mul_pd(fy, vn), cy);
        let inside = _mm256_and_pd(
            _mm256_and_pd(_mm256_cmp_pd::<_CMP_GE_OQ>(u, lo), _mm256_cmp_pd::<_CMP_GE_OQ>(v, lo)),
            _mm256_and_pd(_mm256_cmp_pd::<_CMP_LE_OQ>(u, hi_u), _mm256_cmp_pd::<_CMP_LE_OQ>(v, hi_v)),
        );
        outside |= !_mm256_movemask_pd(inside) & live;
        proj[h] = [u, v, iz, un, vn];
    }
    if behind != 0 {
        return Err(ProjectionFailure::BehindCamera);
    }
    if outside != 0 {
        return Err(ProjectionFailure::OutOfImage);
    }
    // The bilinear samples of all three channels, as `patch_moments` above takes them.
    // SAFETY: the CPU has AVX2 (this function's contract) and `supports` holds.
    let sampler = unsafe { Bilinear8::new(target, [proj[0][0], proj[1][0]], [proj[0][1], proj[1][1]]) };
    // SAFETY: as above.
    let channel = |c: isize| unsafe { sampler.channel(target, c) };
    let (intensity, gx, gy) = (channel(0), channel(1), channel(2));
    let (scale, host_b, target_b) = (set(transfer.scale), set(transfer.host_b), set(transfer.target_b));
    let (tx, ty, tz, rho_h, zero) = (set(t.x), set(t.y), set(t.z), set(idepth), _mm256_setzero_pd());
    let (neg_fx, neg_fy, one) = (set(-cam.fx), set(-cam.fy), set(1.0));
    // Per pixel, lane by lane: residual, the pose (6) and inverse-depth Jacobians, the
    // gradient, the host intensity less its offset.
    const TERMS: usize = 11;
    let mut terms = [[0.0f64; MAX_PATTERN]; TERMS];
    for h in 0..2 {
        let half = |x: __m256| if h == 0 { _mm256_cvtps_pd(_mm256_castps256_ps128(x)) } else { _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(x)) };
        let (s0, sgx, sgy) = (half(intensity), half(gx), half(gy));
        let [_, _, iz, un, vn] = proj[h];
        // SAFETY: lanes 4h..4h + 4 of an eight-element array.
        let ih = unsafe { _mm256_loadu_pd(patch.intensity.as_ptr().add(4 * h)) };
        let hc = _mm256_sub_pd(ih, host_b);
        let r = _mm256_sub_pd(_mm256_sub_pd(s0, _mm256_mul_pd(scale, hc)), target_b);
        // `center_jacobian` (its 1 / max(z, 1e-9) is 1 / z here: z > 1e-9).
        let rho = _mm256_mul_pd(rho_h, iz);
        let p0 = [
            _mm256_mul_pd(fx, rho),
            zero,
            _mm256_mul_pd(_mm256_mul_pd(neg_fx, rho), un),
            _mm256_mul_pd(_mm256_mul_pd(neg_fx, un), vn),
            _mm256_mul_pd(fx, _mm256_add_pd(one, _mm256_mul_pd(un, un))),
            _mm256_mul_pd(neg_fx, vn),
        ];
        let p1 = [
            zero,
            _mm256_mul_pd(fy, rho),
            _mm256_mul_pd(_mm256_mul_pd(neg_fy, rho), vn),
            _mm256_mul_pd(neg_fy, _mm256_add_pd(one, _mm256_mul_pd(vn, vn))),
            _mm256_mul_pd(_mm256_mul_pd(fy, un), vn),
            _mm256_mul_pd(fy, un),
        ];
        let d0 = _mm256_mul_pd(_mm256_mul_pd(fx, _mm256_sub_pd(tx, _mm256_mul_pd(un, tz))), iz);
        let d1 = _mm256_mul_pd(_mm256_mul_pd(fy, _mm256_sub_pd(ty, _mm256_mul_pd(vn, tz))), iz);
        let chain = |a: __m256d, b: __m256d| _mm256_add_pd(_mm256_mul_pd(sgx, a), _mm256_mul_pd(sgy, b));
        let out = [
            r,
            chain(p0[0], p1[0]),
            chain(p0[1], p1[1]),
            chain(p0[2], p1[2]),
            chain(p0[3], p1[3]),
            chain(p0[4], p1[4]),
            chain(p0[5], p1[5]),
            chain(d0, d1),
            sgx,
            sgy,
            hc,
        ];
        for (t, v) in terms.iter_mut().zip(&out) {
            // SAFETY: lanes 4h..4h + 4 of an eight-element array.
            unsafe { _mm256_storeu_pd(t.as_mut_ptr().add(4 * h), *v) };
        }
    }
    let (mut us, mut vs, mut izs) = ([0.0f64; MAX_PATTERN], [0.0f64; MAX_PATTERN], [0.0f64; MAX_PATTERN]);
    for h in 0..2 {
        // SAFETY: lanes 4h..4h + 4 of eight-element arrays.
        unsafe {
            _mm256_storeu_pd(us.as_mut_ptr().add(4 * h), proj[h][0]);
            _mm256_storeu_pd(vs.as_mut_ptr().add(4 * h), proj[h][1]);
            _mm256_storeu_pd(izs.as_mut_ptr().add(4 * h), proj[h][2]);
        }
    }
    let mut out = PatchResidual { len: n, pixels: [PixelResidual::default(); MAX_PATTERN], jacobians: [PixelJacobian::default(); MAX_PATTERN], target_idepth: 0.0, center: [0.0; 2] };
    for k in 0..n {
        out.pixels[k] = PixelResidual { residual: terms[0][k], weight: patch.weight[k], u: us[k], v: vs[k], gradient: [terms[8][k], terms[9][k]], host_centered: terms[10][k] };
        if k == 0 || patch.offsets[k] == [0.0, 0.0] {
            out.target_idepth = idepth * izs[k];
            out.center = [us[k], vs[k]];
        }
        if !JAC {
            continue;
        }
        let sh = transfer.scale * terms[10][k];
        out.jacobians[k] = PixelJacobian {
            pose: [terms[1][k], terms[2][k], terms[3][k], terms[4][k], terms[5][k], terms[6][k]],
            idepth: terms[7][k],
            affine: [sh, transfer.scale, -sh, -1.0],
            intrinsics: [0.0; 4],
        };
    }
    Ok(out)
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::super::{evaluate_patch_fej, patch_moments_per_pixel, BrightnessTransfer, HostPatch, PairGeometry, PairProjection, PatchResidual, RobustCost, PATTERN1, PATTERN8};
    use super::*;
    use crate::camera::PinholeCamera;
    use crate::geometry::{Se3, So3};
    use crate::residual::AffineBrightness;
    use crate::testing::TestRng;

    /// A `w × h` level of smooth texture with noise: every pattern has gradients.
    fn textured_level(w: usize, h: usize, rng: &mut TestRng) -> ImageLevel {
        let intensity: Vec<f32> = (0..w * h).map(|i| (40.0 * ((i % w) as f64 * 0.31).sin() * ((i / w) as f64 * 0.17).cos() + 120.0 + rng.range(-25.0, 25.0)) as f32).collect();
        ImageLevel::from_intensities(w, h, &intensity)
    }

    /// Bit-identical to the definition (the `PatchMoments` compared with `==` field by field)
    /// over poses that keep the patches inside, push some out of the image and put some behind
    /// the target, for the 8-pixel and the 1-pixel pattern, with and without Jacobian terms, and
    /// in a target whose brighter pixels count as clipped.
    #[test]
    fn lanes_give_the_definition_bit_for_bit() {
        if !crate::cpu::has_avx2_fma() {
            return;
        }
        let (w, h) = (97usize, 61usize);
        let mut rng = TestRng::new(7);
        let level = textured_level(w, h, &mut rng);
        assert!(supports(&level));
        let mut clipped_level = level.clone();
        clipped_level.clipping = 150.0;
        let cam = PinholeCamera::new(80.0, 80.0, 48.0, 30.0, w, h).unwrap();
        let cost = RobustCost::default();
        let (mut compared, mut failures, mut clipped) = (0usize, 0usize, 0usize);
        for case in 0..60 {
            let rot = So3::exp(&(rng.vec3(1.0) * if case % 10 == 9 { 2.5 } else { 0.08 }));
            let t_th = Se3::new(rot, rng.vec3(if case % 7 == 6 { 1.5 } else { 0.2 }));
            let geom = PairGeometry::new(&t_th, &cam);
            let transfer = BrightnessTransfer::new(AffineBrightness::new(rng.range(-0.3, 0.3), rng.range(-10.0, 10.0)), 1.0, AffineBrightness::new(rng.range(-0.3, 0.3), rng.range(-10.0, 10.0)), 1.2);
            let pair = PairProjection::new(&geom, &geom, transfer, [0.0, 2.0, 4.0][case % 3]);
            for _ in 0..40 {
                let (u, v) = (rng.range(3.0, w as f64 - 4.0), rng.range(3.0, h as f64 - 4.0));
                let pattern: &[[i32; 2]] = if case % 4 == 3 { &PATTERN1 } else { &PATTERN8 };
                let Some(patch) = HostPatch::new(&level, u, v, pattern, &cost) else { continue };
                let idepth = rng.range(-0.2, 2.0);
                let level = if case % 5 == 4 { &clipped_level } else { &level };
                // SAFETY: the CPU has AVX2 and FMA (checked above) and `supports` holds.
                let (lanes_e, lanes_j) = unsafe { (patch_moments::<false>(&pair, level, &patch, idepth, &cost), patch_moments::<true>(&pair, level, &patch, idepth, &cost)) };
                let (def_e, def_j) = (patch_moments_per_pixel::<false>(&pair, level, &patch, idepth, &cost), patch_moments_per_pixel::<true>(&pair, level, &patch, idepth, &cost));
                assert_eq!(lanes_e, def_e, "energy-only, case {case}");
                assert_eq!(lanes_j, def_j, "with Jacobian terms, case {case}");
                if let Ok(m) = def_j {
                    assert_eq!(m.energy.to_bits(), lanes_j.unwrap().energy.to_bits());
                    compared += 1;
                } else {
                    failures += 1;
                    clipped += (def_j == Err(ProjectionFailure::Clipped)) as usize;
                }
            }
        }
        assert!(compared > 1000 && failures > 100 && clipped > 30, "{compared} evaluated, {failures} failed ({clipped} clipped)");
    }

    /// Every field of every pixel's residual and Jacobians the same bits as the definition's
    /// (`evaluate_patch_fej` at its own geometry, no intrinsics, with and without Jacobians),
    /// over poses that keep patches inside, push some out of the image or behind the target,
    /// with margins 0-4 and the 8-pixel and 1-pixel patterns; the failures are the definition's
    /// failures.
    #[test]
    fn patch_residual_lanes_give_the_definition_bit_for_bit() {
        if !crate::cpu::has_avx2_fma() {
            return;
        }
        let (w, h) = (97usize, 61usize);
        let mut rng = TestRng::new(11);
        let level = textured_level(w, h, &mut rng);
        let cam = PinholeCamera::new(80.0, 81.0, 48.0, 30.0, w, h).unwrap();
        let cost = RobustCost::default();
        let bits = |r: &PatchResidual| -> Vec<u64> {
            let mut v = vec![r.len as u64, r.target_idepth.to_bits(), r.center[0].to_bits(), r.center[1].to_bits()];
            for k in 0..r.len {
                let (p, j) = (&r.pixels[k], &r.jacobians[k]);
                v.extend([p.residual, p.weight, p.u, p.v, p.gradient[0], p.gradient[1], p.host_centered, j.idepth].map(f64::to_bits));
                v.extend(j.pose.iter().chain(&j.affine).chain(&j.intrinsics).map(|x| x.to_bits()));
            }
            v
        };
        let (mut compared, mut failures) = (0usize, 0usize);
        for case in 0..60 {
            let rot = So3::exp(&(rng.vec3(1.0) * if case % 10 == 9 { 2.5 } else { 0.08 }));
            let t_th = Se3::new(rot, rng.vec3(if case % 7 == 6 { 1.5 } else { 0.2 }));
            let geom = PairGeometry::new(&t_th, &cam);
            let transfer = BrightnessTransfer::new(AffineBrightness::new(rng.range(-0.3, 0.3), rng.range(-10.0, 10.0)), 1.0, AffineBrightness::new(rng.range(-0.3, 0.3), rng.range(-10.0, 10.0)), 1.2);
            let margin = [0.0, 2.0, 4.0][case % 3];
            for _ in 0..40 {
                let (u, v) = (rng.range(3.0, w as f64 - 4.0), rng.range(3.0, h as f64 - 4.0));
                let pattern: &[[i32; 2]] = if case % 4 == 3 { &PATTERN1 } else { &PATTERN8 };
                let Some(patch) = HostPatch::new(&level, u, v, pattern, &cost) else { continue };
                let idepth = rng.range(-0.2, 2.0);
                // SAFETY: the CPU has AVX2 and FMA (checked above), `supports` holds, margin ≥ 0
                // and the camera has the level's size.
                let lanes = unsafe { [patch_residual::<true>(&geom, &level, &patch, idepth, &transfer, margin), patch_residual::<false>(&geom, &level, &patch, idepth, &transfer, margin)] };
                let def = [evaluate_patch_fej::<_, true, false>(&geom, &geom, &level, &patch, idepth, &transfer, margin), evaluate_patch_fej::<_, false, false>(&geom, &geom, &level, &patch, idepth, &transfer, margin)];
                for (lanes, def) in lanes.iter().zip(&def) {
                    match (lanes, def) {
                        (Ok(a), Ok(b)) => {
                            assert_eq!(bits(a), bits(b), "case {case}");
                            compared += 1;
                        }
                        (Err(_), Err(_)) => failures += 1,
                        _ => panic!("case {case}: lanes {:?} vs definition {:?}", lanes.is_ok(), def.is_ok()),
                    }
                }
            }
        }
        assert!(compared > 1000 && failures > 100, "{compared} evaluated, {failures} failed");
    }
}
