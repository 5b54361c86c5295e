"""Relative-pose priors for the tracker, and the canonical camera TrajNet sees.

A *pose prior* guesses the motion between consecutive frames before the tracker aligns them. DDSO
uses it to replace the identity during initialization and the constant-motion guess as the first
tracking hypothesis (DSO's own hypotheses stay as fallbacks). Every prior follows one protocol,
:class:`PosePrior`::

    prior(previous, current) -> 4×4 float64 T_{t,t-1}, or None for "no opinion"

``T_{t,t-1}`` maps a point from camera t−1's coordinates into camera t's
(``T_{t,t-1} = T_{t,w} · T_{t-1,w}^-1``; cameras: x right, y down, z forward). Its translation
has an arbitrary scale: the tracker rescales it to its map (a robust running ratio) and uses the
rotation as is.

Shipped priors:

- :class:`TrajNetPrior`: the learned pose network TrajNet (ONNX, run with onnxruntime on the CPU).
- :class:`ConstantMotion`: the last motion the tracker observed (DSO's constant-motion model).
- :class:`NoPrior`: always ``None`` (plain DSO).

Any callable with the same signature works too, for instance a prior from wheel odometry or an
IMU. Optional methods the tracker calls when present: ``observe(motion)`` with the tracked
``T_{t,t-1}`` after each frame, and ``reset()`` when tracking restarts::

    import numpy as np

    class YawRatePrior:
        '''A gyro-like prior: a known rotation about the camera's y axis per frame.'''

        def __init__(self, yaw_per_frame: float):
            self.yaw = yaw_per_frame

        def __call__(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray | None:
            c, s = np.cos(self.yaw), np.sin(self.yaw)
            t = np.eye(4)
            t[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
            return t

Canonical camera
----------------
A pose network learns its training cameras' focal length implicitly: the same rotation moves
pixels by ``f · angle``. To make TrajNet camera-independent it sees every image through one
*canonical camera* (:class:`CanonicalCamera`): a ``width × height`` pinhole camera (default
208 × 64) with square pixels, focal length ``f_c = focal_fraction · width`` (default 0.6 · 208 =
124.8 px) and its principal point at the image centre ``((width − 1)/2, (height − 1)/2)``. An
image of another camera is mapped onto it by :func:`to_canonical` (planned once per camera by
:class:`CanonicalWarp`):

1. scale so that the focal length becomes ``f_c`` (``s_x = f_c / fx``, ``s_y = f_c / fy``): first
   average ``k × k`` pixel blocks with ``k = floor(1 / s)`` (anti-aliasing for large reductions),
   then bilinear sampling for the remaining factor in (0.5, 1];
2. the canonical window is centred on the principal point: canonical pixel ``(u', v')`` samples
   source pixel ``u = cx + (u' − c'_x) · fx / f_c``, ``v = cy + (v' − c'_y) · fy / f_c``; where it
   falls outside the image, the window is padded (``"edge"``: the nearest border pixel, the
   default; or ``"zero"``).

KITTI's gray camera (fx 718.9 at 1241×376) maps almost exactly onto 208×64; a 640×480 camera with
f ≈ 525 covers 152×114 canonical pixels, so it is padded left and right and cropped top and
bottom. Training (``training/``) uses this very code (and a torch twin tested to agree), so the
network sees the same images in training and at inference. Pixel centres are at integer
coordinates, as everywhere in ddso.
"""

from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from ddso._core import DarkFrameGain
from ddso.datasets.images import block_mean
from ddso.errors import CalibrationError, InvalidInput, ModelError

__all__ = [
    "BUNDLED_MODEL",
    "CanonicalCamera",
    "CanonicalWarp",
    "ConstantMotion",
    "NoPrior",
    "PosePrior",
    "TrajNetPrior",
    "pose_vector_to_matrix",
    "to_canonical",
]

#: The TrajNet model shipped with the package.
BUNDLED_MODEL = Path(__file__).resolve().parent / "models" / "trajnet.onnx"

#: Prefix of the ONNX metadata keys ddso writes and reads (see :class:`TrajNetPrior`).
METADATA_PREFIX = "ddso."
#: Version of the ONNX input/output contract (bumped on incompatible changes).
MODEL_FORMAT_VERSION = 1

Padding = Literal["edge", "zero"]


# ----------------------------------------------------------------------------------------------
# The protocol
# ----------------------------------------------------------------------------------------------


@runtime_checkable
class PosePrior(Protocol):
    """What the tracker asks of a pose prior.

    ``__call__(previous, current)`` gets two consecutive frames (2-D gray images, uint8 or float32
    in 0..255, of the tracker's camera) and returns the 4×4 float64 ``T_{t,t-1}`` that maps a
    point from camera t−1's coordinates into camera t's, or ``None`` for no opinion. The
    translation's scale is free (the tracker rescales it). Optional, called when present:
    ``observe(motion)`` with the tracker's own ``T_{t,t-1}`` after each frame; ``reset()`` when
    tracking restarts.
    """

    def __call__(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray | None:  # pragma: no cover
        ...


class NoPrior:
    """No prior: always ``None``, so the tracker behaves as plain DSO."""

    def __call__(self, previous: np.ndarray, current: np.ndarray) -> None:
        return None

    def observe(self, motion: np.ndarray) -> None:
        """Ignored."""

    def reset(self) -> None:
        """Nothing to reset."""

    def __repr__(self) -> str:
        return "NoPrior()"


class ConstantMotion:
    """DSO's constant-motion model as a prior: the last motion the tracker observed.

    Returns ``None`` until :meth:`observe` has been called (and again after :meth:`reset`).
    """

    def __init__(self) -> None:
        self._last: np.ndarray | None = None

    def __call__(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray | None:
        return None if self._last is None else self._last.copy()

    def observe(self, motion: np.ndarray) -> None:
        """Remember the tracked ``T_{t,t-1}`` (4×4) of the frame just tracked."""
        m = np.asarray(motion, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise InvalidInput(f"motion must be a finite 4×4 matrix, got shape {m.shape}")
        self._last = m.copy()

    def reset(self) -> None:
        """Forget the last motion."""
        self._last = None

    def __repr__(self) -> str:
        return "ConstantMotion()"


# ----------------------------------------------------------------------------------------------
# Small SE(3) helpers (float64)
# ----------------------------------------------------------------------------------------------


def _rodrigues(r: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (float64, exact at small angles)."""
    r = np.asarray(r, dtype=np.float64)
    theta2 = float(r @ r)
    k = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    if theta2 < 1e-12:
        # Taylor expansion: sin θ/θ ≈ 1 − θ²/6, (1 − cos θ)/θ² ≈ 1/2 − θ²/24.
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        theta = math.sqrt(theta2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    return np.eye(3) + a * k + b * (k @ k)


def pose_vector_to_matrix(pose: np.ndarray) -> np.ndarray:
    """The 4×4 float64 rigid transform of a 6-vector ``(rx, ry, rz, tx, ty, tz)``: rotation
    ``exp([r]×)`` (axis-angle, radians) and translation ``t`` (``x ↦ R x + t``). This is how
    TrajNet's ``pose`` output is read."""
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (6,) or not np.isfinite(p).all():
        raise InvalidInput(f"a pose vector has 6 finite numbers, got {p}")
    out = np.eye(4)
    out[:3, :3] = _rodrigues(p[:3])
    out[:3, 3] = p[3:]
    return out


# ----------------------------------------------------------------------------------------------
# Canonical camera
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CanonicalCamera:
    """The camera TrajNet sees (see the module docstring): ``width × height`` pixels, square
    pixels with focal length ``focal_fraction · width``, principal point at the image centre,
    and the padding used where a source image does not cover the window."""

    width: int = 208
    height: int = 64
    focal_fraction: float = 0.6
    padding: Padding = "edge"

    def __post_init__(self) -> None:
        if int(self.width) != self.width or int(self.height) != self.height or self.width < 8 or self.height < 8:
            raise InvalidInput(f"canonical size must be at least 8×8 pixels, got {self.width}×{self.height}")
        if not (0.05 <= float(self.focal_fraction) <= 10.0):
            raise InvalidInput(f"focal_fraction must be in [0.05, 10], got {self.focal_fraction}")
        if self.padding not in ("edge", "zero"):
            raise InvalidInput(f"padding must be 'edge' or 'zero', got {self.padding!r}")

    @property
    def focal(self) -> float:
        """Focal length in pixels (fx = fy)."""
        return float(self.focal_fraction) * int(self.width)

    @property
    def cx(self) -> float:
        return (int(self.width) - 1) / 2.0

    @property
    def cy(self) -> float:
        return (int(self.height) - 1) / 2.0

    @property
    def K(self) -> np.ndarray:
        """3×3 intrinsics matrix (float64)."""
        return np.array([[self.focal, 0.0, self.cx], [0.0, self.focal, self.cy], [0.0, 0.0, 1.0]])

    def camera(self) -> Any:
        """As a :class:`ddso.Camera`."""
        from ddso._core import Camera

        return Camera(self.focal, self.focal, self.cx, self.cy, int(self.width), int(self.height))

    def metadata(self) -> dict[str, str]:
        """The ONNX ``metadata_props`` entries that describe this camera."""
        p = METADATA_PREFIX
        return {
            p + "input_width": str(int(self.width)),
            p + "input_height": str(int(self.height)),
            p + "focal_fraction": repr(float(self.focal_fraction)),
            p + "focal": repr(self.focal),
            p + "cx": repr(self.cx),
            p + "cy": repr(self.cy),
            p + "padding": self.padding,
        }

    @classmethod
    def from_metadata(cls, meta: dict[str, str]) -> "CanonicalCamera":
        """Read the camera back from ONNX metadata (raises ``KeyError``/``ValueError`` when
        entries are missing or malformed; :class:`TrajNetPrior` turns those into ModelError)."""
        p = METADATA_PREFIX
        return cls(
            width=int(meta[p + "input_width"]),
            height=int(meta[p + "input_height"]),
            focal_fraction=float(meta[p + "focal_fraction"]),
            padding=meta.get(p + "padding", "edge"),  # type: ignore[arg-type]
        )


def _camera_tuple(camera: Any) -> tuple[float, float, float, float, int, int]:
    try:
        t = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
             int(camera.width), int(camera.height))
    except AttributeError:
        raise InvalidInput(f"camera must be a ddso.Camera (fx, fy, cx, cy, width, height), got {type(camera).__name__}") from None
    fx, fy, cx, cy, w, h = t
    if not all(math.isfinite(v) for v in t[:4]) or fx <= 0 or fy <= 0 or w < 2 or h < 2:
        raise CalibrationError(f"invalid intrinsics for the canonical warp: {t}")
    return t


@dataclass(frozen=True)
class CanonicalWarp:
    """How images of one source camera map onto a :class:`CanonicalCamera` (see the module
    docstring): ``pool_x × pool_y`` block averaging, then separable bilinear sampling at
    ``x = scale_x · u' + offset_x``, ``y = scale_y · v' + offset_y`` (coordinates in the pooled
    image, pixel centres at integers) for canonical pixel ``(u', v')``.

    Build one with :meth:`plan`; apply it with :func:`to_canonical` (numpy) or
    ``training.canonical.to_canonical_torch`` (the torch twin).
    """

    source: tuple[float, float, float, float, int, int]  # fx, fy, cx, cy, width, height
    canonical: CanonicalCamera
    pool_x: int
    pool_y: int
    pooled_width: int
    pooled_height: int
    scale_x: float
    offset_x: float
    scale_y: float
    offset_y: float

    @classmethod
    def plan(cls, camera: Any, canonical: CanonicalCamera | None = None) -> "CanonicalWarp":
        """The warp for images of ``camera`` (a :class:`ddso.Camera` or anything with ``fx, fy,
        cx, cy, width, height``)."""
        canonical = canonical or CanonicalCamera()
        fx, fy, cx, cy, w, h = _camera_tuple(camera)
        f_c = canonical.focal
        # k = floor(1/s): block averaging does the bulk of a large reduction (no aliasing); the
        # remaining factor s·k is in (0.5, 1], where bilinear sampling aliases little. The 1e-9
        # keeps exact ratios (s = 1/2) from flooring one too low.
        kx = max(1, int(math.floor(fx / f_c + 1e-9)))
        ky = max(1, int(math.floor(fy / f_c + 1e-9)))
        kx, ky = min(kx, w), min(ky, h)
        # Block j of the pooled image averages source pixels jk .. jk+k-1: its centre is at
        # jk + (k-1)/2, so the pooled camera has f/k and (c - (k-1)/2)/k.
        fxp, fyp = fx / kx, fy / ky
        cxp, cyp = (cx - (kx - 1) / 2.0) / kx, (cy - (ky - 1) / 2.0) / ky
        return cls(
            source=(fx, fy, cx, cy, w, h),
            canonical=canonical,
            pool_x=kx,
            pool_y=ky,
            pooled_width=w // kx,
            pooled_height=h // ky,
            scale_x=fxp / f_c,
            offset_x=cxp - canonical.cx * fxp / f_c,
            scale_y=fyp / f_c,
            offset_y=cyp - canonical.cy * fyp / f_c,
        )

    def sample_coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """``(xs, ys)``: pooled-image coordinates sampled by each canonical column and row
        (float64, shapes ``(width,)`` and ``(height,)``)."""
        xs = self.scale_x * np.arange(self.canonical.width) + self.offset_x
        ys = self.scale_y * np.arange(self.canonical.height) + self.offset_y
        return xs, ys

    def valid_mask(self) -> np.ndarray:
        """``(height, width)`` bool: canonical pixels whose sample lies on the source image
        (within half a pooled pixel of its border); the others are padding."""
        xs, ys = self.sample_coordinates()
        vx = (xs >= -0.5) & (xs <= self.pooled_width - 0.5)
        vy = (ys >= -0.5) & (ys <= self.pooled_height - 0.5)
        return vy[:, None] & vx[None, :]

    def coverage(self) -> float:
        """Fraction of canonical pixels that see the source image."""
        return float(self.valid_mask().mean())

    def resampler(self) -> Any:
        """This warp planned in the core (:class:`ddso._core.Resampler`): the same arithmetic as
        :func:`to_canonical` (bit-identical on uint8 frames), several times faster, and what
        :class:`TrajNetPrior` runs on every frame."""
        from ddso import _core

        w, h = self.source[4:]
        c = self.canonical
        return _core.Resampler(w, h, self.pool_x, self.pool_y, c.width, c.height, self.scale_x, self.offset_x,
                               self.scale_y, self.offset_y, c.padding)


def _axis_taps(coords: np.ndarray, size: int, padding: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear taps along one axis, as torch's ``grid_sample(align_corners=True)`` takes them:
    indices ``i0, i1`` (clipped into range) and weights ``w0, w1`` (zeroed for out-of-range taps
    with zero padding; coordinates clamped to the border first with edge padding)."""
    c = np.clip(coords, 0.0, size - 1.0) if padding == "edge" else coords
    i0 = np.floor(c)
    frac = c - i0
    i0 = i0.astype(np.int64)
    i1 = i0 + 1
    w0, w1 = 1.0 - frac, frac
    if padding == "zero":
        w0 = np.where((i0 >= 0) & (i0 < size), w0, 0.0)
        w1 = np.where((i1 >= 0) & (i1 < size), w1, 0.0)
    return np.clip(i0, 0, size - 1), np.clip(i1, 0, size - 1), w0, w1


def to_canonical(image: np.ndarray, warp: CanonicalWarp) -> np.ndarray:
    """An image of the warp's source camera (2-D, any real dtype, 0..255 units) seen by the
    canonical camera: a float32 ``(height, width)`` array (see :class:`CanonicalWarp`)."""
    a = np.asarray(image)
    fx, fy, cx, cy, w, h = warp.source
    if a.ndim != 2:
        raise InvalidInput(f"expected a 2-D gray image, got shape {a.shape}")
    if a.shape != (h, w):
        raise CalibrationError(f"the camera is for {w}×{h} images, but the image is {a.shape[1]}×{a.shape[0]}")
    pooled = block_mean(a, warp.pool_x, warp.pool_y)
    xs, ys = warp.sample_coordinates()
    pad = warp.canonical.padding
    y0, y1, wy0, wy1 = _axis_taps(ys, pooled.shape[0], pad)
    x0, x1, wx0, wx1 = _axis_taps(xs, pooled.shape[1], pad)
    # Separable bilinear: rows first, then columns (the sample grid is axis-aligned).
    rows = pooled[y0] * wy0[:, None].astype(np.float32) + pooled[y1] * wy1[:, None].astype(np.float32)
    out = rows[:, x0] * wx0[None, :].astype(np.float32) + rows[:, x1] * wx1[None, :].astype(np.float32)
    return np.ascontiguousarray(out, dtype=np.float32)


# ----------------------------------------------------------------------------------------------
# TrajNet
# ----------------------------------------------------------------------------------------------


class TrajNetPrior:
    """TrajNet (an ONNX model) as a pose prior, run with onnxruntime's CPU provider.

    Parameters
    ----------
    model_path:
        The ``.onnx`` file; ``None`` (default) for the bundled ``ddso/models/trajnet.onnx``.
    camera:
        The camera of the frames it will get (a :class:`ddso.Camera`), needed to warp them onto
        the model's canonical camera. May be given later (:attr:`camera`, :meth:`with_camera`);
        a :class:`ddso.Tracker` uses :meth:`for_camera` with its own camera and never changes
        this object.
    threads:
        onnxruntime intra-op threads; ``None`` (default) for two where the machine has two
        cores or more, else one. The tracker's workers wait while the prior runs (sequential
        mapping), so a second thread takes a core that would idle; the threads sleep instead of
        spinning when the model is done, leaving the cores to the tracker.

    Loading checks the model's contract and runs it once on a blank frame pair, so that a model
    that cannot run raises :class:`~ddso.errors.ModelError` here rather than on a frame.

    ONNX contract (what ``training/export.py`` writes, checked here on load): one input
    ``frames``, float32 ``(1, 2, H, W)``: channel 0 the previous frame I_{t−1}, channel 1 the
    current frame I_t, both gray, already warped to the canonical camera, in 0..255 units (the
    normalization is inside the graph); outputs ``pose`` ``(1, 6)`` = ``(rx, ry, rz, tx, ty, tz)``
    of T_{t,t−1} (axis-angle + translation) and ``T_cur_prev`` ``(1, 4, 4)``, the same as a
    matrix. ``metadata_props`` carry ``ddso.model`` (``"trajnet"``), ``ddso.format_version``,
    ``ddso.input_width/height``, ``ddso.focal_fraction``, ``ddso.focal``, ``ddso.cx``,
    ``ddso.cy``, ``ddso.padding``, ``ddso.input_order``, ``ddso.output`` and training notes.

    Example::

        from ddso.datasets import KittiOdometry
        from ddso.priors import TrajNetPrior

        seq = KittiOdometry("sequences/07")
        prior = TrajNetPrior(camera=seq.camera)
        t_10 = prior(seq[0].image, seq[1].image)     # 4×4 T_{1,0}, translation up to scale
    """

    def __init__(self, model_path: str | Path | None = None, camera: Any = None, threads: int | None = None) -> None:
        self.model_path = Path(model_path) if model_path is not None else BUNDLED_MODEL
        if threads is None:
            threads = min(2, os.cpu_count() or 1)
        if int(threads) < 1:
            raise InvalidInput(f"threads must be at least 1, got {threads}")
        self.threads = int(threads)
        self._session, self.metadata, self.canonical = self._load(self.model_path, self.threads)
        self._input_name = self._session.get_inputs()[0].name
        self._warp: CanonicalWarp | None = None
        self._resampler: Any = None
        self._camera: Any = None
        # One-entry cache: the current frame of one call is the previous frame of the next.
        self._cache_key: np.ndarray | None = None
        self._cache_value: np.ndarray | None = None
        self._gain = DarkFrameGain()
        if camera is not None:
            self.camera = camera

    # -- model loading ----------------------------------------------------------------------

    @staticmethod
    def _load(path: Path, threads: int) -> tuple[Any, dict[str, str], CanonicalCamera]:
        if not path.is_file():
            hint = (" (the bundled model is built by training/train_shipped.sh and written to "
                    "python/ddso/models/trajnet.onnx)") if path == BUNDLED_MODEL else ""
            raise ModelError(f"TrajNet model not found: {path}{hint}")
        try:
            import onnxruntime as ort
        except ImportError as e:  # pragma: no cover - onnxruntime is a dependency
            raise ModelError(f"TrajNetPrior needs onnxruntime: {e}") from e
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3  # errors only: a prior should not chatter on stderr
        # onnxruntime's workers spin for a while after each run by default, which takes the
        # cores from the tracker's own threads between frames.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for bad files
            raise ModelError(f"cannot load the TrajNet model {path}: {e}") from e
        meta = dict(session.get_modelmeta().custom_metadata_map)
        p = METADATA_PREFIX
        if meta.get(p + "model") != "trajnet":
            raise ModelError(f"{path} is not a ddso TrajNet model (metadata {p}model = {meta.get(p + 'model')!r})")
        try:
            version = int(meta.get(p + "format_version", "0"))
            canonical = CanonicalCamera.from_metadata(meta)
        except (KeyError, ValueError, InvalidInput) as e:
            raise ModelError(f"{path}: missing or malformed canonical-camera metadata: {e}") from e
        if version != MODEL_FORMAT_VERSION:
            raise ModelError(f"{path}: model format version {version}, this ddso reads version {MODEL_FORMAT_VERSION}")
        inputs, outputs = session.get_inputs(), session.get_outputs()
        expected = [1, 2, canonical.height, canonical.width]
        if len(inputs) != 1 or list(inputs[0].shape) != expected or inputs[0].type != "tensor(float)":
            got = [(i.name, i.shape, i.type) for i in inputs]
            raise ModelError(f"{path}: expected one float32 input of shape {expected} (from its metadata), got {got}")
        names = {o.name: o for o in outputs}
        if "pose" not in names or list(names["pose"].shape) != [1, 6]:
            got = [(o.name, o.shape) for o in outputs]
            raise ModelError(f"{path}: expected an output 'pose' of shape [1, 6], got {got}")
        # One run at load: a graph that loads but cannot run on a frame pair of its input size
        # fails here rather than on a frame, and onnxruntime's first-run set-up (~0.5-1 ms) is
        # not paid by the first frame.
        try:
            (pose,) = session.run(["pose"], {inputs[0].name: np.zeros(expected, np.float32)})
        except Exception as e:
            raise ModelError(f"{path}: the model fails on an input of shape {expected}: {e}") from e
        if np.asarray(pose).size != 6:
            raise ModelError(f"{path}: 'pose' has {np.asarray(pose).size} values, expected 6")
        return session, meta, canonical

    # -- camera -----------------------------------------------------------------------------

    @property
    def camera(self) -> Any:
        """The camera of the input frames (``None`` until set)."""
        return self._camera

    @camera.setter
    def camera(self, camera: Any) -> None:
        self._warp = CanonicalWarp.plan(camera, self.canonical) if camera is not None else None
        self._resampler = self._warp.resampler() if self._warp is not None else None
        self._camera = camera
        # Each bound prior (``for_camera``) holds its own gain: it follows its own frames.
        self._gain = DarkFrameGain()
        self.reset()

    def with_camera(self, camera: Any) -> "TrajNetPrior":
        """Set the input camera and return ``self`` (for chaining)."""
        self.camera = camera
        return self

    def for_camera(self, camera: Any) -> "TrajNetPrior":
        """A prior for frames of ``camera`` that shares this one's loaded model (no second
        onnxruntime session) but has its own canonical warp and frame cache; ``self`` is left
        unchanged. :class:`ddso.Tracker` binds its camera this way, so one prior can serve
        several trackers."""
        bound = copy.copy(self)
        bound._camera = None
        bound.camera = camera  # plans the warp and clears the (copied) cache
        return bound

    @property
    def warp(self) -> CanonicalWarp | None:
        """The canonical warp planned for :attr:`camera`."""
        return self._warp

    # -- the prior --------------------------------------------------------------------------

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        """One frame as the model sees it: a float32 ``(H, W)`` canonical-camera image."""
        if self._warp is None:
            raise InvalidInput("TrajNetPrior needs the camera of its frames: pass camera= or set prior.camera")
        a = np.asarray(image)
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[:, :, 0]
        if a.ndim != 2:
            raise InvalidInput(f"TrajNetPrior takes 2-D gray images, got shape {a.shape}")
        if a.dtype.kind not in "uif":
            raise InvalidInput(f"images must be numeric (uint8 or float32 in 0..255), got {a.dtype}")
        if a.dtype in (np.uint8, np.float32) and self._resampler is not None:
            w, h = self._warp.source[4:]
            if a.shape != (h, w):
                raise CalibrationError(f"the camera is for {w}×{h} images, but the image is {a.shape[1]}×{a.shape[0]}")
            out = self._resampler(a)
        else:
            out = to_canonical(a, self._warp)
        return self._brightened(out)

    def _brightened(self, canonical: np.ndarray) -> np.ndarray:
        """A dark canonical frame lifted into the range TrajNet was trained on, by the tracker's
        rule for dark frames (:class:`ddso._core.DarkFrameGain`): on the shared 7-Scenes frames
        at 30 % brightness the prior's poses misled the tracker (APE 0.22 m over two starts, 0.08
        with the brightened input, 0.09 at full brightness)."""
        gain = self._gain.update(canonical)
        if gain > 1.0:
            canonical = np.minimum(canonical * np.float32(gain), np.float32(255.0))
        return canonical

    def _canonical(self, image: np.ndarray, cached: bool) -> np.ndarray:
        """The canonical image of a frame, remembered for the next call; with ``cached`` the
        last call's current frame is reused when ``image`` equals it (the usual case for the
        previous frame: comparing costs a fraction of resampling)."""
        a = np.asarray(image)
        key = self._cache_key
        if cached and key is not None and key.shape == a.shape and key.dtype == a.dtype and np.array_equal(key, a):
            return self._cache_value  # type: ignore[return-value]
        out = self.preprocess(a)
        self._cache_key, self._cache_value = a.copy(), out
        return out

    def predict(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        """TrajNet's raw 6-vector ``(rx, ry, rz, tx, ty, tz)`` of ``T_{t,t-1}`` (float64)."""
        prev = self._canonical(previous, cached=True)
        # The current frame is new in a stream: resampled without the comparison.
        cur = self._canonical(current, cached=False)
        frames = np.stack([prev, cur])[None].astype(np.float32, copy=False)
        try:
            (pose,) = self._session.run(["pose"], {self._input_name: frames})
        except Exception as e:
            raise ModelError(f"TrajNet inference failed: {e}") from e
        return np.asarray(pose, dtype=np.float64).reshape(6)

    def __call__(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray | None:
        """``T_{t,t-1}`` (4×4 float64, rigid, translation up to scale) from the previous and the
        current frame, or ``None`` when the network's output is not finite."""
        pose = self.predict(previous, current)
        if not np.isfinite(pose).all():
            return None
        return pose_vector_to_matrix(pose)

    def observe(self, motion: np.ndarray) -> None:
        """TrajNet needs no feedback (the tracker keeps the translation scale)."""

    def reset(self) -> None:
        """Drop the cached canonical frame and the dark-frame gain."""
        self._cache_key = self._cache_value = None
        self._gain.reset()

    def __repr__(self) -> str:
        c = self.canonical
        return f"TrajNetPrior({str(self.model_path)!r}, canonical {c.width}×{c.height} f={c.focal:g})"

    @property
    def training_info(self) -> dict[str, Any]:
        """What the model's metadata says about its training (``ddso.training``, JSON)."""
        try:
            return json.loads(self.metadata.get(METADATA_PREFIX + "training", "{}"))
        except ValueError:
            return {}
