"""Deprecated alias of :mod:`structsplat.formats.colmap`; removed in the next release."""

import warnings

from structsplat.formats.colmap import (  # noqa: F401
    read_colmap_points3d,
    read_colmap_text,
    select_points,
    write_colmap_text,
)

warnings.warn("structsplat.io.colmap is deprecated: import structsplat.formats.colmap instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
