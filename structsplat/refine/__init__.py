"""Refinement: the feed-forward Gaussians optimised on every registered frame the input offers.

:func:`refine_gaussians` (:mod:`.loop`) is the optimisation; :mod:`.frames` builds the frames it fits
(SfM frames in the scene's world, or a reconstruction's own views); :mod:`.params` is the trainable
form (log-scales, logits, SH, pose deltas); :mod:`.scene` refines a whole reconstruction and decides
what ``--refine auto`` does; :mod:`.saved` finds the frames of a saved scene for ``structsplat refine``.

The package is callable: ``structsplat.refine(rec, ...)`` is :func:`refine` (the public API promised
by the project; the module's class is swapped for a callable one at the end of this file, because a
package attribute cannot be a function once the subpackage of the same name is imported).
"""

from __future__ import annotations

import os
import sys
import types

from .frames import RefineFrames, Similarity, frames_from_sfm, frames_from_views, split_frames
from .loop import RefineOptions, RefineResult, refine_gaussians, render_frame

__all__ = ["RefineFrames", "RefineOptions", "RefineResult", "Similarity", "frames_from_sfm", "frames_from_views",
           "refine", "refine_gaussians", "render_frame", "split_frames"]


def refine(rec, frames=None, *, steps: int = 300, seconds: float | None = None, sh_degree: int = 0,
           options: RefineOptions | None = None, scale: float = 2.0, val: int | None = None, reporter=None):
    """A reconstruction's Gaussians optimised on its frames; returns a new :class:`~structsplat.pipeline.Reconstruction`.

    Args:
        rec: the reconstruction (from :func:`structsplat.reconstruct`, or read back with
            :func:`structsplat.pipeline.load_reconstruction`)
        frames: None (the SfM frames ``reconstruct`` placed it with, else its own views), an input (a photo
            folder, glob, list or video: SfM over it, brought onto the scene by its views) or
            :class:`RefineFrames`
        steps: the most steps
        seconds: a time budget
        sh_degree: SH degree optimised
        options: the other settings (``steps``, ``seconds`` and ``sh_degree`` above win)
        scale: refinement image size over the views' size
        val: frames held back for validation (None: one or two where there are frames beyond the views)
        reporter: progress reporter

    Returns:
        The refined reconstruction (``settings["refine"]`` holds the record).
    """
    from dataclasses import replace

    from .saved import frames_for_scene
    from .scene import refine_reconstruction

    opts = replace(options or RefineOptions(), steps=steps, seconds=seconds, sh_degree=sh_degree)
    source = None
    if frames is None:
        source = rec.frame_source
    elif isinstance(frames, (str, os.PathLike)):
        size = (max(16, round(rec.cameras.height * scale)), max(16, round(rec.cameras.width * scale)))
        frames = frames_for_scene(rec, frames, size)
    return refine_reconstruction(rec, frames, opts, source=source, scale=scale, val=val, reporter=reporter)


class _CallablePackage(types.ModuleType):
    """``structsplat.refine(...)`` calls :func:`refine` (module doc)."""

    def __call__(self, *args, **kwargs):
        return refine(*args, **kwargs)


sys.modules[__name__].__class__ = _CallablePackage
