"""Lens distortion: calibration files with distortion, ddso.Undistorter, and tracking on frames of
a distorted camera (rectified on the fly by the dataset readers).

Seeds 248 and 249 are reserved for this file.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

import ddso
from ddso.datasets import ImageFolder
from ddso.datasets.calibration import read_calibration
from ddso.evaluation import evaluate
from tests.conftest import rendered

EUROC_YAML = """\
sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375]
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""


@pytest.mark.parametrize(
    "text, size, model, params",
    [
        ("fx: 517.3\nfy: 516.5\ncx: 318.6\ncy: 255.3\nwidth: 640\nheight: 480\n"
         "k1: 0.2624\nk2: -0.9531\np1: -0.0054\np2: 0.0026\nk3: 1.1633\n",
         (640, 480), "radtan", (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
        (EUROC_YAML, (752, 480), "radtan", (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0)),
        ("RadTan 458.654 457.296 367.215 248.375 -0.2834 0.07396 0.0002 0.00002\n752 480\n",
         (752, 480), "radtan", (-0.2834, 0.07396, 0.0002, 0.00002, 0.0)),
        ("0.535719 0.669567 0.493249 0.500409 0.897966\n1280 1024\ncrop\n640 480\n",
         (1280, 1024), "fov", (0.897966,)),
        ("KannalaBrandt 190.97 190.97 254.93 256.89 0.00348 0.000715 -0.00205 0.000203\n512 512\n",
         (512, 512), "equidistant", (0.00348, 0.000715, -0.00205, 0.000203)),
        ("Camera.type: \"KannalaBrandt8\"\nCamera.fx: 190.97\nCamera.fy: 190.97\nCamera.cx: 254.93\n"
         "Camera.cy: 256.89\nCamera.k1: 0.00348\nCamera.k2: 0.000715\nCamera.k3: -0.00205\n"
         "Camera.k4: 0.000203\nCamera.width: 512\nCamera.height: 512\n",
         (512, 512), "equidistant", (0.00348, 0.000715, -0.00205, 0.000203)),
    ],
)
def test_calibration_files_with_distortion(tmp_path, text, size, model, params) -> None:
    path = tmp_path / "camera.txt"
    path.write_text(text)
    calibration = read_calibration(path)
    assert calibration.distorted
    assert (calibration.camera.width, calibration.camera.height) == size
    assert calibration.model == model
    np.testing.assert_allclose(calibration.params, params)
    und = calibration.resolve()
    assert isinstance(und, ddso.Undistorter) and und.coverage == 1.0
    if "crop\n640 480" in text:
        assert (und.camera.width, und.camera.height) == (640, 480)
    # DSO's relative form: fx = 0.535719 * 1280, cx = 0.493249 * 1280 - 0.5.
    if model == "fov":
        assert calibration.camera.fx == pytest.approx(0.535719 * 1280)
        assert calibration.camera.cx == pytest.approx(0.493249 * 1280 - 0.5)


def test_explicit_output_camera_in_dso_file(tmp_path) -> None:
    path = tmp_path / "camera.txt"
    path.write_text("RadTan 300 300 159.5 119.5 -0.2 0.05 0 0\n320 240\n200 200 159.5 119.5 0\n320 240\n")
    und = read_calibration(path).resolve()
    assert (und.camera.fx, und.camera.fy, und.camera.cx, und.camera.cy) == (200, 200, 159.5, 119.5)
    # A pinhole file with 'none' and the input size needs no rectification.
    path.write_text("Pinhole 300 300 159.5 119.5 0\n320 240\nnone\n320 240\n")
    assert isinstance(read_calibration(path).resolve(), ddso.Camera)


MODELS = [
    ("radtan", [-0.28, 0.07, 1e-3, -5e-4]),
    ("radtan", [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]),
    ("fov", [0.9]),
    ("equidistant", [-0.01, 0.02, -0.01, 0.003]),
]


@pytest.mark.parametrize("model, params", MODELS)
def test_undistorter_points_round_trip(model, params) -> None:
    und = ddso.Undistorter(ddso.Camera(300, 300, 159.5, 119.5, 320, 240), model, params)
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.45, 0.45, size=(200, 2))
    xd = und.distort(x)
    assert np.abs(xd - x).max() > 1e-3, "the model distorts"
    np.testing.assert_allclose(und.undistort(xd), x, atol=1e-9)
    # Every rectified pixel samples inside the stored image, and the map follows the model.
    m = und.map()
    assert m.shape == (240, 320, 2)
    assert m[..., 0].min() >= 0 and m[..., 0].max() <= 319 and m[..., 1].min() >= 0 and m[..., 1].max() <= 239
    c = und.camera
    ray = np.array([[(10 - c.cx) / c.fx, (20 - c.cy) / c.fy]])
    expected = und.distort(ray)[0] * 300 + [159.5, 119.5]
    np.testing.assert_allclose(m[20, 10], expected, atol=1e-3)


def test_undistorter_pickles() -> None:
    import pickle

    und = ddso.Undistorter(ddso.Camera(300, 300, 159.5, 119.5, 320, 240), "fov", [0.8])
    back = pickle.loads(pickle.dumps(und))
    assert back.camera == und.camera and back.input_camera == und.input_camera
    assert (back.model, back.params) == (und.model, und.params)
    np.testing.assert_array_equal(back.map(), und.map())


def test_undistorter_bad_input() -> None:
    cam = ddso.Camera(300, 300, 159.5, 119.5, 320, 240)
    with pytest.raises(ddso.CalibrationError, match="unknown distortion model"):
        ddso.Undistorter(cam, "mystery", [])
    with pytest.raises(ddso.CalibrationError, match="coefficients"):
        ddso.Undistorter(cam, "radtan", [0.1])
    with pytest.raises(ddso.CalibrationError, match="not finite"):
        ddso.Undistorter(cam, "fov", [float("nan")])
    und = ddso.Undistorter(cam, "fov", [0.8])
    with pytest.raises(ddso.InvalidInput, match="calibration is for 320x240"):
        und(np.zeros((480, 640), np.uint8))
    bad = np.zeros((240, 320), np.float32)
    bad[3, 4] = np.nan
    with pytest.raises(ddso.InvalidInput, match="NaN"):
        und(bad)
    with pytest.raises(ddso.CalibrationError, match="more than"):
        ddso.Undistorter(cam, "fov", [0.8], output_size=(200000, 200000))
    with pytest.raises(ddso.CalibrationError, match="falls inside"):
        ddso.Undistorter(cam, "fov", [0.8], output=ddso.Camera(30, 30, 159.5, 119.5, 320, 240))


def _resampler(rays: np.ndarray, f: float, cx: float, cy: float, shape: tuple[int, int]):
    """Bilinear sampling of a pinhole image (focal f, centre cx, cy) at the given ideal rays."""
    mu, mv = rays[:, 0] * f + cx, rays[:, 1] * f + cy
    x0, y0 = np.floor(mu).astype(int), np.floor(mv).astype(int)
    a, b = mu - x0, mv - y0

    def sample(img: np.ndarray) -> np.ndarray:
        img = img.astype(np.float32)
        val = (img[y0, x0] * (1 - a) * (1 - b) + img[y0, x0 + 1] * a * (1 - b)
               + img[y0 + 1, x0] * (1 - a) * b + img[y0 + 1, x0 + 1] * a * b)
        return val.reshape(shape)

    return sample


def _render_through_lens(seed: int, n_frames: int, model: str, params: list[float], f: float, **render):
    """A room rendered through a lens, 480×360: each stored pixel samples a pinhole rendering
    (wide enough to cover every ray) at its ideal ray. Returns the sequence, the stored camera and
    the resampling function."""
    w, h = 480, 360
    cam = ddso.Camera(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    lens = ddso.Undistorter(cam, model, params)
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = lens.undistort(np.stack([(u.ravel() - cam.cx) / f, (v.ravel() - cam.cy) / f], 1))
    extent = np.abs(rays).max(axis=0)
    f_render = min((w / 2 - 1) / extent[0], (h / 2 - 1) / extent[1])
    seq = rendered("room", n_frames, seed, width=w, height=h, fx=f_render, fy=f_render, cx=cam.cx, cy=cam.cy, **render)
    return seq, cam, _resampler(rays, f_render, cam.cx, cam.cy, (h, w))


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _distorted_sequence(folder, seed: int, n_frames: int):
    """A room seen through a wide-angle lens with barrel distortion, stored as an image folder with
    DSO's camera.txt."""
    k1, k2, f = -0.25, 0.06, 250.0
    seq, cam, sample = _render_through_lens(seed, n_frames, "radtan", [k1, k2, 0.0, 0.0], f)
    folder.mkdir()
    for frame in seq:
        Image.fromarray(_to_uint8(sample(frame.image))).save(folder / f"{frame.index:06d}.png")
    np.savetxt(folder / "times.txt", seq.timestamps)
    (folder / "camera.txt").write_text(f"RadTan {f} {f} {cam.cx} {cam.cy} {k1} {k2} 0 0\n{cam.width} {cam.height}\ncrop\n{cam.width} {cam.height}\n")
    return seq, cam


def _ape_percent(dataset, groundtruth) -> tuple[float, ddso.Tracker]:
    tracker = ddso.Tracker(dataset.camera, photometric=dataset.photometric)
    for frame in dataset:
        tracker.track(frame.image, frame.timestamp, frame.exposure)
    res = evaluate(tracker.trajectory(), groundtruth, align="sim3")
    return 100.0 * res["ape"]["rmse"] / groundtruth.path_length(), tracker


@pytest.fixture(scope="module")
def distorted_room(tmp_path_factory):
    folder = tmp_path_factory.mktemp("lens") / "room"
    seq, cam = _distorted_sequence(folder, seed=248, n_frames=150)
    return folder, seq, cam


def test_tracking_a_distorted_camera(distorted_room) -> None:
    """Rectified frames track as well as a pinhole camera would; the same frames taken as pinhole
    (the distortion ignored) give a far worse trajectory."""
    folder, seq, cam = distorted_room
    rectified = ImageFolder(folder)
    assert rectified.undistorter is not None and rectified.stored_camera == cam
    assert rectified[0].image.dtype == np.float32
    ape, tracker = _ape_percent(rectified, seq.groundtruth)
    assert tracker.initialized_at_frame is not None and tracker.lost_events == 0
    assert ape < 0.5, f"rectified: APE {ape:.2f} % of the path"
    ape_pinhole, _ = _ape_percent(ImageFolder(folder, camera=cam), seq.groundtruth)
    assert ape_pinhole > 5 * ape, f"ignoring the distortion: APE {ape_pinhole:.2f} % vs {ape:.2f} %"


def test_cli_run_with_a_calibration_file_elsewhere(distorted_room, tmp_path) -> None:
    """``ddso run --calibration`` rectifies with a file kept apart from the images, and run.json
    records the lens."""
    import json

    from ddso.cli import main

    folder, _, cam = distorted_room
    calib = tmp_path / "wide-angle.txt"
    calib.write_text((folder / "camera.txt").read_text())
    images = tmp_path / "images"
    images.mkdir()
    for f in sorted(folder.glob("*.png"))[:30]:
        (images / f.name).symlink_to(f)
    (images / "times.txt").write_text("\n".join((folder / "times.txt").read_text().split("\n")[:30]) + "\n")
    out = tmp_path / "out"
    assert main(["run", str(images), "--prior", "none", "--calibration", str(calib), "--out", str(out), "--no-progress"]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["lens"]["model"] == "radtan"
    assert run["lens"]["stored_camera"]["fx"] == cam.fx
    assert run["camera"]["fx"] < cam.fx  # barrel distortion: the rectified view is wider
    assert main(["run", str(images), "--prior", "none", "--out", str(tmp_path / "o2"), "--no-progress"]) == 1  # no calibration


def test_tum_monovo_layout(tmp_path) -> None:
    """DSO's benchmark layout: frames in images.zip through a FOV lens, exposures in times.txt,
    gamma response and vignette; the reader rectifies frames and vignette alike, and the
    photometrically calibrated frames track."""
    import zipfile

    from ddso.datasets import TumMonoVO, open_sequence, sequence_kind

    omega, f = 0.9, 250.0
    seq, cam, sample = _render_through_lens(249, 120, "fov", [omega], f, gamma=2.2, vignetting=0.5,
                                            exposure_jumps=((60, 2.0),))
    root = tmp_path / "sequence_01"
    root.mkdir()
    with zipfile.ZipFile(root / "images.zip", "w") as z:
        for frame in seq:
            buf = io.BytesIO()
            Image.fromarray(_to_uint8(sample(frame.image))).save(buf, format="PNG")
            z.writestr(f"{frame.index:05d}.png", buf.getvalue())
    (root / "times.txt").write_text("".join(f"{i:05d} {t:.9f} {1000 * e:.6f}\n" for i, (t, e) in enumerate(zip(seq.timestamps, seq.exposures))))
    (root / "camera.txt").write_text(
        f"{f / cam.width} {f / cam.height} {(cam.cx + 0.5) / cam.width} {(cam.cy + 0.5) / cam.height} {omega}\n"
        f"{cam.width} {cam.height}\ncrop\n{cam.width} {cam.height}\n")
    (root / "pcalib.txt").write_text(" ".join("%.9g" % (255.0 * (k / 255.0) ** seq.gamma) for k in range(256)) + "\n")
    stored_vignette = sample(seq.vignette)
    Image.fromarray(np.clip(np.rint(stored_vignette / stored_vignette.max() * 65535), 0, 65535).astype(np.uint16)).save(root / "vignette.png")

    from ddso.io import save_trajectory

    save_trajectory(seq.groundtruth, root / "groundtruthSync.txt", format="tum")
    assert sequence_kind(root) == "tum-mono"
    ds = open_sequence(root)
    import pickle

    np.testing.assert_array_equal(pickle.loads(pickle.dumps(ds))[5].image, ds[5].image)
    assert isinstance(ds, TumMonoVO) and len(ds) == 120
    assert ds.undistorter is not None and ds.undistorter.model == "fov"
    assert ds.stored_camera.fx == pytest.approx(f)
    np.testing.assert_allclose(ds.exposures, 1000 * seq.exposures, rtol=1e-6)
    np.testing.assert_allclose(ds.groundtruth.poses, seq.groundtruth.poses, atol=1e-6)
    assert ds.photometric.vignette.shape == (ds.camera.height, ds.camera.width)
    # The vignette is rectified like the frames: it matches the renderer's pinhole vignette seen
    # through the rectified camera (up to the file's normalization).
    c = ds.uncropped_camera
    x0, y0, w, h = ds.crop_window
    vu, vv = np.meshgrid(np.arange(x0, x0 + w, dtype=float), np.arange(y0, y0 + h, dtype=float))
    rays = np.stack([(vu - c.cx) / c.fx, (vv - c.cy) / c.fy], -1).reshape(-1, 2)
    f_render = seq.camera.fx
    expected = _resampler(rays, f_render, cam.cx, cam.cy, (h, w))(seq.vignette)
    got = ds.photometric.vignette / 65535 * stored_vignette.max()
    assert np.abs(got - expected)[4:-4, 4:-4].max() < 0.01

    ape, tracker = _ape_percent(ds, seq.groundtruth)
    assert tracker.initialized_at_frame is not None and tracker.lost_events == 0
    assert ape < 1.0, f"TUM monoVO layout: APE {ape:.2f} % of the path"
