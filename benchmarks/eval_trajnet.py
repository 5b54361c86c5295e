"""The shipped TrajNet as a pose prior, on sequences it never saw: per-frame rotation and
translation-direction errors next to DSO's constant-motion model (fed the true previous motion:
its best case) on the same frames, and the KITTI errors of its integrated trajectory.

    python benchmarks/eval_trajnet.py [--model ONNX] [--frames 200]

Held-out data: synthetic seeds 240-247 (reserved; training uses 1000+, its validation 500+) and
the real KITTI 00 frames (kept out of training), when ../shared/data is present.
"""

from __future__ import annotations

import argparse
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def sequences(frames: int):
    from ddso.datasets.synthetic import render_sequence

    for k, seed in enumerate(range(240, 248)):
        if k % 2:
            yield f"synthetic room {seed}", render_sequence(kind="room", n_frames=frames, seed=seed)
        else:
            yield f"synthetic street {seed}", render_sequence(kind="driving", n_frames=frames, seed=seed, winding=k % 4 == 0, ramp_frames=20)
    kitti = SHARED / "kitti00-0000-0159"
    if kitti.is_dir():
        from ddso.datasets import KittiOdometry

        yield "KITTI 00 (real)", KittiOdometry(kitti)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="ONNX model (default: the bundled one)")
    parser.add_argument("--frames", type=int, default=200, help="frames per synthetic sequence")
    args = parser.parse_args()
    from ddso.prior_evaluation import evaluate_prior
    from ddso.priors import TrajNetPrior

    print("| sequence | rot. err TrajNet [deg] | rot. err const. motion [deg] | rot. err no motion [deg] | dir. err TrajNet [deg] | dir. err const. motion [deg] | TrajNet t_err [%] | TrajNet r_err [deg/100m] |")
    print("|---|---|---|---|---|---|---|---|")
    for name, seq in sequences(args.frames):
        r = evaluate_prior(seq, TrajNetPrior(model_path=args.model, camera=seq.camera))
        print(
            f"| {name} | {r['rotation_error_prior']['mean']:.3f} | {r['rotation_error_constant_motion']['mean']:.3f} | "
            f"{r['rotation_error_no_motion']['mean']:.3f} | "
            f"{r['direction_error_prior']['mean']:.2f} | {r['direction_error_constant_motion']['mean']:.2f} | "
            f"{r['t_err']:.2f} | {r['r_err']:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
