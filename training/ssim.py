"""Structural similarity (SSIM, Wang et al. 2004) as a per-pixel map, for the photometric loss.

Local statistics come from a small box window (3×3 by default, the common choice for
unsupervised depth and pose: the loss should react to fine misalignments), with reflection
padding so that border pixels have full windows.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["ssim", "SSIM_C1", "SSIM_C2"]

#: Stabilizing constants for images in [0, 1]: (0.01 · L)² and (0.03 · L)² with L = 1.
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def ssim(x: torch.Tensor, y: torch.Tensor, window: int = 3, c1: float = SSIM_C1, c2: float = SSIM_C2) -> torch.Tensor:
    """Per-pixel SSIM of two (B, C, H, W) images in [0, 1]: a (B, C, H, W) map in [−1, 1],
    exactly 1 where the images agree.

    ``SSIM = (2 μx μy + c1)(2 σxy + c2) / ((μx² + μy² + c1)(σx² + σy² + c2))`` with means,
    variances and covariance over a ``window × window`` box.
    """
    if x.shape != y.shape:
        raise ValueError(f"ssim needs images of the same shape, got {tuple(x.shape)} and {tuple(y.shape)}")
    pad = window // 2
    x = F.pad(x, (pad, pad, pad, pad), mode="reflect")
    y = F.pad(y, (pad, pad, pad, pad), mode="reflect")
    mu_x = F.avg_pool2d(x, window, stride=1)
    mu_y = F.avg_pool2d(y, window, stride=1)
    sigma_x = F.avg_pool2d(x * x, window, stride=1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(y * y, window, stride=1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(x * y, window, stride=1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    den = (mu_x * mu_x + mu_y * mu_y + c1) * (sigma_x + sigma_y + c2)
    return (num / den).clamp(-1.0, 1.0)
