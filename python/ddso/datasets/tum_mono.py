"""TUM monoVO sequences (DSO's own benchmark layout): wide-angle frames with a FOV lens, exposure
times, and a photometric calibration.

A sequence folder holds::

    images.zip       the frames (or a folder images/), named in order (00000.jpg ...)
    times.txt        "id timestamp exposure_ms" per frame (the exposure column is optional)
    camera.txt       DSO's calibration: FOV (or RadTan, equidistant) lens and the rectified size
    pcalib.txt       optional: the inverse response G⁻¹ (256 values)
    vignette.png     optional: the vignette V, for the stored (distorted) frames
    groundtruthSync.txt / groundtruth.txt   optional: TUM-format poses, associated by time

Frames are rectified with the calibration's lens model (the vignette too, so ``G⁻¹(I) / V`` is
computed on the rectified pixels) and cropped like every reader's.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from ddso._core import Camera, Undistorter
from ddso.datasets.base import CropSpec, Dataset, check_timestamps
from ddso.datasets.calibration import read_calibration
from ddso.datasets.folder import list_images, natural_key
from ddso.datasets.images import IMAGE_EXTENSIONS, image_size, read_gray
from ddso.datasets.tum import associate_poses, read_tum_poses
from ddso.errors import DatasetError
from ddso.io import read_number_table
from ddso.trajectory import Trajectory

GROUNDTRUTH_NAMES = ("groundtruthSync.txt", "groundtruth.txt")


def is_tum_mono(path: Path) -> bool:
    """Whether ``path`` looks like a TUM monoVO sequence: ``camera.txt``, ``times.txt`` and the
    frames as ``images.zip`` or ``images/``, with ``pcalib.txt`` or ``vignette.png`` or a
    three-column ``times.txt``."""
    if not ((path / "camera.txt").is_file() and (path / "times.txt").is_file()):
        return False
    if not ((path / "images.zip").is_file() or (path / "images").is_dir()):
        return False
    if (path / "pcalib.txt").is_file() or (path / "vignette.png").is_file():
        return True
    rows = read_number_table(path / "times.txt", "times file")
    return bool(rows) and len(rows[0][1]) == 3


class TumMonoVO(Dataset):
    """A TUM monoVO sequence folder (see the module docstring).

    Parameters
    ----------
    path:
        The sequence folder.
    camera:
        A :class:`ddso.Camera` (pinhole frames) or :class:`ddso.Undistorter` instead of
        ``camera.txt``.
    calibration:
        A calibration file (relative to the folder or absolute) instead of ``camera.txt``.
    crop:
        As for :class:`~ddso.datasets.kitti.KittiOdometry`: the centred pyramid-friendly crop
        window by default, ``False`` for whole rectified frames, or ``(x0, y0, w, h)``.
    photometric:
        Use ``pcalib.txt``, ``vignette.png`` and the exposure times (default ``True``).
    groundtruth:
        A TUM-format trajectory file; ``None`` looks for ``groundtruthSync.txt`` and
        ``groundtruth.txt``; ``False`` ignores them.
    """

    def __init__(
        self,
        path: str | Path,
        camera: Camera | Undistorter | None = None,
        calibration: str | Path | None = None,
        crop: CropSpec = True,
        photometric: bool = True,
        groundtruth: str | Path | bool | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"TUM monoVO folder not found: {self.path}")
        self.name = self.path.name
        self._zip: zipfile.ZipFile | None = None
        if (self.path / "images").is_dir():
            self.files: list[str | Path] = list(list_images(self.path / "images"))
        elif (self.path / "images.zip").is_file():
            try:
                with zipfile.ZipFile(self.path / "images.zip") as z:
                    names = [n for n in z.namelist() if Path(n).suffix.lower() in IMAGE_EXTENSIONS]
            except (zipfile.BadZipFile, OSError) as e:
                raise DatasetError(f"cannot read {self.path / 'images.zip'}: {e}") from None
            self.files = sorted(names, key=lambda n: natural_key(Path(n)))
        else:
            raise DatasetError(f"{self.path} has neither images.zip nor images/")
        if not self.files:
            raise DatasetError(f"no images in {self.path / 'images.zip'} or {self.path / 'images'}")

        rows = read_number_table(self.path / "times.txt", "times file")
        if len(rows) != len(self.files):
            raise DatasetError(f"{self.path / 'times.txt'} has {len(rows)} rows but there are {len(self.files)} images")
        try:
            table = np.array([[float(f) for f in fields] for _, fields in rows], dtype=np.float64)
        except ValueError as e:
            raise DatasetError(f"{self.path / 'times.txt'}: expected 'id timestamp [exposure_ms]' rows ({e})") from None
        if table.ndim != 2 or table.shape[1] not in (2, 3):
            raise DatasetError(f"{self.path / 'times.txt'}: expected 'id timestamp [exposure_ms]' rows")
        self.timestamps = check_timestamps(table[:, 1].copy(), self.path / "times.txt")

        size = self._stored_size()
        if camera is None:
            camera = read_calibration(self.path / (calibration or "camera.txt"), size).resolve()
        self._set_camera(camera, crop, size)

        self.photometric = None
        self.exposures = None
        if photometric:
            from ddso.photometric import PhotometricCalibration

            cal = PhotometricCalibration.load(self.path)
            if cal is not None:
                if self.undistorter is not None:
                    cal = cal.rectified(self.undistorter)
                self.photometric = cal.cropped(self.crop_window)
            if table.shape[1] == 3:
                exposures = table[:, 2]
                if not np.all(np.isfinite(exposures) & (exposures > 0)):
                    raise DatasetError(f"{self.path / 'times.txt'}: exposure times must be positive")
                self.exposures = exposures.copy()
        self.groundtruth = self._read_groundtruth(groundtruth)

    def _stored_size(self) -> tuple[int, int]:
        first = self.files[0]
        if isinstance(first, Path):
            return image_size(first)
        from PIL import Image

        with Image.open(io.BytesIO(self._member(first))) as im:
            return im.size

    def _member(self, name: str) -> bytes:
        if self._zip is None:
            self._zip = zipfile.ZipFile(self.path / "images.zip")
        try:
            return self._zip.read(name)
        except (KeyError, zipfile.BadZipFile, OSError) as e:
            raise DatasetError(f"cannot read {name} from {self.path / 'images.zip'}: {e}") from None

    def _read_groundtruth(self, groundtruth: str | Path | bool | None) -> Trajectory | None:
        if groundtruth is False:
            return None
        if groundtruth is None or groundtruth is True:
            found = [self.path / n for n in GROUNDTRUTH_NAMES if (self.path / n).is_file()]
            if not found:
                return None
            gt_path = found[0]
        else:
            gt_path = Path(groundtruth)
        gt_times, gt_poses = read_tum_poses(gt_path)
        poses = associate_poses(self.timestamps, gt_times, gt_poses)
        return Trajectory(self.timestamps.copy(), poses, name=f"{self.name} ground truth")

    def _load_image(self, index: int) -> np.ndarray:
        name = self.files[index]
        if isinstance(name, Path):
            return self._finish_image(read_gray(name), name)
        source = f"{self.path / 'images.zip'}:{name}"
        try:
            image = read_gray(io.BytesIO(self._member(name)))
        except DatasetError as e:
            raise DatasetError(f"cannot decode {source}: {e}") from None
        return self._finish_image(image, source)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_zip"] = None  # an open archive does not pickle; it is reopened on demand
        return state

    def close(self) -> None:
        """Close the zip archive (reopened when a frame is read again)."""
        if self._zip is not None:
            self._zip.close()
            self._zip = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
