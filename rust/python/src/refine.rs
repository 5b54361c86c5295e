//! `ddso._core.Refinement`: the offline global photometric refinement of a run
//! (`ddso_core::refine`), stepped from Python so that a progress bar can follow it.
use std::sync::Mutex;

use ddso_core::refine::GlobalRefinement;
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::{boundary, guarded};
use crate::odometry::{point_arrays, poses_to_array, trajectory_dict, PointArrays};

/// A bundle adjustment over every keyframe of a run and the points its map kept, made by
/// :meth:`Odometry.refinement`. Call :meth:`step` until it reports ``done`` (or enough), then
/// :meth:`finish`; :meth:`trajectory` and :meth:`point_cloud` give the refined estimates.
#[pyclass(name = "Refinement", module = "ddso._core", frozen)]
pub struct PyRefinement {
    inner: Mutex<GlobalRefinement>,
}

impl PyRefinement {
    pub fn new(r: GlobalRefinement) -> Self {
        PyRefinement { inner: Mutex::new(r) }
    }

    fn with<T: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut GlobalRefinement) -> ddso_core::Result<T> + Send) -> PyResult<T> {
        py.detach(|| {
            let mut r = self.inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
            guarded(|| f(&mut r))
        })
    }
}

#[pymethods]
impl PyRefinement {
    /// ``(keyframes, points)`` in the problem.
    #[getter]
    fn size(&self, py: Python<'_>) -> PyResult<(usize, usize)> {
        boundary(|| self.with(py, |r| Ok(r.size())))
    }

    /// One Levenberg-Marquardt iteration: a dict with ``iteration``, ``energy_before``,
    /// ``energy_after`` (total energy), ``accepted`` and ``done`` (nothing moves any more).
    fn step<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            let it = self.with(py, |r| r.step())?;
            let d = PyDict::new(py);
            d.set_item("iteration", it.iteration)?;
            d.set_item("energy_before", it.energy_before)?;
            d.set_item("energy_after", it.energy_after)?;
            d.set_item("accepted", it.accepted)?;
            d.set_item("done", it.done)?;
            Ok(d)
        })
    }

    /// End the refinement (each map segment put in the lowest photometric state it passed
    /// through; one that never went below its start is put back): a dict with ``iterations``, ``segments``, ``keyframes``, ``points``,
    /// ``residuals``, ``rejected_residuals``, ``initial_photometric_energy``,
    /// ``final_photometric_energy``, ``reverted_segments`` and ``vignetting_at_corner`` (the
    /// estimated vignetting's attenuation at the farthest corner, or None).
    fn finish<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            let s = self.with(py, |r| Ok(r.finish()))?;
            let d = PyDict::new(py);
            d.set_item("iterations", s.iterations)?;
            d.set_item("segments", s.segments)?;
            d.set_item("keyframes", s.keyframes)?;
            d.set_item("points", s.points)?;
            d.set_item("residuals", s.residuals)?;
            d.set_item("rejected_residuals", s.rejected_residuals)?;
            d.set_item("initial_photometric_energy", s.initial_photometric_energy)?;
            d.set_item("final_photometric_energy", s.final_photometric_energy)?;
            d.set_item("reverted_segments", s.reverted_segments)?;
            d.set_item("vignetting_at_corner", s.vignetting_at_corner)?;
            Ok(d)
        })
    }

    /// The vignetting estimated from the map and divided out of the keyframes' images, as a
    /// float32 image of the camera's size (1 at the principal point), or None.
    fn vignette<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
        boundary(|| {
            let found = self.with(py, |r| Ok(r.vignetting().map(|v| (v.image(r.camera().width, r.camera().height), r.camera().width, r.camera().height))))?;
            found
                .map(|(data, w, h)| Array2::from_shape_vec((h, w), data).map(|a| a.into_pyarray(py)).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string())))
                .transpose()
        })
    }

    /// Every frame with its keyframe's refined pose, as :meth:`Odometry.trajectory`.
    fn trajectory<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            let t = self.with(py, |r| Ok(r.trajectory()))?;
            trajectory_dict(py, &t)
        })
    }

    /// Refined keyframes: dict with ``id`` (K,) and ``pose`` (K, 4, 4 camera-to-world).
    fn keyframes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            let k = self.with(py, |r| Ok(r.keyframe_poses()))?;
            let d = PyDict::new(py);
            d.set_item("id", Array1::from_iter(k.keys().map(|&id| id as i64)).into_pyarray(py))?;
            d.set_item("pose", poses_to_array(k.values().map(|p| Some(p.matrix()))).into_pyarray(py))?;
            Ok(d)
        })
    }

    /// The refined point cloud: ``(points (N, 3) float64, intensities (N,) float32)``.
    fn point_cloud<'py>(&self, py: Python<'py>) -> PyResult<PointArrays<'py>> {
        boundary(|| {
            let pts = self.with(py, |r| Ok(r.points()))?;
            point_arrays(py, &pts)
        })
    }
}
