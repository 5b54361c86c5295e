"""KITTI odometry sequences (and other data stored in their layout).

A sequence folder holds::

    calib.txt        lines "P0: ...", "P1: ...", ...: 3×4 projection matrices, 12 numbers each
    times.txt        one timestamp (seconds) per frame
    image_0/         000000.png, 000001.png, ...   (image_1, image_2, image_3 for the other cameras)
    poses.txt        optional: ground truth, 12 numbers per frame (3×4 camera-to-world, camera 0)

The official ground-truth poses live in ``poses/NN.txt`` beside ``sequences/``; they are found
there too when the sequence folder has no ``poses.txt``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ddso._core import Camera
from ddso.datasets.base import CropSpec, Dataset, check_timestamps
from ddso.datasets.calibration import parse_projection_line
from ddso.datasets.images import image_size, read_gray
from ddso.errors import DatasetError, InvalidInput
from ddso.io import load_timestamps, load_trajectory, read_number_table
from ddso.trajectory import Trajectory

_CAMERA_NAME = re.compile(r"^(?:image_|P)?([0-3])$")


def _camera_number(camera: str | int) -> int:
    match = _CAMERA_NAME.match(str(camera))
    if not match:
        raise InvalidInput(f"KITTI camera must be one of image_0 .. image_3 (or 0 .. 3), got {camera!r}")
    return int(match.group(1))


def read_kitti_calibration(path: Path, camera: int) -> np.ndarray:
    """The 3×4 projection matrix ``P<camera>`` of a KITTI ``calib.txt`` (``P_rect_0<camera>``, the
    name in KITTI raw's calib_cam_to_cam.txt, is accepted too)."""
    rows = read_number_table(path, "KITTI calibration file")
    found: dict[str, list[str]] = {}
    for _, fields in rows:
        key = fields[0].rstrip(":")
        if fields[0].endswith(":"):
            found[key] = fields[1:]
    for key in (f"P{camera}", f"P_rect_0{camera}"):
        if key in found:
            parse_projection_line(found[key], path, key)  # checks the count
            return np.array([float(v) for v in found[key]]).reshape(3, 4)
    have = ", ".join(k for k in found if k.startswith("P")) or "none"
    raise DatasetError(f"{path} has no P{camera} line for camera image_{camera} (projection lines: {have})")


class KittiOdometry(Dataset):
    """A KITTI odometry sequence, e.g. ``KittiOdometry("dataset/sequences/07")``.

    Parameters
    ----------
    path:
        The sequence folder (see the module docstring for its layout).
    camera:
        Which camera's images to read: ``"image_0"`` (left gray, default), ``"image_1"``,
        ``"image_2"``, ``"image_3"`` (or 0–3). The intrinsics come from its ``P<i>`` line of
        ``calib.txt``. KITTI's colour cameras are converted to gray.
    crop:
        ``True`` (default): crop every image to the centred :func:`~ddso.datasets.base.pyramid_crop`
        window (KITTI's 1241×376 → 1232×368 at (4, 4)) so that a 5-level pyramid halves exactly;
        ``camera`` is the cropped camera (cx, cy shifted by the offsets). ``False``: whole images.
        Or an explicit window ``(x0, y0, width, height)``.
    photometric:
        ``True`` (default): use DSO's photometric calibration files when the folder has them
        (``pcalib.txt``, ``vignette.png``; the tracker then undoes the response and vignetting)
        and the exposure times in ``exposures.txt``; ``False``: ignore them.
    poses:
        The ground-truth file: ``None`` (default) looks for ``poses.txt`` in the folder, then for the
        official ``../../poses/<name>.txt``; a path to use that file; ``False`` for none.

    ``groundtruth`` has one pose per frame, for the chosen camera: KITTI's poses are those of
    camera 0, so for cameras 1–3 each pose is moved by that camera's offset from camera 0 (from
    the projection matrices of the rectified cameras, which all share camera 0's orientation).
    Images are read when a frame is accessed.
    """

    def __init__(
        self,
        path: str | Path,
        camera: str | int = "image_0",
        crop: CropSpec = True,
        poses: str | Path | bool | None = None,
        photometric: bool = True,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"KITTI sequence folder not found: {self.path}")
        self.name = self.path.name
        number = _camera_number(camera)
        self.camera_name = f"image_{number}"

        projection = read_kitti_calibration(self.path / "calib.txt", number)
        image_dir = self.path / self.camera_name
        if not image_dir.is_dir():
            raise DatasetError(f"{self.path} has no {self.camera_name}/ folder of images")
        self.files = sorted(p for p in image_dir.iterdir() if p.suffix.lower() == ".png")
        if not self.files:
            raise DatasetError(f"{image_dir} has no .png images")
        times_path = self.path / "times.txt"
        if not times_path.is_file():
            raise DatasetError(f"{self.path} has no times.txt")
        self.timestamps = check_timestamps(load_timestamps(times_path, "KITTI times file"), times_path)
        if len(self.timestamps) != len(self.files):
            raise DatasetError(
                f"{times_path} has {len(self.timestamps)} timestamps but {image_dir} has "
                f"{len(self.files)} images"
            )

        width, height = image_size(self.files[0])
        fx, fy, cx, cy = projection[0, 0], projection[1, 1], projection[0, 2], projection[1, 2]
        self._set_camera(Camera(fx, fy, cx, cy, width, height), crop, (width, height))

        self.groundtruth = None
        poses_path = self._find_poses(poses)
        if poses_path is not None:
            gt = load_trajectory(poses_path, format="kitti").poses
            if len(gt) != len(self.files):
                raise DatasetError(
                    f"{poses_path} has {len(gt)} poses but the sequence has {len(self.files)} frames"
                )
            if number != 0:
                # P_i = K [I | t_i]: a point x in camera 0 is x + t_i in camera i, so camera i's
                # centre is at -t_i in camera 0 coordinates: T_w,ci = T_w,c0 · [I  -t_i].
                k = projection[:, :3]
                t_i = np.linalg.solve(k, projection[:, 3])
                offset = np.eye(4)
                offset[:3, 3] = -t_i
                gt = gt @ offset
            self.groundtruth = Trajectory(self.timestamps.copy(), gt, name=f"{self.name} ground truth")

        # Photometric calibration and exposure times (DSO's files), when the folder has them.
        self.photometric = None
        self.exposures = None
        if photometric:
            from ddso.photometric import PhotometricCalibration

            cal = PhotometricCalibration.load(self.path)
            self.photometric = cal.cropped(self.crop_window) if cal is not None else None
            exposures = self.path / "exposures.txt"
            if exposures.is_file():
                values = load_timestamps(exposures, "exposure times file")
                if len(values) != len(self.files) or not np.all(values > 0):
                    raise DatasetError(f"{exposures} must hold one positive exposure time per frame")
                self.exposures = values

    def _find_poses(self, poses: str | Path | bool | None) -> Path | None:
        if poses is False:
            return None
        if poses is not None and poses is not True:
            p = Path(poses)
            if not p.is_file():
                raise DatasetError(f"ground-truth poses file not found: {p}")
            return p
        for candidate in (self.path / "poses.txt", self.path.parent.parent / "poses" / f"{self.name}.txt"):
            if candidate.is_file():
                return candidate
        if poses is True:
            raise DatasetError(f"no ground-truth poses for {self.path} (looked for poses.txt)")
        return None

    def _load_image(self, index: int) -> np.ndarray:
        path = self.files[index]
        return self._finish_image(read_gray(path), path)
