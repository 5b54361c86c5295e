"""Differentiable camera geometry for the unsupervised losses.

Conventions (the same as the rest of ddso):

* cameras: x right, y down, z forward; pixel centres at integer coordinates, so a pixel ``u``
  maps to ``grid_sample``'s normalized coordinate ``2u / (W − 1) − 1`` with
  ``align_corners=True``;
* a pose ``T_{b,a}`` (4×4) maps a point from camera a's coordinates into camera b's:
  ``x_b = R x_a + t``; poses compose as ``T_{c,a} = T_{c,b} · T_{b,a}``;
* a 6-vector pose is ``(rx, ry, rz, tx, ty, tz)``: axis-angle rotation (radians) and translation.

Everything works on batches: poses ``(B, 4, 4)``, intrinsics ``(B, 3, 3)``, images and depth
maps ``(B, C, H, W)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "pose_vec_to_mat",
    "mat_to_pose_vec",
    "invert_pose",
    "pixel_grid",
    "backproject",
    "project",
    "inverse_warp",
    "Warp",
]

# Below this squared angle the rotation formulas switch to their Taylor expansions: float32
# loses sin θ/θ's precision long before θ = 1e-4.
_SMALL_ANGLE2 = 1e-8


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``[v]×`` for (..., 3) vectors: (..., 3, 3) with ``[v]× w = v × w``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def axis_angle_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of axis-angle vectors (..., 3) by Rodrigues' formula
    ``R = I + a [r]× + b [r]×²`` with ``a = sin θ / θ``, ``b = (1 − cos θ) / θ²``.

    Differentiable everywhere, including θ = 0 (TrajNet starts there: its outputs are scaled by
    0.01), where the Taylor series replaces the ratios.
    """
    theta2 = (r * r).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < _SMALL_ANGLE2
    # Evaluate the exact branch at a safe angle so that its (discarded) gradient is finite.
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / safe2)
    k = _skew(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def matrix_to_axis_angle(rot: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (..., 3) of rotation matrices (..., 3, 3) (the inverse of
    :func:`axis_angle_to_matrix` for angles below π), through the unit quaternion, which is
    well conditioned at every angle."""
    m = rot
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Four candidate quaternions (Shepperd's method); the one with the largest denominator is
    # numerically safe. Each is (w, x, y, z) up to a positive scale.
    cands = torch.stack(
        [
            torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr, m[..., 1, 2] + m[..., 2, 1]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - tr], -1),
        ],
        dim=-2,
    )  # (..., 4, 4): candidate i has its i-th component = 4·q_i², the largest among candidates
    diag = torch.stack([1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr, 1 + 2 * m[..., 2, 2] - tr], -1)
    best = diag.argmax(-1, keepdim=True)
    q = torch.gather(cands, -2, best[..., None].expand(*best.shape, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)  # w ≥ 0: the angle is in [0, π]
    w, v = q[..., :1], q[..., 1:]
    sin_half = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, w)
    # angle / sin(angle/2) → 2 as the angle → 0.
    factor = torch.where(sin_half < 1e-7, 2.0 / w.clamp_min(1e-12), angle / sin_half.clamp_min(1e-12))
    return v * factor


def pose_vec_to_mat(vec: torch.Tensor) -> torch.Tensor:
    """(B, 6) poses ``(rx, ry, rz, tx, ty, tz)`` to (B, 4, 4) rigid transforms."""
    rot = axis_angle_to_matrix(vec[:, :3])
    top = torch.cat([rot, vec[:, 3:, None]], dim=2)
    bottom = torch.zeros_like(top[:, :1, :])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], dim=1)


def mat_to_pose_vec(mat: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) rigid transforms to (B, 6) ``(rx, ry, rz, tx, ty, tz)``."""
    return torch.cat([matrix_to_axis_angle(mat[:, :3, :3]), mat[:, :3, 3]], dim=1)


def invert_pose(mat: torch.Tensor) -> torch.Tensor:
    """Inverse of (B, 4, 4) rigid transforms: ``[Rᵀ, −Rᵀ t]``."""
    rot_t = mat[:, :3, :3].transpose(1, 2)
    t = -(rot_t @ mat[:, :3, 3:])
    top = torch.cat([rot_t, t], dim=2)
    return torch.cat([top, mat[:, 3:, :]], dim=1)


def pixel_grid(height: int, width: int, dtype: torch.dtype = torch.float32, device: torch.device | None = None) -> torch.Tensor:
    """(3, H·W) homogeneous pixel coordinates ``(u, v, 1)``, row-major."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)], dim=0)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) z-depth maps to (B, 3, H·W) points in the camera: ``D(p) · K⁻¹ p``."""
    b, _, h, w = depth.shape
    rays = torch.linalg.inv(K) @ pixel_grid(h, w, depth.dtype, depth.device)  # (B, 3, HW)
    return rays * depth.reshape(b, 1, h * w)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, N) camera points to ``(pixels (B, 2, N), z (B, 1, N))``; z is clamped to ``eps``
    before the division (points behind the camera are flagged by the caller from ``z``)."""
    cam = K @ points
    z = cam[:, 2:3]
    pix = cam[:, :2] / z.clamp_min(eps)
    return pix, z


class Warp:
    """Where the pixels of a target view land in a source view: the result of
    :func:`inverse_warp`.

    ``image``: the source image sampled at the target's pixels, (B, C, H, W) (the "reconstructed
    target"); ``valid``: (B, 1, H, W) float mask of target pixels that project in front of the
    source camera and inside its image; ``projected_depth``: (B, 1, H, W) the z of each target
    point in the source camera (eq. 8's ``D_s^t``); ``grid``: (B, H, W, 2) the normalized
    sampling grid (reusable to sample other source maps, e.g. the source's depth or validity).
    """

    __slots__ = ("image", "valid", "projected_depth", "grid")

    def __init__(self, image: torch.Tensor, valid: torch.Tensor, projected_depth: torch.Tensor, grid: torch.Tensor):
        self.image = image
        self.valid = valid
        self.projected_depth = projected_depth
        self.grid = grid

    def sample(self, source_map: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
        """Sample another (B, C, H, W) map of the source view at the same locations."""
        return F.grid_sample(source_map, self.grid, mode=mode, padding_mode="border", align_corners=True)


def inverse_warp(
    source: torch.Tensor,
    depth: torch.Tensor,
    T_source_target: torch.Tensor,
    K: torch.Tensor,
    padding_mode: str = "zeros",
) -> Warp:
    """Reconstruct the target view from a source image (the paper's eq. 2):
    ``p_s ~ K T_{s,t} D_t(p_t) K⁻¹ p_t``, then bilinear sampling of ``source`` at ``p_s``.

    Args:
        source: (B, C, H, W) source image (or any map of the source view).
        depth: (B, 1, H, W) z-depth of the target view.
        T_source_target: (B, 4, 4) maps target-camera points into the source camera.
        K: (B, 3, 3) intrinsics (the same camera for both views).
        padding_mode: ``grid_sample``'s, for samples off the image (they are invalid anyway).
    """
    b, _, h, w = depth.shape
    points = backproject(depth, K)
    points = T_source_target[:, :3, :3] @ points + T_source_target[:, :3, 3:]
    pix, z = project(points, K)
    u = pix[:, 0].reshape(b, h, w)
    v = pix[:, 1].reshape(b, h, w)
    grid = torch.stack([2.0 * u / (w - 1) - 1.0, 2.0 * v / (h - 1) - 1.0], dim=-1)
    # A sample is usable when the point is in front of the camera and its bilinear footprint
    # lies on the image; detached: the mask is a selection, not something to optimize.
    with torch.no_grad():
        inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & (z.reshape(b, h, w) > 1e-3)
    image = F.grid_sample(source, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)
    return Warp(image, inside[:, None].to(source.dtype), z.reshape(b, 1, h, w), grid)
