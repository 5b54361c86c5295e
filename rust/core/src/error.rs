//! The one error type of the core. The binding crate maps each variant to a Python exception
//! (`ddso.DdsoError` and its subclasses), so messages are written for the end user: they name the
//! problem and, where there is one, the fix.

use thiserror::Error;

/// Everything that can go wrong in the core, by kind.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Error {
    /// An argument is malformed: wrong shape, non-finite values, out-of-range settings.
    #[error("{0}")]
    InvalidInput(String),
    /// Camera intrinsics are invalid or do not fit the images.
    #[error("{0}")]
    Calibration(String),
    /// The operation is not valid in the object's current state (e.g. tracking before a reference
    /// is set, or a tracker that must be reset).
    #[error("{0}")]
    State(String),
    /// A numerical step failed (e.g. a factorization of a system that is not positive definite).
    #[error("{0}")]
    Numerical(String),
}

/// Result alias used throughout the core.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub(crate) fn input(msg: impl Into<String>) -> Self {
        Error::InvalidInput(msg.into())
    }
    pub(crate) fn calibration(msg: impl Into<String>) -> Self {
        Error::Calibration(msg.into())
    }
    pub(crate) fn state(msg: impl Into<String>) -> Self {
        Error::State(msg.into())
    }
    pub(crate) fn numerical(msg: impl Into<String>) -> Self {
        Error::Numerical(msg.into())
    }
}
