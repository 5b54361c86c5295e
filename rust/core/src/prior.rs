//! Scale bridging for learned pose priors (DDSO, seed paper section III-B; DESIGN section 5).
//!
//! A pose network trained on monocular video predicts translations in its own unit, unrelated to
//! the map's. The odometry keeps a robust running ratio — the median over recent frames of the
//! tracked inter-frame translation over the prior's — and rescales the prior's translation by it
//! before use; the prior's rotation is used as is. Until a ratio is known the prior contributes
//! its rotation only.

use std::collections::VecDeque;

use crate::geometry::Se3;

/// Frames in the running median.
const HISTORY: usize = 15;
/// Prior translations shorter than this carry no usable direction or scale.
const MIN_PRIOR_TRANSLATION: f64 = 1e-6;

#[derive(Debug, Clone, Default)]
pub struct PriorScale {
    ratios: VecDeque<f64>,
}

impl PriorScale {
    /// The current map-units-per-prior-unit ratio (median of the recent samples).
    pub fn ratio(&self) -> Option<f64> {
        if self.ratios.is_empty() {
            return None;
        }
        let mut v: Vec<f64> = self.ratios.iter().copied().collect();
        v.sort_by(|a, b| a.total_cmp(b));
        Some(v[v.len() / 2])
    }

    /// Record one frame: the tracked inter-frame translation length and the prior's.
    pub fn observe(&mut self, tracked: f64, prior: f64) {
        if prior > MIN_PRIOR_TRANSLATION && tracked.is_finite() && tracked >= 0.0 {
            self.ratios.push_back(tracked / prior);
            while self.ratios.len() > HISTORY {
                self.ratios.pop_front();
            }
        }
    }

    /// Multiply every sample by `factor` (when the map is rescaled).
    pub fn rescale(&mut self, factor: f64) {
        for r in &mut self.ratios {
            *r *= factor;
        }
    }

    pub fn clear(&mut self) {
        self.ratios.clear();
    }

    /// The prior in map units: translation × ratio (zero while the ratio is unknown).
    pub fn apply(&self, prior: &Se3) -> Se3 {
        let r = self.ratio().unwrap_or(0.0);
        Se3::new(prior.rotation, prior.translation * r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn median_ratio_is_robust_to_outliers() {
        let mut s = PriorScale::default();
        assert!(s.ratio().is_none());
        for _ in 0..10 {
            s.observe(2.0, 0.5);
        }
        s.observe(100.0, 0.5);
        s.observe(0.0, 0.5);
        s.observe(1.0, 0.0); // no usable prior translation: ignored
        assert!((s.ratio().unwrap() - 4.0).abs() < 1e-12);
        let p = Se3::new(crate::geometry::So3::exp(&Vector3::new(0.0, 0.1, 0.0)), Vector3::new(0.0, 0.0, 0.25));
        let scaled = s.apply(&p);
        assert!((scaled.translation.z - 1.0).abs() < 1e-12);
        assert_eq!(scaled.rotation, p.rotation);
    }
}
