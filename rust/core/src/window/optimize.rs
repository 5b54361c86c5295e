//! Levenberg-Marquardt over the window: linearize, eliminate the depths, solve the reduced
//! camera system, back-substitute, and accept the step only if the total energy went down.

use nalgebra::{DVector, Vector6};

use super::hessian::{linearize, linearize_classifying, photometric_energy, FrameSystem};
use super::schur::{back_substitute, reduce};
use super::solve::{gauge_basis, project_out_gauge, ConditioningScales, ReducedSolver, SolverChoice};
use super::{Window, FRAME_DIM, MIN_IDEPTH};
use crate::error::Result;
use crate::geometry::Se3;
use crate::residual::AffineBrightness;

/// Options of the window optimizer (built from [`crate::Settings`] by the odometry).
#[derive(Debug, Clone, PartialEq)]
pub struct WindowOptions {
    pub huber_threshold: f64,
    pub gradient_weight_c: f64,
    /// Gauss-Newton iterations (at most; fewer when converged).
    pub iterations: usize,
    /// Initial Levenberg-Marquardt λ (multiplies the diagonal: `H_ii (1 + λ)`).
    pub lambda_initial: f64,
    /// Weight of the prior pulling each keyframe's affine a toward 0.
    pub affine_prior_a: f64,
    /// Weight of the prior pulling each keyframe's affine b toward 0.
    pub affine_prior_b: f64,
    /// Weight of the prior holding an anchored keyframe's pose at its linearization point.
    pub anchor_prior: f64,
    /// Project steps off the 7-DoF gauge null space.
    pub project_gauge: bool,
    pub scales: ConditioningScales,
    pub solver: SolverChoice,
    /// With `SolverChoice::Auto`: the sparse solver from this many keyframes on.
    pub sparse_min_frames: usize,
    /// Converged when the largest conditioned frame increment is below this …
    pub convergence_frames: f64,
    /// … and the RMS relative inverse-depth increment below this.
    pub convergence_depths: f64,
    /// Also converged when a step changes the total energy by less than this fraction (up or
    /// down): the rest is below what the linearization resolves, and each further attempt costs
    /// a pass over every residual.
    pub convergence_energy: f64,
    /// Accumulate in parallel (results do not depend on it).
    pub parallel: bool,
    /// Before optimizing, classify every residual as inlier, outlier or out of bounds by its
    /// energy at the current state and the keyframes' thresholds (in the first linearization,
    /// see [`super::hessian::linearize_classifying`]), and store those states in the window.
    pub classify_residuals: bool,
    /// Factor on the information (and linear term) of the points marginalized into the prior
    /// (1 = as linearized; 0 = the prior keeps no point information).
    pub marginalization_weight: f64,
    /// Factor on the prior before each keyframe's marginalization (1: none fades).
    pub marginalization_forgetting: f64,
}

impl Default for WindowOptions {
    fn default() -> Self {
        WindowOptions {
            huber_threshold: 9.0,
            gradient_weight_c: 50.0,
            iterations: 6,
            lambda_initial: 1e-4,
            affine_prior_a: 1e3,
            affine_prior_b: 1.0,
            anchor_prior: 1e8,
            project_gauge: true,
            scales: ConditioningScales::default(),
            solver: SolverChoice::Auto,
            sparse_min_frames: 24,
            convergence_frames: 1e-4,
            convergence_depths: 1e-3,
            convergence_energy: 1e-3,
            parallel: true,
            classify_residuals: false,
            marginalization_weight: 1.0,
            marginalization_forgetting: 1.0,
        }
    }
}

/// What an optimization did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OptimizationReport {
    pub iterations: usize,
    pub accepted: usize,
    pub initial_energy: f64,
    pub final_energy: f64,
    /// RMSE per residual pixel at the end (photometric part only).
    pub rmse: f64,
    pub pixels: usize,
    pub converged: bool,
    pub used_sparse: bool,
    /// The Levenberg-Marquardt λ the next iteration would start from (a caller that runs the
    /// optimizer one iteration at a time passes it back as `lambda_initial`).
    pub lambda: f64,
    /// The energy of every residual at the final state, in window order (see
    /// [`super::hessian::Linearization::residual_energies`]); empty when nothing was optimized.
    pub residual_energies: Vec<Option<f64>>,
}

/// Add the per-frame priors: weak affine priors toward 0 on every keyframe and, with `anchor`,
/// the strong pose prior of an anchored keyframe. With `only`, just that keyframe's.
pub(crate) fn add_frame_priors(window: &Window, sys: &mut FrameSystem, options: &WindowOptions, only: Option<usize>, anchor: bool) {
    for (i, kf) in window.keyframes.iter().enumerate() {
        if only.is_some_and(|o| o != i) {
            continue;
        }
        let mut h = super::Matrix8::zeros();
        let mut g = super::Vector8::zeros();
        h[(6, 6)] = options.affine_prior_a;
        h[(7, 7)] = options.affine_prior_b;
        g[6] = options.affine_prior_a * kf.affine.a;
        g[7] = options.affine_prior_b * kf.affine.b;
        if anchor && kf.anchored {
            let d: Vector6<f64> = (kf.pose * kf.pose_fej.inverse()).log();
            for k in 0..6 {
                h[(k, k)] += options.anchor_prior;
                g[k] += options.anchor_prior * d[k];
            }
        }
        sys.add_block(i, i, &h);
        sys.g[i] += g;
    }
}

/// Energy of the per-frame priors.
fn frame_prior_energy(window: &Window, options: &WindowOptions) -> f64 {
    window
        .keyframes
        .iter()
        .map(|kf| {
            let mut e = options.affine_prior_a * kf.affine.a * kf.affine.a + options.affine_prior_b * kf.affine.b * kf.affine.b;
            if kf.anchored {
                e += options.anchor_prior * (kf.pose * kf.pose_fej.inverse()).log().norm_squared();
            }
            e
        })
        .sum()
}

/// Total energy: photometric, frame priors and marginalization prior.
pub fn total_energy(window: &Window, options: &WindowOptions) -> f64 {
    photometric_energy(window, options) + frame_prior_energy(window, options) + window.prior.energy(window)
}

/// The state the optimizer changes, for rolling back a rejected step.
struct Backup {
    poses: Vec<(Se3, AffineBrightness)>,
    idepths: Vec<f64>,
    camera: crate::camera::PinholeCamera,
}

fn backup(window: &Window) -> Backup {
    Backup {
        poses: window.keyframes.iter().map(|k| (k.pose, k.affine)).collect(),
        idepths: window.points.iter().map(|p| p.idepth).collect(),
        camera: window.camera,
    }
}

fn restore(window: &mut Window, b: &Backup) {
    for (k, (p, a)) in window.keyframes.iter_mut().zip(&b.poses) {
        k.pose = *p;
        k.affine = *a;
    }
    for (p, d) in window.points.iter_mut().zip(&b.idepths) {
        p.idepth = *d;
    }
    window.camera = b.camera;
}

fn apply_step(window: &mut Window, delta: &DVector<f64>, depth_steps: &[f64]) {
    for (i, k) in window.keyframes.iter_mut().enumerate() {
        let o = i * FRAME_DIM;
        let xi = Vector6::new(delta[o], delta[o + 1], delta[o + 2], delta[o + 3], delta[o + 4], delta[o + 5]);
        k.pose = Se3::exp(&xi) * k.pose;
        k.affine.a += delta[o + 6];
        k.affine.b += delta[o + 7];
    }
    for (p, d) in window.points.iter_mut().zip(depth_steps) {
        // Inverse depths stay positive: a point does not cross the camera plane in one step.
        p.idepth = (p.idepth + d).max(p.idepth * 0.25).max(MIN_IDEPTH);
    }
    if window.optimize_intrinsics {
        let o = window.keyframes.len() * FRAME_DIM;
        window.camera.fx += delta[o];
        window.camera.fy += delta[o + 1];
        window.camera.cx += delta[o + 2];
        window.camera.cy += delta[o + 3];
    }
}

/// Optimize the window in place.
///
/// Levenberg-Marquardt in which every evaluation is a linearization: the energy of a step comes
/// from linearizing at the new state, which, when the step is accepted, is also the next
/// iteration's system (one pass over the residuals per iteration, as in DSO).
pub fn optimize(window: &mut Window, options: &WindowOptions, solver: &mut ReducedSolver) -> Result<OptimizationReport> {
    let mut report = OptimizationReport::default();
    if window.keyframes.len() < 2 || window.points.is_empty() {
        report.initial_energy = total_energy(window, options);
        report.final_energy = report.initial_energy;
        return Ok(report);
    }
    solver.choice = options.solver;
    solver.sparse_min_frames = options.sparse_min_frames;
    let scales = options.scales.diagonal(window.keyframes.len(), window.optimize_intrinsics);
    let basis = gauge_basis(window);
    let mut lin = if options.classify_residuals {
        let lin = linearize_classifying(window, options);
        window.apply_residual_energies(&lin.residual_energies);
        lin
    } else {
        linearize(window, options)
    };
    let non_photometric = |w: &Window| frame_prior_energy(w, options) + w.prior.energy(w);
    let mut energy = lin.energy + non_photometric(window);
    report.initial_energy = energy;
    let mut lambda = options.lambda_initial;
    for _ in 0..options.iterations {
        report.iterations += 1;
        let mut accepted = false;
        let mut small_step = false;
        for _attempt in 0..6 {
            let mut sys = reduce(&lin, lambda, options.parallel);
            add_frame_priors(window, &mut sys, options, None, true);
            window.prior.add_to(window, &mut sys);
            for i in 0..sys.frames {
                let mut b = sys.block(i, i);
                for d in 0..FRAME_DIM {
                    b[(d, d)] = b[(d, d)] * lambda + 1e-12;
                }
                let mut diag = super::Matrix8::zeros();
                diag.set_diagonal(&b.diagonal());
                sys.add_block(i, i, &diag);
            }
            let Ok(mut delta) = solver.solve(&sys, &scales) else {
                lambda *= 10.0;
                continue;
            };
            report.used_sparse = solver.last_was_sparse;
            if options.project_gauge {
                delta = project_out_gauge(&delta, &basis, &scales);
            }
            let depth_steps = back_substitute(&lin, lambda, &delta);
            if delta.iter().chain(depth_steps.iter()).any(|v| !v.is_finite()) {
                lambda *= 10.0;
                continue;
            }
            let saved = backup(window);
            apply_step(window, &delta, &depth_steps);
            let new_lin = linearize(window, options);
            let new_energy = new_lin.energy + non_photometric(window);
            let frame_step = delta.component_div(&scales).amax();
            let depth_rms = {
                let (mut s, mut n) = (0.0, 0usize);
                for (p, d) in window.points.iter().zip(&depth_steps) {
                    if *d != 0.0 {
                        s += (d / p.idepth).powi(2);
                        n += 1;
                    }
                }
                if n > 0 { (s / n as f64).sqrt() } else { 0.0 }
            };
            let flat = (new_energy - energy).abs() < options.convergence_energy * energy.abs();
            small_step = (frame_step < options.convergence_frames && depth_rms < options.convergence_depths) || flat;
            if new_energy.is_finite() && new_energy <= energy {
                energy = new_energy;
                lin = new_lin;
                lambda = (lambda * 0.25).max(1e-10);
                accepted = true;
                report.accepted += 1;
                break;
            }
            restore(window, &saved);
            lambda *= 10.0;
            if small_step {
                break;
            }
        }
        if !accepted || small_step {
            report.converged = small_step;
            break;
        }
    }
    report.final_energy = energy;
    report.lambda = lambda;
    // `lin` is the linearization at the final state: each point's depth information there is
    // what activation, outlier and marginalization decisions look at.
    for (p, l) in window.points.iter_mut().zip(&lin.points) {
        p.idepth_hessian = l.hpp;
    }
    report.pixels = lin.pixels;
    report.rmse = (lin.energy / lin.pixels.max(1) as f64).sqrt();
    report.residual_energies = lin.residual_energies;
    Ok(report)
}
