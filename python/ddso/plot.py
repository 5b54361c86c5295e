"""Figures (matplotlib, drawn off-screen with the Agg canvas; pyplot is never touched, so
plotting works without a display and leaves the user's matplotlib backend alone)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ddso.errors import InvalidInput
from ddso.io import atomic_write
from ddso.trajectory import Trajectory

_AXES = {"x": 0, "y": 1, "z": 2}


def plot_trajectories(
    estimates: dict[str, Trajectory],
    groundtruth: Trajectory | None,
    path: str | Path,
    title: str | None = None,
    plane: str = "xz",
    dpi: int = 120,
) -> None:
    """Top view of trajectories, written as an image (the format follows the extension of
    ``path``: png, pdf, svg, ...).

    ``plane`` picks the two world axes drawn, ``"xz"`` by default: the ground plane for camera
    frames with y pointing down (KITTI, and ddso's own trajectories). Ground truth is drawn in
    black dashes, each estimate in its own colour with its dict key as legend label; rows without
    a pose leave gaps. Axes have equal scale.
    """
    if len(plane) != 2 or any(c not in _AXES for c in plane):
        raise InvalidInput(f"plane must be two of x, y, z (e.g. 'xz'), got {plane!r}")
    a, b = _AXES[plane[0]], _AXES[plane[1]]
    fig = _figure((7, 6), dpi)
    ax = fig.add_subplot(1, 1, 1)
    if groundtruth is not None and groundtruth.valid.any():
        p = groundtruth.positions
        ax.plot(p[:, a], p[:, b], "k--", linewidth=1.2, label=groundtruth.name or "ground truth")
        first = p[groundtruth.valid][0]
        ax.plot(first[a], first[b], "ko", markersize=5)
    for label, traj in estimates.items():
        if not traj.valid.any():
            continue
        # NaN rows (frames without a pose) break the line, which shows tracking gaps.
        p = traj.positions
        ax.plot(p[:, a], p[:, b], linewidth=1.5, label=label)
    ax.set_xlabel(f"{plane[0]} [m]")
    ax.set_ylabel(f"{plane[1]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best")
    _save(fig, path)


def _figure(size: tuple[float, float] = (7, 6), dpi: int = 120) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: str | Path) -> None:
    fig.tight_layout()
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format=fmt)


def plot_error_over_time(errors: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, title: str | None = None,
                         ylabel: str = "position error [m]") -> None:
    """Per-frame errors ``{label: (frame indices, errors)}`` against the frame index (one line
    each; frames without a pose are simply absent)."""
    fig = _figure((8, 4))
    ax = fig.add_subplot(1, 1, 1)
    for label, (frames, err) in errors.items():
        ax.plot(np.asarray(frames), np.asarray(err), linewidth=1.3, label=label)
    ax.set_xlabel("frame")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    if errors:
        ax.legend(loc="best")
    _save(fig, path)


def plot_point_cloud(points: np.ndarray, intensities: np.ndarray | None, path: str | Path,
                     trajectory: Trajectory | None = None, title: str | None = None, plane: str = "xz",
                     max_points: int = 60_000) -> None:
    """Top view of a point cloud (grey levels from the points' intensities), with the camera
    path on top when given."""
    if len(plane) != 2 or any(c not in _AXES for c in plane):
        raise InvalidInput(f"plane must be two of x, y, z (e.g. 'xz'), got {plane!r}")
    a, b = _AXES[plane[0]], _AXES[plane[1]]
    pts = np.asarray(points, dtype=np.float64)
    keep = np.isfinite(pts).all(axis=1)
    pts = pts[keep]
    gray = None if intensities is None else np.asarray(intensities, dtype=np.float64)[keep]
    if len(pts) > max_points:
        idx = np.linspace(0, len(pts) - 1, max_points).astype(int)
        pts = pts[idx]
        gray = None if gray is None else gray[idx]
    fig = _figure((7, 6))
    ax = fig.add_subplot(1, 1, 1)
    if len(pts):
        # Clip the view to where most points are: a few far points would shrink the rest.
        lo = np.percentile(pts[:, [a, b]], 1, axis=0)
        hi = np.percentile(pts[:, [a, b]], 99, axis=0)
        ax.scatter(pts[:, a], pts[:, b], s=0.3, c=gray if gray is not None else "0.3", cmap="gray", vmin=0, vmax=255,
                   linewidths=0, rasterized=True)
        pad = 0.05 * (hi - lo + 1e-9)
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    if trajectory is not None and trajectory.valid.any():
        p = trajectory.positions
        ax.plot(p[:, a], p[:, b], "r-", linewidth=1.2, label="camera")
        ax.legend(loc="best")
    ax.set_xlabel(f"{plane[0]}")
    ax.set_ylabel(f"{plane[1]}")
    ax.set_aspect("equal", adjustable="box")
    if title:
        ax.set_title(title)
    _save(fig, path)

