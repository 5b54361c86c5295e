//! Photometric calibration (DSO paper, section 2.1): undo the camera's response function and
//! vignetting before tracking, so that the affine brightness model only has to explain the
//! exposure. An image value `I = G(t · V(x) · B(x))` becomes `G⁻¹(I) / V(x) ∝ t · B(x)`.

pub mod gain;
pub mod vignetting;

use crate::error::{Error, Result};
use crate::image::Image;

/// The inverse response `G⁻¹` (256 values for the 8-bit levels) and an optional vignette `V`.
#[derive(Debug, Clone, PartialEq)]
pub struct PhotometricCalibration {
    /// `G⁻¹` rescaled so that `G⁻¹(255) = 255` (intensity units stay 0..255).
    inverse_response: [f32; 256],
    /// Per-pixel attenuation in (0, 1], maximum 1; `None` for no vignetting.
    vignette: Option<Image>,
    /// `1 / V` per pixel (a product per pixel is cheaper than a quotient).
    inverse_vignette: Option<Vec<f32>>,
    /// The vignette's smallest value (1 without one).
    vignette_min: f32,
    /// `G⁻¹` is the identity (a vignette estimated online comes without a response).
    identity_response: bool,
}

impl PhotometricCalibration {
    /// From DSO-style data: `inverse_response` has 256 non-decreasing values, `vignette` (if
    /// any) is positive (it is normalized to a maximum of 1).
    pub fn new(inverse_response: &[f64], vignette: Option<Image>) -> Result<Self> {
        if inverse_response.len() != 256 {
            return Err(Error::calibration(format!(
                "the inverse response must have 256 values (one per 8-bit level), got {}",
                inverse_response.len()
            )));
        }
        if inverse_response.iter().any(|v| !v.is_finite()) {
            return Err(Error::calibration("the inverse response contains NaN or infinity"));
        }
        if inverse_response.windows(2).any(|w| w[1] < w[0]) {
            return Err(Error::calibration("the inverse response must be non-decreasing"));
        }
        let (lo, hi) = (inverse_response[0], inverse_response[255]);
        if !(hi > lo) {
            return Err(Error::calibration(format!("the inverse response is flat ({lo} .. {hi})")));
        }
        let mut g = [0.0f32; 256];
        for (k, v) in inverse_response.iter().enumerate() {
            g[k] = (255.0 * (v - lo) / (hi - lo)) as f32;
        }
        let vignette = match vignette {
            None => None,
            Some(mut v) => {
                let max = v.data.iter().fold(0.0f32, |m, &x| m.max(x));
                if !(max > 0.0) || v.data.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
                    return Err(Error::calibration("the vignette must be positive and finite everywhere"));
                }
                for x in &mut v.data {
                    *x /= max;
                }
                if v.data.iter().any(|&x| x < 0.02) {
                    return Err(Error::calibration("the vignette falls below 2 % of its maximum: is it the right file?"));
                }
                Some(v)
            }
        };
        let vignette_min = vignette.as_ref().map_or(1.0, |v| v.data.iter().fold(1.0f32, |m, &x| m.min(x)));
        let inverse_vignette = vignette.as_ref().map(|v| v.data.iter().map(|&x| 1.0 / x).collect());
        let identity_response = g.iter().enumerate().all(|(k, &v)| v == k as f32);
        Ok(PhotometricCalibration { inverse_response: g, vignette, inverse_vignette, vignette_min, identity_response })
    }

    /// The calibrated intensity from which a pixel counts as clipped, for a raw clipping
    /// level: `G⁻¹(raw) / min V`. No pixel below the raw level anywhere in the image reaches it,
    /// so nothing is taken as clipped that is not; with a vignette, raw-clipped pixels where it
    /// darkens less go unnoticed (the raw image is gone once calibrated).
    pub fn calibrated_clipping(&self, raw: f64) -> f64 {
        if !(raw < 255.0) {
            return f64::INFINITY;
        }
        (self.response(raw.max(0.0) as f32) / self.vignette_min) as f64
    }

    /// `G⁻¹` interpolated between the 8-bit levels.
    #[inline]
    fn response(&self, x: f32) -> f32 {
        let g = &self.inverse_response;
        let x = x.clamp(0.0, 255.0);
        let k = (x as u32).min(254) as u8 as usize;
        let f = x - k as f32;
        g[k] + (g[k + 1] - g[k]) * f
    }

    /// The vignette's size, if there is one.
    pub fn vignette_size(&self) -> Option<(usize, usize)> {
        self.vignette.as_ref().map(|v| (v.width, v.height))
    }

    /// The calibrated image: `G⁻¹(I) / V` (values may exceed 255 where the vignette darkens).
    pub fn apply(&self, image: &Image) -> Result<Image> {
        if let Some(v) = &self.vignette {
            if (v.width, v.height) != (image.width, image.height) {
                return Err(Error::calibration(format!(
                    "the vignette is {}x{} but the image is {}x{}",
                    v.width, v.height, image.width, image.height
                )));
            }
        }
        // Interpolated between 8-bit levels (float input is allowed); the identity is a clamp.
        let data: Vec<f32> = match (&self.inverse_vignette, self.identity_response) {
            (Some(inv), true) => image.data.iter().zip(inv).map(|(&x, &a)| x.clamp(0.0, 255.0) * a).collect(),
            (Some(inv), false) => image.data.iter().zip(inv).map(|(&x, &a)| self.response(x) * a).collect(),
            (None, true) => image.data.iter().map(|&x| x.clamp(0.0, 255.0)).collect(),
            (None, false) => image.data.iter().map(|&x| self.response(x)).collect(),
        };
        Ok(Image { width: image.width, height: image.height, data })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undoes_a_gamma_response_and_vignette() {
        // Irradiance B in 0..1, vignette V, response G(x) = 255 x^(1/2.2).
        let (w, h) = (40usize, 30usize);
        let vig = Image::from_fn(w, h, |x, y| 1.0 - 0.3 * (((x as f32 - 20.0) / 20.0).powi(2) + ((y as f32 - 15.0) / 15.0).powi(2)) / 2.0);
        let irr = Image::from_fn(w, h, |x, y| 0.2 + 0.6 * ((x + y) as f32 / 70.0));
        let g_inv: Vec<f64> = (0..256).map(|k| (k as f64 / 255.0).powf(2.2)).collect();
        let observed = Image::from_fn(w, h, |x, y| 255.0 * (irr.at(x, y) * vig.at(x, y)).powf(1.0 / 2.2));
        let cal = PhotometricCalibration::new(&g_inv, Some(vig)).unwrap();
        let out = cal.apply(&observed).unwrap();
        for y in 0..h {
            for x in 0..w {
                let expect = 255.0 * irr.at(x, y);
                assert!((out.at(x, y) - expect).abs() < 1.0, "({x},{y}): {} vs {expect}", out.at(x, y));
            }
        }
    }

    /// Every calibrated pixel below the raw clipping level stays below the calibrated one, and
    /// a raw-clipped pixel where the vignette is darkest reaches it.
    #[test]
    fn clipping_marks_no_unclipped_pixel() {
        let (w, h) = (40usize, 30usize);
        let vig = Image::from_fn(w, h, |x, y| 1.0 - 0.4 * (((x as f32 - 20.0) / 20.0).powi(2) + ((y as f32 - 15.0) / 15.0).powi(2)) / 2.0);
        let g_inv: Vec<f64> = (0..256).map(|k| (k as f64 / 255.0).powf(2.2)).collect();
        let cal = PhotometricCalibration::new(&g_inv, Some(vig)).unwrap();
        let th = cal.calibrated_clipping(250.0);
        let below = cal.apply(&Image::from_fn(w, h, |_, _| 249.9)).unwrap();
        assert!(below.data.iter().all(|&v| (v as f64) < th));
        let clipped = cal.apply(&Image::from_fn(w, h, |_, _| 255.0)).unwrap();
        assert!(clipped.at(0, 0) as f64 >= th, "corner {} vs {th}", clipped.at(0, 0));
        assert!(cal.calibrated_clipping(f64::INFINITY).is_infinite());
        let plain = PhotometricCalibration::new(&(0..256).map(|k| k as f64).collect::<Vec<_>>(), None).unwrap();
        assert_eq!(plain.calibrated_clipping(250.0), 250.0);
    }

    #[test]
    fn rejects_bad_calibrations() {
        assert!(PhotometricCalibration::new(&[0.0; 10], None).is_err());
        let mut dec: Vec<f64> = (0..256).map(|k| k as f64).collect();
        dec[100] = 50.0;
        assert!(PhotometricCalibration::new(&dec, None).is_err());
        assert!(PhotometricCalibration::new(&[1.0; 256], None).is_err());
        let ok: Vec<f64> = (0..256).map(|k| k as f64).collect();
        let zero = Image::from_fn(4, 4, |_, _| 0.0);
        assert!(PhotometricCalibration::new(&ok, Some(zero)).is_err());
        let cal = PhotometricCalibration::new(&ok, Some(Image::from_fn(4, 4, |_, _| 1.0))).unwrap();
        assert!(cal.apply(&Image::from_fn(5, 4, |_, _| 1.0)).is_err());
    }
}
