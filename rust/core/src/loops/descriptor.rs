//! Binary descriptors of a keyframe's map points: oriented BRIEF (Rublee et al., ORB, ICCV 2011)
//! on box-filtered intensities.
//!
//! The points are the ones DSO selected and the window triangulated (each has an inverse
//! depth), so a matched pair of keyframes gives 3D–3D correspondences directly. Each bit compares
//! the 5×5 box sums of two offsets inside a 31×31 patch, turned by the patch's orientation (the
//! intensity centroid, ORB §3.2) so that the descriptor survives camera roll. Box sums (from the
//! patch's separable box filter) instead of single pixels make the tests robust to noise, as BRIEF's
//! smoothing does.

use crate::image::ImageLevel;

/// 256 bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Descriptor(pub [u64; 4]);

impl Descriptor {
    pub fn distance(&self, other: &Descriptor) -> u32 {
        hamming(&self.0, &other.0)
    }

    pub fn bit(&self, k: usize) -> bool {
        (self.0[k / 64] >> (k % 64)) & 1 == 1
    }
}

/// Hamming distance of two 256-bit descriptors.
#[inline(always)]
pub fn hamming(a: &[u64; 4], b: &[u64; 4]) -> u32 {
    (a[0] ^ b[0]).count_ones() + (a[1] ^ b[1]).count_ones() + (a[2] ^ b[2]).count_ones() + (a[3] ^ b[3]).count_ones()
}

/// The nearest and second-nearest distances of `d` among `to`, with the nearest's index.
pub fn nearest(d: &[u64; 4], to: &[[u64; 4]]) -> (usize, u32, u32) {
    // The baseline x86-64 target has no popcount instruction (`count_ones` becomes a dozen
    // bit operations); every x86-64 CPU of the last 15 years has one, so use it when present.
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("popcnt") {
            // SAFETY: the CPU has the feature the function is compiled for.
            return unsafe { nearest_popcnt(d, to) };
        }
    }
    nearest_portable(d, to)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn nearest_popcnt(d: &[u64; 4], to: &[[u64; 4]]) -> (usize, u32, u32) {
    nearest_portable(d, to)
}

#[inline(always)]
fn nearest_portable(d: &[u64; 4], to: &[[u64; 4]]) -> (usize, u32, u32) {
    two_nearest(to.iter().map(|f| hamming(d, f)))
}

/// The nearest and second-nearest of `distances`, with the nearest's index (the first of equals).
#[inline(always)]
fn two_nearest(distances: impl Iterator<Item = u32>) -> (usize, u32, u32) {
    let (mut b1, mut d1, mut d2) = (usize::MAX, u32::MAX, u32::MAX);
    for (j, dist) in distances.enumerate() {
        if dist < d2 {
            if dist < d1 {
                d2 = d1;
                d1 = dist;
                b1 = j;
            } else {
                d2 = dist;
            }
        }
    }
    (b1, d1, d2)
}

/// A keyframe's descriptors laid out for matching scans: as they are, and word by word
/// (structure of arrays, padded to a multiple of eight) where the CPU counts bits in AVX-512
/// vectors, which then gives eight distances per step instead of one.
#[derive(Debug, Clone)]
pub struct DescriptorSet {
    rows: Vec<[u64; 4]>,
    columns: Option<[Vec<u64>; 4]>,
}

impl DescriptorSet {
    pub fn new(rows: Vec<[u64; 4]>) -> Self {
        #[cfg(target_arch = "x86_64")]
        let columns = has_vector_popcount().then(|| {
            let padded = rows.len().div_ceil(8) * 8;
            std::array::from_fn(|w| {
                let mut column: Vec<u64> = rows.iter().map(|r| r[w]).collect();
                column.resize(padded, 0);
                column
            })
        });
        #[cfg(not(target_arch = "x86_64"))]
        let columns = None;
        DescriptorSet { rows, columns }
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    pub fn row(&self, i: usize) -> &[u64; 4] {
        &self.rows[i]
    }

    /// As [`nearest`] over this set.
    pub fn nearest(&self, d: &[u64; 4]) -> (usize, u32, u32) {
        #[cfg(target_arch = "x86_64")]
        if let Some(columns) = &self.columns {
            // SAFETY: the columns exist only where the CPU has the features.
            return unsafe { two_nearest_avx512(d, columns, self.rows.len()) };
        }
        nearest(d, &self.rows)
    }
}

#[cfg(target_arch = "x86_64")]
fn has_vector_popcount() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vpopcntdq"))
}

/// [`two_nearest`] of `d`'s Hamming distances to the first `len` descriptors of `columns`
/// (padded to a multiple of eight), eight at a time: each lane keeps the nearest (with its
/// first index) and second nearest of its own descriptors, and the lanes are merged at the end.
/// The result is the scalar scan's, ties included.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vpopcntdq")]
unsafe fn two_nearest_avx512(d: &[u64; 4], columns: &[Vec<u64>; 4], len: usize) -> (usize, u32, u32) {
    use std::arch::x86_64::*;
    let query: [__m512i; 4] = std::array::from_fn(|w| _mm512_set1_epi64(d[w] as i64));
    let far = _mm512_set1_epi64(u32::MAX as i64);
    let (mut d1, mut d2, mut i1) = (far, far, _mm512_set1_epi64(-1));
    let lanes = _mm512_set_epi64(7, 6, 5, 4, 3, 2, 1, 0);
    let count = _mm512_set1_epi64(len as i64);
    for j in 0..columns[0].len() / 8 {
        let mut sum = _mm512_setzero_si512();
        for (column, q) in columns.iter().zip(&query) {
            // SAFETY: every column holds a multiple of eight words, `8 j + 7` among them.
            let words = unsafe { _mm512_loadu_si512(column.as_ptr().add(8 * j) as *const _) };
            sum = _mm512_add_epi64(sum, _mm512_popcnt_epi64(_mm512_xor_si512(words, *q)));
        }
        let index = _mm512_add_epi64(lanes, _mm512_set1_epi64(8 * j as i64));
        // The padding past `len` takes no part.
        let valid = _mm512_cmplt_epi64_mask(index, count);
        let below1 = _mm512_mask_cmplt_epu64_mask(valid, sum, d1);
        let below2 = _mm512_mask_cmplt_epu64_mask(valid, sum, d2);
        d2 = _mm512_mask_mov_epi64(_mm512_mask_mov_epi64(d2, below2, sum), below1, d1);
        d1 = _mm512_mask_mov_epi64(d1, below1, sum);
        i1 = _mm512_mask_mov_epi64(i1, below1, index);
    }
    let (mut n1, mut n2, mut ix) = ([0u64; 8], [0u64; 8], [0i64; 8]);
    // SAFETY: each array holds eight 64-bit lanes.
    unsafe {
        _mm512_storeu_si512(n1.as_mut_ptr() as *mut _, d1);
        _mm512_storeu_si512(n2.as_mut_ptr() as *mut _, d2);
        _mm512_storeu_si512(ix.as_mut_ptr() as *mut _, i1);
    }
    // The nearest is the lanes' smallest, at the first index among equals; the second nearest is
    // the smallest of every lane's second and the other lanes' nearest.
    let best = n1.iter().copied().min().unwrap_or(u32::MAX as u64);
    let Some(lane) = (0..8).filter(|&l| n1[l] == best && ix[l] >= 0).min_by_key(|&l| ix[l]) else {
        return (usize::MAX, u32::MAX, u32::MAX);
    };
    let second = (0..8).map(|l| if l == lane { n2[l] } else { n1[l].min(n2[l]) }).min().unwrap_or(u32::MAX as u64);
    (ix[lane] as usize, best as u32, second as u32)
}

#[cfg(target_arch = "x86_64")]
fn has_avx512() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| std::arch::is_x86_feature_detected!("avx512f"))
}

/// The intensities (every third float of the `[value, gx, gy]` pixels) of a patch's rows,
/// sixteen at a time: three vector loads and two permutes instead of sixteen scalar moves.
/// `first` is the patch's top-left pixel; each row reads `PATCH_SIDE` pixels from there.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn copy_intensities_avx512(data: &[[f32; 3]], first: usize, width: usize, out: &mut [[f32; PIXEL_STRIDE]; PATCH_SIDE]) {
    use std::arch::x86_64::*;
    // Lane k takes float 3k of the 48 in (a, b, c): from a and b for k <= 10, then from c.
    let from_ab = _mm512_setr_epi32(0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 0, 0, 0, 0, 0);
    let from_c = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 17, 20, 23, 26, 29);
    for (r, row) in out.iter_mut().enumerate() {
        let start = first + r * width;
        let floats = data[start..start + PATCH_SIDE].as_flattened();
        // Pixels 0..16 and 16..31: the second block is one short, so its loads are masked to the
        // row's floats and its last lane (one past the patch, in the padding) is zero.
        for (block, pixels) in [(0usize, 16usize), (16, PATCH_SIDE - 16)] {
            let src = floats[3 * block..3 * (block + pixels)].as_ptr();
            let n = 3 * pixels;
            let load = |offset: usize| {
                let count = n.saturating_sub(offset).min(16);
                let mask: __mmask16 = if count >= 16 { 0xFFFF } else { (1u16 << count) - 1 };
                // SAFETY: the mask keeps the load within the row's `n` floats.
                unsafe { _mm512_maskz_loadu_ps(mask, src.add(offset.min(n))) }
            };
            let (a, b, c) = (load(0), load(16), load(32));
            let values = _mm512_permutex2var_ps(_mm512_permutex2var_ps(a, from_ab, b), from_c, c);
            // SAFETY: `block + 16 <= PIXEL_STRIDE`.
            unsafe { _mm512_storeu_ps(row.as_mut_ptr().add(block), values) };
        }
    }
}

/// Radius of the orientation disc and margin a point needs from the border.
const PATCH_RADIUS: i64 = 15;
/// Offsets of the tests lie within this radius (turned, plus the box, they stay in the patch).
const TEST_RADIUS: f64 = 12.0;
const BOX_RADIUS: i64 = 2;

/// The 256 test pairs, a fixed pseudo-random draw (about Gaussian, σ ≈ 5 px, as BRIEF's G II).
fn test_pairs() -> &'static [[f64; 4]; 256] {
    static PAIRS: std::sync::OnceLock<[[f64; 4]; 256]> = std::sync::OnceLock::new();
    PAIRS.get_or_init(|| {
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut uniform = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 11) as f64) / ((1u64 << 53) as f64)
        };
        // Sum of four uniforms: bell-shaped, bounded; rejected outside the test radius.
        let mut gaussian = move || loop {
            let x = ((0..4).map(|_| uniform()).sum::<f64>() - 2.0) * 8.5;
            let y = ((0..4).map(|_| uniform()).sum::<f64>() - 2.0) * 8.5;
            if x * x + y * y <= TEST_RADIUS * TEST_RADIUS {
                return (x, y);
            }
        };
        let mut pairs = [[0.0; 4]; 256];
        for p in pairs.iter_mut() {
            let (a, b) = (gaussian(), gaussian());
            *p = [a.0, a.1, b.0, b.1];
        }
        pairs
    })
}

/// Side of the square patch a descriptor reads.
const PATCH_SIDE: usize = 2 * PATCH_RADIUS as usize + 1;
/// Side of the patch's grid of 5×5 box sums (the boxes that fit inside it).
const BOXED_SIDE: usize = PATCH_SIDE - 2 * BOX_RADIUS as usize;

/// ORB's circular patch: 1 inside the orientation's disc, 0 outside.
fn disc_mask() -> &'static [[f32; PIXEL_STRIDE]; PATCH_SIDE] {
    static MASK: std::sync::OnceLock<[[f32; PIXEL_STRIDE]; PATCH_SIDE]> = std::sync::OnceLock::new();
    MASK.get_or_init(|| {
        let mut mask = [[0.0f32; PIXEL_STRIDE]; PATCH_SIDE];
        for (r, row) in mask.iter_mut().enumerate() {
            let dy = r as i64 - PATCH_RADIUS;
            let span = ((PATCH_RADIUS * PATCH_RADIUS - dy * dy) as f64).sqrt() as i64;
            for (c, m) in row.iter_mut().enumerate().take(PATCH_SIDE) {
                *m = ((c as i64 - PATCH_RADIUS).abs() <= span) as u8 as f32;
            }
        }
        mask
    })
}

/// The patch about one pixel as a descriptor reads it: every 5×5 box sum that fits inside it
/// (separable: five-pixel row sums, then five of those down each column) and the intensity
/// centroid's moments over the disc. Per point instead of per image: a keyframe's few hundred
/// patches are fewer pixels than its whole image, every pass is over independent lanes (no
/// running sum whose additions wait on each other), and a few kilobytes on the stack instead of
/// image-sized tables leave the mapping thread's data in the caches.
struct Patch {
    /// Row `r` holds the boxes of patch row `r` in its first `BOXED_SIDE` entries.
    boxes: [[f32; BOX_STRIDE]; BOXED_SIDE],
    m10: f32,
    m01: f32,
}

/// Row lengths of the patch's pixel and box grids, padded to whole AVX2 vectors (eight f32) so
/// that every pass is a few full-width vector operations per row (the pixel rows also cover the
/// five-pixel sums of the padded box columns, which are computed and never read).
const BOX_STRIDE: usize = 32;
const PIXEL_STRIDE: usize = BOX_STRIDE + 8;

impl Patch {
    /// The patch centred on `(x, y)`, which must be at least `PATCH_RADIUS` from the border.
    #[inline(always)]
    fn new(level: &ImageLevel, x: i64, y: i64) -> Self {
        let mut pixels = [[0.0f32; PIXEL_STRIDE]; PATCH_SIDE];
        let first = (y - PATCH_RADIUS) as usize * level.width + (x - PATCH_RADIUS) as usize;
        #[cfg(target_arch = "x86_64")]
        let copied = has_avx512() && {
            // SAFETY: the CPU has AVX-512F; the patch lies inside the image (checked by the
            // caller, `describable`).
            unsafe { copy_intensities_avx512(&level.data, first, level.width, &mut pixels) };
            true
        };
        #[cfg(not(target_arch = "x86_64"))]
        let copied = false;
        if !copied {
            for (r, row) in pixels.iter_mut().enumerate() {
                let start = first + r * level.width;
                for (out, p) in row.iter_mut().zip(&level.data[start..start + PATCH_SIDE]) {
                    *out = p[0];
                }
            }
        }
        // The moments' sums run down the columns (one lane each) and are summed across at the
        // end: a running sum along each row would make every addition wait on the one before.
        let (mut column, mut weighted) = ([0.0f32; PIXEL_STRIDE], [0.0f32; PIXEL_STRIDE]);
        for (r, (row, mask)) in pixels.iter().zip(disc_mask()).enumerate() {
            let dy = r as f32 - PATCH_RADIUS as f32;
            for ((c, w), (p, m)) in column.iter_mut().zip(weighted.iter_mut()).zip(row.iter().zip(mask)) {
                let v = m * p;
                *c += v;
                *w += dy * v;
            }
        }
        let m10 = column.iter().enumerate().map(|(c, v)| (c as f32 - PATCH_RADIUS as f32) * v).sum();
        let m01 = weighted.iter().sum();
        let width = 2 * BOX_RADIUS as usize + 1;
        let mut row_sums = [[0.0f32; BOX_STRIDE]; PATCH_SIDE];
        for (sums, row) in row_sums.iter_mut().zip(&pixels) {
            for k in 0..width {
                for (s, p) in sums.iter_mut().zip(&row[k..k + BOX_STRIDE]) {
                    *s += p;
                }
            }
        }
        let mut boxes = [[0.0f32; BOX_STRIDE]; BOXED_SIDE];
        for (r, out) in boxes.iter_mut().enumerate() {
            for sums in &row_sums[r..r + width] {
                for (o, s) in out.iter_mut().zip(sums) {
                    *o += s;
                }
            }
        }
        Patch { boxes, m10, m01 }
    }

    /// The tests of one orientation bin (`turned_tests`) as 256 bits.
    #[inline(always)]
    fn bits(&self, tests: &[[u16; 2]; 256]) -> [u64; 4] {
        let boxes = self.boxes.as_flattened();
        let mut bits = [0u64; 4];
        for (word, tests) in bits.iter_mut().zip(tests.chunks_exact(64)) {
            for (k, &[a, b]) in tests.iter().enumerate() {
                *word |= ((boxes[a as usize] < boxes[b as usize]) as u64) << k;
            }
        }
        bits
    }
}

/// Whether a descriptor can be computed at pixel `(u, v)` of a `width × height` image.
pub fn describable(u: f64, v: f64, width: usize, height: usize) -> bool {
    let m = (PATCH_RADIUS + 1) as f64;
    u >= m && v >= m && u < width as f64 - m && v < height as f64 - m
}

/// Orientation bins of the precomputed turned test patterns (12° each, as ORB's).
const ANGLE_BINS: usize = 30;

/// The test pairs turned to each orientation bin, as indices of the two boxes in a patch's
/// (row-major, `BOX_STRIDE` per row) grid of box sums.
fn turned_tests() -> &'static Vec<[[u16; 2]; 256]> {
    static TURNED: std::sync::OnceLock<Vec<[[u16; 2]; 256]>> = std::sync::OnceLock::new();
    TURNED.get_or_init(|| {
        (0..ANGLE_BINS)
            .map(|bin| {
                let (s, c) = (2.0 * std::f64::consts::PI * bin as f64 / ANGLE_BINS as f64).sin_cos();
                // The box centred at the turned offset: inside the grid, since offsets lie within
                // TEST_RADIUS and boxes within BOX_RADIUS of them.
                let centre = (PATCH_RADIUS - BOX_RADIUS) as f64;
                let index = |dx: f64, dy: f64| {
                    let (col, row) = ((centre + c * dx - s * dy).round(), (centre + s * dx + c * dy).round());
                    assert!((0.0..BOXED_SIDE as f64).contains(&col) && (0.0..BOXED_SIDE as f64).contains(&row));
                    (row as usize * BOX_STRIDE + col as usize) as u16
                };
                let mut out = [[0u16; 2]; 256];
                for (o, p) in out.iter_mut().zip(test_pairs().iter()) {
                    *o = [index(p[0], p[1]), index(p[2], p[3])];
                }
                out
            })
            .collect()
    })
}

/// The oriented descriptor at pixel `(u, v)`, or `None` too near the border or on a flat patch.
pub fn describe(level: &ImageLevel, u: f64, v: f64) -> Option<Descriptor> {
    if !describable(u, v, level.width, level.height) {
        return None;
    }
    let (x, y) = (u.round() as i64, v.round() as i64);
    crate::wide!(describe_at(level, x, y))
}

#[inline(always)]
fn describe_at(level: &ImageLevel, x: i64, y: i64) -> Option<Descriptor> {
    let patch = Patch::new(level, x, y);
    // Orientation: the intensity centroid over the disc (ORB §3.2).
    if patch.m10 == 0.0 && patch.m01 == 0.0 {
        return None;
    }
    let angle = (patch.m01 as f64).atan2(patch.m10 as f64).rem_euclid(2.0 * std::f64::consts::PI);
    let bin = ((angle / (2.0 * std::f64::consts::PI) * ANGLE_BINS as f64).round() as usize) % ANGLE_BINS;
    Some(Descriptor(patch.bits(&turned_tests()[bin])))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Image;

    /// A non-periodic texture (random sinusoids), turned by `angle` about the image centre.
    fn textured(width: usize, height: usize, angle: f64) -> ImageLevel {
        let mut rng = crate::testing::TestRng::new(5);
        let waves: Vec<[f64; 4]> = (0..16)
            .map(|_| {
                let (f, dir) = (rng.range(0.15, 0.6), rng.range(0.0, std::f64::consts::PI));
                [f * dir.cos(), f * dir.sin(), rng.range(0.0, 6.3), rng.range(8.0, 20.0)]
            })
            .collect();
        let (s, c) = angle.sin_cos();
        let (cx, cy) = (width as f64 / 2.0, height as f64 / 2.0);
        let img = Image::from_fn(width, height, |x, y| {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
            (120.0 + waves.iter().map(|w| w[3] * (w[0] * u + w[1] * v + w[2]).sin()).sum::<f64>()) as f32
        });
        ImageLevel::from_image(&img)
    }

    #[test]
    fn the_vector_patch_copy_reads_the_same_intensities_as_the_plain_one() {
        #[cfg(target_arch = "x86_64")]
        if has_avx512() {
            let level = textured(97, 64, 0.3);
            // Every corner of the describable area (the patch touching the image's last pixels).
            let margin = PATCH_RADIUS as usize + 1;
            for &(x, y) in &[(margin, margin), (97 - margin - 1, 64 - margin - 1), (margin, 64 - margin - 1), (50, 30)] {
                let first = (y - PATCH_RADIUS as usize) * level.width + x - PATCH_RADIUS as usize;
                let mut fast = [[1.0f32; PIXEL_STRIDE]; PATCH_SIDE];
                // SAFETY: the CPU has AVX-512F and the patch is inside the image.
                unsafe { copy_intensities_avx512(&level.data, first, level.width, &mut fast) };
                for (r, row) in fast.iter().enumerate() {
                    for (c, &v) in row.iter().enumerate() {
                        let want = if c < PATCH_SIDE { level.data[first + r * level.width + c][0] } else { row[c] };
                        assert_eq!(v, want, "row {r} column {c} at ({x}, {y})");
                    }
                    assert!(row[PATCH_SIDE] == 0.0, "the lane past the patch is zero");
                }
            }
        }
    }

    #[test]
    fn the_matching_scan_finds_the_same_neighbours_as_the_plain_one() {
        let mut rng = crate::testing::TestRng::new(11);
        let mut word = || (0..4).fold(0u64, |w, _| (w << 16) | rng.range(0.0, 65536.0) as u64);
        for n in [1usize, 7, 8, 9, 100] {
            let mut rows: Vec<[u64; 4]> = (0..n).map(|_| [word(), word(), word(), word()]).collect();
            // Exact duplicates in other lanes and chunks: ties of the nearest.
            for k in (3..n).step_by(3) {
                rows[k] = rows[k / 3];
            }
            let set = DescriptorSet::new(rows.clone());
            for q in 0..20 {
                // Near copies of members (ties and close seconds) and random queries.
                let d = if q % 2 == 0 { let mut d = rows[q % n]; d[q % 4] ^= 1 << q; d } else { [word(), word(), word(), word()] };
                assert_eq!(set.nearest(&d), nearest_portable(&d, &rows));
                assert_eq!(set.nearest(&rows[q % n]), nearest_portable(&rows[q % n], &rows));
            }
        }
    }

    #[test]
    fn descriptors_match_under_rotation_and_differ_between_places() {
        let (w, h) = (200, 160);
        let a = textured(w, h, 0.0);
        let b = textured(w, h, 0.5);
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let mut same = Vec::new();
        let mut other = Vec::new();
        for &(dx, dy) in &[(10.0, 5.0), (-20.0, 12.0), (25.0, -15.0), (0.0, 30.0), (-30.0, -20.0)] {
            let da = describe(&a, cx + dx, cy + dy).unwrap();
            // The same scene point in the turned image (rotated by −0.5 about the centre).
            let (s, c) = (0.5f64).sin_cos();
            let (ub, vb) = (cx + c * dx - s * dy, cy + s * dx + c * dy);
            let db = describe(&b, ub, vb).unwrap();
            same.push(da.distance(&db));
            // A point 45 px away: a different patch of the texture.
            let dz = describe(&a, cx + dx + if dx > 0.0 { -45.0 } else { 45.0 }, cy + dy).unwrap();
            other.push(da.distance(&dz));
        }
        let worst_same = *same.iter().max().unwrap();
        let best_other = *other.iter().min().unwrap();
        assert!(worst_same < 40, "same point, turned: {same:?}");
        // Different patches: far apart on average (random bits differ in 128), and never as close
        // as the same point turned.
        let mean_other = other.iter().sum::<u32>() as f64 / other.len() as f64;
        assert!(mean_other > 100.0 && best_other > worst_same + 20, "different points: {other:?} (same: {same:?})");
        assert!(describe(&a, 3.0, 50.0).is_none());
    }
}

