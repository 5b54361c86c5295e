"""The tracker users drive: frames in, poses out.

:class:`Tracker` wraps the Rust odometry (``ddso._core.Odometry``) with what the public API
adds: the pose prior (asked for ``T_{t,t-1}`` on every frame and handed to the core, which
rescales its translation into map units), input validation with clear errors, and results as
numpy arrays and :class:`~ddso.trajectory.Trajectory` objects.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from ddso._core import ROTATION_TOLERANCE, Camera, Odometry, Settings
from ddso.errors import CalibrationError, IntensityWarning, InvalidInput, TrackerStateError
from ddso.export.images import ImageSource
from ddso.io import PointCloud, save_ply
from ddso.trajectory import Trajectory

#: What a pose prior is: ``prior(previous_image, current_image) -> 4x4 T_{t,t-1} or None``.
PriorCallable = Callable[[np.ndarray, np.ndarray], "np.ndarray | None"]

STATUSES = ("initializing", "tracking", "lost", "reinitialized")

#: Where the window work runs: on the caller's thread in order (deterministic), or on a mapping
#: thread of its own while the next frames are tracked (faster on two or more cores).
MAPPING_MODES = ("sequential", "concurrent")


@dataclass(frozen=True)
class TrackResult:
    """The outcome of :meth:`Tracker.track` for one frame.

    ``pose`` is the camera-to-world pose (4×4 float64) at the time the frame was tracked (later
    window refinements show up in :meth:`Tracker.trajectory`), or ``None`` while the tracker
    is initializing or when tracking was lost on this frame.

    ``is_keyframe`` is true when the frame became a keyframe or, with concurrent mapping, was
    handed to the mapping thread as one. The mapper may still decline such a candidate: of
    several queued at once it makes only the newest, and it drops one that the keyframe it has
    just made already covers. :meth:`Tracker.trajectory`'s ``is_keyframe`` says what it became.
    """

    index: int
    timestamp: float
    status: str
    is_keyframe: bool
    pose: np.ndarray | None
    #: Finest-level photometric RMSE of the frame's alignment (NaN when not tracked).
    rmse: float
    #: Which tracking hypothesis won: 0 is the prior when one was used, else DSO's constant
    #: motion; higher indices are DSO's fallbacks.
    hypothesis: int
    active_points: int

    @property
    def tracked(self) -> bool:
        """True when the frame has a pose from the map."""
        return self.status in ("tracking", "reinitialized")


@dataclass(frozen=True)
class MapPoints:
    """The map with each point's provenance (what :meth:`Tracker.map_points` returns).

    ``position`` (N, 3) world coordinates; ``intensity`` (N,) uint8 host intensity;
    ``host_frame`` (N,) the frame index of the keyframe the point was selected in; ``pixel`` (N,
    2) where (pixel centres at integer coordinates); ``idepth`` (N,) its inverse depth in that
    keyframe; ``segment`` (N,); ``observer_frames`` (N, 8) the frame indices of the other
    keyframes in which its photometric residual was an inlier when it left the window (−1
    padded): the point's track.
    """

    position: np.ndarray
    intensity: np.ndarray
    host_frame: np.ndarray
    pixel: np.ndarray
    idepth: np.ndarray
    segment: np.ndarray
    observer_frames: np.ndarray

    def __len__(self) -> int:
        return len(self.position)


def _check_image(image: Any, camera: Camera, index: int) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise InvalidInput(f"frame {index}: image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] in (3, 4):
        raise InvalidInput(
            f"frame {index}: image has shape {image.shape}; ddso tracks grayscale images — convert it "
            "first (e.g. ddso.datasets.images.to_gray)"
        )
    if image.ndim != 2:
        raise InvalidInput(f"frame {index}: image must be 2-D (H, W), got shape {image.shape}")
    if image.size == 0:
        raise InvalidInput(f"frame {index}: image is empty")
    if image.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        raise InvalidInput(
            f"frame {index}: image dtype {image.dtype} is not supported; use uint8, uint16, float32 or "
            "float64 (floats in 0..255 intensity units)"
        )
    h, w = image.shape
    if (w, h) != (camera.width, camera.height):
        raise CalibrationError(
            f"frame {index}: image is {w}x{h} but the camera is calibrated for {camera.width}x{camera.height}; "
            "crop or resize the images, or adjust the camera (Camera.cropped / Camera.resized)"
        )
    if image.dtype.kind == "f" and not np.isfinite(image).all():
        raise InvalidInput(f"frame {index}: image contains NaN or infinity")
    if image.dtype == np.float64 and np.abs(image).max() > np.finfo(np.float32).max:
        raise InvalidInput(f"frame {index}: image values exceed the float32 range (intensities are in 0..255 units)")
    return image


def _rigid_inverse(t: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4×4 transform, ``[Rᵀ, −Rᵀ t]`` (no general matrix inverse)."""
    inv = np.eye(4)
    r_t = t[:3, :3].T
    inv[:3, :3] = r_t
    inv[:3, 3] = -r_t @ t[:3, 3]
    return inv


def _check_prior_output(value: Any, index: int) -> np.ndarray | None:
    if value is None:
        return None
    try:
        t = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInput(f"frame {index}: the pose prior returned {type(value).__name__}, not a 4x4 array") from None
    if t.shape != (4, 4):
        raise InvalidInput(f"frame {index}: the pose prior must return a 4x4 matrix (T_t,t-1) or None, got shape {t.shape}")
    if not np.isfinite(t).all():
        raise InvalidInput(f"frame {index}: the pose prior returned NaN or infinity")
    r = t[:3, :3]
    # The core's tolerance, so that a matrix accepted here is never refused there. Huge finite
    # entries overflow r.T @ r to inf, which correctly fails the check.
    with np.errstate(over="ignore", invalid="ignore"):
        rigid = np.abs(r.T @ r - np.eye(3)).max() <= ROTATION_TOLERANCE and np.linalg.det(r) > 0
    if not rigid or np.abs(t[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InvalidInput(f"frame {index}: the pose prior returned a matrix that is not a rigid transform")
    return t


def _bind_prior(prior: Any, camera: Camera) -> Any:
    """The prior as this tracker uses it. A prior that needs the camera (TrajNet warps frames to
    its canonical camera) offers ``for_camera(camera)``, which returns a prior bound to this
    camera without changing the one given (it may serve other trackers)."""
    if prior is None:
        return None
    if not callable(prior):
        raise InvalidInput(f"prior must be callable (previous, current) -> 4x4 or None, got {type(prior).__name__}")
    own = getattr(prior, "camera", None)
    if isinstance(own, Camera) and own != camera:
        raise CalibrationError(f"the prior is set up for {own!r} but the tracker's camera is {camera!r}")
    for_camera = getattr(prior, "for_camera", None)
    return for_camera(camera) if callable(for_camera) else prior


@dataclass(frozen=True)
class LoopClosure:
    """A loop the tracker closed: keyframe ``query_keyframe`` (made from input frame
    ``query_frame``) revisits the earlier ``candidate_keyframe`` (frame ``candidate_frame``).

    ``inliers``: descriptor matches that agreed on the similarity between the two keyframes;
    ``photometric_ratio``: the intensity residual after carrying the query's points into the
    candidate, over the intensities' spread (small: the images agree); ``scale``: how much larger
    the candidate's map is than the query's (the scale drift the loop undid);
    ``cost_before`` / ``cost_after``: the pose graph's cost before and after the correction;
    ``relative_pose``: the measured 4×4 similarity from the candidate's camera to the query's
    (window units, before the correction)."""

    query_frame: int
    candidate_frame: int
    query_keyframe: int
    candidate_keyframe: int
    inliers: int
    photometric_ratio: float
    scale: float
    cost_before: float
    cost_after: float
    relative_pose: np.ndarray


@dataclass(frozen=True)
class RefinedMap:
    """The result of :meth:`Tracker.refine`: the trajectory, keyframes and point cloud after
    the global photometric bundle adjustment, and how it went.

    ``energies``: per iteration the total energy (photometric and frame priors) before and
    after it; ``initial_energy`` / ``final_energy``: the photometric energy over the same
    residuals at the start and the end (the refinement never raises it: each map segment ends
    in the lowest photometric state it passed through; one that never went below its start is
    left as it was, counted in ``reverted_segments``).
    ``vignetting_at_corner``: without a calibrated vignette, the refinement estimates a radial
    one from the map and divides it out first (with one estimated online, the product of
    both); its attenuation at the farthest image corner (e.g. 0.8), or None when none was
    found; ``vignette`` the same as an image of the
    camera's size (a calibration for a second run: ``Tracker(..., photometric=...)``)."""

    trajectory: Trajectory
    keyframes: Trajectory
    point_cloud: PointCloud
    energies: list[tuple[float, float]]
    initial_energy: float
    final_energy: float
    iterations: int
    keyframe_count: int
    point_count: int
    residuals: int
    rejected_residuals: int
    reverted_segments: int
    seconds: float
    vignetting_at_corner: float | None = None
    vignette: np.ndarray | None = None


#: Below this brightest pixel (in 0..255 units) the first frames are taken as a units mistake.
DIM_FRAME_MAX = 16.0
#: How many first frames are checked for it.
DIM_FRAME_CHECKS = 10


class Tracker:
    """Monocular direct sparse odometry: DSO, optionally seeded by a pose prior (DDSO).

    Args:
        camera: the pinhole camera of the images (after any crop).
        prior: a pose prior (see :mod:`ddso.priors`): any callable
            ``prior(previous_image, current_image)`` returning ``T_{t,t-1}`` as a 4×4 array (it
            maps points from the previous camera's frame into the current one's) or ``None``.
            Its rotation is used as is; its translation is rescaled into map units by a running
            median ratio. ``None`` runs plain DSO.
        settings: a :class:`ddso.Settings` or a dict of setting names to values.
        photometric: a :class:`ddso.photometric.PhotometricCalibration` (inverse response and
            vignette, DSO's ``pcalib.txt`` / ``vignette.png``) to undo on every frame; datasets
            that have one expose it as ``dataset.photometric``.
        intensity_scale: the factor taking pixel values to 0..255 units (default: 1 for uint8
            and floats, 1/257 for uint16).
        mapping: ``"sequential"`` (the default: everything in order on the caller's thread,
            bit-identical between runs) or ``"concurrent"``: window optimization,
            marginalization and candidate tracing run on a mapping thread while the next frames
            are tracked against the latest finished keyframe. No frame is dropped, but while the
            mapper is busy, of several frames that ask to become keyframes only the newest does;
            :meth:`track` may return before a keyframe is optimized (``trajectory()`` reflects it
            once done; :meth:`flush` waits).
        loop_closure: recognize revisited places among the keyframes that left the window and
            correct the trajectory, the keyframes and the point cloud with a Sim(3) pose graph
            (``settings.loop_closure``; off by default). :meth:`loops` lists the loops closed.
            With concurrent mapping, loops are closed on a thread of their own (:meth:`flush`
            waits for it too).
        refinement: keep what :meth:`refine` needs, each keyframe's image at 2 bytes per pixel
            (``settings.keep_keyframe_images``; off by default: 0.9 MB per keyframe at KITTI
            size).

    Example::

        from ddso import Tracker
        from ddso.datasets import KittiOdometry
        from ddso.priors import TrajNetPrior

        seq = KittiOdometry("path/to/sequences/07")
        tracker = Tracker(seq.camera, prior=TrajNetPrior())
        for frame in seq:
            result = tracker.track(frame.image, frame.timestamp)
        tracker.trajectory().save("trajectory.txt", format="kitti")
    """

    def __init__(self, camera: Camera, prior: PriorCallable | None = None, settings: Settings | Mapping[str, Any] | None = None,
                 photometric: Any = None, intensity_scale: float | None = None, mapping: str | None = None,
                 loop_closure: bool | None = None, refinement: bool | None = None) -> None:
        if not isinstance(camera, Camera):
            raise CalibrationError(f"camera must be a ddso.Camera, got {type(camera).__name__}")
        self._prior = _bind_prior(prior, camera)
        if isinstance(settings, Mapping):
            settings = Settings(**dict(settings))
        if mapping is not None:
            if mapping not in MAPPING_MODES:
                raise InvalidInput(f"mapping must be one of {', '.join(MAPPING_MODES)}, got {mapping!r}")
            settings = Settings() if settings is None else settings.copy()
            settings.concurrent_mapping = mapping == "concurrent"
        if loop_closure is not None:
            if not isinstance(loop_closure, bool):
                raise InvalidInput(f"loop_closure must be True or False, got {loop_closure!r}")
            settings = Settings() if settings is None else settings.copy()
            settings.loop_closure = loop_closure
        if refinement is not None:
            if not isinstance(refinement, bool):
                raise InvalidInput(f"refinement must be True or False, got {refinement!r}")
            settings = Settings() if settings is None else settings.copy()
            settings.keep_keyframe_images = refinement
        if intensity_scale is not None:
            try:
                intensity_scale = float(intensity_scale)
            except (TypeError, ValueError):
                raise InvalidInput(f"intensity_scale must be a number, got {intensity_scale!r}") from None
            if not (math.isfinite(intensity_scale) and intensity_scale > 0):
                raise InvalidInput(f"intensity_scale must be positive and finite, got {intensity_scale}")
        self._intensity_scale = intensity_scale
        if photometric is not None:
            self._odometry = Odometry(camera, settings, list(photometric.inverse_response), photometric.vignette)
        else:
            self._odometry = Odometry(camera, settings)
        self._camera = camera
        # One call at a time: results, the previous frame and the core stay in step when several
        # threads use one tracker (a viewer reading trajectory() waits for track()).
        self._lock = threading.RLock()
        self._previous: np.ndarray | None = None
        self._previous_pose: np.ndarray | None = None
        self._results: list[TrackResult] = []
        self._prior_seconds = 0.0
        self._dim_frames_checked = 0

    @property
    def camera(self) -> Camera:
        return self._camera

    @property
    def prior(self) -> PriorCallable | None:
        """The prior as this tracker uses it (bound to its camera; see ``for_camera``)."""
        return self._prior

    @property
    def mapping(self) -> str:
        """``"concurrent"`` when the window work runs on a mapping thread, else ``"sequential"``."""
        return "concurrent" if self.settings.concurrent_mapping else "sequential"

    def flush(self) -> None:
        """Wait until the mapping thread (and the loop-closure thread) have finished every frame
        given so far, so that :meth:`trajectory`, :meth:`point_cloud` and :meth:`loops` include
        their latest work (no effect in sequential mapping). The trajectory is always complete; without a flush the last
        keyframes may still be refined."""
        with self._lock:
            self._odometry.flush()

    @property
    def intensity_scale(self) -> float | None:
        """The factor that takes pixel values to 0..255 units (None: 1 for uint8 and floats,
        1/257 for uint16)."""
        return self._intensity_scale

    @property
    def settings(self) -> Settings:
        """A copy of the settings in use."""
        return self._odometry.settings

    @property
    def frame_count(self) -> int:
        return len(self._results)

    @property
    def initialized_at_frame(self) -> int | None:
        """Index of the first frame whose status became ``"tracking"`` (None if never)."""
        return self.stats()["initialized_at_frame"]

    @property
    def lost_events(self) -> int:
        return self.stats()["lost_events"]

    def stats(self) -> dict[str, Any]:
        """Counters and cumulative seconds per stage (the core's stages, and ``prior``: the time
        spent in the pose prior)."""
        with self._lock:
            s = self._odometry.stats()
            s["seconds"]["prior"] = self._prior_seconds
        return s

    def _intensities(self, image: np.ndarray, index: int) -> np.ndarray:
        """The frame in the 0..255 units the core and the prior take; warns once when the first
        frames look like another unit (floats in 0..1, 10/12-bit data in uint16)."""
        scale = self._intensity_scale
        if scale is None and image.dtype == np.uint16:
            scale = 1.0 / 257.0  # the full 16-bit range
        if scale is not None:
            image = image.astype(np.float32) * np.float32(scale)
        if self._dim_frames_checked < DIM_FRAME_CHECKS:
            self._dim_frames_checked += 1
            brightest = float(image.max())
            if brightest >= DIM_FRAME_MAX:
                self._dim_frames_checked = DIM_FRAME_CHECKS  # the units are right: stop looking
            elif brightest > 0:
                self._dim_frames_checked = DIM_FRAME_CHECKS  # say it once
                warnings.warn(IntensityWarning(
                    f"frame {index}: the brightest pixel is {brightest:.3g} in ddso's 0..255 intensity units: "
                    "the tracker brightens dark frames by at most 8x (setting dark_frame_max_gain) and may "
                    "still see too little texture to initialize. Images in 0..1: pass "
                    "Tracker(..., intensity_scale=255); 10- or 12-bit data in uint16: intensity_scale=255/1023 "
                    "or 255/4095."
                ), stacklevel=3)
        return image

    def track(self, image: np.ndarray, timestamp: float | None = None, exposure: float | None = None) -> TrackResult:
        """Track the next frame.

        Args:
            image: 2-D grayscale image of the camera's size: uint8, float in 0..255, or uint16
                over its full range (other units: ``Tracker(..., intensity_scale=)``).
            timestamp: seconds, strictly increasing (default: the frame index).
            exposure: the exposure time, when known, in any unit (only ratios matter).

        A frame that is refused (a :class:`~ddso.DdsoError`) changes nothing: it is checked
        completely before the prior runs and before the core records it.
        """
        with self._lock:
            index = len(self._results)
            image = _check_image(image, self._camera, index)
            if timestamp is None:
                timestamp = float(index)
            try:
                timestamp = float(timestamp)
            except (TypeError, ValueError):
                raise InvalidInput(f"frame {index}: timestamp must be a number, got {timestamp!r}") from None
            if exposure is not None:
                try:
                    exposure = float(exposure)
                except (TypeError, ValueError):
                    raise InvalidInput(f"frame {index}: exposure must be a number, got {exposure!r}") from None
            # Size, increasing timestamps and exposure, as the core checks them, before any work.
            self._odometry.check_frame(image.shape[1], image.shape[0], timestamp, exposure)
            given = image
            image = self._intensities(image, index)
            prior = None
            if self._prior is not None and self._previous is not None:
                t0 = time.perf_counter()
                value = self._prior(self._previous, image)
                self._prior_seconds += time.perf_counter() - t0
                prior = _check_prior_output(value, index)
            r = self._odometry.track(image, timestamp, exposure, prior)
            pose = r["pose"]
            result = TrackResult(
                index=index,
                timestamp=timestamp,
                status=r["status"],
                is_keyframe=bool(r["is_keyframe"]),
                pose=None if pose is None else np.asarray(pose),
                rmse=float(r["rmse"]),
                hypothesis=int(r["hypothesis"]),
                active_points=int(r["active_points"]),
            )
            self._results.append(result)
            if self._prior is not None:
                observe = getattr(self._prior, "observe", None)
                if callable(observe) and result.pose is not None and self._previous_pose is not None:
                    # The tracked motion T_{t,t-1} = T_{t,w} · T_{t-1,w}^-1 (poses are camera-to-world).
                    observe(_rigid_inverse(result.pose) @ self._previous_pose)
                # Keep a copy of the caller's array for the next prior call: callers may reuse one
                # buffer for every frame (video readers do). A rescaled frame is ours already.
                self._previous = image.copy() if image is given else image
                self._previous_pose = result.pose
            return result

    def reset(self) -> None:
        """Forget everything (map, trajectory, prior state); the next frame starts anew."""
        with self._lock:
            self._odometry.reset()
            self._previous = None
            self._previous_pose = None
            self._results.clear()
            self._prior_seconds = 0.0
            self._dim_frames_checked = 0
            reset = getattr(self._prior, "reset", None)
            if callable(reset):
                reset()

    def trajectory(self) -> Trajectory:
        """Every frame tracked so far with its latest pose estimate (camera-to-world; NaN where
        the frame has none), statuses, keyframe flags and segments (a new segment starts after
        each loss of tracking; segments are not in one scale)."""
        with self._lock:
            t = self._odometry.trajectory()
        return Trajectory(
            t["timestamp"],
            t["pose"],
            frame_indices=t["index"],
            segments=t["segment"],
            status=np.array(t["status"], dtype=object),
            is_keyframe=t["is_keyframe"],
        )

    def keyframes(self) -> Trajectory:
        """The keyframes with their latest poses."""
        with self._lock:
            k = self._odometry.keyframes()
        idx = np.asarray(k["frame_index"], dtype=np.int64)
        return Trajectory(np.asarray(k["timestamp"]), k["pose"], frame_indices=idx, is_keyframe=np.ones(len(idx), dtype=bool))

    def loops(self) -> list[LoopClosure]:
        """The loops closed so far (empty without ``loop_closure``), oldest first."""
        with self._lock:
            events, _ = self._odometry.loops()
        return [LoopClosure(**e) for e in events]

    def refine(self, iterations: int = 20, progress: bool = False) -> RefinedMap:
        """Offline global refinement: a photometric bundle adjustment over every keyframe of the
        run and the points its map kept (the window's residuals and Jacobians; the reduced
        camera system solved with a sparse Cholesky), after the run (it waits for the mapping
        thread). Needs ``Tracker(..., refinement=True)`` from the start. The online estimates
        stay as they are; the refined ones are returned.

        Without a calibrated vignette (``photometric=`` with one), a radial vignetting is first
        estimated from the map in a few short trial refinements and divided out of the
        keyframes' images when it predicts the points' brightness clearly better
        (``settings.refinement_vignetting``; the result's ``vignetting_at_corner``). A vignetting
        estimated online (``settings.online_vignetting``) is where it starts: it is divided out
        of the keyframes from before it was found, and what is left of the lens's is multiplied
        in.

        Args:
            iterations: at most this many Levenberg-Marquardt iterations (fewer when converged).
            progress: show a progress bar with the energy per iteration.
        """
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
            raise InvalidInput(f"iterations must be a positive integer, got {iterations!r}")
        if not self.settings.keep_keyframe_images:
            raise TrackerStateError("refine() needs the keyframes' images: construct the tracker with "
                                    "Tracker(..., refinement=True) (settings.keep_keyframe_images) before the run")
        start = time.perf_counter()
        with self._lock:
            problem = self._odometry.refinement()
            known = self._odometry.keyframes()
        bar = None
        if progress:
            from tqdm import tqdm

            keyframes, points = problem.size
            bar = tqdm(total=iterations, desc=f"refining {keyframes} keyframes, {points} points", unit="it", dynamic_ncols=True)
        energies: list[tuple[float, float]] = []
        try:
            for _ in range(iterations):
                it = problem.step()
                energies.append((float(it["energy_before"]), float(it["energy_after"])))
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"energy {it['energy_after']:.6g}", refresh=False)
                if it["done"]:
                    break
        finally:
            if bar is not None:
                bar.close()
        summary = problem.finish()
        t = problem.trajectory()
        trajectory = Trajectory(
            t["timestamp"], t["pose"], frame_indices=t["index"], segments=t["segment"],
            status=np.array(t["status"], dtype=object), is_keyframe=t["is_keyframe"],
        )
        k = problem.keyframes()
        frame_of = dict(zip(known["id"].tolist(), known["frame_index"].tolist()))
        kf_frames = np.array([frame_of[i] for i in k["id"].tolist()], dtype=np.int64)
        stamps = np.asarray(t["timestamp"])[kf_frames] if len(kf_frames) else np.zeros(0)
        keyframes_t = Trajectory(stamps, k["pose"], frame_indices=kf_frames, is_keyframe=np.ones(len(kf_frames), dtype=bool))
        pts, inten = problem.point_cloud()
        cloud = PointCloud(points=np.asarray(pts), intensities=np.clip(np.rint(inten), 0, 255).astype(np.uint8))
        return RefinedMap(
            trajectory=trajectory,
            keyframes=keyframes_t,
            point_cloud=cloud,
            energies=energies,
            initial_energy=float(summary["initial_photometric_energy"]),
            final_energy=float(summary["final_photometric_energy"]),
            iterations=int(summary["iterations"]),
            keyframe_count=int(summary["keyframes"]),
            point_count=int(summary["points"]),
            residuals=int(summary["residuals"]),
            rejected_residuals=int(summary["rejected_residuals"]),
            reverted_segments=int(summary["reverted_segments"]),
            seconds=time.perf_counter() - start,
            vignetting_at_corner=None if summary["vignetting_at_corner"] is None else float(summary["vignetting_at_corner"]),
            vignette=problem.vignette(),
        )

    def point_cloud(self, include_active: bool = True) -> PointCloud:
        """The map: points marginalized from the window (and, with ``include_active``, the
        window's active points) in world coordinates, with their image intensities."""
        with self._lock:
            pts, inten = self._odometry.point_cloud(include_active)
        return PointCloud(points=np.asarray(pts), intensities=np.clip(np.rint(inten), 0, 255).astype(np.uint8))

    def save_point_cloud(self, path: str, include_active: bool = True) -> None:
        """Write :meth:`point_cloud` as a binary PLY file."""
        cloud = self.point_cloud(include_active)
        save_ply(path, cloud.points, intensities=cloud.intensities)

    def map_points(self, include_active: bool = True, include_map: bool = True, wait: bool = True) -> MapPoints | None:
        """The points of :meth:`point_cloud` with their host keyframe, host pixel, inverse depth
        and observing keyframes (by frame index), each placed by its host's latest pose. Points
        of abandoned initializations are left out. ``include_map=False``: only the window's
        active points (those the tracker aligns the next frames with). ``wait=False`` (for
        viewers): ``None`` instead of waiting while the mapping thread is busy."""
        with self._lock:
            m = self._odometry.map_points(include_active, include_map, wait)
            if m is None:
                return None
            k = self._odometry.keyframes()
        hosts, observers = np.asarray(m["keyframe"]), np.asarray(m["observers"])
        size = int(max(hosts.max(initial=-1), observers.max(initial=-1), np.max(k["id"], initial=-1))) + 1
        frame_of = np.full(size, -1, dtype=np.int64)  # keyframe id -> frame index, -1: none
        frame_of[np.asarray(k["id"], dtype=np.int64)] = k["frame_index"]
        host_frame = frame_of[hosts]
        keep = host_frame >= 0
        observers = observers[keep]
        return MapPoints(
            position=m["position"][keep],
            intensity=np.clip(np.rint(m["intensity"][keep]), 0, 255).astype(np.uint8),
            host_frame=host_frame[keep],
            pixel=m["pixel"][keep],
            idepth=m["idepth"][keep],
            segment=m["segment"][keep],
            observer_frames=np.where(observers >= 0, frame_of[np.maximum(observers, 0)], -1),
        )

    def save_colmap(self, directory: str | Path, images: ImageSource | None = None, include_active: bool = True) -> Path:
        """Write the keyframes and the map as a COLMAP text model under ``directory``
        (:func:`ddso.export.write_colmap`); ``images`` (the dataset, a list or mapping of the
        frames by index, or a callable) adds the keyframe images as ``images/<frame>.png``."""
        from ddso.export import write_colmap

        return write_colmap(directory, self._camera, self.keyframes(), self.map_points(include_active), images)  # type: ignore[arg-type]

    def save_nerfstudio(self, directory: str | Path, images: ImageSource | None = None, include_active: bool = True) -> Path:
        """Write nerfstudio's ``transforms.json`` (keyframes), ``sparse_pc.ply`` (the map) and,
        with ``images``, the keyframe images under ``directory`` (:func:`ddso.export.write_nerfstudio`)."""
        from ddso.export import write_nerfstudio

        return write_nerfstudio(directory, self._camera, self.keyframes(), self.map_points(include_active), images)  # type: ignore[arg-type]

    def results(self) -> list[TrackResult]:
        """The :class:`TrackResult` of every frame so far."""
        with self._lock:
            return list(self._results)
