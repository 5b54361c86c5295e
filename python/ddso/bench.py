"""``ddso bench``: the seed paper's comparisons on any sequences with ground truth.

For every sequence, three methods:

- **DSO**: plain DSO (no prior);
- **DDSO**: DSO seeded by the TrajNet prior;
- **TrajNet**: TrajNet's relative poses alone, chained into a trajectory.

Two tables, as in the paper: Table III (APE and RPE statistics — max, mean, min, rmse, std — and
ICD, for DSO and DDSO) and Table IV (KITTI t_err and r_err for TrajNet, DSO and DDSO), plus the
speed of each run (frames per second and milliseconds per stage, the ONNX prior included). All
estimates are Sim(3)-aligned to the ground truth first (monocular scale is arbitrary).
:func:`synthetic_benchmark` renders the standard synthetic set: hard starts (winding roads, fast
driving, exposure jumps) and hand-held rooms, from seeds reserved for benchmarking (301-399).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ddso.datasets.base import Dataset
from ddso.errors import InvalidInput
from ddso.trajectory import Trajectory

#: Seeds of the synthetic benchmark: never used in development, tests or training.
BENCHMARK_SEEDS = range(301, 400)


def synthetic_benchmark(count: int = 6, frames: int = 150, progress: bool = True) -> list[Dataset]:
    """The synthetic benchmark: ``count`` sequences alternating hard driving starts (a turn
    right away, 1.2-1.4 m per frame, an exposure jump during initialization and another later)
    and hand-held rooms with an exposure jump. Deterministic."""
    return [benchmark_sequence(k, frames, progress) for k in range(count)]


def benchmark_sequence(k: int, frames: int = 150, progress: bool = True) -> Dataset:
    """The ``k``-th sequence of :func:`synthetic_benchmark` (seed ``301 + k``) alone."""
    from ddso.datasets.synthetic import render_sequence

    seed = BENCHMARK_SEEDS[k]
    rng = np.random.default_rng(seed)
    if k % 3 == 2:
        seq = render_sequence(
            kind="room", n_frames=frames, seed=seed,
            exposure_jumps=((int(rng.integers(5, 15)), float(rng.uniform(1.5, 1.8))),),
            progress=progress,
        )
    else:
        seq = render_sequence(
            kind="driving", n_frames=frames, seed=seed, winding=True,
            turn_angle_deg=float(rng.uniform(70, 110)), speed=float(rng.uniform(12, 14)),
            jitter_deg=float(rng.uniform(0.6, 1.0)),
            exposure_jumps=((int(rng.integers(2, 8)), float(rng.uniform(1.4, 1.7))),
                            (int(rng.integers(40, 80)), float(rng.uniform(0.6, 0.75)))),
            progress=progress,
        )
    seq.name = f"synthetic-{'room' if k % 3 == 2 else 'driving'}-{seed}"
    return seq


def trajnet_trajectory(dataset: Dataset, prior: Any, n: int) -> tuple[Trajectory, float]:
    """TrajNet's relative poses chained into a camera-to-world trajectory (its own scale), and
    the milliseconds per call."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    previous = dataset[0].image
    t0 = time.perf_counter()
    for i in range(1, n):
        current = dataset[i].image
        t_cur_prev = prior(previous, current)
        # T_w,cur = T_w,prev · T_cur,prev⁻¹
        poses[i] = poses[i - 1] @ np.linalg.inv(t_cur_prev)
        previous = current
    ms = 1000 * (time.perf_counter() - t0) / max(n - 1, 1)
    return Trajectory(dataset.timestamps[:n], poses, name="TrajNet"), ms


def _row(method: str, metrics: dict[str, Any] | None, run: dict[str, Any] | None) -> dict[str, Any]:
    m = metrics or {}
    row: dict[str, Any] = {"method": method}
    for k in ("max", "mean", "min", "rmse", "std"):
        row[f"ape_{k}"] = m.get("ape", {}).get(k)
        row[f"rpe_{k}"] = m.get("rpe", {}).get(k)
    row["t_err"] = m.get("t_err")
    row["r_err"] = m.get("r_err")
    row["icd"] = m.get("icd")
    row["initialized_at_frame"] = m.get("initialized_at_frame")
    row["lost_events"] = m.get("lost_events")
    if run is not None:
        row["fps"] = run["fps"]
        row["ms_per_stage"] = run["ms_per_stage"]
    return row


def bench_sequence(dataset: Dataset, model: str | None = None, max_frames: int | None = None, progress: bool = True,
                   out: Path | None = None, mapping: str = "sequential") -> dict[str, Any]:
    """DSO, DDSO and TrajNet-only on one sequence with ground truth."""
    from ddso import evaluation
    from ddso.priors import TrajNetPrior
    from ddso.runner import run_sequence

    if dataset.groundtruth is None:
        raise InvalidInput(f"{getattr(dataset, 'name', 'sequence')} has no ground truth: ddso bench needs it")
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    gt = dataset.groundtruth.subset(np.arange(n))
    name = getattr(dataset, "name", "") or "sequence"
    rows = []
    for method, use_prior in (("DSO", False), ("DDSO", True)):
        prior = TrajNetPrior(model_path=model, camera=dataset.camera) if use_prior else None
        summary = run_sequence(
            dataset, None if out is None else out / name / method.lower(), prior=prior,
            prior_name="trajnet" if use_prior else "none", max_frames=n, progress=progress, plot=out is not None,
            photometric=False,  # as in the paper: no photometric calibration, no exposure times
            mapping=mapping,
        )
        rows.append(_row(method, summary.metrics, summary.run))
    prior = TrajNetPrior(model_path=model, camera=dataset.camera)
    traj, ms = trajnet_trajectory(dataset, prior, n)
    metrics = evaluation.evaluate(traj, gt, align="sim3")
    row = _row("TrajNet", metrics, None)
    row["ms_per_frame"] = ms
    rows.append(row)
    return {"sequence": name, "frames": n, "path_length": gt.path_length(), "rows": rows}


def _fmt(v: Any, spec: str = ".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return format(float(v), spec)


def table_iii(results: Sequence[dict[str, Any]]) -> str:
    """Paper Table III: APE and RPE statistics and ICD, DSO vs DDSO."""
    lines = [
        "| sequence | method | APE max | APE mean | APE min | APE rmse | APE std | RPE max | RPE mean | RPE min | RPE rmse | RPE std | ICD | init frame | lost |",
        "|" + "---|" * 15,
    ]
    for r in results:
        for row in r["rows"]:
            if row["method"] == "TrajNet":
                continue
            cells = [row[f"ape_{k}"] for k in ("max", "mean", "min", "rmse", "std")] + [row[f"rpe_{k}"] for k in ("max", "mean", "min", "rmse", "std")]
            lines.append(
                f"| {r['sequence']} | {row['method']} | " + " | ".join(_fmt(c) for c in cells)
                + f" | {_fmt(row['icd'])} | {_fmt(row['initialized_at_frame'])} | {_fmt(row['lost_events'])} |"
            )
    return "\n".join(lines)


def table_iv(results: Sequence[dict[str, Any]]) -> str:
    """Paper Table IV: t_err / r_err of TrajNet, DSO and DDSO."""
    lines = ["| sequence | path [m] | TrajNet t_err | TrajNet r_err | DSO t_err | DSO r_err | DDSO t_err | DDSO r_err |", "|" + "---|" * 8]
    for r in results:
        by = {row["method"]: row for row in r["rows"]}
        cells = []
        for m in ("TrajNet", "DSO", "DDSO"):
            cells += [_fmt(by[m]["t_err"], ".2f"), _fmt(by[m]["r_err"], ".3f")]
        lines.append(f"| {r['sequence']} | {r['path_length']:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def speed_table(results: Sequence[dict[str, Any]]) -> str:
    """Frames per second and milliseconds per stage of each tracking run."""
    stages = ["prior", "tracking", "tracing", "activation", "optimization", "marginalization", "initialization"]
    lines = ["| sequence | method | fps | " + " | ".join(f"{s} ms" for s in stages) + " |", "|" + "---|" * (3 + len(stages))]
    for r in results:
        for row in r["rows"]:
            if "fps" not in row:
                continue
            ms = row["ms_per_stage"]
            lines.append(f"| {r['sequence']} | {row['method']} | {row['fps']:.1f} | " + " | ".join(_fmt(ms.get(s, 0.0), ".1f") for s in stages) + " |")
    return "\n".join(lines)


def summary_lines(results: Sequence[dict[str, Any]]) -> list[str]:
    """Wins and losses of DDSO against DSO in APE RMSE, and the averages."""
    wins, total, dso_sum, ddso_sum = 0, 0, 0.0, 0.0
    for r in results:
        by = {row["method"]: row for row in r["rows"]}
        a, b = by["DSO"]["ape_rmse"], by["DDSO"]["ape_rmse"]
        if a is None or b is None:
            continue
        total += 1
        wins += b < a
        dso_sum += a
        ddso_sum += b
    if total == 0:
        return []
    return [f"DDSO has the lower APE RMSE on {wins} of {total} sequences; mean APE RMSE DSO {dso_sum / total:.3f}, DDSO {ddso_sum / total:.3f}"]


def run_bench(datasets: Iterable[Dataset], out: str | Path = "bench", model: str | None = None, max_frames: int | None = None,
              progress: bool = True, mapping: str = "sequential") -> list[dict[str, Any]]:
    """Benchmark every dataset, print the tables, save ``bench.md`` and ``bench.json`` in ``out``
    (``mapping``: sequential by default, so that the tables are reproducible)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = [bench_sequence(d, model=model, max_frames=max_frames, progress=progress, out=out, mapping=mapping) for d in datasets]
    text = "\n\n".join(
        [
            "## Table III: APE / RPE (m, Sim(3)-aligned) and ICD",
            table_iii(results),
            "## Table IV: KITTI t_err (%) and r_err (deg/100 m)",
            table_iv(results),
            "## Speed",
            speed_table(results),
            *summary_lines(results),
        ]
    )
    print(text)
    (out / "bench.md").write_text(text + "\n", encoding="utf-8")
    (out / "bench.json").write_text(json.dumps(results, indent=2, default=float) + "\n", encoding="utf-8")
    return results
