"""Training data: 3-frame snippets ``(I_{t−1}, I_t, I_{t+1})`` seen by the canonical camera.

Sources are KITTI-layout folders (``calib.txt``, ``times.txt``, ``image_0/``; optional
``poses.txt`` for validation): the real sequences in ``../shared/data`` and synthetic sequences
rendered to disk by ``training/make_dataset.py``, or :class:`~ddso.datasets.synthetic.SyntheticSequence`
objects in memory (tests, smoke runs). Each sequence is warped once, when loaded, onto the
canonical camera with :func:`ddso.priors.to_canonical` (the very function the inference prior
uses) and kept in memory as float16, with its padding mask and canonical intrinsics; a snippet is
then a cheap slice.

Augmentation (:class:`Augmentation`), drawn per sample from a seeded generator (reproducible,
independent of the number of processes):

* brightness and contrast jitter, the same for the three frames (the photometric loss compares
  them);
* a horizontal flip of the whole snippet, with the intrinsics flipped (``cx ↦ W − 1 − cx``); the
  motion mirrors with it, which is still a rigid motion;
* optionally a small *independent* gain per frame on the networks' inputs only (``frame_gain``):
  the losses still compare the consistently jittered frames, so TrajNet learns to ignore
  exposure changes between frames without corrupting ``L_c``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from ddso.datasets import KittiOdometry
from ddso.priors import CanonicalCamera, CanonicalWarp, to_canonical

from .canonical import canonical_intrinsics

__all__ = [
    "SequenceData",
    "Augmentation",
    "SnippetDataset",
    "discover_sequences",
    "load_sequence",
    "from_synthetic",
    "collate",
]


@dataclass
class SequenceData:
    """One sequence on the canonical camera: ``images`` (N, H, W) float16 in 0..255, ``valid``
    (H, W) bool (False on padding), ``poses`` (N, 4, 4) camera-to-world ground truth or ``None``,
    ``timestamps`` (N,), and the source camera's warp."""

    name: str
    images: np.ndarray
    valid: np.ndarray
    timestamps: np.ndarray
    poses: np.ndarray | None
    warp: CanonicalWarp

    def __len__(self) -> int:
        return len(self.images)


def _is_sequence_dir(p: Path) -> bool:
    return (p / "calib.txt").is_file() and (p / "times.txt").is_file() and (p / "image_0").is_dir()


def discover_sequences(paths: Iterable[str | Path], exclude: Sequence[str] = ()) -> list[Path]:
    """KITTI-layout sequence folders in ``paths``: each path is a sequence itself or a folder
    searched recursively (following symbolic links) for sequences. Folders whose name is in
    ``exclude`` (or that match it as a glob pattern) are skipped. Sorted, without duplicates."""
    found: dict[Path, None] = {}
    for root in paths:
        root = Path(root)
        if not root.exists():
            raise FileNotFoundError(f"training data not found: {root}")
        stack = [root]
        while stack:
            p = stack.pop()
            if any(p.match(pattern) or p.name == pattern for pattern in exclude):
                continue
            if _is_sequence_dir(p):
                found[p] = None
                continue
            if p.is_dir():
                stack.extend(sorted((c for c in p.iterdir() if c.is_dir()), reverse=True))
    return sorted(found)


def _warp_all(images: Iterable[np.ndarray], warp: CanonicalWarp, n: int, progress: str | None) -> np.ndarray:
    out = np.empty((n, warp.canonical.height, warp.canonical.width), dtype=np.float16)
    it = enumerate(images)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=n, desc=progress, unit="frame", leave=False)
    for i, image in it:
        out[i] = to_canonical(image, warp)
    return out


def load_sequence(
    path: str | Path,
    canonical: CanonicalCamera,
    max_frames: int | None = None,
    progress: bool = False,
) -> SequenceData:
    """Read a KITTI-layout folder (whole images, no pyramid crop: the canonical warp takes any
    size) and warp it onto the canonical camera."""
    ds = KittiOdometry(path, crop=False)
    n = len(ds) if max_frames is None else min(len(ds), int(max_frames))
    warp = CanonicalWarp.plan(ds.camera, canonical)
    images = _warp_all((ds[i].image for i in range(n)), warp, n, ds.name if progress else None)
    poses = ds.groundtruth.poses[:n].copy() if ds.groundtruth is not None else None
    return SequenceData(ds.name, images, warp.valid_mask(), ds.timestamps[:n].copy(), poses, warp)


def from_synthetic(seq, canonical: CanonicalCamera) -> SequenceData:
    """A :class:`~ddso.datasets.synthetic.SyntheticSequence` (in memory) on the canonical camera."""
    warp = CanonicalWarp.plan(seq.camera, canonical)
    images = _warp_all(iter(seq.images), warp, len(seq.images), None)
    return SequenceData(seq.name, images, warp.valid_mask(), np.asarray(seq.timestamps).copy(),
                        np.asarray(seq.poses).copy(), warp)


@dataclass
class Augmentation:
    """Photometric and flip augmentation (see the module docstring). Zero turns a part off."""

    brightness: float = 0.2  # multiplicative, uniform in [1 − b, 1 + b]
    contrast: float = 0.2  # about the snippet's mean, uniform in [1 − c, 1 + c]
    flip_prob: float = 0.5
    frame_gain: float = 0.05  # per-frame input gain, uniform in [1 − g, 1 + g] (inputs only)

    def __call__(self, frames: np.ndarray, valid: np.ndarray, flipped: bool, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """``frames`` (3, H, W) float32 → ``(loss_frames, net_frames, valid, flipped)``."""
        if self.flip_prob > 0 and rng.random() < self.flip_prob:
            frames = frames[:, :, ::-1]
            valid = valid[:, :, ::-1]
            flipped = not flipped
        c = 1.0 + rng.uniform(-self.contrast, self.contrast) if self.contrast > 0 else 1.0
        b = 1.0 + rng.uniform(-self.brightness, self.brightness) if self.brightness > 0 else 1.0
        if c != 1.0 or b != 1.0:
            mean = float(frames[valid].mean()) if valid.any() else 127.5
            frames = np.clip(((frames - mean) * c + mean) * b, 0.0, 255.0)
        net = frames
        if self.frame_gain > 0:
            gains = 1.0 + rng.uniform(-self.frame_gain, self.frame_gain, size=(3, 1, 1))
            net = np.clip(frames * gains, 0.0, 255.0)
        return np.ascontiguousarray(frames, dtype=np.float32), np.ascontiguousarray(net, dtype=np.float32), np.ascontiguousarray(valid), flipped


class SnippetDataset(torch.utils.data.Dataset):
    """All 3-frame snippets of some sequences. Item ``i`` is a dict of float32 tensors:
    ``frames`` (3, H, W) (for the losses), ``inputs`` (3, H, W) (for the networks; equal to
    ``frames`` without per-frame gains), ``valid`` (3, H, W) and ``K`` (3, 3).

    ``stride`` spaces a snippet's frames (1: consecutive). Augmentation draws from a generator
    seeded by ``(seed, epoch, i)``: call :meth:`set_epoch` to change the draws per epoch.
    """

    def __init__(self, sequences: Sequence[SequenceData], augment: Augmentation | None = None, seed: int = 0, stride: int = 1):
        if not sequences:
            raise ValueError("no sequences to train on")
        self.sequences = list(sequences)
        canon = {s.warp.canonical for s in self.sequences}
        if len(canon) != 1:
            raise ValueError(f"all sequences must use one canonical camera, got {canon}")
        self.canonical = canon.pop()
        self.augment = augment
        self.seed = int(seed)
        self.stride = int(stride)
        self.epoch = 0
        self.index = np.array(
            [(k, c) for k, s in enumerate(self.sequences) for c in range(self.stride, len(s) - self.stride)],
            dtype=np.int64,
        ).reshape(-1, 2)
        if len(self.index) == 0:
            raise ValueError("the sequences are too short for 3-frame snippets")

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        k, c = self.index[int(i)]
        seq = self.sequences[k]
        s = self.stride
        frames = seq.images[c - s : c + s + 1 : s].astype(np.float32)
        valid = np.broadcast_to(seq.valid, frames.shape)
        net = frames
        flipped = False
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, int(i)])
            frames, net, valid, flipped = self.augment(frames, valid, flipped, rng)
        return {
            "frames": torch.from_numpy(np.ascontiguousarray(frames)),
            "inputs": torch.from_numpy(np.ascontiguousarray(net)),
            "valid": torch.from_numpy(np.ascontiguousarray(valid, dtype=np.float32)),
            "K": torch.from_numpy(canonical_intrinsics(self.canonical, flipped)),
        }


def collate(samples: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack a list of items into a batch."""
    return {key: torch.stack([s[key] for s in samples]) for key in samples[0]}


def total_frames(sequences: Sequence[SequenceData]) -> int:
    return int(sum(len(s) for s in sequences))


def describe(sequences: Sequence[SequenceData]) -> str:
    """One line per sequence: name, frames, coverage of the canonical window."""
    lines = []
    for s in sequences:
        fx, fy, cx, cy, w, h = s.warp.source
        lines.append(f"  {s.name}: {len(s)} frames, {w}×{h} f={fx:.1f}, canonical coverage {s.warp.coverage():.0%}")
    return "\n".join(lines)
