"""Deprecated alias of :mod:`structsplat.formats.depth`; removed in the next release."""

import warnings

from structsplat.formats.depth import (  # noqa: F401
    PNG_MAX,
    DepthFileError,
    colorize_depth,
    decode_depth_png16,
    depth_png_scale,
    encode_depth_png16,
    read_depth_npy,
    read_depth_png16,
    robust_near_far,
    write_depth_maps,
    write_depth_npy,
    write_depth_png16,
    write_depth_preview,
)

warnings.warn("structsplat.io.depth is deprecated: import structsplat.formats.depth instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
