//! Fixed-size normal-equation accumulators and the deterministic parallel reduction used by every
//! Gauss-Newton step of the tracker and the window optimizer.
//!
//! Parallel sums of floating-point numbers depend on the order of additions. To get bit-identical
//! results whatever the number of threads, work is cut into fixed-size chunks, each chunk is
//! accumulated on its own, and the chunk results are added in chunk order.

use nalgebra::{SMatrix, SVector};
use rayon::prelude::*;

/// `H = Σ w JᵀJ`, `g = Σ w Jᵀ r` for an N-parameter problem, plus energy bookkeeping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalEquations<const N: usize> {
    pub hessian: SMatrix<f64, N, N>,
    pub gradient: SVector<f64, N>,
    /// Robust energy of all terms (saturated ones at their cap).
    pub energy: f64,
    /// Number of residual terms in `energy`.
    pub terms: usize,
    /// Terms above the saturation cutoff.
    pub saturated: usize,
}

impl<const N: usize> Default for NormalEquations<N> {
    fn default() -> Self {
        NormalEquations { hessian: SMatrix::zeros(), gradient: SVector::zeros(), energy: 0.0, terms: 0, saturated: 0 }
    }
}

impl<const N: usize> NormalEquations<N> {
    /// Add one residual `r` with Jacobian row `j` and weight `w` (upper triangle only; call
    /// [`NormalEquations::symmetrize`] after the last addition).
    #[inline]
    pub fn add(&mut self, j: &[f64; N], r: f64, w: f64) {
        for a in 0..N {
            let wa = w * j[a];
            self.gradient[a] += wa * r;
            for b in a..N {
                self.hessian[(a, b)] += wa * j[b];
            }
        }
    }

    /// Mirror the upper triangle into the lower one.
    pub fn symmetrize(&mut self) {
        for a in 0..N {
            for b in 0..a {
                self.hessian[(a, b)] = self.hessian[(b, a)];
            }
        }
    }

    pub fn merge(mut self, other: &Self) -> Self {
        self.hessian += other.hessian;
        self.gradient += other.gradient;
        self.energy += other.energy;
        self.terms += other.terms;
        self.saturated += other.saturated;
        self
    }

    /// Mean energy per term (∞ when there are no terms).
    pub fn mean_energy(&self) -> f64 {
        if self.terms == 0 {
            f64::INFINITY
        } else {
            self.energy / self.terms as f64
        }
    }
}

impl NormalEquations<8> {
    /// [`NormalEquations::add`] for the tracker's 8 parameters: the same products and sums in
    /// the same order (bit-identical results), four entries at a time where the CPU has AVX.
    #[inline]
    pub fn add_row(&mut self, j: &[f64; 8], r: f64, w: f64) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU supports AVX (checked just above).
            unsafe { self.add_row_avx(j, r, w) };
            return;
        }
        self.add(j, r, w);
    }

    /// Column `b` of the upper triangle gets `(w j_a) j_b` for the rows `a ≤ b`, in lanes of
    /// four rows; a lane group that straddles the diagonal also fills entries below it, which
    /// [`NormalEquations::symmetrize`] overwrites. Separate multiplies and adds (no FMA), as
    /// in the scalar form.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn add_row_avx(&mut self, j: &[f64; 8], r: f64, w: f64) {
        use std::arch::x86_64::*;
        let h = self.hessian.as_mut_slice().as_mut_ptr();
        let g = self.gradient.as_mut_slice().as_mut_ptr();
        // SAFETY (for the pointer arithmetic below): the hessian is 64 contiguous f64
        // (column-major 8×8), the gradient 8; the largest index touched is 63, resp. 7.
        unsafe {
            let wv = _mm256_set1_pd(w);
            let wj = [_mm256_mul_pd(wv, _mm256_loadu_pd(j.as_ptr())), _mm256_mul_pd(wv, _mm256_loadu_pd(j.as_ptr().add(4)))];
            let rv = _mm256_set1_pd(r);
            for (q, wjq) in wj.iter().enumerate() {
                let gq = g.add(4 * q);
                _mm256_storeu_pd(gq, _mm256_add_pd(_mm256_loadu_pd(gq), _mm256_mul_pd(*wjq, rv)));
            }
            for b in 0..8 {
                let jb = _mm256_set1_pd(j[b]);
                for (q, wjq) in wj.iter().enumerate().take(b / 4 + 1) {
                    let hq = h.add(8 * b + 4 * q);
                    _mm256_storeu_pd(hq, _mm256_add_pd(_mm256_loadu_pd(hq), _mm256_mul_pd(*wjq, jb)));
                }
            }
        }
    }
}

/// Items per chunk of the deterministic reduction.
pub const CHUNK: usize = 512;

/// Map fixed-size chunks of `items` to partial results (in parallel when `parallel`) and combine
/// them in chunk order: the result does not depend on the number of threads.
pub fn chunked_reduce<T, A, F, M>(items: &[T], parallel: bool, identity: A, fold: F, merge: M) -> A
where
    T: Sync,
    A: Send + Sync + Clone,
    F: Fn(&mut A, &T) + Sync,
    M: Fn(A, &A) -> A,
{
    let partial = |chunk: &[T]| {
        let mut acc = identity.clone();
        for item in chunk {
            fold(&mut acc, item);
        }
        acc
    };
    let parts: Vec<A> = if parallel && items.len() > CHUNK {
        items.par_chunks(CHUNK).map(partial).collect()
    } else {
        items.chunks(CHUNK).map(partial).collect()
    };
    parts.iter().fold(identity.clone(), |acc, p| merge(acc, p))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accumulation_matches_dense_products() {
        let mut ne = NormalEquations::<3>::default();
        let rows = [([1.0, 2.0, 3.0], 0.5, 2.0), ([0.0, -1.0, 4.0], -1.5, 0.5), ([2.0, 0.5, -1.0], 3.0, 1.0)];
        let mut h = SMatrix::<f64, 3, 3>::zeros();
        let mut g = SVector::<f64, 3>::zeros();
        for (j, r, w) in rows {
            ne.add(&j, r, w);
            let jv = SVector::<f64, 3>::from_column_slice(&j);
            h += jv * jv.transpose() * w;
            g += jv * (w * r);
        }
        ne.symmetrize();
        assert!((ne.hessian - h).abs().max() < 1e-12);
        assert!((ne.gradient - g).abs().max() < 1e-12);
    }

    #[test]
    fn add_row_equals_add_bit_for_bit() {
        let (mut a, mut b) = (NormalEquations::<8>::default(), NormalEquations::<8>::default());
        let mut x = 0.318f64;
        for i in 0..200 {
            let mut j = [0.0; 8];
            for v in &mut j {
                x = (x * 7.13 + 0.271).fract();
                *v = (x - 0.5) * 10f64.powi((i % 7) as i32 - 3);
            }
            let (r, w) = (x - 0.3, 0.5 + x);
            a.add(&j, r, w);
            b.add_row(&j, r, w);
        }
        a.symmetrize();
        b.symmetrize();
        assert!(a.hessian.iter().zip(b.hessian.iter()).all(|(p, q)| p.to_bits() == q.to_bits()));
        assert!(a.gradient.iter().zip(b.gradient.iter()).all(|(p, q)| p.to_bits() == q.to_bits()));
    }

    #[test]
    fn chunked_reduction_is_independent_of_parallelism() {
        let items: Vec<f64> = (0..10_000).map(|i| ((i * 7919) % 1000) as f64 * 1e-3 + 1e-9 * i as f64).collect();
        let sum = |parallel| chunked_reduce(&items, parallel, 0.0f64, |a, x| *a += x.sin(), |a, b| a + b);
        let serial = sum(false);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let parallel = pool.install(|| sum(true));
        assert_eq!(serial.to_bits(), parallel.to_bits());
    }
}
