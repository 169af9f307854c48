"""Deprecated alias of :mod:`structsplat.inputs.frames` and :mod:`structsplat.inputs.selection`; removed in the
next release."""

import warnings

from structsplat.inputs.frames import (  # noqa: F401
    IMAGE_EXTENSIONS,
    Frame,
    FramesError,
    exif_orientation,
    gather_frames,
    load_frames,
    load_image,
)
from structsplat.inputs.selection import sample_views  # noqa: F401

warnings.warn("structsplat.io.frames is deprecated: import structsplat.inputs.frames and structsplat.inputs.selection "
              "instead (removed in the next release)", DeprecationWarning, stacklevel=2)
