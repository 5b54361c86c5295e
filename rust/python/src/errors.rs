//! The Python exception hierarchy and the mapping from core errors and panics onto it.
//!
//! ```text
//! DdsoError                 what a caller can cause and handle: bad input, bad files, state
//! ├── InvalidInput          bad arguments: shapes, dtypes, NaN, settings out of range
//! ├── CalibrationError      invalid intrinsics, or intrinsics that do not fit the images
//! ├── DatasetError          missing or malformed dataset files (raised by the Python layer)
//! ├── ModelError            unreadable or wrong-shaped learned models (raised by the Python layer)
//! ├── TrackerStateError     call not valid in the object's state (e.g. must reset)
//! └── NumericalError        a numerical step failed
//! RuntimeError
//! └── InternalError         a bug in ddso: a panic in the core or the bindings, caught here
//! ```
//!
//! `InternalError` is deliberately outside `DdsoError`: `except DdsoError` is what callers write
//! around bad input, and it must not swallow bugs.
//!
//! Every Python entry point of `ddso._core` runs its body in [`boundary`], so no Rust panic
//! reaches the interpreter as pyo3's `PanicException` (a `BaseException`).
use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};

use ddso_core::Error;
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyRuntimeError};
use pyo3::prelude::*;

create_exception!(ddso, DdsoError, PyException, "Base class of the errors a caller can cause and handle (bad input, files, state).");
create_exception!(ddso, InvalidInput, DdsoError, "An argument is malformed (shape, dtype, NaN, range).");
create_exception!(ddso, CalibrationError, DdsoError, "Camera intrinsics are invalid or do not match the images.");
create_exception!(ddso, DatasetError, DdsoError, "A dataset's files are missing, malformed or inconsistent.");
create_exception!(ddso, ModelError, DdsoError, "A learned model cannot be loaded or has the wrong shape.");
create_exception!(ddso, TrackerStateError, DdsoError, "The call is not valid in the object's current state.");
create_exception!(ddso, NumericalError, DdsoError, "A numerical step of the core failed.");
create_exception!(
    ddso,
    InternalError,
    PyRuntimeError,
    "A bug in ddso (a panic in the core, caught), not a problem with the input: please report it. \
     Not a DdsoError, so `except DdsoError` does not hide it."
);

/// Map a core error to its Python exception.
pub fn to_py(err: Error) -> PyErr {
    match err {
        Error::InvalidInput(m) => InvalidInput::new_err(m),
        Error::Calibration(m) => CalibrationError::new_err(m),
        Error::State(m) => TrackerStateError::new_err(m),
        Error::Numerical(m) => NumericalError::new_err(m),
    }
}

thread_local! {
    /// Set by `_core._panic_on_next_call()`: the next boundary crossed on this thread panics.
    static PANIC_ARMED: Cell<bool> = const { Cell::new(false) };
}

/// Run the body of a Python entry point: a panic inside becomes `InternalError` instead of
/// unwinding into the interpreter. `PyErr`s are created lazily, so this works with or without
/// the GIL held.
pub fn boundary<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    let run = || {
        if PANIC_ARMED.with(|a| a.replace(false)) {
            panic!("panic injected by _panic_on_next_call()");
        }
        f()
    };
    match catch_unwind(AssertUnwindSafe(run)) {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(InternalError::new_err(format!(
                "internal error in the ddso core (a bug, not a problem with your input; please report it \
                 with the message): {msg}"
            )))
        }
    }
}

/// Run a core call: its errors become the matching `DdsoError`, a panic `InternalError`.
pub fn guarded<T>(f: impl FnOnce() -> ddso_core::Result<T>) -> PyResult<T> {
    boundary(|| f().map_err(to_py))
}

/// Testing aid: make the next entry point called on this thread panic inside its boundary, to
/// check that every entry point has one. Not part of the API.
#[pyfunction]
fn _panic_on_next_call() {
    PANIC_ARMED.with(|a| a.set(true));
}

/// Testing aid: whether an armed panic is still waiting (an entry point without a boundary
/// would leave it armed). Disarms it.
#[pyfunction]
fn _disarm_panic() -> bool {
    PANIC_ARMED.with(|a| a.replace(false))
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
    m.add_function(wrap_pyfunction!(_panic_on_next_call, m)?)?;
    m.add_function(wrap_pyfunction!(_disarm_panic, m)?)?;
    Ok(())
}
