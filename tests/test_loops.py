"""Loop closure (Tracker(loop_closure=True), ddso run --loops): the loops found on a rendered
room orbit are true and remove the drift, and the global refinement after them lowers it further; none is found where there is no revisit; bad
options are named errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ddso import InvalidInput, Settings, Tracker
from ddso.evaluation import ape

from .conftest import first_frames, rendered, shared_sequence

#: A room the camera circles 1.7 times (a lap is about 150 frames), reserved for this test.
ORBIT = dict(kind="room", n_frames=260, seed=951, orbit=True, width=320, height=240, speed=0.6)


def _street(n_frames: int = 120):
    """A street without a revisit (its first frames for the short tests: one rendering each)."""
    return first_frames(rendered(kind="driving", n_frames=120, seed=952, width=480, height=160), n_frames)


def _orbit():
    return rendered(**ORBIT)


def _track(seq, loops: bool, refinement: bool = False, mapping: str = "sequential") -> Tracker:
    # The raw images (vignetting not undone): the map's scale drifts around the room, the
    # drift a loop must remove.
    tracker = Tracker(seq.camera, loop_closure=loops, refinement=refinement, mapping=mapping)
    for frame in seq:
        tracker.track(frame.image, frame.timestamp)
    tracker.flush()
    return tracker


def _rotation_error_deg(loop, poses: np.ndarray) -> float:
    truth = np.linalg.inv(poses[loop.query_frame]) @ poses[loop.candidate_frame]
    s = loop.relative_pose
    r = s[:3, :3] / np.cbrt(np.linalg.det(s[:3, :3]))
    return float(np.degrees(np.arccos(np.clip((np.trace(r.T @ truth[:3, :3]) - 1) / 2, -1.0, 1.0))))


@pytest.mark.slow
def test_loops_on_an_orbit_are_true_and_remove_the_drift() -> None:
    seq = _orbit()
    online = _track(seq, False)
    closed = _track(seq, True, refinement=True)
    assert online.loops() == []
    loops = closed.loops()
    assert len(loops) >= 3, loops
    for loop in loops:
        # A revisit: the keyframes are a lap apart and the measured rotation is the true one
        # (within a degree: the photometric refinement of the loop measures it to 0.01-0.5°).
        assert loop.query_frame - loop.candidate_frame > 60
        assert _rotation_error_deg(loop, seq.poses) < 1.0, loop
        assert loop.inliers >= 30 and loop.photometric_ratio <= 0.5
    before = ape(online.trajectory(), seq.groundtruth)["rmse"]
    after = ape(closed.trajectory(), seq.groundtruth)["rmse"]
    assert after <= 0.5 * before, (before, after)
    # The point cloud follows the corrected keyframes: its points are closer to the truth than
    # online ones (measured 0.31 -> 0.11 m).
    assert _map_error(closed, seq) < 0.7 * _map_error(online, seq)
    # The global refinement after the loops (points are offered the keyframes across each
    # loop): lower photometric energy and a trajectory at least as good (measured 0.0133 ->
    # 0.0094).
    refined = closed.refine()
    assert refined.final_energy < 0.8 * refined.initial_energy
    assert ape(refined.trajectory, seq.groundtruth)["rmse"] <= after, (after, ape(refined.trajectory, seq.groundtruth))


@pytest.mark.slow
def test_loops_on_their_own_thread_with_concurrent_mapping() -> None:
    # Concurrent mapping closes loops on a thread of their own; `flush` waits for it, after
    # which the loops and the corrected trajectory are there as in sequential mapping.
    seq = _orbit()
    online = _track(seq, False)
    closed = _track(seq, True, mapping="concurrent")
    loops = closed.loops()
    assert len(loops) >= 3, loops
    assert all(_rotation_error_deg(loop, seq.poses) < 1.0 for loop in loops), loops
    before = ape(online.trajectory(), seq.groundtruth)["rmse"]
    after = ape(closed.trajectory(), seq.groundtruth)["rmse"]
    assert after <= 0.5 * before, (before, after)
    assert closed.stats()["seconds"]["loop_closure"] > 0.0


def _map_error(tracker: Tracker, seq) -> float:
    """Median distance of the map points from their true positions (from the renderer's depth
    at each point's host pixel), after the similarity that fits the trajectory to the truth.
    A least-squares fit of the points themselves is ruled by the farthest few (inverse depths
    near zero), which pull its scale to nothing: it measured 3.1 m online and with loops alike."""
    from ddso.evaluation import umeyama_alignment

    m = tracker.map_points(include_active=False)
    x, y = np.rint(m.pixel[:, 0]).astype(int), np.rint(m.pixel[:, 1]).astype(int)
    depth = seq.depths[m.host_frame, y, x].astype(np.float64)
    c = seq.camera
    rays = np.stack([(m.pixel[:, 0] - c.cx) / c.fx, (m.pixel[:, 1] - c.cy) / c.fy, np.ones(len(m))], 1)
    local = rays * depth[:, None]
    poses = seq.poses[m.host_frame]
    truth = np.einsum("nij,nj->ni", poses[:, :3, :3], local) + poses[:, :3, 3]
    traj = tracker.trajectory()
    fit = umeyama_alignment(traj.positions[traj.valid], seq.poses[traj.frame_indices[traj.valid]][:, :3, 3])
    placed = m.position @ fit[:3, :3].T + fit[:3, 3]
    return float(np.median(np.linalg.norm(placed - truth, axis=1)))


def test_no_loop_is_found_on_a_sequence_without_a_revisit() -> None:
    seq = _street()
    tracker = _track(seq, True)
    assert tracker.loops() == []
    assert tracker.stats()["seconds"]["loop_closure"] > 0.0


@pytest.mark.slow
def test_no_false_loop_on_the_shared_real_sequences() -> None:
    from ddso.datasets import open_sequence

    for name in ("kitti00-0000-0159", "7scenes-redkitchen-0000-0499"):
        seq = open_sequence(shared_sequence(name))
        tracker = Tracker(seq.camera, loop_closure=True, photometric=getattr(seq, "photometric", None))
        for frame in seq:
            tracker.track(frame.image, frame.timestamp)
        # Neither clip comes back to a place it saw: every loop would be false.
        assert tracker.loops() == [], name


def test_loop_options_are_checked() -> None:
    seq = _street(2)
    with pytest.raises(InvalidInput, match="loop_closure"):
        Tracker(seq.camera, loop_closure="yes")  # type: ignore[arg-type]
    with pytest.raises(InvalidInput, match="loop_min_inliers"):
        Tracker(seq.camera, settings={"loop_closure": True, "loop_min_inliers": 2})
    for shift in (-0.1, 1.5, float("nan")):
        with pytest.raises(InvalidInput, match="loop_place_min_shift"):
            Tracker(seq.camera, settings={"loop_closure": True, "loop_place_min_shift": shift})
    assert Tracker(seq.camera, loop_closure=True).settings.loop_closure
    assert not Settings().loop_closure


def test_ddso_run_loops_writes_the_loops(tmp_path) -> None:
    from ddso.cli import main

    seq = _street(40)
    path = seq.write_kitti(tmp_path / "seq")
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--loops", "--no-progress", "--mapping", "sequential"]) == 0
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["loops"] == [] and run["settings"]["loop_closure"] is True
    assert "loop_closure" in run["ms_per_stage"]
