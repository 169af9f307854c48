"""Re-rendering a saved scene without the model: its views, or a new fly-through.

The scene is read by :func:`structsplat.formats.scene.load_scene`.
"""

from __future__ import annotations

from pathlib import Path

import cv2

from structsplat.formats.depth import colorize_depth, robust_near_far
from structsplat.outputs.flythrough import FlythroughOptions, render_frames, write_flythrough
from structsplat.runtime.atomic import atomic_path
from structsplat.runtime.progress import Reporter
from structsplat.types import Cameras, Gaussians


def write_views(gaussians: Gaussians, cameras: Cameras, out: Path, *, backend: str = "auto",
                 depth: bool = True, reporter: Reporter | None = None) -> list[Path]:
    """Render every camera to ``out/NAME.png`` (and ``out/NAME_depth.png``, colourised), atomically each.

    Args:
        gaussians: the scene [N]
        cameras: the views to render [S]
        out: output folder
        backend: render backend
        depth: also write colourised expected depth
        reporter: progress reporter
    """
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (rgb, d, valid) in zip(cameras.names, render_frames(gaussians, cameras, backend=backend,
                                                                  with_depth=depth, reporter=reporter),
                                     strict=True):
        with atomic_path(out / f"{name}.png") as tmp:
            cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        written.append(out / f"{name}.png")
        if d is not None:
            d = d.copy()
            d[~valid] = 0
            near, far = robust_near_far(d)
            with atomic_path(out / f"{name}_depth.png") as tmp:
                cv2.imwrite(str(tmp), cv2.cvtColor(colorize_depth(d, near, far), cv2.COLOR_RGB2BGR))
            written.append(out / f"{name}_depth.png")
    return written


def render_flythrough(gaussians: Gaussians, cameras: Cameras, path: Path, options: FlythroughOptions,
                      reporter: Reporter | None = None) -> Path:
    """A new fly-through of a saved scene (see :func:`structsplat.outputs.flythrough.write_flythrough`)."""
    sources = cameras.subset([i for i, r in enumerate(cameras.roles) if r == "source"] or list(range(len(cameras))))
    return write_flythrough(path, gaussians, sources, options, reporter=reporter)[0]
