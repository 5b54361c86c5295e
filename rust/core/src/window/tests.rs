//! Tests of the window optimizer on windows rendered from the test corridor.

use nalgebra::{DMatrix, DVector, Vector3};

use super::hessian::{linearize, linearize_points, FrameSystem};
use super::marginalize::{marginalize_keyframe, marginalize_points, remove_points, MarginalizationPrior};
use super::optimize::{add_frame_priors, total_energy};
use super::schur::{back_substitute, full_system, reduce};
use super::solve::{gauge_basis, solve_symmetric, ConditioningScales, ReducedSolver, SolverChoice};
use super::*;
use crate::geometry::{Se3, So3};
use crate::testing::{corridor_window, TestRng};

fn options() -> WindowOptions {
    WindowOptions { parallel: true, ..WindowOptions::default() }
}

/// Rotation (degrees) and relative translation errors of each keyframe relative to the first,
/// after fitting the unobservable scale.
fn pose_errors(window: &Window, gt: &[Se3]) -> Vec<(f64, f64)> {
    let e0 = window.keyframes[0].pose;
    let g0 = gt[0];
    let rel_est: Vec<Se3> = window.keyframes.iter().map(|k| k.pose * e0.inverse()).collect();
    let rel_gt: Vec<Se3> = gt.iter().map(|g| *g * g0.inverse()).collect();
    let (mut num, mut den) = (0.0, 0.0);
    for (e, g) in rel_est.iter().zip(&rel_gt).skip(1) {
        num += e.translation.dot(&g.translation);
        den += e.translation.norm_squared();
    }
    let s = num / den;
    rel_est
        .iter()
        .zip(&rel_gt)
        .skip(1)
        .map(|(e, g)| {
            let rot = (e.rotation * g.rotation.inverse()).angle().to_degrees();
            let trans = (e.translation * s - g.translation).norm() / g.translation.norm();
            (rot, trans)
        })
        .collect()
}

#[test]
fn schur_solution_equals_full_dense_solution() {
    for seed in 0..3 {
        let sc = corridor_window(4, 150, 0.05, 0.3, 0.02, seed);
        let w = &sc.window;
        let opts = options();
        let lin = linearize(w, &opts);
        let lambda = 1e-3;
        let mut priors = FrameSystem::new(w.keyframes.len(), false);
        add_frame_priors(w, &mut priors, &opts, None, true);
        let (hp, gp) = priors.to_dense();
        // Reduced path.
        let mut red = reduce(&lin, lambda, true);
        red.add_dense(&hp, &gp);
        let (hr, gr) = red.to_dense();
        let df = solve_symmetric(&hr, &(-&gr)).unwrap();
        let dp = back_substitute(&lin, lambda, &df);
        // Full dense path.
        let (mut hf, mut gf) = full_system(&lin, lambda);
        let nf = hp.nrows();
        let mut top = hf.view_mut((0, 0), (nf, nf));
        top += &hp;
        let mut gt = gf.rows_mut(0, nf);
        gt += &gp;
        let full = hf.clone().cholesky().expect("full system is positive definite").solve(&(-&gf));
        let reference = DVector::from_iterator(full.len(), df.iter().copied().chain(dp.iter().copied()));
        let rel = (&reference - &full).norm() / full.norm();
        assert!(rel < 1e-8, "seed {seed}: Schur and full solutions differ by {rel:e} (relative)");
    }
}

#[test]
fn sparse_and_dense_reduced_solves_agree() {
    let sc = corridor_window(5, 150, 0.05, 0.3, 0.02, 7);
    let w = &sc.window;
    let opts = options();
    let lin = linearize(w, &opts);
    let mut sys = reduce(&lin, 1e-3, true);
    add_frame_priors(w, &mut sys, &opts, None, true);
    let scales = ConditioningScales::default().diagonal(w.keyframes.len(), false);
    let mut dense = ReducedSolver::new(SolverChoice::Dense, 0);
    let mut sparse = ReducedSolver::new(SolverChoice::Sparse, 0);
    let a = dense.solve(&sys, &scales).unwrap();
    let b = sparse.solve(&sys, &scales).unwrap();
    assert!(sparse.last_was_sparse && !dense.last_was_sparse);
    let rel = (&a - &b).norm() / a.norm();
    assert!(rel < 1e-10, "sparse and dense differ by {rel:e}");
    // The symbolic factorization is reused for the same pattern.
    let c = sparse.solve(&sys, &scales).unwrap();
    assert_eq!(sparse.symbolic_reuses, 1);
    assert!((&b - &c).norm() == 0.0);
}

#[test]
fn optimization_recovers_poses_from_perturbed_depths_and_poses() {
    let mut sc = corridor_window(5, 500, 0.2, 1.0, 0.05, 11);
    let opts = WindowOptions { iterations: 30, ..options() };
    let before = pose_errors(&sc.window, &sc.gt);
    let mut solver = ReducedSolver::new(SolverChoice::Dense, 0);
    let report = optimize(&mut sc.window, &opts, &mut solver).unwrap();
    let after = pose_errors(&sc.window, &sc.gt);
    assert!(report.final_energy < 0.5 * report.initial_energy, "{report:?}");
    for (i, ((rb, tb), (ra, ta))) in before.iter().zip(&after).enumerate() {
        assert!(*ra < 0.05 && *ta < 0.005, "keyframe {}: before {rb:.3}° {tb:.4}, after {ra:.4}° {ta:.5}", i + 1);
    }
}

#[test]
fn optimization_is_bit_identical_across_runs_and_threads() {
    let run = |threads: usize| {
        let mut sc = corridor_window(4, 200, 0.1, 0.5, 0.03, 5);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let mut solver = ReducedSolver::new(SolverChoice::Auto, 24);
        pool.install(|| optimize(&mut sc.window, &options(), &mut solver).unwrap());
        let poses: Vec<_> = sc.window.keyframes.iter().map(|k| k.pose.matrix()).collect();
        let depths: Vec<u64> = sc.window.points.iter().map(|p| p.idepth.to_bits()).collect();
        (poses, depths)
    };
    let a = run(2);
    let b = run(2);
    let c = run(1);
    assert_eq!(a, b);
    assert_eq!(a, c);
}

/// A random symmetric positive definite matrix.
fn random_spd(n: usize, rng: &mut TestRng) -> DMatrix<f64> {
    let a = DMatrix::from_fn(n, n, |_, _| rng.range(-1.0, 1.0));
    &a * a.transpose() + DMatrix::identity(n, n) * 0.5
}

#[test]
fn marginalizing_a_frame_equals_solving_the_full_problem() {
    let mut rng = TestRng::new(3);
    let n = 3 * FRAME_DIM;
    let h = random_spd(n, &mut rng);
    let b = DVector::from_fn(n, |_, _| rng.range(-1.0, 1.0));
    let mut prior = MarginalizationPrior { ids: vec![10, 11, 12], h: h.clone(), b: b.clone(), intrinsics: false };
    // Minimizer of 2bᵀx + xᵀHx: x = −H⁻¹ b.
    let full = h.clone().cholesky().unwrap().solve(&(-&b));
    prior.marginalize_frame(11, &ConditioningScales::default());
    assert_eq!(prior.ids, vec![10, 12]);
    let reduced = prior.h.clone().cholesky().unwrap().solve(&(-&prior.b));
    let expect = DVector::from_iterator(16, full.rows(0, 8).iter().chain(full.rows(16, 8).iter()).copied());
    let err = (&reduced - &expect).norm() / expect.norm();
    assert!(err < 1e-9, "relative difference {err:e}");
}


/// Marginalize points into the prior exactly as the odometry does, but without the final
/// numerical clean-up (`MarginalizationPrior::sanitize`), so that tests see what FEJ alone gives.
fn marginalize_points_raw(window: &mut Window, indices: &[usize], options: &WindowOptions) {
    let selected: Vec<WindowPoint> = indices.iter().map(|&i| window.points[i].clone()).collect();
    let lin = linearize_points(window, &selected, options);
    let reduced = reduce(&lin, 0.0, false);
    let mut prior = std::mem::take(&mut window.prior);
    prior.absorb(window, &reduced);
    window.prior = prior;
    remove_points(window, indices);
}

/// Marginalize a keyframe without the clean-up: its points, residuals into it, then the frame.
fn marginalize_keyframe_raw(window: &mut Window, id: usize, options: &WindowOptions) {
    let hosted: Vec<usize> = window.points.iter().enumerate().filter(|(_, p)| p.host == id).map(|(i, _)| i).collect();
    marginalize_points_raw(window, &hosted, options);
    for p in &mut window.points {
        p.residuals.retain(|r| r.target != id);
    }
    let mut prior = std::mem::take(&mut window.prior);
    prior.marginalize_frame(id, &options.scales);
    window.prior = prior;
    let fi = window.index_of(id).unwrap();
    window.keyframes.remove(fi);
}

#[test]
fn marginalization_prior_is_psd_and_keeps_the_gauge_unobservable() {
    let mut sc = corridor_window(5, 300, 0.0, 0.0, 0.0, 9);
    // No anchor and no affine priors: only photometric information enters the prior.
    for k in &mut sc.window.keyframes {
        k.anchored = false;
    }
    let opts = WindowOptions { affine_prior_a: 0.0, affine_prior_b: 0.0, ..options() };
    // Move the current state away from the linearization point: with FEJ this must not make the
    // gauge observable.
    for k in sc.window.keyframes.iter_mut().skip(1) {
        k.pose = Se3::exp(&nalgebra::Vector6::new(0.01, -0.005, 0.02, 0.002, -0.001, 0.003)) * k.pose;
    }
    for p in &mut sc.window.points {
        p.idepth_hessian = 1e9;
    }
    // Marginalize a third of the points, then the oldest keyframe.
    let idx: Vec<usize> = (0..sc.window.points.len()).step_by(3).collect();
    marginalize_points_raw(&mut sc.window, &idx, &opts);
    let basis_before = gauge_basis(&sc.window);
    check_prior(&sc.window, &basis_before);
    let first = sc.window.keyframes[0].id;
    marginalize_keyframe_raw(&mut sc.window, first, &opts);
    let basis = gauge_basis(&sc.window);
    check_prior(&sc.window, &basis);
    // The odometry's own path (with the numerical clean-up) keeps the same properties.
    let second = sc.window.keyframes[0].id;
    marginalize_keyframe(&mut sc.window, second, &opts, 50.0);
    let basis = gauge_basis(&sc.window);
    check_prior(&sc.window, &basis);
}

fn check_prior(w: &Window, basis: &DMatrix<f64>) {
    let n = w.keyframes.len() * FRAME_DIM;
    assert_eq!(w.prior.h.nrows(), n);
    // Judge ranks in the conditioned coordinates, where all variables have comparable units.
    let s = ConditioningScales::default().diagonal(w.keyframes.len(), false);
    let h = DMatrix::from_fn(n, n, |i, j| s[i] * w.prior.h[(i, j)] * s[j]);
    let eig = nalgebra::SymmetricEigen::new(h.clone());
    let max = eig.eigenvalues.amax();
    let min = eig.eigenvalues.min();
    assert!(min > -1e-9 * max, "prior not PSD: min eigenvalue {min:e}, max {max:e}");
    // Energy along each (normalized) gauge direction, relative to the largest eigenvalue.
    for c in 0..7 {
        let v = basis.column(c).component_div(&s).normalize();
        let e = v.dot(&(&h * &v));
        assert!(e < 1e-9 * max, "gauge direction {c} has energy {e:e} (max eigenvalue {max:e})");
    }
    // Everything else is observable, except the common brightness offsets (a shared a and b
    // change nothing without affine priors).
    let informative = eig.eigenvalues.iter().filter(|&&l| l > 1e-7 * max).count();
    assert_eq!(informative, n - 7 - 2, "eigenvalues: {:?}", eig.eigenvalues);
}

#[test]
fn energy_is_invariant_along_the_gauge() {
    let sc = corridor_window(4, 200, 0.05, 0.3, 0.02, 2);
    let opts = WindowOptions { affine_prior_a: 0.0, affine_prior_b: 0.0, anchor_prior: 0.0, ..options() };
    let e0 = total_energy(&sc.window, &opts);
    // A change of world frame and scale: T_kw → T_kw · G⁻¹ with translations scaled, and depths
    // scaled with them.
    let g = Se3::new(So3::exp(&Vector3::new(0.1, -0.2, 0.05)), Vector3::new(0.5, 0.1, -0.3));
    let s = 1.7;
    let mut w = sc.window.clone();
    for k in &mut w.keyframes {
        let t = k.pose * g.inverse();
        k.pose = Se3::new(t.rotation, t.translation * s);
        k.pose_fej = k.pose;
    }
    for p in &mut w.points {
        p.idepth /= s;
    }
    let e1 = total_energy(&w, &opts);
    assert!((e1 - e0).abs() < 1e-6 * e0, "{e0} vs {e1}");
}

#[test]
fn without_fej_marginalization_makes_the_gauge_observable() {
    // The negative control of the test above: linearizing later marginalizations at a moved
    // state (instead of each frame's first estimate) leaks information into the gauge.
    let mut sc = corridor_window(4, 300, 0.0, 0.0, 0.0, 9);
    for k in &mut sc.window.keyframes {
        k.anchored = false;
    }
    let opts = WindowOptions { affine_prior_a: 0.0, affine_prior_b: 0.0, ..options() };
    let idx: Vec<usize> = (0..sc.window.points.len()).step_by(3).collect();
    marginalize_points_raw(&mut sc.window, &idx, &opts);
    for k in sc.window.keyframes.iter_mut().skip(1) {
        k.pose = Se3::exp(&nalgebra::Vector6::new(0.05, -0.02, 0.08, 0.02, -0.01, 0.03)) * k.pose;
        k.pose_fej = k.pose; // no FEJ: relinearize at the new state
    }
    let idx: Vec<usize> = (0..sc.window.points.len()).step_by(2).collect();
    marginalize_points_raw(&mut sc.window, &idx, &opts);
    let n = sc.window.keyframes.len() * FRAME_DIM;
    let s = ConditioningScales::default().diagonal(sc.window.keyframes.len(), false);
    let h = DMatrix::from_fn(n, n, |i, j| s[i] * sc.window.prior.h[(i, j)] * s[j]);
    let max = nalgebra::SymmetricEigen::new(h.clone()).eigenvalues.amax();
    let basis = gauge_basis(&sc.window);
    let leak = (0..7)
        .map(|c| {
            let v = basis.column(c).component_div(&s).normalize();
            v.dot(&(&h * &v)) / max
        })
        .fold(0.0f64, f64::max);
    assert!(leak > 1e-6, "expected the gauge to leak without FEJ, got {leak:e}");
}

#[test]
fn the_anchor_leaves_no_trace_in_the_marginalization_prior() {
    // The anchor holds the first keyframe while it is in the window; when that keyframe is
    // marginalized, the prior must be what its photometric and affine information gives, the
    // same as for a keyframe without an anchor (folding the 1e8 weight in would condition on the
    // frame instead of marginalizing it).
    let sc = corridor_window(5, 300, 0.0, 0.0, 0.0, 9);
    let opts = options();
    assert!(opts.anchor_prior >= 1e8 && sc.window.keyframes[0].anchored);
    let marginalized = |anchored: bool| {
        let mut w = sc.window.clone();
        w.keyframes[0].anchored = anchored;
        for p in &mut w.points {
            p.idepth_hessian = 1e9;
        }
        let idx: Vec<usize> = (0..w.points.len()).step_by(4).collect();
        marginalize_points_raw(&mut w, &idx, &opts);
        let first = w.keyframes[0].id;
        marginalize_keyframe(&mut w, first, &opts, 50.0);
        w
    };
    let (with, without) = (marginalized(true), marginalized(false));
    let (a, b) = (&with.prior, &without.prior);
    assert_eq!(a.ids, b.ids);
    let n = a.h.nrows();
    let s = ConditioningScales::default().diagonal(with.keyframes.len(), false);
    let cond = |h: &DMatrix<f64>| DMatrix::from_fn(n, n, |i, j| s[i] * h[(i, j)] * s[j]);
    let (ha, hb) = (cond(&a.h), cond(&b.h));
    let scale = hb.amax();
    assert!(scale > 0.0);
    let diff = (&ha - &hb).amax();
    assert!(diff <= 1e-9 * scale, "information differs by {diff:e} (largest entry {scale:e})");
    let (ba, bb) = (a.b.component_mul(&s), b.b.component_mul(&s));
    assert!((&ba - &bb).amax() <= 1e-9 * bb.amax().max(1e-12), "{ba} vs {bb}");
}

#[test]
fn the_marginalization_weight_scales_the_points_information() {
    // Marginalized with weight k, points leave k times their information and linear term in the
    // prior (the prior's clean-up is scale-equivariant), and nothing at weight 0.
    let sc = corridor_window(5, 300, 0.0, 0.0, 0.0, 9);
    let marginalized = |weight: f64| {
        let mut w = sc.window.clone();
        for k in w.keyframes.iter_mut().skip(1) {
            k.pose = Se3::exp(&nalgebra::Vector6::new(0.01, -0.005, 0.02, 0.002, -0.001, 0.003)) * k.pose;
        }
        let idx: Vec<usize> = (0..w.points.len()).step_by(3).collect();
        let opts = WindowOptions { marginalization_weight: weight, ..options() };
        let removed = marginalize_points(&mut w, &idx, &opts);
        assert_eq!(removed.len(), idx.len());
        w.prior
    };
    let (full, half, none) = (marginalized(1.0), marginalized(0.5), marginalized(0.0));
    let scale = full.h.amax();
    assert!(scale > 0.0 && full.b.amax() > 0.0);
    assert!((&half.h * 2.0 - &full.h).amax() <= 1e-9 * scale, "information not halved");
    assert!((&half.b * 2.0 - &full.b).amax() <= 1e-9 * full.b.amax(), "linear term not halved");
    assert!(none.is_empty() && none.b.iter().all(|v| *v == 0.0));
}

#[test]
fn marginalization_forgetting_fades_the_old_prior_before_a_keyframe_leaves() {
    // With forgetting 0 the prior held before a keyframe is marginalized is dropped: the result
    // is what marginalizing that keyframe gives from an empty prior. With 1 nothing changes.
    let sc = corridor_window(5, 300, 0.0, 0.0, 0.0, 9);
    let mut base = sc.window.clone();
    for k in base.keyframes.iter_mut().skip(1) {
        k.pose = Se3::exp(&nalgebra::Vector6::new(0.01, -0.005, 0.02, 0.002, -0.001, 0.003)) * k.pose;
    }
    let idx: Vec<usize> = (0..base.points.len()).step_by(3).collect();
    marginalize_points(&mut base, &idx, &options());
    assert!(!base.prior.is_empty());
    let gone = base.keyframes[0].id;
    let after = |mut w: Window, forgetting: f64| {
        let opts = WindowOptions { marginalization_forgetting: forgetting, ..options() };
        marginalize_keyframe(&mut w, gone, &opts, 0.0);
        w.prior
    };
    let mut emptied = base.clone();
    emptied.prior = Default::default();
    let (forgotten, fresh, kept, plain) = (after(base.clone(), 0.0), after(emptied, 1.0), after(base.clone(), 1.0), after(base.clone(), 0.5));
    let scale = fresh.h.amax().max(1e-300);
    assert_eq!(forgotten.ids, fresh.ids);
    assert!((&forgotten.h - &fresh.h).amax() <= 1e-9 * scale, "forgetting 0 kept old information");
    assert!((&forgotten.b - &fresh.b).amax() <= 1e-9 * fresh.b.amax().max(1e-300));
    // Forgetting 1 keeps the old prior, 0.5 lies in between.
    let d_kept = (&kept.h - &fresh.h).amax();
    let d_half = (&plain.h - &fresh.h).amax();
    assert!(d_kept > 1e-6 * scale && d_half > 0.0 && d_half < d_kept, "{d_kept:e} {d_half:e}");
}

/// A host patch and pair of the corridor window, with the pieces the kernel needs.
fn some_residuals(w: &Window, n: usize) -> Vec<(usize, usize, usize)> {
    let mut out = Vec::new();
    for (pi, p) in w.points.iter().enumerate().step_by(37) {
        let hi = w.index_of(p.host).unwrap();
        for r in &p.residuals {
            out.push((pi, hi, w.index_of(r.target).unwrap()));
        }
        if out.len() >= n {
            break;
        }
    }
    out
}

#[test]
fn centre_jacobian_matches_finite_differences() {
    use crate::residual::center_jacobian;
    let sc = corridor_window(3, 60, 0.0, 0.3, 0.02, 5);
    let w = &sc.window;
    for (pi, hi, ti) in some_residuals(w, 20) {
        let p = &w.points[pi];
        let (h, t) = (&w.keyframes[hi], &w.keyframes[ti]);
        let rel = t.pose * h.pose.inverse();
        let project = |rel: &Se3, rho: f64, cam: &crate::camera::PinholeCamera| {
            let g = PairGeometry::new(rel, cam);
            let (u, v, _) = g.project(p.patch.u, p.patch.v, rho).unwrap();
            [u, v]
        };
        let jc = center_jacobian(&PairGeometry::new(&rel, &w.camera), p.patch.u, p.patch.v, p.idepth, true);
        let eps = 1e-6;
        for i in 0..6 {
            let mut d = nalgebra::Vector6::zeros();
            d[i] = eps;
            let (a, b) = (project(&(Se3::exp(&d) * rel), p.idepth, &w.camera), project(&(Se3::exp(&-d) * rel), p.idepth, &w.camera));
            for row in 0..2 {
                let fd = (a[row] - b[row]) / (2.0 * eps);
                assert!((fd - jc.pose[row][i]).abs() < 1e-4 * (1.0 + fd.abs()), "pose {i} row {row}: {fd} vs {}", jc.pose[row][i]);
            }
        }
        let (a, b) = (project(&rel, p.idepth + eps, &w.camera), project(&rel, p.idepth - eps, &w.camera));
        for row in 0..2 {
            let fd = (a[row] - b[row]) / (2.0 * eps);
            assert!((fd - jc.idepth[row]).abs() < 1e-4 * (1.0 + fd.abs()), "idepth row {row}: {fd} vs {}", jc.idepth[row]);
        }
        // Intrinsics act on the host ray and the target projection together.
        for j in 0..4 {
            let mut plus = w.camera;
            let mut minus = w.camera;
            let e = 1e-4;
            match j {
                0 => { plus.fx += e; minus.fx -= e; }
                1 => { plus.fy += e; minus.fy -= e; }
                2 => { plus.cx += e; minus.cx -= e; }
                _ => { plus.cy += e; minus.cy -= e; }
            }
            let (a, b) = (project(&rel, p.idepth, &plus), project(&rel, p.idepth, &minus));
            for row in 0..2 {
                let fd = (a[row] - b[row]) / (2.0 * e);
                assert!((fd - jc.intrinsics[row][j]).abs() < 1e-4 * (1.0 + fd.abs()), "intrinsic {j} row {row}: {fd} vs {}", jc.intrinsics[row][j]);
            }
        }
    }
}

#[test]
fn residual_moments_give_the_normal_equations_of_the_shared_jacobian() {
    // The moments of a patch (summed over its pixels) must give exactly Σ_k w_k J_kᵀ J_k with
    // J_k = g_kᵀ D (D: the pattern centre's geometric Jacobian) and the per-pixel brightness
    // derivatives, for the relative pose, both affine pairs, the intrinsics and the depth.
    use super::hessian::{add_residual, PairMatrix, PairVector};
    use crate::residual::{center_jacobian, evaluate_patch, patch_moments, PairProjection, RobustCost};
    let mut sc = corridor_window(3, 60, 0.05, 0.3, 0.02, 8);
    sc.window.keyframes[1].affine = AffineBrightness::new(0.1, 3.0);
    let w = &sc.window;
    let cost = RobustCost::default();
    for (pi, hi, ti) in some_residuals(w, 20) {
        let p = &w.points[pi];
        let (h, t) = (&w.keyframes[hi], &w.keyframes[ti]);
        let geom = PairGeometry::new(&(t.pose * h.pose.inverse()), &w.camera);
        let transfer = BrightnessTransfer::new(h.affine, h.exposure, t.affine, t.exposure);
        let target = t.pyramid.level(0);
        let pair = PairProjection::new(&geom, &geom, transfer, 2.0);
        let (Ok(m), Ok(exact)) = (patch_moments::<true>(&pair, target, &p.patch, p.idepth, &cost), evaluate_patch::<_, true>(&geom, target, &p.patch, p.idepth, &transfer, 2.0)) else {
            continue;
        };
        assert!((m.energy - exact.energy(&cost)).abs() < 1e-9 * (1.0 + m.energy), "energy {} vs {}", m.energy, exact.energy(&cost));
        let jc = center_jacobian(&geom, p.patch.u, p.patch.v, p.idepth, true);
        let mut block = (PairMatrix::zeros(), PairVector::zeros());
        let (mut coupling, mut hpp, mut gp) = (PairVector::zeros(), 0.0, 0.0);
        add_residual(&mut block, &mut coupling, &mut hpp, &mut gp, &m, &jc, true);
        // Dense reference from the per-pixel residuals and gradients.
        let (mut h_ref, mut g_ref, mut c_ref, mut hpp_ref, mut gp_ref) = (PairMatrix::zeros(), PairVector::zeros(), PairVector::zeros(), 0.0, 0.0);
        for k in 0..exact.len {
            let px = &exact.pixels[k];
            let (_, wk) = cost.evaluate(px.residual, px.weight);
            let g = px.gradient;
            let geo = |d: [[f64; 6]; 2], i: usize| g[0] * d[0][i] + g[1] * d[1][i];
            let sh = transfer.scale * px.host_centered;
            let mut j = PairVector::zeros();
            for i in 0..6 {
                j[i] = geo(jc.pose, i);
            }
            j[6] = sh;
            j[7] = transfer.scale;
            j[8] = -sh;
            j[9] = -1.0;
            for i in 0..4 {
                j[10 + i] = g[0] * jc.intrinsics[0][i] + g[1] * jc.intrinsics[1][i];
            }
            let jr = g[0] * jc.idepth[0] + g[1] * jc.idepth[1];
            h_ref += j * j.transpose() * wk;
            g_ref += j * (wk * px.residual);
            c_ref += j * (wk * jr);
            hpp_ref += wk * jr * jr;
            gp_ref += wk * jr * px.residual;
        }
        let upper = |m: &PairMatrix| PairMatrix::from_fn(|r, c| if r <= c { m[(r, c)] } else { 0.0 });
        let scale = h_ref.amax().max(1.0);
        assert!((upper(&block.0) - upper(&h_ref)).amax() < 1e-9 * scale, "H differs by {:e}", (upper(&block.0) - upper(&h_ref)).amax());
        assert!((block.1 - g_ref).amax() < 1e-9 * g_ref.amax().max(1.0));
        assert!((coupling - c_ref).amax() < 1e-9 * c_ref.amax().max(1.0));
        assert!((hpp - hpp_ref).abs() < 1e-9 * hpp_ref.max(1.0) && (gp - gp_ref).abs() < 1e-9 * gp_ref.abs().max(1.0));
    }
}

/// The classifying linearization (the optimizer's first, at a new keyframe) equals classifying
/// every residual from an energy pass and then linearizing: the same states, bit for bit the
/// same system and energy. The window starts with stale states (some inliers marked outlier or
/// out of bounds) and thresholds tight enough that a few residuals are outliers.
#[test]
fn classifying_linearization_equals_energy_pass_then_linearization() {
    use super::hessian::{linearize_classifying, residual_energies};
    let mut scene = corridor_window(5, 150, 0.05, 0.3, 0.02, 3);
    let opts = options();
    let energies = residual_energies(&scene.window, &opts);
    let mut sorted: Vec<f64> = energies.iter().flatten().copied().collect();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let tight = sorted[sorted.len() * 9 / 10];
    for (i, kf) in scene.window.keyframes.iter_mut().enumerate() {
        kf.energy_threshold = if i == 2 { f64::INFINITY } else { tight };
    }
    let mut rng = TestRng::new(5);
    for p in &mut scene.window.points {
        for r in &mut p.residuals {
            r.state = match (rng.range(0.0, 1.0) * 3.0) as usize {
                0 => ResidualState::Outlier,
                1 => ResidualState::OutOfBounds,
                _ => ResidualState::Inlier,
            };
        }
    }
    let mut reference = scene.window.clone();
    reference.apply_residual_energies(&residual_energies(&reference, &opts));
    let expected = linearize(&reference, &opts);
    let outliers = reference.points.iter().flat_map(|p| &p.residuals).filter(|r| r.state == ResidualState::Outlier).count();
    assert!(outliers > 20, "the thresholds should make outliers ({outliers})");
    let got = linearize_classifying(&scene.window, &opts);
    let mut classified = scene.window.clone();
    classified.apply_residual_energies(&got.residual_energies);
    for (a, b) in classified.points.iter().zip(&reference.points) {
        assert_eq!(a.residuals, b.residuals);
    }
    assert_eq!(got.energy.to_bits(), expected.energy.to_bits());
    assert_eq!(got.pixels, expected.pixels);
    let ((ha, ga), (hb, gb)) = (got.frames.to_dense(), expected.frames.to_dense());
    assert_eq!(ha, hb);
    assert_eq!(ga, gb);
}
