"""The ``ddso eval`` command."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ddso.cli import format_table, main
from ddso.evaluation import evaluate
from ddso.io import load_trajectory, save_trajectory
from ddso.trajectory import Trajectory

SHARED = Path(__file__).parents[1] / ".." / "shared" / "data"


def drive(n: int = 300, seed: int | None = None) -> Trajectory:
    """A 150 m drive: straight, then a left turn, with timestamps at 10 Hz."""
    heading = np.clip((np.arange(n) - 150) / 100, 0, 1) * np.pi / 2
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(np.outer(-heading, [0, 1, 0])).as_matrix()
    forward = poses[:, :3, 2] * 0.5  # 0.5 m per frame along the optical axis
    poses[:, :3, 3] = np.cumsum(forward, axis=0) - forward[0]
    if seed is not None:
        rng = np.random.default_rng(seed)
        poses[:, :3, 3] += rng.normal(scale=0.05, size=(n, 3))
    return Trajectory(np.arange(n) * 0.1, poses)


@pytest.fixture
def files(tmp_path):
    gt = drive()
    est = drive(seed=1)
    est = est.transformed(np.diag([0.2, 0.2, 0.2, 1.0]))  # monocular: arbitrary scale
    est.poses[:3] = np.nan  # not yet initialized
    save_trajectory(gt, tmp_path / "gt.txt", "tum")
    save_trajectory(est, tmp_path / "est.txt", "tum")
    save_trajectory(est, tmp_path / "est_kitti.txt", "kitti")
    (tmp_path / "times.txt").write_text("".join(f"{t!r}\n" for t in gt.timestamps.tolist()))
    return tmp_path


def test_eval_prints_tables_and_writes_json_and_plot(files, capsys):
    out = files / "metrics.json"
    plot = files / "traj.png"
    code = main(["eval", str(files / "est.txt"), str(files / "gt.txt"), "--json", str(out), "--plot", str(plot)])
    assert code == 0
    text = capsys.readouterr().out
    assert "297 frames compared" in text and "Sim(3) alignment" in text
    assert "t_err" in text and "r_err" in text and "length [m]" in text
    assert "APE [m]" in text and "RPE [m]" in text
    for stat in ("max", "mean", "median", "min", "rmse", "std", "sse"):
        assert any(line.split()[:1] == [stat] for line in text.splitlines()), stat
    data = json.loads(out.read_text())
    expected = evaluate(load_trajectory(files / "est.txt"), load_trajectory(files / "gt.txt"))
    assert data["t_err"] == pytest.approx(expected["t_err"])
    assert data["ape"]["rmse"] == pytest.approx(expected["ape"]["rmse"])
    assert data["alignment_scale"] == pytest.approx(5.0, rel=0.01)
    assert data["estimate"].endswith("est.txt")
    assert f"{data['t_err']:.4f} %" in text
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_kitti_format_with_timestamps(files, capsys):
    # A KITTI-format estimate paired with a TUM ground truth: by frame index without times.txt,
    # by timestamp with it; the same numbers either way.
    assert main(["eval", str(files / "est_kitti.txt"), str(files / "gt.txt"), "--json", str(files / "a.json")]) == 0
    assert main(["eval", str(files / "est_kitti.txt"), str(files / "gt.txt"), "--timestamps", str(files / "times.txt"),
                 "--json", str(files / "b.json")]) == 0
    a, b = (json.loads((files / n).read_text()) for n in ("a.json", "b.json"))
    assert a["association"] == "index" and b["association"] == "timestamp"
    assert a["frames_compared"] == b["frames_compared"] == 297
    assert a["ape"]["rmse"] == pytest.approx(b["ape"]["rmse"], rel=1e-12)
    assert main(["eval", str(files / "est.txt"), str(files / "gt.txt"), "--align", "none", "--format-est", "tum",
                 "--json", str(files / "c.json")]) == 0
    c = json.loads((files / "c.json").read_text())
    assert c["alignment_scale"] == 1.0 and c["ape"]["rmse"] > b["ape"]["rmse"]
    capsys.readouterr()


def test_eval_errors_and_help(files, capsys):
    assert main(["eval", str(files / "missing.txt"), str(files / "gt.txt")]) == 1
    assert "missing.txt" in capsys.readouterr().err
    (files / "bad.txt").write_text("1 2 3\n")
    assert main(["eval", str(files / "bad.txt"), str(files / "gt.txt")]) == 1
    assert "3 columns" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", str(files / "est.txt"), str(files / "gt.txt"), "--align", "sim4"])
    assert exit_info.value.code == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", "--help"])
    assert exit_info.value.code == 0
    help_text = capsys.readouterr().out
    for option in ("--align", "--format-est", "--format-gt", "--timestamps", "--json", "--plot"):
        assert option in help_text
    assert "sim3 = rotation, translation and scale" in help_text
    assert main([]) == 2  # no subcommand: help, usage status
    assert "eval" in capsys.readouterr().out


def test_short_sequence_is_labelled(tmp_path, capsys):
    gt = drive(60)  # 30 m
    save_trajectory(gt, tmp_path / "gt.txt")
    save_trajectory(gt.transformed(np.diag([3.0, 3.0, 3.0, 1.0])), tmp_path / "est.txt")
    assert main(["eval", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt")]) == 0
    assert "path only 29.5 m long: segments of 0.1..0.8" in capsys.readouterr().out


def test_format_table_aligns_columns():
    text = format_table(["", "a", "bb"], [["max", 1.5, None], ["median", 0.25, 12345.678]])
    lines = text.splitlines()
    assert len({len(line) for line in lines}) == 1  # every row as wide
    assert lines[1].split() == ["max", "1.5", "-"]
    assert lines[2].split() == ["median", "0.25", "12345.7"]


def test_console_script_against_a_dataset_folder(tmp_path):
    """``ddso eval EST DATASET_DIR`` in a subprocess, with the real KITTI 00 ground truth."""
    seq = SHARED / "kitti00-0000-0159"
    if not seq.is_dir():
        pytest.skip("shared data kitti00-0000-0159 not present")
    est = load_trajectory(seq / "groundtruth_tum.txt").transformed(np.diag([0.5, 0.5, 0.5, 1.0]))
    save_trajectory(est, tmp_path / "est.txt")
    exe = shutil.which("ddso")
    cmd = [exe] if exe else [sys.executable, "-m", "ddso.cli"]
    proc = subprocess.run([*cmd, "eval", str(tmp_path / "est.txt"), str(seq), "--json", str(tmp_path / "m.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "m.json").read_text())
    assert data["frames_compared"] == 160
    assert data["alignment_scale"] == pytest.approx(2.0, rel=1e-6)
    assert data["kitti"]["lengths_source"] == "kitti" and data["kitti"]["per_length"][0]["segments"] == 2
    assert data["t_err"] == pytest.approx(0, abs=1e-3) and data["ape"]["rmse"] < 1e-5
    assert "t_err" in proc.stdout


def test_plot_trajectories_formats_and_gaps(tmp_path):
    from ddso.errors import InvalidInput
    from ddso.plot import plot_trajectories

    gt = drive(100)
    est = drive(100, seed=2)
    est.poses[40:50] = np.nan  # a tracking gap
    plot_trajectories({"DSO": est, "never initialized": Trajectory(gt.timestamps, np.full((100, 4, 4), np.nan))},
                      gt, tmp_path / "top.svg", title="top view")
    svg = (tmp_path / "top.svg").read_text()
    assert "<svg" in svg and "DSO" in svg and "top view" in svg
    plot_trajectories({"DSO": est}, None, tmp_path / "xy.png", plane="xy")
    assert (tmp_path / "xy.png").stat().st_size > 1000
    with pytest.raises(InvalidInput):
        plot_trajectories({}, gt, tmp_path / "bad.png", plane="xw")
