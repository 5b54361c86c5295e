"""The canonical-camera warp in torch, the twin of :func:`ddso.priors.to_canonical`.

The warp is *defined* once, in :mod:`ddso.priors` (:class:`~ddso.priors.CanonicalCamera`,
:class:`~ddso.priors.CanonicalWarp`): the data pipeline uses that numpy code directly, so training
and inference see identical images. This module executes the same plan on (B, 1, H, W) tensors
(block averaging with ``avg_pool2d``, bilinear sampling with ``grid_sample``), for batched or GPU
preprocessing; a test checks it against the numpy version.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ddso.priors import CanonicalCamera, CanonicalWarp, to_canonical

__all__ = ["CanonicalCamera", "CanonicalWarp", "to_canonical", "to_canonical_torch", "canonical_intrinsics", "flip_intrinsics"]


def to_canonical_torch(images: torch.Tensor, warp: CanonicalWarp) -> torch.Tensor:
    """(B, C, H, W) images of the warp's source camera → (B, C, h, w) canonical images (same
    arithmetic as the numpy version: ``pool_y × pool_x`` box average, then bilinear sampling with
    ``align_corners=True`` and edge (``"border"``) or zero padding)."""
    fx, fy, cx, cy, width, height = warp.source
    if images.shape[-2:] != (height, width):
        raise ValueError(f"the warp is for {width}×{height} images, got {tuple(images.shape[-2:])}")
    x = images.float()
    if warp.pool_x > 1 or warp.pool_y > 1:
        x = F.avg_pool2d(x, kernel_size=(warp.pool_y, warp.pool_x), stride=(warp.pool_y, warp.pool_x))
    hp, wp = x.shape[-2:]
    xs, ys = warp.sample_coordinates()
    gx = torch.as_tensor(2.0 * xs / max(wp - 1, 1) - 1.0, dtype=x.dtype, device=x.device)
    gy = torch.as_tensor(2.0 * ys / max(hp - 1, 1) - 1.0, dtype=x.dtype, device=x.device)
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)  # (h, w, 2) as (x, y)
    grid = grid.expand(x.shape[0], *grid.shape)
    mode = "border" if warp.canonical.padding == "edge" else "zeros"
    return F.grid_sample(x, grid, mode="bilinear", padding_mode=mode, align_corners=True)


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics of a horizontally flipped image of ``width`` pixels: the flip maps pixel
    ``u ↦ W − 1 − u`` (pixel centres at integers), so ``cx ↦ W − 1 − cx``; ``fx`` stays positive
    because the scene is mirrored too (x ↦ −x), and the motion mirrors with it
    (``T ↦ M T M``, ``M = diag(−1, 1, 1, 1)``), still a rigid motion."""
    out = np.array(K, copy=True)
    out[0, 2] = width - 1 - out[0, 2]
    return out


def canonical_intrinsics(canonical: CanonicalCamera, flipped: bool = False) -> np.ndarray:
    """3×3 intrinsics of the canonical camera (float32), for a horizontally flipped image when
    ``flipped`` (:func:`flip_intrinsics`; the canonical ``cx`` is the centre, which a flip keeps,
    but the rule is applied rather than assumed)."""
    K = canonical.K.astype(np.float32)
    return flip_intrinsics(K, canonical.width) if flipped else K
