//! `ddso.Undistorter`: rectification of distorted frames to a pinhole camera.
use ddso_core::{DistortedCamera, LensModel, Rectification, Undistorter};
use nalgebra::Vector2;
use numpy::ndarray::Array3;
use numpy::{IntoPyArray, PyArray2, PyArray3};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::arrays::{image_from_py, image_to_py, rows_from_py, rows_to_py};
use crate::camera::PyCamera;
use crate::errors::{boundary, guarded, CalibrationError};

/// Rectifies frames of a real (distorted) camera to a pinhole camera, the model the tracker uses.
///
/// `camera` holds the intrinsics of the stored images; `model` and `params` their lens:
/// `"radtan"` (k1 k2 p1 p2 [k3], OpenCV's plumb bob), `"fov"` (ω in radians, DSO's ATAN),
/// `"equidistant"` (k1 k2 k3 k4, OpenCV's fisheye) or `"pinhole"` (none). The output is `output`
/// when given (pixels it sees outside the stored image repeat the border), else the widest
/// pinhole view of `output_size` (default: the input size) whose every pixel sees the image.
#[pyclass(name = "Undistorter", module = "ddso", frozen)]
pub struct PyUndistorter {
    inner: Undistorter,
}

#[pymethods]
impl PyUndistorter {
    #[new]
    #[pyo3(signature = (camera, model, params, output = None, output_size = None))]
    fn new(
        py: Python<'_>,
        camera: &PyCamera,
        model: &str,
        params: Vec<f64>,
        output: Option<&PyCamera>,
        output_size: Option<(usize, usize)>,
    ) -> PyResult<Self> {
        boundary(|| {
            let lens = guarded(|| LensModel::from_params(model, &params))?;
            let input = DistortedCamera { intrinsics: camera.inner, lens };
            let rectification = match (output, output_size) {
                (Some(_), Some(_)) => {
                    return Err(CalibrationError::new_err("give output or output_size, not both"));
                }
                (Some(c), None) => Rectification::Camera(c.inner),
                (None, size) => {
                    let (width, height) = size.unwrap_or((camera.inner.width, camera.inner.height));
                    if width < 8 || height < 8 {
                        return Err(CalibrationError::new_err(format!(
                            "output_size must be at least 8x8, got {width}x{height}"
                        )));
                    }
                    Rectification::Crop { width, height }
                }
            };
            let inner = py.detach(|| guarded(|| Undistorter::new(input, rectification)))?;
            Ok(PyUndistorter { inner })
        })
    }

    /// The camera of the stored (distorted) images.
    #[getter]
    fn input_camera(&self) -> PyCamera {
        PyCamera { inner: self.inner.input().intrinsics }
    }

    /// The pinhole camera of the rectified images (pass this one to the tracker).
    #[getter]
    fn camera(&self) -> PyCamera {
        PyCamera { inner: *self.inner.output() }
    }

    /// The lens model's name.
    #[getter]
    fn model(&self) -> &'static str {
        self.inner.input().lens.params().0
    }

    /// The lens model's coefficients.
    #[getter]
    fn params(&self) -> Vec<f64> {
        self.inner.input().lens.params().1
    }

    /// Fraction of rectified pixels that see the stored image (1.0 for the default crop).
    #[getter]
    fn coverage(&self) -> f64 {
        self.inner.coverage()
    }

    /// The rectified image of a stored frame, (H, W) float32 in 0..255 units.
    fn __call__<'py>(&self, py: Python<'py>, image: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        boundary(|| {
            let img = image_from_py(image, "image")?;
            let out = py.detach(|| guarded(|| self.inner.apply(&img)))?;
            image_to_py(py, &out)
        })
    }

    /// For each rectified pixel, the (u, v) stored-image coordinates it samples: (H, W, 2) float32.
    fn map<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        boundary(|| {
            let c = self.inner.output();
            let flat: Vec<f32> = self.inner.map().iter().flat_map(|p| p.iter().copied()).collect();
            let arr = Array3::from_shape_vec((c.height, c.width, 2), flat)
                .map_err(|e| CalibrationError::new_err(e.to_string()))?;
            Ok(arr.into_pyarray(py))
        })
    }

    /// Distort (N, 2) ideal normalized coordinates (X/Z, Y/Z) with the lens model.
    fn distort<'py>(&self, py: Python<'py>, points: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        boundary(|| {
            let pts = rows_from_py::<2>(points, "points")?;
            let lens = self.inner.input().lens;
            let out: Vec<[f64; 2]> = pts
                .iter()
                .map(|p| {
                    let d = lens.distort(Vector2::new(p[0], p[1]));
                    [d.x, d.y]
                })
                .collect();
            rows_to_py(py, &out)
        })
    }

    /// Undistort (N, 2) distorted normalized coordinates; NaN where the model cannot be inverted.
    fn undistort<'py>(&self, py: Python<'py>, points: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        boundary(|| {
            let pts = rows_from_py::<2>(points, "points")?;
            let lens = self.inner.input().lens;
            let out: Vec<[f64; 2]> = py.detach(|| {
                pts.iter()
                    .map(|p| match lens.undistort(Vector2::new(p[0], p[1])) {
                        Some(x) => [x.x, x.y],
                        None => [f64::NAN, f64::NAN],
                    })
                    .collect()
            });
            rows_to_py(py, &out)
        })
    }

    /// Pickles as its input camera, lens and output camera (the map is recomputed).
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        boundary(|| {
            let u = &slf.get().inner;
            let (name, params) = u.input().lens.params();
            let args = (
                PyCamera { inner: u.input().intrinsics },
                name,
                params,
                PyCamera { inner: *u.output() },
            )
                .into_pyobject(slf.py())?;
            Ok((slf.get_type().into_any(), args))
        })
    }

    fn __repr__(&self) -> String {
        let (name, params) = self.inner.input().lens.params();
        let c = self.inner.output();
        format!(
            "Undistorter({name} {params:?}, {}x{} -> Camera(fx={:.3}, fy={:.3}, cx={:.3}, cy={:.3}, width={}, height={}))",
            self.inner.input().intrinsics.width,
            self.inner.input().intrinsics.height,
            c.fx, c.fy, c.cx, c.cy, c.width, c.height
        )
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyUndistorter>()
}
