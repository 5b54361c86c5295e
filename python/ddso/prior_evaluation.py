"""How good is a pose prior? Per-frame errors of its relative poses against ground truth, next to
DSO's constant-motion model on the same frames (the prior TrajNet replaces), and the
trajectory its relative poses integrate to.

- rotation error: the angle of ``R_prior · R_true⁻¹`` of each ``T_{t,t-1}``, in degrees;
- translation-direction error: the angle between the prior's and the true translation (a
  monocular prior has no scale), in degrees, on frames that move;
- the constant-motion model predicts ``T_{t,t-1} = T_{t-1,t-2}`` from the *true* previous motion
  (its best case);
- the integrated trajectory is Sim(3)-aligned and scored with the KITTI metric (t_err, r_err).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ddso.trajectory import Trajectory


def _angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def _direction_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return float("nan")
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def evaluate_prior(dataset: Any, prior: Callable[[np.ndarray, np.ndarray], np.ndarray | None], frames: int | None = None,
                   min_motion: float = 1e-3) -> dict[str, Any]:
    """Score ``prior`` on a dataset with ground truth (camera-to-world poses).

    Returns mean and median per-frame rotation and translation-direction errors of the prior and
    of the constant-motion model on the same frames (frames 2.., where both are defined; frames
    moving less than ``min_motion`` are left out of the direction error), the rotation error of a
    no-motion prior (the true rotation angle), the prior's integrated trajectory and its KITTI
    errors.
    """
    from ddso import evaluation

    n = len(dataset) if frames is None else min(len(dataset), frames)
    gt = dataset.groundtruth.poses
    true_rel = [np.linalg.inv(gt[i]) @ gt[i - 1] for i in range(1, n)]  # T_{i,i-1}
    prior_rel = []
    previous = dataset[0].image
    for i in range(1, n):
        current = dataset[i].image
        t = prior(previous, current)
        prior_rel.append(np.eye(4) if t is None else np.asarray(t, dtype=np.float64))
        previous = current
    rot_p, rot_c, rot_0, dir_p, dir_c = [], [], [], [], []
    for k in range(1, len(true_rel)):
        truth = true_rel[k]
        p = prior_rel[k]
        c = true_rel[k - 1]
        rot_p.append(_angle_deg(p[:3, :3] @ truth[:3, :3].T))
        rot_c.append(_angle_deg(c[:3, :3] @ truth[:3, :3].T))
        rot_0.append(_angle_deg(truth[:3, :3]))  # the no-motion prior's error: the true rotation
        if np.linalg.norm(truth[:3, 3]) > min_motion:
            dir_p.append(_direction_error_deg(p[:3, 3], truth[:3, 3]))
            dir_c.append(_direction_error_deg(c[:3, 3], truth[:3, 3]))
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        poses[i] = poses[i - 1] @ np.linalg.inv(prior_rel[i - 1])
    traj = Trajectory(dataset.timestamps[:n], poses, name="prior")
    kitti = evaluation.kitti_odometry_error(traj, dataset.groundtruth.subset(np.arange(n)), align="sim3")

    def stats(v: list[float]) -> dict[str, float]:
        a = np.array([x for x in v if np.isfinite(x)])
        return {"mean": float(a.mean()) if len(a) else float("nan"), "median": float(np.median(a)) if len(a) else float("nan")}

    return {
        "frames": n,
        "rotation_error_prior": stats(rot_p),
        "rotation_error_constant_motion": stats(rot_c),
        "rotation_error_no_motion": stats(rot_0),
        "direction_error_prior": stats(dir_p),
        "direction_error_constant_motion": stats(dir_c),
        "t_err": kitti["t_err"],
        "r_err": kitti["r_err"],
        "trajectory": traj,
    }
