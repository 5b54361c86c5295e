"""nerfstudio's ``transforms.json`` for a run: every keyframe's image with its camera-to-world
pose, plus the map as ``sparse_pc.ply`` (nerfstudio's splatfacto starts from it).

nerfstudio follows the OpenGL/Blender camera convention (x right, y up, looking down −z), ddso
the computer-vision one (x right, y down, looking down +z): the pose's y and z axes are negated.
Intrinsics use nerfstudio's pixel convention (the image spans ``[0, w] × [0, h]``, as COLMAP's).
The world frame is the tracker's; nerfstudio's data parser re-centres and orients it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ddso._core import Camera
from ddso.export.colmap import PIXEL_CENTRE
from ddso.export.images import ImageSource, image_name, write_keyframe_images
from ddso.io import atomic_write, save_ply

if TYPE_CHECKING:
    from ddso.tracker import MapPoints
    from ddso.trajectory import Trajectory

#: Camera-frame change from the computer-vision convention to OpenGL's.
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])

#: The point cloud's file name inside the export directory.
POINT_CLOUD = "sparse_pc.ply"


def write_nerfstudio(directory: str | Path, camera: Camera, keyframes: "Trajectory", points: "MapPoints | None" = None,
                     images: ImageSource | None = None) -> Path:
    """Write ``transforms.json`` (and ``sparse_pc.ply`` when ``points`` are given, the keyframe
    images when ``images`` are) under ``directory``. Returns the path of ``transforms.json``."""
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    frames = [int(f) for f in keyframes.frame_indices]
    if images is not None:
        write_keyframe_images(root, frames, images, (camera.width, camera.height))
    data: dict = {
        "camera_model": "OPENCV",
        "fl_x": camera.fx,
        "fl_y": camera.fy,
        "cx": camera.cx + PIXEL_CENTRE,
        "cy": camera.cy + PIXEL_CENTRE,
        "w": camera.width,
        "h": camera.height,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": [
            {"file_path": image_name(frame), "transform_matrix": (pose @ OPENCV_TO_OPENGL).tolist(), "frame_index": frame}
            for frame, pose in zip(frames, np.asarray(keyframes.poses))
        ],
    }
    if points is not None:
        save_ply(root / POINT_CLOUD, points.position, colors=np.repeat(np.asarray(points.intensity)[:, None], 3, axis=1))
        data["ply_file_path"] = POINT_CLOUD
    path = root / "transforms.json"
    with atomic_write(path) as f:
        json.dump(data, f, indent=2)
        f.write("\n")
    return path
