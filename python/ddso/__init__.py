"""ddso: Deep Direct Sparse Odometry.

Monocular direct sparse odometry (DSO) implemented in Rust, with initialization and tracking
seeded by relative-pose priors from a learned pose network (TrajNet).
"""

from ddso._core import Camera, Settings, Undistorter, __version__
from ddso.errors import (  # noqa: I001 - errors first: other modules import them
    CalibrationError,
    DatasetError,
    DdsoError,
    IntensityWarning,
    InternalError,
    InvalidInput,
    ModelError,
    NumericalError,
    TrackerStateError,
)
from ddso.tracker import Tracker, TrackResult
from ddso.trajectory import Trajectory

__all__ = [
    "Tracker",
    "TrackResult",
    "Trajectory",
    "Camera",
    "Undistorter",
    "Settings",
    "DdsoError",
    "InvalidInput",
    "CalibrationError",
    "DatasetError",
    "ModelError",
    "TrackerStateError",
    "NumericalError",
    "InternalError",
    "IntensityWarning",
    "__version__",
]
