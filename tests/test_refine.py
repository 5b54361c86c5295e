"""The offline global refinement (Tracker.refine, ddso run --refine): every iteration lowers the
energy, the photometric energy ends lower than it started, the refined outputs are written
beside the online ones, frames without a calibrated vignette get one estimated from the map,
and misuse is a named error. Its accuracy on a loop is checked in
test_loops.py; its effect on whole sequences is a row of benchmarks/bench_loops.py."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ddso import CalibrationError, InvalidInput, Tracker, TrackerStateError
from ddso.evaluation import ape
from ddso.io import load_trajectory

from .conftest import rendered

#: A short drive (shared with test_loops.py's command-line test: rendered once).
DRIVE = dict(kind="driving", n_frames=40, seed=952, width=480, height=160)
#: A room orbit (seed reserved for this test) under the renderer's vignetting: 20 % darker at
#: the farthest corner, the camera response linear.
VIGNETTED = dict(kind="room", n_frames=150, seed=955, orbit=True, width=320, height=240, speed=0.6)


def test_refinement_lowers_the_energy_and_moves_every_frame_with_its_keyframe() -> None:
    seq = rendered(**DRIVE)
    tracker = Tracker(seq.camera, refinement=True)
    for frame in seq:
        tracker.track(frame.image, frame.timestamp)
    online = tracker.trajectory()
    refined = tracker.refine(iterations=15)
    assert refined.keyframe_count == len(tracker.keyframes()) and refined.point_count > 1000
    for before, after in refined.energies:
        assert after <= before
    assert all(b2 <= a1 * (1 + 1e-9) for (_, a1), (b2, _) in zip(refined.energies, refined.energies[1:]))
    assert refined.final_energy < refined.initial_energy and refined.reverted_segments == 0
    # The online estimates are untouched; the refined trajectory covers the same frames.
    np.testing.assert_array_equal(tracker.trajectory().poses, online.poses)
    assert np.array_equal(np.isnan(refined.trajectory.poses[:, 0, 0]), np.isnan(online.poses[:, 0, 0]))
    # Each frame keeps its pose relative to its keyframe, and a short drive stays about as
    # accurate (the refinement cannot remove drift that no observation contradicts).
    assert ape(refined.trajectory, seq.groundtruth)["rmse"] <= 1.5 * ape(online, seq.groundtruth)["rmse"] + 1e-3
    assert len(refined.point_cloud.points) >= refined.point_count


def test_the_vignetting_of_uncalibrated_frames_is_estimated_written_and_tracked_under(tmp_path) -> None:
    from ddso.runner import run_sequence

    seq = rendered(**VIGNETTED)
    truth = float(seq.vignette.min() / seq.vignette.max())
    first = run_sequence(seq, tmp_path / "raw", photometric=False, refine=True, plot=False, progress=False)
    refinement, metrics = first.run["refinement"], first.metrics
    # Estimated to a few per cent of the fall-off (0.809 for 0.800 here), and the refinement
    # under it more accurate than the online trajectory (0.0076 against 0.020).
    assert refinement["vignetting_at_corner"] is not None and abs(refinement["vignetting_at_corner"] - truth) < 0.04, (refinement, truth)
    assert metrics["refined"]["ape"]["rmse"] < 0.8 * metrics["ape"]["rmse"], metrics
    assert refinement["final_photometric_energy"] < refinement["initial_photometric_energy"] and refinement["reverted_segments"] == 0
    # A second run tracks under the estimate written by the first: as if calibrated. Its
    # vignette is not estimated again.
    estimated = tmp_path / "raw" / "vignette_estimated.png"
    second = run_sequence(seq, tmp_path / "second", photometric=False, vignette=estimated, refine=True, plot=False, progress=False)
    assert second.metrics["ape"]["rmse"] < 0.5 * metrics["ape"]["rmse"], (second.metrics["ape"], metrics["ape"])
    assert second.run["refinement"]["vignetting_at_corner"] is None and not (tmp_path / "second" / "vignette_estimated.png").exists()
    with pytest.raises(CalibrationError, match="vignette is 10×10"):
        run_sequence(seq, None, vignette=np.ones((10, 10), np.float32), max_frames=2, progress=False)


def test_refine_needs_the_images_and_checks_its_arguments() -> None:
    seq = rendered(**DRIVE)
    with pytest.raises(TrackerStateError, match="refinement=True"):
        Tracker(seq.camera).refine()
    with pytest.raises(InvalidInput, match="refinement"):
        Tracker(seq.camera, refinement="yes")  # type: ignore[arg-type]
    tracker = Tracker(seq.camera, refinement=True)
    assert tracker.settings.keep_keyframe_images
    with pytest.raises(InvalidInput, match="iterations"):
        tracker.refine(iterations=0)
    # Nothing tracked yet: nothing to refine, and that is not an error.
    empty = tracker.refine()
    assert empty.keyframe_count == 0 and len(empty.trajectory) == 0


def test_ddso_run_refine_writes_the_refined_outputs(tmp_path) -> None:
    from ddso.cli import main

    seq = rendered(**DRIVE)
    path = seq.write_kitti(tmp_path / "seq")
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--refine", "--no-progress", "--mapping", "sequential"]) == 0
    run = json.loads((out / "run.json").read_text())
    ref = run["refinement"]
    assert ref["final_photometric_energy"] < ref["initial_photometric_energy"]
    assert len(ref["energy_per_iteration"]) == ref["iterations"] >= 1
    assert run["settings"]["keep_keyframe_images"] is True
    online = load_trajectory(out / "trajectory.txt")
    refined = load_trajectory(out / "trajectory_refined.txt")
    assert len(refined) == len(online) and not np.allclose(refined.poses, online.poses)
    assert (out / "keyframes_refined.txt").stat().st_size > 0 and (out / "points_refined.ply").stat().st_size > 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert "ape" in metrics["refined"]
