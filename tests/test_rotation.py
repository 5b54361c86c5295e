"""A camera that mostly turns on the spot (issue 13, item 4): too little parallax for a map, yet
every frame gets a rotation-correct pose (the core's rotation-only alignment), none is lost, and
no map is made from parallax that a rotation alone explains.

The rooms are rendered at seeds used nowhere else: 0.3, 0.7 and 0.2 mm per frame of translation
against 2°, 3° and 1.5° of rotation per frame at 30 Hz."""

from __future__ import annotations

import numpy as np
import pytest

import ddso
from ddso.evaluation import evaluate, rpe
from ddso.priors import TrajNetPrior
from tests.conftest import rendered

ROOMS = {
    991: dict(speed=0.01, rotation_speed=60.0, n_frames=200),
    992: dict(speed=0.02, rotation_speed=90.0, n_frames=200),
    993: dict(speed=0.005, rotation_speed=45.0, n_frames=200),
}


@pytest.mark.slow
# In TrajNet mode the prior's translation once let the initializer triangulate a map from the
# few centimetres moved by frame 53 (room 992: lost, 38° wrong) or 82 (room 993: 1.1° wrong per
# 10 frames), after the camera had turned its first frame mostly out of view.
@pytest.mark.parametrize(("seed", "mode"), [(991, "plain"), (991, "trajnet"), (992, "trajnet"), (993, "plain"), (993, "trajnet")])
def test_a_camera_turning_on_the_spot_keeps_rotation_correct_poses(seed: int, mode: str) -> None:
    spec = dict(ROOMS[seed])
    seq = rendered("room", spec.pop("n_frames"), seed, **spec)
    prior = TrajNetPrior() if mode == "trajnet" else None
    tracker = ddso.Tracker(seq.camera, prior=prior, mapping="sequential")
    for image, stamp in zip(seq.images, seq.timestamps):
        tracker.track(image, stamp)
    trajectory = tracker.trajectory()
    assert tracker.lost_events == 0
    assert trajectory.valid.all(), f"{int((~trajectory.valid).sum())} frames without a pose"
    # Rotation error per 10 frames, which needs no alignment (translations may all be zero).
    error = rpe(trajectory, seq.groundtruth, "none", delta=10, pose_relation="rotation_angle_deg")
    assert error["rmse"] <= 1.0, f"rotation RPE {error['rmse']:.3f}° per 10 frames"
    # Without the rotation-only poses these frames had none, and a map made from the first
    # frames' "parallax" was wrong and lost.


def test_rotation_only_poses_can_be_switched_off() -> None:
    seq = rendered("room", 30, 993, speed=0.005, rotation_speed=45.0)
    on = ddso.Tracker(seq.camera, mapping="sequential")
    off = ddso.Tracker(seq.camera, mapping="sequential", settings={"rotation_only_max_rmse": 0.0})
    for image, stamp in zip(seq.images, seq.timestamps):
        on.track(image, stamp)
        off.track(image, stamp)
    assert on.initialized_at_frame is None and off.initialized_at_frame is None
    assert on.trajectory().valid.all()
    assert not off.trajectory().valid.any()
    # The rotation-only poses turn like the camera and stay where it stands.
    poses = np.asarray(on.trajectory().poses)
    assert np.allclose(poses[:, :3, 3], poses[0, :3, 3])
    error = rpe(on.trajectory(), seq.groundtruth, "none", delta=1, pose_relation="rotation_angle_deg")
    assert error["max"] < 0.1


#: Hand-held and walking: 2 cm per frame, turning at 60°/s (2-3° per frame at 30 Hz). Seeds used
#: nowhere else.
WALKING_ROOMS = (994, 995, 996)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [pytest.param(s, marks=pytest.mark.xfail(reason="a wrong map made at frame 8 with or without the turned start (12-16 % of the path): open", strict=False)) if s == 995 else s for s in WALKING_ROOMS])
def test_a_camera_turning_fast_while_walking_gets_an_early_right_map(seed: int) -> None:
    # DSO's initializer starts each frame from the last frame's pose; 2-3° behind, it took part
    # of the rotation for translation and the flow-growth test refused the start again and
    # again (rooms like these got their maps at frame 20-64, one lost). The last pose turned by
    # the last rotation is a second start with `init_velocity_start_deg` (off by default).
    seq = rendered("room", 100, seed, rotation_speed=60.0)
    tracker = ddso.Tracker(seq.camera, mapping="sequential", settings={"init_velocity_start_deg": 1.0})
    for image, stamp in zip(seq.images, seq.timestamps):
        tracker.track(image, stamp)
    trajectory = tracker.trajectory()
    assert tracker.lost_events == 0
    assert tracker.initialized_at_frame is not None and tracker.initialized_at_frame <= 30, f"map at {tracker.initialized_at_frame}"
    valid = trajectory.subset(trajectory.valid)
    gt = seq.groundtruth.subset(np.flatnonzero(trajectory.valid))
    ape = evaluate(valid, gt, align="sim3")["ape"]["rmse"]
    assert ape <= 0.015 * seq.groundtruth.path_length(), f"APE {ape:.4f} m over a {seq.groundtruth.path_length():.2f} m path"
    error = rpe(trajectory, seq.groundtruth, "none", delta=10, pose_relation="rotation_angle_deg")
    assert error["rmse"] <= 1.0, f"rotation RPE {error['rmse']:.3f}° per 10 frames"
