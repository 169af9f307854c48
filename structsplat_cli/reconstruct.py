"""``structsplat reconstruct INPUT``: photos or a video in; splats, cameras, depths, video out."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import typer

from structsplat_cli import checks
from structsplat_cli import options as opt
from structsplat_cli.errors import guarded, run_guarded


@guarded
def reconstruct(
    input: str = typer.Argument(..., help="A folder of images, a glob, a text file listing paths, or a video."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (must not exist unless --force)."),
    views: str = opt.VIEWS,
    strategy: str = opt.STRATEGY,
    start: str = typer.Option(None, "--start", help="First frame: a frame number, or seconds such as 2.5s."),
    end: str = typer.Option(None, "--end", help="Last frame: a frame number, or seconds such as 10s."),
    every: int = typer.Option(1, "--every", help="Consider only every K-th frame."),
    model: str = opt.MODEL,
    device: str = opt.DEVICE,
    dtype: str = opt.DTYPE,
    low_memory: bool = opt.LOW_MEMORY,
    cameras: str = opt.CAMERAS,
    refine: str = opt.REFINE,
    refine_seconds: float = opt.REFINE_SECONDS,
    sh_degree: int = opt.SH_DEGREE,
    densify: bool = opt.DENSIFY,
    seeds: bool = opt.SEEDS,
    force: bool = typer.Option(False, "--force", help="Replace an existing output folder."),
    no_flythrough: bool = typer.Option(False, "--no-flythrough", help="Do not render the fly-through video."),
    no_depth: bool = typer.Option(False, "--no-depth", help="Do not write depth maps."),
    no_colmap: bool = typer.Option(False, "--no-colmap", help="Do not write the COLMAP model."),
    no_preview: bool = typer.Option(False, "--no-preview", help="Do not write preview.png (views, depths, "
                                    "four novel views)."),
    no_viewer: bool = typer.Option(False, "--no-viewer", help="Do not write viewer.html (the scene in one "
                                   "offline web page; structsplat view serves it)."),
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
    export: str = typer.Option("ply,spz", "--export", help="Gaussian files to write, a comma list: ply "
                               "(gaussians.ply), spz (scene.spz, Niantic's compressed format)."),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Skip unreadable images instead of failing."),
    quiet: bool = opt.QUIET,
    json_out: bool = opt.JSON,
    debug: bool = opt.DEBUG,
) -> None:
    """Reconstruct a Gaussian scene from uncalibrated images or a video."""
    # every option, then the output folder, then the input (in the job): all before the model loads
    fly_size = checks.flythrough(trajectory, frames, fps, size, backend, device)
    checks.sampling(views, strategy, start, end, every)
    views = checks.views(views)
    checks.prune(min_opacity, border, far_percentile, max_gaussians)
    checks.device_and_dtype(device, dtype)
    cameras = checks.cameras(cameras)
    refine_value = checks.refine(refine, refine_seconds)
    checks.rerun(rerun)
    formats = checks.export(export)
    checks.output_folder(out, force)

    def job(reporter):
        from structsplat.errors import PartialOutputError
        from structsplat.models.postprocess import PruneOptions
        from structsplat.outputs.flythrough import FlythroughOptions
        from structsplat.outputs.reconstruction import dumps, summary
        from structsplat.pipeline import auto_view_limit, load_views
        from structsplat.pipeline import reconstruct as run
        from structsplat.refine.loop import RefineOptions

        t0 = time.perf_counter()
        task = reporter.task("structure from motion" if cameras in ("auto", "sfm") else "decoding views", total=1)
        limit = auto_view_limit(model, device, dtype)
        prepared = load_views(input, views=views, strategy=strategy, start=start, end=end, every=every,
                              skip_bad=skip_bad, cameras=cameras, max_views=limit)
        reporter.done(task)
        rec = run(input, views=views, strategy=strategy, start=start, end=end, every=every, model=model,
                  device=device, dtype=dtype, skip_bad=skip_bad, reporter=reporter, low_memory=low_memory,
                  cameras=cameras, max_views=limit, refine=refine_value, refine_seconds=refine_seconds,
                  refine_options=RefineOptions(sh_degree=sh_degree, backend=backend,
                                               densify=densify, seed_points=seeds, max_gaussians=max_gaussians),
                  prune=PruneOptions(min_opacity, border, far_percentile, max_gaussians),
                  prepared=prepared, prepared_seconds=time.perf_counter() - t0)
        _print_frames(rec, quiet or json_out)
        fly = None if no_flythrough else FlythroughOptions(trajectory, frames, fps, fly_size, depth_video, backend)
        try:
            paths = rec.save(out, force=force, colmap=not no_colmap, depth=not no_depth, flythrough=fly,
                             preview=not no_preview, viewer=not no_viewer, export=formats,
                             rerun=rerun, reporter=reporter)
        except PartialOutputError as exc:  # saved without an optional output: say what was written, then exit 3
            if json_out:
                print(dumps(summary(rec, exc.paths) | {"failed": exc.failures}))
            raise
        if json_out:
            print(dumps(summary(rec, paths)))
        elif not quiet:
            print(f"wrote {len(rec.gaussians):,} Gaussians and {len(rec.frames)} cameras to {out}", file=sys.stderr)
            if "preview" in paths:
                print(f"preview: {paths['preview']}", file=sys.stderr)
            if "viewer" in paths:
                print(f"viewer: {paths['viewer']}", file=sys.stderr)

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
