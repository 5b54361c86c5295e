"""Camera calibration files: pinhole intrinsics for the folder, TUM and video readers.

:func:`read_camera_file` accepts these layouts (``#`` starts a comment line; blank lines are
skipped). Values are in pixels, with pixel centres at integer coordinates (the convention of
:class:`ddso.Camera`), unless said otherwise.

1. One line of numbers ``fx fy cx cy width height``, or ``fx fy cx cy`` (the size is then taken
   from the images)::

       718.856 718.856 607.1928 185.2157 1241 376

2. ``key: value`` lines (YAML-like; ``key = value`` works too), keys ``fx fy cx cy width height``
   (case-insensitive; ``image_width``/``image_height`` or ``w``/``h`` are accepted, and a dotted
   prefix such as OpenCV/ORB-SLAM's ``Camera.fx`` is ignored). Distortion keys ``k1 k2 k3 p1
   p2`` may be present but must be zero: the tracker uses an undistorted pinhole model::

       fx: 525.0
       fy: 525.0
       cx: 319.5
       cy: 239.5
       width: 640
       height: 480

3. A KITTI projection matrix line, ``P0: p00 p01 ... p23`` (12 numbers; ``P0`` is used if
   present, else the first ``P<i>``/``P_rect_0<i>`` line): fx, fy, cx, cy are its entries (0,0),
   (1,1), (0,2), (1,2); the size comes from the images.

4. A 3×3 intrinsic matrix ``K``, as three lines of three numbers or one line of nine.

5. DSO's ``camera.txt`` for rectified images: line 1 ``Pinhole fx fy cx cy 0`` (or the five
   numbers ``fx fy cx cy 0`` of DSO's FOV model with ω = 0), line 2 ``width height``, optionally
   line 3 ``none`` (and line 4 the output size, equal to the input size). When ``cx`` and ``cy``
   are below 1, all four values are relative to the image size as in DSO: they are multiplied by
   width/height and 0.5 is subtracted from cx, cy. Distortion (ω ≠ 0, other models) and DSO's
   ``crop``/``full`` rectification are refused with a :class:`~ddso.errors.CalibrationError`:
   undistort the images first, or pass a :class:`ddso.Camera` explicitly.
"""

from __future__ import annotations

import re
from pathlib import Path

from ddso._core import Camera
from ddso.errors import CalibrationError, DatasetError

_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2", "omega")
_KEY_ALIASES = {
    "fx": "fx", "fy": "fy", "cx": "cx", "cy": "cy",
    "width": "width", "w": "width", "image_width": "width", "cols": "width",
    "height": "height", "h": "height", "image_height": "height", "rows": "height",
}
_P_LINE = re.compile(r"^(P\d|P_rect_0\d)$")


def _numbers(fields: list[str], path: Path, what: str) -> list[float]:
    try:
        return [float(f) for f in fields]
    except ValueError:
        raise CalibrationError(f"{path}: cannot read {what} from {' '.join(fields)!r}") from None


def _camera(fx: float, fy: float, cx: float, cy: float, size: tuple[int, int] | None,
            image_size: tuple[int, int] | None, path: Path) -> Camera:
    if size is not None and image_size is not None and tuple(size) != tuple(image_size):
        raise CalibrationError(
            f"{path} is for {size[0]}×{size[1]} images, but the images are {image_size[0]}×{image_size[1]}"
        )
    size = size or image_size
    if size is None:
        raise CalibrationError(f"{path} gives no image size, and none is known from the images")
    return Camera(fx, fy, cx, cy, int(size[0]), int(size[1]))


def parse_projection_line(fields: list[str], path: Path, key: str) -> tuple[float, float, float, float]:
    """fx, fy, cx, cy of a 3×4 projection matrix given as 12 numbers."""
    if len(fields) != 12:
        raise CalibrationError(f"{path}: {key} must have 12 numbers (a 3×4 matrix), got {len(fields)}")
    p = _numbers(fields, path, key)
    return p[0], p[5], p[2], p[6]


def read_camera_file(path: str | Path, image_size: tuple[int, int] | None = None) -> Camera:
    """The pinhole camera described by a calibration file (the formats of the module docstring).

    ``image_size`` is ``(width, height)`` of the images, used when the file gives none and checked
    against the file's when it does.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise DatasetError(f"calibration file not found: {path}") from None
    except OSError as e:
        raise DatasetError(f"cannot read calibration file {path}: {e}") from e
    lines = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()  # comments, whole-line or trailing
        if not line or line.startswith(("%", "---")):
            continue
        lines.append(line)
    if not lines:
        raise CalibrationError(f"calibration file {path} is empty")

    first = lines[0].split()
    if first[0][0].isalpha() and ":" not in lines[0] and "=" not in lines[0]:
        return _read_dso(lines, path, image_size)
    if any(":" in line or "=" in line for line in lines):
        return _read_key_value(lines, path, image_size)

    rows = [line.replace(",", " ").split() for line in lines]
    counts = [len(r) for r in rows]
    if counts[0] == 6:
        fx, fy, cx, cy, w, h = _numbers(rows[0], path, "fx fy cx cy width height")
        return _camera(fx, fy, cx, cy, (int(w), int(h)), image_size, path)
    if counts[0] == 4 and len(rows) == 1:
        fx, fy, cx, cy = _numbers(rows[0], path, "fx fy cx cy")
        return _camera(fx, fy, cx, cy, None, image_size, path)
    if counts[0] == 5 and len(rows) >= 2 and counts[1] == 2:
        return _read_dso(lines, path, image_size)
    if counts[:3] == [3, 3, 3] or counts[0] == 9:
        k = _numbers(sum(rows[:3], []) if counts[0] == 3 else rows[0], path, "a 3×3 matrix")
        if abs(k[1]) > 1e-9 or abs(k[3]) > 1e-9 or k[6:] != [0.0, 0.0, 1.0]:
            raise CalibrationError(f"{path}: not a pinhole intrinsic matrix [[fx 0 cx] [0 fy cy] [0 0 1]]")
        return _camera(k[0], k[4], k[2], k[5], None, image_size, path)
    raise CalibrationError(
        f"{path}: unrecognised calibration format (expected 'fx fy cx cy width height', "
        f"'key: value' lines, a KITTI 'P0:' line, a 3×3 matrix or DSO's camera.txt)"
    )


def _read_key_value(lines: list[str], path: Path, image_size: tuple[int, int] | None) -> Camera:
    values: dict[str, float] = {}
    projections: dict[str, list[str]] = {}
    for line in lines:
        key, sep, rest = line.partition(":") if ":" in line else line.partition("=")
        key = key.strip()
        fields = rest.replace(",", " ").replace("[", " ").replace("]", " ").split()
        fields = [f.strip("'\"") for f in fields]
        if _P_LINE.match(key):
            projections[key] = fields
            continue
        name = key.split(".")[-1].lower()
        if name in _KEY_ALIASES or name in _DISTORTION_KEYS:
            if len(fields) != 1:
                raise CalibrationError(f"{path}: {key} must have one value, got {rest.strip()!r}")
            values[_KEY_ALIASES.get(name, name)] = _numbers(fields, path, key)[0]
    for name in _DISTORTION_KEYS:
        if values.get(name, 0.0) != 0.0:
            raise CalibrationError(
                f"{path}: distortion {name} = {values[name]} is not supported (ddso uses an "
                f"undistorted pinhole model): undistort the images first, or pass camera= explicitly"
            )
    if projections and not all(k in values for k in ("fx", "fy", "cx", "cy")):
        key = "P0" if "P0" in projections else sorted(projections)[0]
        fx, fy, cx, cy = parse_projection_line(projections[key], path, key)
        return _camera(fx, fy, cx, cy, None, image_size, path)
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in values]
    if missing:
        raise CalibrationError(f"{path}: missing {', '.join(missing)}")
    size = None
    if "width" in values or "height" in values:
        if "width" not in values or "height" not in values:
            raise CalibrationError(f"{path}: give both width and height, or neither")
        size = (int(values["width"]), int(values["height"]))
    return _camera(values["fx"], values["fy"], values["cx"], values["cy"], size, image_size, path)


def _read_dso(lines: list[str], path: Path, image_size: tuple[int, int] | None) -> Camera:
    first = lines[0].split()
    model = "FOV"
    if first[0][0].isalpha():
        model, first = first[0], first[1:]
    if model.lower() not in ("pinhole", "fov"):
        raise CalibrationError(
            f"{path}: camera model {model!r} is not supported (only undistorted pinhole): "
            f"undistort the images first, or pass camera= explicitly"
        )
    params = _numbers(first, path, "camera parameters")
    if len(params) != 5:
        raise CalibrationError(f"{path}: expected 'fx fy cx cy omega' on line 1, got {len(params)} numbers")
    fx, fy, cx, cy, omega = params
    if omega != 0.0:
        raise CalibrationError(
            f"{path}: distortion (omega = {omega}) is not supported: undistort the images first, "
            f"or pass camera= explicitly"
        )
    if len(lines) < 2 or len(lines[1].split()) != 2:
        raise CalibrationError(f"{path}: line 2 must be 'width height'")
    w, h = (int(v) for v in _numbers(lines[1].split(), path, "width height"))
    if len(lines) >= 3:
        mode = lines[2].split()[0].lower()
        out = lines[3].split() if len(lines) >= 4 else [str(w), str(h)]
        if mode != "none" or [int(float(v)) for v in out[:2]] != [w, h]:
            raise CalibrationError(
                f"{path}: DSO output rectification {lines[2]!r} is not supported (only 'none' with "
                f"the input size): pass camera= explicitly"
            )
    if cx < 1 and cy < 1:
        # DSO's relative form: fractions of the image size, principal point measured from the
        # image corner (hence the half-pixel shift to pixel-centre coordinates).
        fx, fy, cx, cy = fx * w, fy * h, cx * w - 0.5, cy * h - 0.5
    return _camera(fx, fy, cx, cy, (w, h), image_size, path)
