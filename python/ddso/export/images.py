"""The keyframe images an export writes beside its model: the frames exactly as the tracker saw
them (rectified and cropped), so that they match the exported pinhole camera."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, Union

import numpy as np

from ddso.errors import InvalidInput

#: Where keyframe images come from: a dataset (or any sequence indexed by frame index whose items
#: are images or :class:`~ddso.datasets.base.Frame` objects), a ``{frame_index: image}``
#: mapping, or a callable ``frame_index -> image``.
ImageSource = Union[Sequence[Any], Mapping[int, Any], Callable[[int], Any]]

#: Folder of the images inside an export directory.
IMAGE_FOLDER = "images"


def image_name(frame_index: int) -> str:
    """The file name of a keyframe's image, relative to the export directory."""
    return f"{IMAGE_FOLDER}/{frame_index:06d}.png"


def _image_of(images: ImageSource, frame_index: int) -> np.ndarray:
    if isinstance(images, Mapping) or hasattr(images, "__getitem__"):
        try:
            item = images[frame_index]  # type: ignore[index]
        except (KeyError, IndexError):
            raise InvalidInput(f"the image source has no image for keyframe frame {frame_index}") from None
    elif callable(images):
        item = images(frame_index)
    else:
        raise InvalidInput(f"images must be a dataset, a sequence, a mapping or a callable, got {type(images).__name__}")
    image = np.asarray(getattr(item, "image", item))
    if image.ndim != 2:
        raise InvalidInput(f"keyframe frame {frame_index}: expected a 2-D grayscale image, got shape {image.shape}")
    return image


def write_keyframe_images(directory: str | Path, frame_indices: Sequence[int], images: ImageSource,
                          size: tuple[int, int]) -> list[str]:
    """Write the images of ``frame_indices`` as 8-bit PNGs under ``directory/images/`` and
    return their names relative to ``directory``. Every image must be ``size`` (w, h)."""
    from PIL import Image

    root = Path(directory)
    (root / IMAGE_FOLDER).mkdir(parents=True, exist_ok=True)
    names = []
    for index in frame_indices:
        image = _image_of(images, int(index))
        if (image.shape[1], image.shape[0]) != tuple(size):
            raise InvalidInput(
                f"keyframe frame {index}: image is {image.shape[1]}×{image.shape[0]}, the camera {size[0]}×{size[1]} "
                "(pass the images the tracker was given)"
            )
        if image.dtype == np.uint16:
            image = image / 257.0  # the tracker's scaling of 16-bit frames
        if image.dtype != np.uint8:
            image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
        name = image_name(int(index))
        Image.fromarray(image).save(root / name)
        names.append(name)
    return names
