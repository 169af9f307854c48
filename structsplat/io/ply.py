"""Deprecated alias of :mod:`structsplat.formats.ply`; removed in the next release."""

import warnings

from structsplat.formats.ply import (  # noqa: F401
    C0,
    OPACITY_MAX,
    OPACITY_MIN,
    SCALE_MIN,
    PlyFormatError,
    f_dc_to_rgb,
    gaussians_to_ply_array,
    logit_to_opacity,
    opacity_to_logit,
    ply_array_to_gaussians,
    ply_dtype,
    ply_property_names,
    read_ply,
    read_ply_array,
    rgb_to_f_dc,
    write_ply,
    write_ply_array,
)

warnings.warn("structsplat.io.ply is deprecated: import structsplat.formats.ply instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
