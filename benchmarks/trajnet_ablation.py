"""A reduced-budget version of the seed paper's Table I: which losses make TrajNet better.

    python benchmarks/trajnet_ablation.py [--iterations 300] [--out runs/ablation] [--data DIR ...]

Trains TrajNet + DepthNet three times with the same data, seed and budget:

1. ``L_c + L_smooth``            (β = γ = 0)
2. ``L_c + L_smooth + L_da``     (γ = 0)
3. ``L_c + L_smooth + L_da + L_p2t`` (the paper's full loss)

and evaluates each on held-out sequences (TrajNet's poses integrated over the whole sequence:
KITTI t_err / r_err after a 7-DoF alignment, and the per-frame rotation error), printing a
Markdown table; a "no motion" row (identity poses) is the floor any trained model must beat.

Without ``--data`` a small synthetic training set is rendered once into ``OUT/data/train``
(seeds 1000+, as ``training/make_dataset.py``) and held-out sequences into ``OUT/data/val``
(seeds 600+); ``kitti00-0000-0159`` from ``../shared/data`` is added to the held-out set when
present (real-data generalization). The default budget is small (minutes on a laptop CPU), so the
differences are indicative only: the paper trains 150K iterations. Raise ``--iterations``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CONFIGS = [
    ("L_c + L_smooth", ["--beta", "0", "--gamma", "0"]),
    ("L_c + L_smooth + L_da", ["--gamma", "0"]),
    ("L_c + L_smooth + L_da + L_p2t", []),
]


def _render(folder: Path, first_seed: int, count: int, frames: tuple[int, int]) -> None:
    from training.make_dataset import render_to_disk, sequence_parameters

    for seed in range(first_seed, first_seed + count):
        params = sequence_parameters(seed, frames)
        target = folder / f"synthetic-{params['kind']}-{seed}"
        if not (target / "poses.txt").exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            render_to_disk(params, target)
            print(f"rendered {target.name} ({params['n_frames']} frames)", flush=True)


def _fmt(x) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.2f}"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iterations", type=int, default=300, help="training iterations per configuration (the budget)")
    p.add_argument("--out", default="runs/ablation")
    p.add_argument("--data", nargs="*", default=None, help="training sequences (default: render a small synthetic set)")
    p.add_argument("--val", nargs="*", default=None, help="held-out sequences with ground truth")
    p.add_argument("--train-sequences", type=int, default=6)
    p.add_argument("--val-sequences", type=int, default=2)
    p.add_argument("--frames", type=int, nargs=2, default=[60, 80], metavar=("MIN", "MAX"))
    p.add_argument("--val-frames", type=int, default=None, help="at most this many frames per held-out sequence")
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=208)
    p.add_argument("--depth-width", type=float, default=0.5)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--progress", action="store_true")
    args = p.parse_args(argv)

    import torch

    from ddso.priors import CanonicalCamera
    from training import train
    from training.data import discover_sequences, load_sequence
    from training.models import TrajNet
    from training.validation import evaluate_sequences

    out = Path(args.out)
    if args.data is None:
        _render(out / "data" / "train", 1000, args.train_sequences, tuple(args.frames))
        data = [str(out / "data" / "train")]
    else:
        data = args.data
    if args.val is None:
        _render(out / "data" / "val", 600, args.val_sequences, tuple(args.frames))
        val = [str(out / "data" / "val")]
        kitti = ROOT.parent / "shared" / "data" / "kitti00-0000-0159"
        if kitti.is_dir():
            val.append(str(kitti))
    else:
        val = args.val

    common = ["--data", *data, "--val", *val, "--height", str(args.height), "--width", str(args.width),
              "--depth-width", str(args.depth_width), "--batch-size", str(args.batch_size), "--threads", str(args.threads),
              "--iterations", str(args.iterations), "--seed", str(args.seed), "--val-every", "0",
              "--checkpoint-every", str(max(args.iterations, 1)), "--snapshot-every", "0", "--log-every", "25"]
    if args.val_frames:
        common += ["--val-frames", str(args.val_frames)]
    if not args.progress:
        common.append("--no-progress")

    rows = []
    for name, extra in CONFIGS:
        run = out / name.replace(" ", "").replace("+", "_")
        print(f"== {name}: {args.iterations} iterations -> {run}", flush=True)
        summary = train.main(common + extra + ["--out", str(run), "--resume"])
        rows.append((name, summary["validation"], summary.get("sec_per_it")))

    # The floor: identity motions (TrajNet with a zeroed head outputs exactly 0).
    torch.set_num_threads(args.threads)
    canonical = CanonicalCamera(args.width, args.height, 0.6, "edge")
    seqs = [load_sequence(p_, canonical, args.val_frames) for p_ in discover_sequences(val)]
    zero = TrajNet()
    with torch.no_grad():
        zero.head.weight.zero_()
        zero.head.bias.zero_()
    rows.insert(0, ("no motion (identity)", evaluate_sequences(zero, [s for s in seqs if s.poses is not None]), None))

    names = [r["sequence"] for r in rows[-1][1]]
    head = "| losses | " + " | ".join(f"{n} t_err (%) | {n} r_err (°/100m)" for n in names) + \
           " | mean rot. err./frame (°) | mean scale CV | s/it |"
    print(f"\nTrajNet ablation: {args.iterations} iterations, batch {args.batch_size}, {args.height}×{args.width}, "
          f"DepthNet width {args.depth_width}, seed {args.seed}\n")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for name, results, spi in rows:
        cells = []
        for r in results:
            cells += [_fmt(r.get("t_err")), _fmt(r.get("r_err"))]
        rot = sum(r["rot_err_deg"] for r in results) / max(len(results), 1)
        cv = [r["scale_cv"] for r in results if math.isfinite(r.get("scale_cv", math.nan))]
        print(f"| {name} | " + " | ".join(cells) + f" | {rot:.3f} | {_fmt(sum(cv) / len(cv) if cv else None)} | {_fmt(spi)} |")
    (out / "ablation.json").write_text(json.dumps([{"losses": n, "validation": r, "sec_per_it": s} for n, r, s in rows],
                                                  indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
