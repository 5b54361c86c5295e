//! numpy ↔ core conversions with the checks that make bad input a clear `InvalidInput`.
use ddso_core::Image;
use nalgebra::SMatrix;
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::InvalidInput;

fn dtype_name(obj: &Bound<'_, PyAny>) -> String {
    obj.getattr("dtype").and_then(|d| d.str().map(|s| s.to_string())).unwrap_or_else(|_| {
        obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "unknown".into())
    })
}

/// Read a 2-D grayscale image (uint8, or float32/float64 in 0..255 units) into a core image.
/// Any memory layout is accepted; non-contiguous arrays are copied.
pub fn image_from_py(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Image> {
    let shape: Vec<usize> = match obj.getattr("shape").and_then(|s| s.extract::<Vec<usize>>()) {
        Ok(s) => s,
        Err(_) => {
            return Err(InvalidInput::new_err(format!(
                "{what} must be a numpy array, got {}",
                obj.get_type().name().map(|n| n.to_string()).unwrap_or_default()
            )))
        }
    };
    if shape.len() != 2 {
        return Err(InvalidInput::new_err(format!(
            "{what} must be a 2-D grayscale array (H, W), got shape {shape:?}; convert colour images \
             to gray first"
        )));
    }
    let (h, w) = (shape[0], shape[1]);
    // Contiguous arrays (the usual case) convert as flat slices, which vectorizes; others go
    // through ndarray's row-major iterator.
    let data: Vec<f32> = if let Ok(a) = obj.extract::<PyReadonlyArray2<u8>>() {
        match a.as_slice() {
            Ok(s) => s.iter().map(|&v| v as f32).collect(),
            Err(_) => a.as_array().iter().map(|&v| v as f32).collect(),
        }
    } else if let Ok(a) = obj.extract::<PyReadonlyArray2<f32>>() {
        match a.as_slice() {
            Ok(s) => s.to_vec(),
            Err(_) => a.as_array().iter().copied().collect(),
        }
    } else if let Ok(a) = obj.extract::<PyReadonlyArray2<f64>>() {
        let a = a.as_array();
        if a.iter().any(|v| v.is_finite() && v.abs() > f32::MAX as f64) {
            return Err(InvalidInput::new_err(format!(
                "{what} has values beyond the float32 range; intensities are in 0..255 units"
            )));
        }
        a.iter().map(|&v| v as f32).collect()
    } else if let Ok(a) = obj.extract::<PyReadonlyArray2<u16>>() {
        a.as_array().iter().map(|&v| v as f32 / 257.0).collect()
    } else {
        return Err(InvalidInput::new_err(format!(
            "{what} has dtype {}; use uint8, uint16, float32 or float64 (floats in 0..255 units)",
            dtype_name(obj)
        )));
    };
    Image::new(w, h, data).map_err(|e| InvalidInput::new_err(format!("{what}: {e}")))
}

pub fn image_to_py<'py>(py: Python<'py>, img: &Image) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let arr = Array2::from_shape_vec((img.height, img.width), img.data.clone())
        .map_err(|e| InvalidInput::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// A fixed-size float64 vector from any 1-D array-like of length N.
pub fn vector_from_py<const N: usize>(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<SMatrix<f64, N, 1>> {
    let arr: PyReadonlyArray1<f64> = obj.extract().map_err(|_| {
        InvalidInput::new_err(format!("{what} must be a 1-D float64 array of length {N}"))
    })?;
    if arr.len() != N {
        return Err(InvalidInput::new_err(format!("{what} must have length {N}, got {}", arr.len())));
    }
    let v = SMatrix::<f64, N, 1>::from_iterator(arr.as_array().iter().copied());
    if v.iter().any(|x| !x.is_finite()) {
        return Err(InvalidInput::new_err(format!("{what} contains NaN or infinity")));
    }
    Ok(v)
}

/// A fixed-size float64 matrix from a 2-D array of shape (R, C).
pub fn matrix_from_py<const R: usize, const C: usize>(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<SMatrix<f64, R, C>> {
    let arr: PyReadonlyArray2<f64> = obj.extract().map_err(|_| {
        InvalidInput::new_err(format!("{what} must be a float64 array of shape ({R}, {C})"))
    })?;
    let a = arr.as_array();
    if a.shape() != [R, C] {
        return Err(InvalidInput::new_err(format!("{what} must have shape ({R}, {C}), got {:?}", a.shape())));
    }
    let m = SMatrix::<f64, R, C>::from_fn(|i, j| a[[i, j]]);
    if m.iter().any(|x| !x.is_finite()) {
        return Err(InvalidInput::new_err(format!("{what} contains NaN or infinity")));
    }
    Ok(m)
}

pub fn matrix_to_py<'py, const R: usize, const C: usize>(py: Python<'py>, m: &SMatrix<f64, R, C>) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((R, C), |(i, j)| m[(i, j)]).into_pyarray(py)
}

pub fn vector_to_py<'py, const N: usize>(py: Python<'py>, v: &SMatrix<f64, N, 1>) -> Bound<'py, PyArray1<f64>> {
    Array1::from_iter(v.iter().copied()).into_pyarray(py)
}

/// An (N, K) float64 array as rows.
pub fn rows_from_py<const K: usize>(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[f64; K]>> {
    let arr: PyReadonlyArray2<f64> = obj.extract().map_err(|_| {
        InvalidInput::new_err(format!("{what} must be a float64 array of shape (N, {K})"))
    })?;
    let a = arr.as_array();
    if a.ncols() != K {
        return Err(InvalidInput::new_err(format!("{what} must have shape (N, {K}), got {:?}", a.shape())));
    }
    let mut rows = Vec::with_capacity(a.nrows());
    for r in a.rows() {
        let mut row = [0.0; K];
        for (k, v) in r.iter().enumerate() {
            if !v.is_finite() {
                return Err(InvalidInput::new_err(format!("{what} contains NaN or infinity")));
            }
            row[k] = *v;
        }
        rows.push(row);
    }
    Ok(rows)
}

pub fn rows_to_py<'py, const K: usize>(py: Python<'py>, rows: &[[f64; K]]) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let flat: Vec<f64> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Ok(Array2::from_shape_vec((rows.len(), K), flat).map_err(|e| InvalidInput::new_err(e.to_string()))?.into_pyarray(py))
}
