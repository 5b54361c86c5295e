//! A radial vignetting estimated from the map, for frames that come without a calibrated one.
//!
//! Lenses darken the image towards its corners; without a calibration (section 2.1 of the DSO
//! paper) a point's brightness changes as it moves across the image, which the affine
//! brightness of eq. 4 cannot explain. The sliding window forgets it after a few keyframes, but
//! a bundle adjustment over a whole run settles into poses that trade geometry for it.
//!
//! The model is the usual even polynomial in the radius about the principal point, taken in its
//! logarithm so that the fit is linear:
//!
//!   ln V(x) = w₁ ρ + w₂ ρ² + w₃ ρ³,   ρ = |x − c|² / r²,
//!
//! `r` the distance from the principal point `c` to the farthest image corner, so `V(c) = 1`.
//! Every map point seen from two keyframes `h` and `t` gives one equation in the keyframes'
//! log exposures `e` (the gain of eq. 4 without its offset) and the `w`:
//!
//!   ln I_t(x_t) − ln I_h(x_h) = e_t − e_h + ln V(x_t) − ln V(x_h).
//!
//! The fit is Huber-weighted least squares, iteratively reweighted, and solved with faer's
//! sparse Cholesky (the exposures couple only keyframes that share points). Three parameters
//! fitted to thousands of equations would always lower the residual a little, so an estimate is
//! kept only when, fitted on half the points, it predicts the other half clearly better than
//! exposures alone do, and stays a plausible attenuation.

use std::collections::HashMap;

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt as SparseLlt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};

use crate::camera::PinholeCamera;
use crate::residual::Huber;

/// One point's brightness in its host keyframe and in another keyframe that observes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BrightnessPair {
    /// Indices of the keyframes (0..keyframes of [`estimate`]).
    pub host: usize,
    pub target: usize,
    pub host_pixel: [f64; 2],
    pub target_pixel: [f64; 2],
    /// Mean intensity of the point's pattern in each (positive).
    pub host_intensity: f64,
    pub target_intensity: f64,
    /// The point it comes from: the held-out check splits by point, not by pair.
    pub point: usize,
}

/// `V(x) = exp(w₁ρ + w₂ρ² + w₃ρ³)` about the principal point (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RadialVignetting {
    cx: f64,
    cy: f64,
    /// `1 / r²`, `r` the principal point's distance to the farthest corner.
    inv_corner2: f64,
    log_coefficients: [f64; 3],
}

impl RadialVignetting {
    pub fn new(camera: &PinholeCamera, log_coefficients: [f64; 3]) -> Self {
        let (w, h) = (camera.width as f64 - 1.0, camera.height as f64 - 1.0);
        let corner2 = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
            .iter()
            .map(|&(x, y): &(f64, f64)| (x - camera.cx).powi(2) + (y - camera.cy).powi(2))
            .fold(1.0, f64::max);
        RadialVignetting { cx: camera.cx, cy: camera.cy, inv_corner2: 1.0 / corner2, log_coefficients }
    }

    /// `ρ` of the module doc: 0 at the principal point, 1 at the farthest corner.
    #[inline]
    fn rho(&self, u: f64, v: f64) -> f64 {
        ((u - self.cx).powi(2) + (v - self.cy).powi(2)) * self.inv_corner2
    }

    #[inline]
    fn log_at_rho(&self, rho: f64) -> f64 {
        let [a, b, c] = self.log_coefficients;
        rho * (a + rho * (b + rho * c))
    }

    /// The attenuation at pixel (u, v).
    pub fn at(&self, u: f64, v: f64) -> f64 {
        self.log_at_rho(self.rho(u, v)).exp()
    }

    /// The attenuation at the farthest corner (e.g. 0.8 for a 20 % fall-off).
    pub fn at_corner(&self) -> f64 {
        self.log_at_rho(1.0).exp()
    }

    /// The product of two vignettings about the same centre (their logs add).
    pub fn times(&self, other: &RadialVignetting) -> RadialVignetting {
        let (a, b) = (self.log_coefficients, other.log_coefficients);
        RadialVignetting { log_coefficients: [a[0] + b[0], a[1] + b[1], a[2] + b[2]], ..*self }
    }

    /// The vignetting that undoes this one (its logs negated): `v.times(&u.inverse())` is
    /// what is left of `v` once `u` was divided out.
    pub fn inverse(&self) -> RadialVignetting {
        let [a, b, c] = self.log_coefficients;
        RadialVignetting { log_coefficients: [-a, -b, -c], ..*self }
    }

    pub fn log_coefficients(&self) -> [f64; 3] {
        self.log_coefficients
    }

    /// The attenuation at every pixel of the camera's image (row-major): a vignette image, as a
    /// photometric calibration takes it.
    pub fn image(&self, width: usize, height: usize) -> Vec<f32> {
        (0..width * height).map(|i| self.at((i % width) as f64, (i / width) as f64) as f32).collect()
    }

    /// Divide the vignetting out of a `width × height` image in place.
    pub fn remove(&self, width: usize, height: usize, intensity: &mut [f32]) {
        debug_assert_eq!(intensity.len(), width * height);
        for (y, row) in intensity.chunks_exact_mut(width).enumerate().take(height) {
            for (x, value) in row.iter_mut().enumerate() {
                *value = (*value as f64 / self.at(x as f64, y as f64)) as f32;
            }
        }
    }
}

/// What [`estimate`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VignettingEstimate {
    pub vignetting: RadialVignetting,
    /// Pairs used (those with both intensities in the usable range).
    pub pairs: usize,
    /// Held-out robust cost with the vignetting relative to exposures alone, minus one
    /// (−0.2: the held-out points are explained 20 % better).
    pub held_out_change: f64,
}

/// Why no vignetting was kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NoVignetting {
    /// Fewer usable pairs than [`MIN_PAIRS`].
    TooFewPairs(usize),
    /// The vignetting did not predict held-out points better by [`MIN_HELD_OUT_GAIN`].
    NotPredictive(f64),
    /// The fit leaves the plausible range of attenuations.
    Implausible(f64),
    /// The normal equations could not be solved.
    Singular,
}

/// Pairs the fit needs before it is tried.
pub const MIN_PAIRS: usize = 500;
/// The held-out robust cost must fall by this fraction. Frames without vignetting gain about
/// 0.3-0.5 % (a rendered room divided by its true vignette, 7-Scenes), a 20 % fall-off 10-45 %
/// at first and a few per cent in the later rounds; kitti00 gains 1.9 %.
pub const MIN_HELD_OUT_GAIN: f64 = 0.01;
/// Intensities outside this range (near black, near saturation) are left out: their logarithm
/// is dominated by noise or clipping.
const USABLE_INTENSITY: (f64, f64) = (4.0, 250.0);
/// Huber threshold on the log-brightness residual (about 5 % in brightness).
const HUBER: Huber = Huber(0.05);
const REWEIGHTINGS: usize = 6;
/// Attenuations a lens plausibly has anywhere in the image.
const PLAUSIBLE: (f64, f64) = (0.25, 1.25);

struct Equation {
    host: usize,
    target: usize,
    /// `ρ_t^k − ρ_h^k`, k = 1..3.
    basis: [f64; 3],
    /// `ln I_t − ln I_h`.
    value: f64,
    point: usize,
}

/// The fitted exposures (one per keyframe) and log coefficients.
struct Fit {
    exposures: Vec<f64>,
    log_coefficients: [f64; 3],
}

impl Fit {
    fn residual(&self, e: &Equation) -> f64 {
        let w = &self.log_coefficients;
        e.value - (self.exposures[e.target] - self.exposures[e.host]) - (w[0] * e.basis[0] + w[1] * e.basis[1] + w[2] * e.basis[2])
    }
}

/// Iteratively reweighted least squares over the equations `use_it` selects; without
/// `vignetting` only the exposures are fitted.
fn fit(equations: &[Equation], use_it: impl Fn(&Equation) -> bool, keyframes: usize, vignetting: bool) -> Option<Fit> {
    let n = keyframes + 3;
    let mut current = Fit { exposures: vec![0.0; keyframes], log_coefficients: [0.0; 3] };
    let mut symbolic: Option<SymbolicLlt<usize>> = None;
    for _ in 0..REWEIGHTINGS {
        // Unknowns: the exposures, then the three coefficients. The exposure block couples
        // keyframes that share points; the coefficients couple with every exposure.
        let mut diag = vec![0.0; keyframes];
        let mut coupling: HashMap<(usize, usize), f64> = HashMap::new();
        let mut cross = [vec![0.0; keyframes], vec![0.0; keyframes], vec![0.0; keyframes]];
        let mut coefficients = [[0.0; 3]; 3];
        let mut g = vec![0.0; n];
        for e in equations.iter().filter(|e| use_it(e)) {
            let wt = HUBER.weight(current.residual(e));
            let basis = if vignetting { e.basis } else { [0.0; 3] };
            diag[e.target] += wt;
            diag[e.host] += wt;
            *coupling.entry((e.target.max(e.host), e.target.min(e.host))).or_insert(0.0) -= wt;
            g[e.target] += wt * e.value;
            g[e.host] -= wt * e.value;
            for a in 0..3 {
                cross[a][e.target] += wt * basis[a];
                cross[a][e.host] -= wt * basis[a];
                g[keyframes + a] += wt * basis[a] * e.value;
                for b in 0..=a {
                    coefficients[a][b] += wt * basis[a] * basis[b];
                }
            }
        }
        // A small ridge fixes each group of connected keyframes' common exposure (the gauge)
        // and, without vignetting, the coefficients at zero. Lower triangle only.
        let mut triplets: Vec<Triplet<usize, usize, f64>> = Vec::with_capacity(4 * keyframes + coupling.len() + 6);
        triplets.extend(diag.iter().enumerate().map(|(k, &d)| Triplet::new(k, k, d + 1e-6)));
        triplets.extend(coupling.iter().map(|(&(r, c), &v)| Triplet::new(r, c, v)));
        for a in 0..3 {
            triplets.extend(cross[a].iter().enumerate().filter(|(_, v)| **v != 0.0).map(|(k, &v)| Triplet::new(keyframes + a, k, v)));
            for b in 0..=a {
                triplets.push(Triplet::new(keyframes + a, keyframes + b, coefficients[a][b] + if a == b { 1e-6 } else { 0.0 }));
            }
        }
        let mat = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets).ok()?;
        if symbolic.is_none() {
            symbolic = Some(SymbolicLlt::try_new(mat.symbolic(), Side::Lower).ok()?);
        }
        let llt = SparseLlt::try_new_with_symbolic(symbolic.clone()?, mat.as_ref(), Side::Lower).ok()?;
        let x = llt.solve(&Mat::<f64>::from_fn(n, 1, |i, _| g[i]));
        if (0..n).any(|i| !x[(i, 0)].is_finite()) {
            return None;
        }
        current = Fit { exposures: (0..keyframes).map(|i| x[(i, 0)]).collect(), log_coefficients: [x[(keyframes, 0)], x[(keyframes + 1, 0)], x[(keyframes + 2, 0)]] };
    }
    Some(current)
}

/// The online estimate (`Settings::online_vignetting`): brightness pairs gathered from the
/// points that leave the sliding window, the keyframes they were seen in numbered as they come,
/// and an attempt each time the keyframes whose points are in reach `first × 2^k` (k < 3).
#[derive(Debug, Clone, Default)]
pub struct OnlineVignetting {
    pairs: Vec<BrightnessPair>,
    slots: std::collections::HashMap<usize, usize>,
    hosts: std::collections::HashSet<usize>,
    points: usize,
    first: usize,
    attempts: u32,
    /// Accepted, or refused three times: nothing more is gathered.
    settled: bool,
}

impl OnlineVignetting {
    /// Pairs kept at most (about 80 bytes each): a few hundred keyframes' worth of points.
    const MAX_PAIRS: usize = 400_000;
    const ATTEMPTS: u32 = 3;
    /// Darkest corner value worth dividing out (3 % and more).
    const MAX_CORNER: f64 = 0.97;

    pub fn new(first_attempt_keyframes: usize) -> Self {
        OnlineVignetting { first: first_attempt_keyframes.max(2), ..Self::default() }
    }

    /// Whether points are still wanted.
    pub fn gathering(&self) -> bool {
        !self.settled && self.pairs.len() < Self::MAX_PAIRS
    }

    /// The estimator's number of keyframe `id` (numbered as they come).
    pub fn slot(&mut self, id: usize) -> usize {
        let next = self.slots.len();
        *self.slots.entry(id).or_insert(next)
    }

    /// The slots known so far (for `Window::brightness_pairs`' numbering).
    pub fn slots(&self) -> &std::collections::HashMap<usize, usize> {
        &self.slots
    }

    /// A new point's number (its pairs share it).
    pub fn next_point(&mut self, host: usize) -> usize {
        self.hosts.insert(host);
        self.points += 1;
        self.points
    }

    pub fn pairs_mut(&mut self) -> &mut Vec<BrightnessPair> {
        &mut self.pairs
    }

    /// Try the estimate when enough keyframes' points are in: `Some` once it is accepted
    /// (after which nothing more is gathered and `None` follows).
    pub fn try_estimate(&mut self, camera: &PinholeCamera) -> Option<VignettingEstimate> {
        if self.settled || self.hosts.len() < self.first << self.attempts {
            return None;
        }
        self.attempts += 1;
        // Switching the frames' intensities mid-run costs a window's worth of keyframes seen
        // both ways: worth it for a clear darkening only.
        let result = estimate(camera, &self.pairs, self.slots.len()).and_then(|e| {
            let corner = e.vignetting.at_corner();
            if corner <= Self::MAX_CORNER { Ok(e) } else { Err(NoVignetting::Implausible(corner)) }
        });
        if crate::diagnostics::enabled() {
            eprintln!("online vignetting from {} pairs over {} keyframes: {result:?}", self.pairs.len(), self.slots.len());
        }
        if result.is_ok() || self.attempts >= Self::ATTEMPTS {
            self.settled = true;
            self.pairs = Vec::new();
        }
        result.ok()
    }
}

/// Estimate a radial vignetting from brightness pairs over `keyframes` keyframes (see the
/// module doc for the model and the held-out check).
pub fn estimate(camera: &PinholeCamera, pairs: &[BrightnessPair], keyframes: usize) -> std::result::Result<VignettingEstimate, NoVignetting> {
    let shape = RadialVignetting::new(camera, [0.0; 3]);
    let usable = |i: f64| i.is_finite() && i >= USABLE_INTENSITY.0 && i <= USABLE_INTENSITY.1;
    let equations: Vec<Equation> = pairs
        .iter()
        .filter(|p| usable(p.host_intensity) && usable(p.target_intensity) && p.host < keyframes && p.target < keyframes && p.host != p.target)
        .map(|p| {
            let (rh, rt) = (shape.rho(p.host_pixel[0], p.host_pixel[1]), shape.rho(p.target_pixel[0], p.target_pixel[1]));
            Equation {
                host: p.host,
                target: p.target,
                basis: [rt - rh, rt * rt - rh * rh, rt.powi(3) - rh.powi(3)],
                value: p.target_intensity.ln() - p.host_intensity.ln(),
                point: p.point,
            }
        })
        .collect();
    if equations.len() < MIN_PAIRS {
        return Err(NoVignetting::TooFewPairs(equations.len()));
    }
    // Fit on the even points, judge on the odd ones.
    let train = |e: &Equation| e.point % 2 == 0;
    let test = |e: &Equation| e.point % 2 == 1;
    let without = fit(&equations, train, keyframes, false).ok_or(NoVignetting::Singular)?;
    let with = fit(&equations, train, keyframes, true).ok_or(NoVignetting::Singular)?;
    let held_out = |f: &Fit| equations.iter().filter(|e| test(e)).map(|e| HUBER.cost(f.residual(e))).sum::<f64>();
    let (cost_without, cost_with) = (held_out(&without), held_out(&with));
    let change = if cost_without > 0.0 { cost_with / cost_without - 1.0 } else { 0.0 };
    if !(change <= -MIN_HELD_OUT_GAIN) {
        return Err(NoVignetting::NotPredictive(change));
    }
    let all = fit(&equations, |_| true, keyframes, true).ok_or(NoVignetting::Singular)?;
    let vignetting = RadialVignetting::new(camera, all.log_coefficients);
    // The attenuation over ρ in [0, 1] must stay plausible (no wild polynomial at the corners).
    for k in 0..=20 {
        let v = vignetting.log_at_rho(k as f64 / 20.0).exp();
        if !(PLAUSIBLE.0..=PLAUSIBLE.1).contains(&v) {
            return Err(NoVignetting::Implausible(v));
        }
    }
    Ok(VignettingEstimate { vignetting, pairs: equations.len(), held_out_change: change })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(300.0, 300.0, 319.5, 239.5, 640, 480).unwrap()
    }

    /// Pairs from points of random radiance seen by keyframes of random exposure, through a
    /// known vignetting, with multiplicative noise and a share of gross outliers.
    fn pairs(truth: &RadialVignetting, n_points: usize, keyframes: usize, seed: u64) -> Vec<BrightnessPair> {
        let mut state = seed;
        let mut next = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let exposures: Vec<f64> = (0..keyframes).map(|_| 0.7 + 0.6 * next()).collect();
        let mut out = Vec::new();
        for point in 0..n_points {
            let radiance = 40.0 + 150.0 * next();
            let host = (next() * keyframes as f64) as usize % keyframes;
            let observe = |kf: usize, u: f64, v: f64, noise: f64| radiance * exposures[kf] * truth.at(u, v) * (1.0 + noise);
            let (hu, hv) = (640.0 * next(), 480.0 * next());
            let host_intensity = observe(host, hu, hv, 0.0);
            for _ in 0..3 {
                let target = (host + 1 + (next() * 4.0) as usize) % keyframes;
                let (tu, tv) = (640.0 * next(), 480.0 * next());
                let outlier = next() < 0.1;
                let noise = if outlier { next() - 0.5 } else { 0.02 * (next() - 0.5) };
                out.push(BrightnessPair { host, target, host_pixel: [hu, hv], target_pixel: [tu, tv], host_intensity, target_intensity: observe(target, tu, tv, noise), point });
            }
        }
        out
    }

    #[test]
    fn a_known_fall_off_is_recovered_from_noisy_pairs_with_outliers() {
        let cam = camera();
        // 1 − 0.3 ρ, as a lens with a 30 % darker corner.
        let truth_log = |rho: f64| (1.0 - 0.3 * rho).ln();
        let truth = RadialVignetting::new(&cam, [-0.3, -0.045, -0.009]);
        let found = estimate(&cam, &pairs(&truth, 3000, 40, 7), 40).expect("a vignetting");
        for k in 0..=10 {
            let rho = k as f64 / 10.0;
            let err = (found.vignetting.log_at_rho(rho) - truth.log_at_rho(rho)).abs();
            assert!(err < 0.01, "ρ = {rho}: ln V off by {err}");
            assert!((truth.log_at_rho(rho) - truth_log(rho)).abs() < 0.01);
        }
        assert!(found.held_out_change < -0.1, "held-out change {}", found.held_out_change);
    }

    #[test]
    fn images_without_vignetting_get_none() {
        let cam = camera();
        let flat = RadialVignetting::new(&cam, [0.0; 3]);
        match estimate(&cam, &pairs(&flat, 3000, 40, 11), 40) {
            Err(NoVignetting::NotPredictive(change)) => assert!(change > -MIN_HELD_OUT_GAIN),
            other => panic!("expected no vignetting, got {other:?}"),
        }
        assert!(matches!(estimate(&cam, &pairs(&flat, 10, 40, 3), 40), Err(NoVignetting::TooFewPairs(n)) if n <= 30));
    }

    #[test]
    fn removing_it_restores_a_flat_image() {
        let cam = PinholeCamera::new(50.0, 50.0, 15.5, 11.5, 32, 24).unwrap();
        let v = RadialVignetting::new(&cam, [-0.25, 0.0, 0.0]);
        let mut image: Vec<f32> = (0..32 * 24).map(|i| (100.0 * v.at((i % 32) as f64, (i / 32) as f64)) as f32).collect();
        v.remove(32, 24, &mut image);
        assert!(image.iter().all(|&x| (x - 100.0).abs() < 1e-3));
        let map = v.image(32, 24);
        assert!((map[0] as f64 - v.at(0.0, 0.0)).abs() < 1e-6 && (map[32 * 24 - 1] as f64 - v.at(31.0, 23.0)).abs() < 1e-6);
        assert!((v.at_corner() - (-0.25f64).exp()).abs() < 1e-12);
    }
}
