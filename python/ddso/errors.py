"""The exception hierarchy of ddso.

Every error ddso raises on purpose is a :class:`DdsoError`. The classes are defined in the Rust
extension (so errors raised in the core and in Python are the same classes) and re-exported here::

    DdsoError
    ├── InvalidInput       bad arguments: shapes, dtypes, NaN, settings out of range
    ├── CalibrationError   invalid intrinsics, or intrinsics that do not fit the images
    ├── DatasetError       missing or malformed dataset files
    ├── ModelError         unreadable or wrong-shaped learned models
    ├── TrackerStateError  call not valid in the object's state
    ├── NumericalError     a numerical step failed
    └── InternalError      a bug (a panic in the core, caught); please report it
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

__all__ = [
    "DdsoError",
    "InvalidInput",
    "CalibrationError",
    "DatasetError",
    "ModelError",
    "TrackerStateError",
    "NumericalError",
    "InternalError",
]
