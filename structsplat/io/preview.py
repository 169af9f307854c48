"""Deprecated alias of :mod:`structsplat.outputs.preview`; removed in the next release."""

import warnings

from structsplat.outputs.preview import compose_preview, novel_view_indices, write_preview  # noqa: F401

warnings.warn("structsplat.io.preview is deprecated: import structsplat.outputs.preview instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
