"""Whole-tracker speed beside DSO C++: frames per second, milliseconds per keyframe and per other
frame (mean and 90th percentile), milliseconds per stage, threads and APE, on both shared real
sequences and one synthetic drive, plain (DSO) and with the shipped TrajNet (DDSO), in each
mapping mode.

    python benchmarks/bench_speed.py [--sequences kitti00 7scenes synthetic] [--modes plain trajnet]
                                     [--mapping sequential concurrent] [--viewer none rrd]
                                     [--set KEY=VALUE ...] [--repeat N] [--out DIR]

Images are decoded before the clock starts (as in DSO C++'s numbers, DESIGN.md section 8); the
clock covers every ``Tracker.track`` call, the prior included, and in concurrent mapping the
final ``Tracker.flush()``. Per-frame times are the wall time of each ``track`` call, split by
whether the frame became a keyframe (other frames also after initialization alone: the
initializer's frames cost more); in concurrent mapping a keyframe's window work runs on the
mapping thread, so the per-stage table (cumulative core timings / frames) is what shows its cost.
``--viewer rrd`` adds runs that log every frame to a Rerun recording (``ddso run --save-rrd``:
:class:`ddso.viz.RerunView`), the clock covering each frame's ``log`` and the final ``close``, to
measure what watching costs. With ``--repeat N`` each run is repeated and the fastest kept (shared machines are noisy; the APE
of the kept run is printed). The table is printed and written to ``DIR/bench_speed.md`` (and
``.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"

#: DSO C++ (commit 7b0c99f, preset 0, mode 1, no pacing) on a 2-core machine like ours, from
#: DESIGN.md section 8: (fps ST, fps MT, ms per keyframe ST, MT, ms per other frame ST, MT,
#: APE RMSE ST).
DSO_CPP = {
    "kitti00-0000-0159": (10.6, 13.5, 121, 93, 11.8, 11.5, 0.580),
    "7scenes-redkitchen-0000-0499": (27.5, 33.0, 137, 114, 7.5, 7.9, 0.273),
}

STAGES = ("pyramid", "initialization", "tracking", "tracing", "activation", "optimization", "marginalization",
          "keyframe_other", "prior")


def load_sequences(names: list[str]):
    from ddso.datasets import open_sequence

    for name in names:
        if name == "kitti00":
            path = SHARED / "kitti00-0000-0159"
        elif name == "7scenes":
            path = SHARED / "7scenes-redkitchen-0000-0499"
        elif name == "synthetic":
            from ddso.datasets.synthetic import render_sequence

            # A drive at 640×192 (seed 390: reserved for benchmarks, used nowhere else).
            seq = render_sequence(kind="driving", n_frames=200, seed=390, ramp_frames=20, progress=False)
            seq.name = "synthetic-driving-390"
            yield seq
            continue
        else:
            raise SystemExit(f"unknown sequence {name!r}")
        if not path.is_dir():
            print(f"(skipping {name}: {path} not found)")
            continue
        yield open_sequence(path)


def run_once(seq, frames, mode: str, mapping: str, threads: int, viewer: str = "none", overrides: dict | None = None) -> dict:
    import tempfile

    import ddso
    from ddso.evaluation import evaluate
    from ddso.priors import TrajNetPrior

    prior = TrajNetPrior() if mode == "trajnet" else None
    tracker = ddso.Tracker(seq.camera, prior=prior, settings={"threads": threads, **(overrides or {})}, mapping=mapping)
    view = None
    if viewer == "rrd":
        from ddso.viz import RerunView

        scratch = tempfile.TemporaryDirectory()
        view = RerunView(tracker, save=Path(scratch.name) / "bench.rrd")
    per_frame = []
    t_start = time.perf_counter()
    for image, stamp in frames:
        t0 = time.perf_counter()
        r = tracker.track(image, stamp)
        if view is not None:
            view.log(r, image)
        per_frame.append((time.perf_counter() - t0, r.is_keyframe))
    tracker.flush()
    if view is not None:
        view.close()
        scratch.cleanup()
    wall = time.perf_counter() - t_start
    stats = tracker.stats()
    traj = tracker.trajectory()
    n = len(frames)
    gt = seq.groundtruth.subset(np.arange(n)) if seq.groundtruth is not None else None
    ape = evaluate(traj, gt, align="sim3")["ape"]["rmse"] if gt is not None else None
    # Keyframe flags as finally decided (in concurrent mapping a frame becomes a keyframe when
    # the mapping thread takes it).
    is_kf = np.asarray(traj.is_keyframe, dtype=bool)
    times = np.array([t for t, _ in per_frame]) * 1000
    kf_ms, other_ms = times[is_kf], times[~is_kf]
    # Non-keyframes tracked against the map (after the initializer's frames, which align against
    # the first frame at several levels and cost more).
    init_at = stats["initialized_at_frame"]
    tracked_ms = times[(~is_kf) & (np.arange(n) > init_at)] if init_at is not None else times[:0]
    return {
        "fps": n / wall,
        "wall_s": wall,
        "keyframes": int(is_kf.sum()),
        "kf_mean": float(kf_ms.mean()) if len(kf_ms) else float("nan"),
        "kf_p90": float(np.percentile(kf_ms, 90)) if len(kf_ms) else float("nan"),
        "other_mean": float(other_ms.mean()) if len(other_ms) else float("nan"),
        "other_p90": float(np.percentile(other_ms, 90)) if len(other_ms) else float("nan"),
        "tracked_mean": float(tracked_ms.mean()) if len(tracked_ms) else float("nan"),
        "tracked_p90": float(np.percentile(tracked_ms, 90)) if len(tracked_ms) else float("nan"),
        "stages": {k: 1000 * v / n for k, v in stats["seconds"].items()},
        "mapping_ms_per_keyframe": 1000 * stats.get("mapping_seconds", 0.0) / max(int(is_kf.sum()), 1),
        # Time the tracking side stood waiting for the mapping thread (concurrent mapping).
        "wait_ms_per_frame": 1000 * stats.get("mapping_wait_seconds", 0.0) / n,
        "initialized_at_frame": stats["initialized_at_frame"],
        "lost_events": stats["lost_events"],
        "ape_rmse": ape,
        "threads": tracker.settings.threads or os.cpu_count(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=["kitti00", "7scenes", "synthetic"],
                        help="kitti00, 7scenes (../shared/data) and/or synthetic (default: all three)")
    parser.add_argument("--modes", nargs="+", default=["plain", "trajnet"], choices=["plain", "trajnet"],
                        help="plain DSO and/or DDSO with the shipped TrajNet (default: both)")
    parser.add_argument("--mapping", nargs="+", default=["sequential", "concurrent"], choices=["sequential", "concurrent"],
                        help="window optimization on the tracking thread and/or on a mapping thread (default: both)")
    parser.add_argument("--viewer", nargs="+", default=["none"], choices=["none", "rrd"],
                        help="none: no viewer; rrd: also log every frame to a Rerun recording (ddso run --save-rrd)")
    parser.add_argument("--threads", type=int, default=0, help="core worker threads (0 = one per core)")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="a tracker setting for every run (repeatable), e.g. --set mapping_wait_score=2")
    parser.add_argument("--repeat", type=int, default=1, help="runs per configuration; the fastest is kept")
    parser.add_argument("--out", default="bench", help="folder for bench_speed.md / .json (default: bench)")
    args = parser.parse_args()

    from ddso.cli import parse_settings

    overrides = parse_settings(args.set)
    rows = []
    for seq in load_sequences(args.sequences):
        frames = [(f.image, f.timestamp) for f in seq]
        for mode in args.modes:
            for mapping in args.mapping:
                for viewer in args.viewer:
                    runs = [run_once(seq, frames, mode, mapping, args.threads, viewer, overrides) for _ in range(max(args.repeat, 1))]
                    best = max(runs, key=lambda r: r["fps"])
                    label = mapping if viewer == "none" else f"{mapping} + rrd"
                    rows.append({"sequence": seq.name, "frames": len(frames), "mode": mode, "mapping": label, **best})
                    print(f"{seq.name} {mode} {label}: {best['fps']:.1f} fps, keyframe {best['kf_mean']:.1f} ms, "
                          f"other {best['other_mean']:.1f} ms ({best['tracked_mean']:.1f} after initialization), APE {best['ape_rmse']}", flush=True)

    head = ("| sequence | mode | mapping | fps | DSO C++ fps ST / MT | ms per keyframe mean / p90 | DSO C++ ms per keyframe ST / MT "
            "| ms per other frame mean / p90 | ms per other frame after initialization mean / p90 | DSO C++ ms per other frame ST / MT | keyframes | init | lost | APE RMSE | DSO C++ APE | threads |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        d = DSO_CPP.get(r["sequence"])
        dso = lambda i, j: f"{d[i]} / {d[j]}" if d else "-"  # noqa: E731
        ape = "-" if r["ape_rmse"] is None else f"{r['ape_rmse']:.3f}"
        lines.append(
            f"| {r['sequence']} | {r['mode']} | {r['mapping']} | {r['fps']:.1f} | {dso(0, 1)} | {r['kf_mean']:.1f} / {r['kf_p90']:.1f} | "
            f"{dso(2, 3)} | {r['other_mean']:.1f} / {r['other_p90']:.1f} | {r['tracked_mean']:.1f} / {r['tracked_p90']:.1f} | {dso(4, 5)} | {r['keyframes']} | {r['initialized_at_frame']} | "
            f"{r['lost_events']} | {ape} | {d[6] if d else '-'} | {r['threads']} |"
        )
    stages_head = "| sequence | mode | mapping | " + " | ".join(f"{s}" for s in STAGES) + " | mapping thread ms per keyframe | tracking waited ms per frame |"
    stage_lines = [stages_head, "|" + "---|" * (stages_head.count("|") - 1)]
    for r in rows:
        stage_lines.append(f"| {r['sequence']} | {r['mode']} | {r['mapping']} | " + " | ".join(f"{r['stages'].get(s, 0.0):.2f}" for s in STAGES)
                           + f" | {r['mapping_ms_per_keyframe']:.1f} | {r['wait_ms_per_frame']:.1f} |")
    text = "\n".join(["## Speed (images preloaded)", "", *lines, "", "## Milliseconds per frame by stage (core timings)", "", *stage_lines])
    print()
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_speed.md").write_text(text + "\n", encoding="utf-8")
    (out / "bench_speed.json").write_text(json.dumps(rows, indent=2, default=float) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
