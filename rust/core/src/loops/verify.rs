//! Checking a loop candidate before it may touch the trajectory.
//!
//! A false loop bends the whole map, which is worse than no loop, so a candidate must pass three
//! independent tests:
//!
//! 1. **Descriptor matches**: mutual nearest neighbours in Hamming distance that also pass the
//!    ratio test (the second best is clearly worse).
//! 2. **Geometry**: both keyframes know each match's depth, so a match is a 3D–3D pair. RANSAC
//!    on minimal sets of three (Umeyama's closed-form similarity) finds the Sim(3) `S_qc` (the
//!    candidate's camera to the query's) that most matches agree with, where agreeing means
//!    reprojecting within a few pixels *in both images*; the similarity is then refined on the
//!    reprojection errors. It needs many inliers, spread over the image (a small cluster can be
//!    a repeated texture).
//! 3. **Photometry**: every map point of the query (matched or not) is carried into the candidate
//!    by `S_qc⁻¹` and its intensity compared after an affine brightness fit, as the tracker's
//!    residuals do. A right loop explains the image (small residuals against the intensities'
//!    own spread); a wrong one does not.

use nalgebra::{Matrix3, Vector3};

use super::align::align;
use super::place::Place;
use crate::camera::PinholeCamera;
use crate::geometry::{Matrix7, Sim3, So3, Vector7};

/// Thresholds of [`verify`].
#[derive(Debug, Clone, Copy)]
pub struct VerifyOptions {
    /// Largest Hamming distance of a match (of 256 bits).
    pub max_distance: u32,
    /// Best / second-best distance ratio of a match.
    pub ratio: f64,
    /// Reprojection error of an inlier (level-0 pixels, in each image).
    pub inlier_pixels: f64,
    pub min_inliers: usize,
    /// Inliers among the matches.
    pub min_inlier_fraction: f64,
    /// Standard deviation of the inliers' pixels, as a fraction of the image's width and height.
    pub min_spread: f64,
    /// Robust photometric residual / the intensities' robust spread, at most.
    pub max_photometric_ratio: f64,
    pub ransac_iterations: usize,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        VerifyOptions {
            max_distance: 64,
            ratio: 0.8,
            inlier_pixels: 3.0,
            min_inliers: 30,
            min_inlier_fraction: 0.3,
            min_spread: 0.1,
            max_photometric_ratio: 0.5,
            ransac_iterations: 400,
        }
    }
}

/// A verified loop: the candidate keyframe and `S_qc`, with the evidence.
#[derive(Debug, Clone, Copy)]
pub struct VerifiedLoop {
    pub query: usize,
    pub candidate: usize,
    /// Candidate camera → query camera.
    pub s_qc: Sim3,
    pub matches: usize,
    pub inliers: usize,
    pub photometric_ratio: f64,
    /// Information of a left increment of `s_qc` from the photometric refinement
    /// ([`super::align`]); `None` when it did not run.
    pub information: Option<Matrix7>,
}

impl VerifiedLoop {
    /// The information of the pose graph's loop residual `log(S_qc⁻¹ S_q S_c⁻¹)`: a left error
    /// `ε` of the measurement appears in it as `−Ad(S_qc⁻¹) ε`, so `Λ_r = Ad(S_qc)ᵀ Λ_ε Ad(S_qc)`.
    pub fn edge_information(&self) -> Option<Matrix7> {
        self.information.map(|lambda| {
            let ad = self.s_qc.adjoint();
            ad.transpose() * lambda * ad
        })
    }
}

/// Why a candidate was refused (for diagnostics and tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    FewMatches(usize),
    FewInliers { matches: usize, inliers: usize },
    Clustered { spread: f64 },
    Photometry { ratio: f64 },
}

/// Mutual nearest-neighbour matches `(query feature, candidate feature)` passing the ratio test.
pub fn match_features(query: &Place, candidate: &Place, options: &VerifyOptions) -> Vec<(usize, usize)> {
    // The scans below are the loop closer's hottest loop.
    let (qd, cd) = (&query.descriptors, &candidate.descriptors);
    let mut out = Vec::new();
    if cd.is_empty() {
        return out;
    }
    for i in 0..qd.len() {
        let (j, d1, d2) = cd.nearest(qd.row(i));
        if d1 > options.max_distance || (d1 as f64) > options.ratio * d2 as f64 {
            continue;
        }
        if qd.nearest(cd.row(j)).0 == i {
            out.push((i, j));
        }
    }
    out
}

/// Umeyama's least-squares similarity `y ≈ s R x + t`, or `None` when degenerate.
pub fn umeyama(x: &[Vector3<f64>], y: &[Vector3<f64>]) -> Option<Sim3> {
    let n = x.len();
    if n < 3 || y.len() != n {
        return None;
    }
    let mx = x.iter().sum::<Vector3<f64>>() / n as f64;
    let my = y.iter().sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    let mut var_x = 0.0;
    for (a, b) in x.iter().zip(y) {
        cov += (b - my) * (a - mx).transpose();
        var_x += (a - mx).norm_squared();
    }
    cov /= n as f64;
    var_x /= n as f64;
    if var_x < 1e-18 {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u.determinant() * v_t.determinant()) < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * v_t;
    let s = (svd.singular_values[0] * d[(0, 0)] + svd.singular_values[1] * d[(1, 1)] + svd.singular_values[2] * d[(2, 2)]) / var_x;
    if !(s > 0.0 && s.is_finite()) {
        return None;
    }
    let rotation = So3::from_matrix(&r).ok()?;
    Some(Sim3::new(s, rotation, my - rotation.rotate(&mx) * s))
}

/// Squared reprojection errors of a match under `s_qc` in the query and in the candidate
/// (pixels²), or `None` when either point lands behind its camera.
fn reprojection(s_qc: &Sim3, s_cq: &Sim3, xq: &Vector3<f64>, xc: &Vector3<f64>, pq: [f64; 2], pc: [f64; 2], camera: &PinholeCamera) -> Option<(f64, f64)> {
    let in_q = camera.project(&s_qc.transform(xc))?;
    let in_c = camera.project(&s_cq.transform(xq))?;
    let square = |dx: f64, dy: f64| dx * dx + dy * dy;
    Some((square(in_q.x - pq[0], in_q.y - pq[1]), square(in_c.x - pc[0], in_c.y - pc[1])))
}

struct Correspondences {
    xq: Vec<Vector3<f64>>,
    xc: Vec<Vector3<f64>>,
    pq: Vec<[f64; 2]>,
    pc: Vec<[f64; 2]>,
}

impl Correspondences {
    fn inliers(&self, s: &Sim3, camera: &PinholeCamera, pixels: f64) -> Vec<usize> {
        let s_inv = s.inverse();
        (0..self.xq.len())
            .filter(|&k| {
                reprojection(s, &s_inv, &self.xq[k], &self.xc[k], self.pq[k], self.pc[k], camera).is_some_and(|(a, b)| a < pixels * pixels && b < pixels * pixels)
            })
            .collect()
    }

    /// Sum of squared (Huber-capped) reprojection errors of `set` in both images.
    fn cost(&self, s: &Sim3, set: &[usize], camera: &PinholeCamera, cap: f64) -> f64 {
        let s_inv = s.inverse();
        set.iter()
            .map(|&k| match reprojection(s, &s_inv, &self.xq[k], &self.xc[k], self.pq[k], self.pc[k], camera) {
                Some((a, b)) => a.min(cap * cap) + b.min(cap * cap),
                None => 2.0 * cap * cap,
            })
            .sum()
    }

    /// Gauss–Newton on the reprojection errors (numerical Jacobian in the left Sim(3)
    /// increment), keeping only steps that lower the cost.
    fn refine(&self, mut s: Sim3, set: &[usize], camera: &PinholeCamera, cap: f64) -> Sim3 {
        let residuals = |s: &Sim3| -> Vec<f64> {
            let mut r = Vec::with_capacity(set.len() * 4);
            let s_inv = s.inverse();
            for &k in set {
                let a = camera.project(&s.transform(&self.xc[k]));
                let b = camera.project(&s_inv.transform(&self.xq[k]));
                match (a, b) {
                    (Some(a), Some(b)) => {
                        r.extend([a.x - self.pq[k][0], a.y - self.pq[k][1], b.x - self.pc[k][0], b.y - self.pc[k][1]]);
                    }
                    _ => r.extend([0.0; 4]),
                }
            }
            r
        };
        let mut cost = self.cost(&s, set, camera, cap);
        for _ in 0..8 {
            let r0 = residuals(&s);
            let h = 1e-6;
            let mut jtj = nalgebra::SMatrix::<f64, 7, 7>::zeros();
            let mut jtr = Vector7::zeros();
            let cols: Vec<Vec<f64>> = (0..7)
                .map(|k| {
                    let d = Vector7::from_fn(|m, _| if m == k { h } else { 0.0 });
                    residuals(&(Sim3::exp(&d) * s)).iter().zip(&r0).map(|(a, b)| (a - b) / h).collect()
                })
                .collect();
            for row in 0..r0.len() {
                // Huber weights: large errors do not steer the refinement.
                let w = if r0[row].abs() > cap { cap / r0[row].abs() } else { 1.0 };
                for a in 0..7 {
                    jtr[a] += w * cols[a][row] * r0[row];
                    for b in 0..7 {
                        jtj[(a, b)] += w * cols[a][row] * cols[b][row];
                    }
                }
            }
            for k in 0..7 {
                jtj[(k, k)] *= 1.0 + 1e-3;
                jtj[(k, k)] += 1e-9;
            }
            let Some(step) = jtj.cholesky().map(|c| c.solve(&(-jtr))) else { break };
            let next = Sim3::exp(&step) * s;
            let next_cost = self.cost(&next, set, camera, cap);
            if !(next_cost < cost) {
                break;
            }
            let done = cost - next_cost < 1e-6 * cost;
            s = next;
            cost = next_cost;
            if done {
                break;
            }
        }
        s
    }
}

/// Robust photometric agreement of `query`'s points carried into `candidate` by `s_qc⁻¹`:
/// the median absolute residual after an affine brightness fit, over the median absolute
/// deviation of the query's intensities. `None` when too few points land in the candidate.
pub fn photometric_ratio(query: &Place, candidate: &Place, s_qc: &Sim3, camera: &PinholeCamera) -> Option<f64> {
    let s_cq = s_qc.inverse();
    let mut pairs = Vec::new();
    for (k, f) in query.features.iter().enumerate() {
        let Some(iq) = query.intensity_at(f.pixel[0], f.pixel[1]) else { continue };
        let Some(p) = camera.project(&s_cq.transform(&query.point(k, camera))) else { continue };
        let Some(ic) = candidate.intensity_at(p.x, p.y) else { continue };
        pairs.push((ic, iq));
    }
    if pairs.len() < 20 {
        return None;
    }
    let median = |mut v: Vec<f64>| -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    // Affine fit iq ≈ a·ic + b by least squares, refit on the better half (robust to occlusion).
    let fit = |set: &[(f64, f64)]| -> (f64, f64) {
        let n = set.len() as f64;
        let (sx, sy) = set.iter().fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
        let (mx, my) = (sx / n, sy / n);
        let (sxx, sxy) = set.iter().fold((0.0, 0.0), |(a, b), (x, y)| (a + (x - mx) * (x - mx), b + (x - mx) * (y - my)));
        let a = if sxx > 1e-9 { (sxy / sxx).clamp(0.25, 4.0) } else { 1.0 };
        (a, my - a * mx)
    };
    let (a, b) = fit(&pairs);
    let res: Vec<f64> = pairs.iter().map(|(x, y)| (y - a * x - b).abs()).collect();
    let cut = median(res.clone());
    let better: Vec<(f64, f64)> = pairs.iter().zip(&res).filter(|(_, r)| **r <= cut).map(|(p, _)| *p).collect();
    let (a, b) = if better.len() >= 10 { fit(&better) } else { (a, b) };
    let residual = median(pairs.iter().map(|(x, y)| (y - a * x - b).abs()).collect());
    let mid = median(pairs.iter().map(|p| p.1).collect());
    let spread = median(pairs.iter().map(|p| (p.1 - mid).abs()).collect()).max(1.0);
    Some(residual / spread)
}

/// Run the three checks on a candidate of `query`.
pub fn verify(query: &Place, candidate: &Place, camera: &PinholeCamera, options: &VerifyOptions) -> Result<VerifiedLoop, Refusal> {
    let matches = match_features(query, candidate, options);
    if matches.len() < options.min_inliers {
        return Err(Refusal::FewMatches(matches.len()));
    }
    let data = Correspondences {
        xq: matches.iter().map(|&(i, _)| query.point(i, camera)).collect(),
        xc: matches.iter().map(|&(_, j)| candidate.point(j, camera)).collect(),
        pq: matches.iter().map(|&(i, _)| query.features[i].pixel).collect(),
        pc: matches.iter().map(|&(_, j)| candidate.features[j].pixel).collect(),
    };
    // RANSAC with a fixed seed (reproducible decisions).
    let n = matches.len();
    let mut state = 0x2545_F491_4F6C_DD1Du64 ^ ((query.keyframe as u64) << 32 | candidate.keyframe as u64);
    let mut draw = move || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 33) as usize % n
    };
    let mut best: (Vec<usize>, Sim3) = (Vec::new(), Sim3::identity());
    // Enough draws to find an all-inlier triple with 99.9 % probability at the inlier fraction
    // the candidate needs to pass (or the best one found, when higher): more cannot change the
    // verdict.
    let needed = |fraction: f64| (0.001f64.ln() / (1.0 - fraction.powi(3)).ln()).ceil() as usize;
    let least = (options.min_inliers as f64 / n as f64).max(options.min_inlier_fraction).min(1.0);
    let mut iterations = options.ransac_iterations.min(needed(least).max(1));
    let mut draw_count = 0;
    while draw_count < iterations {
        draw_count += 1;
        let (a, b, c) = (draw(), draw(), draw());
        if a == b || b == c || a == c {
            continue;
        }
        let Some(s) = umeyama(&[data.xc[a], data.xc[b], data.xc[c]], &[data.xq[a], data.xq[b], data.xq[c]]) else { continue };
        let inl = data.inliers(&s, camera, options.inlier_pixels);
        if inl.len() > best.0.len() {
            iterations = iterations.min(needed((inl.len() as f64 / n as f64).max(least)).max(1));
            best = (inl, s);
        }
    }
    if best.0.len() < 3 {
        return Err(Refusal::FewInliers { matches: n, inliers: best.0.len() });
    }
    // Refit on the inliers (3D), then on their reprojections; recount.
    let mut s = best.1;
    if let Some(all) = umeyama(&best.0.iter().map(|&k| data.xc[k]).collect::<Vec<_>>(), &best.0.iter().map(|&k| data.xq[k]).collect::<Vec<_>>()) {
        if data.inliers(&all, camera, options.inlier_pixels).len() >= best.0.len() {
            s = all;
        }
    }
    s = data.refine(s, &data.inliers(&s, camera, 2.0 * options.inlier_pixels), camera, 2.0 * options.inlier_pixels);
    let inliers = data.inliers(&s, camera, options.inlier_pixels);
    if inliers.len() < options.min_inliers || (inliers.len() as f64) < options.min_inlier_fraction * n as f64 {
        return Err(Refusal::FewInliers { matches: n, inliers: inliers.len() });
    }
    let std_of = |vals: Vec<f64>| -> f64 {
        let m = vals.iter().sum::<f64>() / vals.len() as f64;
        (vals.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / vals.len() as f64).sqrt()
    };
    let spread = (std_of(inliers.iter().map(|&k| data.pq[k][0]).collect()) / camera.width as f64)
        .min(std_of(inliers.iter().map(|&k| data.pq[k][1]).collect()) / camera.height as f64);
    if spread < options.min_spread {
        return Err(Refusal::Clustered { spread });
    }
    // Photometric refinement: kept only while the matches still agree with it (an alignment
    // that slid into another minimum loses them).
    let mut information = None;
    if let Some(aligned) = align(query, candidate, &s, camera) {
        if data.inliers(&aligned.s_qc, camera, options.inlier_pixels).len() as f64 >= 0.8 * inliers.len() as f64 {
            s = aligned.s_qc;
            information = Some(aligned.information);
        }
    }
    let ratio = photometric_ratio(query, candidate, &s, camera).unwrap_or(f64::INFINITY);
    if !(ratio <= options.max_photometric_ratio) {
        return Err(Refusal::Photometry { ratio });
    }
    Ok(VerifiedLoop { query: query.keyframe, candidate: candidate.keyframe, s_qc: s, matches: n, inliers: inliers.len(), photometric_ratio: ratio, information })
}
