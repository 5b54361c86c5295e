//! `ddso.Settings`: every tunable number of the tracker, by name.
use ddso_core::settings::SettingValue;
use ddso_core::Settings;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyTuple};

use crate::errors::{boundary, guarded, InvalidInput};

/// Tracker settings, DSO's defaults. Read and write fields as attributes
/// (``s.huber_threshold = 7.0``); ``Settings.fields()`` documents each one. Values are checked
/// when assigned (type) and when a tracker is built from them (range).
#[pyclass(name = "Settings", module = "ddso")]
#[derive(Clone)]
pub struct PySettings {
    pub inner: Settings,
}

fn to_py<'py>(py: Python<'py>, v: SettingValue) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        SettingValue::Float(x) => PyFloat::new(py, x).into_any(),
        SettingValue::Int(x) => x.into_pyobject(py)?.into_any(),
        SettingValue::Bool(x) => PyBool::new(py, x).to_owned().into_any(),
        SettingValue::Levels(x) => PyList::new(py, x)?.into_any(),
    })
}

fn from_py(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<SettingValue> {
    if obj.is_instance_of::<PyBool>() {
        return Ok(SettingValue::Bool(obj.extract()?));
    }
    if obj.is_instance_of::<PyInt>() {
        return obj
            .extract()
            .map(SettingValue::Int)
            .map_err(|_| InvalidInput::new_err(format!("setting {name}: the integer {obj} is out of range")));
    }
    if let Ok(x) = obj.extract::<f64>() {
        return Ok(SettingValue::Float(x));
    }
    if let Ok(x) = obj.extract::<Vec<i64>>() {
        return Ok(SettingValue::Levels(x));
    }
    Err(InvalidInput::new_err(format!(
        "setting {name}: unsupported value of type {}",
        obj.get_type().name().map(|n| n.to_string()).unwrap_or_default()
    )))
}

impl PySettings {
    pub fn from_any(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Settings> {
        let s = match obj {
            None => Settings::default(),
            Some(o) if o.is_none() => Settings::default(),
            Some(o) => match o.cast::<PySettings>() {
                Ok(s) => s.borrow().inner.clone(),
                Err(_) => {
                    let d = o.cast::<PyDict>().map_err(|_| {
                        InvalidInput::new_err("settings must be a ddso.Settings or a dict of setting names to values")
                    })?;
                    PySettings::from_mapping(d)?.inner
                }
            },
        };
        guarded(|| s.validate())?;
        Ok(s)
    }

    fn from_mapping(d: &Bound<'_, PyDict>) -> PyResult<Self> {
        let mut s = Settings::default();
        for (k, v) in d.iter() {
            let name: String = k.extract()?;
            let value = from_py(&name, &v)?;
            guarded(|| s.set(&name, value))?;
        }
        Ok(PySettings { inner: s })
    }
}

#[pymethods]
impl PySettings {
    #[new]
    #[pyo3(signature = (**kwargs))]
    fn new(kwargs: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        boundary(|| {
            match kwargs {
                Some(d) => PySettings::from_mapping(d),
                None => Ok(PySettings { inner: Settings::default() }),
            }
        })
    }

    fn __getattr__<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyAny>> {
        boundary(|| {
            match self.inner.get(name) {
                Some(v) => to_py(py, v),
                None => Err(pyo3::exceptions::PyAttributeError::new_err(format!("Settings has no field {name:?}"))),
            }
        })
    }

    fn __setattr__(&mut self, name: &str, value: &Bound<'_, PyAny>) -> PyResult<()> {
        boundary(|| {
            let v = from_py(name, value)?;
            guarded(|| self.inner.set(name, v))
        })
    }

    fn __dir__(&self) -> Vec<&'static str> {
        Settings::FIELDS.iter().map(|(n, _)| *n).collect()
    }

    /// Check every value's range; raises InvalidInput naming the first bad field.
    fn validate(&self) -> PyResult<()> {
        boundary(|| {
            guarded(|| self.inner.validate())
        })
    }

    /// ``{name: documentation}`` of every field.
    #[staticmethod]
    fn fields(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
        boundary(|| {
            let d = PyDict::new(py);
            for (n, doc) in Settings::FIELDS {
                d.set_item(n, doc.trim())?;
            }
            Ok(d)
        })
    }

    /// ``{name: value}`` of every field.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        boundary(|| {
            let d = PyDict::new(py);
            for (n, _) in Settings::FIELDS {
                if let Some(v) = self.inner.get(n) {
                    d.set_item(n, to_py(py, v)?)?;
                }
            }
            Ok(d)
        })
    }

    /// Settings from a ``{name: value}`` mapping (unknown names raise InvalidInput).
    #[staticmethod]
    fn from_dict(d: &Bound<'_, PyDict>) -> PyResult<Self> {
        boundary(|| {
            PySettings::from_mapping(d)
        })
    }

    fn copy(&self) -> PyResult<Self> {
        boundary(|| Ok(self.clone()))
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<PySettings>().map(|o| o.borrow().inner == self.inner).unwrap_or(false)
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        boundary(|| {
            let defaults = Settings::default();
            let mut changed = Vec::new();
            for (n, _) in Settings::FIELDS {
                if let Some(v) = self.inner.get(n) {
                    if Some(&v) != defaults.get(n).as_ref() {
                        changed.push(format!("{n}={}", to_py(py, v)?.repr()?));
                    }
                }
            }
            Ok(format!("Settings({})", changed.join(", ")))
        })
    }

    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        boundary(|| {
            let py = slf.py();
            let d = slf.borrow().to_dict(py)?;
            let ctor = slf.get_type().getattr("from_dict")?;
            Ok((ctor, PyTuple::new(py, [d])?))
        })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySettings>()
}
