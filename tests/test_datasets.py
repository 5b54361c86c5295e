"""Dataset readers: KITTI, TUM RGB-D, image folders, videos; calibration files; images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

import ddso
from ddso.datasets import ImageFolder, KittiOdometry, TumRgbd, Video, open_sequence, pyramid_crop, sequence_kind
from ddso.datasets.base import resolve_crop
from ddso.datasets.calibration import read_camera_file
from ddso.datasets.images import read_gray, to_gray
from ddso.datasets.tum import associate_poses
from ddso.errors import CalibrationError, DatasetError, InvalidInput
from ddso.io import load_trajectory

SHARED = Path(__file__).parents[1] / ".." / "shared" / "data"

# Intrinsics that fit the small 70×40 test images; camera 2 sits 6 cm left of camera 0 (as KITTI's).
KITTI_K = np.array([[60.0, 0, 35.2], [0, 61.0, 20.7], [0, 0, 1]])
KITTI_T = {0: np.zeros(3), 1: np.array([-0.54, 0, 0]), 2: np.array([0.06, -0.0003, 0.0037])}


def kitti_calib_text() -> str:
    lines = []
    for i, t in KITTI_T.items():
        p = np.hstack([KITTI_K, (KITTI_K @ t)[:, None]])
        lines.append(f"P{i}: " + " ".join(f"{v:.12e}" for v in p.ravel()))
    return "\n".join(lines) + "\n"


def noise_image(width: int, height: int, seed: int, channels: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = (height, width, channels) if channels else (height, width)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


def poses_along_x(n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(np.outer(np.arange(n) * 0.01, [0, 1, 0])).as_matrix()
    poses[:, 0, 3] = np.arange(n) * 0.5
    return poses


def make_kitti(root: Path, n: int = 5, size: tuple[int, int] = (70, 40), poses: bool = True, cameras=("image_0",)) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "calib.txt").write_text(kitti_calib_text())
    (root / "times.txt").write_text("".join(f"{i * 0.1037:e}\n" for i in range(n)))
    for cam in cameras:
        (root / cam).mkdir()
        for i in range(n):
            channels = 3 if cam in ("image_2", "image_3") else 0
            Image.fromarray(noise_image(*size, seed=i, channels=channels)).save(root / cam / f"{i:06d}.png")
    if poses:
        rows = poses_along_x(n)[:, :3, :4].reshape(n, 12)
        (root / "poses.txt").write_text("".join(" ".join(f"{v:.9e}" for v in r) + "\n" for r in rows))
    return root


# ---------------------------------------------------------------------------- crop rule


def test_pyramid_crop_and_explicit_windows():
    assert pyramid_crop(1241, 376) == (4, 4, 1232, 368)
    assert pyramid_crop(640, 480) == (0, 0, 640, 480)
    assert resolve_crop(True, 640, 480) is None  # nothing to crop
    assert resolve_crop(True, 1242, 375) == (5, 3, 1232, 368)
    assert resolve_crop(False, 1241, 376) is None
    assert resolve_crop((1, 2, 32, 16), 70, 40) == (1, 2, 32, 16)
    with pytest.raises(InvalidInput):
        resolve_crop((60, 0, 32, 16), 70, 40)
    with pytest.raises(InvalidInput):
        resolve_crop("yes", 70, 40)


# ---------------------------------------------------------------------------- images


def test_colour_16bit_and_alpha_images_become_uint8_gray(tmp_path):
    rgb = noise_image(9, 7, 1, channels=3)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    expected = np.rint(rgb @ np.array([0.299, 0.587, 0.114])).astype(np.uint8)
    gray = read_gray(tmp_path / "rgb.png")
    assert gray.dtype == np.uint8 and gray.ndim == 2
    np.testing.assert_array_equal(gray, expected)
    np.testing.assert_array_equal(to_gray(rgb[:, :, ::-1], channel_order="BGR"), expected)

    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)])
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    np.testing.assert_array_equal(read_gray(tmp_path / "rgba.png"), expected)

    deep = np.array([[0, 257, 65535], [1000, 30000, 65280]], dtype=np.uint16)
    Image.fromarray(deep).save(tmp_path / "deep.png")
    np.testing.assert_array_equal(read_gray(tmp_path / "deep.png"), np.rint(deep.astype(float) * 255 / 65535).astype(np.uint8))

    Image.fromarray(rgb).save(tmp_path / "rgb.jpg", quality=95)
    assert read_gray(tmp_path / "rgb.jpg").shape == (7, 9)


def test_unreadable_image_names_the_file(tmp_path):
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(DatasetError, match="broken.png"):
        read_gray(tmp_path / "broken.png")
    with pytest.raises(DatasetError, match="missing.png"):
        read_gray(tmp_path / "missing.png")


# ---------------------------------------------------------------------------- calibration files


@pytest.mark.parametrize(
    "text, expected",
    [
        ("# fx fy cx cy w h\n500 510 33.5 19.5 70 40\n", (500, 510, 33.5, 19.5)),
        ("500 510 33.5 19.5\n", (500, 510, 33.5, 19.5)),
        ("fx: 500\nfy: 510  # pixels\ncx: 33.5\ncy: 19.5\nwidth: 70\nheight: 40\nk1: 0.0\n", (500, 510, 33.5, 19.5)),
        ("%YAML:1.0\nCamera.fx: 500\nCamera.fy: 510\nCamera.cx: 33.5\nCamera.cy: 19.5\n", (500, 510, 33.5, 19.5)),
        ("P0: 500 0 33.5 0 0 510 19.5 0 0 0 1 0\n", (500, 510, 33.5, 19.5)),
        ("500 0 33.5\n0 510 19.5\n0 0 1\n", (500, 510, 33.5, 19.5)),
        ("Pinhole 500 510 33.5 19.5 0\n70 40\nnone\n70 40\n", (500, 510, 33.5, 19.5)),
        ("0.5 0.25 0.5 0.5 0\n70 40\n", (35, 10, 34.5, 19.5)),  # DSO relative form
    ],
)
def test_calibration_formats(tmp_path, text, expected):
    path = tmp_path / "calib.txt"
    path.write_text(text)
    cam = read_camera_file(path, (70, 40))
    assert (cam.width, cam.height) == (70, 40)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], expected)


@pytest.mark.parametrize(
    "text, message",
    [
        ("fx: 500\nfy: 510\ncx: 33\ncy: 19\nk1: 0.2\n", "distorted camera"),
        ("0.5 0.5 0.5 0.5 0.9\n70 40\n", "distorted camera"),
        ("RadTan 500 500 35 20 0.1 0 0 0\n70 40\n", "distorted camera"),
        ("RadTan 500 500 35 20 0.1\n70 40\n", "takes 8 numbers"),
        ("Mystery 500 500 35 20 0\n70 40\n", "not supported"),
        ("Pinhole 500 510 33.5 19.5 0\n70 40\nfull\n70 40\n", "full"),
        ("fx: 500\nfy: 510\ncx: 33\ncy: 19\nk4: 0.2\n", "k4"),
        ("fx: 500\ncy: 19\n", "missing fy, cx"),
        ("500 510 33.5 19.5 64 48\n", "64×48"),
        ("1 2 3\n", "unrecognised"),
    ],
)
def test_calibration_errors(tmp_path, text, message):
    path = tmp_path / "calib.txt"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=message):
        read_camera_file(path, (70, 40))


# ---------------------------------------------------------------------------- KITTI layout


def test_kitti_reader_crops_and_adjusts_intrinsics(tmp_path):
    seq = KittiOdometry(make_kitti(tmp_path / "00"))
    assert seq.name == "00" and len(seq) == 5
    assert seq.crop_window == (3, 4, 64, 32)
    cam = seq.camera
    assert (cam.width, cam.height) == (64, 32)
    assert cam.fx == pytest.approx(60.0) and cam.fy == pytest.approx(61.0)
    assert cam.cx == pytest.approx(35.2 - 3) and cam.cy == pytest.approx(20.7 - 4)
    assert seq.uncropped_camera.width == 70
    frame = seq[2]
    assert frame.index == 2 and frame.timestamp == pytest.approx(0.2074)
    assert frame.image.dtype == np.uint8 and frame.image.shape == (32, 64)
    np.testing.assert_array_equal(frame.image, noise_image(70, 40, seed=2)[4:36, 3:67])
    assert [f.index for f in seq] == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(seq[-1].image, seq[4].image)
    with pytest.raises(IndexError):
        seq[5]
    gt = seq.groundtruth
    assert len(gt) == 5 and gt.valid.all()
    np.testing.assert_allclose(gt.poses, poses_along_x(5), atol=1e-9)
    np.testing.assert_array_equal(gt.timestamps, seq.timestamps)

    whole = KittiOdometry(tmp_path / "00", crop=False)
    assert whole.crop_window is None and whole[0].image.shape == (40, 70)
    assert whole.camera.cx == pytest.approx(35.2)


def test_kitti_colour_camera_uses_its_projection_and_offset(tmp_path):
    seq = KittiOdometry(make_kitti(tmp_path / "s", cameras=("image_0", "image_2")), camera="image_2")
    assert seq[0].image.ndim == 2 and seq[0].image.dtype == np.uint8
    # Camera 2's centre sits at -K⁻¹ P2[:, 3] in camera 0 coordinates (6 cm to the left).
    t2 = KITTI_T[2]
    expected = poses_along_x(5)[:, :3, 3] + np.einsum("nij,j->ni", poses_along_x(5)[:, :3, :3], -t2)
    np.testing.assert_allclose(seq.groundtruth.positions, expected, atol=1e-9)
    np.testing.assert_allclose(seq.groundtruth.rotations, poses_along_x(5)[:, :3, :3], atol=1e-9)
    assert KittiOdometry(tmp_path / "s", camera=2).camera_name == "image_2"


def test_kitti_errors(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        KittiOdometry(tmp_path / "nothing")
    root = make_kitti(tmp_path / "a")
    with pytest.raises(DatasetError, match="no P3 line.*P0, P1, P2"):
        KittiOdometry(root, camera="image_3")
    with pytest.raises(DatasetError, match="no image_1/"):
        KittiOdometry(root, camera="image_1")
    with pytest.raises(InvalidInput):
        KittiOdometry(root, camera="left")

    (root / "times.txt").write_text("0\n0.1\n0.2\n0.3\n")
    with pytest.raises(DatasetError, match="4 timestamps but .* 5 images"):
        KittiOdometry(root)
    (root / "times.txt").write_text("0\n0.1\n0.3\n0.2\n0.4\n")
    with pytest.raises(DatasetError, match="increase"):
        KittiOdometry(root)
    (root / "times.txt").write_text("0\n0.1\n0.2\n0.3\n0.4\n")
    lines = (root / "poses.txt").read_text().splitlines()
    (root / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(DatasetError, match="4 poses but the sequence has 5 frames"):
        KittiOdometry(root)
    assert KittiOdometry(root, poses=False).groundtruth is None

    root = make_kitti(tmp_path / "b", poses=False)
    (root / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(CalibrationError, match="12 numbers"):
        KittiOdometry(root)
    (root / "calib.txt").unlink()
    with pytest.raises(DatasetError, match="calib.txt"):
        KittiOdometry(root)


def test_kitti_loads_images_lazily_and_names_broken_ones(tmp_path):
    root = make_kitti(tmp_path / "c", poses=False)
    (root / "image_0" / "000003.png").write_bytes(b"garbage")
    seq = KittiOdometry(root)  # opening reads no image but the first one's header
    assert seq.groundtruth is None
    seq[2]
    with pytest.raises(DatasetError, match="000003.png"):
        seq[3]
    Image.fromarray(noise_image(60, 40, 0)).save(root / "image_0" / "000004.png")
    with pytest.raises(CalibrationError, match="000004.png is 60×40"):
        seq[4]


# ---------------------------------------------------------------------------- TUM layout


def make_tum(root: Path, n: int = 6, calib: str | None = "52.5 52.5 31.5 23.5 64 48\n") -> Path:
    (root / "rgb").mkdir(parents=True)
    lines = ["# color images", "# file: 'rgbd_dataset_test.bag'", "# timestamp filename"]
    for i in range(n):
        t = 100.0 + i / 30.0
        name = f"rgb/{t:.6f}.png"
        Image.fromarray(noise_image(64, 48, seed=i, channels=3)).save(root / name)
        lines.append(f"{t:.6f} {name}")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    # Ground truth at 100 Hz, moving 1 m/s along x, rotating 0.5 rad/s about y; none after 100.1 s.
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(-5, 11):
        t = 100.0 + k * 0.01 + 0.003
        q = Rotation.from_rotvec([0, 0.5 * (t - 100.0), 0]).as_quat()
        gt.append(f"{t:.4f} {t - 100.0:.6f} 0 0 {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    if calib is not None:
        (root / "camera.txt").write_text(calib)
    return root


def test_tum_reader_interpolates_ground_truth(tmp_path):
    seq = TumRgbd(make_tum(tmp_path / "fr"))
    assert len(seq) == 6 and seq.camera.width == 64 and seq.crop_window is None
    np.testing.assert_allclose(seq.timestamps, 100.0 + np.arange(6) / 30.0)
    img = seq[1].image
    rgb = noise_image(64, 48, seed=1, channels=3)
    np.testing.assert_array_equal(img, np.rint(rgb @ np.array([0.299, 0.587, 0.114])).astype(np.uint8))
    gt = seq.groundtruth
    assert len(gt) == 6
    # Frames 0..3 (t ≤ 100.1) lie between samples; 4 and 5 are > 0.02 s past the last one.
    np.testing.assert_array_equal(gt.valid, [True, True, True, True, False, False])
    dt = seq.timestamps[:4] - 100.0
    np.testing.assert_allclose(gt.positions[:4, 0], dt, atol=1e-6)
    np.testing.assert_allclose(gt.rotations[:4], Rotation.from_rotvec(np.outer(0.5 * dt, [0, 1, 0])).as_matrix(), atol=1e-7)

    nearest = TumRgbd(tmp_path / "fr", association="nearest")
    # Nearest sample: positions snap to the 0.01 s grid offset by 3 ms.
    expected = np.round((seq.timestamps[:4] - 100.003) / 0.01) * 0.01 + 0.003
    np.testing.assert_allclose(nearest.groundtruth.positions[:4, 0], expected, atol=1e-6)
    # Frame 4 (100.133 s) is 0.030 s after the last sample (100.103 s): no pose.
    np.testing.assert_array_equal(nearest.groundtruth.valid, [True, True, True, True, False, False])
    strict = TumRgbd(tmp_path / "fr", max_difference=0.001, association="nearest").groundtruth
    np.testing.assert_array_equal(strict.valid, [False, True, False, False, False, False])


def test_tum_needs_a_calibration_and_does_not_guess(tmp_path):
    root = make_tum(tmp_path / "fr", calib=None)
    with pytest.raises(DatasetError, match="does not guess"):
        TumRgbd(root)
    cam = ddso.Camera(51.7, 51.6, 31.8, 25.3, 64, 48)
    seq = TumRgbd(root, camera=cam)
    assert seq.camera.fx == pytest.approx(51.7)
    with pytest.raises(CalibrationError):
        TumRgbd(root, camera=ddso.Camera(517.3, 516.5, 318.6, 255.3, 640, 480))
    (root / "rgb.txt").write_text("100.0 rgb/missing.png\n")
    with pytest.raises(DatasetError, match="missing.png"):
        TumRgbd(root, camera=cam)
    (root / "rgb.txt").unlink()
    with pytest.raises(DatasetError, match="rgb.txt"):
        TumRgbd(root, camera=cam)


def test_associate_poses_rules():
    times = np.array([0.0, 0.01, 0.02, 0.05])
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = times
    out = associate_poses(np.array([0.005, 0.035, 0.2, 0.0]), times, poses, max_difference=0.02)
    np.testing.assert_allclose(out[[0, 1, 3], 0, 3], [0.005, 0.035, 0.0])
    assert np.isnan(out[2]).all()
    near = associate_poses(np.array([0.004, 0.03, 0.2]), times, poses, 0.02, "nearest")
    np.testing.assert_allclose(near[:2, 0, 3], [0.0, 0.02])
    assert np.isnan(near[2]).all()
    # A gap wider than 2·max_difference is not bridged.
    assert np.isnan(associate_poses(np.array([0.035]), times, poses, 0.014)).all()


# ---------------------------------------------------------------------------- image folders


def test_image_folder_sorts_naturally_and_synthesizes_timestamps(tmp_path):
    root = tmp_path / "imgs"
    root.mkdir()
    for i in (1, 2, 10):
        Image.fromarray(np.full((40, 70), i, np.uint8)).save(root / f"frame{i}.png")
    (root / "notes.md").write_text("not an image")
    (root / "calib.txt").write_text("# fx fy cx cy width height\n500 500 34.5 19.5 70 40\n")
    with pytest.raises(DatasetError, match="fps="):
        ImageFolder(root)
    seq = ImageFolder(root, fps=20)
    assert [f.name for f in seq.files] == ["frame1.png", "frame2.png", "frame10.png"]
    assert [int(f.image[0, 0]) for f in seq] == [1, 2, 10]
    np.testing.assert_allclose(seq.timestamps, [0, 0.05, 0.1])
    assert seq.camera.width == 64 and seq.camera.cx == pytest.approx(31.5)
    assert seq.groundtruth is None

    (root / "times.txt").write_text("1.5\n1.6\n1.7\n")
    np.testing.assert_allclose(ImageFolder(root).timestamps, [1.5, 1.6, 1.7])
    np.testing.assert_allclose(ImageFolder(root, fps=10).timestamps, [0, 0.1, 0.2])  # explicit fps wins
    (root / "times.txt").write_text("1.5\n1.6\n")
    with pytest.raises(DatasetError, match="2 timestamps but .* 3 images"):
        ImageFolder(root)
    (root / "times.txt").unlink()

    rows = poses_along_x(3)[:, :3, :4].reshape(3, 12)
    (root / "poses.txt").write_text("".join(" ".join(map(repr, r.tolist())) + "\n" for r in rows))
    gt = ImageFolder(root, fps=20).groundtruth
    np.testing.assert_allclose(gt.poses, poses_along_x(3), atol=1e-12)

    (root / "calib.txt").unlink()
    with pytest.raises(DatasetError, match="no calibration"):
        ImageFolder(root, fps=20)
    assert ImageFolder(root, camera=ddso.Camera(500, 500, 34.5, 19.5, 70, 40), fps=1, crop=False).camera.width == 70


def test_image_folder_subfolder_and_errors(tmp_path):
    root = tmp_path / "seq"
    (root / "images").mkdir(parents=True)
    Image.fromarray(noise_image(32, 16, 0)).save(root / "images" / "a.jpg")
    (root / "calib.txt").write_text("fx: 100\nfy: 100\ncx: 16\ncy: 8\n")
    seq = ImageFolder(root, fps=30)
    assert len(seq) == 1 and seq[0].image.shape == (16, 32)
    with pytest.raises(DatasetError, match="no images"):
        ImageFolder(tmp_path, fps=1)
    with pytest.raises(DatasetError, match="not found"):
        ImageFolder(tmp_path / "absent")


# ---------------------------------------------------------------------------- video


def test_video_reader(tmp_path):
    cv2 = pytest.importorskip("cv2")
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (70, 40))
    assert writer.isOpened()
    for i in range(8):
        frame = np.zeros((40, 70, 3), np.uint8)
        frame[:, :, 1] = 20 * i + 10  # green level marks the frame number
        writer.write(frame)
    writer.release()
    with pytest.raises(DatasetError, match="no calibration"):
        Video(path)
    (tmp_path / "calib.txt").write_text("500 500 34.5 19.5 70 40\n")
    video = Video(path)
    assert len(video) == 8 and video.name == "clip"
    np.testing.assert_allclose(video.timestamps, np.arange(8) / 15.0)
    assert video.camera.width == 64 and video.camera.height == 32
    levels = [float(f.image.mean()) for f in video]
    np.testing.assert_allclose(levels, 0.587 * (20 * np.arange(8) + 10), atol=2.0)
    # Random access (backwards, then forwards with a skip) gives the same frames.
    np.testing.assert_array_equal(video[2].image, video[2].image)
    assert abs(float(video[6].image.mean()) - levels[6]) < 0.5
    assert abs(float(video[1].image.mean()) - levels[1]) < 0.5
    assert Video(path, fps=30).timestamps[1] == pytest.approx(1 / 30)
    video.close()
    with pytest.raises(DatasetError, match="not found"):
        Video(tmp_path / "nope.mp4")


def test_video_without_opencv_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "cv2", None)  # import cv2 now fails
    (tmp_path / "clip.mp4").write_bytes(b"")
    with pytest.raises(ImportError, match=r"ddso\[video\]"):
        Video(tmp_path / "clip.mp4")


# ---------------------------------------------------------------------------- open_sequence


def test_open_sequence_guesses_the_layout(tmp_path):
    kitti = make_kitti(tmp_path / "kitti", poses=False)
    tum = make_tum(tmp_path / "tum")
    folder = tmp_path / "folder"
    folder.mkdir()
    Image.fromarray(noise_image(32, 16, 0)).save(folder / "0.png")
    (folder / "calib.txt").write_text("100 100 16 8 32 16\n")
    assert sequence_kind(kitti) == "kitti" and isinstance(open_sequence(kitti), KittiOdometry)
    assert sequence_kind(tum) == "tum" and isinstance(open_sequence(tum), TumRgbd)
    assert sequence_kind(folder) == "folder" and isinstance(open_sequence(folder, fps=10), ImageFolder)
    (tmp_path / "v.mp4").write_bytes(b"")
    assert sequence_kind(tmp_path / "v.mp4") == "video"
    with pytest.raises(DatasetError, match="not found"):
        open_sequence(tmp_path / "missing")
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(DatasetError, match="not a video"):
        open_sequence(tmp_path / "x.txt")


# ---------------------------------------------------------------------------- shared real data


def shared(name: str) -> Path:
    path = SHARED / name
    if not path.is_dir():
        pytest.skip(f"shared data {name} not present")
    return path


def test_real_kitti00():
    seq = open_sequence(shared("kitti00-0000-0159"))
    assert isinstance(seq, KittiOdometry) and len(seq) == 160
    assert (seq.uncropped_camera.width, seq.uncropped_camera.height) == (1241, 376)
    assert seq.crop_window == (4, 4, 1232, 368)
    cam = seq.camera
    assert (cam.width, cam.height) == (1232, 368)
    assert (cam.fx, cam.fy) == pytest.approx((718.856, 718.856))
    assert (cam.cx, cam.cy) == pytest.approx((607.1928 - 4, 185.2157 - 4))
    image = seq[0].image
    assert image.shape == (368, 1232) and image.dtype == np.uint8
    assert seq.timestamps[1] == pytest.approx(0.1037359)
    gt = seq.groundtruth
    assert len(gt) == 160 and gt.valid.all()
    assert gt.path_length() == pytest.approx(117.2, abs=0.5)
    # The same poses as the TUM-format copy.
    tum = load_trajectory(seq.path / "groundtruth_tum.txt")
    np.testing.assert_allclose(gt.positions, tum.positions, atol=1e-6)
    np.testing.assert_allclose(gt.rotations, tum.rotations, atol=1e-6)


def test_real_7scenes():
    seq = KittiOdometry(shared("7scenes-redkitchen-0000-0499"))
    assert len(seq) == 500 and seq.crop_window is None
    assert (seq.camera.width, seq.camera.height, seq.camera.fx, seq.camera.cx) == (640, 480, 525, 320)
    assert seq[499].image.shape == (480, 640)
    assert len(seq.groundtruth) == 500 and seq.groundtruth.valid.all()


@pytest.mark.parametrize(
    "name, frames, size, crop",
    [
        ("kitti-raw-0926-unlabeled", 108, (1232, 368), (5, 3, 1232, 368)),
        ("kitti-raw-0926-b-unlabeled-halfres", 303, (688, 256), (4, 0, 688, 256)),
    ],
)
def test_real_unlabeled(name, frames, size, crop):
    seq = open_sequence(shared(name))
    assert isinstance(seq, KittiOdometry) and seq.groundtruth is None
    assert len(seq) == frames and seq.crop_window == crop
    assert (seq.camera.width, seq.camera.height) == size
    assert seq[0].image.shape == (size[1], size[0])
    assert seq.camera.cx == pytest.approx(seq.uncropped_camera.cx - crop[0])
    assert np.all(np.diff(seq.timestamps) > 0)
