"""Reading and writing: frames, PLY, cameras, depth maps, video, rerun."""

from structsplat.io.cameras import CamerasFileError, read_cameras_json, read_scene_cameras, write_cameras_json  # noqa: F401
from structsplat.io.ply import read_ply, write_ply  # noqa: F401
