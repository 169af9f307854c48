"""Refinement: the feed-forward Gaussians optimised on every registered frame the input offers.

:func:`refine_gaussians` (:mod:`.loop`) is the optimisation; :mod:`.frames` builds the frames it fits
(SfM frames in the scene's world, or a reconstruction's own views); :mod:`.params` is the trainable
form (log-scales, logits, SH, pose deltas).
"""

from __future__ import annotations

from .frames import RefineFrames, frames_from_sfm, frames_from_views, split_frames
from .loop import RefineOptions, RefineResult, refine_gaussians, render_frame

__all__ = ["RefineFrames", "RefineOptions", "RefineResult", "frames_from_sfm", "frames_from_views",
           "refine_gaussians", "render_frame", "split_frames"]
