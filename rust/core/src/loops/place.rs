//! Place recognition: a database of marginalized keyframes, each described by its map points'
//! binary descriptors, and the shortlist of earlier keyframes a new one may be revisiting.
//!
//! There is no trained vocabulary (nothing is downloaded): the "words" are locality-sensitive
//! hashes of the descriptors, a few fixed subsets of 12 bits each. A descriptor of the same scene
//! point seen again differs in a small fraction of its bits, so it keeps at least one of its
//! words with high probability; keyframes are then ranked by their shared words, each weighted by
//! its inverse document frequency (words that every keyframe has say nothing).

use super::descriptor::{describe, Descriptor, DescriptorSet};
use crate::camera::PinholeCamera;
use crate::image::{ImageLevel, Pyramid};

/// Hash tables (bit subsets) and bits per word.
const TABLES: usize = 4;
const WORD_BITS: usize = 12;

fn word_bits() -> &'static [[u8; WORD_BITS]; TABLES] {
    static BITS: std::sync::OnceLock<[[u8; WORD_BITS]; TABLES]> = std::sync::OnceLock::new();
    BITS.get_or_init(|| {
        // Disjoint subsets of a fixed permutation of the 256 bits.
        let mut order: Vec<u8> = (0..=255u8).collect();
        let mut state = 0xD1B5_4A32_D192_ED03u64;
        for i in (1..order.len()).rev() {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            order.swap(i, (state >> 33) as usize % (i + 1));
        }
        let mut bits = [[0u8; WORD_BITS]; TABLES];
        for (t, table) in bits.iter_mut().enumerate() {
            table.copy_from_slice(&order[t * WORD_BITS..(t + 1) * WORD_BITS]);
        }
        bits
    })
}

fn words_of(d: &Descriptor) -> [u32; TABLES] {
    let mut out = [0u32; TABLES];
    for (t, table) in word_bits().iter().enumerate() {
        let mut w = 0u32;
        for (k, &b) in table.iter().enumerate() {
            w |= (d.bit(b as usize) as u32) << k;
        }
        out[t] = ((t as u32) << WORD_BITS) | w;
    }
    out
}

/// Most features a place keeps. Matching two places costs the product of their feature counts
/// (and describing, the count): on the loops of `benchmarks/bench_loops.py`, whose keyframes
/// leave the window with 350–950 points, thinning to 600 cut the loop work by a seventh (to
/// 500: a quarter) and found as many loops, none false. Fewer features mean fewer geometric
/// inliers (a loop needs 30), so the cap stays above most keyframes' count.
pub const MAX_FEATURES: usize = 600;

/// One described map point of a keyframe.
#[derive(Debug, Clone, Copy)]
pub struct PlaceFeature {
    /// Level-0 pixel in the keyframe and inverse depth there.
    pub pixel: [f64; 2],
    pub idepth: f64,
    pub descriptor: Descriptor,
}

/// A keyframe as place recognition keeps it.
#[derive(Debug, Clone)]
pub struct Place {
    pub keyframe: usize,
    pub segment: usize,
    pub features: Vec<PlaceFeature>,
    /// The features' descriptors laid out for the matching scans, built once per keyframe.
    pub descriptors: DescriptorSet,
    /// The keyframe's image at pyramid level 1, 8-bit, for the photometric check.
    pub width: usize,
    pub height: usize,
    pub image: Vec<u8>,
    words: Vec<u32>,
}

impl Place {
    /// Describe keyframe `keyframe`'s points (level-0 pixel, inverse depth) on its pyramid.
    pub fn new(keyframe: usize, segment: usize, pyramid: &Pyramid, points: &[([f64; 2], f64)]) -> Self {
        let level0 = pyramid.level(0);
        // In row order: neighbouring points then read the same image rows (from cache).
        let mut order: Vec<&([f64; 2], f64)> = points.iter().collect();
        order.sort_by(|a, b| a.0[1].total_cmp(&b.0[1]).then(a.0[0].total_cmp(&b.0[0])));
        // Evenly thinned in that order (spread over the image like the points themselves).
        if order.len() > MAX_FEATURES {
            let n = order.len();
            order = (0..MAX_FEATURES).map(|k| order[k * n / MAX_FEATURES]).collect();
        }
        let features: Vec<PlaceFeature> = order
            .into_iter()
            .filter(|(_, idepth)| *idepth > 0.0 && idepth.is_finite())
            .filter_map(|&(pixel, idepth)| {
                describe(level0, pixel[0], pixel[1]).map(|descriptor| PlaceFeature { pixel, idepth, descriptor })
            })
            .collect();
        let mut words: Vec<u32> = features.iter().flat_map(|f| words_of(&f.descriptor)).collect();
        words.sort_unstable();
        words.dedup();
        let coarse: &ImageLevel = if pyramid.len() > 1 { pyramid.level(1) } else { level0 };
        // Rounded by adding one half (no libm call on the baseline target; the same for non-negatives).
        let image = coarse.data.iter().map(|p| (p[0].clamp(0.0, 255.0) + 0.5) as u8).collect();
        let descriptors = DescriptorSet::new(features.iter().map(|f| f.descriptor.0).collect());
        Place { keyframe, segment, features, descriptors, width: coarse.width, height: coarse.height, image, words }
    }

    /// Bilinear intensity of the stored level-1 image at level-0 pixel `(u, v)`.
    pub fn intensity_at(&self, u: f64, v: f64) -> Option<f64> {
        // Level-1 coordinates with pixel centres at integers: (u + 0.5) / 2 − 0.5.
        let (x, y) = ((u + 0.5) * 0.5 - 0.5, (v + 0.5) * 0.5 - 0.5);
        if !(x >= 0.0 && y >= 0.0 && x < (self.width - 1) as f64 && y < (self.height - 1) as f64) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let at = |xx: usize, yy: usize| self.image[yy * self.width + xx] as f64;
        Some(
            (1.0 - fy) * ((1.0 - fx) * at(x0, y0) + fx * at(x0 + 1, y0))
                + fy * ((1.0 - fx) * at(x0, y0 + 1) + fx * at(x0 + 1, y0 + 1)),
        )
    }

    /// A feature's point in the keyframe's camera coordinates.
    pub fn point(&self, k: usize, camera: &PinholeCamera) -> nalgebra::Vector3<f64> {
        let f = &self.features[k];
        camera.ray(f.pixel[0], f.pixel[1]) / f.idepth
    }
}

/// How far a keyframe's view has moved from another's: the RMS image displacement of its points
/// (level-0 pixel, inverse depth) carried into the other camera by `t_other_self` (this camera
/// to the other's), over the image diagonal. Points that leave the other camera's front count
/// as a whole diagonal. Every `stride`-th point is used.
pub fn view_shift(points: &[([f64; 2], f64)], camera: &PinholeCamera, t_other_self: &crate::geometry::Se3, stride: usize) -> f64 {
    let diagonal = ((camera.width * camera.width + camera.height * camera.height) as f64).sqrt();
    let (mut sum, mut n) = (0.0, 0usize);
    for &(pixel, idepth) in points.iter().step_by(stride.max(1)) {
        if !(idepth > 0.0 && idepth.is_finite()) {
            continue;
        }
        let moved = camera.project(&t_other_self.transform(&(camera.ray(pixel[0], pixel[1]) / idepth)));
        let d = moved.map_or(diagonal, |m| ((m.x - pixel[0]).powi(2) + (m.y - pixel[1]).powi(2)).sqrt().min(diagonal));
        sum += d * d;
        n += 1;
    }
    if n == 0 {
        return 1.0;
    }
    (sum / n as f64).sqrt() / diagonal
}

/// Every marginalized keyframe's place, with the inverted word index.
#[derive(Debug, Clone, Default)]
pub struct PlaceDatabase {
    pub places: Vec<Place>,
    /// The places (slots) that have each word, indexed by the word itself (there are only
    /// `TABLES << WORD_BITS` of them: no hashing on the query's thousands of lookups).
    index: Vec<Vec<u32>>,
}

impl PlaceDatabase {
    pub fn add(&mut self, place: Place) {
        let slot = self.places.len();
        for &w in &place.words {
            if self.index.is_empty() {
                self.index = vec![Vec::new(); TABLES << WORD_BITS];
            }
            self.index[w as usize].push(slot as u32);
        }
        self.places.push(place);
    }

    pub fn len(&self) -> usize {
        self.places.len()
    }

    pub fn is_empty(&self) -> bool {
        self.places.is_empty()
    }

    pub fn get(&self, keyframe: usize) -> Option<&Place> {
        self.places.iter().find(|p| p.keyframe == keyframe)
    }

    /// Up to `count` earlier places of `query`'s segment, at least `min_gap` keyframe ids back,
    /// ranked by their idf-weighted shared words (normalized by both word counts); the score is
    /// returned with each.
    pub fn shortlist(&self, query: &Place, min_gap: usize, count: usize) -> Vec<(usize, f64)> {
        let n = self.places.len().max(1) as f64;
        let eligible: Vec<bool> =
            self.places.iter().map(|p| p.segment == query.segment && p.keyframe + min_gap <= query.keyframe).collect();
        let mut scores = vec![0.0f64; self.places.len()];
        for w in &query.words {
            let Some(slots) = self.index.get(*w as usize).filter(|s| !s.is_empty()) else { continue };
            // Words that half the keyframes have say little (and cost the most to count).
            if 2 * slots.len() > self.places.len() {
                continue;
            }
            let idf = (n / slots.len() as f64).ln();
            for &s in slots {
                if eligible[s as usize] {
                    scores[s as usize] += idf;
                }
            }
        }
        let mut ranked: Vec<(usize, f64)> = scores
            .into_iter()
            .enumerate()
            .filter(|(_, v)| *v > 0.0)
            .map(|(s, v)| (s, v / ((self.places[s].words.len() * query.words.len()) as f64).sqrt().max(1.0)))
            .collect();
        let mean = ranked.iter().map(|r| r.1).sum::<f64>() / ranked.len().max(1) as f64;
        if crate::diagnostics::enabled() && !ranked.is_empty() {
            let top = ranked.iter().map(|r| r.1).fold(0.0, f64::max);
            eprintln!("shortlist kf {}: {} scored, top {top:.3}, mean {mean:.3}, ratio {:.2}", query.keyframe, ranked.len(), top / mean);
        }
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        ranked.truncate(count);
        ranked
    }
}

