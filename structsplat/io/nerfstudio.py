"""Deprecated alias of :mod:`structsplat.formats.nerfstudio`; removed in the next release."""

import warnings

from structsplat.formats.nerfstudio import (  # noqa: F401
    OPENCV_TO_OPENGL,
    opencv_c2w_to_opengl,
    opengl_c2w_to_opencv,
    read_transforms_json,
    transforms_from_json,
    transforms_to_json,
    write_transforms_json,
)

warnings.warn("structsplat.io.nerfstudio is deprecated: import structsplat.formats.nerfstudio instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
