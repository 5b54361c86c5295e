"""The two networks trained together without labels: TrajNet (relative pose) and DepthNet
(per-pixel depth), both on gray images in 0..255 units (each normalizes its input itself, so the
exported TrajNet has its normalization inside the ONNX graph).

**Which transform TrajNet outputs.** ``TrajNet(previous, current)`` (two frames stacked on the
channel axis, in temporal order) returns the 6-vector ``(rx, ry, rz, tx, ty, tz)`` of
``T_{cur,prev}``: the rigid transform that maps a point from the *previous* camera's coordinates
into the *current* camera's (ddso's pose-prior convention ``T_{t,t−1} = T_{t,w} · T_{t−1,w}⁻¹``).
The paper's ``T̂_{t→t−1}`` (eq. 2, which maps target-camera points into the source camera) is
its inverse. Training always feeds pairs in temporal order, as the tracker does at inference, so
the network never has to learn the meaning of a swapped pair.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from .geometry import pose_vec_to_mat

__all__ = ["TrajNet", "DepthNet", "disp_to_depth", "normalize_image", "IMAGE_MEAN", "IMAGE_STD"]

#: Input normalization of both networks: ``(x / 255 − IMAGE_MEAN) / IMAGE_STD``.
IMAGE_MEAN = 0.45
IMAGE_STD = 0.225


def normalize_image(x: torch.Tensor) -> torch.Tensor:
    """Images in 0..255 to the networks' input range (about zero mean, unit variance)."""
    return (x * (1.0 / 255.0) - IMAGE_MEAN) * (1.0 / IMAGE_STD)


class TrajNet(nn.Module):
    """SfMLearner-style pose CNN on two stacked gray frames.

    Seven stride-2 convolutions (16, 32, 64, 128, 256, 256, 256 channels; kernels 7, 5, 3, 3,
    3, 3, 3; ReLU), a 1×1 convolution to 6 outputs, the spatial mean, scaled by 0.01 (so that
    training starts near the identity, where the photometric loss is informative).

    Input: (B, 2, H, W), channel 0 the previous frame, channel 1 the current one, 0..255 units,
    both seen by the canonical camera. Output: (B, 6) ``(rx, ry, rz, tx, ty, tz)`` of
    ``T_{cur,prev}`` (see the module docstring).
    """

    CHANNELS = (16, 32, 64, 128, 256, 256, 256)
    KERNELS = (7, 5, 3, 3, 3, 3, 3)

    def __init__(self, channels: Sequence[int] = CHANNELS, kernels: Sequence[int] = KERNELS, output_scale: float = 0.01):
        super().__init__()
        if len(channels) != len(kernels):
            raise ValueError("channels and kernels need one entry per convolution")
        layers: list[nn.Module] = []
        c_in = 2
        for c_out, k in zip(channels, kernels):
            layers += [nn.Conv2d(c_in, c_out, k, stride=2, padding=(k - 1) // 2), nn.ReLU(inplace=True)]
            c_in = c_out
        self.encoder = nn.Sequential(*layers)
        self.head = nn.Conv2d(c_in, 6, kernel_size=1)
        self.output_scale = float(output_scale)
        for m in self.encoder:
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, 2, H, W) ``[previous, current]`` → (B, 6) pose vector of ``T_{cur,prev}``."""
        x = self.encoder(normalize_image(frames))
        return self.output_scale * self.head(x).mean(dim=(2, 3))

    def pair(self, previous: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        """``T_{cur,prev}`` as (B, 4, 4) matrices from two (B, 1, H, W) frames."""
        return pose_vec_to_mat(self(torch.cat([previous, current], dim=1)))


# ----------------------------------------------------------------------------------------------
# DepthNet
# ----------------------------------------------------------------------------------------------


class _BasicBlock(nn.Module):
    """ResNet's basic residual block: two 3×3 convolutions with batch norm."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x), inplace=True)


class ResNetEncoder(nn.Module):
    """A ResNet-18 layout (written here, randomly initialized: no downloaded weights) on one gray
    channel. Returns five feature maps at strides 2, 4, 8, 16, 32. ``width`` scales every
    channel count (1.0: ResNet-18's 64, 64, 128, 256, 512), a knob for CPU budgets."""

    def __init__(self, width: float = 1.0, blocks: Sequence[int] = (2, 2, 2, 2)):
        super().__init__()
        base = [max(8, int(round(c * width))) for c in (64, 128, 256, 512)]
        self.channels = [base[0]] + base
        self.stem = nn.Sequential(
            nn.Conv2d(1, base[0], 7, stride=2, padding=3, bias=False), nn.BatchNorm2d(base[0]), nn.ReLU(inplace=True)
        )
        stages = []
        c_in = base[0]
        for i, (c, n) in enumerate(zip(base, blocks)):
            layers = [_BasicBlock(c_in, c, stride=1 if i == 0 else 2)] + [_BasicBlock(c, c) for _ in range(n - 1)]
            stages.append(nn.Sequential(*layers))
            c_in = c
        self.stages = nn.ModuleList(stages)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f = self.stem(x)
        feats = [f]
        f = F.max_pool2d(f, 3, stride=2, padding=1)
        for stage in self.stages:
            f = stage(f)
            feats.append(f)
        return feats


def _conv3x3(c_in: int, c_out: int) -> nn.Conv2d:
    # Replicate padding: no zero border for the disparity to learn around, and (unlike
    # reflection) valid on the 1-pixel-high coarse maps of small inputs.
    return nn.Conv2d(c_in, c_out, 3, padding=1, padding_mode="replicate")


class _ConvELU(nn.Sequential):
    def __init__(self, c_in: int, c_out: int):
        super().__init__(_conv3x3(c_in, c_out), nn.ELU(inplace=True))


class DepthNet(nn.Module):
    """Single-image depth: :class:`ResNetEncoder` plus a decoder with skip connections
    (nearest upsampling, 3×3 convolutions, ELU) that predicts a disparity map at four scales.

    Input: (B, 1, H, W) gray, 0..255. Output: a list of ``num_scales`` (B, 1, H / 2^s, W / 2^s)
    maps in (0, 1) (sigmoid), finest first; :func:`disp_to_depth` turns them into depth.
    """

    DECODER_CHANNELS = (16, 32, 64, 128, 256)

    def __init__(self, width: float = 1.0, num_scales: int = 4):
        super().__init__()
        if not 1 <= num_scales <= 4:
            raise ValueError("DepthNet predicts 1 to 4 scales")
        self.num_scales = num_scales
        self.encoder = ResNetEncoder(width)
        enc = self.encoder.channels
        dec = [max(8, int(round(c * width))) for c in self.DECODER_CHANNELS]
        self.up0 = nn.ModuleList()
        self.up1 = nn.ModuleList()
        self.heads = nn.ModuleDict()
        c_in = enc[4]
        for i in range(4, -1, -1):
            self.up0.append(_ConvELU(c_in, dec[i]))
            skip = enc[i - 1] if i > 0 else 0
            self.up1.append(_ConvELU(dec[i] + skip, dec[i]))
            if i < num_scales:
                self.heads[str(i)] = _conv3x3(dec[i], 1)
            c_in = dec[i]

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        feats = self.encoder(normalize_image(image))
        x = feats[4]
        out: dict[int, torch.Tensor] = {}
        for k, i in enumerate(range(4, -1, -1)):
            x = self.up0[k](x)
            # Upsample to the skip's exact size (not ×2): widths like 208/32 = 6.5 round up.
            size = feats[i - 1].shape[-2:] if i > 0 else image.shape[-2:]
            x = F.interpolate(x, size=size, mode="nearest")
            if i > 0:
                x = torch.cat([x, feats[i - 1]], dim=1)
            x = self.up1[k](x)
            if str(i) in self.heads:
                out[i] = torch.sigmoid(self.heads[str(i)](x))
        return [out[s] for s in range(self.num_scales)]


def disp_to_depth(disp: torch.Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Sigmoid output in (0, 1) to ``(inverse depth, depth)`` with depth in
    ``[min_depth, max_depth]``: the inverse depth is affine in the sigmoid, which keeps
    gradients even across the range. The monocular scale is arbitrary; the bounds only fix the
    working range."""
    lo, hi = 1.0 / max_depth, 1.0 / min_depth
    inv = lo + (hi - lo) * disp
    return inv, 1.0 / inv
