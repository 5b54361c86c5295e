"""The shipped TrajNet model (python/ddso/models/trajnet.onnx) on held-out synthetic sequences
(seeds 240-242, never used in training). Skipped when the model is not bundled.

These are regression bounds for the model as shipped (14k iterations on a 2-core CPU; it gives
direction 1.15°, t_err 3.8 % on street 240 and 0.44× the no-motion rotation error in room 241),
not the issue's target of half the constant-motion model's errors, which it does not reach yet:
benchmarks/eval_trajnet.py prints the full comparison. They check that it has learned what a
prior needs — the direction of travel when driving, an integrated trajectory with a bounded drift,
rotations better than no motion at all in a hand-held room — and that it stays cheap.
"""

from __future__ import annotations

import pytest

from ddso.priors import BUNDLED_MODEL
from tests.conftest import first_frames, rendered

pytestmark = pytest.mark.skipif(not BUNDLED_MODEL.is_file(), reason="no bundled TrajNet model")


def _evaluate(kind: str, seed: int) -> dict:
    from ddso.prior_evaluation import evaluate_prior
    from ddso.priors import TrajNetPrior

    kwargs = {"ramp_frames": 20} if kind == "driving" else {}
    seq = rendered(kind, 150, seed, **kwargs)
    return evaluate_prior(seq, TrajNetPrior(camera=seq.camera))


def test_shipped_trajnet_knows_the_direction_of_travel() -> None:
    r = _evaluate("driving", 240)
    direction = r["direction_error_prior"]["mean"]
    assert direction <= 2.5, f"translation-direction error {direction:.2f}°"
    assert r["t_err"] <= 10.0, f"integrated trajectory t_err {r['t_err']:.2f} %"


def test_shipped_trajnet_rotations_beat_no_motion_in_a_room() -> None:
    r = _evaluate("room", 241)
    rot, rot_0 = r["rotation_error_prior"]["mean"], r["rotation_error_no_motion"]["mean"]
    assert rot <= 0.6 * rot_0, f"rotation error {rot:.3f}° vs {rot_0:.3f}° without a prior"


def test_prior_runs_one_warp_and_one_inference_per_frame(monkeypatch) -> None:
    """What keeps the prior cheap: a tracker's consecutive calls reuse the previous frame's
    canonical image and the loaded session (benchmarks/bench_trajnet.py measures the time)."""
    import ddso
    from ddso.priors import TrajNetPrior

    seq = first_frames(rendered("driving", 150, 240, ramp_frames=20), 12)  # the direction test's drive
    prior = TrajNetPrior(camera=seq.camera)
    warps, runs = [], []
    bound = {}

    def counting(tracker_prior):
        warp, session = tracker_prior.preprocess, tracker_prior._session

        class Session:
            def run(self, *a, **k):
                runs.append(1)
                return session.run(*a, **k)

        monkeypatch.setattr(tracker_prior, "preprocess", lambda im: warps.append(1) or warp(im))
        monkeypatch.setattr(tracker_prior, "_session", Session())
        return tracker_prior

    monkeypatch.setattr(TrajNetPrior, "for_camera", lambda self, camera, f=TrajNetPrior.for_camera: bound.setdefault("p", counting(f(self, camera))))
    tracker = ddso.Tracker(seq.camera, prior=prior)
    for frame in seq:
        tracker.track(frame.image, frame.timestamp)
    assert len(runs) == len(seq) - 1
    assert len(warps) == len(seq), "each frame is warped to the canonical camera once"


def test_ddso_with_the_shipped_trajnet_on_a_hard_start() -> None:
    import ddso
    from ddso.evaluation import evaluate
    from ddso.priors import TrajNetPrior

    # A turn right away, fast driving, shake and an exposure jump during initialization.
    seq = rendered(
        "driving", 80, 243, winding=True, turn_angle_deg=90.0, speed=13.0, jitter_deg=0.8,
        exposure_jumps=((3, 1.5),), width=512, height=160,
    )
    tracker = ddso.Tracker(seq.camera, prior=TrajNetPrior(camera=seq.camera))
    for f in seq:
        tracker.track(f.image, f.timestamp)
    assert tracker.initialized_at_frame is not None and tracker.initialized_at_frame < 20
    assert tracker.lost_events == 0
    res = evaluate(tracker.trajectory(), seq.groundtruth, align="sim3")
    assert res["ape"]["rmse"] < 0.01 * seq.groundtruth.path_length()
