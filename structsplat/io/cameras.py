"""Deprecated alias of :mod:`structsplat.formats.cameras`; removed in the next release."""

import warnings

from structsplat.formats.cameras import (  # noqa: F401
    CONVENTIONS,
    FORMAT_NAME,
    FORMAT_VERSION,
    CamerasFileError,
    CamerasMeta,
    SceneCameras,
    ViewMeta,
    cameras_from_json,
    cameras_to_json,
    read_cameras_json,
    read_scene_cameras,
    write_cameras_json,
)

warnings.warn("structsplat.io.cameras is deprecated: import structsplat.formats.cameras instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
