"""Watch a run in Rerun (the optional ``viewer`` extra: ``pip install 'ddso[viewer]'``).

:class:`RerunView` logs what the tracker does, frame by frame, to a Rerun viewer it spawns or to
a recording file (``.rrd``, for headless machines; open it later with ``rerun FILE``)::

    view = RerunView(tracker, save="run.rrd")
    for frame in sequence:
        result = tracker.track(frame.image, frame.timestamp)
        view.log(result, frame.image)
    view.close()

Entities, on the ``frame`` timeline (and ``time``, the frame's timestamp):

- ``world/camera``: the camera's pose (cleared on frames without one; a frustum, from the static ``Pinhole`` of
  ``world/camera/image``), ``world/camera/image`` the frame (JPEG-compressed unless
  ``compress=False``; at half size when wider than :attr:`RerunView.MAX_IMAGE_WIDTH`) and ``world/camera/image/points`` the window's active points that project
  into it, coloured by inverse depth (near: warm, far: cool);
- ``world/trajectory``: every frame's latest pose as a line (so keyframe refinements move it) and
  ``world/keyframes`` the keyframe positions (re-logged with each new keyframe);
- ``world/points/active`` the active points (logged when the window changes, i.e. with each new
  keyframe), ``world/points/map`` the marginalized map (every :attr:`RerunView.MAP_KEYFRAMES`
  keyframes and at the end);
- ``status/rmse``, ``status/points_and_keyframes`` (active points, keyframes), ``timing/track_ms``
  as scalars, and ``status/log`` a text entry whenever the status changes.

Logging runs on a thread of its own, so that tracking waits only for a snapshot of the frame's
data (the image, the trajectory; the mapper's points only when the mapping thread is idle); the
queue between them is bounded (:attr:`RerunView.QUEUE`): when the viewer falls that far behind,
``log`` waits. What watching may cost is bounded too: after the first :attr:`RerunView.BUDGET_FRAMES`
frames, once the logging thread has used more than :attr:`RerunView.BUDGET` of the run's wall
time, frames are logged light (camera pose, scalars)
until it is back within budget, so at high frame rates the image, the trajectory line and the map
come at a lower rate (:attr:`RerunView.frames_in_full` counts the full ones). On long runs the
trajectory line is re-logged every k-th frame only (k = frames / :attr:`RerunView.TRAJECTORY_FRAMES`
+ 1), which keeps the recording linear in length.
"""

from __future__ import annotations

import io
import os
import queue
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ddso.datasets.images import block_mean
from ddso.errors import InvalidInput
from ddso.tracker import MapPoints, Tracker, TrackResult
from ddso.trajectory import Trajectory


def _import_rerun() -> Any:
    try:
        import rerun as rr
    except ImportError as e:
        raise ImportError("the Rerun view needs rerun-sdk, the optional 'viewer' extra: pip install 'ddso[viewer]'") from e
    return rr


#: Packed 0xRRGGBBAA colours (rerun takes them as they are, without converting per call).
_TRAJECTORY_COLOR = np.array([0xF0F0F0FF], dtype=np.uint32)
_KEYFRAME_COLOR = np.array([0xFF8C00FF], dtype=np.uint32)


def _packed(colors: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 RGB as packed opaque 0xRRGGBBAA (what rerun stores, so it converts nothing)."""
    c = colors.astype(np.uint32)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | np.uint32(0xFF)


def inverse_depth_colors(idepth: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of inverse depths: a red-yellow-cyan-blue ramp from the nearest (the
    98th percentile of inverse depth) to the farthest (the 2nd)."""
    if len(idepth) == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.quantile(idepth, [0.02, 0.98])
    t = np.clip((idepth - lo) / max(hi - lo, 1e-12), 0.0, 1.0)  # 1 = near
    stops = np.array([[40, 60, 230], [0, 200, 230], [250, 230, 40], [230, 40, 30]], dtype=np.float64)
    x = t * (len(stops) - 1)
    i = np.minimum(x.astype(int), len(stops) - 2)
    f = (x - i)[:, None]
    return np.rint(stops[i] * (1 - f) + stops[i + 1] * f).astype(np.uint8)


class RerunView:
    """Log a :class:`~ddso.Tracker`'s frames, poses and map to Rerun.

    Args:
        tracker: the tracker whose trajectory and map are logged.
        spawn: start a Rerun viewer and stream to it.
        save: write the recording to this ``.rrd`` file instead (or as well).
        name: the recording's application id.
        compress: JPEG-compress the logged images (about 10× smaller recordings).
    """

    #: Frames waiting to be logged before :meth:`log` waits for the logging thread.
    QUEUE = 32
    #: Up to this many frames the trajectory is re-logged on every frame.
    TRAJECTORY_FRAMES = 500
    #: The marginalized map is re-logged every this many new keyframes (and at the end).
    MAP_KEYFRAMES = 10
    #: JPEG quality of the logged images.
    JPEG_QUALITY = 85
    #: Share of the run's wall time the logging thread may spend (CPU) before frames are logged
    #: without image, image points and trajectory: a running tracker competes with it for the
    #: cores (and the interpreter), so this bounds what watching costs …
    BUDGET = 0.04
    #: … after the first frames, which are always logged in full (a short run is recorded whole).
    BUDGET_FRAMES = 150
    #: Wider images are logged at half size (2×2 block means): a quarter of the encoding work.
    MAX_IMAGE_WIDTH = 800

    def __init__(self, tracker: Tracker, *, spawn: bool = False, save: str | Path | None = None,
                 name: str = "ddso", compress: bool = True) -> None:
        if not isinstance(tracker, Tracker):
            raise InvalidInput(f"RerunView needs a ddso.Tracker, got {type(tracker).__name__}")
        if not spawn and save is None:
            raise InvalidInput("RerunView needs spawn=True or save=FILE")
        rr = _import_rerun()
        self._rr = rr
        self.tracker = tracker
        self.compress = bool(compress)
        self.recording = rr.RecordingStream(name)
        if save is not None:
            Path(save).parent.mkdir(parents=True, exist_ok=True)
            self.recording.save(str(save))
        if spawn and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # The viewer would start, fail to open a window and leave the stream unconnected.
            if save is None:
                raise InvalidInput("the Rerun viewer needs a display (DISPLAY or WAYLAND_DISPLAY is not set): "
                                   "record with save=FILE (ddso run --save-rrd FILE) and open it elsewhere")
            warnings.warn("no display for the Rerun viewer: recording to the file only", RuntimeWarning, stacklevel=2)
            spawn = False
        if spawn:
            self.recording.spawn(connect=save is None)
        self._halve = tracker.camera.width > self.MAX_IMAGE_WIDTH
        #: The camera of the logged images (the tracker's, or its half-size level).
        self._view_camera = tracker.camera.at_level(1) if self._halve else tracker.camera
        self._log_static()
        self._queue: queue.Queue = queue.Queue(maxsize=self.QUEUE)
        self._last_status: str | None = None
        self._keyframes_seen = 0  # frames that became (or were queued as) keyframes
        self._map_keyframes = 0  # at the last map logged
        self._active_keyframes = -1  # at the last active points read
        self._busy = 0.0  # CPU seconds of the logging thread
        self._queued = 0
        self._started = time.perf_counter()
        self._active: tuple[np.ndarray, np.ndarray] = (np.zeros((0, 3)), np.zeros(0, np.uint32))
        self._radius = rr.Radius.ui_points(2.0)
        self._last_call: float | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="ddso-rerun-view", daemon=True)
        self._thread.start()
        #: Frames logged, and of those the ones with image, image points and trajectory.
        self.frames_logged = 0
        self.frames_in_full = 0

    def _log_static(self) -> None:
        rr = self._rr
        cam = self._view_camera
        self.recording.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        self.recording.log("world/camera/image", rr.Pinhole(image_from_camera=cam.K, width=cam.width, height=cam.height,
                                                            camera_xyz=rr.ViewCoordinates.RDF), static=True)

    def log(self, result: TrackResult, image: np.ndarray) -> None:
        """Log one tracked frame (its result and the image given to the tracker). What the
        frame shows is read from the tracker here, never waiting for the mapping thread; the
        Rerun calls run on the logging thread."""
        if self._error is not None:
            raise RuntimeError(f"the Rerun view failed: {self._error}") from self._error
        now = time.perf_counter()
        elapsed = None if self._last_call is None else now - self._last_call
        self._last_call = now
        self._keyframes_seen += int(result.is_keyframe)
        active = None
        if self._keyframes_seen != self._active_keyframes:
            # The active points move only when the window is optimized, i.e. with a new keyframe;
            # while the mapping thread works on it, ask again on the next frame.
            active = self.tracker.map_points(include_active=True, include_map=False, wait=False)
            if active is not None:
                self._active_keyframes = self._keyframes_seen
        full = self._within_budget()
        stride = result.index // self.TRAJECTORY_FRAMES + 1
        trajectory = self.tracker.trajectory() if full and result.index % stride == 0 else None
        cloud = None
        if full and self._keyframes_seen >= self._map_keyframes + self.MAP_KEYFRAMES:
            cloud = self.tracker.map_points(include_active=False, wait=False)
            if cloud is not None:
                self._map_keyframes = self._keyframes_seen
        frame = np.array(image, copy=True) if full else None
        self._queue.put((result, frame, elapsed, active, trajectory, self._keyframes_seen, cloud))

    def _within_budget(self) -> bool:
        """Whether this frame is logged in full: among the first :attr:`BUDGET_FRAMES`, or the
        logging thread's CPU time is within :attr:`BUDGET` of the run's wall time."""
        self._queued += 1
        return self._queued <= self.BUDGET_FRAMES or self._busy <= self.BUDGET * (time.perf_counter() - self._started)

    def close(self) -> None:
        """Log what is queued, the final trajectory and map, and close the recording. A viewer
        that cannot be reached (``spawn=True`` on a machine without a display) is reported with
        a warning, not an error: watching must not cost the run its results."""
        self._queue.put(None)
        self._thread.join()
        try:
            if self._error is None:
                self._log_trajectory(self.tracker.trajectory(), keyframes=True)
                self._log_map(self.tracker.map_points(include_active=False))  # type: ignore[arg-type]
            self.recording.flush()
            self.recording.disconnect()
        except Exception as e:  # noqa: BLE001 - rerun raises RuntimeError for unreachable viewers
            warnings.warn(f"the Rerun view could not deliver the recording: {e}", RuntimeWarning, stacklevel=2)
        if self._error is not None:
            raise RuntimeError(f"the Rerun view failed: {self._error}") from self._error

    def __enter__(self) -> "RerunView":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # The logging thread ---------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is not None:
                continue  # drain, the error is raised on the caller's side
            try:
                self._log_frame(*item)
            except BaseException as e:  # noqa: BLE001 - reported by log()/close()
                self._error = e

    def _image(self, image: np.ndarray) -> Any:
        rr = self._rr
        if self._halve:
            if image.dtype == np.uint8:
                # 2×2 means rounded in integers (no float round trip for the common case).
                a = image[: image.shape[0] // 2 * 2, : image.shape[1] // 2 * 2]
                total = a[0::2, 0::2].astype(np.uint16) + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]
                image = ((total + 2) >> 2).astype(np.uint8)
            else:
                image = block_mean(image, 2, 2)
        gray = image if image.dtype == np.uint8 else np.clip(np.rint(image), 0, 255).astype(np.uint8)
        if not self.compress:
            return rr.Image(gray)
        # Encoded by PIL straight from the array (rerun's Image.compress converts twice).
        from PIL import Image

        buffer = io.BytesIO()
        Image.fromarray(gray).save(buffer, format="JPEG", quality=self.JPEG_QUALITY)
        return rr.EncodedImage(contents=buffer.getvalue(), media_type="image/jpeg")

    def _log_frame(self, result: TrackResult, image: np.ndarray | None, elapsed: float | None, active: MapPoints | None,
                   trajectory: Trajectory | None, keyframes: int, cloud: MapPoints | None) -> None:
        cpu = time.thread_time()
        try:
            self._log_frame_data(result, image, elapsed, active, trajectory, keyframes, cloud)
        finally:
            self._busy += time.thread_time() - cpu

    def _log_frame_data(self, result: TrackResult, image: np.ndarray | None, elapsed: float | None, active: MapPoints | None,
                        trajectory: Trajectory | None, keyframes: int, cloud: MapPoints | None) -> None:
        rr, rec = self._rr, self.recording
        rec.set_time("frame", sequence=result.index)
        rec.set_time("time", duration=float(result.timestamp))
        if result.pose is not None:
            rec.log("world/camera", rr.Transform3D(translation=result.pose[:3, 3], mat3x3=result.pose[:3, :3]))
        else:
            rec.log("world/camera", rr.Clear(recursive=False))  # no pose for this frame (yet)
        if active is not None:
            self._active = (active.position, _packed(inverse_depth_colors(active.idepth)))
            rec.log("world/points/active", rr.Points3D(self._active[0], colors=self._active[1], radii=self._radius))
        if image is not None:
            self._log_image(result, image)
        if trajectory is not None:
            self._log_trajectory(trajectory, keyframes=active is not None)
        if cloud is not None:
            self._log_map(cloud)
        if np.isfinite(result.rmse):
            rec.log("status/rmse", rr.Scalars(result.rmse))
        rec.log("status/points_and_keyframes", rr.Scalars([float(result.active_points), float(keyframes)]))
        if elapsed is not None:
            rec.log("timing/track_ms", rr.Scalars(1000.0 * elapsed))
        if result.status != self._last_status:
            level = "WARN" if result.status == "lost" else "INFO"
            rec.log("status/log", rr.TextLog(f"frame {result.index}: {result.status}", level=level))
            self._last_status = result.status
        self.frames_logged += 1
        self.frames_in_full += int(image is not None)

    def _log_image(self, result: TrackResult, image: np.ndarray) -> None:
        """The frame, with the active points that project into it."""
        rr, rec = self._rr, self.recording
        rec.log("world/camera/image", self._image(image))
        position, colors = self._active
        uv = np.zeros((0, 2))
        if result.pose is not None and len(position):
            world_to_camera = np.linalg.inv(result.pose)
            p = position @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
            cam = self._view_camera
            uv = cam.project(p)
            inside = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            uv, colors = uv[inside], colors[inside]
        rec.log("world/camera/image/points", rr.Points2D(uv, colors=colors if len(uv) else None, radii=self._radius))

    def _log_trajectory(self, trajectory: Trajectory, keyframes: bool) -> None:
        """The trajectory line, and with ``keyframes`` the keyframe markers (they move only when
        the window is optimized, i.e. with a new keyframe)."""
        rr, rec = self._rr, self.recording
        valid = trajectory.valid
        rec.log("world/trajectory", rr.LineStrips3D([trajectory.positions[valid]], colors=_TRAJECTORY_COLOR))
        if keyframes:
            kf = valid & np.asarray(trajectory.is_keyframe, dtype=bool)
            rec.log("world/keyframes", rr.Points3D(trajectory.positions[kf], colors=_KEYFRAME_COLOR, radii=rr.Radius.ui_points(4.0)))

    def _log_map(self, cloud: MapPoints) -> None:
        rr = self._rr
        gray = np.repeat(cloud.intensity[:, None], 3, axis=1)
        self.recording.log("world/points/map", rr.Points3D(cloud.position, colors=gray, radii=rr.Radius.ui_points(1.5)))


# Reading a recording back ---------------------------------------------------------------------


def _last_rows(path: str | Path, entities: dict[str, str]) -> dict[str, Any]:
    """The value of ``entities[entity]`` (a component column) at the latest ``frame`` of each
    entity of the recording at ``path`` (Arrow → Python lists)."""
    _import_rerun()
    from rerun.chunk import RrdReader

    best: dict[str, tuple[int, Any]] = {}
    for chunk in RrdReader(path).stream():
        column = entities.get(chunk.entity_path)
        if column is None:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if column not in names:
            continue
        frames = batch.column("frame").to_pylist() if "frame" in names else [-1] * batch.num_rows
        values = batch.column(column)
        for row, frame in enumerate(frames):
            frame = -1 if frame is None else frame
            if values[row].is_valid and (chunk.entity_path not in best or frame >= best[chunk.entity_path][0]):
                best[chunk.entity_path] = (frame, values[row])
    return {entity: value.as_py() for entity, (_, value) in best.items()}


def _unpack_colors(packed: list[int] | None, n: int) -> np.ndarray | None:
    if not packed:
        return None
    c = np.asarray(packed, dtype=np.uint32)
    rgba = np.stack([(c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255, c & 255], axis=1) / 255.0
    return np.broadcast_to(rgba, (n, 4)) if len(rgba) == 1 else rgba


def snapshot(recording: str | Path, path: str | Path, title: str | None = None) -> Path:
    """Render the last frame of a recording written by :class:`RerunView` as a PNG: the image
    with the active points coloured by inverse depth, and a top view (x–z) of the map, the
    trajectory and the keyframes. What the Rerun viewer shows, for places without one (a
    README, a report)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    rows = _last_rows(recording, {
        "/world/camera/image": "EncodedImage:blob",
        "/world/camera/image/points": "Points2D:positions",
        "/world/trajectory": "LineStrips3D:strips",
        "/world/keyframes": "Points3D:positions",
        "/world/points/map": "Points3D:positions",
    })
    colors = _last_rows(recording, {"/world/camera/image/points": "Points2D:colors", "/world/points/map": "Points3D:colors"})
    if "/world/camera/image" not in rows:
        raise InvalidInput(f"{recording} holds no image: not a recording of ddso.viz.RerunView?")
    image = np.asarray(Image.open(io.BytesIO(bytes(rows["/world/camera/image"][0]))).convert("L"))
    h, w = image.shape
    fig = plt.figure(figsize=(12, 4.8))
    ax_img = fig.add_axes((0.02, 0.1, 0.56, 0.8))
    ax_img.imshow(image, cmap="gray", vmin=0, vmax=255)
    uv = np.asarray(rows.get("/world/camera/image/points") or np.zeros((0, 2)), dtype=np.float64).reshape(-1, 2)
    ax_img.scatter(uv[:, 0], uv[:, 1], s=3, c=_unpack_colors(colors.get("/world/camera/image/points"), len(uv)), linewidths=0)
    ax_img.set_xlim(-0.5, w - 0.5)
    ax_img.set_ylim(h - 0.5, -0.5)
    ax_img.set_axis_off()
    ax_img.set_title(f"frame with {len(uv)} active points (colour: inverse depth)", fontsize=10)
    ax_map = fig.add_axes((0.64, 0.1, 0.34, 0.8))
    cloud = np.asarray(rows.get("/world/points/map") or np.zeros((0, 3)), dtype=np.float64).reshape(-1, 3)
    if len(cloud):
        pick = np.random.default_rng(0).permutation(len(cloud))[:30000]
        ax_map.scatter(cloud[pick, 0], cloud[pick, 2], s=0.3, c="0.55", linewidths=0)
    strips = rows.get("/world/trajectory") or []
    for strip in strips:
        xyz = np.asarray(strip, dtype=np.float64).reshape(-1, 3)
        ax_map.plot(xyz[:, 0], xyz[:, 2], color="tab:blue", lw=1.5, label="trajectory")
    kf = np.asarray(rows.get("/world/keyframes") or np.zeros((0, 3)), dtype=np.float64).reshape(-1, 3)
    ax_map.scatter(kf[:, 0], kf[:, 2], s=10, color="tab:orange", zorder=3, label="keyframes")
    if strips:
        # Frame the trajectory with a margin; far map points would otherwise shrink it to a dot.
        xyz = np.concatenate([np.asarray(s, dtype=np.float64).reshape(-1, 3) for s in strips])
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
        span = max(hi[0] - lo[0], hi[2] - lo[2], 1e-6)
        cx, cz = (lo[0] + hi[0]) / 2, (lo[2] + hi[2]) / 2
        ax_map.set_xlim(cx - 0.75 * span, cx + 0.75 * span)
        ax_map.set_ylim(cz - 0.75 * span, cz + 0.75 * span)
    ax_map.set_aspect("equal", adjustable="box")
    ax_map.set_xlabel("x")
    ax_map.set_ylabel("z")
    ax_map.legend(loc="upper left", fontsize=8)
    ax_map.set_title(f"map ({len(cloud)} points), top view", fontsize=10)
    if title:
        fig.suptitle(title, fontsize=11)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
