"""Photometric calibration: DSO's pcalib.txt / vignette.png are read, cropped like the images
and undone by the tracker; bad files are clear errors. Seeds 250-254."""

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
