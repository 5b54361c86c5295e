//! The two-frame initializer (DSO paper, section 4.3 "Initialization"; seed paper, section
//! III-B for the prior).
//!
//! Points of the first frame, selected on every pyramid level, start at inverse depth 1. Each
//! next frame is aligned to the first coarse to fine while the points' inverse depths are
//! optimized with it (a joint Gauss-Newton problem, the depths eliminated by the Schur
//! complement). Until the camera has translated enough the depths are held near 1 by a strong
//! regularizer — without parallax they are unobservable and would only absorb noise. Once the
//! translational flow is large enough the regularizer switches to a weak smoothness term toward
//! each point's neighbours, and a few frames later the first frame and its depths (normalized to
//! a mean inverse depth of 1) seed the window.
//!
//! DSO starts every frame from the previous frame's estimate; with a pose prior (DDSO), the start
//! is the prior's relative motion composed onto it, which keeps the alignment in its basin on
//! winding or fast starts where the zero-motion guess fails.

use std::sync::Arc;

use nalgebra::{SMatrix, SVector, Vector6};
use rayon::prelude::*;

use crate::camera::PinholeCamera;
use crate::geometry::Se3;
use crate::image::{Image, LevelPool, Pyramid};
use crate::points::{ImmaturePoint, TraceProjection, TraceSettings, TraceStatus};
use crate::track::{mean_intensity, DepthSample, FrameTracker, TrackingReference};
use crate::normal_equations::{NormalEquations, CHUNK};
use crate::residual::{evaluate_patch_in_level, AffineBrightness, BrightnessTransfer, HostPatch, PairGeometry, RobustCost, Unclipped, PATTERN8};
use crate::select::{select_pixels, SelectionSettings};
use crate::settings::Settings;

/// A direction start replaces the initializer's own solution only with an RMSE on the last frame
/// below this fraction of its own ...
const DIRECTION_RMSE_GAIN: f64 = 0.98;
/// ... and a mean squared tracking RMSE over the kept frames at most this factor above its own.
const DIRECTION_CONSISTENCY_SLACK: f64 = 1.05;
/// A candidate may turn from the initializer's rotation by at most this multiple of the
/// translational flow over the focal length (radians).
const DIRECTION_MAX_TURN: f64 = 2.0;
/// ... and must not reverse the translation: its direction within acos(this) of the initializer's.
const DIRECTION_MAX_REVERSAL_COS: f64 = -0.5;
/// Directions are second-guessed only while the median translational flow is at most this
/// multiple of the flow of the rotation (angle × focal length).
const DIRECTION_FLOW_RATIO: f64 = 2.0;
/// Two acceptable directions more than acos(this) apart whose RMSEs on the last frame are
/// within [`DIRECTION_TIE_RMSE`] of each other make the direction a tie: the frame cannot tell
/// them apart, and the initializer goes on (`Settings::init_direction_max_deferrals`).
const DIRECTION_TIE_COS: f64 = std::f64::consts::FRAC_1_SQRT_2;
const DIRECTION_TIE_RMSE: f64 = 0.01;

/// What [`Initializer::second_guess_direction`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Direction {
    /// The initializer's own solution stands.
    Kept,
    /// A fresh start's solution replaced it.
    Changed,
    /// Two far-apart directions explain the frame equally well: initialize on.
    Tie,
}

/// Frames kept for re-tracking once the map exists.
const KEPT_FRAMES: usize = 40;

/// Neighbours per point for the smoothness regularizer.
const NEIGHBOURS: usize = 10;
/// Margin kept from the border by projected pattern pixels.
const MARGIN: f64 = 2.0;

#[derive(Debug, Clone)]
struct InitPoint {
    patch: HostPatch,
    idepth: f64,
    /// Depth information of the last accumulation (for blending across levels).
    hessian: f64,
    /// Used in the current level's optimization.
    active: bool,
    neighbours: Vec<usize>,
    parent: Option<usize>,
}

#[derive(Debug, Clone)]
struct InitLevel {
    camera: PinholeCamera,
    points: Vec<InitPoint>,
}

/// One level's linear system: pose + affine (8) with the depths eliminated.
struct LevelSystem {
    h: SMatrix<f64, 8, 8>,
    g: SVector<f64, 8>,
    /// Per point: (h_pp, g_p, h_xp) for back-substitution (h_pp = 0: not used).
    points: Vec<(f64, f64, SVector<f64, 8>)>,
    energy: f64,
    /// The photometric part of `energy` (what the alignment RMSE reports).
    photometric: f64,
    pixels: usize,
    /// The unsnapped regularizer hit its cap (enough parallax).
    capped: bool,
}

/// One pattern pixel's share of a level's normal equations.
#[derive(Debug, Clone, Copy, Default)]
struct PixelTerms {
    energy: f64,
    /// Robust weight.
    weight: f64,
    residual: f64,
    /// Scaled pose and affine Jacobian.
    jx: [f64; 8],
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
enum PointState {
    #[default]
    Inactive,
    OutOfView,
    Evaluated,
}

/// One point's terms of a level's normal equations, evaluated before they are summed.
#[derive(Debug, Clone, Copy, Default)]
struct PointTerms {
    state: PointState,
    len: usize,
    reg_energy: f64,
    pixels: [PixelTerms; crate::residual::MAX_PATTERN],
    /// `(h_pp, g_p, h_xp)`.
    point: (f64, f64, SVector<f64, 8>),
}

/// Buffers of [`PointTerms`] kept between accumulations (fresh memory costs page faults each
/// time); one per alignment running at once.
#[derive(Debug, Default)]
struct TermBuffers(std::sync::Mutex<Vec<Vec<PointTerms>>>);

impl TermBuffers {
    /// A buffer of at least `len` terms (its contents stale).
    fn take(&self, len: usize) -> Vec<PointTerms> {
        let mut v = self.0.lock().unwrap_or_else(|e| e.into_inner()).pop().unwrap_or_default();
        if v.len() < len {
            v.resize(len, PointTerms::default());
        }
        v
    }

    fn give_back(&self, v: Vec<PointTerms>) {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).push(v);
    }
}

/// Where the initializer stands after a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InitStatus {
    /// Still waiting for enough parallax (or for the frames after snapping).
    Initializing,
    /// Ready: [`Initializer::result`] gives the first keyframe's points and the pose.
    Done,
    /// The alignment broke down; start again from the current frame.
    Failed,
}

/// A frame kept to be tracked again once a map exists (the initializer's consumed frames, and
/// the odometry's frames from attempts that failed): its level-0 intensities, from which its
/// pyramid is built again bit for bit when it is needed. A third of a pyramid's memory, and
/// the frame's own pyramid goes back to the level pool (a pyramid kept for each of up to 40
/// frames meant fresh, page-faulting memory for every initializer frame).
#[derive(Debug, Clone)]
pub struct KeptFrame {
    pub index: usize,
    /// Level-0 intensities (after any photometric correction and dark-frame gain).
    pub image: Image,
    /// The pyramid's clipping level.
    pub clipping: f64,
    pub exposure: f64,
}

impl KeptFrame {
    pub fn new(index: usize, pyramid: &Pyramid, exposure: f64) -> Self {
        let level = pyramid.level(0);
        KeptFrame { index, image: level.to_image(), clipping: f64::from(level.clipping), exposure }
    }

    /// The frame's pyramid of up to `levels` levels (levels are built from level 0 alone).
    pub fn pyramid(&self, levels: usize, pool: Option<&LevelPool>) -> Pyramid {
        let p = match pool {
            Some(pool) => Pyramid::new_in(&self.image, levels, pool),
            None => Pyramid::new(&self.image, levels),
        };
        p.with_clipping(self.clipping)
    }
}

/// The first frame of an initialization attempt.
#[derive(Debug, Clone)]
pub struct InitFrame {
    pub index: usize,
    pub timestamp: f64,
    pub pyramid: Arc<Pyramid>,
    pub exposure: f64,
}

/// Depths and poses handed to the window when initialization is done.
#[derive(Debug, Clone)]
pub struct InitResult {
    /// `(u, v, inverse depth, depth information)` of the first frame's points, level 0, scaled
    /// so that the mean inverse depth is 1.
    pub points: Vec<(f64, f64, f64, f64)>,
    /// `T_last_first` of the frame that completed initialization (scaled like the points).
    pub pose: Se3,
    pub affine: AffineBrightness,
    /// `T_frame_first` (scaled) and affine brightness of every frame the initializer consumed.
    pub frame_poses: Vec<(usize, Se3, AffineBrightness)>,
    /// The factor inverse depths were multiplied by.
    pub scale: f64,
}

/// The DSO-style initializer.
pub struct Initializer {
    pub first: InitFrame,
    levels: Vec<InitLevel>,
    /// `T_current_first`.
    pub pose: Se3,
    pub affine: AffineBrightness,
    pub snapped: bool,
    /// The unsnapped regularizer was capped in the current frame.
    capped: bool,
    frames_since_snap: usize,
    history: Vec<(usize, Se3, AffineBrightness)>,
    /// The last frames consumed, so that they can be tracked again against the finished map;
    /// at most [`KEPT_FRAMES`].
    kept: std::collections::VecDeque<KeptFrame>,
    /// The level-0 points as epipolar-search candidates (same order), traced under the pose
    /// prior's chain to triangulate them (DDSO); empty when not used.
    candidates: Vec<Option<ImmaturePoint>>,
    /// Depths came from triangulation under the prior.
    pub triangulated: bool,
    /// The prior's relative poses chained, `T_frame_first` in the prior's unit.
    prior_chain: Se3,
    /// The last frame's motion, `T_frame_previous`.
    last_step: Se3,
    /// Tracked over prior translation lengths since a normal snap.
    ratios: Vec<f64>,
    /// Triangulations rejected because the flat-depth alignment explained the frame better
    /// (the prior is poor here); after two, this attempt stops trying.
    triangulation_failures: usize,
    /// Median translational flow (px, level 0) of the last frame.
    pub last_flow: f64,
    /// Growth rates of the translational flow (px per second) since the snap (the first entry:
    /// the snap frame's flow over the time it took), for the consistency test in
    /// `finish_frame`.
    flow_steps: Vec<f64>,
    /// Timestamp of the last frame and the time since the one before.
    last_timestamp: f64,
    frame_interval: f64,
    /// RMSE of the last frame's finest level.
    pub last_rmse: f64,
    settings: Settings,
    cost: RobustCost,
    scratch: TermBuffers,
}

impl Initializer {
    /// Start from a first frame. `None` when it has too little texture for an initialization.
    pub fn new(first: InitFrame, camera: &PinholeCamera, settings: &Settings) -> Option<Self> {
        // A frame of mostly noise (corrupted, or a sensor without light) has gradients
        // everywhere and no structure, and the gradient weights keep its residuals small in any
        // later frame, so it can seem to fit one: an initializer started on a frame of white
        // noise made a wrong map of the corridor in `odometry::tests`. The next frame starts.
        if crate::photometric::gain::level_noise(first.pyramid.level(0)) > settings.init_max_noise {
            return None;
        }
        let cost = RobustCost { huber: settings.huber_threshold, gradient_c: settings.gradient_weight_c };
        let n_levels = first.pyramid.len().min(settings.pyramid_levels);
        // Clipping is ignored here, in the points and in their residuals. Leaving clipped
        // pixels out of the initializer made it accept wrong starts where it had not: kitti00
        // from frame 110 (3.4-7.3 % of the path instead of 0.05-0.15 %) and the rendered orbit
        // of the loop tests. A bright blob's edge is a good point while the exposure holds.
        // The window and the frame tracker leave clipped samples out once the map exists.
        let sel_settings = SelectionSettings {
            gradient_threshold_add: settings.selection_gradient_add as f32,
            coarse_level_downweight: settings.selection_level_downweight as f32,
            skip_clipped: false,
            ..SelectionSettings::default()
        };
        let mut levels: Vec<InitLevel> = Vec::with_capacity(n_levels);
        for l in 0..n_levels {
            let lvl = first.pyramid.level(l);
            let wanted = ((settings.init_points as f64) / 2f64.powi(l as i32)).max(150.0) as usize;
            let wanted = wanted.min(lvl.width * lvl.height / 12);
            let sel = select_pixels(&first.pyramid, l, wanted, sel_settings, settings.seed.wrapping_add(l as u64));
            let points: Vec<InitPoint> = sel
                .iter()
                .filter_map(|p| {
                    HostPatch::new(&Unclipped(lvl), p.x as f64, p.y as f64, &PATTERN8, &cost).map(|patch| InitPoint {
                        patch,
                        idepth: 1.0,
                        hessian: 0.0,
                        active: true,
                        neighbours: Vec::new(),
                        parent: None,
                    })
                })
                .collect();
            levels.push(InitLevel { camera: camera.at_level(l), points });
        }
        if levels[0].points.len() < 50 {
            return None;
        }
        link_levels(&mut levels);
        let first_timestamp = first.timestamp;
        Some(Initializer {
            first,
            levels,
            pose: Se3::identity(),
            affine: AffineBrightness::default(),
            snapped: false,
            capped: false,
            frames_since_snap: 0,
            history: Vec::new(),
            kept: std::collections::VecDeque::new(),
            candidates: Vec::new(),
            triangulated: false,
            prior_chain: Se3::identity(),
            last_step: Se3::identity(),
            ratios: Vec::new(),
            triangulation_failures: 0,
            last_flow: 0.0,
            flow_steps: Vec::new(),
            last_timestamp: first_timestamp,
            frame_interval: 1.0,
            last_rmse: f64::NAN,
            settings: settings.clone(),
            cost,
            scratch: TermBuffers::default(),
        })
    }

    /// Number of frames tracked so far (not counting the first).
    pub fn frames(&self) -> usize {
        self.history.len()
    }

    /// Align a new frame. `prior` is the pose prior's `T_{t,t−1}` in its own translation unit
    /// (DDSO); without it the previous frame's estimate is the start.
    pub fn track(&mut self, frame_index: usize, timestamp: f64, frame: &Arc<Pyramid>, exposure: f64, prior: Option<Se3>) -> InitStatus {
        // Timestamps increase (the odometry checks it); the flow-growth test works in time so
        // that dropped frames or a varying frame rate are not mistaken for a runaway.
        self.frame_interval = (timestamp - self.last_timestamp).max(1e-9);
        self.last_timestamp = timestamp;
        self.kept.push_back(KeptFrame::new(frame_index, frame, exposure));
        while self.kept.len() > KEPT_FRAMES {
            self.kept.pop_front();
        }
        let previous = self.pose;
        // The start pose. The prior's translation is in its own unit: usable as is once the
        // depths were triangulated in that unit; rescaled by the observed ratio after a normal
        // snap; before that only its rotation counts (translation is held at zero anyway).
        let mut pose = match prior {
            None => self.pose,
            Some(p) if self.triangulated => p * self.pose,
            Some(p) if self.snapped => Se3::new(p.rotation, p.translation * self.prior_ratio().unwrap_or(0.0)) * self.pose,
            Some(p) => Se3::new(p.rotation, nalgebra::Vector3::zeros()) * self.pose,
        };
        if let Some(p) = prior {
            self.prior_chain = p * self.prior_chain;
        }
        let mut affine = self.affine;
        // A large brightness change (an exposure jump) is caught by the image means before the
        // alignment starts: its basin is narrow in the affine parameters.
        let ratio = mean_intensity(frame) / mean_intensity(&self.first.pyramid).max(1e-3);
        let predicted = (affine.a).exp();
        if ratio.is_finite() && ratio > 0.0 && (ratio / predicted).ln().abs() > 0.15 {
            affine = AffineBrightness::new(ratio.ln(), 0.0);
        }
        let was_snapped = self.snapped;
        if !self.snapped {
            // Without parallax yet, every frame is solved afresh from flat depth and no
            // translation, as DSO does: estimates from frames with too little baseline are not
            // worth keeping.
            pose.translation = nalgebra::Vector3::zeros();
            self.reset_to_flat_depth();
        } else {
            self.propagate_up();
        }
        // With a prior, DSO's own start (the last estimate) is aligned too and the better of the
        // two kept: a poor prior must never lead the initializer somewhere worse than none.
        let plain_start = if was_snapped { self.pose } else { Se3::new(self.pose.rotation, nalgebra::Vector3::zeros()) };
        // Without a prior, the last frame's motion continued is a second start (`velocity_start`)
        // where that motion is large enough to matter.
        let velocity_start = self.velocity_start(was_snapped).filter(|_| prior.is_none());
        let mut chosen = match (prior, velocity_start) {
            (Some(_), _) => self.align_better_of(frame, exposure, affine, pose, plain_start, "prior start vs plain start"),
            (None, Some(v)) => self.align_better_of(frame, exposure, affine, pose, v, "last pose vs constant rotation"),
            (None, None) => self.optimize_pyramid(frame, exposure, pose, affine),
        };
        if prior.is_some() && self.settings.init_triangulate_with_prior && !self.triangulated && self.triangulation_failures < 2 {
            // DDSO: also triangulate the points along the epipolar lines of the prior's chained
            // poses, and keep that only if it explains this frame better than the regular
            // alignment: a poor prior must not be worse than none.
            let regular = self.levels.clone();
            let regular_snapped = self.snapped;
            let chain = self.prior_chain;
            if self.triangulate(frame, &chain, chosen.1, exposure) {
                let (p_t, a_t, rmse_t) = self.optimize_pyramid(frame, exposure, chain, chosen.1);
                if crate::diagnostics::enabled() {
                    eprintln!("  triangulation vs regular alignment: RMSE {rmse_t:.2} vs {:.2}", chosen.2);
                }
                if rmse_t <= chosen.2 {
                    self.frames_since_snap = 0;
                    chosen = (p_t, a_t, rmse_t);
                } else {
                    self.levels = regular;
                    self.snapped = regular_snapped;
                    self.triangulated = false;
                    self.triangulation_failures += 1;
                    self.candidates.clear();
                }
            }
        }
        self.last_rmse = chosen.2;
        let status = self.finish_frame(frame_index, previous, chosen.0, chosen.1, prior, was_snapped);
        if status == InitStatus::Done && self.settings.init_direction_starts && !self.triangulated {
            let may_defer = self.frames_since_snap < self.settings.init_frames_after_snap + self.settings.init_direction_max_deferrals;
            if self.second_guess_direction(frame_index, frame, exposure, may_defer) == Direction::Tie {
                return InitStatus::Initializing;
            }
        }
        status
    }

    /// Mean squared tracking RMSE of the kept frames against a solution's map (its level-0
    /// depths), each frame tracked from the constant-velocity interpolation of `last`.
    /// `kept`: the kept frames after the first, with their pyramids.
    fn consistency(&self, kept: &[(usize, Pyramid, f64)], levels: &[InitLevel], last: &Se3, affine: AffineBrightness, last_index: usize) -> f64 {
        let lvl = &levels[0];
        let samples: Vec<DepthSample> = lvl
            .points
            .iter()
            .filter(|p| p.active && p.idepth > 0.0 && p.idepth.is_finite())
            .map(|p| DepthSample { u: p.patch.u, v: p.patch.v, idepth: p.idepth, weight: 1.0 })
            .collect();
        let Ok(reference) = TrackingReference::new(&self.first.pyramid, &lvl.camera, &samples, AffineBrightness::default(), self.first.exposure, &self.cost) else {
            return f64::INFINITY;
        };
        let tracker = FrameTracker::new(&self.settings, reference);
        let penalty = self.settings.init_max_rmse.powi(2);
        let (mut sum, mut n) = (0.0, 0usize);
        let span = (last_index - self.first.index).max(1) as f64;
        for (j, pyramid, exposure) in kept {
            let f = (*j - self.first.index) as f64 / span;
            let start = Se3::exp(&(last.log() * f));
            let aff = AffineBrightness::new(affine.a * f, affine.b * f);
            let e = match tracker.track_at_least(pyramid, &[start], 1, 1.0, aff, *exposure, None) {
                Ok(r) if !r.lost && r.alignment.rmse[0].is_finite() => r.alignment.rmse[0].powi(2).min(penalty),
                _ => penalty,
            };
            sum += e;
            n += 1;
        }
        if n == 0 { f64::INFINITY } else { sum / n as f64 }
    }

    /// Second-guess a finished initialization's translation direction (see
    /// `Settings::init_direction_starts`): align the last frame again from flat depth along 26
    /// directions around the camera (the current rotation, the current translation length) and
    /// take the solution whose RMSE on this frame is clearly lower than the initializer's own, as
    /// long as its map explains the earlier frames about as well. With `may_defer`, a tie
    /// between two far-apart directions (see [`DIRECTION_TIE_COS`]) changes nothing and is
    /// reported: the next frame, with more parallax, decides (on the shared 7-Scenes clip, one
    /// frame after the snap's fourth a direction 32° from the true one and one 112° off are
    /// within 0.2 % in RMSE and the wrong one wins; a frame later the right one does).
    ///
    /// Why: over a short, rotation-rich baseline (hand-held starts) the rotation and the
    /// translation direction trade against each other, and the joint alignment, carried from
    /// frame to frame, can settle 60–100° off the true direction with a rotation error of 2–3°
    /// that compensates it. Such a map is self-consistent: every later pose inherits the error
    /// as a steady rotation drift (40° over 100 frames on the shared 7-Scenes clip from frame
    /// 40) while positions look plausible. Fresh starts find the better optimum that the
    /// carried one missed. Free depths can also fit the last frame alone by sliding each point
    /// along a wrong epipolar line (forward motion, repetitive texture: KITTI), which is why a
    /// candidate must also track the kept frames about as well as the initializer's map.
    fn second_guess_direction(&mut self, frame_index: usize, frame: &Pyramid, exposure: f64, may_defer: bool) -> Direction {
        let active: Vec<f64> = self.levels[0].points.iter().filter(|p| p.active).map(|p| p.idepth).collect();
        if active.is_empty() {
            return Direction::Kept;
        }
        // The translation length that gives flat (unit) depths the current parallax.
        let length = self.pose.translation.norm() * active.iter().sum::<f64>() / active.len() as f64;
        if length.is_nan() || length <= 1e-9 {
            return Direction::Kept;
        }
        let rotation = self.pose.rotation;
        // Only where the rotation moves the image about as much as the translation: a
        // translational parallax well above the rotation's shows its direction plainly (a
        // driving camera's expansion from the focus of expansion), and there the fresh starts'
        // free depths only add chances to fit aliased texture.
        let fx = self.levels[0].camera.fx;
        let rotation_flow = rotation.angle() * fx;
        if self.last_flow > DIRECTION_FLOW_RATIO * rotation_flow {
            return Direction::Kept;
        }
        let mut directions = Vec::with_capacity(26);
        for x in -1i32..=1 {
            for y in -1i32..=1 {
                for z in -1i32..=1 {
                    if (x, y, z) != (0, 0, 0) {
                        directions.push(nalgebra::Vector3::new(x as f64, y as f64, z as f64).normalize());
                    }
                }
            }
        }
        // The camera centre's direction in the first frame: T = [R | t] puts it at −Rᵀt.
        let centre = |p: &Se3| -p.rotation.inverse().rotate(&p.translation).normalize();
        let own_direction = centre(&self.pose);
        let kept: Vec<(usize, Pyramid, f64)> = self
            .kept
            .par_iter()
            .filter(|k| k.index > self.first.index)
            .map(|k| (k.index, k.pyramid(self.settings.pyramid_levels, None), k.exposure))
            .collect();
        let own_consistency = self.consistency(&kept, &self.levels, &self.pose, self.affine, frame_index);
        if crate::diagnostics::enabled() {
            let c = own_direction;
            eprintln!("  direction own [{:.3},{:.3},{:.3}] rotation flow {rotation_flow:.1} px, translational flow {:.1} px", c[0], c[1], c[2], self.last_flow);
        }
        // What a candidate must satisfy before its map is worth tracking the kept frames with:
        // a clearly lower RMSE on this frame; a turn from the initializer's rotation of the size
        // of the translational parallax (flow / focal length) at most, as the rotation that a
        // different translation direction trades against is that small (a candidate that
        // turned much further found another kind of solution: an aliased fit); and no reversal
        // of the translation (the depth-reversal ambiguity of free depths, which fits one pair
        // of frames but not the motion: at 2-3x speed on 7-Scenes such candidates were 122-153°
        // from the initializer's direction with half its RMSE).
        let max_turn = DIRECTION_MAX_TURN * self.last_flow / fx;
        let promising = |pose: &Se3, rmse: f64| {
            rmse < DIRECTION_RMSE_GAIN * self.last_rmse
                && (pose.rotation * rotation.inverse()).angle() <= max_turn
                && centre(pose).dot(&own_direction) >= DIRECTION_MAX_REVERSAL_COS
        };
        let this = &*self;
        let candidates: Vec<(Vec<InitLevel>, Se3, AffineBrightness, f64, f64)> = directions
            .par_iter()
            .map(|d| {
                // Camera centre `length · d` in the first frame: T = [R | −R c].
                let start = Se3::new(rotation, -rotation.rotate(&(d * length)));
                let mut levels = this.levels.clone();
                flatten(&mut levels);
                let mut capped = false;
                let (pose, affine, rmse) = this.align(&mut levels, &mut capped, frame, exposure, start, this.affine);
                let consistency = if promising(&pose, rmse) { this.consistency(&kept, &levels, &pose, affine, frame_index) } else { f64::INFINITY };
                (levels, pose, affine, rmse, consistency)
            })
            .collect();
        let mut best: Option<usize> = None;
        let mut acceptable = vec![false; candidates.len()];
        for (i, (_, pose, _, rmse, consistency)) in candidates.iter().enumerate() {
            if crate::diagnostics::enabled() {
                let c = centre(pose);
                let d = directions[i];
                let turn = (pose.rotation * self.pose.rotation.inverse()).angle().to_degrees();
                eprintln!(
                    "  direction start [{:.2},{:.2},{:.2}] -> [{:.3},{:.3},{:.3}]: rmse {rmse:.3} (own {:.3}), consistency {consistency:.2} (own {own_consistency:.2}), turned {turn:.2}°",
                    d[0], d[1], d[2], c[0], c[1], c[2], self.last_rmse
                );
            }
            acceptable[i] = promising(pose, *rmse) && *consistency <= DIRECTION_CONSISTENCY_SLACK * own_consistency;
            if acceptable[i] && best.is_none_or(|b| *rmse < candidates[b].3) {
                best = Some(i);
            }
        }
        let Some(b) = best else { return Direction::Kept };
        let (best_direction, best_rmse) = (centre(&candidates[b].1), candidates[b].3);
        let tie = candidates.iter().enumerate().any(|(i, (_, pose, _, rmse, _))| {
            acceptable[i] && centre(pose).dot(&best_direction) < DIRECTION_TIE_COS && *rmse <= best_rmse * (1.0 + DIRECTION_TIE_RMSE)
        });
        if tie && may_defer {
            if crate::diagnostics::enabled() {
                eprintln!("  direction tie at frame {frame_index}: initializing on");
            }
            return Direction::Tie;
        }
        let (levels, pose, affine, rmse, _) = candidates.into_iter().nth(b).expect("index from the same list");
        self.levels = levels;
        self.pose = pose;
        self.affine = affine;
        self.last_rmse = rmse;
        if let Some(last) = self.history.last_mut() {
            *last = (frame_index, pose, affine);
        }
        Direction::Changed
    }

    /// All depths back to 1 (flat), without information.
    fn reset_to_flat_depth(&mut self) {
        flatten(&mut self.levels);
    }

    /// Coarse-to-fine joint optimization of pose, affine brightness and depths; returns the
    /// finest level's photometric RMSE.
    fn optimize_pyramid(&mut self, frame: &Pyramid, exposure: f64, pose: Se3, affine: AffineBrightness) -> (Se3, AffineBrightness, f64) {
        let mut levels = std::mem::take(&mut self.levels);
        let mut capped = self.capped;
        let result = self.align(&mut levels, &mut capped, frame, exposure, pose, affine);
        self.levels = levels;
        self.capped = capped;
        result
    }

    /// Align the frame from two starts and keep the one with the lower RMSE (the first on a
    /// tie). The two alignments are independent and each is sequential: one per core. (Close
    /// starts do not always end at the same optimum of the joint optimization of pose and
    /// depths from flat depth: the better one is worth having.)
    fn align_better_of(&mut self, frame: &Pyramid, exposure: f64, affine: AffineBrightness, first: Se3, second: Se3, what: &str) -> (Se3, AffineBrightness, f64) {
        let mut levels_first = std::mem::take(&mut self.levels);
        let mut levels_second = levels_first.clone();
        let (mut capped_first, mut capped_second) = (self.capped, self.capped);
        let this = &*self;
        let (a, b) = rayon::join(
            || this.align(&mut levels_first, &mut capped_first, frame, exposure, first, affine),
            || this.align(&mut levels_second, &mut capped_second, frame, exposure, second, affine),
        );
        self.capped = capped_first || capped_second;
        if crate::diagnostics::enabled() {
            eprintln!("  {what}: RMSE {:.2} vs {:.2}", a.2, b.2);
        }
        if b.2 < a.2 {
            self.levels = levels_second;
            b
        } else {
            self.levels = levels_first;
            a
        }
    }

    /// DSO's initializer starts each frame from the last one's pose, which a camera turning
    /// 2-3° per frame leaves far behind: on rendered rooms walked at 2 cm and turned at 60°/s
    /// the alignment took part of the rotation for translation, the flow-growth test refused
    /// the start again and again, and 5 of 6 rooms ended 4.7-13.6 % of their path off (maps
    /// at frame 6-64, one lost); with this start 4 of 6 are within 0.6 %. Replacing DSO's
    /// start was worse elsewhere (a room at 30°/s from 0.13 to 5.9 %), so it is a second
    /// start, tried when the last motion turned by more than `init_velocity_start_deg` (at
    /// 0.5° a 7-Scenes start turning 0.1-0.6° per frame made a map 39° wrong): the
    /// last pose turned by the last rotation (before the snap with no translation:
    /// translations are solved afresh).
    fn velocity_start(&self, snapped: bool) -> Option<Se3> {
        let min = self.settings.init_velocity_start_deg;
        if !(min > 0.0) || self.last_step.rotation.angle().to_degrees() < min {
            return None;
        }
        // Turned on the spot by the last rotation: the camera centre stays where it was. (The
        // last translation continued too made KITTI 00's turn at frame 110 a runaway: the
        // translational flow doubled from frame to frame into a map 170° wrong.)
        let turn = Se3::new(self.last_step.rotation, nalgebra::Vector3::zeros());
        let start = turn * self.pose;
        Some(if snapped { start } else { Se3::new(start.rotation, nalgebra::Vector3::zeros()) })
    }

    /// [`Self::optimize_pyramid`] on given levels (the initializer's own, or a copy to try
    /// another start on); `capped` is set when the unsnapped regularizer caps.
    fn align(&self, levels: &mut [InitLevel], capped: &mut bool, frame: &Pyramid, exposure: f64, mut pose: Se3, mut affine: AffineBrightness) -> (Se3, AffineBrightness, f64) {
        let n = levels.len().min(frame.len());
        let mut rmse = f64::NAN;
        for l in (0..n).rev() {
            if l + 1 < n {
                propagate_down(levels, l + 1);
            }
            let iters = self.settings.init_iterations[l.min(4)];
            let (p, a, r) = self.optimize_level(levels, capped, l, frame, exposure, pose, affine, iters);
            pose = p;
            affine = a;
            if l == 0 {
                rmse = r;
            }
        }
        // Too few points left in view is a breakdown, whatever the RMSE of the rest says.
        let active = levels[0].points.iter().filter(|p| p.active).count();
        if active * 5 < levels[0].points.len() {
            rmse = f64::INFINITY;
        }
        (pose, affine, rmse)
    }

    /// Bookkeeping after a frame's optimization: history, ratios, snapping and completion.
    fn finish_frame(&mut self, frame_index: usize, previous: Se3, pose: Se3, affine: AffineBrightness, prior: Option<Se3>, was_snapped: bool) -> InitStatus {
        self.last_step = pose * previous.inverse();
        self.pose = pose;
        self.affine = affine;
        self.history.push((frame_index, pose, affine));
        if let (Some(p), true) = (prior, self.snapped && !self.triangulated) {
            let step = (pose * previous.inverse()).translation.norm();
            if p.translation.norm() > 1e-9 {
                self.ratios.push(step / p.translation.norm());
            }
        }
        if !(self.last_rmse.is_finite()) || self.last_rmse > self.settings.init_max_rmse {
            return InitStatus::Failed;
        }
        let previous_flow = self.last_flow;
        self.last_flow = self.translational_flow();
        let cam0 = &self.levels[0].camera;
        let scale = (cam0.width + cam0.height) as f64 / 1120.0;
        let elapsed = (self.last_timestamp - self.first.timestamp).max(1e-9);
        if self.triangulated && self.frames_since_snap == 0 {
            // Triangulated this frame: count it as the first frame after snapping.
            self.frames_since_snap = 1;
            self.flow_steps = vec![self.last_flow / elapsed];
        } else if self.snapped && was_snapped {
            self.frames_since_snap += 1;
            if self.flow_jumped(self.last_flow - previous_flow, self.frame_interval, scale) {
                return InitStatus::Failed;
            }
        } else if self.capped && self.last_flow >= self.settings.init_snap_flow * scale {
            // Enough parallax: keep this frame's depths and refine them from now on (before,
            // every frame started again from flat depth, so that poor early estimates from a
            // tiny baseline could not trap the optimization).
            self.snapped = true;
            self.frames_since_snap = 0;
            self.flow_steps = vec![self.last_flow / elapsed];
        }
        self.capped = false;
        let min_flow = if self.triangulated { self.settings.init_min_flow_triangulated } else { self.settings.init_min_flow } * scale;
        let after = if self.triangulated { self.settings.init_frames_after_triangulation } else { self.settings.init_frames_after_snap };
        if self.snapped && self.frames_since_snap >= after && self.last_flow >= min_flow {
            InitStatus::Done
        } else {
            InitStatus::Initializing
        }
    }

    /// Whether this frame's growth of the translational flow (`step` level-0 pixels over
    /// `interval` seconds) is out of line with its growth since the snap; records it otherwise.
    ///
    /// Why: with the camera's motion smooth over a few frames, the parallax of the first
    /// frame's points grows steadily. A wrong start shows up as depths and translation
    /// running away together (points pulled ever nearer while the translation grows, the
    /// rotation compensating), which explains the images nearly as well as the right map —
    /// the photometric RMSE does not see it — but makes the translational flow jump: on real
    /// KITTI frames from 17 px at the snap to 136 px one frame later and 520 px when the map
    /// would have been made. Right starts grow at most about twice as fast as their median
    /// rate. Rates are per second, so that dropped frames are not a jump, and a jump must
    /// also be large in pixels (twice `init_snap_flow`), so that noise on small steps is not.
    /// In doubt, initializing again from the current frame costs a few frames; a wrong map
    /// costs every later pose.
    fn flow_jumped(&mut self, step: f64, interval: f64, scale: f64) -> bool {
        let rate = step / interval.max(1e-9);
        if !self.flow_steps.is_empty() {
            let mut v = self.flow_steps.clone();
            let mid = v.len() / 2;
            let median = *v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
            if rate > self.settings.init_max_flow_jump * median.max(0.0) && step > 2.0 * self.settings.init_snap_flow * scale {
                if crate::diagnostics::enabled() {
                    eprintln!("  initialization in doubt: translational flow grew by {step:.1} px, {:.1}x the median rate", rate / median.max(1e-9));
                }
                return true;
            }
        }
        self.flow_steps.push(rate);
        false
    }

    /// DDSO's alternative to waiting for a "snap": trace the level-0 points along the epipolar
    /// lines that the prior's pose (`T_frame_first`, in the prior's translation unit) defines,
    /// as candidate points are traced later, and once enough have a distinctive match with
    /// enough parallax, take their depths and snap. Returns whether it snapped.
    fn triangulate(&mut self, frame: &Pyramid, pose: &Se3, affine: AffineBrightness, exposure: f64) -> bool {
        let cam = self.levels[0].camera;
        if self.candidates.is_empty() {
            let host = self.first.pyramid.level(0);
            self.candidates = self.levels[0].points.iter().map(|p| ImmaturePoint::new(0, host, p.patch.u, p.patch.v, 1, &self.cost)).collect();
        }
        let trace = TraceSettings::from_settings(&self.settings);
        let transfer = BrightnessTransfer::new(AffineBrightness::default(), self.first.exposure, affine, exposure);
        let target = frame.level(0);
        let cost = self.cost;
        let pair = TraceProjection::new(pose, &cam);
        for c in self.candidates.iter_mut().flatten() {
            c.trace(target, &pair, &transfer, &cost, &trace);
        }
        let t = pose.translation;
        let mut flows = Vec::new();
        let mut good = 0usize;
        for c in self.candidates.iter().flatten() {
            if c.status == TraceStatus::Good && c.quality > self.settings.activation_min_quality && c.idepth_max.is_finite() {
                good += 1;
                let q = cam.ray(c.u, c.v) + t * c.idepth_estimate();
                if q.z > 1e-9 {
                    flows.push(((cam.fx * q.x / q.z + cam.cx - c.u).powi(2) + (cam.fy * q.y / q.z + cam.cy - c.v).powi(2)).sqrt());
                }
            }
        }
        if crate::diagnostics::enabled() {
            let statuses = self.candidates.iter().flatten().fold([0usize; 6], |mut acc, c| {
                acc[c.status as usize] += 1;
                acc
            });
            eprintln!("  triangulation: {good} good of {} (status counts {statuses:?})", self.levels[0].points.len());
        }
        // A sixth of the points with a distinctive match is plenty: the joint optimization that
        // follows fixes or drops the others, and is only kept if it beats the flat alignment.
        if flows.is_empty() || good * 6 < self.levels[0].points.len() {
            return false;
        }
        let mid = flows.len() / 2;
        let median_flow = *flows.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
        let scale = (cam.width + cam.height) as f64 / 1120.0;
        if crate::diagnostics::enabled() {
            eprintln!("  triangulation: median flow {median_flow:.1} px (needs {:.1})", self.settings.init_snap_flow * scale);
        }
        if median_flow < self.settings.init_snap_flow * scale {
            return false;
        }
        let estimates: Vec<Option<f64>> = self
            .candidates
            .iter()
            .map(|c| c.as_ref().filter(|c| c.status == TraceStatus::Good && c.idepth_max.is_finite()).map(|c| c.idepth_estimate()))
            .collect();
        let mut known: Vec<f64> = estimates.iter().flatten().copied().collect();
        let mid = known.len() / 2;
        let fallback = *known.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
        for (p, e) in self.levels[0].points.iter_mut().zip(estimates) {
            p.idepth = e.unwrap_or(fallback).clamp(1e-4, 1e4);
            p.hessian = if e.is_some() { 1.0 } else { 0.0 };
        }
        for lvl in self.levels.iter_mut().skip(1) {
            for p in &mut lvl.points {
                p.hessian = 0.0;
            }
        }
        // Coarser levels take the new depths (in the prior's unit) from level 0.
        for p in &mut self.levels[0].points {
            p.hessian = p.hessian.max(1e-3);
        }
        self.propagate_up();
        self.snapped = true;
        self.triangulated = true;
        self.frames_since_snap = 0;
        true
    }

    /// Median shift (level-0 pixels) of the points caused by the translation alone: the
    /// parallax the depths are estimated from (median, so that a few diverging points do not
    /// count as parallax).
    fn translational_flow(&self) -> f64 {
        let lvl = &self.levels[0];
        let cam = &lvl.camera;
        let t = self.pose.translation;
        let mut shifts: Vec<f64> = lvl
            .points
            .iter()
            .filter(|p| p.active)
            .filter_map(|p| {
                let ray = cam.ray(p.patch.u, p.patch.v);
                let q = ray + t * p.idepth;
                (q.z > 1e-9).then(|| ((cam.fx * q.x / q.z + cam.cx - p.patch.u).powi(2) + (cam.fy * q.y / q.z + cam.cy - p.patch.v).powi(2)).sqrt())
            })
            .collect();
        if shifts.is_empty() {
            return 0.0;
        }
        let mid = shifts.len() / 2;
        *shifts.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
    }

    /// Coarse points take the information-weighted mean inverse depth of their children.
    fn propagate_up(&mut self) {
        for l in 1..self.levels.len() {
            let (fine, coarse) = self.levels.split_at_mut(l);
            let fine = &fine[l - 1];
            let coarse = &mut coarse[0];
            let mut sum = vec![(0.0, 0.0); coarse.points.len()];
            for p in &fine.points {
                if let Some(par) = p.parent {
                    let w = p.hessian.max(1e-3);
                    sum[par].0 += w * p.idepth;
                    sum[par].1 += w;
                }
            }
            for (p, (s, w)) in coarse.points.iter_mut().zip(sum) {
                if w > 0.0 {
                    p.idepth = s / w;
                }
            }
        }
    }

    /// After snapping: each point is pulled (weakly) toward the mean inverse depth of its
    /// neighbours. `(target, weight)` per point of a level.
    fn smoothing(&self, level: &InitLevel) -> Vec<(f64, f64)> {
        let pts = &level.points;
        pts.iter()
            .map(|p| {
                let (mut s, mut n) = (0.0, 0.0);
                for &j in &p.neighbours {
                    if pts[j].active {
                        s += pts[j].idepth;
                        n += 1.0;
                    }
                }
                if n > 0.0 { (s / n, self.settings.init_regularization_snapped) } else { (p.idepth, 0.0) }
            })
            .collect()
    }

    /// Normal equations of one level. Before snapping, DSO's regularizer
    /// `α_w (Σ (ρ − 1)² + N |t|²)` holds depths at 1 and translation at 0 while they are
    /// unobservable; once it would exceed `α_k N` it is capped (and drops out of the
    /// derivatives): there is enough parallax, the initializer "snaps".
    fn accumulate(&self, lvl: &InitLevel, l: usize, frame: &Pyramid, exposure: f64, pose: &Se3, affine: AffineBrightness, idepths: &[f64], reg: &[(f64, f64)], active: &[bool]) -> LevelSystem {
        let n_active = active.iter().filter(|a| **a).count() as f64;
        let (alpha_w, alpha_k) = (self.settings.init_regularization_unsnapped, self.settings.init_snap_energy);
        let mut capped = false;
        let mut alpha_on = false;
        if !self.snapped {
            let dev: f64 = idepths.iter().zip(active).filter(|(_, a)| **a).map(|(r, _)| (r - 1.0).powi(2)).sum();
            let e_alpha = alpha_w * (dev + n_active * pose.translation.norm_squared());
            if e_alpha > alpha_k * n_active {
                capped = true;
            } else {
                alpha_on = true;
            }
        }
        let geom = PairGeometry::new(pose, &lvl.camera);
        let transfer = BrightnessTransfer::new(AffineBrightness::default(), self.first.exposure, affine, exposure);
        let target = frame.level(l);
        let s = scales(&self.settings);
        let mut sys = LevelSystem { h: SMatrix::zeros(), g: SVector::zeros(), points: Vec::with_capacity(lvl.points.len()), energy: 0.0, photometric: 0.0, pixels: 0, capped };
        // Each point's terms are evaluated on any core into a kept buffer (the same arithmetic
        // per point), then summed in point order; the pose and affine blocks pixel after pixel
        // in AVX lanes (the same products in the same order as one scalar loop): the sums are
        // the sequential loop's, bit for bit.
        let mut terms = self.scratch.take(lvl.points.len());
        let cost = self.cost;
        let snapped = self.snapped;
        let evaluate = |(i, (p, t)): (usize, (&InitPoint, &mut PointTerms))| {
            let rho = idepths[i];
            let (target_rho, alpha) = if snapped { reg[i] } else if alpha_on { (1.0, alpha_w) } else { (1.0, 0.0) };
            t.reg_energy = alpha * (rho - target_rho).powi(2);
            t.len = 0;
            if !active[i] {
                t.state = PointState::Inactive;
                return;
            }
            let Ok(res) = evaluate_patch_in_level::<true>(&geom, target, &p.patch, rho, &transfer, MARGIN) else {
                t.state = PointState::OutOfView;
                return;
            };
            t.state = PointState::Evaluated;
            t.len = res.len;
            let (mut hpp, mut gp, mut hxp) = (alpha, alpha * (rho - target_rho), SVector::<f64, 8>::zeros());
            for k in 0..res.len {
                let px = &res.pixels[k];
                let (e, w) = cost.evaluate(px.residual, px.weight);
                let j = &res.jacobians[k];
                let jx: [f64; 8] = [
                    j.pose[0] * s[0], j.pose[1] * s[1], j.pose[2] * s[2], j.pose[3] * s[3], j.pose[4] * s[4], j.pose[5] * s[5],
                    j.affine[2] * s[6], j.affine[3] * s[7],
                ];
                for a in 0..8 {
                    hxp[a] += (w * jx[a]) * j.idepth;
                }
                hpp += w * j.idepth * j.idepth;
                gp += w * j.idepth * px.residual;
                t.pixels[k] = PixelTerms { energy: e, weight: w, residual: px.residual, jx };
            }
            t.point = (hpp, gp, hxp);
        };
        lvl.points.par_iter().zip(terms[..lvl.points.len()].par_iter_mut()).enumerate().with_min_len(CHUNK / 4).for_each(evaluate);
        let mut ne = NormalEquations::<8>::default();
        let cutoff_energy = self.settings.init_outlier_energy;
        for t in &terms[..lvl.points.len()] {
            match t.state {
                PointState::Inactive => sys.points.push((0.0, 0.0, SVector::zeros())),
                PointState::OutOfView => {
                    // Out of view: costs the outlier energy, so that leaving the image is no escape.
                    sys.energy += cutoff_energy + t.reg_energy;
                    sys.photometric += cutoff_energy;
                    sys.pixels += res_len();
                    sys.points.push((0.0, 0.0, SVector::zeros()));
                }
                PointState::Evaluated => {
                    sys.energy += t.reg_energy;
                    for px in &t.pixels[..t.len] {
                        sys.energy += px.energy;
                        sys.photometric += px.energy;
                        sys.pixels += 1;
                        // `sys.g += w jx r`, `sys.h += w jx jxᵀ` (upper triangle), as the scalar loop.
                        ne.add_row(&px.jx, px.residual, px.weight);
                    }
                    sys.points.push(t.point);
                }
            }
        }
        self.scratch.give_back(terms);
        sys.h = ne.hessian;
        sys.g = ne.gradient;
        for a in 0..8 {
            for b in 0..a {
                sys.h[(a, b)] = sys.h[(b, a)];
            }
        }
        if capped {
            sys.energy += alpha_k * n_active;
        } else if alpha_on {
            // The translation part of the regularizer (the depth part went in per point).
            let st = s[0];
            let w = alpha_w * n_active;
            sys.energy += w * pose.translation.norm_squared();
            for k in 0..3 {
                sys.h[(k, k)] += w * st * st;
                sys.g[k] += w * st * pose.translation[k];
            }
        }
        sys
    }

    #[allow(clippy::too_many_arguments)]
    fn optimize_level(&self, levels: &mut [InitLevel], capped: &mut bool, l: usize, frame: &Pyramid, exposure: f64, mut pose: Se3, mut affine: AffineBrightness, iterations: usize) -> (Se3, AffineBrightness, f64) {
        let s = scales(&self.settings);
        let reg = if self.snapped { self.smoothing(&levels[l]) } else { Vec::new() };
        let mut idepths: Vec<f64> = levels[l].points.iter().map(|p| p.idepth).collect();
        // Active set for this level: points whose energy at the start is not an outlier's. The
        // threshold adapts to the median, so that a frame that is all off (a sudden exposure
        // change before the affine brightness has caught up) keeps its points.
        let active = {
            let geom = PairGeometry::new(&pose, &levels[l].camera);
            let transfer = BrightnessTransfer::new(AffineBrightness::default(), self.first.exposure, affine, exposure);
            let target = frame.level(l);
            let energies: Vec<Option<f64>> = levels[l]
                .points
                .par_iter()
                .with_min_len(CHUNK)
                .map(|p| evaluate_patch_in_level::<false>(&geom, target, &p.patch, p.idepth, &transfer, MARGIN).ok().map(|r| r.energy(&self.cost)))
                .collect();
            let mut seen: Vec<f64> = energies.iter().flatten().copied().collect();
            let median = if seen.is_empty() {
                0.0
            } else {
                let mid = seen.len() / 2;
                *seen.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
            };
            let threshold = (self.settings.init_outlier_energy * 2.0).max(4.0 * median);
            energies.iter().map(|e| e.is_some_and(|e| e < threshold)).collect::<Vec<bool>>()
        };
        let mut sys = self.accumulate(&levels[l], l, frame, exposure, &pose, affine, &idepths, &reg, &active);
        let mut lambda = 0.1;
        for _ in 0..iterations {
            let damp = |h: f64| h * (1.0 + lambda) + 1e-9;
            let mut hr = sys.h;
            let mut gr = sys.g;
            for (hpp, gp, hxp) in &sys.points {
                if *hpp > 0.0 {
                    let d = damp(*hpp);
                    hr -= hxp * hxp.transpose() / d;
                    gr -= hxp * (gp / d);
                }
            }
            for k in 0..8 {
                hr[(k, k)] *= 1.0 + lambda;
                hr[(k, k)] += 1e-9;
            }
            let Some(chol) = hr.cholesky() else {
                lambda *= 4.0;
                continue;
            };
            let dx = chol.solve(&(-gr));
            let inc: [f64; 8] = std::array::from_fn(|k| dx[k] * s[k]);
            let new_pose = Se3::exp(&Vector6::new(inc[0], inc[1], inc[2], inc[3], inc[4], inc[5])) * pose;
            let new_affine = AffineBrightness::new(affine.a + inc[6], affine.b + inc[7]);
            let new_idepths: Vec<f64> = sys
                .points
                .iter()
                .zip(&idepths)
                .map(|((hpp, gp, hxp), rho)| {
                    if *hpp > 0.0 {
                        let step = -(gp + hxp.dot(&dx)) / damp(*hpp);
                        (rho + step).clamp(1e-3, 50.0)
                    } else {
                        *rho
                    }
                })
                .collect();
            let new_sys = self.accumulate(&levels[l], l, frame, exposure, &new_pose, new_affine, &new_idepths, &reg, &active);
            if new_sys.energy < sys.energy {
                pose = new_pose;
                affine = new_affine;
                idepths = new_idepths;
                sys = new_sys;
                lambda = (lambda * 0.5).max(1e-6);
                if sys.capped && !self.snapped {
                    // The regularizer is off from here on for this frame.
                    *capped = true;
                }
            } else {
                lambda *= 4.0;
            }
            if dx.norm() < 1e-5 {
                break;
            }
        }
        for (i, p) in levels[l].points.iter_mut().enumerate() {
            p.idepth = idepths[i];
            p.active = active[i];
            p.hessian = sys.points[i].0;
        }
        let rmse = (sys.photometric / sys.pixels.max(1) as f64).sqrt();
        (pose, affine, rmse)
    }

    /// Median ratio of the initializer's translations to the prior's since snapping.
    fn prior_ratio(&self) -> Option<f64> {
        // A median of at least three: the first step after a snap can be far off.
        if self.ratios.len() < 3 {
            return None;
        }
        let mut v = self.ratios.clone();
        let mid = v.len() / 2;
        Some(*v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1)
    }

    /// The consumed frames still kept, oldest first.
    pub fn kept_frames(&self) -> impl Iterator<Item = &KeptFrame> {
        self.kept.iter()
    }

    /// The first frame's points and the poses, scaled to a mean inverse depth of 1.
    pub fn result(&self) -> InitResult {
        let lvl = &self.levels[0];
        let good: Vec<&InitPoint> = lvl.points.iter().filter(|p| p.active && p.idepth > 0.0 && p.idepth.is_finite()).collect();
        let mean = if good.is_empty() { 1.0 } else { good.iter().map(|p| p.idepth).sum::<f64>() / good.len() as f64 };
        let scale = 1.0 / mean;
        let points = good.iter().map(|p| (p.patch.u, p.patch.v, p.idepth * scale, p.hessian / (scale * scale))).collect();
        let rescale = |t: &Se3| Se3::new(t.rotation, t.translation / scale);
        InitResult {
            points,
            pose: rescale(&self.pose),
            affine: self.affine,
            frame_poses: self.history.iter().map(|(i, t, a)| (*i, rescale(t), *a)).collect(),
            scale,
        }
    }
}

/// Every point's inverse depth back to 1 (flat), without information.
fn flatten(levels: &mut [InitLevel]) {
    for lvl in levels {
        for p in &mut lvl.points {
            p.idepth = 1.0;
            p.hessian = 0.0;
        }
    }
}

/// The size of the residual pattern.
const fn res_len() -> usize {
    PATTERN8.len()
}

/// Conditioning scales of the pose + affine parameters.
fn scales(s: &Settings) -> [f64; 8] {
    let (t, r) = (s.scale_translation, s.scale_rotation);
    [t, t, t, r, r, r, s.scale_affine_a, s.scale_affine_b]
}

/// Neighbours on the same level (for smoothness) and the nearest point on the next coarser
/// level (for propagating depths between levels).
fn link_levels(levels: &mut [InitLevel]) {
    for l in 0..levels.len() {
        let coords: Vec<(f64, f64)> = levels[l].points.iter().map(|p| (p.patch.u, p.patch.v)).collect();
        let neighbours = k_nearest(&coords, &coords, NEIGHBOURS, true);
        let parents = if l + 1 < levels.len() {
            let coarse: Vec<(f64, f64)> = levels[l + 1].points.iter().map(|p| (p.patch.u, p.patch.v)).collect();
            let query: Vec<(f64, f64)> = coords.iter().map(|&(u, v)| ((u + 0.5) * 0.5 - 0.5, (v + 0.5) * 0.5 - 0.5)).collect();
            k_nearest(&query, &coarse, 1, false).into_iter().map(|n| n.first().copied()).collect()
        } else {
            vec![None; coords.len()]
        };
        for (i, p) in levels[l].points.iter_mut().enumerate() {
            p.neighbours = neighbours[i].clone();
            p.parent = parents[i];
        }
    }
}

/// For each query, the indices of the `k` nearest `points` (a uniform grid keeps it fast).
fn k_nearest(query: &[(f64, f64)], points: &[(f64, f64)], k: usize, skip_self: bool) -> Vec<Vec<usize>> {
    if points.is_empty() {
        return vec![Vec::new(); query.len()];
    }
    let cell = 16.0;
    let (mut max_x, mut max_y) = (0.0f64, 0.0f64);
    for &(x, y) in points.iter().chain(query) {
        max_x = max_x.max(x);
        max_y = max_y.max(y);
    }
    let gw = (max_x / cell) as usize + 1;
    let gh = (max_y / cell) as usize + 1;
    let mut grid: Vec<Vec<usize>> = vec![Vec::new(); gw * gh];
    for (i, &(x, y)) in points.iter().enumerate() {
        grid[(y.max(0.0) / cell) as usize * gw + (x.max(0.0) / cell) as usize].push(i);
    }
    query
        .iter()
        .enumerate()
        .map(|(qi, &(x, y))| {
            let (cx, cy) = ((x.max(0.0) / cell) as isize, (y.max(0.0) / cell) as isize);
            let mut radius = 1isize;
            loop {
                let mut cand: Vec<(f64, usize)> = Vec::new();
                for gy in (cy - radius).max(0)..=(cy + radius).min(gh as isize - 1) {
                    for gx in (cx - radius).max(0)..=(cx + radius).min(gw as isize - 1) {
                        for &i in &grid[gy as usize * gw + gx as usize] {
                            if skip_self && i == qi {
                                continue;
                            }
                            let (px, py) = points[i];
                            cand.push(((px - x).powi(2) + (py - y).powi(2), i));
                        }
                    }
                }
                let enough = cand.len() >= k || radius as usize > gw.max(gh);
                if enough {
                    cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    return cand.into_iter().take(k).map(|c| c.1).collect();
                }
                radius *= 2;
            }
        })
        .collect()
}

/// Fine points of level `l − 1` blend their inverse depth with their parent's on level `l`.
fn propagate_down(levels: &mut [InitLevel], l: usize) {
    let (fine, coarse) = levels.split_at_mut(l);
    let fine = &mut fine[l - 1];
    let coarse = &coarse[0];
    for p in &mut fine.points {
        let Some(par) = p.parent else { continue };
        let q = &coarse.points[par];
        if !q.active {
            continue;
        }
        if !p.active || p.hessian <= 0.0 {
            p.idepth = q.idepth;
        } else {
            let (wp, wq) = (2.0 * p.hessian, q.hessian);
            p.idepth = (p.idepth * wp + q.idepth * wq) / (wp + wq);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::So3;
    use crate::testing::render_corridor;
    use nalgebra::Vector3;

    /// A kept frame's pyramid, built again from its level-0 intensities, is the frame's own
    /// pyramid bit for bit, clipping level included, with or without the level pool.
    #[test]
    fn a_kept_frame_gives_back_its_pyramid_bit_for_bit() {
        let cam = PinholeCamera::new(300.0, 300.0, 207.5, 159.5, 416, 320).unwrap();
        let (img, _) = render_corridor(&cam, &Se3::new(So3::exp(&Vector3::new(0.01, 0.02, 0.0)), Vector3::new(0.1, 0.0, 0.3)), 1.1);
        let pool = LevelPool::new();
        let own = Pyramid::new_in(&img, 5, &pool).with_clipping(200.0);
        let kept = KeptFrame::new(7, &own, 1.5);
        assert_eq!((kept.index, kept.exposure), (7, 1.5));
        for again in [kept.pyramid(5, None), kept.pyramid(5, Some(&pool))] {
            assert_eq!(again.len(), own.len());
            for (a, b) in again.levels.iter().zip(&own.levels) {
                assert_eq!((a.width, a.height, a.clipping.to_bits()), (b.width, b.height, b.clipping.to_bits()));
                assert!(a.data.iter().flatten().zip(b.data.iter().flatten()).all(|(x, y)| x.to_bits() == y.to_bits()));
            }
        }
    }

    #[test]
    fn initializes_on_forward_motion_and_recovers_relative_depths() {
        let cam = PinholeCamera::new(300.0, 300.0, 207.5, 159.5, 416, 320).unwrap();
        let settings = Settings::default();
        let (img0, depth0) = render_corridor(&cam, &Se3::identity(), 1.0);
        let first = InitFrame { index: 0, timestamp: 0.0, pyramid: Arc::new(Pyramid::new(&img0, 5)), exposure: 1.0 };
        let mut init = Initializer::new(first, &cam, &settings).expect("textured");
        let mut status = InitStatus::Initializing;
        let mut frames = 0;
        let mut gt = Se3::identity();
        while status == InitStatus::Initializing && frames < 30 {
            frames += 1;
            let f = frames as f64;
            let t_wc = Se3::new(So3::exp(&Vector3::new(0.0, 0.004 * f, 0.0)), Vector3::new(0.03 * f, 0.0, 0.12 * f));
            gt = t_wc.inverse();
            let (img, _) = render_corridor(&cam, &gt, 1.0);
            status = init.track(frames, frames as f64, &Arc::new(Pyramid::new(&img, 5)), 1.0, None);
            assert_ne!(status, InitStatus::Failed, "failed at frame {frames} (rmse {})", init.last_rmse);
        }
        assert_eq!(status, InitStatus::Done, "not initialized after {frames} frames");
        let res = init.result();
        // Up to the unobservable scale: rotation exact, translation direction, relative depths.
        let rot_err = (res.pose.rotation * gt.rotation.inverse()).angle().to_degrees();
        assert!(rot_err < 0.2, "rotation error {rot_err}°");
        let dir_err = res.pose.translation.normalize().dot(&gt.translation.normalize()).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(dir_err < 2.0, "translation direction error {dir_err}°");
        let scale = gt.translation.norm() / res.pose.translation.norm();
        let mut errs: Vec<f64> = res
            .points
            .iter()
            .map(|&(u, v, rho, _)| {
                let truth = 1.0 / depth0[v as usize * cam.width + u as usize];
                ((rho / scale - truth) / truth).abs()
            })
            .collect();
        errs.sort_by(|a, b| a.total_cmp(b));
        let median = errs[errs.len() / 2];
        assert!(median < 0.1, "median relative inverse-depth error {median}");
    }

    fn initializer() -> Initializer {
        let cam = PinholeCamera::new(300.0, 300.0, 207.5, 159.5, 416, 320).unwrap();
        let (img0, _) = render_corridor(&cam, &Se3::identity(), 1.0);
        let first = InitFrame { index: 0, timestamp: 0.0, pyramid: Arc::new(Pyramid::new(&img0, 5)), exposure: 1.0 };
        Initializer::new(first, &cam, &Settings::default()).expect("textured")
    }

    #[test]
    fn a_frame_of_noise_does_not_start_the_initializer() {
        let cam = PinholeCamera::new(300.0, 300.0, 207.5, 159.5, 416, 320).unwrap();
        let (mut img, _) = render_corridor(&cam, &Se3::identity(), 1.0);
        let pyramid = |img: &crate::image::Image| Arc::new(Pyramid::new(img, 5));
        let frame = |p| InitFrame { index: 0, timestamp: 0.0, pyramid: p, exposure: 1.0 };
        assert!(Initializer::new(frame(pyramid(&img)), &cam, &Settings::default()).is_some());
        let mut rng = crate::testing::TestRng::new(3);
        // White noise over the whole range (σ ≈ 74 grey levels); also noise of σ ≈ 9 on the
        // corridor, past any camera's but below the limit, still starts.
        let noisy: Vec<f32> = img.data.iter().map(|v| (v + rng.range(-15.0, 15.0) as f32).clamp(0.0, 255.0)).collect();
        img.data.iter_mut().for_each(|v| *v = rng.range(0.0, 255.0) as f32);
        assert!(Initializer::new(frame(pyramid(&img)), &cam, &Settings::default()).is_none());
        img.data = noisy;
        assert!(Initializer::new(frame(pyramid(&img)), &cam, &Settings::default()).is_some());
    }

    #[test]
    fn steady_parallax_growth_is_trusted() {
        // Flow steps of right starts on real frames (KITTI at 2x: 16.7 px at the snap, then
        // +15, +12.7, +14.2, +16.2, +11.9 px; 7-Scenes at 3x: 6.2 then +15.4, +9.5, ...).
        for steps in [[16.7, 15.0, 12.7, 14.2, 16.2, 11.9], [6.2, 15.4, 9.5, 5.8, 7.9, 8.4]] {
            let mut init = initializer();
            init.flow_steps = vec![steps[0] / 0.1];
            for &s in &steps[1..] {
                assert!(!init.flow_jumped(s, 0.1, 1.0), "step {s} after {:?}", init.flow_steps);
            }
            assert_eq!(init.flow_steps.len(), steps.len());
        }
    }

    #[test]
    fn runaway_parallax_puts_the_start_in_doubt() {
        // The wrong start on real KITTI frames (110-160, 10 Hz): 16.9 px at the snap, 136.4 px
        // one frame later as depths and translation ran away together.
        let mut init = initializer();
        let scale = (1241.0 + 376.0) / 1120.0;
        init.flow_steps = vec![169.0];
        assert!(init.flow_jumped(136.4 - 16.9, 0.1, scale));
        // The same growth over four frames' time (three frames dropped) is steady.
        let mut init = initializer();
        init.flow_steps = vec![169.0];
        assert!(!init.flow_jumped(60.0, 0.4, scale));
        // A large relative jump of a few pixels is noise, not a runaway.
        let mut init = initializer();
        init.flow_steps = vec![10.0, 12.0];
        assert!(!init.flow_jumped(12.0, 0.1, 1.0));
        // Disabled by a large factor.
        let mut init = initializer();
        init.settings.init_max_flow_jump = 1e9;
        init.flow_steps = vec![169.0];
        assert!(!init.flow_jumped(119.5, 0.1, scale));
    }
}
