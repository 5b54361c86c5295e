//! SO(3), SE(3), Sim(3) exponential, logarithm and adjoint on numpy arrays.
use ddso_core::geometry::{Se3, Sim3, So3, Vector7};
use nalgebra::{Matrix3, Matrix4};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;

use crate::arrays::{matrix_from_py, matrix_to_py, vector_from_py, vector_to_py};
use crate::errors::{boundary, guarded, InvalidInput};

/// Rotation matrix of a rotation vector ω (3,).
#[pyfunction]
fn so3_exp<'py>(py: Python<'py>, omega: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    boundary(|| {
        let w = vector_from_py::<3>(omega, "omega")?;
        Ok(matrix_to_py(py, &So3::exp(&w).matrix()))
    })
}

/// Rotation vector (angle ≤ π) of a 3×3 rotation matrix.
#[pyfunction]
fn so3_log<'py>(py: Python<'py>, rotation: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
    boundary(|| {
        let r: Matrix3<f64> = matrix_from_py(rotation, "rotation")?;
        let so3 = guarded(|| So3::from_matrix(&r))?;
        Ok(vector_to_py(py, &so3.log()))
    })
}

/// 4×4 pose of a twist ξ = (ρ, ω) (6,), translation part first.
#[pyfunction]
fn se3_exp<'py>(py: Python<'py>, xi: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    boundary(|| {
        let x = vector_from_py::<6>(xi, "xi")?;
        Ok(matrix_to_py(py, &Se3::exp(&x).matrix()))
    })
}

/// Twist ξ = (ρ, ω) of a 4×4 rigid pose.
#[pyfunction]
fn se3_log<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
    boundary(|| {
        let m: Matrix4<f64> = matrix_from_py(pose, "pose")?;
        let t = guarded(|| Se3::from_matrix(&m))?;
        Ok(vector_to_py(py, &t.log()))
    })
}

/// 6×6 adjoint of a 4×4 rigid pose, (ρ, ω) ordering.
#[pyfunction]
fn se3_adjoint<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    boundary(|| {
        let m: Matrix4<f64> = matrix_from_py(pose, "pose")?;
        let t = guarded(|| Se3::from_matrix(&m))?;
        Ok(matrix_to_py(py, &t.adjoint()))
    })
}

/// 4×4 similarity [sR t; 0 1] of (ρ, ω, σ) (7,), σ = ln(scale).
#[pyfunction]
fn sim3_exp<'py>(py: Python<'py>, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    boundary(|| {
        let v: Vector7 = vector_from_py::<7>(x, "x")?;
        Ok(matrix_to_py(py, &Sim3::exp(&v).matrix()))
    })
}

fn sim3_from_matrix(m: &Matrix4<f64>) -> PyResult<Sim3> {
    let a: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let det = a.determinant();
    if !(det > 0.0) {
        return Err(InvalidInput::new_err(format!(
            "similarity's 3x3 block must have a positive determinant, got {det}"
        )));
    }
    let s = det.cbrt();
    let mut rigid = *m;
    rigid.fixed_view_mut::<3, 3>(0, 0).copy_from(&(a / s));
    let t = guarded(|| Se3::from_matrix(&rigid))?;
    Ok(Sim3::new(s, t.rotation, t.translation))
}

/// (ρ, ω, σ) of a 4×4 similarity.
#[pyfunction]
fn sim3_log<'py>(py: Python<'py>, transform: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
    boundary(|| {
        let m: Matrix4<f64> = matrix_from_py(transform, "transform")?;
        Ok(vector_to_py(py, &sim3_from_matrix(&m)?.log()))
    })
}

/// 7×7 adjoint of a 4×4 similarity, (ρ, ω, σ) ordering.
#[pyfunction]
fn sim3_adjoint<'py>(py: Python<'py>, transform: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    boundary(|| {
        let m: Matrix4<f64> = matrix_from_py(transform, "transform")?;
        Ok(matrix_to_py(py, &sim3_from_matrix(&m)?.adjoint()))
    })
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(so3_exp, m)?)?;
    m.add_function(wrap_pyfunction!(so3_log, m)?)?;
    m.add_function(wrap_pyfunction!(se3_exp, m)?)?;
    m.add_function(wrap_pyfunction!(se3_log, m)?)?;
    m.add_function(wrap_pyfunction!(se3_adjoint, m)?)?;
    m.add_function(wrap_pyfunction!(sim3_exp, m)?)?;
    m.add_function(wrap_pyfunction!(sim3_log, m)?)?;
    m.add_function(wrap_pyfunction!(sim3_adjoint, m)?)?;
    Ok(())
}
