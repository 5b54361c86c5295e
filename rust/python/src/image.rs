//! Image pyramids with gradients and bilinear sampling.
use ddso_core::image::{Pyramid, MAX_PYRAMID_LEVELS};
use numpy::ndarray::Array3;
use numpy::{IntoPyArray, PyArray2, PyArray3};
use pyo3::prelude::*;

use crate::arrays::{image_from_py, image_to_py, rows_from_py, rows_to_py};
use crate::errors::{boundary, InvalidInput};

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

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPyramid>()
}
