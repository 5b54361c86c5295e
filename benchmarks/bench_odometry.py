"""End-to-end odometry speed: frames per second, milliseconds per stage and peak memory, for a
640×192 synthetic street and the KITTI-size real frames (when ../shared/data is present).

    python benchmarks/bench_odometry.py [--frames N]
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import ddso

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def sequences(frames: int):
    from ddso.datasets.synthetic import render_sequence

    yield "synthetic street 640x192", render_sequence(kind="driving", n_frames=frames, seed=32, ramp_frames=30)
    kitti = SHARED / "kitti00-0000-0159"
    if kitti.is_dir():
        from ddso.datasets import KittiOdometry

        yield "KITTI 00 1232x368", KittiOdometry(kitti)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="synthetic frames (default 200)")
    parser.add_argument("--threads", type=int, default=0, help="worker threads (0 = all cores)")
    args = parser.parse_args()
    rows = []
    for name, seq in sequences(args.frames):
        images = [(f.image, f.timestamp) for f in seq]
        tracker = ddso.Tracker(seq.camera, settings={"threads": args.threads})
        t0 = time.perf_counter()
        for img, ts in images:
            tracker.track(img, ts)
        wall = time.perf_counter() - t0
        st = tracker.stats()
        ms = {k: 1000 * v / len(images) for k, v in st["seconds"].items()}
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        rows.append((name, len(images), len(images) / wall, st["keyframes"], ms, peak))
    stages = list(rows[0][4])
    print("| sequence | frames | fps | keyframes | " + " | ".join(f"{s} ms/frame" for s in stages) + " | peak RSS MB |")
    print("|---|---|---|---|" + "---|" * len(stages) + "---|")
    for name, n, fps, kfs, ms, peak in rows:
        print(f"| {name} | {n} | {fps:.1f} | {kfs} | " + " | ".join(f"{ms[s]:.1f}" for s in stages) + f" | {peak:.0f} |")


if __name__ == "__main__":
    main()
