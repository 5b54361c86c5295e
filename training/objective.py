"""One training step's forward pass: both networks on a 3-frame snippet, then every loss term.

:class:`Objective` is an ``nn.Module`` that owns TrajNet and DepthNet, so that a single
``DistributedDataParallel`` wrapper synchronizes both. For a snippet ``(I_1, I_2, I_3) =
(I_{t−1}, I_t, I_{t+1})``:

* TrajNet runs on the pairs ``(I_1, I_2)``, ``(I_2, I_3)`` (and ``(I_1, I_3)`` when ``L_p2t`` is
  on), always in temporal order, giving ``T̂_{2,1}``, ``T̂_{3,2}``, ``T̂_{3,1}``;
* DepthNet runs on all three frames (``D̂_2`` for ``L_c``, ``D̂_1, D̂_3`` for ``L_da``, ``D̂_1``
  for ``L_p2t``);
* ``L_c`` warps ``I_1`` with ``T_{1,2} = T̂_{2,1}⁻¹`` and ``I_3`` with ``T̂_{3,2}`` into view 2,
  both with ``D̂_2``, at every scale (coarse disparities are upsampled to the input size first,
  as in Monodepth2, so all scales compare full-resolution images); ``L_smooth`` on every frame's
  disparity at every scale (weighted ``1/2^s``); ``L_da`` both directions and ``L_p2t`` at the
  finest scale. Terms with weight 0 are not computed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from .geometry import invert_pose, pose_vec_to_mat
from .losses import (
    LossWeights,
    compose,
    depth_alignment_loss,
    downsample_like,
    pose_to_trajectory_loss,
    smoothness_loss,
    total_loss,
    view_reconstruction_loss,
)
from .models import DepthNet, TrajNet, disp_to_depth

__all__ = ["ObjectiveConfig", "Objective"]


@dataclass
class ObjectiveConfig:
    """What the objective computes (see the module docstring)."""

    weights: LossWeights = field(default_factory=LossWeights)
    num_scales: int = 4
    min_depth: float = 0.1
    max_depth: float = 100.0
    combine: Literal["sum", "min"] = "sum"
    normalized_depth_alignment: bool = True


class Objective(nn.Module):
    """TrajNet + DepthNet + the losses of eq. 1. ``forward(frames, K, valid)`` returns a dict of
    scalar tensors: ``"loss"`` (eq. 1) and each term (``"photometric"``, ``"smooth"``,
    ``"depth_alignment"``, ``"pose_to_trajectory"``), plus detached diagnostics
    (``"translation"``: mean |t| of ``T̂_{2,1}``, ``"rotation"``: mean angle in radians)."""

    def __init__(self, trajnet: TrajNet, depthnet: DepthNet, config: ObjectiveConfig | None = None):
        super().__init__()
        self.trajnet = trajnet
        self.depthnet = depthnet
        self.config = config or ObjectiveConfig()
        if self.depthnet.num_scales < self.config.num_scales:
            raise ValueError("DepthNet predicts fewer scales than the objective uses")

    def forward(
        self,
        frames: torch.Tensor,
        K: torch.Tensor,
        valid: torch.Tensor | None = None,
        inputs: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """``frames``: (B, 3, H, W) snippet ``(I_{t−1}, I_t, I_{t+1})`` in 0..255, compared by the
        losses; ``K``: (B, 3, 3) intrinsics of those images; ``valid``: optional (B, 3, H, W) mask
        of real (not padded) pixels; ``inputs``: optional frames for the networks instead of
        ``frames`` (the same images with per-frame gains, see :class:`training.data.Augmentation`)."""
        cfg, w = self.config, self.config.weights
        b, _, h, width = frames.shape
        net_in = frames if inputs is None else inputs
        n1, n2, n3 = net_in[:, 0:1], net_in[:, 1:2], net_in[:, 2:3]
        i1, i2, i3 = frames[:, 0:1], frames[:, 1:2], frames[:, 2:3]
        v1, v2, v3 = (valid[:, 0:1], valid[:, 1:2], valid[:, 2:3]) if valid is not None else (None, None, None)
        use_p2t = w.pose_to_trajectory > 0

        # All TrajNet pairs in one batch: (I1, I2), (I2, I3) [, (I1, I3)].
        pairs = [torch.cat([n1, n2], 1), torch.cat([n2, n3], 1)] + ([torch.cat([n1, n3], 1)] if use_p2t else [])
        poses = pose_vec_to_mat(self.trajnet(torch.cat(pairs, 0))).split(b)
        T21, T32 = poses[0], poses[1]

        disps = self.depthnet(torch.cat([n1, n2, n3], 0))  # per scale, (3B, 1, h_s, w_s)
        images = torch.cat([i1, i2, i3], 0) / 255.0
        t1, t2, t3 = i1 / 255.0, i2 / 255.0, i3 / 255.0
        T12 = invert_pose(T21)

        photometric = frames.new_zeros(())
        smooth = frames.new_zeros(())
        depth0 = None
        for s in range(cfg.num_scales):
            disp_s = disps[s]
            full = F.interpolate(disp_s, size=(h, width), mode="bilinear", align_corners=False) if s else disp_s
            _, depth = disp_to_depth(full, cfg.min_depth, cfg.max_depth)
            d1, d2, d3 = depth.split(b)
            if s == 0:
                depth0 = (d1, d2, d3)
            photometric = photometric + view_reconstruction_loss(
                t2, [t1, t3], d2, [T12, T32], K, target_valid=v2, source_valid=[v1, v3],
                ssim_weight=w.ssim, combine=cfg.combine,
            )
            if w.smooth > 0:
                inv, _ = disp_to_depth(disp_s, cfg.min_depth, cfg.max_depth)
                smooth = smooth + smoothness_loss(inv, downsample_like(images, inv)) / (2**s)
        terms: dict[str, torch.Tensor] = {
            "photometric": photometric / cfg.num_scales,
            "smooth": smooth / cfg.num_scales,
        }
        d1, d2, d3 = depth0  # type: ignore[misc]
        if w.depth_alignment > 0:
            terms["depth_alignment"] = depth_alignment_loss(
                d2, d1, T12, K, v2, v1, normalized=cfg.normalized_depth_alignment
            ) + depth_alignment_loss(d2, d3, T32, K, v2, v3, normalized=cfg.normalized_depth_alignment)
        if use_p2t:
            T31 = poses[2]
            terms["pose_to_trajectory"] = pose_to_trajectory_loss(t3, d1, T31, compose(T32, T21), K, v1, v3)
        terms["loss"] = total_loss(terms, w)
        with torch.no_grad():
            terms["translation"] = T21[:, :3, 3].norm(dim=1).mean()
            cos = ((T21[:, 0, 0] + T21[:, 1, 1] + T21[:, 2, 2] - 1) * 0.5).clamp(-1, 1)
            terms["rotation"] = torch.arccos(cos).mean()
        return terms
