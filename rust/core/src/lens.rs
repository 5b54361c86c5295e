//! Lens distortion and rectification to the pinhole model the tracker uses.
//!
//! DSO works on pinhole images: real cameras are rectified once per frame, before pyramids are
//! built. A [`LensModel`] maps ideal normalized image coordinates `x = (X/Z, Y/Z)` to distorted
//! ones `x_d`; the stored (distorted) image has pixels `u = fx·x_d + cx`. An [`Undistorter`]
//! precomputes, for every pixel of an output pinhole camera, where it falls in the stored image,
//! and resamples frames bilinearly.
//!
//! Models (the names DSO's and OpenCV's calibration files use):
//! * `RadTan` (OpenCV "plumb bob"): `x_d = x·(1 + k1 r² + k2 r⁴ + k3 r⁶) + [2 p1 x y + p2 (r² + 2x²),
//!   p1 (r² + 2y²) + 2 p2 x y]`, with `r² = x² + y²`.
//! * `Fov` (Devernay & Faugeras' field-of-view model, DSO's "ATAN"): `r_d = atan(2 r tan(ω/2)) / ω`.
//! * `Equidistant` (Kannala–Brandt, OpenCV "fisheye"): `θ = atan r`,
//!   `r_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`.

use nalgebra::{Matrix2, Vector2};
use rayon::prelude::*;

use crate::camera::{PinholeCamera, MAX_PIXELS};
use crate::error::{Error, Result};
use crate::image::Image;

/// A lens distortion model, in normalized image coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LensModel {
    /// No distortion.
    Pinhole,
    /// Radial-tangential (OpenCV's plumb bob).
    RadTan { k1: f64, k2: f64, p1: f64, p2: f64, k3: f64 },
    /// Field of view model with parameter ω (radians).
    Fov { omega: f64 },
    /// Equidistant fisheye (Kannala–Brandt with four coefficients).
    Equidistant { k1: f64, k2: f64, k3: f64, k4: f64 },
}

impl LensModel {
    /// A model by name (case-insensitive: `pinhole`, `radtan`/`plumb_bob`, `fov`/`atan`,
    /// `equidistant`/`kannalabrandt`/`fisheye`) and its coefficients in the order of the docs
    /// (RadTan: k1 k2 p1 p2 [k3]; FOV: ω; Equidistant: k1 k2 k3 k4).
    pub fn from_params(name: &str, params: &[f64]) -> Result<Self> {
        if let Some(v) = params.iter().find(|v| !v.is_finite()) {
            return Err(Error::calibration(format!("distortion coefficient is not finite ({v})")));
        }
        let expect = |n: &[usize]| -> Result<()> {
            if n.contains(&params.len()) {
                Ok(())
            } else {
                Err(Error::calibration(format!(
                    "the {name} distortion model takes {} coefficients, got {}",
                    n.iter().map(|k| k.to_string()).collect::<Vec<_>>().join(" or "),
                    params.len()
                )))
            }
        };
        let model = match name.to_ascii_lowercase().as_str() {
            "pinhole" | "none" => {
                expect(&[0])?;
                LensModel::Pinhole
            }
            "radtan" | "plumb_bob" | "radial-tangential" | "opencv" => {
                expect(&[4, 5])?;
                LensModel::RadTan {
                    k1: params[0],
                    k2: params[1],
                    p1: params[2],
                    p2: params[3],
                    k3: params.get(4).copied().unwrap_or(0.0),
                }
            }
            "fov" | "atan" => {
                expect(&[1])?;
                let omega = params[0];
                if !(0.0..std::f64::consts::PI).contains(&omega) {
                    return Err(Error::calibration(format!(
                        "FOV distortion omega must be in [0, pi) radians, got {omega}"
                    )));
                }
                if omega == 0.0 {
                    LensModel::Pinhole
                } else {
                    LensModel::Fov { omega }
                }
            }
            "equidistant" | "kannalabrandt" | "kannala-brandt" | "fisheye" => {
                expect(&[4])?;
                LensModel::Equidistant { k1: params[0], k2: params[1], k3: params[2], k4: params[3] }
            }
            other => {
                return Err(Error::calibration(format!(
                    "unknown distortion model {other:?}: use pinhole, radtan, fov or equidistant"
                )))
            }
        };
        Ok(model)
    }

    /// The model's name and coefficients (the inverse of [`LensModel::from_params`]).
    pub fn params(&self) -> (&'static str, Vec<f64>) {
        match *self {
            LensModel::Pinhole => ("pinhole", vec![]),
            LensModel::RadTan { k1, k2, p1, p2, k3 } => ("radtan", vec![k1, k2, p1, p2, k3]),
            LensModel::Fov { omega } => ("fov", vec![omega]),
            LensModel::Equidistant { k1, k2, k3, k4 } => ("equidistant", vec![k1, k2, k3, k4]),
        }
    }

    /// The distorted radius of an ideal radius (radial models; RadTan without its tangential
    /// terms), used to check that the model is one-to-one over the field of view in use.
    fn radial(&self, r: f64) -> f64 {
        match *self {
            LensModel::Pinhole => r,
            LensModel::RadTan { k1, k2, k3, .. } => {
                let r2 = r * r;
                r * (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
            }
            LensModel::Fov { omega } => (2.0 * r * (0.5 * omega).tan()).atan() / omega,
            LensModel::Equidistant { k1, k2, k3, k4 } => {
                let t = r.atan();
                let t2 = t * t;
                t * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            }
        }
    }

    /// Ideal normalized coordinates to distorted ones.
    pub fn distort(&self, x: Vector2<f64>) -> Vector2<f64> {
        match *self {
            LensModel::Pinhole => x,
            LensModel::RadTan { k1, k2, p1, p2, k3 } => {
                let r2 = x.norm_squared();
                let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
                let xy = x.x * x.y;
                Vector2::new(
                    x.x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x.x * x.x),
                    x.y * radial + p1 * (r2 + 2.0 * x.y * x.y) + 2.0 * p2 * xy,
                )
            }
            LensModel::Fov { .. } | LensModel::Equidistant { .. } => {
                let r = x.norm();
                if r < 1e-9 {
                    // The limit of radial(r)/r at the centre.
                    return x * (self.radial(1e-6) / 1e-6);
                }
                x * (self.radial(r) / r)
            }
        }
    }

    /// Distorted normalized coordinates to ideal ones (Gauss–Newton on [`LensModel::distort`]);
    /// `None` where it does not converge (outside the model's valid field of view).
    pub fn undistort(&self, xd: Vector2<f64>) -> Option<Vector2<f64>> {
        if let LensModel::Pinhole = self {
            return Some(xd);
        }
        let mut x = xd;
        let h = 1e-7;
        for _ in 0..50 {
            let f = self.distort(x) - xd;
            if f.norm() < 1e-12 {
                return Some(x);
            }
            let jx = (self.distort(x + Vector2::new(h, 0.0)) - self.distort(x - Vector2::new(h, 0.0))) / (2.0 * h);
            let jy = (self.distort(x + Vector2::new(0.0, h)) - self.distort(x - Vector2::new(0.0, h))) / (2.0 * h);
            let j = Matrix2::from_columns(&[jx, jy]);
            let step = j.try_inverse()? * f;
            x -= step;
            if !x.iter().all(|v| v.is_finite()) {
                return None;
            }
        }
        ((self.distort(x) - xd).norm() < 1e-9).then_some(x)
    }

    /// Whether the radial mapping increases strictly up to ideal radius `r_max`: beyond the first
    /// turning point of a polynomial model, different rays land on the same pixel.
    fn is_monotonic_up_to(&self, r_max: f64) -> bool {
        let n = 400;
        let mut prev = 0.0;
        for i in 1..=n {
            let r = r_max * i as f64 / n as f64;
            let rd = self.radial(r);
            if !rd.is_finite() || rd <= prev {
                return false;
            }
            prev = rd;
        }
        true
    }
}

/// A calibrated real camera: the intrinsics of the stored images and their lens distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistortedCamera {
    pub intrinsics: PinholeCamera,
    pub lens: LensModel,
}

impl DistortedCamera {
    /// The stored-image pixel where the ray through ideal normalized coordinates `x` lands.
    #[inline]
    pub fn project_normalized(&self, x: Vector2<f64>) -> Vector2<f64> {
        let d = self.lens.distort(x);
        let k = &self.intrinsics;
        Vector2::new(k.fx * d.x + k.cx, k.fy * d.y + k.cy)
    }
}

/// The pinhole camera the rectified images get.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rectification {
    /// The widest pinhole view of `width × height` whose every pixel sees the stored image (DSO's
    /// "crop"): focal lengths scaled from the input by one common factor, principal point scaled
    /// with the image size.
    Crop { width: usize, height: usize },
    /// A given pinhole camera; pixels that fall outside the stored image repeat its border.
    Camera(PinholeCamera),
}

/// Resamples distorted frames into a pinhole camera (bilinear; the map is computed once).
#[derive(Debug, Clone)]
pub struct Undistorter {
    input: DistortedCamera,
    output: PinholeCamera,
    /// For each output pixel (row-major), the stored-image coordinates it samples.
    map: Vec<[f32; 2]>,
    /// Fraction of output pixels that sample inside the stored image.
    coverage: f64,
}

impl Undistorter {
    pub fn new(input: DistortedCamera, rectification: Rectification) -> Result<Self> {
        let (w, h) = match rectification {
            Rectification::Camera(c) => (c.width, c.height),
            Rectification::Crop { width, height } => (width, height),
        };
        if w.checked_mul(h).is_none_or(|n| n > MAX_PIXELS) {
            return Err(Error::calibration(format!(
                "the rectified image would be {w}x{h} pixels, more than {MAX_PIXELS}: check the output size"
            )));
        }
        let output = match rectification {
            Rectification::Camera(c) => c,
            Rectification::Crop { width, height } => crop_camera(&input, width, height)?,
        };
        let (iw, ih) = (input.intrinsics.width as f32, input.intrinsics.height as f32);
        let map: Vec<[f32; 2]> = (0..h)
            .into_par_iter()
            .flat_map_iter(|y| {
                (0..w).map(move |x| {
                    let ray = output.ray(x as f64, y as f64);
                    let p = input.project_normalized(Vector2::new(ray.x, ray.y));
                    if p.x.is_finite() && p.y.is_finite() {
                        [p.x as f32, p.y as f32]
                    } else {
                        [-1.0, -1.0] // counted as outside; sampled from the border
                    }
                })
            })
            .collect();
        let inside = map
            .iter()
            .filter(|p| p[0] >= 0.0 && p[1] >= 0.0 && p[0] <= iw - 1.0 && p[1] <= ih - 1.0)
            .count();
        let coverage = inside as f64 / map.len() as f64;
        if coverage < 0.5 {
            return Err(Error::calibration(format!(
                "only {:.0} % of the rectified {}x{} image falls inside the stored {}x{} image: \
                 the output camera or the distortion coefficients are wrong",
                100.0 * coverage,
                w,
                h,
                input.intrinsics.width,
                input.intrinsics.height
            )));
        }
        Ok(Undistorter { input, output, map, coverage })
    }

    /// The camera of the stored (distorted) images.
    pub fn input(&self) -> &DistortedCamera {
        &self.input
    }

    /// The pinhole camera of the rectified images.
    pub fn output(&self) -> &PinholeCamera {
        &self.output
    }

    /// Fraction of rectified pixels that see the stored image (1 for [`Rectification::Crop`]).
    pub fn coverage(&self) -> f64 {
        self.coverage
    }

    /// For each rectified pixel (row-major), the stored-image coordinates it samples.
    pub fn map(&self) -> &[[f32; 2]] {
        &self.map
    }

    /// The rectified image of a stored frame.
    pub fn apply(&self, image: &Image) -> Result<Image> {
        let k = &self.input.intrinsics;
        if image.width != k.width || image.height != k.height {
            return Err(Error::input(format!(
                "image is {}x{} pixels, but the calibration is for {}x{}",
                image.width, image.height, k.width, k.height
            )));
        }
        let w = self.output.width;
        let mut data = vec![0.0f32; w * self.output.height];
        data.par_chunks_mut(w).zip(self.map.par_chunks(w)).for_each(|(row, coords)| {
            for (v, p) in row.iter_mut().zip(coords) {
                *v = sample_clamped(image, p[0], p[1]);
            }
        });
        Ok(Image { width: w, height: self.output.height, data })
    }
}

/// Bilinear interpolation with coordinates clamped to the image.
#[inline]
fn sample_clamped(img: &Image, u: f32, v: f32) -> f32 {
    let u = u.clamp(0.0, (img.width - 1) as f32);
    let v = v.clamp(0.0, (img.height - 1) as f32);
    let (x0, y0) = (u.floor() as usize, v.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
    let (a, b) = (u - x0 as f32, v - y0 as f32);
    let top = img.at(x0, y0) * (1.0 - a) + img.at(x1, y0) * a;
    let bottom = img.at(x0, y1) * (1.0 - a) + img.at(x1, y1) * a;
    top * (1.0 - b) + bottom * b
}

/// The output pinhole camera of [`Rectification::Crop`]: the smallest common focal scale `s` for
/// which every border pixel of the output lands inside the stored image, with the model one-to-one
/// out to the output's corners. A smaller `s` is a wider view, so the search is a bisection.
fn crop_camera(input: &DistortedCamera, width: usize, height: usize) -> Result<PinholeCamera> {
    let k = &input.intrinsics;
    // The principal point moves with the image size; the focal lengths keep the input's pixel
    // aspect ratio (a change of aspect only narrows the view along one axis).
    let base = k.resized(width, height)?;
    let camera_at = |s: f64| PinholeCamera::new(k.fx * s, k.fy * s, base.cx, base.cy, width, height);
    let (iw, ih) = ((k.width - 1) as f64, (k.height - 1) as f64);
    let fits = |s: f64| -> bool {
        let Ok(c) = camera_at(s) else { return false };
        let corners = [(0.0, 0.0), ((width - 1) as f64, 0.0), (0.0, (height - 1) as f64), ((width - 1) as f64, (height - 1) as f64)];
        let r_max = corners.iter().map(|&(u, v)| c.ray(u, v).xy().norm()).fold(0.0, f64::max);
        if !input.lens.is_monotonic_up_to(r_max * 1.05) {
            return false;
        }
        let inside = |u: f64, v: f64| {
            let ray = c.ray(u, v);
            let p = input.project_normalized(ray.xy());
            p.x >= 0.0 && p.y >= 0.0 && p.x <= iw && p.y <= ih
        };
        (0..width).all(|x| inside(x as f64, 0.0) && inside(x as f64, (height - 1) as f64))
            && (0..height).all(|y| inside(0.0, y as f64) && inside((width - 1) as f64, y as f64))
    };
    let mut hi = 1.0;
    while !fits(hi) {
        hi *= 2.0;
        if hi > 64.0 {
            return Err(Error::calibration(
                "no pinhole view fits inside the distorted image: check the distortion coefficients \
                 and the principal point",
            ));
        }
    }
    let mut lo = hi / 64.0;
    if fits(lo) {
        hi = lo;
    } else {
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if fits(mid) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
    }
    camera_at(hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn models() -> Vec<LensModel> {
        vec![
            LensModel::RadTan { k1: -0.28, k2: 0.07, p1: 1e-3, p2: -5e-4, k3: 0.0 },
            LensModel::RadTan { k1: 0.26, k2: -0.95, p1: -0.005, p2: 0.003, k3: 1.16 },
            LensModel::Fov { omega: 0.9 },
            LensModel::Equidistant { k1: -0.01, k2: 0.02, k3: -0.01, k4: 0.003 },
        ]
    }

    #[test]
    fn undistort_inverts_distort() {
        for m in models() {
            for &(x, y) in &[(0.0, 0.0), (0.1, -0.05), (-0.3, 0.2), (0.4, 0.3)] {
                let p = Vector2::new(x, y);
                let back = m.undistort(m.distort(p)).expect("converges");
                assert!((back - p).norm() < 1e-9, "{m:?} at {p:?}: {back:?}");
            }
        }
    }

    #[test]
    fn fov_model_matches_its_formula_and_centre_limit() {
        let omega: f64 = 0.9;
        let m = LensModel::Fov { omega };
        let r: f64 = 0.5;
        let expected = (2.0 * r * (omega / 2.0).tan()).atan() / omega;
        assert!((m.distort(Vector2::new(r, 0.0)).x - expected).abs() < 1e-12);
        let slope = 2.0 * (omega / 2.0).tan() / omega;
        assert!((m.distort(Vector2::new(1e-12, 0.0)).x / 1e-12 - slope).abs() < 1e-6);
    }

    #[test]
    fn from_params_checks_counts_and_names() {
        assert!(LensModel::from_params("RadTan", &[0.1, 0.0, 0.0, 0.0]).is_ok());
        assert!(LensModel::from_params("radtan", &[0.1]).is_err());
        assert!(LensModel::from_params("fov", &[4.0]).is_err());
        assert!(LensModel::from_params("mystery", &[]).is_err());
        assert_eq!(LensModel::from_params("FOV", &[0.0]).unwrap(), LensModel::Pinhole);
    }

    fn texture(u: f64, v: f64) -> f32 {
        (128.0 + 60.0 * (u * 0.21).sin() * (v * 0.17).cos() + 40.0 * ((u + v) * 0.05).sin()) as f32
    }

    /// Rectifying a frame rendered through the lens gives the pinhole rendering of the same scene:
    /// the stored image is made by sending each distorted pixel back to its ray.
    #[test]
    fn rectified_image_matches_pinhole_rendering() {
        for lens in models() {
            let intrinsics = PinholeCamera::new(300.0, 310.0, 161.0, 118.0, 320, 240).unwrap();
            let cam = DistortedCamera { intrinsics, lens };
            // The scene: a texture on the plane z = 1, in ideal normalized coordinates.
            let scene = |x: f64, y: f64| texture(x * 300.0, y * 300.0);
            let stored = Image::from_fn(320, 240, |u, v| {
                let xd = Vector2::new((u as f64 - 161.0) / 300.0, (v as f64 - 118.0) / 310.0);
                let x = lens.undistort(xd).expect("inside the field of view");
                scene(x.x, x.y)
            });
            let und = Undistorter::new(cam, Rectification::Crop { width: 320, height: 240 }).unwrap();
            assert_eq!(und.coverage(), 1.0);
            let out = und.apply(&stored).unwrap();
            let c = und.output();
            let mut err = 0.0f64;
            let mut n = 0;
            for v in 2..238 {
                for u in 2..318 {
                    let r = c.ray(u as f64, v as f64);
                    err += (out.at(u, v) - scene(r.x, r.y)).abs() as f64;
                    n += 1;
                }
            }
            let mean = err / n as f64;
            assert!(mean < 1.5, "{lens:?}: mean abs error {mean}");
        }
    }

    /// The crop camera is the widest that fits: 2 % wider and a border pixel leaves the image.
    #[test]
    fn crop_is_tight() {
        for lens in models() {
            let intrinsics = PinholeCamera::new(300.0, 300.0, 159.5, 119.5, 320, 240).unwrap();
            let cam = DistortedCamera { intrinsics, lens };
            let c = crop_camera(&cam, 320, 240).unwrap();
            let wider = PinholeCamera::new(c.fx * 0.98, c.fy * 0.98, c.cx, c.cy, 320, 240).unwrap();
            let covered = Undistorter::new(cam, Rectification::Camera(wider)).unwrap().coverage();
            let mono = lens.is_monotonic_up_to(wider.ray(0.0, 0.0).xy().norm() * 1.05);
            assert!(covered < 1.0 || !mono, "{lens:?}: a wider view still fits");
        }
    }

    #[test]
    fn wrong_image_size_is_an_error() {
        let intrinsics = PinholeCamera::new(300.0, 300.0, 159.5, 119.5, 320, 240).unwrap();
        let cam = DistortedCamera { intrinsics, lens: LensModel::Fov { omega: 0.8 } };
        let und = Undistorter::new(cam, Rectification::Crop { width: 320, height: 240 }).unwrap();
        assert!(und.apply(&Image::from_fn(640, 480, |_, _| 0.0)).is_err());
    }
}
