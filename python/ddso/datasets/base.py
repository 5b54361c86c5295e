"""What every dataset has: frames with timestamps, a camera, and (when known) ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Union

import numpy as np

from ddso._core import Camera, Undistorter
from ddso.errors import CalibrationError, DatasetError, InvalidInput
from ddso.trajectory import Trajectory

#: How a reader crops its images: ``True`` (the :func:`pyramid_crop` window), ``False`` (no crop),
#: or an explicit window ``(x0, y0, width, height)``.
CropSpec = Union[bool, tuple[int, int, int, int]]

#: Both image sides of a cropped image are multiples of this (four halvings: a 5-level pyramid).
CROP_MULTIPLE = 16


@dataclass(frozen=True)
class Frame:
    """One input frame: a 2-D grayscale image (uint8, or float32 in 0..255 units), its timestamp
    in seconds, its index in the sequence, and its exposure time when the dataset knows it."""

    index: int
    timestamp: float
    image: np.ndarray
    exposure: float | None = None


def pyramid_crop(width: int, height: int, multiple: int = CROP_MULTIPLE) -> tuple[int, int, int, int]:
    """The centred crop window ``(x0, y0, w, h)`` whose sides are the largest multiples of
    ``multiple`` that fit, so that the image pyramid can halve four times.

    Examples: 1241×376 → 1232×368 at (4, 4); 1226×370 → 1216×368 at (5, 1); 640×480 unchanged.
    """
    w = (width // multiple) * multiple
    h = (height // multiple) * multiple
    if w == 0 or h == 0:
        w, h = width, height
    return (width - w) // 2, (height - h) // 2, w, h


def resolve_crop(crop: CropSpec, width: int, height: int) -> tuple[int, int, int, int] | None:
    """The crop window ``(x0, y0, w, h)`` that ``crop`` asks for on a ``width``×``height`` image,
    or ``None`` when the image is used whole (no crop asked, or the window is the whole image)."""
    if crop is True:
        window = pyramid_crop(width, height)
    elif crop is False or crop is None:
        return None
    else:
        try:
            window = tuple(int(v) for v in crop)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise InvalidInput(f"crop must be True, False or (x0, y0, width, height), got {crop!r}") from None
        if len(window) != 4:
            raise InvalidInput(f"crop must be True, False or (x0, y0, width, height), got {crop!r}")
        x0, y0, w, h = window
        if x0 < 0 or y0 < 0 or w <= 0 or h <= 0 or x0 + w > width or y0 + h > height:
            raise InvalidInput(f"crop window {window} does not fit in a {width}×{height} image")
    if window == (0, 0, width, height):
        return None
    return window  # type: ignore[return-value]


def check_timestamps(timestamps: np.ndarray, source: object) -> np.ndarray:
    """``timestamps`` as float64 seconds, checked to be finite and strictly increasing (the first
    offending line is named in the :class:`~ddso.errors.DatasetError`)."""
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    bad = np.flatnonzero(~np.isfinite(t))
    if len(bad):
        raise DatasetError(f"{source}: timestamp {bad[0]} is not finite")
    step = np.flatnonzero(np.diff(t) <= 0)
    if len(step):
        i = int(step[0])
        raise DatasetError(
            f"{source}: timestamps must increase, but entry {i + 1} ({t[i + 1]!r}) follows {t[i]!r}"
        )
    return t


class Dataset:
    """Base class of the dataset readers.

    Subclasses set ``camera`` (the camera of the images they yield, after cropping), ``timestamps``
    and ``groundtruth`` (a :class:`~ddso.trajectory.Trajectory` of camera-to-world poses, one per
    frame, or ``None``), and implement :meth:`_load_image` for one frame index. Iterating yields
    :class:`Frame` objects in order.
    """

    camera: Camera
    timestamps: np.ndarray
    groundtruth: Trajectory | None = None
    #: Photometric calibration of the images (:class:`ddso.photometric.PhotometricCalibration`),
    #: when known; the tracker then uses it.
    photometric: object | None = None
    #: Exposure time per frame, when known.
    exposures: np.ndarray | None = None
    name: str = ""
    #: The pinhole camera of the images before cropping (``camera`` when nothing is cropped).
    uncropped_camera: Camera | None = None
    #: The camera of the images as stored (before rectification and cropping).
    stored_camera: Camera | None = None
    #: Rectifies the stored frames when the camera has lens distortion (else ``None``).
    undistorter: Undistorter | None = None
    #: The crop window ``(x0, y0, w, h)`` applied to every stored image, or ``None``.
    crop_window: tuple[int, int, int, int] | None = None

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"frame {index} out of range for a sequence of {n} frames")
        exposures = getattr(self, "exposures", None)
        exposure = float(exposures[index]) if exposures is not None else None
        return Frame(index=index, timestamp=float(self.timestamps[index]), image=self._load_image(index), exposure=exposure)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def _load_image(self, index: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    # Helpers for the readers of stored images ------------------------------------------------

    def _set_camera(self, camera: Camera | Undistorter, crop: CropSpec, image_size: tuple[int, int] | None = None) -> None:
        """Set ``stored_camera`` (the camera of the stored images), ``undistorter`` (when
        ``camera`` is a :class:`~ddso.Undistorter`: the frames are rectified with it),
        ``uncropped_camera`` (the pinhole camera after rectification), ``crop_window`` and
        ``camera`` (the camera of the images this dataset yields, intrinsics shifted by the crop
        offset). ``image_size`` ``(width, height)`` of the stored images is checked against the
        camera's when given."""
        if isinstance(camera, Undistorter):
            self.undistorter = camera
            stored, rectified = camera.input_camera, camera.camera
        elif isinstance(camera, Camera):
            self.undistorter = None
            stored = rectified = camera
        else:
            raise InvalidInput(f"camera must be a ddso.Camera or a ddso.Undistorter, got {type(camera).__name__}")
        if image_size is not None and tuple(image_size) != (stored.width, stored.height):
            raise CalibrationError(
                f"the camera is for {stored.width}×{stored.height} images, but the images of "
                f"{self.name or 'this sequence'} are {image_size[0]}×{image_size[1]}"
            )
        self.stored_camera = stored
        self.uncropped_camera = rectified
        self.crop_window = resolve_crop(crop, rectified.width, rectified.height)
        self.camera = rectified.cropped(*self.crop_window) if self.crop_window else rectified

    def _finish_image(self, image: np.ndarray, source: object) -> np.ndarray:
        """Check that a stored image has the calibrated size, rectify it when the camera is
        distorted, then crop it."""
        cam = self.stored_camera
        if cam is not None and image.shape != (cam.height, cam.width):
            raise CalibrationError(
                f"{source} is {image.shape[1]}×{image.shape[0]} pixels, but the calibration is "
                f"for {cam.width}×{cam.height}"
            )
        if self.undistorter is not None:
            image = self.undistorter(image)
        if self.crop_window is not None:
            x0, y0, w, h = self.crop_window
            image = np.ascontiguousarray(image[y0 : y0 + h, x0 : x0 + w])
        return image

    def __repr__(self) -> str:
        gt = "with" if self.groundtruth is not None else "without"
        return f"{type(self).__name__}({self.name!r}, {len(self)} frames, {self.camera!r}, {gt} ground truth)"
