"""Reliability: bad input everywhere gets the DdsoError subclass its kind calls for, with a useful
message — never a crash, a hang, a panic or another exception type; a bug in the core surfaces as
InternalError (outside DdsoError) from every entry point; tracking loss is recovered from; killed
runs keep their poses. Seeds 220-229 are reserved for this file.

The property-based tests generate well over a thousand bad inputs across the public API
(hypothesis; each example has a deadline, so a hang fails the test). For each input an oracle
says which exception class it must raise, or that it must succeed: a call that accepts bad input,
refuses good input, raises another class, or panics fails the test.
"""

from __future__ import annotations

import inspect
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import ddso
import ddso._core as core
from ddso.errors import CalibrationError, DatasetError, DdsoError, InternalError, InvalidInput, TrackerStateError
from tests.conftest import first_frames, rendered

PROPERTY = settings(max_examples=200, deadline=5000, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

CAMERA = ddso.Camera(200.0, 200.0, 79.5, 59.5, 160, 120)
SUPPORTED_DTYPES = (np.uint8, np.uint16, np.float32, np.float64)

dtypes = st.sampled_from([np.uint8, np.uint16, np.int8, np.int32, np.int64, np.float16, np.float32, np.float64, np.bool_, np.complex64])
shapes = st.one_of(
    st.just((120, 160)),
    hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=40),
    st.tuples(st.integers(0, 200), st.integers(0, 200)),
)


def assert_outcome(expected: type[DdsoError] | None, call) -> None:
    """``expected`` None: the call succeeds. Otherwise it raises exactly ``expected`` with a
    message. Anything else (another class, InternalError, a PanicException) fails the test."""
    if expected is None:
        call()
        return
    with pytest.raises(DdsoError) as info:
        call()
    assert type(info.value) is expected, f"expected {expected.__name__}, got {type(info.value).__name__}: {info.value}"
    assert str(info.value).strip(), f"{type(info.value).__name__} without a message"


def assert_refused_or_accepted(allowed: type[DdsoError], call) -> None:
    """Inputs whose validity the test cannot decide alone: the call succeeds or raises exactly
    ``allowed`` (never another class, a bug or a panic)."""
    try:
        call()
    except DdsoError as e:
        assert type(e) is allowed, f"expected {allowed.__name__} or success, got {type(e).__name__}: {e}"
        assert str(e).strip()


def frame_error(arr, stamp) -> type[DdsoError] | None:
    """What Tracker.track must raise for this frame and timestamp (checks in the documented order)."""
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        return InvalidInput  # colour
    if arr.ndim != 2 or arr.size == 0 or arr.dtype not in SUPPORTED_DTYPES:
        return InvalidInput
    if arr.shape != (CAMERA.height, CAMERA.width):
        return CalibrationError
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        return InvalidInput
    if arr.dtype == np.float64 and np.abs(arr).max() > np.finfo(np.float32).max:
        return InvalidInput  # not representable in the core's float32 images
    if stamp is not None and not np.isfinite(stamp):
        return InvalidInput
    return None


@PROPERTY
@given(data=st.data())
def test_tracker_refuses_exactly_the_bad_frames(data) -> None:
    shape = data.draw(shapes)
    dtype = data.draw(dtypes)
    arr = data.draw(hnp.arrays(dtype, shape, elements=None))
    if data.draw(st.booleans()) and arr.ndim >= 2 and arr.shape[0] > 1:
        arr = arr[::2]  # non-contiguous
    stamp = data.draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 5), st.none()))
    tracker = ddso.Tracker(CAMERA)
    expected = frame_error(arr, stamp)
    assert_outcome(expected, lambda: tracker.track(arr, stamp))
    # A refused frame is not recorded; an accepted one is.
    assert tracker.frame_count == (0 if expected else 1)
    assert len(tracker.trajectory()) == tracker.frame_count
    # Whatever happened, the tracker is still usable with a valid frame.
    img = np.random.default_rng(0).integers(0, 255, (120, 160), dtype=np.uint8)
    tracker.reset()
    tracker.track(img, 0.0)


@PROPERTY
@given(
    arguments=st.tuples(
        *[st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10**6), st.just("1.0"), st.none())] * 4,
        *[st.one_of(st.integers(-10, 10**5), st.floats(-10, 1e4), st.just(True), st.just("640"))] * 2,
    )
)
def test_camera_refuses_exactly_the_invalid_intrinsics(arguments) -> None:
    fx, fy, cx, cy, w, h = arguments

    def expected() -> type[DdsoError] | None:
        numbers = (fx, fy, cx, cy)
        if any(isinstance(v, (str, type(None))) for v in numbers):
            return CalibrationError
        if any(isinstance(v, (bool, float, str)) for v in (w, h)):
            return CalibrationError  # sizes are whole pixels
        if not all(np.isfinite(v) for v in numbers) or fx <= 0 or fy <= 0:
            return CalibrationError
        if w < 8 or h < 8 or w * h > 2**26:
            return CalibrationError
        if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
            return CalibrationError
        return None

    assert_outcome(expected(), lambda: ddso.Camera(fx, fy, cx, cy, w, h))


setting_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), st.integers(2**70, 2**80), st.booleans(),
    st.lists(st.integers(-5, 2000), max_size=7), st.text(max_size=5), st.none(),
)


@PROPERTY
@given(name=st.sampled_from(sorted(ddso.Settings.fields())), value=setting_values)
def test_settings_refuse_bad_values_as_invalid_input(name, value) -> None:
    def build():
        s = ddso.Settings()
        setattr(s, name, value)
        core.Odometry(CAMERA, s)

    assert_refused_or_accepted(InvalidInput, build)


def _rigid(m: np.ndarray, similarity: bool = False) -> bool:
    if m.shape != (4, 4) or not np.isfinite(m).all() or np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
        return False
    r = m[:3, :3]
    with np.errstate(all="ignore"):
        det = np.linalg.det(r)
        if similarity:
            if not det > 0:
                return False
            r = r / np.cbrt(det)
            det = 1.0
        return bool(np.abs(r.T @ r - np.eye(3)).max() <= core.ROTATION_TOLERANCE and det > 0)


@PROPERTY
@given(m=hnp.arrays(np.float64, st.sampled_from([(4, 4), (3, 3), (4, 3), (3,), (6,), (7,), (2, 2)]), elements=st.floats(allow_nan=True, allow_infinity=True, width=64)))
def test_geometry_functions_refuse_exactly_the_bad_matrices(m) -> None:
    finite = bool(np.isfinite(m).all())
    exp_shapes = {core.so3_exp: (3,), core.se3_exp: (6,), core.sim3_exp: (7,)}
    for f, shape in exp_shapes.items():
        assert_outcome(None if (m.shape == shape and finite) else InvalidInput, lambda f=f: f(m))
    rotation = m.shape == (3, 3) and _rigid(np.block([[m, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    assert_outcome(None if rotation else InvalidInput, lambda: core.so3_log(m))
    for f in (core.se3_log, core.se3_adjoint):
        assert_outcome(None if _rigid(m) else InvalidInput, lambda f=f: f(m))
    for f in (core.sim3_log, core.sim3_adjoint):
        assert_outcome(None if _rigid(m, similarity=True) else InvalidInput, lambda f=f: f(m))


@PROPERTY
@given(
    image=hnp.arrays(np.float32, st.tuples(st.integers(1, 64), st.integers(1, 64)), elements=st.floats(-1e6, 1e6, width=32)),
    n=st.one_of(st.integers(0, 5000), st.integers(10**6 + 1, 10**7)),
    seed=st.integers(0, 2**63),
)
def test_pixel_selection_takes_any_finite_image(image, n, seed) -> None:
    assert_outcome(None if n <= 10**6 else InvalidInput, lambda: core.select_pixels(image, n, seed))


@PROPERTY
@given(points=hnp.arrays(np.float64, st.tuples(st.integers(0, 50), st.integers(1, 5)), elements=st.floats(allow_nan=True, allow_infinity=True, width=64)))
def test_frame_tracker_refuses_exactly_the_bad_reference_points(points) -> None:
    ft = core.FrameTracker(CAMERA)
    img = np.random.default_rng(1).integers(0, 255, (120, 160), dtype=np.uint8)
    bad = points.shape[1] not in (3, 4) or not np.isfinite(points).all()
    assert_outcome(InvalidInput if bad else None, lambda: ft.set_reference(img, points))
    assert_outcome(TrackerStateError if bad else None, lambda: ft.track(img))


@PROPERTY
@given(prior=st.one_of(
    st.none(), st.just(np.eye(3)), st.just("pose"), st.just(np.eye(4)),
    hnp.arrays(np.float64, (4, 4), elements=st.floats(allow_nan=True, allow_infinity=True, width=64)),
))
def test_bad_prior_output_is_refused_before_tracking(prior) -> None:
    tracker = ddso.Tracker(CAMERA, prior=lambda a, b: prior)
    img = np.random.default_rng(2).integers(0, 255, (120, 160), dtype=np.uint8)
    tracker.track(img, 0.0)
    good = prior is None or (isinstance(prior, np.ndarray) and _rigid(prior))
    assert_outcome(None if good else InvalidInput, lambda: tracker.track(img, 1.0))
    assert tracker.frame_count == (2 if good else 1)


@PROPERTY
@given(content=st.binary(max_size=300), name=st.sampled_from(["calib.txt", "times.txt", "poses.txt"]))
def test_malformed_dataset_files_are_dataset_errors(tmp_path_factory, content, name) -> None:
    from ddso.datasets import KittiOdometry

    root = tmp_path_factory.mktemp("kitti")
    (root / "image_0").mkdir()
    from PIL import Image

    for i in range(2):
        Image.fromarray(np.zeros((48, 64), np.uint8)).save(root / "image_0" / f"{i:06d}.png")
    files = {
        "calib.txt": b"P0: 50 0 31.5 0 0 50 23.5 0 0 0 1 0\n",
        "times.txt": b"0.0\n0.1\n",
        "poses.txt": b"1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n",
    }
    files[name] = content
    for k, v in files.items():
        (root / k).write_bytes(v)
    assert_refused_or_accepted(DatasetError, lambda: list(KittiOdometry(root)))


# ----------------------------------------------------------------------------------------------
# Panics: every entry point of the extension turns one into InternalError
# ----------------------------------------------------------------------------------------------


def _entry_points() -> dict[str, object]:
    """Every public function and method of ddso._core, as a call with valid arguments."""
    img = rendered("room", 2, 223).images[0]
    cam = ddso.Camera(200.0, 200.0, 79.5, 59.5, img.shape[1], img.shape[0])
    pyr = core.Pyramid(img)
    und = core.Undistorter(cam, "radtan", [-0.1, 0.01, 0.0, 0.0])
    settings = core.Settings()
    ft = core.FrameTracker(cam)
    pts = np.array([[40.0, 30.0, 0.5], [80.0, 60.0, 0.4]])
    ft.set_reference(img, pts)
    odo = core.Odometry(cam)
    refinable = core.Odometry(cam, core.Settings(keep_keyframe_images=True))
    refinement = refinable.refinement()
    odo.track(img, 0.0)
    gain = core.DarkFrameGain()
    eye = np.eye(4)
    return {
        "Camera": lambda: core.Camera(200.0, 200.0, 79.5, 59.5, 160, 120),
        "Camera.at_level": lambda: cam.at_level(1),
        "Camera.cropped": lambda: cam.cropped(0, 0, 64, 64),
        "Camera.resized": lambda: cam.resized(80, 60),
        "Camera.project": lambda: cam.project(np.array([[0.0, 0.0, 1.0]])),
        "Camera.back_project": lambda: cam.back_project(np.array([[1.0, 2.0]]), [1.0]),
        "Camera.__reduce__": lambda: cam.__reduce__(),
        "Pyramid": lambda: core.Pyramid(img),
        "Pyramid.level_count": lambda: core.Pyramid.level_count(640, 480),
        "Pyramid.image": lambda: pyr.image(0),
        "Pyramid.level": lambda: pyr.level(0),
        "Pyramid.sample": lambda: pyr.sample(0, np.array([[5.0, 5.0]])),
        "Resampler": lambda: core.Resampler(img.shape[1], img.shape[0], 2, 2, 16, 8, 1.0, 0.0, 1.0, 0.0)(img),
        "Resampler.size": lambda: core.Resampler(img.shape[1], img.shape[0], 2, 2, 16, 8, 1.0, 0.0, 1.0, 0.0).size,
        "DarkFrameGain": lambda: core.DarkFrameGain(),
        "DarkFrameGain.update": lambda: gain.update(img),
        "DarkFrameGain.reset": lambda: gain.reset(),
        "Undistorter": lambda: core.Undistorter(cam, "radtan", [-0.1, 0.01, 0.0, 0.0]),
        "Undistorter.__call__": lambda: und(img),
        "Undistorter.map": lambda: und.map(),
        "Undistorter.distort": lambda: und.distort(np.zeros((1, 2))),
        "Undistorter.undistort": lambda: und.undistort(np.zeros((1, 2))),
        "Undistorter.__reduce__": lambda: und.__reduce__(),
        "Settings": lambda: core.Settings(huber_threshold=8.0),
        "Settings.__setattr__": lambda: setattr(settings, "huber_threshold", 8.0),
        "Settings.__getattr__": lambda: settings.huber_threshold,
        "Settings.validate": lambda: settings.validate(),
        "Settings.fields": lambda: core.Settings.fields(),
        "Settings.to_dict": lambda: settings.to_dict(),
        "Settings.from_dict": lambda: core.Settings.from_dict({"huber_threshold": 8.0}),
        "Settings.copy": lambda: settings.copy(),
        "Settings.__repr__": lambda: repr(settings),
        "Settings.__reduce__": lambda: settings.__reduce__(),
        "select_pixels": lambda: core.select_pixels(img, 50),
        "FrameTracker": lambda: core.FrameTracker(cam),
        "FrameTracker.set_reference": lambda: ft.set_reference(img, pts),
        "FrameTracker.reference_points": lambda: ft.reference_points(),
        "FrameTracker.track": lambda: ft.track(img),
        "Odometry": lambda: core.Odometry(cam),
        "Odometry.settings": lambda: odo.settings,
        "Odometry.check_frame": lambda: odo.check_frame(img.shape[1], img.shape[0], 1.0),
        "Odometry.track": lambda: odo.track(img, 1.0),
        "Odometry.reset": lambda: odo.reset(),
        "Odometry.flush": lambda: odo.flush(),
        "Odometry.trajectory": lambda: odo.trajectory(),
        "Odometry.keyframes": lambda: odo.keyframes(),
        "Odometry.point_cloud": lambda: odo.point_cloud(),
        "Odometry.map_points": lambda: odo.map_points(wait=False),
        "Odometry.stats": lambda: odo.stats(),
        "Odometry.loops": lambda: odo.loops(),
        "Odometry.refinement": lambda: refinable.refinement(),
        # Made only by Odometry.refinement (no constructor of its own).
        "Refinement": lambda: refinable.refinement(),
        "Refinement.size": lambda: refinement.size,
        "Refinement.step": lambda: refinement.step(),
        "Refinement.trajectory": lambda: refinement.trajectory(),
        "Refinement.keyframes": lambda: refinement.keyframes(),
        "Refinement.point_cloud": lambda: refinement.point_cloud(),
        "Refinement.vignette": lambda: refinement.vignette(),
        "Refinement.finish": lambda: refinement.finish(),
        **{name: (lambda f=getattr(core, name), v=v: f(v)) for name, v in {
            "so3_exp": np.zeros(3), "so3_log": np.eye(3), "se3_exp": np.zeros(6), "se3_log": eye, "se3_adjoint": eye,
            "sim3_exp": np.zeros(7), "sim3_log": eye, "sim3_adjoint": eye}.items()},
    }


# Plain accessors of stored values and Python protocol methods that call no code of ours.
TRIVIAL = {"fx", "fy", "cx", "cy", "width", "height", "K", "camera", "input_camera", "model", "params", "coverage",
           "__repr__", "__len__", "__eq__", "__dir__"}


def test_every_core_entry_point_turns_a_panic_into_internal_error() -> None:
    calls = _entry_points()
    # The table covers the whole extension: a new function or method must be added to it.
    public = set()
    for name in dir(core):
        obj = getattr(core, name)
        if name.startswith("_") or name.startswith("__"):
            continue
        if inspect.isclass(obj) and not issubclass(obj, BaseException):
            public.add(name)
            for attr in vars(obj):
                if not attr.startswith("_") and attr not in TRIVIAL:
                    public.add(f"{name}.{attr}")
        elif callable(obj) and not inspect.isclass(obj):
            public.add(name)
    missing = public - set(calls)
    assert not missing, f"entry points without a panic check: {sorted(missing)}"
    for name, call in calls.items():
        call()  # valid arguments: it works
        core._panic_on_next_call()
        with pytest.raises(InternalError, match="a bug") as info:
            call()
        assert not core._disarm_panic(), f"{name} did not run inside the panic boundary"
        assert not isinstance(info.value, DdsoError), "a bug must not look like bad input"
    # After a panic inside track(), that odometry refuses frames until reset; reading still works.
    img = rendered("room", 2, 223).images[0]
    cam = ddso.Camera(200.0, 200.0, 79.5, 59.5, img.shape[1], img.shape[0])
    odo = core.Odometry(cam)
    odo.track(img, 0.0)
    core._panic_on_next_call()
    with pytest.raises(InternalError):
        odo.track(img, 1.0)
    # (the panic fired at the boundary, before the core ran: the state is intact)
    odo.track(img, 2.0)
    assert odo.stats()["frames"] == 2


def test_internal_error_is_not_a_ddso_error() -> None:
    assert issubclass(InternalError, RuntimeError) and not issubclass(InternalError, DdsoError)
    assert ddso.InternalError is core.InternalError
    for cls in (ddso.InvalidInput, ddso.CalibrationError, ddso.DatasetError, ddso.ModelError, ddso.TrackerStateError, ddso.NumericalError):
        assert issubclass(cls, DdsoError)


def test_cli_reports_an_internal_error_as_a_bug(monkeypatch, capsys) -> None:
    from ddso import cli

    def broken(args):
        core._panic_on_next_call()
        core.Settings()

    monkeypatch.setattr(cli, "cmd_eval", broken)
    assert cli.main(["eval", "a", "b"]) == 3
    assert "a bug" in capsys.readouterr().err


def test_corrupt_or_missing_model_is_a_model_error(tmp_path) -> None:
    from ddso.priors import TrajNetPrior

    with pytest.raises(ddso.ModelError, match="not found"):
        TrajNetPrior(model_path=tmp_path / "missing.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model" * 100)
    with pytest.raises(ddso.ModelError):
        TrajNetPrior(model_path=bad)


def _drive(n_frames: int = 160):
    """The drive of the blackout and killed-run tests (one rendering per test process)."""
    return first_frames(rendered("driving", 160, 220, ramp_frames=20), n_frames)


def test_blackouts_are_recovered_and_earlier_poses_kept() -> None:
    seq = _drive()
    tracker = ddso.Tracker(seq.camera)
    black = np.zeros_like(seq.images[0])
    blackouts = [(40, 45), (80, 85), (120, 125)]
    poses_before = {}
    for i, frame in enumerate(seq):
        dark = any(a <= i < b for a, b in blackouts)
        tracker.track(black if dark else frame.image, frame.timestamp)
        for a, _ in blackouts:
            if i == a - 1:
                poses_before[a] = tracker.trajectory().poses[: a].copy()
    traj = tracker.trajectory()
    assert tracker.lost_events == 3, traj.status
    for a, b in blackouts:
        assert traj.status[a] == "lost"
        # Tracking resumes (reinitialized) within 25 frames of the blackout's end.
        later = traj.status[b: b + 25]
        assert "reinitialized" in later, later
        # Poses from before the blackout are kept.
        before = poses_before[a]
        ok = np.isfinite(before).all(axis=(1, 2))
        assert ok[-10:].all()
        np.testing.assert_allclose(traj.poses[: a][ok], before[ok], atol=1e-6)
    assert len(set(traj.segments)) == 4
    # Each segment is accurate on its own (segments are in different frames and scales).
    from ddso.evaluation import evaluate

    for k in range(4):
        part = traj.subset((traj.segments == k) & traj.valid)
        assert len(part) >= 10, f"segment {k}: {len(part)} posed frames"
        res = evaluate(part, seq.groundtruth, align="sim3")
        gt_part = seq.groundtruth.subset(np.isin(seq.groundtruth.timestamps, part.timestamps))
        length = gt_part.path_length()
        assert res["ape"]["rmse"] < 0.02 * length, f"segment {k}: APE {res['ape']['rmse']:.3f} m over {length:.1f} m"


def test_noise_frozen_and_dropped_frames_do_not_break_tracking() -> None:
    seq = rendered("room", 90, 221)
    tracker = ddso.Tracker(seq.camera)
    rng = np.random.default_rng(0)
    for i, frame in enumerate(seq):
        if i in (30, 31, 32, 33):
            continue  # dropped frames: a larger jump
        image = frame.image
        if i == 50:
            image = rng.integers(0, 255, image.shape, dtype=np.uint8)  # a frame of noise
        if 60 <= i < 66:
            image = seq.images[60]  # a frozen camera
        if i == 70:
            image = np.full_like(image, 255)  # a saturated frame
        tracker.track(image, frame.timestamp)
    traj = tracker.trajectory()
    assert traj.status[-1] in ("tracking", "reinitialized")
    assert traj.valid[-5:].all()


def test_killed_run_leaves_a_parseable_trajectory(tmp_path) -> None:
    seq = _drive(120)
    data = tmp_path / "seq"
    seq.write_kitti(data)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "ddso.cli", "run", str(data), "--prior", "none", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    traj_file = out / "trajectory.txt"
    deadline = time.time() + 240
    try:
        while time.time() < deadline:
            if traj_file.is_file() and sum(1 for _ in traj_file.open()) > 40:
                break
            if proc.poll() is not None:
                pytest.fail("ddso run ended before it could be killed")
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    traj = ddso.Trajectory.load(traj_file)
    assert len(traj) >= 40
    assert traj.valid.all()
    assert np.isfinite(traj.timestamps).all()
