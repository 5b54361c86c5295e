"""Figures (matplotlib, drawn off-screen with the Agg canvas; pyplot is never touched, so
plotting works without a display and leaves the user's matplotlib backend alone)."""

from __future__ import annotations

from pathlib import Path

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
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if len(plane) != 2 or any(c not in _AXES for c in plane):
        raise InvalidInput(f"plane must be two of x, y, z (e.g. 'xz'), got {plane!r}")
    a, b = _AXES[plane[0]], _AXES[plane[1]]
    fig = Figure(figsize=(7, 6), dpi=dpi)
    FigureCanvasAgg(fig)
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
    fig.tight_layout()
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format=fmt)

