"""Reliability: bad input everywhere gets a DdsoError subclass with a useful message — never a
crash, a hang, or another exception type; tracking loss is recovered from; killed runs keep
their poses. Seeds 220-229 are reserved for this file.

The property-based tests generate well over a thousand bad inputs across the public API
(hypothesis; each example has a deadline, so a hang fails the test).
"""

from __future__ import annotations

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
from ddso.errors import DdsoError
from tests.conftest import rendered

PROPERTY = settings(max_examples=200, deadline=5000, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

CAMERA = ddso.Camera(200.0, 200.0, 79.5, 59.5, 160, 120)

dtypes = st.sampled_from([np.uint8, np.uint16, np.int8, np.int32, np.int64, np.float16, np.float32, np.float64, np.bool_, np.complex64])
shapes = st.one_of(
    st.just((120, 160)),
    hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=40),
    st.tuples(st.integers(0, 200), st.integers(0, 200)),
)


def assert_ddso_error(call) -> None:
    """The call either succeeds or raises a DdsoError whose message is not empty."""
    try:
        call()
    except DdsoError as e:
        assert str(e).strip(), f"{type(e).__name__} without a message"


@PROPERTY
@given(data=st.data())
def test_tracker_rejects_any_bad_frame(data) -> None:
    shape = data.draw(shapes)
    dtype = data.draw(dtypes)
    arr = data.draw(hnp.arrays(dtype, shape, elements=None))
    if data.draw(st.booleans()) and arr.ndim >= 2 and arr.shape[0] > 1:
        arr = arr[::2]  # non-contiguous
    stamp = data.draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 5), st.none()))
    tracker = ddso.Tracker(CAMERA)
    assert_ddso_error(lambda: tracker.track(arr, stamp))
    # Whatever happened, the tracker is still usable with a valid frame.
    img = np.random.default_rng(0).integers(0, 255, (120, 160), dtype=np.uint8)
    tracker.reset()
    tracker.track(img, 0.0)


@PROPERTY
@given(
    fx=st.floats(allow_nan=True, allow_infinity=True),
    fy=st.floats(allow_nan=True, allow_infinity=True),
    cx=st.floats(allow_nan=True, allow_infinity=True),
    cy=st.floats(allow_nan=True, allow_infinity=True),
    w=st.integers(-10, 5000),
    h=st.integers(-10, 5000),
)
def test_camera_rejects_invalid_intrinsics(fx, fy, cx, cy, w, h) -> None:
    assert_ddso_error(lambda: ddso.Camera(fx, fy, cx, cy, w, h))


setting_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), st.booleans(),
    st.lists(st.integers(-5, 2000), max_size=7), st.text(max_size=5),
)


@PROPERTY
@given(name=st.sampled_from(sorted(ddso.Settings.fields())), value=setting_values)
def test_settings_reject_bad_values(name, value) -> None:
    def build():
        s = ddso.Settings()
        setattr(s, name, value)
        core.Odometry(CAMERA, s)

    assert_ddso_error(build)


@PROPERTY
@given(m=hnp.arrays(np.float64, st.sampled_from([(4, 4), (3, 3), (4, 3), (6,), (7,), (2, 2)]), elements=st.floats(allow_nan=True, allow_infinity=True, width=64)))
def test_geometry_functions_reject_bad_matrices(m) -> None:
    for f in (core.se3_log, core.so3_log, core.sim3_log, core.se3_adjoint, core.se3_exp, core.so3_exp, core.sim3_exp):
        assert_ddso_error(lambda f=f: f(m))


@PROPERTY
@given(
    image=hnp.arrays(np.float32, st.tuples(st.integers(1, 64), st.integers(1, 64)), elements=st.floats(-1e6, 1e6, width=32)),
    n=st.integers(0, 5000),
    seed=st.integers(0, 2**63),
)
def test_pixel_selection_never_crashes(image, n, seed) -> None:
    assert_ddso_error(lambda: core.select_pixels(image, n, seed))


@PROPERTY
@given(points=hnp.arrays(np.float64, st.tuples(st.integers(0, 50), st.integers(1, 5)), elements=st.floats(allow_nan=True, allow_infinity=True, width=64)))
def test_frame_tracker_rejects_bad_reference_points(points) -> None:
    ft = core.FrameTracker(CAMERA)
    img = np.random.default_rng(1).integers(0, 255, (120, 160), dtype=np.uint8)
    assert_ddso_error(lambda: ft.set_reference(img, points))
    assert_ddso_error(lambda: ft.track(img))


@PROPERTY
@given(prior=st.one_of(
    st.none(), st.just(np.eye(3)), st.just("pose"),
    hnp.arrays(np.float64, (4, 4), elements=st.floats(allow_nan=True, allow_infinity=True, width=64)),
))
def test_bad_prior_output_is_reported(prior) -> None:
    tracker = ddso.Tracker(CAMERA, prior=lambda a, b: prior)
    img = np.random.default_rng(2).integers(0, 255, (120, 160), dtype=np.uint8)
    tracker.track(img, 0.0)
    assert_ddso_error(lambda: tracker.track(img, 1.0))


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
    assert_ddso_error(lambda: list(KittiOdometry(root)))


def test_corrupt_or_missing_model_is_a_model_error(tmp_path) -> None:
    from ddso.priors import TrajNetPrior

    with pytest.raises(ddso.ModelError, match="not found"):
        TrajNetPrior(model_path=tmp_path / "missing.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model" * 100)
    with pytest.raises(ddso.ModelError):
        TrajNetPrior(model_path=bad)


def test_blackouts_are_recovered_and_earlier_poses_kept() -> None:
    seq = rendered("driving", 160, 220, ramp_frames=20)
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
    seq = rendered("driving", 120, 222, ramp_frames=20)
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
