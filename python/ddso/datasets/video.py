"""Video files, decoded with OpenCV (the optional ``video`` extra: ``pip install ddso[video]``)."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ddso._core import Camera, Undistorter
from ddso.datasets.base import CropSpec, Dataset, Frame
from ddso.datasets.calibration import read_calibration
from ddso.datasets.images import to_gray
from ddso.errors import DatasetError, InvalidInput

#: File name extensions treated as videos by :func:`ddso.datasets.open_sequence`.
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv")


def _import_cv2() -> Any:
    try:
        import cv2
    except ImportError as e:
        raise ImportError(
            "reading videos needs OpenCV, which is the optional 'video' extra of ddso: "
            "pip install 'ddso[video]' (or opencv-python-headless)"
        ) from e
    return cv2


class Video(Dataset):
    """The frames of a video file, converted to gray.

    Parameters
    ----------
    path:
        The video file (anything the installed OpenCV/FFmpeg decodes).
    camera:
        The :class:`ddso.Camera` of the video's frames (or a
        :class:`ddso.Undistorter` that rectifies them); ``None`` (default) reads ``calibration``.
    calibration:
        A calibration file (formats in :mod:`ddso.datasets.calibration`). ``None`` (default)
        looks beside the video for ``<video name>.calib.txt``, then ``calib.txt``, ``camera.txt``.
    fps:
        Frame rate for the timestamps ``index / fps``; overrides the rate stored in the file (which
        some containers get wrong).
    crop:
        ``True`` (default): the centred :func:`~ddso.datasets.base.pyramid_crop` window; ``False``;
        or ``(x0, y0, width, height)``.

    The number of frames is the count the container reports. Frames are decoded when accessed:
    reading in order is fast; jumping backwards reopens the file and skips forward, which costs
    time proportional to the target index. When the file holds fewer frames than announced,
    iterating stops at the last decodable frame with a warning, and indexing past it raises
    :class:`~ddso.errors.DatasetError`.
    """

    def __init__(
        self,
        path: str | Path,
        camera: Camera | Undistorter | None = None,
        calibration: str | Path | None = None,
        fps: float | None = None,
        crop: CropSpec = True,
    ) -> None:
        self._cv2 = _import_cv2()
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(f"video file not found: {self.path}")
        self.name = self.path.stem
        self._capture = None
        self._next = 0
        capture = self._open()
        cv2 = self._cv2
        count = int(round(capture.get(cv2.CAP_PROP_FRAME_COUNT)))
        stored_fps = float(capture.get(cv2.CAP_PROP_FPS))
        # The size comes from a decoded frame: the container's width/height can differ from what
        # the decoder delivers (rotation metadata, which OpenCV applies).
        ok, first = capture.read()
        if not ok or first is None:
            raise DatasetError(f"{self.path}: the video has no decodable frames")
        self._next = 1
        height, width = first.shape[:2]
        if count <= 0:
            # Some containers store no frame count: count by grabbing through the file once.
            count = 1
            while capture.grab():
                count += 1
            self._close()
        if fps is None:
            if not (np.isfinite(stored_fps) and stored_fps > 0):
                raise DatasetError(f"{self.path} stores no frame rate: pass fps=")
            fps = stored_fps
        elif not (np.isfinite(fps) and fps > 0):
            raise InvalidInput(f"fps must be positive, got {fps}")
        self.fps = float(fps)
        self.timestamps = np.arange(count, dtype=np.float64) / self.fps

        if camera is None:
            if calibration is not None:
                calib = Path(calibration)
            else:
                folder = self.path.parent
                candidates = [folder / f"{self.path.stem}.calib.txt", folder / "calib.txt", folder / "camera.txt"]
                calib = next((c for c in candidates if c.is_file()), None)
                if calib is None:
                    raise DatasetError(
                        f"no calibration for {self.path}: pass camera=ddso.Camera(...) or "
                        f"calibration=FILE, or write {candidates[0].name} beside the video"
                    )
            camera = read_calibration(calib, (width, height)).resolve()
        self._set_camera(camera, crop, (width, height))

    def _open(self) -> Any:
        self._close()
        capture = self._cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            raise DatasetError(f"cannot open video {self.path} (format not supported by this OpenCV build?)")
        self._capture = capture
        self._next = 0
        return capture

    def _close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def _load_image(self, index: int) -> np.ndarray:
        if self._capture is None or index < self._next:
            self._open()
        capture = self._capture
        while self._next < index:
            if not capture.grab():
                raise DatasetError(f"{self.path}: cannot decode frame {self._next} (the video ends early?)")
            self._next += 1
        ok, bgr = capture.read()
        if not ok or bgr is None:
            raise DatasetError(f"{self.path}: cannot decode frame {index} (the video ends early?)")
        self._next = index + 1
        return self._finish_image(to_gray(bgr, channel_order="BGR"), f"{self.path} frame {index}")

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            try:
                frame = self[i]
            except DatasetError:
                if i == 0:
                    raise
                warnings.warn(f"{self.path}: only {i} of the {len(self)} announced frames could be decoded")
                return
            yield frame

    def close(self) -> None:
        """Release the decoder (it is reopened on the next access)."""
        self._close()

    def __del__(self) -> None:
        try:
            self._close()
        except Exception:
            pass
