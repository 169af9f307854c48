"""Deprecated alias of :mod:`structsplat.outputs.flythrough`; removed in the next release."""

import warnings

from structsplat.outputs.flythrough import (  # noqa: F401
    MIN_SIDE,
    FlythroughOptions,
    default_size,
    render_frames,
    write_flythrough,
)

warnings.warn("structsplat.flythrough is deprecated: import structsplat.outputs.flythrough instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
