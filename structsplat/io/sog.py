"""Deprecated alias of :mod:`structsplat.formats.sog`; removed in the next release."""

import warnings

from structsplat.formats.sog import SOG_FILES, SogScene, read_sog, write_sog  # noqa: F401

warnings.warn("structsplat.io.sog is deprecated: import structsplat.formats.sog instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
