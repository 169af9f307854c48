"""Deprecated alias of :mod:`structsplat.formats.cameras` and :mod:`structsplat.formats.ply` (``structsplat.io``
was split into :mod:`structsplat.inputs`, :mod:`structsplat.formats`, :mod:`structsplat.outputs` and
:mod:`structsplat.runtime`); its submodules are aliases too. Removed in the next release."""

import warnings

from structsplat.formats.cameras import (  # noqa: F401
              CamerasFileError,
              read_cameras_json,
              read_scene_cameras,
              write_cameras_json,
)
from structsplat.formats.ply import read_ply, write_ply  # noqa: F401

warnings.warn("structsplat.io is deprecated: import structsplat.formats.cameras and structsplat.formats.ply instead "
              "(removed in the next release)", DeprecationWarning, stacklevel=2)
