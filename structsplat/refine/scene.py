"""Refinement of a whole reconstruction: its frames, its Gaussians, its views' cameras and depths.

:func:`refine_reconstruction` is what ``reconstruct --refine`` and ``structsplat.refine`` run: the frames
come from the SfM the scene was placed with (:class:`FrameSource`: every registered frame the input
offered, up to ``max_frames``), or from the scene's own views where there is none; some are held back
for validation (:func:`default_validation`); the Gaussians are optimised
(:func:`structsplat.refine.loop.refine_gaussians`); the views' cameras take their refined poses and their
depth maps are rendered again from the refined Gaussians, so every output agrees with the scene.

:func:`refine_plan` decides what ``--refine auto`` does: the bundled lite model's output is refined for
:data:`AUTO_STEPS` steps, a count sized to keep ``make demo`` within 30 s on 2 cores (a fixed count, not a
time budget, so that the same input gives the same scene on any machine and under any load; a budget is
``--refine-seconds``); the official model's is left as the paper has it unless a step
count is asked; a scene with fewer than :data:`MIN_AUTO_FRAMES` frames that have cameras is not refined
(nothing would be left to validate on, and fitting two views alone does not help unseen ones).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import torch

from structsplat.inputs.frames import Frame
from structsplat.render import rasterize
from structsplat.runtime.progress import Reporter

from .frames import RefineFrames, frames_from_sfm, frames_from_views, split_frames
from .loop import RefineOptions, refine_gaussians

__all__ = ["AUTO_STEPS", "MIN_AUTO_FRAMES", "FrameSource", "RefinePlan", "default_validation", "may_refine",
           "refine_plan", "refine_reconstruction"]

#: steps of ``--refine auto`` (module doc)
AUTO_STEPS = 60
#: fewest frames with cameras for ``--refine auto`` to refine
MIN_AUTO_FRAMES = 3
#: models whose output ``--refine auto`` refines
AUTO_MODELS = ("structsplat-lite",)


@dataclass
class FrameSource:
    """The SfM a reconstruction was placed with, from which its refinement frames come.

    Args:
        sfm: the SfM result (the one the views were placed with)
        frames: the frames it saw [F]
        reference: position in ``sfm`` of the view whose camera is the world
        units_per_sfm: the scene's units per SfM unit
        view_positions: positions in ``sfm`` of the model's views [S]
        given: the cameras came from a file (their poses are not refined)
    """

    sfm: object
    frames: list[Frame]
    reference: int
    units_per_sfm: float
    view_positions: list[int]
    given: bool = False

    def refine_frames(self, size: tuple[int, int], max_frames: int | None = None) -> RefineFrames:
        """The registered frames at ``size`` (height, width), in the scene's (output) orientation."""
        return frames_from_sfm(self.sfm, self.frames, self.reference, self.units_per_sfm, size,
                               view_positions=self.view_positions, max_frames=max_frames)


@dataclass
class RefinePlan:
    """What a ``--refine`` value means for one reconstruction.

    Args:
        steps: the most steps (None: no refinement)
        seconds: the time budget (None: none)
        reason: one line saying why
    """

    steps: int | None
    seconds: float | None
    reason: str


def refine_plan(refine: str | int, model: str, frames: int, seconds: float | None = None) -> RefinePlan:
    """The refinement ``reconstruct`` runs (the module doc).

    Args:
        refine: "auto", "off" or a step count
        model: the model's name
        frames: how many frames have cameras (registered SfM frames, or the views)
        seconds: a time budget asked for (``--refine-seconds``; None: none)

    Returns:
        The plan.
    """
    if refine == "off" or refine == 0:
        return RefinePlan(None, None, "off")
    if refine != "auto":
        steps = int(refine)
        if steps < 0:
            raise ValueError(f"refine must be auto, off or a step count, got {refine!r}")
        return RefinePlan(steps, seconds, f"{steps} steps asked")
    if model not in AUTO_MODELS:
        return RefinePlan(None, None, f"auto: {model}'s output is kept as the paper has it (ask --refine STEPS)")
    if frames < MIN_AUTO_FRAMES:
        return RefinePlan(None, None, f"auto: {frames} frames have cameras, fewer than {MIN_AUTO_FRAMES} "
                                      "(one is held back to validate)")
    budget = "" if seconds is None else f" or {seconds:g} s"
    return RefinePlan(AUTO_STEPS, seconds, f"auto: {AUTO_STEPS} steps{budget} on {frames} frames")


def may_refine(refine: str | int, model: str, cameras: str, seconds: float | None = None) -> bool:
    """Whether :func:`refine_plan` may refine, as known before the frames are decoded: it does given enough
    frames with cameras, and ``auto`` has them from SfM (with ``cameras="network"`` only the views have
    cameras, rarely the three it needs)."""
    if refine_plan(refine, model, MIN_AUTO_FRAMES, seconds).steps is None:
        return False
    return refine != "auto" or cameras != "network"


def default_validation(frames: RefineFrames) -> int:
    """Frames held back by default: none with fewer than two frames beyond the views, one up to nine, else two."""
    others = len(frames) - sum(frames.views)
    return 0 if others < 2 else (1 if others < 10 else 2)


@torch.no_grad()
def _view_depths(gaussians, cameras, backend: str) -> torch.Tensor:
    g = gaussians
    out, _, _ = rasterize(g.means, g.quats, g.scales, g.opacities, g.colors, cameras.w2c_4x4.to(g.means),
                          cameras.intrinsics.to(g.means), cameras.width, cameras.height, mode="ED", backend=backend,
                          tile_meta=False)
    return out[..., 0]


def refine_reconstruction(rec, frames: RefineFrames | None = None, options: RefineOptions | None = None, *,
                          source: FrameSource | None = None, scale: float = 2.0, val: int | None = None,
                          max_frames: int | None = 60, reporter: Reporter | None = None):
    """A reconstruction refined on its frames (the module doc).

    Args:
        rec: the :class:`~structsplat.pipeline.Reconstruction`, in its output orientation
        frames: the frames to fit (None: from ``source``, else the reconstruction's views)
        options: the optimisation's settings
        source: the SfM the scene was placed with
        scale: refinement image size over the views' size
        val: frames held back for validation (None: :func:`default_validation`)
        max_frames: the most frames fitted
        reporter: progress reporter

    Returns:
        A new reconstruction: refined Gaussians, the views' refined cameras, depths rendered from them,
        ``settings["refine"]`` the record and ``timings["refine"]`` its time.
    """
    t0 = time.perf_counter()
    opts = options or RefineOptions()
    if rec.settings.get("refine"):  # refined before: its seeds are among its Gaussians already
        opts = replace(opts, seed_points=False)
    cams = rec.cameras
    size = (max(16, round(cams.height * scale)), max(16, round(cams.width * scale)))
    if frames is None:
        if source is not None:
            frames = source.refine_frames(size, max_frames)
            if source.given:
                opts = replace(opts, poses=False)
        else:
            frames = frames_from_views(rec.views, cams.extrinsics, cams.intrinsics, list(cams.names), scale)
    frames = split_frames(frames, default_validation(frames) if val is None else val)
    ref_name = cams.names[0]
    if source is not None:
        ref_name = source.frames[source.reference].name
    reference = frames.names.index(ref_name) if ref_name in frames.names else 0
    result = refine_gaussians(rec.gaussians, frames, opts, reference=reference, reporter=reporter)
    ext = cams.extrinsics.clone()
    where = {n: i for i, n in enumerate(frames.names)}
    for v, name in enumerate(cams.names):
        if name in where:
            ext[v] = result.extrinsics[where[name]].to(ext)
    cameras = replace(cams, extrinsics=ext, names=list(cams.names), roles=list(cams.roles))
    g = result.gaussians.to(rec.gaussians.means.device)
    depths = _view_depths(g, cameras, result.record["backend"]).to(rec.depths)
    record = dict(result.record, scale=scale, frames=len(frames), validation=len(frames.indices("val")))
    settings = dict(rec.settings, refine=record)
    timings = dict(rec.timings, refine=time.perf_counter() - t0)
    return replace(rec, gaussians=g, cameras=cameras, depths=depths, settings=settings, timings=timings)
