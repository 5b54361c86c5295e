"""Frame-tracking speed: milliseconds per tracked frame with 2000 reference points, at 640×480
(synthetic room) and 1216×352 (KITTI-size: the shared real KITTI frames when present, else a
synthetic street), single-threaded and with rayon, next to the point counts and iterations.

    python benchmarks/bench_tracking.py
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

import ddso
from ddso._core import FrameTracker, select_pixels

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def frames_640x480():
    from ddso.datasets.synthetic import render_sequence

    seq = render_sequence(kind="room", n_frames=12, seed=31, width=640, height=480)
    return seq.camera, list(seq.images), seq.depths[0], "synthetic room 640x480"


def frames_kitti():
    kitti = SHARED / "kitti00-0000-0159"
    if kitti.is_dir():
        from ddso.datasets import KittiOdometry

        seq = KittiOdometry(kitti, crop=(12, 12, 1216, 352))
        return seq.camera, [seq[i].image for i in range(12)], None, "KITTI 00 1216x352"
    from ddso.datasets.synthetic import render_sequence

    seq = render_sequence(kind="driving", n_frames=12, seed=31, width=1216, height=352)
    return seq.camera, list(seq.images), seq.depths[0], "synthetic street 1216x352"


def reference_points(image: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
    sel = select_pixels(image, 2000)
    if depth is None:
        idepth = np.full(len(sel), 0.1)  # speed only: a plane 10 m away
    else:
        d = depth[sel[:, 1].astype(int), sel[:, 0].astype(int)]
        idepth = np.where(np.isfinite(d), 1.0 / np.maximum(d, 1e-3), 0.01)
    return np.c_[sel[:, :2], idepth].astype(np.float64)


def bench(camera, images, depth, threads: int) -> tuple[float, int, list[int]]:
    tracker = FrameTracker(camera, ddso.Settings(threads=threads))
    tracker.set_reference(images[0], reference_points(images[0], depth))
    times, iters = [], []
    for img in images[1:]:
        t0 = time.perf_counter()
        r = tracker.track(img)
        times.append(1000 * (time.perf_counter() - t0))
        iters.append(sum(r["iterations"]))
    return statistics.median(times), len(reference_points(images[0], depth)), [statistics.median(iters)] + tracker.reference_points()


def main() -> None:
    print("| images | threads | ms / frame | points (selected) | LM iterations (all levels) | reference pixels per level |")
    print("|---|---|---|---|---|---|")
    for make in (frames_640x480, frames_kitti):
        camera, images, depth, name = make()
        for threads in (1, 0):
            ms, n, (it, *levels) = bench(camera, images, depth, threads)
            print(f"| {name} | {'1' if threads == 1 else 'rayon'} | {ms:.1f} | {n} | {it:.0f} | {levels} |")


if __name__ == "__main__":
    main()
