"""DDSO: pose priors in initialization and tracking, scale bridging, the prior chain.

The mechanism is tested with an *oracle* prior (ground-truth relative poses in an unknown
translation unit, optionally with rotation noise), so that these tests do not depend on how
well the shipped TrajNet was trained; tests of the shipped model are in test_trajnet_model.py.
Seeds 210-219 are reserved for this file.
"""

from __future__ import annotations

import numpy as np
import pytest

import ddso
from ddso.evaluation import evaluate
from tests.conftest import first_frames, rendered, shared_sequence


def hard_start(frames: int = 80):
    """A winding road right away, fast driving, camera shake and an exposure jump at frame 4.
    One rendering (of 80 frames, once per test process) serves every test: rendering costs more
    than tracking."""
    seq = rendered(
        "driving", 80, 210, winding=True, turn_angle_deg=100.0, speed=14.0, jitter_deg=1.0,
        exposure_jumps=((4, 1.6),), width=512, height=160,
    )
    return first_frames(seq, frames)


class OraclePrior:
    """Ground-truth T_{t,t-1} with the translation in another unit (×unit) and optional
    rotation noise (degrees, per frame)."""

    def __init__(self, poses: np.ndarray, unit: float = 3.0, rotation_noise: float = 0.0, seed: int = 0) -> None:
        self.poses = poses
        self.unit = unit
        self.noise = rotation_noise
        self.rng = np.random.default_rng(seed)
        self.i = 0
        self.observed: list[np.ndarray] = []

    def __call__(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        self.i += 1
        t = np.linalg.inv(self.poses[self.i]) @ self.poses[self.i - 1]
        if self.noise > 0:
            axis = self.rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            angle = np.radians(self.noise) * self.rng.normal()
            k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            t[:3, :3] = (np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k) @ t[:3, :3]
        t[:3, 3] *= self.unit
        return t

    def observe(self, motion: np.ndarray) -> None:
        self.observed.append(motion)


def run(seq, prior=None) -> ddso.Tracker:
    tracker = ddso.Tracker(seq.camera, prior=prior)
    for f in seq:
        tracker.track(f.image, f.timestamp)
    return tracker


def test_prior_speeds_up_initialization_and_keeps_accuracy() -> None:
    seq = hard_start()
    dso = run(seq)
    oracle = OraclePrior(seq.poses)
    ddso_ = run(seq, oracle)
    assert ddso_.initialized_at_frame is not None and ddso_.initialized_at_frame < 20
    assert ddso_.lost_events == 0
    traj = ddso_.trajectory()
    res = evaluate(traj, seq.groundtruth, align="sim3")
    length = seq.groundtruth.path_length()
    assert res["ape"]["rmse"] < 0.01 * length
    # The tracked motions were fed back to the prior (observe), one per frame after the first
    # with a pose.
    assert len(oracle.observed) >= len(seq) - ddso_.initialized_at_frame - 1
    # Every frame has a pose: frames consumed by the initializer get its (prior-seeded)
    # estimates and are marked "initializing".
    assert traj.valid.all(), f"{(~traj.valid).sum()} frames without a pose"
    assert traj.status[0] == "initializing"
    dso_res = evaluate(dso.trajectory(), seq.groundtruth, align="sim3")
    assert res["ape"]["rmse"] <= dso_res["ape"]["rmse"] * 1.05 + 0.02


@pytest.mark.parametrize("unit", [0.02, 40.0])
def test_scale_bridging_makes_the_prior_unit_irrelevant(unit: float) -> None:
    seq = hard_start(60)
    tracker = run(seq, OraclePrior(seq.poses, unit=unit))
    assert tracker.lost_events == 0 and tracker.initialized_at_frame is not None
    res = evaluate(tracker.trajectory(), seq.groundtruth, align="sim3")
    assert res["ape"]["rmse"] < 0.01 * seq.groundtruth.path_length()


def test_noisy_prior_is_refined_by_tracking() -> None:
    seq = hard_start(60)
    tracker = run(seq, OraclePrior(seq.poses, rotation_noise=0.3, seed=1))
    assert tracker.lost_events == 0
    res = evaluate(tracker.trajectory(), seq.groundtruth, align="sim3")
    assert res["ape"]["rmse"] < 0.02 * seq.groundtruth.path_length()


class WrongPrior:
    """A confidently wrong prior: random rotations of a few degrees, random translation
    directions — what a pose network outside its training domain might say."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        axis = self.rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(3.0)
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        t = np.eye(4)
        t[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
        t[:3, 3] = self.rng.normal(size=3)
        return t


def test_a_wrong_prior_does_no_harm() -> None:
    # The initializer and the tracker also try DSO's own starts and keep the better result, so a
    # wrong prior costs time, not the trajectory.
    seq = hard_start(60)
    dso = run(seq)
    wrong = run(seq, WrongPrior(seed=3))
    assert wrong.lost_events == 0 and wrong.initialized_at_frame is not None
    assert wrong.initialized_at_frame <= max(dso.initialized_at_frame or 0, 20)
    res = evaluate(wrong.trajectory(), seq.groundtruth, align="sim3")
    dso_res = evaluate(dso.trajectory(), seq.groundtruth, align="sim3")
    assert res["ape"]["rmse"] <= 1.5 * dso_res["ape"]["rmse"] + 0.005 * seq.groundtruth.path_length()


def test_any_callable_is_a_prior_and_none_means_no_opinion() -> None:
    seq = rendered("room", 30, 213)
    calls = []

    def shrug(previous: np.ndarray, current: np.ndarray) -> None:
        calls.append(previous.shape)
        return None

    a = run(seq, shrug)
    b = run(seq)
    assert len(calls) == 29
    # No opinion at all is exactly plain DSO.
    np.testing.assert_array_equal(a.trajectory().poses, b.trajectory().poses)


def test_constant_motion_prior_follows_the_tracker() -> None:
    from ddso.priors import ConstantMotion

    seq = rendered("room", 40, 214)
    prior = ConstantMotion()
    tracker = run(seq, prior)
    assert tracker.lost_events == 0
    last = prior(seq.images[-2], seq.images[-1])
    # It holds the motion the tracker reported for the last frame, T_{t,t-1} = T_{t,w} T_{t-1,w}^-1.
    results = tracker.results()
    tracked = np.linalg.inv(results[-1].pose) @ results[-2].pose
    np.testing.assert_allclose(last, tracked, atol=1e-12)
    # And it is a real motion, close to the true one up to the map's scale.
    gt = seq.groundtruth.poses
    true = np.linalg.inv(gt[-1]) @ gt[-2]
    angle = np.degrees(np.arccos(np.clip((np.trace(last[:3, :3].T @ true[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 0.1, f"rotation differs from the true motion by {angle:.3f}°"
    cos = last[:3, 3] @ true[:3, 3] / (np.linalg.norm(last[:3, 3]) * np.linalg.norm(true[:3, 3]))
    assert cos > 0.95, f"translation direction cosine {cos:.3f}"


@pytest.mark.slow
def test_a_wrong_start_on_real_frames_is_refused() -> None:
    """KITTI 00 frames 110-159 from scratch, plain mode: the initializer's depths and
    translation run away together two frames after the snap (translational flow 17 -> 136 ->
    520 px) and the map it made was wrong (13 % of the path). The flow-growth test puts that
    start in doubt and initializes again, which gives a right map. (Since the initializer
    second-guesses its translation direction, the map it makes at frame 18 of this clip, in a
    turn, breaks down two keyframes later and the next attempt makes the map at frame 26: the
    start stays right, later.)"""
    from ddso.datasets import open_sequence

    seq = open_sequence(shared_sequence("kitti00-0000-0159"))
    frames = [seq[i] for i in range(110, 160)]
    gt = seq.groundtruth.subset(np.arange(110, 160))

    def clip_ape(settings: dict | None) -> tuple[float, int | None]:
        tracker = ddso.Tracker(seq.camera, settings=settings)
        for f in frames:
            tracker.track(f.image, f.timestamp)
        traj = tracker.trajectory()
        res = evaluate(traj.subset(traj.valid), gt, align="sim3")
        return 100.0 * res["ape"]["rmse"] / gt.path_length(), tracker.initialized_at_frame

    ape, init = clip_ape(None)
    assert ape < 1.0 and init is not None and init < 30, (ape, init)
    fooled, _ = clip_ape({"init_max_flow_jump": 1e9})
    assert fooled > 5.0, f"without the test the start is no longer wrong ({fooled:.2f} %): the case needs rebuilding"


@pytest.mark.slow
def test_a_wrong_translation_direction_at_the_start_is_corrected() -> None:
    """7-Scenes redkitchen frames 40-139 from scratch, plain mode: over the first seven frames
    the camera mostly turns, and the initializer's alignment, carried from frame to frame,
    settles 62° off the true translation direction with a 2.8° rotation error that compensates
    it. The map it makes is self-consistent, so every later pose inherits the error: the camera
    pitches away from the truth by 38° over the clip while the positions stay plausible. The
    second guess at completion (fresh alignments along other directions, checked on the kept
    frames) finds the right direction."""
    from ddso.datasets import open_sequence

    seq = open_sequence(shared_sequence("7scenes-redkitchen-0000-0499"))
    frames = [seq[i] for i in range(40, 140)]
    truth = seq.groundtruth.poses[40:140]

    def drift(settings: dict | None) -> float:
        tracker = ddso.Tracker(seq.camera, settings=settings)
        for f in frames:
            tracker.track(f.image, f.timestamp)
        poses, a = tracker.trajectory().poses, tracker.initialized_at_frame
        assert a is not None and a < 20
        worst = 0.0
        for k in range(a, len(frames)):
            d = (poses[a][:3, :3].T @ poses[k][:3, :3]).T @ (truth[a][:3, :3].T @ truth[k][:3, :3])
            worst = max(worst, float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1)))))
        return worst

    corrected = drift(None)
    assert corrected < 6.0, f"rotation drift {corrected:.1f}° over the clip"
    carried = drift({"init_direction_starts": False})
    assert carried > 20.0, f"without the second guess the start is no longer wrong ({carried:.1f}°): the case needs rebuilding"


@pytest.mark.slow
def test_a_tie_between_two_translation_directions_waits_for_the_next_frame() -> None:
    """7-Scenes redkitchen from frame 0, plain mode, with the map due four frames after the snap
    (frame 17; the default is five): there the second guess finds a direction 32° from the true
    one and one 112° off that explain the frame within 0.2 % of each other, and the wrong one is
    lower. The initializer takes such a tie as doubt and goes on; a frame later the right
    direction wins clearly. Made at frame 17 anyway, the map turns the camera away from the
    truth by 40° over 120 frames."""
    from ddso.datasets import open_sequence

    seq = open_sequence(shared_sequence("7scenes-redkitchen-0000-0499"))
    truth = seq.groundtruth.poses

    def start(settings: dict) -> tuple[int, float]:
        tracker = ddso.Tracker(seq.camera, settings={"init_frames_after_snap": 4, **settings})
        for i in range(120):
            tracker.track(seq[i].image, seq[i].timestamp)
        poses, a = tracker.trajectory().poses, tracker.initialized_at_frame
        assert a is not None
        worst = 0.0
        for k in range(a, 120):
            d = (poses[a][:3, :3].T @ poses[k][:3, :3]).T @ (truth[a][:3, :3].T @ truth[k][:3, :3])
            worst = max(worst, float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1)))))
        return a, worst

    frame, drift = start({})
    assert frame <= 18 and drift < 8.0, (frame, drift)  # measured 18, 3.6°
    hasty_frame, hasty_drift = start({"init_direction_max_deferrals": 0})
    assert hasty_frame < frame and hasty_drift > 20.0, f"not waiting no longer goes wrong ({hasty_frame}, {hasty_drift:.1f}°): the case needs rebuilding"


@pytest.mark.slow
def test_dark_real_frames_start_right() -> None:
    """7-Scenes redkitchen from frames 0, 4 and 8 (100 frames each) at 25 % and 30 % of their
    brightness, rounded to 8 bits, plain mode. The photometric thresholds are absolute grey
    levels: at that contrast the initializer settled 60-100° off the true translation direction
    on half the starts and the camera then turned away from the truth by up to 25° (measured
    6.4-24.5°, mean 15.9°). Brightened (with the gain passed on as exposure) every start
    drifts as little as at full brightness (measured 2.0-6.8°, mean 3.3°; full brightness
    2.2-2.8°)."""
    from ddso.datasets import open_sequence

    seq = open_sequence(shared_sequence("7scenes-redkitchen-0000-0499"))
    truth = seq.groundtruth.poses

    def drift(start: int, brightness: float, settings: dict | None) -> float:
        tracker = ddso.Tracker(seq.camera, settings=settings)
        for i in range(start, start + 100):
            tracker.track(np.round(seq[i].image.astype(np.float32) * brightness).astype(np.uint8), seq[i].timestamp)
        poses, a = tracker.trajectory().poses, tracker.initialized_at_frame
        assert a is not None and a < 30
        t = truth[start:start + 100]
        worst = 0.0
        for k in range(a, 100):
            d = (poses[a][:3, :3].T @ poses[k][:3, :3]).T @ (t[a][:3, :3].T @ t[k][:3, :3])
            worst = max(worst, float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1)))))
        return worst

    cases = [(s, b) for b in (0.25, 0.3) for s in (0, 4, 8)]
    brightened = [drift(s, b, None) for s, b in cases]
    assert max(brightened) < 10.0 and np.mean(brightened) < 5.0, brightened
    unlit = [drift(s, b, {"dark_frame_threshold": 0}) for s, b in cases]
    assert np.mean(unlit) > 10.0, f"without the gain the dark starts are no longer wrong ({unlit}): the case needs rebuilding"
