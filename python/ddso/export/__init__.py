"""Exports of a run for 3-D reconstruction tools: a COLMAP text model (:mod:`.colmap`) and
nerfstudio's ``transforms.json`` (:mod:`.nerfstudio`). Both take the keyframes, the map points
with their observations (:class:`ddso.tracker.MapPoints`) and the keyframe images."""

from ddso.export.colmap import write_colmap
from ddso.export.images import ImageSource, write_keyframe_images
from ddso.export.nerfstudio import write_nerfstudio

__all__ = ["ImageSource", "write_colmap", "write_keyframe_images", "write_nerfstudio"]
