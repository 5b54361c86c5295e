//! Pixel selection (DSO paper, section 3.2 "Candidate point selection").
//!
//! Points should be well spread over the image and lie where the gradient is strong *relative to
//! its surroundings*. The image is split into 32×32 regions; each region's threshold is the
//! median gradient magnitude plus a constant (7), smoothed over the neighbouring regions. Then
//! in every d×d block the pixel whose gradient projects most strongly onto a random direction is
//! taken, provided it passes the threshold. Where a 2d×2d block got nothing, the search is
//! repeated on pyramid level 1 with a lower threshold, and likewise for 4d×4d blocks on level 2:
//! weakly textured areas still get a few points. The block size d is adapted until about the
//! requested number of points is found.

use rayon::prelude::*;

use crate::image::{ImageLevel, Pyramid};

/// Side of the regions whose median gradient sets the local threshold.
pub const REGION_SIZE: usize = 32;

/// Parameters of the selector (DSO's defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelectionSettings {
    /// Added to a region's median gradient magnitude to form its threshold.
    pub gradient_threshold_add: f32,
    /// Threshold factor per coarser level (applied to the magnitude threshold).
    pub coarse_level_downweight: f32,
    /// Pixels closer than this to the image border are never selected (room for the residual
    /// pattern and for bilinear lookups on coarse levels).
    pub border: usize,
    /// Never select a pixel that is clipped at the first level ([`ImageLevel::clipping`]).
    pub skip_clipped: bool,
}

impl Default for SelectionSettings {
    fn default() -> Self {
        SelectionSettings { gradient_threshold_add: 7.0, coarse_level_downweight: 0.75, border: 4, skip_clipped: true }
    }
}

/// Which block size selected a pixel: the finest (1), the 2d fall-back (2) or the 4d one (4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SelectedPixel {
    pub x: usize,
    pub y: usize,
    pub kind: u8,
}

/// The squared gradient thresholds of the 32×32 regions of level 0, smoothed over each region's
/// 3×3 neighbourhood.
pub fn region_thresholds(level: &ImageLevel, add: f32) -> (Vec<f32>, usize, usize) {
    let rw = level.width.div_ceil(REGION_SIZE);
    let rh = level.height.div_ceil(REGION_SIZE);
    let mut raw = vec![0.0f32; rw * rh];
    // One row of regions per task (the medians are independent).
    raw.par_chunks_mut(rw).enumerate().for_each(|(ry, row)| {
        let mut buf = Vec::with_capacity(REGION_SIZE * REGION_SIZE);
        let (y0, y1) = (ry * REGION_SIZE, ((ry + 1) * REGION_SIZE).min(level.height));
        for (rx, out) in row.iter_mut().enumerate() {
            let (x0, x1) = (rx * REGION_SIZE, ((rx + 1) * REGION_SIZE).min(level.width));
            buf.clear();
            for y in y0..y1 {
                let pixels = &level.data[y * level.width + x0..y * level.width + x1];
                buf.extend(pixels.iter().map(|d| (d[1] * d[1] + d[2] * d[2]).to_bits()));
            }
            // The square root is monotone: the median magnitude is the root of the median
            // squared magnitude (the same element), one root per region instead of 1024. Squares
            // are ≥ +0, whose IEEE bit patterns sort as integers in the order of the values.
            let mid = buf.len() / 2;
            let (_, median, _) = buf.select_nth_unstable(mid);
            *out = f32::from_bits(*median).sqrt() + add;
        }
    });
    let mut smoothed = vec![0.0f32; rw * rh];
    for ry in 0..rh {
        for rx in 0..rw {
            let (mut sum, mut n) = (0.0f32, 0.0f32);
            for ny in ry.saturating_sub(1)..=(ry + 1).min(rh - 1) {
                for nx in rx.saturating_sub(1)..=(rx + 1).min(rw - 1) {
                    sum += raw[ny * rw + nx];
                    n += 1.0;
                }
            }
            let t = sum / n;
            smoothed[ry * rw + rx] = t * t;
        }
    }
    (smoothed, rw, rh)
}

/// 16 unit directions over the half circle (a gradient and its negative are equivalent):
/// `(cos, sin)` of `k π / 16` in f32, computed once (not per block).
#[inline]
fn direction(k: u64) -> (f32, f32) {
    static DIRECTIONS: std::sync::OnceLock<[(f32, f32); 16]> = std::sync::OnceLock::new();
    let table = DIRECTIONS.get_or_init(|| {
        std::array::from_fn(|k| {
            let angle = k as f32 * std::f32::consts::PI / 16.0;
            (angle.cos(), angle.sin())
        })
    });
    table[(k % 16) as usize]
}

/// A deterministic hash of a block and the seed, choosing the block's random direction.
fn block_hash(seed: u64, level: u64, bx: usize, by: usize) -> u64 {
    let mut h = seed ^ 0x9E37_79B9_7F4A_7C15;
    for v in [level, bx as u64, by as u64] {
        h ^= v.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_add(h << 6).wrapping_add(h >> 2);
        h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 31;
    }
    h
}

/// The pixel selector for one image: thresholds are computed once, then selection runs for as
/// many block sizes as needed.
pub struct PixelSelector<'a> {
    levels: [&'a ImageLevel; 3],
    /// Per level-0 pixel, bit `l` set when level `l`'s gradient passes the pixel's region
    /// threshold (scaled for that level); 0 within the border. The tests do not depend on the
    /// block size, so they are made once here rather than in every pass of the size search.
    passes: Vec<u8>,
    seed: u64,
}

impl<'a> PixelSelector<'a> {
    /// A selector over levels `first`, `first + 1`, `first + 2` of a pyramid (fewer when the
    /// pyramid is shorter). Coordinates returned are those of level `first`.
    pub fn new(pyramid: &'a Pyramid, first: usize, settings: SelectionSettings, seed: u64) -> Self {
        let n = pyramid.len();
        let l0 = pyramid.level(first.min(n - 1));
        let l1 = pyramid.level((first + 1).min(n - 1));
        let l2 = pyramid.level((first + 2).min(n - 1));
        let level_count = (n - first.min(n - 1)).min(3);
        let (thresholds, regions_w, _) = region_thresholds(l0, settings.gradient_threshold_add);
        let levels = [l0, l1, l2];
        let dw1 = settings.coarse_level_downweight * settings.coarse_level_downweight;
        let dw2 = dw1 * dw1;
        let (w, h, b) = (l0.width, l0.height, settings.border);
        let mut passes = vec![0u8; w * h];
        passes.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
            if y < b || y + b >= h {
                return;
            }
            let region_row = &thresholds[(y / REGION_SIZE) * regions_w..(y / REGION_SIZE + 1) * regions_w];
            // The rows of each level that hold this pixel (clamped like the coarse lookups).
            let rows: [&[[f32; 3]]; 3] = std::array::from_fn(|l| {
                let lvl = levels[l];
                let cy = (y >> l).min(lvl.height - 1);
                &lvl.data[cy * lvl.width..(cy + 1) * lvl.width]
            });
            let grad_sq = |d: [f32; 3]| d[1] * d[1] + d[2] * d[2];
            // Region by region, so each threshold is a constant of its inner loops, and level
            // by level, each loop over plain slices (no per-pixel level test). A coarse pixel
            // covers 2 or 4 level-0 pixels; the clamp repeats a coarse row's last pixel where
            // an odd level-0 width leaves it short.
            let (x_lo, x_hi) = (b, w.saturating_sub(b));
            for (rx, &th) in region_row.iter().enumerate() {
                let (lo, hi) = ((rx * REGION_SIZE).max(x_lo), ((rx + 1) * REGION_SIZE).min(x_hi));
                if lo >= hi {
                    continue;
                }
                for (o, d) in out[lo..hi].iter_mut().zip(&rows[0][lo..hi]) {
                    *o = (grad_sq(*d) > th) as u8;
                }
                for (l, t) in [(1usize, th * dw1), (2, th * dw2)].into_iter().take(level_count - 1) {
                    let row = rows[l];
                    let last = row.len() - 1;
                    for (x, o) in (lo..hi).zip(out[lo..hi].iter_mut()) {
                        *o |= ((grad_sq(row[(x >> l).min(last)]) > t) as u8) << l;
                    }
                }
                // A clipped pixel is never selected: its pattern could not be compared.
                if settings.skip_clipped && l0.clipping.is_finite() {
                    for (o, d) in out[lo..hi].iter_mut().zip(&rows[0][lo..hi]) {
                        if d[0] >= l0.clipping {
                            *o = 0;
                        }
                    }
                }
            }
        });
        PixelSelector { levels, passes, seed }
    }

    /// |g · dir| of level `l`'s gradient at level-0 pixel (x, y).
    #[inline]
    fn directional(&self, l: usize, x: usize, y: usize, dir: (f32, f32)) -> f32 {
        let lvl = self.levels[l];
        let (cx, cy) = ((x >> l).min(lvl.width - 1), (y >> l).min(lvl.height - 1));
        let d = lvl.data[cy * lvl.width + cx];
        (d[1] * dir.0 + d[2] * dir.1).abs()
    }

    /// Select with finest block size `d` (≥ 1). Blocks of 4d are scanned in row-major order;
    /// results are deterministic for a given seed.
    pub fn select_with_block(&self, d: usize) -> Vec<SelectedPixel> {
        let d = d.max(1);
        // Each band of 4d-blocks is independent; the bands' pixels are joined in row order, so
        // the result is the same with any number of threads.
        let bands: Vec<usize> = (0..self.levels[0].height).step_by(4 * d).collect();
        let per_band: Vec<Vec<SelectedPixel>> = bands.par_iter().map(|&y4| self.select_band(y4, d)).collect();
        per_band.concat()
    }

    /// The pixels of the row of 4d-blocks starting at level-0 row `y4`, left to right.
    fn select_band(&self, y4: usize, d: usize) -> Vec<SelectedPixel> {
        let (w, h) = (self.levels[0].width, self.levels[0].height);
        let mut out = Vec::new();
        for x4 in (0..w).step_by(4 * d) {
            let dir4 = direction(block_hash(self.seed, 4, x4, y4));
            let mut best4: Option<(usize, usize, f32)> = None;
            let mut found_in_4 = false;
            for y2 in (y4..(y4 + 4 * d).min(h)).step_by(2 * d) {
                for x2 in (x4..(x4 + 4 * d).min(w)).step_by(2 * d) {
                    let dir2 = direction(block_hash(self.seed, 2, x2, y2));
                    let mut best2: Option<(usize, usize, f32)> = None;
                    let mut found_in_2 = false;
                    for y1 in (y2..(y2 + 2 * d).min(h)).step_by(d) {
                        for x1 in (x2..(x2 + 2 * d).min(w)).step_by(d) {
                            let dir1 = direction(block_hash(self.seed, 1, x1, y1));
                            let mut best1: Option<(usize, usize, f32)> = None;
                            for y in y1..(y1 + d).min(h) {
                                let row = &self.passes[y * w..(y + 1) * w];
                                for x in x1..(x1 + d).min(w) {
                                    let bits = row[x];
                                    if bits == 0 {
                                        continue;
                                    }
                                    if bits & 1 != 0 {
                                        let v = self.directional(0, x, y, dir1);
                                        if best1.is_none_or(|(_, _, bv)| v > bv) {
                                            best1 = Some((x, y, v));
                                        }
                                    }
                                    if found_in_2 || best1.is_some() {
                                        continue;
                                    }
                                    if bits & 2 != 0 {
                                        let v = self.directional(1, x, y, dir2);
                                        if best2.is_none_or(|(_, _, bv)| v > bv) {
                                            best2 = Some((x, y, v));
                                        }
                                    }
                                    if found_in_4 {
                                        continue;
                                    }
                                    if bits & 4 != 0 {
                                        let v = self.directional(2, x, y, dir4);
                                        if best4.is_none_or(|(_, _, bv)| v > bv) {
                                            best4 = Some((x, y, v));
                                        }
                                    }
                                }
                            }
                            if let Some((x, y, _)) = best1 {
                                out.push(SelectedPixel { x, y, kind: 1 });
                                found_in_2 = true;
                                found_in_4 = true;
                            }
                        }
                    }
                    if !found_in_2 {
                        if let Some((x, y, _)) = best2 {
                            out.push(SelectedPixel { x, y, kind: 2 });
                            found_in_4 = true;
                        }
                    }
                }
            }
            if !found_in_4 {
                if let Some((x, y, _)) = best4 {
                    out.push(SelectedPixel { x, y, kind: 4 });
                }
            }
        }
        out
    }

    /// About `wanted` pixels: the largest block size whose selection still reaches `wanted`,
    /// thinned at random (deterministically) down to `wanted`. A weakly textured image may give
    /// fewer.
    pub fn select(&self, wanted: usize) -> Vec<SelectedPixel> {
        self.select_near(wanted, self.initial_block_size(wanted)).0
    }

    /// A first guess of the block size for `wanted` pixels: each block of d² pixels yields at
    /// most one, and about half the blocks do.
    pub fn initial_block_size(&self, wanted: usize) -> usize {
        let l0 = self.levels[0];
        (((l0.width * l0.height) as f64 / (2.0 * wanted.max(1) as f64)).sqrt().round() as usize).max(1)
    }

    /// [`Self::select`], searching the block size from `start` (e.g. the last keyframe's: the
    /// count changes little between keyframes, so two passes usually suffice). Returns the
    /// pixels and the block size found.
    pub fn select_near(&self, wanted: usize, start: usize) -> (Vec<SelectedPixel>, usize) {
        if wanted == 0 {
            return (Vec::new(), start.max(1));
        }
        // Bracket the boundary count(lo) ≥ wanted > count(hi) by galloping from `start`, then
        // bisect (the count falls as the block size grows).
        // Blocks larger than the image all see the whole image: no larger size is needed.
        let largest = self.levels[0].width.max(self.levels[0].height).max(1);
        let mut d = start.clamp(1, largest);
        let mut sel = self.select_with_block(d);
        let (mut lo, mut best, mut hi);
        if sel.len() >= wanted {
            lo = d;
            best = sel;
            let mut step = 1;
            loop {
                if lo == largest {
                    return (thin(best, wanted, self.seed), lo);
                }
                let next = (lo + step).min(largest);
                let probe = self.select_with_block(next);
                if probe.len() < wanted {
                    hi = next;
                    break;
                }
                lo = next;
                best = probe;
                step *= 2;
            }
        } else {
            hi = d;
            let mut step = 1;
            loop {
                if d == 1 {
                    // Too little texture for `wanted` even with the finest blocks.
                    return (sel, 1);
                }
                d = d.saturating_sub(step).max(1);
                sel = self.select_with_block(d);
                if sel.len() >= wanted {
                    lo = d;
                    best = sel;
                    break;
                }
                hi = d;
                step *= 2;
            }
        }
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            let probe = self.select_with_block(mid);
            if probe.len() >= wanted {
                lo = mid;
                best = probe;
            } else {
                hi = mid;
            }
        }
        (thin(best, wanted, self.seed), lo)
    }
}

/// Keep `wanted` of the pixels, chosen by a seeded shuffle, returned in their original order.
fn thin(mut pixels: Vec<SelectedPixel>, wanted: usize, seed: u64) -> Vec<SelectedPixel> {
    if pixels.len() <= wanted {
        return pixels;
    }
    let mut keys: Vec<(u64, usize)> =
        (0..pixels.len()).map(|i| (block_hash(seed, 99, pixels[i].x, pixels[i].y), i)).collect();
    keys.sort_unstable();
    let mut keep = vec![false; pixels.len()];
    for &(_, i) in keys.iter().take(wanted) {
        keep[i] = true;
    }
    let mut k = 0;
    pixels.retain(|_| {
        k += 1;
        keep[k - 1]
    });
    pixels
}

/// Select about `wanted` pixels on level `first` of a pyramid.
pub fn select_pixels(pyramid: &Pyramid, first: usize, wanted: usize, settings: SelectionSettings, seed: u64) -> Vec<SelectedPixel> {
    PixelSelector::new(pyramid, first, settings, seed).select(wanted)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Image;

    /// A smooth, textured test image: sums of sinusoids of several frequencies and a few
    /// edges, with a flat region (no gradient) in the top-left quadrant.
    fn textured(w: usize, h: usize) -> Image {
        Image::from_fn(w, h, |x, y| {
            if x < w / 4 && y < h / 4 {
                return 100.0;
            }
            let (xf, yf) = (x as f32, y as f32);
            let v = 128.0
                + 40.0 * (xf * 0.11 + yf * 0.05).sin()
                + 30.0 * (xf * 0.023 - yf * 0.17).cos()
                + 20.0 * ((xf * 0.31).sin() * (yf * 0.27).cos())
                + if (x / 37 + y / 23) % 2 == 0 { 15.0 } else { -15.0 };
            v.clamp(0.0, 255.0)
        })
    }

    #[test]
    fn returns_requested_count_and_is_deterministic() {
        let img = textured(640, 480);
        let pyr = Pyramid::new(&img, 5);
        for wanted in [500, 2000, 4000] {
            let a = select_pixels(&pyr, 0, wanted, SelectionSettings::default(), 7);
            let n = a.len() as f64;
            assert!((n - wanted as f64).abs() <= 0.1 * wanted as f64, "wanted {wanted}, got {n}");
            let b = select_pixels(&pyr, 0, wanted, SelectionSettings::default(), 7);
            assert_eq!(a, b);
        }
        let c = select_pixels(&pyr, 0, 2000, SelectionSettings::default(), 8);
        assert_ne!(select_pixels(&pyr, 0, 2000, SelectionSettings::default(), 7), c);
        // Thresholds, pass masks and block bands are computed in parallel: the thread count
        // must not change the pixels or their order.
        let with_threads = |n: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap();
            pool.install(|| select_pixels(&pyr, 0, 2000, SelectionSettings::default(), 7))
        };
        assert_eq!(with_threads(1), with_threads(3));
        assert_eq!(with_threads(1), select_pixels(&pyr, 0, 2000, SelectionSettings::default(), 7));
    }

    /// Brightened so that a good part clips: no clipped pixel is selected, and the selection
    /// still finds its points among the others.
    #[test]
    fn clipped_pixels_are_not_selected() {
        let bright = textured(640, 480);
        let bright = Image::from_fn(640, 480, |x, y| (bright.at(x, y) * 1.6).min(255.0));
        let clipped = bright.data.iter().filter(|&&v| v >= 250.0).count();
        assert!(clipped > bright.data.len() / 10, "{clipped} clipped pixels");
        let plain = select_pixels(&Pyramid::new(&bright, 5), 0, 2000, SelectionSettings::default(), 3);
        assert!(plain.iter().any(|p| bright.at(p.x, p.y) >= 250.0), "the case should tempt the selector");
        let sel = select_pixels(&Pyramid::new(&bright, 5).with_clipping(250.0), 0, 2000, SelectionSettings::default(), 3);
        assert!(sel.len() > 1500, "{} selected", sel.len());
        assert!(sel.iter().all(|p| bright.at(p.x, p.y) < 250.0));
    }

    #[test]
    fn points_are_spread_over_textured_regions_and_avoid_flat_ones() {
        let (w, h) = (640, 480);
        let img = textured(w, h);
        let pyr = Pyramid::new(&img, 5);
        let sel = select_pixels(&pyr, 0, 2000, SelectionSettings::default(), 1);
        let (cw, ch) = (w / 64, h / 64);
        let mut counts = vec![0; cw * ch];
        for p in &sel {
            assert!(p.x >= 4 && p.y >= 4 && p.x < w - 4 && p.y < h - 4);
            assert!([1, 2, 4].contains(&p.kind));
            if p.x / 64 < cw && p.y / 64 < ch {
                counts[(p.y / 64) * cw + p.x / 64] += 1;
            }
        }
        for cy in 0..ch {
            for cx in 0..cw {
                let (x0, y0) = (cx * 64, cy * 64);
                let flat = x0 + 64 <= w / 4 && y0 + 64 <= h / 4;
                let c = counts[cy * cw + cx];
                if flat {
                    assert_eq!(c, 0, "flat cell ({cx},{cy}) got points");
                } else if x0 >= 8 && y0 >= 8 && x0 + 64 <= w - 8 && y0 + 64 <= h - 8 && !(x0 < w / 4 + 8 && y0 < h / 4 + 8) {
                    assert!(c >= 5, "textured cell ({cx},{cy}) got only {c} points");
                }
            }
        }
    }

    #[test]
    fn weak_texture_falls_back_to_coarser_blocks() {
        // A faint gradient everywhere and one strong edge: the faint area must still be covered
        // (by kind 2/4 picks), the strong edge must not take all points.
        let img = Image::from_fn(320, 240, |x, y| {
            let faint = 100.0 + 30.0 * ((x as f32) * 0.09).sin() * ((y as f32) * 0.07).cos();
            if x > 280 { faint + 80.0 } else { faint }
        });
        let pyr = Pyramid::new(&img, 5);
        let sel = select_pixels(&pyr, 0, 800, SelectionSettings::default(), 3);
        let far_from_edge = sel.iter().filter(|p| p.x < 200).count();
        assert!(far_from_edge > sel.len() / 3, "{far_from_edge} of {}", sel.len());
        assert!(sel.iter().any(|p| p.kind > 1), "no coarse-level picks");
    }

    #[test]
    fn any_image_size_and_count_terminates() {
        // Tiny images, where every block size sees the whole image, and counts above and below
        // what the image offers.
        for (w, h) in [(1, 1), (2, 3), (9, 9), (12, 40), (64, 48)] {
            let pyr = Pyramid::new(&textured(w, h), 5);
            let s = PixelSelector::new(&pyr, 0, SelectionSettings::default(), 2);
            for wanted in [1, 2, 5, 100, 10_000] {
                for start in [1, 3, 1000, usize::MAX / 4] {
                    let (sel, d) = s.select_near(wanted, start);
                    assert!(sel.len() <= wanted.max(1) && d >= 1);
                }
            }
        }
    }

    #[test]
    fn selection_on_a_flat_image_is_empty() {
        let img = Image::from_fn(128, 96, |_, _| 50.0);
        let pyr = Pyramid::new(&img, 5);
        assert!(select_pixels(&pyr, 0, 500, SelectionSettings::default(), 0).is_empty());
    }
}
