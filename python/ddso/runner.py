"""Running the tracker over a whole sequence and writing its outputs.

This is what ``ddso run`` does, as a library function: :func:`run_sequence` tracks every frame
of a dataset (with a progress bar), writes the trajectory *as it goes* (flushed after every
frame, so that a killed run keeps what it tracked), and at the end writes the final files
atomically:

========================  ========================================================================
``trajectory.txt``        camera-to-world poses, TUM format by default (one row per frame with a
                          pose); with ``format="kitti"`` one row per input frame, NaN rows for
                          frames without a pose
``keyframes.txt``         the keyframes' poses (TUM format)
``points.ply``            the point cloud (binary PLY, with intensities)
``run.json``              frames, ``initialized_at_frame``, ``lost_events``, keyframes, the prior,
                          frames per second and milliseconds per stage
``metrics.json``          when ground truth is known: t_err, r_err, APE/RPE, ICD
``trajectory.png``        top view of the estimate (Sim(3)-aligned to the ground truth if known)
``log.txt``               one line per frame: index, timestamp, status, keyframe flag, RMSE
========================  ========================================================================

With ``refine=True`` also ``trajectory_refined.txt``, ``keyframes_refined.txt`` and
``points_refined.ply`` after the offline global refinement (:meth:`ddso.Tracker.refine`);
``run.json`` → ``refinement`` has its energy per iteration and ``metrics.json`` → ``refined`` its
errors; for frames without a calibrated vignette, ``vignette_estimated.png`` is the one the
refinement estimated (pass it back with ``vignette=`` / ``ddso run --vignette`` to track under it).

and on request a COLMAP model (``colmap=DIR``) and nerfstudio's ``transforms.json``
(``nerfstudio=DIR``) with the keyframe images. Ctrl-C ends the run after the frame in progress
(a second Ctrl-C interrupts at once): everything above is still written, and ``run.json`` says
``"interrupted": true``. A live source (:class:`~ddso.datasets.live.LiveCamera`) is tracked
until it ends or is interrupted, and ``run.json`` counts the frames it skipped.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from ddso.datasets.base import Dataset
from ddso.errors import CalibrationError, InvalidInput
from ddso.io import atomic_write, quaternion_from_rotation, save_ply, save_trajectory
from ddso.photometric import PhotometricCalibration, read_vignette, save_vignette
from ddso.tracker import Tracker, TrackResult
from ddso.trajectory import Trajectory

PRIOR_NAMES = ("trajnet", "constant-motion", "none")


def make_prior(name: str, camera: Any, model: str | os.PathLike | None = None) -> Any:
    """The pose prior called ``name``: ``"trajnet"`` (the bundled TrajNet, or ``model``),
    ``"constant-motion"`` (DSO's motion model as an explicit prior) or ``"none"``."""
    if name == "none":
        return None
    from ddso import priors

    if name == "constant-motion":
        return priors.ConstantMotion()
    if name == "trajnet":
        return priors.TrajNetPrior(model_path=model, camera=camera)
    raise InvalidInput(f"unknown prior {name!r}; choose one of {', '.join(PRIOR_NAMES)}")


class _LiveTrajectory:
    """The trajectory written while tracking: a TUM line per tracked frame, flushed each time."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "w", encoding="utf-8")
        self._f.write("# ddso live trajectory (replaced by the refined one when the run finishes)\n")
        self._f.flush()

    def add(self, result: TrackResult) -> None:
        if result.pose is None:
            return
        t = result.pose[:3, 3]
        q = quaternion_from_rotation(result.pose[:3, :3])
        self._f.write(" ".join(repr(float(v)) for v in (result.timestamp, *t, *q)) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


@dataclass
class RunSummary:
    """What :func:`run_sequence` returns: the tracker (for further queries), the final
    trajectory, and the contents of ``run.json`` / ``metrics.json``."""

    tracker: Tracker
    trajectory: Trajectory
    run: dict[str, Any]
    metrics: dict[str, Any] | None


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    with atomic_write(path, "w") as f:
        f.write(json.dumps(_finite(dict(data)), indent=2, default=_json_default, allow_nan=False) + "\n")


def run_sequence(
    dataset: Dataset,
    out: str | os.PathLike | None = None,
    *,
    prior: Any = None,
    prior_name: str | None = None,
    settings: Any = None,
    format: str = "tum",
    max_frames: int | None = None,
    progress: bool = True,
    evaluate: bool = True,
    plot: bool = True,
    photometric: bool = True,
    on_frame: Callable[[TrackResult], None] | None = None,
    mapping: str = "sequential",
    colmap: str | os.PathLike | None = None,
    nerfstudio: str | os.PathLike | None = None,
    view: Any = None,
    loops: bool = False,
    refine: bool = False,
    vignette: str | os.PathLike | np.ndarray | None = None,
) -> RunSummary:
    """Track ``dataset`` and (with ``out``) write the outputs listed in the module docstring.

    Args:
        dataset: any :class:`~ddso.datasets.base.Dataset` (frames, camera, optional ground truth).
        out: output folder (created); None writes nothing.
        prior: a pose prior, or None for plain DSO; ``prior_name`` is recorded in ``run.json``.
        settings: :class:`ddso.Settings` or a dict.
        format: ``"tum"`` or ``"kitti"`` for ``trajectory.txt``.
        max_frames: track only the first frames.
        progress: show a progress bar.
        evaluate: compute ``metrics.json`` when the dataset has ground truth.
        plot: draw ``trajectory.png``.
        photometric: use the dataset's photometric calibration and exposure times when it has
            them (False: track the raw images, as DSO without calibration).
        on_frame: called with each frame's result.
        mapping: ``"sequential"`` (deterministic) or ``"concurrent"`` (window work on a mapping
            thread; see :class:`ddso.Tracker`).
        colmap: write a COLMAP text model with the keyframe images into this folder.
        nerfstudio: write nerfstudio's ``transforms.json`` with the keyframe images here.
        view: a factory ``view(tracker)`` of a viewer with ``log(result, image)`` and
            ``close()`` (e.g. :class:`ddso.viz.RerunView`), fed every frame.
        loops: loop closure (see :class:`ddso.Tracker`); the loops closed are listed in
            ``run.json`` → ``loops``.
        refine: after the run, the offline global refinement (:meth:`ddso.Tracker.refine`);
            its outputs are written beside the online ones, and the vignetting it estimated
            (frames without a calibrated one) as ``vignette_estimated.png``.
        vignette: a vignette for the frames as tracked (an image of the camera's size, or a
            PNG such as an earlier run's ``vignette_estimated.png``), used instead of the
            dataset's, with the dataset's inverse response if it has one.
    """
    if format not in ("tum", "kitti"):
        raise InvalidInput(f"format must be 'tum' or 'kitti', got {format!r}")
    live_source = bool(getattr(dataset, "live", False))
    if live_source:
        n = None if max_frames is None else int(max_frames)
    else:
        n = len(dataset) if max_frames is None else min(len(dataset), int(max_frames))
    if n is not None and n <= 0:
        raise InvalidInput("the sequence has no frames to track")
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    calibration = getattr(dataset, "photometric", None) if photometric else None
    exposures = getattr(dataset, "exposures", None) if photometric else None
    if vignette is not None:
        calibration = _with_vignette(calibration, vignette, dataset.camera)
    tracker = Tracker(dataset.camera, prior=prior, settings=settings, photometric=calibration, mapping=mapping,
                      loop_closure=True if loops else None, refinement=True if refine else None)
    live = _LiveTrajectory(out_dir / "trajectory.txt") if out_dir is not None else None
    log = open(out_dir / "log.txt", "w", encoding="utf-8") if out_dir is not None else None
    if log is not None:
        log.write("# index timestamp status keyframe rmse hypothesis active_points\n")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"tracking {getattr(dataset, 'name', '') or 'sequence'}", unit="frame", dynamic_ncols=True)
    # Live frames cannot be read again for an export: keep the images that may be keyframes.
    keep_images = _KeyframeImages() if live_source and (colmap is not None or nerfstudio is not None) else None
    viewer = view(tracker) if view is not None else None
    read_seconds = 0.0
    interrupted = False
    tracked = 0
    keyframes_flagged = 0  # for the progress bar: stats() would wait for the mapping thread
    start = time.perf_counter()
    stream = iter(dataset) if live_source else None
    stop = _StopOnCtrlC()
    try:
        while (n is None or tracked < n) and not stop.requested:
            t0 = time.perf_counter()
            if stream is not None:
                frame = next(stream, None)
                if frame is None:
                    break
            else:
                frame = dataset[tracked]
            read_seconds += time.perf_counter() - t0
            t1 = time.perf_counter()
            result = tracker.track(frame.image, frame.timestamp, frame.exposure if exposures is not None else None)
            elapsed = time.perf_counter() - t1
            tracked += 1
            keyframes_flagged += int(result.is_keyframe)
            if keep_images is not None:
                keep_images.add(result, frame.image)
            if viewer is not None:
                viewer.log(result, frame.image)
            if live is not None:
                live.add(result)
            if log is not None:
                log.write(
                    f"{result.index} {result.timestamp!r} {result.status} {int(result.is_keyframe)} "
                    f"{result.rmse:.3f} {result.hypothesis} {result.active_points}\n"
                )
                log.flush()
            if on_frame is not None:
                on_frame(result)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{result.status}, {keyframes_flagged} kf, {1.0 / max(elapsed, 1e-6):.0f} fps", refresh=False)
    except KeyboardInterrupt:
        # Only where Ctrl-C could not be deferred (not the main thread): it may have hit between
        # the core taking a frame and the bookkeeping above, so the tracker's count is the truth.
        interrupted = True
    finally:
        interrupted = interrupted or stop.requested
        if stream is not None:
            dataset.close()  # type: ignore[attr-defined]
        if bar is not None:
            bar.close()
        if live is not None:
            live.close()
        if log is not None:
            log.close()
    # Ctrl-C stays deferred until the outputs are written: a press while the map is refined or
    # the files are saved must not leave them half-written (a second press still interrupts).
    try:
        # The mapping thread's last keyframes are part of the run.
        tracker.flush()
        if viewer is not None:
            try:
                viewer.close()
            except Exception as e:  # noqa: BLE001 - the view is optional, the run's outputs are not
                warnings.warn(f"the viewer failed: {e}", RuntimeWarning, stacklevel=2)
        wall = time.perf_counter() - start
        n = tracker.frame_count
        if n == 0:
            raise InvalidInput("no frame was tracked" + (" (interrupted)" if interrupted else ""))
        trajectory = tracker.trajectory()
        keyframes = tracker.keyframes()
        stats = tracker.stats()
        tracking_wall = max(wall - read_seconds, 1e-9)
        stages = {k: 1000.0 * v / n for k, v in stats["seconds"].items()}
        run: dict[str, Any] = {
            "sequence": getattr(dataset, "name", ""),
            "frames": n,
            "initialized_at_frame": stats["initialized_at_frame"],
            "lost_events": stats["lost_events"],
            # The keyframes of the map (keyframes.txt); a first map that was abandoned (a start
            # found wrong) made keyframes that are not in it.
            "keyframes": len(keyframes),
            "keyframes_made": stats["keyframes"],
            "frames_with_pose": int(trajectory.valid.sum()),
            "prior": prior_name or ("none" if prior is None else type(prior).__name__),
            "mapping": tracker.mapping,
            "fps": n / tracking_wall,
            "ms_per_frame": 1000.0 * tracking_wall / n,
            "ms_per_stage": stages,
            "map_points": stats["map_points"],
            "camera": {k: getattr(dataset.camera, k) for k in ("fx", "fy", "cx", "cy", "width", "height")},
            "lens": _lens_record(dataset),
            "photometric_calibration": calibration is not None,
            "exposures": exposures is not None,
            "settings": tracker.settings.to_dict(),
            "format": format,
            "interrupted": interrupted,
        }
        if tracker.settings.loop_closure:
            run["loops"] = [{k: v for k, v in vars(c).items() if k != "relative_pose"} for c in tracker.loops()]
        if live_source:
            delivered = int(getattr(dataset, "delivered", n))
            run["live"] = {
                "source": str(getattr(dataset, "source", "")),
                "delivered": n,
                # Frames replaced before they were asked for, and any handed over but not tracked.
                "skipped": int(getattr(dataset, "skipped", 0)) + max(delivered - n, 0),
                "rule": "the newest frame: frames the source replaced before the tracker asked for one are skipped",
            }
        refined = tracker.refine(progress=progress) if refine else None
        if refined is not None:
            run["refinement"] = {
                "seconds": refined.seconds,
                "iterations": refined.iterations,
                "keyframes": refined.keyframe_count,
                "points": refined.point_count,
                "residuals": refined.residuals,
                "rejected_residuals": refined.rejected_residuals,
                "initial_photometric_energy": refined.initial_energy,
                "final_photometric_energy": refined.final_energy,
                "reverted_segments": refined.reverted_segments,
                "vignetting_at_corner": refined.vignetting_at_corner,
                "energy_per_iteration": [list(e) for e in refined.energies],
            }
        metrics = None
        gt = getattr(dataset, "groundtruth", None)
        if evaluate and gt is not None:
            metrics = _evaluate(trajectory, gt.subset(np.arange(n)), run)
            if refined is not None:
                metrics["refined"] = _evaluate(refined.trajectory, gt.subset(np.arange(n)), run)
        if out_dir is not None:
            save_trajectory(trajectory, out_dir / "trajectory.txt", format=format)
            save_trajectory(keyframes, out_dir / "keyframes.txt", format="tum")
            tracker.save_point_cloud(str(out_dir / "points.ply"))
            if refined is not None:
                save_trajectory(refined.trajectory, out_dir / "trajectory_refined.txt", format=format)
                save_trajectory(refined.keyframes, out_dir / "keyframes_refined.txt", format="tum")
                save_ply(str(out_dir / "points_refined.ply"), refined.point_cloud.points, intensities=refined.point_cloud.intensities)
                if refined.vignette is not None:
                    save_vignette(out_dir / "vignette_estimated.png", refined.vignette)
            write_json(out_dir / "run.json", run)
            if metrics is not None:
                write_json(out_dir / "metrics.json", metrics)
            if plot:
                _plot(trajectory, gt.subset(np.arange(n)) if gt is not None else None, out_dir / "trajectory.png", run)
        images: Any = keep_images.images if keep_images is not None else dataset
        if colmap is not None:
            tracker.save_colmap(colmap, images=images)
        if nerfstudio is not None:
            tracker.save_nerfstudio(nerfstudio, images=images)
        return RunSummary(tracker=tracker, trajectory=trajectory, run=run, metrics=metrics)
    finally:
        stop.restore()


class _StopOnCtrlC:
    """Ctrl-C during a run asks it to stop after the frame in progress (a second one interrupts
    at once): the frame is either tracked and logged or not read, never half-recorded."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


class _KeyframeImages:
    """The images of a live run's frames that are or may become keyframes: every frame flagged
    as one, the latest frames before a map exists (the initializer's first frame becomes the
    first keyframe only when the map is made), and the latest tracked frames (with concurrent
    mapping, a frame that asked while the mapper was busy becomes a keyframe only when the mapper
    takes it, a few frames later)."""

    #: Unflagged frames kept, newest first (the initializer restarts long before this).
    UNSETTLED = 300

    def __init__(self) -> None:
        from collections import OrderedDict

        self.images: dict[int, np.ndarray] = {}
        self._unsettled: OrderedDict[int, np.ndarray] = OrderedDict()

    def add(self, result: TrackResult, image: np.ndarray) -> None:
        self.images[result.index] = image
        if not result.is_keyframe:
            self._unsettled[result.index] = image
            while len(self._unsettled) > self.UNSETTLED:
                old, _ = self._unsettled.popitem(last=False)
                self.images.pop(old, None)


def _with_vignette(calibration: Any, vignette: str | os.PathLike | np.ndarray, camera: Any) -> PhotometricCalibration:
    """``calibration`` (or an identity response) with ``vignette`` for the tracked frames."""
    v = np.asarray(vignette, dtype=np.float32) if isinstance(vignette, np.ndarray) else read_vignette(vignette)
    if v.shape != (camera.height, camera.width):
        raise CalibrationError(f"the vignette is {v.shape[1]}×{v.shape[0]} but the tracked frames are {camera.width}×{camera.height}")
    response = calibration.inverse_response if calibration is not None else np.arange(256, dtype=np.float64)
    return PhotometricCalibration(response, v)


def _evaluate(trajectory: Trajectory, groundtruth: Trajectory, run: Mapping[str, Any]) -> dict[str, Any]:
    from ddso import evaluation

    out: dict[str, Any] = {
        "initialized_at_frame": run["initialized_at_frame"],
        "icd": evaluation.icd(trajectory.status) if trajectory.status is not None else None,
        "lost_events": run["lost_events"],
        "frames_with_pose": run["frames_with_pose"],
        "frames": run["frames"],
    }
    if trajectory.valid.sum() < 3:
        out["error"] = "fewer than 3 frames have a pose: nothing to evaluate"
        return out
    out.update(evaluation.evaluate(trajectory, groundtruth, align="sim3"))
    return out


def _plot(trajectory: Trajectory, groundtruth: Trajectory | None, path: Path, run: Mapping[str, Any]) -> None:
    from ddso import evaluation
    from ddso.plot import plot_trajectories

    est = trajectory
    title = f"{run['sequence'] or 'sequence'}: prior {run['prior']}"
    if groundtruth is not None and trajectory.valid.sum() >= 3:
        est = evaluation.align(trajectory, groundtruth, "sim3")
        title += " (Sim(3) aligned)"
    plot_trajectories({"ddso": est}, groundtruth, path, title=title)


def _lens_record(dataset: Any) -> dict[str, Any] | None:
    """The distortion a dataset's frames were rectified from (for run.json), or None."""
    und = getattr(dataset, "undistorter", None)
    if und is None:
        return None
    stored = und.input_camera
    return {
        "model": und.model,
        "params": list(und.params),
        "stored_camera": {k: getattr(stored, k) for k in ("fx", "fy", "cx", "cy", "width", "height")},
    }
