"""The Rerun view: ``ddso demo --save-rrd`` writes a recording with one entry per frame of the
camera, image, points and trajectory entities."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from ddso.cli import main
from ddso.demo import demo_sequence
from ddso.trajectory import Trajectory

rr = pytest.importorskip("rerun")


def _entries(path) -> tuple[Counter, Counter]:
    """Rows per entity path on the frame timeline, and the component names per entity."""
    from rerun.chunk import RrdReader

    rows: Counter = Counter()
    components: dict[str, set] = {}
    for chunk in RrdReader(path).stream():
        names = chunk.to_record_batch().schema.names
        components.setdefault(chunk.entity_path, set()).update(names)
        if not chunk.is_static and "frame" in names:
            rows[chunk.entity_path] += chunk.num_rows
    return rows, components


def test_demo_recording_has_every_frame(tmp_path) -> None:
    rrd = tmp_path / "out" / "demo.rrd"
    assert main(["demo", "--out", str(tmp_path / "out"), "--save-rrd", str(rrd), "--no-progress", "--mapping", "sequential"]) == 0
    frames = len(demo_sequence())
    rows, components = _entries(rrd)
    for entity in ("/world/camera", "/world/camera/image", "/world/camera/image/points", "/world/trajectory",
                   "/status/points_and_keyframes"):
        assert rows[entity] >= frames, (entity, rows[entity])
    keyframes = len(Trajectory.load(tmp_path / "out" / "ddso" / "keyframes.txt"))
    assert rows["/world/points/active"] >= keyframes  # the window changes with each keyframe
    assert rows["/world/keyframes"] >= keyframes
    assert any(c.startswith("Pinhole:") for c in components["/world/camera/image"])
    assert any(c.startswith("EncodedImage:") or c.startswith("Image:") for c in components["/world/camera/image"])
    assert any(c.startswith("Transform3D:") for c in components["/world/camera"])
    assert rows["/world/points/map"] >= 2  # re-logged as the map grows, and at the end
    assert any(c.startswith("LineStrips3D:") for c in components["/world/trajectory"])


def test_inverse_depth_colours_run_from_far_to_near() -> None:
    from ddso.viz import inverse_depth_colors

    c = inverse_depth_colors(np.array([0.1, 0.5, 1.0, 2.0]))
    assert c.shape == (4, 3) and c.dtype == np.uint8
    assert c[0, 2] > c[0, 0] and c[-1, 0] > c[-1, 2]  # far blue, near red


def test_a_viewer_without_a_display_is_refused_up_front(monkeypatch, tmp_path) -> None:
    import sys

    from ddso import Tracker
    from ddso.errors import InvalidInput
    from ddso.viz import RerunView

    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is for Linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    tracker = Tracker(demo_sequence().camera)
    with pytest.raises(InvalidInput, match="needs a display"):
        RerunView(tracker, spawn=True)
    with pytest.warns(RuntimeWarning, match="recording to the file only"):
        view = RerunView(tracker, spawn=True, save=tmp_path / "v.rrd")
    view.close()
    assert (tmp_path / "v.rrd").stat().st_size > 0
