//! Coarse-to-fine direct alignment of a new frame to the latest keyframe (DSO paper, section
//! 4.1 "Frame Management", initial frame tracking).
//!
//! The keyframe's sparse inverse-depth points (all active points of the window, projected into
//! the keyframe) are spread onto every pyramid level — summed into coarser cells and dilated so
//! that coarse levels see a dense enough map. The new frame's pose relative to the keyframe and
//! its affine brightness are found by Levenberg-Marquardt on each level, coarse to fine, from
//! each initial hypothesis in turn until one's RMSE is close to the last frame's.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::camera::PinholeCamera;
use crate::error::{Error, Result};
use crate::geometry::Se3;
use crate::image::Pyramid;
use crate::motion::{hypotheses, MotionHistory};
use crate::normal_equations::{chunked_reduce, NormalEquations};
use crate::residual::{AffineBrightness, BrightnessTransfer, RobustCost};
use crate::settings::Settings;

/// Distance in pixels that a projected reference point keeps from the border.
const PROJECTION_MARGIN: f64 = 2.0;

pub mod lanes;
pub mod rotation;
use lanes::{LevelProblem, ReferenceLanes};

/// One reference pixel on one level: its position, inverse depth, intensity and gradient weight
/// (a single-pixel residual; compact, because tracking sweeps thousands of them per iteration).
#[derive(Debug, Clone, Copy)]
pub struct ReferencePoint {
    pub u: f64,
    pub v: f64,
    pub idepth: f64,
    pub intensity: f64,
    /// Gradient weight `c² / (c² + |∇I|²)` of the reference pixel.
    pub weight: f64,
}

/// The keyframe side of tracking: reference points on every level, the keyframe's brightness
/// parameters and exposure.
#[derive(Debug, Clone)]
pub struct TrackingReference {
    pub camera: PinholeCamera,
    pub levels: Vec<Vec<ReferencePoint>>,
    /// The same points by component, for the eight-lane accumulation ([`lanes`]).
    pub lanes: Vec<ReferenceLanes>,
    pub affine: AffineBrightness,
    pub exposure: f64,
    /// Mean intensity of the keyframe's coarsest level, to catch large brightness jumps.
    pub mean_intensity: f64,
}

/// A sparse inverse-depth observation in the reference keyframe (level-0 pixel coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthSample {
    pub u: f64,
    pub v: f64,
    pub idepth: f64,
    /// Confidence (e.g. the inverse-depth Hessian); samples landing in one cell are averaged
    /// with these weights.
    pub weight: f64,
}

impl TrackingReference {
    /// The optical flow of the reference points under `pose` (`T_frame_ref`).
    pub fn flow(&self, pose: &Se3) -> FlowIndicators {
        let cam = self.camera;
        let r = pose.rotation.matrix();
        let t = pose.translation;
        let (mut full, mut trans, mut rot, mut n) = (0.0, 0.0, 0.0, 0usize);
        for p in &self.levels[0] {
            let (u, v) = (p.u, p.v);
            let ray = cam.ray(u, v);
            let project = |q: nalgebra::Vector3<f64>| -> Option<(f64, f64)> {
                if q.z <= 1e-9 {
                    None
                } else {
                    Some((cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy))
                }
            };
            let (Some(f), Some(tr), Some(ro)) = (project(r * ray + t * p.idepth), project(ray + t * p.idepth), project(r * ray)) else {
                continue;
            };
            if !cam.contains(f.0, f.1, 0.0) {
                continue;
            }
            full += (f.0 - u).powi(2) + (f.1 - v).powi(2);
            trans += (tr.0 - u).powi(2) + (tr.1 - v).powi(2);
            rot += (ro.0 - u).powi(2) + (ro.1 - v).powi(2);
            n += 1;
        }
        if n == 0 {
            return FlowIndicators::default();
        }
        let n = n as f64;
        FlowIndicators { full: (full / n).sqrt(), translation: (trans / n).sqrt(), rotation: (rot / n).sqrt() }
    }

    /// Build the per-level reference from the keyframe's pyramid and its depth samples.
    ///
    /// Samples are rounded to level-0 pixels (several in one pixel averaged with their
    /// weights); each coarser level sums its four children; then every level is dilated once —
    /// an empty cell takes the sum of its occupied diagonal neighbours on the two finest levels,
    /// of its direct neighbours on the coarser ones — so coarse levels see a dense enough map.
    /// The cells are kept as sorted sparse lists: the work is proportional to the samples, not
    /// to the image.
    pub fn new(
        pyramid: &Pyramid,
        camera: &PinholeCamera,
        samples: &[DepthSample],
        affine: AffineBrightness,
        exposure: f64,
        cost: &RobustCost,
    ) -> Result<Self> {
        let l0 = pyramid.level(0);
        camera.check_image_size(l0.width, l0.height)?;
        // (cell index, Σ ρ·w, Σ w) in row-major order of level 0.
        let mut cells: Vec<(usize, f64, f64)> = samples
            .iter()
            .filter(|s| s.idepth.is_finite() && s.idepth > 0.0 && s.weight.is_finite() && s.weight > 0.0)
            .filter_map(|s| {
                let (x, y) = (s.u.round(), s.v.round());
                (x >= 0.0 && y >= 0.0 && x < l0.width as f64 && y < l0.height as f64).then(|| (y as usize * l0.width + x as usize, s.idepth * s.weight, s.weight))
            })
            .collect();
        let mut levels = Vec::with_capacity(pyramid.len());
        for l in 0..pyramid.len() {
            let lvl = pyramid.level(l);
            let (w, h) = (lvl.width, lvl.height);
            if l > 0 {
                // Sum the four children of each cell of the previous level.
                let pw = pyramid.level(l - 1).width;
                for c in &mut cells {
                    let (x, y) = (c.0 % pw / 2, c.0 / pw / 2);
                    c.0 = if x < w && y < h { y * w + x } else { usize::MAX };
                }
                cells.retain(|c| c.0 != usize::MAX);
            }
            merge_cells(&mut cells);
            let dilated = dilate(&cells, w, h, l < 2);
            let margin = 2usize;
            let mut points = Vec::with_capacity(cells.len() + dilated.len());
            let mut push = |&(i, id, wt): &(usize, f64, f64)| {
                let (x, y) = (i % w, i / w);
                // A clipped reference pixel carries no brightness to compare.
                if wt > 0.0 && x >= margin && y >= margin && x + margin < w && y + margin < h && !lvl.is_clipped(lvl.data[i][0] as f64) {
                    let d = lvl.data[i];
                    let weight = cost.gradient_weight((d[1] * d[1] + d[2] * d[2]) as f64);
                    points.push(ReferencePoint { u: x as f64, v: y as f64, idepth: id / wt, intensity: d[0] as f64, weight });
                }
            };
            // Row-major order of both lists together.
            let (mut a, mut b) = (cells.iter().peekable(), dilated.iter().peekable());
            loop {
                match (a.peek(), b.peek()) {
                    (Some(x), Some(y)) if x.0 < y.0 => push(a.next().unwrap()),
                    (Some(_), Some(_)) | (None, Some(_)) => push(b.next().unwrap()),
                    (Some(_), None) => push(a.next().unwrap()),
                    (None, None) => break,
                }
            }
            levels.push(points);
        }
        let lanes = levels.iter().map(|l| ReferenceLanes::new(l)).collect();
        Ok(TrackingReference { camera: *camera, levels, lanes, affine, exposure, mean_intensity: mean_intensity(pyramid) })
    }

    pub fn level_count(&self) -> usize {
        self.levels.len()
    }
}

/// Sort cells by index and sum the entries of equal cells (in their original order).
fn merge_cells(cells: &mut Vec<(usize, f64, f64)>) {
    cells.sort_by_key(|c| c.0); // stable: equal cells keep their order
    let mut out: Vec<(usize, f64, f64)> = Vec::with_capacity(cells.len());
    for &c in cells.iter() {
        match out.last_mut() {
            Some(last) if last.0 == c.0 => {
                last.1 += c.1;
                last.2 += c.2;
            }
            _ => out.push(c),
        }
    }
    *cells = out;
}

/// The dilation of occupied `cells` (sorted, merged) on a `w × h` grid: every empty cell off the
/// one-pixel border receives the sum of its occupied neighbours (diagonal or direct ones).
fn dilate(cells: &[(usize, f64, f64)], w: usize, h: usize, diagonal: bool) -> Vec<(usize, f64, f64)> {
    if w < 3 || h < 3 || cells.is_empty() {
        return Vec::new();
    }
    let mut occupied = vec![false; w * h];
    for c in cells {
        occupied[c.0] = true;
    }
    // A cell's neighbours in the order their contributions are summed.
    let neighbours: [(isize, isize); 4] = if diagonal { [(-1, -1), (1, -1), (-1, 1), (1, 1)] } else { [(-1, 0), (1, 0), (0, -1), (0, 1)] };
    let mut out: Vec<(usize, usize, f64, f64)> = Vec::with_capacity(cells.len() * 4);
    for &(i, id, wt) in cells {
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        for (k, (dx, dy)) in neighbours.iter().enumerate() {
            // The empty cell whose neighbour k is this one.
            let (tx, ty) = (x - dx, y - dy);
            if tx < 1 || ty < 1 || tx >= w as isize - 1 || ty >= h as isize - 1 {
                continue;
            }
            let t = ty as usize * w + tx as usize;
            if !occupied[t] {
                out.push((t, k, id, wt));
            }
        }
    }
    out.sort_by_key(|c| (c.0, c.1));
    let mut merged: Vec<(usize, f64, f64)> = Vec::with_capacity(out.len());
    for (t, _, id, wt) in out {
        match merged.last_mut() {
            Some(last) if last.0 == t => {
                last.1 += id;
                last.2 += wt;
            }
            _ => merged.push((t, id, wt)),
        }
    }
    merged
}

/// Optical-flow magnitudes of the reference points under the tracked pose, used for keyframe
/// decisions (DSO: mean squared shift, with and without rotation).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FlowIndicators {
    /// RMS pixel shift under the full pose.
    pub full: f64,
    /// RMS shift from the translation alone (R = I).
    pub translation: f64,
    /// RMS shift from the rotation alone (t = 0).
    pub rotation: f64,
}

/// The outcome of aligning from one initial hypothesis.
#[derive(Debug, Clone)]
pub struct Alignment {
    /// `T_frame_ref`: maps reference-keyframe coordinates into the new frame's.
    pub pose: Se3,
    pub affine: AffineBrightness,
    /// Final RMSE per level (finest first; `∞` for levels not reached or absent).
    pub rmse: [f64; 5],
    /// LM iterations spent per level.
    pub iterations: [usize; 5],
    /// Reference points that projected into the frame, per level (at the final estimate).
    pub points: [usize; 5],
    /// Fraction of the finest level's residuals above the base cutoff.
    pub saturated_fraction: f64,
    pub flow: FlowIndicators,
    /// The hypothesis was abandoned because a level's RMSE exceeded the abort threshold.
    pub aborted: bool,
}

/// Result of tracking a frame over a list of hypotheses.
#[derive(Debug, Clone)]
pub struct TrackResult {
    /// The best alignment found (also when lost, for diagnostics).
    pub alignment: Alignment,
    /// Index of the hypothesis that gave it.
    pub hypothesis: usize,
    /// Number of hypotheses tried.
    pub tried: usize,
    /// No hypothesis gave a trustworthy alignment.
    pub lost: bool,
}

/// Coarse-to-fine LM tracker against one reference keyframe.
#[derive(Debug, Clone)]
pub struct FrameTracker {
    settings: Settings,
    cost: RobustCost,
    reference: TrackingReference,
    parallel: bool,
}

impl FrameTracker {
    pub fn new(settings: &Settings, reference: TrackingReference) -> Self {
        let cost = RobustCost { huber: settings.huber_threshold, gradient_c: settings.gradient_weight_c };
        FrameTracker { settings: settings.clone(), cost, reference, parallel: settings.threads != 1 }
    }

    /// Accumulate on the calling thread alone (`false`) or on rayon's workers too. Results do
    /// not depend on it (see [`chunked_reduce`]). A tracker beside a concurrent mapper keeps
    /// to its own thread: handing chunks to workers busy with the mapper's jobs would make it
    /// wait for them.
    pub fn with_parallel(mut self, parallel: bool) -> Self {
        self.parallel = parallel && self.settings.threads != 1;
        self
    }

    pub fn reference(&self) -> &TrackingReference {
        &self.reference
    }

    /// Conditioning scales of the 8 parameters (translation, rotation, a, b).
    fn scales(&self) -> [f64; 8] {
        let s = &self.settings;
        let (t, r) = (s.scale_translation, s.scale_rotation);
        [t, t, t, r, r, r, s.scale_affine_a, s.scale_affine_b]
    }

    /// Normal equations of one level at a pose, with saturation `cutoff`: eight points at a
    /// time in single precision where the CPU has AVX2 ([`lanes`]), else one at a time.
    fn accumulate(&self, frame: &Pyramid, level: usize, pose: &Se3, affine: AffineBrightness, exposure: f64, cutoff: f64) -> NormalEquations<8> {
        let problem = self.level_problem(level, pose, affine, exposure, cutoff);
        if lanes::supports(frame.level(level), &problem) {
            let mut ne = lanes::accumulate(&self.reference.lanes[level], frame.level(level), &problem, self.parallel);
            ne.symmetrize();
            return ne;
        }
        self.accumulate_points(frame, level, &problem)
    }

    /// What a level's accumulation needs: the projection in pixel form,
    /// `x = K R K⁻¹ (u, v, 1)ᵀ + K t ρ` (once per level), the window, the transfer and the cost.
    fn level_problem(&self, level: usize, pose: &Se3, affine: AffineBrightness, exposure: f64, cutoff: f64) -> LevelProblem {
        let cam = self.reference.camera.at_level(level);
        let transfer = BrightnessTransfer::new(self.reference.affine, self.reference.exposure, affine, exposure);
        let k = cam.k();
        let k_inv = Matrix3::new(1.0 / cam.fx, 0.0, -cam.cx / cam.fx, 0.0, 1.0 / cam.fy, -cam.cy / cam.fy, 0.0, 0.0, 1.0);
        let krki = k * pose.rotation.matrix() * k_inv;
        let kt = k * pose.translation;
        LevelProblem {
            krki: std::array::from_fn(|r| std::array::from_fn(|c| krki[(r, c)])),
            kt: [kt.x, kt.y, kt.z],
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
            lo: PROJECTION_MARGIN,
            hi_u: cam.width as f64 - 1.0 - PROJECTION_MARGIN,
            hi_v: cam.height as f64 - 1.0 - PROJECTION_MARGIN,
            scale: transfer.scale,
            host_b: transfer.host_b,
            target_b: transfer.target_b,
            cutoff,
            cap_energy: self.cost.evaluate(cutoff, 1.0).0,
            huber: self.cost.huber,
            scales: self.scales(),
        }
    }

    /// [`Self::accumulate`] one point at a time in double precision (the definition).
    fn accumulate_points(&self, frame: &Pyramid, level: usize, q: &LevelProblem) -> NormalEquations<8> {
        let cam = self.reference.camera.at_level(level);
        let transfer = BrightnessTransfer { scale: q.scale, host_b: q.host_b, target_b: q.target_b };
        let target = frame.level(level);
        let (scales, cutoff, cap_energy) = (q.scales, q.cutoff, q.cap_energy);
        let cost = self.cost;
        let krki = Matrix3::from_fn(|r, c| q.krki[r][c]);
        let kt = Vector3::from(q.kt);
        let (lo, hi_u, hi_v) = (q.lo, q.hi_u, q.hi_v);
        let mut ne = chunked_reduce(
            &self.reference.levels[level],
            self.parallel,
            NormalEquations::<8>::default(),
            |acc, p| {
                let x = krki * Vector3::new(p.u, p.v, 1.0) + kt * p.idepth;
                if x.z <= 1e-9 {
                    return;
                }
                let iz = 1.0 / x.z;
                let (u, v) = (x.x * iz, x.y * iz);
                if !(u >= lo && v >= lo && u <= hi_u && v <= hi_v) {
                    return;
                }
                let s = target.sample_unchecked(u, v);
                if target.is_clipped(s[0]) {
                    return; // left out like a projection outside the image
                }
                let residual = s[0] - transfer.scale * (p.intensity - transfer.host_b) - transfer.target_b;
                acc.terms += 1;
                if residual.abs() > cutoff {
                    acc.energy += cap_energy * p.weight;
                    acc.saturated += 1;
                    return;
                }
                let (e, w) = cost.evaluate(residual, p.weight);
                acc.energy += e;
                // d(u, v)/dδ for a left increment of T_frame_ref (DSO paper, eq. 8 ff.); the
                // target brightness derivatives are −scale·(I_r − b_r) and −1.
                let (gx, gy) = (s[1] * cam.fx, s[2] * cam.fy);
                let (un, vn) = ((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy);
                let rho = p.idepth * iz;
                let row = [
                    gx * rho * scales[0],
                    gy * rho * scales[1],
                    -(gx * un + gy * vn) * rho * scales[2],
                    (-gx * un * vn - gy * (1.0 + vn * vn)) * scales[3],
                    (gx * (1.0 + un * un) + gy * un * vn) * scales[4],
                    (-gx * vn + gy * un) * scales[5],
                    -transfer.scale * (p.intensity - transfer.host_b) * scales[6],
                    -scales[7],
                ];
                acc.add_row(&row, residual, w);
            },
            |a, b| a.merge(b),
        );
        ne.symmetrize();
        ne
    }

    /// Align the frame starting from `initial` (`T_frame_ref`) and `affine`. A level whose RMSE
    /// exceeds `abort_rmse[level]` abandons the hypothesis.
    pub fn align(&self, frame: &Pyramid, initial: &Se3, affine: AffineBrightness, exposure: f64, abort_rmse: &[f64; 5]) -> Alignment {
        self.align_levels(frame, initial, affine, exposure, abort_rmse, usize::MAX)
    }

    /// [`Self::align`] on the `top` finest levels only (all when `top` is larger): for a start
    /// already close to the solution, whose coarse levels would only repeat it.
    fn align_levels(&self, frame: &Pyramid, initial: &Se3, affine: AffineBrightness, exposure: f64, abort_rmse: &[f64; 5], top: usize) -> Alignment {
        let s = &self.settings;
        let levels = self.reference.level_count().min(frame.len()).min(s.pyramid_levels).min(top.max(1));
        let scales = self.scales();
        let mut pose = *initial;
        let mut aff = affine;
        let mut out = Alignment {
            pose,
            affine: aff,
            rmse: [f64::INFINITY; 5],
            iterations: [0; 5],
            points: [0; 5],
            saturated_fraction: 1.0,
            flow: FlowIndicators::default(),
            aborted: false,
        };
        let prior = [s.tracker_affine_prior_a, s.tracker_affine_prior_b];
        let add_prior = |ne: &mut NormalEquations<8>, a: &AffineBrightness| {
            let d = [a.a - affine.a, a.b - affine.b];
            for k in 0..2 {
                if prior[k] > 0.0 {
                    let sc = scales[6 + k];
                    ne.hessian[(6 + k, 6 + k)] += prior[k] * sc * sc;
                    ne.gradient[6 + k] += prior[k] * sc * d[k];
                    ne.energy += prior[k] * d[k] * d[k];
                }
            }
        };
        let mut finest_saturation = None;
        for level in (0..levels).rev() {
            let mut cutoff = s.tracker_cutoff;
            let mut ne = self.accumulate(frame, level, &pose, aff, exposure, cutoff);
            let mut repeats = 0;
            while ne.terms > 0 && (ne.saturated as f64) > s.tracker_saturation_fraction * ne.terms as f64 && repeats < 50 {
                cutoff *= 2.0;
                repeats += 1;
                ne = self.accumulate(frame, level, &pose, aff, exposure, cutoff);
            }
            add_prior(&mut ne, &aff);
            let mut lambda = s.tracker_lambda_initial;
            let max_it = s.tracker_iterations[level.min(4)];
            for _ in 0..max_it {
                out.iterations[level] += 1;
                let mut h = ne.hessian;
                for k in 0..8 {
                    h[(k, k)] *= 1.0 + lambda;
                }
                let Some(step) = solve8(&h, &ne.gradient) else { break };
                let inc: [f64; 8] = std::array::from_fn(|k| step[k] * scales[k]);
                let xi = nalgebra::Vector6::new(inc[0], inc[1], inc[2], inc[3], inc[4], inc[5]);
                let new_pose = Se3::exp(&xi) * pose;
                let new_aff = AffineBrightness::new(aff.a + inc[6], aff.b + inc[7]);
                let mut new_ne = self.accumulate(frame, level, &new_pose, new_aff, exposure, cutoff);
                add_prior(&mut new_ne, &new_aff);
                if new_ne.terms > 0 && new_ne.mean_energy() < ne.mean_energy() {
                    pose = new_pose;
                    aff = new_aff;
                    ne = new_ne;
                    lambda *= s.tracker_lambda_accept;
                } else {
                    lambda *= s.tracker_lambda_reject;
                    if lambda > 1e8 {
                        break;
                    }
                }
                if step.norm() < s.tracker_convergence {
                    break;
                }
            }
            out.rmse[level] = ne.mean_energy().sqrt();
            out.points[level] = ne.terms;
            if level == 0 && cutoff == s.tracker_cutoff {
                // The finest level's last system is at the final pose, with the base cutoff:
                // its saturation count is the one wanted below.
                finest_saturation = Some((ne.saturated, ne.terms));
            }
            if ne.terms < 3 || !out.rmse[level].is_finite() || out.rmse[level] > abort_rmse[level] {
                out.aborted = true;
                out.pose = pose;
                out.affine = aff;
                return out;
            }
        }
        let (saturated, terms) = finest_saturation.unwrap_or_else(|| {
            let base = self.accumulate(frame, 0, &pose, aff, exposure, s.tracker_cutoff);
            (base.saturated, base.terms)
        });
        out.saturated_fraction = if terms > 0 { saturated as f64 / terms as f64 } else { 1.0 };
        out.pose = pose;
        out.affine = aff;
        out.flow = self.reference.flow(&pose);
        out
    }

    /// Try the hypotheses (`T_frame_ref` each) in order, DSO style: stop at the first whose
    /// finest RMSE is within `retrack_threshold` × `reference_rmse` (the last frame's), abandon a
    /// hypothesis as soon as a level is much worse than the best so far, and return the best.
    pub fn track(&self, frame: &Pyramid, hypotheses: &[Se3], affine: AffineBrightness, exposure: f64, reference_rmse: Option<f64>) -> Result<TrackResult> {
        self.track_at_least(frame, hypotheses, 1, 1.0, affine, exposure, reference_rmse)
    }

    /// [`Self::track`], trying at least the first `min_tried` hypotheses before stopping at a good
    /// enough one; a hypothesis tried only because of `min_tried` replaces a good-enough one
    /// only with an RMSE below `margin` times its.
    #[allow(clippy::too_many_arguments)]
    pub fn track_at_least(
        &self,
        frame: &Pyramid,
        hypotheses: &[Se3],
        min_tried: usize,
        margin: f64,
        affine: AffineBrightness,
        exposure: f64,
        reference_rmse: Option<f64>,
    ) -> Result<TrackResult> {
        if hypotheses.is_empty() {
            return Err(Error::input("frame tracking needs at least one pose hypothesis"));
        }
        let l0 = frame.level(0);
        self.reference.camera.check_image_size(l0.width, l0.height)?;
        let s = &self.settings;
        // A sudden exposure change is caught by the image means before aligning: the basin of
        // the alignment is narrow in the affine parameters.
        let affine = {
            let predicted = BrightnessTransfer::new(self.reference.affine, self.reference.exposure, affine, exposure).apply(self.reference.mean_intensity);
            let observed = mean_intensity(frame);
            let ratio = observed / predicted.max(1e-3);
            if ratio.is_finite() && ratio > 0.0 && ratio.ln().abs() > 0.15 {
                AffineBrightness::new(affine.a + ratio.ln(), affine.b)
            } else {
                affine
            }
        };
        let mut best: Option<(usize, Alignment)> = None;
        let mut achieved = [f64::INFINITY; 5];
        let mut tried = 0;
        let mut satisfied = false;
        for (i, h) in hypotheses.iter().enumerate() {
            tried += 1;
            // Once a hypothesis is good enough, one tried only because of `min_tried` has to beat
            // it at every level, so a tie is abandoned at the coarsest.
            let factor = if satisfied { 1.0 } else { s.retrack_threshold };
            let abort: [f64; 5] = std::array::from_fn(|l| achieved[l] * factor);
            let a = self.align(frame, h, affine, exposure, &abort);
            let margin = if satisfied { margin } else { 1.0 };
            if !a.aborted && best.as_ref().is_none_or(|(_, b)| a.rmse[0] < margin * b.rmse[0]) {
                achieved = a.rmse;
                best = Some((i, a));
            }
            let good_enough = match (reference_rmse, &best) {
                // Close to the last frame's RMSE and not mostly saturated (without a previous
                // RMSE, the latter alone).
                (Some(r), Some((_, b))) => b.rmse[0] < r * s.retrack_threshold && b.saturated_fraction <= s.lost_saturated_fraction,
                (None, Some((_, b))) => b.saturated_fraction <= s.lost_saturated_fraction,
                _ => false,
            };
            satisfied = good_enough;
            if good_enough && tried >= min_tried {
                break;
            }
        }
        let Some((hypothesis, alignment)) = best else {
            let a = self.align(frame, &hypotheses[0], affine, exposure, &[f64::INFINITY; 5]);
            return Ok(TrackResult { alignment: a, hypothesis: 0, tried, lost: true });
        };
        let lost = self.is_lost(&alignment, reference_rmse);
        Ok(TrackResult { alignment, hypothesis, tried, lost })
    }

    /// Whether an alignment lost the frame: too few points, mostly saturated, or an RMSE far
    /// above the reference's.
    fn is_lost(&self, alignment: &Alignment, reference_rmse: Option<f64>) -> bool {
        let s = &self.settings;
        let too_few = alignment.points[0] < s.lost_min_points;
        let saturated = alignment.saturated_fraction > s.lost_saturated_fraction;
        let diverged = match reference_rmse {
            Some(r) => alignment.rmse[0] > s.lost_rmse_factor * r && alignment.rmse[0] > s.lost_rmse_floor,
            None => false,
        };
        too_few || saturated || diverged || !alignment.rmse[0].is_finite()
    }

    /// Track a frame whose pose is already known roughly (`start`, `T_frame_ref`, e.g. from
    /// tracking it against the keyframe before): the two finest levels only, one hypothesis.
    pub fn refine(&self, frame: &Pyramid, start: &Se3, affine: AffineBrightness, exposure: f64, reference_rmse: Option<f64>) -> Result<TrackResult> {
        let l0 = frame.level(0);
        self.reference.camera.check_image_size(l0.width, l0.height)?;
        let alignment = self.align_levels(frame, start, affine, exposure, &[f64::INFINITY; 5], 2);
        let lost = self.is_lost(&alignment, reference_rmse);
        Ok(TrackResult { alignment, hypothesis: 0, tried: 1, lost })
    }
}

impl FrameTracker {
    /// Track the next frame of a sequence: the hypotheses come from the motion history (and
    /// the prior `T_new_last`, when given), see [`crate::motion::hypotheses`].
    pub fn track_next(
        &self,
        frame: &Pyramid,
        history: &MotionHistory,
        prior: Option<&Se3>,
        affine: AffineBrightness,
        exposure: f64,
        reference_rmse: Option<f64>,
    ) -> Result<TrackResult> {
        let hyps = hypotheses(history, prior, self.settings.rotation_hypothesis_delta);
        // With a prior, hypothesis 1 is constant motion (see `hypotheses`); it is tracked too
        // unless both starts are so close that they lead to the same minimum.
        let s = &self.settings;
        let disagree = prior.is_some() && hyps.len() > 1 && {
            let d = hyps[0] * hyps[1].inverse();
            let step = history.last_motion.translation.norm().max(1e-9);
            d.rotation.angle().to_degrees() > s.prior_agreement_rotation_deg || d.translation.norm() > s.prior_agreement_translation * step
        };
        let min_tried = if disagree && s.prior_check_constant_motion { 2 } else { 1 };
        self.track_at_least(frame, &hyps, min_tried, s.prior_check_margin, affine, exposure, reference_rmse)
    }
}

/// Mean intensity of a pyramid's coarsest level.
pub fn mean_intensity(p: &Pyramid) -> f64 {
    let l = p.level(p.len() - 1);
    l.data.iter().map(|d| d[0] as f64).sum::<f64>() / l.data.len().max(1) as f64
}

/// Solve the 8×8 damped system `H x = −g` by Cholesky; `None` when H is not positive definite.
fn solve8(h: &SMatrix<f64, 8, 8>, g: &SVector<f64, 8>) -> Option<SVector<f64, 8>> {
    let chol = h.cholesky()?;
    let x = chol.solve(&(-g));
    x.iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::So3;
    use crate::select::{select_pixels, SelectionSettings};
    use crate::testing::{render_corridor, TestRng};
    use crate::Image;
    use nalgebra::Vector3;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(300.0, 300.0, 207.5, 159.5, 416, 320).unwrap()
    }

    /// World-to-camera pose of a camera at `position` turned by `yaw` degrees about the
    /// vertical axis.
    fn pose_at(position: Vector3<f64>, yaw_deg: f64) -> Se3 {
        let t_wc = Se3::new(So3::exp(&Vector3::new(0.0, yaw_deg.to_radians(), 0.0)), position);
        t_wc.inverse()
    }

    fn reference(settings: &Settings, gain: f64) -> (TrackingReference, PinholeCamera) {
        let cam = camera();
        let (img, depth) = render_corridor(&cam, &Se3::identity(), gain);
        let pyr = Pyramid::new(&img, settings.pyramid_levels);
        let sel = select_pixels(&pyr, 0, 2000, SelectionSettings::default(), 1);
        let samples: Vec<DepthSample> = sel
            .iter()
            .map(|p| DepthSample { u: p.x as f64, v: p.y as f64, idepth: 1.0 / depth[p.y * cam.width + p.x], weight: 1.0 })
            .collect();
        let cost = RobustCost::default();
        (TrackingReference::new(&pyr, &cam, &samples, AffineBrightness::default(), 1.0, &cost).unwrap(), cam)
    }

    fn errors(est: &Se3, gt: &Se3) -> (f64, f64) {
        let d = *est * gt.inverse();
        (d.rotation.angle().to_degrees(), (est.translation - gt.translation).norm())
    }

    /// The dense construction of the reference (the definition), for comparison.
    fn dense_reference(pyramid: &Pyramid, samples: &[DepthSample], cost: &RobustCost) -> Vec<Vec<(f64, f64, f64)>> {
        let l0 = pyramid.level(0);
        
        let n_levels = pyramid.len();
        // Level-0 grid of weighted inverse-depth sums.
        let mut grids: Vec<(usize, usize, Vec<f64>, Vec<f64>)> = Vec::with_capacity(n_levels);
        let (w0, h0) = (l0.width, l0.height);
        let mut sum_id = vec![0.0; w0 * h0];
        let mut sum_w = vec![0.0; w0 * h0];
        for s in samples {
            if !(s.idepth.is_finite() && s.idepth > 0.0 && s.weight.is_finite() && s.weight > 0.0) {
                continue;
            }
            let (x, y) = (s.u.round(), s.v.round());
            if x < 0.0 || y < 0.0 || x >= w0 as f64 || y >= h0 as f64 {
                continue;
            }
            let i = y as usize * w0 + x as usize;
            sum_id[i] += s.idepth * s.weight;
            sum_w[i] += s.weight;
        }
        grids.push((w0, h0, sum_id, sum_w));
        // Coarser levels sum their four children (before dilation, so coarse cells average the
        // real samples).
        for l in 1..n_levels {
            let lvl = pyramid.level(l);
            let (w, h) = (lvl.width, lvl.height);
            let (pw, _, ref pid, ref pwt) = grids[l - 1];
            let mut id = vec![0.0; w * h];
            let mut wt = vec![0.0; w * h];
            for y in 0..h {
                for x in 0..w {
                    let c = 2 * y * pw + 2 * x;
                    for k in [c, c + 1, c + pw, c + pw + 1] {
                        id[y * w + x] += pid[k];
                        wt[y * w + x] += pwt[k];
                    }
                }
            }
            grids.push((w, h, id, wt));
        }
        // Dilate once: diagonal neighbours on the two finest levels, direct neighbours on the
        // coarser ones, so that every level has a dense enough set of reference pixels.
        for (l, grid) in grids.iter_mut().enumerate() {
            let (w, h) = (grid.0, grid.1);
            let (id, wt) = (grid.2.clone(), grid.3.clone());
            let neighbours: [(isize, isize); 4] =
                if l < 2 { [(-1, -1), (1, -1), (-1, 1), (1, 1)] } else { [(-1, 0), (1, 0), (0, -1), (0, 1)] };
            for y in 1..h.saturating_sub(1) {
                for x in 1..w.saturating_sub(1) {
                    let i = y * w + x;
                    if wt[i] > 0.0 {
                        continue;
                    }
                    for (dx, dy) in neighbours {
                        let j = (y as isize + dy) as usize * w + (x as isize + dx) as usize;
                        grid.2[i] += id[j];
                        grid.3[i] += wt[j];
                    }
                }
            }
        }
        let mut levels = Vec::with_capacity(n_levels);
        for (l, (w, h, id, wt)) in grids.iter().enumerate() {
            let lvl = pyramid.level(l);
            let margin = 2usize;
            let mut points = Vec::new();
            for y in margin..h.saturating_sub(margin) {
                for x in margin..w.saturating_sub(margin) {
                    let i = y * w + x;
                    if wt[i] <= 0.0 {
                        continue;
                    }
                    let d = lvl.data[i];
                    let weight = cost.gradient_weight((d[1] * d[1] + d[2] * d[2]) as f64);
                    let _ = weight;
                    points.push((x as f64, y as f64, id[i] / wt[i]));
                }
            }
            levels.push(points);
        }
        levels
    }

    #[test]
    fn sparse_reference_equals_the_dense_construction() {
        let settings = Settings::default();
        let cam = camera();
        let (img, depth) = render_corridor(&cam, &Se3::identity(), 1.0);
        let pyr = Pyramid::new(&img, settings.pyramid_levels);
        let mut rng = TestRng::new(4);
        // Clustered and duplicated samples, some outside the image or invalid.
        let mut samples: Vec<DepthSample> = select_pixels(&pyr, 0, 1500, SelectionSettings::default(), 2)
            .iter()
            .map(|p| DepthSample { u: p.x as f64 + rng.range(-0.6, 0.6), v: p.y as f64 + rng.range(-0.6, 0.6), idepth: 1.0 / depth[p.y * cam.width + p.x], weight: rng.range(0.5, 2.0) })
            .collect();
        samples.extend((0..200).map(|i| DepthSample { u: 100.0 + (i % 7) as f64, v: 50.0 + (i % 5) as f64, idepth: 0.3 + 0.001 * i as f64, weight: 1.0 }));
        samples.push(DepthSample { u: -3.0, v: 5.0, idepth: 1.0, weight: 1.0 });
        samples.push(DepthSample { u: 30.0, v: 5000.0, idepth: 1.0, weight: 1.0 });
        samples.push(DepthSample { u: 30.0, v: 50.0, idepth: f64::NAN, weight: 1.0 });
        samples.push(DepthSample { u: 31.0, v: 50.0, idepth: 0.5, weight: 0.0 });
        let cost = RobustCost::default();
        let sparse = TrackingReference::new(&pyr, &cam, &samples, AffineBrightness::default(), 1.0, &cost).unwrap();
        let dense = dense_reference(&pyr, &samples, &cost);
        assert_eq!(sparse.levels.len(), dense.len());
        for (l, (s, d)) in sparse.levels.iter().zip(&dense).enumerate() {
            assert_eq!(s.len(), d.len(), "level {l}");
            assert!(s.len() > 50, "level {l} has {} points", s.len());
            for (a, b) in s.iter().zip(d) {
                assert_eq!((a.u, a.v), (b.0, b.1), "level {l}");
                assert!((a.idepth - b.2).abs() <= 1e-12 * b.2, "level {l}: {} vs {}", a.idepth, b.2);
            }
        }
    }

    /// The eight-lane single-precision accumulation against the per-point double-precision
    /// definition, at several poses (points leaving the image, saturated residuals, a brightness
    /// change, clipped target pixels) and on every level: same terms and saturation counts, and H, g and the energy
    /// within single-precision rounding.
    #[test]
    fn lane_accumulation_matches_the_per_point_definition() {
        if !lanes::available() {
            return;
        }
        let settings = Settings::default();
        let (reference, cam) = reference(&settings, 1.0);
        let tracker = FrameTracker::new(&settings, reference);
        let moved = pose_at(Vector3::new(0.15, -0.05, 0.4), 2.0);
        let (img, _) = render_corridor(&cam, &moved, 1.2);
        let plain = Pyramid::new(&img, settings.pyramid_levels);
        // The same frame with its brighter pixels taken as clipped (left out).
        let clipped = plain.clone().with_clipping(150.0);
        // (Not the identity: there the reference points on the margin project exactly onto it,
        // and rounding decides on which side.)
        let poses = [pose_at(Vector3::new(0.01, 0.0, 0.02), 0.3), moved, pose_at(Vector3::new(-0.3, 0.1, 0.2), -6.0)];
        for (i, (pose, frame)) in poses.iter().flat_map(|p| [(p, &plain), (p, &clipped)]).enumerate() {
            for level in 0..tracker.reference.level_count() {
                // Without saturation the sums agree to single-precision rounding; with a low
                // cutoff a residual at the cutoff may round to either side of it, which moves
                // its whole term between the sums, hence the looser bounds.
                for (affine, cutoff, tol) in [(AffineBrightness::default(), 1e4, 1e-4), (AffineBrightness::new(0.15, 4.0), 1e4, 1e-4), (AffineBrightness::default(), settings.tracker_cutoff, 5e-3), (AffineBrightness::new(0.15, 4.0), 5.0, 5e-3)] {
                    let a = tracker.accumulate(&frame, level, pose, affine, 1.0, cutoff);
                    let b = tracker.accumulate_points(&frame, level, &tracker.level_problem(level, pose, affine, 1.0, cutoff));
                    let what = format!("pose {i} level {level} cutoff {cutoff}");
                    assert!(b.terms > 20, "{what}: {} terms", b.terms);
                    // A point at the very border may round to the other side of it.
                    assert!(a.terms.abs_diff(b.terms) <= 2 + b.terms / 500, "{what}: terms {} vs {}", a.terms, b.terms);
                    assert!(a.saturated.abs_diff(b.saturated) <= 2 + b.terms / 500, "{what}: saturated {} vs {}", a.saturated, b.saturated);
                    assert!((a.energy - b.energy).abs() < tol * b.energy, "{what}: energy {} vs {}", a.energy, b.energy);
                    let (dh, dg) = ((a.hessian - b.hessian).abs().max() / b.hessian.abs().max(), (a.gradient - b.gradient).abs().max() / b.gradient.abs().max());
                    assert!(dh < tol && dg < 10.0 * tol, "{what}: H differs by {dh:.2e}, g by {dg:.2e} (relative to their largest entries)");
                    assert_eq!(a.hessian, a.hessian.transpose());
                }
            }
        }
    }

    #[test]
    fn tracks_ten_frames_from_constant_motion() {
        let settings = Settings::default();
        let (reference, cam) = reference(&settings, 1.0);
        assert_eq!(reference.level_count(), 4);
        let tracker = FrameTracker::new(&settings, reference);
        let positions: Vec<Vector3<f64>> = (0..=10).map(|i| Vector3::new(0.02 * i as f64, -0.01 * i as f64, 0.25 * i as f64)).collect();
        let gts: Vec<Se3> = (0..=10).map(|i| pose_at(positions[i], 0.5 * i as f64)).collect();
        let mut estimates = vec![Se3::identity()];
        let mut last_rmse = None;
        for i in 1..=10 {
            let (img, _) = render_corridor(&cam, &gts[i], 1.0);
            let pyr = Pyramid::new(&img, 5);
            let last = estimates[i - 1];
            let motion = if i >= 2 { last * estimates[i - 2].inverse() } else { Se3::identity() };
            let hyps = hypotheses(&MotionHistory { last_to_ref: last, last_motion: motion }, None, 0.02);
            let res = tracker.track(&pyr, &hyps, AffineBrightness::default(), 1.0, last_rmse).unwrap();
            assert!(!res.lost, "frame {i} lost");
            let (rot, trans) = errors(&res.alignment.pose, &gts[i]);
            let step = (positions[i] - positions[i - 1]).norm();
            assert!(rot < 0.1, "frame {i}: rotation error {rot}°");
            assert!(trans < 0.01 * step, "frame {i}: translation error {trans} m for a {step} m step");
            last_rmse = Some(res.alignment.rmse[0]);
            estimates.push(res.alignment.pose);
        }
    }

    #[test]
    fn estimates_an_exposure_change() {
        let settings = Settings::default();
        let (reference, cam) = reference(&settings, 0.6);
        let tracker = FrameTracker::new(&settings, reference);
        let gt = pose_at(Vector3::new(0.0, 0.0, 0.3), 1.0);
        let (img, _) = render_corridor(&cam, &gt, 0.6 * 1.6);
        let pyr = Pyramid::new(&img, 5);
        let res = tracker.track(&pyr, &[Se3::identity()], AffineBrightness::default(), 1.0, None).unwrap();
        assert!(!res.lost);
        let (rot, trans) = errors(&res.alignment.pose, &gt);
        assert!(rot < 0.1 && trans < 0.003, "rotation {rot}°, translation {trans} m");
        let a = res.alignment.affine.a;
        let b = res.alignment.affine.b;
        // Bilinear interpolation of the target softens its contrast slightly, which the affine
        // scale absorbs: require the gain within 6 % and the transfer of mid-grey within 2 levels.
        assert!((a.exp() / 1.6 - 1.0).abs() < 0.06, "affine a = {a} (b = {b}), expected ln 1.6");
        let mid = 80.0;
        let predicted = a.exp() * mid + b;
        assert!((predicted - 1.6 * mid).abs() < 2.0, "transfer of {mid}: {predicted}");
    }

    /// An exposure jump that clips a large part of the target (the gain carries many pixels
    /// past 255): with clipped samples left out, the gain and the pose come out right; taking the
    /// clipped values as they are biases the gain (the brightest pixels look darker than the
    /// affine model predicts) and with it the pose.
    #[test]
    fn clipped_pixels_do_not_bias_an_exposure_jump() {
        let settings = Settings::default();
        let cam = camera();
        let (img0, depth) = render_corridor(&cam, &Se3::identity(), 1.0);
        let gt = pose_at(Vector3::new(0.0, 0.0, 0.3), 1.0);
        let gain = 2.2;
        let (img1, _) = render_corridor(&cam, &gt, gain);
        let clipped = img1.data.iter().filter(|&&v| v >= 250.0).count() as f64 / img1.data.len() as f64;
        assert!(clipped > 0.1, "only {:.1} % of the target is clipped", 100.0 * clipped);
        let run = |clipping: f64| {
            let pyr0 = Pyramid::new(&img0, settings.pyramid_levels).with_clipping(clipping);
            let sel = select_pixels(&pyr0, 0, 2000, SelectionSettings::default(), 1);
            let samples: Vec<DepthSample> = sel.iter().map(|p| DepthSample { u: p.x as f64, v: p.y as f64, idepth: 1.0 / depth[p.y * cam.width + p.x], weight: 1.0 }).collect();
            let reference = TrackingReference::new(&pyr0, &cam, &samples, AffineBrightness::default(), 1.0, &RobustCost::default()).unwrap();
            let tracker = FrameTracker::new(&settings, reference);
            let pyr1 = Pyramid::new(&img1, 5).with_clipping(clipping);
            let res = tracker.track(&pyr1, &[Se3::identity()], AffineBrightness::default(), 1.0, None).unwrap();
            assert!(!res.lost);
            let (rot, trans) = errors(&res.alignment.pose, &gt);
            (rot, trans, (res.alignment.affine.a.exp() / gain - 1.0).abs())
        };
        let (rot, trans, gain_error) = run(250.0);
        let (rot_kept, trans_kept, gain_error_kept) = run(f64::INFINITY);
        assert!(rot < 0.1 && trans < 0.003, "rotation {rot}°, translation {trans} m");
        // Bilinear interpolation softens the target's contrast a little (see above).
        assert!(gain_error < 0.08, "gain off by {:.1} %", 100.0 * gain_error);
        // (Measured: gain 82 % off, translation 15 mm against 0.4 mm.)
        assert!(gain_error_kept > 0.3 && trans_kept > 5.0 * trans, "clipped samples kept: gain off by {:.1} %, translation {trans_kept} m ({rot_kept}°)", 100.0 * gain_error_kept);
    }

    #[test]
    fn a_good_prior_converges_where_identity_fails() {
        let settings = Settings::default();
        let (reference, cam) = reference(&settings, 1.0);
        let tracker = FrameTracker::new(&settings, reference);
        let mut identity_failures = 0;
        for (k, &(fwd, yaw)) in [(1.2, 9.0), (0.8, -12.0), (1.5, 6.0)].iter().enumerate() {
            let gt = pose_at(Vector3::new(0.1, 0.0, fwd), yaw);
            let (img, _) = render_corridor(&cam, &gt, 1.0);
            let pyr = Pyramid::new(&img, 5);
            // Prior off by 3° of rotation and 30 % of the translation.
            let off = Se3::new(So3::exp(&Vector3::new(0.0, 3f64.to_radians(), 0.0)), gt.translation * 0.3);
            let prior = off * gt;
            let with_prior = tracker.track(&pyr, &[prior], AffineBrightness::default(), 1.0, None).unwrap();
            let (rot, trans) = errors(&with_prior.alignment.pose, &gt);
            assert!(!with_prior.lost && rot < 0.1 && trans < 0.01 * fwd, "case {k}: prior gave {rot}°, {trans} m");
            let from_identity = tracker.track(&pyr, &[Se3::identity()], AffineBrightness::default(), 1.0, None).unwrap();
            let (rot, trans) = errors(&from_identity.alignment.pose, &gt);
            if from_identity.lost || rot > 0.1 || trans > 0.01 * fwd {
                identity_failures += 1;
            }
        }
        assert!(identity_failures >= 1, "identity converged on every case: the test is too easy");
    }

    #[test]
    fn a_cross_checked_start_replaces_a_good_one_only_when_clearly_better() {
        let settings = Settings::default();
        let (reference, cam) = reference(&settings, 1.0);
        let tracker = FrameTracker::new(&settings, reference);
        let gt = pose_at(Vector3::new(0.05, 0.0, 0.6), 4.0);
        let (img, _) = render_corridor(&cam, &gt, 1.0);
        let pyr = Pyramid::new(&img, 5);
        let a = AffineBrightness::default();
        let nudge = |deg: f64, m: f64| Se3::new(So3::exp(&Vector3::new(0.0, deg.to_radians(), 0.0)), Vector3::new(m, 0.0, 0.0)) * gt;
        // Two starts in the same basin reach the same minimum, the second a hair lower: without a
        // margin it takes over, with one the first is kept.
        let starts = [nudge(0.0, 0.0), nudge(2.0, 0.05)];
        let switched = tracker.track_at_least(&pyr, &starts, 2, 1.0, a, 1.0, None).unwrap();
        let kept = tracker.track_at_least(&pyr, &starts, 2, 0.97, a, 1.0, None).unwrap();
        assert_eq!((switched.hypothesis, kept.hypothesis, kept.tried), (1, 0, 2));
        let tie = (kept.alignment.rmse[0] - switched.alignment.rmse[0]) / switched.alignment.rmse[0];
        assert!((0.0..1e-3).contains(&tie), "not a near tie: {tie}");
        // A first start far off (12°, 40 cm) ends in a worse minimum: the second one, clearly
        // better, replaces it.
        let first = tracker.track(&pyr, &[nudge(0.3, 0.003)], a, 1.0, None).unwrap();
        let loose = Some(first.alignment.rmse[0] * 4.0);
        let wrong = tracker.track_at_least(&pyr, &[nudge(12.0, 0.4), nudge(0.3, 0.003)], 2, 0.97, a, 1.0, loose).unwrap();
        let (rot, trans) = errors(&wrong.alignment.pose, &gt);
        assert_eq!(wrong.hypothesis, 1);
        assert!(rot < 0.1 && trans < 0.01, "the second start converged: {rot}°, {trans} m");
    }

    #[test]
    fn a_frame_of_noise_is_lost() {
        let settings = Settings::default();
        let (reference, cam) = reference(&settings, 1.0);
        let tracker = FrameTracker::new(&settings, reference);
        let mut rng = TestRng::new(3);
        let data: Vec<f32> = (0..cam.width * cam.height).map(|_| rng.range(0.0, 255.0) as f32).collect();
        let noise = Image::new(cam.width, cam.height, data).unwrap();
        let pyr = Pyramid::new(&noise, 5);
        let hyps = hypotheses(&MotionHistory { last_to_ref: Se3::identity(), last_motion: Se3::identity() }, None, 0.02);
        let res = tracker.track(&pyr, &hyps, AffineBrightness::default(), 1.0, Some(3.0)).unwrap();
        assert!(res.lost, "noise frame tracked with RMSE {:?}", res.alignment.rmse);
        assert_eq!(res.tried, 31);
    }

    #[test]
    fn results_do_not_depend_on_threads() {
        let (reference, cam) = reference(&Settings::default(), 1.0);
        let gt = pose_at(Vector3::new(0.05, 0.0, 0.4), 2.0);
        let (img, _) = render_corridor(&cam, &gt, 1.0);
        let pyr = Pyramid::new(&img, 5);
        let run = |threads: usize| {
            let s = Settings { threads, ..Settings::default() };
            let t = FrameTracker::new(&s, reference.clone());
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads.max(1)).build().unwrap();
            pool.install(|| t.track(&pyr, &[Se3::identity()], AffineBrightness::default(), 1.0, None).unwrap())
        };
        let a = run(1);
        let b = run(2);
        assert_eq!(a.alignment.pose.matrix(), b.alignment.pose.matrix());
        assert_eq!(a.alignment.rmse, b.alignment.rmse);
    }
}
