//! The Python exception hierarchy and the mapping from core errors and panics onto it.
//!
//! ```text
//! DdsoError
//! ├── InvalidInput       bad arguments: shapes, dtypes, NaN, settings out of range
//! ├── CalibrationError   invalid intrinsics, or intrinsics that do not fit the images
//! ├── DatasetError       missing or malformed dataset files (raised by the Python layer)
//! ├── ModelError         unreadable or wrong-shaped learned models (raised by the Python layer)
//! ├── TrackerStateError  call not valid in the object's state (e.g. must reset)
//! ├── NumericalError     a numerical step failed
//! └── InternalError      a bug: a panic in the core, caught at the boundary
//! ```
use std::panic::{catch_unwind, AssertUnwindSafe};

use ddso_core::Error;
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;

create_exception!(ddso, DdsoError, PyException, "Base class of every error ddso raises.");
create_exception!(ddso, InvalidInput, DdsoError, "An argument is malformed (shape, dtype, NaN, range).");
create_exception!(ddso, CalibrationError, DdsoError, "Camera intrinsics are invalid or do not match the images.");
create_exception!(ddso, DatasetError, DdsoError, "A dataset's files are missing, malformed or inconsistent.");
create_exception!(ddso, ModelError, DdsoError, "A learned model cannot be loaded or has the wrong shape.");
create_exception!(ddso, TrackerStateError, DdsoError, "The call is not valid in the object's current state.");
create_exception!(ddso, NumericalError, DdsoError, "A numerical step of the core failed.");
create_exception!(ddso, InternalError, DdsoError, "A bug in ddso (a panic in the core, caught). Please report it.");

/// Map a core error to its Python exception.
pub fn to_py(err: Error) -> PyErr {
    match err {
        Error::InvalidInput(m) => InvalidInput::new_err(m),
        Error::Calibration(m) => CalibrationError::new_err(m),
        Error::State(m) => TrackerStateError::new_err(m),
        Error::Numerical(m) => NumericalError::new_err(m),
    }
}

/// Run a core call, turning its errors into Python exceptions and a panic into `InternalError`
/// instead of letting it unwind into the interpreter.
pub fn guarded<T>(f: impl FnOnce() -> ddso_core::Result<T>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(to_py(e)),
        Err(payload) => {
            let msg = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(InternalError::new_err(format!("internal error in the ddso core: {msg}")))
        }
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("DdsoError", py.get_type::<DdsoError>())?;
    m.add("InvalidInput", py.get_type::<InvalidInput>())?;
    m.add("CalibrationError", py.get_type::<CalibrationError>())?;
    m.add("DatasetError", py.get_type::<DatasetError>())?;
    m.add("ModelError", py.get_type::<ModelError>())?;
    m.add("TrackerStateError", py.get_type::<TrackerStateError>())?;
    m.add("NumericalError", py.get_type::<NumericalError>())?;
    m.add("InternalError", py.get_type::<InternalError>())?;
    Ok(())
}
