"""Train TrajNet and DepthNet without labels: ``python -m training.train``.

Examples::

    # CPU smoke run on in-memory synthetic sequences
    python -m training.train --synthetic 4 --height 64 --width 208 --iterations 50 --out runs/smoke

    # real and rendered KITTI-layout sequences, a held-out sequence with ground truth
    python -m training.train --data runs/dataset ../shared/data --val ../shared/data/kitti00-0000-0159 \
        --height 64 --width 208 --iterations 12000 --max-minutes 60 --resume --out runs/shipped

    # several processes (CPU: gloo; GPUs: nccl, one per process)
    torchrun --standalone --nproc_per_node 4 -m training.train --data ... --out runs/ddp

The run folder (``--out``) gets ``config.json``, ``metrics.csv`` (the loss terms every
``--log-every`` iterations, averaged over processes), ``validation.csv`` (per held-out sequence:
``t_err``, ``r_err``, per-frame rotation error, ...), and ``checkpoints/last.pt`` (plus a snapshot
every ``--snapshot-every``). ``--resume`` continues from ``last.pt`` (or a given checkpoint); with
``--max-minutes`` a run stops cleanly after that much wall time (and on SIGINT/SIGTERM), so long
trainings can run in resumable chunks. ``--iterations`` is the total, counted across resumes.

A sequence given to ``--val`` is never trained on, even when it also lies under ``--data``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.distributed as dist

from ddso.priors import CanonicalCamera

from .data import Augmentation, SequenceData, SnippetDataset, collate, describe, discover_sequences, from_synthetic, load_sequence
from .losses import LossWeights
from .models import DepthNet, TrajNet
from .objective import Objective, ObjectiveConfig
from .validation import evaluate_sequences

__all__ = ["build_parser", "main", "train", "load_checkpoint", "build_models"]

#: Arguments that define the networks or the canonical camera: a resumed run must keep them.
STRUCTURAL = ("height", "width", "focal_fraction", "padding", "depth_width", "num_scales")

#: Seeds of the in-memory synthetic sequences: training from 1000 on (as training/make_dataset.py),
#: held-out validation from 100 on, so that tests and evaluations can use low seeds freely.
SYNTHETIC_TRAIN_SEED = 1000
SYNTHETIC_VAL_SEED = 100

METRIC_KEYS = ("loss", "photometric", "smooth", "depth_alignment", "pose_to_trajectory", "translation", "rotation")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.train", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = p.add_argument_group("data")
    g.add_argument("--data", nargs="*", default=[], metavar="PATH",
                   help="KITTI-layout sequence folders, or folders searched recursively for them")
    g.add_argument("--exclude", nargs="*", default=[], metavar="NAME", help="sequence folder names (or globs) not to train on")
    g.add_argument("--synthetic", type=int, default=0, metavar="N",
                   help=f"also train on N synthetic sequences rendered in memory (seeds {SYNTHETIC_TRAIN_SEED}+; for smoke runs)")
    g.add_argument("--synthetic-frames", type=int, default=24, help="frames per in-memory synthetic sequence")
    g.add_argument("--synthetic-size", type=int, nargs=2, default=[320, 96], metavar=("W", "H"),
                   help="render size of in-memory synthetic sequences")
    g.add_argument("--max-frames", type=int, default=None, help="at most this many frames per training sequence")
    g.add_argument("--stride", type=int, default=1, help="frame spacing within a snippet")
    g.add_argument("--val", nargs="*", default=[], metavar="PATH", help="held-out sequences with ground truth (poses.txt)")
    g.add_argument("--val-synthetic", type=int, default=0, metavar="N",
                   help=f"also validate on N held-out synthetic sequences rendered in memory (seeds {SYNTHETIC_VAL_SEED}+)")
    g.add_argument("--val-frames", type=int, default=None, help="at most this many frames per validation sequence")
    g.add_argument("--val-every", type=int, default=1000, help="validate every N iterations (and at the end); 0: only at the end")

    g = p.add_argument_group("canonical camera")
    g.add_argument("--height", type=int, default=128, help="network input height (the paper's 128)")
    g.add_argument("--width", type=int, default=416, help="network input width (the paper's 416)")
    g.add_argument("--focal-fraction", type=float, default=0.6, help="canonical focal length / width")
    g.add_argument("--padding", choices=("edge", "zero"), default="edge", help="padding where a camera does not cover the window")

    g = p.add_argument_group("optimization")
    g.add_argument("--iterations", type=int, default=1000, help="total iterations (across resumes)")
    g.add_argument("--batch-size", type=int, default=8, help="snippets per iteration and process")
    g.add_argument("--lr", type=float, default=2e-4)
    g.add_argument("--beta1", type=float, default=0.9)
    g.add_argument("--beta2", type=float, default=0.999)
    g.add_argument("--seed", type=int, default=0)

    g = p.add_argument_group("loss (eq. 1: L_c + alpha L_smooth + beta L_da + gamma L_p2t)")
    g.add_argument("--alpha", type=float, default=0.5, help="smoothness weight")
    g.add_argument("--beta", type=float, default=0.5, help="depth-alignment weight")
    g.add_argument("--gamma", type=float, default=0.5, help="pose-to-trajectory weight")
    g.add_argument("--delta", type=float, default=0.85, help="SSIM weight delta_1 in L_c")
    g.add_argument("--combine", choices=("sum", "min"), default="sum", help="L_c over both directions: eq. 5's sum, or per-pixel min")
    g.add_argument("--num-scales", type=int, default=4, help="DepthNet scales used by the losses")
    g.add_argument("--min-depth", type=float, default=0.1)
    g.add_argument("--max-depth", type=float, default=100.0)
    g.add_argument("--plain-depth-alignment", action="store_true", help="L_da as a plain L1 of depths (eq. 7 literally)")
    g.add_argument("--depth-width", type=float, default=1.0, help="DepthNet channel multiplier (1: ResNet-18)")

    g = p.add_argument_group("augmentation")
    g.add_argument("--no-augment", action="store_true")
    g.add_argument("--brightness", type=float, default=0.2)
    g.add_argument("--contrast", type=float, default=0.2)
    g.add_argument("--flip-prob", type=float, default=0.5)
    g.add_argument("--frame-gain", type=float, default=0.05, help="per-frame gain on the network inputs only")

    g = p.add_argument_group("run")
    g.add_argument("--out", default="runs/trajnet", help="run folder")
    g.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CHECKPOINT",
                   help="continue from CHECKPOINT, or (no value) from OUT/checkpoints/last.pt when it exists")
    g.add_argument("--max-minutes", type=float, default=None, help="stop (with a checkpoint) after this much wall time")
    g.add_argument("--checkpoint-every", type=int, default=250)
    g.add_argument("--snapshot-every", type=int, default=2000, help="keep a numbered checkpoint every N iterations (0: never)")
    g.add_argument("--log-every", type=int, default=10)
    g.add_argument("--threads", type=int, default=None, help="torch intra-op threads per process")
    g.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    g.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


# ----------------------------------------------------------------------------------------------
# Distributed helpers
# ----------------------------------------------------------------------------------------------


class _Dist:
    """The process group, when started by torchrun (WORLD_SIZE > 1)."""

    def __init__(self, device_arg: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        cuda = torch.cuda.is_available() and device_arg != "cpu"
        if device_arg.startswith("cuda") and not torch.cuda.is_available():
            raise SystemExit("--device cuda asked for, but torch sees no GPU")
        if cuda:
            index = self.local_rank if self.world > 1 or device_arg in ("auto", "cuda") else int(device_arg.split(":")[1])
            self.device = torch.device("cuda", index)
            torch.cuda.set_device(self.device)
        else:
            self.device = torch.device("cpu")
        if self.world > 1:
            dist.init_process_group(backend="nccl" if cuda else "gloo")

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        if not self.enabled:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return {k: float(v) / self.world for k, v in zip(keys, t.tolist())}

    def any(self, flag: bool) -> bool:
        """True on every process when ``flag`` is true on one (for a common stop)."""
        if not self.enabled:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()


# ----------------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------------


def canonical_from_args(args: argparse.Namespace | dict) -> CanonicalCamera:
    a = args if isinstance(args, dict) else vars(args)
    return CanonicalCamera(int(a["width"]), int(a["height"]), float(a["focal_fraction"]), a["padding"])


def build_models(args: argparse.Namespace | dict) -> tuple[TrajNet, DepthNet]:
    """Fresh TrajNet and DepthNet for a run's (or a checkpoint's) configuration."""
    a = args if isinstance(args, dict) else vars(args)
    return TrajNet(), DepthNet(width=float(a["depth_width"]), num_scales=int(a["num_scales"]))


def objective_config(args: argparse.Namespace) -> ObjectiveConfig:
    return ObjectiveConfig(
        weights=LossWeights(smooth=args.alpha, depth_alignment=args.beta, pose_to_trajectory=args.gamma, ssim=args.delta),
        num_scales=args.num_scales,
        min_depth=args.min_depth,
        max_depth=args.max_depth,
        combine=args.combine,
        normalized_depth_alignment=not args.plain_depth_alignment,
    )


def _render_synthetic(n: int, first_seed: int, frames: int, size: Sequence[int], canonical: CanonicalCamera) -> list[SequenceData]:
    from ddso.datasets.synthetic import render_sequence

    out = []
    for k in range(n):
        seed = first_seed + k
        kind = "driving" if k % 2 == 0 else "room"
        seq = render_sequence(kind, n_frames=frames, width=int(size[0]), height=int(size[1]), seed=seed,
                              winding=(k % 4 == 0), exposure_drift=0.05, noise_sigma=1.0)
        out.append(from_synthetic(seq, canonical))
    return out


def load_data(args: argparse.Namespace, canonical: CanonicalCamera, verbose: bool) -> tuple[list[SequenceData], list[SequenceData]]:
    """Training and validation sequences on the canonical camera."""
    val_paths = discover_sequences(args.val) if args.val else []
    val_names = {p.resolve() for p in val_paths}
    train_paths = [p for p in discover_sequences(args.data, exclude=args.exclude) if p.resolve() not in val_names]
    train = [load_sequence(p, canonical, args.max_frames, progress=verbose) for p in train_paths]
    if args.synthetic:
        train += _render_synthetic(args.synthetic, SYNTHETIC_TRAIN_SEED, args.synthetic_frames, args.synthetic_size, canonical)
    val = [load_sequence(p, canonical, args.val_frames, progress=verbose) for p in val_paths]
    if args.val_synthetic:
        val += _render_synthetic(args.val_synthetic, SYNTHETIC_VAL_SEED, args.val_frames or args.synthetic_frames,
                                 args.synthetic_size, canonical)
    val = [v for v in val if v.poses is not None]
    if not train:
        raise SystemExit("no training data: give --data PATH... and/or --synthetic N")
    return train, val


class _ResumableSampler(torch.utils.data.Sampler):
    """An epoch of a :class:`DistributedSampler`, starting ``start`` samples in (to resume
    mid-epoch without loading the skipped samples)."""

    def __init__(self, sampler: torch.utils.data.distributed.DistributedSampler, start: int = 0):
        self.sampler = sampler
        self.start = start

    def __iter__(self):
        return iter(list(self.sampler)[self.start:])

    def __len__(self) -> int:
        return max(0, len(self.sampler) - self.start)


def _save(path: Path, state: dict[str, Any]) -> None:
    """Atomic save: a chunk boundary (or a kill) never leaves half a checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint written by this script: ``trajnet``, ``depthnet``, ``optimizer`` state dicts,
    ``iteration``, ``config`` (the run's arguments) and ``canonical``."""
    return torch.load(Path(path), map_location="cpu", weights_only=False)


def _append_csv(path: Path, row: dict[str, Any], fields: Sequence[str]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


# ----------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Run (or continue) a training; returns a summary dict (also in ``OUT/summary.json``)."""
    ctx = _Dist(args.device)
    try:
        return _train(args, ctx)
    finally:
        ctx.close()


def _train(args: argparse.Namespace, ctx: _Dist) -> dict[str, Any]:
    if args.threads:
        torch.set_num_threads(int(args.threads))
    out = Path(args.out)
    ckpt_dir = out / "checkpoints"
    if ctx.main:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    log = print if ctx.main else (lambda *a, **k: None)

    resume_path: Path | None = None
    if args.resume == "auto":
        if (ckpt_dir / "last.pt").exists():
            resume_path = ckpt_dir / "last.pt"
        else:
            log(f"--resume: no {ckpt_dir / 'last.pt'} yet, starting a new run")
    elif args.resume:
        resume_path = Path(args.resume)
    state = load_checkpoint(resume_path) if resume_path else None
    if state is not None:
        old = state["config"]
        changed = [k for k in STRUCTURAL if k in old and old[k] != getattr(args, k)]
        if changed:
            raise SystemExit(f"cannot resume {resume_path}: {', '.join(f'{k} {old[k]} → {getattr(args, k)}' for k in changed)}")

    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    canonical = canonical_from_args(args)
    t0 = time.perf_counter()
    train_seqs, val_seqs = load_data(args, canonical, verbose=ctx.main and not args.no_progress)
    log(f"training on {len(train_seqs)} sequences ({sum(len(s) for s in train_seqs)} frames), "
        f"validating on {len(val_seqs)}; canonical {canonical.width}×{canonical.height} f={canonical.focal:g} "
        f"({time.perf_counter() - t0:.1f} s to load)")
    if ctx.main and len(train_seqs) <= 40:
        log(describe(train_seqs))
    augment = None if args.no_augment else Augmentation(args.brightness, args.contrast, args.flip_prob, args.frame_gain)
    dataset = SnippetDataset(train_seqs, augment, seed=args.seed, stride=args.stride)

    trajnet, depthnet = build_models(args)
    objective = Objective(trajnet, depthnet, objective_config(args)).to(ctx.device)
    optimizer = torch.optim.Adam(objective.parameters(), lr=args.lr, betas=(args.beta1, args.beta2))
    iteration = 0
    if state is not None:
        trajnet.load_state_dict(state["trajnet"])
        depthnet.load_state_dict(state["depthnet"])
        optimizer.load_state_dict(state["optimizer"])
        for group in optimizer.param_groups:  # the command line's rate wins over the checkpoint's
            group["lr"] = args.lr
            group["betas"] = (args.beta1, args.beta2)
        iteration = int(state["iteration"])
        log(f"resumed from {resume_path} at iteration {iteration}")
    model: torch.nn.Module = objective
    if ctx.enabled:
        model = torch.nn.parallel.DistributedDataParallel(
            objective, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None
        )

    sampler = torch.utils.data.distributed.DistributedSampler(
        dataset, num_replicas=ctx.world, rank=ctx.rank, shuffle=True, seed=args.seed, drop_last=True
    )
    steps_per_epoch = len(sampler) // args.batch_size
    if steps_per_epoch == 0:
        raise SystemExit(f"{len(dataset)} snippets are too few for batches of {args.batch_size} on {ctx.world} processes")

    config = dict(vars(args))
    config.update(world_size=ctx.world, canonical=asdict(canonical), objective=asdict(objective.config))
    if ctx.main:
        (out / "config.json").write_text(json.dumps(config, indent=2, default=str) + "\n")

    def checkpoint(name: str = "last.pt") -> None:
        if ctx.main:
            _save(ckpt_dir / name, {
                "trajnet": trajnet.state_dict(),
                "depthnet": depthnet.state_dict(),
                "optimizer": optimizer.state_dict(),
                "iteration": iteration,
                "config": {k: v for k, v in vars(args).items()},
                "canonical": asdict(canonical),
                "world_size": ctx.world,
                "training_sequences": [s.name for s in train_seqs],
            })

    def validate() -> list[dict[str, Any]]:
        if not (ctx.main and val_seqs):
            return []
        results = evaluate_sequences(trajnet, val_seqs, device=ctx.device)
        fields = ["iteration", "sequence", "frames", "t_err", "r_err", "rot_err_deg", "rot_err_median_deg",
                  "rot_gt_deg", "dir_err_deg", "scale_cv"]
        for r in results:
            _append_csv(out / "validation.csv", dict(r, iteration=iteration), fields)
        text = "; ".join(f"{r['sequence']}: t_err {r['t_err']:.1f}% r_err {r['r_err']:.2f}°/100m rot {r['rot_err_deg']:.3f}°"
                         for r in results)
        log(f"[validation @ {iteration}] {text}")
        return results

    stop = {"flag": False}

    def on_signal(signum, frame):  # finish the step, checkpoint, exit
        stop["flag"] = True

    # Every process catches the signals (torchrun forwards them to all): the flag is shared by
    # ctx.any() below, so all ranks leave the loop at the same step and none hangs in a collective.
    old_handlers = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old_handlers[sig] = signal.signal(sig, on_signal)
        except ValueError:  # not the main thread (e.g. called from a test runner thread)
            pass

    bar = None
    if ctx.main and not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.iterations, initial=iteration, desc="training", unit="it", dynamic_ncols=True)
    start_time = time.perf_counter()
    start_iteration = iteration
    last_log_time, last_log_it = start_time, iteration
    sums: dict[str, float] = {}
    count = 0
    results: list[dict[str, Any]] = []
    reason = "iterations"
    model.train()
    try:
        while iteration < args.iterations:
            epoch, offset = divmod(iteration, steps_per_epoch)
            sampler.set_epoch(epoch)
            dataset.set_epoch(epoch)
            loader = torch.utils.data.DataLoader(
                dataset, batch_size=args.batch_size, sampler=_ResumableSampler(sampler, offset * args.batch_size),
                drop_last=True, collate_fn=collate, num_workers=args.workers,
            )
            for batch in loader:
                frames = batch["frames"].to(ctx.device, non_blocking=True)
                inputs = batch["inputs"].to(ctx.device, non_blocking=True)
                terms = model(frames, batch["K"].to(ctx.device), batch["valid"].to(ctx.device), inputs)
                optimizer.zero_grad(set_to_none=True)
                terms["loss"].backward()
                optimizer.step()
                iteration += 1
                for k in METRIC_KEYS:
                    if k in terms:
                        sums[k] = sums.get(k, 0.0) + float(terms[k].detach())
                count += 1
                if not math.isfinite(float(terms["loss"].detach())):
                    raise FloatingPointError(f"the loss is not finite at iteration {iteration}")
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{float(terms['loss'].detach()):.4f}")
                if iteration % args.log_every == 0 or iteration == args.iterations:
                    means = ctx.mean({k: v / count for k, v in sums.items()})
                    now = time.perf_counter()
                    sec_per_it = (now - last_log_time) / max(iteration - last_log_it, 1)
                    last_log_time, last_log_it = now, iteration
                    if ctx.main:
                        row = dict(means, iteration=iteration, epoch=epoch, lr=optimizer.param_groups[0]["lr"],
                                   sec_per_it=sec_per_it, elapsed=now - start_time)
                        _append_csv(out / "metrics.csv", row, ["iteration", "epoch", *METRIC_KEYS, "lr", "sec_per_it", "elapsed"])
                    sums, count = {}, 0
                if iteration % args.checkpoint_every == 0:
                    checkpoint()
                if args.snapshot_every and iteration % args.snapshot_every == 0:
                    checkpoint(f"iter_{iteration:07d}.pt")
                if args.val_every and iteration % args.val_every == 0 and iteration < args.iterations:
                    results = validate()
                    ctx.barrier()
                out_of_time = args.max_minutes is not None and (time.perf_counter() - start_time) > 60 * args.max_minutes
                if ctx.any(stop["flag"] or out_of_time):
                    reason = "signal" if stop["flag"] else "time limit"
                    break
                if iteration >= args.iterations:
                    break
            if reason != "iterations":
                break
    finally:
        if bar is not None:
            bar.close()
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
    checkpoint()
    if iteration >= args.iterations:
        results = validate()
    ctx.barrier()
    elapsed = time.perf_counter() - start_time
    done = iteration - start_iteration
    summary = {
        "iteration": iteration,
        "finished": iteration >= args.iterations,
        "stopped_by": reason,
        "iterations_this_run": done,
        "seconds": elapsed,
        "sec_per_it": elapsed / done if done else None,
        "world_size": ctx.world,
        "checkpoint": str(ckpt_dir / "last.pt"),
        "validation": results,
    }
    if ctx.main:
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
        log(f"stopped at iteration {iteration}/{args.iterations} ({reason}); {done} iterations in {elapsed:.0f} s"
            + (f" ({elapsed / done:.2f} s/it)" if done else "") + f"; checkpoint {ckpt_dir / 'last.pt'}")
    return summary


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    return train(args)


if __name__ == "__main__":
    main(sys.argv[1:])
