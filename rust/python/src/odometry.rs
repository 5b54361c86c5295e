//! `ddso._core.Odometry`: the full tracker. The Python `ddso.Tracker` wraps it with the pose
//! prior and the trajectory bookkeeping of the public API.
//!
//! The odometry sits behind a mutex and every call waits for it with the GIL released: calls
//! from several Python threads are serialized (a `trajectory()` from a viewer thread waits for
//! the `track()` in progress) instead of failing on a borrow.
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use ddso_core::geometry::Se3;
use ddso_core::map::{MapPoint, MAX_OBSERVERS};
use ddso_core::odometry::{FrameResult, Odometry, TrajectoryEntry};
use ddso_core::photometric::PhotometricCalibration;
use nalgebra::Matrix4;
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::arrays::{image_from_py, matrix_from_py, matrix_to_py};
use crate::camera::PyCamera;
use crate::errors::{boundary, guarded, InternalError, InvalidInput, TrackerStateError};
use crate::settings::PySettings;

/// Monocular direct sparse odometry (DSO) with optional relative-pose priors.
///
/// Feed frames in order with :meth:`track`; read every frame's latest pose with
/// :meth:`trajectory`. A refused frame (a ``DdsoError``) leaves the odometry as it was. After an
/// ``InternalError`` (a bug) :meth:`track` refuses further frames until :meth:`reset`; what was
/// tracked until then can still be read. Safe to share between threads: calls are serialized.
#[pyclass(name = "Odometry", module = "ddso._core", frozen)]
pub struct PyOdometry {
    inner: Mutex<Odometry>,
    camera: PyCamera,
    /// An internal error interrupted a `track()`: the state may be half-updated.
    broken: AtomicBool,
}

fn frame_result<'py>(py: Python<'py>, r: &FrameResult) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("index", r.index)?;
    d.set_item("status", r.status.as_str())?;
    d.set_item("is_keyframe", r.is_keyframe)?;
    match &r.pose {
        Some(p) => d.set_item("pose", matrix_to_py(py, &p.matrix()))?,
        None => d.set_item("pose", py.None())?,
    }
    d.set_item("rmse", r.rmse)?;
    d.set_item("hypothesis", r.hypothesis)?;
    d.set_item("tried", r.tried)?;
    d.set_item("active_points", r.active_points)?;
    d.set_item("keyframes_in_window", r.keyframes_in_window)?;
    Ok(d)
}

pub(crate) fn poses_to_array(poses: impl ExactSizeIterator<Item = Option<Matrix4<f64>>>) -> Array3<f64> {
    let mut out = Array3::<f64>::from_elem((poses.len(), 4, 4), f64::NAN);
    for (i, m) in poses.enumerate() {
        if let Some(m) = m {
            for r in 0..4 {
                for c in 0..4 {
                    out[[i, r, c]] = m[(r, c)];
                }
            }
        }
    }
    out
}

/// A trajectory as the dict of arrays that :meth:`Odometry.trajectory` returns.
pub(crate) fn trajectory_dict<'py>(py: Python<'py>, t: &[TrajectoryEntry]) -> PyResult<Bound<'py, PyDict>> {
    let poses = poses_to_array(t.iter().map(|e| e.pose.map(|p| p.matrix())));
    let d = PyDict::new(py);
    d.set_item("index", Array1::from_iter(t.iter().map(|e| e.index as i64)).into_pyarray(py))?;
    d.set_item("timestamp", Array1::from_iter(t.iter().map(|e| e.timestamp)).into_pyarray(py))?;
    d.set_item("pose", poses.into_pyarray(py))?;
    d.set_item("status", t.iter().map(|e| e.status.as_str()).collect::<Vec<_>>())?;
    d.set_item("is_keyframe", Array1::from_iter(t.iter().map(|e| e.is_keyframe)).into_pyarray(py))?;
    d.set_item("segment", Array1::from_iter(t.iter().map(|e| e.segment as i64)).into_pyarray(py))?;
    d.set_item("from_initializer", Array1::from_iter(t.iter().map(|e| e.from_initializer)).into_pyarray(py))?;
    Ok(d)
}

/// Points as ``(positions (N, 3) float64, intensities (N,) float32)``.
pub(crate) type PointArrays<'py> = (Bound<'py, numpy::PyArray2<f64>>, Bound<'py, numpy::PyArray1<f32>>);

pub(crate) fn point_arrays<'py>(py: Python<'py>, pts: &[MapPoint]) -> PyResult<PointArrays<'py>> {
    let mut xyz = Array2::<f64>::zeros((pts.len(), 3));
    for (i, p) in pts.iter().enumerate() {
        for k in 0..3 {
            xyz[[i, k]] = p.position[k];
        }
    }
    let inten = Array1::from_iter(pts.iter().map(|p| p.intensity));
    Ok((xyz.into_pyarray(py), inten.into_pyarray(py)))
}

impl PyOdometry {
    /// Run `f` on the odometry: waits for the lock without the GIL, then runs `f` inside the
    /// panic boundary (so the lock is never poisoned).
    fn with<T: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut Odometry) -> ddso_core::Result<T> + Send) -> PyResult<T> {
        py.detach(|| {
            let mut odometry = self.inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
            guarded(|| f(&mut odometry))
        })
    }

    fn check_usable(&self) -> PyResult<()> {
        if self.broken.load(Ordering::SeqCst) {
            return Err(TrackerStateError::new_err(
                "the tracker hit an internal error earlier and must be reset (call reset()); its trajectory \
                 up to then can still be read",
            ));
        }
        Ok(())
    }
}

#[pymethods]
impl PyOdometry {
    /// ``inverse_response`` (256 values, DSO's pcalib.txt) and ``vignette`` (an (H, W) array
    /// of the camera's size) give a photometric calibration applied to every frame.
    #[new]
    #[pyo3(signature = (camera, settings = None, inverse_response = None, vignette = None))]
    fn new(
        camera: &PyCamera,
        settings: Option<&Bound<'_, PyAny>>,
        inverse_response: Option<Vec<f64>>,
        vignette: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        boundary(|| {
            let s = PySettings::from_any(settings)?;
            let mut inner = guarded(|| Odometry::new(camera.inner, s))?;
            let vignette = match vignette {
                Some(v) if !v.is_none() => Some(image_from_py(v, "vignette")?),
                _ => None,
            };
            let response = match (inverse_response, &vignette) {
                (Some(g), _) => Some(g),
                (None, Some(_)) => Some((0..256).map(|k| k as f64).collect()),
                (None, None) => None,
            };
            if let Some(g) = response {
                let cal = guarded(|| PhotometricCalibration::new(&g, vignette))?;
                guarded(|| inner.set_photometric_calibration(Some(cal)))?;
            }
            Ok(PyOdometry { inner: Mutex::new(inner), camera: camera.clone(), broken: AtomicBool::new(false) })
        })
    }

    /// The camera.
    #[getter]
    fn camera(&self) -> PyCamera {
        self.camera.clone()
    }

    /// A copy of the settings in use.
    #[getter]
    fn settings(&self, py: Python<'_>) -> PyResult<PySettings> {
        boundary(|| Ok(PySettings { inner: self.with(py, |o| Ok(o.settings().clone()))? }))
    }

    /// Raise the error :meth:`track` would raise for a frame of ``width × height`` pixels with
    /// this timestamp and exposure (size, increasing finite timestamp, positive exposure),
    /// without tracking anything. Callers that do work per frame first (a pose prior) use it to
    /// refuse a bad frame before that work.
    #[pyo3(signature = (width, height, timestamp, exposure = None))]
    fn check_frame(&self, py: Python<'_>, width: usize, height: usize, timestamp: f64, exposure: Option<f64>) -> PyResult<()> {
        boundary(|| self.with(py, |o| o.check_frame(width, height, timestamp, exposure)))
    }

    /// Track the next frame: a 2-D grayscale image (uint8, uint16, or float in 0..255 units),
    /// its timestamp (seconds, increasing), optionally its exposure time and a prior relative
    /// pose ``T_{t,t-1}`` (4×4). Returns a dict with ``index``, ``status``, ``is_keyframe``,
    /// ``pose`` (4×4 camera-to-world or None), ``rmse``, ``hypothesis``, ``tried``,
    /// ``active_points`` and ``keyframes_in_window``.
    #[pyo3(signature = (image, timestamp, exposure = None, prior = None))]
    fn track<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        timestamp: f64,
        exposure: Option<f64>,
        prior: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            self.check_usable()?;
            let img = image_from_py(image, "image")?;
            let prior = match prior {
                Some(p) if !p.is_none() => {
                    let m: Matrix4<f64> = matrix_from_py(p, "prior")?;
                    Some(guarded(|| Se3::from_matrix(&m)).map_err(|e| InvalidInput::new_err(format!("prior: {e}")))?)
                }
                _ => None,
            };
            let result = self.with(py, |o| o.track(&img, timestamp, exposure, prior));
            match result {
                Ok(r) => frame_result(py, &r),
                Err(e) => {
                    if e.is_instance_of::<InternalError>(py) {
                        self.broken.store(true, Ordering::SeqCst);
                    }
                    Err(e)
                }
            }
        })
    }

    /// Forget everything and start again with the next frame.
    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        boundary(|| {
            self.with(py, |o| o.reset())?;
            self.broken.store(false, Ordering::SeqCst);
            Ok(())
        })
    }

    /// Wait until the mapping thread has finished every queued frame (concurrent mapping), so
    /// that :meth:`trajectory` and :meth:`point_cloud` include them; no effect otherwise.
    fn flush(&self, py: Python<'_>) -> PyResult<()> {
        boundary(|| {
            self.check_usable()?;
            let result = self.with(py, |o| {
                o.flush();
                Ok(())
            });
            if let Err(e) = &result {
                if e.is_instance_of::<InternalError>(py) {
                    self.broken.store(true, Ordering::SeqCst);
                }
            }
            result
        })
    }

    /// Every frame so far: a dict of arrays ``index`` (N,), ``timestamp`` (N,), ``pose``
    /// (N, 4, 4; camera-to-world, NaN where unknown), ``status`` (list of str),
    /// ``is_keyframe``, ``segment``, ``from_initializer``.
    fn trajectory<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            let t = self.with(py, |o| Ok(o.trajectory()))?;
            trajectory_dict(py, &t)
        })
    }

    /// The offline global refinement over every keyframe so far and the map's points
    /// (:class:`Refinement`; waits for the mapping thread). Needs ``keep_keyframe_images`` in
    /// the settings from the start of the run.
    fn refinement(&self, py: Python<'_>) -> PyResult<crate::refine::PyRefinement> {
        boundary(|| {
            self.check_usable()?;
            let r = self.with(py, |o| o.refinement())?;
            Ok(crate::refine::PyRefinement::new(r))
        })
    }

    /// Keyframes: dict with ``id`` (K,), ``frame_index`` (K,), ``timestamp`` (K,) and ``pose``
    /// (K, 4, 4 camera-to-world).
    fn keyframes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            let k = self.with(py, |o| Ok(o.keyframes()))?;
            let poses = poses_to_array(k.iter().map(|e| Some(e.pose.matrix())));
            let d = PyDict::new(py);
            d.set_item("id", Array1::from_iter(k.iter().map(|e| e.id as i64)).into_pyarray(py))?;
            d.set_item("frame_index", Array1::from_iter(k.iter().map(|e| e.frame_index as i64)).into_pyarray(py))?;
            d.set_item("timestamp", Array1::from_iter(k.iter().map(|e| e.timestamp)).into_pyarray(py))?;
            d.set_item("pose", poses.into_pyarray(py))?;
            Ok(d)
        })
    }

    /// Loops closed so far: ``(loops, refused)``, each loop a dict with ``query_frame`` and
    /// ``candidate_frame`` (input frame indices of the keyframe that closed it and of the
    /// earlier one it revisits), ``query_keyframe``, ``candidate_keyframe``, ``inliers``,
    /// ``photometric_ratio``, ``scale`` and the pose graph's ``cost_before`` / ``cost_after``;
    /// ``refused`` counts candidates that failed verification or the pose graph's check.
    fn loops<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyList>, usize)> {
        boundary(|| {
            let (events, refused) = self.with(py, |o| Ok(o.loops()))?;
            let out = PyList::empty(py);
            for e in events {
                let d = PyDict::new(py);
                d.set_item("query_frame", e.query_frame)?;
                d.set_item("candidate_frame", e.candidate_frame)?;
                d.set_item("query_keyframe", e.query)?;
                d.set_item("candidate_keyframe", e.candidate)?;
                d.set_item("inliers", e.inliers)?;
                d.set_item("photometric_ratio", e.photometric_ratio)?;
                d.set_item("scale", e.scale)?;
                d.set_item("relative_pose", matrix_to_py(py, &e.s_qc.matrix()))?;
                d.set_item("cost_before", e.cost_before)?;
                d.set_item("cost_after", e.cost_after)?;
                out.append(d)?;
            }
            Ok((out, refused))
        })
    }

    /// The point cloud: ``(points (N, 3) float64 world coordinates, intensities (N,) float32)``;
    /// marginalized points, plus the window's active points with ``include_active``.
    #[pyo3(signature = (include_active = true))]
    fn point_cloud<'py>(&self, py: Python<'py>, include_active: bool) -> PyResult<PointArrays<'py>> {
        boundary(|| {
            let pts = self.with(py, |o| Ok(o.point_cloud(include_active)))?;
            point_arrays(py, &pts)
        })
    }

    /// The map points with their provenance: a dict of arrays ``position`` (N, 3 world),
    /// ``intensity`` (N,), ``keyframe`` (N,; host keyframe id), ``segment`` (N,), ``pixel``
    /// (N, 2; host pixel, centres at integer coordinates), ``idepth`` (N,; inverse depth in the
    /// host camera) and ``observers`` (N, MAX_OBSERVERS; ids of the other keyframes in which
    /// the point was an inlier when it left the window, padded with -1). ``include_map=False``
    /// leaves the marginalized points out (only the window's active points, with
    /// ``include_active``). ``wait=False`` returns ``None`` instead of waiting while the mapping
    /// thread is working (concurrent mapping).
    #[pyo3(signature = (include_active = true, include_map = true, wait = true))]
    fn map_points<'py>(&self, py: Python<'py>, include_active: bool, include_map: bool, wait: bool) -> PyResult<Option<Bound<'py, PyDict>>> {
        boundary(|| {
            let pts = self.with(py, |o| Ok(if wait { Some(o.points(include_map, include_active)) } else { o.try_points(include_map, include_active) }))?;
            let Some(pts) = pts else {
                return Ok(None);
            };
            let n = pts.len();
            let mut xyz = Array2::<f64>::zeros((n, 3));
            let mut pixel = Array2::<f64>::zeros((n, 2));
            let mut observers = Array2::<i64>::from_elem((n, MAX_OBSERVERS), -1);
            for (i, p) in pts.iter().enumerate() {
                for k in 0..3 {
                    xyz[[i, k]] = p.position[k];
                }
                pixel[[i, 0]] = p.pixel[0];
                pixel[[i, 1]] = p.pixel[1];
                for (k, o) in p.observers().enumerate() {
                    observers[[i, k]] = o as i64;
                }
            }
            let d = PyDict::new(py);
            d.set_item("position", xyz.into_pyarray(py))?;
            d.set_item("intensity", Array1::from_iter(pts.iter().map(|p| p.intensity)).into_pyarray(py))?;
            d.set_item("keyframe", Array1::from_iter(pts.iter().map(|p| p.keyframe as i64)).into_pyarray(py))?;
            d.set_item("segment", Array1::from_iter(pts.iter().map(|p| p.segment as i64)).into_pyarray(py))?;
            d.set_item("pixel", pixel.into_pyarray(py))?;
            d.set_item("idepth", Array1::from_iter(pts.iter().map(|p| p.idepth)).into_pyarray(py))?;
            d.set_item("observers", observers.into_pyarray(py))?;
            Ok(Some(d))
        })
    }

    /// Counters and per-stage timings (seconds, cumulative).
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            let (t, (mapping, waited), frames, keyframes, init, lost, active, candidates, map, vignetting) = self.with(py, |o| {
                Ok((
                    o.timings(),
                    (o.mapping_seconds(), o.mapping_wait_seconds()),
                    o.frame_count(),
                    o.keyframe_count(),
                    o.initialized_at(),
                    o.lost_events(),
                    o.active_point_count(),
                    o.candidate_count(),
                    o.map_point_count(),
                    o.online_vignetting().map(|v| v.at_corner()),
                ))
            })?;
            let d = PyDict::new(py);
            d.set_item("frames", frames)?;
            d.set_item("keyframes", keyframes)?;
            d.set_item("initialized_at_frame", init)?;
            d.set_item("lost_events", lost)?;
            d.set_item("active_points", active)?;
            d.set_item("candidates", candidates)?;
            d.set_item("map_points", map)?;
            d.set_item("mapping_seconds", mapping)?;
            d.set_item("mapping_wait_seconds", waited)?;
            d.set_item("online_vignetting_at_corner", vignetting)?;
            let s = PyDict::new(py);
            s.set_item("pyramid", t.pyramid)?;
            s.set_item("initialization", t.initialization)?;
            s.set_item("tracking", t.tracking)?;
            s.set_item("tracing", t.tracing)?;
            s.set_item("activation", t.activation)?;
            s.set_item("optimization", t.optimization)?;
            s.set_item("marginalization", t.marginalization)?;
            s.set_item("keyframe_other", t.keyframe_other)?;
            s.set_item("loop_closure", t.loop_closure)?;
            d.set_item("seconds", s)?;
            Ok(d)
        })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyOdometry>()?;
    m.add_class::<crate::refine::PyRefinement>()?;
    m.add("ROTATION_TOLERANCE", ddso_core::geometry::ROTATION_TOLERANCE)
}
