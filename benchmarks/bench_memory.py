"""Long-run memory: resident memory every 500 frames over a 5,000-frame run, with the map kept
(it grows by design) and with the map capped (``map_max_points``), so that everything else must
stay flat. The input is a rendered hand-held room sequence played forwards and backwards.

    python benchmarks/bench_memory.py [--frames 5000] [--cap 20000]
"""

from __future__ import annotations

import argparse
import os
import time

import ddso


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5000)
    parser.add_argument("--source-frames", type=int, default=250, help="rendered frames played back and forth")
    parser.add_argument("--cap", type=int, default=20000, help="map_max_points of the capped run")
    args = parser.parse_args()
    from ddso.datasets.synthetic import render_sequence

    seq = render_sequence(kind="room", n_frames=args.source_frames, seed=33, width=320, height=240)
    order = list(range(len(seq))) + list(range(len(seq) - 2, 0, -1))
    print(f"source: {len(seq)} frames of a synthetic room (320x240), played back and forth; RSS before tracking {rss_mb():.0f} MB")
    print("| frames | RSS MB (map kept) | map points | RSS MB (map capped) | map points | lost events |")
    print("|---|---|---|---|---|---|")
    runs = {}
    for label, settings in (("kept", {}), ("capped", {"map_max_points": args.cap})):
        tracker = ddso.Tracker(seq.camera, settings=settings)
        rows = []
        t0 = time.perf_counter()
        for i in range(args.frames):
            tracker.track(seq.images[order[i % len(order)]], 0.033 * i)
            if (i + 1) % 500 == 0:
                st = tracker.stats()
                rows.append((i + 1, rss_mb(), st["map_points"], st["lost_events"]))
        runs[label] = (rows, time.perf_counter() - t0)
        del tracker
    for (n, rss_k, map_k, lost_k), (_, rss_c, map_c, lost_c) in zip(runs["kept"][0], runs["capped"][0]):
        print(f"| {n} | {rss_k:.0f} | {map_k} | {rss_c:.0f} | {map_c} | {lost_k} / {lost_c} |")
    for label, (_, wall) in runs.items():
        print(f"{label}: {args.frames / wall:.1f} frames/s")


if __name__ == "__main__":
    main()
