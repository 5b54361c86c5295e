"""A COLMAP text model of a run (``cameras.txt``, ``images.txt``, ``points3D.txt``), the input
of multi-view stereo, Gaussian splatting and NeRF pipelines.

- One ``PINHOLE`` camera: the rectified (and cropped) camera the tracker used.
- One image per keyframe with its world-to-camera pose ``(qw qx qy qz, t)``, named
  ``images/<frame index>.png`` (written from the frames the tracker saw).
- One 3-D point per map point, coloured by its host intensity, with its track: the host
  keyframe's observation (the pixel the point was selected at) and one in every keyframe in which
  its photometric residual was an inlier when the point left the window (the pixel that keyframe's
  pose and the point's depth project it to, where that is inside the image and in front).

COLMAP puts pixel centres at half-integers (the image spans ``[0, w] × [0, h]``), ddso at integers;
the principal point and every observation are shifted by 0.5 on the way out. Points are placed by
their host keyframe's final pose, so every observation reprojects exactly and ``ERROR`` (COLMAP's
mean reprojection error) is 0.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ddso._core import Camera
from ddso.export.images import ImageSource, image_name, write_keyframe_images
from ddso.io import atomic_write, quaternion_from_rotation

if TYPE_CHECKING:
    from ddso.tracker import MapPoints
    from ddso.trajectory import Trajectory

#: COLMAP's pixel centres are at half-integer coordinates, ddso's at integers.
PIXEL_CENTRE = 0.5


def _number(value: float) -> str:
    return "%.17g" % float(value)


def observations(camera: Camera, keyframes: "Trajectory", points: "MapPoints") -> list[list[tuple[int, float, float]]]:
    """Per point, its track ``[(keyframe row, x, y), ...]`` in ddso pixel coordinates: the host's
    pixel first, then its projections into the observer keyframes that see it in the image."""
    row_of = {int(f): i for i, f in enumerate(keyframes.frame_indices)}
    world_to_camera = np.linalg.inv(keyframes.poses)
    tracks: list[list[tuple[int, float, float]]] = []
    for x, host, pixel, observers in zip(points.position, points.host_frame, points.pixel, points.observer_frames):
        track = [(row_of[int(host)], float(pixel[0]), float(pixel[1]))]
        for frame in observers[observers >= 0]:
            row = row_of.get(int(frame))
            if row is None:
                continue
            t = world_to_camera[row]
            p = t[:3, :3] @ x + t[:3, 3]
            if p[2] <= 0:
                continue
            u = camera.fx * p[0] / p[2] + camera.cx
            v = camera.fy * p[1] / p[2] + camera.cy
            if -0.5 <= u <= camera.width - 0.5 and -0.5 <= v <= camera.height - 0.5:
                track.append((row, u, v))
        tracks.append(track)
    return tracks


def write_colmap(directory: str | Path, camera: Camera, keyframes: "Trajectory", points: "MapPoints",
                 images: ImageSource | None = None) -> Path:
    """Write the COLMAP text model of ``keyframes`` (camera-to-world poses with frame indices)
    and ``points`` under ``directory`` (created), plus the keyframe images from ``images`` when
    given. Returns ``directory``."""
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    frames = [int(f) for f in keyframes.frame_indices]
    if images is not None:
        write_keyframe_images(root, frames, images, (camera.width, camera.height))
    with atomic_write(root / "cameras.txt") as f:
        f.write("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        f.write(f"# Number of cameras: 1\n1 PINHOLE {camera.width} {camera.height} {camera.fx!r} {camera.fy!r} "
                f"{camera.cx + PIXEL_CENTRE!r} {camera.cy + PIXEL_CENTRE!r}\n")

    tracks = observations(camera, keyframes, points)
    per_image: list[list[tuple[float, float, int]]] = [[] for _ in frames]
    track_refs: list[list[tuple[int, int]]] = []
    for point_id, track in enumerate(tracks, start=1):
        refs = []
        for row, u, v in track:
            refs.append((row + 1, len(per_image[row])))
            per_image[row].append((u + PIXEL_CENTRE, v + PIXEL_CENTRE, point_id))
        track_refs.append(refs)

    world_to_camera = np.linalg.inv(keyframes.poses)
    q = quaternion_from_rotation(world_to_camera[:, :3, :3]) if len(frames) else np.zeros((0, 4))  # x y z w
    with atomic_write(root / "images.txt") as f:
        f.write("# Image list with two lines of data per image:\n"
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
                "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
                f"# Number of images: {len(frames)}, written by ddso\n")
        for row, frame in enumerate(frames):
            qx, qy, qz, qw = q[row]
            pose = " ".join(_number(v) for v in (qw, qx, qy, qz, *world_to_camera[row, :3, 3]))
            f.write(f"{row + 1} {pose} 1 {image_name(frame)}\n")
            f.write(" ".join(f"{u:.4f} {v:.4f} {pid}" for u, v, pid in per_image[row]) + "\n")

    gray = np.asarray(points.intensity, dtype=np.uint8)
    with atomic_write(root / "points3D.txt") as f:
        f.write("# 3D point list with one line of data per point:\n"
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
                f"# Number of points: {len(tracks)}\n")
        for point_id, (x, g, refs) in enumerate(zip(points.position, gray, track_refs), start=1):
            track = " ".join(f"{image_id} {idx}" for image_id, idx in refs)
            f.write(f"{point_id} {' '.join(_number(v) for v in x)} {g} {g} {g} 0 {track}\n")
    return root
