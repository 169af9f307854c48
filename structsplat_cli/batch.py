"""``structsplat batch INPUT...``: one output folder per input, resumable, failures isolated."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import typer

from structsplat_cli import checks
from structsplat_cli import options as opt
from structsplat_cli.errors import EXIT_FAILURE, EXIT_PARTIAL, UsageError, fail, guarded, run_guarded


@guarded
def batch(
    inputs: list[str] = typer.Argument(..., help="Folders, videos, globs, or manifest files listing inputs."),
    out: Path = typer.Option(..., "--out", "-o", help="Output root: one folder per input."),
    views: str = opt.VIEWS,
    strategy: str = opt.STRATEGY,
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
    workers: int = typer.Option(1, "--workers", help="Background threads decoding the next inputs."),
    no_flythrough: bool = typer.Option(False, "--no-flythrough", help="No fly-through videos."),
    no_preview: bool = typer.Option(False, "--no-preview", help="No preview.png sheets."),
    no_viewer: bool = typer.Option(False, "--no-viewer", help="No viewer.html pages."),
    frames: int = opt.FRAMES,
    backend: str = opt.BACKEND,
    ray: str | None = typer.Option(None, "--ray", metavar="auto|ADDRESS", help="Run the inputs as tasks on a Ray "
                                   "cluster: auto (RAY_ADDRESS, a running local cluster, else a new local one) "
                                   "or the cluster's address. Needs the extra: pip install \"structsplat[ray]\"."),
    ray_cpus_per_worker: int | None = typer.Option(None, "--ray-cpus-per-worker", help="Cores per Ray worker "
                                                   "(default: 1 beside each GPU, else 4 or a node's count)."),
    ray_workers: int | None = typer.Option(None, "--ray-workers", help="Ray worker actors (default: one per "
                                           "GPU, else as many as the cores hold)."),
    retries: int = typer.Option(2, "--retries", help="With --ray: times an input whose worker died runs again."),
    gather: bool = typer.Option(False, "--gather", help="With --ray: the workers send the scenes back and this "
                                "machine writes them (an --out the workers cannot see)."),
    quiet: bool = opt.QUIET,
    json_out: bool = opt.JSON,
    debug: bool = opt.DEBUG,
) -> None:
    """Reconstruct many inputs; finished ones are skipped, failures are recorded and the rest go on."""
    checks.at_least("--workers", workers, 0, "background threads")
    checks.sampling(views, strategy)
    views = checks.views(views)
    checks.at_least("--frames", frames, 1, "frame")
    checks.device_and_dtype(device, dtype)
    cameras = checks.cameras(cameras)
    refine_value = checks.refine(refine, refine_seconds)
    checks.backend(backend, device)
    _ray_options(ray, ray_cpus_per_worker, ray_workers, retries, gather)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    rejected = _unusable_inputs(inputs, out, views)  # before anything is written or the model loads
    if rejected:
        more = f" (and {len(rejected) - 1} more unusable input(s))" if len(rejected) > 1 else ""
        raise fail(f"{rejected[0]}{more}")
    failed: list = []
    partial: list = []

    def job(reporter):
        from structsplat.batch.local import run_batch
        from structsplat.models.presets import create_model
        from structsplat.outputs.flythrough import FlythroughOptions
        from structsplat.refine.loop import RefineOptions

        fly = None if no_flythrough else FlythroughOptions(frames=frames, backend=backend)
        from structsplat.pipeline import auto_view_limit

        ropts = {"views": views, "strategy": strategy, "device": device, "dtype": dtype, "low_memory": low_memory,
                 "cameras": cameras, "max_views": auto_view_limit(model, device, dtype), "refine": refine_value,
                 "refine_seconds": refine_seconds, "refine_options": RefineOptions(sh_degree=sh_degree, backend=backend,
                                                                densify=densify, seed_points=seeds)}
        sopts = {"flythrough": fly, "preview": not no_preview, "viewer": not no_viewer}
        if ray is not None:
            from structsplat.batch.ray_driver import RayOptions, run_batch_ray

            items = run_batch_ray(inputs, out, model=model, reconstruct_options=ropts, save_options=sopts,
                                  options=RayOptions(address=ray, cpus_per_worker=ray_cpus_per_worker,
                                                     workers=ray_workers, retries=retries, gather=gather),
                                  reporter=reporter)
        else:
            # the model is created once the first input has decoded: none for a batch with nothing usable to do
            items = run_batch(inputs, out, model=lambda: create_model(model), workers=workers,
                              reconstruct_options=ropts, save_options=sopts, reporter=reporter)
        failed.extend(i for i in items if i.status == "failed")
        partial.extend(i for i in items if i.status == "partial")
        if json_out:
            print(json.dumps({"root": str(out), "items": [i.__dict__ for i in items]}, indent=2))
        elif not quiet:
            _table(items)

    created = not out.exists()
    try:
        run_guarded(job, quiet=quiet or json_out, debug=debug)
    except typer.Exit:
        if created:
            _remove_if_nothing_done(out)
        raise
    if failed:
        raise fail(f"{len(failed)} input(s) failed, first: {failed[0].input}: {failed[0].error} "
                   f"(details in {out / 'batch_report.json'})", EXIT_FAILURE)
    if partial:
        raise fail(f"{len(partial)} input(s) saved without an optional output, first: {partial[0].error} "
                   f"(details in {out / 'batch_report.json'})", EXIT_PARTIAL)


def _ray_options(ray: str | None, cpus: int | None, workers: int | None, retries: int, gather: bool) -> None:
    """Refuse --ray's options without --ray, and values out of range (before anything starts)."""
    if ray is None:
        given = [name for name, v in (("--ray-cpus-per-worker", cpus), ("--ray-workers", workers),
                                      ("--gather", gather or None)) if v is not None]
        if given or retries != 2:
            raise UsageError(f"{(given or ['--retries'])[0]}: only with --ray")
        return
    if not ray.strip():
        raise UsageError("--ray '': give auto or the cluster's address (host:port or ray://host:port)")
    if cpus is not None:
        checks.at_least("--ray-cpus-per-worker", cpus, 1, "core")
    if workers is not None:
        checks.at_least("--ray-workers", workers, 1, "worker")
    checks.at_least("--retries", retries, 0, "retries")
    import importlib.util

    try:
        found = importlib.util.find_spec("ray") is not None  # found without importing it
    except (ImportError, ValueError):
        found = False
    if not found:
        raise UsageError('--ray needs Ray, which is not installed; install the extra: pip install "structsplat[ray]"')


def _unusable_inputs(inputs: list[str], out: Path, views: int | str) -> list[str]:
    """One line per input when every input is still to do and none can give ``views`` views, else [].

    The inputs are found and read without decoding pixels (``gather_frames``: image signatures and
    ends, the video's frame table). When any input is finished or usable the batch runs, and an
    unusable one is recorded as failed there, before the model is created.
    """
    from structsplat.batch.local import expand_inputs, output_names
    from structsplat.inputs.frames import gather_frames

    expanded = expand_inputs(inputs)
    if any((out / name / "report.json").is_file() for name in output_names(expanded)):
        return []
    reasons = []
    for item in expanded:
        try:
            gather_frames(item, min_frames=2 if views == "auto" else views)
        except (ValueError, OSError) as exc:  # FramesError, VideoError: the input's own message
            reasons.append((str(exc).splitlines() or [f"{item}: {type(exc).__name__}"])[0])
        else:
            return []
    return reasons


def _remove_if_nothing_done(root: Path) -> None:
    """Remove an output root this run created when the batch stopped before finishing any input."""
    if root.is_dir() and not any((p / "report.json").is_file() for p in root.iterdir() if p.is_dir()):
        shutil.rmtree(root, ignore_errors=True)


def _table(items) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Batch")
    on_ray = any(getattr(i, "attempts", None) for i in items)  # a Ray batch: where each input ran
    for col in ("input", "folder", "status", "Gaussians", "seconds", *(["worker"] if on_ray else []), "error"):
        table.add_column(col)
    for i in items:
        colour = {"done": "green", "skipped": "dim", "partial": "yellow", "failed": "red"}.get(i.status, "")
        where = [f"{i.worker} {i.node}" if i.worker else ""] if on_ray else []
        table.add_row(i.input, i.name, f"[{colour}]{i.status}[/{colour}]", f"{i.gaussians:,}" if i.gaussians else "",
                      f"{i.seconds:.1f}", *where, i.error or "")
    Console(stderr=True).print(table)
