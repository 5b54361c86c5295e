"""TrajNet inference speed: milliseconds per frame pair, onnxruntime on the CPU.

    python benchmarks/bench_trajnet.py [--model PATH] [--threads 1 2] [--pairs 200]

Times, for each thread count, (a) the ONNX session alone on a canonical (1, 2, H, W) input and
(b) the whole prior call ``TrajNetPrior(previous, current)`` on KITTI-sized (1241×376) frames,
which adds the canonical warp of the new frame (the previous one is cached) and the float64
pose. Without ``--model`` it uses the bundled ``ddso/models/trajnet.onnx``, or, when that does
not exist yet, a random-weight TrajNet of the shipped architecture exported to a temporary file
(speed does not depend on the weights; this needs torch). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _random_model(folder: Path, width: int, height: int) -> Path:
    sys.path.insert(0, str(ROOT))
    import torch

    from ddso.priors import CanonicalCamera
    from training.export import export_trajnet
    from training.models import TrajNet

    torch.manual_seed(0)
    path = folder / "trajnet_random.onnx"
    export_trajnet(TrajNet(), path, CanonicalCamera(width, height), {"note": "random weights (benchmark)"}, check=False)
    return path


def _time(fn, n: int, warmup: int = 10) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=None, help="ONNX model (default: the bundled one, else a random-weight export)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--pairs", type=int, default=200, help="timed calls per configuration")
    p.add_argument("--size", type=int, nargs=2, default=[208, 64], metavar=("W", "H"),
                   help="canonical size of the random-weight model")
    args = p.parse_args(argv)

    import ddso
    from ddso.priors import BUNDLED_MODEL, TrajNetPrior

    tmp = tempfile.TemporaryDirectory()
    if args.model:
        path, what = Path(args.model), args.model
    elif BUNDLED_MODEL.exists():
        path, what = BUNDLED_MODEL, "bundled trajnet.onnx"
    else:
        path, what = _random_model(Path(tmp.name), *args.size), "random-weight TrajNet (no bundled model yet)"
    kitti = ddso.Camera(718.856, 718.856, 607.1928, 185.2157, 1241, 376)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, size=(376, 1241)).astype(np.uint8) for _ in range(8)]

    rows = []
    for threads in args.threads:
        prior = TrajNetPrior(path, camera=kitti, threads=threads)
        c = prior.canonical
        x = (rng.random((1, 2, c.height, c.width)) * 255).astype(np.float32)
        session = prior._session  # the raw session: model time alone
        onnx_ms = _time(lambda: session.run(["pose"], {"frames": x}), args.pairs)
        state = {"i": 0}

        def call():
            i = state["i"]
            state["i"] += 1
            prior(frames[i % 8], frames[(i + 1) % 8])  # new current frame each call, previous cached

        prior_ms = _time(call, args.pairs)
        warp_ms = _time(lambda: prior.preprocess(frames[0]), args.pairs)
        rows.append((threads, c, onnx_ms, prior_ms, warp_ms))

    print(f"TrajNet inference, {what}; CPU, onnxruntime {__import__('onnxruntime').__version__}; "
          f"{args.pairs} calls per row (median, p90 in ms)\n")
    print("| threads | input | ONNX run (ms) | canonical warp 1241×376 (ms) | prior call (ms) |")
    print("|---:|---|---:|---:|---:|")
    for threads, c, onnx_ms, prior_ms, warp_ms in rows:
        q = lambda v: f"{statistics.median(v):.2f} / {np.percentile(v, 90):.2f}"  # noqa: E731
        print(f"| {threads} | {c.width}×{c.height} | {q(onnx_ms)} | {q(warp_ms)} | {q(prior_ms)} |")
    tmp.cleanup()


if __name__ == "__main__":
    main()
