"""``structsplat reconstruct INPUT``: photos or a video in; splats, cameras, depths, video out."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from structsplat_cli.errors import run_guarded


def _size(value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"{value!r}: give WIDTHxHEIGHT, e.g. 960x540") from None
    return w, h


def reconstruct(
    input: str = typer.Argument(..., help="A folder of images, a glob, a text file listing paths, or a video."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (must not exist unless --force)."),
    views: int = typer.Option(2, "--views", help="Number of views fed to the model (the paper uses 2)."),
    strategy: str = typer.Option("uniform", "--strategy", help="View sampling: uniform, sharp or spread."),
    start: str = typer.Option(None, "--start", help="First frame: a frame number, or seconds such as 2.5s."),
    end: str = typer.Option(None, "--end", help="Last frame: a frame number, or seconds such as 10s."),
    every: int = typer.Option(1, "--every", help="Consider only every K-th frame."),
    model: str = typer.Option("structsplat-dl3dv", "--model", help="Preset name, checkpoint folder or file, or hf://."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    dtype: str = typer.Option("auto", "--dtype", help="auto, fp32 or bf16."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output folder."),
    no_flythrough: bool = typer.Option(False, "--no-flythrough", help="Do not render the fly-through video."),
    no_depth: bool = typer.Option(False, "--no-depth", help="Do not write depth maps."),
    no_colmap: bool = typer.Option(False, "--no-colmap", help="Do not write the COLMAP model."),
    min_opacity: float = typer.Option(0.0, "--min-opacity", help="Drop Gaussians below this opacity."),
    far_percentile: float = typer.Option(None, "--far-percentile", help="Drop Gaussians beyond this depth percentile."),
    border: int = typer.Option(0, "--border", help="Drop Gaussians from this many pixels at the image borders."),
    max_gaussians: int = typer.Option(None, "--max-gaussians", help="Keep at most this many (the most opaque)."),
    trajectory: str = typer.Option("interpolate", "--trajectory", help="interpolate, orbit, spiral or wander."),
    frames: int = typer.Option(60, "--frames", help="Fly-through frames."),
    fps: float = typer.Option(30.0, "--fps", help="Fly-through frames per second."),
    size: str = typer.Option(None, "--size", help="Fly-through size WIDTHxHEIGHT (default: the views' size)."),
    depth_video: bool = typer.Option(False, "--depth-video", help="Put colourised depth beside the RGB."),
    backend: str = typer.Option("auto", "--backend", help="Render backend: auto, cpu, torch or gsplat."),
    rerun: str = typer.Option(None, "--rerun", help="save (scene.rrd in --out), spawn, or connect[=ADDR]."),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Skip unreadable images instead of failing."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
    json_out: bool = typer.Option(False, "--json", help="Print a JSON summary on stdout."),
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks."),
) -> None:
    """Reconstruct a Gaussian scene from uncalibrated images or a video."""
    fly_size = _size(size)
    if rerun is not None and not (rerun in ("save", "spawn") or rerun.startswith("connect")):
        raise typer.BadParameter(f"--rerun {rerun!r}: use save, spawn or connect[=ADDR]")

    def job(reporter):
        from structsplat.flythrough import FlythroughOptions
        from structsplat.pipeline import dumps, prepare_output, summary
        from structsplat.pipeline import reconstruct as run
        from structsplat.postprocess import PruneOptions

        prepare_output(out, force).rmdir()  # fail early on an existing or unwritable folder
        rec = run(input, views=views, strategy=strategy, start=start, end=end, every=every, model=model,
                  device=device, dtype=dtype, skip_bad=skip_bad, reporter=reporter,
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
