//! Dark frames brightened before tracking, with the gain told to the brightness model.
//!
//! DSO's photometric thresholds are absolute intensities tuned for well-exposed 8-bit frames:
//! pixel selection adds 7 grey levels to a region's median gradient, the Huber threshold is 9,
//! outlier energies and the initializer's depth regularization are fixed numbers. A dark frame
//! shows the same scene with a fraction of the contrast, so fewer and weaker points pass the
//! selection and the initializer's regularization outweighs the photometric error: on the
//! shared 7-Scenes frames at a quarter of their brightness (rounded to 8 bits) the initializer
//! settled 90° off the true translation direction and the APE went from 0.087 to 0.21 m.
//!
//! So dark frames are brightened: when a frame's 99th-percentile intensity, times the gain in
//! use, falls below a threshold (half the 8-bit range), the gain is set to lift it to a target
//! (about where well-exposed frames are), and the frame's exposure is multiplied by the gain:
//! the image model `I ∝ t · B` holds for the brightened frame with exposure `g · t`, so the
//! affine brightness model, which compares exposures between frames, stays exact. The gain is
//! held while the brightened frames stay within range, since the tracker compares RMSEs between
//! frames, and a gain that moved with every frame would move them too; it changes only where
//! the light does (as at an exposure jump, which the tracker already handles). Frames that never
//! fall below the threshold are untouched.
//!
//! Brightening scales the sensor noise too, and the same absolute thresholds were tuned on
//! frames with a noise of 1-3 grey levels: a new gain is therefore capped so that the
//! brightened noise stays below a maximum (on KITTI 00 at a quarter of its brightness with a
//! noise of 3 grey levels, the uncapped gain of 3 made a wrong map in TrajNet mode, 2.1 m APE
//! against 0.52 m unbrightened).

use crate::image::{Image, ImageLevel};

/// Every how many pixels (in each direction) the percentile is sampled.
const SAMPLE_STRIDE: usize = 4;

/// The fraction of sampled pixels at or below the percentile that sets the gain.
const PERCENTILE: f64 = 0.99;

/// The intensity below which `PERCENTILE` of the image lies, to the nearest grey level below
/// (a histogram of every `SAMPLE_STRIDE`-th pixel in both directions; values above 255 count
/// as 255).
pub fn bright_percentile(image: &Image) -> f64 {
    let mut histogram = [0u32; 256];
    let mut count = 0u32;
    for row in image.data.chunks(image.width.max(1)).step_by(SAMPLE_STRIDE) {
        for &v in row.iter().step_by(SAMPLE_STRIDE) {
            // Finite by construction (`Image::new` refuses NaN); negative values count as 0.
            histogram[v.clamp(0.0, 255.0) as usize] += 1;
            count += 1;
        }
    }
    let needed = (PERCENTILE * count as f64).ceil() as u32;
    let mut seen = 0u32;
    for (level, &n) in histogram.iter().enumerate() {
        seen += n;
        if seen >= needed.max(1) {
            return level as f64;
        }
    }
    255.0
}

/// The standard deviation of the image noise in grey levels, from the median magnitude of a
/// Laplacian-like 3×3 filter that cancels planes and is 6σ-distributed on white noise
/// (Immerkær, "Fast noise variance estimation", 1996; the median instead of the mean, so that
/// edges count less), sampled like the percentile.
pub fn noise_level(image: &Image) -> f64 {
    let d = &image.data;
    immerkaer(image.width, image.height, |i| d[i])
}

/// [`noise_level`] of a pyramid level's intensities.
pub fn level_noise(level: &ImageLevel) -> f64 {
    let d = &level.data;
    immerkaer(level.width, level.height, |i| d[i][0])
}

fn immerkaer(w: usize, h: usize, at: impl Fn(usize) -> f32) -> f64 {
    if w < 3 || h < 3 {
        return 0.0;
    }
    let mut responses: Vec<f32> = Vec::with_capacity((w / SAMPLE_STRIDE + 1) * (h / SAMPLE_STRIDE + 1));
    for y in (1..h - 1).step_by(SAMPLE_STRIDE) {
        let (above, row, below) = ((y - 1) * w, y * w, (y + 1) * w);
        for x in (1..w - 1).step_by(SAMPLE_STRIDE) {
            let corners = at(above + x - 1) + at(above + x + 1) + at(below + x - 1) + at(below + x + 1);
            let sides = at(above + x) + at(below + x) + at(row + x - 1) + at(row + x + 1);
            responses.push((corners - 2.0 * sides + 4.0 * at(row + x)).abs());
        }
    }
    let mid = responses.len() / 2;
    let (_, median, _) = responses.select_nth_unstable_by(mid, f32::total_cmp);
    // The median of |N(0, (6σ)²)| is 0.6745 · 6σ.
    f64::from(*median) / (0.6745 * 6.0)
}

/// The gain dark frames are brightened by, held from frame to frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DarkFrameGain {
    /// Brightened percentiles below this ask for a new gain (0: never brighten).
    pub threshold: f64,
    /// What a new gain lifts the percentile to.
    pub target: f64,
    pub max_gain: f64,
    /// A new gain leaves the noise ([`noise_level`]) at most this high (0: no cap).
    pub max_noise: f64,
    gain: f64,
}

/// A capped gain is held until the one the frames allow moves by more than this fraction.
const HOLD: f64 = 0.1;

impl DarkFrameGain {
    pub fn new(threshold: f64, target: f64, max_gain: f64, max_noise: f64) -> Self {
        DarkFrameGain { threshold, target: target.max(threshold), max_gain: max_gain.max(1.0), max_noise, gain: 1.0 }
    }

    /// The gain for the next frame, `image`.
    pub fn update(&mut self, image: &Image) -> f64 {
        if self.threshold.is_nan() || self.threshold <= 0.0 {
            return 1.0;
        }
        let p = bright_percentile(image);
        // Too dark even with the gain in use, or brightened past the 8-bit range: a new gain
        // (1 again once the frames are bright enough by themselves).
        if self.gain * p < self.threshold || (self.gain > 1.0 && self.gain * p > 255.0) {
            let mut wanted = if p >= self.threshold { 1.0 } else { (self.target / p.max(1.0)).clamp(1.0, self.max_gain) };
            if wanted > 1.0 && self.max_noise > 0.0 {
                wanted = wanted.min(self.max_noise / noise_level(image).max(1e-6)).max(1.0);
            }
            // Below the threshold under a noise cap, every frame asks again: keep the gain
            // unless the allowed one moved (RMSEs stay comparable between frames).
            if wanted == 1.0 || (wanted / self.gain - 1.0).abs() > HOLD {
                self.gain = wanted;
            }
        }
        self.gain
    }

    /// Start again at gain 1.
    pub fn reset(&mut self) {
        self.gain = 1.0;
    }
}

/// `image` multiplied by `gain`.
pub fn brightened(image: &Image, gain: f64) -> Image {
    let g = gain as f32;
    Image { width: image.width, height: image.height, data: image.data.iter().map(|&v| v * g).collect() }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(width: usize, height: usize, top: f32) -> Image {
        // Every grey level of 0..=99 (scaled to `top`) equally often among the sampled pixels.
        Image::from_fn(width, height, |x, y| top * ((x / SAMPLE_STRIDE + 7 * (y / SAMPLE_STRIDE)) % 100) as f32 / 99.0)
    }

    #[test]
    fn the_percentile_is_that_of_the_brightest_pixels() {
        // The 99th percentile of levels 0..=99 is near the top.
        let p = bright_percentile(&ramp(200, 100, 99.0));
        assert!((97.0..=99.0).contains(&p), "{p}");
        assert_eq!(bright_percentile(&Image::from_fn(64, 48, |_, _| 300.0)), 255.0);
        assert_eq!(bright_percentile(&Image::from_fn(64, 48, |_, _| 0.0)), 0.0);
    }

    #[test]
    fn only_dark_frames_are_brightened_and_the_gain_is_held() {
        let mut gain = DarkFrameGain::new(128.0, 200.0, 8.0, 0.0);
        // Well exposed: untouched.
        assert_eq!(gain.update(&ramp(200, 100, 250.0)), 1.0);
        // A quarter of that: lifted to the target.
        let dark = ramp(200, 100, 62.5);
        let g = gain.update(&dark);
        let p = bright_percentile(&dark);
        assert!((g - 200.0 / p).abs() < 1e-12 && g > 3.0, "{g}");
        assert!(bright_percentile(&brightened(&dark, g)) >= 195.0);
        // A little darker or brighter: the same gain (RMSEs stay comparable between frames).
        assert_eq!(gain.update(&ramp(200, 100, 50.0)), g);
        assert_eq!(gain.update(&ramp(200, 100, 75.0)), g);
        // Bright again: back to 1. Nearly black: the maximum.
        assert_eq!(gain.update(&ramp(200, 100, 250.0)), 1.0);
        assert_eq!(gain.update(&ramp(200, 100, 3.0)), 8.0);
        // Switched off.
        assert_eq!(DarkFrameGain::new(0.0, 200.0, 8.0, 0.0).update(&dark), 1.0);
    }

    #[test]
    fn the_noise_level_is_measured_and_caps_the_gain() {
        // White noise of a known σ on a smooth ramp (which the filter cancels).
        let mut rng = crate::testing::TestRng::new(3);
        let mut noisy = Image::from_fn(320, 240, |x, y| 20.0 + 0.05 * x as f32 + 0.03 * y as f32);
        for v in &mut noisy.data {
            // Sum of 12 uniforms: about normal, σ = 3.
            *v += 3.0 * ((0..12).map(|_| rng.range(0.0, 1.0)).sum::<f64>() - 6.0) as f32;
        }
        let sigma = noise_level(&noisy);
        assert!((sigma - 3.0).abs() < 0.3, "{sigma}");
        let smooth = Image::from_fn(320, 240, |x, y| 20.0 + 0.05 * x as f32 + 0.03 * y as f32);
        assert!(noise_level(&smooth) < 0.01);
        // Dark (the percentile near 40): 5× wanted, the noise allows 4 / 3.
        let g = DarkFrameGain::new(128.0, 200.0, 8.0, 4.0).update(&noisy);
        assert!((g - 4.0 / sigma).abs() < 1e-9, "{g}");
        assert!(DarkFrameGain::new(128.0, 200.0, 8.0, 4.0).update(&smooth) > 4.0);
    }
}
