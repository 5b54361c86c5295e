//! Offline global photometric refinement: after a run, one bundle adjustment over every keyframe
//! of a map segment and the points the map kept, with the sliding window's residuals and
//! Jacobians (DSO paper eqs. 4–5: the 8-pixel pattern, affine brightness, Huber and gradient
//! weights; the inverse depths eliminated by the Schur complement, eq. 6 ff.).
//!
//! Every keyframe is a variable; keyframes couple only through points they share, so the
//! reduced camera system is sparse and solved with faer's sparse Cholesky. There is no
//! marginalization prior: everything the window once summarized is back as residuals. The
//! first keyframe of each segment is anchored and the 7-DoF gauge projected out, so the
//! refined trajectory stays in the online one's frame. Loop corrections are applied first
//! (keyframe poses through their similarity, inverse depths divided by its scale).
//!
//! Frames without a calibrated vignette first get one estimated from the map and divided out
//! of the keyframes' images ([`GlobalRefinement::new`], [`crate::photometric::vignetting`]):
//! over a whole run the uncorrected fall-off is a systematic error the window never sees. A
//! vignetting estimated online (divided out of the keyframes after some point of the run) is
//! where that estimate starts, and every keyframe is brought under the same one first.
//!
//! Residual states are fixed once, at the start (an observation above its target's outlier
//! threshold is left out), so the energy of every iteration is over the same residuals; each
//! segment ends in the state of lowest photometric energy it reached (the start, if it never
//! went below it).

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::camera::PinholeCamera;
use crate::error::{Error, Result};
use crate::geometry::Se3;
use crate::image::{ImageLevel, Pyramid};
use crate::map::MapPoint;
use crate::photometric::vignetting::{self, BrightnessPair, RadialVignetting};
use crate::residual::{AffineBrightness, HostPatch, RobustCost, PATTERN8};
use crate::window::hessian::{photometric_energy, residual_energies};
use crate::window::solve::{ReducedSolver, SolverChoice};
use crate::window::{optimize, Keyframe, PointResidual, ResidualState, Window, WindowOptions, WindowPoint};

/// A keyframe's level-0 intensities, kept for the refinement in 16 bits per pixel (a quarter
/// of the pyramid level's `[I, ∂x, ∂y]` floats; the step is max / 65535 ≈ 0.004 of a grey
/// level at 8 bits, far below image noise).
#[derive(Debug, Clone)]
pub struct StoredImage {
    width: usize,
    height: usize,
    scale: f32,
    data: Vec<u16>,
}

impl StoredImage {
    pub fn new(level: &ImageLevel) -> Self {
        let max = level.data.iter().map(|p| p[0]).fold(0.0f32, f32::max).max(1.0);
        let scale = 65535.0 / max;
        let data = level.data.iter().map(|p| (p[0].max(0.0) * scale).round() as u16).collect();
        StoredImage { width: level.width, height: level.height, scale, data }
    }

    /// The level back, with its gradients, with a vignetting divided out if one is given.
    pub fn level(&self, vignetting: Option<&RadialVignetting>) -> ImageLevel {
        let mut intensity: Vec<f32> = self.data.iter().map(|&v| v as f32 / self.scale).collect();
        if let Some(v) = vignetting {
            v.remove(self.width, self.height, &mut intensity);
        }
        ImageLevel::from_intensities(self.width, self.height, &intensity)
    }

    pub fn bytes(&self) -> usize {
        self.data.len() * 2
    }
}

/// What the refinement keeps of a keyframe once it left the window.
#[derive(Debug, Clone)]
pub struct KeptKeyframe {
    pub id: usize,
    pub frame_index: usize,
    pub timestamp: f64,
    pub segment: usize,
    pub image: StoredImage,
    pub affine: AffineBrightness,
    pub exposure: f64,
    /// The window's outlier threshold for residuals observed in it.
    pub energy_threshold: f64,
}

/// A map point as the refinement takes it: host keyframe, pixel, inverse depth (in the host as
/// the window left it) and the keyframes it was observed in.
#[derive(Debug, Clone, PartialEq)]
pub struct RefinementPoint {
    pub host: usize,
    pub pixel: [f64; 2],
    pub idepth: f64,
    pub observers: Vec<usize>,
}

impl RefinementPoint {
    pub fn of_map_point(m: &MapPoint) -> Self {
        RefinementPoint { host: m.keyframe, pixel: m.pixel, idepth: m.idepth, observers: m.observers().collect() }
    }

    pub fn of_window_point(p: &WindowPoint) -> Self {
        let observers = p.residuals.iter().filter(|r| r.state == ResidualState::Inlier).map(|r| r.target).collect();
        RefinementPoint { host: p.host, pixel: [p.patch.u, p.patch.v], idepth: p.idepth, observers }
    }
}

/// A keyframe of the problem with its starting pose: `T_kw` in the (loop-corrected) reported
/// world frame, and the scale its inverse depths are divided by (the loop correction's).
#[derive(Debug, Clone)]
pub struct RefinementKeyframe {
    pub kept: KeptKeyframe,
    pub pose: Se3,
    pub depth_scale: f64,
    /// The vignetting already divided out of the kept image (one estimated online), if any.
    pub vignetting_removed: Option<RadialVignetting>,
}

/// The vignetting the refinement works under: `known` (one estimated online, or none) to start
/// from, and whether to estimate what is left of the lens's (frames without a calibrated one).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RefinementVignetting {
    pub known: Option<RadialVignetting>,
    pub estimate: bool,
}

/// A frame of the trajectory: its keyframe and its pose relative to it (`T_kf⁻¹ T_frame`,
/// camera-to-world poses), so that it follows the refined keyframe.
#[derive(Debug, Clone, Copy)]
pub struct FrameLink {
    pub keyframe: usize,
    pub relative: Se3,
}

/// Every frame of the run with its link to a keyframe (frames without one keep their pose).
pub type RefinementFrames = Vec<(crate::odometry::TrajectoryEntry, Option<FrameLink>)>;

/// One Levenberg-Marquardt iteration over every segment still moving.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefinementIteration {
    pub iteration: usize,
    /// Total energy (photometric and frame priors) before and after, summed over segments.
    pub energy_before: f64,
    pub energy_after: f64,
    /// Steps accepted (one per segment at most).
    pub accepted: usize,
    /// Every segment has converged (or cannot improve): further steps do nothing.
    pub done: bool,
}

/// The outcome of [`GlobalRefinement::finish`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RefinementSummary {
    pub iterations: usize,
    pub segments: usize,
    pub keyframes: usize,
    pub points: usize,
    /// Residuals (point in keyframe) used, and those left out as outliers or out of view.
    pub residuals: usize,
    pub rejected_residuals: usize,
    pub initial_photometric_energy: f64,
    pub final_photometric_energy: f64,
    /// Segments whose photometric energy would have risen: left as they were.
    pub reverted_segments: usize,
    /// The vignetting estimated from the map (with one estimated online, their product) and
    /// divided out of the keyframes' images before the refinement (its attenuation at the
    /// farthest corner), if one was found.
    pub vignetting_at_corner: Option<f64>,
}

/// Observations the refinement offers the points beyond the window's own (see
/// [`GlobalRefinement::new`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reassociation {
    /// Keyframes within this many of a point's host (0: none).
    pub span: usize,
    /// Closed loops `(query, candidate)` keyframe ids: points on either side are offered the
    /// keyframes around the other.
    pub loops: Vec<(usize, usize)>,
}

/// Keyframes on each side of a loop's query and candidate whose points are offered across it.
const LOOP_NEIGHBOURHOOD: usize = 2;

/// An offered observation joins when its energy is below this fraction of the target's outlier
/// threshold (the window's own residuals stay in up to the threshold itself).
const REASSOCIATION_ENERGY: f64 = 0.5;

struct Segment {
    /// The map segment's number.
    id: usize,
    window: Window,
    solver: ReducedSolver,
    lambda: f64,
    done: bool,
    /// Total energy at the current state.
    energy: f64,
    initial_photometric: f64,
    /// The state of lowest photometric energy so far (the start at first): LM accepts a
    /// step on the total energy, whose affine and anchor priors may buy a lower total with a
    /// higher photometric energy; the refinement answers with its best photometric state.
    best_photometric: f64,
    best_poses: Vec<(Se3, AffineBrightness)>,
    best_idepths: Vec<f64>,
    /// Whether the best state is still the start.
    best_is_start: bool,
    /// Points with no usable observation: they move with their host only.
    passengers: Vec<WindowPoint>,
}

impl Segment {
    /// Keep the current state if its photometric energy `e` is the lowest yet.
    fn remember_if_best(&mut self, e: f64) {
        if e < self.best_photometric {
            self.best_photometric = e;
            self.best_poses = self.window.keyframes.iter().map(|k| (k.pose, k.affine)).collect();
            self.best_idepths = self.window.points.iter().map(|p| p.idepth).collect();
            self.best_is_start = e >= self.initial_photometric;
        }
    }
}

/// The global refinement problem: build it with [`GlobalRefinement::new`], call
/// [`step`](GlobalRefinement::step) until it reports `done` (or enough), then
/// [`finish`](GlobalRefinement::finish) and read the refined trajectory and points.
pub struct GlobalRefinement {
    camera: PinholeCamera,
    options: WindowOptions,
    segments: Vec<Segment>,
    frames: RefinementFrames,
    iterations: usize,
    summary: Option<RefinementSummary>,
    vignetting: Option<RadialVignetting>,
}

impl GlobalRefinement {
    /// The problem over `keyframes` (grouped by segment; a segment needs two keyframes) and
    /// `points` (hosted in them). `options` are the window's; the refinement runs one
    /// iteration per [`step`](Self::step) and solves sparsely.
    ///
    /// With `vignetting.estimate` (frames without a calibrated vignette), a radial vignetting
    /// is first estimated from the map and divided out of the keyframes' images (see
    /// [`crate::photometric::vignetting`]). The online geometry has partly absorbed the
    /// vignetting (the window moved points to where their brightness matched), so an estimate
    /// at that geometry falls short of the true fall-off, and a half-corrected refinement ends
    /// worse than none. The estimate is therefore refined in rounds: refine a trial problem
    /// under the current vignetting for a few iterations, estimate what is left of it at the
    /// refined geometry, multiply it in; until what is left is negligible or not predictive.
    /// The returned problem starts from the online state again, under the final vignetting.
    /// A `vignetting.known` one (estimated online) is the first round's: the rounds estimate
    /// what it left, and keyframes kept before it was divided out get it divided out too.
    pub fn new(
        camera: PinholeCamera,
        options: &WindowOptions,
        keyframes: Vec<RefinementKeyframe>,
        points: Vec<RefinementPoint>,
        frames: RefinementFrames,
        reassociation: &Reassociation,
        vignetting: RefinementVignetting,
    ) -> Result<Self> {
        let mut found = vignetting.known;
        if vignetting.estimate {
            for round in 0..VIGNETTING_ROUNDS {
                let mut trial = Self::build(found, camera, options, keyframes.clone(), points.clone(), Vec::new(), reassociation)?;
                if round > 0 {
                    for _ in 0..VIGNETTING_ROUND_ITERATIONS {
                        if trial.step()?.done {
                            break;
                        }
                    }
                }
                let (pairs, count) = trial.brightness_pairs();
                let left = vignetting::estimate(&camera, &pairs, count);
                if crate::diagnostics::enabled() {
                    eprintln!("refinement vignetting round {round}, {} pairs: {left:?}", pairs.len());
                }
                let Ok(left) = left else { break };
                let small = left.vignetting.at_corner().ln().abs() < VIGNETTING_NEGLIGIBLE;
                found = Some(match found {
                    None => left.vignetting,
                    Some(f) => f.times(&left.vignetting),
                });
                if small {
                    break;
                }
            }
        }
        Self::build(found, camera, options, keyframes, points, frames, reassociation)
    }

    /// The problem with `vignetting` (if any) divided out of the keyframes' images (of a
    /// keyframe's with one divided out already, what is left of it).
    fn build(vignetting: Option<RadialVignetting>, camera: PinholeCamera, options: &WindowOptions, keyframes: Vec<RefinementKeyframe>, points: Vec<RefinementPoint>, frames: RefinementFrames, reassociation: &Reassociation) -> Result<Self> {
        let mut options = options.clone();
        options.iterations = 1;
        options.solver = SolverChoice::Sparse;
        // The global problem has no later keyframe to finish the job: converge further.
        options.convergence_energy = options.convergence_energy.min(1e-4);
        let cost = RobustCost { huber: options.huber_threshold, gradient_c: options.gradient_weight_c };
        let mut by_segment: BTreeMap<usize, Vec<RefinementKeyframe>> = BTreeMap::new();
        for k in keyframes {
            if !(k.depth_scale.is_finite() && k.depth_scale > 0.0) {
                return Err(Error::input(format!("keyframe {}: loop-correction scale {} is not positive", k.kept.id, k.depth_scale)));
            }
            by_segment.entry(k.kept.segment).or_default().push(k);
        }
        let mut segment_of: BTreeMap<usize, (usize, f64)> = BTreeMap::new();
        let mut segments = Vec::new();
        for (id, mut kfs) in by_segment {
            if kfs.len() < 2 {
                continue;
            }
            kfs.sort_by_key(|k| k.kept.id);
            let mut window = Window::new(camera);
            for (n, k) in kfs.iter().enumerate() {
                let to_remove = match (vignetting, k.vignetting_removed) {
                    (v, None) => v,
                    (Some(v), Some(removed)) => Some(v.times(&removed.inverse())),
                    (None, Some(removed)) => Some(removed.inverse()),
                };
                let level = k.kept.image.level(to_remove.as_ref());
                if level.width != camera.width || level.height != camera.height {
                    return Err(Error::input(format!("keyframe {}: image {}×{} does not match the camera", k.kept.id, level.width, level.height)));
                }
                let pyramid = Arc::new(Pyramid::from_levels(vec![level]));
                let mut kf = Keyframe::new(k.kept.id, k.kept.frame_index, k.kept.timestamp, pyramid, k.kept.exposure, k.pose, k.kept.affine);
                kf.energy_threshold = k.kept.energy_threshold;
                kf.anchored = n == 0;
                segment_of.insert(k.kept.id, (segments.len(), k.depth_scale));
                window.keyframes.push(kf);
            }
            segments.push(Segment {
                id,
                window,
                solver: ReducedSolver::new(SolverChoice::Sparse, 0),
                lambda: options.lambda_initial,
                done: false,
                energy: 0.0,
                initial_photometric: 0.0,
                best_photometric: f64::INFINITY,
                best_poses: Vec::new(),
                best_idepths: Vec::new(),
                best_is_start: true,
                passengers: Vec::new(),
            });
        }
        // Per segment and point: how many of its residuals are the window's own.
        let mut observed: Vec<Vec<usize>> = vec![Vec::new(); segments.len()];
        for p in points {
            let Some(&(s, depth_scale)) = segment_of.get(&p.host) else { continue };
            let idepth = p.idepth / depth_scale;
            if !(idepth.is_finite() && idepth > 0.0) {
                continue;
            }
            let window = &segments[s].window;
            let host = window.keyframe(p.host).expect("segment of the host");
            let Some(patch) = HostPatch::new(host.pyramid.level(0), p.pixel[0], p.pixel[1], &PATTERN8, &cost) else { continue };
            let mut wp = WindowPoint::new(p.host, patch, idepth);
            for &t in &p.observers {
                if t != p.host && segment_of.get(&t).is_some_and(|&(ts, _)| ts == s) && wp.residuals.iter().all(|r| r.target != t) {
                    wp.residuals.push(PointResidual { target: t, state: ResidualState::Inlier, energy: 0.0 });
                }
            }
            observed[s].push(wp.residuals.len());
            segments[s].window.points.push(wp);
        }
        // Observations the window never had. A point is activated against the keyframes in the
        // window at the time, so keyframes that had left it (and, after it was marginalized,
        // later ones) never saw it; and nothing ties the two sides of a closed loop together
        // but the pose graph's edge. Offer each point the keyframes of its segment within
        // `reassociation.span` of its host, and across every loop the keyframes around the other
        // side (within `LOOP_NEIGHBOURHOOD`, both ways): the loop corrections brought them into
        // place, so a revisited point projects where it was seen. Those where it projects and
        // matches well enough join (see below).
        for seg in &mut segments {
            let ids: Vec<usize> = seg.window.keyframes.iter().map(|k| k.id).collect();
            let lookup = seg.window.index_by_id();
            let position = |id: usize| lookup.get(id).copied().flatten();
            let near = |i: usize, r: usize| i.saturating_sub(r)..=(i + r).min(ids.len() - 1);
            let mut offers: Vec<Vec<usize>> = vec![Vec::new(); ids.len()];
            if reassociation.span > 0 {
                for (i, o) in offers.iter_mut().enumerate() {
                    o.extend(near(i, reassociation.span).map(|j| ids[j]));
                }
            }
            for &(q, c) in &reassociation.loops {
                let (Some(qi), Some(ci)) = (position(q), position(c)) else { continue };
                for a in near(qi, LOOP_NEIGHBOURHOOD) {
                    for b in near(ci, LOOP_NEIGHBOURHOOD) {
                        offers[a].push(ids[b]);
                        offers[b].push(ids[a]);
                    }
                }
            }
            if offers.iter().all(Vec::is_empty) {
                continue;
            }
            for p in &mut seg.window.points {
                let Some(hi) = position(p.host) else { continue };
                for &t in &offers[hi] {
                    if t != p.host && p.residuals.iter().all(|r| r.target != t) {
                        p.residuals.push(PointResidual { target: t, state: ResidualState::Inlier, energy: 0.0 });
                    }
                }
            }
        }
        for (seg, observed) in segments.iter_mut().zip(observed) {
            let mut observed = observed.into_iter();
            // Fix the residual set: observations out of view or above the target's outlier
            // threshold now are left out; an offered one must be well inside it.
            let energies = residual_energies(&seg.window, &options);
            let mut it = energies.into_iter();
            let lookup = seg.window.index_by_id();
            let threshold = |id: usize| lookup.get(id).copied().flatten().map_or(f64::INFINITY, |i| seg.window.keyframes[i].energy_threshold);
            for p in &mut seg.window.points {
                let original = observed.next().expect("one count per point");
                let mut kept = Vec::with_capacity(p.residuals.len());
                for (n, mut r) in p.residuals.drain(..).enumerate() {
                    let th = threshold(r.target);
                    let e = it.next().flatten();
                    if n >= original {
                        if let Some(e) = e.filter(|&e| e <= REASSOCIATION_ENERGY * th) {
                            r.energy = e;
                            kept.push(r);
                        }
                        continue;
                    }
                    (r.state, r.energy) = match e {
                        None => (ResidualState::OutOfBounds, 0.0),
                        Some(e) if e > th => (ResidualState::Outlier, e),
                        Some(e) => (ResidualState::Inlier, e),
                    };
                    kept.push(r);
                }
                p.residuals = kept;
            }
            let (kept, passengers): (Vec<WindowPoint>, Vec<WindowPoint>) = std::mem::take(&mut seg.window.points).into_iter().partition(|p| p.inliers() > 0);
            seg.window.points = kept;
            seg.passengers = passengers;
            seg.initial_photometric = photometric_energy(&seg.window, &options);
            seg.remember_if_best(seg.initial_photometric);
            seg.done = seg.window.points.is_empty();
            seg.energy = crate::window::optimize::total_energy(&seg.window, &options);
        }
        Ok(GlobalRefinement { camera, options, segments, frames, iterations: 0, summary: None, vignetting })
    }

    /// Every point's mean pattern brightness in its host and in each keyframe where it is an
    /// inlier, at the current geometry (for the vignetting estimate), and the keyframe count.
    fn brightness_pairs(&self) -> (Vec<BrightnessPair>, usize) {
        let camera = &self.camera;
        let mut pairs = Vec::new();
        let mut offset = 0;
        let mut point = 0;
        for seg in &self.segments {
            let w = &seg.window;
            let lookup = w.index_by_id();
            let index = |id: usize| lookup.get(id).copied().flatten();
            for p in &w.points {
                point += 1;
                w.brightness_pairs(camera, p, |id| index(id).map(|i| offset + i), point, &mut pairs);
            }
            offset += w.keyframes.len();
        }
        (pairs, offset)
    }

    /// The camera of the problem.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// The vignetting estimated and divided out of the keyframes' images, if any.
    pub fn vignetting(&self) -> Option<&RadialVignetting> {
        self.vignetting.as_ref()
    }

    /// The photometric energy at the current state, over the residuals fixed at the start.
    pub fn photometric_energy(&self) -> f64 {
        self.segments.iter().map(|s| photometric_energy(&s.window, &self.options)).sum()
    }

    /// Keyframes and points in the problem.
    pub fn size(&self) -> (usize, usize) {
        (self.segments.iter().map(|s| s.window.keyframes.len()).sum(), self.segments.iter().map(|s| s.window.points.len()).sum())
    }

    /// One Levenberg-Marquardt iteration on every segment not yet converged.
    pub fn step(&mut self) -> Result<RefinementIteration> {
        if self.summary.is_some() {
            return Err(Error::state("the refinement is finished"));
        }
        self.iterations += 1;
        let mut it = RefinementIteration { iteration: self.iterations, energy_before: 0.0, energy_after: 0.0, accepted: 0, done: true };
        for seg in &mut self.segments {
            if seg.done {
                it.energy_before += seg.energy;
                it.energy_after += seg.energy;
                continue;
            }
            // No marginalization prior holds the linearization point: every keyframe but the
            // anchor is linearized where it is now.
            for kf in seg.window.keyframes.iter_mut().filter(|k| !k.anchored) {
                kf.pose_fej = kf.pose;
                kf.affine_fej = kf.affine;
            }
            let mut options = self.options.clone();
            options.lambda_initial = seg.lambda;
            let report = optimize(&mut seg.window, &options, &mut seg.solver)?;
            seg.lambda = report.lambda;
            seg.energy = report.final_energy;
            if report.accepted > 0 {
                seg.remember_if_best(photometric_energy(&seg.window, &self.options));
            }
            it.energy_before += report.initial_energy;
            it.energy_after += report.final_energy;
            it.accepted += report.accepted;
            seg.done = report.accepted == 0 || report.converged;
            it.done &= seg.done;
        }
        Ok(it)
    }

    /// End the refinement: each segment is put in its state of lowest photometric energy (as it
    /// started, if that is where it was lowest).
    pub fn finish(&mut self) -> RefinementSummary {
        if let Some(s) = &self.summary {
            return s.clone();
        }
        let mut summary = RefinementSummary {
            iterations: self.iterations,
            segments: self.segments.len(),
            vignetting_at_corner: self.vignetting.map(|v| v.at_corner()),
            ..RefinementSummary::default()
        };
        for seg in &mut self.segments {
            let mut e = photometric_energy(&seg.window, &self.options);
            if e > seg.best_photometric {
                if seg.best_is_start {
                    summary.reverted_segments += 1;
                }
                for (k, (p, a)) in seg.window.keyframes.iter_mut().zip(&seg.best_poses) {
                    k.pose = *p;
                    k.affine = *a;
                }
                for (p, d) in seg.window.points.iter_mut().zip(&seg.best_idepths) {
                    p.idepth = *d;
                }
                e = seg.best_photometric;
            }
            summary.keyframes += seg.window.keyframes.len();
            summary.points += seg.window.points.len();
            for p in &seg.window.points {
                let used = p.inliers();
                summary.residuals += used;
                summary.rejected_residuals += p.residuals.len() - used;
            }
            summary.initial_photometric_energy += seg.initial_photometric;
            summary.final_photometric_energy += e;
        }
        self.summary = Some(summary.clone());
        summary
    }

    /// Refined camera-to-world pose of every keyframe in the problem, by id.
    pub fn keyframe_poses(&self) -> BTreeMap<usize, Se3> {
        self.segments.iter().flat_map(|s| s.window.keyframes.iter().map(|k| (k.id, k.pose.inverse()))).collect()
    }

    /// Every frame's pose with its keyframe refined (frames whose keyframe is not in the
    /// problem keep their online pose).
    pub fn trajectory(&self) -> Vec<crate::odometry::TrajectoryEntry> {
        let poses = self.keyframe_poses();
        self.frames
            .iter()
            .map(|(entry, link)| {
                let mut e = entry.clone();
                if let Some(l) = link {
                    if let Some(kf) = poses.get(&l.keyframe) {
                        e.pose = Some(*kf * l.relative);
                    }
                }
                e
            })
            .collect()
    }

    /// The refined point cloud: the problem's points and those that only follow their host.
    pub fn points(&self) -> Vec<MapPoint> {
        let mut out = Vec::new();
        for seg in &self.segments {
            for p in seg.window.points.iter().chain(&seg.passengers) {
                if let Some(kf) = seg.window.keyframe(p.host) {
                    out.extend(MapPoint::of_window_point(p, &kf.pose, &self.camera, seg.id));
                }
            }
        }
        out
    }
}

/// Rounds of the vignetting estimate (see [`GlobalRefinement::new`]), the refinement iterations
/// of each, and the corner attenuation left (in log) below which the estimate stops.
const VIGNETTING_ROUNDS: usize = 5;
const VIGNETTING_ROUND_ITERATIONS: usize = 8;
const VIGNETTING_NEGLIGIBLE: f64 = 0.005;
