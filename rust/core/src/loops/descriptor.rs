//! Binary descriptors of a keyframe's map points: oriented BRIEF (Rublee et al., ORB, ICCV 2011)
//! on box-filtered intensities.
//!
//! The points are the ones DSO selected and the window triangulated (each has an inverse
//! depth), so a matched pair of keyframes gives 3D–3D correspondences directly. Each bit compares
//! the 5×5 box sums of two offsets inside a 31×31 patch, turned by the patch's orientation (the
//! intensity centroid, ORB §3.2) so that the descriptor survives camera roll. Box sums (from a
//! box-filtered copy of the image) instead of single pixels make the tests robust to noise, as BRIEF's smoothing
//! does.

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
    let (mut b1, mut d1, mut d2) = (usize::MAX, u32::MAX, u32::MAX);
    for (j, f) in to.iter().enumerate() {
        let dist = hamming(d, f);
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

/// What describing a keyframe's points reads, computed once per keyframe: its intensities
/// averaged over 5×5 boxes (separable running sums), so that each test of a descriptor reads two
/// values, and per row the prefix sums of `I` and `x·I`, so that a row of the orientation's disc
/// costs two differences instead of a pass over its pixels.
pub struct BoxFiltered {
    width: usize,
    height: usize,
    values: Vec<f32>,
    /// `(width + 1)` entries per row: `Σ_{x' < x} I(x', y)` and `Σ_{x' < x} x'·I(x', y)`.
    row_sums: Vec<f64>,
    row_moments: Vec<f64>,
}

impl BoxFiltered {
    pub fn new(level: &ImageLevel) -> Self {
        let (w, h) = (level.width, level.height);
        let r = BOX_RADIUS as usize;
        // Rows first, then columns; border pixels (never read by a descriptor) are left 0.
        let mut rows = vec![0.0f32; w * h];
        for y in 0..h {
            let line = &level.data[y * w..(y + 1) * w];
            if w <= 2 * r {
                continue;
            }
            let mut acc: f32 = line[..2 * r + 1].iter().map(|p| p[0]).sum();
            rows[y * w + r] = acc;
            for x in r + 1..w - r {
                acc += line[x + r][0] - line[x - r - 1][0];
                rows[y * w + x] = acc;
            }
        }
        // Columns as running sums of whole rows (row-major, cache friendly).
        let mut values = vec![0.0f32; w * h];
        if h > 2 * r {
            let mut acc = vec![0.0f32; w];
            for y in 0..=2 * r {
                for (a, v) in acc.iter_mut().zip(&rows[y * w..(y + 1) * w]) {
                    *a += v;
                }
            }
            values[r * w..(r + 1) * w].copy_from_slice(&acc);
            for y in r + 1..h - r {
                let (add, sub) = (&rows[(y + r) * w..(y + r + 1) * w], &rows[(y - r - 1) * w..(y - r) * w]);
                for ((a, p), m) in acc.iter_mut().zip(add).zip(sub) {
                    *a += p - m;
                }
                values[y * w..(y + 1) * w].copy_from_slice(&acc);
            }
        }
        let mut row_sums = vec![0.0f64; (w + 1) * h];
        let mut row_moments = vec![0.0f64; (w + 1) * h];
        for y in 0..h {
            let (mut sum, mut moment) = (0.0f64, 0.0f64);
            for (x, p) in level.data[y * w..(y + 1) * w].iter().enumerate() {
                let i = p[0] as f64;
                sum += i;
                moment += x as f64 * i;
                row_sums[y * (w + 1) + x + 1] = sum;
                row_moments[y * (w + 1) + x + 1] = moment;
            }
        }
        BoxFiltered { width: w, height: h, values, row_sums, row_moments }
    }

    /// `Σ I` and `Σ (x' − x)·I` over the pixels `x − span ..= x + span` of row `y`.
    fn row_span(&self, x: i64, y: i64, span: i64) -> (f64, f64) {
        let row = y as usize * (self.width + 1);
        let (a, b) = (row + (x - span) as usize, row + (x + span + 1) as usize);
        let sum = self.row_sums[b] - self.row_sums[a];
        (sum, self.row_moments[b] - self.row_moments[a] - x as f64 * sum)
    }

    fn at(&self, x: i64, y: i64) -> f32 {
        self.values[y as usize * self.width + x as usize]
    }
}

/// Whether a descriptor can be computed at pixel `(u, v)` of a `width × height` image.
pub fn describable(u: f64, v: f64, width: usize, height: usize) -> bool {
    let m = (PATCH_RADIUS + 1) as f64;
    u >= m && v >= m && u < width as f64 - m && v < height as f64 - m
}

/// Orientation bins of the precomputed turned test patterns (12° each, as ORB's).
const ANGLE_BINS: usize = 30;

/// The test pairs turned to each orientation bin, as integer offsets.
fn turned_pairs() -> &'static Vec<[[i32; 4]; 256]> {
    static TURNED: std::sync::OnceLock<Vec<[[i32; 4]; 256]>> = std::sync::OnceLock::new();
    TURNED.get_or_init(|| {
        (0..ANGLE_BINS)
            .map(|bin| {
                let (s, c) = (2.0 * std::f64::consts::PI * bin as f64 / ANGLE_BINS as f64).sin_cos();
                let turn = |dx: f64, dy: f64| [(c * dx - s * dy).round() as i32, (s * dx + c * dy).round() as i32];
                let mut out = [[0i32; 4]; 256];
                for (o, p) in out.iter_mut().zip(test_pairs().iter()) {
                    let (a, b) = (turn(p[0], p[1]), turn(p[2], p[3]));
                    *o = [a[0], a[1], b[0], b[1]];
                }
                out
            })
            .collect()
    })
}

/// The oriented descriptor at pixel `(u, v)`, or `None` too near the border or on a flat patch.
pub fn describe(level: &ImageLevel, boxes: &BoxFiltered, u: f64, v: f64) -> Option<Descriptor> {
    if !describable(u, v, level.width, level.height) {
        return None;
    }
    let (x, y) = (u.round() as i64, v.round() as i64);
    // Orientation: the intensity centroid over the disc, row by row from the prefix sums.
    debug_assert!(boxes.width == level.width && boxes.height == level.height);
    let (mut m10, mut m01) = (0.0f64, 0.0f64);
    for dy in -PATCH_RADIUS..=PATCH_RADIUS {
        let span = ((PATCH_RADIUS * PATCH_RADIUS - dy * dy) as f64).sqrt() as i64;
        let (sum, moment) = boxes.row_span(x, y + dy, span);
        m10 += moment;
        m01 += dy as f64 * sum;
    }
    if m10 == 0.0 && m01 == 0.0 {
        return None;
    }
    let angle = m01.atan2(m10).rem_euclid(2.0 * std::f64::consts::PI);
    let bin = ((angle / (2.0 * std::f64::consts::PI) * ANGLE_BINS as f64).round() as usize) % ANGLE_BINS;
    let mut bits = [0u64; 4];
    for (k, p) in turned_pairs()[bin].iter().enumerate() {
        if boxes.at(x + p[0] as i64, y + p[1] as i64) < boxes.at(x + p[2] as i64, y + p[3] as i64) {
            bits[k / 64] |= 1 << (k % 64);
        }
    }
    Some(Descriptor(bits))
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
    fn descriptors_match_under_rotation_and_differ_between_places() {
        let (w, h) = (200, 160);
        let a = textured(w, h, 0.0);
        let b = textured(w, h, 0.5);
        let (ia, ib) = (BoxFiltered::new(&a), BoxFiltered::new(&b));
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let mut same = Vec::new();
        let mut other = Vec::new();
        for &(dx, dy) in &[(10.0, 5.0), (-20.0, 12.0), (25.0, -15.0), (0.0, 30.0), (-30.0, -20.0)] {
            let da = describe(&a, &ia, cx + dx, cy + dy).unwrap();
            // The same scene point in the turned image (rotated by −0.5 about the centre).
            let (s, c) = (0.5f64).sin_cos();
            let (ub, vb) = (cx + c * dx - s * dy, cy + s * dx + c * dy);
            let db = describe(&b, &ib, ub, vb).unwrap();
            same.push(da.distance(&db));
            // A point 45 px away: a different patch of the texture.
            let dz = describe(&a, &ia, cx + dx + if dx > 0.0 { -45.0 } else { 45.0 }, cy + dy).unwrap();
            other.push(da.distance(&dz));
        }
        let worst_same = *same.iter().max().unwrap();
        let best_other = *other.iter().min().unwrap();
        assert!(worst_same < 40, "same point, turned: {same:?}");
        // Different patches: far apart on average (random bits differ in 128), and never as close
        // as the same point turned.
        let mean_other = other.iter().sum::<u32>() as f64 / other.len() as f64;
        assert!(mean_other > 100.0 && best_other > worst_same + 20, "different points: {other:?} (same: {same:?})");
        assert!(describe(&a, &ia, 3.0, 50.0).is_none());
    }
}
