"""Camera calibration files: intrinsics and lens distortion for the folder, TUM and video readers.

:func:`read_calibration` accepts these layouts (``#`` starts a comment line; blank lines are
skipped). Values are in pixels, with pixel centres at integer coordinates (the convention of
:class:`ddso.Camera`), unless said otherwise. Distorted cameras are rectified to a pinhole camera
by :class:`ddso.Undistorter` (the dataset readers do this for every frame).

1. One line of numbers ``fx fy cx cy width height``, or ``fx fy cx cy`` (the size is then taken
   from the images)::

       718.856 718.856 607.1928 185.2157 1241 376

2. ``key: value`` lines (YAML-like; ``key = value`` works too), keys ``fx fy cx cy width height``
   (case-insensitive; ``image_width``/``image_height`` or ``w``/``h`` are accepted, and a dotted
   prefix such as OpenCV/ORB-SLAM's ``Camera.fx`` is ignored), distortion ``k1 k2 p1 p2 k3``
   (radial-tangential) or, with ``type``/``model`` naming a fisheye (``KannalaBrandt8``,
   ``equidistant``), ``k1 k2 k3 k4``; ``omega`` for the FOV model. EuRoC's and Kalibr's
   ``intrinsics: [fx, fy, cx, cy]``, ``resolution: [w, h]``, ``distortion_model`` and
   ``distortion_coefficients``/``distortion_coeffs`` lists work too::

       fx: 525.0
       fy: 525.0
       cx: 319.5
       cy: 239.5
       width: 640
       height: 480
       k1: 0.2624   # optional
       k2: -0.9531
       p1: -0.0054
       p2: 0.0026
       k3: 1.1633

3. A KITTI projection matrix line, ``P0: p00 p01 ... p23`` (12 numbers; ``P0`` is used if
   present, else the first ``P<i>``/``P_rect_0<i>`` line): fx, fy, cx, cy are its entries (0,0),
   (1,1), (0,2), (1,2); the size comes from the images.

4. A 3×3 intrinsic matrix ``K``, as three lines of three numbers or one line of nine.

5. DSO's ``camera.txt``: line 1 the model and its parameters, ``Pinhole fx fy cx cy 0``,
   ``FOV fx fy cx cy omega`` (or these five numbers alone), ``RadTan fx fy cx cy k1 k2 p1 p2`` (or
   these eight numbers alone), ``EquiDistant``/``KannalaBrandt fx fy cx cy k1 k2 k3 k4``; line 2
   ``width height``; optionally line 3 the rectified camera, ``crop`` (the widest pinhole view
   that sees only image; the default), ``none`` (the input intrinsics) or ``fx fy cx cy 0``, and
   line 4 its size (default: the input size). When ``cx`` and ``cy`` are below 1, the four values
   are relative to the image size as in DSO: multiplied by width/height, with 0.5 subtracted from
   cx, cy. DSO's ``full`` rectification (which keeps black borders) is refused.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ddso._core import Camera, Undistorter
from ddso.errors import CalibrationError, DatasetError

_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2", "omega")
_MODEL_KEYS = ("type", "model", "camera_type", "distortion_model", "distortion_type")
_LIST_KEYS = ("intrinsics", "resolution", "distortion_coefficients", "distortion_coeffs", "distortion")
_KEY_ALIASES = {
    "fx": "fx", "fy": "fy", "cx": "cx", "cy": "cy",
    "width": "width", "w": "width", "image_width": "width", "cols": "width",
    "height": "height", "h": "height", "image_height": "height", "rows": "height",
}
_P_LINE = re.compile(r"^(P\d|P_rect_0\d)$")
_FISHEYE_NAMES = ("kannala", "fisheye", "equidistant", "equi", "kb")
#: DSO's model names on line 1 of camera.txt, and how many numbers follow each.
_DSO_MODELS = {"pinhole": (4, 5), "fov": (5,), "atan": (5,), "radtan": (8,), "equidistant": (8,), "kannalabrandt": (8,)}


@dataclass(frozen=True)
class Calibration:
    """A calibration file's content: the camera of the stored images and its lens.

    ``camera`` holds the intrinsics of the stored images; ``model``/``params`` the lens
    distortion (``"pinhole"`` with no parameters when there is none, else as for
    :class:`ddso.Undistorter`); ``output`` an explicit rectified camera and ``output_size`` the
    size of the default (cropped) one, when the file gives them.
    """

    camera: Camera
    model: str = "pinhole"
    params: tuple[float, ...] = ()
    output: Camera | None = None
    output_size: tuple[int, int] | None = None

    @property
    def distorted(self) -> bool:
        """Whether the stored images need rectification (lens distortion or another output)."""
        has_lens = self.model != "pinhole" and any(p != 0.0 for p in self.params)
        return has_lens or self.output is not None or (
            self.output_size is not None and self.output_size != (self.camera.width, self.camera.height)
        )

    def resolve(self) -> Camera | Undistorter:
        """The :class:`~ddso.Camera` when the images are already pinhole, else the
        :class:`~ddso.Undistorter` that rectifies them (what the dataset readers take)."""
        if not self.distorted:
            return self.camera
        return Undistorter(self.camera, self.model, list(self.params), output=self.output,
                           output_size=None if self.output is not None else self.output_size)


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
    """The pinhole camera of a calibration file without lens distortion (formats of the module
    docstring); a file with distortion raises :class:`~ddso.errors.CalibrationError` (use
    :func:`read_calibration`, whose :meth:`Calibration.resolve` gives the rectifying
    :class:`~ddso.Undistorter`).

    ``image_size`` is ``(width, height)`` of the images, used when the file gives none and checked
    against the file's when it does.
    """
    calibration = read_calibration(path, image_size)
    if calibration.distorted:
        raise CalibrationError(
            f"{path} describes a distorted camera ({calibration.model} {list(calibration.params)}): "
            f"rectify its images with read_calibration(path).resolve(), a ddso.Undistorter"
        )
    return calibration.camera


def read_calibration(path: str | Path, image_size: tuple[int, int] | None = None) -> Calibration:
    """The camera and lens described by a calibration file (the formats of the module docstring).

    ``image_size`` is ``(width, height)`` of the stored images, used when the file gives none and
    checked against the file's when it does.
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
        return Calibration(_camera(fx, fy, cx, cy, (int(w), int(h)), image_size, path))
    if counts[0] == 4 and len(rows) == 1:
        fx, fy, cx, cy = _numbers(rows[0], path, "fx fy cx cy")
        return Calibration(_camera(fx, fy, cx, cy, None, image_size, path))
    if counts[0] in (5, 8) and len(rows) >= 2 and counts[1] == 2:
        return _read_dso(lines, path, image_size)
    if counts[:3] == [3, 3, 3] or counts[0] == 9:
        k = _numbers(sum(rows[:3], []) if counts[0] == 3 else rows[0], path, "a 3×3 matrix")
        if abs(k[1]) > 1e-9 or abs(k[3]) > 1e-9 or k[6:] != [0.0, 0.0, 1.0]:
            raise CalibrationError(f"{path}: not a pinhole intrinsic matrix [[fx 0 cx] [0 fy cy] [0 0 1]]")
        return Calibration(_camera(k[0], k[4], k[2], k[5], None, image_size, path))
    raise CalibrationError(
        f"{path}: unrecognised calibration format (expected 'fx fy cx cy width height', "
        f"'key: value' lines, a KITTI 'P0:' line, a 3×3 matrix or DSO's camera.txt)"
    )


def _lens_from_keys(values: dict[str, float], model_name: str, path: Path) -> tuple[str, tuple[float, ...]]:
    """The lens of ``k1 k2 p1 p2 k3 k4 omega`` keys, the model named by ``model_name``."""
    get = lambda k: values.get(k, 0.0)  # noqa: E731
    fisheye = any(n in model_name for n in _FISHEYE_NAMES)
    if get("omega") != 0.0:
        if any(get(k) != 0.0 for k in ("k1", "k2", "k3", "k4", "p1", "p2")):
            raise CalibrationError(f"{path}: give omega (FOV model) or k/p coefficients, not both")
        return "fov", (get("omega"),)
    if fisheye:
        if get("p1") != 0.0 or get("p2") != 0.0:
            raise CalibrationError(f"{path}: the fisheye (equidistant) model has no p1/p2")
        return "equidistant", tuple(get(k) for k in ("k1", "k2", "k3", "k4"))
    if get("k4") != 0.0:
        raise CalibrationError(
            f"{path}: k4 = {get('k4')} without a fisheye model: name it (type: KannalaBrandt8 or "
            f"distortion_model: equidistant); OpenCV's rational model is not supported"
        )
    return "radtan", tuple(get(k) for k in ("k1", "k2", "p1", "p2", "k3"))


def _read_key_value(lines: list[str], path: Path, image_size: tuple[int, int] | None) -> Calibration:
    values: dict[str, float] = {}
    lists: dict[str, list[float]] = {}
    model_name = ""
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
        if name in _MODEL_KEYS:
            model_name += " " + " ".join(fields).lower()
        elif name in _LIST_KEYS and fields:
            lists[name] = _numbers(fields, path, key)
        elif name in _KEY_ALIASES or name in _DISTORTION_KEYS:
            if len(fields) != 1:
                raise CalibrationError(f"{path}: {key} must have one value, got {rest.strip()!r}")
            values[_KEY_ALIASES.get(name, name)] = _numbers(fields, path, key)[0]
    if "intrinsics" in lists:  # EuRoC / Kalibr
        if len(lists["intrinsics"]) != 4:
            raise CalibrationError(f"{path}: intrinsics must be [fx, fy, cx, cy], got {lists['intrinsics']}")
        values.update(zip(("fx", "fy", "cx", "cy"), lists["intrinsics"]))
    if "resolution" in lists:  # wins over rows/cols, which EuRoC also uses for its matrices
        if len(lists["resolution"]) != 2:
            raise CalibrationError(f"{path}: resolution must be [width, height], got {lists['resolution']}")
        values["width"], values["height"] = lists["resolution"]
    coefficients = next((lists[k] for k in ("distortion_coefficients", "distortion_coeffs", "distortion") if k in lists), None)
    if coefficients is not None:
        fisheye = any(n in model_name for n in _FISHEYE_NAMES)
        names = ("k1", "k2", "k3", "k4") if fisheye else ("k1", "k2", "p1", "p2", "k3")
        if len(coefficients) > len(names):
            raise CalibrationError(f"{path}: {len(coefficients)} distortion coefficients, at most {len(names)} expected")
        values.update(zip(names, coefficients))
    model, params = _lens_from_keys(values, model_name, path)
    if projections and not all(k in values for k in ("fx", "fy", "cx", "cy")):
        key = "P0" if "P0" in projections else sorted(projections)[0]
        fx, fy, cx, cy = parse_projection_line(projections[key], path, key)
        return Calibration(_camera(fx, fy, cx, cy, None, image_size, path))
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in values]
    if missing:
        raise CalibrationError(f"{path}: missing {', '.join(missing)}")
    size = None
    if "width" in values or "height" in values:
        if "width" not in values or "height" not in values:
            raise CalibrationError(f"{path}: give both width and height, or neither")
        size = (int(values["width"]), int(values["height"]))
    camera = _camera(values["fx"], values["fy"], values["cx"], values["cy"], size, image_size, path)
    return Calibration(camera, model, params)


def _dso_intrinsics(values: list[float], w: int, h: int) -> tuple[float, float, float, float]:
    fx, fy, cx, cy = values[:4]
    if cx < 1 and cy < 1:
        # DSO's relative form: fractions of the image size, principal point measured from the
        # image corner (hence the half-pixel shift to pixel-centre coordinates).
        fx, fy, cx, cy = fx * w, fy * h, cx * w - 0.5, cy * h - 0.5
    return fx, fy, cx, cy


def _read_dso(lines: list[str], path: Path, image_size: tuple[int, int] | None) -> Calibration:
    first = lines[0].split()
    model = None
    if first[0][0].isalpha():
        model, first = first[0].lower(), first[1:]
    params = _numbers(first, path, "camera parameters")
    if model is None:  # DSO's rule: five numbers are the FOV model, eight RadTan
        model = {5: "fov", 8: "radtan"}.get(len(params))
        if model is None:
            raise CalibrationError(f"{path}: line 1 must have 5 (FOV) or 8 (RadTan) numbers, got {len(params)}")
    if model not in _DSO_MODELS:
        raise CalibrationError(
            f"{path}: camera model {model!r} is not supported: use Pinhole, FOV, RadTan, EquiDistant "
            f"or KannalaBrandt, or pass camera= explicitly"
        )
    if len(params) not in _DSO_MODELS[model]:
        raise CalibrationError(
            f"{path}: the {model} model takes {' or '.join(map(str, _DSO_MODELS[model]))} numbers on line 1, got {len(params)}"
        )
    if len(lines) < 2 or len(lines[1].split()) != 2:
        raise CalibrationError(f"{path}: line 2 must be 'width height'")
    w, h = (int(v) for v in _numbers(lines[1].split(), path, "width height"))
    fx, fy, cx, cy = _dso_intrinsics(params, w, h)
    camera = _camera(fx, fy, cx, cy, (w, h), image_size, path)
    lens_model, lens = {
        "pinhole": ("pinhole", ()),
        "fov": ("fov", tuple(params[4:5])),
        "atan": ("fov", tuple(params[4:5])),
        "radtan": ("radtan", tuple(params[4:8]) + (0.0,)),
        "equidistant": ("equidistant", tuple(params[4:8])),
        "kannalabrandt": ("equidistant", tuple(params[4:8])),
    }[model]
    if model == "pinhole" and len(params) == 5 and params[4] != 0.0:
        raise CalibrationError(f"{path}: the Pinhole model's fifth number must be 0, got {params[4]}")

    output_size = (w, h)
    if len(lines) >= 4:
        out = _numbers(lines[3].split(), path, "the output size (line 4)")
        if len(out) != 2:
            raise CalibrationError(f"{path}: line 4 must be the output 'width height'")
        output_size = (int(out[0]), int(out[1]))
    output = None
    if len(lines) >= 3:
        mode = lines[2].split()
        if mode[0].lower() == "full":
            raise CalibrationError(
                f"{path}: DSO's 'full' rectification (black borders) is not supported: use 'crop' "
                f"(line 3), or give the output camera as 'fx fy cx cy 0'"
            )
        if mode[0].lower() == "none":
            ow, oh = output_size
            output = camera.resized(ow, oh) if output_size != (w, h) or lens_model != "pinhole" else None
        elif mode[0].lower() != "crop":
            values = _numbers(mode, path, "the output camera (line 3)")
            if len(values) not in (4, 5):
                raise CalibrationError(f"{path}: line 3 must be crop, none, or 'fx fy cx cy 0'")
            output = Camera(*_dso_intrinsics(values, *output_size), *output_size)
    return Calibration(camera, lens_model, lens, output=output, output_size=output_size)
