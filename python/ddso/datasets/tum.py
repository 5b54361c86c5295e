"""TUM RGB-D sequences (and other data in their layout), and ground-truth association by time.

A sequence folder holds::

    rgb.txt          "timestamp filename" per line (filename relative to the folder); "#" comments
    rgb/             the colour images (converted to gray)
    groundtruth.txt  optional: "timestamp tx ty tz qx qy qz qw" (camera-to-world), any rate
    camera.txt       the intrinsics (or calib.txt; formats in ddso.datasets.calibration)

TUM does not ship a calibration file, and the published intrinsics of fr1/fr2/fr3 differ (and fr1
and fr2 have non-negligible distortion), so ddso never guesses them: write a ``camera.txt`` or
pass ``camera=``. Distortion is rectified on the fly; fr1's published calibration, for example::

    fx: 517.3
    fy: 516.5
    cx: 318.6
    cy: 255.3
    width: 640
    height: 480
    k1: 0.2624
    k2: -0.9531
    p1: -0.0054
    p2: 0.0026
    k3: 1.1633
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from ddso._core import Camera, Undistorter
from ddso.datasets.base import CropSpec, Dataset, check_timestamps
from ddso.datasets.calibration import read_calibration
from ddso.datasets.images import image_size, read_gray
from ddso.errors import DatasetError, InvalidInput
from ddso.io import read_number_table, rotation_from_quaternion, quaternion_from_rotation
from ddso.trajectory import Trajectory

Association = Literal["interpolate", "nearest"]

#: Calibration file names looked for in a sequence folder, in this order.
CALIBRATION_NAMES = ("camera.txt", "calib.txt", "calibration.txt")


def _slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (rows), fraction ``u`` per row."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)  # take the short way round
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-8
    sin = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1 - u, np.sin((1 - u) * theta) / sin)
    w1 = np.where(small, u, np.sin(u * theta) / sin)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def associate_poses(
    frame_times: np.ndarray,
    pose_times: np.ndarray,
    poses: np.ndarray,
    max_difference: float = 0.02,
    method: Association = "interpolate",
) -> np.ndarray:
    """One pose (N, 4, 4) per frame time from poses sampled at other times; NaN where none fits.

    ``"nearest"``: the pose whose timestamp is closest to the frame's, if within
    ``max_difference`` seconds (the rule of TUM's ``associate.py``, without its one-to-one
    bookkeeping: two frames may share a pose). ``"interpolate"``: the frame time must lie between
    two pose samples that are both within ``max_difference`` of it (so the gap bridged is at most
    2·``max_difference``); position linearly interpolated, rotation by slerp. A frame time equal to
    a sample time (within 1 µs) takes that sample.
    """
    frame_times = np.asarray(frame_times, dtype=np.float64)
    pose_times = np.asarray(pose_times, dtype=np.float64)
    if method not in ("interpolate", "nearest"):
        raise InvalidInput(f"association must be 'interpolate' or 'nearest', got {method!r}")
    order = np.argsort(pose_times, kind="stable")
    pose_times, poses = pose_times[order], poses[order]
    out = np.full((len(frame_times), 4, 4), np.nan)
    if len(pose_times) == 0:
        return out
    right = np.clip(np.searchsorted(pose_times, frame_times), 0, len(pose_times) - 1)
    left = np.clip(right - 1, 0, len(pose_times) - 1)
    d_left = np.abs(frame_times - pose_times[left])
    d_right = np.abs(pose_times[right] - frame_times)
    nearest = np.where(d_left <= d_right, left, right)
    d_nearest = np.minimum(d_left, d_right)
    if method == "nearest":
        ok = d_nearest <= max_difference
        out[ok] = poses[nearest[ok]]
        return out
    exact = d_nearest <= 1e-6
    out[exact] = poses[nearest[exact]]
    between = (
        ~exact
        & (pose_times[left] < frame_times)
        & (frame_times < pose_times[right])
        & (d_left <= max_difference)
        & (d_right <= max_difference)
    )
    i0, i1 = left[between], right[between]
    u = (frame_times[between] - pose_times[i0]) / (pose_times[i1] - pose_times[i0])
    p0, p1 = poses[i0], poses[i1]
    q = _slerp(quaternion_from_rotation(p0[:, :3, :3]), quaternion_from_rotation(p1[:, :3, :3]), u)
    interp = np.zeros((len(u), 4, 4))
    interp[:, :3, :3] = rotation_from_quaternion(q) if len(q) else np.zeros((0, 3, 3))
    interp[:, :3, 3] = (1 - u)[:, None] * p0[:, :3, 3] + u[:, None] * p1[:, :3, 3]
    interp[:, 3, 3] = 1.0
    out[between] = interp
    return out


def read_tum_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps and (N, 4, 4) camera-to-world poses of a TUM ``groundtruth.txt``."""
    rows = read_number_table(path, "TUM ground-truth file")
    data = np.empty((len(rows), 8))
    for i, (number, fields) in enumerate(rows):
        if len(fields) != 8:
            raise DatasetError(f"{path}, line {number}: expected 't tx ty tz qx qy qz qw', got {len(fields)} fields")
        try:
            data[i] = [float(v) for v in fields]
        except ValueError:
            raise DatasetError(f"{path}, line {number}: not numbers") from None
    data = data[np.isfinite(data).all(axis=1)]
    if np.any(np.linalg.norm(data[:, 4:8], axis=1) < 1e-12):
        raise DatasetError(f"{path}: a quaternion is zero")
    poses = np.zeros((len(data), 4, 4))
    if len(data):
        poses[:, :3, :3] = rotation_from_quaternion(data[:, 4:8])
    poses[:, :3, 3] = data[:, 1:4]
    poses[:, 3, 3] = 1.0
    return data[:, 0], poses


def find_calibration(folder: Path, names: tuple[str, ...] = CALIBRATION_NAMES) -> Path | None:
    """The first calibration file of ``names`` present in ``folder``."""
    for name in names:
        if (folder / name).is_file():
            return folder / name
    return None


class TumRgbd(Dataset):
    """A TUM RGB-D sequence, e.g. ``TumRgbd("rgbd_dataset_freiburg3_long_office_household")``.

    Parameters
    ----------
    path:
        The sequence folder (see the module docstring).
    camera:
        The :class:`ddso.Camera` of the stored images (or a :class:`ddso.Undistorter`
        that rectifies them, for a camera with lens distortion). ``None`` (default): read ``camera.txt``,
        ``calib.txt`` or ``calibration.txt`` from the folder, or a file named by ``calibration``.
    calibration:
        Path of a calibration file (relative to the folder or absolute), instead of the default
        names.
    crop:
        As for :class:`~ddso.datasets.kitti.KittiOdometry`: the centred
        :func:`~ddso.datasets.base.pyramid_crop` window by default (640×480 stays whole).
    max_difference:
        Largest time difference (seconds) between a frame and the ground-truth samples used for
        it. Default 0.02 s, as TUM's ``associate.py``.
    association:
        ``"interpolate"`` (default): ground truth interpolated at each frame's timestamp between
        the two samples around it (linear position, slerp rotation), both within
        ``max_difference``. ``"nearest"``: the closest sample within ``max_difference``. See
        :func:`associate_poses`.

    ``groundtruth`` (when ``groundtruth.txt`` exists) has one row per frame; frames without a
    ground-truth sample near enough get NaN rows.
    """

    def __init__(
        self,
        path: str | Path,
        camera: Camera | Undistorter | None = None,
        calibration: str | Path | None = None,
        crop: CropSpec = True,
        max_difference: float = 0.02,
        association: Association = "interpolate",
    ) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"TUM sequence folder not found: {self.path}")
        self.name = self.path.name
        list_path = self.path / "rgb.txt"
        rows = read_number_table(list_path, "TUM image list (rgb.txt)")
        if not rows:
            raise DatasetError(f"{list_path} lists no images")
        stamps, files = [], []
        for number, fields in rows:
            if len(fields) < 2:
                raise DatasetError(f"{list_path}, line {number}: expected 'timestamp filename'")
            try:
                stamps.append(float(fields[0]))
            except ValueError:
                raise DatasetError(f"{list_path}, line {number}: bad timestamp {fields[0]!r}") from None
            files.append(self.path / fields[1])
        self.timestamps = check_timestamps(np.array(stamps), list_path)
        self.files = files
        if not files[0].is_file():
            raise DatasetError(f"image listed in {list_path} not found: {files[0]}")

        size = image_size(files[0])
        if camera is None:
            calib = self.path / calibration if calibration is not None else find_calibration(self.path)
            if calib is None:
                raise DatasetError(
                    f"no calibration for {self.path}: TUM sequences ship none, and the published "
                    f"fr1/fr2/fr3 intrinsics differ, so ddso does not guess them. Write a camera.txt "
                    f"(e.g. 'fx fy cx cy width height') or pass camera=ddso.Camera(...)"
                )
            camera = read_calibration(calib, size).resolve()
        self._set_camera(camera, crop, size)

        self.groundtruth = None
        gt_path = self.path / "groundtruth.txt"
        if gt_path.is_file():
            gt_times, gt_poses = read_tum_poses(gt_path)
            poses = associate_poses(self.timestamps, gt_times, gt_poses, max_difference, association)
            self.groundtruth = Trajectory(self.timestamps.copy(), poses, name=f"{self.name} ground truth")

    def _load_image(self, index: int) -> np.ndarray:
        path = self.files[index]
        return self._finish_image(read_gray(path), path)
