//! Immature points: depth candidates traced along epipolar lines until they are ready to become
//! active points of the window (DSO paper, section 3.2 "Candidate Point Tracking" and
//! "Candidate Point Activation").
//!
//! A candidate starts with an unknown inverse depth, an interval `[ρ_min, ρ_max]` that begins as
//! `[0, ∞)`. Every new frame is searched along the segment of the epipolar line that the interval
//! maps to: a discrete search in one-pixel steps for the position of least photometric energy
//! (the 8-pixel pattern, rotated into the target), then a few Gauss-Newton steps along the line.
//! The match is accepted when it is distinctive (the second-best energy, away from the best, is
//! several times larger), and the interval shrinks to the positions within the match's expected
//! error. Once the interval is small, the point is *activated*: its inverse depth is optimized
//! against every keyframe of the window and it joins the bundle adjustment.

use nalgebra::{Matrix3, Vector3};

use crate::camera::PinholeCamera;
use crate::geometry::Se3;
use crate::image::ImageLevel;
use crate::residual::{center_jacobian, patch_moments, BrightnessTransfer, HostPatch, PairProjection, RobustCost, PATTERN8};

mod lanes;

/// Margin in pixels that traced positions keep from the border.
const TRACE_MARGIN: f64 = 4.0;

/// Outcome of the last trace of a candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TraceStatus {
    /// Never traced.
    Uninitialized,
    /// Found a distinctive match; the interval was updated.
    Good,
    /// The interval already maps to less than the slack: nothing to gain.
    Skipped,
    /// The epipolar line runs along an edge: a match would not shrink the interval.
    BadCondition,
    /// The search segment left the image.
    OutOfBounds,
    /// No position matched well enough.
    Outlier,
}

/// Tracing parameters (DSO's defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceSettings {
    /// Discrete search step in pixels.
    pub step: f64,
    /// Most steps of the discrete search (longer segments are sampled more coarsely).
    pub max_steps: usize,
    /// Longest search segment when ρ_max is unknown, as a fraction of (width + height).
    pub max_search_fraction: f64,
    /// Intervals mapping to less than this many pixels are not searched again.
    pub slack_interval: f64,
    /// A search must promise to shrink the interval by this factor.
    pub min_improvement: f64,
    /// Gauss-Newton refinements along the line after the discrete search.
    pub gauss_newton_steps: usize,
    /// Positions within this many steps of the best do not count as second best.
    pub second_best_radius: usize,
    /// Energy per pattern pixel above which a match is an outlier (DSO: 12²).
    pub outlier_energy_per_pixel: f64,
}

impl TraceSettings {
    /// The tracing parameters of the odometry's [`Settings`](crate::settings::Settings).
    pub fn from_settings(s: &crate::settings::Settings) -> Self {
        TraceSettings {
            step: s.trace_step,
            max_steps: s.trace_max_steps,
            max_search_fraction: s.trace_max_search,
            slack_interval: s.trace_slack_interval,
            min_improvement: s.trace_min_improvement,
            gauss_newton_steps: s.trace_gauss_newton_steps,
            second_best_radius: 2,
            outlier_energy_per_pixel: s.trace_outlier_energy,
        }
    }
}

impl Default for TraceSettings {
    fn default() -> Self {
        TraceSettings {
            step: 1.0,
            max_steps: 99,
            max_search_fraction: 0.027,
            slack_interval: 1.5,
            min_improvement: 2.0,
            gauss_newton_steps: 3,
            second_best_radius: 2,
            outlier_energy_per_pixel: 144.0,
        }
    }
}

/// A host → target pair prepared for tracing every candidate of the host in one frame: the
/// projection `x = K R K⁻¹ (u, v, 1)ᵀ + K t ρ` and the pattern as it appears in the target
/// (rotated and scaled by the in-plane part of `K R K⁻¹`), computed once per pair and frame.
#[derive(Debug, Clone, Copy)]
pub struct TraceProjection {
    pub camera: PinholeCamera,
    krki: Matrix3<f64>,
    kt: Vector3<f64>,
    offsets: [[f64; 2]; 8],
    /// The largest |offset| component: a search position this far inside the image has every
    /// pattern pixel inside.
    reach: f64,
}

impl TraceProjection {
    /// From `T_th` (host into target coordinates) and the camera.
    pub fn new(t_th: &Se3, camera: &PinholeCamera) -> Self {
        let k = camera.k();
        let k_inv = Matrix3::new(1.0 / camera.fx, 0.0, -camera.cx / camera.fx, 0.0, 1.0 / camera.fy, -camera.cy / camera.fy, 0.0, 0.0, 1.0);
        let krki = k * t_th.rotation.matrix() * k_inv;
        let mut offsets = [[0.0f64; 2]; 8];
        for (i, o) in PATTERN8.iter().enumerate() {
            let (ox, oy) = (o[0] as f64, o[1] as f64);
            offsets[i] = [krki[(0, 0)] * ox + krki[(0, 1)] * oy, krki[(1, 0)] * ox + krki[(1, 1)] * oy];
        }
        let reach = offsets.iter().flat_map(|o| [o[0].abs(), o[1].abs()]).fold(0.0, f64::max);
        TraceProjection { camera: *camera, krki, kt: k * t_th.translation, offsets, reach }
    }
}

/// One candidate's epipolar search in a target: what the photometric energy of its pattern at
/// a position of the line needs.
pub(crate) struct LineSearch<'a> {
    target: &'a ImageLevel,
    /// The pattern as it appears in the target.
    offsets: &'a [[f64; 2]; 8],
    /// Host intensities brought into the target's brightness.
    predicted: [f64; 8],
    weight: [f64; 8],
    cost: RobustCost,
    /// Positions in `[lo, hi_u) × [lo, hi_v)` have every pattern pixel inside the level.
    lo: f64,
    hi_u: f64,
    hi_v: f64,
}

impl LineSearch<'_> {
    /// The pattern's energy with its centre at (x, y): the definition, pixel by pixel, 10¹⁰ if a
    /// pattern pixel is outside.
    fn energy_at(&self, x: f64, y: f64) -> f64 {
        let (offsets, target) = (self.offsets, self.target);
        let mut e = 0.0;
        if x >= self.lo && y >= self.lo && x < self.hi_u && y < self.hi_v {
            // Every pattern pixel is inside: no per-pixel checks, the intensity alone.
            let us: [f64; 8] = std::array::from_fn(|i| x + offsets[i][0]);
            let vs: [f64; 8] = std::array::from_fn(|i| y + offsets[i][1]);
            let values = target.intensities8_unchecked(&us, &vs);
            for i in 0..8 {
                e += self.cost.energy(values[i] as f64 - self.predicted[i], self.weight[i]);
            }
            return e;
        }
        for i in 0..8 {
            match target.sample(x + offsets[i][0], y + offsets[i][1]) {
                Some(v) => e += self.cost.energy(v[0] - self.predicted[i], self.weight[i]),
                None => return 1e10,
            }
        }
        e
    }

    /// `out[i]` = the energy at `start + dir·min(i·step, t_max)`, the discrete search's steps;
    /// four steps at a time in lanes where the CPU has AVX2 (the same values bit for bit).
    fn energies_along(&self, start: (f64, f64), dir: (f64, f64), step: f64, t_max: f64, out: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if lanes::supports(self.target) {
            // SAFETY: `supports` checked the CPU and the level.
            unsafe { lanes::energies_along(self, start, dir, step, t_max, out) };
            return;
        }
        for (i, e) in out.iter_mut().enumerate() {
            let t = (i as f64 * step).min(t_max);
            *e = self.energy_at(start.0 + dir.0 * t, start.1 + dir.1 * t);
        }
    }
}

/// A candidate point hosted in a keyframe.
#[derive(Debug, Clone)]
pub struct ImmaturePoint {
    /// Host keyframe id.
    pub host: usize,
    pub u: f64,
    pub v: f64,
    /// Block size that selected it (1, 2 or 4): coarser picks are spread more widely on
    /// activation.
    pub kind: u8,
    pub patch: HostPatch,
    /// Structure tensor of the host pattern's gradients, `[Σgx², Σgxgy, Σgy²]`, which predicts
    /// how well a match along a direction is determined.
    pub gradient_tensor: [f64; 3],
    pub idepth_min: f64,
    /// `f64::INFINITY` until the first successful trace.
    pub idepth_max: f64,
    /// Second-best over best energy of the last good trace.
    pub quality: f64,
    pub status: TraceStatus,
    /// Pixel length of the last good trace's uncertainty.
    pub pixel_interval: f64,
    /// Consecutive outlier traces; two mean the candidate is dropped.
    pub outlier_count: u32,
}

impl ImmaturePoint {
    /// A candidate at host pixel (u, v), or `None` if its pattern does not fit in the image.
    pub fn new(host: usize, host_image: &ImageLevel, u: f64, v: f64, kind: u8, cost: &RobustCost) -> Option<Self> {
        let patch = HostPatch::new(host_image, u, v, &PATTERN8, cost)?;
        let mut tensor = [0.0; 3];
        for o in &PATTERN8 {
            let s = host_image.sample(u + o[0] as f64, v + o[1] as f64)?;
            tensor[0] += s[1] * s[1];
            tensor[1] += s[1] * s[2];
            tensor[2] += s[2] * s[2];
        }
        Some(ImmaturePoint {
            host,
            u,
            v,
            kind,
            patch,
            gradient_tensor: tensor,
            idepth_min: 0.0,
            idepth_max: f64::INFINITY,
            quality: 10_000.0,
            status: TraceStatus::Uninitialized,
            pixel_interval: f64::INFINITY,
            outlier_count: 0,
        })
    }

    /// The middle of the interval (a usable estimate once traced).
    pub fn idepth_estimate(&self) -> f64 {
        if self.idepth_max.is_finite() {
            0.5 * (self.idepth_min + self.idepth_max)
        } else {
            f64::NAN
        }
    }

    /// Dropped: two outlier traces in a row, or out of bounds.
    pub fn is_dead(&self) -> bool {
        self.outlier_count >= 2 || self.status == TraceStatus::OutOfBounds
    }

    /// Ready for activation (DSO: a good or skipped last trace, a short pixel interval and a
    /// distinctive match).
    pub fn can_activate(&self, max_pixel_interval: f64, min_quality: f64) -> bool {
        matches!(self.status, TraceStatus::Good | TraceStatus::Skipped)
            && self.pixel_interval < max_pixel_interval
            && self.quality > min_quality
            && self.idepth_max.is_finite()
            && self.idepth_min + self.idepth_max > 0.0
    }

    /// Search the epipolar segment in a target frame (`pair`: the host → target projection).
    pub fn trace(&mut self, target: &ImageLevel, pair: &TraceProjection, transfer: &BrightnessTransfer, cost: &RobustCost, s: &TraceSettings) -> TraceStatus {
        let status = self.trace_inner(target, pair, transfer, cost, s);
        if status != TraceStatus::Skipped && status != TraceStatus::BadCondition {
            self.status = status;
        }
        if status == TraceStatus::Outlier {
            self.outlier_count += 1;
        } else if status == TraceStatus::Good {
            self.outlier_count = 0;
        }
        status
    }

    fn trace_inner(&mut self, target: &ImageLevel, pair: &TraceProjection, transfer: &BrightnessTransfer, cost: &RobustCost, s: &TraceSettings) -> TraceStatus {
        let cam = &pair.camera;
        // Homogeneous target pixel of depth ρ: (pr + kt·ρ), dehomogenized.
        let pr: Vector3<f64> = pair.krki * Vector3::new(self.u, self.v, 1.0);
        let kt: Vector3<f64> = pair.kt;
        let project = |rho: f64| -> Option<(f64, f64)> {
            let h = pr + kt * rho;
            (h.z > 1e-9).then(|| (h.x / h.z, h.y / h.z))
        };
        let Some(p_min) = project(self.idepth_min) else { return TraceStatus::OutOfBounds };
        if !cam.contains(p_min.0, p_min.1, TRACE_MARGIN) {
            return TraceStatus::OutOfBounds;
        }
        let p_max = if self.idepth_max.is_finite() {
            match project(self.idepth_max) {
                Some(p) if cam.contains(p.0, p.1, TRACE_MARGIN) => p,
                // The near end left the image or crossed the camera: search as far as allowed.
                _ => match self.open_end(&project, p_min, cam, s) {
                    Some(p) => p,
                    None => return TraceStatus::OutOfBounds,
                },
            }
        } else {
            match self.open_end(&project, p_min, cam, s) {
                Some(p) => p,
                None => return TraceStatus::OutOfBounds,
            }
        };
        let (dx, dy) = (p_max.0 - p_min.0, p_max.1 - p_min.1);
        let dist = (dx * dx + dy * dy).sqrt();
        if dist < s.slack_interval && self.idepth_max.is_finite() {
            return TraceStatus::Skipped;
        }
        let (dirx, diry) = if dist > 1e-9 { (dx / dist, dy / dist) } else { (1.0, 0.0) };
        // Expected matching error from the gradient along vs. across the line (DSO eq. (10)-ish:
        // a line along an edge cannot be matched precisely).
        let g = &self.gradient_tensor;
        let along = dirx * dirx * g[0] + 2.0 * dirx * diry * g[1] + diry * diry * g[2];
        let across = diry * diry * g[0] - 2.0 * dirx * diry * g[1] + dirx * dirx * g[2];
        let mut error_px = 0.2 + 0.2 * (along + across) / along.max(1e-9);
        if error_px * s.min_improvement > dist && self.idepth_max.is_finite() {
            return TraceStatus::BadCondition;
        }
        error_px = error_px.min(10.0);
        let search = LineSearch {
            target,
            offsets: &pair.offsets,
            predicted: std::array::from_fn(|i| transfer.apply(self.patch.intensity[i])),
            weight: std::array::from_fn(|i| self.patch.weight[i]),
            cost: *cost,
            lo: pair.reach,
            hi_u: target.width as f64 - 1.0 - pair.reach - 1e-6,
            hi_v: target.height as f64 - 1.0 - pair.reach - 1e-6,
        };
        // Discrete search.
        let mut n_steps = (dist / s.step).floor() as usize + 2;
        let mut step = s.step;
        if n_steps > s.max_steps {
            n_steps = s.max_steps;
            step = dist / (n_steps - 1) as f64;
        }
        // The energies along the segment, on the stack for the usual step counts.
        let mut on_stack = [0.0f64; 128];
        let mut on_heap = Vec::new();
        let energies: &mut [f64] = if n_steps <= on_stack.len() {
            &mut on_stack[..n_steps]
        } else {
            on_heap.resize(n_steps, 0.0);
            &mut on_heap
        };
        search.energies_along(p_min, (dirx, diry), step, dist + s.step, energies);
        let energies: &[f64] = energies;
        let (best_i, best_e) = energies.iter().enumerate().fold((0, f64::INFINITY), |b, (i, &e)| if e < b.1 { (i, e) } else { b });
        let second = energies
            .iter()
            .enumerate()
            .filter(|(i, _)| i.abs_diff(best_i) > s.second_best_radius)
            .map(|(_, &e)| e)
            .fold(f64::INFINITY, f64::min);
        let threshold = s.outlier_energy_per_pixel * 8.0;
        if best_e > threshold {
            return TraceStatus::Outlier;
        }
        self.quality = if second.is_finite() { second / best_e.max(1e-9) } else { 10_000.0 };
        // Gauss-Newton along the line.
        let mut t_best = best_i as f64 * step;
        let mut e_best = best_e;
        for _ in 0..s.gauss_newton_steps {
            let (x, y) = (p_min.0 + dirx * t_best, p_min.1 + diry * t_best);
            let (mut h, mut b) = (0.0, 0.0);
            let mut ok = true;
            for i in 0..8 {
                let Some(v) = target.sample(x + pair.offsets[i][0], y + pair.offsets[i][1]) else {
                    ok = false;
                    break;
                };
                let r = v[0] - search.predicted[i];
                let j = v[1] * dirx + v[2] * diry;
                let (_, w) = cost.evaluate(r, self.patch.weight[i]);
                h += w * j * j;
                b += w * j * r;
            }
            if !ok || h <= 1e-12 {
                break;
            }
            let delta = (-b / h).clamp(-0.5 * step.max(1.0), 0.5 * step.max(1.0));
            let t_new = t_best + delta;
            let e_new = search.energy_at(p_min.0 + dirx * t_new, p_min.1 + diry * t_new);
            if e_new < e_best {
                t_best = t_new;
                e_best = e_new;
            } else {
                break;
            }
            if delta.abs() < 0.1 {
                break;
            }
        }
        if e_best > threshold {
            return TraceStatus::Outlier;
        }
        // Interval from the positions within the expected error.
        let best = (p_min.0 + dirx * t_best, p_min.1 + diry * t_best);
        let idepth_at = |x: f64, y: f64| -> f64 {
            if dirx.abs() > diry.abs() {
                (x * pr.z - pr.x) / (kt.x - x * kt.z)
            } else {
                (y * pr.z - pr.y) / (kt.y - y * kt.z)
            }
        };
        let a = idepth_at(best.0 - error_px * dirx, best.1 - error_px * diry);
        let b = idepth_at(best.0 + error_px * dirx, best.1 + error_px * diry);
        let (lo, hi) = if a < b { (a, b) } else { (b, a) };
        if !(lo.is_finite() && hi.is_finite()) || hi <= 0.0 {
            return TraceStatus::Outlier;
        }
        self.idepth_min = lo.max(0.0);
        self.idepth_max = hi;
        self.pixel_interval = 2.0 * error_px;
        TraceStatus::Good
    }

    /// The far end of an open search segment: from `p_min` along the epipolar direction by the
    /// maximum search length, clipped to the image.
    fn open_end(&self, project: &dyn Fn(f64) -> Option<(f64, f64)>, p_min: (f64, f64), cam: &PinholeCamera, s: &TraceSettings) -> Option<(f64, f64)> {
        // Direction of growing inverse depth.
        let probe = self.idepth_min + 0.01;
        let p = project(probe)?;
        let (dx, dy) = (p.0 - p_min.0, p.1 - p_min.1);
        let n = (dx * dx + dy * dy).sqrt();
        if n < 1e-12 {
            return None; // no translation: the line is a point
        }
        let max_len = s.max_search_fraction * (cam.width + cam.height) as f64;
        let (ux, uy) = (dx / n, dy / n);
        // Clip to the image.
        let mut len = max_len;
        for (c, d, lo, hi) in [(p_min.0, ux, TRACE_MARGIN, cam.width as f64 - 1.0 - TRACE_MARGIN), (p_min.1, uy, TRACE_MARGIN, cam.height as f64 - 1.0 - TRACE_MARGIN)] {
            if d > 1e-12 {
                len = len.min((hi - c) / d);
            } else if d < -1e-12 {
                len = len.min((lo - c) / d);
            }
        }
        (len > 0.0).then(|| (p_min.0 + ux * len, p_min.1 + uy * len))
    }
}

/// One keyframe's view for activation: its image and the host → target projection (with the
/// brightness transfer).
pub struct ActivationTarget<'a> {
    pub id: usize,
    pub image: &'a ImageLevel,
    pub projection: PairProjection,
    pub energy_threshold: f64,
}

/// Result of optimizing a candidate's inverse depth before activation.
#[derive(Debug, Clone)]
pub struct ActivationResult {
    pub idepth: f64,
    pub hessian: f64,
    /// Ids of the keyframes where the point's residual was an inlier.
    pub inlier_targets: Vec<usize>,
    /// Ids where it projected inside but was an outlier.
    pub outlier_targets: Vec<usize>,
}

/// Gauss-Newton on a candidate's inverse depth against every other keyframe (DSO:
/// `optimizeImmaturePoint`), with the window's residual model (pattern moments, the pattern
/// centre's depth Jacobian). `None` if it ends up behind a camera, unconstrained, or without any
/// inlier residual.
pub fn optimize_candidate(point: &ImmaturePoint, targets: &[ActivationTarget], cost: &RobustCost, iterations: usize, min_hessian: f64) -> Option<ActivationResult> {
    let mut idepth = point.idepth_estimate();
    if !(idepth.is_finite() && idepth > 0.0) {
        return None;
    }
    let evaluate = |rho: f64| -> (f64, f64, f64, usize) {
        let (mut e, mut h, mut b, mut n) = (0.0, 0.0, 0.0, 0);
        for t in targets {
            let Ok(m) = patch_moments::<true>(&t.projection, t.image, &point.patch, rho, cost) else { continue };
            if m.energy > t.energy_threshold {
                // An outlier counts at the threshold, without gradient.
                e += t.energy_threshold;
                continue;
            }
            n += 1;
            e += m.energy;
            let d = center_jacobian(&t.projection.fej, point.patch.u, point.patch.v, rho, false).idepth;
            h += d[0] * (m.gg[0] * d[0] + m.gg[1] * d[1]) + d[1] * (m.gg[1] * d[0] + m.gg[2] * d[1]);
            b += d[0] * m.gr[0] + d[1] * m.gr[1];
        }
        (e, h, b, n)
    };
    let (mut energy, mut h, mut b, _) = evaluate(idepth);
    let mut lambda = 0.1;
    for _ in 0..iterations {
        if h <= 1e-12 {
            break;
        }
        let step = -b / (h * (1.0 + lambda));
        let new_idepth = idepth + step;
        if !(new_idepth > 0.0) {
            lambda *= 5.0;
            continue;
        }
        let (e2, h2, b2, _) = evaluate(new_idepth);
        if e2 < energy {
            idepth = new_idepth;
            energy = e2;
            h = h2;
            b = b2;
            lambda *= 0.5;
        } else {
            lambda *= 5.0;
        }
        if step.abs() < 1e-4 * idepth {
            break;
        }
    }
    if !(idepth.is_finite() && idepth > 0.0) || !(h >= min_hessian) {
        return None;
    }
    let mut inlier_targets = Vec::new();
    let mut outlier_targets = Vec::new();
    for t in targets {
        if let Ok(m) = patch_moments::<false>(&t.projection, t.image, &point.patch, idepth, cost) {
            if m.energy <= t.energy_threshold {
                inlier_targets.push(t.id);
            } else {
                outlier_targets.push(t.id);
            }
        }
    }
    if inlier_targets.is_empty() {
        return None;
    }
    Some(ActivationResult { idepth, hessian: h, inlier_targets, outlier_targets })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::So3;
    use crate::image::Pyramid;
    use crate::select::{select_pixels, SelectionSettings};
    use crate::testing::render_corridor;

    #[test]
    fn tracing_recovers_depth_and_shrinks_the_interval() {
        let cam = PinholeCamera::new(300.0, 300.0, 207.5, 159.5, 416, 320).unwrap();
        let host_pose = Se3::identity();
        let (host_img, depth) = render_corridor(&cam, &host_pose, 1.0);
        let host = Pyramid::new(&host_img, 5);
        let cost = RobustCost::default();
        let sel = select_pixels(&host, 0, 300, SelectionSettings::default(), 4);
        let mut points: Vec<ImmaturePoint> =
            sel.iter().filter_map(|p| ImmaturePoint::new(0, host.level(0), p.x as f64, p.y as f64, p.kind, &cost)).collect();
        let s = TraceSettings::default();
        // Three frames moving sideways and forward, traced in turn.
        let mut good_last = 0;
        for i in 1..=3 {
            let t_wc = Se3::new(So3::exp(&Vector3::new(0.0, 0.01 * i as f64, 0.0)), Vector3::new(0.08 * i as f64, 0.0, 0.15 * i as f64));
            let t_cw = t_wc.inverse();
            let (img, _) = render_corridor(&cam, &t_cw, 1.0);
            let target = Pyramid::new(&img, 5);
            good_last = 0;
            for p in points.iter_mut() {
                if p.trace(target.level(0), &TraceProjection::new(&(t_cw * host_pose.inverse()), &cam), &BrightnessTransfer::identity(), &cost, &s) == TraceStatus::Good {
                    good_last += 1;
                }
            }
        }
        assert!(good_last > points.len() / 3, "only {good_last} good traces of {}", points.len());
        let mut errors = Vec::new();
        for p in &points {
            if p.status == TraceStatus::Good && p.idepth_max.is_finite() {
                let truth = 1.0 / depth[p.v as usize * cam.width + p.u as usize];
                assert!(p.idepth_min <= p.idepth_max);
                errors.push(((p.idepth_estimate() - truth) / truth).abs());
            }
        }
        errors.sort_by(|a, b| a.total_cmp(b));
        let median = errors[errors.len() / 2];
        assert!(median < 0.05, "median relative inverse-depth error {median}");
    }
}
