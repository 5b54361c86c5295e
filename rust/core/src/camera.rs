//! Pinhole camera model with pyramid intrinsics.
//!
//! **Pixel-centre convention.** Integer pixel coordinates are pixel centres: pixel (0, 0) covers
//! [−0.5, 0.5]², so the image spans [−0.5, w − 0.5] horizontally. A pyramid level averages 2×2
//! blocks; level-(l+1) pixel u covers level-l pixels 2u and 2u + 1, whose centres average to
//! 2u + 0.5. Hence `u_{l+1} = (u_l + 0.5)/2 − 0.5`, and the intrinsics of level l + 1 are
//! `f_{l+1} = f_l / 2`, `c_{l+1} = (c_l + 0.5)/2 − 0.5` (the "−0.5 convention").

use nalgebra::{Matrix3, Vector2, Vector3};

use crate::error::{Error, Result};

/// The largest image a camera may describe, in pixels (2^26, e.g. 8192 × 8192). Every per-pixel
/// buffer of the tracker is sized by the camera, so an absurd size would abort the process on
/// allocation instead of failing with an error.
pub const MAX_PIXELS: usize = 1 << 26;

/// A pinhole camera: `u = fx·x/z + cx`, `v = fy·y/z + cy`, for images of `width × height`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
}

impl PinholeCamera {
    /// A validated camera. Focal lengths must be positive and finite, the principal point finite
    /// and inside the image (allowing a margin of one image size, as strongly off-centre crops
    /// exist), the image at least 8×8 and at most [`MAX_PIXELS`] pixels.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: usize, height: usize) -> Result<Self> {
        for (name, v) in [("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)] {
            if !v.is_finite() {
                return Err(Error::calibration(format!("camera {name} is not finite ({v})")));
            }
        }
        if fx <= 0.0 || fy <= 0.0 {
            return Err(Error::calibration(format!(
                "camera focal lengths must be positive, got fx = {fx}, fy = {fy}"
            )));
        }
        if width < 8 || height < 8 {
            return Err(Error::calibration(format!(
                "camera image size must be at least 8x8 pixels, got {width}x{height}"
            )));
        }
        if width.checked_mul(height).is_none_or(|n| n > MAX_PIXELS) {
            return Err(Error::calibration(format!(
                "camera image size {width}x{height} is more than {MAX_PIXELS} pixels; is it in pixels?"
            )));
        }
        let (w, h) = (width as f64, height as f64);
        if cx < -w || cx > 2.0 * w || cy < -h || cy > 2.0 * h {
            return Err(Error::calibration(format!(
                "principal point ({cx}, {cy}) is far outside the {width}x{height} image; \
                 are the intrinsics for another resolution?"
            )));
        }
        Ok(PinholeCamera { fx, fy, cx, cy, width, height })
    }

    /// The intrinsics matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// The camera of pyramid level `level` (0 = full resolution), following the −0.5 convention.
    /// Sizes are halved with integer division, as the pyramid does.
    pub fn at_level(&self, level: usize) -> PinholeCamera {
        let mut c = *self;
        for _ in 0..level {
            c.fx *= 0.5;
            c.fy *= 0.5;
            c.cx = (c.cx + 0.5) * 0.5 - 0.5;
            c.cy = (c.cy + 0.5) * 0.5 - 0.5;
            c.width /= 2;
            c.height /= 2;
        }
        c
    }

    /// The camera after cropping the image to the window starting at pixel `(x0, y0)` of size
    /// `width × height`.
    pub fn cropped(&self, x0: usize, y0: usize, width: usize, height: usize) -> Result<PinholeCamera> {
        if x0.checked_add(width).is_none_or(|r| r > self.width) || y0.checked_add(height).is_none_or(|b| b > self.height) {
            return Err(Error::input(format!(
                "crop window {width}x{height} at ({x0}, {y0}) exceeds the {}x{} image",
                self.width, self.height
            )));
        }
        PinholeCamera::new(self.fx, self.fy, self.cx - x0 as f64, self.cy - y0 as f64, width, height)
    }

    /// The camera after resizing the image to `width × height` (pixel-centre convention kept).
    pub fn resized(&self, width: usize, height: usize) -> Result<PinholeCamera> {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        PinholeCamera::new(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        )
    }

    /// Project a point in camera coordinates; `None` behind (or on) the camera plane.
    #[inline]
    pub fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p.z <= 1e-12 {
            return None;
        }
        let iz = 1.0 / p.z;
        Some(Vector2::new(self.fx * p.x * iz + self.cx, self.fy * p.y * iz + self.cy))
    }

    /// The viewing ray through pixel (u, v), normalized to z = 1.
    #[inline]
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// The 3-D point at pixel (u, v) with depth `depth` (distance along the optical axis).
    #[inline]
    pub fn back_project(&self, u: f64, v: f64, depth: f64) -> Vector3<f64> {
        self.ray(u, v) * depth
    }

    /// True when (u, v) lies at least `margin` pixels inside the image.
    #[inline]
    pub fn contains(&self, u: f64, v: f64, margin: f64) -> bool {
        u >= margin && v >= margin && u <= self.width as f64 - 1.0 - margin && v <= self.height as f64 - 1.0 - margin
    }

    /// Check that an image of `width × height` matches this camera.
    pub fn check_image_size(&self, width: usize, height: usize) -> Result<()> {
        if width != self.width || height != self.height {
            return Err(Error::calibration(format!(
                "image is {width}x{height} but the camera is calibrated for {}x{}; crop or resize \
                 the image, or adjust the camera (Camera.cropped / Camera.resized)",
                self.width, self.height
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kitti() -> PinholeCamera {
        PinholeCamera::new(718.856, 718.856, 607.1928, 185.2157, 1241, 376).unwrap()
    }

    #[test]
    fn project_back_project_round_trip() {
        let cam = kitti();
        for &(u, v, d) in &[(0.0, 0.0, 1.0), (600.3, 100.7, 12.5), (1240.0, 375.0, 0.2), (-0.5, 10.0, 80.0)] {
            let p = cam.back_project(u, v, d);
            assert!((p.z - d).abs() < 1e-12);
            let q = cam.project(&p).unwrap();
            assert!((q.x - u).abs() < 1e-9 && (q.y - v).abs() < 1e-9);
        }
        assert!(cam.project(&Vector3::new(1.0, 1.0, -1.0)).is_none());
    }

    #[test]
    fn pyramid_levels_follow_pixel_centre_convention() {
        let cam = PinholeCamera::new(500.0, 480.0, 319.5, 239.5, 640, 480).unwrap();
        // A centred principal point stays centred on every level.
        for l in 0..5 {
            let c = cam.at_level(l);
            assert!((c.cx - (c.width as f64 - 1.0) / 2.0).abs() < 1e-12);
            assert!((c.cy - (c.height as f64 - 1.0) / 2.0).abs() < 1e-12);
            assert!((c.fx - 500.0 / f64::powi(2.0, l as i32)).abs() < 1e-12);
        }
        // The same 3-D point lands at the corresponding coordinates on every level.
        let p = Vector3::new(0.3, -0.2, 2.0);
        let u0 = cam.project(&p).unwrap();
        let u2 = cam.at_level(2).project(&p).unwrap();
        let expect = (u0.add_scalar(0.5)) / 4.0 - Vector2::new(0.5, 0.5);
        assert!((u2 - expect).norm() < 1e-12);
    }

    #[test]
    fn crop_and_resize_adjust_intrinsics() {
        let cam = kitti();
        let c = cam.cropped(4, 12, 1232, 352).unwrap();
        assert!((c.cx - (607.1928 - 4.0)).abs() < 1e-12 && (c.cy - (185.2157 - 12.0)).abs() < 1e-12);
        let p = Vector3::new(1.0, 0.5, 10.0);
        let a = cam.project(&p).unwrap();
        let b = c.project(&p).unwrap();
        assert!((a - b - Vector2::new(4.0, 12.0)).norm() < 1e-12);
        assert!(cam.cropped(100, 0, 1232, 352).is_err());
        let half = PinholeCamera::new(500.0, 500.0, 319.5, 239.5, 640, 480).unwrap().resized(320, 240).unwrap();
        assert!((half.cx - 159.5).abs() < 1e-12 && (half.fx - 250.0).abs() < 1e-12);
    }

    #[test]
    fn invalid_intrinsics_are_rejected() {
        assert!(PinholeCamera::new(0.0, 1.0, 1.0, 1.0, 64, 64).is_err());
        assert!(PinholeCamera::new(f64::NAN, 1.0, 1.0, 1.0, 64, 64).is_err());
        assert!(PinholeCamera::new(100.0, 100.0, 1e6, 1.0, 64, 64).is_err());
        assert!(PinholeCamera::new(100.0, 100.0, 32.0, 32.0, 4, 64).is_err());
        assert!(matches!(kitti().check_image_size(1242, 375), Err(Error::Calibration(_))));
        // Absurd sizes are errors before anything is allocated for them.
        assert!(PinholeCamera::new(500.0, 500.0, 4000.0, 4000.0, 8192, 8192).is_ok());
        assert!(matches!(PinholeCamera::new(500.0, 500.0, 4000.0, 4000.0, 8193, 8192), Err(Error::Calibration(_))));
        assert!(matches!(PinholeCamera::new(500.0, 500.0, 1.0, 1.0, usize::MAX, 3 << 20), Err(Error::Calibration(_))));
        assert!(kitti().cropped(usize::MAX, 0, 2, 10).is_err());
    }
}
