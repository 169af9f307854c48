"""Fly-through videos: a camera path from the source cameras, rendered frame by frame, encoded.

Used by ``reconstruct`` and ``render``; the path comes from ``geometry.trajectory``, the frames from
``render.rasterize`` (any backend), the file from ``outputs.video.VideoWriter`` (H.264, atomic).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from structsplat.geometry.trajectory import make_trajectory
from structsplat.outputs.video import VideoWriter
from structsplat.render import rasterize
from structsplat.runtime.progress import Reporter
from structsplat.types import Cameras, Gaussians


@dataclass(frozen=True)
class FlythroughOptions:
    """How the fly-through is made.

    Args:
        trajectory: "interpolate", "orbit", "spiral" or "wander"
        frames: number of frames
        fps: frames per second
        size: output (width, height); None keeps the views' size, scaled up by a whole factor where its
            shorter side is under ``MIN_SIDE`` (a 112×196 model gives a 224×392 video, not a thumbnail)
        with_depth: put a colourised expected-depth image beside the RGB
        backend: render backend ("auto", "cpu", "torch", "gsplat")
        frames_dir: also save every frame as PNG there
    """

    trajectory: str = "interpolate"
    frames: int = 60
    fps: float = 30.0
    size: tuple[int, int] | None = None
    with_depth: bool = False
    backend: str = "auto"
    frames_dir: Path | None = None


#: shorter side below which the default fly-through size is the views' size times a whole factor
MIN_SIDE = 200


def default_size(width: int, height: int) -> tuple[int, int]:
    """The fly-through (width, height) for views of this size when ``--size`` is not given."""
    factor = max(1, -(-MIN_SIDE // max(1, min(width, height))))
    return width * factor, height * factor


def gaussians_center(gaussians: Gaussians) -> torch.Tensor:
    """A robust centre of the scene: the opacity-weighted median of the means (sampled) [3]."""
    means = gaussians.means
    keep = gaussians.opacities > 0.1
    sel = means[keep] if int(keep.sum()) > 100 else means
    step = max(1, sel.shape[0] // 200_000)
    return sel[::step].float().median(dim=0).values.to(means.dtype)


def render_frames(gaussians: Gaussians, cameras: Cameras, *, backend: str = "auto",
                  with_depth: bool = False, reporter: Reporter | None = None):
    """Render each camera; yields (rgb uint8 [H, W, 3], depth float32 [H, W] or None, valid [H, W]).

    Args:
        gaussians: the scene [N]
        cameras: one camera per frame [F]
        backend: render backend
        with_depth: also return the expected depth
        reporter: progress reporter
    """
    reporter = reporter or Reporter()
    task = reporter.task("rendering fly-through", total=len(cameras))
    viewmats = cameras.w2c_4x4.to(gaussians.means)
    ks = cameras.intrinsics.to(gaussians.means)
    mode = "RGB+ED" if with_depth else "RGB"
    for i in range(len(cameras)):
        with torch.no_grad():
            img, alpha, _ = rasterize(gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities,
                                      gaussians.colors, viewmats[i:i + 1], ks[i:i + 1], cameras.width,
                                      cameras.height, mode=mode, backend=backend, tile_meta=False)
        rgb = (img[0, :, :, :3].clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        depth = valid = None
        if with_depth:
            depth = img[0, :, :, 3].float().cpu().numpy()
            valid = alpha[0, :, :, 0].cpu().numpy() > 0.5
        reporter.advance(task)
        yield rgb, depth, valid
    reporter.done(task)


def write_flythrough(path: Path, gaussians: Gaussians, cameras: Cameras, options: FlythroughOptions,
                     reporter: Reporter | None = None,
                     depth_range: tuple[float, float] | None = None,
                     keep_frames: list[np.ndarray] | None = None) -> tuple[Path, Cameras]:
    """Make the camera path, render it and write the video atomically.

    Args:
        path: output .mp4
        gaussians: the scene [N]
        cameras: the source cameras, in path order [S]
        options: fly-through settings
        reporter: progress reporter
        depth_range: fixed (near, far) for colourising depth, so colours do not flicker between frames
        keep_frames: if given, receives every RGB frame (uint8 [H, W, 3]), e.g. for a rerun recording

    Returns:
        (the video path, the path's cameras).
    """
    width, height = options.size if options.size else default_size(cameras.width, cameras.height)
    path_cams = make_trajectory(cameras, options.trajectory, options.frames, width=width, height=height,
                                center=gaussians_center(gaussians).to(cameras.extrinsics))
    with VideoWriter(path, options.fps, frames_dir=options.frames_dir, depth_range=depth_range) as writer:
        for rgb, depth, valid in render_frames(gaussians, path_cams, backend=options.backend,
                                               with_depth=options.with_depth, reporter=reporter):
            if keep_frames is not None:
                keep_frames.append(rgb)
            if depth is not None:
                writer.write(rgb, depth=np.nan_to_num(depth), valid=valid)
            else:
                writer.write(rgb)
    return path, path_cams
