"""COLMAP and nerfstudio exports, read back with pycolmap, on a rendered room (seed 230, shared
with test_cli) whose exact depths tell whether the exported points are where the scene is."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ddso import Tracker
from ddso.errors import InvalidInput
from ddso.evaluation import alignment_transform
from ddso.io import load_ply
from tests.conftest import rendered


@pytest.fixture(scope="module")
def run():
    seq = rendered("room", 60, 230)
    tracker = Tracker(seq.camera)
    for frame in seq:
        tracker.track(frame.image, frame.timestamp)
    return seq, tracker


def test_map_points_lie_on_the_rendered_surfaces(run) -> None:
    seq, tracker = run
    points = tracker.map_points()
    keyframes = tracker.keyframes()
    assert len(points) > 1000 and set(points.host_frame) <= set(keyframes.frame_indices)
    assert (points.observer_frames >= 0).sum(axis=1).mean() >= 2  # most points have a track
    # Host depth of each point against the renderer's depth at its pixel.
    u, v = np.rint(points.pixel).astype(int).T
    truth = seq.depths[points.host_frame, v, u]
    ratio = (1.0 / points.idepth) / truth
    ratio /= np.median(ratio)  # the monocular scale
    assert np.median(np.abs(ratio - 1)) < 0.03, np.median(np.abs(ratio - 1))


def test_colmap_model_reads_back_with_consistent_poses_and_projections(run, tmp_path) -> None:
    pycolmap = pytest.importorskip("pycolmap")
    seq, tracker = run
    root = tracker.save_colmap(tmp_path / "colmap", images=seq)
    rec = pycolmap.Reconstruction(str(root))
    keyframes = tracker.keyframes()
    points = tracker.map_points()
    assert len(rec.cameras) == 1 and len(rec.images) == len(keyframes) and len(rec.points3D) == len(points)
    cam = rec.cameras[1]
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (seq.camera.width, seq.camera.height)
    assert list(cam.params) == pytest.approx([seq.camera.fx, seq.camera.fy, seq.camera.cx + 0.5, seq.camera.cy + 0.5])
    by_name = {im.name: im for im in rec.images.values()}
    for frame, pose in zip(keyframes.frame_indices, keyframes.poses):
        im = by_name[f"images/{frame:06d}.png"]
        assert (root / im.name).is_file()
        assert np.abs(im.cam_from_world().matrix() - np.linalg.inv(pose)[:3]).max() < 1e-9
    errors = []
    for p in rec.points3D.values():
        for el in p.track.elements:
            im = rec.images[el.image_id]
            xy = cam.img_from_cam(im.cam_from_world() * p.xyz)
            errors.append(np.linalg.norm(xy - im.points2D[el.point2D_idx].xy))
    assert len(errors) > 2 * len(points)  # tracks beyond the host observation
    assert np.median(errors) <= 1.0 and np.max(errors) < 1e-3
    # The keyframe poses are the trajectory's: aligned to the ground truth they are within 2 % of the path.
    t = alignment_transform(keyframes, seq.groundtruth)
    centres = np.array([im.projection_center() for im in by_name.values()])
    aligned = (t[:3, :3] @ centres.T).T + t[:3, 3]
    truth = seq.poses[[int(n[7:13]) for n in by_name]][:, :3, 3]
    assert np.sqrt(np.mean(np.sum((aligned - truth) ** 2, axis=1))) < 0.02 * seq.groundtruth.path_length()


def test_nerfstudio_transforms_list_every_keyframe_with_its_file(run, tmp_path) -> None:
    seq, tracker = run
    path = tracker.save_nerfstudio(tmp_path / "ns", images=seq)
    data = json.loads(path.read_text())
    keyframes = tracker.keyframes()
    assert [f["frame_index"] for f in data["frames"]] == keyframes.frame_indices.tolist()
    for frame, pose in zip(data["frames"], keyframes.poses):
        assert (path.parent / frame["file_path"]).is_file()
        # OpenGL camera axes: y and z flipped.
        assert np.abs(np.array(frame["transform_matrix"]) @ np.diag([1, -1, -1, 1]) - pose).max() < 1e-12
    assert (data["w"], data["h"], data["fl_x"]) == (seq.camera.width, seq.camera.height, seq.camera.fx)
    assert len(load_ply(path.parent / data["ply_file_path"]).points) == len(tracker.map_points())


def test_export_refuses_images_of_another_size(run, tmp_path) -> None:
    _, tracker = run
    with pytest.raises(InvalidInput, match="image is 32×16"):
        tracker.save_colmap(tmp_path / "c", images=lambda i: np.zeros((16, 32), np.uint8))
    with pytest.raises(InvalidInput, match="no image for keyframe"):
        tracker.save_colmap(tmp_path / "c", images={})
