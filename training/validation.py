"""Validation: TrajNet's poses integrated into a trajectory over a held-out sequence.

For frames ``I_0 … I_{N−1}`` TrajNet gives ``T_{t,t−1}`` for each consecutive pair; chaining them
(``T_{w,t} = T_{w,t−1} · T_{t,t−1}⁻¹``, the first camera is the world) gives a camera-to-world
trajectory, compared with the ground truth by the KITTI odometry metric
(:func:`ddso.evaluation.kitti_odometry_error`, after the 7-DoF similarity alignment that a
monocular trajectory needs). Per-frame numbers show what the tracker gets from the prior: the
rotation error of each ``T_{t,t−1}``, the angle between estimated and true translation
directions, and how constant the translation scale is (the coefficient of variation of
``|t_true| / |t_est|``; the tracker rescales the translation with a running ratio, so a steady
ratio matters more than its value).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch

from ddso.evaluation import kitti_odometry_error
from ddso.priors import pose_vector_to_matrix
from ddso.trajectory import Trajectory

from .data import SequenceData
from .models import TrajNet

__all__ = ["predict_motions", "integrate", "evaluate_sequence", "evaluate_sequences", "rotation_angle_deg"]


@torch.no_grad()
def predict_motions(trajnet: TrajNet, seq: SequenceData, batch_size: int = 32, device: torch.device | str = "cpu") -> np.ndarray:
    """TrajNet's ``T_{t,t−1}`` for every consecutive pair of ``seq``: (N−1, 4, 4) float64."""
    was_training = trajnet.training
    trajnet.eval()
    images = torch.from_numpy(seq.images.astype(np.float32))
    out = []
    for start in range(1, len(images), batch_size):
        idx = torch.arange(start, min(start + batch_size, len(images)))
        pairs = torch.stack([images[idx - 1], images[idx]], dim=1).to(device)
        out.append(trajnet(pairs).double().cpu().numpy())
    trajnet.train(was_training)
    vecs = np.concatenate(out) if out else np.zeros((0, 6))
    return np.stack([pose_vector_to_matrix(v) for v in vecs]) if len(vecs) else np.zeros((0, 4, 4))


def integrate(motions: np.ndarray) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) from N−1 motions ``T_{t,t−1}`` (the first pose is the
    identity): ``T_{w,t} = T_{w,t−1} · T_{t,t−1}⁻¹``."""
    poses = [np.eye(4)]
    for m in motions:
        poses.append(poses[-1] @ np.linalg.inv(m))
    return np.stack(poses)


def rotation_angle_deg(rot: np.ndarray) -> np.ndarray:
    """Rotation angles (degrees) of (..., 3, 3) matrices."""
    cos = (np.trace(rot, axis1=-2, axis2=-1) - 1.0) * 0.5
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def evaluate_sequence(trajnet: TrajNet, seq: SequenceData, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Metrics of TrajNet on one sequence with ground truth (see the module docstring):
    ``t_err`` (%), ``r_err`` (deg/100 m), ``rot_err_deg`` (mean per-frame rotation error),
    ``rot_err_median_deg``, ``rot_gt_deg`` (mean true rotation per frame, for scale),
    ``dir_err_deg`` (mean translation-direction error over frames that move), ``scale_cv``,
    ``frames``."""
    if seq.poses is None:
        raise ValueError(f"{seq.name} has no ground truth")
    est = predict_motions(trajnet, seq, device=device)
    gt = np.linalg.inv(seq.poses[1:]) @ seq.poses[:-1]  # T_{t,t−1} = T_{t,w} · T_{w,t−1}
    err_rot = np.swapaxes(gt[:, :3, :3], 1, 2) @ est[:, :3, :3]
    rot_err = rotation_angle_deg(err_rot)
    t_gt, t_est = gt[:, :3, 3], est[:, :3, 3]
    n_gt, n_est = np.linalg.norm(t_gt, axis=1), np.linalg.norm(t_est, axis=1)
    moving = n_gt > 1e-3 * max(float(np.median(n_gt)), 1e-12)
    cos = (t_gt * t_est).sum(1) / np.maximum(n_gt * n_est, 1e-12)
    dir_err = np.degrees(np.arccos(np.clip(cos, -1, 1)))[moving]
    # The scale ratio only where the estimate moves at all (an all-zero estimate has no scale).
    scaled = moving & (n_est > 1e-9)
    ratio = n_gt[scaled] / n_est[scaled]
    result: dict[str, Any] = {
        "sequence": seq.name,
        "frames": int(len(seq)),
        "rot_err_deg": float(rot_err.mean()),
        "rot_err_median_deg": float(np.median(rot_err)),
        "rot_gt_deg": float(rotation_angle_deg(gt[:, :3, :3]).mean()),
        "dir_err_deg": float(dir_err.mean()) if len(dir_err) else math.nan,
        "scale_cv": float(ratio.std() / ratio.mean()) if len(ratio) else math.nan,
    }
    estimate = Trajectory(seq.timestamps, integrate(est), name="trajnet")
    truth = Trajectory(seq.timestamps, seq.poses, name=seq.name)
    try:
        k = kitti_odometry_error(estimate, truth, align="sim3", by="index")
        result["t_err"], result["r_err"] = k["t_err"], k["r_err"]
        result["lengths_source"] = k["lengths_source"]
    except Exception as e:  # a degenerate estimate (e.g. all-zero translation) must not stop training
        result["t_err"] = result["r_err"] = math.nan
        result["error"] = str(e)
    return result


def evaluate_sequences(trajnet: TrajNet, sequences: Sequence[SequenceData], device: torch.device | str = "cpu") -> list[dict[str, Any]]:
    """:func:`evaluate_sequence` for each sequence."""
    return [evaluate_sequence(trajnet, s, device) for s in sequences]
