"""A folder of images: the simplest way to bring your own sequence.

Layout::

    my_sequence/
        calib.txt          the intrinsics (formats below; camera.txt or calibration.txt also found)
        times.txt          optional: one timestamp (seconds) per image, in image order
        poses.txt          optional: ground truth, KITTI format (12 numbers per image)
        groundtruth.txt    optional: ground truth, TUM format (associated to the images by time)
        0001.png 0002.png ...   (or in a subfolder images/, image_0/, rgb/ or frames/)

Images (png, jpg, jpeg, pgm, ppm, bmp, tif, tiff) are sorted by name in natural order, so
``img2.png`` comes before ``img10.png``. The simplest ``calib.txt`` is one line
``fx fy cx cy width height`` in pixels (pixel centres at integer coordinates), e.g.::

    # fx fy cx cy width height
    525.0 525.0 319.5 239.5 640 480

or ``key: value`` lines (``fx: 525.0`` ...); see :mod:`ddso.datasets.calibration` for all accepted
formats. Without ``times.txt``, timestamps are ``index / fps``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ddso._core import Camera, Undistorter
from ddso.datasets.base import CropSpec, Dataset, check_timestamps
from ddso.datasets.calibration import read_calibration
from ddso.datasets.images import IMAGE_EXTENSIONS, image_size, read_gray
from ddso.datasets.tum import CALIBRATION_NAMES, associate_poses, find_calibration
from ddso.errors import DatasetError, InvalidInput
from ddso.io import load_timestamps, load_trajectory, read_number_table
from ddso.trajectory import Trajectory

#: Subfolders searched for images when the folder itself has none.
IMAGE_SUBFOLDERS = ("images", "image_0", "rgb", "frames")


def natural_key(path: Path) -> list:
    """Sort key that orders runs of digits by value: ``a2`` < ``a10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


def list_images(folder: Path) -> list[Path]:
    """The image files directly in ``folder``, in natural order."""
    return sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")),
        key=natural_key,
    )


class ImageFolder(Dataset):
    """The images of a folder, in natural name order (see the module docstring for the layout).

    Parameters
    ----------
    path:
        The folder.
    camera:
        The :class:`ddso.Camera` of the stored images (or a :class:`ddso.Undistorter`
        that rectifies them, for a camera with lens distortion); ``None`` (default) reads the calibration
        file, rectifying the frames when it gives lens distortion.
    calibration:
        The calibration file, relative to the folder or absolute; ``None`` (default) uses the first
        of ``calib.txt``, ``camera.txt``, ``calibration.txt`` found in the folder.
    fps:
        Frame rate for synthesized timestamps ``index / fps``. Used when there is no times file;
        when given it overrides ``times.txt``.
    times:
        The timestamps file (one number per line), relative to the folder or absolute; used if it
        exists. ``None`` to ignore it.
    crop:
        ``True`` (default): the centred :func:`~ddso.datasets.base.pyramid_crop` window; ``False``;
        or ``(x0, y0, width, height)``.
    groundtruth:
        ``None`` (default): ``poses.txt`` (KITTI format, one pose per image) or ``groundtruth.txt``
        (TUM format, interpolated at the image timestamps as in
        :class:`~ddso.datasets.tum.TumRgbd`) if present; a path to such a file; ``False`` for
        none.
    """

    def __init__(
        self,
        path: str | Path,
        camera: Camera | Undistorter | None = None,
        calibration: str | Path | None = None,
        fps: float | None = None,
        times: str | Path | None = "times.txt",
        crop: CropSpec = True,
        groundtruth: str | Path | bool | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"image folder not found: {self.path}")
        self.name = self.path.name
        self.files = list_images(self.path)
        if not self.files:
            for sub in IMAGE_SUBFOLDERS:
                if (self.path / sub).is_dir():
                    self.files = list_images(self.path / sub)
                    if self.files:
                        break
        if not self.files:
            raise DatasetError(
                f"no images ({', '.join(e[1:] for e in IMAGE_EXTENSIONS)}) in {self.path} "
                f"or its subfolders {', '.join(IMAGE_SUBFOLDERS)}"
            )
        n = len(self.files)

        times_path = None if times is None else self.path / times
        if fps is not None:
            if not (np.isfinite(fps) and fps > 0):
                raise InvalidInput(f"fps must be positive, got {fps}")
            self.timestamps = np.arange(n, dtype=np.float64) / float(fps)
        elif times_path is not None and times_path.is_file():
            values = load_timestamps(times_path, "times file")
            if len(values) != n:
                raise DatasetError(f"{times_path} has {len(values)} timestamps but {self.path} has {n} images")
            self.timestamps = check_timestamps(np.array(values), times_path)
        else:
            raise DatasetError(
                f"{self.path} has no {times or 'times file'}: pass fps= to number the frames index / fps"
            )

        size = image_size(self.files[0])
        if camera is None:
            calib = self.path / calibration if calibration is not None else find_calibration(self.path)
            if calib is None:
                raise DatasetError(
                    f"no calibration for {self.path}: write {CALIBRATION_NAMES[0]} "
                    f"('fx fy cx cy width height' in pixels) or pass camera=ddso.Camera(...)"
                )
            camera = read_calibration(calib, size).resolve()
        self._set_camera(camera, crop, size)
        self.groundtruth = self._read_groundtruth(groundtruth)

    def _read_groundtruth(self, groundtruth: str | Path | bool | None) -> Trajectory | None:
        if groundtruth is False:
            return None
        if groundtruth is None or groundtruth is True:
            candidates = [self.path / "poses.txt", self.path / "groundtruth.txt"]
            found = [p for p in candidates if p.is_file()]
            if not found:
                if groundtruth is True:
                    raise DatasetError(f"no poses.txt or groundtruth.txt in {self.path}")
                return None
            gt_path = found[0]
        else:
            gt_path = self.path / groundtruth
            if not gt_path.is_file():
                raise DatasetError(f"ground-truth file not found: {gt_path}")
        rows = read_number_table(gt_path, "ground-truth file")
        is_kitti = bool(rows) and len(rows[0][1]) == 12
        traj = load_trajectory(gt_path, format="kitti" if is_kitti else "tum")
        n = len(self.files)
        if is_kitti:
            # KITTI format: row i is image i.
            if len(traj) != n:
                raise DatasetError(f"{gt_path} has {len(traj)} poses but {self.path} has {n} images")
            poses = traj.poses
        else:
            valid = traj.valid
            poses = associate_poses(self.timestamps, traj.timestamps[valid], traj.poses[valid])
        return Trajectory(self.timestamps.copy(), poses, name=f"{self.name} ground truth")

    def _load_image(self, index: int) -> np.ndarray:
        path = self.files[index]
        return self._finish_image(read_gray(path), path)

