//! Image pyramids with gradients and bilinear sampling.
use ddso_core::image::{Pyramid, MAX_PYRAMID_LEVELS};
use ddso_core::photometric::gain::DarkFrameGain;
use ddso_core::resample::{Padding, Resampler, SourcePixels};
use ddso_core::Settings;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{image_from_py, image_to_py, rows_from_py, rows_to_py};
use crate::errors::{boundary, to_py, InvalidInput};

/// An image pyramid (levels halve while both sides are even and the level has more than 5000
/// pixels, at most `max_levels`), each level with central-difference gradients.
#[pyclass(name = "Pyramid", module = "ddso._core", frozen)]
pub struct PyPyramid {
    inner: Pyramid,
}

impl PyPyramid {
    fn check_level(&self, level: usize) -> PyResult<&ddso_core::ImageLevel> {
        self.inner.levels.get(level).ok_or_else(|| {
            InvalidInput::new_err(format!("level {level} does not exist; the pyramid has {} levels", self.inner.len()))
        })
    }
}

#[pymethods]
impl PyPyramid {
    #[new]
    #[pyo3(signature = (image, max_levels = MAX_PYRAMID_LEVELS))]
    fn new(py: Python<'_>, image: &Bound<'_, PyAny>, max_levels: usize) -> PyResult<Self> {
        boundary(|| {
            let img = image_from_py(image, "image")?;
            let inner = py.detach(|| Pyramid::new(&img, max_levels));
            Ok(PyPyramid { inner })
        })
    }

    /// Number of levels an image of `width × height` gets.
    #[staticmethod]
    #[pyo3(signature = (width, height, max_levels = MAX_PYRAMID_LEVELS))]
    fn level_count(width: usize, height: usize, max_levels: usize) -> PyResult<usize> {
        boundary(|| Ok(Pyramid::level_count(width, height, max_levels)))
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }

    /// Intensity of a level, (h, w) float32.
    fn image<'py>(&self, py: Python<'py>, level: usize) -> PyResult<Bound<'py, PyArray2<f32>>> {
        boundary(|| {
            image_to_py(py, &self.check_level(level)?.to_image())
        })
    }

    /// Intensity and gradients of a level, (h, w, 3) float32: [I, dI/dx, dI/dy].
    fn level<'py>(&self, py: Python<'py>, level: usize) -> PyResult<Bound<'py, PyArray3<f32>>> {
        boundary(|| {
            let l = self.check_level(level)?;
            let flat: Vec<f32> = l.data.iter().flat_map(|d| d.iter().copied()).collect();
            let arr = Array3::from_shape_vec((l.height, l.width, 3), flat).map_err(|e| InvalidInput::new_err(e.to_string()))?;
            Ok(arr.into_pyarray(py))
        })
    }

    /// Bilinear samples of [I, dI/dx, dI/dy] at (N, 2) pixel coordinates (u, v) of a level;
    /// NaN where the point cannot be interpolated.
    fn sample<'py>(&self, py: Python<'py>, level: usize, points: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        boundary(|| {
            let l = self.check_level(level)?;
            let pts = rows_from_py::<2>(points, "points")?;
            let out: Vec<[f64; 3]> = py.detach(|| {
                pts.iter().map(|p| l.sample(p[0], p[1]).unwrap_or([f64::NAN; 3])).collect()
            });
            rows_to_py(py, &out)
        })
    }
}

/// An array's pixels in row-major order: borrowed when contiguous, else copied.
fn row_major<'a, T: numpy::Element + Copy>(a: &'a PyReadonlyArray2<'_, T>) -> std::borrow::Cow<'a, [T]> {
    match a.as_slice() {
        Ok(s) => std::borrow::Cow::Borrowed(s),
        Err(_) => std::borrow::Cow::Owned(a.as_array().iter().copied().collect()),
    }
}

/// A planned resampling of one camera's frames onto a small grid: `pool_x × pool_y` block means,
/// then separable bilinear sampling of output pixel (i, j) at pooled
/// `(scale_x·i + offset_x, scale_y·j + offset_y)` (how TrajNet's input is made).
#[pyclass(name = "Resampler", module = "ddso._core", frozen)]
pub struct PyResampler {
    inner: Resampler,
}

#[pymethods]
impl PyResampler {
    #[new]
    #[pyo3(signature = (source_width, source_height, pool_x, pool_y, width, height, scale_x, offset_x, scale_y, offset_y, padding = "edge"))]
    #[allow(clippy::too_many_arguments)]
    fn new(source_width: usize, source_height: usize, pool_x: usize, pool_y: usize, width: usize, height: usize, scale_x: f64, offset_x: f64, scale_y: f64, offset_y: f64, padding: &str) -> PyResult<Self> {
        boundary(|| {
            let padding = match padding {
                "edge" => Padding::Edge,
                "zero" => Padding::Zero,
                other => return Err(InvalidInput::new_err(format!("padding must be 'edge' or 'zero', got {other:?}"))),
            };
            let inner = Resampler::new(source_width, source_height, pool_x, pool_y, width, height, scale_x, offset_x, scale_y, offset_y, padding).map_err(to_py)?;
            Ok(PyResampler { inner })
        })
    }

    /// The resampled frame, (height, width) float32; the frame is (source_height, source_width)
    /// uint8 or float32.
    fn __call__<'py>(&self, py: Python<'py>, image: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        boundary(|| {
            let (sw, sh) = (self.inner.source_width, self.inner.source_height);
            let check = |shape: &[usize]| {
                if shape != [sh, sw] {
                    return Err(InvalidInput::new_err(format!("the resampler is for {sw}×{sh} frames, got shape {shape:?}")));
                }
                Ok(())
            };
            let out = if let Ok(a) = image.extract::<PyReadonlyArray2<u8>>() {
                check(a.shape())?;
                let s = row_major(&a);
                py.detach(|| self.inner.apply(SourcePixels::U8(&s)))
            } else if let Ok(a) = image.extract::<PyReadonlyArray2<f32>>() {
                check(a.shape())?;
                let s = row_major(&a);
                py.detach(|| self.inner.apply(SourcePixels::F32(&s)))
            } else {
                return Err(InvalidInput::new_err("the resampler takes 2-D uint8 or float32 frames"));
            }
            .map_err(to_py)?;
            let arr = Array2::from_shape_vec((self.inner.height(), self.inner.width()), out).map_err(|e| InvalidInput::new_err(e.to_string()))?;
            Ok(arr.into_pyarray(py))
        })
    }

    /// Output size, (width, height).
    #[getter]
    fn size(&self) -> PyResult<(usize, usize)> {
        boundary(|| Ok((self.inner.width(), self.inner.height())))
    }
}

/// The gain dark frames are brightened by, held from frame to frame (the tracker's rule, see
/// the `dark_frame_*` settings; TrajNet's input uses it too).
#[pyclass(name = "DarkFrameGain", module = "ddso._core")]
pub struct PyDarkFrameGain {
    inner: DarkFrameGain,
}

#[pymethods]
impl PyDarkFrameGain {
    /// Defaults and accepted ranges are those of the `dark_frame_*` settings.
    #[new]
    #[pyo3(signature = (threshold = None, target = None, max_gain = None, max_noise = None))]
    fn new(threshold: Option<f64>, target: Option<f64>, max_gain: Option<f64>, max_noise: Option<f64>) -> PyResult<Self> {
        boundary(|| {
            let d = Settings::default();
            let s = Settings {
                dark_frame_threshold: threshold.unwrap_or(d.dark_frame_threshold),
                dark_frame_target: target.unwrap_or(d.dark_frame_target),
                dark_frame_max_gain: max_gain.unwrap_or(d.dark_frame_max_gain),
                dark_frame_max_noise: max_noise.unwrap_or(d.dark_frame_max_noise),
                ..d
            };
            s.validate().map_err(to_py)?;
            Ok(PyDarkFrameGain { inner: DarkFrameGain::new(s.dark_frame_threshold, s.dark_frame_target, s.dark_frame_max_gain, s.dark_frame_max_noise) })
        })
    }

    /// The gain for the next frame (2-D uint8 or float32, 0..255 units).
    fn update(&mut self, py: Python<'_>, image: &Bound<'_, PyAny>) -> PyResult<f64> {
        boundary(|| {
            let img = image_from_py(image, "image")?;
            Ok(py.detach(|| self.inner.update(&img)))
        })
    }

    /// Start again at gain 1.
    fn reset(&mut self) -> PyResult<()> {
        boundary(|| {
            self.inner.reset();
            Ok(())
        })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPyramid>()?;
    m.add_class::<PyResampler>()?;
    m.add_class::<PyDarkFrameGain>()
}
