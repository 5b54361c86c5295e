"""How much of an APE difference is noise? Whole-sequence APE from several start frames.

A sliding-window odometry is chaotic: starting a few frames later, or changing one tolerance
by 10 %, moves a sequence's APE by 10-20 % and sometimes turns a right map into a wrong one. A
single run per sequence (``ddso bench``) cannot tell a better setting from a lucky one. This
benchmark tracks each sequence from frames 0, 2, 4, 6, 8 (``--offsets``) to its end, in
sequential mode (or ``--mapping concurrent``: not repeatable run to run, so a spread is the only
fair way to judge it), and prints per sequence the median, mean and largest Sim(3)-aligned APE RMSE
over the offsets and how many runs went wrong (APE above 5 % of the path).

With ``--compare KEY=VALUE`` (repeatable) each sequence is also run with those settings, in the
same process, and the two are printed side by side: an A/B test of a setting.

    python benchmarks/bench_spread.py [--sequences kitti00 7scenes synthetic] [--synthetic 6]
                                      [--modes plain trajnet] [--offsets 0 2 4 6 8]
                                      [--set KEY=VALUE] [--compare KEY=VALUE] [--mapping MODE]
                                      [--out DIR]

Sequences: the shared real ones (``../shared/data``) and the rendered drives and rooms of
``ddso bench --synthetic N`` (seeds 301+). Writes ``DIR/bench_spread.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

WRONG_PERCENT = 5.0


def parse_setting(text: str) -> tuple[str, object]:
    key, _, value = text.partition("=")
    if not key or not value:
        raise SystemExit(f"--set/--compare takes KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except ValueError:
        return key, float(value)  # inf, nan


def load_sequences(names: list[str], synthetic: int):
    """(name, camera, frames as (image, timestamp), ground truth) per sequence."""
    from bench_starts import load_sequences as load_shared

    for name in names:
        if name in ("kitti00", "7scenes"):
            for seq_name, camera, images, gt in load_shared([name]):
                yield seq_name, camera, list(zip(images, gt.timestamps)), gt
        elif name == "synthetic":
            from ddso.bench import synthetic_benchmark

            for seq in synthetic_benchmark(count=synthetic, progress=False):
                yield seq.name, seq.camera, [(f.image, f.timestamp) for f in seq], seq.groundtruth
        else:
            raise SystemExit(f"unknown sequence {name!r}")


def run(camera, frames, groundtruth, prior, settings: dict, mapping: str = "sequential") -> dict:
    """One run over ``frames``: APE RMSE (m and % of the path), map frame, losses."""
    import ddso
    from ddso.evaluation import evaluate

    if prior is not None:
        prior.reset()
    tracker = ddso.Tracker(camera, prior=prior, mapping=mapping, settings=settings)
    for image, stamp in frames:
        tracker.track(image, stamp)
    tracker.flush()
    trajectory = tracker.trajectory()
    posed = trajectory.subset(trajectory.valid)
    if len(posed.timestamps) < 3:
        return {"ape": float("inf"), "percent": float("inf"), "init": tracker.initialized_at_frame, "lost": tracker.lost_events}
    result = evaluate(posed, groundtruth, align="sim3")
    stamps = np.asarray(groundtruth.timestamps)
    first = np.searchsorted(stamps, frames[0][1] - 1e-9)
    path = groundtruth.subset(np.arange(first, len(stamps))).path_length()
    ape = float(result["ape"]["rmse"])
    return {"ape": ape, "percent": 100.0 * ape / max(path, 1e-9), "init": tracker.initialized_at_frame, "lost": tracker.lost_events}


def finite(value):
    """JSON without NaN or infinity (null instead)."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [finite(v) for v in value]
    return value


def summary(runs: list[dict]) -> dict:
    apes = np.array([r["ape"] for r in runs])
    return {
        "median": float(np.median(apes)),
        "mean": float(np.mean(apes)),
        "max": float(np.max(apes)),
        "wrong": int(sum(r["percent"] > WRONG_PERCENT for r in runs)),
        "runs": len(runs),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=["kitti00", "7scenes", "synthetic"], help="kitti00, 7scenes and/or synthetic")
    parser.add_argument("--synthetic", type=int, default=6, help="how many of ddso bench's synthetic sequences (default 6)")
    parser.add_argument("--modes", nargs="+", default=["plain", "trajnet"], choices=["plain", "trajnet"], help="DSO and/or DDSO")
    parser.add_argument("--offsets", nargs="+", type=int, default=[0, 2, 4, 6, 8], help="start frames (default 0 2 4 6 8)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a tracker setting for every run (repeatable)")
    parser.add_argument("--compare", action="append", default=[], metavar="KEY=VALUE", help="also run with this setting changed, side by side (repeatable)")
    parser.add_argument("--mapping", default="sequential", choices=["sequential", "concurrent"], help="where the window work runs (default: sequential, deterministic)")
    parser.add_argument("--out", default="bench", help="folder for bench_spread.md / .json (default: bench)")
    args = parser.parse_args()

    base = dict(parse_setting(s) for s in args.set)
    variants = {"base": base}
    if args.compare:
        variants["compared"] = {**base, **dict(parse_setting(s) for s in args.compare)}
    priors = {"plain": None}
    if "trajnet" in args.modes:
        from ddso.priors import TrajNetPrior

        priors["trajnet"] = TrajNetPrior()
    rows = []
    sequences = list(load_sequences(args.sequences, args.synthetic))
    jobs = [(s, m, v) for s in sequences for m in args.modes for v in variants]
    with tqdm(total=len(jobs) * len(args.offsets), desc="runs", unit="run") as bar:
        for (name, camera, frames, gt), mode, variant in jobs:
            runs = []
            for offset in args.offsets:
                r = run(camera, frames[offset:], gt, priors[mode], variants[variant], args.mapping)
                runs.append({"offset": offset, **r})
                bar.update()
            rows.append({"sequence": name, "mode": mode, "variant": variant, "settings": variants[variant], "summary": summary(runs), "runs": runs})

    def cell(s: dict) -> str:
        return f"{s['median']:.3f} / {s['mean']:.3f} / {s['max']:.3f} ({s['wrong']})"

    header = "| sequence | mode | " + " | ".join(f"{v}: median / mean / max APE (wrong)" for v in variants) + " |"
    lines = [
        f"# APE spread over start offsets {args.offsets} (m; wrong: APE > {WRONG_PERCENT:g} % of the path)",
        "",
        "Settings: " + ", ".join(f"{v} {variants[v] or 'defaults'}" for v in variants) + f"; {args.mapping} mapping",
        "",
        header,
        "|" + "---|" * (2 + len(variants)),
    ]
    for (name, *_), mode in [(s, m) for s in sequences for m in args.modes]:
        cells = [cell(r["summary"]) for r in rows if r["sequence"] == name and r["mode"] == mode]
        lines.append(f"| {name} | {mode} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Per run (APE m, map frame): " + "; ".join(
        f"{r['sequence']} {r['mode']} {r['variant']}: " + " ".join(f"{x['ape']:.3f}@{x['init']}" for x in r["runs"]) for r in rows))
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_spread.md").write_text(text + "\n")
    (out / "bench_spread.json").write_text(json.dumps(finite(rows), indent=1, allow_nan=False) + "\n")


if __name__ == "__main__":
    main()
