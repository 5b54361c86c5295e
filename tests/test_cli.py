"""The ddso command line: run, demo, bench (eval has its own file). Seeds 230-239."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ddso.cli import main
from ddso.trajectory import Trajectory
from tests.conftest import rendered

RUN_KEYS = {"frames", "initialized_at_frame", "lost_events", "keyframes", "prior", "fps", "ms_per_stage"}


@pytest.fixture(scope="module")
def room_folder(tmp_path_factory):
    seq = rendered("room", 60, 230)
    return seq, seq.write_kitti(tmp_path_factory.mktemp("room") / "seq")


def test_run_writes_every_output(room_folder, tmp_path) -> None:
    seq, folder = room_folder
    out = tmp_path / "out"
    assert main(["run", str(folder), "--prior", "none", "--out", str(out), "--no-progress"]) == 0
    for name in ("trajectory.txt", "keyframes.txt", "points.ply", "run.json", "metrics.json", "trajectory.png", "log.txt"):
        assert (out / name).is_file(), name
    run = json.loads((out / "run.json").read_text())
    assert RUN_KEYS <= set(run)
    assert run["frames"] == 60 and run["prior"] == "none"
    assert run["mapping"] == "concurrent"  # the default of ddso run; the mapping thread was flushed
    assert run["keyframes"] == len(Trajectory.load(out / "keyframes.txt"))
    assert run["initialized_at_frame"] is not None and run["initialized_at_frame"] < 20
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"t_err", "r_err", "ape", "rpe", "icd"} <= set(metrics)
    assert metrics["ape"]["rmse"] < 0.02 * seq.groundtruth.path_length()
    traj = Trajectory.load(out / "trajectory.txt")
    assert len(traj) == run["frames_with_pose"]
    log = [line for line in (out / "log.txt").read_text().splitlines() if not line.startswith("#")]
    assert len(log) == 60


def test_run_kitti_format_has_one_row_per_input_frame(room_folder, tmp_path) -> None:
    _, folder = room_folder
    out = tmp_path / "out"
    main(["run", str(folder), "--prior", "constant-motion", "--out", str(out), "--format", "kitti",
          "--max-frames", "30", "--set", "active_points=1500", "--mapping", "sequential", "--no-progress"])
    rows = np.loadtxt(out / "trajectory.txt")
    assert rows.shape == (30, 12)
    run = json.loads((out / "run.json").read_text())
    assert run["prior"] == "constant-motion" and run["settings"]["active_points"] == 1500
    assert run["mapping"] == "sequential"


def test_run_reports_bad_input_cleanly(tmp_path, capsys) -> None:
    assert main(["run", str(tmp_path / "missing"), "--prior", "none", "--out", str(tmp_path / "o")]) == 1
    assert "not found" in capsys.readouterr().err
    assert main(["run", str(tmp_path), "--prior", "none", "--out", str(tmp_path / "o"), "--set", "bogus"]) == 1


def test_bench_writes_the_papers_tables(room_folder, tmp_path, capsys) -> None:
    from tests.test_priors import _mean_model

    _, folder = room_folder
    model = _mean_model(tmp_path / "mean.onnx")
    out = tmp_path / "bench"
    assert main(["bench", str(folder), "--model", str(model), "--max-frames", "40", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "Table III" in text and "Table IV" in text and "TrajNet t_err" in text
    results = json.loads((out / "bench.json").read_text())
    methods = [r["method"] for r in results[0]["rows"]]
    assert methods == ["DSO", "DDSO", "TrajNet"]
    assert (out / "bench.md").is_file()


def test_demo_runs_and_compares(tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "| DSO |" in text
    for name in ("comparison.md", "trajectories.png", "error_over_time.png", "point_cloud.png"):
        assert (out / name).is_file(), name
