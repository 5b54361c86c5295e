//! What this CPU can run: the hot loops have AVX2 + FMA lane versions (the build targets plain
//! x86-64), taken only where the CPU has both.

/// Whether the CPU has AVX2 and FMA (checked once).
#[inline]
pub fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *AVAILABLE.get_or_init(|| std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Call an `#[inline(always)]` function through a copy of it compiled for AVX2 and FMA where the
/// CPU has them (else as it is): its loops are then vectorized four doubles wide instead of two.
/// The result is the same bit for bit: the compiler neither fuses multiply-adds nor reorders
/// sums unasked, it only picks wider instructions for the same operations. (A closure cannot be
/// compiled so: its body is not inlined into the wide copy.)
#[macro_export]
macro_rules! wide {
    ($f:ident($($arg:expr),* $(,)?)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2,fma")]
            #[inline]
            unsafe fn wide_copy<R>(f: impl FnOnce() -> R) -> R {
                f()
            }
            if $crate::cpu::has_avx2_fma() {
                // SAFETY: the CPU has AVX2 and FMA.
                unsafe { wide_copy(|| $f($($arg),*)) }
            } else {
                $f($($arg),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $f($($arg),*)
        }
    }};
}
