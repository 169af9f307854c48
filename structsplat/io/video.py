"""Deprecated alias of :mod:`structsplat.inputs.video` and :mod:`structsplat.outputs.video` and :mod:`structsplat.formats.depth`; removed in the next release."""

import warnings

from structsplat.formats.depth import colorize_depth  # noqa: F401
from structsplat.inputs.video import (  # noqa: F401
    VideoError,
    VideoInfo,
    frame_timestamps,
    iter_frames,
    keyframe_indices,
    probe_video,
    read_frames,
)
from structsplat.outputs.video import VideoWriter, write_video  # noqa: F401

warnings.warn("structsplat.io.video is deprecated: import structsplat.inputs.video and structsplat.outputs.video and structsplat.formats.depth instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
