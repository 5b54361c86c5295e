//! The mapping side of the odometry: the sliding window, candidate points, the map, and the
//! work a keyframe brings (DSO paper, sections 3.2 and 4): tracing candidates in every frame,
//! activating them, the window optimization, outlier removal, marginalization and new
//! candidates. It runs on the tracking thread (sequential mapping) or on its own thread
//! (concurrent mapping, see [`super::mapping`]); either way it hands the tracking side a new
//! [`TrackingReference`] after each keyframe.

use std::collections::HashMap;
use std::sync::{Arc, RwLock};
use std::time::Instant;

use rayon::prelude::*;

use crate::camera::PinholeCamera;
use crate::geometry::{Se3, Sim3};
use crate::image::Pyramid;
use crate::map::{MapPoint, PointMap};
use crate::photometric::vignetting::{OnlineVignetting, RadialVignetting};
use crate::points::{optimize_candidate, ActivationTarget, ImmaturePoint, TraceProjection, TraceSettings};
use crate::residual::{AffineBrightness, BrightnessTransfer, PairGeometry, PairProjection, RobustCost};
use crate::select::{PixelSelector, SelectionSettings};
use crate::settings::Settings;
use crate::track::{DepthSample, FrameTracker, TrackingReference};
use crate::window::hessian::{residual_energies, residual_energies_to};
use crate::window::marginalize::{marginalize_keyframe, marginalize_points, remove_points};
use crate::window::solve::{ConditioningScales, ReducedSolver, SolverChoice};
use crate::window::{optimize, Keyframe, PointResidual, ResidualState, Window, WindowOptions, WindowPoint};

use super::closing::{LeftWindow, LoopClosing};
use super::store::{PoseLink, TrajectoryStore};
use crate::loops::{LoopCloser, LoopEvent};
use crate::refine::{KeptKeyframe, RefinementPoint, StoredImage};
use super::StageTimings;

/// Per-keyframe bookkeeping for the marginalization decision.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct KeyframeStats {
    pub points_created: usize,
}

/// A tracked frame that is to become a keyframe (its pose is read from the store when the
/// mapper takes it: the reference keyframe may have been refined since it was tracked).
#[derive(Debug, Clone)]
pub(crate) struct KeyframeJob {
    pub index: usize,
    pub timestamp: f64,
    pub pyramid: Arc<Pyramid>,
    pub exposure: f64,
    pub affine: AffineBrightness,
    /// The keyframe the frame was tracked against (`None`: the initializer's).
    pub tracked_against: Option<usize>,
}

/// What the tracking side needs after a keyframe: the new reference to track against.
pub(crate) struct ReferenceUpdate {
    pub reference: TrackingReference,
    /// The keyframe id and the frame it was made from.
    pub keyframe: usize,
    pub frame_index: usize,
    /// Its window estimate `T_kw` and affine brightness.
    pub pose: Se3,
    pub affine: AffineBrightness,
    /// The map is still young (its first keyframes, whose RMSE checks can reject it).
    pub young: bool,
    /// Active points and keyframes in the window after the keyframe.
    pub active_points: usize,
    pub keyframes_in_window: usize,
    /// A vignetting estimated online with this keyframe (`Settings::online_vignetting`): to be
    /// divided out of every later frame.
    pub vignetting: Option<RadialVignetting>,
}

/// The result of making a keyframe.
pub(crate) enum Outcome {
    /// The window took the keyframe; track against its reference from now on.
    Reference(ReferenceUpdate),
    /// The window broke down or its reference could not be built: the map segment ends at this
    /// frame.
    Lost { index: usize },
    /// A young map failed its RMSE check: initialization starts again from this frame.
    FailedInitialization(KeyframeJob),
}

/// The mapping state.
pub(crate) struct Mapper {
    settings: Settings,
    camera: PinholeCamera,
    cost: RobustCost,
    store: Arc<RwLock<TrajectoryStore>>,
    pub window: Window,
    pub candidates: Vec<ImmaturePoint>,
    pub map: PointMap,
    solver: ReducedSolver,
    pub(crate) keyframe_stats: Vec<KeyframeStats>,
    /// Map segment (a new one starts after each loss) and its keyframe count.
    segment: usize,
    pub segment_keyframes: usize,
    min_activation_distance: f64,
    /// The pixel selector's block size at the last keyframe: where the next search starts.
    selection_block: Option<usize>,
    pub timings: StageTimings,
    /// Place recognition and loop correction (with `Settings::loop_closure`), inline or on its
    /// own thread (see [`LoopClosing`]).
    loops: Option<LoopClosing>,
    /// Map points of keyframes still in the window (level-0 pixel, inverse depth), gathered as
    /// they are marginalized, to describe the keyframe when it leaves.
    loop_points: HashMap<usize, Vec<([f64; 2], f64)>>,
    /// Keyframes that left the window, for the global refinement (with
    /// `Settings::keep_keyframe_images`).
    pub kept_keyframes: Vec<KeptKeyframe>,
    /// A tracker on the newest keyframe's reference (and that keyframe's id), kept with a
    /// concurrent mapper that takes keyframe requests queued against an older keyframe
    /// (`Settings::mapping_wait_score`), to align them on the newest and ask them again.
    pub(super) newest_tracker: Option<(usize, FrameTracker)>,
    /// The online vignetting estimate's samples (with `Settings::online_vignetting`), and an
    /// accepted estimate not yet handed to the tracking side.
    online_vignetting: Option<OnlineVignetting>,
    vignetting_found: Option<RadialVignetting>,
    /// Fault injection for the tests: the next tracking-reference build fails.
    #[cfg(test)]
    pub fail_next_reference: bool,
}

impl Mapper {
    pub fn new(settings: &Settings, camera: PinholeCamera, store: Arc<RwLock<TrajectoryStore>>) -> Self {
        Mapper {
            cost: RobustCost { huber: settings.huber_threshold, gradient_c: settings.gradient_weight_c },
            window: Self::empty_window(settings, camera),
            map: PointMap::new(settings.map_max_points),
            solver: ReducedSolver::new(SolverChoice::Auto, settings.sparse_min_keyframes),
            settings: settings.clone(),
            camera,
            candidates: Vec::new(),
            keyframe_stats: Vec::new(),
            segment: 0,
            segment_keyframes: 0,
            min_activation_distance: 2.0,
            selection_block: None,
            timings: StageTimings::default(),
            loops: settings
                .loop_closure
                .then(|| LoopClosing::inline(LoopCloser::from_settings(settings), Arc::clone(&store), camera)),
            loop_points: HashMap::new(),
            kept_keyframes: Vec::new(),
            newest_tracker: None,
            store,
            online_vignetting: settings.online_vignetting.then(|| OnlineVignetting::new(settings.online_vignetting_keyframes)),
            vignetting_found: None,
            #[cfg(test)]
            fail_next_reference: false,
        }
    }

    /// Close loops on a thread of their own (concurrent mapping), not on the mapper's; where
    /// that thread cannot be started they stay inline.
    pub fn close_loops_on_a_thread(&mut self) {
        if let Some(LoopClosing::Inline { .. }) = &self.loops {
            let closer = LoopCloser::from_settings(&self.settings);
            if let Ok(threaded) = LoopClosing::threaded(closer, self.store.clone(), self.camera) {
                self.loops = Some(threaded);
            }
        }
    }

    /// Wait until loop closure has handled every keyframe that left the window.
    pub fn wait_for_loops(&self) {
        if let Some(l) = &self.loops {
            l.wait();
        }
    }

    /// The loops closed so far and the candidates refused (empty without loop closure).
    pub fn loop_events(&self) -> (Vec<LoopEvent>, usize) {
        self.loops.as_ref().map(LoopClosing::events).unwrap_or_default()
    }

    /// The mapper's stage timings, loop closure's included.
    pub fn timings(&self) -> StageTimings {
        let mut t = self.timings;
        t.loop_closure += self.loops.as_ref().map_or(0.0, LoopClosing::seconds);
        t
    }

    fn empty_window(settings: &Settings, camera: PinholeCamera) -> Window {
        let mut window = Window::new(camera);
        window.optimize_intrinsics = settings.optimize_intrinsics;
        window
    }

    fn store(&self) -> std::sync::RwLockReadGuard<'_, TrajectoryStore> {
        self.store.read().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn store_mut(&self) -> std::sync::RwLockWriteGuard<'_, TrajectoryStore> {
        self.store.write().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// A new keyframe id (the store's) with its statistics slot.
    pub fn new_keyframe_id(&mut self, frame_index: usize, pose: Se3) -> usize {
        let id = self.store_mut().new_keyframe(frame_index, pose);
        if self.keyframe_stats.len() <= id {
            self.keyframe_stats.resize(id + 1, KeyframeStats::default());
        }
        id
    }

    /// A new map from the initializer: its first keyframe and points.
    pub fn start_map(&mut self, first: Keyframe, points: Vec<WindowPoint>) {
        let id = first.id;
        self.window.keyframes.push(first);
        self.keyframe_stats[id].points_created = points.len();
        self.window.points = points;
        self.segment_keyframes = 1;
    }

    /// The map segment ends (after a loss): the window's keyframes keep their latest estimates,
    /// its well-constrained points go to the map, and the next map starts empty.
    pub fn end_segment(&mut self) {
        self.newest_tracker = None;
        {
            let mut store = self.store_mut();
            for kf in &self.window.keyframes {
                store.keyframe_poses[kf.id] = kf.pose;
            }
        }
        let kept: Vec<KeptKeyframe> = self.window.keyframes.iter().filter_map(|kf| self.kept(kf)).collect();
        self.kept_keyframes.extend(kept);
        if self.settings.keep_map {
            for p in &self.window.points {
                if p.idepth_hessian >= self.settings.map_min_idepth_hessian {
                    if let Some(kf) = self.window.keyframe(p.host) {
                        self.map.add(p, &kf.pose, &self.camera, self.segment);
                    }
                }
            }
        }
        self.clear_segment();
        // Loops are closed within a map; the next map continues in the latest correction.
        if let Some(loops) = &mut self.loops {
            loops.clear();
        }
        self.segment += 1;
    }

    /// What the global refinement keeps of a keyframe leaving the window (with
    /// `Settings::keep_keyframe_images`).
    fn kept(&self, kf: &Keyframe) -> Option<KeptKeyframe> {
        self.settings.keep_keyframe_images.then(|| KeptKeyframe {
            id: kf.id,
            frame_index: kf.frame_index,
            timestamp: kf.timestamp,
            segment: self.segment,
            image: StoredImage::new(kf.pyramid.level(0)),
            affine: kf.affine,
            exposure: kf.exposure,
            energy_threshold: kf.energy_threshold,
        })
    }

    /// The global refinement's keyframes (those kept and the window's) and points (the map's
    /// and the window's), as the mapper holds them.
    pub fn refinement_inputs(&self) -> (Vec<KeptKeyframe>, Vec<RefinementPoint>) {
        let mut keyframes = self.kept_keyframes.clone();
        keyframes.extend(self.window.keyframes.iter().filter_map(|kf| self.kept(kf)));
        let mut points: Vec<RefinementPoint> = self.map.iter().map(RefinementPoint::of_map_point).collect();
        points.extend(self.window.points.iter().filter(|p| p.idepth_hessian >= self.settings.map_min_idepth_hessian).map(RefinementPoint::of_window_point));
        (keyframes, points)
    }

    /// Drop the young map of a failed initialization (same segment).
    pub fn clear_segment(&mut self) {
        self.window = Self::empty_window(&self.settings, self.camera);
        self.candidates.clear();
        self.loop_points.clear();
        self.segment_keyframes = 0;
    }

    /// Trace the candidates in a tracked frame that does not become a keyframe.
    /// A keyframe request queued while an older keyframe was the tracking reference
    /// (`Settings::mapping_wait_score`), asked again relative to the newest keyframe. The frame
    /// is aligned against the newest keyframe's reference, starting from its pose relative to
    /// it; that alignment becomes its pose (so the window starts from an estimate as close as in
    /// sequential mapping, not from one tracked across two keyframes) and the keyframe
    /// criterion's flow and brightness are taken from it (the RMSE criterion needs a frame
    /// tracked on the reference from its start). `None`: no longer a keyframe (trace it). A
    /// request made against the newest keyframe, or the initializer's, is returned as it is.
    pub fn requeued_keyframe(&mut self, job: &KeyframeJob) -> Option<KeyframeJob> {
        let (Some(against), Some(newest), Some((tracker_id, tracker))) = (job.tracked_against, self.window.keyframes.last(), &self.newest_tracker) else {
            return Some(job.clone());
        };
        let newest_id = newest.id;
        if against == newest_id || *tracker_id != newest_id {
            return Some(job.clone());
        }
        let t0 = Instant::now();
        let initial = {
            let store = self.store();
            match store.pose_of(job.index) {
                Some(p) => p * store.keyframe_poses[newest_id].inverse(),
                None => return Some(job.clone()),
            }
        };
        let a = tracker.align(&job.pyramid, &initial, job.affine, job.exposure, &[f64::INFINITY; 5]);
        let aligned = !a.aborted && a.rmse[0].is_finite();
        let (flow, affine) = if aligned { (a.flow, a.affine) } else { (tracker.reference().flow(&initial), job.affine) };
        let reference = tracker.reference();
        let due = super::keyframe_score(&self.settings, &self.camera, (reference.affine, reference.exposure), (affine, job.exposure), &flow, false) > 1.0;
        if aligned {
            self.store_mut().frames[job.index].link = PoseLink::Keyframe { kf: newest_id, t_frame_kf: a.pose };
        }
        self.timings.tracking += t0.elapsed().as_secs_f64();
        due.then(|| KeyframeJob { affine, tracked_against: Some(newest_id), ..job.clone() })
    }

    pub fn trace(&mut self, index: usize, pyramid: &Pyramid, affine: AffineBrightness, exposure: f64) {
        let Some(pose_cw) = self.store().pose_of(index) else { return };
        let t0 = Instant::now();
        self.trace_candidates(pyramid, &pose_cw, affine, exposure);
        self.timings.tracing += t0.elapsed().as_secs_f64();
    }

    pub fn window_options(&self) -> WindowOptions {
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
            marginalization_weight: s.marginalization_weight,
            marginalization_forgetting: s.marginalization_forgetting,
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
            classify_residuals: false,
        }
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
    pub fn make_keyframe(&mut self, job: &KeyframeJob) -> Outcome {
        let KeyframeJob { index, timestamp, ref pyramid, exposure, affine, .. } = *job;
        let Some(pose_cw) = self.store().pose_of(index) else { return Outcome::Lost { index } };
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
            let mut store = self.store_mut();
            let rec = &mut store.frames[index];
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
        let mut options = self.window_options();
        // The new keyframe's outlier threshold from its own residuals; every residual is then
        // classified by the thresholds in the optimizer's first linearization, which computes
        // all the energies anyway.
        let newest = self.window.keyframes.last().map(|k| k.id);
        let energies = residual_energies_to(&self.window, &options, newest);
        self.set_newest_threshold(&energies);
        options.classify_residuals = true;
        let report = match optimize(&mut self.window, &options, &mut self.solver) {
            Ok(r) => r,
            Err(_) => {
                // The window broke down numerically: treat it as a tracking loss.
                self.timings.optimization += t3.elapsed().as_secs_f64();
                return Outcome::Lost { index };
            }
        };
        if report.residual_energies.is_empty() {
            let energies = residual_energies(&self.window, &options);
            self.window.apply_residual_energies(&energies);
        } else {
            self.window.apply_residual_energies(&report.residual_energies);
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
            return Outcome::FailedInitialization(job.clone());
        }
        if !report.final_energy.is_finite() || self.window.keyframes.iter().any(|k| !plausible_pose(&k.pose)) {
            // The optimization ran away (a keyframe thrown beyond any scene): end the map, with
            // the keyframes where they were before this optimization, rather than track on
            // against it. Later segments start from the last plausible pose.
            let saved: Vec<Se3> = {
                let store = self.store();
                self.window.keyframes.iter().map(|k| store.keyframe_poses[k.id]).collect()
            };
            for (kf, pose) in self.window.keyframes.iter_mut().zip(saved) {
                kf.pose = pose;
            }
            return Outcome::Lost { index };
        }
        let t4 = Instant::now();
        {
            let mut store = self.store_mut();
            for kf in &self.window.keyframes {
                store.keyframe_poses[kf.id] = kf.pose;
            }
        }
        self.remove_outlier_points();
        let Some(reference_input) = self.reference_input() else {
            // Later frames could not be tracked against this map: end it now and say so.
            self.timings.marginalization += t4.elapsed().as_secs_f64();
            return Outcome::Lost { index };
        };
        let newest = self.window.keyframes.last().expect("the keyframe was just added");
        let (newest_pose, newest_affine) = (newest.pose, newest.affine);
        let candidate_input = self.candidate_input(id);
        self.timings.marginalization += t4.elapsed().as_secs_f64();
        // Three independent pieces of work, overlapped on the worker threads: the tracking
        // reference (from the window as the optimizer left it), the new keyframe's candidates
        // (from its image alone) and the marginalization (which changes the window). Each
        // reads only what it owns or what the others leave alone, so the results are those of
        // doing them one after the other.
        let timed = |f: &mut dyn FnMut()| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        };
        let (mut reference, mut fresh) = (None, None);
        // Inline loop closure runs inside the keyframes' marginalization: counted as its own stage.
        let inline_loops = |m: &Self| m.loops.as_ref().map_or(0.0, LoopClosing::inline_seconds);
        let loops_before = inline_loops(self);
        let (marginalization_s, (reference_s, candidates_s)) = rayon::join(
            || {
                timed(&mut || {
                    self.marginalize_points();
                    for &kf_id in &to_marginalize {
                        self.marginalize_keyframe(kf_id);
                    }
                })
            },
            || rayon::join(|| timed(&mut || reference = reference_input.build()), || timed(&mut || fresh = candidate_input.as_ref().map(|c| c.select()))),
        );
        self.timings.marginalization += marginalization_s - (inline_loops(self) - loops_before) + reference_s;
        if let Some(found) = self.online_vignetting.as_mut().and_then(|v| v.try_estimate(&self.camera)) {
            self.vignetting_found = Some(found.vignetting);
        }
        let t5 = Instant::now();
        let Some(reference) = reference else {
            self.timings.keyframe_other += candidates_s;
            return Outcome::Lost { index };
        };
        if let Some((candidates, block)) = fresh {
            self.selection_block = Some(block);
            self.keyframe_stats[id].points_created += candidates.len();
            self.candidates.extend(candidates);
        }
        if self.settings.concurrent_mapping && self.settings.mapping_wait_score > 1.0 {
            self.newest_tracker = Some((id, FrameTracker::new(&self.settings, reference.clone())));
        }
        self.timings.keyframe_other += candidates_s + t5.elapsed().as_secs_f64();
        Outcome::Reference(ReferenceUpdate {
            reference,
            keyframe: id,
            frame_index: index,
            pose: newest_pose,
            affine: newest_affine,
            young: self.segment_keyframes <= 4,
            active_points: self.window.points.len(),
            keyframes_in_window: self.window.keyframes.len(),
            vignetting: self.vignetting_found.take(),
        })
    }

    /// DSO's `flagFramesForMarginalization`: keyframes with few points left or a large
    /// brightness change go; if the window is still too full, the one with the highest distance
    /// score (far from the newest, close to the others), never one of the two newest.
    pub(crate) fn flag_keyframes_for_marginalization(&self, new_pose: &Se3, new_affine: AffineBrightness, new_exposure: f64) -> Vec<usize> {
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

    /// The newest keyframe's outlier threshold, from the energies (in window order) of the
    /// residuals that target it: DSO's quantile rule, mixed with a constant.
    fn set_newest_threshold(&mut self, energies: &[Option<f64>]) {
        let k = self.window.keyframes.len();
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

    /// What the newest keyframe's tracking reference is built from: every active point projected
    /// into it. `None` when it cannot be built (checked here, before anything else changes).
    pub(super) fn reference_input(&mut self) -> Option<ReferenceInput> {
        let newest = self.window.keyframes.last()?;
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
        let l0 = newest.pyramid.level(0);
        self.camera.check_image_size(l0.width, l0.height).ok()?;
        #[cfg(test)]
        if std::mem::take(&mut self.fail_next_reference) {
            return None;
        }
        Some(ReferenceInput { pyramid: newest.pyramid.clone(), camera: self.camera, samples, affine: newest.affine, exposure: newest.exposure, cost: self.cost })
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
        self.sample_vignetting(&marg);
        let gone = marginalize_points(&mut self.window, &marg, &options);
        if self.loops.is_some() {
            for p in &gone {
                self.loop_points.entry(p.host).or_default().push(([p.patch.u, p.patch.v], p.idepth));
            }
        }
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

    /// Brightness pairs of the window points `indices` (about to be marginalized) for the
    /// online vignetting estimate.
    fn sample_vignetting(&mut self, indices: &[usize]) {
        let Some(online) = self.online_vignetting.as_mut().filter(|v| v.gathering()) else { return };
        for kf in &self.window.keyframes {
            online.slot(kf.id);
        }
        let mut pairs = std::mem::take(online.pairs_mut());
        for &i in indices {
            let p = &self.window.points[i];
            let point = online.next_point(p.host);
            let slots = online.slots();
            self.window.brightness_pairs(&self.camera, p, |id| slots.get(&id).copied(), point, &mut pairs);
        }
        *online.pairs_mut() = pairs;
    }

    fn marginalize_keyframe(&mut self, id: usize) {
        let options = self.window_options();
        let host_pose = {
            let mut store = self.store_mut();
            if let Some(kf) = self.window.keyframe(id) {
                store.keyframe_poses[id] = kf.pose;
            }
            store.keyframe_poses[id]
        };
        // Hand the keyframe to loop closure while its image is at hand, with its points that
        // went to the map earlier and those that go now (the well-constrained ones).
        let left = self.loops.as_ref().and_then(|_| {
            let kf = self.window.keyframe(id)?;
            let mut points = self.loop_points.remove(&id).unwrap_or_default();
            let min_h = self.settings.map_min_idepth_hessian;
            points.extend(self.window.points.iter().filter(|p| p.host == id && p.idepth_hessian >= min_h).map(|p| ([p.patch.u, p.patch.v], p.idepth)));
            Some(LeftWindow { id, segment: self.segment, pyramid: kf.pyramid.clone(), points })
        });
        if let Some(kept) = self.window.keyframe(id).and_then(|kf| self.kept(kf)) {
            self.kept_keyframes.push(kept);
        }
        if self.online_vignetting.is_some() {
            // The keyframe's points that `marginalize_keyframe` folds into the prior.
            let min_h = self.settings.map_min_idepth_hessian;
            let own: Vec<usize> = (0..self.window.points.len()).filter(|&i| {
                let p = &self.window.points[i];
                p.host == id && p.idepth_hessian >= min_h && p.inliers() > 0
            }).collect();
            self.sample_vignetting(&own);
        }
        let out = marginalize_keyframe(&mut self.window, id, &options, self.settings.map_min_idepth_hessian);
        if self.settings.keep_map {
            for p in &out.points {
                self.map.add(p, &host_pose, &self.camera, self.segment);
            }
        }
        self.candidates.retain(|c| c.host != id);
        if let (Some(loops), Some(left)) = (&mut self.loops, left) {
            loops.add(left);
        }
    }

    /// What the new candidates of keyframe `id` are selected from (see [`CandidateInput`]).
    fn candidate_input(&self, id: usize) -> Option<CandidateInput> {
        let kf = self.window.keyframe(id)?;
        Some(CandidateInput {
            host: id,
            pyramid: kf.pyramid.clone(),
            settings: SelectionSettings {
                gradient_threshold_add: self.settings.selection_gradient_add as f32,
                coarse_level_downweight: self.settings.selection_level_downweight as f32,
                ..SelectionSettings::default()
            },
            seed: self.settings.seed.wrapping_add(id as u64),
            wanted: self.settings.candidates_per_keyframe,
            start_block: self.selection_block,
            cost: self.cost,
        })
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

    /// The point cloud: marginalized points, and with `include_active` the window's points
    /// too, each placed by its host keyframe's latest pose (a host still in the window moves on
    /// after its points are marginalized).
    pub fn point_cloud(&self, include_active: bool) -> Vec<MapPoint> {
        self.points(true, include_active)
    }

    /// The marginalized points (`map`) and/or the window's active points (`active`), placed as
    /// in [`Self::point_cloud`].
    pub fn points(&self, map: bool, active: bool) -> Vec<MapPoint> {
        let marginalized = if map { self.map.len() } else { 0 };
        // Camera-to-world poses by keyframe id: the window's current ones, else the store's; and
        // the loop corrections (only when a loop was closed).
        let (host_to_world, corrections): (Vec<Se3>, Vec<Sim3>) = {
            let store = self.store();
            let corrections = if store.keyframe_corrections.iter().any(|w| *w != Sim3::identity()) {
                store.keyframe_corrections.clone()
            } else {
                Vec::new()
            };
            let poses = if marginalized > 0 {
                let mut poses: Vec<Se3> = store.keyframe_poses.iter().map(|t| t.inverse()).collect();
                for kf in &self.window.keyframes {
                    if let Some(p) = poses.get_mut(kf.id) {
                        *p = kf.pose.inverse();
                    }
                }
                poses
            } else {
                Vec::new()
            };
            (poses, corrections)
        };
        let correct = |m: &mut MapPoint| {
            if let Some(w) = corrections.get(m.keyframe) {
                let p = w.transform(&m.position.into());
                m.position = [p.x, p.y, p.z];
            }
        };
        let mut out: Vec<MapPoint> = self
            .map
            .iter()
            .take(marginalized)
            .map(|m| {
                let mut m = *m;
                if let Some(pose) = host_to_world.get(m.keyframe) {
                    m.place(pose, &self.camera);
                }
                correct(&mut m);
                m
            })
            .collect();
        if active {
            for p in &self.window.points {
                if let Some(kf) = self.window.keyframe(p.host) {
                    out.extend(MapPoint::of_window_point(p, &kf.pose, &self.camera, self.segment).map(|mut m| {
                        correct(&mut m);
                        m
                    }));
                }
            }
        }
        out
    }
}

/// Largest translation a pose of a working map can have, in map units (the first map's mean
/// inverse depth is 1): beyond it, composing poses loses every digit a frame's motion needs.
pub(crate) const MAX_TRANSLATION: f64 = 1e9;

/// A world-to-camera pose that a working map can have: finite, within [`MAX_TRANSLATION`].
pub(crate) fn plausible_pose(pose: &Se3) -> bool {
    // `<` is false for NaN and infinity too.
    pose.translation.norm() < MAX_TRANSLATION && pose.rotation.matrix().iter().all(|v| v.is_finite())
}

/// The inputs of a keyframe's tracking reference, taken from the window so that the reference
/// can be built while the window changes.
pub(super) struct ReferenceInput {
    pyramid: Arc<Pyramid>,
    camera: PinholeCamera,
    samples: Vec<DepthSample>,
    affine: AffineBrightness,
    exposure: f64,
    cost: RobustCost,
}

impl ReferenceInput {
    pub(super) fn build(&self) -> Option<TrackingReference> {
        TrackingReference::new(&self.pyramid, &self.camera, &self.samples, self.affine, self.exposure, &self.cost).ok()
    }
}

/// The inputs of a keyframe's new candidates (DSO's `makeNewTraces`): its image, the selection
/// settings and seed, and the block size the previous keyframe's selection ended at.
struct CandidateInput {
    host: usize,
    pyramid: Arc<Pyramid>,
    settings: SelectionSettings,
    seed: u64,
    wanted: usize,
    start_block: Option<usize>,
    cost: RobustCost,
}

impl CandidateInput {
    /// The candidates, and the block size the selection ended at.
    fn select(&self) -> (Vec<ImmaturePoint>, usize) {
        let selector = PixelSelector::new(&self.pyramid, 0, self.settings, self.seed);
        let start = self.start_block.unwrap_or_else(|| selector.initial_block_size(self.wanted));
        let (sel, block) = selector.select_near(self.wanted, start);
        let host = self.pyramid.level(0);
        let candidates = sel.into_iter().filter_map(|p| ImmaturePoint::new(self.host, host, p.x as f64, p.y as f64, p.kind, &self.cost)).collect();
        (candidates, block)
    }
}
