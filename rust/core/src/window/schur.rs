//! Elimination of the inverse depths by the Schur complement (DSO paper, section 2.3).
//!
//! The Hessian of the window has the structure `[[H_ff, H_fp], [H_pf, H_pp]]` where `H_pp` is
//! diagonal: every point has one inverse depth, coupled only to the frames that observe it.
//! Eliminating the depths leaves the reduced camera system
//! `(H_ff − H_fp H_pp⁻¹ H_pf) δf = −(g_f − H_fp H_pp⁻¹ g_p)`, whose size is the number of frame
//! variables, and each depth follows by back-substitution: `δρ = −(g_p + H_pf δf) / H_pp`.

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::hessian::{chunk_size, FrameSystem, Linearization, PointLinearization};
use super::{Vector8, FRAME_DIM, INTRINSICS_DIM};

/// A point's damped depth Hessian (Levenberg-Marquardt on the depths too); `None` when the
/// point carries no depth information and is left out of the step.
#[inline]
pub fn damped_hpp(p: &PointLinearization, lambda: f64) -> Option<f64> {
    let h = p.hpp * (1.0 + lambda);
    (p.pixels > 0 && h > 1e-12 && h.is_finite()).then_some(h)
}

/// Subtract one point's `H_fp H_pp⁻¹ H_pf` and `H_fp H_pp⁻¹ g_p` from a frame system.
#[inline(always)]
fn eliminate_point(sys: &mut FrameSystem, coupling: &[(usize, Vector8)], p: &PointLinearization, hpp: f64) {
    let inv = 1.0 / hpp;
    for (a, (ia, ca)) in coupling.iter().enumerate() {
        let scaled = ca * (-inv);
        for (ib, cb) in &coupling[a..] {
            // The coupling list holds each frame once: (ia, ia) is the diagonal block.
            sys.add_outer(*ia, *ib, &scaled, cb);
        }
        sys.g[*ia] -= ca * (p.gp * inv);
        if sys.intrinsics {
            sys.add_frame_intrinsics(*ia, &(ca * p.coupling_intrinsics.transpose() * (-inv)));
        }
    }
    if sys.intrinsics {
        let ci = &p.coupling_intrinsics;
        sys.add_intrinsics(&(ci * ci.transpose() * (-inv)));
        sys.g_intrinsics -= ci * (p.gp * inv);
    }
}

/// The frame system of some points' elimination alone.
#[inline(always)]
fn reduce_chunk(lin: &Linearization, points: &[PointLinearization], lambda: f64, k: usize, intrinsics: bool) -> FrameSystem {
    let mut sys = FrameSystem::new(k, intrinsics);
    for p in points {
        if let Some(h) = damped_hpp(p, lambda) {
            eliminate_point(&mut sys, lin.coupling(p), p, h);
        }
    }
    sys
}

/// The reduced camera system: the linearization's frame system with every point eliminated
/// (points damped by `lambda`). Parallel over fixed chunks, reduced in order.
pub fn reduce(lin: &Linearization, lambda: f64, parallel: bool) -> FrameSystem {
    let chunk = chunk_size(lin.points.len());
    let (k, intr) = (lin.frames.frames, lin.frames.intrinsics);
    let part = |points: &[PointLinearization]| crate::wide!(reduce_chunk(lin, points, lambda, k, intr));
    let parts: Vec<FrameSystem> = if parallel && lin.points.len() > chunk {
        lin.points.par_chunks(chunk).map(part).collect()
    } else {
        lin.points.chunks(chunk).map(part).collect()
    };
    let mut out = lin.frames.clone();
    for p in &parts {
        out.merge(p);
    }
    out
}

/// Depth increments from a frame increment `delta` (the solution of the reduced system).
pub fn back_substitute(lin: &Linearization, lambda: f64, delta: &DVector<f64>) -> Vec<f64> {
    let c0 = lin.frames.frames * FRAME_DIM;
    lin.points
        .iter()
        .map(|p| {
            let Some(h) = damped_hpp(p, lambda) else { return 0.0 };
            let mut coupled = p.gp;
            for (i, c) in lin.coupling(p) {
                coupled += c.dot(&delta.fixed_rows::<FRAME_DIM>(i * FRAME_DIM));
            }
            if lin.frames.intrinsics {
                coupled += p.coupling_intrinsics.dot(&delta.fixed_rows::<INTRINSICS_DIM>(c0));
            }
            -coupled / h
        })
        .collect()
}

/// The full system over frames and depths, `[[H_ff, H_fp], [H_pf, H_pp]]` and `[g_f; g_p]`,
/// assembled densely: the reference the Schur path is tested against.
pub fn full_system(lin: &Linearization, lambda: f64) -> (DMatrix<f64>, DVector<f64>) {
    let (hf, gf) = lin.frames.to_dense();
    let nf = hf.nrows();
    let np = lin.points.len();
    let mut h = DMatrix::zeros(nf + np, nf + np);
    let mut g = DVector::zeros(nf + np);
    h.view_mut((0, 0), (nf, nf)).copy_from(&hf);
    g.rows_mut(0, nf).copy_from(&gf);
    let c0 = lin.frames.frames * FRAME_DIM;
    for (j, p) in lin.points.iter().enumerate() {
        let col = nf + j;
        match damped_hpp(p, lambda) {
            Some(hpp) => h[(col, col)] = hpp,
            None => {
                h[(col, col)] = 1.0; // a point without information: δρ = 0
                continue;
            }
        }
        g[col] = p.gp;
        for (i, c) in lin.coupling(p) {
            for r in 0..FRAME_DIM {
                h[(i * FRAME_DIM + r, col)] += c[r];
                h[(col, i * FRAME_DIM + r)] += c[r];
            }
        }
        if lin.frames.intrinsics {
            for r in 0..INTRINSICS_DIM {
                h[(c0 + r, col)] += p.coupling_intrinsics[r];
                h[(col, c0 + r)] += p.coupling_intrinsics[r];
            }
        }
    }
    (h, g)
}
