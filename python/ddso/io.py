"""Reading and writing files: trajectories (TUM and KITTI text formats), point clouds (PLY).

Trajectory formats
------------------
``tum``
    One line per pose, ``timestamp tx ty tz qx qy qz qw``: the camera-to-world translation and
    rotation (as a unit quaternion, scalar last). Only frames that have a pose are written.
``kitti``
    One line per frame, the first three rows of the 4×4 camera-to-world matrix in row-major order
    (12 numbers). There are no timestamps: every frame of the input gets a row, and a frame without
    a pose is written as twelve ``nan``. Row *i* is frame *i*.

Both readers skip blank lines and lines starting with ``#``, and accept commas as separators.

Numbers are written with the shortest representation that reads back to the same float64
(Python's ``repr``), so saving and loading is exact.

All writers are atomic: the data goes to a temporary file in the destination folder, which is
flushed, fsync'ed and then renamed over the destination, so a crash never leaves a half-written
file behind (readers see either the old file or the new one).

Quaternion convention
---------------------
Quaternions are ``(x, y, z, w)`` (scalar last, as in TUM files), Hamilton convention (the rotation
matrix of ``(sin(θ/2)·axis, cos(θ/2))`` rotates vectors by θ about ``axis``, counter-clockwise).
``q`` and ``-q`` are the same rotation; :func:`quaternion_from_rotation` returns the one with
``w ≥ 0``.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Iterator, Literal

import numpy as np

from ddso.errors import DatasetError, InvalidInput
from ddso.trajectory import Trajectory

TrajectoryFormat = Literal["tum", "kitti"]

__all__ = [
    "PointCloud",
    "atomic_write",
    "load_ply",
    "load_timestamps",
    "load_trajectory",
    "quaternion_from_rotation",
    "read_number_table",
    "rotation_from_quaternion",
    "save_ply",
    "save_trajectory",
    "trajectory_format",
]


# --------------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: Literal["w", "wb"] = "w") -> Iterator[IO]:
    """Open ``path`` for writing so that it is replaced atomically when the block ends.

    The data goes to a temporary file in the same folder (so that the final ``os.replace`` is a
    rename within one file system), which is flushed and fsync'ed before the rename. If the block
    raises, the temporary file is removed and ``path`` is left untouched. The folder must exist.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InvalidInput(f"cannot write {path}: folder {folder} does not exist")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        # mkstemp creates the file readable by the owner only; give it the usual permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_name, 0o666 & ~umask)
        kwargs = {"encoding": "utf-8", "newline": "\n"} if mode == "w" else {}
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    # Make the rename itself durable (POSIX only; Windows cannot open folders).
    with contextlib.suppress(OSError, AttributeError):
        dir_fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


# --------------------------------------------------------------------------------------------
# Quaternions
# --------------------------------------------------------------------------------------------


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (…, 3, 3) of quaternions (…, 4) given as ``(x, y, z, w)``.

    The quaternions are normalized first, so any non-zero multiple of a unit quaternion works.
    Raises :class:`~ddso.errors.InvalidInput` for a zero or non-finite quaternion.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise InvalidInput(f"quaternions must have shape (..., 4), got {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(norm < 1e-12):
        raise InvalidInput("quaternions must be finite and non-zero")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def _nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation matrices closest (Frobenius) to (…, 3, 3) matrices, via SVD."""
    u, _, vt = np.linalg.svd(m)
    d = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    u[..., :, 2] *= d[..., None]
    return u @ vt


def quaternion_from_rotation(r: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(x, y, z, w)`` with ``w ≥ 0`` of rotation matrices (…, 3, 3).

    Matrices that are only approximately orthonormal (e.g. after reading rounded numbers from a
    file) are first replaced by the nearest rotation. Each quaternion is computed from the largest
    of its four components' squares, which keeps it accurate for every rotation angle, including
    rotations by π where ``w`` vanishes.
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise InvalidInput(f"rotation matrices must have shape (..., 3, 3), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise InvalidInput("rotation matrices must be finite")
    r = _nearest_rotation(r)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # 4·(component)² for w, x, y, z; pick the largest to divide by.
    sq = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = np.argmax(sq, axis=-1)
    # s = 2·|largest component|; the other three follow from the off-diagonal sums/differences.
    s = np.sqrt(np.maximum(np.take_along_axis(sq, best[..., None], -1)[..., 0], 1e-300))
    # Differences and sums of the off-diagonal pairs give the products 4·w·x, 4·x·y, ...
    wx = r[..., 2, 1] - r[..., 1, 2]
    wy = r[..., 0, 2] - r[..., 2, 0]
    wz = r[..., 1, 0] - r[..., 0, 1]
    xy = r[..., 0, 1] + r[..., 1, 0]
    xz = r[..., 0, 2] + r[..., 2, 0]
    yz = r[..., 1, 2] + r[..., 2, 1]
    candidates = np.stack(
        [
            np.stack([wx, wy, wz, s * s], -1),  # w largest
            np.stack([s * s, xy, xz, wx], -1),  # x largest
            np.stack([xy, s * s, yz, wy], -1),  # y largest
            np.stack([xz, yz, s * s, wz], -1),  # z largest
        ],
        -2,
    )
    q = np.take_along_axis(candidates, best[..., None, None], -2)[..., 0, :] / (2 * s[..., None])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[..., 3:4] < 0, -1.0, 1.0)
    return q


# --------------------------------------------------------------------------------------------
# Text tables
# --------------------------------------------------------------------------------------------

_SEPARATORS = re.compile(r"[,\s]+")


def read_number_table(path: str | Path, what: str = "file") -> list[tuple[int, list[str]]]:
    """The non-blank, non-comment lines of a text file, split into fields (whitespace or commas),
    with their 1-based line numbers. Raises :class:`DatasetError` when the file is missing."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise DatasetError(f"{what} not found: {path}") from None
    except IsADirectoryError:
        raise DatasetError(f"{what} {path} is a folder, expected a text file") from None
    except OSError as e:
        raise DatasetError(f"cannot read {what} {path}: {e}") from e
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f for f in _SEPARATORS.split(line) if f]
        if fields:  # a line of separators only is blank too
            rows.append((number, fields))
    return rows


def _to_floats(path: Path, number: int, fields: list[str]) -> list[float]:
    try:
        return [float(f) for f in fields]
    except ValueError:
        raise DatasetError(f"{path}, line {number}: expected numbers, got {' '.join(fields)!r}") from None


def load_timestamps(path: str | Path, what: str = "timestamps file") -> np.ndarray:
    """The numbers of a one-column text file (e.g. KITTI's ``times.txt``, scientific notation
    allowed), as float64. Raises :class:`DatasetError` naming the file and line on bad input."""
    path = Path(path)
    values = []
    for number, fields in read_number_table(path, what):
        if len(fields) != 1:
            raise DatasetError(f"{path}, line {number}: expected one timestamp per line, got {len(fields)} fields")
        values.extend(_to_floats(path, number, fields))
    return np.asarray(values, dtype=np.float64)


def _load_timestamps(timestamps: str | Path | np.ndarray) -> np.ndarray:
    if isinstance(timestamps, (str, Path)):
        return load_timestamps(timestamps)
    return np.asarray(timestamps, dtype=np.float64).reshape(-1)


# --------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------


def _format_row(values: list[float]) -> str:
    # repr gives the shortest string that parses back to the same double: exact and compact.
    return " ".join(repr(float(v)) for v in values)


def save_trajectory(traj: Trajectory, path: str | Path, format: TrajectoryFormat = "tum") -> None:
    """Write ``traj`` to ``path`` in TUM or KITTI format (see the module docstring), atomically.

    ``"tum"`` writes only the rows that have a pose; ``"kitti"`` writes every row, NaN for rows
    without a pose (so row *i* stays frame *i* of the trajectory).
    """
    if not isinstance(traj, Trajectory):
        raise InvalidInput(f"save_trajectory expects a Trajectory, got {type(traj).__name__}")
    if format not in ("tum", "kitti"):
        raise InvalidInput(f"unknown trajectory format {format!r}: expected 'tum' or 'kitti'")
    lines = []
    if format == "tum":
        valid = traj.valid
        poses = traj.poses[valid]
        stamps = traj.timestamps[valid]
        quats = quaternion_from_rotation(poses[:, :3, :3]) if len(poses) else np.zeros((0, 4))
        for t, pose, q in zip(stamps.tolist(), poses, quats):
            lines.append(_format_row([t, *pose[:3, 3].tolist(), *q.tolist()]))
    else:
        for pose in traj.poses:
            lines.append(_format_row(pose[:3, :4].reshape(-1).tolist()))
    with atomic_write(path, "w") as f:
        f.write("".join(line + "\n" for line in lines))


def _format_from_rows(rows: list[tuple[int, list[str]]], path: Path) -> TrajectoryFormat | None:
    if not rows:
        return None
    count = len(rows[0][1])
    if count == 8:
        return "tum"
    if count == 12:
        return "kitti"
    raise DatasetError(
        f"{path}: cannot tell the trajectory format from {count} columns "
        f"(TUM has 8: t tx ty tz qx qy qz qw; KITTI has 12: a 3×4 matrix)"
    )


def trajectory_format(path: str | Path) -> TrajectoryFormat | None:
    """``"tum"`` (8 columns) or ``"kitti"`` (12 columns) by the first data line of a trajectory
    file; ``None`` for a file with no data lines. Raises :class:`DatasetError` otherwise."""
    path = Path(path)
    return _format_from_rows(read_number_table(path, "trajectory file"), path)


def load_trajectory(
    path: str | Path,
    format: TrajectoryFormat | None = None,
    timestamps: str | Path | np.ndarray | None = None,
) -> Trajectory:
    """Read a TUM or KITTI trajectory file.

    ``format=None`` guesses from the number of columns: 8 → TUM, 12 → KITTI (an empty file gives
    an empty trajectory). KITTI files have no timestamps: pass ``timestamps`` (a ``times.txt``
    path or an array with one entry per row), else the frame indices 0, 1, 2, … are used as
    timestamps. For TUM files ``timestamps`` must be ``None`` (they carry their own). Rows of NaN
    (KITTI) are frames without a pose. The trajectory's ``frame_indices`` are the row numbers.
    KITTI rotations are replaced by the nearest rotation matrices (the numbers in files are
    rounded); TUM quaternions are normalized.

    Raises :class:`~ddso.errors.DatasetError` for a missing or malformed file.
    """
    path = Path(path)
    rows = read_number_table(path, "trajectory file")
    if format not in (None, "tum", "kitti"):
        raise InvalidInput(f"unknown trajectory format {format!r}: expected 'tum', 'kitti' or None")
    if format is None:
        format = _format_from_rows(rows, path) or "tum"
    columns = 8 if format == "tum" else 12
    data = np.empty((len(rows), columns))
    for i, (number, fields) in enumerate(rows):
        if len(fields) != columns:
            raise DatasetError(
                f"{path}, line {number}: expected {columns} numbers for a {format.upper()} "
                f"trajectory, got {len(fields)}"
            )
        data[i] = _to_floats(path, number, fields)
    n = len(data)
    poses = np.full((n, 4, 4), np.nan)
    if format == "tum":
        if timestamps is not None:
            raise InvalidInput("timestamps can only be given for KITTI-format files; TUM files carry their own")
        stamps = data[:, 0]
        finite = np.isfinite(data[:, 1:]).all(axis=1)
        q = data[finite, 4:8]
        if np.any(np.linalg.norm(q, axis=1) < 1e-12):
            raise DatasetError(f"{path}: a quaternion is zero")
        poses[finite, :3, :3] = rotation_from_quaternion(q) if len(q) else np.zeros((0, 3, 3))
        poses[finite, :3, 3] = data[finite, 1:4]
        poses[finite, 3] = [0.0, 0.0, 0.0, 1.0]
    else:
        finite = np.isfinite(data).all(axis=1)
        poses[finite, :3, :4] = data[finite].reshape(-1, 3, 4)
        if finite.any():
            # Files round to a few digits, which leaves the rotations slightly non-orthonormal;
            # the angle from acos((trace − 1)/2) (KITTI's rotation error) is very sensitive to
            # that (1e-7 off gives ~5e-4 rad), so use the nearest rotation matrix.
            poses[finite, :3, :3] = _nearest_rotation(poses[finite, :3, :3])
        poses[finite, 3] = [0.0, 0.0, 0.0, 1.0]
        if timestamps is None:
            stamps = np.arange(n, dtype=np.float64)
        else:
            stamps = _load_timestamps(timestamps)
            if len(stamps) != n:
                raise DatasetError(f"{path} has {n} poses but {len(stamps)} timestamps were given")
    if not np.all(np.isfinite(stamps)):
        raise DatasetError(f"{path}: timestamps must be finite")
    return Trajectory(stamps, poses, name=path.stem)


# --------------------------------------------------------------------------------------------
# PLY point clouds
# --------------------------------------------------------------------------------------------


@dataclass
class PointCloud:
    """Points read from a PLY file: ``points`` (N, 3) float, and ``intensities`` (N,) uint8 or
    ``colors`` (N, 3) uint8 when the file has them."""

    points: np.ndarray
    intensities: np.ndarray | None = None
    colors: np.ndarray | None = None


def _as_uchar(values: np.ndarray) -> np.ndarray:
    # Values are 0..255 image units (uint8 or float); clip before rounding so that e.g. 255.4 → 255.
    if values.dtype == np.uint8:
        return values
    v = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise InvalidInput("point intensities/colours must be finite")
    return np.clip(np.rint(v), 0, 255).astype(np.uint8)


def save_ply(
    path: str | Path,
    points: np.ndarray,
    intensities: np.ndarray | None = None,
    colors: np.ndarray | None = None,
) -> None:
    """Write a binary little-endian PLY point cloud: float32 ``x y z`` per vertex, plus a uchar
    ``intensity`` (from ``intensities`` (N,)) or uchar ``red green blue`` (from ``colors`` (N, 3)),
    values in 0..255 (rounded and clipped). The file is replaced atomically."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidInput(f"points must have shape (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InvalidInput(f"{int((~np.isfinite(pts).all(axis=1)).sum())} points are not finite")
    if intensities is not None and colors is not None:
        raise InvalidInput("give intensities or colors, not both")
    n = len(pts)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header_props = ["property float x", "property float y", "property float z"]
    extra: dict[str, np.ndarray] = {}
    if intensities is not None:
        inten = np.asarray(intensities).reshape(-1)
        if len(inten) != n:
            raise InvalidInput(f"intensities must have one value per point ({n}), got {len(inten)}")
        fields.append(("intensity", "u1"))
        header_props.append("property uchar intensity")
        extra["intensity"] = _as_uchar(inten)
    if colors is not None:
        col = np.asarray(colors)
        if col.shape != (n, 3):
            raise InvalidInput(f"colors must have shape ({n}, 3), got {col.shape}")
        col = _as_uchar(col)
        for i, name in enumerate(("red", "green", "blue")):
            fields.append((name, "u1"))
            header_props.append(f"property uchar {name}")
            extra[name] = col[:, i]
    vertices = np.empty(n, dtype=np.dtype(fields))
    vertices["x"], vertices["y"], vertices["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    for name, values in extra.items():
        vertices[name] = values
    header = "\n".join(
        ["ply", "format binary_little_endian 1.0", "comment written by ddso", f"element vertex {n}", *header_props, "end_header"]
    )
    with atomic_write(path, "wb") as f:
        f.write(header.encode("ascii") + b"\n")
        f.write(vertices.tobytes())


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def load_ply(path: str | Path) -> PointCloud:
    """Read the vertices of a PLY file (binary little/big endian or ASCII; scalar vertex
    properties only, and ``vertex`` must be the first element), e.g. one written by
    :func:`save_ply`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DatasetError(f"cannot read PLY file {path}: {e}") from e
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise DatasetError(f"{path} is not a PLY file")
    body_start = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, count, props, element = None, 0, [], None
    for line in header:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info", "ply"):
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            if element == "vertex":
                break  # only the vertex element is read; it must come first
            element = parts[1]
            count = int(parts[2])
        elif parts[0] == "property" and element == "vertex":
            if parts[1] == "list" or parts[1] not in _PLY_TYPES:
                raise DatasetError(f"{path}: unsupported vertex property {' '.join(parts[1:])!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if element != "vertex" or not props:
        raise DatasetError(f"{path}: no vertex element")
    if fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(name, order + t) for name, t in props])
        if len(data) - body_start < count * dtype.itemsize:
            raise DatasetError(f"{path}: file is truncated ({count} vertices announced)")
        vertices = np.frombuffer(data, dtype=dtype, count=count, offset=body_start)
    elif fmt == "ascii":
        table = np.loadtxt(data[body_start:].decode("ascii").splitlines()[:count], ndmin=2)
        vertices = np.empty(count, dtype=np.dtype([(name, t) for name, t in props]))
        for i, (name, _) in enumerate(props):
            vertices[name] = table[:, i]
    else:
        raise DatasetError(f"{path}: unknown PLY format {fmt!r}")
    names = vertices.dtype.names
    if not {"x", "y", "z"} <= set(names):
        raise DatasetError(f"{path}: vertices have no x, y, z")
    points = np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=1).astype(np.float64)
    intensities = np.asarray(vertices["intensity"]).copy() if "intensity" in names else None
    colors = None
    if {"red", "green", "blue"} <= set(names):
        colors = np.stack([vertices["red"], vertices["green"], vertices["blue"]], axis=1).copy()
    return PointCloud(points, intensities, colors)
