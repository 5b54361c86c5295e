"""Photometric calibration: DSO's pcalib.txt / vignette.png are read, cropped like the images
and undone by the tracker; bad files are clear errors; a vignette is estimated online where none is
given. Seeds 250-254, 257-259."""

from __future__ import annotations

import numpy as np
import pytest

import ddso
from ddso.datasets import KittiOdometry
from ddso.evaluation import evaluate
from ddso.photometric import PhotometricCalibration
from tests.conftest import rendered


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    seq = rendered("driving", 80, 250, ramp_frames=20, vignetting=0.5, gamma=2.2)
    return seq, seq.write_kitti(tmp_path_factory.mktemp("vig") / "seq")


def test_calibration_files_are_read_and_used(folder) -> None:
    seq, path = folder
    data = KittiOdometry(path)
    assert data.photometric is not None and data.photometric.vignette.shape == (data.camera.height, data.camera.width)
    assert data.exposures is not None and data[5].exposure == pytest.approx(seq.exposures[5])
    errors = {}
    for use in (True, False):
        tracker = ddso.Tracker(data.camera, photometric=data.photometric if use else None)
        for f in data:
            tracker.track(f.image, f.timestamp, f.exposure if use else None)
        assert tracker.lost_events == 0
        errors[use] = evaluate(tracker.trajectory(), data.groundtruth, align="sim3")["ape"]["rmse"]
    length = data.groundtruth.path_length()
    assert errors[True] < 0.01 * length
    # Undoing a strong vignette and gamma should not make things worse.
    assert errors[True] <= errors[False] * 1.2 + 1e-3


def test_odometry_checks_the_calibration() -> None:
    # (That G⁻¹(I)/V is undone exactly is a Rust unit test of ddso-core's photometric module.)
    import ddso._core as core

    h, w = 96, 128
    yy, xx = np.mgrid[0:h, 0:w]
    vignette = (1.0 - 0.2 * (((xx - 63.5) / 64) ** 2 + ((yy - 47.5) / 48) ** 2)).astype(np.float32)
    g_inv = list((np.arange(256) / 255.0) ** 2.2)
    cam = ddso.Camera(100, 100, 63.5, 47.5, w, h)
    core.Odometry(cam, None, g_inv, vignette)
    with pytest.raises(ddso.CalibrationError, match="vignette"):
        core.Odometry(cam, None, g_inv, vignette[:, :100].copy())
    with pytest.raises(ddso.CalibrationError, match="non-decreasing"):
        core.Odometry(cam, None, g_inv[::-1], None)
    with pytest.raises(ddso.CalibrationError, match="256"):
        core.Odometry(cam, None, g_inv[:10], None)


def test_bad_calibration_files_are_dataset_errors(tmp_path) -> None:
    (tmp_path / "pcalib.txt").write_text("1 2 3\n")
    with pytest.raises(ddso.DatasetError, match="256"):
        PhotometricCalibration.load(tmp_path)
    (tmp_path / "pcalib.txt").write_text("a b c\n")
    with pytest.raises(ddso.DatasetError):
        PhotometricCalibration.load(tmp_path)
    assert PhotometricCalibration.load(tmp_path / "nothing") is None


def test_dark_frames_are_brightened_and_track_as_well_as_bright_ones() -> None:
    """A rendered room and a drive at 12 % of their brightness (8-bit, the brightest pixel about
    30): the photometric thresholds are absolute grey levels, and without the gain
    (`dark_frame_threshold` 0) the room's map came at frame 45, 0.14 m off, and the drive never
    had one; brightened, with the gain passed on as exposure, both track about as at full
    brightness (measured: room 4.6 mm from frame 10, drive 19 mm from frame 7)."""
    from ddso.evaluation import ape

    for kind, seed, size, bound in (("room", 257, (320, 240), 0.005), ("driving", 258, (480, 160), 0.05)):
        seq = rendered(kind, 120, seed, width=size[0], height=size[1])
        dark = [np.round(f.image.astype(np.float32) * 0.12).astype(np.uint8) for f in seq]
        assert max(int(im.max()) for im in dark) < 40

        def track(settings=None, frames=dark):
            tracker = ddso.Tracker(seq.camera, settings=settings)
            for image, frame in zip(frames, seq):
                tracker.track(image, frame.timestamp)
            return tracker

        bright = track(frames=[f.image for f in seq])
        brightened = track()
        assert brightened.initialized_at_frame is not None and brightened.lost_events == 0
        full, got = ape(bright.trajectory(), seq.groundtruth)["rmse"], ape(brightened.trajectory(), seq.groundtruth)["rmse"]
        assert got < bound and got < 3.0 * full + 0.003, (kind, full, got)
        unlit = track({"dark_frame_threshold": 0})
        if unlit.initialized_at_frame is not None:
            assert ape(unlit.trajectory(), seq.groundtruth)["rmse"] > 5.0 * got, "the case no longer needs the gain"


def test_the_dark_frame_gain_is_held_and_validated() -> None:
    gain = ddso._core.DarkFrameGain(128.0, 200.0, 8.0)
    dark = np.full((48, 64), 40, np.uint8)
    assert gain.update(dark) == pytest.approx(5.0)
    # Within range with the gain in use: held (RMSEs stay comparable between frames).
    assert gain.update(np.full((48, 64), 30, np.uint8)) == pytest.approx(5.0)
    assert gain.update(np.full((48, 64), 250, np.uint8)) == 1.0
    assert gain.update(np.zeros((48, 64), np.uint8)) == 8.0
    with pytest.raises(ddso.InvalidInput):
        ddso._core.DarkFrameGain(200.0, 100.0, 8.0)
    for name, value in (("dark_frame_threshold", -1.0), ("dark_frame_target", 300.0), ("dark_frame_max_gain", 0.5)):
        with pytest.raises(ddso.InvalidInput, match=name):
            ddso.Tracker(ddso.Camera(300, 300, 160, 120, 320, 240), settings={name: value})


def _track(seq, **settings):
    tracker = ddso.Tracker(seq.camera, settings=settings)
    for k in range(len(seq)):
        tracker.track(seq.images[k], seq.timestamps[k])
    return tracker, evaluate(tracker.trajectory(), seq.groundtruth, align="sim3")["ape"]["rmse"]


@pytest.mark.parametrize("vignetting", [0.2, 0.0])
def test_the_vignette_estimated_online_is_the_camera_s_and_none_where_there_is_none(vignetting) -> None:
    # A room circled by a camera whose lens darkens the corners to 1 - vignetting (the raw
    # images, as most cameras give them: the map's scale bends with the vignette).
    seq = rendered("room", 180, 259, orbit=True, width=320, height=240, speed=0.6, vignetting=vignetting)
    plain, error_plain = _track(seq, online_vignetting=False)
    online, error_online = _track(seq)  # on by default
    assert plain.stats()["online_vignetting_at_corner"] is None
    corner = online.stats()["online_vignetting_at_corner"]
    assert online.lost_events == 0
    # Keeping the keyframes' images for the refinement changes nothing online; the refinement
    # starts from the online estimate (keyframes kept before it get it divided out too) and
    # refines it over the whole map.
    kept, _ = _track(seq, keep_keyframe_images=True)
    assert kept.stats()["online_vignetting_at_corner"] == corner
    np.testing.assert_array_equal(kept.trajectory().poses, online.trajectory().poses)
    refined = kept.refine(iterations=10)
    assert refined.final_energy <= refined.initial_energy
    error_refined = evaluate(refined.trajectory, seq.groundtruth, align="sim3")["ape"]["rmse"]
    assert error_refined <= error_online * 1.02 + 1e-4, (error_refined, error_online)
    if vignetting > 0:
        # Found, close to the lens's 0.8 at the corners, and the trajectory is better for it.
        assert corner is not None and 0.75 <= corner <= 0.93, corner
        assert error_online < 0.8 * error_plain, (error_online, error_plain)
        assert refined.vignetting_at_corner is not None and 0.75 <= refined.vignetting_at_corner <= 0.86, refined.vignetting_at_corner
    else:
        # Nothing to find: the held-out check refuses it and the run is the plain one.
        assert corner is None and (refined.vignetting_at_corner is None or refined.vignetting_at_corner > 0.97)
        np.testing.assert_array_equal(online.trajectory().poses, plain.trajectory().poses)
