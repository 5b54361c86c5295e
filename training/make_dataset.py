"""Render the training set of the shipped TrajNet: ``python -m training.make_dataset OUT``.

Writes, under ``OUT``::

    train/synthetic-<kind>-<seed>/    rendered sequences (KITTI layout: image_0/, calib.txt,
                                      times.txt, poses.txt, exposures.txt, synthetic.json)
    train/real/<name> -> ...          symbolic links to the real sequences used for training
    val/synthetic-<kind>-<seed>/      held-out rendered sequences (other seeds), with poses
    val/real/<name> -> ...            held-out real sequences (default: kitti00-0000-0159)
    manifest.json                     what was rendered, with which parameters

Synthetic sequences (:func:`ddso.datasets.synthetic.render_sequence`) vary everything the
renderer offers, drawn per sequence from its seed: scene kind (street driving or hand-held room),
length (150-300 frames by default), speed, turns (winding roads, starting turns), field of view
and aspect ratio (KITTI-like 10:3 and 4:3), exposure drift and jumps, vignetting, response gamma,
blur and noise. Training seeds start at 1000 and held-out ones at 500, so low seeds stay free
for tests and evaluations. Frames are rendered at full size (640×192 or 480×360) and stored
2× downscaled by block averaging (320×96 or 240×180: ample for the 208×64 canonical camera, and
the averaging is a good anti-aliasing filter on top of the renderer's own).

Real sequences come from ``--real`` (default ``../shared/data`` beside the checkout): every
KITTI-layout folder there except the held-out names is linked into ``train/real`` (no images
are copied). Rendering is resumable: finished sequences are skipped, so an interrupted run just
continues when started again. ``--jobs 2`` renders two sequences at a time.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["sequence_parameters", "render_to_disk", "main"]

DEFAULT_REAL = Path(__file__).resolve().parents[2] / "shared" / "data"
DEFAULT_HOLDOUT = ("kitti00-0000-0159",)


def sequence_parameters(seed: int, frames: tuple[int, int] = (150, 300)) -> dict[str, Any]:
    """The :func:`~ddso.datasets.synthetic.render_sequence` arguments of sequence ``seed`` (a
    deterministic draw; ``frames`` bounds the length)."""
    rng = np.random.default_rng([seed, 77])
    kind = "driving" if rng.random() < 0.55 else "room"
    n = int(rng.integers(frames[0], frames[1] + 1))
    p: dict[str, Any] = {"kind": kind, "n_frames": n, "seed": int(seed)}
    if kind == "driving":
        p.update(width=640, height=192, fov_deg=float(rng.uniform(68, 92)), speed=float(rng.uniform(5, 14)),
                 winding=bool(rng.random() < 0.6), turn_angle_deg=float(rng.uniform(30, 90)),
                 jitter_deg=float(rng.uniform(0.2, 0.8)))
    else:
        wide = rng.random() < 0.5
        p.update(width=640 if wide else 480, height=192 if wide else 360,
                 fov_deg=float(rng.uniform(70, 85) if wide else rng.uniform(55, 70)),
                 speed=float(rng.uniform(0.3, 1.0)), rotation_speed=float(rng.uniform(15, 50)))
    jumps = []
    if rng.random() < 0.3:
        for _ in range(int(rng.integers(1, 4))):
            jumps.append((int(rng.integers(1, n)), float(rng.uniform(0.7, 1.4))))
    p.update(
        exposure_drift=float(rng.uniform(0.0, 0.15)),
        exposure_jumps=sorted(jumps),
        vignetting=float(rng.uniform(0.0, 0.4)),
        gamma=float(rng.uniform(0.8, 1.4)),
        noise_sigma=float(rng.uniform(0.5, 3.0)),
        blur_sigma=float(rng.uniform(0.5, 1.0)),
    )
    return p


def _downscale2(images: np.ndarray) -> np.ndarray:
    n, h, w = images.shape
    a = images[:, : h // 2 * 2, : w // 2 * 2].astype(np.float32)
    a = a.reshape(n, h // 2, 2, w // 2, 2).mean(axis=(2, 4))
    return np.clip(np.rint(a), 0, 255).astype(np.uint8)


def render_to_disk(params: dict[str, Any], folder: str | Path, downscale: bool = True) -> dict[str, Any]:
    """Render one sequence and write it (2× downscaled when ``downscale``) in KITTI layout to
    ``folder`` (atomically: into a temporary folder, renamed when complete)."""
    from ddso.datasets.synthetic import SyntheticSequence, render_sequence

    folder = Path(folder)
    t0 = time.perf_counter()
    seq = render_sequence(**params, keep_irradiance=False)
    images, camera = seq.images, seq.camera
    if downscale:
        images = _downscale2(images)
        camera = camera.resized(images.shape[2], images.shape[1])
    small = SyntheticSequence(camera, seq.timestamps, seq.poses, images, exposures=seq.exposures, gamma=seq.gamma,
                              name=seq.name, metadata=dict(seq.metadata, stored_downscale=2 if downscale else 1))
    tmp = folder.with_name(folder.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    small.write_kitti(tmp)
    os.replace(tmp, folder)
    return {"name": folder.name, "frames": len(images), "seconds": time.perf_counter() - t0, **params}


def _link_real(real: Path, holdout: Sequence[str], out: Path) -> tuple[list[str], list[str]]:
    from .data import discover_sequences

    trained, held = [], []
    if not real.is_dir():
        print(f"no real sequences at {real}: synthetic only", file=sys.stderr)
        return trained, held
    for seq in discover_sequences([real]):
        target = out / ("val" if seq.name in holdout else "train") / "real" / seq.name
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.is_symlink() or target.exists():
            if target.resolve() == seq.resolve():
                (held if seq.name in holdout else trained).append(seq.name)
                continue
            target.unlink()
        target.symlink_to(seq.resolve(), target_is_directory=True)
        (held if seq.name in holdout else trained).append(seq.name)
    return trained, held


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="python -m training.make_dataset", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("out", help="dataset folder (e.g. runs/dataset)")
    p.add_argument("--sequences", type=int, default=64, help="synthetic training sequences")
    p.add_argument("--seed", type=int, default=1000, help="seed of the first training sequence")
    p.add_argument("--frames", type=int, nargs=2, default=[150, 300], metavar=("MIN", "MAX"), help="frames per sequence")
    p.add_argument("--val-sequences", type=int, default=4, help="held-out synthetic sequences (with poses)")
    p.add_argument("--val-seed", type=int, default=500, help="seed of the first held-out sequence")
    p.add_argument("--real", default=str(DEFAULT_REAL), help="folder of real KITTI-layout sequences ('' for none)")
    p.add_argument("--holdout", nargs="*", default=list(DEFAULT_HOLDOUT), help="real sequences kept out of training")
    p.add_argument("--no-downscale", action="store_true", help="store frames at the rendered size")
    p.add_argument("--jobs", type=int, default=1, help="sequences rendered in parallel")
    args = p.parse_args(argv)
    if args.val_seed + args.val_sequences > args.seed and args.val_seed < args.seed + args.sequences:
        raise SystemExit("training and held-out seeds overlap")

    out = Path(args.out)
    jobs: list[tuple[dict[str, Any], Path]] = []
    for split, first, count in (("train", args.seed, args.sequences), ("val", args.val_seed, args.val_sequences)):
        for seed in range(first, first + count):
            params = sequence_parameters(seed, tuple(args.frames))
            folder = out / split / f"synthetic-{params['kind']}-{seed}"
            jobs.append((params, folder))
    todo = [(prm, f) for prm, f in jobs if not (f / "poses.txt").exists()]
    print(f"{len(jobs)} synthetic sequences ({sum(prm['n_frames'] for prm, _ in jobs)} frames), {len(todo)} to render")
    for _, f in todo:
        f.parent.mkdir(parents=True, exist_ok=True)
    rendered: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(total=sum(prm["n_frames"] for prm, _ in todo), unit="frame", desc="rendering")
    if args.jobs > 1 and len(todo) > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(render_to_disk, prm, f, not args.no_downscale) for prm, f in todo]
            for fut in futures:
                r = fut.result()
                rendered.append(r)
                bar.update(r["frames"])
    else:
        for prm, f in todo:
            r = render_to_disk(prm, f, not args.no_downscale)
            rendered.append(r)
            bar.update(r["frames"])
    bar.close()
    trained, held = _link_real(Path(args.real), args.holdout, out) if args.real else ([], [])
    manifest = {
        "synthetic_train": [f.name for prm, f in jobs if f.parent.name == "train"],
        "synthetic_val": [f.name for prm, f in jobs if f.parent.name == "val"],
        "real_train": trained,
        "real_val": held,
        "parameters": {f.name: prm for prm, f in jobs},
        "args": vars(args),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    elapsed = time.perf_counter() - t0
    frames = sum(r["frames"] for r in rendered)
    print(f"rendered {len(rendered)} sequences ({frames} frames) in {elapsed:.0f} s"
          + (f" ({elapsed / frames:.3f} s/frame with {args.jobs} job(s))" if frames else "")
          + f"; real: {len(trained)} for training, {len(held)} held out; {out / 'manifest.json'}")
    return manifest


if __name__ == "__main__":
    main(sys.argv[1:])
