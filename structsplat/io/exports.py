"""Deprecated alias of :mod:`structsplat.outputs.exports`; removed in the next release."""

import warnings

from structsplat.outputs.exports import (  # noqa: F401
    DEFAULT_EXPORT,
    EXPORT_FILES,
    EXPORT_FORMATS,
    OUTPUT_KEYS,
    parse_export,
    write_exports,
)

warnings.warn("structsplat.io.exports is deprecated: import structsplat.outputs.exports instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
