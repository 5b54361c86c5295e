"""End-to-end tests of plain DSO through ddso.Tracker (issue: complete DSO odometry).

Seeds 201-299 are reserved for these tests and are used nowhere in development or training.
"""

from __future__ import annotations

import numpy as np
import pytest

import ddso
from ddso.evaluation import evaluate
from tests.conftest import rendered, shared_sequence


def track_all(seq, **kwargs) -> ddso.Tracker:
    tracker = ddso.Tracker(seq.camera, **kwargs)
    for frame in seq:
        tracker.track(frame.image, frame.timestamp)
    return tracker


def check_accuracy(seq, tracker: ddso.Tracker) -> dict:
    traj = tracker.trajectory()
    assert len(traj) == len(seq), "every input frame has a trajectory row"
    assert tracker.initialized_at_frame is not None, "never initialized"
    assert tracker.lost_events == 0, f"lost tracking {tracker.lost_events} times"
    # Every frame from the initialization on has a pose; earlier ones are marked.
    first = tracker.initialized_at_frame
    assert traj.valid[first:].all()
    assert all(s in ddso.tracker.STATUSES for s in traj.status)
    res = evaluate(traj, seq.groundtruth, align="sim3")
    length = seq.groundtruth.path_length()
    ape_percent = 100.0 * res["ape"]["rmse"] / length
    assert ape_percent <= 1.0, f"APE RMSE {res['ape']['rmse']:.3f} = {ape_percent:.2f} % of {length:.1f}"
    assert res["t_err"] <= 3.0, f"t_err {res['t_err']:.2f} %"
    return res


@pytest.mark.parametrize("seed", [201, 202, 203])
def test_plain_dso_on_synthetic_driving(seed: int) -> None:
    seq = rendered("driving", 300, seed, ramp_frames=30)
    tracker = track_all(seq)
    check_accuracy(seq, tracker)


def test_plain_dso_on_synthetic_room() -> None:
    seq = rendered("room", 300, 204)
    tracker = track_all(seq)
    check_accuracy(seq, tracker)


def test_same_input_gives_identical_trajectory_files(tmp_path) -> None:
    seq = rendered("driving", 60, 205, ramp_frames=20)
    paths = []
    for run in range(2):
        tracker = track_all(seq)
        p = tmp_path / f"run{run}.txt"
        tracker.trajectory().save(p, format="kitti")
        paths.append(p)
    assert paths[0].read_bytes() == paths[1].read_bytes()


def test_real_kitti_frames_track_to_the_end() -> None:
    from ddso.datasets import KittiOdometry

    seq = KittiOdometry(shared_sequence("kitti00-0000-0159"))
    tracker = track_all(seq)
    traj = tracker.trajectory()
    assert tracker.lost_events == 0
    assert tracker.initialized_at_frame is not None
    assert traj.valid[tracker.initialized_at_frame:].all()
    res = evaluate(traj, seq.groundtruth, align="sim3")
    # No bound was set for real data; the honest number is in the issue note. This catches a
    # breakdown (the path is 117 m).
    assert res["ape"]["rmse"] < 5.0


def test_tracker_results_and_point_cloud(tmp_path) -> None:
    seq = rendered("room", 40, 206)
    tracker = track_all(seq)
    results = tracker.results()
    assert [r.index for r in results] == list(range(40))
    assert results[0].status == "initializing" and results[0].pose is None
    tracked = [r for r in results if r.tracked]
    assert tracked and all(r.pose.shape == (4, 4) for r in tracked)
    cloud = tracker.point_cloud()
    assert cloud.points.shape[1] == 3 and len(cloud.points) > 100
    assert np.isfinite(cloud.points).all()
    tracker.save_point_cloud(str(tmp_path / "p.ply"))
    back = ddso.io.load_ply(tmp_path / "p.ply")
    assert len(back.points) == len(cloud.points)
    kf = tracker.keyframes()
    assert len(kf) >= 2 and kf.valid.all()
    tracker.reset()
    assert tracker.frame_count == 0 and len(tracker.trajectory()) == 0


def test_bad_input_raises_clear_errors() -> None:
    seq = rendered("room", 3, 207)
    tracker = ddso.Tracker(seq.camera)
    with pytest.raises(ddso.CalibrationError, match="calibrated for"):
        tracker.track(np.zeros((10, 10), np.uint8), 0.0)
    with pytest.raises(ddso.InvalidInput, match="grayscale"):
        tracker.track(np.zeros((seq.camera.height, seq.camera.width, 3), np.uint8), 0.0)
    with pytest.raises(ddso.InvalidInput, match="dtype"):
        tracker.track(np.zeros((seq.camera.height, seq.camera.width), np.int32), 0.0)
    img = seq.images[0].astype(np.float32)
    img[3, 3] = np.nan
    with pytest.raises(ddso.InvalidInput, match="NaN"):
        tracker.track(img, 0.0)
    tracker.track(seq.images[0], 1.0)
    with pytest.raises(ddso.InvalidInput, match="increase"):
        tracker.track(seq.images[1], 1.0)
    with pytest.raises(ddso.InvalidInput, match="prior"):
        bad = ddso.Tracker(seq.camera, prior=lambda a, b: np.eye(3))
        bad.track(seq.images[0], 0.0)
        bad.track(seq.images[1], 0.1)
