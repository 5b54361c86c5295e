//! Grayscale float images, their pyramids and gradients, and bilinear sampling.
//!
//! Intensities are in the 0..255 range of 8-bit images (the photometric thresholds of DSO, such
//! as the Huber width 9, are in these units). Gradients are central differences,
//! `∂I/∂x (x, y) = (I(x+1, y) − I(x−1, y)) / 2`, and zero on the one-pixel border.

use std::sync::{Arc, Mutex};

use rayon::prelude::*;

use crate::error::{Error, Result};

/// A row-major single-channel f32 image.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Image {
    /// An image from row-major data; every value must be finite.
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::input(format!("image must not be empty (got {width}x{height})")));
        }
        if data.len() != width * height {
            return Err(Error::input(format!(
                "image data has {} values but {width}x{height} needs {}",
                data.len(),
                width * height
            )));
        }
        // NaN and ±inf are the values whose exponent bits are all set. Or-ing that test over
        // the pixels vectorizes (every frame pays for this check; a search for the first one
        // does not); the position is looked up only when there is one.
        const EXPONENT: u32 = 0x7f80_0000;
        if data.iter().fold(false, |any, v| any | (v.to_bits() & EXPONENT == EXPONENT)) {
            let i = data.iter().position(|v| !v.is_finite()).unwrap_or(0);
            return Err(Error::input(format!(
                "image contains NaN or infinity (first at row {}, column {})",
                i / width,
                i % width
            )));
        }
        Ok(Image { width, height, data })
    }

    /// An image from 8-bit data.
    pub fn from_u8(width: usize, height: usize, data: &[u8]) -> Result<Self> {
        Image::new(width, height, data.iter().map(|&v| v as f32).collect())
    }

    pub fn from_fn(width: usize, height: usize, f: impl Fn(usize, usize) -> f32) -> Self {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Image { width, height, data }
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Half resolution by averaging 2×2 blocks (an odd last row or column is dropped).
    pub fn downsample(&self) -> Image {
        let (w, h) = (self.width / 2, self.height / 2);
        let src = &self.data;
        let sw = self.width;
        Image::from_fn(w, h, |x, y| {
            let i = 2 * y * sw + 2 * x;
            0.25 * (src[i] + src[i + 1] + src[i + sw] + src[i + sw + 1])
        })
    }

    /// Central-difference gradients `(gx, gy)`, zero on the border.
    pub fn gradients(&self) -> (Vec<f32>, Vec<f32>) {
        let (w, h) = (self.width, self.height);
        let mut gx = vec![0.0f32; w * h];
        let mut gy = vec![0.0f32; w * h];
        if w < 3 || h < 3 {
            return (gx, gy);
        }
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let i = y * w + x;
                gx[i] = 0.5 * (self.data[i + 1] - self.data[i - 1]);
                gy[i] = 0.5 * (self.data[i + w] - self.data[i - w]);
            }
        }
        (gx, gy)
    }
}

/// One pyramid level: intensity and gradients interleaved as `[I, ∂I/∂x, ∂I/∂y]` per pixel, so a
/// bilinear lookup touches four contiguous triples.
#[derive(Debug, Clone)]
pub struct ImageLevel {
    pub width: usize,
    pub height: usize,
    pub data: Vec<[f32; 3]>,
    /// Samples at or above this intensity are clipped (overexposed) and carry no brightness
    /// information: photometric residuals leave them out (infinity: none is).
    pub clipping: f32,
}

impl ImageLevel {
    pub fn from_image(img: &Image) -> Self {
        Self::from_intensities(img.width, img.height, &img.data)
    }

    /// A level from row-major intensities: `[I, ∂I/∂x, ∂I/∂y]` in one pass (central
    /// differences, zero on the one-pixel border, as [`Image::gradients`]).
    pub fn from_intensities(width: usize, height: usize, intensity: &[f32]) -> Self {
        Self::from_intensities_in(width, height, intensity, None)
    }

    /// [`Self::from_intensities`], written into a recycled buffer when `pool` has one of this
    /// size (see [`LevelPool`]).
    pub fn from_intensities_in(width: usize, height: usize, intensity: &[f32], pool: Option<&LevelPool>) -> Self {
        assert_eq!(intensity.len(), width * height, "intensities do not match the level size");
        let mut data: Vec<[f32; 3]> = pool.and_then(|p| p.take(width * height)).unwrap_or_else(|| vec![[0.0; 3]; width * height]);
        // Every value is written below (a recycled buffer holds an older frame's).
        let fill_row = |(y, out): (usize, &mut [[f32; 3]])| crate::wide!(level_row(intensity, width, height, y, out));
        // Rows in parallel for full-size levels (every frame pays for level 0; small levels are
        // not worth a task), and only on a worker of the caller's pool: with concurrent mapping
        // the tracking thread is outside it and the other core is the mapper's.
        if width * height >= 1 << 16 && rayon::current_thread_index().is_some() {
            data.par_chunks_mut(width).enumerate().with_min_len(8).for_each(fill_row);
        } else {
            data.chunks_mut(width).enumerate().for_each(fill_row);
        }
        ImageLevel { width, height, data, clipping: f32::INFINITY }
    }

    /// The next coarser level: 2×2 block means of this level's intensities (an odd last row or
    /// column is dropped), with their gradients.
    pub fn downsampled(&self) -> ImageLevel {
        let intensity: Vec<f32> = self.data.iter().map(|d| d[0]).collect();
        let mut coarse = ImageLevel::from_intensities(self.width / 2, self.height / 2, &block_means(&intensity, self.width, self.height));
        coarse.clipping = self.clipping;
        coarse
    }

    #[inline]
    pub fn intensity(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x][0]
    }

    /// True when an intensity (a pixel's or an interpolated one) is clipped at this level.
    #[inline]
    pub fn is_clipped(&self, intensity: f64) -> bool {
        intensity >= self.clipping as f64
    }

    /// Squared gradient magnitude at an integer pixel.
    #[inline]
    pub fn gradient_sq(&self, x: usize, y: usize) -> f32 {
        let d = self.data[y * self.width + x];
        d[1] * d[1] + d[2] * d[2]
    }

    /// The intensity channel as an image.
    pub fn to_image(&self) -> Image {
        Image { width: self.width, height: self.height, data: self.data.iter().map(|d| d[0]).collect() }
    }

    /// True when (u, v) can be sampled bilinearly (all four neighbours exist).
    #[inline]
    pub fn can_sample(&self, u: f64, v: f64) -> bool {
        u >= 0.0 && v >= 0.0 && u < (self.width - 1) as f64 && v < (self.height - 1) as f64
    }

    /// Bilinear interpolation of `[I, ∂I/∂x, ∂I/∂y]` at (u, v); `None` outside the image.
    #[inline]
    pub fn sample(&self, u: f64, v: f64) -> Option<[f64; 3]> {
        if self.can_sample(u, v) {
            Some(self.sample_unchecked(u, v))
        } else {
            None
        }
    }

    /// The top-left pixel index of the bilinear cell of (u, v), clamped into the image, and
    /// the fractions within it. Truncation is the floor for u, v ≥ 0 (no libm call in the
    /// hottest functions of the tracker); through i64 it is one conversion instruction. The
    /// clamp costs two conditional moves and keeps the cell inside for any input:
    /// x0 ≤ w − 2 and y0 ≤ h − 2, so i + w + 1 ≤ (h − 1)·w − 1 < w·h = data.len().
    #[inline]
    fn clamped_cell(&self, u: f64, v: f64) -> (usize, f32, f32) {
        let (w, h) = (self.width, self.height);
        let x0 = (u as i64).clamp(0, w as i64 - 2) as usize;
        let y0 = (v as i64).clamp(0, h as i64 - 2) as usize;
        let i = y0 * w + x0;
        debug_assert!(w >= 2 && h >= 2 && i + w + 1 < self.data.len());
        (i, (u - x0 as f64) as f32, (v - y0 as f64) as f32)
    }

    /// Bilinear interpolation without the bounds check; the caller guarantees
    /// `0 ≤ u < width − 1` and `0 ≤ v < height − 1` (other positions are clamped into the
    /// image, never read out of bounds).
    #[inline]
    pub fn sample_unchecked(&self, u: f64, v: f64) -> [f64; 3] {
        let (i, fx, fy) = self.clamped_cell(u, v);
        let w11 = fx * fy;
        let w10 = fx - w11;
        let w01 = fy - w11;
        let w00 = 1.0 - fx - fy + w11;
        #[cfg(target_arch = "x86_64")]
        {
            // The three channels of the four neighbours in SSE lanes (SSE2 is part of x86-64):
            // the same products and sums, in the same order, as the scalar form below.
            use std::arch::x86_64::*;
            let p = self.data.as_ptr() as *const f32;
            let w = self.width;
            // SAFETY: `clamped_cell` keeps i + w + 1 < data.len(). A 16-byte load at a pixel
            // reads its 3 floats and the next pixel's first, which exists for i and i + w; the
            // right-hand neighbours are loaded from one float before them (the left pixel's
            // last) and rotated into place, so no load passes the end of the level.
            unsafe {
                let left = |k: usize| _mm_loadu_ps(p.add(3 * k));
                let right = |k: usize| {
                    let x = _mm_loadu_ps(p.add(3 * k - 1));
                    _mm_shuffle_ps::<0b00_11_10_01>(x, x)
                };
                let top = _mm_add_ps(_mm_mul_ps(_mm_set1_ps(w00), left(i)), _mm_mul_ps(_mm_set1_ps(w10), right(i + 1)));
                let all = _mm_add_ps(_mm_add_ps(top, _mm_mul_ps(_mm_set1_ps(w01), left(i + w))), _mm_mul_ps(_mm_set1_ps(w11), right(i + w + 1)));
                let mut lo = [0.0f64; 2];
                _mm_storeu_pd(lo.as_mut_ptr(), _mm_cvtps_pd(all));
                [lo[0], lo[1], _mm_cvtss_f32(_mm_movehl_ps(all, all)) as f64]
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let w = self.width;
            // SAFETY: `clamped_cell` keeps i + w + 1 < data.len().
            let (a, b, c, d) = unsafe {
                (*self.data.get_unchecked(i), *self.data.get_unchecked(i + 1), *self.data.get_unchecked(i + w), *self.data.get_unchecked(i + w + 1))
            };
            let mut out = [0.0; 3];
            for k in 0..3 {
                out[k] = (w00 * a[k] + w10 * b[k] + w01 * c[k] + w11 * d[k]) as f64;
            }
            out
        }
    }

    /// Bilinear interpolation of the intensity alone, without the bounds check (as
    /// [`Self::sample_unchecked`]: positions outside are clamped, never read out of bounds).
    #[inline]
    pub fn intensity_unchecked(&self, u: f64, v: f64) -> f32 {
        let (i, fx, fy) = self.clamped_cell(u, v);
        let w = self.width;
        // SAFETY: `clamped_cell` keeps i + w + 1 < data.len().
        let (a, b, c, d) = unsafe {
            (self.data.get_unchecked(i)[0], self.data.get_unchecked(i + 1)[0], self.data.get_unchecked(i + w)[0], self.data.get_unchecked(i + w + 1)[0])
        };
        let top = a + fx * (b - a);
        let bottom = c + fx * (d - c);
        top + fy * (bottom - top)
    }

    /// [`Self::intensity_unchecked`] at eight positions (a residual pattern): the same
    /// arithmetic per position, so the same values, in AVX2 lanes where the CPU has them.
    #[inline]
    pub fn intensities8_unchecked(&self, us: &[f64; 8], vs: &[f64; 8]) -> [f32; 8] {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && 3 * (self.data.len() + self.width + 1) < i32::MAX as usize {
            // SAFETY: the CPU has AVX2 (checked), and every float index fits in an i32.
            return unsafe { self.intensities8_avx2(us, vs) };
        }
        std::array::from_fn(|k| self.intensity_unchecked(us[k], vs[k]))
    }

    /// The lanes of [`Self::intensities8_unchecked`]. Cells as in `clamped_cell`: the
    /// coordinate is first clamped to [−1, 2³⁰] (which leaves the clamped cell of every input,
    /// NaN and infinities included, unchanged) so that truncation to i32 cannot overflow.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn intensities8_avx2(&self, us: &[f64; 8], vs: &[f64; 8]) -> [f32; 8] {
        use std::arch::x86_64::*;
        let cells = |c: &[f64; 8], max: i32| -> (__m256i, __m256) {
            let half = |p: *const f64| {
                // SAFETY: `p` points at four of the eight coordinates.
                let x = unsafe { _mm256_loadu_pd(p) };
                let x0 = _mm256_cvttpd_epi32(_mm256_min_pd(_mm256_max_pd(x, _mm256_set1_pd(-1.0)), _mm256_set1_pd(1073741824.0)));
                let x0 = _mm_min_epi32(_mm_max_epi32(x0, _mm_setzero_si128()), _mm_set1_epi32(max));
                (x0, _mm256_cvtpd_ps(_mm256_sub_pd(x, _mm256_cvtepi32_pd(x0))))
            };
            let (lo, flo) = half(c.as_ptr());
            // SAFETY: the second half of the eight.
            let (hi, fhi) = half(unsafe { c.as_ptr().add(4) });
            (_mm256_set_m128i(hi, lo), _mm256_set_m128(fhi, flo))
        };
        let (w, h) = (self.width as i32, self.height as i32);
        let (x0, fx) = cells(us, w - 2);
        let (y0, fy) = cells(vs, h - 2);
        // SAFETY: the CPU has AVX2 (this function's contract), and the cells are clamped into
        // [0, w − 2] × [0, h − 2].
        let v = unsafe { self.cell_intensities8_avx2(x0, y0, fx, fy) };
        let mut out = [0.0f32; 8];
        // SAFETY: eight floats.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) };
        out
    }

    /// The bilinear intensities of eight cells in AVX2 lanes, each as
    /// [`Self::intensity_unchecked`] computes it: `x0`, `y0` the cells' top-left pixels, `fx`,
    /// `fy` the fractions within them. The four neighbours come by plain loads, not gathers
    /// (which are slow on some CPUs): a 16-byte load at a pixel's intensity reads
    /// `[I, ∂I/∂x, ∂I/∂y]` and the right neighbour's I, so one load per row of a cell gives both
    /// of that row's values.
    ///
    /// # Safety
    /// The CPU must have AVX2; every cell must lie in `[0, w − 2] × [0, h − 2]`, and the level's
    /// float offsets must fit an i32.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline]
    pub(crate) unsafe fn cell_intensities8_avx2(&self, x0: std::arch::x86_64::__m256i, y0: std::arch::x86_64::__m256i, fx: std::arch::x86_64::__m256, fy: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
        use std::arch::x86_64::*;
        // Float index of each cell's top-left intensity.
        let i = _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(y0, _mm256_set1_epi32(self.width as i32)), x0), _mm256_set1_epi32(3));
        let p = self.data.as_ptr() as *const f32;
        let mut at = [0i32; 8];
        // SAFETY: eight i32 into an eight-element array.
        unsafe { _mm256_storeu_si256(at.as_mut_ptr() as *mut __m256i, i) };
        let below = 3 * self.width;
        // SAFETY: the cell's top-left and bottom-left pixels and their right neighbours are
        // inside the level (the contract), so both 4-float loads stay inside it.
        let rows = |k: usize| unsafe {
            let q = p.add(at[k] as usize);
            (_mm_loadu_ps(q), _mm_loadu_ps(q.add(below)))
        };
        // Lanes 0 and 3 of four pixels' loads → ([left ×4], [right ×4]).
        let split = |r0: __m128, r1: __m128, r2: __m128, r3: __m128| {
            let (u01, u23) = (_mm_shuffle_ps::<0b11_00_11_00>(r0, r1), _mm_shuffle_ps::<0b11_00_11_00>(r2, r3));
            (_mm_shuffle_ps::<0b10_00_10_00>(u01, u23), _mm_shuffle_ps::<0b11_01_11_01>(u01, u23))
        };
        let (r0, r1, r2, r3, r4, r5, r6, r7) = (rows(0), rows(1), rows(2), rows(3), rows(4), rows(5), rows(6), rows(7));
        let ((a_lo, b_lo), (a_hi, b_hi)) = (split(r0.0, r1.0, r2.0, r3.0), split(r4.0, r5.0, r6.0, r7.0));
        let ((c_lo, d_lo), (c_hi, d_hi)) = (split(r0.1, r1.1, r2.1, r3.1), split(r4.1, r5.1, r6.1, r7.1));
        let (a, b) = (_mm256_set_m128(a_hi, a_lo), _mm256_set_m128(b_hi, b_lo));
        let (c, d) = (_mm256_set_m128(c_hi, c_lo), _mm256_set_m128(d_hi, d_lo));
        // `intensity_unchecked`'s f32 products and sums, in its order.
        let top = _mm256_add_ps(a, _mm256_mul_ps(fx, _mm256_sub_ps(b, a)));
        let bottom = _mm256_add_ps(c, _mm256_mul_ps(fx, _mm256_sub_ps(d, c)));
        _mm256_add_ps(top, _mm256_mul_ps(fy, _mm256_sub_ps(bottom, top)))
    }

    /// Ask the CPU to fetch the pixels a bilinear lookup within `radius` of (u, v) will read
    /// (a residual pattern's neighbourhood), so that the memory latency of the next lookups
    /// overlaps with current work. A hint only: no effect on results, none off x86-64.
    #[inline]
    pub fn prefetch(&self, u: f64, v: f64, radius: usize) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            if !(u.is_finite() && v.is_finite()) {
                return;
            }
            let (w, h) = (self.width as i64, self.height as i64);
            let r = radius as i64;
            let x0 = ((u as i64) - r).clamp(0, w - 1) as usize;
            let x1 = ((u as i64) + r + 1).clamp(0, w - 1) as usize;
            let y = v as i64;
            for row in (y - r).max(0)..=(y + r + 1).min(h - 1) {
                let base = row as usize * self.width;
                // SAFETY: both indices are inside the image; prefetching reads nothing.
                unsafe {
                    _mm_prefetch(self.data.as_ptr().add(base + x0) as *const i8, _MM_HINT_T0);
                    _mm_prefetch(self.data.as_ptr().add(base + x1) as *const i8, _MM_HINT_T0);
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (u, v, radius);
    }

    /// Bilinear interpolation of the intensity only.
    #[inline]
    pub fn sample_intensity(&self, u: f64, v: f64) -> Option<f64> {
        self.sample(u, v).map(|s| s[0])
    }
}

/// The 2×2 block means of a `width × height` intensity image (an odd last row or column is
/// dropped). Rows in parallel for large levels, on a worker of the caller's pool only (as
/// [`ImageLevel::from_intensities`]).
fn block_means(intensity: &[f32], width: usize, height: usize) -> Vec<f32> {
    let (w, h) = (width / 2, height / 2);
    let mut out = vec![0.0f32; w * h];
    let row = |(y, o): (usize, &mut [f32])| {
        let (r0, r1) = (&intensity[2 * y * width..2 * y * width + 2 * w], &intensity[(2 * y + 1) * width..(2 * y + 1) * width + 2 * w]);
        for ((o, a), b) in o.iter_mut().zip(r0.chunks_exact(2)).zip(r1.chunks_exact(2)) {
            *o = 0.25 * (a[0] + a[1] + b[0] + b[1]);
        }
    };
    if w * h >= 1 << 16 && rayon::current_thread_index().is_some() {
        out.par_chunks_mut(w.max(1)).enumerate().with_min_len(8).for_each(row);
    } else {
        out.chunks_mut(w.max(1)).enumerate().for_each(row);
    }
    out
}

/// Row `y` of a level: `[I, ∂I/∂x, ∂I/∂y]`, central differences, zero gradients on the border;
/// each pixel written once. Compiled for AVX2 where the CPU has it (`wide!`: the same
/// operations, bit for bit).
#[inline(always)]
fn level_row(intensity: &[f32], width: usize, height: usize, y: usize, out: &mut [[f32; 3]]) {
    let row = &intensity[y * width..(y + 1) * width];
    if width < 3 || height < 3 || y == 0 || y + 1 == height {
        for (o, &i) in out.iter_mut().zip(row) {
            *o = [i, 0.0, 0.0];
        }
        return;
    }
    let above = &intensity[(y - 1) * width + 1..y * width - 1];
    let below = &intensity[(y + 1) * width + 1..(y + 2) * width - 1];
    out[0] = [row[0], 0.0, 0.0];
    out[width - 1] = [row[width - 1], 0.0, 0.0];
    for (((((o, &i), left), right), a), b) in out[1..width - 1].iter_mut().zip(&row[1..width - 1]).zip(&row[..width - 2]).zip(&row[2..]).zip(above).zip(below) {
        *o = [i, 0.5 * (right - left), 0.5 * (b - a)];
    }
}


/// An image pyramid: level 0 is full resolution, each next level half the size.
#[derive(Debug, Clone)]
pub struct Pyramid {
    pub levels: Vec<ImageLevel>,
    /// Where the levels' buffers go when the pyramid is dropped.
    pool: Option<LevelPool>,
}

impl Drop for Pyramid {
    fn drop(&mut self) {
        if let Some(pool) = &self.pool {
            for level in self.levels.drain(..) {
                pool.give(level.data);
            }
        }
    }
}

/// The level buffers of dropped pyramids, for the next frames' pyramids. A frame's level 0 is
/// megabytes (12 bytes per pixel), and memory fresh from the system costs a page fault per
/// 4 KiB on first touch: at KITTI's size more than building the level itself. Most frames'
/// pyramids are dropped a frame later, so a few buffers go round. One pool per odometry (no
/// global state); a clone shares it.
#[derive(Debug, Clone, Default)]
pub struct LevelPool(Arc<Mutex<Vec<Vec<[f32; 3]>>>>);

/// Buffers a pool keeps at most (a few pyramids' worth).
const POOL_BUFFERS: usize = 16;

impl LevelPool {
    pub fn new() -> Self {
        Self::default()
    }

    /// A buffer of exactly `len` pixels, if one is waiting.
    fn take(&self, len: usize) -> Option<Vec<[f32; 3]>> {
        let mut buffers = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let i = buffers.iter().position(|b| b.len() == len)?;
        Some(buffers.swap_remove(i))
    }

    fn give(&self, buffer: Vec<[f32; 3]>) {
        let mut buffers = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if buffers.len() < POOL_BUFFERS {
            buffers.push(buffer);
        }
    }

    /// Buffers waiting.
    pub fn len(&self) -> usize {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Most pyramid levels ever used (DSO's coarse-to-fine tracking uses up to 5).
pub const MAX_PYRAMID_LEVELS: usize = 5;

impl Pyramid {
    /// Number of levels for an image: halve while both sides are even and the current level has
    /// more than 5000 pixels, capped at `max_levels` (and at [`MAX_PYRAMID_LEVELS`]).
    pub fn level_count(width: usize, height: usize, max_levels: usize) -> usize {
        let cap = max_levels.clamp(1, MAX_PYRAMID_LEVELS);
        let (mut w, mut h, mut n) = (width, height, 1);
        while n < cap && w % 2 == 0 && h % 2 == 0 && w * h > 5000 {
            w /= 2;
            h /= 2;
            n += 1;
        }
        n
    }

    pub fn new(image: &Image, max_levels: usize) -> Self {
        Self::build(image, max_levels, None)
    }

    /// [`Self::new`], its levels written into buffers recycled through `pool` (and given back
    /// to it when dropped).
    pub fn new_in(image: &Image, max_levels: usize, pool: &LevelPool) -> Self {
        Self::build(image, max_levels, Some(pool))
    }

    /// A pyramid of given levels.
    pub fn from_levels(levels: Vec<ImageLevel>) -> Self {
        Pyramid { levels, pool: None }
    }

    fn build(image: &Image, max_levels: usize, pool: Option<&LevelPool>) -> Self {
        let n = Pyramid::level_count(image.width, image.height, max_levels);
        let mut levels: Vec<ImageLevel> = Vec::with_capacity(n);
        levels.push(ImageLevel::from_intensities_in(image.width, image.height, &image.data, pool));
        // Each level's block means from the previous level's plain intensities (a third of the
        // bytes of its `[I, gx, gy]` level, which [`ImageLevel::downsampled`] starts from).
        let mut finer: Option<Vec<f32>> = None;
        for _ in 1..n {
            let (fw, fh) = (levels[levels.len() - 1].width, levels[levels.len() - 1].height);
            let source: &[f32] = finer.as_deref().unwrap_or(&image.data);
            let coarse = block_means(source, fw, fh);
            levels.push(ImageLevel::from_intensities_in(fw / 2, fh / 2, &coarse, pool));
            finer = Some(coarse);
        }
        Pyramid { levels, pool: pool.cloned() }
    }

    /// Set every level's clipping intensity ([`ImageLevel::clipping`]). Coarse levels are block
    /// means, so a coarse pixel counts as clipped once its mean reaches it.
    pub fn with_clipping(mut self, clipping: f64) -> Self {
        for l in &mut self.levels {
            l.clipping = clipping as f32;
        }
        self
    }

    pub fn len(&self) -> usize {
        self.levels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.levels.is_empty()
    }

    pub fn level(&self, l: usize) -> &ImageLevel {
        &self.levels[l]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: usize, h: usize) -> Image {
        Image::from_fn(w, h, |x, y| (3 * x + 7 * y) as f32 + ((x * y) % 5) as f32)
    }

    #[test]
    fn eight_intensities_equal_one_at_a_time_bit_for_bit() {
        let level = ImageLevel::from_image(&ramp(37, 23));
        let mut rng = crate::testing::TestRng::new(5);
        let specials = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -3.5, 1e12, 35.999, 0.0];
        for round in 0..200 {
            let mut us = [0.0; 8];
            let mut vs = [0.0; 8];
            for k in 0..8 {
                us[k] = rng.range(-1.0, 37.0);
                vs[k] = rng.range(-1.0, 23.0);
            }
            if round % 10 == 0 {
                us[round / 10 % 8] = specials[round / 10 % specials.len()];
            }
            let eight = level.intensities8_unchecked(&us, &vs);
            for k in 0..8 {
                assert_eq!(eight[k].to_bits(), level.intensity_unchecked(us[k], vs[k]).to_bits(), "({}, {})", us[k], vs[k]);
            }
        }
    }

    /// Levels built from the plain intensities, into recycled buffers, are those of
    /// `downsampled()` on fresh ones, bit for bit; dropped pyramids give their buffers back.
    #[test]
    fn pooled_pyramids_equal_fresh_ones_bit_for_bit() {
        let pool = LevelPool::new();
        let first = Pyramid::new_in(&ramp(320, 256), 5, &pool);
        assert!(first.len() > 2 && pool.is_empty());
        drop(first);
        assert_eq!(pool.len(), Pyramid::level_count(320, 256, 5));
        let img = Image::from_fn(320, 256, |x, y| ((x * 13 + y * 7) % 17) as f32 * 9.5 + 0.25 * x as f32);
        let pooled = Pyramid::new_in(&img, 5, &pool);
        assert!(pool.is_empty(), "every level took a recycled buffer");
        let mut fresh = ImageLevel::from_image(&img);
        for (l, level) in pooled.levels.iter().enumerate() {
            if l > 0 {
                fresh = fresh.downsampled();
            }
            assert_eq!((level.width, level.height), (fresh.width, fresh.height));
            assert!(level.data.iter().flatten().zip(fresh.data.iter().flatten()).all(|(a, b)| a.to_bits() == b.to_bits()), "level {l}");
        }
    }

    #[test]
    fn level_count_rule() {
        assert_eq!(Pyramid::level_count(640, 480, 5), 4); // 80x60 has 4800 pixels: stop
        assert_eq!(Pyramid::level_count(1241, 376, 5), 1); // odd width never halves
        assert_eq!(Pyramid::level_count(1216, 352, 5), 5);
        assert_eq!(Pyramid::level_count(100, 50, 5), 1); // 5000 pixels: not more than 5000
        assert_eq!(Pyramid::level_count(102, 50, 5), 2);
        assert_eq!(Pyramid::level_count(640, 480, 3), 3);
    }

    #[test]
    fn downsample_averages_blocks() {
        let img = ramp(8, 6);
        let d = img.downsample();
        assert_eq!((d.width, d.height), (4, 3));
        let expect = 0.25 * (img.at(2, 4) + img.at(3, 4) + img.at(2, 5) + img.at(3, 5));
        assert_eq!(d.at(1, 2), expect);
    }

    #[test]
    fn pyramid_levels_are_block_means_with_central_difference_gradients() {
        // The one-pass construction equals the definition: downsample the image, then take
        // gradients of each level (bit for bit).
        let img = Image::from_fn(70, 45, |x, y| ((x * 37 + y * 91) % 251) as f32 * 0.7 + (x as f32 * 0.3).sin());
        let pyr = Pyramid::new(&img, 5);
        let mut current = img.clone();
        for (l, level) in pyr.levels.iter().enumerate() {
            if l > 0 {
                current = current.downsample();
            }
            let (gx, gy) = current.gradients();
            assert_eq!((level.width, level.height), (current.width, current.height));
            for i in 0..current.data.len() {
                assert_eq!(level.data[i], [current.data[i], gx[i], gy[i]], "level {l}, pixel {i}");
            }
        }
    }

    #[test]
    fn intensity_lookups_agree_with_full_samples() {
        let img = Image::from_fn(40, 30, |x, y| ((x * 37 + y * 91) % 251) as f32);
        let lvl = ImageLevel::from_image(&img);
        let mut rng = crate::testing::TestRng::new(3);
        for _ in 0..500 {
            let (u, v) = (rng.range(0.0, 38.999), rng.range(0.0, 28.999));
            let full = lvl.sample(u, v).unwrap();
            assert!((lvl.intensity_unchecked(u, v) as f64 - full[0]).abs() < 1e-3, "({u}, {v})");
            assert_eq!(lvl.sample_unchecked(u, v), full);
        }
        // Outside the image: clamped, never read out of bounds (NaN in, NaN out).
        for (u, v) in [(-5.0, 3.0), (100.0, 100.0), (39.5, 29.5), (1e5, -1e5)] {
            assert!(lvl.intensity_unchecked(u, v).is_finite() && lvl.sample_unchecked(u, v)[0].is_finite());
        }
        assert!(lvl.intensity_unchecked(f64::NAN, 1.0).is_nan());
    }

    #[test]
    fn bilinear_sampling_is_exact_on_affine_images() {
        // On I = 3x + 7y + 2 bilinear interpolation is exact and gradients are (3, 7) inside.
        let img = Image::from_fn(20, 12, |x, y| (3 * x + 7 * y + 2) as f32);
        let lvl = ImageLevel::from_image(&img);
        for &(u, v) in &[(1.25, 1.5), (5.0, 5.0), (17.9, 9.99), (10.5, 2.75)] {
            let s = lvl.sample(u, v).unwrap();
            assert!((s[0] - (3.0 * u + 7.0 * v + 2.0)).abs() < 1e-4);
            assert!((s[1] - 3.0).abs() < 1e-6 && (s[2] - 7.0).abs() < 1e-6);
        }
        assert!(lvl.sample(19.0, 3.0).is_none());
        assert!(lvl.sample(-0.01, 3.0).is_none());
        assert!(lvl.sample(18.99, 10.99).is_some());
    }

    #[test]
    fn rejects_bad_images() {
        assert!(Image::new(0, 3, vec![]).is_err());
        assert!(Image::new(2, 2, vec![0.0; 3]).is_err());
        assert!(Image::new(2, 2, vec![0.0, f32::NAN, 0.0, 0.0]).is_err());
    }
}
