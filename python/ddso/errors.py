"""The exception hierarchy of ddso.

Errors a caller can cause and handle are instances of :class:`DdsoError`; a bug in ddso is an
:class:`InternalError`, which is deliberately *not* a ``DdsoError`` (so ``except DdsoError``
around bad input never hides one)::

    DdsoError              what a caller can cause and handle
    ├── InvalidInput       bad arguments: shapes, dtypes, NaN, settings out of range
    ├── CalibrationError   invalid intrinsics, or intrinsics that do not fit the images
    ├── DatasetError       missing or malformed dataset files
    ├── ModelError         unreadable or wrong-shaped learned models
    ├── TrackerStateError  call not valid in the object's state
    └── NumericalError     a numerical step failed
    RuntimeError
    └── InternalError      a bug (a panic in the core, caught); please report it

No Rust panic reaches Python as anything else. After an ``InternalError`` in
:meth:`ddso.Tracker.track`, the tracker refuses further frames until ``reset()`` (its trajectory
up to then can still be read). The classes are defined in the Rust extension (so errors raised in
the core and in Python are the same classes) and re-exported here, with :class:`IntensityWarning`.
"""

from ddso._core import (
    CalibrationError,
    DatasetError,
    DdsoError,
    InternalError,
    InvalidInput,
    ModelError,
    NumericalError,
    TrackerStateError,
)


class IntensityWarning(UserWarning):
    """The first frames are so dark in ddso's 0..255 intensity units that they are probably in
    another unit (floats in 0..1, 10/12-bit data in uint16); the message says how to fix it."""


__all__ = [
    "DdsoError",
    "InvalidInput",
    "CalibrationError",
    "DatasetError",
    "ModelError",
    "TrackerStateError",
    "NumericalError",
    "InternalError",
    "IntensityWarning",
]
