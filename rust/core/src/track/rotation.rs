//! Rotation-only alignment of two frames, for the frames that arrive before a map exists.
//!
//! While the camera mostly turns on the spot there is too little parallax to triangulate a map
//! (the initializer keeps waiting), yet the frames' rotations are well determined: for a pure
//! rotation `R` a pixel `p` moves by the homography `K R K⁻¹` whatever its depth. The residual of
//! a reference pixel is `r = I_t(π(K R K⁻¹ p)) − (e^a I_r(p) + b)`, with the affine brightness
//! `(a, b)` of the target relative to the reference (DSO's eq. 4 for one pair of frames), the
//! Huber norm and DSO's gradient weight as in frame tracking. Five parameters, Levenberg-
//! Marquardt coarse to fine. A translation shows up as residual parallax, so the fit's RMSE says
//! whether the rotation-only model holds: the odometry poses a frame this way only when it does.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::camera::PinholeCamera;
use crate::geometry::{hat, So3};
use crate::image::{ImageLevel, Pyramid};
use crate::residual::{AffineBrightness, RobustCost};

/// Most reference pixels per pyramid level (the finest levels are subsampled on a grid).
const MAX_PIXELS_PER_LEVEL: usize = 1500;
/// Levenberg-Marquardt iterations on the finest level; coarser levels, cheap and where the
/// start is far, get twice as many each (up to 32).
const ITERATIONS: usize = 8;
/// Distance in pixels that a projected pixel keeps from the border.
const MARGIN: f64 = 2.0;

/// One reference pixel: its ray `K⁻¹ p` (z = 1), intensity and gradient weight.
#[derive(Debug, Clone, Copy)]
struct RayPixel {
    ray: Vector3<f64>,
    intensity: f64,
    weight: f64,
}

/// The reference frame of a rotation-only alignment: textured pixels on every pyramid level.
#[derive(Debug, Clone)]
pub struct RotationReference {
    levels: Vec<Vec<RayPixel>>,
    cameras: Vec<PinholeCamera>,
}

/// The result of [`RotationReference::align`].
#[derive(Debug, Clone, Copy)]
pub struct RotationAlignment {
    /// `R_target_reference`.
    pub rotation: So3,
    /// The target's brightness relative to the reference: `I_t ≈ e^a I_r + b`.
    pub affine: AffineBrightness,
    /// Robust RMSE (√(energy / residuals)) on the finest level.
    pub rmse: f64,
    /// Residuals on the finest level.
    pub points: usize,
    /// Fraction of the finest level's reference pixels that projected into the target.
    pub in_view: f64,
}

impl RotationReference {
    /// Pixels whose squared gradient is above the level's median (and above a floor that
    /// keeps flat images out), on a grid sparse enough for [`MAX_PIXELS_PER_LEVEL`].
    pub fn new(pyramid: &Pyramid, camera: &PinholeCamera, cost: &RobustCost) -> Self {
        let mut levels = Vec::with_capacity(pyramid.levels.len());
        let mut cameras = Vec::with_capacity(pyramid.levels.len());
        for (l, level) in pyramid.levels.iter().enumerate() {
            let cam = camera.at_level(l);
            levels.push(select(level, &cam, cost));
            cameras.push(cam);
        }
        RotationReference { levels, cameras }
    }

    /// Reference pixels on the finest level.
    pub fn len(&self) -> usize {
        self.levels.first().map_or(0, Vec::len)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Align `frame` from the start `initial` (`R_target_reference`), coarse to fine; `None`
    /// when too few pixels stay in view on some level to determine five parameters.
    pub fn align(&self, frame: &Pyramid, initial: So3, affine: AffineBrightness, cost: &RobustCost) -> Option<RotationAlignment> {
        let mut rotation = initial;
        let mut affine = affine;
        let top = self.levels.len().min(frame.levels.len());
        let mut last = None;
        for l in (0..top).rev() {
            let pixels = &self.levels[l];
            let target = &frame.levels[l];
            let cam = &self.cameras[l];
            let mut current = accumulate(pixels, target, cam, &rotation, affine, cost);
            if current.count < 12 {
                return None;
            }
            let mut lambda = 0.01;
            for _ in 0..(ITERATIONS << l.min(2)) {
                let mut h = current.hessian;
                for k in 0..5 {
                    h[(k, k)] *= 1.0 + lambda;
                }
                let Some(step) = h.cholesky().map(|c| c.solve(&(-current.gradient))) else { break };
                let candidate_rotation = So3::exp(&Vector3::new(step[0], step[1], step[2])) * rotation;
                let candidate_affine = AffineBrightness::new(affine.a + step[3], affine.b + step[4]);
                let next = accumulate(pixels, target, cam, &candidate_rotation, candidate_affine, cost);
                let (before, after) = (current.energy / current.count as f64, next.energy / next.count.max(1) as f64);
                if next.count >= 12 && after <= before {
                    rotation = candidate_rotation;
                    affine = candidate_affine;
                    current = next;
                    lambda = (lambda * 0.5).max(1e-6);
                    // Converged: the rotation moved by under 0.001° or the energy by under 0.1 %.
                    if Vector3::new(step[0], step[1], step[2]).norm() < 2e-5 || after > 0.999 * before {
                        break;
                    }
                } else {
                    lambda *= 4.0;
                    if lambda > 1e4 {
                        break;
                    }
                }
            }
            last = Some(current);
        }
        let fine = last?;
        Some(RotationAlignment {
            rotation,
            affine,
            rmse: (fine.energy / fine.count as f64).sqrt(),
            points: fine.count,
            in_view: fine.count as f64 / self.levels[0].len().max(1) as f64,
        })
    }
}

fn select(level: &ImageLevel, cam: &PinholeCamera, cost: &RobustCost) -> Vec<RayPixel> {
    let (w, h) = (level.width, level.height);
    let border = 2;
    if w <= 2 * border || h <= 2 * border {
        return Vec::new();
    }
    let area = (w - 2 * border) * (h - 2 * border);
    // Half of a grid's pixels pass the median test: a grid of about twice the budget.
    let stride = ((area as f64 / (2 * MAX_PIXELS_PER_LEVEL) as f64).sqrt().ceil() as usize).max(1);
    let mut grid = Vec::new();
    for y in (border..h - border).step_by(stride) {
        for x in (border..w - border).step_by(stride) {
            grid.push((x, y, level.gradient_sq(x, y)));
        }
    }
    if grid.is_empty() {
        return Vec::new();
    }
    let mut g: Vec<f32> = grid.iter().map(|p| p.2).collect();
    let mid = g.len() / 2;
    let median = *g.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
    // 3 gray levels per pixel: below that a gradient is mostly noise.
    let threshold = median.max(9.0);
    grid.into_iter()
        .filter(|&(x, y, g2)| g2 > threshold && !level.is_clipped(level.intensity(x, y) as f64))
        .map(|(x, y, g2)| RayPixel { ray: cam.ray(x as f64, y as f64), intensity: level.intensity(x, y) as f64, weight: cost.gradient_weight(g2 as f64) })
        .collect()
}

struct Normal5 {
    hessian: SMatrix<f64, 5, 5>,
    gradient: SVector<f64, 5>,
    energy: f64,
    count: usize,
}

fn accumulate(pixels: &[RayPixel], target: &ImageLevel, cam: &PinholeCamera, rotation: &So3, affine: AffineBrightness, cost: &RobustCost) -> Normal5 {
    let r: Matrix3<f64> = rotation.matrix();
    let scale = affine.a.exp();
    let mut ne = Normal5 { hessian: SMatrix::zeros(), gradient: SVector::zeros(), energy: 0.0, count: 0 };
    let (wmax, hmax) = (target.width as f64 - 1.0 - MARGIN, target.height as f64 - 1.0 - MARGIN);
    for p in pixels {
        let y = r * p.ray;
        if y.z <= 1e-6 {
            continue;
        }
        let iz = 1.0 / y.z;
        let u = cam.fx * y.x * iz + cam.cx;
        let v = cam.fy * y.y * iz + cam.cy;
        if !(u >= MARGIN && v >= MARGIN && u < wmax && v < hmax) {
            continue;
        }
        let [it, gx, gy] = target.sample_unchecked(u, v);
        if target.is_clipped(it) {
            continue;
        }
        let res = it - (scale * p.intensity + affine.b);
        let (e, wgt) = cost.evaluate(res, p.weight);
        // du/dy for the projection, dy/dω = −[y]× for the left perturbation R ← exp(ω) R.
        let du = Vector3::new(cam.fx * iz, 0.0, -cam.fx * y.x * iz * iz);
        let dv = Vector3::new(0.0, cam.fy * iz, -cam.fy * y.y * iz * iz);
        let d_img = du * gx + dv * gy;
        let j_rot = -(hat(&y).transpose() * d_img);
        let j = SVector::<f64, 5>::from_column_slice(&[j_rot.x, j_rot.y, j_rot.z, -scale * p.intensity, -1.0]);
        ne.hessian += j * j.transpose() * wgt;
        ne.gradient += j * (wgt * res);
        ne.energy += e;
        ne.count += 1;
    }
    ne
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Image;

    /// A texture on the sphere of directions (depth at infinity): any rotation of the camera
    /// is exactly a homography of its images.
    fn render(cam: &PinholeCamera, r_cw: &So3, gain: f64) -> Pyramid {
        let rt = r_cw.inverse().matrix();
        let img = Image::from_fn(cam.width, cam.height, |x, y| {
            let d = rt * cam.ray(x as f64, y as f64);
            let d = d / d.norm();
            let t = (47.0 * d.x + 13.0 * d.y).sin() * (31.0 * d.y - 17.0 * d.z).cos() + 0.5 * (61.0 * d.z + 19.0 * d.x).sin() + 0.3 * (89.0 * d.x * d.y).cos();
            (gain * (110.0 + 45.0 * t)) as f32
        });
        Pyramid::new(&img, 5)
    }

    #[test]
    fn recovers_a_rotation_and_a_brightness_change() {
        let cam = PinholeCamera::new(300.0, 300.0, 159.5, 119.5, 320, 240).unwrap();
        let cost = RobustCost::default();
        let r0 = So3::exp(&Vector3::new(0.05, -0.1, 0.02));
        let rel = So3::exp(&Vector3::new(0.008, -0.015, 0.006)); // 1.0°
        let r1 = rel * r0;
        let reference = RotationReference::new(&render(&cam, &r0, 1.0), &cam, &cost);
        assert!(reference.len() > 500, "{} reference pixels", reference.len());
        let a = reference.align(&render(&cam, &r1, 1.3), So3::identity(), AffineBrightness::default(), &cost).unwrap();
        let err = (a.rotation * rel.inverse()).angle().to_degrees();
        assert!(err < 0.02, "rotation error {err}°");
        assert!((a.affine.a - 1.3f64.ln()).abs() < 0.02, "affine {:?}", a.affine);
        assert!(a.rmse < 2.0 && a.in_view > 0.8, "rmse {} in view {}", a.rmse, a.in_view);
    }

    #[test]
    fn parallax_shows_in_the_rmse() {
        // Two fronto-parallel planes at different depths, the camera translated sideways: no
        // rotation explains both, so the fit's RMSE stays far above the noise-free one.
        let cam = PinholeCamera::new(300.0, 300.0, 159.5, 119.5, 320, 240).unwrap();
        let cost = RobustCost::default();
        let scene = |tx: f64| {
            let img = Image::from_fn(cam.width, cam.height, |x, y| {
                let depth = if x < 160 { 1.0 } else { 4.0 };
                let d = cam.ray(x as f64, y as f64) * depth + Vector3::new(tx, 0.0, 0.0);
                let t = (45.0 * d.x).sin() * (40.0 * d.y).cos() + 0.4 * (105.0 * d.x + 65.0 * d.y).sin();
                (120.0 + 50.0 * t) as f32
            });
            Pyramid::new(&img, 5)
        };
        let reference = RotationReference::new(&scene(0.0), &cam, &cost);
        let still = reference.align(&scene(0.0), So3::identity(), AffineBrightness::default(), &cost).unwrap();
        let moved = reference.align(&scene(0.05), So3::identity(), AffineBrightness::default(), &cost).unwrap();
        assert!(still.rmse < 1.0, "{}", still.rmse);
        assert!(moved.rmse > 8.0, "{}", moved.rmse);
    }
}
