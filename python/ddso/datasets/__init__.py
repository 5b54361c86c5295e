"""Dataset readers: sequences of grayscale frames with timestamps, a camera and ground truth.

Every reader yields 2-D uint8 images (colour converted with the BT.601 luma weights, 16-bit
scaled to 8-bit; float32 in the same units when a distorted camera's frames are rectified by a
:class:`ddso.Undistorter`), cropped by default to the centred :func:`~ddso.datasets.base.pyramid_crop`
window so a 5-level pyramid halves exactly (``camera`` is the camera after the crop, ``crop=False``
keeps whole images), float64 ``timestamps`` in seconds, and ``groundtruth`` (a
:class:`~ddso.trajectory.Trajectory` with one camera-to-world pose per frame, NaN where unknown) or
``None``. Images are read when a frame is accessed, so opening a long sequence is cheap.

- :class:`KittiOdometry`: KITTI odometry layout (``calib.txt``, ``times.txt``, ``image_0/``, ...)
- :class:`TumRgbd`: TUM RGB-D layout (``rgb.txt``, ``groundtruth.txt``)
- :class:`EurocMav`: EuRoC MAV / ASL layout (``mav0/cam0/data.csv``, ``sensor.yaml``)
- :class:`TumMonoVO`: TUM monoVO layout (``images.zip``, ``times.txt`` with exposures, FOV
  ``camera.txt``, ``pcalib.txt``, ``vignette.png``)
- :class:`ImageFolder`: any folder of images with a small calibration file
- :class:`Video`: a video file (needs the optional OpenCV dependency)
- :class:`LiveCamera`: a camera, stream or video replayed in real time, as frames arrive (OpenCV)
- :func:`open_sequence`: pick the reader from what a path holds
- :func:`~ddso.datasets.synthetic.render_sequence`: rendered sequences with exact poses and depth
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ddso.datasets.base import CROP_MULTIPLE, Dataset, Frame, pyramid_crop
from ddso.datasets.euroc import EurocMav, euroc_root
from ddso.datasets.folder import ImageFolder
from ddso.datasets.kitti import KittiOdometry
from ddso.datasets.live import LiveCamera
from ddso.datasets.synthetic import SyntheticSequence, load_synthetic, render_sequence
from ddso.datasets.tum import TumRgbd
from ddso.datasets.tum_mono import TumMonoVO, is_tum_mono
from ddso.datasets.video import VIDEO_EXTENSIONS, Video
from ddso.errors import DatasetError

__all__ = [
    "CROP_MULTIPLE",
    "Dataset",
    "EurocMav",
    "Frame",
    "ImageFolder",
    "KittiOdometry",
    "LiveCamera",
    "SyntheticSequence",
    "TumRgbd",
    "TumMonoVO",
    "Video",
    "load_synthetic",
    "open_sequence",
    "pyramid_crop",
    "render_sequence",
    "sequence_kind",
]

_KITTI_CAMERAS = ("image_0", "image_1", "image_2", "image_3")


def sequence_kind(path: str | Path) -> str:
    """Which reader :func:`open_sequence` would use for ``path``: ``"video"``, ``"kitti"``,
    ``"tum"``, ``"euroc"``, ``"tum-mono"`` or ``"folder"``.

    The rules, in order: a file with a video extension → video; a folder with ``calib.txt``,
    ``times.txt`` and one of ``image_0/`` … ``image_3/`` → KITTI layout; a folder with ``rgb.txt``
    → TUM RGB-D; a folder with ``mav0/cam0/data.csv`` and ``sensor.yaml`` (or that ``mav0`` folder)
    → EuRoC MAV; a folder with ``camera.txt``, ``times.txt`` and ``images.zip`` or ``images/`` plus
    a photometric calibration or exposure times → TUM monoVO; any other folder → image folder.
    """
    p = Path(path)
    if p.is_file():
        if p.suffix.lower() in VIDEO_EXTENSIONS:
            return "video"
        raise DatasetError(f"{p} is a file but not a video ({', '.join(VIDEO_EXTENSIONS)}); give a folder or a video")
    if not p.is_dir():
        raise DatasetError(f"sequence not found: {p}")
    if (p / "calib.txt").is_file() and (p / "times.txt").is_file() and any((p / c).is_dir() for c in _KITTI_CAMERAS):
        return "kitti"
    if (p / "rgb.txt").is_file():
        return "tum"
    if euroc_root(p) is not None:
        return "euroc"
    if is_tum_mono(p):
        return "tum-mono"
    return "folder"


def open_sequence(path: str | Path, **kwargs: Any) -> Dataset:
    """Open ``path`` with the reader its contents suggest (see :func:`sequence_kind`), passing
    ``kwargs`` on to it. For the KITTI layout without a ``camera`` argument, the lowest-numbered
    camera folder present is used (``image_0`` when there)."""
    kind = sequence_kind(path)
    if kind == "video":
        return Video(path, **kwargs)
    if kind == "kitti":
        if "camera" not in kwargs:
            kwargs["camera"] = next(c for c in _KITTI_CAMERAS if (Path(path) / c).is_dir())
        return KittiOdometry(path, **kwargs)
    if kind == "tum":
        return TumRgbd(path, **kwargs)
    if kind == "euroc":
        return EurocMav(path, **kwargs)
    if kind == "tum-mono":
        return TumMonoVO(path, **kwargs)
    return ImageFolder(path, **kwargs)
