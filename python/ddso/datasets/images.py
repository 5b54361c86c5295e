"""Image files to the 2-D uint8 grayscale arrays the tracker takes.

Colour is converted with the ITU-R BT.601 luma weights, ``Y = 0.299 R + 0.587 G + 0.114 B``
(rounded to the nearest integer), the weights of JPEG, PIL's ``convert("L")`` and OpenCV's
``COLOR_RGB2GRAY``. Alpha channels are ignored. 16-bit images are scaled from 0..65535 to 0..255
(full range: a 12-bit sensor stored in 16-bit words comes out dark, so say so in its dataset).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from ddso.errors import DatasetError

#: File name extensions read as images (lower case).
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")

_LUMA = np.array([0.299, 0.587, 0.114])


def to_gray(image: np.ndarray, channel_order: str = "RGB") -> np.ndarray:
    """A 2-D uint8 image from a 2-D gray or (H, W, 3|4) colour array (uint8, uint16 or float in
    0..255). ``channel_order="BGR"`` for OpenCV's channel order."""
    a = np.asarray(image)
    if a.ndim == 3:
        if a.shape[2] == 1:
            a = a[:, :, 0]
        elif a.shape[2] in (3, 4):
            rgb = a[:, :, :3]
            if channel_order.upper() == "BGR":
                rgb = rgb[:, :, ::-1]
            scale = 255.0 / 65535.0 if a.dtype == np.uint16 else 1.0
            return np.clip(np.rint(rgb.astype(np.float64) @ _LUMA * scale), 0, 255).astype(np.uint8)
        else:
            raise DatasetError(f"cannot convert an image with {a.shape[2]} channels to gray")
    elif a.ndim != 2:
        raise DatasetError(f"expected a 2-D or 3-D image array, got shape {a.shape}")
    if a.dtype == np.uint8:
        return a
    if a.dtype == np.uint16:
        return np.rint(a * (255.0 / 65535.0)).astype(np.uint8)
    if a.dtype == np.bool_:
        return a.astype(np.uint8) * 255
    return np.clip(np.rint(a.astype(np.float64)), 0, 255).astype(np.uint8)


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image file, from its header only."""
    try:
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise DatasetError(f"image not found: {path}") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise DatasetError(f"cannot read image {path}: {e}") from e


def read_gray(path: str | Path) -> np.ndarray:
    """Read an image file as a 2-D uint8 gray image (see the module docstring for the
    conversions). Raises :class:`~ddso.errors.DatasetError` naming the file when it is missing or
    cannot be decoded."""
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode in ("I;16", "I;16L", "I;16B", "I;16N"):
                return to_gray(np.asarray(im).astype(np.uint16))
            if mode == "I":
                # Pillow opens 16-bit gray PNGs (and TIFFs) as 32-bit 'I'; their range is 16-bit.
                return np.rint(np.clip(np.asarray(im), 0, 65535) * (255.0 / 65535.0)).astype(np.uint8)
            if mode == "F":
                return to_gray(np.asarray(im))
            if mode in ("L", "RGB", "RGBA", "LA"):
                a = np.asarray(im)
                return to_gray(a[:, :, 0] if mode == "LA" else a)
            # Palette, 1-bit, CMYK, YCbCr...: go through RGB first.
            return to_gray(np.asarray(im.convert("RGB")))
    except FileNotFoundError:
        raise DatasetError(f"image not found: {path}") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        # Truncated or corrupt files surface as OSError/SyntaxError from the decoders.
        raise DatasetError(f"cannot read image {path}: {e}") from e


def block_mean(image: np.ndarray, kx: int, ky: int) -> np.ndarray:
    """The ``kx × ky`` block means of a 2-D image as float32 (trailing rows and columns that do
    not fill a block are dropped)."""
    if kx == 1 and ky == 1:
        return image.astype(np.float32, copy=False)
    h, w = image.shape
    hp, wp = h // ky, w // kx
    a = image[: hp * ky, : wp * kx]
    if a.dtype.kind in "ui" and a.dtype.itemsize <= 2:
        # 8- and 16-bit frames: exact integer block sums, one strided slice per block offset
        # (numpy reduces short axes slowly), then the same float32 division numpy's mean ends
        # with, so the result is bit-identical to the float mean.
        sums = np.zeros((hp, wp), dtype=np.int32 if kx * ky <= 32768 else np.int64)
        for dy in range(ky):
            for dx in range(kx):
                sums += a[dy::ky, dx::kx]
        return sums.astype(np.float32) / np.float32(kx * ky)
    return a.astype(np.float32, copy=False).reshape(hp, ky, wp, kx).mean(axis=(1, 3), dtype=np.float32)
