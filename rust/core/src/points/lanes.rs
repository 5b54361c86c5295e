//! The epipolar search's energies with eight positions of the line in AVX2 lanes, bit for bit.
//!
//! A candidate's first trace after its keyframe searches up to 44 positions of an open line
//! (KITTI size), and the frame after every keyframe traces some 1500 such candidates: the
//! discrete search is most of a non-keyframe's time. Its definition,
//! [`LineSearch::energy_at`], evaluates one position at a time: eight bilinear samples, then
//! eight Huber energies summed in double precision. Here eight consecutive positions are the
//! lanes and the pattern pixels the loop, so each lane sums its own eight terms in the
//! definition's order with no horizontal step. Positions and energies are in two halves of four
//! doubles, cells and the interpolation (in single precision, as the definition's sampler) in
//! eight-wide vectors.
//!
//! Every operation is the definition's, in its order and precision (no fused multiply-add), so
//! the energies are identical to it, not merely close. Groups with a position near the border go
//! through the definition itself.

use super::LineSearch;
use crate::image::ImageLevel;

/// Whether [`energies_along`] can take this target: the CPU has AVX2 and FMA (checked once),
/// and the level's float offsets fit 32-bit integers.
#[inline]
pub fn supports(target: &ImageLevel) -> bool {
    crate::cpu::has_avx2_fma() && target.width >= 2 && target.height >= 2 && 3 * (target.width * target.height + target.width + 1) < i32::MAX as usize
}

/// [`LineSearch::energies_along`] in lanes.
///
/// # Safety
/// The CPU must have AVX2 and FMA, and [`supports`] must hold for the search's target.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub unsafe fn energies_along(search: &LineSearch, start: (f64, f64), dir: (f64, f64), step: f64, t_max: f64, out: &mut [f64]) {
    use std::arch::x86_64::*;
    let target = search.target;
    let set = _mm256_set1_pd;
    let (w, h) = (target.width as i32, target.height as i32);
    let (lo, hi_u, hi_v) = (set(search.lo), set(search.hi_u), set(search.hi_v));
    let (x_start, y_start, dx, dy) = (set(start.0), set(start.1), set(dir.0), set(dir.1));
    let (step_v, t_max_v) = (set(step), set(t_max));
    let (huber, two, sign) = (set(search.cost.huber), set(2.0), set(-0.0));
    let (max_x, max_y) = (_mm256_set1_epi32(w - 2), _mm256_set1_epi32(h - 2));
    let n = out.len();
    if n == 0 {
        return;
    }
    // Eight positions per group, two halves of four double lanes. The last group's spare lanes
    // repeat the last position (so they are inside exactly when it is) and are not stored.
    for i0 in (0..n).step_by(8) {
        let index = |l: usize| (i0 + l).min(n - 1) as f64;
        let half = |l: usize| {
            // t = min(i·step, t_max), x = start + dir·t, lane by lane as the definition.
            let t = _mm256_min_pd(_mm256_mul_pd(_mm256_set_pd(index(l + 3), index(l + 2), index(l + 1), index(l)), step_v), t_max_v);
            (_mm256_add_pd(x_start, _mm256_mul_pd(dx, t)), _mm256_add_pd(y_start, _mm256_mul_pd(dy, t)))
        };
        let count = (n - i0).min(8);
        let ((x_lo, y_lo), (x_hi, y_hi)) = (half(0), half(4));
        let inside = |x: __m256d, y: __m256d| {
            let ok = _mm256_and_pd(
                _mm256_and_pd(_mm256_cmp_pd::<_CMP_GE_OQ>(x, lo), _mm256_cmp_pd::<_CMP_GE_OQ>(y, lo)),
                _mm256_and_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(x, hi_u), _mm256_cmp_pd::<_CMP_LT_OQ>(y, hi_v)),
            );
            _mm256_movemask_pd(ok) == 0b1111
        };
        if !(inside(x_lo, y_lo) && inside(x_hi, y_hi)) {
            // Near the border: the definition, with its per-pixel checks.
            let mut xy = [[0.0f64; 4]; 4];
            // SAFETY: four doubles into each four-element array.
            unsafe {
                _mm256_storeu_pd(xy[0].as_mut_ptr(), x_lo);
                _mm256_storeu_pd(xy[1].as_mut_ptr(), x_hi);
                _mm256_storeu_pd(xy[2].as_mut_ptr(), y_lo);
                _mm256_storeu_pd(xy[3].as_mut_ptr(), y_hi);
            }
            for l in 0..count {
                out[i0 + l] = search.energy_at(xy[l / 4][l % 4], xy[2 + l / 4][l % 4]);
            }
            continue;
        }
        let (mut e_lo, mut e_hi) = (_mm256_setzero_pd(), _mm256_setzero_pd());
        for k in 0..8 {
            let [ox, oy] = search.offsets[k];
            let (u_lo, u_hi) = (_mm256_add_pd(x_lo, set(ox)), _mm256_add_pd(x_hi, set(ox)));
            let (v_lo, v_hi) = (_mm256_add_pd(y_lo, set(oy)), _mm256_add_pd(y_hi, set(oy)));
            // Bilinear cells as `ImageLevel::clamped_cell`. Every position of the group is
            // inside [lo, hi) and no offset exceeds `lo` in size, so each coordinate is in
            // [0, size − 1): truncation is the floor and the clamp to [0, size − 2] changes
            // nothing (it stays, to keep every read inside the level whatever the inputs).
            let trunc = |lo: __m256d, hi: __m256d, max: __m256i| {
                let c = _mm256_set_m128i(_mm256_cvttpd_epi32(hi), _mm256_cvttpd_epi32(lo));
                _mm256_min_epi32(_mm256_max_epi32(c, _mm256_setzero_si256()), max)
            };
            let (x0, y0) = (trunc(u_lo, u_hi, max_x), trunc(v_lo, v_hi, max_y));
            let fraction = |lo: __m256d, hi: __m256d, c: __m256i| {
                let (c_lo, c_hi) = (_mm256_castsi256_si128(c), _mm256_extracti128_si256::<1>(c));
                _mm256_set_m128(_mm256_cvtpd_ps(_mm256_sub_pd(hi, _mm256_cvtepi32_pd(c_hi))), _mm256_cvtpd_ps(_mm256_sub_pd(lo, _mm256_cvtepi32_pd(c_lo))))
            };
            let (fx, fy) = (fraction(u_lo, u_hi, x0), fraction(v_lo, v_hi, y0));
            // SAFETY: the CPU has AVX2 (this function's contract), the cells are clamped into
            // [0, w − 2] × [0, h − 2], and `supports` checked the level's offsets.
            let value = unsafe { target.cell_intensities8_avx2(x0, y0, fx, fy) };
            // `RobustCost::energy`: w·c·(2|r| − c), c = min(|r|, γ).
            let (predicted, weight) = (set(search.predicted[k]), set(search.weight[k]));
            let term = |v: __m128| {
                let r = _mm256_sub_pd(_mm256_cvtps_pd(v), predicted);
                let abs_r = _mm256_andnot_pd(sign, r);
                let c = _mm256_min_pd(abs_r, huber);
                _mm256_mul_pd(_mm256_mul_pd(weight, c), _mm256_sub_pd(_mm256_mul_pd(two, abs_r), c))
            };
            e_lo = _mm256_add_pd(e_lo, term(_mm256_castps256_ps128(value)));
            e_hi = _mm256_add_pd(e_hi, term(_mm256_extractf128_ps::<1>(value)));
        }
        let mut energies = [0.0f64; 8];
        // SAFETY: eight doubles into an eight-element array.
        unsafe {
            _mm256_storeu_pd(energies.as_mut_ptr(), e_lo);
            _mm256_storeu_pd(energies.as_mut_ptr().add(4), e_hi);
        }
        out[i0..i0 + count].copy_from_slice(&energies[..count]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::PinholeCamera;
    use crate::geometry::{Se3, So3};
    use crate::image::Pyramid;
    use crate::points::TraceProjection;
    use crate::residual::RobustCost;
    use crate::testing::render_corridor;
    use nalgebra::Vector3;

    /// Lines in every direction, from inside the image and across its border, with rotated
    /// patterns and fractional steps: the lanes give the definition's energies bit for bit.
    #[test]
    fn lanes_give_the_definition_bit_for_bit() {
        let cam = PinholeCamera::new(300.0, 300.0, 159.5, 119.5, 320, 240).unwrap();
        let (img, _) = render_corridor(&cam, &Se3::identity(), 1.0);
        let level = Pyramid::new(&img, 1);
        let target = level.level(0);
        if !supports(target) {
            eprintln!("no AVX2 + FMA here: nothing to compare");
            return;
        }
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut uniform = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut compared, mut near_border) = (0usize, 0usize);
        for case in 0..400 {
            let rotation = So3::exp(&Vector3::new(0.0, 0.0, (uniform() - 0.5) * 1.2));
            let pair = TraceProjection::new(&Se3::new(rotation, Vector3::zeros()), &cam);
            let search = LineSearch {
                target,
                offsets: &pair.offsets,
                predicted: std::array::from_fn(|_| 255.0 * uniform()),
                weight: std::array::from_fn(|_| uniform()),
                cost: RobustCost::default(),
                lo: pair.reach,
                hi_u: target.width as f64 - 1.0 - pair.reach - 1e-6,
                hi_v: target.height as f64 - 1.0 - pair.reach - 1e-6,
            };
            let start = (uniform() * 340.0 - 10.0, uniform() * 260.0 - 10.0);
            let angle = uniform() * std::f64::consts::TAU;
            let dir = (angle.cos(), angle.sin());
            let step = if case % 3 == 0 { 1.0 } else { 0.3 + 1.5 * uniform() };
            let n = 1 + (uniform() * 99.0) as usize;
            let t_max = step * (n as f64) * uniform();
            let mut lanes = vec![0.0; n];
            // SAFETY: `supports` held above.
            unsafe { energies_along(&search, start, dir, step, t_max, &mut lanes) };
            for (i, got) in lanes.iter().enumerate() {
                let t = (i as f64 * step).min(t_max);
                let want = search.energy_at(start.0 + dir.0 * t, start.1 + dir.1 * t);
                assert_eq!(got.to_bits(), want.to_bits(), "case {case}, step {i}: {got} against {want}");
                compared += 1;
                near_border += (want == 1e10) as usize;
            }
        }
        assert!(compared > 10_000 && near_border > 100, "{compared} positions compared, {near_border} outside");
    }
}
