"""Accuracy of an estimated trajectory against ground truth.

- :func:`kitti_odometry_error`: the KITTI odometry benchmark's t_err (%) and r_err (deg/100 m),
  implemented from the benchmark's definition (segments of 100, …, 800 m of ground-truth path,
  starting every 10 frames).
- :func:`ape` and :func:`rpe`: absolute and relative pose error statistics, computed by the
  ``evo`` package (the numbers ``evo_ape``/``evo_rpe`` print).
- :func:`initialization_frame` and :func:`icd`: how soon tracking started.
- :func:`evaluate`: all of the above as one JSON-serializable dict.

Monocular estimates have an arbitrary scale and world frame, so by default they are first aligned
to the ground truth with the least-squares similarity (Umeyama, 7 DoF: ``align="sim3"``);
``"se3"`` fits a rigid motion only (6 DoF), ``"none"`` compares the poses as they are.

Estimate and ground truth are paired up by :func:`associate`; only frames with a pose in both are
compared. Poses of different tracking segments (``Trajectory.segments``) are compared as one
trajectory: evaluate ``traj.subset(traj.segments == k)`` to look at one segment alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Literal, Sequence

import numpy as np

from ddso.errors import InvalidInput
from ddso.trajectory import Trajectory

AlignMode = Literal["sim3", "se3", "none"]
AssociationMode = Literal["auto", "timestamp", "index"]

#: Segment lengths (metres of ground-truth path) of the KITTI odometry benchmark.
KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
#: The benchmark starts a segment at every 10th frame.
KITTI_STEP = 10
#: Segment lengths used when the ground-truth path is too short for 100 m segments, as fractions of
#: its length (the longest still fits for first frames in the first fifth of the path).
SCALED_LENGTH_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
#: ICD: initialization is "completed" when the first tracking frame has an index below this.
ICD_FRAMES = 20

__all__ = [
    "KITTI_LENGTHS",
    "KITTI_STEP",
    "Association",
    "align",
    "alignment_transform",
    "ape",
    "associate",
    "evaluate",
    "icd",
    "initialization_frame",
    "kitti_odometry_error",
    "rpe",
    "umeyama_alignment",
]


# --------------------------------------------------------------------------------------------
# Alignment
# --------------------------------------------------------------------------------------------


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """The 4×4 transform ``[sR t; 0 1]`` minimizing ``Σ |dst_i − (s R src_i + t)|²`` (Umeyama,
    "Least-squares estimation of transformation parameters between two point patterns",
    TPAMI 1991). ``with_scale=False`` fixes ``s = 1`` (a rigid motion).

    ``src`` and ``dst`` are (N, 3) corresponding points. Needs N ≥ 2 points that do not all
    coincide; with collinear points the rotation about their line is not determined (any solution
    with the minimal error is returned).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise InvalidInput(f"umeyama_alignment needs two (N, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    if len(src) < 2:
        raise InvalidInput(f"umeyama_alignment needs at least 2 point pairs, got {len(src)}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise InvalidInput("umeyama_alignment: points must be finite")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_src, dst - mu_dst
    var_src = float(np.mean(np.sum(xs * xs, axis=1)))
    if var_src <= 1e-24 * max(1.0, float(np.abs(src).max()) ** 2):
        raise InvalidInput("umeyama_alignment: the source points all coincide, so no rotation or scale is defined")
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    # Reflection guard: force det(R) = +1 by flipping the weakest direction when needed.
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    rotation = (u * sign) @ vt
    scale = float(np.sum(d * sign) / var_src) if with_scale else 1.0
    out = np.eye(4)
    out[:3, :3] = scale * rotation
    out[:3, 3] = mu_dst - scale * rotation @ mu_src
    return out


@dataclass(frozen=True)
class Association:
    """Rows of an estimate and a ground truth that show the same frame, both with a pose.

    ``method`` is ``"timestamp"`` or ``"index"`` (how the pairs were found)."""

    estimate: np.ndarray
    groundtruth: np.ndarray
    method: str

    def __len__(self) -> int:
        return len(self.estimate)


def _match_timestamps(est_t: np.ndarray, gt_t: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    from evo.core import sync

    # Like evo's associate_trajectories: search from the trajectory with fewer poses, so that
    # the pairs (and hence the numbers) are the ones evo_ape/evo_rpe would use.
    if len(gt_t) > len(est_t):
        i_est, i_gt = sync.matching_time_indices(est_t, gt_t, max_diff)
    else:
        i_gt, i_est = sync.matching_time_indices(gt_t, est_t, max_diff)
    i_est, i_gt = np.asarray(i_est, dtype=np.int64), np.asarray(i_gt, dtype=np.int64)
    order = np.argsort(i_est, kind="stable")
    return i_est[order], i_gt[order]


def associate(
    estimate: Trajectory,
    groundtruth: Trajectory,
    by: AssociationMode = "auto",
    max_diff: float = 0.01,
) -> Association:
    """Pair the valid rows of ``estimate`` with valid rows of ``groundtruth``.

    ``"timestamp"``: each pose is paired with the ground-truth pose closest in time, if within
    ``max_diff`` seconds (evo's ``matching_time_indices``; evo's default 0.01 s). ``"index"``:
    rows with equal ``frame_indices``. ``"auto"`` (default) uses whichever finds more pairs,
    timestamps on a tie: trajectories written by ddso have both right, a TUM file read back has
    only its timestamps right (its frame indices are row numbers), and a KITTI file read without a
    times file only its frame indices (its timestamps are 0, 1, 2, …).
    """
    if by not in ("auto", "timestamp", "index"):
        raise InvalidInput(f"association must be 'auto', 'timestamp' or 'index', got {by!r}")
    ev = np.flatnonzero(estimate.valid)
    gv = np.flatnonzero(groundtruth.valid)
    pairs: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if by in ("auto", "timestamp"):
        if len(ev) and len(gv):
            ie, ig = _match_timestamps(estimate.timestamps[ev], groundtruth.timestamps[gv], max_diff)
            pairs["timestamp"] = (ev[ie], gv[ig])
        else:
            pairs["timestamp"] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if by in ("auto", "index"):
        _, ie, ig = np.intersect1d(estimate.frame_indices[ev], groundtruth.frame_indices[gv], return_indices=True)
        order = np.argsort(ev[ie], kind="stable")
        pairs["index"] = (ev[ie][order], gv[ig][order])
    if by == "auto":
        method = "index" if len(pairs["index"][0]) > len(pairs["timestamp"][0]) else "timestamp"
    else:
        method = by
    e, g = pairs[method]
    return Association(e, g, method)


def _check_mode(mode: str) -> None:
    if mode not in ("sim3", "se3", "none"):
        raise InvalidInput(f"alignment must be 'sim3', 'se3' or 'none', got {mode!r}")


def alignment_transform(estimate: Trajectory, groundtruth: Trajectory, mode: AlignMode = "sim3",
                        association: Association | None = None) -> np.ndarray:
    """The 4×4 world transform (similarity for ``"sim3"``, rigid for ``"se3"``, identity for
    ``"none"``) that best maps the estimate's camera positions onto the ground truth's, fitted
    over all associated frames (see :func:`associate`)."""
    _check_mode(mode)
    assoc = association if association is not None else associate(estimate, groundtruth)
    if mode == "none":
        return np.eye(4)
    if len(assoc) < 3:
        raise InvalidInput(f"{mode} alignment needs at least 3 frames with a pose in both trajectories, got {len(assoc)}")
    return umeyama_alignment(
        estimate.positions[assoc.estimate], groundtruth.positions[assoc.groundtruth], with_scale=(mode == "sim3")
    )


def align(
    estimate: Trajectory,
    groundtruth: Trajectory,
    mode: AlignMode = "sim3",
    by: AssociationMode = "auto",
    max_diff: float = 0.01,
) -> Trajectory:
    """The estimate's frames that have a pose in both trajectories, mapped into the ground
    truth's world frame by :func:`alignment_transform` (``mode`` ``"sim3"``, ``"se3"`` or
    ``"none"``). Camera rotations stay orthonormal; a similarity scales the positions."""
    assoc = associate(estimate, groundtruth, by, max_diff)
    transform = alignment_transform(estimate, groundtruth, mode, assoc)
    return estimate.subset(assoc.estimate).transformed(transform)


def _scale_of(transform: np.ndarray) -> float:
    return float(np.cbrt(np.linalg.det(transform[:3, :3])))


# --------------------------------------------------------------------------------------------
# KITTI odometry metric
# --------------------------------------------------------------------------------------------


def _relative(poses: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """``T_first⁻¹ · T_last`` for rigid or similarity poses (the inverse uses the transpose of
    the rotation, so similarity-aligned estimates keep their scaled translations)."""
    a, b = poses[first], poses[last]
    r_t = np.swapaxes(a[:, :3, :3], 1, 2)
    out = np.zeros_like(a)
    out[:, :3, :3] = r_t @ b[:, :3, :3]
    out[:, :3, 3] = np.einsum("nij,nj->ni", r_t, b[:, :3, 3] - a[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _segment_errors(gt: np.ndarray, est: np.ndarray, lengths: Sequence[float], step: int) -> list[dict]:
    """Per length: the translation errors (fraction of length) and rotation errors (rad/m) of
    every segment the benchmark's rule finds."""
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    distance = np.concatenate([[0.0], np.cumsum(steps)])  # path length from frame 0 to each frame
    firsts_all = np.arange(0, len(gt), step)
    out = []
    for length in lengths:
        # The segment ends at the first frame whose distance exceeds distance[first] + length.
        lasts = np.searchsorted(distance, distance[firsts_all] + length, side="right")
        keep = lasts < len(gt)
        firsts, lasts = firsts_all[keep], lasts[keep]
        if len(firsts) == 0:
            out.append({"length": float(length), "t": np.zeros(0), "r": np.zeros(0)})
            continue
        delta_gt = _relative(gt, firsts, lasts)
        delta_est = _relative(est, firsts, lasts)
        # Error pose (T_gt,first⁻¹ T_gt,last)⁻¹ (T_est,first⁻¹ T_est,last): rigid inverse of
        # delta_gt composed with delta_est.
        r_gt_t = np.swapaxes(delta_gt[:, :3, :3], 1, 2)
        err_r = r_gt_t @ delta_est[:, :3, :3]
        err_t = np.einsum("nij,nj->ni", r_gt_t, delta_est[:, :3, 3] - delta_gt[:, :3, 3])
        cos = 0.5 * (np.trace(err_r, axis1=1, axis2=2) - 1.0)
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        out.append({"length": float(length), "t": np.linalg.norm(err_t, axis=1) / length, "r": angle / length})
    return out


def _percent(x: float) -> float:
    return float(x) * 100.0


def _deg_per_100m(x: float) -> float:
    return float(x) * 180.0 / math.pi * 100.0


def kitti_odometry_error(
    estimate: Trajectory,
    groundtruth: Trajectory,
    align: AlignMode = "sim3",
    lengths: Sequence[float] | None = None,
    step: int = KITTI_STEP,
    by: AssociationMode = "auto",
    max_diff: float = 0.01,
) -> dict[str, Any]:
    """The KITTI odometry benchmark's errors of ``estimate`` against ``groundtruth``.

    Definition (the benchmark's): on the ground truth, ``d(i)`` is the path length from the first
    frame to frame *i*. For every ``first`` frame 0, ``step``, 2·``step``, … and every segment
    length *L* (100, 200, …, 800 m), ``last`` is the first frame with ``d(last) > d(first) + L``
    (no segment when there is none). The error pose is
    ``E = (T_gt,first⁻¹ T_gt,last)⁻¹ (T_est,first⁻¹ T_est,last)``; its rotation error is the
    angle ``acos(clamp((trace(R_E) − 1)/2, −1, 1)) / L`` and its translation error ``|t_E| / L``.
    ``t_err`` is the mean translation error over all segments in percent, ``r_err`` the mean
    rotation error in degrees per 100 m.

    The estimate is first aligned (``align``: ``"sim3"`` by default, for monocular estimates;
    ``"se3"``; ``"none"``) over all associated frames. Only associated frames (a pose in both, see
    :func:`associate`) take part; frame numbers and ``step`` count those frames, so for a full
    estimate this is exactly the benchmark.

    Short sequences: when ``lengths`` is not given and the ground-truth path has no segment of
    100 m (it is at most 100 m long), the lengths become 0.1, 0.2, …, 0.8 × the path length, and
    the result says so (``lengths_source == "scaled"``). ``lengths`` gives any lengths instead
    (``lengths_source == "custom"``).

    Returns a dict: ``t_err`` (%), ``r_err`` (deg/100 m) (``None`` when no segment fits),
    ``segments`` (their count), ``lengths``, ``lengths_source`` (``"kitti"``, ``"scaled"`` or
    ``"custom"``), ``path_length`` (m), ``per_length`` (a list of ``{length, segments, t_err,
    r_err}``), ``frames``, ``alignment``, ``scale`` (of the alignment), ``step``.
    """
    _check_mode(align)
    if int(step) < 1:
        raise InvalidInput(f"step must be a positive number of frames, got {step}")
    assoc = associate(estimate, groundtruth, by, max_diff)
    if len(assoc) < 2:
        raise InvalidInput(f"the KITTI metric needs at least 2 frames with a pose in both trajectories, got {len(assoc)}")
    transform = alignment_transform(estimate, groundtruth, align, assoc)
    est = estimate.subset(assoc.estimate).transformed(transform).poses
    gt = groundtruth.poses[assoc.groundtruth]
    path_length = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())

    if lengths is not None:
        lengths = [float(v) for v in lengths]
        if not lengths or min(lengths) <= 0:
            raise InvalidInput(f"segment lengths must be positive, got {lengths}")
        source = "custom"
        per = _segment_errors(gt, est, lengths, int(step))
    else:
        lengths, source = list(KITTI_LENGTHS), "kitti"
        per = _segment_errors(gt, est, lengths, int(step))
        if sum(len(p["t"]) for p in per) == 0 and path_length > 0:
            lengths = [f * path_length for f in SCALED_LENGTH_FRACTIONS]
            source = "scaled"
            per = _segment_errors(gt, est, lengths, int(step))

    all_t = np.concatenate([p["t"] for p in per])
    all_r = np.concatenate([p["r"] for p in per])
    table = [
        {
            "length": p["length"],
            "segments": int(len(p["t"])),
            "t_err": _percent(p["t"].mean()) if len(p["t"]) else None,
            "r_err": _deg_per_100m(p["r"].mean()) if len(p["r"]) else None,
        }
        for p in per
    ]
    return {
        "t_err": _percent(all_t.mean()) if len(all_t) else None,
        "r_err": _deg_per_100m(all_r.mean()) if len(all_r) else None,
        "segments": int(len(all_t)),
        "lengths": [float(v) for v in lengths],
        "lengths_source": source,
        "path_length": path_length,
        "per_length": table,
        "frames": int(len(assoc)),
        "step": int(step),
        "alignment": align,
        "scale": _scale_of(transform),
    }


# --------------------------------------------------------------------------------------------
# APE / RPE through evo
# --------------------------------------------------------------------------------------------

_STAT_NAMES = ("max", "mean", "median", "min", "rmse", "std", "sse")


def _pose_relation(name: str) -> Any:
    from evo.core.metrics import PoseRelation

    try:
        return PoseRelation[name]
    except KeyError:
        names = ", ".join(p.name for p in PoseRelation)
        raise InvalidInput(f"unknown pose relation {name!r}: expected one of {names}") from None


def _evo_pair(estimate: Trajectory, groundtruth: Trajectory, align: AlignMode, assoc: Association) -> tuple[Any, Any, float]:
    """evo trajectories of the associated frames, the estimate aligned by evo; and the scale."""
    from evo.core.trajectory import PoseTrajectory3D

    _check_mode(align)
    if len(assoc) < (3 if align != "none" else 1):
        raise InvalidInput(f"need at least 3 frames with a pose in both trajectories to align, got {len(assoc)}")
    ref = PoseTrajectory3D(
        poses_se3=list(groundtruth.poses[assoc.groundtruth]), timestamps=groundtruth.timestamps[assoc.groundtruth]
    )
    est = PoseTrajectory3D(poses_se3=list(estimate.poses[assoc.estimate]), timestamps=estimate.timestamps[assoc.estimate])
    scale = 1.0
    if align != "none":
        from evo.core.geometry import GeometryException

        try:
            _, _, scale = est.align(ref, correct_scale=(align == "sim3"))
        except GeometryException:
            # evo refuses point sets of rank < 2 (a straight drive). The positions still have a
            # unique best fit (only the roll about the line is free, and it moves no position),
            # so fit it here and apply it the way evo's align does: scale, then rigid motion.
            transform = umeyama_alignment(est.positions_xyz, ref.positions_xyz, with_scale=(align == "sim3"))
            scale = _scale_of(transform)
            rigid = transform.copy()
            rigid[:3, :3] /= scale
            if align == "sim3":
                est.scale(scale)
            est.transform(rigid)
    return ref, est, float(scale)


def _stats(metric: Any) -> dict[str, float]:
    values = metric.get_all_statistics()
    return {name: float(values[name]) for name in _STAT_NAMES}


def ape(
    estimate: Trajectory,
    groundtruth: Trajectory,
    align: AlignMode = "sim3",
    pose_relation: str = "translation_part",
    by: AssociationMode = "auto",
    max_diff: float = 0.01,
) -> dict[str, Any]:
    """Absolute pose error statistics (``max mean median min rmse std sse``) by evo's
    ``metrics.APE``, after evo's Umeyama alignment (``align``: ``"sim3"`` = ``evo_ape -as``,
    ``"se3"`` = ``-a``, ``"none"``). ``pose_relation`` names an ``evo.core.metrics.PoseRelation``
    (``translation_part`` by default: metres; ``rotation_angle_deg``, ...). The dict also has
    ``pose_relation``, ``unit``, ``frames`` and ``scale``.

    evo's alignment refuses collinear positions (a straight drive); there the same least-squares
    fit is made by :func:`umeyama_alignment` instead (only the roll about the line is
    undetermined, and it moves no position)."""
    from evo.core import metrics

    assoc = associate(estimate, groundtruth, by, max_diff)
    ref, est, scale = _evo_pair(estimate, groundtruth, align, assoc)
    metric = metrics.APE(_pose_relation(pose_relation))
    metric.process_data((ref, est))
    return {**_stats(metric), "pose_relation": pose_relation, "unit": metric.unit.value,
            "frames": int(len(assoc)), "alignment": align, "scale": scale}


def rpe(
    estimate: Trajectory,
    groundtruth: Trajectory,
    align: AlignMode = "sim3",
    delta: float = 1,
    delta_unit: str = "frames",
    pose_relation: str = "translation_part",
    all_pairs: bool = False,
    by: AssociationMode = "auto",
    max_diff: float = 0.01,
) -> dict[str, Any]:
    """Relative pose error statistics by evo's ``metrics.RPE``, between poses ``delta`` apart
    (``delta_unit`` ``"frames"`` (default; counted over the associated frames), ``"meters"``,
    ``"degrees"`` or ``"radians"``), after the same alignment as :func:`ape` (needed for the
    translation part of a monocular estimate, whose scale is arbitrary).

    As in evo, the pairs are consecutive, ``(0, δ), (δ, 2δ), …``; ``all_pairs=True`` takes every
    ``(i, i + δ)``. ``pairs`` in the result counts them."""
    from evo.core import metrics
    from evo.core.units import Unit

    units = {"frames": Unit.frames, "meters": Unit.meters, "m": Unit.meters, "degrees": Unit.degrees,
             "deg": Unit.degrees, "radians": Unit.radians, "rad": Unit.radians}
    if delta_unit not in units:
        raise InvalidInput(f"unknown delta unit {delta_unit!r}: expected one of {', '.join(units)}")
    if delta_unit == "frames" and (float(delta) != int(delta) or int(delta) < 1):
        raise InvalidInput(f"an RPE delta in frames must be a positive integer, got {delta}")
    assoc = associate(estimate, groundtruth, by, max_diff)
    ref, est, scale = _evo_pair(estimate, groundtruth, align, assoc)
    metric = metrics.RPE(_pose_relation(pose_relation), delta=delta, delta_unit=units[delta_unit], all_pairs=all_pairs)
    try:
        metric.process_data((ref, est))
    except metrics.MetricsException as e:  # e.g. no pose pairs delta apart
        raise InvalidInput(f"RPE: {e}") from e
    return {**_stats(metric), "pose_relation": pose_relation, "unit": metric.unit.value, "delta": delta,
            "delta_unit": delta_unit, "pairs": int(len(metric.error)), "frames": int(len(assoc)),
            "alignment": align, "scale": scale}


# --------------------------------------------------------------------------------------------
# Initialization
# --------------------------------------------------------------------------------------------


def _status_text(status: Any) -> str:
    return str(getattr(status, "status", status))


def initialization_frame(statuses: Iterable[Any]) -> int | None:
    """Index of the first frame whose status is ``"tracking"`` (``None`` if none is).

    ``statuses`` are per-frame status strings (``"initializing"``, ``"tracking"``, ``"lost"``,
    ``"reinitialized"``) or objects with a ``status`` attribute (tracking results)."""
    for i, status in enumerate(statuses):
        if _status_text(status) == "tracking":
            return i
    return None


def icd(statuses: Iterable[Any], within: int = ICD_FRAMES) -> bool:
    """ICD, "initialization completed": whether the first tracking frame has an index below
    ``within`` (20: initialization done within the first 20 frames)."""
    frame = initialization_frame(statuses)
    return frame is not None and frame < within


# --------------------------------------------------------------------------------------------
# Everything at once
# --------------------------------------------------------------------------------------------


def evaluate(
    estimate: Trajectory,
    groundtruth: Trajectory,
    align: AlignMode = "sim3",
    by: AssociationMode = "auto",
    max_diff: float = 0.01,
    rpe_delta: float = 1,
    rpe_delta_unit: str = "frames",
    pose_relation: str = "translation_part",
    lengths: Sequence[float] | None = None,
    statuses: Iterable[Any] | None = None,
) -> dict[str, Any]:
    """All metrics of ``estimate`` against ``groundtruth``, as a JSON-serializable dict.

    Keys: ``t_err`` (%) and ``r_err`` (deg/100 m) of :func:`kitti_odometry_error` (``None`` when
    no segment fits), ``kitti`` (its full result: per-length table, lengths used, ...), ``ape``
    and ``rpe`` (evo's statistics, see :func:`ape`, :func:`rpe`), ``frames_compared``,
    ``frames_estimate`` (rows with a pose), ``frames_groundtruth``, ``association`` (``"timestamp"``
    or ``"index"``), ``alignment`` and ``alignment_scale``. With ``statuses`` (per-frame tracker
    statuses) also ``initialized_at_frame`` and ``icd``.
    """
    assoc = associate(estimate, groundtruth, by, max_diff)
    kitti = kitti_odometry_error(estimate, groundtruth, align, lengths, KITTI_STEP, by, max_diff)
    ape_stats = ape(estimate, groundtruth, align, pose_relation, by, max_diff)
    rpe_stats = rpe(estimate, groundtruth, align, rpe_delta, rpe_delta_unit, pose_relation, by=by, max_diff=max_diff)
    result: dict[str, Any] = {
        "t_err": kitti["t_err"],
        "r_err": kitti["r_err"],
        "kitti": kitti,
        "ape": ape_stats,
        "rpe": rpe_stats,
        "frames_compared": int(len(assoc)),
        "frames_estimate": int(estimate.valid.sum()),
        "frames_groundtruth": int(groundtruth.valid.sum()),
        "association": assoc.method,
        "alignment": align,
        "alignment_scale": kitti["scale"],
    }
    if statuses is not None:
        statuses = list(statuses)
        frame = initialization_frame(statuses)
        result["initialized_at_frame"] = frame
        result["icd"] = frame is not None and frame < ICD_FRAMES
    return result
