"""``ddso demo``: plain DSO against DDSO on the bundled sequence.

The bundled sequence (``ddso/data/demo``, KITTI layout) is a synthetic street rendered with a
hard start — the road turns right away while the car drives fast, the exposure jumps twice, the
camera shakes — the situation in which DSO's initialization is known to struggle and a learned
pose prior helps. :func:`render_demo_sequence` rebuilds it.

Outputs in the chosen folder: one ``ddso run`` output folder per method (``dso/``, ``ddso/``),
``comparison.md`` / ``comparison.json`` (the table printed), ``trajectories.png`` (both
estimates against the ground truth, top view), ``error_over_time.png`` (position error per
frame) and ``point_cloud.png`` (the DDSO map, top view).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

DEMO_DIR = Path(__file__).resolve().parent / "data" / "demo"

#: How the bundled sequence was rendered (seed 7777 is reserved for it).
DEMO_RECIPE: dict[str, Any] = dict(
    kind="driving",
    n_frames=100,
    seed=7777,
    width=512,
    height=160,
    winding=True,
    turn_angle_deg=100.0,
    speed=14.0,
    jitter_deg=1.0,
    exposure_jumps=((4, 1.6), (40, 0.65)),
)


def render_demo_sequence(path: str | Path = DEMO_DIR) -> Path:
    """Render the demo sequence into ``path`` (KITTI layout; depth maps are not kept)."""
    import shutil

    from ddso.datasets.synthetic import render_sequence

    path = Path(path)
    seq = render_sequence(**DEMO_RECIPE, progress=True)
    seq.write_kitti(path)
    # Depth is not needed; the photometric calibration and exposure times are left out on
    # purpose: the demo is about tracking without them, as on KITTI.
    shutil.rmtree(path / "depth", ignore_errors=True)
    for name in ("pcalib.txt", "vignette.png", "exposures.txt"):
        (path / name).unlink(missing_ok=True)
    return path


def demo_sequence() -> Any:
    """The bundled demo sequence as a :class:`~ddso.datasets.KittiOdometry`."""
    from ddso.datasets import KittiOdometry
    from ddso.errors import DatasetError

    if not (DEMO_DIR / "calib.txt").is_file():
        raise DatasetError(f"the bundled demo sequence is missing from {DEMO_DIR}; reinstall ddso")
    return KittiOdometry(DEMO_DIR)


def _position_errors(estimate: Any, groundtruth: Any) -> tuple[np.ndarray, np.ndarray]:
    from ddso import evaluation

    # ``align`` keeps the frames valid in both; ground-truth rows are frame indices here.
    aligned = evaluation.align(estimate, groundtruth, "sim3")
    frames = aligned.frame_indices
    err = np.linalg.norm(aligned.positions - groundtruth.positions[frames], axis=1)
    return frames, err


def comparison_table(rows: list[dict[str, Any]]) -> str:
    """The comparison as a Markdown table."""
    head = "| method | initialized at | ICD | lost | frames with pose | APE RMSE [m] | APE max [m] | RPE RMSE [m] | t_err [%] | r_err [deg/100m] | fps |"
    lines = [head, "|" + "---|" * 11]

    def f(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    for r in rows:
        lines.append(
            f"| {r['method']} | {f(r['initialized_at_frame'], 'd')} | {r['icd']} | {r['lost_events']} | "
            f"{r['frames_with_pose']}/{r['frames']} | {f(r['ape_rmse'], '.3f')} | {f(r['ape_max'], '.3f')} | "
            f"{f(r['rpe_rmse'], '.3f')} | {f(r['t_err'], '.2f')} | {f(r['r_err'], '.3f')} | {r['fps']:.1f} |"
        )
    return "\n".join(lines)


def run_demo(out: str | Path = "out", progress: bool = True, mapping: str = "concurrent", view: Any = None) -> list[dict[str, Any]]:
    """Run DSO and DDSO on the bundled sequence, print the comparison, write plots into ``out``
    (``mapping``: see :class:`ddso.Tracker`; ``view``: a viewer factory as for
    :func:`ddso.runner.run_sequence`, given the last method's run)."""
    from ddso import plot
    from ddso.priors import BUNDLED_MODEL, TrajNetPrior
    from ddso.runner import run_sequence

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seq = demo_sequence()
    methods: list[tuple[str, Any]] = [("DSO", None)]
    if BUNDLED_MODEL.is_file():
        methods.append(("DDSO", TrajNetPrior(camera=seq.camera)))
    else:
        print(f"note: no TrajNet model at {BUNDLED_MODEL}: running plain DSO only")
    rows, trajectories, errors = [], {}, {}
    last = None
    for k, (name, prior) in enumerate(methods):
        summary = run_sequence(
            seq, out / name.lower(), prior=prior, prior_name="trajnet" if prior is not None else "none", progress=progress,
            mapping=mapping, view=view if k == len(methods) - 1 else None,
        )
        m = summary.metrics or {}
        rows.append(
            {
                "method": name,
                "initialized_at_frame": summary.run["initialized_at_frame"],
                "icd": m.get("icd"),
                "lost_events": summary.run["lost_events"],
                "frames_with_pose": summary.run["frames_with_pose"],
                "frames": summary.run["frames"],
                "ape_rmse": m.get("ape", {}).get("rmse"),
                "ape_max": m.get("ape", {}).get("max"),
                "rpe_rmse": m.get("rpe", {}).get("rmse"),
                "t_err": m.get("t_err"),
                "r_err": m.get("r_err"),
                "fps": summary.run["fps"],
            }
        )
        if summary.trajectory.valid.sum() >= 3:
            from ddso import evaluation

            trajectories[name] = evaluation.align(summary.trajectory, seq.groundtruth, "sim3")
            errors[name] = _position_errors(summary.trajectory, seq.groundtruth)
        last = (name, summary)
    table = comparison_table(rows)
    print()
    print(f"Demo sequence: {len(seq)} frames, {seq.groundtruth.path_length():.0f} m, a turn and exposure jumps right at the start")
    print(table)
    (out / "comparison.md").write_text(table + "\n", encoding="utf-8")
    (out / "comparison.json").write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    plot.plot_trajectories(trajectories, seq.groundtruth, out / "trajectories.png", title="demo: Sim(3)-aligned estimates vs ground truth")
    plot.plot_error_over_time(errors, out / "error_over_time.png", title="demo: position error after Sim(3) alignment")
    if last is not None:
        name, summary = last
        cloud = summary.tracker.point_cloud()
        plot.plot_point_cloud(cloud.points, cloud.intensities, out / "point_cloud.png", trajectory=summary.trajectory, title=f"demo: {name} map (top view)")
    print(f"\nplots and outputs in {out}/")
    return rows
