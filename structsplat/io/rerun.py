"""Deprecated alias of :mod:`structsplat.outputs.rerun`; removed in the next release."""

import warnings

from structsplat.outputs.rerun import ELLIPSOID_SIGMAS, FRAME_TIMELINE, log_reconstruction, parse_target  # noqa: F401

warnings.warn("structsplat.io.rerun is deprecated: import structsplat.outputs.rerun instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
