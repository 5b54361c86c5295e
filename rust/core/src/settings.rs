//! Every tunable number of the tracker, with DSO's published defaults.
//!
//! One flat struct so that it can be inspected, serialized and changed from Python field by
//! field; [`Settings::validate`] rejects values that would make the tracker misbehave.

use crate::error::{Error, Result};

/// Tracker settings. Defaults are DSO's (Engel et al. 2017, and its reference settings) unless a
/// field says otherwise. "Levels" arrays go from the finest (index 0) to the coarsest.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    // --- photometric model ---
    /// Huber threshold of the photometric residual (intensity units).
    pub huber_threshold: f64,
    /// Constant c of the gradient weight c²/(c² + |∇I|²).
    pub gradient_weight_c: f64,

    // --- pixel selection ---
    /// Points selected per new keyframe (candidates for activation).
    pub candidates_per_keyframe: usize,
    /// Added to a region's median gradient to form its selection threshold.
    pub selection_gradient_add: f64,
    /// Selection threshold factor per coarser level.
    pub selection_level_downweight: f64,

    // --- frame tracking ---
    /// Largest number of pyramid levels used (the image size may allow fewer).
    pub pyramid_levels: usize,
    /// Gauss-Newton/LM iterations per level of the frame tracker (finest → coarsest).
    pub tracker_iterations: [usize; 5],
    /// Initial Levenberg-Marquardt damping λ of the tracker.
    pub tracker_lambda_initial: f64,
    /// λ factor after an accepted step.
    pub tracker_lambda_accept: f64,
    /// λ factor after a rejected step.
    pub tracker_lambda_reject: f64,
    /// Residuals above this (intensity units) count as saturated in the tracker.
    pub tracker_cutoff: f64,
    /// If more than this fraction saturates, the cutoff is doubled for the level.
    pub tracker_saturation_fraction: f64,
    /// Stop iterating when the (conditioned) increment is smaller than this.
    pub tracker_convergence: f64,
    /// A hypothesis is accepted when its RMSE is below this factor times the last frame's.
    pub retrack_threshold: f64,
    /// Size of the small rotations among DSO's fallback hypotheses (quaternion components).
    pub rotation_hypothesis_delta: f64,
    /// Conditioning scale of translations in the solvers.
    pub scale_translation: f64,
    /// Conditioning scale of rotations.
    pub scale_rotation: f64,
    /// Conditioning scale of the affine brightness a.
    pub scale_affine_a: f64,
    /// Conditioning scale of the affine brightness b.
    pub scale_affine_b: f64,
    /// Tracking is lost when more than this fraction of the finest level's residuals saturate
    /// at the base cutoff, for the best hypothesis (a frame of noise, a blackout).
    pub lost_saturated_fraction: f64,
    /// ... or when the best RMSE exceeds this factor times the reference RMSE …
    pub lost_rmse_factor: f64,
    /// ... and this absolute RMSE (intensity units).
    pub lost_rmse_floor: f64,
    /// Fewer reference points than this visible in the new frame also means lost.
    pub lost_min_points: usize,
    /// Weight of the prior pulling the tracker's affine a toward its initial value (0 = none).
    pub tracker_affine_prior_a: f64,
    /// Weight of the prior pulling the tracker's affine b toward its initial value.
    pub tracker_affine_prior_b: f64,

    // --- parallelism / determinism ---
    /// Worker threads for residual and Hessian accumulation (0 = one per core).
    pub threads: usize,
    /// Seed of the pixel selector's random directions.
    pub seed: u64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            huber_threshold: 9.0,
            gradient_weight_c: 50.0,
            candidates_per_keyframe: 1500,
            selection_gradient_add: 7.0,
            selection_level_downweight: 0.75,
            pyramid_levels: 5,
            tracker_iterations: [10, 20, 50, 50, 50],
            tracker_lambda_initial: 0.01,
            tracker_lambda_accept: 0.5,
            tracker_lambda_reject: 4.0,
            tracker_cutoff: 20.0,
            tracker_saturation_fraction: 0.6,
            tracker_convergence: 1e-3,
            retrack_threshold: 1.5,
            rotation_hypothesis_delta: 0.02,
            scale_translation: 0.5,
            scale_rotation: 1.0,
            scale_affine_a: 10.0,
            scale_affine_b: 1000.0,
            lost_saturated_fraction: 0.5,
            lost_rmse_factor: 4.0,
            lost_rmse_floor: 18.0,
            lost_min_points: 30,
            tracker_affine_prior_a: 0.0,
            tracker_affine_prior_b: 0.0,
            threads: 0,
            seed: 0,
        }
    }
}

impl Settings {
    /// Check every field; the error names the field and the accepted range.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("huber_threshold", self.huber_threshold),
            ("gradient_weight_c", self.gradient_weight_c),
            ("tracker_lambda_initial", self.tracker_lambda_initial),
            ("tracker_lambda_accept", self.tracker_lambda_accept),
            ("tracker_lambda_reject", self.tracker_lambda_reject),
            ("tracker_cutoff", self.tracker_cutoff),
            ("tracker_convergence", self.tracker_convergence),
            ("retrack_threshold", self.retrack_threshold),
            ("scale_translation", self.scale_translation),
            ("scale_rotation", self.scale_rotation),
            ("scale_affine_a", self.scale_affine_a),
            ("scale_affine_b", self.scale_affine_b),
            ("lost_rmse_factor", self.lost_rmse_factor),
            ("lost_rmse_floor", self.lost_rmse_floor),
            ("selection_level_downweight", self.selection_level_downweight),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::input(format!("setting {name} must be a positive finite number, got {v}")));
            }
        }
        let non_negative = [
            ("selection_gradient_add", self.selection_gradient_add),
            ("rotation_hypothesis_delta", self.rotation_hypothesis_delta),
            ("tracker_affine_prior_a", self.tracker_affine_prior_a),
            ("tracker_affine_prior_b", self.tracker_affine_prior_b),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::input(format!("setting {name} must be a finite number >= 0, got {v}")));
            }
        }
        let fractions = [
            ("tracker_saturation_fraction", self.tracker_saturation_fraction),
            ("lost_saturated_fraction", self.lost_saturated_fraction),
        ];
        for (name, v) in fractions {
            if !(v > 0.0 && v <= 1.0) {
                return Err(Error::input(format!("setting {name} must be in (0, 1], got {v}")));
            }
        }
        if !(1..=5).contains(&self.pyramid_levels) {
            return Err(Error::input(format!("setting pyramid_levels must be 1..5, got {}", self.pyramid_levels)));
        }
        if self.tracker_iterations.iter().any(|&n| n == 0 || n > 1000) {
            return Err(Error::input(format!(
                "setting tracker_iterations must be 1..1000 per level, got {:?}",
                self.tracker_iterations
            )));
        }
        if self.candidates_per_keyframe == 0 || self.candidates_per_keyframe > 100_000 {
            return Err(Error::input(format!(
                "setting candidates_per_keyframe must be 1..100000, got {}",
                self.candidates_per_keyframe
            )));
        }
        if self.threads > 1024 {
            return Err(Error::input(format!("setting threads must be 0..1024, got {}", self.threads)));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_bad_values_rejected() {
        assert!(Settings::default().validate().is_ok());
        let s = Settings { huber_threshold: -1.0, ..Settings::default() };
        let e = s.validate().unwrap_err();
        assert!(e.to_string().contains("huber_threshold"));
        let s = Settings { pyramid_levels: 9, ..Settings::default() };
        assert!(s.validate().is_err());
        let s = Settings { tracker_cutoff: f64::NAN, ..Settings::default() };
        assert!(s.validate().is_err());
    }
}
