//! The per-frame state machine of the odometry (DSO paper, section 4 "Frame Management").
//!
//! The tracking side lives here: initialization, frame tracking against the latest keyframe,
//! keyframe decisions and loss handling. The mapping side ([`mapper`]: candidates, activation,
//! window optimization, marginalization, the map) runs inline or on its own thread
//! ([`mapping`]); the two share the [`store`] of frame records and keyframe poses. Several
//! odometries can run side by side.
//!
//! Every input frame gets a record: its status and, once it has one, its pose relative to a
//! reference keyframe — so when the window refines a keyframe, the frames attached to it move
//! with it, and [`Odometry::trajectory`] always reports the latest estimates.

mod closing;
mod mapper;
mod mapping;
mod store;

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::Instant;

use rayon::prelude::*;

use nalgebra::Vector3;

use crate::camera::PinholeCamera;
use crate::error::{Error, Result};
use crate::geometry::{Se3, So3};
use crate::image::{Image, LevelPool, Pyramid};
use crate::init::{InitFrame, InitStatus, Initializer, KeptFrame};
use crate::map::MapPoint;
use crate::motion::MotionHistory;
use crate::photometric::vignetting::RadialVignetting;
use crate::photometric::{gain, PhotometricCalibration};
use crate::prior::PriorScale;
use crate::refine::{FrameLink, GlobalRefinement, Reassociation, RefinementKeyframe, RefinementVignetting};
use crate::residual::{AffineBrightness, BrightnessTransfer, HostPatch, RobustCost, PATTERN8};
use crate::settings::Settings;
use crate::track::rotation::{RotationAlignment, RotationReference};
use crate::track::{DepthSample, FlowIndicators, FrameTracker, TrackingReference};
use crate::window::{Keyframe, WindowPoint};

use mapper::{KeyframeJob, Mapper, Outcome, ReferenceUpdate};
use mapping::{Job, Mapping};
use store::{FrameRecord, InitialPair, PoseLink, TrajectoryStore};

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
    /// Made a keyframe, or (concurrent mapping) queued for the mapping thread as one, which
    /// may still decline it; the store's record says what it became.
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

/// Cumulative wall time per stage, in seconds. Stages may overlap: with concurrent mapping the
/// mapper's stages run beside tracking, and after a keyframe's optimization its marginalization
/// (with the tracking reference) and its new candidates run side by side, each timed on its own.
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
    /// Describing keyframes, finding and verifying loops, and the pose graph.
    pub loop_closure: f64,
    pub frames: usize,
    pub keyframes: usize,
}

impl StageTimings {
    /// The sum of two sets of timings (the tracking and the mapping side's).
    fn plus(&self, o: &StageTimings) -> StageTimings {
        StageTimings {
            pyramid: self.pyramid + o.pyramid,
            initialization: self.initialization + o.initialization,
            tracking: self.tracking + o.tracking,
            tracing: self.tracing + o.tracing,
            activation: self.activation + o.activation,
            optimization: self.optimization + o.optimization,
            marginalization: self.marginalization + o.marginalization,
            keyframe_other: self.keyframe_other + o.keyframe_other,
            loop_closure: self.loop_closure + o.loop_closure,
            frames: self.frames + o.frames,
            keyframes: self.keyframes + o.keyframes,
        }
    }
}

enum Phase {
    /// Waiting for a textured first frame.
    Empty,
    Initializing(Box<Initializer>),
    Tracking,
}

/// Monocular direct sparse odometry.
pub struct Odometry {
    settings: Settings,
    camera: PinholeCamera,
    pool: Option<Arc<rayon::ThreadPool>>,
    /// Buffers of dropped frames' pyramids, for the next frames'.
    level_pool: LevelPool,
    store: Arc<RwLock<TrajectoryStore>>,
    mapping: Mapping,
    /// The raw prior `T_{t,t−1}` given with each frame (kept to give poses to frames that
    /// preceded a successful initialization).
    priors: Vec<Option<Se3>>,
    phase: Phase,
    tracker: Option<FrameTracker>,
    /// The keyframe `tracker` tracks against.
    reference: usize,
    motion: MotionHistory,
    last_affine: AffineBrightness,
    last_rmse: Option<f64>,
    first_rmse: Option<f64>,
    /// The gain dark frames are brightened by (`photometric::gain`).
    dark_gain: gain::DarkFrameGain,
    /// The keyframe score of the last frame tracked on the current reference (0 after a new
    /// reference: that of the keyframe itself).
    last_score: f64,
    prior_scale: PriorScale,
    /// Frames of the current segment's failed initializer attempts, oldest first, to be
    /// tracked once its map exists (see `Settings::premap_retrack_frames`); cleared when the map
    /// is made and when the segment ends.
    premap: VecDeque<KeptFrame>,
    segment: usize,
    /// The map is young (its first keyframes): keyframes are made before the next frame is
    /// tracked even with concurrent mapping, because the RMSE checks may still reject the map.
    map_young: bool,
    /// World-to-camera pose given to the first keyframe of the next map segment.
    segment_origin: Se3,
    last_pose_cw: Option<Se3>,
    /// The last frame tracked against the map.
    last_tracked: Option<usize>,
    /// Active points and keyframes in the window after the last keyframe.
    window_size: (usize, usize),
    /// The newest frame handed to the mapping thread as a keyframe whose outcome has not come
    /// back (of several queued at once the mapper makes only the newest).
    keyframe_in_flight: Option<usize>,
    last_timestamp: Option<f64>,
    initialized_at: Option<usize>,
    lost_events: usize,
    reinit_pending: bool,
    /// The tracking side's stage timings (the mapper keeps its own).
    timings: StageTimings,
    cost: RobustCost,
    photometric: Option<PhotometricCalibration>,
    /// The vignetting estimated online (`Settings::online_vignetting`), once accepted: the
    /// `photometric` calibration divides it out of every later frame.
    online_vignetting: Option<RadialVignetting>,
    /// The first frame whose image had `online_vignetting` divided out.
    online_vignetting_from: usize,
    /// Rotation-only poses of the frames before the segment's map has matured (`None` from
    /// then on, or when a frame broke the chain; see `pose_by_rotation`).
    rotation_chain: Option<RotationChain>,
}

/// What a rotation-only alignment of the initializer's current frame to its first one says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RotationVerdict {
    /// A rotation alone explains the frame about as well as the initializer's depths and pose
    /// do (RMSE within `rotation_only_refuse_ratio` of the initializer's): the "parallax" it
    /// found is noise fitted by depths, as for a camera turning on the spot.
    Explains,
    /// Less than half of the first frame is still in view after the rotation.
    FirstLeftView,
}

/// The last frame posed by rotation-only alignment, for the next one.
struct RotationChain {
    reference: RotationReference,
    /// World-to-camera pose of that frame.
    pose_cw: Se3,
    /// Its rotation relative to the frame before (the next frame's start).
    velocity: So3,
}

/// The worker pool of sequential odometries with `threads = 0`: one thread per core, started on
/// first use and shared by all of them (`None` if it could not be started: they then run on the
/// caller's thread beside rayon's global pool).
fn shared_pool() -> Option<Arc<rayon::ThreadPool>> {
    static POOL: std::sync::OnceLock<Option<Arc<rayon::ThreadPool>>> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|i| format!("ddso-worker-{i}")).build().ok().map(Arc::new)
    })
    .clone()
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
        // Sequential mapping runs every stage inside the pool, and some loops go parallel only
        // on a pool's worker (pyramid rows; see `ImageLevel::from_intensities_in`), so with
        // `threads = 0` it runs on a pool of one thread per core that all such odometries share
        // (many trackers in one process do not multiply the threads). With concurrent mapping,
        // 0 leaves both threads on rayon's global pool.
        let pool = match settings.threads {
            0 if settings.concurrent_mapping => None,
            0 => shared_pool(),
            n => Some(Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .map_err(|e| Error::state(format!("could not start {n} worker threads: {e}")))?,
            )),
        };
        Self::with_pool(camera, settings, pool)
    }

    /// A fresh odometry from validated settings, on the given worker pool.
    fn with_pool(camera: PinholeCamera, settings: Settings, pool: Option<Arc<rayon::ThreadPool>>) -> Result<Self> {
        let store = Arc::new(RwLock::new(TrajectoryStore::default()));
        let mut mapper = Mapper::new(&settings, camera, store.clone());
        let mapping = if settings.concurrent_mapping {
            mapper.close_loops_on_a_thread();
            Mapping::concurrent(mapper, pool.clone()).map_err(|e| Error::state(format!("could not start the mapping thread: {e}")))?
        } else {
            Mapping::sequential(mapper)
        };
        let dark_gain = gain::DarkFrameGain::new(settings.dark_frame_threshold, settings.dark_frame_target, settings.dark_frame_max_gain, settings.dark_frame_max_noise);
        Ok(Odometry {
            cost: RobustCost { huber: settings.huber_threshold, gradient_c: settings.gradient_weight_c },
            settings,
            camera,
            pool,
            level_pool: LevelPool::new(),
            store,
            mapping,
            priors: Vec::new(),
            phase: Phase::Empty,
            tracker: None,
            reference: 0,
            motion: MotionHistory { last_to_ref: Se3::identity(), last_motion: Se3::identity() },
            last_affine: AffineBrightness::default(),
            last_rmse: None,
            first_rmse: None,
            dark_gain,
            last_score: 0.0,
            prior_scale: PriorScale::default(),
            premap: VecDeque::new(),
            segment: 0,
            map_young: true,
            segment_origin: Se3::identity(),
            last_pose_cw: None,
            last_tracked: None,
            window_size: (0, 0),
            keyframe_in_flight: None,
            last_timestamp: None,
            initialized_at: None,
            lost_events: 0,
            reinit_pending: false,
            timings: StageTimings::default(),
            photometric: None,
            online_vignetting: None,
            online_vignetting_from: 0,
            rotation_chain: None,
        })
    }

    fn store(&self) -> RwLockReadGuard<'_, TrajectoryStore> {
        self.store.read().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn store_mut(&self) -> RwLockWriteGuard<'_, TrajectoryStore> {
        self.store.write().unwrap_or_else(|poisoned| poisoned.into_inner())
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

    /// Whether the window work runs on a mapping thread of its own.
    pub fn is_concurrent(&self) -> bool {
        self.mapping.is_concurrent()
    }

    /// Index of the first frame whose status became tracking (None if never).
    pub fn initialized_at(&self) -> Option<usize> {
        self.initialized_at
    }

    pub fn lost_events(&self) -> usize {
        self.lost_events
    }

    /// Cumulative time per stage, both sides together (in concurrent mapping, the mapping
    /// thread's stages overlap with tracking).
    pub fn timings(&self) -> StageTimings {
        let mapper = self.mapping.read(|m| m.timings());
        self.timings.plus(&mapper)
    }

    /// Seconds the mapping thread has worked (0 in sequential mapping).
    pub fn mapping_seconds(&self) -> f64 {
        self.mapping.busy_seconds()
    }

    /// Seconds the tracking side has waited for the mapping thread (0 in sequential mapping):
    /// for a young map's keyframes, for a keyframe request above `Settings::mapping_wait_score`
    /// and in `flush`.
    pub fn mapping_wait_seconds(&self) -> f64 {
        self.mapping.waited_seconds()
    }

    pub fn frame_count(&self) -> usize {
        self.store().frames.len()
    }

    pub fn keyframe_count(&self) -> usize {
        self.store().keyframe_poses.len()
    }

    /// Forget everything: the next frame starts a new initialization (segment numbering and
    /// statistics restart too). The worker pool and the photometric calibration are kept.
    pub fn reset(&mut self) -> Result<()> {
        // The caller's calibration stays; one estimated online goes with the run.
        let photometric = if self.online_vignetting.is_some() { None } else { self.photometric.take() };
        *self = Self::with_pool(self.camera, self.settings.clone(), self.pool.clone())?;
        self.photometric = photometric;
        Ok(())
    }

    /// Wait until the mapping thread has finished every queued frame, so that
    /// [`Self::trajectory`] and the map include them (no effect in sequential mapping).
    pub fn flush(&mut self) {
        self.drain_mapping();
        self.mapping.read(|m| m.wait_for_loops());
    }

    /// Wait until the mapper has done every queued job and take its outcomes: no keyframe is in
    /// flight after it (a queued candidate the mapper declined has no outcome of its own).
    fn drain_mapping(&mut self) {
        let outcomes = self.mapping.drain();
        self.keyframe_in_flight = None;
        self.apply_outcomes(outcomes);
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
                    self.frame_count()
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
        // Sequential mapping runs everything inside the worker pool. With concurrent mapping the
        // pool is the mapping thread's, and tracking stays on the caller's thread (a pool worker
        // waiting for the mapper could otherwise take the worker the mapper needs).
        let pool = self.pool.clone().filter(|_| !self.mapping.is_concurrent());
        match &pool {
            Some(p) => p.install(|| self.track_frame(image, timestamp, exposure, prior)),
            None => self.track_frame(image, timestamp, exposure, prior),
        }
    }

    fn track_frame(&mut self, image: &Image, timestamp: f64, exposure: f64, prior: Option<Se3>) -> Result<FrameResult> {
        let t0 = Instant::now();
        let calibrated = match &self.photometric {
            Some(p) => Some(p.apply(image)?),
            None => None,
        };
        let image = calibrated.as_ref().unwrap_or(image);
        // A dark frame is brightened, and its exposure raised by the same gain (see
        // `photometric::gain`).
        let gain = self.dark_gain.update(image);
        let brightened = (gain > 1.0).then(|| gain::brightened(image, gain));
        let pyramid = Pyramid::new_in(brightened.as_ref().unwrap_or(image), self.settings.pyramid_levels, &self.level_pool);
        let exposure = exposure * gain;
        let clipping = self.photometric.as_ref().map_or(self.settings.clipping_intensity, |p| p.calibrated_clipping(self.settings.clipping_intensity)) * gain;
        let pyramid = Arc::new(pyramid.with_clipping(clipping));
        // Nothing below fails: the frame is now recorded.
        self.timings.pyramid += t0.elapsed().as_secs_f64();
        self.timings.frames += 1;
        self.last_timestamp = Some(timestamp);
        self.priors.push(prior);
        let index = {
            let mut store = self.store_mut();
            let index = store.frames.len();
            store.frames.push(FrameRecord {
                index,
                timestamp,
                status: FrameStatus::Initializing,
                is_keyframe: false,
                segment: self.segment,
                link: PoseLink::None,
                from_initializer: false,
                rotation_pose: None,
            });
            index
        };
        // Keyframes the mapping thread finished meanwhile: track against the newest map.
        let outcomes = self.mapping.poll();
        self.apply_outcomes(outcomes);
        let rotation_due = !matches!(self.phase, Phase::Tracking) || self.map_young;
        if !rotation_due {
            self.rotation_chain = None;
        }
        let was_empty = matches!(self.phase, Phase::Empty);
        let pose_by_rotation = |this: &mut Self| {
            if rotation_due {
                let t0 = Instant::now();
                this.pose_by_rotation(index, &pyramid, prior.as_ref(), was_empty);
                this.timings.initialization += t0.elapsed().as_secs_f64();
            }
        };
        Ok(match std::mem::replace(&mut self.phase, Phase::Empty) {
            Phase::Empty => {
                pose_by_rotation(self);
                self.start_initializer(index, timestamp, pyramid.clone(), exposure);
                self.result(index, f64::NAN, 0, 0, false)
            }
            Phase::Initializing(init) => self.initialize_frame(init, index, timestamp, pyramid.clone(), exposure, prior, rotation_due),
            Phase::Tracking => {
                pose_by_rotation(self);
                self.phase = Phase::Tracking;
                self.track_against_map(index, timestamp, pyramid.clone(), exposure, prior)
            }
        })
    }

    /// `queued_keyframe`: the frame was handed to the mapping thread as a keyframe and is not one
    /// in the store yet.
    fn result(&self, index: usize, rmse: f64, hypothesis: usize, tried: usize, queued_keyframe: bool) -> FrameResult {
        let store = self.store();
        let rec = &store.frames[index];
        FrameResult {
            index,
            status: rec.status,
            is_keyframe: rec.is_keyframe || queued_keyframe,
            pose: store.reported_pose(rec),
            rmse,
            hypothesis,
            tried,
            active_points: self.window_size.0,
            keyframes_in_window: self.window_size.1,
        }
    }

    /// Give a frame that arrives before its segment has a map a rotation-only pose: the first
    /// frame of a segment sits at its origin, each next one is aligned to the one before by
    /// rotation alone (from the prior's rotation when there is one, else from the last
    /// rotation) and posed when that model explains it (RMSE at most
    /// `rotation_only_max_rmse`): the camera turned with too little translation to matter. A
    /// frame it does not explain ends the chain until the next segment. The chain runs on
    /// while the map is young, so that frames keep a pose when a young map is dropped.
    /// `was_empty`: the frame arrived with no initializer running.
    fn pose_by_rotation(&mut self, index: usize, pyramid: &Pyramid, prior: Option<&Se3>, was_empty: bool) {
        if self.settings.rotation_only_max_rmse <= 0.0 {
            return;
        }
        let posed = match self.rotation_chain.take() {
            None if was_empty && self.store().frames.iter().rev().nth(1).is_none_or(|r| r.segment != self.segment) => {
                Some((self.segment_origin, So3::identity()))
            }
            None => None,
            Some(chain) => {
                let start = prior.map_or(chain.velocity, |p| p.rotation);
                let max_rmse = self.settings.rotation_only_max_rmse;
                let align = |r: So3| chain.reference.align(pyramid, r, AffineBrightness::default(), &self.cost).filter(|a| a.in_view >= 0.5);
                let better = |a: &RotationAlignment, b: &Option<RotationAlignment>| b.is_none_or(|b| a.rmse < b.rmse);
                let mut best = align(start);
                let mut base = start;
                if prior.is_some() && best.is_none_or(|a| a.rmse > max_rmse) {
                    // The prior's rotation can be wrong where the last rotation rate is right
                    // (a learned prior on an unusual motion): try that too.
                    if let Some(a) = align(chain.velocity).filter(|a| better(a, &best)) {
                        best = Some(a);
                        base = chain.velocity;
                    }
                }
                if best.is_none_or(|a| a.rmse > max_rmse) {
                    // A start far from the truth (no rotation rate known yet, a sudden turn):
                    // DSO's way out, starts turned by a few degrees about each axis.
                    // Aligned side by side, kept in axis order (the first of equals).
                    let delta = 3f64.to_radians();
                    let turned: Vec<Option<RotationAlignment>> = (0..6)
                        .into_par_iter()
                        .map(|axis| {
                            let mut w = Vector3::zeros();
                            w[axis % 3] = if axis < 3 { delta } else { -delta };
                            align(So3::exp(&w) * base)
                        })
                        .collect();
                    for a in turned.into_iter().flatten() {
                        if better(&a, &best) {
                            best = Some(a);
                        }
                    }
                }
                best.and_then(|a| {
                    if crate::diagnostics::enabled() {
                        eprintln!("rotation-only frame {index}: {:.2}° rmse {:.2} in view {:.2}", a.rotation.angle().to_degrees(), a.rmse, a.in_view);
                    }
                    (a.rmse <= max_rmse).then(|| (Se3::new(a.rotation, Vector3::zeros()) * chain.pose_cw, a.rotation))
                })
            }
        };
        let Some((pose_cw, velocity)) = posed else { return };
        let reference = RotationReference::new(pyramid, &self.camera, &self.cost);
        if reference.len() < 100 {
            return; // too little texture to go on from
        }
        self.rotation_chain = Some(RotationChain { reference, pose_cw, velocity });
        let mut store = self.store_mut();
        let rec = &mut store.frames[index];
        rec.rotation_pose = Some(pose_cw);
        if rec.link == PoseLink::None {
            rec.link = PoseLink::World { t_cw: pose_cw };
        }
    }

    /// What a rotation alone says of the initializer's result, when the rotation chain posed
    /// both the initializer's first frame and the current one (see [`RotationVerdict`]).
    fn rotation_verdict(&self, init: &Initializer, index: usize, pyramid: &Pyramid) -> Option<RotationVerdict> {
        if self.settings.rotation_only_refuse_ratio <= 0.0 {
            return None;
        }
        let (first, current) = {
            let store = self.store();
            (store.frames[init.first.index].rotation_pose, store.frames[index].rotation_pose)
        };
        // A segment has one chain: both poses known means it explained every frame between.
        let (first, current) = (first?, current?);
        let start = (current * first.inverse()).rotation;
        let reference = RotationReference::new(&init.first.pyramid, &self.camera, &self.cost);
        let Some(a) = reference.align(pyramid, start, AffineBrightness::default(), &self.cost) else {
            return Some(RotationVerdict::FirstLeftView);
        };
        if crate::diagnostics::enabled() {
            eprintln!("  initialization vs rotation alone: rmse {:.2} vs {:.2} ({:.2}°, in view {:.2})", init.last_rmse, a.rmse, a.rotation.angle().to_degrees(), a.in_view);
        }
        if a.in_view < 0.5 {
            Some(RotationVerdict::FirstLeftView)
        } else if a.rmse <= self.settings.rotation_only_refuse_ratio * init.last_rmse {
            Some(RotationVerdict::Explains)
        } else {
            None
        }
    }

    /// An initializer attempt ended without a map: the frames it kept (before `before`, where
    /// the next attempt starts) are kept for tracking once a map exists, at most
    /// `premap_retrack_frames` of the newest.
    fn keep_premap_frames(&mut self, init: &Initializer, before: usize) {
        let cap = self.settings.premap_retrack_frames;
        if cap == 0 {
            return;
        }
        let first = &init.first;
        let is_new = |premap: &VecDeque<KeptFrame>, j: usize| j < before && premap.back().is_none_or(|f| f.index < j);
        if is_new(&self.premap, first.index) {
            self.premap.push_back(KeptFrame::new(first.index, &first.pyramid, first.exposure));
        }
        for k in init.kept_frames() {
            if is_new(&self.premap, k.index) {
                self.premap.push_back(k.clone());
            }
        }
        while self.premap.len() > cap {
            self.premap.pop_front();
        }
    }

    /// Once a map exists: the kept frames before its first keyframe are tracked against it, from
    /// the newest back (each from the newest one tracked, with the motion between the two last
    /// tracked, the step its old pose had, and no motion), while alignments stay as good as the
    /// initializer's frames' (`reference_rmse` times `retrack_threshold`) and are not lost; a
    /// frame or two that fail (a flash, blur) are passed over. The frames then sit in the map
    /// rather than on a rotation-only or prior chain (whose translation is zero or a guess).
    /// Older frames keep their old poses, moved rigidly with the oldest frame tracked, so that
    /// the chain stays continuous. `second` is the re-tracked pose of the frame after the first
    /// keyframe, when there is one.
    fn retrack_premap(&mut self, tracker: &FrameTracker, kf0: usize, first: usize, second: Option<Se3>, reference_rmse: f64) {
        const MAX_PASSED_OVER: usize = 2;
        // All before `first`: each attempt keeps only frames before the one that follows it.
        let frames = std::mem::take(&mut self.premap);
        let limit = reference_rmse * self.settings.retrack_threshold;
        let old_pose = |store: &TrajectoryStore, j: usize| match store.frames[j].link {
            PoseLink::Keyframe { kf, t_frame_kf } if kf == kf0 => Some(t_frame_kf),
            _ => None,
        };
        // (index, old pose, new pose) of the oldest frame tracked so far; the first keyframe.
        let mut newer = (first, Se3::identity(), Se3::identity());
        // Motion per frame going back (T_j · T_{j+1}^-1), from the two oldest frames tracked.
        let mut step = second.map(|t| t.inverse());
        let mut affine = AffineBrightness::default();
        for f in frames.iter().rev() {
            let gap = newer.0 - f.index;
            if gap > MAX_PASSED_OVER + 1 {
                break;
            }
            let old = old_pose(&self.store(), f.index);
            let mut starts = vec![newer.2];
            if let Some(m) = step {
                starts.push((0..gap).fold(newer.2, |t, _| m * t));
            }
            if let Some(o) = old {
                starts.push(o * newer.1.inverse() * newer.2);
            }
            let pyramid = f.pyramid(self.settings.pyramid_levels, Some(&self.level_pool));
            let tracked = tracker.track_at_least(&pyramid, &starts, starts.len(), 1.0, affine, f.exposure, Some(reference_rmse)).ok();
            let good = tracked.as_ref().is_some_and(|r| !r.lost && r.alignment.rmse[0] <= limit);
            if crate::diagnostics::enabled() {
                if let Some(r) = &tracked {
                    let verdict = if good { "tracked on it" } else { "not tracked" };
                    eprintln!("  frame {} before the map {verdict}: rmse {:.2} (limit {limit:.2}), lost {}", f.index, r.alignment.rmse[0], r.lost);
                }
            }
            let Some(r) = tracked.filter(|_| good) else { continue };
            let pose = r.alignment.pose;
            {
                let mut store = self.store_mut();
                // Frames passed over between this one and the newer: their old poses, moved with
                // the newer frame as the older ones are with the oldest below.
                for j in f.index + 1..newer.0 {
                    if let Some(o) = old_pose(&store, j) {
                        store.frames[j].link = PoseLink::Keyframe { kf: kf0, t_frame_kf: o * newer.1.inverse() * newer.2 };
                    }
                }
                store.frames[f.index].link = PoseLink::Keyframe { kf: kf0, t_frame_kf: pose };
            }
            if gap == 1 {
                step = Some(pose * newer.2.inverse());
            }
            affine = r.alignment.affine;
            newer = (f.index, old.unwrap_or(pose), pose);
        }
        let (oldest, old, new) = newer;
        if oldest == first {
            return;
        }
        let shift = old.inverse() * new;
        let segment = self.segment;
        let mut store = self.store_mut();
        for rec in store.frames.iter_mut().filter(|r| r.segment == segment && r.index < oldest) {
            if let PoseLink::Keyframe { kf, t_frame_kf } = rec.link {
                if kf == kf0 {
                    rec.link = PoseLink::Keyframe { kf, t_frame_kf: t_frame_kf * shift };
                }
            }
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

    /// `rotation`: the frame also gets a rotation-only pose (`pose_by_rotation`), aligned beside
    /// the initializer's (neither reads what the other writes; the initializer's levels are
    /// partly sequential, so the two share the cores).
    #[allow(clippy::too_many_arguments)]
    fn initialize_frame(&mut self, mut init: Box<Initializer>, index: usize, timestamp: f64, pyramid: Arc<Pyramid>, exposure: f64, prior: Option<Se3>, rotation: bool) -> FrameResult {
        let t0 = Instant::now();
        let previous = init.pose;
        let status = if rotation {
            let this = &mut *self;
            rayon::join(|| init.track(index, timestamp, &pyramid, exposure, prior), || this.pose_by_rotation(index, &pyramid, prior.as_ref(), false)).0
        } else {
            init.track(index, timestamp, &pyramid, exposure, prior)
        };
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
                self.result(index, init_rmse(&self.phase), 0, 0, false)
            }
            InitStatus::Failed => {
                // Start over from this frame.
                self.prior_scale.clear();
                self.keep_premap_frames(&init, index);
                self.start_initializer(index, timestamp, pyramid, exposure);
                self.result(index, f64::NAN, 0, 0, false)
            }
            InitStatus::Done => match self.rotation_verdict(&init, index, &pyramid) {
                Some(RotationVerdict::Explains) => {
                    // No parallax that depths explain better than a rotation: a map now would
                    // be a guess. Keep initializing (the frames keep their rotation-only poses).
                    self.phase = Phase::Initializing(init);
                    self.result(index, init_rmse(&self.phase), 0, 0, false)
                }
                Some(RotationVerdict::FirstLeftView) => {
                    // The camera turned the initializer's first frame mostly out of view: its
                    // "parallax" was found on the little that is left and on turning alone
                    // (a learned prior's translation then easily leads it to a wrong map).
                    // Start over from this frame, which the next ones overlap.
                    self.prior_scale.clear();
                    self.keep_premap_frames(&init, index);
                    self.start_initializer(index, timestamp, pyramid, exposure);
                    self.result(index, f64::NAN, 0, 0, false)
                }
                None => {
                    self.initialize_map(&init, index, timestamp, pyramid, exposure);
                    self.result(index, init.last_rmse, 0, 0, false)
                }
            },
        }
    }

    /// The initializer is done: its first frame becomes the first keyframe with the
    /// initializer's depths, and the current frame the second.
    fn initialize_map(&mut self, init: &Initializer, index: usize, timestamp: f64, pyramid: Arc<Pyramid>, exposure: f64) {
        let res = init.result();
        let origin = self.segment_origin;
        let first = &init.first;
        let kf0 = self.mapping.with(|m| m.new_keyframe_id(first.index, origin));
        let mut keyframe = Keyframe::new(kf0, first.index, first.timestamp, first.pyramid.clone(), first.exposure, origin, AffineBrightness::default());
        keyframe.anchored = true;
        {
            // The first frame's record becomes the keyframe; frames consumed by the initializer
            // get its estimates. Earlier frames of the segment posed by rotation alone are
            // re-expressed relative to the first keyframe (which sits at the origin, where the
            // rotation chain may have put the frame elsewhere).
            let mut store = self.store_mut();
            let first_cw = store.frames[first.index].rotation_pose;
            let segment = self.segment;
            for rec in store.frames.iter_mut().filter(|r| r.segment == segment && r.index < first.index) {
                if let PoseLink::World { t_cw } = rec.link {
                    // A segment has one rotation chain, from its first frame on. When it broke
                    // before the first keyframe, its poses have no known relation to the map.
                    rec.link = match first_cw {
                        Some(first_cw) => PoseLink::Keyframe { kf: kf0, t_frame_kf: t_cw * first_cw.inverse() },
                        None => PoseLink::None,
                    };
                }
            }
            let rec = &mut store.frames[first.index];
            rec.is_keyframe = true;
            rec.link = PoseLink::Keyframe { kf: kf0, t_frame_kf: Se3::identity() };
            rec.from_initializer = true;
            for (i, t, _) in &res.frame_poses {
                if *i != index {
                    let rec = &mut store.frames[*i];
                    rec.link = PoseLink::Keyframe { kf: kf0, t_frame_kf: *t };
                    rec.from_initializer = true;
                }
            }
        }
        // Frames of this segment before the successful attempt (earlier attempts that failed)
        // get poses from the prior chain, walking back from the first keyframe.
        self.prior_scale.rescale(1.0 / res.scale);
        {
            let mut store = self.store.write().unwrap_or_else(|poisoned| poisoned.into_inner());
            let mut t_next_first = Se3::identity(); // T_{j+1, first}
            for j in (0..first.index).rev() {
                if store.frames[j].segment != self.segment {
                    break;
                }
                let Some(p) = self.priors[j + 1] else { break };
                if self.prior_scale.ratio().is_none() {
                    break;
                }
                t_next_first = self.prior_scale.apply(&p).inverse() * t_next_first;
                let rec = &mut store.frames[j];
                if rec.link == PoseLink::None {
                    rec.link = PoseLink::Keyframe { kf: kf0, t_frame_kf: t_next_first };
                    rec.from_initializer = true;
                }
            }
        }
        // Frames the initializer consumed are tracked again against the new map (the first
        // keyframe and its depths), from the initializer's estimates: their poses then agree
        // with the map rather than with the initializer's regularized early guesses.
        let mut last_pose = res.pose;
        {
            let samples: Vec<DepthSample> = res.points.iter().map(|&(u, v, rho, _)| DepthSample { u, v, idepth: rho, weight: 1.0 }).collect();
            if let Ok(reference) = TrackingReference::new(&first.pyramid, &self.camera, &samples, AffineBrightness::default(), first.exposure, &self.cost) {
                let tracker = FrameTracker::new(&self.settings, reference).with_parallel(!self.mapping.is_concurrent());
                let estimates: std::collections::HashMap<usize, (Se3, AffineBrightness)> =
                    res.frame_poses.iter().map(|(i, t, a)| (*i, (*t, *a))).collect();
                // The frame after the first keyframe, as tracked again: where frames before the
                // map are tracked from.
                let mut after_first: Option<(Se3, f64)> = None;
                for kept in init.kept_frames() {
                    let (j, exposure) = (&kept.index, &kept.exposure);
                    if *j == first.index {
                        continue;
                    }
                    let Some((start, affine)) = estimates.get(j) else { continue };
                    // The current frame's pyramid is at hand; the others are built again.
                    let rebuilt;
                    let pyramid: &Pyramid = if *j == index {
                        &pyramid
                    } else {
                        rebuilt = kept.pyramid(self.settings.pyramid_levels, Some(&self.level_pool));
                        &rebuilt
                    };
                    // A second start, constant velocity between the first frame and the current
                    // one: an intermediate estimate (e.g. from a poor prior's chain) can be far
                    // off while the endpoints agree with the map.
                    let fraction = (*j - first.index) as f64 / (index - first.index).max(1) as f64;
                    let interpolated = Se3::exp(&(res.pose.log() * fraction));
                    let starts = if *j == index { vec![*start] } else { vec![*start, interpolated] };
                    let tracked = tracker.track_at_least(pyramid, &starts, starts.len(), 1.0, *affine, *exposure, None).ok().filter(|r| !r.lost);
                    let link = |t| PoseLink::Keyframe { kf: kf0, t_frame_kf: t };
                    if let (Some(r), true) = (&tracked, *j == first.index + 1) {
                        after_first = Some((r.alignment.pose, r.alignment.rmse[0]));
                    }
                    match tracked {
                        Some(r) if *j == index => last_pose = r.alignment.pose, // the second keyframe's start
                        Some(r) => self.store_mut().frames[*j].link = link(r.alignment.pose),
                        None if *j != index => self.store_mut().frames[*j].link = link(interpolated),
                        None => {}
                    }
                }
                let reference_rmse = after_first.map_or(init.last_rmse, |(_, rmse)| rmse);
                self.retrack_premap(&tracker, kf0, first.index, after_first.map(|(pose, _)| pose), reference_rmse);
            }
        }
        self.premap.clear();
        // Points: the initializer's depths, held by a prior during the first optimizations.
        let host = first.pyramid.level(0);
        let wanted = self.settings.active_points;
        let step = (res.points.len() as f64 / wanted as f64).max(1.0);
        let mut points = Vec::new();
        let mut k = 0.0;
        while (k as usize) < res.points.len() {
            let (u, v, rho, _) = res.points[k as usize];
            k += step;
            let Some(patch) = HostPatch::new(host, u, v, &PATTERN8, &self.cost) else { continue };
            let mut p = WindowPoint::new(kf0, patch, rho);
            p.idepth_prior = Some((rho, self.settings.init_depth_prior));
            points.push(p);
        }
        self.mapping.with(|m| m.start_map(keyframe, points));
        // The current frame: second keyframe, at the re-tracked pose relative to the first.
        let status = if self.reinit_pending { FrameStatus::Reinitialized } else { FrameStatus::Tracking };
        self.reinit_pending = false;
        if self.initialized_at.is_none() {
            self.initialized_at = Some(index);
        }
        {
            let mut store = self.store_mut();
            let rec = &mut store.frames[index];
            rec.status = status;
            rec.link = PoseLink::Keyframe { kf: kf0, t_frame_kf: last_pose };
            store.initial_pairs.push(InitialPair { first_keyframe: kf0, first_frame: first.index, second_frame: index, second_from_first: last_pose });
        }
        self.reference = kf0;
        self.motion = MotionHistory {
            last_to_ref: last_pose,
            last_motion: res.frame_poses.len().checked_sub(2).map_or(last_pose, |j| last_pose * res.frame_poses[j].1.inverse()),
        };
        self.phase = Phase::Tracking;
        self.map_young = true;
        self.last_tracked = Some(index);
        self.last_pose_cw = Some(last_pose * origin);
        let job = KeyframeJob { index, timestamp, pyramid, exposure, affine: res.affine, tracked_against: None };
        let outcomes = self.mapping.submit(Job::Keyframe(job), true);
        self.apply_outcomes(outcomes);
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
            return self.result(index, f64::NAN, 0, 0, false);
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
            return self.result(index, a.rmse[0], result.hypothesis, result.tried, false);
        }
        let t_frame_ref = a.pose;
        let (previous_motion, previous_reference, previous_rmse) = (self.motion, self.reference, self.last_rmse);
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
        let pose_cw = {
            let mut store = self.store.write().unwrap_or_else(|poisoned| poisoned.into_inner());
            let rec = &mut store.frames[index];
            rec.status = FrameStatus::Tracking;
            rec.link = PoseLink::Keyframe { kf: self.reference, t_frame_kf: t_frame_ref };
            t_frame_ref * store.keyframe_poses[self.reference]
        };
        self.last_pose_cw = Some(pose_cw);
        self.last_tracked = Some(index);
        let score = self.keyframe_score_of(&result, exposure);
        // The score the next frame reaches on this reference if the motion stays the same.
        let next_score = 2.0 * score - self.last_score;
        self.last_score = score;
        let mut wants_keyframe = score > 1.0;
        let mut affine = a.affine;
        let (mut rmse, hypothesis, tried) = (a.rmse[0], result.hypothesis, result.tried);
        // The keyframe the frame's pose was tracked against (the mapper aligns a keyframe
        // request again when that is no longer the newest: `Mapper::requeued_keyframe`).
        let mut tracked_against = self.reference;
        if wants_keyframe && self.keyframe_in_flight.is_some() && score.max(next_score) > self.settings.mapping_wait_score {
            // The mapper is still on a keyframe and the next frame would move too far from the
            // one this frame was tracked against to be tracked there too: wait for the mapper's,
            // then ask again relative to it (below the score the request is queued, and the
            // mapper asks again itself: `Mapper::requeued_keyframe`).
            self.drain_mapping();
            if self.tracker.is_none() {
                return self.result(index, a.rmse[0], result.hypothesis, result.tried, false); // the map ended
            }
            // The frame becomes a keyframe from the pose it has when the mapper takes it: one
            // tracked against the older keyframe, across twice the motion, starts the window
            // further from the truth than sequential mapping does (on fast drives, where every
            // frame is a keyframe, that made maps drift). So track it again on the new one.
            match self.retrack_on_new_reference(index, &pyramid, previous_motion, previous_reference, previous_rmse, motion, affine, exposure) {
                Some(again) => {
                    tracked_against = self.reference;
                    affine = again.alignment.affine;
                    rmse = again.alignment.rmse[0];
                    // The score against the reference the next frames are tracked on.
                    self.last_score = self.keyframe_score_of(&again, exposure);
                    wants_keyframe = self.last_score > 1.0;
                }
                None => wants_keyframe = self.still_needs_keyframe(index, a.affine, exposure),
            }
        }
        let job = if wants_keyframe {
            Job::Keyframe(KeyframeJob { index, timestamp, pyramid, exposure, affine, tracked_against: Some(tracked_against) })
        } else {
            Job::Trace { index, pyramid, affine, exposure }
        };
        // A young map's keyframes are finished before the next frame; otherwise the mapping
        // thread takes the frame when it is free.
        let wait = self.map_young || !self.mapping.is_concurrent();
        if wants_keyframe && !wait {
            self.keyframe_in_flight = Some(index);
        }
        let outcomes = self.mapping.submit(job, wait);
        self.apply_outcomes(outcomes);
        self.result(index, rmse, hypothesis, tried, wants_keyframe && !wait)
    }

    /// Track frame `index` again after the reference changed under it (the mapper finished a
    /// keyframe while the frame was tracked against the one before), starting from the pose
    /// the first tracking gave it: `previous_*` describe the frame before it as it was tracked
    /// then, `motion` this frame's motion from it. On success the frame's pose, the motion
    /// history and the brightness follow the new tracking; `None` (the reference did not
    /// change, or the new tracking lost the frame, which the first did not) keeps the first.
    /// Marking the request as tracked on the older keyframe and leaving the realignment to
    /// `Mapper::requeued_keyframe` did not do it: drive 305 stayed at 7.5 m APE that way (the
    /// mapper's alignment leaves the tracking side's motion history and brightness as they were).
    #[allow(clippy::too_many_arguments)]
    fn retrack_on_new_reference(
        &mut self,
        index: usize,
        pyramid: &Pyramid,
        previous_motion: MotionHistory,
        previous_reference: usize,
        previous_rmse: Option<f64>,
        motion: Se3,
        affine: AffineBrightness,
        exposure: f64,
    ) -> Option<crate::track::TrackResult> {
        if self.reference == previous_reference {
            return None;
        }
        let t0 = Instant::now();
        let (old_ref, new_ref) = {
            let store = self.store();
            (store.keyframe_poses[previous_reference], store.keyframe_poses[self.reference])
        };
        // The frame before, relative to the new reference; this frame from its motion as
        // tracked (close to the new solution: the finest levels refine it).
        let before = MotionHistory { last_to_ref: previous_motion.last_to_ref * old_ref * new_ref.inverse(), last_motion: motion };
        let start = motion * before.last_to_ref;
        let again = self.tracker.as_ref()?.refine(pyramid, &start, affine, exposure, previous_rmse).ok();
        self.timings.tracking += t0.elapsed().as_secs_f64();
        let again = again.filter(|r| !r.lost)?;
        let t_frame_ref = again.alignment.pose;
        self.motion = MotionHistory { last_to_ref: t_frame_ref, last_motion: t_frame_ref * before.last_to_ref.inverse() };
        self.last_affine = again.alignment.affine;
        self.last_rmse = Some(again.alignment.rmse[0]);
        self.first_rmse = Some(again.alignment.rmse[0]);
        let pose_cw = t_frame_ref * new_ref;
        {
            let mut store = self.store_mut();
            store.frames[index].link = PoseLink::Keyframe { kf: self.reference, t_frame_kf: t_frame_ref };
        }
        self.last_pose_cw = Some(pose_cw);
        Some(again)
    }

    /// The keyframe criterion for an already tracked frame against the reference that replaced
    /// the one it was tracked against (flow and brightness; the RMSE criterion needs a frame
    /// tracked against the new reference).
    fn still_needs_keyframe(&self, index: usize, affine: AffineBrightness, exposure: f64) -> bool {
        let Some(tracker) = &self.tracker else { return false };
        let pose = {
            let store = self.store();
            match store.pose_of(index) {
                Some(p) => p * store.keyframe_poses[self.reference].inverse(),
                None => return true,
            }
        };
        let reference = tracker.reference();
        keyframe_score(&self.settings, &self.camera, (reference.affine, reference.exposure), (affine, exposure), &reference.flow(&pose), false) > 1.0
    }

    /// The keyframe score of a tracked frame ([`keyframe_score`]; above 1 it asks to become a
    /// keyframe): flow and brightness change relative to the reference, or a tracking RMSE that
    /// doubled against the first frame tracked on it.
    fn keyframe_score_of(&self, result: &crate::track::TrackResult, exposure: f64) -> f64 {
        let Some(tracker) = &self.tracker else { return f64::INFINITY };
        let reference = tracker.reference();
        let a = &result.alignment;
        let rmse_jump = self.first_rmse.is_some_and(|f| a.rmse[0] > self.settings.keyframe_rmse_factor * f);
        keyframe_score(&self.settings, &self.camera, (reference.affine, reference.exposure), (a.affine, exposure), &a.flow, rmse_jump)
    }

    /// What the mapper finished: new tracking references, or the end of the map.
    fn apply_outcomes(&mut self, outcomes: Vec<Outcome>) {
        for outcome in outcomes {
            match outcome {
                Outcome::Reference(update) => {
                    // Requests queued before this keyframe were traced instead.
                    if self.keyframe_in_flight.is_some_and(|k| k <= update.frame_index) {
                        self.keyframe_in_flight = None;
                    }
                    self.use_reference(update)
                }
                Outcome::Lost { index } => {
                    self.keyframe_in_flight = None;
                    self.lose_track(index);
                    return; // anything after it belonged to the ended map
                }
                Outcome::FailedInitialization(job) => {
                    self.keyframe_in_flight = None;
                    self.reset_failed_initialization(job);
                    return;
                }
            }
        }
    }

    /// Track against a new keyframe from now on, with the motion history re-expressed
    /// relative to it.
    fn use_reference(&mut self, update: ReferenceUpdate) {
        let old_ref = self.store().keyframe_poses[self.reference];
        let last_w = self.motion.last_to_ref * old_ref;
        self.motion.last_to_ref = last_w * update.pose.inverse();
        self.reference = update.keyframe;
        if self.last_tracked == Some(update.frame_index) {
            // The last tracked frame itself became the keyframe: its window estimate is the
            // better one.
            self.last_affine = update.affine;
            self.last_pose_cw = Some(update.pose);
        }
        self.first_rmse = None;
        self.last_score = 0.0;
        self.map_young = update.young;
        self.window_size = (update.active_points, update.keyframes_in_window);
        self.tracker = Some(FrameTracker::new(&self.settings, update.reference).with_parallel(!self.mapping.is_concurrent()));
        if let Some(v) = update.vignetting {
            self.use_online_vignetting(v);
        }
    }

    /// Divide a vignetting estimated online out of every later frame (the window's keyframes
    /// keep theirs: they leave within a window's length, as after an exposure change; the
    /// refinement divides it out of those it kept). A calibration given by the caller stays.
    fn use_online_vignetting(&mut self, v: RadialVignetting) {
        if self.photometric.is_some() {
            return;
        }
        let (w, h) = (self.camera.width, self.camera.height);
        let identity: Vec<f64> = (0..256).map(|k| k as f64).collect();
        let Ok(image) = Image::new(w, h, v.image(w, h)) else { return };
        if let Ok(calibration) = PhotometricCalibration::new(&identity, Some(image)) {
            if crate::diagnostics::enabled() {
                eprintln!("online vignetting accepted: {:.3} at the corners", v.at_corner());
            }
            self.photometric = Some(calibration);
            self.online_vignetting = Some(v);
            // The frame being tracked was corrected (or not) before this update arrived.
            let next_frame = self.store().frames.len();
            self.online_vignetting_from = next_frame;
        }
    }

    /// The vignetting estimated online and divided out of the frames since (see
    /// `Settings::online_vignetting`), if any.
    pub fn online_vignetting(&self) -> Option<&RadialVignetting> {
        self.online_vignetting.as_ref()
    }

    /// Tracking failed (or the map broke down) at frame `index`: report it, keep every earlier
    /// pose, and start a new map segment from the next frames.
    fn lose_track(&mut self, index: usize) {
        self.lost_events += 1;
        self.store_mut().frames[index].status = FrameStatus::Lost;
        self.end_segment();
    }

    fn end_segment(&mut self) {
        self.rotation_chain = None;
        // Frames still queued belong to this map; then the mapper closes it.
        let _ = self.mapping.drain();
        self.keyframe_in_flight = None;
        self.mapping.with(|m| m.end_segment());
        // The next map continues from the last pose, unless that ran away with the map.
        if let Some(last) = self.last_pose_cw.filter(mapper::plausible_pose) {
            self.segment_origin = last;
        }
        self.tracker = None;
        self.phase = Phase::Empty;
        self.premap.clear();
        self.segment += 1;
        self.map_young = true;
        self.window_size = (0, 0);
        self.reinit_pending = true;
        self.prior_scale.clear();
        self.last_rmse = None;
        self.first_rmse = None;
        self.last_score = 0.0;
        self.last_affine = AffineBrightness::default();
    }

    /// The window RMSE check failed: drop the young map (its frames lose their poses) and start
    /// initializing again from the keyframe's frame.
    fn reset_failed_initialization(&mut self, job: KeyframeJob) {
        let initialized_in_segment = {
            let mut store = self.store.write().unwrap_or_else(|poisoned| poisoned.into_inner());
            let segment = self.segment;
            for rec in store.frames.iter_mut().filter(|r| r.segment == segment) {
                // Rotation-only poses survive the map (see `pose_by_rotation`).
                rec.link = rec.rotation_pose.map_or(PoseLink::None, |t_cw| PoseLink::World { t_cw });
                rec.is_keyframe = false;
                rec.status = FrameStatus::Initializing;
                rec.from_initializer = false;
            }
            self.initialized_at.is_some_and(|i| store.frames[i].segment == segment)
        };
        if initialized_in_segment {
            self.initialized_at = None;
        }
        // A restart after a loss still reports "reinitialized" when it finally succeeds.
        self.reinit_pending = self.segment > 0;
        let _ = self.mapping.drain();
        self.keyframe_in_flight = None;
        self.mapping.with(|m| m.clear_segment());
        self.tracker = None;
        self.map_young = true;
        self.window_size = (0, 0);
        self.prior_scale.clear();
        self.last_rmse = None;
        self.first_rmse = None;
        self.last_score = 0.0;
        self.last_affine = AffineBrightness::default();
        self.start_initializer(job.index, job.timestamp, job.pyramid, job.exposure);
    }

    /// Every frame so far, with its latest pose estimate (camera-to-world).
    pub fn trajectory(&self) -> Vec<TrajectoryEntry> {
        self.store().trajectory()
    }

    /// Keyframes so far (those of abandoned initializations excluded), with their latest poses.
    pub fn keyframes(&self) -> Vec<KeyframeEntry> {
        self.store().keyframes()
    }

    /// The point cloud: marginalized points, and with `include_active` the window's points too.
    pub fn point_cloud(&self, include_active: bool) -> Vec<MapPoint> {
        self.mapping.read(|m| m.point_cloud(include_active))
    }

    /// The marginalized points (`map`) and/or the window's active points (`active`).
    pub fn points(&self, map: bool, active: bool) -> Vec<MapPoint> {
        self.mapping.read(|m| m.points(map, active))
    }

    /// [`Self::points`] without waiting: `None` while the mapping thread is working (a viewer
    /// asks again on the next frame instead of holding up tracking).
    pub fn try_points(&self, map: bool, active: bool) -> Option<Vec<MapPoint>> {
        self.mapping.try_read(|m| m.points(map, active))
    }

    /// Candidates (immature points) currently traced.
    /// The loops closed so far (empty without `Settings::loop_closure`), and how many candidates
    /// were refused.
    pub fn loops(&self) -> (Vec<crate::loops::LoopEvent>, usize) {
        self.mapping.read(|m| m.loop_events())
    }

    /// The offline global refinement over every keyframe of the run so far and the points the
    /// map kept (see [`crate::refine`]): it needs `Settings::keep_keyframe_images` (and
    /// `keep_map`) from the start. Waits for the mapping thread first.
    pub fn refinement(&mut self) -> Result<GlobalRefinement> {
        if !self.settings.keep_keyframe_images {
            return Err(Error::state("the global refinement needs the keyframes' images: set keep_keyframe_images before the run"));
        }
        if !self.settings.keep_map {
            return Err(Error::state("the global refinement needs the map's points: keep_map must be on"));
        }
        self.flush();
        let (kept, points, options) = self.mapping.read(|m| {
            let (k, p) = m.refinement_inputs();
            (k, p, m.window_options())
        });
        let store = self.store();
        // Keyframes as reported (loop corrections applied; abandoned initializations left out).
        let reported: BTreeMap<usize, Se3> = store.keyframes().into_iter().map(|k| (k.id, k.pose)).collect();
        let keyframes: Vec<RefinementKeyframe> = kept
            .into_iter()
            .filter_map(|k| {
                let c_wk = reported.get(&k.id)?;
                let depth_scale = store.keyframe_corrections.get(k.id).map_or(1.0, |w| w.scale);
                let vignetting_removed = self.online_vignetting.filter(|_| k.frame_index >= self.online_vignetting_from);
                Some(RefinementKeyframe { pose: c_wk.inverse(), depth_scale, kept: k, vignetting_removed })
            })
            .collect();
        let frames = store
            .trajectory()
            .into_iter()
            .zip(&store.frames)
            .map(|(entry, rec)| {
                let link = match (rec.link, entry.pose) {
                    (PoseLink::Keyframe { kf, .. }, Some(c_wf)) => reported.get(&kf).map(|c_wk| FrameLink { keyframe: kf, relative: c_wk.inverse() * c_wf }),
                    _ => None,
                };
                (entry, link)
            })
            .collect();
        drop(store);
        let loops = self.mapping.read(|m| m.loop_events().0.iter().map(|e| (e.query, e.candidate)).collect());
        let reassociation = Reassociation { span: self.settings.refinement_reassociation_span, loops };
        // A vignette in the frames' calibration is the caller's unless it was estimated online.
        let calibrated_vignette = self.online_vignetting.is_none() && self.photometric.as_ref().is_some_and(|p| p.vignette_size().is_some());
        let vignetting = RefinementVignetting { known: self.online_vignetting, estimate: self.settings.refinement_vignetting && !calibrated_vignette };
        GlobalRefinement::new(self.camera, &options, keyframes, points, frames, &reassociation, vignetting)
    }

    pub fn candidate_count(&self) -> usize {
        self.mapping.read(|m| m.candidates.len())
    }

    /// Active points in the window.
    pub fn active_point_count(&self) -> usize {
        self.mapping.read(|m| m.window.points.len())
    }

    /// Map points kept.
    pub fn map_point_count(&self) -> usize {
        self.mapping.read(|m| m.map.len())
    }
}

/// DSO's keyframe criterion for a frame tracked against a reference keyframe with affine
/// brightness `reference_affine` and exposure `reference_exposure`: the weighted mean-square
/// optical flow (translation-only and full) and the brightness change `|ln(e^{a_f − a_r} t_f /
/// t_r)|` (with the exposure times `t`) exceed 1, or the tracking RMSE doubled against the first
/// frame tracked on this reference.
/// DSO's keyframe score of a frame relative to its reference keyframe: weighted optical flow
/// (translation-only and full) and brightness change; a keyframe is due above 1, and at once
/// (an infinite score) when the tracking RMSE doubled (`rmse_jump`).
pub(crate) fn keyframe_score(s: &Settings, camera: &PinholeCamera, reference: (AffineBrightness, f64), frame: (AffineBrightness, f64), flow: &FlowIndicators, rmse_jump: bool) -> f64 {
    if rmse_jump {
        return f64::INFINITY;
    }
    let size = (camera.width + camera.height) as f64;
    let scale = 1120.0 / size; // weights are given for 640×480
    let transfer = BrightnessTransfer::new(reference.0, reference.1, frame.0, frame.1);
    s.keyframe_density
        * (s.keyframe_translation_weight * scale * flow.translation
            + s.keyframe_flow_weight * scale * flow.full
            + s.keyframe_affine_weight * transfer.scale.ln().abs())
}

fn init_rmse(phase: &Phase) -> f64 {
    match phase {
        Phase::Initializing(i) => i.last_rmse,
        _ => f64::NAN,
    }
}

#[cfg(test)]
mod tests;
