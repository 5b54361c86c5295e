"""Loop closure and the global refinement: APE online, with loops and refined (offline global
photometric bundle adjustment, ``Tracker.refine``, after the online run and after the run with
loops), the loops found and the false ones, and what each costs, on rendered rooms the camera circles (it revisits its first views after each
lap) and on the shared real sequences (which have no revisit: every loop found there is false).

    python benchmarks/bench_loops.py [--orbits 941 942] [--frames 360] [--streets 971 972] [--shared] [--no-speed] [--out DIR]

Orbits (``render_sequence("room", orbit=True)``, 480×360, 2 cm per frame; seeds 941+ are
reserved for this benchmark) and street loops (``render_sequence("driving", block_loop=True)``,
640×192, 1 m per frame around a city block, 1.3 laps; seeds 971+) are rendered once into
``--cache`` (default
``~/.cache/ddso/bench_loops``). They are tracked twice: ``raw``, from the images as the camera
gave them (vignetting and response not undone, as for most users' cameras: the map's scale
drifts, which is what loop closure is for), and ``calibrated``, with the renderer's photometric
calibration (DSO's best case: little drift is left to remove). Each sequence runs in
sequential mapping (deterministic) without and with loop closure, each followed by the
refinement (whose photometric energy before / after is reported), and in concurrent mapping with
both for the speed row (``--no-speed`` skips it): ``--speed-repeats`` pairs of runs without and
with loops, alternated, their median fps and the median of each pair's change.

A loop is **false** when the ground truth says the two keyframes do not see the same place the
way the loop claims: the measured relative rotation is off the true one by more than 5°, or the
cameras are farther apart than 25 % of the sequence's path length. The table is printed and
written to ``DIR/bench_loops.md`` (and ``.json``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def orbit(seed: int, frames: int, cache: Path):
    from ddso.datasets import open_sequence
    from ddso.datasets.synthetic import render_sequence

    path = cache / f"orbit-{seed}-{frames}"
    if not (path / "poses.txt").exists():
        seq = render_sequence("room", orbit=True, n_frames=frames, width=480, height=360, seed=seed, speed=0.6, progress=True)
        seq.write_kitti(path)
    seq = open_sequence(path)
    seq.name = f"orbit-{seed}"
    return seq


def street(seed: int, frames: int, cache: Path):
    """A drive around a city block (``render_sequence("driving", block_loop=True)``), 1 m per
    frame, 640×192: it passes its first frames again after one lap (about 325 frames)."""
    from ddso.datasets import open_sequence
    from ddso.datasets.synthetic import render_sequence

    path = cache / f"street-{seed}-{frames}"
    if not (path / "poses.txt").exists():
        seq = render_sequence("driving", block_loop=True, n_frames=frames, width=640, height=192, seed=seed, progress=True)
        seq.write_kitti(path)
    seq = open_sequence(path)
    seq.name = f"street-{seed}"
    return seq


def false_loops(loops, groundtruth: np.ndarray, path_length: float) -> int:
    bad = 0
    for c in loops:
        t = np.linalg.inv(groundtruth[c.query_frame]) @ groundtruth[c.candidate_frame]
        s = c.relative_pose
        r = s[:3, :3] / np.cbrt(np.linalg.det(s[:3, :3]))
        angle = np.degrees(np.arccos(np.clip((np.trace(r.T @ t[:3, :3]) - 1) / 2, -1.0, 1.0)))
        if angle > 5.0 or np.linalg.norm(t[:3, 3]) > 0.25 * path_length:
            bad += 1
    return bad


def run(seq, loops: bool, mapping: str, photometric: bool = True, refine: bool = False) -> dict:
    from ddso import Tracker
    from ddso.evaluation import ape

    images = [f.image for f in seq]
    stamps = [f.timestamp for f in seq]
    calibration = getattr(seq, "photometric", None) if photometric else None
    tracker = Tracker(seq.camera, photometric=calibration, mapping=mapping, loop_closure=loops, refinement=refine)
    start = time.perf_counter()
    for image, stamp in zip(images, stamps):
        tracker.track(image, stamp)
    tracker.flush()
    wall = time.perf_counter() - start
    stats = tracker.stats()
    gt = seq.groundtruth.poses
    path_length = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    found = tracker.loops()
    refined = {}
    if refine:
        r = tracker.refine(iterations=30)
        refined = {"refined_ape": ape(r.trajectory, seq.groundtruth)["rmse"], "refine_seconds": r.seconds,
                   "refine_iterations": r.iterations, "energy": [r.initial_energy, r.final_energy]}
    return {
        **refined,
        "fps": len(images) / wall,
        "ape": ape(tracker.trajectory(), seq.groundtruth)["rmse"],
        "path": path_length,
        "loops": len(found),
        "false": false_loops(found, gt, path_length),
        "refused": tracker._odometry.loops()[1],
        "keyframes": stats["keyframes"],
        "loop_ms_per_keyframe": 1000.0 * stats["seconds"]["loop_closure"] / max(stats["keyframes"], 1),
        "lost": stats["lost_events"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--orbits", type=int, nargs="*", default=[941, 942], help="seeds of the rendered orbits")
    p.add_argument("--frames", type=int, default=360, help="frames per orbit (1.5 to 2 laps)")
    p.add_argument("--streets", type=int, nargs="*", default=[971, 972], help="seeds of the rendered street loops")
    p.add_argument("--street-frames", type=int, default=420, help="frames per street loop (1.3 laps)")
    p.add_argument("--shared", action=argparse.BooleanOptionalAction, default=True,
                   help="also the shared real sequences (../shared/data), when present")
    p.add_argument("--speed", action=argparse.BooleanOptionalAction, default=True,
                   help="also the concurrent runs of the speed columns")
    p.add_argument("--speed-repeats", type=int, default=3,
                   help="concurrent runs without and with loops, alternated, for the speed columns (medians; one "
                        "pair moves ±10 %% between runs on a shared 2-core machine)")
    p.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "ddso" / "bench_loops")
    p.add_argument("--out", type=Path, default=Path("bench_out"))
    args = p.parse_args()
    from ddso.datasets import open_sequence

    sequences = []
    for s in args.orbits:
        seq = orbit(s, args.frames, args.cache)
        sequences += [(seq, False, f"{seq.name} raw"), (seq, True, f"{seq.name} calibrated")]
    for s in args.streets:
        seq = street(s, args.street_frames, args.cache)
        sequences += [(seq, False, f"{seq.name} raw"), (seq, True, f"{seq.name} calibrated")]
    if args.shared:
        for name in ("kitti00-0000-0159", "7scenes-redkitchen-0000-0499"):
            if (SHARED / name).exists():
                seq = open_sequence(SHARED / name)
                sequences.append((seq, True, name))
    rows = []
    for seq, photometric, name in sequences:
        online = run(seq, False, "sequential", photometric, refine=True)
        closed = run(seq, True, "sequential", photometric, refine=True)
        row = {"sequence": name, "frames": len(seq), "online": online, "loops": closed}
        if args.speed:
            pairs = [(run(seq, False, "concurrent", photometric), run(seq, True, "concurrent", photometric))
                     for _ in range(max(args.speed_repeats, 1))]
            speed_off, speed_on = pairs[-1]
            fps = [float(np.median([pair[k]["fps"] for pair in pairs])) for k in (0, 1)]
            change = float(np.median([on["fps"] / off["fps"] - 1.0 for off, on in pairs]))
            row.update({"concurrent_fps": fps, "concurrent_fps_change": change, "concurrent_loops": speed_on["loops"],
                        "concurrent_false": max(on["false"] for _, on in pairs),
                        "concurrent_ape": [speed_off["ape"], speed_on["ape"]]})
        rows.append(row)
        print(json.dumps(row, default=float))
    lines = [
        "| sequence | frames | APE online | APE with loops | ratio | refined (energy ratio) | refined after loops (energy ratio) | "
        "loops (false) | refused | loop ms / keyframe | refinement s | concurrent fps off / on (change) | "
        "concurrent APE off / on, loops (false) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        o, c = r["online"], r["loops"]
        speed = (f"{r['concurrent_fps'][0]:.1f} / {r['concurrent_fps'][1]:.1f} ({100 * r['concurrent_fps_change']:+.0f} %) | "
                 f"{r['concurrent_ape'][0]:.4f} / {r['concurrent_ape'][1]:.4f}, {r['concurrent_loops']} ({r['concurrent_false']})"
                 if "concurrent_fps" in r else "- | -")
        lines.append(
            f"| {r['sequence']} | {r['frames']} | {o['ape']:.4f} | {c['ape']:.4f} | {c['ape'] / o['ape']:.2f} | "
            f"{o['refined_ape']:.4f} ({o['energy'][1] / o['energy'][0]:.2f}) | "
            f"{c['refined_ape']:.4f} ({c['energy'][1] / c['energy'][0]:.2f}) | "
            f"{c['loops']} ({c['false']}) | {c['refused']} | {c['loop_ms_per_keyframe']:.1f} | "
            f"{o['refine_seconds']:.1f} / {c['refine_seconds']:.1f} | {speed} |"
        )
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_loops.md").write_text(table + "\n", encoding="utf-8")
    (args.out / "bench_loops.json").write_text(json.dumps(rows, indent=2, default=float), encoding="utf-8")


if __name__ == "__main__":
    main()
