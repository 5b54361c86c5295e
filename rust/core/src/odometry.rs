//! The per-frame state machine of the odometry (DSO paper, section 4 "Frame Management"):
//! initialization, frame tracking, keyframe decisions, candidate tracing and activation, window
//! optimization, marginalization and the map. It owns all state; several odometries can run
//! side by side.
//!
//! Every input frame gets a record: its status and, once it has one, its pose relative to a
//! reference keyframe — so when the window refines a keyframe, the frames attached to it move
//! with it, and [`Odometry::trajectory`] always reports the latest estimates.

use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;

use crate::camera::PinholeCamera;
use crate::error::{Error, Result};
use crate::geometry::Se3;
use crate::image::{Image, Pyramid};
use crate::init::{InitFrame, InitStatus, Initializer};
use crate::map::{MapPoint, PointMap};
use crate::motion::MotionHistory;
use crate::photometric::PhotometricCalibration;
use crate::points::{optimize_candidate, ActivationTarget, ImmaturePoint, TraceProjection, TraceSettings};
use crate::prior::PriorScale;
use crate::residual::{AffineBrightness, BrightnessTransfer, HostPatch, PairGeometry, PairProjection, RobustCost, PATTERN8};
use crate::select::{PixelSelector, SelectionSettings};
use crate::settings::Settings;
use crate::track::{DepthSample, FrameTracker, TrackingReference};
use crate::window::hessian::residual_energies;
use crate::window::marginalize::{marginalize_keyframe, marginalize_points, remove_points};
use crate::window::solve::{ConditioningScales, ReducedSolver, SolverChoice};
use crate::window::{optimize, Keyframe, PointResidual, ResidualState, Window, WindowOptions, WindowPoint};

/// What happened to a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameStatus {
    /// Consumed by the initializer (the map does not exist yet).
    Initializing,
    /// Tracked against the map.
    Tracking,
    /// Tracking failed on this frame; the map was reset and a new segment starts.
    Lost,
    /// Initialization of a new map completed on this frame, after an earlier loss.
    Reinitialized,
}

impl FrameStatus {
    pub fn as_str(&self) -> &'static str {
        match self {
            FrameStatus::Initializing => "initializing",
            FrameStatus::Tracking => "tracking",
            FrameStatus::Lost => "lost",
            FrameStatus::Reinitialized => "reinitialized",
        }
    }
}

/// How a frame's pose is known.
#[derive(Debug, Clone, Copy, PartialEq)]
enum PoseLink {
    /// No pose (yet).
    None,
    /// `T_frame_kf` relative to keyframe `kf`.
    Keyframe { kf: usize, t_frame_kf: Se3 },
}

#[derive(Debug, Clone)]
struct FrameRecord {
    index: usize,
    timestamp: f64,
    status: FrameStatus,
    is_keyframe: bool,
    segment: usize,
    link: PoseLink,
    /// The pose came from the initializer's estimates (frames before the map existed).
    from_initializer: bool,
}

/// One frame of [`Odometry::trajectory`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryEntry {
    pub index: usize,
    pub timestamp: f64,
    /// Camera-to-world pose `T_wc`, when known.
    pub pose: Option<Se3>,
    pub status: FrameStatus,
    pub is_keyframe: bool,
    pub segment: usize,
    pub from_initializer: bool,
}

/// One keyframe of [`Odometry::keyframes`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeEntry {
    pub id: usize,
    /// Index of the input frame it was made from.
    pub frame_index: usize,
    pub timestamp: f64,
    /// Camera-to-world pose `T_wc`.
    pub pose: Se3,
}

/// The result of [`Odometry::track`].
#[derive(Debug, Clone, PartialEq)]
pub struct FrameResult {
    pub index: usize,
    pub status: FrameStatus,
    pub is_keyframe: bool,
    /// Camera-to-world pose `T_wc` of this frame (None while initializing or when lost).
    pub pose: Option<Se3>,
    /// Finest-level tracking RMSE (NaN when not tracked).
    pub rmse: f64,
    /// Which tracking hypothesis won (0 = the prior when one was given).
    pub hypothesis: usize,
    /// Hypotheses tried.
    pub tried: usize,
    pub active_points: usize,
    pub keyframes_in_window: usize,
}

/// Cumulative wall time per stage, in seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    pub pyramid: f64,
    pub initialization: f64,
    pub tracking: f64,
    pub tracing: f64,
    pub activation: f64,
    pub optimization: f64,
    pub marginalization: f64,
    pub keyframe_other: f64,
    pub frames: usize,
    pub keyframes: usize,
}

enum Phase {
    /// Waiting for a textured first frame.
    Empty,
    Initializing(Box<Initializer>),
    Tracking,
}

/// Per-keyframe bookkeeping for the marginalization decision.
#[derive(Debug, Clone, Copy, Default)]
struct KeyframeStats {
    points_created: usize,
}

/// Monocular direct sparse odometry.
pub struct Odometry {
    settings: Settings,
    camera: PinholeCamera,
    pool: Option<rayon::ThreadPool>,
    frames: Vec<FrameRecord>,
    /// The raw prior `T_{t,t−1}` given with each frame (kept to give poses to frames that
    /// preceded a successful initialization).
    priors: Vec<Option<Se3>>,
    /// Latest `T_kw` of every keyframe ever made, by id.
    keyframe_poses: Vec<Se3>,
    keyframe_frames: Vec<usize>,
    keyframe_stats: Vec<KeyframeStats>,
    window: Window,
    candidates: Vec<ImmaturePoint>,
    map: PointMap,
    phase: Phase,
    tracker: Option<FrameTracker>,
    reference: usize,
    motion: MotionHistory,
    last_affine: AffineBrightness,
    last_rmse: Option<f64>,
    first_rmse: Option<f64>,
    prior_scale: PriorScale,
    segment: usize,
    segment_keyframes: usize,
    /// World-to-camera pose given to the first keyframe of the next map segment.
    segment_origin: Se3,
    last_pose_cw: Option<Se3>,
    last_timestamp: Option<f64>,
    initialized_at: Option<usize>,
    lost_events: usize,
    reinit_pending: bool,
    min_activation_distance: f64,
    /// The pixel selector's block size at the last keyframe: where the next search starts.
    selection_block: Option<usize>,
    timings: StageTimings,
    solver: ReducedSolver,
    cost: RobustCost,
    photometric: Option<PhotometricCalibration>,
    /// Fault injection for the tests: the next tracking-reference build fails.
    #[cfg(test)]
    fail_next_reference: bool,
}

impl Odometry {
    pub fn new(camera: PinholeCamera, settings: Settings) -> Result<Self> {
        settings.validate()?;
        if camera.width < 32 || camera.height < 32 {
            return Err(Error::calibration(format!(
                "images of {}x{} are too small for direct odometry (at least 32x32)",
                camera.width, camera.height
            )));
        }
        let pool = if settings.threads > 0 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(settings.threads)
                    .build()
                    .map_err(|e| Error::state(format!("could not start {} worker threads: {e}", settings.threads)))?,
            )
        } else {
            None
        };
        Ok(Self::with_pool(camera, settings, pool))
    }

    /// A fresh odometry from validated settings, on the given worker pool.
    fn with_pool(camera: PinholeCamera, settings: Settings, pool: Option<rayon::ThreadPool>) -> Self {
        let cost = RobustCost { huber: settings.huber_threshold, gradient_c: settings.gradient_weight_c };
        let mut window = Window::new(camera);
        window.optimize_intrinsics = settings.optimize_intrinsics;
        Odometry {
            map: PointMap::new(settings.map_max_points),
            solver: ReducedSolver::new(SolverChoice::Auto, settings.sparse_min_keyframes),
            settings,
            camera,
            pool,
            frames: Vec::new(),
            priors: Vec::new(),
            keyframe_poses: Vec::new(),
            keyframe_frames: Vec::new(),
            keyframe_stats: Vec::new(),
            window,
            candidates: Vec::new(),
            phase: Phase::Empty,
            tracker: None,
            reference: 0,
            motion: MotionHistory { last_to_ref: Se3::identity(), last_motion: Se3::identity() },
            last_affine: AffineBrightness::default(),
            last_rmse: None,
            first_rmse: None,
            prior_scale: PriorScale::default(),
            segment: 0,
            segment_keyframes: 0,
            segment_origin: Se3::identity(),
            last_pose_cw: None,
            last_timestamp: None,
            initialized_at: None,
            lost_events: 0,
            reinit_pending: false,
            min_activation_distance: 2.0,
            selection_block: None,
            timings: StageTimings::default(),
            cost,
            photometric: None,
            #[cfg(test)]
            fail_next_reference: false,
        }
    }

    /// Use a photometric calibration (inverse response and vignette) on every frame from now
    /// on; `None` removes it.
    pub fn set_photometric_calibration(&mut self, calibration: Option<PhotometricCalibration>) -> Result<()> {
        if let Some(c) = &calibration {
            if let Some((w, h)) = c.vignette_size() {
                if (w, h) != (self.camera.width, self.camera.height) {
                    return Err(Error::calibration(format!(
                        "the vignette is {w}x{h} but the camera is {}x{}; crop it like the images",
                        self.camera.width, self.camera.height
                    )));
                }
            }
        }
        self.photometric = calibration;
        Ok(())
    }

    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Index of the first frame whose status became tracking (None if never).
    pub fn initialized_at(&self) -> Option<usize> {
        self.initialized_at
    }

    pub fn lost_events(&self) -> usize {
        self.lost_events
    }

    pub fn timings(&self) -> StageTimings {
        self.timings
    }

    pub fn frame_count(&self) -> usize {
        self.frames.len()
    }

    pub fn keyframe_count(&self) -> usize {
        self.keyframe_poses.len()
    }

    /// Forget everything: the next frame starts a new initialization (segment numbering and
    /// statistics restart too). The worker pool and the photometric calibration are kept.
    pub fn reset(&mut self) {
        let photometric = self.photometric.take();
        let pool = self.pool.take();
        *self = Self::with_pool(self.camera, self.settings.clone(), pool);
        self.photometric = photometric;
    }

    /// Check a frame's size, timestamp and exposure as [`Self::track`] would, without tracking
    /// it: callers that do work per frame before tracking (e.g. run a pose prior) refuse a bad
    /// frame first.
    pub fn check_frame(&self, width: usize, height: usize, timestamp: f64, exposure: Option<f64>) -> Result<()> {
        self.camera.check_image_size(width, height)?;
        if !timestamp.is_finite() {
            return Err(Error::input(format!("timestamp must be finite, got {timestamp}")));
        }
        if let Some(last) = self.last_timestamp {
            if timestamp <= last {
                return Err(Error::input(format!(
                    "timestamps must increase: got {timestamp} after {last} (frame {})",
                    self.frames.len()
                )));
            }
        }
        if let Some(e) = exposure {
            if !(e.is_finite() && e > 0.0) {
                return Err(Error::input(format!("exposure must be a positive number, got {e}")));
            }
        }
        Ok(())
    }

    /// Track one frame. `exposure` is the exposure time when known; `prior` is a relative pose
    /// `T_{t,t−1}` from a pose prior (in the prior's own translation unit: it is rescaled).
    ///
    /// A frame that is refused (an `Err`) leaves the odometry exactly as it was: every check and
    /// every fallible step runs before any state changes, and what follows cannot fail (a
    /// breakdown of the map is reported as a `Lost` frame, never as an error).
    pub fn track(&mut self, image: &Image, timestamp: f64, exposure: Option<f64>, prior: Option<Se3>) -> Result<FrameResult> {
        self.check_frame(image.width, image.height, timestamp, exposure)?;
        let exposure = exposure.unwrap_or(1.0);
        if let Some(p) = &prior {
            if p.translation.iter().any(|v| !v.is_finite()) {
                return Err(Error::input("prior pose contains NaN or infinity"));
            }
        }
        let pool = self.pool.take();
        let result = match &pool {
            Some(p) => p.install(|| self.track_frame(image, timestamp, exposure, prior)),
            None => self.track_frame(image, timestamp, exposure, prior),
        };
        self.pool = pool;
        result
    }

    fn track_frame(&mut self, image: &Image, timestamp: f64, exposure: f64, prior: Option<Se3>) -> Result<FrameResult> {
        let index = self.frames.len();
        let t0 = Instant::now();
        let pyramid = match &self.photometric {
            Some(p) => Arc::new(Pyramid::new(&p.apply(image)?, self.settings.pyramid_levels)),
            None => Arc::new(Pyramid::new(image, self.settings.pyramid_levels)),
        };
        // Nothing below fails: the frame is now recorded.
        self.timings.pyramid += t0.elapsed().as_secs_f64();
        self.timings.frames += 1;
        self.last_timestamp = Some(timestamp);
        self.priors.push(prior);
        self.frames.push(FrameRecord {
            index,
            timestamp,
            status: FrameStatus::Initializing,
            is_keyframe: false,
            segment: self.segment,
            link: PoseLink::None,
            from_initializer: false,
        });
        Ok(match std::mem::replace(&mut self.phase, Phase::Empty) {
            Phase::Empty => {
                self.start_initializer(index, timestamp, pyramid, exposure);
                self.result(index, f64::NAN, 0, 0)
            }
            Phase::Initializing(init) => self.initialize_frame(init, index, timestamp, pyramid, exposure, prior),
            Phase::Tracking => {
                self.phase = Phase::Tracking;
                self.track_against_map(index, timestamp, pyramid, exposure, prior)
            }
        })
    }

    fn result(&self, index: usize, rmse: f64, hypothesis: usize, tried: usize) -> FrameResult {
        let rec = &self.frames[index];
        FrameResult {
            index,
            status: rec.status,
            is_keyframe: rec.is_keyframe,
            pose: self.frame_pose(rec).map(|t| t.inverse()),
            rmse,
            hypothesis,
            tried,
            active_points: self.window.points.len(),
            keyframes_in_window: self.window.keyframes.len(),
        }
    }

    /// World-to-camera pose of a frame from its link.
    fn frame_pose(&self, rec: &FrameRecord) -> Option<Se3> {
        match rec.link {
            PoseLink::None => None,
            PoseLink::Keyframe { kf, t_frame_kf } => self.keyframe_poses.get(kf).map(|t_kw| t_frame_kf * *t_kw),
        }
    }

    fn start_initializer(&mut self, index: usize, timestamp: f64, pyramid: Arc<Pyramid>, exposure: f64) {
        let t0 = Instant::now();
        let first = InitFrame { index, timestamp, pyramid, exposure };
        self.phase = match Initializer::new(first, &self.camera, &self.settings) {
            Some(init) => Phase::Initializing(Box::new(init)),
            None => Phase::Empty, // too little texture: try the next frame
        };
        self.timings.initialization += t0.elapsed().as_secs_f64();
    }

    fn initialize_frame(&mut self, mut init: Box<Initializer>, index: usize, timestamp: f64, pyramid: Arc<Pyramid>, exposure: f64, prior: Option<Se3>) -> FrameResult {
        let t0 = Instant::now();
        let previous = init.pose;
        let status = init.track(index, &pyramid, exposure, prior);
        if crate::diagnostics::enabled() {
            eprintln!("init frame {index}: {status:?} snapped {} flow {:.1} rmse {:.2}", init.snapped, init.last_flow, init.last_rmse);
        }
        if let (Some(p), true) = (&prior, init.snapped) {
            // Ratios in the initializer's unit; rescaled with the map when it is made.
            let step = init.pose * previous.inverse();
            self.prior_scale.observe(step.translation.norm(), p.translation.norm());
        }
        self.timings.initialization += t0.elapsed().as_secs_f64();
        match status {
            InitStatus::Initializing => {
                self.phase = Phase::Initializing(init);
                self.result(index, init_rmse(&self.phase), 0, 0)
            }
            InitStatus::Failed => {
                // Start over from this frame.
                self.prior_scale.clear();
                self.start_initializer(index, timestamp, pyramid, exposure);
                self.result(index, f64::NAN, 0, 0)
            }
            InitStatus::Done => {
                self.initialize_map(&init, index, timestamp, pyramid, exposure);
                self.result(index, init.last_rmse, 0, 0)
            }
        }
    }

    fn new_keyframe_id(&mut self, frame_index: usize, pose: Se3) -> usize {
        let id = self.keyframe_poses.len();
        self.keyframe_poses.push(pose);
        self.keyframe_frames.push(frame_index);
        self.keyframe_stats.push(KeyframeStats::default());
        id
    }

    fn window_options(&self) -> WindowOptions {
        let s = &self.settings;
        let young = self.segment_keyframes <= 4;
        WindowOptions {
            huber_threshold: s.huber_threshold,
            gradient_weight_c: s.gradient_weight_c,
            iterations: s.window_iterations,
            lambda_initial: s.window_lambda,
            affine_prior_a: if young { s.init_affine_prior_a } else { s.affine_prior_a },
            affine_prior_b: if young { s.init_affine_prior_b } else { s.affine_prior_b },
            anchor_prior: s.anchor_prior,
            project_gauge: true,
            scales: ConditioningScales {
                translation: s.scale_translation,
                rotation: s.scale_rotation,
                affine_a: s.scale_affine_a,
                affine_b: s.scale_affine_b,
                ..ConditioningScales::default()
            },
            solver: SolverChoice::Auto,
            sparse_min_frames: s.sparse_min_keyframes,
            convergence_frames: 1e-4,
            convergence_depths: 1e-3,
            convergence_energy: s.window_convergence_energy,
            parallel: s.threads != 1,
        }
    }

    /// The initializer is done: its first frame becomes the first keyframe with the
    /// initializer's depths, and the current frame the second.
    fn initialize_map(&mut self, init: &Initializer, index: usize, timestamp: f64, pyramid: Arc<Pyramid>, exposure: f64) {
        let res = init.result();
        let origin = self.segment_origin;
        let first = &init.first;
        let kf0 = self.new_keyframe_id(first.index, origin);
        let mut keyframe = Keyframe::new(kf0, first.index, first.timestamp, first.pyramid.clone(), first.exposure, origin, AffineBrightness::default());
        keyframe.anchored = true;
        self.window.keyframes.push(keyframe);
        self.segment_keyframes = 1;
        // The first frame's record becomes the keyframe; frames consumed by the initializer get
        // its estimates.
        {
            let rec = &mut self.frames[first.index];
            rec.is_keyframe = true;
            rec.link = PoseLink::Keyframe { kf: kf0, t_frame_kf: Se3::identity() };
            rec.from_initializer = true;
        }
        for (i, t, _) in &res.frame_poses {
            if *i != index {
                let rec = &mut self.frames[*i];
                rec.link = PoseLink::Keyframe { kf: kf0, t_frame_kf: *t };
                rec.from_initializer = true;
            }
        }
        // Frames of this segment before the successful attempt (earlier attempts that failed)
        // get poses from the prior chain, walking back from the first keyframe.
        self.prior_scale.rescale(1.0 / res.scale);
        let mut t_next_first = Se3::identity(); // T_{j+1, first}
        for j in (0..first.index).rev() {
            if self.frames[j].segment != self.segment {
                break;
            }
            let Some(p) = self.priors[j + 1] else { break };
            if self.prior_scale.ratio().is_none() {
                break;
            }
            t_next_first = self.prior_scale.apply(&p).inverse() * t_next_first;
            let rec = &mut self.frames[j];
            if rec.link == PoseLink::None {
                rec.link = PoseLink::Keyframe { kf: kf0, t_frame_kf: t_next_first };
                rec.from_initializer = true;
            }
        }
        // Frames the initializer consumed are tracked again against the new map (the first
        // keyframe and its depths), from the initializer's estimates: their poses then agree
        // with the map rather than with the initializer's regularized early guesses.
        let mut last_pose = res.pose;
        {
            let samples: Vec<DepthSample> = res.points.iter().map(|&(u, v, rho, _)| DepthSample { u, v, idepth: rho, weight: 1.0 }).collect();
            if let Ok(reference) = TrackingReference::new(&first.pyramid, &self.camera, &samples, AffineBrightness::default(), first.exposure, &self.cost) {
                let tracker = FrameTracker::new(&self.settings, reference);
                let estimates: std::collections::HashMap<usize, (Se3, AffineBrightness)> =
                    res.frame_poses.iter().map(|(i, t, a)| (*i, (*t, *a))).collect();
                for (j, pyramid, exposure) in init.kept_frames() {
                    if *j == first.index {
                        continue;
                    }
                    let Some((start, affine)) = estimates.get(j) else { continue };
                    // A second start, constant velocity between the first frame and the current
                    // one: an intermediate estimate (e.g. from a poor prior's chain) can be far
                    // off while the endpoints agree with the map.
                    let fraction = (*j - first.index) as f64 / (index - first.index).max(1) as f64;
                    let interpolated = Se3::exp(&(res.pose.log() * fraction));
                    let starts = if *j == index { vec![*start] } else { vec![*start, interpolated] };
                    let tracked = tracker.track_at_least(pyramid, &starts, starts.len(), *affine, *exposure, None).ok().filter(|r| !r.lost);
                    match tracked {
                        Some(r) if *j == index => last_pose = r.alignment.pose, // the second keyframe's start
                        Some(r) => self.frames[*j].link = PoseLink::Keyframe { kf: kf0, t_frame_kf: r.alignment.pose },
                        None if *j != index => self.frames[*j].link = PoseLink::Keyframe { kf: kf0, t_frame_kf: interpolated },
                        None => {}
                    }
                }
            }
        }
        // Points: the initializer's depths, held by a prior during the first optimizations.
        let host = first.pyramid.level(0);
        let wanted = self.settings.active_points;
        let step = (res.points.len() as f64 / wanted as f64).max(1.0);
        let mut k = 0.0;
        while (k as usize) < res.points.len() {
            let (u, v, rho, _) = res.points[k as usize];
            k += step;
            let Some(patch) = HostPatch::new(host, u, v, &PATTERN8, &self.cost) else { continue };
            let mut p = WindowPoint::new(kf0, patch, rho);
            p.idepth_prior = Some((rho, self.settings.init_depth_prior));
            self.window.points.push(p);
        }
        self.keyframe_stats[kf0].points_created = self.window.points.len();
        // The current frame: second keyframe.
        let pose_cw = last_pose * origin;
        let status = if self.reinit_pending { FrameStatus::Reinitialized } else { FrameStatus::Tracking };
        self.reinit_pending = false;
        if self.initialized_at.is_none() {
            self.initialized_at = Some(index);
        }
        {
            let rec = &mut self.frames[index];
            rec.status = status;
        }
        self.reference = kf0;
        self.motion = MotionHistory {
            last_to_ref: last_pose,
            last_motion: res.frame_poses.len().checked_sub(2).map_or(last_pose, |j| last_pose * res.frame_poses[j].1.inverse()),
        };
        self.phase = Phase::Tracking;
        self.make_keyframe(index, timestamp, pyramid, exposure, pose_cw, res.affine);
    }

    fn track_against_map(&mut self, index: usize, timestamp: f64, pyramid: Arc<Pyramid>, exposure: f64, prior: Option<Se3>) -> FrameResult {
        let t0 = Instant::now();
        // The map always has a tracking reference (a keyframe whose reference cannot be built
        // ends the segment); without one, or if tracking itself refuses the frame, the frame
        // is lost rather than the call failing.
        let scaled_prior = prior.map(|p| self.prior_scale.apply(&p));
        let tracked = self
            .tracker
            .as_ref()
            .and_then(|tracker| tracker.track_next(&pyramid, &self.motion, scaled_prior.as_ref(), self.last_affine, exposure, self.last_rmse).ok());
        self.timings.tracking += t0.elapsed().as_secs_f64();
        let Some(result) = tracked else {
            self.lose_track(index);
            return self.result(index, f64::NAN, 0, 0);
        };
        let a = &result.alignment;
        if crate::diagnostics::enabled() {
            eprintln!(
                "frame {index}: rmse {:?} hyp {} tried {} sat {:.2} pts {:?} flow {:.1}/{:.1} lost {}",
                a.rmse.map(|v| (v * 100.0).round() / 100.0), result.hypothesis, result.tried, a.saturated_fraction, a.points, a.flow.translation, a.flow.full, result.lost
            );
        }
        if result.lost {
            self.lose_track(index);
            return self.result(index, a.rmse[0], result.hypothesis, result.tried);
        }
        let t_frame_ref = a.pose;
        let motion = t_frame_ref * self.motion.last_to_ref.inverse();
        if let Some(p) = &prior {
            self.prior_scale.observe(motion.translation.norm(), p.translation.norm());
        }
        self.motion = MotionHistory { last_to_ref: t_frame_ref, last_motion: motion };
        self.last_affine = a.affine;
        self.last_rmse = Some(a.rmse[0]);
        if self.first_rmse.is_none() {
            self.first_rmse = Some(a.rmse[0]);
        }
        let t_ref_w = self.keyframe_poses[self.reference];
        let pose_cw = t_frame_ref * t_ref_w;
        self.last_pose_cw = Some(pose_cw);
        {
            let rec = &mut self.frames[index];
            rec.status = FrameStatus::Tracking;
            rec.link = PoseLink::Keyframe { kf: self.reference, t_frame_kf: t_frame_ref };
        }
        if self.needs_keyframe(&result, exposure) {
            self.make_keyframe(index, timestamp, pyramid, exposure, pose_cw, a.affine);
        } else {
            let t1 = Instant::now();
            self.trace_candidates(&pyramid, &pose_cw, a.affine, exposure);
            self.timings.tracing += t1.elapsed().as_secs_f64();
        }
        self.result(index, a.rmse[0], result.hypothesis, result.tried)
    }

    /// DSO's keyframe criterion: weighted optical flow (translation-only and full) and brightness
    /// change relative to the reference, or a tracking RMSE that doubled.
    fn needs_keyframe(&self, result: &crate::track::TrackResult, exposure: f64) -> bool {
        let Some(reference) = self.window.keyframes.last() else { return true };
        keyframe_needed(&self.settings, &self.camera, reference, &result.alignment, exposure, self.first_rmse)
    }

    /// Tracking failed: report it, keep every earlier pose, and start a new map segment from the
    /// next frames.
    fn lose_track(&mut self, index: usize) {
        self.lost_events += 1;
        self.frames[index].status = FrameStatus::Lost;
        self.end_segment();
    }

    fn end_segment(&mut self) {
        // Freeze the window's keyframes at their latest estimates.
        for kf in &self.window.keyframes {
            self.keyframe_poses[kf.id] = kf.pose;
        }
        // Remaining active points go to the map.
        if self.settings.keep_map {
            for p in &self.window.points {
                if p.idepth_hessian >= self.settings.map_min_idepth_hessian {
                    if let Some(kf) = self.window.keyframe(p.host) {
                        self.map.add(p, &kf.pose, &self.camera, self.segment);
                    }
                }
            }
        }
        self.segment_origin = self.last_pose_cw.unwrap_or(self.segment_origin);
        let mut window = Window::new(self.camera);
        window.optimize_intrinsics = self.settings.optimize_intrinsics;
        self.window = window;
        self.candidates.clear();
        self.tracker = None;
        self.phase = Phase::Empty;
        self.segment += 1;
        self.segment_keyframes = 0;
        self.reinit_pending = true;
        self.prior_scale.clear();
        self.last_rmse = None;
        self.first_rmse = None;
        self.last_affine = AffineBrightness::default();
    }

    /// Trace every candidate of the window in a frame with world-to-camera pose `pose_cw`.
    fn trace_candidates(&mut self, pyramid: &Pyramid, pose_cw: &Se3, affine: AffineBrightness, exposure: f64) {
        let trace = TraceSettings::from_settings(&self.settings);
        let cam = self.camera;
        let hosts: Vec<(usize, TraceProjection, BrightnessTransfer)> = self
            .window
            .keyframes
            .iter()
            .map(|k| (k.id, TraceProjection::new(&(*pose_cw * k.pose.inverse()), &cam), BrightnessTransfer::new(k.affine, k.exposure, affine, exposure)))
            .collect();
        let target = pyramid.level(0);
        let cost = self.cost;
        let parallel = self.settings.threads != 1;
        let work = |p: &mut ImmaturePoint| {
            if let Some((_, pair, transfer)) = hosts.iter().find(|h| h.0 == p.host) {
                p.trace(target, pair, transfer, &cost, &trace);
            }
        };
        if parallel {
            self.candidates.par_iter_mut().with_min_len(64).for_each(work);
        } else {
            self.candidates.iter_mut().for_each(work);
        }
        self.candidates.retain(|p| !p.is_dead());
    }

    /// Make the frame a keyframe (DSO's `makeKeyFrame`).
    fn make_keyframe(&mut self, index: usize, timestamp: f64, pyramid: Arc<Pyramid>, exposure: f64, pose_cw: Se3, affine: AffineBrightness) {
        self.timings.keyframes += 1;
        let t0 = Instant::now();
        self.trace_candidates(&pyramid, &pose_cw, affine, exposure);
        self.timings.tracing += t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let to_marginalize = self.flag_keyframes_for_marginalization(&pose_cw, affine, exposure);
        let id = self.new_keyframe_id(index, pose_cw);
        self.window.keyframes.push(Keyframe::new(id, index, timestamp, pyramid.clone(), exposure, pose_cw, affine));
        self.segment_keyframes += 1;
        {
            let rec = &mut self.frames[index];
            rec.is_keyframe = true;
            rec.link = PoseLink::Keyframe { kf: id, t_frame_kf: Se3::identity() };
        }
        for p in &mut self.window.points {
            p.residuals.push(PointResidual { target: id, state: ResidualState::Inlier, energy: 0.0 });
        }
        self.timings.keyframe_other += t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let before = self.window.points.len();
        self.activate_candidates();
        let activated = self.window.points.len() - before;
        self.timings.activation += t2.elapsed().as_secs_f64();
        let t3 = Instant::now();
        let options = self.window_options();
        let energies = residual_energies(&self.window, &options);
        self.update_residual_states(&energies, true);
        let report = match optimize(&mut self.window, &options, &mut self.solver) {
            Ok(r) => r,
            Err(_) => {
                // The window broke down numerically: treat it as a tracking loss.
                self.timings.optimization += t3.elapsed().as_secs_f64();
                self.lose_track(index);
                return;
            }
        };
        if report.residual_energies.is_empty() {
            let energies = residual_energies(&self.window, &options);
            self.update_residual_states(&energies, false);
        } else {
            self.update_residual_states(&report.residual_energies, false);
        }
        self.timings.optimization += t3.elapsed().as_secs_f64();
        // A young map whose window RMSE is too high is a failed initialization: start again.
        let limit = match self.segment_keyframes {
            2 => self.settings.init_rmse_keyframe2,
            3 => self.settings.init_rmse_keyframe3,
            4 => self.settings.init_rmse_keyframe4,
            _ => f64::INFINITY,
        };
        if crate::diagnostics::enabled() {
            let (mut inl, mut outl, mut oob) = (0, 0, 0);
            for p in &self.window.points {
                for r in &p.residuals {
                    match r.state {
                        ResidualState::Inlier => inl += 1,
                        ResidualState::Outlier => outl += 1,
                        ResidualState::OutOfBounds => oob += 1,
                    }
                }
            }
            let mut ids: Vec<f64> = self.window.points.iter().map(|p| p.idepth).collect();
            ids.sort_by(|a, b| a.total_cmp(b));
            if !ids.is_empty() {
                let q = |f: f64| ids[((ids.len() - 1) as f64 * f) as usize];
                eprintln!("  idepth quantiles 0/50/90/99/100: {:.3} {:.3} {:.3} {:.3} {:.3}", q(0.0), q(0.5), q(0.9), q(0.99), q(1.0));
            }
            let moved = self.window.keyframes.last().map(|k| ((k.pose * pose_cw.inverse()).rotation.angle().to_degrees(), (k.pose.inverse().translation - pose_cw.inverse().translation).norm())).unwrap_or_default();
            eprintln!("  newest keyframe moved by the window: {:.2}° / {:.3}", moved.0, moved.1);
            eprintln!(
                "kf {id} frame {index}: window {} kfs, {} pts (+{activated}), {} cands, rmse {:.2}, E {:.0}->{:.0}, it {} acc {}, res in/out/oob {inl}/{outl}/{oob}, th {:.0}",
                self.window.keyframes.len(), self.window.points.len(), self.candidates.len(), report.rmse,
                report.initial_energy, report.final_energy, report.iterations, report.accepted, self.window.keyframes.last().unwrap().energy_threshold
            );
        }
        if report.rmse > limit || !report.rmse.is_finite() {
            self.reset_failed_initialization(index, timestamp, pyramid, exposure);
            return;
        }
        let t4 = Instant::now();
        for kf in &self.window.keyframes {
            self.keyframe_poses[kf.id] = kf.pose;
        }
        self.remove_outlier_points();
        if !self.set_tracking_reference() {
            // Later frames could not be tracked against this map: end it now and say so.
            self.timings.marginalization += t4.elapsed().as_secs_f64();
            self.lose_track(index);
            return;
        }
        self.marginalize_points();
        for kf_id in to_marginalize {
            self.marginalize_keyframe(kf_id);
        }
        self.timings.marginalization += t4.elapsed().as_secs_f64();
        let t5 = Instant::now();
        self.make_candidates(id);
        // The tracked pose of the new keyframe is its window estimate now.
        self.last_pose_cw = self.window.keyframe(id).map(|k| k.pose);
        self.timings.keyframe_other += t5.elapsed().as_secs_f64();
    }

    /// The window RMSE check failed: drop the young map (its frames lose their poses) and start
    /// initializing again from the current frame.
    fn reset_failed_initialization(&mut self, index: usize, timestamp: f64, pyramid: Arc<Pyramid>, exposure: f64) {
        for rec in self.frames.iter_mut().filter(|r| r.segment == self.segment) {
            rec.link = PoseLink::None;
            rec.is_keyframe = false;
            rec.status = FrameStatus::Initializing;
            rec.from_initializer = false;
        }
        if self.initialized_at.is_some_and(|i| self.frames[i].segment == self.segment) {
            self.initialized_at = None;
        }
        // A restart after a loss still reports "reinitialized" when it finally succeeds.
        self.reinit_pending = self.segment > 0;
        let mut window = Window::new(self.camera);
        window.optimize_intrinsics = self.settings.optimize_intrinsics;
        self.window = window;
        self.candidates.clear();
        self.tracker = None;
        self.segment_keyframes = 0;
        self.prior_scale.clear();
        self.last_rmse = None;
        self.first_rmse = None;
        self.last_affine = AffineBrightness::default();
        self.start_initializer(index, timestamp, pyramid, exposure);
    }

    /// DSO's `flagFramesForMarginalization`: keyframes with few points left or a large
    /// brightness change go; if the window is still too full, the one with the highest distance
    /// score (far from the newest, close to the others), never one of the two newest.
    fn flag_keyframes_for_marginalization(&self, new_pose: &Se3, new_affine: AffineBrightness, new_exposure: f64) -> Vec<usize> {
        let s = &self.settings;
        let kfs = &self.window.keyframes;
        let total = kfs.len() + 1;
        let mut flagged = Vec::new();
        for kf in kfs {
            let created = self.keyframe_stats[kf.id].points_created.max(1);
            let remaining = self.window.points.iter().filter(|p| p.host == kf.id).count() + self.candidates.iter().filter(|p| p.host == kf.id).count();
            let transfer = BrightnessTransfer::new(AffineBrightness::new(new_affine.a, new_affine.b), new_exposure, kf.affine, kf.exposure);
            let few = (remaining as f64) < s.marginalize_min_points_fraction * created as f64;
            let dark = transfer.scale.ln().abs() > s.marginalize_max_log_affine;
            if (few || dark) && total - flagged.len() > s.window_min_keyframes && kf.id != kfs[kfs.len() - 1].id {
                flagged.push(kf.id);
            }
        }
        if total - flagged.len() > s.window_max_keyframes {
            let centre = |t: &Se3| t.inverse().translation;
            let newest = centre(new_pose);
            let latest_old = kfs[kfs.len() - 1].id;
            let mut best: Option<(f64, usize)> = None;
            for kf in kfs.iter().filter(|k| k.id != latest_old && !flagged.contains(&k.id)) {
                let c = centre(&kf.pose);
                let mut sum = 0.0;
                for other in kfs.iter().filter(|o| o.id != kf.id && o.id != latest_old) {
                    sum += 1.0 / (1e-5 + (c - centre(&other.pose)).norm());
                }
                let score = (c - newest).norm().sqrt() * sum;
                if best.is_none_or(|(b, _)| score > b) {
                    best = Some((score, kf.id));
                }
            }
            if let Some((_, id)) = best {
                flagged.push(id);
            }
        }
        flagged
    }

    /// Mark every residual from its energy at the current state (`energies`: one per residual
    /// of every window point, in order, `None` where it does not project): out-of-bounds, and
    /// outliers when the energy is above the larger of host's and target's thresholds. With
    /// `set_thresholds`, the newest keyframe's threshold is first set from its residuals (DSO: a
    /// quantile of the energies, mixed with a constant).
    fn update_residual_states(&mut self, energies: &[Option<f64>], set_thresholds: bool) {
        let k = self.window.keyframes.len();
        let index_of = self.window.index_by_id();
        let lookup = |id: usize| index_of.get(id).copied().flatten();
        if set_thresholds {
            let newest = self.window.keyframes[k - 1].id;
            let mut rms: Vec<f64> = Vec::new();
            let mut e = energies.iter();
            for p in &self.window.points {
                for r in &p.residuals {
                    if let Some(Some(energy)) = e.next() {
                        if r.target == newest {
                            rms.push(energy.sqrt());
                        }
                    }
                }
            }
            let th = if rms.is_empty() {
                f64::INFINITY
            } else {
                rms.sort_by(|a, b| a.total_cmp(b));
                let q = rms[((rms.len() - 1) as f64 * self.settings.outlier_quantile) as usize];
                let mixed = 0.5 * self.settings.outlier_constant + 0.5 * self.settings.outlier_factor * q;
                mixed * mixed
            };
            self.window.keyframes[k - 1].energy_threshold = th;
        }
        let thresholds: Vec<f64> = self.window.keyframes.iter().map(|k| k.energy_threshold).collect();
        let mut e = energies.iter();
        for p in self.window.points.iter_mut() {
            let hi = lookup(p.host);
            for r in p.residuals.iter_mut() {
                let energy = e.next().copied().flatten();
                match (energy, hi, lookup(r.target)) {
                    (Some(energy), Some(hi), Some(ti)) => {
                        r.energy = energy;
                        // The larger of the two frames' thresholds; a frame without one yet
                        // does not constrain.
                        let known = |t: f64| if t.is_finite() { t } else { 0.0 };
                        let th = known(thresholds[hi]).max(known(thresholds[ti]));
                        r.state = if th > 0.0 && energy > th { ResidualState::Outlier } else { ResidualState::Inlier };
                    }
                    _ => r.state = ResidualState::OutOfBounds,
                }
            }
        }
    }

    /// Drop outlier residuals and points left without observations.
    fn remove_outlier_points(&mut self) {
        let mut dead = Vec::new();
        for (i, p) in self.window.points.iter_mut().enumerate() {
            p.residuals.retain(|r| r.state == ResidualState::Inlier || r.state == ResidualState::OutOfBounds);
            if !p.residuals.iter().any(|r| r.state == ResidualState::Inlier) {
                dead.push(i);
            }
        }
        remove_points(&mut self.window, &dead);
    }

    /// The newest keyframe becomes the tracking reference, with every active point projected
    /// into it. Returns false (and leaves the previous reference in place) when it cannot be
    /// built.
    fn set_tracking_reference(&mut self) -> bool {
        let Some(newest) = self.window.keyframes.last() else { return false };
        let mut samples = Vec::with_capacity(self.window.points.len());
        for p in &self.window.points {
            let Some(host) = self.window.keyframe(p.host) else { continue };
            let rel = newest.pose * host.pose.inverse();
            let geom = PairGeometry::new(&rel, &self.camera);
            if let Some((u, v, rho)) = geom.project(p.patch.u, p.patch.v, p.idepth) {
                if self.camera.contains(u, v, 1.0) && rho > 0.0 {
                    samples.push(DepthSample { u, v, idepth: rho, weight: 1.0 });
                }
            }
        }
        let built = TrackingReference::new(&newest.pyramid, &self.camera, &samples, newest.affine, newest.exposure, &self.cost);
        #[cfg(test)]
        let built = if std::mem::take(&mut self.fail_next_reference) { Err(Error::numerical("injected")) } else { built };
        let Ok(reference) = built else { return false };
        let newest = self.window.keyframes.last().expect("checked above");
        self.tracker = Some(FrameTracker::new(&self.settings, reference));
        let old_ref = self.keyframe_poses[self.reference];
        // Re-express the motion history relative to the new reference.
        let last_w = self.motion.last_to_ref * old_ref;
        self.motion.last_to_ref = last_w * newest.pose.inverse();
        self.reference = newest.id;
        self.last_affine = newest.affine;
        self.first_rmse = None;
        true
    }

    /// Points that left the newest keyframe's view, or whose host is about to go, are
    /// marginalized when well constrained (and enter the map) or dropped.
    fn marginalize_points(&mut self) {
        let newest = self.window.keyframes.last().map(|k| k.id).unwrap_or(0);
        let left_view = |p: &WindowPoint| {
            p.host != newest && p.residuals.iter().find(|r| r.target == newest).is_none_or(|r| r.state == ResidualState::OutOfBounds)
        };
        let marg: Vec<usize> = self
            .window
            .points
            .iter()
            .enumerate()
            .filter(|(_, p)| left_view(p) && p.idepth_hessian >= self.settings.map_min_idepth_hessian && p.inliers() > 0)
            .map(|(i, _)| i)
            .collect();
        let options = self.window_options();
        let gone = marginalize_points(&mut self.window, &marg, &options);
        if self.settings.keep_map {
            for p in &gone {
                if let Some(kf) = self.window.keyframe(p.host) {
                    self.map.add(p, &kf.pose, &self.camera, self.segment);
                }
            }
        }
        // The rest of those that left the view are not constrained enough for the map.
        let drop: Vec<usize> = self.window.points.iter().enumerate().filter(|(_, p)| left_view(p)).map(|(i, _)| i).collect();
        remove_points(&mut self.window, &drop);
        // Out-of-bounds residuals carry nothing: drop them.
        for p in &mut self.window.points {
            p.residuals.retain(|r| r.state != ResidualState::OutOfBounds);
        }
    }

    fn marginalize_keyframe(&mut self, id: usize) {
        let options = self.window_options();
        if let Some(kf) = self.window.keyframe(id) {
            self.keyframe_poses[id] = kf.pose;
        }
        let host_pose = self.keyframe_poses[id];
        let out = marginalize_keyframe(&mut self.window, id, &options, self.settings.map_min_idepth_hessian);
        if self.settings.keep_map {
            for p in &out.points {
                self.map.add(p, &host_pose, &self.camera, self.segment);
            }
        }
        self.candidates.retain(|c| c.host != id);
    }

    /// New candidates on a keyframe (DSO's `makeNewTraces`).
    fn make_candidates(&mut self, id: usize) {
        let Some(kf) = self.window.keyframe(id) else { return };
        let sel_settings = SelectionSettings {
            gradient_threshold_add: self.settings.selection_gradient_add as f32,
            coarse_level_downweight: self.settings.selection_level_downweight as f32,
            ..SelectionSettings::default()
        };
        let selector = PixelSelector::new(&kf.pyramid, 0, sel_settings, self.settings.seed.wrapping_add(id as u64));
        let wanted = self.settings.candidates_per_keyframe;
        let start = self.selection_block.unwrap_or_else(|| selector.initial_block_size(wanted));
        let (sel, block) = selector.select_near(wanted, start);
        self.selection_block = Some(block);
        let host = kf.pyramid.level(0);
        let mut n = 0;
        for p in sel {
            if let Some(c) = ImmaturePoint::new(id, host, p.x as f64, p.y as f64, p.kind, &self.cost) {
                self.candidates.push(c);
                n += 1;
            }
        }
        self.keyframe_stats[id].points_created += n;
    }

    /// DSO's `activatePointsMT`: candidates ready for activation and far enough from existing
    /// points (in the newest keyframe) have their depth optimized against the window and join it.
    fn activate_candidates(&mut self) {
        let s = &self.settings;
        let n_active = self.window.points.len();
        let wanted = s.active_points;
        // Adapt the spacing to hold about `wanted` active points.
        if (n_active as f64) < 0.66 * wanted as f64 {
            self.min_activation_distance -= 0.8;
        } else if (n_active as f64) < 0.8 * wanted as f64 {
            self.min_activation_distance -= 0.5;
        } else if (n_active as f64) < 0.9 * wanted as f64 {
            self.min_activation_distance -= 0.2;
        } else if (n_active as f64) > 1.5 * wanted as f64 {
            self.min_activation_distance += 0.8;
        } else if (n_active as f64) > 1.2 * wanted as f64 {
            self.min_activation_distance += 0.5;
        }
        self.min_activation_distance = self.min_activation_distance.clamp(0.0, 4.0);
        let Some(newest) = self.window.keyframes.last() else { return };
        let newest_pose = newest.pose;
        // Occupancy of active points in the newest keyframe, at half resolution.
        let (gw, gh) = (self.camera.width / 2 + 1, self.camera.height / 2 + 1);
        let mut occupied = vec![false; gw * gh];
        let to_cell = |u: f64, v: f64| -> Option<usize> {
            let (x, y) = (((u + 0.5) * 0.5 - 0.5).round(), ((v + 0.5) * 0.5 - 0.5).round());
            (x >= 0.0 && y >= 0.0 && (x as usize) < gw && (y as usize) < gh).then(|| y as usize * gw + x as usize)
        };
        for p in &self.window.points {
            let Some(host) = self.window.keyframe(p.host) else { continue };
            let geom = PairGeometry::new(&(newest_pose * host.pose.inverse()), &self.camera);
            if let Some((u, v, _)) = geom.project(p.patch.u, p.patch.v, p.idepth) {
                if let Some(c) = to_cell(u, v) {
                    occupied[c] = true;
                }
            }
        }
        let free_within = |occupied: &[bool], c: usize, r: usize| -> bool {
            let (cx, cy) = ((c % gw) as isize, (c / gw) as isize);
            let r = r as isize;
            for y in (cy - r).max(0)..=(cy + r).min(gh as isize - 1) {
                for x in (cx - r).max(0)..=(cx + r).min(gw as isize - 1) {
                    if occupied[y as usize * gw + x as usize] {
                        return false;
                    }
                }
            }
            true
        };
        let mut chosen = Vec::new();
        let budget = wanted.saturating_sub(n_active);
        for (i, c) in self.candidates.iter().enumerate() {
            if chosen.len() >= budget {
                break;
            }
            if !c.can_activate(s.activation_max_pixel_interval, s.activation_min_quality) {
                continue;
            }
            let Some(host) = self.window.keyframe(c.host) else { continue };
            let geom = PairGeometry::new(&(newest_pose * host.pose.inverse()), &self.camera);
            let Some((u, v, _)) = geom.project(c.u, c.v, c.idepth_estimate()) else { continue };
            let Some(cell) = to_cell(u, v) else { continue };
            let radius = (self.min_activation_distance * c.kind as f64).floor() as usize;
            if !occupied[cell] && free_within(&occupied, cell, radius) {
                occupied[cell] = true;
                chosen.push(i);
            }
        }
        if chosen.is_empty() {
            return;
        }
        let window = &self.window;
        let cost = self.cost;
        let (iters, min_h) = (s.activation_iterations, s.activation_min_idepth_hessian);
        // Every host's view of the other keyframes, once (not once per candidate).
        let targets_of: Vec<(usize, Vec<ActivationTarget>)> = window
            .keyframes
            .iter()
            .map(|host| {
                let targets = window
                    .keyframes
                    .iter()
                    .filter(|k| k.id != host.id)
                    .map(|k| {
                        let geometry = PairGeometry::new(&(k.pose * host.pose.inverse()), &self.camera);
                        let transfer = BrightnessTransfer::new(host.affine, host.exposure, k.affine, k.exposure);
                        ActivationTarget {
                            id: k.id,
                            image: k.pyramid.level(0),
                            projection: PairProjection::new(&geometry, &geometry, transfer, 2.0),
                            energy_threshold: if k.energy_threshold.is_finite() { k.energy_threshold } else { s.trace_outlier_energy * 8.0 },
                        }
                    })
                    .collect();
                (host.id, targets)
            })
            .collect();
        let results: Vec<Option<crate::points::ActivationResult>> = chosen
            .par_iter()
            .map(|&i| {
                let c = &self.candidates[i];
                let (_, targets) = targets_of.iter().find(|(id, _)| *id == c.host)?;
                optimize_candidate(c, targets, &cost, iters, min_h)
            })
            .collect();
        let mut remove = vec![false; self.candidates.len()];
        for (&i, r) in chosen.iter().zip(results) {
            // Activated or failed: either way the candidate is used up.
            remove[i] = true;
            if let Some(r) = r {
                let c = &self.candidates[i];
                let mut p = WindowPoint::new(c.host, c.patch.clone(), r.idepth);
                p.idepth_hessian = r.hessian;
                for t in r.inlier_targets {
                    p.residuals.push(PointResidual { target: t, state: ResidualState::Inlier, energy: 0.0 });
                }
                self.window.points.push(p);
            }
        }
        let mut k = 0;
        self.candidates.retain(|_| {
            k += 1;
            !remove[k - 1]
        });
    }

    /// Every frame so far, with its latest pose estimate (camera-to-world).
    pub fn trajectory(&self) -> Vec<TrajectoryEntry> {
        self.frames
            .iter()
            .map(|r| TrajectoryEntry {
                index: r.index,
                timestamp: r.timestamp,
                pose: self.frame_pose(r).map(|t| t.inverse()),
                status: r.status,
                is_keyframe: r.is_keyframe,
                segment: r.segment,
                from_initializer: r.from_initializer,
            })
            .collect()
    }

    /// Keyframes so far (those of abandoned initializations excluded), with their latest poses.
    pub fn keyframes(&self) -> Vec<KeyframeEntry> {
        self.keyframe_poses
            .iter()
            .enumerate()
            .filter_map(|(id, t)| {
                let rec = &self.frames[self.keyframe_frames[id]];
                rec.is_keyframe.then(|| KeyframeEntry { id, frame_index: rec.index, timestamp: rec.timestamp, pose: t.inverse() })
            })
            .collect()
    }

    /// The point cloud: marginalized points, and with `include_active` the window's points too.
    pub fn point_cloud(&self, include_active: bool) -> Vec<MapPoint> {
        let mut out: Vec<MapPoint> = self.map.iter().copied().collect();
        if include_active {
            for p in &self.window.points {
                if let Some(kf) = self.window.keyframe(p.host) {
                    if p.idepth > 0.0 {
                        out.push(MapPoint {
                            position: PointMap::world_position(p, &kf.pose, &self.camera),
                            intensity: p.patch.intensity[4] as f32,
                            keyframe: p.host,
                            segment: self.segment,
                        });
                    }
                }
            }
        }
        out
    }

    /// Candidates (immature points) currently traced.
    pub fn candidate_count(&self) -> usize {
        self.candidates.len()
    }

    /// Active points in the window.
    pub fn active_point_count(&self) -> usize {
        self.window.points.len()
    }

    /// Map points kept.
    pub fn map_point_count(&self) -> usize {
        self.map.len()
    }
}

/// DSO's keyframe criterion for a frame tracked against `reference`: the weighted mean-square
/// optical flow (translation-only and full) and the brightness change `|ln(e^{a_f − a_r} t_f /
/// t_r)|` (with the exposure times `t`) exceed 1, or the tracking RMSE doubled against the first
/// frame tracked on this reference.
fn keyframe_needed(s: &Settings, camera: &PinholeCamera, reference: &Keyframe, a: &crate::track::Alignment, exposure: f64, first_rmse: Option<f64>) -> bool {
    let size = (camera.width + camera.height) as f64;
    let scale = 1120.0 / size; // weights are given for 640×480
    let transfer = BrightnessTransfer::new(reference.affine, reference.exposure, a.affine, exposure);
    let delta = s.keyframe_density
        * (s.keyframe_translation_weight * scale * a.flow.translation
            + s.keyframe_flow_weight * scale * a.flow.full
            + s.keyframe_affine_weight * transfer.scale.ln().abs());
    let rmse_jump = first_rmse.is_some_and(|f| a.rmse[0] > s.keyframe_rmse_factor * f);
    delta > 1.0 || rmse_jump
}

fn init_rmse(phase: &Phase) -> f64 {
    match phase {
        Phase::Initializing(i) => i.last_rmse,
        _ => f64::NAN,
    }
}

#[cfg(test)]
mod tests;
