//! `ddso.Camera`: the pinhole model.
use ddso_core::PinholeCamera;
use nalgebra::Vector3;
use numpy::PyArray2;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyTuple};

use crate::arrays::{matrix_to_py, rows_from_py, rows_to_py};
use crate::errors::{boundary, guarded, CalibrationError, InvalidInput};

fn type_name(v: &Bound<'_, PyAny>) -> String {
    v.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "an unknown type".into())
}

/// Pinhole camera intrinsics for images of `width × height` pixels.
///
/// Pixel centres are at integer coordinates (pixel (0, 0) covers [−0.5, 0.5]²). Pyramid level l
/// has `f_l = f / 2^l` and `c_l = (c + 0.5) / 2^l − 0.5`.
#[pyclass(name = "Camera", module = "ddso", frozen, eq)]
#[derive(Clone, PartialEq)]
pub struct PyCamera {
    pub inner: PinholeCamera,
}

#[pymethods]
impl PyCamera {
    #[new]
    #[pyo3(signature = (fx, fy, cx, cy, width, height))]
    fn new(
        fx: &Bound<'_, PyAny>,
        fy: &Bound<'_, PyAny>,
        cx: &Bound<'_, PyAny>,
        cy: &Bound<'_, PyAny>,
        width: &Bound<'_, PyAny>,
        height: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        boundary(|| {
            let number = |v: &Bound<'_, PyAny>, name: &str| -> PyResult<f64> {
                if v.is_instance_of::<PyBool>() {
                    return Err(CalibrationError::new_err(format!("camera {name} must be a number, got a bool")));
                }
                v.extract::<f64>().map_err(|_| CalibrationError::new_err(format!("camera {name} must be a number, got {}", type_name(v))))
            };
            let size = |v: &Bound<'_, PyAny>, name: &str| -> PyResult<i64> {
                if v.is_instance_of::<PyBool>() {
                    return Err(CalibrationError::new_err(format!("camera {name} must be an integer, got a bool")));
                }
                v.extract::<i64>().map_err(|_| CalibrationError::new_err(format!("camera {name} must be an integer number of pixels, got {}", v.repr().map(|r| r.to_string()).unwrap_or_default())))
            };
            let (fx, fy, cx, cy) = (number(fx, "fx")?, number(fy, "fy")?, number(cx, "cx")?, number(cy, "cy")?);
            let (width, height) = (size(width, "width")?, size(height, "height")?);
            if width <= 0 || height <= 0 {
                return Err(CalibrationError::new_err(format!(
                    "camera width and height must be positive, got {width}x{height}"
                )));
            }
            let inner = guarded(|| PinholeCamera::new(fx, fy, cx, cy, width as usize, height as usize))?;
            Ok(PyCamera { inner })
        })
    }

    #[getter]
    fn fx(&self) -> f64 { self.inner.fx }
    #[getter]
    fn fy(&self) -> f64 { self.inner.fy }
    #[getter]
    fn cx(&self) -> f64 { self.inner.cx }
    #[getter]
    fn cy(&self) -> f64 { self.inner.cy }
    #[getter]
    fn width(&self) -> usize { self.inner.width }
    #[getter]
    fn height(&self) -> usize { self.inner.height }

    /// The 3×3 intrinsics matrix.
    #[getter(K)]
    fn k<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix_to_py(py, &self.inner.k())
    }

    /// The camera of pyramid level `level`.
    fn at_level(&self, level: usize) -> PyResult<Self> {
        boundary(|| {
            if level > 16 {
                return Err(InvalidInput::new_err(format!("pyramid level {level} is too large")));
            }
            Ok(PyCamera { inner: self.inner.at_level(level) })
        })
    }

    /// The camera for the crop window at pixel (x0, y0) of size width × height.
    fn cropped(&self, x0: usize, y0: usize, width: usize, height: usize) -> PyResult<Self> {
        boundary(|| {
            Ok(PyCamera { inner: guarded(|| self.inner.cropped(x0, y0, width, height))? })
        })
    }

    /// The camera for the image resized to width × height.
    fn resized(&self, width: usize, height: usize) -> PyResult<Self> {
        boundary(|| {
            Ok(PyCamera { inner: guarded(|| self.inner.resized(width, height))? })
        })
    }

    /// Project (N, 3) camera-frame points to (N, 2) pixels; NaN for points behind the camera.
    fn project<'py>(&self, py: Python<'py>, points: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        boundary(|| {
            let pts = rows_from_py::<3>(points, "points")?;
            let out: Vec<[f64; 2]> = pts
                .iter()
                .map(|p| match self.inner.project(&Vector3::new(p[0], p[1], p[2])) {
                    Some(uv) => [uv.x, uv.y],
                    None => [f64::NAN, f64::NAN],
                })
                .collect();
            rows_to_py(py, &out)
        })
    }

    /// Back-project (N, 2) pixels with (N,) depths (along the optical axis) to (N, 3) points.
    fn back_project<'py>(&self, py: Python<'py>, pixels: &Bound<'py, PyAny>, depths: Vec<f64>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        boundary(|| {
            let uv = rows_from_py::<2>(pixels, "pixels")?;
            if uv.len() != depths.len() {
                return Err(InvalidInput::new_err(format!(
                    "got {} pixels but {} depths", uv.len(), depths.len()
                )));
            }
            let out: Vec<[f64; 3]> = uv
                .iter()
                .zip(&depths)
                .map(|(p, &d)| {
                    let q = self.inner.back_project(p[0], p[1], d);
                    [q.x, q.y, q.z]
                })
                .collect();
            rows_to_py(py, &out)
        })
    }

    fn __repr__(&self) -> String {
        let c = &self.inner;
        format!("Camera(fx={}, fy={}, cx={}, cy={}, width={}, height={})", c.fx, c.fy, c.cx, c.cy, c.width, c.height)
    }

    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        boundary(|| {
            let c = slf.get().inner;
            let args = (c.fx, c.fy, c.cx, c.cy, c.width, c.height).into_pyobject(slf.py())?;
            Ok((slf.get_type().into_any(), args))
        })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyCamera>()
}
