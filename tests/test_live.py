"""Live input: a video replayed at its frame rate through the same path as a camera
(``LiveCamera``, ``ddso run --camera-device``), skipped frames counted, and Ctrl-C ending a run
with every output written. Seed 230 (shared with test_cli's room)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ddso.errors import DatasetError
from tests.conftest import rendered

cv2 = pytest.importorskip("cv2")

FPS = 30.0


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    seq = rendered("room", 60, 230)
    root = tmp_path_factory.mktemp("live")
    path = root / "room.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (seq.camera.width, seq.camera.height), False)
    for image in seq.images:
        writer.write(image)
    writer.release()
    cam = seq.camera
    calib = root / "room.calib.txt"
    calib.write_text(f"{cam.fx} {cam.fy} {cam.cx} {cam.cy} {cam.width} {cam.height}\n")
    return seq, path, calib


@pytest.fixture(scope="module")
def long_video(video):
    """The room forth and back twice (about 8 s at 30 fps, continuous motion): long enough that a
    slow or loaded machine is still tracking when the test presses Ctrl-C."""
    seq, path, calib = video
    order = list(range(len(seq))) + list(range(len(seq) - 2, 0, -1))
    order = order * 2
    long_path = path.with_name("room-long.avi")
    writer = cv2.VideoWriter(str(long_path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (seq.camera.width, seq.camera.height), False)
    for i in order:
        writer.write(seq.images[i])
    writer.release()
    return seq, long_path, calib, len(order)


def test_a_slow_consumer_gets_the_newest_frames_and_every_frame_is_accounted_for(video) -> None:
    from ddso.datasets.live import LiveCamera

    seq, path, calib = video
    cam = LiveCamera(path, calibration=calib)
    indices, stamps = [], []
    start = time.monotonic()
    for frame in cam:
        indices.append(frame.index)
        stamps.append(frame.timestamp)
        assert frame.image.shape == (seq.camera.height, seq.camera.width)
        time.sleep(2.0 / FPS)  # half the frame rate
    wall = time.monotonic() - start
    assert cam.delivered + cam.skipped == len(seq) == cam.produced
    assert 0.25 * len(seq) < cam.skipped < 0.75 * len(seq)
    assert indices == list(range(cam.delivered))
    # Clock timestamps: increasing, spanning the replay (60 frames at 30 fps).
    assert np.all(np.diff(stamps) > 0) and stamps[-1] == pytest.approx(wall, abs=0.5) and wall > 0.9 * len(seq) / FPS


def test_without_realtime_every_frame_is_delivered(video) -> None:
    from ddso.datasets.live import LiveCamera

    seq, path, calib = video
    cam = LiveCamera(path, calibration=calib, realtime=False)
    frames = list(cam)
    assert len(frames) == len(seq) and cam.skipped == 0
    # MJPG is lossy; the replayed frames are the rendered ones up to compression.
    assert np.abs(frames[10].image.astype(float) - seq.images[10]).mean() < 3.0


def test_a_live_source_needs_a_calibration_and_must_exist(video, tmp_path) -> None:
    from ddso.datasets.live import LiveCamera

    _, path, _ = video
    with pytest.raises(DatasetError, match="needs a calibration"):
        LiveCamera(path)
    with pytest.raises(DatasetError, match="neither a device index"):
        LiveCamera(tmp_path / "nothing.avi", calibration="x")


def test_ctrl_c_ends_a_live_run_with_every_output_written(long_video, tmp_path) -> None:
    seq, path, calib, frames = long_video
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", "import sys; from ddso.cli import main; sys.exit(main())", "run",
           "--camera-device", str(path), "--calibration", str(calib), "--prior", "none", "--out", str(out),
           "--no-progress", "--colmap", str(tmp_path / "colmap")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1], env=dict(os.environ))
    log = out / "log.txt"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if log.is_file() and len(log.read_text().splitlines()) > 16:  # header + 16 frames, about 0.5 s in
            break
        if proc.poll() is not None:
            pytest.fail(f"the run ended before it was interrupted: {proc.communicate()}")
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert "(interrupted)" in stdout
    run = json.loads((out / "run.json").read_text())
    assert run["interrupted"] is True and 16 <= run["frames"] < frames
    assert run["live"]["delivered"] == run["frames"]
    for name in ("trajectory.txt", "keyframes.txt", "points.ply", "log.txt", "trajectory.png"):
        assert (out / name).is_file(), name
    assert (tmp_path / "colmap" / "images.txt").is_file()
    # Every exported keyframe has its image (on a loaded machine the live source skips many frames
    # and the first map may be abandoned: its keyframes count in keyframes_made only).
    keyframes = [line for line in (out / "keyframes.txt").read_text().splitlines() if line and not line.startswith("#")]
    assert f"Number of images: {len(keyframes)}," in (tmp_path / "colmap" / "images.txt").read_text()
    pngs = len(list((tmp_path / "colmap" / "images").glob("*.png")))
    assert pngs == len(keyframes) == run["keyframes"] <= run["keyframes_made"], (pngs, len(keyframes), run["keyframes"], run["keyframes_made"], stderr)
