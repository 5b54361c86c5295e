//! The tracker's normal equations eight reference points at a time, in single precision.
//!
//! Frame tracking evaluates every reference point of a level once per Gauss-Newton iteration:
//! the residual of eq. 4 with the single-pixel pattern, its Huber weight and its 8-vector
//! Jacobian (pose, then the affine parameters), summed into an 8×8 system. That loop is the
//! tracking thread's main cost, and in double precision one point at a time it does little per
//! instruction. Here the points are stored by component ([`ReferenceLanes`]) and processed in
//! AVX2 lanes of eight: projection, bilinear sampling (gathers of the interleaved
//! `[I, ∂I/∂x, ∂I/∂y]` level), residuals and the 36 + 8 products. As in DSO's tracker, single
//! precision is enough for one point's terms; the lane sums are kept per chunk of
//! [`CHUNK`] points (64 additions per lane) and every chunk is added to the system in double
//! precision, in chunk order, so the result does not depend on the thread count.

use rayon::prelude::*;

use super::ReferencePoint;
use crate::image::ImageLevel;
use crate::normal_equations::{NormalEquations, CHUNK};

/// One level's reference points by component, padded to a multiple of eight with points that
/// never project (their lanes add nothing).
#[derive(Debug, Clone, Default)]
pub struct ReferenceLanes {
    pub u: Vec<f32>,
    pub v: Vec<f32>,
    pub idepth: Vec<f32>,
    pub intensity: Vec<f32>,
    pub weight: Vec<f32>,
}

impl ReferenceLanes {
    pub fn new(points: &[ReferencePoint]) -> Self {
        let n = points.len().div_ceil(8) * 8;
        let column = |f: &dyn Fn(&ReferencePoint) -> f32, pad: f32| -> Vec<f32> {
            let mut c: Vec<f32> = points.iter().map(f).collect();
            c.resize(n, pad);
            c
        };
        ReferenceLanes {
            // Far outside any image: the padding fails the bounds test.
            u: column(&|p| p.u as f32, -1e6),
            v: column(&|p| p.v as f32, -1e6),
            idepth: column(&|p| p.idepth as f32, 0.0),
            intensity: column(&|p| p.intensity as f32, 0.0),
            weight: column(&|p| p.weight as f32, 0.0),
        }
    }

    pub fn len(&self) -> usize {
        self.u.len()
    }

    pub fn is_empty(&self) -> bool {
        self.u.is_empty()
    }
}

/// What one level's accumulation needs besides the points: the projection in pixel form
/// (`x = K R K⁻¹ (u, v, 1)ᵀ + K t ρ`), the image window, the brightness transfer, the robust
/// cost and the conditioning scales of the eight variables.
#[derive(Debug, Clone, Copy)]
pub struct LevelProblem {
    pub krki: [[f64; 3]; 3],
    pub kt: [f64; 3],
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub lo: f64,
    pub hi_u: f64,
    pub hi_v: f64,
    /// `I_t ≈ scale · (I_r − host_b) + target_b`.
    pub scale: f64,
    pub host_b: f64,
    pub target_b: f64,
    pub cutoff: f64,
    pub cap_energy: f64,
    pub huber: f64,
    pub scales: [f64; 8],
}

/// Whether this CPU runs the lane path (AVX2 and FMA; checked once).
pub fn available() -> bool {
    crate::cpu::has_avx2_fma()
}

/// Whether [`accumulate`] can take this level: the CPU has the lanes, the projection window
/// keeps every bilinear cell inside the level, and the level's float offsets fit the gathers'
/// 32-bit indices.
pub fn supports(target: &ImageLevel, problem: &LevelProblem) -> bool {
    available()
        && target.width >= 2
        && target.height >= 2
        && problem.lo >= 0.0
        && problem.hi_u <= (target.width - 1) as f64
        && problem.hi_v <= (target.height - 1) as f64
        && 3 * (target.width * target.height + target.width + 1) < i32::MAX as usize
}

/// The level's normal equations (upper triangle filled; the caller symmetrizes). Panics
/// unless [`supports`] holds.
pub fn accumulate(lanes: &ReferenceLanes, target: &ImageLevel, problem: &LevelProblem, parallel: bool) -> NormalEquations<8> {
    assert!(supports(target, problem), "the lane path does not support this level");
    let chunks = lanes.len().div_ceil(CHUNK);
    let chunk = |c: usize| {
        let range = c * CHUNK..((c + 1) * CHUNK).min(lanes.len());
        #[cfg(target_arch = "x86_64")]
        // SAFETY: AVX2 and FMA are present (asserted above); the range is a multiple of eight
        // inside the lanes; the bounds test above keeps every gathered pixel inside the level.
        unsafe {
            accumulate_avx2(lanes, range, target, problem)
        }
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!("{range:?}")
    };
    let parts: Vec<NormalEquations<8>> = if parallel && chunks > 1 { (0..chunks).into_par_iter().map(chunk).collect() } else { (0..chunks).map(chunk).collect() };
    parts.iter().fold(NormalEquations::default(), |acc, p| acc.merge(p))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2(lanes: &ReferenceLanes, range: std::ops::Range<usize>, target: &ImageLevel, q: &LevelProblem) -> NormalEquations<8> {
    use std::arch::x86_64::*;
    let splat = |x: f64| _mm256_set1_ps(x as f32);
    let r = q.krki;
    let (r00, r01, r02, r10, r11, r12, r20, r21, r22) = (splat(r[0][0]), splat(r[0][1]), splat(r[0][2]), splat(r[1][0]), splat(r[1][1]), splat(r[1][2]), splat(r[2][0]), splat(r[2][1]), splat(r[2][2]));
    let (kt0, kt1, kt2) = (splat(q.kt[0]), splat(q.kt[1]), splat(q.kt[2]));
    let (fx, fy, cx, cy, ifx, ify) = (splat(q.fx), splat(q.fy), splat(q.cx), splat(q.cy), splat(1.0 / q.fx), splat(1.0 / q.fy));
    let (lo, hi_u, hi_v) = (splat(q.lo), splat(q.hi_u), splat(q.hi_v));
    let (scale, host_b, offset) = (splat(q.scale), splat(q.host_b), splat(q.target_b - q.scale * q.host_b));
    let (cutoff, cap, huber) = (splat(q.cutoff), splat(q.cap_energy), splat(q.huber));
    let clipping = _mm256_set1_ps(target.clipping);
    let s: [__m256; 8] = std::array::from_fn(|k| splat(q.scales[k]));
    let (one, two, zero, min_z) = (_mm256_set1_ps(1.0), _mm256_set1_ps(2.0), _mm256_setzero_ps(), _mm256_set1_ps(1e-9));
    let sign = _mm256_set1_ps(-0.0);
    let stride = _mm256_set1_epi32(3 * target.width as i32);
    let (right, below, below_right) = (3, 3 * target.width as i32, 3 * target.width as i32 + 3);
    let base = target.data.as_ptr() as *const f32;
    // Lane sums: the upper triangle of H row by row (36), g (8), the energy.
    let mut h = [zero; 36];
    let mut g = [zero; 8];
    let mut energy = zero;
    let (mut terms, mut saturated) = (0usize, 0usize);
    let mut i = range.start;
    while i < range.end {
        // SAFETY: i + 8 ≤ range.end ≤ lanes.len() for every column.
        let (u, v, id, ir, w) = unsafe {
            (
                _mm256_loadu_ps(lanes.u.as_ptr().add(i)),
                _mm256_loadu_ps(lanes.v.as_ptr().add(i)),
                _mm256_loadu_ps(lanes.idepth.as_ptr().add(i)),
                _mm256_loadu_ps(lanes.intensity.as_ptr().add(i)),
                _mm256_loadu_ps(lanes.weight.as_ptr().add(i)),
            )
        };
        i += 8;
        let x = _mm256_fmadd_ps(kt0, id, _mm256_fmadd_ps(r01, v, _mm256_fmadd_ps(r00, u, r02)));
        let y = _mm256_fmadd_ps(kt1, id, _mm256_fmadd_ps(r11, v, _mm256_fmadd_ps(r10, u, r12)));
        let z = _mm256_fmadd_ps(kt2, id, _mm256_fmadd_ps(r21, v, _mm256_fmadd_ps(r20, u, r22)));
        let iz = _mm256_div_ps(one, z);
        let (pu, pv) = (_mm256_mul_ps(x, iz), _mm256_mul_ps(y, iz));
        let inside = _mm256_and_ps(
            _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(z, min_z), _mm256_and_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(pu, lo), _mm256_cmp_ps::<_CMP_GE_OQ>(pv, lo))),
            _mm256_and_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(pu, hi_u), _mm256_cmp_ps::<_CMP_LE_OQ>(pv, hi_v)),
        );
        let live = _mm256_movemask_ps(inside);
        if live == 0 {
            continue;
        }
        // Lanes outside read pixel 0 (their coordinates are replaced before the cell is taken).
        let (pu, pv) = (_mm256_and_ps(pu, inside), _mm256_and_ps(pv, inside));
        let (x0, y0) = (_mm256_cvttps_epi32(pu), _mm256_cvttps_epi32(pv));
        let (fxr, fyr) = (_mm256_sub_ps(pu, _mm256_cvtepi32_ps(x0)), _mm256_sub_ps(pv, _mm256_cvtepi32_ps(y0)));
        let cell = _mm256_add_epi32(_mm256_mullo_epi32(y0, stride), _mm256_add_epi32(x0, _mm256_add_epi32(x0, x0)));
        let w11 = _mm256_mul_ps(fxr, fyr);
        let w10 = _mm256_sub_ps(fxr, w11);
        let w01 = _mm256_sub_ps(fyr, w11);
        let w00 = _mm256_add_ps(_mm256_sub_ps(_mm256_sub_ps(one, fxr), fyr), w11);
        // SAFETY: a live lane's cell has x0 ≤ width − 2 and y0 ≤ height − 2 (hi_u, hi_v), so
        // its four pixels and their three channels are inside the level; the others read pixel 0.
        let channel = |c: usize| unsafe {
            let p = base.add(c);
            let a = _mm256_i32gather_ps::<4>(p, cell);
            let b = _mm256_i32gather_ps::<4>(p.offset(right as isize), cell);
            let cc = _mm256_i32gather_ps::<4>(p.offset(below as isize), cell);
            let d = _mm256_i32gather_ps::<4>(p.offset(below_right as isize), cell);
            _mm256_fmadd_ps(w11, d, _mm256_fmadd_ps(w01, cc, _mm256_fmadd_ps(w10, b, _mm256_mul_ps(w00, a))))
        };
        let (intensity, gx, gy) = (channel(0), channel(1), channel(2));
        // Clipped samples are left out like projections outside the image.
        let inside = _mm256_andnot_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(intensity, clipping), inside);
        let live = _mm256_movemask_ps(inside);
        let residual = _mm256_sub_ps(intensity, _mm256_fmadd_ps(scale, ir, offset));
        let abs_r = _mm256_andnot_ps(sign, residual);
        let over = _mm256_and_ps(inside, _mm256_cmp_ps::<_CMP_GT_OQ>(abs_r, cutoff));
        let inlier = _mm256_andnot_ps(over, inside);
        let over_mask = _mm256_movemask_ps(over);
        terms += live.count_ones() as usize;
        saturated += over_mask.count_ones() as usize;
        energy = _mm256_add_ps(energy, _mm256_and_ps(over, _mm256_mul_ps(cap, w)));
        let inlier_mask = _mm256_movemask_ps(inlier);
        if inlier_mask == 0 {
            continue;
        }
        // Huber: min(1, γ/|r|); the energy w·hw·r²·(2 − hw), the normal-equation weight w·hw.
        let hw = _mm256_min_ps(one, _mm256_div_ps(huber, abs_r));
        let wt = _mm256_and_ps(inlier, _mm256_mul_ps(w, hw));
        let r2 = _mm256_mul_ps(residual, residual);
        energy = _mm256_fmadd_ps(_mm256_mul_ps(wt, r2), _mm256_sub_ps(two, hw), energy);
        let residual = _mm256_and_ps(inlier, residual);
        let (gxs, gys) = (_mm256_mul_ps(gx, fx), _mm256_mul_ps(gy, fy));
        let (un, vn) = (_mm256_mul_ps(_mm256_sub_ps(pu, cx), ifx), _mm256_mul_ps(_mm256_sub_ps(pv, cy), ify));
        // Masked: a lane that does not project may have an infinite 1/z.
        let rho = _mm256_and_ps(inside, _mm256_mul_ps(id, iz));
        let j: [__m256; 8] = [
            _mm256_mul_ps(_mm256_mul_ps(gxs, rho), s[0]),
            _mm256_mul_ps(_mm256_mul_ps(gys, rho), s[1]),
            _mm256_mul_ps(_mm256_xor_ps(sign, _mm256_mul_ps(_mm256_fmadd_ps(gxs, un, _mm256_mul_ps(gys, vn)), rho)), s[2]),
            _mm256_mul_ps(_mm256_xor_ps(sign, _mm256_fmadd_ps(_mm256_mul_ps(gxs, un), vn, _mm256_mul_ps(gys, _mm256_fmadd_ps(vn, vn, one)))), s[3]),
            _mm256_mul_ps(_mm256_fmadd_ps(gxs, _mm256_fmadd_ps(un, un, one), _mm256_mul_ps(_mm256_mul_ps(gys, un), vn)), s[4]),
            _mm256_mul_ps(_mm256_fmsub_ps(gys, un, _mm256_mul_ps(gxs, vn)), s[5]),
            _mm256_mul_ps(_mm256_xor_ps(sign, _mm256_mul_ps(scale, _mm256_sub_ps(ir, host_b))), s[6]),
            _mm256_xor_ps(sign, s[7]),
        ];
        let mut k = 0;
        for a in 0..8 {
            let wj = _mm256_mul_ps(wt, j[a]);
            g[a] = _mm256_fmadd_ps(wj, residual, g[a]);
            for jb in &j[a..] {
                h[k] = _mm256_fmadd_ps(wj, *jb, h[k]);
                k += 1;
            }
        }
    }
    let total = |x: __m256| -> f64 {
        let mut l = [0.0f32; 8];
        // SAFETY: eight floats into an eight-float array.
        unsafe { _mm256_storeu_ps(l.as_mut_ptr(), x) };
        l.iter().map(|&v| v as f64).sum()
    };
    let mut ne = NormalEquations::<8>::default();
    let mut k = 0;
    for a in 0..8 {
        ne.gradient[a] = total(g[a]);
        for b in a..8 {
            ne.hessian[(a, b)] = total(h[k]);
            k += 1;
        }
    }
    ne.energy = total(energy);
    ne.terms = terms;
    ne.saturated = saturated;
    ne
}
