"""ddso: Deep Direct Sparse Odometry.

Monocular direct sparse odometry (DSO) implemented in Rust, with initialization and tracking
seeded by relative-pose priors from a learned pose network (TrajNet).
"""

from ddso._core import Camera, __version__
from ddso.errors import (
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
    "Camera",
    "DdsoError",
    "InvalidInput",
    "CalibrationError",
    "DatasetError",
    "ModelError",
    "TrackerStateError",
    "NumericalError",
    "InternalError",
    "__version__",
]
