"""The EuRoC MAV reader, on a rendered room written in EuRoC's layout (radial-tangential
distortion applied to the stored images, EuRoC's body-to-camera transform). Seed 230 (shared with
test_cli's room)."""

from __future__ import annotations

import numpy as np
import pytest

from ddso import Tracker
from ddso.datasets import EurocMav, open_sequence, sequence_kind
from ddso.errors import DatasetError
from ddso.evaluation import ape
from tests.conftest import rendered

DISTORTION = (-0.06, 0.012, 0.0004, -0.0003)


@pytest.fixture(scope="module")
def euroc(tmp_path_factory):
    seq = rendered("room", 60, 230)
    return seq, seq.write_euroc(tmp_path_factory.mktemp("euroc") / "room_easy", distortion=DISTORTION)


def test_layout_is_detected_from_the_sequence_or_its_mav0_folder(euroc) -> None:
    _, root = euroc
    assert sequence_kind(root) == "euroc"
    assert sequence_kind(root / "mav0") == "euroc"
    ds = open_sequence(root / "mav0")
    assert isinstance(ds, EurocMav) and ds.name == "room_easy" and len(ds) == 60


def test_groundtruth_is_the_camera_pose_after_the_body_to_camera_transform(euroc) -> None:
    seq, root = euroc
    ds = EurocMav(root)
    # The file holds body poses; T_BS is far from the identity (EuRoC's cam0 is turned by 90°).
    assert np.abs(ds.body_to_camera[:3, :3] - np.eye(3)).max() > 0.5
    assert np.abs(ds.groundtruth.poses - seq.poses).max() < 1e-9
    # Nanosecond stamps near 1.4e18: seconds keep sub-microsecond steps.
    assert np.abs(np.diff(ds.timestamps) - np.diff(seq.timestamps)).max() < 1e-6


def test_distorted_frames_are_rectified_and_track(euroc) -> None:
    seq, root = euroc
    ds = open_sequence(root)
    assert ds.undistorter is not None and ds.undistorter.model == "radtan"
    assert ds.undistorter.params[:4] == pytest.approx(DISTORTION)
    stored = ds.stored_camera
    assert (stored.fx, stored.cx) == pytest.approx((seq.camera.fx, seq.camera.cx))
    tracker = Tracker(ds.camera)
    for frame in ds:
        tracker.track(frame.image, frame.timestamp)
    result = ape(tracker.trajectory(), ds.groundtruth)
    assert result["frames"] >= 50
    assert result["rmse"] < 0.01 * seq.groundtruth.path_length()


def test_malformed_files_are_named(euroc, tmp_path) -> None:
    import shutil

    _, root = euroc
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    sensor = bad / "mav0" / "cam0" / "sensor.yaml"
    sensor.write_text(sensor.read_text().replace("data: [", "data: [2.0, "))
    with pytest.raises(DatasetError, match="T_BS"):
        EurocMav(bad)
    listing = bad / "mav0" / "cam0" / "data.csv"
    listing.write_text(listing.read_text() + "12x,missing.png\n")
    shutil.copy(root / "mav0" / "cam0" / "sensor.yaml", sensor)
    with pytest.raises(DatasetError, match="not an integer"):
        EurocMav(bad)
    with pytest.raises(DatasetError, match="not an EuRoC sequence"):
        EurocMav(tmp_path)
