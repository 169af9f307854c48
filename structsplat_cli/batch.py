"""``structsplat batch INPUT...``: one output folder per input, resumable, failures isolated."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from structsplat_cli import options as opt
from structsplat_cli.errors import EXIT_FAILURE, fail, run_guarded


def batch(
    inputs: list[str] = typer.Argument(..., help="Folders, videos, globs, or manifest files listing inputs."),
    out: Path = typer.Option(..., "--out", "-o", help="Output root: one folder per input."),
    views: int = opt.VIEWS,
    strategy: str = opt.STRATEGY,
    model: str = opt.MODEL,
    device: str = opt.DEVICE,
    dtype: str = opt.DTYPE,
    low_memory: bool = opt.LOW_MEMORY,
    workers: int = typer.Option(1, "--workers", help="Background threads decoding the next inputs."),
    no_flythrough: bool = typer.Option(False, "--no-flythrough", help="No fly-through videos."),
    frames: int = opt.FRAMES,
    backend: str = opt.BACKEND,
    quiet: bool = opt.QUIET,
    json_out: bool = opt.JSON,
    debug: bool = opt.DEBUG,
) -> None:
    """Reconstruct many inputs; finished ones are skipped, failures are recorded and the rest go on."""
    if workers < 0:
        raise fail("--workers must be >= 0")
    failed: list = []

    def job(reporter):
        from structsplat.batch import run_batch
        from structsplat.flythrough import FlythroughOptions
        from structsplat.models.presets import create_model

        loaded = create_model(model)
        fly = None if no_flythrough else FlythroughOptions(frames=frames, backend=backend)
        items = run_batch(inputs, out, model=loaded, workers=workers,
                          reconstruct_options={"views": views, "strategy": strategy, "device": device,
                                               "dtype": dtype, "low_memory": low_memory},
                          save_options={"flythrough": fly}, reporter=reporter)
        failed.extend(i for i in items if i.status == "failed")
        if json_out:
            print(json.dumps({"root": str(out), "items": [i.__dict__ for i in items]}, indent=2))
        elif not quiet:
            _table(items)

    run_guarded(job, quiet=quiet or json_out, debug=debug)
    if failed:
        raise fail(f"{len(failed)} input(s) failed, first: {failed[0].input}: {failed[0].error} "
                   f"(details in {out / 'batch_report.json'})", EXIT_FAILURE)


def _table(items) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Batch")
    for col in ("input", "folder", "status", "Gaussians", "seconds", "error"):
        table.add_column(col)
    for i in items:
        colour = {"done": "green", "skipped": "dim", "failed": "red"}.get(i.status, "")
        table.add_row(i.input, i.name, f"[{colour}]{i.status}[/{colour}]", f"{i.gaussians:,}" if i.gaussians else "",
                      f"{i.seconds:.1f}", i.error or "")
    Console(stderr=True).print(table)
