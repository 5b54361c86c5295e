"""The unsupervised losses of the seed paper (section III-A, eq. 1-11), one function each.

Notation: a 3-frame snippet ``(I_{t−1}, I_t, I_{t+1})`` = ``(I_1, I_2, I_3)``; the target view is
``I_t``; ``T_{b,a}`` maps camera-a points into camera b (see :mod:`training.geometry`). Images are
in [0, 1]; depth maps are z-depth, (B, 1, H, W). Masks are float (B, 1, H, W) in {0, 1} and mark
the pixels a loss may use (the canonical camera's padding and samples that fall off the source
image are excluded). Every loss is a masked mean over pixels, so it does not depend on the image
size.

- :func:`photometric_error`: eq. 3's per-pixel error ``δ₁ (1 − SSIM)/2 + (1 − δ₁) |I − Î|``.
- :func:`view_reconstruction_loss`: ``L_c`` (eq. 3-5): both source frames warped into the target
  view *with the same depth map* ``D_t``; the two directional terms are summed, as eq. 5 writes
  (a per-pixel minimum over the directions, Monodepth2's occlusion heuristic, is available as
  ``combine="min"`` but is not the paper's).
- :func:`smoothness_loss`: ``L_smooth`` (eq. 6), edge-aware, on the mean-normalized inverse
  depth. The paper prints the weights as ``e^{∂I}``; the intended (Godard et al.) form is
  ``e^{−|∂I|}``, used here.
- :func:`depth_alignment_loss`: ``L_da`` (eq. 7-8): the target depth carried into the source
  camera against the source's own depth sampled there. The difference is normalized by the sum,
  ``|a − b| / (a + b)``, as in Bian et al. (whom the paper follows): a plain L1 of depths would
  reward shrinking the (free) monocular scale. ``normalized=False`` gives eq. 7 literally.
- :func:`pose_to_trajectory_loss`: ``L_p2t`` (eq. 9-11): ``I_3`` reconstructed in view 1 (with
  ``D_1``) once with the direct ``T̂_{3,1}`` and once with the composed
  ``T̂_{3,2} · T̂_{2,1}``; their L1 difference. It is zero exactly when the two poses agree (for
  the pixels' depths), whatever the depth, and grows with any scale or rotation mismatch.
- :func:`total_loss`: eq. 1, ``L = L_c + α L_smooth + β L_da + γ L_p2t``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import torch
import torch.nn.functional as F

from .geometry import inverse_warp
from .ssim import ssim

__all__ = [
    "LossWeights",
    "masked_mean",
    "photometric_error",
    "view_reconstruction_loss",
    "smoothness_loss",
    "depth_alignment_loss",
    "pose_to_trajectory_loss",
    "compose",
    "total_loss",
]


@dataclass
class LossWeights:
    """The balance factors of eq. 1 and eq. 3 (the paper's values as defaults)."""

    smooth: float = 0.5  # α
    depth_alignment: float = 0.5  # β
    pose_to_trajectory: float = 0.5  # γ
    ssim: float = 0.85  # δ₁


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``x`` over the pixels where ``mask`` is 1 (all pixels without a mask); 0 when the
    mask is empty (instead of NaN, so one degenerate sample cannot poison a batch)."""
    if mask is None:
        return x.mean()
    mask = mask.expand_as(x)
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def photometric_error(target: torch.Tensor, reconstructed: torch.Tensor, ssim_weight: float = 0.85) -> torch.Tensor:
    """Eq. 3 per pixel: ``δ₁ (1 − SSIM)/2 + (1 − δ₁) |target − reconstructed|``, averaged over
    channels: (B, 1, H, W)."""
    l1 = (target - reconstructed).abs().mean(1, keepdim=True)
    dssim = (1.0 - ssim(target, reconstructed)).mean(1, keepdim=True) * 0.5
    return ssim_weight * dssim + (1.0 - ssim_weight) * l1


def _source_mask(warp, source_valid: torch.Tensor | None) -> torch.Tensor:
    """Validity of each target pixel's sample: inside the source image and, when the source has
    a padding mask, on real source pixels (all four bilinear taps)."""
    mask = warp.valid
    if source_valid is not None:
        with torch.no_grad():
            mask = mask * (warp.sample(source_valid) > 0.999).to(mask.dtype)
    return mask


def view_reconstruction_loss(
    target: torch.Tensor,
    sources: Sequence[torch.Tensor],
    depth: torch.Tensor,
    T_source_target: Sequence[torch.Tensor],
    K: torch.Tensor,
    target_valid: torch.Tensor | None = None,
    source_valid: Sequence[torch.Tensor | None] | None = None,
    ssim_weight: float = 0.85,
    combine: Literal["sum", "min"] = "sum",
) -> torch.Tensor:
    """``L_c`` (eq. 3-5): every source image warped into the target view with the target's depth
    ``depth`` (one map for all sources: this shares the pose scale across the snippets
    ``(I_{t−1}, I_t)`` and ``(I_t, I_{t+1})``) and compared with :func:`photometric_error`.

    Args:
        target: (B, C, H, W) target image ``I_t`` in [0, 1].
        sources: source images (``I_{t−1}``, ``I_{t+1}``), each like ``target``.
        depth: (B, 1, H, W) predicted depth ``D̂_t``.
        T_source_target: per source, (B, 4, 4) ``T_{s,t}`` (maps target points into source s).
        K: (B, 3, 3) intrinsics.
        target_valid, source_valid: optional padding masks of the target and of each source.
        combine: ``"sum"`` (eq. 5): the sum over sources of each direction's masked mean;
            ``"min"``: per-pixel minimum over the sources, then the mean.
    """
    if len(sources) != len(T_source_target):
        raise ValueError("need one pose per source image")
    source_valid = list(source_valid) if source_valid is not None else [None] * len(sources)
    errors, masks = [], []
    for src, pose, sv in zip(sources, T_source_target, source_valid):
        warp = inverse_warp(src, depth, pose, K)
        mask = _source_mask(warp, sv)
        if target_valid is not None:
            mask = mask * target_valid
        errors.append(photometric_error(target, warp.image, ssim_weight))
        masks.append(mask)
    if combine == "sum":
        return sum(masked_mean(e, m) for e, m in zip(errors, masks))
    if combine == "min":
        big = torch.finfo(target.dtype).max / 4
        stacked = torch.stack([torch.where(m > 0, e, torch.full_like(e, big)) for e, m in zip(errors, masks)])
        best = stacked.min(0).values
        any_valid = torch.stack(masks).amax(0)
        return masked_mean(torch.where(any_valid > 0, best, torch.zeros_like(best)), any_valid)
    raise ValueError(f"combine must be 'sum' or 'min', got {combine!r}")


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """``L_smooth`` (eq. 6): ``|∂x d*| e^{−|∂x I|} + |∂y d*| e^{−|∂y I|}`` averaged over pixels,
    with ``d* = d / mean(d)`` the inverse depth normalized by its per-image mean (so the loss
    cannot be lowered by shrinking the disparity scale). ``disp``: (B, 1, H, W) inverse depth;
    ``image``: (B, C, H, W) in [0, 1]. A constant depth map has zero loss."""
    d = disp / disp.mean(dim=(2, 3), keepdim=True).clamp_min(1e-7)
    dx = (d[..., :, 1:] - d[..., :, :-1]).abs()
    dy = (d[..., 1:, :] - d[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def depth_alignment_loss(
    depth_target: torch.Tensor,
    depth_source: torch.Tensor,
    T_source_target: torch.Tensor,
    K: torch.Tensor,
    target_valid: torch.Tensor | None = None,
    source_valid: torch.Tensor | None = None,
    normalized: bool = True,
) -> torch.Tensor:
    """``L_da`` (eq. 7-8): ``D_s^t`` (eq. 8: the z of each target pixel's point in the source
    camera, computed from ``D̂_t`` and ``T_{s,t}``) against ``D̂_s^s`` (the source's predicted
    depth sampled at the same projection), masked mean of ``|D_s^t − D̂_s^s| / (D_s^t + D̂_s^s)``
    (``normalized``, default) or of the plain difference."""
    warp = inverse_warp(depth_source, depth_target, T_source_target, K, padding_mode="border")
    computed = warp.projected_depth
    sampled = warp.image
    diff = (computed - sampled).abs()
    if normalized:
        diff = diff / (computed + sampled).clamp_min(1e-7)
    mask = _source_mask(warp, source_valid)
    if target_valid is not None:
        mask = mask * target_valid
    return masked_mean(diff, mask)


def compose(T_cb: torch.Tensor, T_ba: torch.Tensor) -> torch.Tensor:
    """``T_{c,a} = T_{c,b} · T_{b,a}`` for (B, 4, 4) transforms (eq. 10's chaining:
    ``T̂_{3,1} = T̂_{3,2} · T̂_{2,1}``)."""
    return T_cb @ T_ba


def pose_to_trajectory_loss(
    image_3: torch.Tensor,
    depth_1: torch.Tensor,
    T_31: torch.Tensor,
    T_31_composed: torch.Tensor,
    K: torch.Tensor,
    valid_1: torch.Tensor | None = None,
    valid_3: torch.Tensor | None = None,
) -> torch.Tensor:
    """``L_p2t`` (eq. 9-11): ``‖Î_3 − Î_3^c‖₁`` where ``Î_3`` is ``I_3`` reconstructed in view 1
    from ``D̂_1`` with the direct pose ``T̂_{3,1}`` (TrajNet on ``(I_1, I_3)``) and ``Î_3^c`` the
    same with the composed pose ``T̂_{3,2} · T̂_{2,1}`` (see :func:`compose`). Masked mean over
    the pixels valid in both reconstructions."""
    direct = inverse_warp(image_3, depth_1, T_31, K)
    chained = inverse_warp(image_3, depth_1, T_31_composed, K)
    mask = _source_mask(direct, valid_3) * _source_mask(chained, valid_3)
    if valid_1 is not None:
        mask = mask * valid_1
    diff = (direct.image - chained.image).abs().mean(1, keepdim=True)
    return masked_mean(diff, mask)


def total_loss(terms: dict[str, torch.Tensor], weights: LossWeights) -> torch.Tensor:
    """Eq. 1: ``L_c + α L_smooth + β L_da + γ L_p2t`` from a dict with keys ``"photometric"``,
    ``"smooth"``, ``"depth_alignment"``, ``"pose_to_trajectory"`` (missing terms count 0)."""
    zero = terms["photometric"].new_zeros(())
    return (
        terms["photometric"]
        + weights.smooth * terms.get("smooth", zero)
        + weights.depth_alignment * terms.get("depth_alignment", zero)
        + weights.pose_to_trajectory * terms.get("pose_to_trajectory", zero)
    )


def downsample_like(image: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``image`` area-resampled to the spatial size of ``like`` (for multi-scale smoothness)."""
    if image.shape[-2:] == like.shape[-2:]:
        return image
    return F.interpolate(image, size=like.shape[-2:], mode="area")
