"""Deprecated alias of :mod:`structsplat.outputs.viewer`; removed in the next release."""

import warnings

from structsplat.outputs.viewer import (  # noqa: F401
    VIEWER_FILE,
    ViewerScene,
    scene_target,
    spz_bytes,
    viewer_config,
    viewer_html,
    write_viewer,
)

warnings.warn("structsplat.io.viewer is deprecated: import structsplat.outputs.viewer instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
