//! Every tunable number of the tracker, with DSO's published defaults.
//!
//! One flat struct so that it can be inspected, serialized and changed from Python field by
//! field; [`Settings::validate`] rejects values that would make the tracker misbehave.

use crate::error::{Error, Result};

/// A value of one setting, for access by name (used by the Python bindings).
#[derive(Debug, Clone, PartialEq)]
pub enum SettingValue {
    Float(f64),
    Int(i64),
    Bool(bool),
    Levels(Vec<i64>),
}

impl From<f64> for SettingValue {
    fn from(v: f64) -> Self {
        SettingValue::Float(v)
    }
}
impl From<usize> for SettingValue {
    fn from(v: usize) -> Self {
        SettingValue::Int(v as i64)
    }
}
impl From<u64> for SettingValue {
    fn from(v: u64) -> Self {
        SettingValue::Int(v as i64)
    }
}
impl From<bool> for SettingValue {
    fn from(v: bool) -> Self {
        SettingValue::Bool(v)
    }
}
impl From<[usize; 5]> for SettingValue {
    fn from(v: [usize; 5]) -> Self {
        SettingValue::Levels(v.iter().map(|&x| x as i64).collect())
    }
}

impl TryFrom<SettingValue> for f64 {
    type Error = String;
    fn try_from(v: SettingValue) -> std::result::Result<Self, String> {
        match v {
            SettingValue::Float(x) => Ok(x),
            SettingValue::Int(x) => Ok(x as f64),
            other => Err(format!("expected a number, got {other:?}")),
        }
    }
}
impl TryFrom<SettingValue> for usize {
    type Error = String;
    fn try_from(v: SettingValue) -> std::result::Result<Self, String> {
        match v {
            SettingValue::Int(x) if x >= 0 => Ok(x as usize),
            other => Err(format!("expected a non-negative integer, got {other:?}")),
        }
    }
}
impl TryFrom<SettingValue> for u64 {
    type Error = String;
    fn try_from(v: SettingValue) -> std::result::Result<Self, String> {
        match v {
            SettingValue::Int(x) if x >= 0 => Ok(x as u64),
            other => Err(format!("expected a non-negative integer, got {other:?}")),
        }
    }
}
impl TryFrom<SettingValue> for bool {
    type Error = String;
    fn try_from(v: SettingValue) -> std::result::Result<Self, String> {
        match v {
            SettingValue::Bool(x) => Ok(x),
            other => Err(format!("expected a bool, got {other:?}")),
        }
    }
}
impl TryFrom<SettingValue> for [usize; 5] {
    type Error = String;
    fn try_from(v: SettingValue) -> std::result::Result<Self, String> {
        match v {
            SettingValue::Levels(x) if x.len() == 5 && x.iter().all(|&n| n >= 0) => {
                Ok(std::array::from_fn(|i| x[i] as usize))
            }
            other => Err(format!("expected 5 non-negative integers (finest to coarsest level), got {other:?}")),
        }
    }
}

/// Defines [`Settings`] once: the struct, its defaults, and access to every field by name.
macro_rules! define_settings {
    ($( $(#[doc = $doc:expr])* $name:ident : $ty:ty = $default:expr ),* $(,)?) => {
        /// Tracker settings. Defaults are DSO's (Engel et al. 2017, and its reference settings)
        /// unless a field says otherwise. "Levels" arrays go from the finest (index 0) to the
        /// coarsest.
        #[derive(Debug, Clone, PartialEq)]
        pub struct Settings {
            $( $(#[doc = $doc])* pub $name: $ty, )*
        }

        impl Default for Settings {
            fn default() -> Self {
                Settings { $( $name: $default, )* }
            }
        }

        impl Settings {
            /// Every field's name and documentation, in declaration order.
            pub const FIELDS: &'static [(&'static str, &'static str)] =
                &[ $( (stringify!($name), concat!($($doc),*)) ),* ];

            /// The value of a field by name.
            pub fn get(&self, name: &str) -> Option<SettingValue> {
                match name {
                    $( stringify!($name) => Some(SettingValue::from(self.$name.clone())), )*
                    _ => None,
                }
            }

            /// Set a field by name (type-checked; call [`Settings::validate`] for ranges).
            pub fn set(&mut self, name: &str, value: SettingValue) -> Result<()> {
                match name {
                    $( stringify!($name) => {
                        self.$name = <$ty>::try_from(value)
                            .map_err(|e| Error::input(format!("setting {}: {e}", stringify!($name))))?;
                        Ok(())
                    } )*
                    _ => Err(Error::input(format!("there is no setting named {name:?}"))),
                }
            }
        }
    };
}

define_settings! {

    // --- photometric model ---
    /// Huber threshold of the photometric residual (intensity units).
    huber_threshold: f64 = 9.0,
    /// Constant c of the gradient weight c²/(c² + |∇I|²).
    gradient_weight_c: f64 = 50.0,
    /// Intensities at or above this are taken as clipped by the sensor (overexposed): such
    /// pixels are not selected, and a residual whose host or target sample reaches it is left
    /// out like one outside the image, since a clipped value is no affine function of the
    /// scene's brightness (DSO paper, eq. 4). The initializer ignores it (see
    /// `Initializer::new`). With a photometric calibration it is a raw value (see
    /// `PhotometricCalibration::calibrated_clipping`). Off (`inf`) by default: 250 made the
    /// shared real sequences neither better nor worse, and on the synthetic drives with exposure
    /// jumps it traded wrong starts in plain mode for others with TrajNet.
    clipping_intensity: f64 = f64::INFINITY,
    /// A frame whose 99th-percentile intensity (times the gain in use) is below this is
    /// brightened, and its exposure multiplied by the same gain so that the brightness model
    /// stays exact (`photometric::gain`): the photometric thresholds are absolute grey levels
    /// tuned for well-exposed frames. The gain is held while the frames stay in range. 0 turns
    /// it off.
    dark_frame_threshold: f64 = 128.0,
    /// The 99th-percentile intensity a new gain lifts a dark frame to.
    dark_frame_target: f64 = 200.0,
    /// The largest gain a dark frame is brightened by.
    dark_frame_max_gain: f64 = 8.0,
    /// A dark frame is brightened no further than to this noise (grey levels, estimated from
    /// the frame): the thresholds were tuned on frames with 1-3 (0: no cap).
    dark_frame_max_noise: f64 = 4.0,

    // --- pixel selection ---
    /// Points selected per new keyframe (candidates for activation).
    candidates_per_keyframe: usize = 1500,
    /// Added to a region's median gradient to form its selection threshold.
    selection_gradient_add: f64 = 7.0,
    /// Selection threshold factor per coarser level.
    selection_level_downweight: f64 = 0.75,

    // --- frame tracking ---
    /// Largest number of pyramid levels used (the image size may allow fewer).
    pyramid_levels: usize = 5,
    /// Gauss-Newton/LM iterations per level of the frame tracker (finest → coarsest).
    tracker_iterations: [usize; 5] = [10, 20, 50, 50, 50],
    /// Initial Levenberg-Marquardt damping λ of the tracker.
    tracker_lambda_initial: f64 = 0.01,
    /// λ factor after an accepted step.
    tracker_lambda_accept: f64 = 0.5,
    /// λ factor after a rejected step.
    tracker_lambda_reject: f64 = 4.0,
    /// Residuals above this (intensity units) count as saturated in the tracker.
    tracker_cutoff: f64 = 20.0,
    /// If more than this fraction saturates, the cutoff is doubled for the level.
    tracker_saturation_fraction: f64 = 0.6,
    /// Stop iterating when the (conditioned) increment is smaller than this.
    tracker_convergence: f64 = 1e-3,
    /// A hypothesis is accepted when its RMSE is below this factor times the last frame's.
    retrack_threshold: f64 = 1.5,
    /// With a pose prior, DSO's constant-motion hypothesis is still tracked and the better of the
    /// two kept, even when the prior's result is already good enough: a prior that is wrong but
    /// plausible must not win by being first.
    prior_check_constant_motion: bool = true,
    /// ... but replaces a prior's good-enough result only with an RMSE below this factor times
    /// the prior's: a near tie is both starts reaching the same minimum, within the alignment's
    /// noise, and switching on it jittered hand-held trajectories (7-Scenes: constant motion
    /// won 55 of 472 frames by less than 3 %, giving 84 keyframes instead of 74 and APE 0.352
    /// instead of 0.322).
    prior_check_margin: f64 = 0.97,
    /// The check is skipped when the prior agrees with constant motion: rotations within this
    /// angle (degrees) ...
    prior_agreement_rotation_deg: f64 = 0.25,
    /// ... and translations within this fraction of the last inter-frame motion's length.
    prior_agreement_translation: f64 = 0.25,
    /// Size of the small rotations among DSO's fallback hypotheses (quaternion components).
    rotation_hypothesis_delta: f64 = 0.02,
    /// Conditioning scale of translations in the solvers.
    scale_translation: f64 = 0.5,
    /// Conditioning scale of rotations.
    scale_rotation: f64 = 1.0,
    /// Conditioning scale of the affine brightness a.
    scale_affine_a: f64 = 10.0,
    /// Conditioning scale of the affine brightness b.
    scale_affine_b: f64 = 1000.0,
    /// Tracking is lost when more than this fraction of the finest level's residuals saturate
    /// at the base cutoff, for the best hypothesis (a frame of noise, a blackout).
    lost_saturated_fraction: f64 = 0.5,
    /// ... or when the best RMSE exceeds this factor times the reference RMSE …
    lost_rmse_factor: f64 = 4.0,
    /// ... and this absolute RMSE (intensity units).
    lost_rmse_floor: f64 = 18.0,
    /// Fewer reference points than this visible in the new frame also means lost.
    lost_min_points: usize = 30,
    /// Weight of the prior pulling the tracker's affine a toward its initial value (0 = none).
    tracker_affine_prior_a: f64 = 0.0,
    /// Weight of the prior pulling the tracker's affine b toward its initial value.
    tracker_affine_prior_b: f64 = 0.0,

    // --- initialization ---
    /// Frames that arrive before the map exists are posed by a rotation-only alignment to the
    /// frame before when its robust RMSE (intensity units) is at most this: the camera turned
    /// with too little translation to measure (0 = never; such frames then get poses only when
    /// the map is made).
    rotation_only_max_rmse: f64 = 8.0,
    /// The initializer makes no map while a rotation alone explains the current frame from its
    /// first one with an RMSE within this factor of its own (0 = no such check).
    rotation_only_refuse_ratio: f64 = 1.25,
    /// Frames of the initializer's failed attempts (the newest this many of a segment's frames
    /// before the successful attempt) are kept, and once the map exists they are tracked
    /// against its first keyframe, from the newest back: they get full poses in the map instead
    /// of rotation-only or prior-chain ones (0 = off). A kept frame holds its level-0
    /// intensities (4 bytes per pixel) until the map is made.
    premap_retrack_frames: usize = 30,
    /// Points of the initializer's first frame (level 0; coarser levels get fewer).
    init_points: usize = 2000,
    /// Gauss-Newton iterations per level of the initializer (finest → coarsest).
    init_iterations: [usize; 5] = [5, 5, 10, 30, 50],
    /// The initializer has enough parallax ("snaps") when its regularizer
    /// `α_w (Σ(ρ − 1)² + N|t|²)` would exceed this times N (DSO's α_k = 2.5²).
    init_snap_energy: f64 = 6.25,
    /// … and it keeps its depths from then on once the median translational flow (pixels, at
    /// the 640×480 scale) reaches this; before, each frame starts again from flat depth.
    init_snap_flow: f64 = 8.0,
    /// Frames tracked after snapping before the window is started …
    init_frames_after_snap: usize = 5,
    /// … and the median translational flow (pixels, at the 640×480 scale) the depths must be
    /// triangulated from by then (DSO asks for none; with 20 the shared 7-Scenes map came at
    /// frame 25, DSO's at 15, for no fewer wrong starts in `bench_starts.py`).
    init_min_flow: f64 = 10.0,
    /// The same when the depths were triangulated along the prior's epipolar lines (DDSO).
    init_min_flow_triangulated: f64 = 20.0,
    /// With a pose prior, triangulate the first frame's points along the epipolar lines of the
    /// prior's poses instead of waiting for the regularized alignment to snap (DDSO).
    init_triangulate_with_prior: bool = true,
    /// Without a prior, a frame whose predecessor turned by more than this (degrees) is also
    /// aligned from the last pose turned by the last rotation, and the better start kept (0:
    /// never, the default: at 1° it helped rooms turning at 60°/s but made the loop tests'
    /// orbit start wrong, 0.019 -> 0.40 m; README, "Turning fast while walking").
    init_velocity_start_deg: f64 = 0.0,
    /// Frames tracked after triangulating before the window is started.
    init_frames_after_triangulation: usize = 2,
    /// After snapping, a frame whose translational flow grows more than this many times faster
    /// than its median rate since the snap (per second, and by more than twice
    /// `init_snap_flow`) puts the initialization in doubt: it starts again from that frame
    /// instead of making a map.
    init_max_flow_jump: f64 = 3.0,
    /// When the initializer is done (without the prior's triangulation), align its last frame
    /// again from flat depth along 26 translation directions and keep a solution that explains
    /// that frame clearly better and the earlier frames as well: over short, rotation-rich
    /// baselines the carried alignment can settle on a wrong translation direction whose map
    /// then drifts in rotation (see `Initializer::second_guess_direction`).
    init_direction_starts: bool = true,
    /// When that second guess finds two acceptable directions far apart (over 45°) that explain
    /// the frame within 1 % of each other, the frame cannot tell the direction: initialize on,
    /// at most this many frames, before making the map (0: never wait).
    init_direction_max_deferrals: usize = 3,
    /// Weight holding inverse depths at 1 and translation at 0 before snapping (DSO's α_w).
    init_regularization_unsnapped: f64 = 22500.0,
    /// Weight pulling inverse depths toward their neighbours' after snapping.
    init_regularization_snapped: f64 = 100.0,
    /// Pattern energy above which an initializer point is an outlier.
    init_outlier_energy: f64 = 1152.0,
    /// The initializer restarts when its finest-level RMSE exceeds this.
    init_max_rmse: f64 = 30.0,
    /// A frame noisier than this (grey levels, Immerkær's estimate) does not start the
    /// initializer: camera frames have 0.3-4, a corrupted one tens.
    init_max_noise: f64 = 20.0,
    /// The map restarts when the window RMSE after the 2nd keyframe exceeds this …
    init_rmse_keyframe2: f64 = 20.0,
    /// … after the 3rd …
    init_rmse_keyframe3: f64 = 13.0,
    /// … after the 4th.
    init_rmse_keyframe4: f64 = 9.0,
    /// Weight of the prior holding the initializer's inverse depths in the first window
    /// optimizations.
    init_depth_prior: f64 = 2500.0,
    /// Weight of the priors on the keyframes' affine brightness toward 0 while the map is
    /// young (the first 4 keyframes): keeps it from running away on hard starts.
    init_affine_prior_a: f64 = 1e5,
    /// Same for the offset b.
    init_affine_prior_b: f64 = 100.0,

    // --- keyframes and window ---
    /// Fewest keyframes kept in the window.
    window_min_keyframes: usize = 5,
    /// Most keyframes in the window.
    window_max_keyframes: usize = 7,
    /// Keyframe weight of the translational optical flow, × (w + h) of 640×480 over the
    /// image's (w + h).
    keyframe_translation_weight: f64 = 0.04,
    /// Keyframe weight of the full optical flow (same scaling).
    keyframe_flow_weight: f64 = 0.02,
    /// Keyframe weight of |log| of the brightness ratio to the reference.
    keyframe_affine_weight: f64 = 2.0,
    /// Multiplies the three weights above (more keyframes when larger).
    keyframe_density: f64 = 1.0,
    /// A keyframe also when the tracking RMSE exceeds this factor times the first RMSE
    /// against the reference.
    keyframe_rmse_factor: f64 = 2.0,
    /// Marginalize a keyframe when fewer than this fraction of its points remain.
    marginalize_min_points_fraction: f64 = 0.05,
    /// … or when its brightness differs from the newest keyframe's by more than this |log|.
    marginalize_max_log_affine: f64 = 0.7,
    /// Gauss-Newton iterations of the window optimization per keyframe.
    window_iterations: usize = 6,
    /// Initial Levenberg-Marquardt λ of the window optimization.
    window_lambda: f64 = 1e-4,
    /// The window optimization stops when a step changes the energy by less than this
    /// fraction (0 = only the iteration cap and small increments stop it).
    window_convergence_energy: f64 = 1e-3,
    /// Factor on the information of the points marginalized into the window's prior (1 = as
    /// linearized, DSO's way). 0 keeps no point information in it, and the window then holds
    /// no memory of the keyframes it marginalized: measured better on the shared real
    /// sequences (five starts, mean APE 7-Scenes 0.348 -> 0.275 m plain, 0.337 -> 0.272 with
    /// TrajNet; KITTI 00 0.529 -> 0.495 plain) and mostly worse on rendered ones (drive 301
    /// with TrajNet 0.031 -> 0.100 m); factors from 0.01 to 0.25 measured no better than 1.
    marginalization_weight: f64 = 1.0,
    /// Factor on the marginalization prior's information (and linear term) each time a keyframe
    /// leaves the window, before its points and the frame are folded in: old information fades
    /// geometrically (1 = DSO's way, nothing fades). The prior is linearized once and never
    /// corrected; on real frames it holds on to where weakly observed directions were, and with
    /// 0.5 the shared 7-Scenes sequence's five-start mean APE went from 0.119 to 0.050 m, while
    /// KITTI 00's went from 0.529 to 0.542 m (see README, "Spread").
    marginalization_forgetting: f64 = 1.0,
    /// Weight of the prior pulling each keyframe's affine a toward 0.
    affine_prior_a: f64 = 1e3,
    /// Weight of the prior pulling each keyframe's affine b toward 0.
    affine_prior_b: f64 = 1.0,
    /// Weight holding the first keyframe of a map at its pose (fixes the world frame).
    anchor_prior: f64 = 1e8,
    /// Use faer's sparse Cholesky for the reduced system from this many keyframes on.
    sparse_min_keyframes: usize = 24,
    /// Optimize fx, fy, cx, cy in the window as well.
    optimize_intrinsics: bool = false,

    // --- points ---
    /// Active points kept in the window.
    active_points: usize = 2000,
    /// Epipolar search step in pixels.
    trace_step: f64 = 1.0,
    /// Most steps of the epipolar search.
    trace_max_steps: usize = 99,
    /// Longest epipolar search, as a fraction of (w + h), while the depth is unknown.
    trace_max_search: f64 = 0.027,
    /// Intervals shorter than this (pixels) are not searched again.
    trace_slack_interval: f64 = 1.5,
    /// A search must promise to shrink the interval by this factor.
    trace_min_improvement: f64 = 2.0,
    /// Gauss-Newton steps along the epipolar line.
    trace_gauss_newton_steps: usize = 3,
    /// Energy per pattern pixel above which a trace is an outlier (DSO: 12²).
    trace_outlier_energy: f64 = 144.0,
    /// Activation needs a match quality (second-best / best energy) above this.
    activation_min_quality: f64 = 3.0,
    /// … and an epipolar uncertainty below this many pixels.
    activation_max_pixel_interval: f64 = 8.0,
    /// Gauss-Newton iterations on a candidate's depth at activation.
    activation_iterations: usize = 3,
    /// Activation needs at least this inverse-depth Hessian.
    activation_min_idepth_hessian: f64 = 100.0,
    /// Marginalized points need at least this inverse-depth Hessian to enter the map.
    map_min_idepth_hessian: f64 = 50.0,
    /// Quantile of a new keyframe's residual energies that sets its outlier threshold.
    outlier_quantile: f64 = 0.7,
    /// Factor on that quantile's RMS.
    outlier_factor: f64 = 1.5,
    /// Constant mixed half-half with it (RMS units).
    outlier_constant: f64 = 26.0,
    /// Keep marginalized points as the map (point cloud).
    keep_map: bool = true,
    /// Most map points kept (0 = no limit); the oldest are dropped first.
    map_max_points: usize = 0,

    // --- loop closure ---
    /// Recognize revisited places among the keyframes that left the window and correct the
    /// trajectory with a Sim(3) pose graph (see the `loops` module).
    loop_closure: bool = false,
    /// A loop candidate must be at least this many keyframes older than the new keyframe.
    loop_min_keyframe_gap: usize = 20,
    /// Geometric inliers (3D–3D matches reprojecting within 3 px in both keyframes) a loop needs.
    loop_min_inliers: usize = 30,
    /// A keyframe becomes a place (described, looked up, a candidate later) only if its view
    /// moved at least this far from the places nearest it in time: the RMS image displacement
    /// of its points, over the image diagonal. Keyframes closer than that show nothing a place
    /// does not already (they still follow the pose graph's correction).
    loop_place_min_shift: f64 = 0.025,

    // --- global refinement ---
    /// Keep each keyframe's level-0 image (2 bytes per pixel: 0.9 MB at KITTI size) when it
    /// leaves the window, for the offline global refinement (`Odometry::refinement`).
    keep_keyframe_images: bool = false,
    /// The refinement offers each point every keyframe of its segment within this many
    /// keyframes of its host as a new observation (0: only the window's own). With the
    /// estimated vignetting divided out, refined APE for spans 0 / 1 / 2 / 4: kitti00 0.5409 /
    /// 0.5402 / 0.5480 / 0.5532 m (online 0.5409), 7-Scenes 0.3011 / 0.3035 / 0.3035 / 0.3018
    /// (online 0.3098): beyond the neighbours, fast forward motion offers views too different.
    refinement_reassociation_span: usize = 1,
    /// Without a calibrated vignette, the refinement first estimates a radial one from how the
    /// map points' brightness changes across the image, and divides it out of the keyframes'
    /// images when it predicts held-out points clearly better (see
    /// `photometric::vignetting`). The online tracking is not affected.
    refinement_vignetting: bool = true,
    /// Without a calibrated vignette, estimate a radial one online, with the refinement's
    /// estimator (`photometric::vignetting`: how the brightness of points changes between the
    /// keyframes that observe them), from the points that leave the window, once points of
    /// `online_vignetting_keyframes` keyframes are in (and again at twice and four times as many
    /// while it is refused); when it is accepted (a darkening to 0.97 or less at the corners) it
    /// is divided out of every later frame. A calibration given by the caller is kept. The
    /// offline refinement starts its own estimate from this one, after dividing it out of the
    /// keyframes kept from before it was found.
    online_vignetting: bool = true,
    /// See `online_vignetting`.
    online_vignetting_keyframes: usize = 20,

    // --- parallelism / determinism ---
    /// Worker threads for residual and Hessian accumulation (0 = one per core).
    threads: usize = 0,
    /// Run the window work (optimization, marginalization, activation, tracing) on a mapping
    /// thread while the next frames are tracked against the latest finished keyframe. Faster
    /// on two or more cores, but not deterministic; off, everything runs in order on the
    /// caller's thread and results are bit-identical between runs.
    concurrent_mapping: bool = false,
    /// With concurrent mapping: while the mapping thread is still making a keyframe, a frame
    /// that asks to become one is queued as a keyframe candidate, and tracking goes on against
    /// the older keyframe, as long as its keyframe score (1: a keyframe is due, see the keyframe
    /// weights above), and the score the next frame reaches at the same motion, are at most
    /// this. The mapper aligns the newest candidate it finds on the keyframe it just made and
    /// makes it a keyframe if it still needs to be one. Otherwise tracking waits for the mapper
    /// and asks again. At 1 (the default) it always waits, and keyframe decisions are those of
    /// sequential mapping; higher values trade repeatability for speed (README, "Speed").
    mapping_wait_score: f64 = 1.0,
    /// Seed of the pixel selector's random directions.
    seed: u64 = 0,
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
            ("prior_agreement_rotation_deg", self.prior_agreement_rotation_deg),
            ("prior_agreement_translation", self.prior_agreement_translation),
            ("scale_translation", self.scale_translation),
            ("scale_rotation", self.scale_rotation),
            ("scale_affine_a", self.scale_affine_a),
            ("scale_affine_b", self.scale_affine_b),
            ("lost_rmse_factor", self.lost_rmse_factor),
            ("lost_rmse_floor", self.lost_rmse_floor),
            ("selection_level_downweight", self.selection_level_downweight),
            ("init_snap_energy", self.init_snap_energy),
            ("init_snap_flow", self.init_snap_flow),
            ("init_min_flow", self.init_min_flow),
            ("init_min_flow_triangulated", self.init_min_flow_triangulated),
            ("init_max_flow_jump", self.init_max_flow_jump),
            ("init_outlier_energy", self.init_outlier_energy),
            ("init_max_rmse", self.init_max_rmse),
            ("init_max_noise", self.init_max_noise),
            ("init_rmse_keyframe2", self.init_rmse_keyframe2),
            ("init_rmse_keyframe3", self.init_rmse_keyframe3),
            ("init_rmse_keyframe4", self.init_rmse_keyframe4),
            ("keyframe_density", self.keyframe_density),
            ("keyframe_rmse_factor", self.keyframe_rmse_factor),
            ("window_lambda", self.window_lambda),
            ("trace_step", self.trace_step),
            ("trace_max_search", self.trace_max_search),
            ("trace_slack_interval", self.trace_slack_interval),
            ("trace_min_improvement", self.trace_min_improvement),
            ("trace_outlier_energy", self.trace_outlier_energy),
            ("activation_max_pixel_interval", self.activation_max_pixel_interval),
            ("outlier_factor", self.outlier_factor),
            ("outlier_constant", self.outlier_constant),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::input(format!("setting {name} must be a positive finite number, got {v}")));
            }
        }
        let non_negative = [
            ("selection_gradient_add", self.selection_gradient_add),
            ("init_velocity_start_deg", self.init_velocity_start_deg),
            ("rotation_hypothesis_delta", self.rotation_hypothesis_delta),
            ("tracker_affine_prior_a", self.tracker_affine_prior_a),
            ("tracker_affine_prior_b", self.tracker_affine_prior_b),
            ("init_regularization_unsnapped", self.init_regularization_unsnapped),
            ("init_regularization_snapped", self.init_regularization_snapped),
            ("init_depth_prior", self.init_depth_prior),
            ("init_affine_prior_a", self.init_affine_prior_a),
            ("init_affine_prior_b", self.init_affine_prior_b),
            ("rotation_only_max_rmse", self.rotation_only_max_rmse),
            ("rotation_only_refuse_ratio", self.rotation_only_refuse_ratio),
            ("keyframe_translation_weight", self.keyframe_translation_weight),
            ("keyframe_flow_weight", self.keyframe_flow_weight),
            ("keyframe_affine_weight", self.keyframe_affine_weight),
            ("marginalize_min_points_fraction", self.marginalize_min_points_fraction),
            ("marginalize_max_log_affine", self.marginalize_max_log_affine),
            ("affine_prior_a", self.affine_prior_a),
            ("affine_prior_b", self.affine_prior_b),
            ("marginalization_weight", self.marginalization_weight),
            ("marginalization_forgetting", self.marginalization_forgetting),
            ("anchor_prior", self.anchor_prior),
            ("window_convergence_energy", self.window_convergence_energy),
            ("activation_min_quality", self.activation_min_quality),
            ("activation_min_idepth_hessian", self.activation_min_idepth_hessian),
            ("map_min_idepth_hessian", self.map_min_idepth_hessian),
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
        if !(self.dark_frame_threshold.is_finite() && (0.0..=255.0).contains(&self.dark_frame_threshold)) {
            return Err(Error::input(format!("setting dark_frame_threshold must be in [0, 255] (0: off), got {}", self.dark_frame_threshold)));
        }
        if !(self.dark_frame_target.is_finite() && self.dark_frame_target >= self.dark_frame_threshold && self.dark_frame_target <= 255.0) {
            return Err(Error::input(format!(
                "setting dark_frame_target must be in [dark_frame_threshold, 255] = [{}, 255], got {}",
                self.dark_frame_threshold, self.dark_frame_target
            )));
        }
        if !(self.dark_frame_max_noise.is_finite() && self.dark_frame_max_noise >= 0.0) {
            return Err(Error::input(format!("setting dark_frame_max_noise must be >= 0 (0: no cap), got {}", self.dark_frame_max_noise)));
        }
        if !(self.dark_frame_max_gain.is_finite() && (1.0..=64.0).contains(&self.dark_frame_max_gain)) {
            return Err(Error::input(format!("setting dark_frame_max_gain must be in [1, 64], got {}", self.dark_frame_max_gain)));
        }
        if !(self.clipping_intensity > 0.0) {
            return Err(Error::input(format!("setting clipping_intensity must be > 0 (inf: off), got {}", self.clipping_intensity)));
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
        if self.loop_min_keyframe_gap == 0 || self.loop_min_inliers < 6 {
            return Err(Error::input(format!(
                "settings loop_min_keyframe_gap must be >= 1 and loop_min_inliers >= 6, got {} and {}",
                self.loop_min_keyframe_gap, self.loop_min_inliers
            )));
        }
        if !(0.0..=1.0).contains(&self.marginalization_forgetting) {
            return Err(Error::input(format!("setting marginalization_forgetting must be in [0, 1], got {}", self.marginalization_forgetting)));
        }
        if !(self.prior_check_margin > 0.0 && self.prior_check_margin <= 1.0) {
            return Err(Error::input(format!("setting prior_check_margin must be in (0, 1], got {}", self.prior_check_margin)));
        }
        if !(0.0..=1.0).contains(&self.loop_place_min_shift) {
            return Err(Error::input(format!("setting loop_place_min_shift must be in [0, 1], got {}", self.loop_place_min_shift)));
        }
        if self.candidates_per_keyframe == 0 || self.candidates_per_keyframe > 100_000 {
            return Err(Error::input(format!(
                "setting candidates_per_keyframe must be 1..100000, got {}",
                self.candidates_per_keyframe
            )));
        }
        if self.window_min_keyframes < 2 || self.window_max_keyframes < self.window_min_keyframes || self.window_max_keyframes > 100 {
            return Err(Error::input(format!(
                "settings window_min_keyframes ({}) and window_max_keyframes ({}) need 2 <= min <= max <= 100",
                self.window_min_keyframes, self.window_max_keyframes
            )));
        }
        if self.premap_retrack_frames > 1000 {
            return Err(Error::input(format!("setting premap_retrack_frames must be at most 1000, got {}", self.premap_retrack_frames)));
        }
        if self.active_points == 0 || self.active_points > 100_000 || self.init_points < 50 || self.init_points > 100_000 {
            return Err(Error::input(format!(
                "settings active_points ({}) and init_points ({}) must be in 1..100000 (init_points >= 50)",
                self.active_points, self.init_points
            )));
        }
        if self.init_iterations.iter().any(|&n| n == 0 || n > 1000) {
            return Err(Error::input("setting init_iterations must be 1..1000 per level"));
        }
        if !(self.outlier_quantile > 0.0 && self.outlier_quantile < 1.0) {
            return Err(Error::input(format!("setting outlier_quantile must be in (0, 1), got {}", self.outlier_quantile)));
        }
        if self.trace_max_steps < 2 || self.window_iterations == 0 || self.window_iterations > 1000 {
            return Err(Error::input("settings trace_max_steps must be >= 2 and window_iterations in 1..1000"));
        }
        if !(self.mapping_wait_score.is_finite() && self.mapping_wait_score >= 1.0) {
            return Err(Error::input(format!("setting mapping_wait_score must be a finite number >= 1, got {}", self.mapping_wait_score)));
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

    #[test]
    fn fields_can_be_read_and_written_by_name() {
        let mut s = Settings::default();
        for (name, doc) in Settings::FIELDS {
            let v = s.get(name).expect("every listed field is readable");
            s.set(name, v).expect("a field accepts its own value");
            assert!(!doc.trim().is_empty(), "{name} has no documentation");
        }
        s.set("huber_threshold", SettingValue::Float(5.0)).unwrap();
        assert_eq!(s.huber_threshold, 5.0);
        s.set("tracker_iterations", SettingValue::Levels(vec![1, 2, 3, 4, 5])).unwrap();
        assert_eq!(s.tracker_iterations, [1, 2, 3, 4, 5]);
        assert!(s.set("no_such_setting", SettingValue::Int(1)).is_err());
        assert!(s.set("pyramid_levels", SettingValue::Float(1.5)).is_err());
        assert!(s.set("tracker_iterations", SettingValue::Levels(vec![1, 2])).is_err());
    }
}
