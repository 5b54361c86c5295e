"""Photometric calibration files (DSO's format): ``pcalib.txt`` — the inverse response G⁻¹, 256
numbers, one per 8-bit level — and ``vignette.png`` — the vignette V (8- or 16-bit, any scale).
The tracker (in Rust) applies ``G⁻¹(I) / V`` to every frame; this module only reads the files and
rectifies and crops the vignette like the images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ddso.errors import CalibrationError, DatasetError


@dataclass(frozen=True)
class PhotometricCalibration:
    """An inverse response (256 values) and an optional vignette image (H, W)."""

    inverse_response: np.ndarray
    vignette: np.ndarray | None = None

    def __post_init__(self) -> None:
        g = np.asarray(self.inverse_response, dtype=np.float64).reshape(-1)
        if g.shape != (256,):
            raise CalibrationError(f"the inverse response must have 256 values, got {g.size}")
        object.__setattr__(self, "inverse_response", g)
        if self.vignette is not None:
            v = np.asarray(self.vignette, dtype=np.float32)
            if v.ndim != 2:
                raise CalibrationError(f"the vignette must be a 2-D image, got shape {v.shape}")
            object.__setattr__(self, "vignette", v)

    @classmethod
    def load(cls, folder: str | Path) -> "PhotometricCalibration | None":
        """The calibration in ``folder`` (``pcalib.txt`` and/or ``vignette.png``), or None."""
        folder = Path(folder)
        pcalib, vig = folder / "pcalib.txt", folder / "vignette.png"
        if not pcalib.is_file() and not vig.is_file():
            return None
        g = np.arange(256, dtype=np.float64)
        if pcalib.is_file():
            try:
                g = np.array(pcalib.read_text(encoding="utf-8").split(), dtype=np.float64)
            except ValueError as e:
                raise DatasetError(f"{pcalib}: not a list of numbers ({e})") from None
            if g.size != 256:
                raise DatasetError(f"{pcalib} must hold 256 numbers (the inverse response), got {g.size}")
        return cls(g, read_vignette(vig) if vig.is_file() else None)

    def cropped(self, window: tuple[int, int, int, int] | None) -> "PhotometricCalibration":
        """The same calibration for images cropped to ``(x0, y0, w, h)``."""
        if window is None or self.vignette is None:
            return self
        x0, y0, w, h = window
        return PhotometricCalibration(self.inverse_response, np.ascontiguousarray(self.vignette[y0 : y0 + h, x0 : x0 + w]))

    def rectified(self, undistorter: object) -> "PhotometricCalibration":
        """The same calibration for frames rectified by ``undistorter`` (a
        :class:`ddso.Undistorter`): the vignette, given for the stored frames, is resampled the
        same way."""
        if self.vignette is None:
            return self
        cam = undistorter.input_camera  # type: ignore[attr-defined]
        if self.vignette.shape != (cam.height, cam.width):
            raise CalibrationError(
                f"the vignette is {self.vignette.shape[1]}×{self.vignette.shape[0]} but the stored "
                f"frames are {cam.width}×{cam.height}"
            )
        return PhotometricCalibration(self.inverse_response, undistorter(self.vignette))  # type: ignore[operator]


def read_vignette(path: str | Path) -> np.ndarray:
    """A vignette image (8- or 16-bit PNG, any scale; colour is averaged) as float32."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            vignette = np.asarray(im).astype(np.float32)
    except OSError as e:
        raise DatasetError(f"cannot read the vignette {path}: {e}") from None
    return vignette.mean(axis=2) if vignette.ndim == 3 else vignette


def save_vignette(path: str | Path, vignette: np.ndarray) -> None:
    """Write ``vignette`` as DSO's ``vignette.png``: 16 bits, its maximum at 65535."""
    from PIL import Image

    v = np.asarray(vignette, dtype=np.float64)
    if v.ndim != 2 or not np.all(np.isfinite(v)) or v.max() <= 0:
        raise CalibrationError(f"a vignette must be a finite, positive 2-D image, got shape {v.shape}")
    Image.fromarray(np.clip(np.rint(v / v.max() * 65535.0), 0, 65535).astype(np.uint16)).save(path)
