"""``structsplat reconstruct INPUT``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import typer

from structsplat_cli.errors import EXIT_FAILURE, fail


def reconstruct(
    input: Path = typer.Argument(..., help="A folder of images, a glob, a list file, or a video."),
    out: Path = typer.Option(Path("outputs"), "--out", help="Output folder."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output folder."),
) -> None:
    """Reconstruct a Gaussian scene from uncalibrated images or a video."""
    if importlib.util.find_spec("structsplat.pipeline") is None:
        raise fail("reconstruct is not available yet: the reconstruction pipeline "
                   "(structsplat.pipeline) is not built in this version", EXIT_FAILURE)
    from structsplat.pipeline import run_cli  # the pipeline module owns the full option set

    run_cli(input=input, out=out, force=force)
