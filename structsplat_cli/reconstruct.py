"""``structsplat reconstruct INPUT``: photos or a video in; splats, cameras, depths, video out."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from structsplat_cli import options as opt
from structsplat_cli.errors import run_guarded


def reconstruct(
    input: str = typer.Argument(..., help="A folder of images, a glob, a text file listing paths, or a video."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (must not exist unless --force)."),
    views: int = opt.VIEWS,
    strategy: str = opt.STRATEGY,
    start: str = typer.Option(None, "--start", help="First frame: a frame number, or seconds such as 2.5s."),
    end: str = typer.Option(None, "--end", help="Last frame: a frame number, or seconds such as 10s."),
    every: int = typer.Option(1, "--every", help="Consider only every K-th frame."),
    model: str = opt.MODEL,
    device: str = opt.DEVICE,
    dtype: str = opt.DTYPE,
    low_memory: bool = opt.LOW_MEMORY,
    force: bool = typer.Option(False, "--force", help="Replace an existing output folder."),
    no_flythrough: bool = typer.Option(False, "--no-flythrough", help="Do not render the fly-through video."),
    no_depth: bool = typer.Option(False, "--no-depth", help="Do not write depth maps."),
    no_colmap: bool = typer.Option(False, "--no-colmap", help="Do not write the COLMAP model."),
    min_opacity: float = typer.Option(0.0, "--min-opacity", help="Drop Gaussians below this opacity."),
    far_percentile: float = typer.Option(None, "--far-percentile", help="Drop Gaussians beyond this depth percentile."),
    border: int = typer.Option(0, "--border", help="Drop Gaussians from this many pixels at the image borders."),
    max_gaussians: int = typer.Option(None, "--max-gaussians", help="Keep at most this many (the most opaque)."),
    trajectory: str = opt.TRAJECTORY,
    frames: int = opt.FRAMES,
    fps: float = opt.FPS,
    size: str = opt.SIZE,
    depth_video: bool = opt.DEPTH_VIDEO,
    backend: str = opt.BACKEND,
    rerun: str = typer.Option(None, "--rerun", help="save (scene.rrd in --out), spawn, or connect[=ADDR]."),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Skip unreadable images instead of failing."),
    quiet: bool = opt.QUIET,
    json_out: bool = opt.JSON,
    debug: bool = opt.DEBUG,
) -> None:
    """Reconstruct a Gaussian scene from uncalibrated images or a video."""
    fly_size = opt.parse_size(size)
    if rerun is not None and not (rerun in ("save", "spawn") or rerun.startswith("connect")):
        raise typer.BadParameter(f"--rerun {rerun!r}: use save, spawn or connect[=ADDR]")

    def job(reporter):
        from structsplat.flythrough import FlythroughOptions
        from structsplat.pipeline import dumps, prepare_output, summary
        from structsplat.pipeline import reconstruct as run
        from structsplat.postprocess import PruneOptions

        prepare_output(out, force).rmdir()  # fail early on an existing or unwritable folder
        rec = run(input, views=views, strategy=strategy, start=start, end=end, every=every, model=model,
                  device=device, dtype=dtype, skip_bad=skip_bad, reporter=reporter, low_memory=low_memory,
                  prune=PruneOptions(min_opacity, border, far_percentile, max_gaussians))
        _print_frames(rec, quiet or json_out)
        fly = None if no_flythrough else FlythroughOptions(trajectory, frames, fps, fly_size, depth_video, backend)
        paths = rec.save(out, force=force, colmap=not no_colmap, depth=not no_depth, flythrough=fly,
                         rerun=rerun, reporter=reporter)
        if json_out:
            print(dumps(summary(rec, paths)))
        elif not quiet:
            print(f"wrote {len(rec.gaussians):,} Gaussians and {len(rec.frames)} cameras to {out}", file=sys.stderr)

    run_guarded(job, quiet=quiet or json_out, debug=debug)


def _print_frames(rec, quiet: bool) -> None:
    if quiet:
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Sampled views")
    for col in ("view", "source", "frame", "time (s)", "why"):
        table.add_column(col)
    for f in rec.frames:
        ts = "" if f.timestamp is None else f"{f.timestamp:.2f}"
        table.add_row(f.name, Path(f.source).name, str(f.index), ts, f.reason)
    Console(stderr=True).print(table)
