"""Synthetic monocular sequences with exact ground truth: poses, depth maps, exposures.

The renderer ray-casts an exact pinhole camera against analytic geometry (an infinite ground plane
and finite rectangles, which make up boxes: buildings, parked cars, poles, furniture, a room), so
the images, the depth maps and the poses agree exactly up to the anti-aliasing filters. Surfaces
carry photographs shipped with scikit-image (gray, contrast-equalized, mirror-tiled in world
units, one or two layers at different scales), filtered with mip-mapping (trilinear, with up to
``anisotropy`` taps along the long axis of the pixel footprint) and with analytic box filters for
procedural patterns (lane markings, kerbs, windows). Occlusion edges are anti-aliased by
multisampling: each pixel has ``samples`` coverage samples (a rotated-grid / n-rooks pattern)
besides its centre; a pixel whose samples all see the surface of its centre is shaded once at the
centre, a pixel on an edge is the mean of its samples, each shaded separately.

Conventions
-----------
* Camera coordinates: x right, y down, z forward (KITTI's). ``Camera`` pixel centres are at
  integer coordinates; ``u = fx·x/z + cx``.
* World frame: the first camera's frame, so ``poses[0]`` is exactly the identity. ``poses`` are
  camera-to-world (``T_wc``), 4×4 float64.
* Depth maps: z-depth along the optical axis, in metres, float32, of the surface seen through the
  pixel centre. Where the centre ray meets no surface (the sky) the depth is ``inf``. At occlusion
  edges the image mixes surfaces while the depth is the one of the centre ray.
* Photometry (DSO's model): ``image = G(exposure · V(x) · B(x)) + noise``, quantized to 8 bits,
  where ``B`` is the irradiance reaching the sensor (after the lens' blur) (kept in :attr:`SyntheticSequence.irradiance`), ``V`` the
  vignetting map, ``G(x) = 255 · clip(x, 0, 1)^(1/gamma)`` the camera response and ``exposure``
  the per-frame exposure (:attr:`SyntheticSequence.exposures`, the first frame's is chosen so that
  its median pixel is mid-gray). Surfaces are Lambertian under a fixed light, so a surface point
  has the same irradiance in every frame.

Example::

    from ddso.datasets.synthetic import render_sequence
    seq = render_sequence(kind="driving", n_frames=100, winding=True, seed=3)
    seq.write_kitti("out/synthetic_00")
    for frame in seq:
        ...
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np

from ddso._core import Camera
from ddso.datasets.base import Dataset
from ddso.errors import DatasetError, InvalidInput
from ddso.io import quaternion_from_rotation
from ddso.trajectory import Trajectory

SceneKind = Literal["driving", "room"]

__all__ = ["SyntheticSequence", "render_sequence", "load_synthetic", "SceneKind"]


# ----------------------------------------------------------------------------------------------
# Textures
# ----------------------------------------------------------------------------------------------

#: Side of every texture, in texels (a power of two, so that mip levels halve exactly).
TEXTURE_SIZE = 512

#: The scikit-image photographs used as textures (all ship with scikit-image; none is downloaded).
#: ``clock``, ``cell`` and ``horse`` are left out: they are mostly flat.
PHOTOGRAPHS = (
    "brick", "grass", "gravel", "camera", "coffee", "astronaut",
    "rocket", "chelsea", "coins", "moon", "page", "text",
)


def _fold(x: np.ndarray, n: float) -> np.ndarray:
    """Mirror-fold coordinates into ``[0, n]`` (period ``2n``); np.mod is much slower."""
    period = x.dtype.type(2 * n)
    r = x - np.floor(x * x.dtype.type(1.0 / (2 * n))) * period
    return x.dtype.type(n) - np.abs(r - x.dtype.type(n))


class TextureAtlas:
    """The photographs as mip-mapped gray textures, all levels of all textures in one flat array,
    so that a single vectorized lookup serves pixels of different textures and levels.

    Texture coordinates are in level-0 texels; textures repeat with mirroring (period
    ``2 · TEXTURE_SIZE``), which has no seams and is consistent with the 2×2 box mip chain.
    """

    def __init__(self, names: Sequence[str], images: Sequence[np.ndarray]):
        n = TEXTURE_SIZE
        sizes = [n >> level for level in range(n.bit_length())]
        self.names = tuple(names)
        self.index = {name: i for i, name in enumerate(self.names)}
        self.n_levels = len(sizes)
        self._level_size = np.array(sizes, dtype=np.int64)
        self._level_offset = np.cumsum([0] + [s * s for s in sizes[:-1]]).astype(np.int64)
        self._level_scale = (self._level_size / n).astype(np.float32)
        self._stride = int(sum(s * s for s in sizes))
        data = np.empty(len(images) * self._stride, dtype=np.float32)
        for t, image in enumerate(images):
            if image.shape != (n, n):
                raise InvalidInput(f"textures must be {n}×{n}, got {image.shape}")
            level = np.asarray(image, dtype=np.float64)
            for lev, s in enumerate(sizes):
                start = t * self._stride + int(self._level_offset[lev])
                data[start:start + s * s] = level.ravel()
                if s > 1:
                    level = 0.25 * (level[0::2, 0::2] + level[1::2, 0::2] + level[0::2, 1::2] + level[1::2, 1::2])
        self.data = data

    def _bilinear(self, tex: np.ndarray, level: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear lookup of level ``level`` (per sample) at level-0 texel coordinates ``(u, v)``
        folded into ``[0, TEXTURE_SIZE]`` (float32), clamping at the edges."""
        size = self._level_size[level]
        base = tex * self._stride + self._level_offset[level]
        scale = self._level_scale[level]
        x = u * scale - np.float32(0.5)
        y = v * scale - np.float32(0.5)
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = x - x0
        fy = y - y0
        x0 = x0.astype(np.int64)
        y0 = y0.astype(np.int64)
        last = size - 1
        xa, xb = np.maximum(x0, 0), np.minimum(x0 + 1, last)
        ra, rb = base + np.maximum(y0, 0) * size, base + np.minimum(y0 + 1, last) * size
        d = self.data
        top = d[ra + xa]
        top += fx * (d[ra + xb] - top)
        bottom = d[rb + xa]
        bottom += fx * (d[rb + xb] - bottom)
        bottom -= top
        bottom *= fy
        bottom += top
        return bottom

    def trilinear(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear lookup at level-of-detail ``lod`` (log2 of the footprint in texels)."""
        # Mirrored repeat = folding the coordinates into one tile and clamping at its edges
        # (exactly, at every level: the fold lines are texel boundaries of every level).
        u = _fold(u, TEXTURE_SIZE)
        v = _fold(v, TEXTURE_SIZE)
        lod = np.clip(lod, 0.0, self.n_levels - 1).astype(np.float32)
        l0 = lod.astype(np.int64)
        f = lod - l0
        out = self._bilinear(tex, l0, u, v)
        # Magnified (lod 0) and fully minified samples need one level only.
        blend = np.nonzero(f > 1e-3)[0]
        if len(blend):
            b = self._bilinear(tex[blend], l0[blend] + 1, u[blend], v[blend])
            out[blend] += f[blend] * (b - out[blend])
        return out

    def sample(
        self,
        tex: np.ndarray,
        u: np.ndarray,
        v: np.ndarray,
        du_dx: np.ndarray,
        du_dy: np.ndarray,
        dv_dx: np.ndarray,
        dv_dy: np.ndarray,
        max_aniso: int = 4,
    ) -> np.ndarray:
        """Filtered lookup of textures ``tex`` (mirrored repeat) at texel coordinates ``(u, v)``
        for pixels whose footprint is given by the screen-space derivatives of ``(u, v)``
        (texels per pixel).

        The level is chosen from the footprint (no aliasing); on oblique surfaces up to
        ``max_aniso`` trilinear taps are spread along the footprint's long axis, each from a level
        that many times finer, so that the road ahead stays sharp across its width.
        """
        # Reduce to one mirror period in float64 (world coordinates can be large); then float32
        # is precise enough.
        u = _fold(u, TEXTURE_SIZE).astype(np.float32)
        v = _fold(v, TEXTURE_SIZE).astype(np.float32)
        lx = np.sqrt(du_dx * du_dx + dv_dx * dv_dx)
        ly = np.sqrt(du_dy * du_dy + dv_dy * dv_dy)
        major = np.maximum(np.maximum(lx, ly), 1e-9)
        if max_aniso <= 1:
            return self.trilinear(tex, u, v, np.log2(major))
        minor = np.abs(du_dx * dv_dy - du_dy * dv_dx) / major
        ratio = major / np.maximum(minor, 1e-9)
        taps = np.ones(len(u), dtype=np.int64)
        n = 2
        while n <= max_aniso:
            taps[ratio > 0.75 * n] = n  # allow up to 1.5× blur before adding taps
            n *= 2
        lod = np.log2(np.maximum(major / taps, minor))
        x_major = lx >= ly
        axis_u = np.where(x_major, du_dx, du_dy).astype(np.float32)
        axis_v = np.where(x_major, dv_dx, dv_dy).astype(np.float32)
        out = np.empty(len(u), dtype=np.float32)
        n = 1
        while n <= max_aniso:
            sel = np.nonzero(taps == n)[0]
            n_taps, n = n, 2 * n
            if not len(sel):
                continue
            t, uu, vv, ll = tex[sel], u[sel], v[sel], lod[sel]
            if n_taps == 1:
                out[sel] = self.trilinear(t, uu, vv, ll)
                continue
            au, av = axis_u[sel], axis_v[sel]
            acc = np.zeros(len(sel), dtype=np.float32)
            for k in range(n_taps):
                w = np.float32((k + 0.5) / n_taps - 0.5)
                acc += self.trilinear(t, uu + w * au, vv + w * av, ll)
            out[sel] = acc / np.float32(n_taps)
        return out


def _prepare_photograph(name: str) -> np.ndarray:
    """A scikit-image photograph as a ``TEXTURE_SIZE``² gray texture with equalized local
    contrast (so that low-contrast images such as the moon still have texture everywhere),
    mean 0.5 and a fixed standard deviation."""
    import skimage.data
    from skimage.color import rgb2gray
    from skimage.exposure import equalize_adapthist
    from skimage.transform import resize

    image = getattr(skimage.data, name)()
    if image.ndim == 3:
        image = rgb2gray(image[..., :3])
    else:
        image = image.astype(np.float64) / 255.0
    image = resize(image, (TEXTURE_SIZE, TEXTURE_SIZE), anti_aliasing=True)
    image = equalize_adapthist(image, clip_limit=0.015)
    image = (image - image.mean()) / max(image.std(), 1e-6) * 0.2 + 0.5
    return np.clip(image, 0.0, 1.0).astype(np.float32)


@functools.lru_cache(maxsize=1)
def texture_atlas() -> TextureAtlas:
    """The shared atlas of :data:`PHOTOGRAPHS` (built once per process, about a second)."""
    return TextureAtlas(PHOTOGRAPHS, [_prepare_photograph(name) for name in PHOTOGRAPHS])


# ----------------------------------------------------------------------------------------------
# Box filters of procedural patterns (exact averages over a footprint, so edges never alias)
# ----------------------------------------------------------------------------------------------


def _interval_coverage(x: np.ndarray, width: np.ndarray, a: float, b: float) -> np.ndarray:
    """Fraction of ``[x − width/2, x + width/2]`` inside ``[a, b]``."""
    h = 0.5 * width
    return np.clip(np.minimum(x + h, b) - np.maximum(x - h, a), 0.0, None) / width


def _pulse_integral(x: np.ndarray, period: np.ndarray | float, length: np.ndarray | float) -> np.ndarray:
    k = np.floor(x / period)
    return k * length + np.minimum(x - k * period, length)


def _pulse_coverage(x: np.ndarray, width: np.ndarray, period: np.ndarray | float, length: np.ndarray | float) -> np.ndarray:
    """Fraction of ``[x − width/2, x + width/2]`` inside the pulses ``[k·period, k·period + length]``."""
    h = 0.5 * width
    return (_pulse_integral(x + h, period, length) - _pulse_integral(x - h, period, length)) / width


# ----------------------------------------------------------------------------------------------
# Materials and geometry
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layer:
    """A photograph mirror-tiled over a surface, one tile (``TEXTURE_SIZE`` texels) per
    ``metres_per_tile``, with its contrast scaled by ``contrast`` around mid-gray."""

    texture: str
    metres_per_tile: float
    contrast: float = 1.0


@dataclass(frozen=True)
class Windows:
    """A grid of dark window panes on a façade (metres; ``s`` along the wall, ``t`` up)."""

    period_s: float
    width: float
    period_t: float
    height: float
    offset_s: float
    bottom: float
    top_margin: float
    glass: float = 0.35


@dataclass(frozen=True)
class Material:
    """Albedo of a surface: ``gain · (0.5 + Σ contrast·(texture − 0.5))``, darkened in window
    panes. One or two layers; the second at another scale gives detail near and far."""

    layers: tuple[Layer, ...]
    gain: float = 0.6
    windows: Windows | None = None


@dataclass
class Quad:
    """A textured rectangle ``origin + s·axis_s + t·axis_t``, ``0 ≤ s ≤ size[0]``,
    ``0 ≤ t ≤ size[1]``; it is seen from the side its normal ``axis_s × axis_t`` points to."""

    origin: np.ndarray
    axis_s: np.ndarray
    axis_t: np.ndarray
    size: tuple[float, float]
    material: Material
    texture_offset: tuple[float, float] = (0.0, 0.0)


_UP = np.array([0.0, -1.0, 0.0])  # scene frames have y down, like the camera


def _rot_x(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_y(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_z(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def box_quads(
    center: Sequence[float],
    yaw: float,
    half_extents: Sequence[float],
    materials: dict[str, Material] | Material,
    rng: np.random.Generator,
    inward: bool = False,
    pad: float = 0.002,
    skip: Sequence[str] = (),
) -> list[Quad]:
    """The six faces of a box rotated by ``yaw`` about the vertical axis.

    Face keys are ``"+x" "-x" "+y" "-y" "+z" "-z"`` in the box's own axes (``-y`` is the top:
    y points down). Faces point outward, or inward for a room (``inward=True``). Vertical faces
    have their ``t`` axis pointing up from their bottom edge; ``pad`` enlarges each face so that
    rays through a box edge cannot slip between two faces.
    """
    center = np.asarray(center, dtype=np.float64)
    rot = _rot_y(yaw)
    axes = [rot[:, 0], rot[:, 1], rot[:, 2]]
    half = np.asarray(half_extents, dtype=np.float64)
    quads: list[Quad] = []
    for k, axis_name in enumerate("xyz"):
        for sign in (1.0, -1.0):
            key = ("+" if sign > 0 else "-") + axis_name
            if key in skip:
                continue
            material = materials[key] if isinstance(materials, dict) else materials
            normal = sign * axes[k] * (-1.0 if inward else 1.0)
            face_center = center + sign * half[k] * axes[k]
            axis_t = _UP.copy() if k != 1 else axes[2].copy()
            axis_s = np.cross(axis_t, normal)
            w = 2.0 * float(sum(half[j] * abs(axis_s @ axes[j]) for j in range(3))) + 2 * pad
            h = 2.0 * float(sum(half[j] * abs(axis_t @ axes[j]) for j in range(3))) + 2 * pad
            origin = face_center - 0.5 * w * axis_s - 0.5 * h * axis_t
            offset = tuple(rng.uniform(0.0, 2.0 * TEXTURE_SIZE, 2))
            quads.append(Quad(origin, axis_s, axis_t, (w, h), material, offset))
    return quads


class Scene:
    """Everything a frame is rendered from: rectangles packed into arrays, an optional road
    (the ground plane ``y = 0`` with its markings) and an optional sky."""

    def __init__(
        self,
        quads: Sequence[Quad],
        road: "Road | None",
        light: Sequence[float],
        ambient: float,
        sky: bool,
        background: float = 0.3,
    ):
        if not quads and road is None:
            raise InvalidInput("a scene needs geometry")
        atlas = texture_atlas()
        self.road = road
        self.sky = sky
        self.background = background
        self.light = np.asarray(light, dtype=np.float64) / np.linalg.norm(light)
        self.ambient = ambient
        q = len(quads)
        self.n_quads = q
        self.origin = np.array([x.origin for x in quads], dtype=np.float64).reshape(q, 3)
        self.axis_s = np.array([x.axis_s for x in quads], dtype=np.float64).reshape(q, 3)
        self.axis_t = np.array([x.axis_t for x in quads], dtype=np.float64).reshape(q, 3)
        self.normal = np.cross(self.axis_s, self.axis_t)
        self.size = np.array([x.size for x in quads], dtype=np.float64).reshape(q, 2)
        s, t = self.size[:, 0:1], self.size[:, 1:2]
        self.corners = np.stack(
            [self.origin, self.origin + s * self.axis_s, self.origin + s * self.axis_s + t * self.axis_t,
             self.origin + t * self.axis_t], axis=1)
        # Material tables: per quad, two texture layers (tex = -1: absent) and windows.
        self.tex = np.full((q, 2), -1, dtype=np.int64)
        self.texels_per_metre = np.ones((q, 2))
        self.contrast = np.zeros((q, 2))
        self.tex_offset = np.array([x.texture_offset for x in quads], dtype=np.float64).reshape(q, 2)
        self.gain = np.empty(q)
        self.windows = np.zeros((q, 8))
        self.has_windows = np.zeros(q, dtype=bool)
        for i, x in enumerate(quads):
            for j, layer in enumerate(x.material.layers[:2]):
                self.tex[i, j] = atlas.index[layer.texture]
                self.texels_per_metre[i, j] = TEXTURE_SIZE / layer.metres_per_tile
                self.contrast[i, j] = layer.contrast
            self.gain[i] = x.material.gain * self.shading(self.normal[i])
            if x.material.windows is not None:
                w = x.material.windows
                self.has_windows[i] = True
                self.windows[i] = (w.period_s, w.width, w.period_t, w.height, w.offset_s, w.bottom,
                                   x.size[1] - w.top_margin, w.glass)

        # Cosine of each rectangle's normal with the light (0 facing away): the sunlit share.
        self.direct = np.maximum(self.normal @ self.light, 0.0)
        #: Cast shadows (:meth:`cast_shadows`); ``None``: every face gets its full light.
        self.shadow_map: ShadowMap | None = None

    def shading(self, normal: np.ndarray) -> float:
        """Lambertian shading of a face with this normal (constant over a face: view-independent)."""
        return float(self.ambient + (1.0 - self.ambient) * max(0.0, float(normal @ self.light)))

    def cast_shadows(self, texel: float) -> None:
        """Let the rectangles cast shadows from the light (a sun at infinity) onto each other and
        onto the ground, through a shadow map of ``texel`` metres (see :class:`ShadowMap`)."""
        self.shadow_map = ShadowMap(self, texel)


class ShadowMap:
    """Where the sun is blocked: an orthographic depth map of the scene's rectangles seen from
    the light. Each texel holds the largest height toward the light (``X · light``) of the
    surfaces projecting into it, filled by splatting points on every rectangle at half a texel's
    spacing (once per scene: the scene and the sun are static). A surface point is in shadow
    where the map holds a height above its own, plus a bias that keeps a surface from shadowing
    itself (it grows with the light's obliquity); looking up the four texels around the point
    and blending their verdicts bilinearly gives shadow edges about a texel wide, like the
    penumbra of a sun ~0.5° across behind a ~10 m occluder.
    """

    MAX_TEXELS = 1 << 23  # ~32 MB of float32; coarser texels for larger scenes

    def __init__(self, scene: "Scene", texel: float):
        if not (texel > 0 and math.isfinite(texel)):
            raise InvalidInput(f"the shadow map's texel must be positive, got {texel}")
        light = scene.light
        helper = np.array([1.0, 0.0, 0.0]) if abs(light[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
        e1 = np.cross(light, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(light, e1)
        self.light, self.axes = light, np.stack([e1, e2])
        corners = scene.corners.reshape(-1, 3)
        lo = (corners @ self.axes.T).min(0) - 1.0
        hi = (corners @ self.axes.T).max(0) + 1.0
        extent = hi - lo
        texel = max(float(texel), math.sqrt(extent[0] * extent[1] / self.MAX_TEXELS))
        self.texel, self.origin = texel, lo
        self.shape = (int(math.ceil(extent[1] / texel)) + 1, int(math.ceil(extent[0] / texel)) + 1)
        heights = np.full(self.shape[0] * self.shape[1], -np.inf, dtype=np.float64)
        spacing = 0.5 * texel
        for q in range(scene.n_quads):
            ns = int(math.ceil(scene.size[q, 0] / spacing)) + 1
            nt = int(math.ceil(scene.size[q, 1] / spacing)) + 1
            a = np.linspace(0.0, scene.size[q, 0], ns)
            b = np.linspace(0.0, scene.size[q, 1], nt)
            pts = (scene.origin[q] + a[:, None, None] * scene.axis_s[q] + b[None, :, None] * scene.axis_t[q]).reshape(-1, 3)
            ij = np.floor((pts @ self.axes.T - lo) / texel).astype(np.int64)
            np.maximum.at(heights, ij[:, 1] * self.shape[1] + ij[:, 0], pts @ light)
        self.heights = heights.reshape(self.shape).astype(np.float32)

    def lit(self, points: np.ndarray, cos_light: np.ndarray) -> np.ndarray:
        """Fraction (0..1) of the sun reaching each of ``points`` (N×3, scene coordinates) on
        surfaces whose normals make ``cos_light`` with the light."""
        c = (points @ self.axes.T - self.origin) / self.texel - 0.5
        i0 = np.floor(c).astype(np.int64)
        f = (c - i0).astype(np.float32)
        cos = np.clip(cos_light, 0.2, 1.0)
        tan = np.sqrt(1.0 - cos * cos) / cos
        height = points @ self.light + self.texel * (0.5 + 1.5 * tan)
        out = np.zeros(len(points), dtype=np.float32)
        rows, cols = self.shape
        for dj, di in ((0, 0), (0, 1), (1, 0), (1, 1)):
            i, j = i0[:, 0] + di, i0[:, 1] + dj
            inside = (i >= 0) & (i < cols) & (j >= 0) & (j < rows)
            blocked = np.zeros(len(points), dtype=bool)
            blocked[inside] = self.heights[j[inside], i[inside]] > height[inside]
            wi = f[:, 0] if di else 1.0 - f[:, 0]
            wj = f[:, 1] if dj else 1.0 - f[:, 1]
            out += np.where(blocked, np.float32(0.0), wi * wj)
        return out


# ----------------------------------------------------------------------------------------------
# The road (driving scenes)
# ----------------------------------------------------------------------------------------------


class Road:
    """A road on the ground plane ``y = 0`` along a smooth centreline (heading ``θ(s)`` of arc
    length ``s``; tangent ``(sin θ, cos θ)`` and right normal ``(cos θ, −sin θ)`` in ``(x, z)``).

    Lateral offset ``l`` (positive to the right): two driving lanes ``|l| < 3.25``, parking lanes
    up to 5.25, a kerb stripe, a sidewalk up to 7.75, verges (grass) beyond. Road coordinates
    ``(s, l)`` of any ground point come from a tiled lookup grid near the road, precomputed once
    (exact nearest centreline vertex), so the ground texture is a fixed function of the world point.
    """

    LANE_HALF_WIDTH = 3.25
    ROAD_HALF_WIDTH = 5.25
    KERB_WIDTH = 0.25
    SIDEWALK_OUTER = 7.75
    _CELL = 0.5        # metres per lookup cell
    _TILE = 32         # cells per lookup tile side
    _REACH = 24.0      # metres from the centreline covered by the lookup
    _FAR = 1000.0      # lateral offset reported far from the road

    def __init__(self, s: np.ndarray, x: np.ndarray, z: np.ndarray, heading: np.ndarray, period: float | None = None):
        self.s = np.asarray(s, dtype=np.float64)
        self.x = np.asarray(x, dtype=np.float64)
        self.z = np.asarray(z, dtype=np.float64)
        self.heading = np.asarray(heading, dtype=np.float64)
        #: Arc length of one lap of a closed road (``None``: open). A closed road's centreline
        #: repeats itself every ``period``; road coordinates ``s`` are then given in ``[0, period)``.
        self.period = period
        self._build_lookup()

    @classmethod
    def from_heading(cls, s: np.ndarray, heading: np.ndarray, period: float | None = None) -> "Road":
        """Integrate a heading profile ``θ(s)`` (radians, sampled on a uniform ``s`` grid) into a
        centreline through the origin at ``s = 0`` (``period``: see :attr:`period`)."""
        mid = 0.5 * (heading[1:] + heading[:-1])
        ds = np.diff(s)
        x = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
        z = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
        i0 = int(np.argmin(np.abs(s)))
        return cls(s, x - x[i0], z - z[i0], heading, period)

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline ``x, z`` and heading at arc lengths ``s``."""
        return np.interp(s, self.s, self.x), np.interp(s, self.s, self.z), np.interp(s, self.s, self.heading)

    def offset_point(self, s: np.ndarray | float, lateral: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """The ground point at arc length ``s`` and lateral offset ``lateral`` (right positive)."""
        x, z, th = self.at(s)
        return x + lateral * np.cos(th), z - lateral * np.sin(th)

    def _build_lookup(self) -> None:
        from scipy.spatial import cKDTree

        tile_m = self._CELL * self._TILE
        # A closed road is looked up on one lap (its other laps are the same ground).
        lap = (self.s >= 0.0) & (self.s < self.period) if self.period else np.ones(len(self.s), dtype=bool)
        lx, lz = self.x[lap], self.z[lap]
        ls, lh = self.s[lap], self.heading[lap]
        tree = cKDTree(np.column_stack([lx, lz]))
        step = max(1, int(round(2.0 / max(np.median(np.diff(ls)), 1e-3))))
        px, pz = lx[::step], lz[::step]
        r = int(math.ceil(self._REACH / tile_m))
        tx = np.floor(px / tile_m).astype(np.int64)
        tz = np.floor(pz / tile_m).astype(np.int64)
        dx, dz = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
        cand = np.unique(np.stack([(tx[:, None] + dx.ravel()).ravel(), (tz[:, None] + dz.ravel()).ravel()], 1), axis=0)
        self._tile_x0, self._tile_z0 = int(cand[:, 0].min()), int(cand[:, 1].min())
        nx = int(cand[:, 0].max()) - self._tile_x0 + 1
        nz = int(cand[:, 1].max()) - self._tile_z0 + 1
        self._tile_map = np.full((nz, nx), -1, dtype=np.int64)
        self._tile_map[cand[:, 1] - self._tile_z0, cand[:, 0] - self._tile_x0] = np.arange(len(cand))
        n = self._TILE + 1  # one apron cell, so that bilinear lookups never leave a tile
        k = np.arange(n) * self._CELL
        gx = cand[:, 0, None, None] * tile_m + k[None, None, :]
        gz = cand[:, 1, None, None] * tile_m + k[None, :, None]
        gx, gz = np.broadcast_arrays(gx, gz)
        pts = np.column_stack([gx.ravel(), gz.ravel()])
        _, idx = tree.query(pts)
        th = lh[idx]
        rx, rz = pts[:, 0] - lx[idx], pts[:, 1] - lz[idx]
        lateral = rx * np.cos(th) - rz * np.sin(th)
        along = ls[idx] + rx * np.sin(th) + rz * np.cos(th)
        self._grid = np.stack([along, lateral, th], axis=1).astype(np.float64)

    def coords(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Road coordinates ``(s, l)`` and local heading of ground points ``(x, z)``."""
        tile_m = self._CELL * self._TILE
        fx = x / tile_m
        fz = z / tile_m
        tx = np.floor(fx).astype(np.int64)
        tz = np.floor(fz).astype(np.int64)
        ix, iz = tx - self._tile_x0, tz - self._tile_z0
        nz, nx = self._tile_map.shape
        inside = (ix >= 0) & (ix < nx) & (iz >= 0) & (iz < nz)
        slot = np.full(len(x), -1, dtype=np.int64)
        slot[inside] = self._tile_map[iz[inside], ix[inside]]
        ok = slot >= 0
        s = np.zeros(len(x))
        lateral = np.full(len(x), self._FAR)
        heading = np.zeros(len(x))
        if ok.any():
            n = self._TILE + 1
            cx = (fx[ok] - tx[ok]) * self._TILE
            cz = (fz[ok] - tz[ok]) * self._TILE
            c0x = np.minimum(np.floor(cx).astype(np.int64), self._TILE - 1)
            c0z = np.minimum(np.floor(cz).astype(np.int64), self._TILE - 1)
            wx = (cx - c0x)[:, None]
            wz = (cz - c0z)[:, None]
            i00 = slot[ok] * n * n + c0z * n + c0x
            g = self._grid
            g00, g01, g10, g11 = g[i00], g[i00 + 1], g[i00 + n], g[i00 + n + 1]
            if self.period:
                # Across the lap's seam (s = 0 ≡ period) the corners' s differ by a lap: unwrap
                # them to g00's before interpolating, and heading likewise by a full turn.
                for c in (g01, g10, g11):
                    c[:, 0] += self.period * np.round((g00[:, 0] - c[:, 0]) / self.period)
                    c[:, 2] += 2 * np.pi * np.round((g00[:, 2] - c[:, 2]) / (2 * np.pi))
            val = (g00 * (1 - wx) + g01 * wx) * (1 - wz) + (g10 * (1 - wx) + g11 * wx) * wz
            # Where the nearest centreline vertex jumps between two far-apart parts of the road the
            # interpolated offset is meaningless; such points are far from any road: verge.
            lat = np.stack([g00[:, 1], g01[:, 1], g10[:, 1], g11[:, 1]], 1)
            seam = (np.abs(lat).min(1) > 9.0) & (lat.min(1) * lat.max(1) < 0)
            val[seam, 1] = self._FAR
            s[ok], lateral[ok], heading[ok] = val[:, 0], val[:, 1], val[:, 2]
            if self.period:
                s[ok] = np.mod(s[ok], self.period)
        return s, lateral, heading


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------

#: Coverage sample offsets (pixels) per pixel: n-rooks patterns, so that near-vertical and
#: near-horizontal edges get ``n`` distinct coverage levels (4: the rotated-grid pattern).
_SAMPLE_PATTERNS: dict[int, list[int]] = {
    1: [],
    4: [1, 3, 0, 2],
    8: [0, 4, 7, 5, 2, 6, 1, 3],
    16: [(5 * k + 3) % 16 for k in range(16)],
}


def _sample_offsets(samples: int) -> np.ndarray:
    perm = _SAMPLE_PATTERNS[samples]
    n = len(perm)
    offsets = [(0.0, 0.0)] + [((k + 0.5) / n - 0.5, (perm[k] + 0.5) / n - 0.5) for k in range(n)]
    return np.array(offsets, dtype=np.float64)


class Renderer:
    """Ray-casts a :class:`Scene` through a pinhole camera: a z-buffered pass per sample layer
    (pixel centre + coverage samples) over each visible rectangle's screen bounding box, then
    deferred, filtered shading of the visible surface points.
    """

    NEAR = 0.05
    FAR = 5000.0
    SMALL_BOX = 300  # rectangles with smaller screen bounding boxes (pixels) are batched

    def __init__(self, scene: Scene, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                 samples: int = 4, anisotropy: int = 4):
        self.scene = scene
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.width, self.height = int(width), int(height)
        self.offsets = _sample_offsets(samples)
        self.anisotropy = int(anisotropy)
        self.atlas = texture_atlas()
        self._size32 = scene.size.astype(np.float32)
        u = np.arange(self.width, dtype=np.float64)
        v = np.arange(self.height, dtype=np.float64)
        # Normalized image coordinates of every sample layer, separable: x depends on the column
        # only and y on the row only, so per-rectangle ray equations are cheap broadcasts.
        self._xn = ((u[None, :] + self.offsets[:, :1] - self.cx) / self.fx).astype(np.float32)[:, None, :]
        self._yn = ((v[None, :] + self.offsets[:, 1:] - self.cy) / self.fy).astype(np.float32)[:, :, None]

    # -- per-frame geometry -------------------------------------------------------------------

    def _camera_tables(self, rot: np.ndarray, trans: np.ndarray) -> dict[str, np.ndarray]:
        sc = self.scene
        oc = sc.origin @ rot.T + trans
        nc = sc.normal @ rot.T
        sc_ = sc.axis_s @ rot.T
        tc = sc.axis_t @ rot.T
        return {
            "n": nc, "s": sc_, "t": tc,
            "c": np.einsum("qi,qi->q", nc, oc),
            "so": np.einsum("qi,qi->q", sc_, oc),
            "to": np.einsum("qi,qi->q", tc, oc),
        }

    def _visible(self, rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the rectangles facing the camera and in view, and their pixel bounding
        boxes ``(x0, x1, y0, y1)`` (end-exclusive), from their corners clipped at the near plane."""
        sc = self.scene
        if sc.n_quads == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4), dtype=np.int64)
        centre = -rot.T @ trans
        front = np.einsum("qi,qi->q", sc.normal, sc.origin - centre) < 0
        cc = sc.corners @ rot.T + trans
        z = cc[..., 2]
        near = self.NEAR
        ahead = z >= near
        nxt = np.roll(cc, -1, axis=1)
        zn = nxt[..., 2]
        crosses = (z - near) * (zn - near) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            f = ((near - z) / (zn - z))[..., None]
            cut = cc + f * (nxt - cc)
        pts = np.concatenate([cc, cut], axis=1)
        ok = np.concatenate([ahead, crosses], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            pz = np.where(ok, pts[..., 2], 1.0)
            u = self.fx * pts[..., 0] / pz + self.cx
            v = self.fy * pts[..., 1] / pz + self.cy
        inf = np.inf
        umin = np.where(ok, u, inf).min(1)
        umax = np.where(ok, u, -inf).max(1)
        vmin = np.where(ok, v, inf).min(1)
        vmax = np.where(ok, v, -inf).max(1)
        zmin = np.where(ahead, z, inf).min(1)
        vis = front & ok.any(1) & (umax > -1) & (umin < self.width) & (vmax > -1) & (vmin < self.height)
        vis &= np.minimum(zmin, np.where(crosses.any(1), near, inf)) < self.FAR
        idx = np.nonzero(vis)[0]
        x0 = np.clip(np.floor(umin[idx]) - 1, 0, self.width).astype(np.int64)
        x1 = np.clip(np.ceil(umax[idx]) + 2, 0, self.width).astype(np.int64)
        y0 = np.clip(np.floor(vmin[idx]) - 1, 0, self.height).astype(np.int64)
        y1 = np.clip(np.ceil(vmax[idx]) + 2, 0, self.height).astype(np.int64)
        keep = (x1 > x0) & (y1 > y0)
        return idx[keep], np.stack([x0, x1, y0, y1], 1)[keep]

    def _rasterize(self, rot: np.ndarray, trans: np.ndarray, tables: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Surface id (−1 sky, 0 ground, k+1 rectangle k) and z-depth of every sample."""
        n_layers = len(self.offsets)
        shape = (n_layers, self.height, self.width)
        zbuf = np.full(shape, np.inf, dtype=np.float32)
        ids = np.full(shape, -1, dtype=np.int32)
        xn, yn = self._xn, self._yn
        if self.scene.road is not None:
            n = -rot[:, 1]  # ground normal (up) in camera coordinates
            c = float(n @ trans)
            with np.errstate(divide="ignore", invalid="ignore"):
                z = c / ((n[0] * xn + n[2]) + n[1] * yn)
            hit = (z > 0) & (z < self.FAR)
            zbuf[hit] = z[hit]
            ids[hit] = 0
        quads, boxes = self._visible(rot, trans)
        t32 = {k: v.astype(np.float32) for k, v in tables.items()}
        area = (boxes[:, 1] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 2])
        small = area <= self.SMALL_BOX
        with np.errstate(divide="ignore", invalid="ignore"):
            for q, (x0, x1, y0, y1) in zip(quads[~small].tolist(), boxes[~small].tolist()):
                xs = xn[:, :, x0:x1]
                ys = yn[:, y0:y1, :]
                z, m = self._hits(t32, q, xs, ys)
                zsub = zbuf[:, y0:y1, x0:x1]
                m &= z < zsub
                zsub[m] = z[m]
                ids[:, y0:y1, x0:x1][m] = q + 1
            if small.any():
                self._rasterize_small(quads[small], boxes[small], area[small], t32, zbuf, ids)
        return ids, zbuf

    def _hits(self, t32: dict[str, np.ndarray], q, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth along rays ``(xs, ys, 1)`` to the plane of rectangle(s) ``q`` and whether the ray
        hits inside the rectangle in front of the near plane (broadcasting over the arguments)."""
        n, a, b = t32["n"][q], t32["s"][q], t32["t"][q]
        z = t32["c"][q] / ((n[..., 0] * xs + n[..., 2]) + n[..., 1] * ys)
        s = z * ((a[..., 0] * xs + a[..., 2]) + a[..., 1] * ys) - t32["so"][q]
        size = self._size32[q]
        m = (s >= 0) & (s <= size[..., 0])
        t = z * ((b[..., 0] * xs + b[..., 2]) + b[..., 1] * ys) - t32["to"][q]
        m &= t >= 0
        m &= t <= size[..., 1]
        m &= z > self.NEAR
        return z, m

    def _rasterize_small(self, quads, boxes, area, t32, zbuf, ids) -> None:
        """Rasterize many small rectangles at once (the per-rectangle loop would be dominated by
        Python overhead for the hundreds of distant façades along a street): every (rectangle,
        pixel, layer) candidate in one vectorized pass, then a scatter-min into the z-buffer."""
        n_layers = len(self.offsets)
        owner = np.repeat(np.arange(len(quads)), area)
        local = np.arange(int(area.sum())) - np.repeat(np.cumsum(area) - area, area)
        w = (boxes[:, 1] - boxes[:, 0])[owner]
        px = boxes[owner, 0] + local % w
        py = boxes[owner, 2] + local // w
        q = quads[owner]
        layer = np.arange(n_layers)[:, None]
        xs = self._xn[layer, 0, px[None, :]]
        ys = self._yn[layer, py[None, :], 0]
        z, m = self._hits(t32, q[None, :], xs, ys)
        flat = (layer * self.height + py[None, :]) * self.width + px[None, :]
        zflat, iflat = zbuf.reshape(-1), ids.reshape(-1)
        m &= z < zflat[flat]
        flat, z, q = flat[m], z[m], np.broadcast_to(q[None, :], m.shape)[m]
        np.minimum.at(zflat, flat, z)
        win = z == zflat[flat]
        iflat[flat[win]] = q[win] + 1

    # -- shading ------------------------------------------------------------------------------

    def _shade(self, u: np.ndarray, v: np.ndarray, ids: np.ndarray, rot: np.ndarray, trans: np.ndarray,
               tables: dict[str, np.ndarray]) -> np.ndarray:
        """Irradiance of the surface ``ids`` seen at pixel coordinates ``(u, v)``, filtered over a
        one-pixel footprint."""
        out = np.empty(len(u), dtype=np.float32)
        xn = (u - self.cx) / self.fx
        yn = (v - self.cy) / self.fy
        sky = ids < 0
        if sky.any():
            out[sky] = self._shade_sky(xn[sky], yn[sky], rot)
        sc = self.scene
        shadows = sc.shadow_map
        ground = ids == 0
        if ground.any():
            n, a, b = -rot[:, 1], rot[:, 0], rot[:, 2]  # up, world x and world z in camera axes
            sel = np.nonzero(ground)[0]
            geo = self._plane_coords(xn[sel], yn[sel], n, a, b, n @ trans, a @ trans, b @ trans)
            if shadows is None:
                # Without cast shadows the ground is lit by the ambient term alone (its normal
                # taken downward: an overcast look the benchmark sequences were rendered with).
                out[sel] = self._shade_road(*geo) * np.float32(sc.shading(-_UP))
            else:
                cos = max(0.0, float(_UP @ sc.light))
                points = self._scene_points(xn[sel], yn[sel], n, n @ trans, rot, trans)
                lit = shadows.lit(points, np.full(len(sel), cos))
                out[sel] = self._shade_road(*geo) * (np.float32(sc.ambient) + np.float32((1.0 - sc.ambient) * cos) * lit)
        quad = ids > 0
        if quad.any():
            sel = np.nonzero(quad)[0]
            q = ids[sel].astype(np.int64) - 1
            tb = tables
            geo = self._plane_coords(xn[sel], yn[sel], tb["n"][q].T, tb["s"][q].T, tb["t"][q].T,
                                     tb["c"][q], tb["so"][q], tb["to"][q])
            out[sel] = self._shade_quads(q, *geo)
            if shadows is not None:
                # Sunlit faces lose their direct share where something stands between them and
                # the sun: (ambient + (1 − ambient)·cos·lit) over the unshadowed shading.
                sunlit = np.nonzero(sc.direct[q] > 0)[0]
                if len(sunlit):
                    k = q[sunlit]
                    points = self._scene_points(xn[sel][sunlit], yn[sel][sunlit], tb["n"][k].T, tb["c"][k], rot, trans)
                    lit = shadows.lit(points, sc.direct[k])
                    direct = (1.0 - sc.ambient) * sc.direct[k]
                    out[sel[sunlit]] *= ((sc.ambient + direct * lit) / (sc.ambient + direct)).astype(np.float32)
        return out

    @staticmethod
    def _scene_points(xn, yn, n, c, rot, trans) -> np.ndarray:
        """Scene coordinates of the points seen along rays ``(xn, yn, 1)`` on planes ``n·X = c``
        (camera coordinates; ``X_cam = rot · X_scene + trans``)."""
        z = c / (n[0] * xn + n[1] * yn + n[2])
        cam = np.stack([xn * z, yn * z, z], 1)
        return (cam - trans) @ rot

    def _plane_coords(self, xn, yn, n, a, b, c, ao, bo):
        """Plane coordinates ``(s, t)`` of the points seen along rays ``(xn, yn, 1)`` on planes
        ``n·X = c`` with in-plane axes ``a, b`` (``s = a·X − ao``), and their derivatives per
        pixel step in u and v (exact, from the ray–plane intersection)."""
        den = n[0] * xn + n[1] * yn + n[2]
        z = c / den
        da = a[0] * xn + a[1] * yn + a[2]
        db = b[0] * xn + b[1] * yn + b[2]
        s = z * da - ao
        t = z * db - bo
        ku, kv = z / self.fx, z / self.fy
        ra, rb = da / den, db / den
        su = ku * (a[0] - ra * n[0])
        sv = kv * (a[1] - ra * n[1])
        tu = ku * (b[0] - rb * n[0])
        tv = kv * (b[1] - rb * n[1])
        return s, t, su, sv, tu, tv

    def _layer(self, tex, tpm, off_s, off_t, s, t, su, sv, tu, tv, anisotropy: int | None = None) -> np.ndarray:
        return self.atlas.sample(tex, s * tpm + off_s, t * tpm + off_t, su * tpm, sv * tpm, tu * tpm, tv * tpm,
                                 self.anisotropy if anisotropy is None else anisotropy)

    def _shade_quads(self, q, s, t, su, sv, tu, tv) -> np.ndarray:
        sc = self.scene
        off_s, off_t = sc.tex_offset[q, 0], sc.tex_offset[q, 1]
        value = 0.5 + sc.contrast[q, 0].astype(np.float32) * (
            self._layer(sc.tex[q, 0], sc.texels_per_metre[q, 0], off_s, off_t, s, t, su, sv, tu, tv) - 0.5)
        second = np.nonzero(sc.tex[q, 1] >= 0)[0]
        if len(second):
            k = q[second]
            g = (s[second], t[second], su[second], sv[second], tu[second], tv[second])
            # The second layer gets its own offset (swapped) so the two layers are not aligned.
            value[second] += sc.contrast[k, 1].astype(np.float32) * (
                self._layer(sc.tex[k, 1], sc.texels_per_metre[k, 1], off_t[second], off_s[second], *g,
                            anisotropy=min(2, self.anisotropy)) - 0.5)
        win = np.nonzero(sc.has_windows[q])[0]
        if len(win):
            w = sc.windows[q[win]]
            ws, wt = s[win], t[win]
            fs = np.abs(su[win]) + np.abs(sv[win]) + 1e-3
            ft = np.abs(tu[win]) + np.abs(tv[win]) + 1e-3
            cover = _pulse_coverage(ws - w[:, 4], fs, w[:, 0], w[:, 1])
            cover *= _pulse_coverage(wt - w[:, 5], ft, w[:, 2], w[:, 3])
            # Panes only between the bottom and below the roof: clip with box-filtered bounds.
            cover *= np.clip(np.minimum(wt + ft / 2, w[:, 6]) - np.maximum(wt - ft / 2, w[:, 5]), 0, None) / ft
            value[win] *= (1.0 - (1.0 - w[:, 7]) * cover).astype(np.float32)
        return value * sc.gain[q].astype(np.float32)

    def _shade_road(self, x, z, xu, xv, zu, zv) -> np.ndarray:
        road = self.scene.road
        s, lat, th = road.coords(x, z)
        st, ct = np.sin(th), np.cos(th)
        lu, lv = ct * xu - st * zu, ct * xv - st * zv
        su, sv = st * xu + ct * zu, st * xv + ct * zv
        fl = np.abs(lu) + np.abs(lv) + 0.004
        fs = np.abs(su) + np.abs(sv) + 0.004
        al = np.abs(lat)
        rh, kw, so, lh = Road.ROAD_HALF_WIDTH, Road.KERB_WIDTH, Road.SIDEWALK_OUTER, Road.LANE_HALF_WIDTH
        w_road = _interval_coverage(al, fl, -1.0, rh)
        w_kerb = _interval_coverage(al, fl, rh, rh + kw)
        w_side = _interval_coverage(al, fl, rh + kw, so)
        w_verge = np.clip(1.0 - w_road - w_kerb - w_side, 0.0, 1.0)
        value = np.zeros(len(x), dtype=np.float32)
        ix = self.atlas.index
        world = (x, z, xu, xv, zu, zv)
        along = (s, lat, su, sv, lu, lv)

        def add(weight, layers, gain, coords):
            sel = np.nonzero(weight > 1e-4)[0]
            if not len(sel):
                return
            g = [c[sel] for c in coords]
            acc = np.full(len(sel), 0.5, dtype=np.float32)
            for j, (name, mpt, contrast, offset) in enumerate(layers):
                tex = np.full(len(sel), ix[name], dtype=np.int64)
                # Secondary layers (low contrast) get fewer anisotropic taps: cheaper, hardly visible.
                aniso = None if j == 0 else min(2, self.anisotropy)
                acc += np.float32(contrast) * (self._layer(tex, TEXTURE_SIZE / mpt, offset, 3 * offset, *g, anisotropy=aniso) - 0.5)
            value[sel] += (weight[sel] * gain).astype(np.float32) * acc

        add(w_road, [("gravel", 3.0, 0.7, 17.0), ("moon", 23.0, 0.6, 301.0)], 0.42, world)
        add(w_kerb, [("gravel", 1.0, 0.3, 71.0)], 0.85, world)
        add(w_side, [("brick", 2.5, 0.8, 5.0)], 0.62, along)
        add(w_verge, [("grass", 2.0, 1.0, 123.0), ("moon", 29.0, 0.5, 5.0)], 0.5, world)
        paint = _interval_coverage(lat, fl, -0.075, 0.075) * _pulse_coverage(s, fs, 9.0, 3.0)
        paint += _interval_coverage(al, fl, lh - 0.07, lh + 0.07)
        paint = np.minimum(paint, 1.0).astype(np.float32)
        return value + paint * (np.float32(0.85) - value)

    def _shade_sky(self, xn, yn, rot) -> np.ndarray:
        if not self.scene.sky:
            return np.full(len(xn), self.scene.background, dtype=np.float32)
        d = np.stack([xn, yn, np.ones_like(xn)], 0)
        up = -(rot[1] @ d) / np.sqrt((d * d).sum(0))  # rot[1] = scene y axis in camera coordinates
        # A smooth gradient, brighter toward the horizon: nearly textureless, like a hazy sky.
        return (0.25 + 0.09 * np.exp(-4.0 * np.maximum(up, 0.0))).astype(np.float32)

    def render(self, rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Irradiance (float32, H×W) and z-depth (float32, inf where nothing is hit) for the
        camera ``X_cam = rot · X_scene + trans``."""
        rot = np.asarray(rot, dtype=np.float64)
        trans = np.asarray(trans, dtype=np.float64)
        tables = self._camera_tables(rot, trans)
        ids, zbuf = self._rasterize(rot, trans, tables)
        w, h = self.width, self.height
        centre = ids[0].ravel()
        if len(self.offsets) > 1:
            mixed = (ids[1:] != ids[:1]).any(0).ravel()
        else:
            mixed = np.zeros(h * w, dtype=bool)
        irr = np.empty(h * w, dtype=np.float32)
        pu = np.nonzero(~mixed)[0]
        irr[pu] = self._shade((pu % w).astype(np.float64), (pu // w).astype(np.float64), centre[pu], rot, trans, tables)
        pm = np.nonzero(mixed)[0]
        if len(pm):
            n = len(self.offsets) - 1
            du = self.offsets[1:, 0][:, None]
            dv = self.offsets[1:, 1][:, None]
            uu = ((pm % w)[None, :] + du).ravel()
            vv = ((pm // w)[None, :] + dv).ravel()
            sub_ids = ids[1:].reshape(n, -1)[:, pm].ravel()
            vals = self._shade(uu, vv, sub_ids, rot, trans, tables).reshape(n, len(pm))
            irr[pm] = vals.mean(0)
        return irr.reshape(h, w), zbuf[0].copy()


# ----------------------------------------------------------------------------------------------
# Scenes and trajectories
# ----------------------------------------------------------------------------------------------


def _pose_between(rot_sc: np.ndarray, centres: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """The camera-to-scene rotation and centre at fractional frame ``t``: linear in position and
    along the geodesic in rotation between the frames around it (extrapolated past the ends
    with the first or last step)."""
    n = len(centres)
    if n == 1:
        return rot_sc[0], centres[0]
    a = int(np.clip(math.floor(t), 0, n - 2))
    f = t - a
    step = rot_sc[a].T @ rot_sc[a + 1]
    angle = math.acos(float(np.clip((np.trace(step) - 1.0) / 2.0, -1.0, 1.0)))
    if angle < 1e-12:
        turn = np.eye(3)
    else:
        axis = np.array([step[2, 1] - step[1, 2], step[0, 2] - step[2, 0], step[1, 0] - step[0, 1]]) / (2.0 * math.sin(angle))
        k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        turn = np.eye(3) + math.sin(f * angle) * k + (1.0 - math.cos(f * angle)) * (k @ k)  # Rodrigues
    return rot_sc[a] @ turn, centres[a] + f * (centres[a + 1] - centres[a])


def _motion_blurred(renderer: "Renderer", rot_sc: np.ndarray, centres: np.ndarray, i: int, exposure: float, samples: int) -> np.ndarray:
    """Frame ``i``'s irradiance averaged over its exposure (a fraction of the frame interval
    centred on the frame's time), from ``samples`` renders at evenly spread poses."""
    total = None
    for s in range(samples):
        t = i + exposure * ((s + 0.5) / samples - 0.5)
        rot, centre = _pose_between(rot_sc, centres, t)
        irr, _ = renderer.render(rot.T, -rot.T @ centre)
        total = irr if total is None else total + irr
    return total / np.float32(samples)


def _smooth_signal(rng: np.random.Generator, t: np.ndarray, freq: tuple[float, float], terms: int = 4) -> np.ndarray:
    """A smooth random signal of time ``t`` (seconds) with unit RMS: a sum of sinusoids of random
    frequencies (Hz) in ``freq`` and random phases."""
    f = rng.uniform(freq[0], freq[1], terms)
    phase = rng.uniform(0.0, 2 * np.pi, terms)
    amp = rng.uniform(0.5, 1.0, terms)
    x = (amp[:, None] * np.sin(2 * np.pi * f[:, None] * np.asarray(t)[None, :] + phase[:, None])).sum(0)
    return x / np.sqrt(0.5 * (amp**2).sum())


def _smootherstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


def _make_road(rng: np.random.Generator, s_end: float, winding: bool, turn_angle_deg: float) -> Road:
    """A centreline from ``s = −60`` to ``s_end``: nearly straight with gentle bends, or, with
    ``winding``, a first turn of ``turn_angle_deg`` starting 8–15 m ahead and further turns of
    20–90° every 60–140 m (alternating mostly, so the road does not loop back onto itself)."""
    s = np.arange(-60.0, s_end + 0.125, 0.25)
    heading = np.radians(1.5) * _smooth_signal(rng, s, (1 / 400, 1 / 150), 3)
    heading -= np.interp(0.0, s, heading)
    if winding:
        sign = rng.choice([-1.0, 1.0])
        start = rng.uniform(8.0, 15.0)
        angle, length = np.radians(turn_angle_deg), rng.uniform(25.0, 40.0)
        while start < s_end:
            heading += sign * angle * _smootherstep((s - start) / length)
            start += length + rng.uniform(60.0, 140.0)
            angle, length = np.radians(rng.uniform(20.0, 90.0)), rng.uniform(25.0, 50.0)
            sign = -sign if rng.random() < 0.8 else sign
    return Road.from_heading(s, heading)


def _block_road(rng: np.random.Generator, s_end: float) -> Road:
    """A closed road around a city block: four straights joined by four circular corners of
    radius 16 m, all turning the same way (left or right, by seed), one lap 315 m long. The lap is
    a multiple of the road markings' and the pavement texture's periods (9 m and 5 m), so the
    ground is seamless where a lap ends. ``s = 0`` is the middle of the first straight; the
    centreline is sampled from ``s = −60`` to ``s_end`` (more laps repeat the first)."""
    period, radius = 315.0, 16.0
    corner = 0.5 * np.pi * radius
    first = rng.uniform(50.0, 70.0)  # the straights along the first direction
    second = 0.5 * (period - 4 * corner) - first  # closes the lap: 2·(first + second) + 4·corner = period
    sign = rng.choice([-1.0, 1.0])
    # One lap's heading, from the middle of the first straight.
    pieces = [(first / 2, 0.0), (corner, 1.0), (second, 0.0), (corner, 1.0), (first, 0.0), (corner, 1.0), (second, 0.0),
              (corner, 1.0), (first / 2, 0.0)]
    knots_s, knots_h = [0.0], [0.0]
    for length, turning in pieces:
        knots_s.append(knots_s[-1] + length)
        knots_h.append(knots_h[-1] + sign * turning * length / radius)
    s = np.arange(-60.0, s_end + 0.125, 0.25)
    laps = np.floor(s / period)
    heading = np.interp(s - laps * period, knots_s, knots_h) + laps * sign * 2 * np.pi
    return Road.from_heading(s, heading, period)


def _driving_scene(rng: np.random.Generator, road: Road, s_min: float, s_max: float, sky: bool,
                   light: Sequence[float] = (0.45, -0.75, 0.35), ambient: float = 0.55) -> Scene:
    """Buildings with windows and murals on both sides of the road (with gaps, varying setback,
    height and depth), a row of taller buildings behind, low walls in some gaps, parked cars and
    poles with signs."""
    quads: list[Quad] = []
    rh = Road.ROAD_HALF_WIDTH

    def clear_of_road(center, yaw, half, min_lateral) -> bool:
        # Sample the footprint; every sample must keep ``min_lateral`` from every part of the road.
        rot = _rot_y(yaw)
        a = np.linspace(-1, 1, max(2, int(2 * half[0]) + 2))
        b = np.linspace(-1, 1, max(2, int(2 * half[2]) + 2))
        ga, gb = np.meshgrid(a, b)
        px = center[0] + half[0] * ga * rot[0, 0] + half[2] * gb * rot[0, 2]
        pz = center[2] + half[0] * ga * rot[2, 0] + half[2] * gb * rot[2, 2]
        _, lat, _ = road.coords(px.ravel(), pz.ravel())
        return bool(np.all(np.abs(lat) >= min_lateral))

    def along_box(s0, s1, side, setback, depth, height, bottom=0.0):
        # Box whose road-facing face is the chord between the two setback points.
        ax, az = road.offset_point(s0, side * setback)
        bx, bz = road.offset_point(s1, side * setback)
        cx, cz = bx - ax, bz - az
        length = math.hypot(cx, cz)
        tx, tz = cx / length, cz / length
        away = (side * tz, -side * tx)
        centre = np.array([(ax + bx) / 2 + away[0] * depth / 2, -(bottom + height / 2), (az + bz) / 2 + away[1] * depth / 2])
        yaw = math.atan2(tx, tz)
        return centre, yaw, np.array([depth / 2, height / 2, length / 2])

    # Façade textures: (photograph, metres per tile range, second layer). Fine-grained photographs
    # (gravel) get a coarse second layer so that they keep contrast when seen from far away;
    # coarse ones (brick, moon) a fine one for detail near by.
    facade_textures = [("brick", 3.5, 4.5, "fine"), ("moon", 4.0, 6.0, "fine"), ("gravel", 2.0, 3.0, "coarse"),
                       ("brick", 5.0, 6.0, "fine"), ("grass", 3.0, 4.0, "coarse")]
    murals = ["camera", "astronaut", "coffee", "rocket", "chelsea", "coins", "page", "text"]

    def facade_material(windows: bool) -> tuple[Material, Material]:
        name, lo, hi, second = facade_textures[rng.integers(len(facade_textures))]
        if second == "fine":
            extra = Layer(("gravel", "grass")[rng.integers(2)], rng.uniform(0.4, 0.7), 0.35)
        else:
            extra = Layer(("moon", "camera", "chelsea")[rng.integers(3)], rng.uniform(8.0, 14.0), 0.6)
        layers = (Layer(name, rng.uniform(lo, hi), 0.8), extra)
        gain = rng.uniform(0.5, 0.9)
        win = None
        if windows:
            ps = rng.uniform(2.2, 3.6)
            win = Windows(ps, rng.uniform(0.35, 0.6) * ps, rng.uniform(2.8, 3.4), rng.uniform(1.2, 1.7),
                          rng.uniform(0, ps), rng.uniform(0.8, 1.4), 0.8, rng.uniform(0.2, 0.45))
        return Material(layers, gain, win), Material(layers, gain)

    for side in (1.0, -1.0):
        front_key = "-x" if side > 0 else "+x"
        # Front row.
        s = s_min + rng.uniform(0.0, 5.0)
        while s < s_max:
            length = rng.uniform(6.0, 20.0)
            if rng.random() < 0.3:
                gap = rng.uniform(3.0, 12.0)
                if rng.random() < 0.5:  # a low wall or fence across the gap
                    c, yaw, half = along_box(s, s + gap, side, rng.uniform(7.9, 9.0), 0.3, rng.uniform(0.8, 2.2))
                    if clear_of_road(c, yaw, half, rh + Road.KERB_WIDTH + 2.0):
                        mat = Material((Layer(("brick", "gravel", "moon")[rng.integers(3)], rng.uniform(1.5, 3.0), 0.9),
                                        Layer("grass", 0.5, 0.3)), rng.uniform(0.45, 0.8))
                        quads += box_quads(c, yaw, half, mat, rng, skip=("+y",))
                s += gap
                continue
            c, yaw, half = along_box(s, s + length, side, rng.uniform(7.9, 12.0), rng.uniform(8.0, 15.0), rng.uniform(4.0, 16.0))
            if clear_of_road(c, yaw, half, Road.SIDEWALK_OUTER):
                front, other = facade_material(rng.random() < 0.75)
                mats = {k: other for k in ("+x", "-x", "+y", "-y", "+z", "-z")}
                mats[front_key] = front
                quads += box_quads(c, yaw, half, mats, rng, skip=("+y",))
                if rng.random() < 0.3 and 2 * half[2] > 3.0:  # a mural or poster on the façade, 2 cm in front of it
                    rot = _rot_y(yaw)
                    normal = rot[:, 0] * (-side)
                    axis_t = _UP.copy()
                    axis_s = np.cross(axis_t, normal)
                    w, h = rng.uniform(2.0, min(6.0, 2 * half[2] - 1.0)), rng.uniform(1.5, min(3.5, 2 * half[1] - 1.0))
                    face_c = c - side * (half[0] + 0.02) * rot[:, 0]
                    origin = np.array([face_c[0], -rng.uniform(0.5, max(0.6, 2 * half[1] - h - 0.3)), face_c[2]])
                    origin = origin - (w / 2) * axis_s + rng.uniform(-0.3, 0.3) * axis_s * max(0.0, 2 * half[2] - w)
                    mat = Material((Layer(murals[rng.integers(len(murals))], max(w, h), 1.0), Layer("gravel", 0.5, 0.25)),
                                   rng.uniform(0.6, 0.95))
                    quads.append(Quad(origin, axis_s, axis_t, (w, h), mat, tuple(rng.uniform(0, 1024, 2))))
            s += length + (0.0 if rng.random() < 0.4 else rng.uniform(0.3, 2.0))
        # Back row, seen through the gaps.
        s = s_min + rng.uniform(0.0, 10.0)
        while s < s_max:
            length = rng.uniform(10.0, 30.0)
            if rng.random() < 0.65:
                c, yaw, half = along_box(s, s + length, side, rng.uniform(24.0, 40.0), rng.uniform(10.0, 20.0), rng.uniform(8.0, 30.0))
                if clear_of_road(c, yaw, half, Road.SIDEWALK_OUTER):
                    front, other = facade_material(rng.random() < 0.8)
                    quads += box_quads(c, yaw, half, {k: (front if k in ("-x", "+x") else other)
                                                      for k in ("+x", "-x", "+y", "-y", "+z", "-z")}, rng, skip=("+y",))
            s += length + rng.uniform(0.0, 6.0)
        # Parked cars: a body and a cabin, in the parking lane.
        s = s_min + rng.uniform(0.0, 8.0)
        while s < s_max:
            length = rng.uniform(3.8, 4.8)
            if rng.random() < 0.55:
                width = rng.uniform(1.65, 1.85)
                lateral = side * (0.5 * (Road.LANE_HALF_WIDTH + rh) + rng.uniform(-0.05, 0.05))
                _, _, th = road.at(s + length / 2)
                yaw = float(th) + np.radians(rng.uniform(-1.5, 1.5))
                cx, cz = road.offset_point(s + length / 2, lateral)
                body = rng.uniform(0.85, 1.05)  # roof of the body; the body starts 0.25 m above the road
                mat = Material((Layer(murals[rng.integers(len(murals))], rng.uniform(1.5, 3.0), 0.9),
                                Layer("gravel", 0.3, 0.3)), rng.uniform(0.35, 0.9))
                c = np.array([float(cx), -(0.25 + body) / 2, float(cz)])
                half = np.array([width / 2, (body - 0.25) / 2, length / 2])
                if clear_of_road(c, yaw, half, Road.LANE_HALF_WIDTH - 0.2):
                    quads += box_quads(c, yaw, half, mat, rng)
                    cabin_h = rng.uniform(0.45, 0.6)
                    rot = _rot_y(yaw)
                    cc = c + rot[:, 2] * rng.uniform(-0.5, 0.1)
                    cc[1] = -(body + cabin_h / 2)
                    glass = Material((Layer("moon", 2.0, 0.6), Layer("gravel", 0.3, 0.2)), rng.uniform(0.2, 0.35))
                    quads += box_quads(cc, yaw, [width / 2 - 0.1, cabin_h / 2, rng.uniform(0.9, 1.3)], glass, rng, skip=("+y",))
            s += length + rng.uniform(0.8, 8.0)
        # Poles, some with a sign facing the traffic.
        s = s_min + rng.uniform(0.0, 10.0)
        while s < s_max:
            lateral = side * (rh + Road.KERB_WIDTH + rng.uniform(0.3, 0.6))
            cx, cz = road.offset_point(s, lateral)
            _, _, th = road.at(s)
            height = rng.uniform(3.5, 7.0)
            mat = Material((Layer("gravel", 1.0, 0.6), Layer("moon", 4.0, 0.5)), rng.uniform(0.3, 0.55))
            quads += box_quads([float(cx), -height / 2, float(cz)], float(th), [0.07, height / 2, 0.07], mat, rng,
                               skip=("+y",))
            if rng.random() < 0.4:
                sign = Material((Layer(murals[rng.integers(len(murals))], 0.8, 1.0),), rng.uniform(0.6, 0.95))
                rot = _rot_y(float(th))
                sc = np.array([float(cx), -height + 0.6, float(cz)]) - rot[:, 2] * 0.1
                quads += box_quads(sc, float(th), [0.35, 0.3, 0.025], sign, rng)
            s += rng.uniform(10.0, 25.0)
    return Scene(quads, road, light=light, ambient=ambient, sky=sky)


def _driving_trajectory(rng: np.random.Generator, road: Road, n: int, step: float, fps: float,
                        jitter_deg: float, ramp_frames: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Scene-frame camera rotations (camera-to-scene) and centres, driving in the right lane at
    ``step`` metres per frame, 1.5 m above the road, with smooth pitch/roll/yaw and height jitter.
    With ``ramp_frames``, the car starts at a tenth of that speed and accelerates linearly to it
    over that many frames (a gentle start)."""
    lane = Road.LANE_HALF_WIDTH / 2
    lx, lz = road.offset_point(road.s, lane)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(lx), np.diff(lz)))])
    arc -= np.interp(0.0, road.s, arc)
    if ramp_frames > 0:
        factor = np.minimum(1.0, 0.1 + 0.9 * np.arange(1, n) / ramp_frames)
        target = np.concatenate([[0.0], np.cumsum(step * factor)])
    else:
        target = np.arange(n) * step
    x = np.interp(target, arc, lx)
    z = np.interp(target, arc, lz)
    heading = np.interp(target, arc, road.heading)
    t = np.arange(n) / fps
    j = np.radians(jitter_deg)
    yaw = heading + 0.3 * j * _smooth_signal(rng, t, (0.1, 0.6))
    pitch = j * _smooth_signal(rng, t, (0.3, 1.5))
    roll = 0.5 * j * _smooth_signal(rng, t, (0.2, 1.0))
    height = 1.5 + 0.02 * _smooth_signal(rng, t, (0.3, 1.5))
    rot = _rot_y(yaw) @ _rot_x(pitch) @ _rot_z(roll)
    return rot, np.stack([x, -height, z], 1)


def _room_scene(rng: np.random.Generator) -> tuple[Scene, np.ndarray]:
    """A box room with textured walls, floor and ceiling, posters and a door, furniture along
    the walls, a table and a few low boxes; returns the scene and the half-extents ``(x, z)`` of
    the floor region the camera may move over (kept ≥ 0.6 m from the furniture)."""
    wx, wz, wy = rng.uniform(5.5, 7.0), rng.uniform(4.5, 6.0), rng.uniform(2.6, 3.2)
    walls = [("brick", 2.0, 3.5, 0.9), ("moon", 2.5, 4.0, 1.0), ("gravel", 1.5, 2.5, 0.7), ("brick", 3.5, 5.0, 0.8)]
    detail = ("gravel", "grass")

    def wall_material() -> Material:
        name, lo, hi, con = walls[rng.integers(len(walls))]
        return Material((Layer(name, rng.uniform(lo, hi), con), Layer(detail[rng.integers(2)], rng.uniform(0.25, 0.4), 0.3)),
                        rng.uniform(0.55, 0.85))

    mats = {k: wall_material() for k in ("+x", "-x", "+z", "-z")}
    mats["+y"] = Material((Layer(("brick", "grass", "gravel")[rng.integers(3)], rng.uniform(1.2, 2.5), 0.9),
                           Layer("gravel", 0.3, 0.3)), rng.uniform(0.45, 0.7))  # floor
    mats["-y"] = Material((Layer("moon", rng.uniform(2.5, 3.5), 0.8), Layer("gravel", 0.4, 0.3)), 0.8)  # ceiling
    quads = box_quads([0.0, -wy / 2, 0.0], 0.0, [wx / 2, wy / 2, wz / 2], mats, rng, inward=True, pad=0.01)
    photos = ["camera", "astronaut", "coffee", "rocket", "chelsea", "coins", "page", "text"]
    band = 1.0  # furniture stays within this distance of the walls
    # Posters and a door: thin boxes against the walls.
    for k in range(int(rng.integers(4, 8))):
        wall = int(rng.integers(4))
        is_door = k == 0
        w = rng.uniform(0.6, 1.4) if not is_door else 0.9
        h = rng.uniform(0.5, 1.2) if not is_door else 2.0
        along = wz if wall < 2 else wx
        pos = rng.uniform(-along / 2 + w, along / 2 - w)
        y = -(h / 2 if is_door else rng.uniform(1.2, wy - 0.4 - h / 2))
        mat = (Material((Layer("gravel", 1.0, 0.5), Layer("moon", 2.0, 0.6)), 0.3) if is_door
               else Material((Layer(photos[rng.integers(len(photos))], max(w, h), 1.0),), rng.uniform(0.6, 0.95)))
        if wall < 2:
            sgn = 1.0 if wall == 0 else -1.0
            c, half = [sgn * (wx / 2 - 0.02), y, pos], [0.02, h / 2, w / 2]
        else:
            sgn = 1.0 if wall == 2 else -1.0
            c, half = [pos, y, sgn * (wz / 2 - 0.02)], [w / 2, h / 2, 0.02]
        quads += box_quads(c, 0.0, half, mat, rng)

    def furniture_material() -> Material:
        return Material((Layer(photos[rng.integers(len(photos))], rng.uniform(0.7, 1.5), 1.0),
                         Layer(detail[rng.integers(2)], rng.uniform(0.2, 0.35), 0.3)), rng.uniform(0.45, 0.9))

    # Furniture against the walls (within the band), slightly rotated.
    for _ in range(int(rng.integers(6, 10))):
        wall = int(rng.integers(4))
        depth, width, height = rng.uniform(0.4, band - 0.2), rng.uniform(0.5, 1.6), rng.uniform(0.4, 2.0)
        along = wz if wall < 2 else wx
        pos = rng.uniform(-along / 2 + width / 2 + 0.1, along / 2 - width / 2 - 0.1)
        yaw = np.radians(rng.uniform(-8, 8))
        gap = rng.uniform(0.05, 0.15)
        if wall < 2:
            sgn = 1.0 if wall == 0 else -1.0
            c, half = [sgn * (wx / 2 - gap - depth / 2), -height / 2, pos], [depth / 2, height / 2, width / 2]
        else:
            sgn = 1.0 if wall == 2 else -1.0
            c, half = [pos, -height / 2, sgn * (wz / 2 - gap - depth / 2)], [width / 2, height / 2, depth / 2]
        quads += box_quads(c, yaw, half, furniture_material(), rng, skip=("+y",))
    # A table in a corner region: top and four legs.
    tx, tz = rng.choice([-1.0, 1.0]) * (wx / 2 - 0.8), rng.choice([-1.0, 1.0]) * (wz / 2 - 0.8)
    top = furniture_material()
    quads += box_quads([tx, -0.74, tz], 0.0, [0.6, 0.02, 0.4], top, rng)
    for lx in (-0.55, 0.55):
        for lz in (-0.35, 0.35):
            quads += box_quads([tx + lx, -0.36, tz + lz], 0.0, [0.03, 0.36, 0.03], top, rng, skip=("+y", "-y"))
    # Camera region: away from the walls and the furniture band.
    region = np.array([wx / 2 - band - 0.7, wz / 2 - band - 0.7])
    # A few low boxes on the floor in the middle (the camera stays above 1.2 m).
    for _ in range(int(rng.integers(2, 4))):
        half = [rng.uniform(0.15, 0.4), rng.uniform(0.1, 0.25), rng.uniform(0.15, 0.4)]
        c = [rng.uniform(-region[0], region[0]), -half[1], rng.uniform(-region[1], region[1])]
        quads += box_quads(c, rng.uniform(0, np.pi), half, furniture_material(), rng, skip=("+y",))
    return Scene(quads, None, light=(0.3, -1.0, 0.2), ambient=0.6, sky=False, background=0.3), region


def _room_trajectory(rng: np.random.Generator, region: np.ndarray, n: int, step: float, fps: float,
                     rotation_speed_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """A hand-held camera in the room: a smooth random path inside ``region`` (half-extents in x
    and z, height 1.2–1.8 m), walked at ``step`` metres per frame, looking around with a mean
    rotation of ``rotation_speed_deg / fps`` degrees per frame."""
    # Path: per axis a sum of sinusoids, bounded by construction (sum of amplitudes ≤ bound).
    def bounded(bound: float, freq: tuple[float, float]):
        f = rng.uniform(*freq, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        a = rng.uniform(0.4, 1.0, 3)
        a *= bound / a.sum()
        return lambda tau: (a[:, None] * np.sin(2 * np.pi * f[:, None] * tau[None, :] + ph[:, None])).sum(0)

    px, pz, py = bounded(region[0], (0.02, 0.07)), bounded(region[1], (0.02, 0.07)), bounded(0.3, (0.03, 0.1))
    need = max(n - 1, 1) * step
    duration = 20.0
    while True:
        tau = np.arange(0.0, duration, 0.02)
        path = np.stack([px(tau), -1.5 + py(tau), pz(tau)], 1)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        if arc[-1] >= need or duration > 1e5:
            break
        duration *= 2
    target = np.arange(n) * step
    centres = np.stack([np.interp(target, arc, path[:, k]) for k in range(3)], 1)
    # Orientation: yaw sweeps around the room, pitch and roll wobble; amplitudes scaled so that
    # the mean rotation per frame matches the request.
    t = np.arange(n) / fps
    yaw0, pitch0 = rng.uniform(0, 2 * np.pi), np.radians(-6.0)
    sy = _smooth_signal(rng, t, (0.03, 0.12), 3)
    sp = _smooth_signal(rng, t, (0.05, 0.2), 3)
    sr = _smooth_signal(rng, t, (0.05, 0.2), 3)

    def rotations(k: float) -> np.ndarray:
        return _rot_y(yaw0 + k * sy) @ _rot_x(pitch0 + 0.35 * k * sp) @ _rot_z(0.15 * k * sr)

    target_rate = np.radians(rotation_speed_deg) / fps
    k = 0.0
    if target_rate > 0 and n > 1:
        k = 1.0
        for _ in range(6):
            rates = _rotation_angles(rotations(k))
            mean = rates.mean()
            if mean <= 0:
                break
            k *= target_rate / mean
    return rotations(k), centres


def _orbit_trajectory(rng: np.random.Generator, region: np.ndarray, n: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    """A camera circling the room: a circle of 60–75 % of the free ``region``'s smaller half-extent
    (a circle turns the camera at a constant rate; an ellipse's ends would turn it fast), walked at
    ``step`` metres per frame, looking outward at the walls and 30° ahead, with a small height,
    pitch and roll wobble that repeats every lap. After one lap it sees its first views again
    from nearly the same places (what loop closure needs)."""
    a = b = float(region.min()) * rng.uniform(0.6, 0.75)
    # Arc length of the ellipse, sampled finely; θ(s) by interpolation.
    theta = np.linspace(0.0, 2 * np.pi, 4097)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(a * np.cos(theta)), np.diff(b * np.sin(theta))))])
    lap = arc[-1]
    s = np.arange(n) * step
    th0 = rng.uniform(0, 2 * np.pi)
    th = th0 + 2 * np.pi * np.floor(s / lap) + np.interp(s % lap, arc, theta)
    centres = np.stack([a * np.cos(th), -1.5 + 0.08 * np.sin(2 * th + 0.4), b * np.sin(th)], 1)
    yaw = np.pi / 2 - th - np.radians(30.0)
    pitch = np.radians(-6.0) + np.radians(3.0) * np.sin(3 * th)
    roll = np.radians(2.0) * np.sin(2 * th + 1.0)
    return _rot_y(yaw) @ _rot_x(pitch) @ _rot_z(roll), centres


def _rotation_angles(rot: np.ndarray) -> np.ndarray:
    """Angles (radians) of the relative rotations between consecutive rotation matrices."""
    rel = np.einsum("nji,njk->nik", rot[:-1], rot[1:])
    c = (np.trace(rel, axis1=1, axis2=2) - 1) / 2
    return np.arccos(np.clip(c, -1.0, 1.0))


# ----------------------------------------------------------------------------------------------
# Photometry
# ----------------------------------------------------------------------------------------------


def vignette_map(width: int, height: int, cx: float, cy: float, strength: float) -> np.ndarray:
    """Radial falloff ``V = 1 − strength · (r / r_corner)²`` about the principal point, where
    ``r_corner`` is the distance to the farthest image corner (so ``V = 1 − strength`` there)."""
    u = np.arange(width) - cx
    v = np.arange(height) - cy
    r2 = u[None, :] ** 2 + v[:, None] ** 2
    corner = max((x * x + y * y) for x in (cx, width - 1 - cx) for y in (cy, height - 1 - cy))
    return (1.0 - strength * r2 / max(corner, 1e-9)).astype(np.float32)


def apply_response(irradiance: np.ndarray, exposure: float, vignette: np.ndarray, gamma: float,
                   noise_sigma: float, rng: np.random.Generator | None, quantize: bool = True) -> np.ndarray:
    """The camera: ``G(exposure · V · B) + noise``, with ``G(x) = 255 · clip(x, 0, 1)^(1/gamma)``,
    then 8-bit quantization (uint8) or float32 in 0..255 when ``quantize`` is false."""
    x = np.clip(irradiance * (vignette * np.float32(exposure)), 0.0, 1.0)
    if gamma != 1.0:
        x = x ** np.float32(1.0 / gamma)
    image = x * np.float32(255.0)
    if noise_sigma > 0 and rng is not None:
        image = image + rng.normal(0.0, noise_sigma, image.shape).astype(np.float32)
    if quantize:
        return np.clip(np.rint(image), 0, 255).astype(np.uint8)
    return np.clip(image, 0.0, 255.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# The sequence
# ----------------------------------------------------------------------------------------------


def _kitti_time(t: float) -> float:
    """``t`` rounded to the 7 significant digits of KITTI's ``times.txt`` (``%e``)."""
    return float("%.6e" % t)


class SyntheticSequence(Dataset):
    """A rendered sequence held in memory: a :class:`~ddso.datasets.base.Dataset` (iteration
    yields :class:`~ddso.datasets.base.Frame` objects) with exact ground truth.

    Attributes: ``camera``, ``timestamps`` (s), ``poses`` (N×4×4 camera-to-world, the first is
    the identity), ``groundtruth`` (the same as a :class:`~ddso.trajectory.Trajectory`),
    ``images`` (N×H×W uint8, or float32 0..255), ``depths`` (N×H×W float32 z-depth in metres,
    ``inf`` for the sky), ``exposures`` (N), ``irradiance`` (N×H×W float32 or ``None``),
    ``vignette`` (H×W), ``gamma``, ``metadata`` (the rendering parameters).
    """

    def __init__(
        self,
        camera: Camera,
        timestamps: np.ndarray,
        poses: np.ndarray,
        images: np.ndarray,
        depths: np.ndarray | None = None,
        exposures: np.ndarray | None = None,
        irradiance: np.ndarray | None = None,
        vignette: np.ndarray | None = None,
        gamma: float = 1.0,
        name: str = "synthetic",
        metadata: dict[str, Any] | None = None,
    ):
        images = np.asarray(images)
        n = len(images)
        if images.ndim != 3 or images.dtype not in (np.uint8, np.float32):
            raise InvalidInput(f"images must be an (N, H, W) uint8 or float32 array, got {images.dtype} {images.shape}")
        h, w = images.shape[1:]
        if (camera.width, camera.height) != (w, h):
            raise InvalidInput(f"camera is {camera.width}×{camera.height} but images are {w}×{h}")
        timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        poses = np.asarray(poses, dtype=np.float64)
        if len(timestamps) != n or poses.shape != (n, 4, 4):
            raise InvalidInput(f"need {n} timestamps and ({n}, 4, 4) poses, got {timestamps.shape} and {poses.shape}")
        if depths is not None:
            depths = np.asarray(depths, dtype=np.float32)
            if depths.shape != images.shape:
                raise InvalidInput(f"depths must have the images' shape {images.shape}, got {depths.shape}")
        if irradiance is not None:
            irradiance = np.asarray(irradiance, dtype=np.float32)
            if irradiance.shape != images.shape:
                raise InvalidInput(f"irradiance must have the images' shape {images.shape}, got {irradiance.shape}")
        self.camera = camera
        self.timestamps = timestamps
        self.poses = poses
        self.images = images
        self.depths = depths
        self.exposures = np.ones(n) if exposures is None else np.asarray(exposures, dtype=np.float64).reshape(n)
        self.irradiance = irradiance
        self.vignette = np.ones((h, w), np.float32) if vignette is None else np.asarray(vignette, dtype=np.float32)
        self.gamma = float(gamma)
        self.name = name
        self.metadata = dict(metadata or {})
        self.groundtruth = Trajectory(timestamps, poses, name=name)

    def _load_image(self, index: int) -> np.ndarray:
        return self.images[index]

    def write_kitti(self, path: str | Path) -> Path:
        """Write the sequence in KITTI odometry layout under ``path`` and return it.

        ``image_0/000000.png`` (8-bit gray), ``calib.txt`` (``P0:``–``P3:``, identical 3×4
        projection matrices, and an identity ``Tr:``), ``times.txt`` (``%e``), ``poses.txt``
        (camera-to-world 3×4 rows, exact ``%.17g``), plus ``depth/000000.npy`` (float32),
        ``exposures.txt``, DSO's photometric calibration ``pcalib.txt`` (inverse response, 256
        values) and ``vignette.png`` (16-bit), and ``synthetic.json`` (rendering parameters).
        """
        from PIL import Image

        root = Path(path)
        (root / "image_0").mkdir(parents=True, exist_ok=True)
        for i, image in enumerate(self.images):
            if image.dtype != np.uint8:
                image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
            Image.fromarray(image).save(root / "image_0" / f"{i:06d}.png")
        if self.depths is not None:
            (root / "depth").mkdir(exist_ok=True)
            for i, depth in enumerate(self.depths):
                np.save(root / "depth" / f"{i:06d}.npy", depth.astype(np.float32))
        cam = self.camera
        p = [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        row = " ".join(repr(float(x)) for x in p)
        tr = " ".join(repr(float(x)) for x in np.eye(4)[:3].ravel())
        (root / "calib.txt").write_text("".join(f"P{k}: {row}\n" for k in range(4)) + f"Tr: {tr}\n")
        lines = []
        for t in self.timestamps:
            text = "%.6e" % t
            lines.append(text if float(text) == t else repr(float(t)))
        (root / "times.txt").write_text("\n".join(lines) + "\n")
        (root / "poses.txt").write_text(
            "".join(" ".join("%.17g" % x for x in pose[:3].ravel()) + "\n" for pose in self.poses))
        (root / "exposures.txt").write_text("".join("%.17g\n" % e for e in self.exposures))
        inverse_response = 255.0 * (np.arange(256) / 255.0) ** self.gamma
        (root / "pcalib.txt").write_text(" ".join("%.9g" % x for x in inverse_response) + "\n")
        vig = np.clip(np.rint(self.vignette / max(float(self.vignette.max()), 1e-9) * 65535), 0, 65535).astype(np.uint16)
        Image.fromarray(vig).save(root / "vignette.png")
        meta = dict(self.metadata, name=self.name, gamma=self.gamma, depth_of_sky="inf")
        (root / "synthetic.json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
        return root

    def write_euroc(self, path: str | Path, body_to_camera: np.ndarray | None = None,
                    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
                    start_ns: int = 1_403_636_579_763_555_584) -> Path:
        """Write the sequence in EuRoC MAV layout under ``path`` (``path/mav0/...``) and return
        ``path``: ``cam0/data.csv`` and ``cam0/data/<ns>.png``, ``cam0/sensor.yaml`` with
        ``T_BS = body_to_camera`` (default: EuRoC's MH_01 cam0 extrinsics) and radial-tangential
        ``distortion`` (k1, k2, p1, p2) applied to the stored images, and
        ``state_groundtruth_estimate0/data.csv`` with the body poses ``T_wb = T_wc · T_BS⁻¹`` at
        the frame times. Timestamps are ``start_ns`` plus the frame times in nanoseconds."""
        from PIL import Image

        from ddso._core import Undistorter

        t_bs = _EUROC_T_BS if body_to_camera is None else np.asarray(body_to_camera, dtype=np.float64)
        cam = self.camera
        root = Path(path)
        data = root / "mav0" / "cam0" / "data"
        data.mkdir(parents=True, exist_ok=True)
        stamps = [start_ns + int(round(t * 1e9)) for t in self.timestamps]
        coords = None
        if any(distortion):
            # Each stored (distorted) pixel shows what the ideal pinhole camera sees along its ray.
            lens = Undistorter(cam, "radtan", [float(d) for d in distortion], output=cam)
            v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
            xd = np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy], axis=1)
            x = lens.undistort(xd)
            coords = np.stack([x[:, 1] * cam.fy + cam.cy, x[:, 0] * cam.fx + cam.cx])
        for stamp, image in zip(stamps, self.images):
            if coords is not None:
                from scipy.ndimage import map_coordinates

                image = map_coordinates(image.astype(np.float32), coords, order=1, mode="nearest").reshape(image.shape)
            if image.dtype != np.uint8:
                image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
            Image.fromarray(image).save(data / f"{stamp}.png")
        (root / "mav0" / "cam0" / "data.csv").write_text(
            "#timestamp [ns],filename\n" + "".join(f"{s},{s}.png\n" for s in stamps))
        matrix = ", ".join(repr(float(x)) for x in t_bs.ravel())
        (root / "mav0" / "cam0" / "sensor.yaml").write_text(
            "# Rendered by ddso.datasets.synthetic in EuRoC's layout.\n"
            "sensor_type: camera\n"
            "T_BS:\n  cols: 4\n  rows: 4\n"
            f"  data: [{matrix}]\n"
            f"rate_hz: {1.0 / float(np.median(np.diff(self.timestamps))) if len(self) > 1 else 20.0:.6g}\n"
            f"resolution: [{cam.width}, {cam.height}]\n"
            "camera_model: pinhole\n"
            f"intrinsics: [{cam.fx!r}, {cam.fy!r}, {cam.cx!r}, {cam.cy!r}]\n"
            "distortion_model: radial-tangential\n"
            f"distortion_coefficients: [{', '.join(repr(float(d)) for d in distortion)}]\n")
        gt = root / "mav0" / "state_groundtruth_estimate0"
        gt.mkdir(parents=True, exist_ok=True)
        lines = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []\n"]
        world_body = self.poses @ np.linalg.inv(t_bs)
        q = quaternion_from_rotation(world_body[:, :3, :3])  # x y z w
        for stamp, pose, qi in zip(stamps, world_body, q):
            values = [*pose[:3, 3], qi[3], qi[0], qi[1], qi[2]]
            lines.append(f"{stamp}," + ",".join("%.17g" % v for v in values) + "\n")
        (gt / "data.csv").write_text("".join(lines))
        return root

    @classmethod
    def read(cls, path: str | Path) -> "SyntheticSequence":
        """Read a folder written by :meth:`write_kitti` (depths, exposures and photometric
        calibration when present)."""
        from PIL import Image

        root = Path(path)
        files = sorted((root / "image_0").glob("*.png"))
        if not files:
            raise DatasetError(f"no images in {root / 'image_0'}")
        try:
            images = np.stack([_read_gray(f) for f in files])
            p0 = None
            for line in (root / "calib.txt").read_text().splitlines():
                if line.startswith("P0:"):
                    p0 = np.array([float(x) for x in line.split()[1:]], dtype=np.float64)
            if p0 is None or len(p0) != 12:
                raise DatasetError(f"{root / 'calib.txt'} has no valid P0 line")
            timestamps = np.loadtxt(root / "times.txt", dtype=np.float64, ndmin=1)
            rows = np.loadtxt(root / "poses.txt", dtype=np.float64, ndmin=2)
        except OSError as e:
            raise DatasetError(f"cannot read synthetic sequence {root}: {e}") from e
        n = len(images)
        if rows.shape != (n, 12) or len(timestamps) != n:
            raise DatasetError(f"{root}: {n} images but poses {rows.shape} and {len(timestamps)} timestamps")
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, :3, :] = rows.reshape(n, 3, 4)
        depths = None
        if (root / "depth").is_dir():
            depth_files = sorted((root / "depth").glob("*.npy"))
            if len(depth_files) == n:
                depths = np.stack([np.load(f) for f in depth_files]).astype(np.float32)
        exposures = np.loadtxt(root / "exposures.txt", ndmin=1) if (root / "exposures.txt").exists() else None
        meta: dict[str, Any] = {}
        if (root / "synthetic.json").exists():
            meta = json.loads((root / "synthetic.json").read_text())
        vignette = None
        if (root / "vignette.png").exists():
            with Image.open(root / "vignette.png") as im:
                vignette = np.asarray(im, dtype=np.float32) / 65535.0
            if vignette.shape != images.shape[1:]:
                vignette = None
        h, w = images.shape[1:]
        camera = Camera(float(p0[0]), float(p0[5]), float(p0[2]), float(p0[6]), w, h)
        return cls(camera, timestamps, poses, images, depths=depths, exposures=exposures, vignette=vignette,
                   gamma=float(meta.get("gamma", 1.0)), name=str(meta.get("name", root.name)), metadata=meta)


#: EuRoC MH_01's cam0 pose in the body (IMU) frame, the default ``T_BS`` of :meth:`SyntheticSequence.write_euroc`.
_EUROC_T_BS = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])


def _read_gray(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("L"))


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


def load_synthetic(path: str | Path) -> SyntheticSequence:
    """Read a sequence written by :meth:`SyntheticSequence.write_kitti`."""
    return SyntheticSequence.read(path)


#: The street's default light: the sun's elevation and azimuth (degrees, see
#: ``render_sequence``), the ambient share, and the shadow map's finest texel (metres).
_DEFAULT_SUN = (52.2, 52.1)
_DEFAULT_AMBIENT = 0.55
_SHADOW_TEXEL = 0.08

_DEFAULTS = {
    # kind: fps, speed (m/s), horizontal field of view (degrees), rotation speed (deg/s)
    "driving": (10.0, 10.0, 81.0, 0.0),
    "room": (30.0, 0.6, 75.0, 30.0),
}


def render_sequence(
    kind: SceneKind = "driving",
    *,
    n_frames: int = 100,
    width: int = 640,
    height: int = 192,
    seed: int = 0,
    fov_deg: float | None = None,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    fps: float | None = None,
    speed: float | None = None,
    rotation_speed: float | None = None,
    winding: bool = False,
    block_loop: bool = False,
    orbit: bool = False,
    turn_angle_deg: float = 60.0,
    ramp_frames: int = 0,
    jitter_deg: float = 0.4,
    sky: bool = True,
    shadows: bool = False,
    sun_elevation_deg: float | None = None,
    sun_azimuth_deg: float | None = None,
    ambient: float | None = None,
    exposure_drift: float = 0.0,
    exposure_jumps: Sequence[tuple[int, float]] = (),
    vignetting: float = 0.2,
    gamma: float = 1.0,
    noise_sigma: float = 1.5,
    quantize: bool = True,
    blur_sigma: float = 0.7,
    motion_blur: float = 0.0,
    motion_blur_samples: int = 8,
    samples: int = 4,
    anisotropy: int = 4,
    keep_irradiance: bool = True,
    progress: bool = False,
) -> SyntheticSequence:
    """Render a synthetic monocular sequence with exact ground truth, in memory.

    Scene and motion:
        kind: ``"driving"`` (a street: road with markings, buildings, parked cars, poles, sky;
            camera 1.5 m above the right lane looking along the road) or ``"room"`` (a
            furnished box room, hand-held camera looking around).
        n_frames, width, height: sequence length and image size.
        seed: everything (scene, path, exposure drift, noise) is a deterministic function of it;
            each uses its own random stream, so e.g. turning noise off leaves the images' content
            unchanged.
        fov_deg: horizontal field of view (default 81° driving, KITTI-like; 75° room), used when
            ``fx`` is not given; ``fy`` defaults to ``fx``; ``cx, cy`` to the image centre
            ``((w − 1)/2, (h − 1)/2)``.
        fps: frame rate (default 10 Hz driving, 30 Hz room); timestamps are ``i / fps``,
            rounded to KITTI's 7 significant digits.
        speed: metres per second along the path (default 10 m/s driving: 1 m per frame;
            0.6 m/s room: 2 cm per frame). Frames are exactly ``speed / fps`` apart along it.
        rotation_speed: room only, mean rotation in degrees per second (default 30: 1° per
            frame at 30 Hz).
        winding: driving only: the road makes a ``turn_angle_deg`` turn (left or right, by seed)
            starting 8–15 m ahead and further random turns every 60–140 m; otherwise it is
            nearly straight.
        block_loop: driving only: the road goes around a city block (four corners of 16 m
            radius, a 315 m lap; ``winding`` is then ignored) and the car comes back to where it
            started after each lap — the street loop of the loop-closure benchmark.
        orbit: room only: the camera circles the room looking outward (ahead by 30°) instead of
            wandering; after one lap (about 2π·1.5 m) it revisits its first views — the loop
            closure benchmark's scene. ``rotation_speed`` is then ignored.
        ramp_frames: driving only: a gentle start — the car starts at a tenth of ``speed`` and
            reaches it after this many frames (0: full speed from the first frame).
        jitter_deg: driving only: RMS of the camera's pitch wobble (roll half, yaw 0.3×).
        sky: driving only: the background is a smooth sky gradient (depth ``inf``).

    Light (driving only; the room keeps its diffuse light):
        shadows: buildings, cars and poles cast shadows from the sun onto each other and onto
            the road (a shadow map, :class:`ShadowMap`); the road is then lit by the sun too.
            With a low ``ambient`` this is hard light: sunlit surfaces several times brighter
            than the shadows, which the first frame's auto-exposure (median at gray ~110) may
            crush or clip.
        sun_elevation_deg, sun_azimuth_deg: where the sun is: elevation above the horizon
            (default 52°) and azimuth from the road's initial heading toward its right (default
            52°). A low sun casts long shadows across the street.
        ambient: the share of the light that reaches shadowed surfaces too (default 0.55:
            soft, overcast-like; 0.1: deep shadows).

    Photometry (see the module docstring):
        exposure_drift: a slow multiplicative exposure change: RMS of the log exposure's
            variation over periods of 8–30 s (0.1: about ±10–15%).
        exposure_jumps: ``(frame, factor)`` pairs: from that frame on the exposure is multiplied
            by ``factor`` (sudden, persistent changes like an auto-exposure step).
        vignetting: relative falloff at the image corners (0: none).
        gamma: response ``G(x) = 255 · x^(1/gamma)`` (1: linear).
        noise_sigma: additive Gaussian noise, gray levels.
        quantize: 8-bit images (uint8); false: float32 images in 0..255 (noise not rounded).
        blur_sigma: the lens' point-spread function, a Gaussian of this σ (pixels) applied to
            the irradiance (0: none). The default makes images about as smooth as a real
            camera's, which bilinear interpolation (direct alignment) relies on; depth maps
            are not blurred.
        motion_blur: the exposure time as a fraction of the frame interval (0: instantaneous,
            1: open all the time). The irradiance is averaged over ``motion_blur_samples``
            renders at poses spread evenly over the exposure, interpolated between the frames'
            poses (linearly in position, along the geodesic in rotation), so fast turns smear
            the image as a hand-held camera's do. Poses, timestamps and depth maps stay those
            of mid-exposure.
        motion_blur_samples: renders averaged per frame when ``motion_blur`` > 0 (at least 2).

    Quality and speed:
        samples: coverage samples per pixel for edge anti-aliasing (1, 4, 8 or 16).
        anisotropy: at most this many texture taps along oblique footprints (1: isotropic).
        keep_irradiance: keep the N×H×W float32 irradiance (before vignetting and response).
        progress: show a progress bar.
    """
    if kind not in _DEFAULTS:
        raise InvalidInput(f"kind must be 'driving' or 'room', got {kind!r}")
    if int(n_frames) != n_frames or n_frames < 1:
        raise InvalidInput(f"n_frames must be a positive integer, got {n_frames!r}")
    if int(width) != width or int(height) != height or width < 8 or height < 8:
        raise InvalidInput(f"image size must be at least 8×8 pixels, got {width}×{height}")
    if samples not in _SAMPLE_PATTERNS:
        raise InvalidInput(f"samples must be one of {sorted(_SAMPLE_PATTERNS)}, got {samples!r}")
    if int(anisotropy) != anisotropy or anisotropy < 1:
        raise InvalidInput(f"anisotropy must be a positive integer, got {anisotropy!r}")
    n_frames, width, height = int(n_frames), int(width), int(height)
    d_fps, d_speed, d_fov, d_rot = _DEFAULTS[kind]
    fps = d_fps if fps is None else float(fps)
    speed = d_speed if speed is None else float(speed)
    rotation_speed = d_rot if rotation_speed is None else float(rotation_speed)
    fov_deg = d_fov if fov_deg is None else float(fov_deg)
    checks = [
        (fps > 0 and math.isfinite(fps), f"fps must be positive, got {fps}"),
        (speed >= 0 and math.isfinite(speed), f"speed must be non-negative, got {speed}"),
        (int(ramp_frames) == ramp_frames and ramp_frames >= 0, f"ramp_frames must be a non-negative integer, got {ramp_frames}"),
        (rotation_speed >= 0 and math.isfinite(rotation_speed), f"rotation_speed must be non-negative, got {rotation_speed}"),
        (1.0 < fov_deg < 170.0, f"fov_deg must be in (1, 170), got {fov_deg}"),
        (0.0 <= vignetting < 1.0, f"vignetting must be in [0, 1), got {vignetting}"),
        (gamma > 0 and math.isfinite(gamma), f"gamma must be positive, got {gamma}"),
        (noise_sigma >= 0 and math.isfinite(noise_sigma), f"noise_sigma must be non-negative, got {noise_sigma}"),
        (exposure_drift >= 0 and math.isfinite(exposure_drift), f"exposure_drift must be non-negative, got {exposure_drift}"),
        (0.0 <= blur_sigma <= 10.0, f"blur_sigma must be in [0, 10], got {blur_sigma}"),
        (0.0 <= motion_blur <= 1.0, f"motion_blur must be in [0, 1], got {motion_blur}"),
        (int(motion_blur_samples) == motion_blur_samples and motion_blur_samples >= 2,
         f"motion_blur_samples must be an integer of at least 2, got {motion_blur_samples}"),
        (0.0 <= abs(turn_angle_deg) <= 120.0, f"turn_angle_deg must be within ±120, got {turn_angle_deg}"),
        (0.0 <= jitter_deg <= 10.0, f"jitter_deg must be in [0, 10], got {jitter_deg}"),
        (not block_loop or kind == "driving", f"block_loop is a driving scene's, not {kind!r}"),
        (not shadows or kind == "driving", f"shadows are a driving scene's, not {kind!r}"),
        (ambient is None or 0.0 < ambient <= 1.0, f"ambient must be in (0, 1], got {ambient}"),
        (sun_elevation_deg is None or 0.0 < sun_elevation_deg <= 90.0, f"sun_elevation_deg must be in (0, 90], got {sun_elevation_deg}"),
        (sun_azimuth_deg is None or math.isfinite(sun_azimuth_deg), f"sun_azimuth_deg must be finite, got {sun_azimuth_deg}"),
        (kind == "driving" or (ambient is None and sun_elevation_deg is None and sun_azimuth_deg is None),
         f"the sun and the ambient light are set for driving scenes, not {kind!r}"),
    ]
    for ok, message in checks:
        if not ok:
            raise InvalidInput(message)
    jumps = []
    for item in exposure_jumps:
        try:
            frame, factor = item
        except (TypeError, ValueError):
            raise InvalidInput(f"exposure_jumps must hold (frame, factor) pairs, got {item!r}") from None
        if int(frame) != frame or not 0 <= frame < n_frames or not (factor > 0 and math.isfinite(factor)):
            raise InvalidInput(f"exposure jump {item!r}: need a frame in [0, {n_frames}) and a positive factor")
        jumps.append((int(frame), float(factor)))

    fx = (width / 2) / math.tan(math.radians(fov_deg) / 2) if fx is None else float(fx)
    fy = fx if fy is None else float(fy)
    cx = (width - 1) / 2 if cx is None else float(cx)
    cy = (height - 1) / 2 if cy is None else float(cy)
    if not (fx > 0 and fy > 0):
        raise InvalidInput(f"focal lengths must be positive, got fx={fx}, fy={fy}")
    camera = Camera(fx, fy, cx, cy, width, height)

    scene_rng = np.random.default_rng([seed, 0])
    path_rng = np.random.default_rng([seed, 1])
    noise_rng = np.random.default_rng([seed, 2])
    exposure_rng = np.random.default_rng([seed, 3])
    step = speed / fps
    if kind == "driving":
        travel = (n_frames - 1) * step
        light = {"ambient": _DEFAULT_AMBIENT if ambient is None else float(ambient)}
        if sun_elevation_deg is not None or sun_azimuth_deg is not None:
            elevation = math.radians(_DEFAULT_SUN[0] if sun_elevation_deg is None else sun_elevation_deg)
            azimuth = math.radians(_DEFAULT_SUN[1] if sun_azimuth_deg is None else sun_azimuth_deg)
            # Toward the sun, in scene axes (y down; the road starts along +z, its right is +x).
            light["light"] = (math.cos(elevation) * math.sin(azimuth), -math.sin(elevation), math.cos(elevation) * math.cos(azimuth))
        if block_loop:
            road = _block_road(scene_rng, travel + 200.0)
            # One lap of buildings, with a gap before the lap's end so none overlaps the first.
            scene = _driving_scene(scene_rng, road, 0.0, road.period - 20.0, sky, **light)
        else:
            road = _make_road(scene_rng, travel + 200.0, winding, turn_angle_deg)
            scene = _driving_scene(scene_rng, road, -40.0, travel + 160.0, sky, **light)
        if shadows:
            scene.cast_shadows(_SHADOW_TEXEL)
        rot_sc, centres = _driving_trajectory(path_rng, road, n_frames, step, fps, jitter_deg, ramp_frames)
    else:
        scene, region = _room_scene(scene_rng)
        if orbit:
            rot_sc, centres = _orbit_trajectory(path_rng, region, n_frames, step)
        else:
            rot_sc, centres = _room_trajectory(path_rng, region, n_frames, step, fps, rotation_speed)

    # World frame = first camera: T_w_ci = T_s_c0⁻¹ · T_s_ci.
    r0, c0 = rot_sc[0], centres[0]
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, :3, :3] = np.einsum("ji,njk->nik", r0, rot_sc)
    poses[:, :3, 3] = (centres - c0) @ r0
    poses[0] = np.eye(4)

    t = np.arange(n_frames) / fps
    timestamps = np.array([_kitti_time(x) for x in t])
    relative = np.exp(exposure_drift * _smooth_signal(exposure_rng, t, (1 / 30, 1 / 8), 3)) if exposure_drift > 0 else np.ones(n_frames)
    for frame, factor in jumps:
        relative[frame:] *= factor
    vignette = vignette_map(width, height, cx, cy, vignetting)

    from scipy.ndimage import gaussian_filter

    renderer = Renderer(scene, fx, fy, cx, cy, width, height, samples=samples, anisotropy=anisotropy)
    images = np.empty((n_frames, height, width), dtype=np.uint8 if quantize else np.float32)
    depths = np.empty((n_frames, height, width), dtype=np.float32)
    irradiance = np.empty((n_frames, height, width), dtype=np.float32) if keep_irradiance else None
    exposures = np.empty(n_frames)
    frames = range(n_frames)
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc=f"rendering {kind}", unit="frame")
    base = 1.0
    for i in frames:
        rot_cs = rot_sc[i].T
        irr, depth = renderer.render(rot_cs, -rot_cs @ centres[i])
        if motion_blur > 0:
            irr = _motion_blurred(renderer, rot_sc, centres, i, motion_blur, int(motion_blur_samples))
        if blur_sigma > 0:
            irr = gaussian_filter(irr, blur_sigma, mode="nearest", truncate=3.0)
        if i == 0:
            # Auto-exposure on the first frame: its median pixel maps to gray level ~110.
            base = (110.0 / 255.0) ** gamma / max(float(np.median(irr * vignette)), 1e-6)
        exposures[i] = base * relative[i]
        images[i] = apply_response(irr, exposures[i], vignette, gamma, noise_sigma, noise_rng, quantize)
        depths[i] = depth
        if irradiance is not None:
            irradiance[i] = irr

    metadata = {
        "kind": kind, "seed": seed, "n_frames": n_frames, "width": width, "height": height,
        "fx": fx, "fy": fy, "cx": cx, "cy": cy, "fps": fps, "speed": speed, "step": step,
        "rotation_speed": rotation_speed, "winding": winding, "block_loop": block_loop, "orbit": orbit, "turn_angle_deg": turn_angle_deg, "ramp_frames": int(ramp_frames),
        "jitter_deg": jitter_deg, "sky": sky, "shadows": shadows, "sun_elevation_deg": sun_elevation_deg,
        "sun_azimuth_deg": sun_azimuth_deg, "ambient": ambient, "exposure_drift": exposure_drift, "exposure_jumps": jumps,
        "vignetting": vignetting, "gamma": gamma, "noise_sigma": noise_sigma, "quantize": quantize, "blur_sigma": blur_sigma,
        "samples": samples, "anisotropy": anisotropy, "motion_blur": motion_blur,
        "motion_blur_samples": int(motion_blur_samples),
    }
    name = f"synthetic-{kind}-{seed}"
    return SyntheticSequence(camera, timestamps, poses, images, depths=depths, exposures=exposures,
                             irradiance=irradiance, vignette=vignette, gamma=gamma, name=name, metadata=metadata)
