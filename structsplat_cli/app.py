"""The ``structsplat`` typer application: one small module per command (:mod:`structsplat_cli.main` runs it)."""

from __future__ import annotations

import typer

import structsplat
from structsplat_cli.batch import batch
from structsplat_cli.eval import eval_command
from structsplat_cli.info import info
from structsplat_cli.reconstruct import reconstruct
from structsplat_cli.refine import refine
from structsplat_cli.render import render
from structsplat_cli.train import TRAIN_CONTEXT, train
from structsplat_cli.view import view
from structsplat_cli.weights import app as weights_app

app = typer.Typer(
    name="structsplat",
    help="Feed-forward 3D Gaussian Splatting from uncalibrated photos or video.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version_callback(value: bool) -> None:
    if value:
        print(f"structsplat {structsplat.__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version_callback, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """Feed-forward 3D Gaussian Splatting from uncalibrated photos or video."""


app.command("info")(info)
app.command("reconstruct")(reconstruct)
app.command("refine")(refine)
app.command("render")(render)
app.command("batch")(batch)
app.command("train", context_settings=TRAIN_CONTEXT)(train)
app.command("eval")(eval_command)
app.command("view")(view)
app.add_typer(weights_app, name="weights")

