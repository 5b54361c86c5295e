"""Live input: frames from a camera, a network stream or a video replayed in real time, through
OpenCV (the optional ``video`` extra).

Frames are timestamped by the clock (seconds since the first frame, ``time.monotonic``), and a
tracker that falls behind never builds up a backlog. The rule: a reader thread takes every frame
the source delivers and keeps only the newest one; each time the consumer asks for a frame it gets
the newest it has not had yet. A frame replaced before anyone asked for it is *skipped*, and
counted (:attr:`LiveCamera.skipped`). So the tracker always works on the latest image, at the cost
of frames it had no time for; :attr:`LiveCamera.delivered` plus :attr:`LiveCamera.skipped` is every
frame the source produced.

A local video file given as the source is played at its frame rate, as a camera would deliver
it (``realtime=False`` hands over every frame instead, as fast as they are asked for).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ddso._core import Camera, Undistorter
from ddso.datasets.base import CropSpec, Dataset, Frame
from ddso.datasets.calibration import read_calibration
from ddso.datasets.images import to_gray
from ddso.datasets.video import _import_cv2
from ddso.errors import DatasetError, InvalidInput

#: How long to wait for a source's first frame before giving up (seconds).
FIRST_FRAME_TIMEOUT = 10.0


def _source_of(source: int | str | Path) -> int | str:
    if isinstance(source, (int, np.integer)):
        return int(source)
    text = str(source)
    return int(text) if text.isdigit() else text


class LiveCamera(Dataset):
    """Frames from ``source`` as they arrive: an OpenCV device index (``0``), a stream URL
    (``rtsp://…``, ``http://…``), or a video file (played in real time).

    Parameters
    ----------
    source:
        Device index, URL or file path (a string of digits is a device index).
    camera:
        The :class:`ddso.Camera` of the delivered frames (or a :class:`ddso.Undistorter`);
        else read from ``calibration``. A live source has no calibration of its own, so one of
        the two is required.
    calibration:
        A calibration file (formats in :mod:`ddso.datasets.calibration`).
    crop:
        As for the other readers.
    realtime:
        For a video file: deliver frames at the file's frame rate, skipping by the rule of the
        module docstring (default); ``False``: every frame, in order, when asked for.
    max_frames:
        Stop after delivering this many frames.

    Iterate it once (it is a stream, not a sequence: ``len()`` and indexing are not offered);
    :meth:`close` (or the end of the iteration) releases the device.
    """

    #: Readers of a stream are not indexable; the runner checks this.
    live = True

    def __init__(
        self,
        source: int | str | Path,
        camera: Camera | Undistorter | None = None,
        calibration: str | Path | None = None,
        crop: CropSpec = True,
        realtime: bool = True,
        max_frames: int | None = None,
    ) -> None:
        self._cv2 = _import_cv2()
        self.source = _source_of(source)
        self.name = f"camera {self.source}" if isinstance(self.source, int) else Path(str(self.source)).stem
        self._file = isinstance(self.source, str) and Path(self.source).is_file()
        if isinstance(self.source, str) and not self._file and "://" not in self.source:
            raise DatasetError(f"live source {self.source!r} is neither a device index, a URL nor an existing file")
        self.realtime = bool(realtime)
        self.max_frames = None if max_frames is None else int(max_frames)
        self.skipped = 0
        self.delivered = 0
        self.timestamps = np.zeros(0)
        self._capture = self._cv2.VideoCapture(self.source)
        if not self._capture.isOpened():
            raise DatasetError(f"cannot open live source {self.source!r}")
        ok, first = self._capture.read()
        if not ok or first is None:
            self._capture.release()
            raise DatasetError(f"live source {self.source!r} delivers no frames")
        height, width = first.shape[:2]
        fps = float(self._capture.get(self._cv2.CAP_PROP_FPS))
        self.fps = fps if np.isfinite(fps) and fps > 0 else None
        if camera is None:
            if calibration is None:
                raise DatasetError(
                    f"live source {self.source!r} needs a calibration: pass calibration=FILE (ddso run --calibration) "
                    "or camera=ddso.Camera(...)"
                )
            camera = read_calibration(Path(calibration), (width, height)).resolve()
        self._set_camera(camera, crop, (width, height))
        self._first = first
        self._lock = threading.Condition()
        self._latest: tuple[int, float, np.ndarray] | None = None
        self._produced = 0
        self._ended = False
        self._stop = False
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def __len__(self) -> int:
        raise TypeError("a LiveCamera is a stream: it has no length")

    def __getitem__(self, index: int) -> Frame:
        raise TypeError("a LiveCamera is a stream: iterate it instead of indexing")

    @property
    def produced(self) -> int:
        """Frames the source delivered so far (delivered + skipped + the one waiting)."""
        return self._produced

    def _publish(self, image: np.ndarray, start: float) -> None:
        with self._lock:
            if self._latest is not None:
                self.skipped += 1  # replaced before anyone asked for it
            self._latest = (self._produced, time.monotonic() - start, image)
            self._produced += 1
            self._lock.notify_all()

    def _read_loop(self, start: float) -> None:
        try:
            period = 1.0 / self.fps if (self._file and self.realtime and self.fps) else 0.0
            image = self._first
            k = 0
            while not self._stop:
                if not self.realtime:
                    # Every frame: wait until the consumer took the previous one.
                    with self._lock:
                        while self._latest is not None and not self._stop:
                            self._lock.wait(0.1)
                if period:
                    delay = start + k * period - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                self._publish(image, start)
                k += 1
                if self.max_frames is not None and self._produced >= self.max_frames:
                    break
                ok, image = self._capture.read()
                if not ok or image is None:
                    break
        except BaseException as e:  # reported to the consumer
            self._error = e
        finally:
            with self._lock:
                self._ended = True
                self._lock.notify_all()

    def __iter__(self) -> Iterator[Frame]:
        if self._thread is not None:
            raise DatasetError("a LiveCamera can be iterated once")
        start = time.monotonic()
        self._thread = threading.Thread(target=self._read_loop, args=(start,), name="ddso-live-camera", daemon=True)
        self._thread.start()
        try:
            while True:
                with self._lock:
                    deadline = time.monotonic() + FIRST_FRAME_TIMEOUT
                    while self._latest is None and not self._ended:
                        self._lock.wait(0.05)
                        if self.delivered == 0 and time.monotonic() > deadline:
                            raise DatasetError(f"live source {self.source!r}: no frame within {FIRST_FRAME_TIMEOUT} s")
                    if self._latest is None:
                        break
                    index, timestamp, raw = self._latest
                    self._latest = None
                    self._lock.notify_all()
                image = self._finish_image(to_gray(raw, channel_order="BGR"), f"{self.name} frame {index}")
                self.delivered += 1
                yield Frame(index=self.delivered - 1, timestamp=timestamp, image=image)
            if self._error is not None:
                raise DatasetError(f"live source {self.source!r} failed: {self._error}") from self._error
        finally:
            self.close()

    def close(self) -> None:
        """Stop reading and release the source. A frame that was waiting for the consumer counts
        as skipped."""
        self._stop = True
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            with self._lock:
                self._lock.notify_all()
            thread.join(timeout=2.0)
        with self._lock:
            if self._latest is not None:
                self._latest = None
                self.skipped += 1
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def __repr__(self) -> str:
        return f"LiveCamera({self.source!r}, {self.camera!r})"
