//! Front-end access for tests and research: pixel selection and a standalone frame tracker.
use ddso_core::geometry::Se3;
use ddso_core::motion::MotionHistory;
use ddso_core::residual::{AffineBrightness, RobustCost};
use ddso_core::select::{select_pixels as core_select, SelectionSettings};
use ddso_core::track::{DepthSample, FrameTracker, TrackResult, TrackingReference};
use ddso_core::{Pyramid, Settings};
use nalgebra::Matrix4;
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray2};
use std::sync::Mutex;

use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{image_from_py, matrix_from_py, matrix_to_py};
use crate::camera::PyCamera;
use crate::errors::{boundary, guarded, to_py, InvalidInput, TrackerStateError};
use crate::settings::PySettings;

/// Select about ``n`` well-spread, high-gradient pixels of a grayscale image.
///
/// Returns an (N, 3) float32 array of ``x, y, kind`` where kind is the block size (1, 2 or 4)
/// that picked the pixel. Deterministic for a given ``seed``.
#[pyfunction]
#[pyo3(signature = (image, n = 2000, seed = 0, settings = None))]
fn select_pixels<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    n: usize,
    seed: u64,
    settings: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    boundary(|| {
        let img = image_from_py(image, "image")?;
        let s = PySettings::from_any(settings)?;
        if n > 1_000_000 {
            return Err(InvalidInput::new_err(format!("n = {n} is too large (at most 1000000)")));
        }
        let sel_settings = SelectionSettings {
            gradient_threshold_add: s.selection_gradient_add as f32,
            coarse_level_downweight: s.selection_level_downweight as f32,
            ..SelectionSettings::default()
        };
        let sel = py.detach(|| {
            guarded(|| {
                let pyr = Pyramid::new(&img, s.pyramid_levels);
                Ok(core_select(&pyr, 0, n, sel_settings, seed))
            })
        })?;
        let flat: Vec<f32> = sel.iter().flat_map(|p| [p.x as f32, p.y as f32, p.kind as f32]).collect();
        Ok(Array2::from_shape_vec((sel.len(), 3), flat).map_err(|e| InvalidInput::new_err(e.to_string()))?.into_pyarray(py))
    })
}

/// A standalone coarse-to-fine frame tracker (DSO's initial frame tracking), for testing and
/// research. Set a reference keyframe (image + sparse inverse depths), then track frames one
/// after another; DSO's motion hypotheses use the history of tracked frames. Calls from several
/// threads are serialized.
#[pyclass(name = "FrameTracker", module = "ddso._core", frozen)]
pub struct PyFrameTracker {
    camera: ddso_core::PinholeCamera,
    settings: Settings,
    state: Mutex<TrackerState>,
}

/// What tracking changes: the reference and the motion history.
struct TrackerState {
    tracker: Option<FrameTracker>,
    history: MotionHistory,
    last_rmse: Option<f64>,
    affine: AffineBrightness,
}

impl PyFrameTracker {
    /// Run `f` on the state, waiting for the lock without the GIL.
    fn with<T: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut TrackerState) -> PyResult<T> + Send) -> PyResult<T> {
        py.detach(|| {
            let mut state = self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
            boundary(|| f(&mut state))
        })
    }
}

fn result_to_dict<'py>(py: Python<'py>, r: &TrackResult) -> PyResult<Bound<'py, PyDict>> {
    let a = &r.alignment;
    let d = PyDict::new(py);
    d.set_item("pose", matrix_to_py(py, &a.pose.matrix()))?;
    d.set_item("affine", (a.affine.a, a.affine.b))?;
    d.set_item("rmse", a.rmse.to_vec())?;
    d.set_item("iterations", a.iterations.to_vec())?;
    d.set_item("points", a.points.to_vec())?;
    d.set_item("saturated_fraction", a.saturated_fraction)?;
    d.set_item("flow", (a.flow.full, a.flow.translation, a.flow.rotation))?;
    d.set_item("hypothesis", r.hypothesis)?;
    d.set_item("tried", r.tried)?;
    d.set_item("lost", r.lost)?;
    Ok(d)
}

#[pymethods]
impl PyFrameTracker {
    #[new]
    #[pyo3(signature = (camera, settings = None))]
    fn new(camera: &PyCamera, settings: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        boundary(|| {
            Ok(PyFrameTracker {
                camera: camera.inner,
                settings: PySettings::from_any(settings)?,
                state: Mutex::new(TrackerState {
                    tracker: None,
                    history: MotionHistory { last_to_ref: Se3::identity(), last_motion: Se3::identity() },
                    last_rmse: None,
                    affine: AffineBrightness::default(),
                }),
            })
        })
    }

    /// Set the reference keyframe: its image and (N, 3) points ``u, v, inverse_depth`` (or
    /// (N, 4) with a weight column) in level-0 pixel coordinates. Resets the motion history.
    #[pyo3(signature = (image, points, affine = (0.0, 0.0), exposure = 1.0))]
    fn set_reference(&self, py: Python<'_>, image: &Bound<'_, PyAny>, points: PyReadonlyArray2<'_, f64>, affine: (f64, f64), exposure: f64) -> PyResult<()> {
        boundary(|| {
            let img = image_from_py(image, "image")?;
            let pts = points.as_array();
            if pts.ncols() != 3 && pts.ncols() != 4 {
                return Err(InvalidInput::new_err(format!("points must have shape (N, 3) or (N, 4), got {:?}", pts.shape())));
            }
            if !(exposure.is_finite() && exposure > 0.0) || !affine.0.is_finite() || !affine.1.is_finite() {
                return Err(InvalidInput::new_err("exposure must be positive and affine finite"));
            }
            let samples: Vec<DepthSample> = pts
                .rows()
                .into_iter()
                .map(|r| DepthSample { u: r[0], v: r[1], idepth: r[2], weight: if r.len() > 3 { r[3] } else { 1.0 } })
                .collect();
            if samples.iter().any(|s| !(s.u.is_finite() && s.v.is_finite() && s.idepth.is_finite() && s.weight.is_finite())) {
                return Err(InvalidInput::new_err("points contain NaN or infinity"));
            }
            let (cam, settings) = (self.camera, self.settings.clone());
            let aff = AffineBrightness::new(affine.0, affine.1);
            let tracker = py.detach(|| {
                guarded(|| {
                    let pyr = Pyramid::new(&img, settings.pyramid_levels);
                    let cost = RobustCost { huber: settings.huber_threshold, gradient_c: settings.gradient_weight_c };
                    let reference = TrackingReference::new(&pyr, &cam, &samples, aff, exposure, &cost)?;
                    Ok(FrameTracker::new(&settings, reference))
                })
            })?;
            self.with(py, |st| {
                st.tracker = Some(tracker);
                st.history = MotionHistory { last_to_ref: Se3::identity(), last_motion: Se3::identity() };
                st.last_rmse = None;
                st.affine = aff;
                Ok(())
            })
        })
    }

    /// Reference points per pyramid level after spreading and dilation.
    fn reference_points(&self, py: Python<'_>) -> PyResult<Vec<usize>> {
        boundary(|| {
            self.with(py, |st| {
                let t = st.tracker.as_ref().ok_or_else(|| TrackerStateError::new_err("call set_reference first"))?;
                Ok(t.reference().levels.iter().map(|l| l.len()).collect())
            })
        })
    }

    /// Track the next frame. ``prior`` is an optional 4×4 ``T_{t,t-1}`` (maps the previous
    /// frame's coordinates into this frame's), tried before DSO's hypotheses; ``hypotheses``
    /// replaces the automatic list by explicit 4×4 ``T_frame_ref`` poses. Returns a dict with
    /// ``pose`` (4×4 ``T_frame_ref``), ``affine``, ``rmse`` per level, ``iterations``,
    /// ``points``, ``saturated_fraction``, ``flow`` (full, translation, rotation),
    /// ``hypothesis``, ``tried`` and ``lost``.
    #[pyo3(signature = (image, prior = None, exposure = 1.0, hypotheses = None))]
    fn track<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        prior: Option<&Bound<'py, PyAny>>,
        exposure: f64,
        hypotheses: Option<Vec<Bound<'py, PyAny>>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            let img = image_from_py(image, "image")?;
            let prior = match prior {
                Some(p) if !p.is_none() => {
                    let m: Matrix4<f64> = matrix_from_py(p, "prior")?;
                    Some(guarded(|| Se3::from_matrix(&m))?)
                }
                _ => None,
            };
            let explicit: Option<Vec<Se3>> = match hypotheses {
                Some(list) => {
                    let mut v = Vec::with_capacity(list.len());
                    for h in &list {
                        let m: Matrix4<f64> = matrix_from_py(h, "hypothesis")?;
                        v.push(guarded(|| Se3::from_matrix(&m))?);
                    }
                    Some(v)
                }
                None => None,
            };
            if !(exposure.is_finite() && exposure > 0.0) {
                return Err(InvalidInput::new_err(format!("exposure must be positive, got {exposure}")));
            }
            let levels = self.settings.pyramid_levels;
            let result = self.with(py, |st| {
                let tracker = st.tracker.as_ref().ok_or_else(|| TrackerStateError::new_err("call set_reference before track"))?;
                let pyr = Pyramid::new(&img, levels);
                let result = match &explicit {
                    Some(h) => tracker.track(&pyr, h, st.affine, exposure, st.last_rmse),
                    None => tracker.track_next(&pyr, &st.history, prior.as_ref(), st.affine, exposure, st.last_rmse),
                }
                .map_err(to_py)?;
                if !result.lost {
                    let pose = result.alignment.pose;
                    st.history = MotionHistory { last_to_ref: pose, last_motion: pose * st.history.last_to_ref.inverse() };
                    st.last_rmse = Some(result.alignment.rmse[0]);
                    st.affine = result.alignment.affine;
                }
                Ok(result)
            })?;
            result_to_dict(py, &result)
        })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(select_pixels, m)?)?;
    m.add_class::<PyFrameTracker>()
}
