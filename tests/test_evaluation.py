"""Metrics: Umeyama alignment, KITTI t_err/r_err, APE/RPE through evo (and against evo_ape), ICD."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ddso.errors import InvalidInput
from ddso.evaluation import (
    KITTI_LENGTHS,
    align,
    ape,
    associate,
    evaluate,
    icd,
    initialization_frame,
    kitti_odometry_error,
    rpe,
    umeyama_alignment,
)
from ddso.io import load_trajectory, save_trajectory
from ddso.trajectory import Trajectory


def similarity(scale: float, rotvec, translation) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = scale * Rotation.from_rotvec(rotvec).as_matrix()
    t[:3, 3] = translation
    return t


def straight_line(n: int, step: float = 1.0) -> Trajectory:
    """Driving forward along z (the camera's optical axis), 1 m per frame, 10 Hz."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * step
    return Trajectory(np.arange(n) * 0.1, poses)


def circle(n: int, radius: float, seed: int | None = None) -> Trajectory:
    """Driving around a circle in the x-z plane, looking along the direction of travel."""
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = radius * (1 - np.cos(angle))
    poses[:, 2, 3] = radius * np.sin(angle)
    poses[:, 1, 3] = 0.3 * np.sin(3 * angle)  # not planar, so the Umeyama fit is well posed
    poses[:, :3, :3] = Rotation.from_rotvec(np.outer(angle, [0, 1, 0])).as_matrix()
    traj = Trajectory(1000.0 + np.arange(n) * 0.1, poses)
    if seed is not None:
        rng = np.random.default_rng(seed)
        traj.poses[:, :3, 3] += rng.normal(scale=0.2, size=(n, 3))
        traj.poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.01, size=(n, 3))).as_matrix() @ traj.poses[:, :3, :3]
    return traj


def kitti_expected(n: int, lengths, per_segment, step: int = 10) -> tuple[float, list[int]]:
    """Mean of ``per_segment(L, frames)`` over the segments the devkit finds on a straight 1 m/frame
    path: a segment of length L starting at f ends at the first frame with distance > f + L, i.e.
    f + floor(L) + 1."""
    values, counts = [], []
    for length in lengths:
        span = math.floor(length) + 1
        firsts = [f for f in range(0, n, step) if f + span < n]
        counts.append(len(firsts))
        values += [per_segment(length, span)] * len(firsts)
    return float(np.mean(values)), counts


# ---------------------------------------------------------------------------- Umeyama


def test_umeyama_recovers_a_random_similarity_exactly():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    for trial in range(5):
        truth = similarity(rng.uniform(0.1, 10), Rotation.random(random_state=trial).as_rotvec(), rng.normal(size=3) * 5)
        dst = src @ truth[:3, :3].T + truth[:3, 3]
        np.testing.assert_allclose(umeyama_alignment(src, dst, with_scale=True), truth, atol=1e-10)
        rigid = truth.copy()
        rigid[:3, :3] /= np.cbrt(np.linalg.det(rigid[:3, :3]))
        dst = src @ rigid[:3, :3].T + rigid[:3, 3]
        np.testing.assert_allclose(umeyama_alignment(src, dst, with_scale=False), rigid, atol=1e-10)


def test_umeyama_matches_evo_on_noisy_points_and_never_reflects():
    from evo.core.geometry import umeyama_alignment as evo_umeyama

    rng = np.random.default_rng(1)
    src = rng.normal(size=(40, 3))
    dst = 2.5 * src @ Rotation.from_rotvec([0.3, -1, 2]).as_matrix().T + [1, 2, 3] + rng.normal(scale=0.1, size=(40, 3))
    for with_scale in (True, False):
        ours = umeyama_alignment(src, dst, with_scale)
        r, t, s = evo_umeyama(src.T, dst.T, with_scale)
        np.testing.assert_allclose(ours[:3, :3], s * r, atol=1e-12)
        np.testing.assert_allclose(ours[:3, 3], t, atol=1e-12)
    mirrored = src * [1, 1, -1]  # the best orthogonal map is a reflection; Umeyama keeps det = +1
    assert np.linalg.det(umeyama_alignment(src, mirrored, True)[:3, :3]) > 0


def test_umeyama_rejects_degenerate_input():
    with pytest.raises(InvalidInput):
        umeyama_alignment(np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(InvalidInput, match="coincide"):
        umeyama_alignment(np.ones((5, 3)), np.random.default_rng(0).normal(size=(5, 3)))
    with pytest.raises(InvalidInput):
        umeyama_alignment(np.zeros((5, 3)), np.zeros((4, 3)))


# ---------------------------------------------------------------------------- association, align


def test_align_maps_a_similar_copy_onto_the_ground_truth():
    gt = circle(200, 20.0)
    transform = similarity(0.25, [0.1, 2.0, -0.3], [5, -1, 2])
    est = gt.transformed(transform)
    est.poses[:3] = np.nan  # not initialized yet
    aligned = align(est, gt, "sim3")
    assert len(aligned) == 197
    np.testing.assert_array_equal(aligned.frame_indices, np.arange(3, 200))
    np.testing.assert_allclose(aligned.poses, gt.poses[3:], atol=1e-9)
    rigid = align(est, gt, "se3")  # no scale: the shape stays 4× too small
    assert np.ptp(rigid.positions[:, 2]) == pytest.approx(0.25 * np.ptp(gt.positions[3:, 2]), rel=1e-9)
    np.testing.assert_allclose(align(est, gt, "none").poses, est.poses[3:])


def test_association_by_timestamp_or_index():
    gt = circle(50, 10.0)
    est = gt.subset(np.arange(5, 50))  # a TUM file read back: rows renumbered from 0
    est.frame_indices = np.arange(45)
    a = associate(est, gt)
    assert a.method == "timestamp"
    np.testing.assert_array_equal(a.groundtruth, np.arange(5, 50))
    # A KITTI file read without times: timestamps are 0, 1, 2, ..., the frame indices are right.
    kitti_like = Trajectory(np.arange(50.0), gt.poses.copy())
    b = associate(kitti_like, gt)
    assert b.method == "index" and len(b) == 50
    assert len(associate(kitti_like, gt, by="timestamp")) == 0
    with pytest.raises(InvalidInput):
        associate(est, gt, by="nearest")


# ---------------------------------------------------------------------------- KITTI metric


def test_kitti_metric_is_zero_for_a_similar_copy():
    gt = circle(800, 45.0)  # 283 m
    est = gt.transformed(similarity(0.07, [0.4, -0.2, 1.0], [3, 4, 5]))
    result = kitti_odometry_error(est, gt)
    assert result["lengths_source"] == "kitti"
    assert result["t_err"] == pytest.approx(0, abs=1e-9)
    assert result["r_err"] == pytest.approx(0, abs=1e-5)
    assert result["scale"] == pytest.approx(1 / 0.07)
    table = {row["length"]: row["segments"] for row in result["per_length"]}
    assert table[100.0] > 0 and table[200.0] > 0 and table[300.0] == 0


def test_kitti_metric_of_a_known_scale_drift():
    n, drift = 1000, 0.02
    gt = straight_line(n)
    est = Trajectory(gt.timestamps, gt.poses.copy())
    est.poses[:, :3, 3] *= 1 + drift
    result = kitti_odometry_error(est, gt, align="none")
    expected, counts = kitti_expected(n, KITTI_LENGTHS, lambda length, span: drift * span / length)
    assert result["t_err"] == pytest.approx(100 * expected, rel=1e-12)
    assert result["r_err"] == pytest.approx(0, abs=1e-9)
    assert [row["segments"] for row in result["per_length"]] == counts
    assert counts[0] == 90 and result["segments"] == sum(counts)
    row = result["per_length"][0]
    assert row["length"] == 100 and row["t_err"] == pytest.approx(100 * drift * 101 / 100)
    # A global scale error is what Sim(3) alignment removes.
    assert kitti_odometry_error(est, gt, align="sim3")["t_err"] == pytest.approx(0, abs=1e-9)


def test_kitti_metric_of_a_known_rotation_drift():
    n, rate = 1000, 1e-4  # rad per frame, about the direction of travel
    gt = straight_line(n)
    est = Trajectory(gt.timestamps, gt.poses.copy())
    est.poses[:, :3, :3] = Rotation.from_rotvec(np.outer(np.arange(n) * rate, [0, 0, 1])).as_matrix()
    result = kitti_odometry_error(est, gt)
    expected, _ = kitti_expected(n, KITTI_LENGTHS, lambda length, span: rate * span / length)
    assert result["r_err"] == pytest.approx(expected * 180 / np.pi * 100, rel=1e-6)
    assert result["t_err"] == pytest.approx(0, abs=1e-9)  # rolling about z leaves z alone
    assert result["scale"] == pytest.approx(1.0)


def test_kitti_metric_on_short_sequences_scales_the_lengths():
    n, drift = 50, 0.05
    gt = straight_line(n)  # 49 m: no 100 m segment
    est = Trajectory(gt.timestamps, gt.poses.copy())
    est.poses[:, :3, 3] *= 1 + drift
    result = kitti_odometry_error(est, gt, align="none")
    assert result["lengths_source"] == "scaled"
    np.testing.assert_allclose(result["lengths"], 49 * np.arange(1, 9) / 10)
    assert result["path_length"] == pytest.approx(49)
    expected, counts = kitti_expected(n, result["lengths"], lambda length, span: drift * span / length)
    assert result["t_err"] == pytest.approx(100 * expected, rel=1e-12)
    assert [row["segments"] for row in result["per_length"]] == counts
    custom = kitti_odometry_error(est, gt, align="none", lengths=[10, 20])
    assert custom["lengths_source"] == "custom" and custom["lengths"] == [10.0, 20.0]
    expected, _ = kitti_expected(n, [10, 20], lambda length, span: drift * span / length)
    assert custom["t_err"] == pytest.approx(100 * expected)


def test_kitti_metric_skips_frames_without_pose():
    gt = circle(400, 30.0)
    est = gt.transformed(similarity(3.0, [0, 0.5, 0], [1, 0, 0]))
    est.poses[:15] = np.nan
    result = kitti_odometry_error(est, gt)
    assert result["frames"] == 385
    assert result["t_err"] == pytest.approx(0, abs=1e-9)
    with pytest.raises(InvalidInput):
        kitti_odometry_error(est.subset(np.arange(15, 16)), gt)


# ---------------------------------------------------------------------------- APE / RPE


def test_ape_and_rpe_statistics_against_numpy():
    gt = straight_line(100)
    rng = np.random.default_rng(4)
    noise = rng.normal(scale=0.1, size=(100, 3))
    est = Trajectory(gt.timestamps, gt.poses.copy())
    est.poses[:, :3, 3] += noise

    def stats(e):
        return {"max": e.max(), "mean": e.mean(), "median": np.median(e), "min": e.min(),
                "rmse": np.sqrt(np.mean(e**2)), "std": e.std(), "sse": np.sum(e**2)}

    a = ape(est, gt, align="none")
    for key, value in stats(np.linalg.norm(noise, axis=1)).items():
        assert a[key] == pytest.approx(value, rel=1e-12), key
    assert a["unit"] == "m" and a["frames"] == 100
    r = rpe(est, gt, align="none")
    for key, value in stats(np.linalg.norm(np.diff(noise, axis=0), axis=1)).items():
        assert r[key] == pytest.approx(value, rel=1e-12), key
    assert r["pairs"] == 99
    r5 = rpe(est, gt, align="none", delta=5)  # evo's pairs (0, 5), (5, 10), ..., (90, 95)
    assert r5["pairs"] == 19
    assert r5["rmse"] == pytest.approx(np.sqrt(np.mean(np.sum(np.diff(noise[::5], axis=0) ** 2, axis=1))))
    r5 = rpe(est, gt, align="none", delta=5, all_pairs=True)  # (0, 5), (1, 6), ..., (94, 99)
    assert r5["pairs"] == 95
    assert r5["rmse"] == pytest.approx(np.sqrt(np.mean(np.sum((noise[5:] - noise[:-5]) ** 2, axis=1))))
    # After Sim(3) alignment of a scaled copy, everything vanishes.
    scaled = gt.transformed(similarity(0.5, [0, 1, 0], [0, 0, 0]))
    assert ape(scaled, gt)["rmse"] == pytest.approx(0, abs=1e-9)
    assert ape(scaled, gt)["scale"] == pytest.approx(2.0)
    rot = ape(est, gt, pose_relation="rotation_angle_deg", align="none")
    assert rot["max"] == pytest.approx(0, abs=1e-6) and rot["unit"] == "deg"
    with pytest.raises(InvalidInput):
        ape(est, gt, pose_relation="bogus")


def run_evo(tool: str, args: list[str], workdir: Path) -> dict:
    """Run an evo console script and read the statistics it saves."""
    exe = shutil.which(tool)
    if exe is None:
        pytest.skip(f"{tool} not installed")
    home = workdir / "home"
    home.mkdir(exist_ok=True)
    # A private HOME: evo writes its settings file on first use.
    env = {**os.environ, "HOME": str(home), "MPLBACKEND": "Agg"}
    out = workdir / f"{tool}.zip"
    proc = subprocess.run([exe, *args, "--save_results", str(out), "--no_warnings"], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    with zipfile.ZipFile(out) as z:
        return json.loads(z.read("stats.json"))


def test_ape_and_rpe_equal_the_evo_command_line(tmp_path):
    gt = circle(300, 15.0)
    est = circle(300, 15.0, seed=7).transformed(similarity(0.3, [0.2, 1.0, 0.1], [2, 0, -1]))
    save_trajectory(gt, tmp_path / "gt.txt", "tum")
    save_trajectory(est, tmp_path / "est.txt", "tum")
    gt_file, est_file = load_trajectory(tmp_path / "gt.txt"), load_trajectory(tmp_path / "est.txt")
    ours = ape(est_file, gt_file, align="sim3")
    theirs = run_evo("evo_ape", ["tum", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "-as"], tmp_path)
    assert set(theirs) == {"max", "mean", "median", "min", "rmse", "std", "sse"}
    for key, value in theirs.items():
        assert ours[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
    assert ours["rmse"] > 0.1  # a real comparison, not two zeros
    ours = rpe(est_file, gt_file, align="sim3", delta=1)
    theirs = run_evo("evo_rpe", ["tum", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt"), "-as", "-d", "1", "-u", "f"], tmp_path)
    for key, value in theirs.items():
        assert ours[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


# ---------------------------------------------------------------------------- ICD and evaluate


def test_initialization_frame_and_icd():
    statuses = ["initializing"] * 7 + ["tracking"] * 5 + ["lost", "reinitialized", "tracking"]
    assert initialization_frame(statuses) == 7 and icd(statuses)
    late = ["initializing"] * 20 + ["tracking"]
    assert initialization_frame(late) == 20 and not icd(late)
    assert initialization_frame(["initializing"] * 3) is None and not icd(["initializing"] * 3)

    class Result:
        def __init__(self, status):
            self.status = status

    assert initialization_frame([Result("initializing"), Result("tracking")]) == 1


def test_evaluate_returns_plain_json():
    gt = circle(300, 25.0)
    est = circle(300, 25.0, seed=3).transformed(similarity(2.0, [0, 0.3, 0], [1, 1, 1]))
    est.poses[:4] = np.nan
    statuses = ["initializing"] * 4 + ["tracking"] * 296
    result = evaluate(est, gt, statuses=statuses)
    text = json.dumps(result, allow_nan=False)  # plain types only, no NaN
    assert json.loads(text) == result
    assert result["frames_compared"] == 296 and result["frames_estimate"] == 296
    assert result["frames_groundtruth"] == 300 and result["association"] == "timestamp"
    assert result["alignment_scale"] == pytest.approx(0.5, rel=0.02)
    assert result["t_err"] == result["kitti"]["t_err"] > 0 and result["r_err"] > 0
    assert result["ape"]["rmse"] > 0 and result["rpe"]["delta"] == 1
    assert result["initialized_at_frame"] == 4 and result["icd"] is True
    assert result["kitti"]["lengths_source"] == "kitti"  # 157 m: 100 m segments fit
