"""Hard starts: does the odometry create a right map, and soon, from anywhere in a sequence?

From every 10th frame of each sequence a clip of 60 frames is cut, also taking only every 2nd
and 3rd frame (the camera 2-3x faster; near the end of a sequence a clip is cut short, down to
40 frames); each clip is tracked from scratch, plain (DSO) and with
the shipped TrajNet (DDSO). Per start: the frame of the clip at which the map was created, the
tracking losses, and the clip's APE (Sim(3)-aligned RMSE over the frames with a pose) as a
percentage of the clip's path; a start is *wrong* when that exceeds 5 % (a map that is not the
scene). Also per start, the rotation drift: the largest rotation error of a posed frame relative
to the frame where the map was made, over the rest of the clip (positions can look right while a
map made on a wrong translation direction turns the camera tens of degrees away: the APE does not
see that).

    python benchmarks/bench_starts.py [--sequences kitti00 7scenes synthetic] [--strides 1 2 3]
                                      [--modes plain trajnet] [--every 10] [--clip 60] [--out DIR]

Sequences: the shared real ones (``../shared/data``), rendered drives and hand-held rooms
(seeds 450-455, used nowhere else) and, with ``hardlight``, rendered streets under a low sun
with cast shadows and 8-15 % ambient light (seeds 460-463). Prints a summary per sequence, stride and mode (ICD rate:
map within 20 frames; wrong-start rate; median and 90th-percentile clip APE) and writes
``DIR/bench_starts.md`` and ``.json`` with every start.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
WRONG_PERCENT = 5.0
ICD_FRAMES = 20


def load_sequences(names: list[str]):
    from ddso.datasets import open_sequence

    for name in names:
        if name in ("kitti00", "7scenes"):
            path = SHARED / ("kitti00-0000-0159" if name == "kitti00" else "7scenes-redkitchen-0000-0499")
            if not path.is_dir():
                print(f"(skipping {name}: {path} not found)")
                continue
            seq = open_sequence(path)
            yield seq.name, seq.camera, [f.image for f in seq], seq.groundtruth
        elif name == "synthetic":
            from ddso.datasets.synthetic import render_sequence

            specs = [
                ("driving", 450, dict(winding=True, turn_angle_deg=80.0, speed=12.0, jitter_deg=0.8, exposure_jumps=((70, 1.5),))),
                ("room", 451, dict(exposure_jumps=((90, 1.6),))),
                ("driving", 452, dict(winding=True, turn_angle_deg=100.0, speed=10.0, jitter_deg=0.6)),
                ("room", 453, dict(rotation_speed=60.0)),
            ]
            for kind, seed, kw in specs:
                seq = render_sequence(kind=kind, n_frames=200, seed=seed, progress=False, **kw)
                yield f"synthetic-{kind}-{seed}", seq.camera, list(seq.images), seq.groundtruth
        elif name == "hardlight":
            from ddso.datasets.synthetic import render_sequence

            # Streets under a low sun with deep shadows (ambient 8-15 % of the light): sunlit
            # façades clip, shadowed ones are dark, shadow edges cross the road.
            specs = [
                (460, dict(sun_elevation_deg=25.0, sun_azimuth_deg=70.0, ambient=0.12)),
                (461, dict(sun_elevation_deg=35.0, sun_azimuth_deg=-60.0, ambient=0.1, winding=True)),
                (462, dict(sun_elevation_deg=20.0, sun_azimuth_deg=100.0, ambient=0.15, speed=12.0)),
                (463, dict(sun_elevation_deg=45.0, sun_azimuth_deg=-120.0, ambient=0.08, exposure_drift=0.1)),
            ]
            for seed, kw in specs:
                seq = render_sequence(kind="driving", n_frames=200, seed=seed, shadows=True, progress=False, **kw)
                yield f"hardlight-driving-{seed}", seq.camera, list(seq.images), seq.groundtruth
        else:
            raise SystemExit(f"unknown sequence {name!r}")


def rotation_drift(traj, gt, init: int) -> float | None:
    """Largest rotation error (degrees) of a posed frame from ``init`` on, each relative to frame
    ``init``: ``angle((R_init⁻¹ R_k)_estimate⁻¹ (R_init⁻¹ R_k)_truth)``."""
    valid = np.asarray(traj.valid, dtype=bool)
    if init is None or init >= len(valid) or not valid[init]:
        return None
    est, tru = np.asarray(traj.poses)[:, :3, :3], np.asarray(gt.poses)[:, :3, :3]
    worst = 0.0
    for k in np.flatnonzero(valid[init:]) + init:
        d = (est[init].T @ est[k]).T @ (tru[init].T @ tru[k])
        worst = max(worst, float(np.degrees(np.arccos(np.clip((np.trace(d) - 1.0) / 2.0, -1.0, 1.0)))))
    return worst


def run_clip(camera, images, stamps, gt, prior, settings=None) -> dict:
    import ddso
    from ddso.evaluation import evaluate

    tracker = ddso.Tracker(camera, prior=prior, settings=settings)
    for im, ts in zip(images, stamps):
        tracker.track(im, ts)
    traj = tracker.trajectory()
    init = tracker.initialized_at_frame
    out = {"init": init, "lost": tracker.lost_events, "posed": int(traj.valid.sum()), "ape_percent": None, "path": gt.path_length(),
           "rotation_drift_deg": rotation_drift(traj, gt, init)}
    valid = traj.subset(traj.valid)
    if init is not None and len(valid) >= 5:
        res = evaluate(valid, gt, align="sim3")
        out["ape_percent"] = 100.0 * res["ape"]["rmse"] / max(out["path"], 1e-9)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=["kitti00", "7scenes", "synthetic"],
                        help="kitti00, 7scenes, synthetic and/or hardlight (streets in hard light with cast shadows)")
    parser.add_argument("--strides", nargs="+", type=int, default=[1, 2, 3], help="take every k-th frame (default: 1 2 3)")
    parser.add_argument("--modes", nargs="+", default=["plain", "trajnet"], choices=["plain", "trajnet"], help="DSO and/or DDSO")
    parser.add_argument("--every", type=int, default=10, help="a start every this many frames (default 10)")
    parser.add_argument("--clip", type=int, default=60, help="frames per clip (default 60)")
    parser.add_argument("--min-clip", type=int, default=40, help="shortest clip, where the sequence ends first (default 40)")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="a tracker setting for every clip (repeatable), e.g. --set init_max_flow_jump=1e9")
    parser.add_argument("--out", default="bench", help="folder for bench_starts.md / .json (default: bench)")
    args = parser.parse_args()

    from ddso.cli import parse_settings
    from ddso.priors import TrajNetPrior
    from ddso.trajectory import Trajectory

    settings = parse_settings(args.set) or None

    starts = []
    summary = []
    for name, camera, images, gt in load_sequences(args.sequences):
        n = len(images)
        for stride in args.strides:
            # A clip that would run past the sequence's end is cut there, down to min_clip frames,
            # so that short sequences still have fast (2-3x) starts.
            first_frames = [s for s in range(0, n, args.every) if len(range(s, n, stride)) >= min(args.min_clip, args.clip)]
            if not first_frames:
                print(f"{name} x{stride}: no clip of {args.min_clip} frames fits ({n} frames)")
                continue
            for mode in args.modes:
                prior = TrajNetPrior() if mode == "trajnet" else None
                rows = []
                for s in tqdm(first_frames, desc=f"{name} x{stride} {mode}", leave=False):
                    idx = np.arange(s, min(s + args.clip * stride, n), stride)
                    clip_gt = Trajectory(gt.timestamps[idx], gt.poses[idx])
                    r = run_clip(camera, [images[i] for i in idx], gt.timestamps[idx], clip_gt, prior, settings)
                    judged = r["ape_percent"] is not None
                    r.update(sequence=name, stride=stride, mode=mode, start=int(s), wrong=bool(judged and r["ape_percent"] > WRONG_PERCENT))
                    rows.append(r)
                starts.extend(rows)
                apes = [r["ape_percent"] for r in rows if r["ape_percent"] is not None]
                drifts = [r["rotation_drift_deg"] for r in rows if r["rotation_drift_deg"] is not None]
                icd = sum(1 for r in rows if r["init"] is not None and r["init"] < ICD_FRAMES)
                summary.append({
                    "sequence": name, "stride": stride, "mode": mode, "starts": len(rows),
                    "icd_rate": icd / max(len(rows), 1),
                    "wrong_rate": sum(r["wrong"] for r in rows) / max(len(rows), 1),
                    "never": sum(1 for r in rows if r["init"] is None),
                    "lost": sum(r["lost"] for r in rows),
                    "median_init": float(np.median([r["init"] for r in rows if r["init"] is not None])) if any(r["init"] is not None for r in rows) else None,
                    "ape_median": float(np.median(apes)) if apes else None,
                    "ape_p90": float(np.percentile(apes, 90)) if apes else None,
                    "drift_median": float(np.median(drifts)) if drifts else None,
                    "drift_p90": float(np.percentile(drifts, 90)) if drifts else None,
                })
                row = summary[-1]
                print(f"{name} x{stride} {mode}: ICD {row['icd_rate']:.0%}, wrong {row['wrong_rate']:.0%}, never {row['never']}, "
                      f"lost {row['lost']}, median init {row['median_init']}, APE median {row['ape_median']} %, p90 {row['ape_p90']} %, "
                      f"rotation drift median {row['drift_median']}°, p90 {row['drift_p90']}°", flush=True)

    fmt = lambda v, spec=".2f": "-" if v is None else format(v, spec)  # noqa: E731
    lines = ["| sequence | stride | mode | starts | ICD rate | wrong starts | never initialized | losses | median init frame | clip APE median [%] | clip APE p90 [%] | rotation drift median / p90 [°] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary:
        lines.append(f"| {r['sequence']} | {r['stride']} | {r['mode']} | {r['starts']} | {r['icd_rate']:.0%} | {r['wrong_rate']:.0%} | {r['never']} | {r['lost']} | "
                     f"{fmt(r['median_init'], '.0f')} | {fmt(r['ape_median'])} | {fmt(r['ape_p90'])} | {fmt(r['drift_median'], '.1f')} / {fmt(r['drift_p90'], '.1f')} |")
    totals = {}
    for mode in args.modes:
        rows = [r for r in starts if r["mode"] == mode]
        if rows:
            totals[mode] = (sum(r["wrong"] for r in rows) / len(rows), sum(1 for r in rows if r["init"] is not None and r["init"] < ICD_FRAMES) / len(rows), len(rows))
    text = "\n".join(["## Hard starts (clips of %d frames, a start every %d frames)" % (args.clip, args.every), "", *lines, ""]
                     + [f"All {mode} starts: {n}, wrong {w:.1%}, ICD {i:.1%}" for mode, (w, i, n) in totals.items()])
    print()
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_starts.md").write_text(text + "\n", encoding="utf-8")
    (out / "bench_starts.json").write_text(json.dumps({"summary": summary, "starts": starts}, indent=2, default=float) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
