//! Photometric refinement of a loop's similarity, and how sure it is.
//!
//! The geometric check ([`super::verify`]) fits `S_qc` to descriptor matches between pixels the
//! two keyframes selected on their own: the "same" point is often a neighbouring pixel, so each
//! match is off by a pixel or two and the similarity inherits that. Here the similarity is
//! refined the way the tracker aligns a frame (DSO paper eq. 4 with single-pixel residuals):
//! every map point of each keyframe, with its inverse depth, is carried into the other keyframe's
//! image and its intensity compared after an affine brightness fit, Huber-weighted, coarse to fine
//! on the places' stored images (level 1, and level 2 made from it).
//!
//! One direction alone cannot see the scale: carrying the query's points into the candidate
//! constrains `S_qc⁻¹` only up to the size of the query's map. The candidate's points carried
//! into the query constrain it in the candidate's units, so both directions together fix all
//! seven degrees of freedom.
//!
//! **Jacobians** (left increment `S_qc ← exp(δ) S_qc`, `δ = (ρ, ω, σ)`):
//! - candidate point `X` into the query: `Y = S_qc X`, `∂Y/∂δ = [I, −[Y]×, Y]`;
//! - query point `X` into the candidate: `Z = S_qc⁻¹ X` becomes `S_qc⁻¹ exp(−δ) X`, so
//!   `∂Z/∂δ = −s R⁻¹ [I, −[X]×, X]` with `S_qc⁻¹ = (s, R⁻¹, ·)`.
//!
//! The Gauss–Newton Hessian at the solution, divided by the residuals' variance, is the
//! information of `δ` ([`AlignedLoop::information`]): the pose graph weighs the loop by it.

use nalgebra::{Matrix2x3, SMatrix, Vector3};

use super::place::Place;
use crate::camera::PinholeCamera;
use crate::geometry::{hat, Matrix7, Sim3, Vector7};
use crate::residual::Huber;

/// Huber threshold of a residual, in grey levels (DSO's).
const HUBER: Huber = Huber(9.0);

/// A place's stored image at one resolution: intensities and bilinear sampling in level-0 pixels.
struct AlignLevel {
    width: usize,
    height: usize,
    /// Level-0 pixels per pixel of this level.
    factor: f64,
    data: Vec<f32>,
}

impl AlignLevel {
    fn of_place(place: &Place) -> Self {
        AlignLevel { width: place.width, height: place.height, factor: 2.0, data: place.image.iter().map(|&v| v as f32).collect() }
    }

    /// The next coarser level, each pixel the mean of a 2×2 block.
    fn halved(&self) -> Self {
        let (w, h) = (self.width / 2, self.height / 2);
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let at = |xx: usize, yy: usize| self.data[yy * self.width + xx];
                data.push(0.25 * (at(2 * x, 2 * y) + at(2 * x + 1, 2 * y) + at(2 * x, 2 * y + 1) + at(2 * x + 1, 2 * y + 1)));
            }
        }
        AlignLevel { width: w, height: h, factor: 2.0 * self.factor, data }
    }

    fn bilinear(&self, x: f64, y: f64) -> f64 {
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let at = |xx: usize, yy: usize| self.data[yy * self.width + xx] as f64;
        (1.0 - fy) * ((1.0 - fx) * at(x0, y0) + fx * at(x0 + 1, y0)) + fy * ((1.0 - fx) * at(x0, y0 + 1) + fx * at(x0 + 1, y0 + 1))
    }

    /// Intensity and its gradient per level-0 pixel at level-0 pixel `(u, v)`, or `None` within
    /// two pixels of the border (the central differences need a neighbour on each side).
    fn sample(&self, u: f64, v: f64) -> Option<(f64, f64, f64)> {
        let (x, y) = ((u + 0.5) / self.factor - 0.5, (v + 0.5) / self.factor - 0.5);
        if !(x >= 1.0 && y >= 1.0 && x < (self.width - 2) as f64 && y < (self.height - 2) as f64) {
            return None;
        }
        let i = self.bilinear(x, y);
        let gx = 0.5 * (self.bilinear(x + 1.0, y) - self.bilinear(x - 1.0, y)) / self.factor;
        let gy = 0.5 * (self.bilinear(x, y + 1.0) - self.bilinear(x, y - 1.0)) / self.factor;
        Some((i, gx, gy))
    }
}

/// One direction's points: 3-D in the host camera and their intensity in the host image.
struct Carried<'a> {
    points: Vec<Vector3<f64>>,
    reference: Vec<f64>,
    target: &'a AlignLevel,
    /// `true` for the candidate's points carried into the query (`Y = S_qc X`).
    forward: bool,
}

impl Carried<'_> {
    fn new<'a>(host: &Place, host_level: &AlignLevel, target: &'a AlignLevel, camera: &PinholeCamera, forward: bool) -> Carried<'a> {
        let mut points = Vec::with_capacity(host.features.len());
        let mut reference = Vec::with_capacity(host.features.len());
        for (k, f) in host.features.iter().enumerate() {
            if let Some((i, _, _)) = host_level.sample(f.pixel[0], f.pixel[1]) {
                points.push(host.point(k, camera));
                reference.push(i);
            }
        }
        Carried { points, reference, target, forward }
    }

    /// Where host point `x` lands in the target under `s_qc` (level-0 pixel), with the pixel's
    /// Jacobian in `δ`; `None` behind the camera.
    fn project(&self, s_qc: &Sim3, s_cq: &Sim3, x: &Vector3<f64>, camera: &PinholeCamera) -> Option<(nalgebra::Vector2<f64>, SMatrix<f64, 2, 7>)> {
        let moved = if self.forward { s_qc.transform(x) } else { s_cq.transform(x) };
        if moved.z <= 1e-9 {
            return None;
        }
        let pixel = camera.project(&moved)?;
        let iz = 1.0 / moved.z;
        let d_pixel = Matrix2x3::new(
            camera.fx * iz, 0.0, -camera.fx * moved.x * iz * iz,
            0.0, camera.fy * iz, -camera.fy * moved.y * iz * iz,
        );
        // ∂X'/∂δ: [I, −[Y]×, Y] forward, −sR⁻¹[I, −[X]×, X] backward.
        let base = if self.forward { moved } else { *x };
        let mut d_point = SMatrix::<f64, 3, 7>::zeros();
        d_point.fixed_view_mut::<3, 3>(0, 0).copy_from(&nalgebra::Matrix3::identity());
        d_point.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-hat(&base)));
        d_point.fixed_view_mut::<3, 1>(0, 6).copy_from(&base);
        if !self.forward {
            d_point = -(s_cq.rotation.matrix() * s_cq.scale * d_point);
        }
        Some((pixel, d_pixel * d_point))
    }

    /// Each point's target intensity `I_target(π(X'))` under `s_qc`, its reference intensity and
    /// the target's Jacobian in `δ` (when `jacobians` is set). Points that leave the target image
    /// are skipped.
    fn sample(&self, s_qc: &Sim3, camera: &PinholeCamera, jacobians: bool, out: &mut Vec<(f64, f64, Vector7)>) {
        let s_cq = s_qc.inverse();
        for (x, &reference) in self.points.iter().zip(&self.reference) {
            let Some((p, d_pixel)) = self.project(s_qc, &s_cq, x, camera) else { continue };
            let Some((i, gx, gy)) = self.target.sample(p.x, p.y) else { continue };
            let j = if jacobians { (nalgebra::RowVector2::new(gx, gy) * d_pixel).transpose() } else { Vector7::zeros() };
            out.push((i, reference, j));
        }
    }
}

/// Weighted least-squares affine brightness `target ≈ a·reference + b` (two Huber rounds).
fn fit_affine(pairs: &[(f64, f64)]) -> (f64, f64) {
    let mut ab = (1.0, 0.0);
    for _ in 0..3 {
        let (mut sw, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for &(reference, target) in pairs {
            let w = HUBER.weight(target - ab.0 * reference - ab.1);
            sw += w;
            sx += w * reference;
            sy += w * target;
            sxx += w * reference * reference;
            sxy += w * reference * target;
        }
        if sw <= 0.0 {
            break;
        }
        let var = sxx - sx * sx / sw;
        let a = if var > 1e-9 { ((sxy - sx * sy / sw) / var).clamp(0.25, 4.0) } else { 1.0 };
        ab = (a, (sy - a * sx) / sw);
    }
    ab
}

/// The refined similarity and its information.
#[derive(Debug, Clone, Copy)]
pub struct AlignedLoop {
    pub s_qc: Sim3,
    /// Information (inverse covariance) of a left increment of `s_qc`: the Gauss–Newton Hessian
    /// over the residuals' variance.
    pub information: Matrix7,
    /// The residuals' robust RMS at the finest level, in grey levels.
    pub rms: f64,
}

/// Both directions' state at one pose (each with its own affine fit): cost and (optionally) the
/// normal equations.
struct Evaluation {
    cost: f64,
    count: usize,
    hessian: Matrix7,
    gradient: Vector7,
    weighted_square: f64,
}

fn evaluate(sets: &[Carried; 2], s_qc: &Sim3, camera: &PinholeCamera, jacobians: bool) -> Evaluation {
    let mut eval = Evaluation { cost: 0.0, count: 0, hessian: Matrix7::zeros(), gradient: Vector7::zeros(), weighted_square: 0.0 };
    let mut rows = Vec::new();
    for set in sets {
        rows.clear();
        set.sample(s_qc, camera, jacobians, &mut rows);
        let pairs: Vec<(f64, f64)> = rows.iter().map(|&(target, reference, _)| (reference, target)).collect();
        let (a, b) = fit_affine(&pairs);
        for &(target, reference, j) in &rows {
            let r = target - (a * reference + b);
            let w = HUBER.weight(r);
            eval.cost += HUBER.cost(r);
            eval.count += 1;
            eval.weighted_square += w * r * r;
            if jacobians {
                eval.hessian += j * j.transpose() * w;
                eval.gradient += j * (w * r);
            }
        }
    }
    eval
}

/// Refine `s_qc` photometrically (Levenberg–Marquardt, level 2 then level 1). `None` when too few
/// points land in the other image (the geometric estimate is then kept by the caller).
pub fn align(query: &Place, candidate: &Place, s_qc: &Sim3, camera: &PinholeCamera) -> Option<AlignedLoop> {
    let (q1, c1) = (AlignLevel::of_place(query), AlignLevel::of_place(candidate));
    let (q2, c2) = (q1.halved(), c1.halved());
    let mut s = *s_qc;
    let mut last = None;
    for (qa, ca) in [(&q2, &c2), (&q1, &c1)] {
        // Each level takes its reference intensities at its own resolution.
        let sets = [Carried::new(candidate, ca, qa, camera, true), Carried::new(query, qa, ca, camera, false)];
        let mut lambda = 1e-3;
        let mut eval = evaluate(&sets, &s, camera, true);
        for _ in 0..12 {
            if eval.count < 40 {
                return None;
            }
            let mut h = eval.hessian;
            for k in 0..7 {
                h[(k, k)] *= 1.0 + lambda;
                h[(k, k)] += 1e-9;
            }
            let Some(step) = h.cholesky().map(|c| c.solve(&(-eval.gradient))) else { break };
            let next = Sim3::exp(&step) * s;
            let trial = evaluate(&sets, &next, camera, true);
            // Compare costs per residual: the set of points inside the image may change.
            let (mean, trial_mean) = (eval.cost / eval.count as f64, trial.cost / trial.count.max(1) as f64);
            if trial.count >= 40 && trial_mean <= mean {
                // Converged at this level when a step gains less than 0.1 % of the cost.
                let small = mean - trial_mean < 1e-3 * mean;
                s = next;
                eval = trial;
                lambda = (lambda * 0.25).max(1e-6);
                if small {
                    break;
                }
            } else {
                lambda *= 8.0;
                if lambda > 1e4 {
                    break;
                }
            }
        }
        last = Some(eval);
    }
    let eval = last?;
    let variance = (eval.weighted_square / (eval.count.saturating_sub(7).max(1)) as f64).max(1e-6);
    Some(AlignedLoop { s_qc: s, information: eval.hessian / variance, rms: variance.sqrt() })
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::geometry::So3;
    use crate::loops::tests::{camera, place, pose};

    /// The query and candidate of a revisit, the candidate's map 1.25× larger and its image
    /// brighter, with the true `S_qc`.
    fn revisit() -> (Place, Place, Sim3) {
        let (t_c, t_q) = (pose(2.0, 0.0, 0.0), pose(2.3, 5.0, 0.2));
        let truth = Sim3::from_se3(&(t_q * t_c.inverse())) * Sim3::new(1.0 / 1.25, So3::identity(), Vector3::zeros());
        (place(40, &t_q, 1.0, 1.0), place(0, &t_c, 1.25, 1.2), truth)
    }

    fn error(a: &Sim3, b: &Sim3) -> (f64, f64, f64) {
        let e = (a.inverse() * *b).log();
        (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm(), e[6].abs())
    }

    #[test]
    fn pixel_jacobians_match_finite_differences() {
        let cam = camera();
        let (query, candidate, truth) = revisit();
        let (q1, c1) = (AlignLevel::of_place(&query), AlignLevel::of_place(&candidate));
        let at = Sim3::exp(&Vector7::from_column_slice(&[0.01, -0.02, 0.015, 0.004, -0.003, 0.002, 0.01])) * truth;
        for forward in [true, false] {
            let set = if forward { Carried::new(&candidate, &c1, &q1, &cam, true) } else { Carried::new(&query, &q1, &c1, &cam, false) };
            let h = 1e-6;
            for x in set.points.iter().step_by(50) {
                let (_, analytic) = set.project(&at, &at.inverse(), x, &cam).expect("in front");
                for k in 0..7 {
                    let d = Vector7::from_fn(|m, _| if m == k { h } else { 0.0 });
                    let (plus, minus) = (Sim3::exp(&d) * at, Sim3::exp(&-d) * at);
                    let p = set.project(&plus, &plus.inverse(), x, &cam).unwrap().0;
                    let m = set.project(&minus, &minus.inverse(), x, &cam).unwrap().0;
                    let numeric = (p - m) / (2.0 * h);
                    let err = (numeric - analytic.column(k)).norm();
                    assert!(err < 1e-4 * numeric.norm().max(1.0), "forward {forward}, δ[{k}]: {numeric:?} vs {:?}", analytic.column(k));
                }
            }
        }
    }

    #[test]
    fn alignment_recovers_the_similarity_from_a_coarse_start() {
        let cam = camera();
        let (query, candidate, truth) = revisit();
        // About what the descriptor matches leave: a couple of centimetres, a quarter degree, 3 % scale.
        let start = Sim3::exp(&Vector7::from_column_slice(&[0.02, -0.015, 0.03, 0.004, -0.003, 0.002, 0.03])) * truth;
        let (t0, r0, s0) = error(&start, &truth);
        let aligned = align(&query, &candidate, &start, &cam).expect("enough points land");
        let (t1, r1, s1) = error(&aligned.s_qc, &truth);
        assert!(t1 < 0.2 * t0 && r1 < 0.2 * r0 && s1 < 0.2 * s0, "translation {t0} → {t1}, rotation {r0} → {r1}, scale {s0} → {s1}");
        // The information is positive definite and says the estimate is sharp.
        let cov = aligned.information.try_inverse().expect("invertible");
        assert!((0..7).all(|k| cov[(k, k)] > 0.0 && cov[(k, k)].sqrt() < 0.01), "σ {:?}", (0..7).map(|k| cov[(k, k)].sqrt()).collect::<Vec<_>>());
        assert!(aligned.rms < 6.0, "rms {}", aligned.rms);
    }
}
