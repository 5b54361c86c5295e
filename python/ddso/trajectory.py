"""Camera trajectories: timestamped camera-to-world poses."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ddso.errors import InvalidInput

TrajectoryFormat = Literal["tum", "kitti"]


@dataclass
class Trajectory:
    """A sequence of camera-to-world poses ``T_wc`` (4×4, float64) with timestamps.

    Frames without a pose (before initialization, or while lost) hold a pose of NaN; ``valid``
    tells which rows are real. ``frame_indices`` are the indices of the frames in their input
    sequence; ``segments`` numbers the tracking segments (a new one starts at each
    reinitialization, and poses of different segments are not in the same coordinate frame).
    """

    timestamps: np.ndarray
    poses: np.ndarray
    frame_indices: np.ndarray | None = None
    segments: np.ndarray | None = None
    name: str = ""
    #: Per-row tracking status (``"initializing"``, ``"tracking"``, ``"lost"``,
    #: ``"reinitialized"``) when the trajectory comes from a tracker.
    status: np.ndarray | None = None
    #: Per-row keyframe flag when the trajectory comes from a tracker.
    is_keyframe: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64)
        n = len(self.timestamps)
        if self.poses.shape != (n, 4, 4):
            raise InvalidInput(
                f"trajectory poses must have shape (N, 4, 4) with N = {n} timestamps, "
                f"got {self.poses.shape}"
            )
        if self.frame_indices is None:
            self.frame_indices = np.arange(n, dtype=np.int64)
        else:
            self.frame_indices = np.asarray(self.frame_indices, dtype=np.int64).reshape(-1)
            if len(self.frame_indices) != n:
                raise InvalidInput("trajectory frame_indices must have one entry per pose")
        if self.segments is None:
            self.segments = np.zeros(n, dtype=np.int64)
        else:
            self.segments = np.asarray(self.segments, dtype=np.int64).reshape(-1)
            if len(self.segments) != n:
                raise InvalidInput("trajectory segments must have one entry per pose")
        if self.status is not None:
            self.status = np.asarray(self.status, dtype=object).reshape(-1)
            if len(self.status) != n:
                raise InvalidInput("trajectory status must have one entry per pose")
        if self.is_keyframe is not None:
            self.is_keyframe = np.asarray(self.is_keyframe, dtype=bool).reshape(-1)
            if len(self.is_keyframe) != n:
                raise InvalidInput("trajectory is_keyframe must have one entry per pose")

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask of the rows that have a pose."""
        return np.isfinite(self.poses).all(axis=(1, 2))

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in world coordinates."""
        return self.poses[:, :3, 3].copy()

    @property
    def rotations(self) -> np.ndarray:
        """(N, 3, 3) camera-to-world rotations."""
        return self.poses[:, :3, :3].copy()

    def path_length(self) -> float:
        """Length of the path through the valid poses, in trajectory units."""
        p = self.positions[self.valid]
        if len(p) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def subset(self, mask: np.ndarray) -> "Trajectory":
        """The rows selected by a boolean mask or an index array."""
        return Trajectory(
            self.timestamps[mask],
            self.poses[mask],
            self.frame_indices[mask],
            self.segments[mask],
            name=self.name,
            status=None if self.status is None else self.status[mask],
            is_keyframe=None if self.is_keyframe is None else self.is_keyframe[mask],
        )

    def only_valid(self) -> "Trajectory":
        """The rows that have a pose."""
        return self.subset(self.valid)

    def transformed(self, transform: np.ndarray) -> "Trajectory":
        """Every pose left-multiplied by a 4×4 (rigid or similarity) world transform.

        For a similarity ``[sR t; 0 1]`` the camera rotations stay orthonormal: the scale acts on
        positions only.
        """
        t = np.asarray(transform, dtype=np.float64)
        a = t[:3, :3]
        s = np.cbrt(np.linalg.det(a))
        r = a / s
        out = self.poses.copy()
        out[:, :3, :3] = r @ self.poses[:, :3, :3]
        out[:, :3, 3] = (s * (r @ self.poses[:, :3, 3].T)).T + t[:3, 3]
        return Trajectory(
            self.timestamps.copy(),
            out,
            self.frame_indices.copy(),
            self.segments.copy(),
            self.name,
            status=None if self.status is None else self.status.copy(),
            is_keyframe=None if self.is_keyframe is None else self.is_keyframe.copy(),
        )

    def save(self, path: str | Path, format: TrajectoryFormat = "tum") -> None:
        """Write to a text file: ``"tum"`` (``t tx ty tz qx qy qz qw``, valid rows only) or
        ``"kitti"`` (12 numbers per row, every row; rows without a pose are NaN)."""
        from ddso import io

        io.save_trajectory(self, path, format=format)

    @classmethod
    def load(cls, path: str | Path, format: TrajectoryFormat | None = None, timestamps: str | Path | np.ndarray | None = None) -> "Trajectory":
        """Read a TUM or KITTI trajectory file (format guessed from the column count when not
        given). KITTI files carry no timestamps: pass ``timestamps`` (a times.txt path or an
        array), else frame indices are used."""
        from ddso import io

        return io.load_trajectory(path, format=format, timestamps=timestamps)
