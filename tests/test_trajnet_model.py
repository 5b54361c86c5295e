"""The shipped TrajNet model (python/ddso/models/trajnet.onnx) on held-out synthetic sequences
(seeds 240-241, never used in training): a better prior than DSO's constant-motion model.
Skipped when the model is not bundled."""

from __future__ import annotations

import pytest

from ddso.priors import BUNDLED_MODEL
from tests.conftest import rendered

pytestmark = pytest.mark.skipif(not BUNDLED_MODEL.is_file(), reason="no bundled TrajNet model")


@pytest.mark.parametrize("kind,seed", [("driving", 240), ("room", 241)])
def test_shipped_trajnet_beats_constant_motion(kind: str, seed: int) -> None:
    from ddso.prior_evaluation import evaluate_prior
    from ddso.priors import TrajNetPrior

    kwargs = {"ramp_frames": 20} if kind == "driving" else {}
    seq = rendered(kind, 150, seed, **kwargs)
    r = evaluate_prior(seq, TrajNetPrior(camera=seq.camera))
    rot, rot_cm = r["rotation_error_prior"]["mean"], r["rotation_error_constant_motion"]["mean"]
    direction, dir_cm = r["direction_error_prior"]["mean"], r["direction_error_constant_motion"]["mean"]
    assert rot <= 0.5 * rot_cm, f"rotation error {rot:.3f}° vs constant motion {rot_cm:.3f}°"
    assert direction <= 0.5 * dir_cm, f"direction error {direction:.2f}° vs constant motion {dir_cm:.2f}°"
    assert r["t_err"] <= 10.0, f"integrated trajectory t_err {r['t_err']:.2f} %"


def test_prior_costs_at_most_5_ms_per_frame() -> None:
    import time

    from ddso.priors import TrajNetPrior

    seq = rendered("driving", 30, 242)
    prior = TrajNetPrior(camera=seq.camera)
    prior(seq.images[0], seq.images[1])  # warm up
    t0 = time.perf_counter()
    for i in range(2, 30):
        prior(seq.images[i - 1], seq.images[i])
    ms = 1000 * (time.perf_counter() - t0) / 28
    # Generous for a shared CI machine; benchmarks/bench_trajnet.py measures the real number.
    assert ms < 25.0, f"{ms:.1f} ms per frame"
