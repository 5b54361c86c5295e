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
  ``compress=False``) and ``world/camera/image/points`` the window's active points that project
  into it, coloured by inverse depth (near: warm, far: cool);
- ``world/trajectory``: every frame's latest pose as a line (so keyframe refinements move it) and
  ``world/keyframes`` the keyframe positions;
- ``world/points/active`` the active points, ``world/points/map`` the marginalized map (logged
  every :attr:`RerunView.MAP_KEYFRAMES` keyframes and at the end);
- ``status/rmse``, ``status/active_points``, ``status/keyframes``, ``timing/track_ms`` as scalars,
  and ``status/log`` a text entry whenever the status changes.

Logging runs on a thread of its own, so that tracking waits only for a snapshot of the frame's
data (the image, the active points, the trajectory: well under a millisecond); the queue between
them is bounded (:attr:`RerunView.QUEUE`): when the viewer falls that far behind,
``log`` waits. On long runs the trajectory line is re-logged every k-th frame only
(k = frames / :attr:`RerunView.TRAJECTORY_FRAMES` + 1), which keeps the recording linear in length.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ddso.errors import InvalidInput
from ddso.tracker import MapPoints, Tracker, TrackResult
from ddso.trajectory import Trajectory


def _import_rerun() -> Any:
    try:
        import rerun as rr
    except ImportError as e:
        raise ImportError("the Rerun view needs rerun-sdk, the optional 'viewer' extra: pip install 'ddso[viewer]'") from e
    return rr


def inverse_depth_colors(idepth: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of inverse depths: a red-yellow-cyan-blue ramp from the nearest (the
    98th percentile of inverse depth) to the farthest (the 2nd)."""
    if len(idepth) == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(idepth, [2, 98])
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
        if spawn:
            self.recording.spawn(connect=save is None)
        self._log_static()
        self._queue: queue.Queue = queue.Queue(maxsize=self.QUEUE)
        self._last_status: str | None = None
        self._keyframes = 0  # at the last map logged
        self._last_call: float | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="ddso-rerun-view", daemon=True)
        self._thread.start()
        self.frames_logged = 0

    def _log_static(self) -> None:
        rr, cam = self._rr, self.tracker.camera
        self.recording.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        self.recording.log("world/camera/image", rr.Pinhole(image_from_camera=cam.K, width=cam.width, height=cam.height,
                                                            camera_xyz=rr.ViewCoordinates.RDF), static=True)

    def log(self, result: TrackResult, image: np.ndarray) -> None:
        """Log one tracked frame (its result and the image given to the tracker). What the
        frame shows is read from the tracker here (a fraction of a millisecond); the Rerun
        calls run on the logging thread."""
        if self._error is not None:
            raise RuntimeError(f"the Rerun view failed: {self._error}") from self._error
        now = time.perf_counter()
        elapsed = None if self._last_call is None else now - self._last_call
        self._last_call = now
        active = self.tracker.map_points(include_active=True, include_map=False)
        stride = result.index // self.TRAJECTORY_FRAMES + 1
        trajectory = self.tracker.trajectory() if result.index % stride == 0 else None
        keyframes = self.tracker.stats()["keyframes"]
        cloud = None
        if keyframes >= self._keyframes + self.MAP_KEYFRAMES:
            self._keyframes = keyframes
            cloud = self.tracker.map_points(include_active=False)
        self._queue.put((result, np.array(image, copy=True), elapsed, active, trajectory, keyframes, cloud))

    def close(self) -> None:
        """Log what is queued, the final trajectory and map, and close the recording."""
        self._queue.put(None)
        self._thread.join()
        if self._error is None:
            self._log_trajectory(self.tracker.trajectory())
            self._log_map(self.tracker.map_points(include_active=False))
        self.recording.flush()
        self.recording.disconnect()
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

    def _log_frame(self, result: TrackResult, image: np.ndarray, elapsed: float | None, active: MapPoints,
                   trajectory: Trajectory | None, keyframes: int, cloud: MapPoints | None) -> None:
        rr, rec = self._rr, self.recording
        rec.set_time("frame", sequence=result.index)
        rec.set_time("time", duration=float(result.timestamp))
        img = rr.Image(image if image.dtype == np.uint8 else np.clip(np.rint(image), 0, 255).astype(np.uint8))
        rec.log("world/camera/image", img.compress(jpeg_quality=85) if self.compress else img)
        if result.pose is not None:
            rec.log("world/camera", rr.Transform3D(translation=result.pose[:3, 3], mat3x3=result.pose[:3, :3]))
        else:
            rec.log("world/camera", rr.Clear(recursive=False))  # no pose for this frame (yet)
        colors = inverse_depth_colors(active.idepth)
        rec.log("world/points/active", rr.Points3D(active.position, colors=colors, radii=rr.Radius.ui_points(2.0)))
        uv = np.zeros((0, 2))
        if result.pose is not None and len(active):
            world_to_camera = np.linalg.inv(result.pose)
            p = active.position @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
            cam = self.tracker.camera
            uv = cam.project(p)
            inside = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            uv, colors = uv[inside], colors[inside]
        rec.log("world/camera/image/points", rr.Points2D(uv, colors=colors if len(uv) else None, radii=rr.Radius.ui_points(2.0)))
        if trajectory is not None:
            self._log_trajectory(trajectory)
        if cloud is not None:
            self._log_map(cloud)
        if np.isfinite(result.rmse):
            rec.log("status/rmse", rr.Scalars(result.rmse))
        rec.log("status/active_points", rr.Scalars(float(result.active_points)))
        rec.log("status/keyframes", rr.Scalars(float(keyframes)))
        if elapsed is not None:
            rec.log("timing/track_ms", rr.Scalars(1000.0 * elapsed))
        if result.status != self._last_status:
            level = "WARN" if result.status == "lost" else "INFO"
            rec.log("status/log", rr.TextLog(f"frame {result.index}: {result.status}", level=level))
            self._last_status = result.status
        self.frames_logged += 1

    def _log_trajectory(self, trajectory: Trajectory) -> None:
        rr, rec = self._rr, self.recording
        valid = trajectory.valid
        positions = trajectory.positions[valid]
        rec.log("world/trajectory", rr.LineStrips3D([positions], colors=[[240, 240, 240]]))
        kf = valid & np.asarray(trajectory.is_keyframe, dtype=bool)
        rec.log("world/keyframes", rr.Points3D(trajectory.positions[kf], colors=[[255, 140, 0]], radii=rr.Radius.ui_points(4.0)))

    def _log_map(self, cloud: MapPoints) -> None:
        rr = self._rr
        gray = np.repeat(cloud.intensity[:, None], 3, axis=1)
        self.recording.log("world/points/map", rr.Points3D(cloud.position, colors=gray, radii=rr.Radius.ui_points(1.5)))
