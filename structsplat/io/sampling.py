"""Deprecated alias of :mod:`structsplat.inputs.selection`; removed in the next release."""

import warnings

from structsplat.inputs.selection import STRATEGIES, check_distinct, in_range, sample_views, sharpness  # noqa: F401

warnings.warn("structsplat.io.sampling is deprecated: import structsplat.inputs.selection instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
