"""EuRoC MAV sequences (ASL dataset format), e.g. ``MH_01_easy/``.

A sequence folder holds (the ``mav0/`` level may be given directly)::

    mav0/cam0/data.csv       "#timestamp [ns],filename" per line
    mav0/cam0/data/          the images, named by their nanosecond timestamps
    mav0/cam0/sensor.yaml    intrinsics [fu, fv, cu, cv], resolution [w, h], radial-tangential
                             distortion_coefficients [k1, k2, p1, p2], and T_BS: the camera's
                             pose in the body (IMU) frame, 4×4 row-major
    mav0/state_groundtruth_estimate0/data.csv
                             optional ground truth: "timestamp [ns], p_RS_R x y z, q_RS w x y z,
                             ..." — the body's pose in the world frame, at 200 Hz

Frames are rectified to the widest pinhole view (:class:`ddso.Undistorter`) and cropped like
the other readers. The ground truth of a frame is the body pose interpolated at its timestamp
and carried to the camera: ``T_world_camera = T_world_body · T_BS``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ddso._core import Camera, Undistorter
from ddso.datasets.base import CropSpec, Dataset, check_timestamps
from ddso.datasets.calibration import read_calibration
from ddso.datasets.images import image_size, read_gray
from ddso.datasets.tum import Association, associate_poses
from ddso.errors import DatasetError
from ddso.io import read_number_table, rotation_from_quaternion
from ddso.trajectory import Trajectory

#: Nanoseconds per second: EuRoC's timestamps are integers in ns.
NANOSECONDS = 1e9


def euroc_root(path: str | Path) -> Path | None:
    """The ``mav0`` folder of an EuRoC sequence at ``path`` (the sequence folder or ``mav0``
    itself), or ``None`` when ``path`` is not in EuRoC layout."""
    p = Path(path)
    for root in (p / "mav0", p):
        if (root / "cam0" / "data.csv").is_file() and (root / "cam0" / "sensor.yaml").is_file():
            return root
    return None


def read_body_to_camera(path: Path) -> np.ndarray:
    """The 4×4 ``T_BS`` of an ASL ``sensor.yaml``: the sensor's pose in the body frame (it maps
    sensor coordinates to body coordinates)."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise DatasetError(f"cannot read {path}: {e}") from e
    t_bs = (data or {}).get("T_BS") if isinstance(data, dict) else None
    if t_bs is None:
        return np.eye(4)
    values = t_bs.get("data") if isinstance(t_bs, dict) else t_bs
    try:
        m = np.asarray(values, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: T_BS must hold 16 numbers (a 4×4 matrix, row-major)") from None
    r = m[:3, :3]
    if not np.isfinite(m).all() or np.abs(r.T @ r - np.eye(3)).max() > 1e-4 or np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise DatasetError(f"{path}: T_BS is not a rigid transform")
    return m


def read_asl_table(path: Path, columns: int, what: str) -> tuple[np.ndarray, list[list[str]]]:
    """Integer nanosecond timestamps and the remaining fields of an ASL ``data.csv`` (comma
    separated, ``#`` header), each row with at least ``columns`` fields."""
    rows = read_number_table(path, what)
    stamps = np.empty(len(rows), dtype=np.int64)
    rest: list[list[str]] = []
    for i, (number, fields) in enumerate(rows):
        if len(fields) < columns:
            raise DatasetError(f"{path}, line {number}: expected {columns} comma-separated fields, got {len(fields)}")
        try:
            stamps[i] = int(fields[0])
        except ValueError:
            raise DatasetError(f"{path}, line {number}: timestamp {fields[0]!r} is not an integer (nanoseconds)") from None
        rest.append(fields[1:])
    return stamps, rest


def read_euroc_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (s) and (N, 4, 4) world-from-body poses of ``state_groundtruth_estimate0/data.csv``."""
    stamps, rest = read_asl_table(path, 8, "EuRoC ground-truth file")
    try:
        values = np.array([[float(v) for v in r[:7]] for r in rest], dtype=np.float64).reshape(-1, 7)
    except ValueError:
        raise DatasetError(f"{path}: ground-truth fields are not numbers") from None
    q_wxyz = values[:, 3:7]
    if np.any(np.linalg.norm(q_wxyz, axis=1) < 1e-12):
        raise DatasetError(f"{path}: a quaternion is zero")
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    if len(values):
        poses[:, :3, :3] = rotation_from_quaternion(q_wxyz[:, [1, 2, 3, 0]])
    poses[:, :3, 3] = values[:, :3]
    return stamps / NANOSECONDS, poses


class EurocMav(Dataset):
    """An EuRoC MAV sequence, e.g. ``EurocMav("MH_01_easy")`` (camera ``cam0`` by default).

    Parameters
    ----------
    path:
        The sequence folder (holding ``mav0/``) or its ``mav0/`` folder.
    camera_name:
        ``"cam0"`` (default) or ``"cam1"``.
    camera:
        A :class:`ddso.Camera` or :class:`ddso.Undistorter` for the stored images, instead of
        the one ``sensor.yaml`` describes.
    calibration:
        A calibration file (formats of :mod:`ddso.datasets.calibration`) to read instead of
        ``sensor.yaml``'s intrinsics; ``T_BS`` still comes from ``sensor.yaml``.
    crop:
        As for the other readers: the centred :func:`~ddso.datasets.base.pyramid_crop` window of
        the rectified images by default (EuRoC's 752×480 stays whole: both sides are multiples
        of 16); ``False`` for none, or an explicit window.
    max_difference:
        Largest time difference (s) between a frame and the ground-truth samples used for it
        (default 0.02 s; the samples come at 200 Hz).
    association:
        ``"interpolate"`` (default) or ``"nearest"``, see :func:`~ddso.datasets.tum.associate_poses`.

    ``timestamps`` are seconds (the nanosecond stamps / 1e9); ``body_to_camera`` is ``T_BS``.
    """

    def __init__(
        self,
        path: str | Path,
        camera_name: str = "cam0",
        camera: Camera | Undistorter | None = None,
        calibration: str | Path | None = None,
        crop: CropSpec = True,
        max_difference: float = 0.02,
        association: Association = "interpolate",
    ) -> None:
        root = euroc_root(path)
        if root is None:
            raise DatasetError(f"{path} is not an EuRoC sequence: no mav0/cam0/data.csv with mav0/cam0/sensor.yaml")
        self.path = Path(path)
        self.root = root
        self.name = (root.parent.name if root.name == "mav0" else root.name) or str(root)
        cam_dir = root / camera_name
        list_path = cam_dir / "data.csv"
        sensor = cam_dir / "sensor.yaml"
        if not list_path.is_file() or not sensor.is_file():
            raise DatasetError(f"{cam_dir} has no data.csv and sensor.yaml (EuRoC camera folders are cam0, cam1)")
        stamps_ns, rest = read_asl_table(list_path, 2, "EuRoC image list (data.csv)")
        if len(stamps_ns) == 0:
            raise DatasetError(f"{list_path} lists no images")
        self.timestamps_ns = stamps_ns
        self.timestamps = check_timestamps(stamps_ns / NANOSECONDS, list_path)
        self.files = [cam_dir / "data" / r[0] for r in rest]
        if not self.files[0].is_file():
            raise DatasetError(f"image listed in {list_path} not found: {self.files[0]}")
        size = image_size(self.files[0])
        if camera is None:
            calib = sensor if calibration is None else Path(calibration)
            camera = read_calibration(calib, size).resolve()
        self._set_camera(camera, crop, size)
        self.body_to_camera = read_body_to_camera(sensor)

        self.groundtruth = None
        gt_path = root / "state_groundtruth_estimate0" / "data.csv"
        if gt_path.is_file():
            gt_times, world_body = read_euroc_groundtruth(gt_path)
            poses = associate_poses(self.timestamps, gt_times, world_body, max_difference, association)
            poses = poses @ self.body_to_camera  # NaN rows stay NaN
            self.groundtruth = Trajectory(self.timestamps.copy(), poses, name=f"{self.name} ground truth")

    def _load_image(self, index: int) -> np.ndarray:
        path = self.files[index]
        return self._finish_image(read_gray(path), path)
