"""Trajectory files (TUM, KITTI), PLY point clouds, quaternions, atomic writes."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ddso.errors import DatasetError, InvalidInput
from ddso.io import (
    atomic_write,
    load_ply,
    load_trajectory,
    quaternion_from_rotation,
    rotation_from_quaternion,
    save_ply,
    save_trajectory,
    trajectory_format,
)
from ddso.trajectory import Trajectory


def random_trajectory(n: int = 20, seed: int = 0, nan_rows: tuple[int, ...] = ()) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(scale=10.0, size=(n, 3))
    poses[list(nan_rows)] = np.nan
    stamps = 1305031102.175304 + np.arange(n) / 30.0
    return Trajectory(stamps, poses)


# ---------------------------------------------------------------------------- quaternions


def test_quaternion_matches_scipy_and_has_nonnegative_w():
    r = Rotation.random(500, random_state=3)
    q = quaternion_from_rotation(r.as_matrix())
    expected = r.as_quat()  # scipy: (x, y, z, w), same convention
    expected *= np.where(expected[:, 3:] < 0, -1, 1)
    np.testing.assert_allclose(q, expected, atol=1e-12)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(rotation_from_quaternion(q), r.as_matrix(), atol=1e-12)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
def test_quaternion_of_half_turns_is_accurate(axis):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    for angle in (np.pi, np.pi - 1e-9, 1e-12, 0.0):
        m = Rotation.from_rotvec(angle * axis).as_matrix()
        q = quaternion_from_rotation(m)
        assert abs(np.linalg.norm(q) - 1) < 1e-14
        np.testing.assert_allclose(rotation_from_quaternion(q), m, atol=1e-12)


def test_quaternion_known_values():
    # 90° about z: (0, 0, sin 45°, cos 45°); the matrix maps x to y.
    q = np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(rotation_from_quaternion(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(quaternion_from_rotation(np.eye(3)), [0, 0, 0, 1])
    # Not normalized, and w < 0: same rotation.
    np.testing.assert_allclose(rotation_from_quaternion(-3 * q), rotation_from_quaternion(q), atol=1e-15)


def test_quaternion_of_nearly_orthonormal_matrix_is_unit():
    m = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    noisy = np.round(m, 6)
    q = quaternion_from_rotation(noisy)
    assert abs(np.linalg.norm(q) - 1) < 1e-15
    np.testing.assert_allclose(rotation_from_quaternion(q), m, atol=2e-6)


def test_bad_quaternions_raise():
    with pytest.raises(InvalidInput):
        rotation_from_quaternion([0, 0, 0, 0])
    with pytest.raises(InvalidInput):
        rotation_from_quaternion([0, 0, 1])
    with pytest.raises(InvalidInput):
        quaternion_from_rotation(np.full((3, 3), np.nan))


# ---------------------------------------------------------------------------- trajectories


def test_tum_roundtrip_is_exact_and_skips_rows_without_pose(tmp_path):
    traj = random_trajectory(nan_rows=(0, 5))
    path = tmp_path / "t.txt"
    save_trajectory(traj, path, format="tum")
    lines = path.read_text().splitlines()
    assert len(lines) == len(traj) - 2
    fields = lines[0].split()
    assert len(fields) == 8 and float(fields[0]) == traj.timestamps[1]
    assert float(fields[7]) >= 0  # w ≥ 0
    back = load_trajectory(path)
    assert trajectory_format(path) == "tum"
    assert len(back) == len(traj) - 2
    np.testing.assert_array_equal(back.timestamps, traj.timestamps[traj.valid])
    np.testing.assert_allclose(back.poses, traj.poses[traj.valid], atol=1e-14)


def test_kitti_roundtrip_keeps_every_row(tmp_path):
    traj = random_trajectory(nan_rows=(3,))
    path = tmp_path / "k.txt"
    traj.save(path, format="kitti")
    lines = path.read_text().splitlines()
    assert len(lines) == len(traj)
    assert lines[3].split() == ["nan"] * 12
    back = Trajectory.load(path)  # format from the column count
    assert len(back) == len(traj)
    np.testing.assert_array_equal(back.valid, traj.valid)
    np.testing.assert_allclose(back.poses[traj.valid], traj.poses[traj.valid], atol=1e-14)
    np.testing.assert_array_equal(back.timestamps, np.arange(len(traj)))  # no times: frame numbers
    # With timestamps from a file and from an array.
    times = tmp_path / "times.txt"
    times.write_text("".join(f"{t:e}\n" for t in traj.timestamps))
    np.testing.assert_allclose(load_trajectory(path, timestamps=times).timestamps, traj.timestamps, rtol=1e-6)
    np.testing.assert_array_equal(load_trajectory(path, "kitti", traj.timestamps).timestamps, traj.timestamps)
    with pytest.raises(DatasetError, match="20 poses but 19 timestamps"):
        load_trajectory(path, timestamps=traj.timestamps[:-1])


def test_kitti_rounded_rotations_are_made_orthonormal(tmp_path):
    r = Rotation.from_rotvec([0.1, 0.5, -0.3]).as_matrix()
    path = tmp_path / "k.txt"
    path.write_text(" ".join(f"{v:.6e}" for v in np.hstack([r, [[1], [2], [3]]]).ravel()) + "\n")
    pose = load_trajectory(path).poses[0]
    np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(pose[:3, :3], r, atol=1e-6)
    np.testing.assert_array_equal(pose[:3, 3], [1, 2, 3])


def test_reader_accepts_comments_blank_lines_and_commas(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("# timestamp tx ty tz qx qy qz qw\n\n1.0 1 2 3 0 0 0 1\n2.0,4,5,6,0,0,1,0\n")
    traj = load_trajectory(path)
    np.testing.assert_array_equal(traj.timestamps, [1.0, 2.0])
    np.testing.assert_array_equal(traj.positions, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(traj.rotations[1], np.diag([-1.0, -1.0, 1.0]), atol=1e-15)


def test_reader_errors_name_the_problem(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_trajectory(tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3 4 5\n")
    with pytest.raises(DatasetError, match="5 columns"):
        load_trajectory(bad)
    ragged = tmp_path / "ragged.txt"
    ragged.write_text("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="line 2"):
        load_trajectory(ragged)
    words = tmp_path / "words.txt"
    words.write_text("1 0 0 0 0 0 0 one\n")
    with pytest.raises(DatasetError, match="line 1"):
        load_trajectory(words)
    tum = tmp_path / "tum.txt"
    tum.write_text("1 0 0 0 0 0 0 1\n")
    with pytest.raises(InvalidInput):
        load_trajectory(tum, timestamps=[1.0])
    with pytest.raises(InvalidInput):
        save_trajectory(Trajectory(np.zeros(0), np.zeros((0, 4, 4))), tmp_path / "x.txt", format="csv")


def test_empty_trajectory_roundtrip(tmp_path):
    path = tmp_path / "empty.txt"
    save_trajectory(Trajectory(np.zeros(0), np.zeros((0, 4, 4))), path)
    assert path.read_text() == ""
    assert len(load_trajectory(path)) == 0


# ---------------------------------------------------------------------------- atomic writes


def test_atomic_write_replaces_whole_file_or_nothing(tmp_path):
    path = tmp_path / "out.txt"
    path.write_text("old\n")
    with pytest.raises(RuntimeError):
        with atomic_write(path) as f:
            f.write("half")
            raise RuntimeError("crash while writing")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]  # no temporary left over
    with atomic_write(path) as f:
        f.write("new\n")
    assert path.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    # Usual permissions, not mkstemp's owner-only 0600.
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    with pytest.raises(InvalidInput, match="does not exist"):
        with atomic_write(tmp_path / "no" / "such" / "x.txt"):
            pass


# ---------------------------------------------------------------------------- PLY


def test_ply_with_intensities_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(100, 3)).astype(np.float32)
    intensities = rng.uniform(-10, 300, size=100)
    path = tmp_path / "cloud.ply"
    save_ply(path, points, intensities=intensities)
    data = path.read_bytes()
    header = data[: data.index(b"end_header")].decode()
    assert "format binary_little_endian 1.0" in header
    assert "element vertex 100" in header and "property uchar intensity" in header
    assert len(data) == data.index(b"end_header\n") + len(b"end_header\n") + 100 * 13
    cloud = load_ply(path)
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_array_equal(cloud.intensities, np.clip(np.rint(intensities), 0, 255).astype(np.uint8))
    assert cloud.colors is None


def test_ply_with_colors_and_plain(tmp_path):
    points = np.arange(12, dtype=float).reshape(4, 3)
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]], dtype=np.uint8)
    save_ply(tmp_path / "c.ply", points, colors=colors)
    cloud = load_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(cloud.colors, colors)
    assert cloud.intensities is None
    save_ply(tmp_path / "p.ply", points)
    cloud = load_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(cloud.points, points)
    assert cloud.colors is None and cloud.intensities is None
    save_ply(tmp_path / "e.ply", np.zeros((0, 3)))
    assert load_ply(tmp_path / "e.ply").points.shape == (0, 3)


def test_ply_rejects_bad_input(tmp_path):
    with pytest.raises(InvalidInput):
        save_ply(tmp_path / "x.ply", np.zeros((3, 2)))
    with pytest.raises(InvalidInput, match="not finite"):
        save_ply(tmp_path / "x.ply", np.array([[0, 0, np.nan]]))
    with pytest.raises(InvalidInput):
        save_ply(tmp_path / "x.ply", np.zeros((2, 3)), intensities=np.zeros(3))
    with pytest.raises(InvalidInput):
        save_ply(tmp_path / "x.ply", np.zeros((2, 3)), intensities=np.zeros(2), colors=np.zeros((2, 3)))
    assert not (tmp_path / "x.ply").exists()
    (tmp_path / "bad.ply").write_text("not a ply")
    with pytest.raises(DatasetError):
        load_ply(tmp_path / "bad.ply")
