"""``structsplat refine SCENE --out NEW``: a saved scene's Gaussians optimised on the input's frames."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from structsplat_cli import checks
from structsplat_cli import options as opt
from structsplat_cli.errors import UsageError, guarded, run_guarded


@guarded
def refine(
    scene: Path = typer.Argument(..., help="A folder written by structsplat reconstruct."),
    out: Path = typer.Option(..., "--out", "-o", help="The refined scene's folder (must not exist unless --force)."),
    frames: str = typer.Option(None, "--frames", help="The input whose frames are fitted (a photo folder, glob, "
                               "list or video; default: the folder or video the scene's report.json names)."),
    steps: int = typer.Option(300, "--steps", min=1, help="The most optimisation steps."),
    seconds: float = typer.Option(None, "--seconds", help="A time budget in seconds."),
    sh_degree: int = opt.SH_DEGREE,
    densify: bool = opt.DENSIFY,
    seeds: bool = opt.SEEDS,
    max_gaussians: int = typer.Option(None, "--max-gaussians", min=1, help="With --densify: the most Gaussians."),
    scale: float = typer.Option(2.0, "--scale", help="Refinement image size over the scene's view size."),
    backend: str = opt.BACKEND,
    device: str = typer.Option("auto", "--device", help="Where the Gaussians are optimised: auto (CUDA when "
                               "present, with gsplat), cpu or cuda."),
    no_flythrough: bool = typer.Option(False, "--no-flythrough", help="Do not render the fly-through video."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output folder."),
    quiet: bool = opt.QUIET,
    json_out: bool = opt.JSON,
    debug: bool = opt.DEBUG,
) -> None:
    """Refine a saved scene on the frames of its input (a new scene folder)."""
    checks.positive_number("--seconds", seconds)
    checks.positive_number("--scale", scale)
    checks.device_and_dtype(device)
    checks.backend(backend, device)
    if Path(scene).resolve() == Path(out).resolve():
        raise UsageError(f"--out {out}: is the scene itself; refine writes a new folder")
    checks.output_folder(out, force)

    def job(reporter):
        from dataclasses import replace

        from structsplat.outputs.flythrough import FlythroughOptions
        from structsplat.outputs.reconstruction import dumps, load_reconstruction, summary
        from structsplat.refine.loop import RefineOptions
        from structsplat.refine.saved import default_frames_input, frames_for_scene
        from structsplat.refine.scene import refine_reconstruction
        from structsplat.runtime.device import resolve_device

        rec = load_reconstruction(scene)
        rec = replace(rec, gaussians=rec.gaussians.to(resolve_device(device)))
        source = frames or default_frames_input(scene)
        task = reporter.task("structure from motion", total=1)
        size = (max(16, round(rec.cameras.height * scale)), max(16, round(rec.cameras.width * scale)))
        fr = frames_for_scene(rec, source, size)
        reporter.done(task)
        opts = RefineOptions(steps=steps, seconds=seconds, sh_degree=sh_degree, backend=backend,
                             densify=densify, seed_points=seeds, max_gaussians=max_gaussians)
        new = refine_reconstruction(rec, fr, opts, scale=scale, reporter=reporter)
        new.settings["refine"]["frames_input"] = str(source)
        paths = new.save(out, force=force, reporter=reporter, flythrough=None if no_flythrough else FlythroughOptions())
        record = new.settings["refine"]
        if json_out:
            print(dumps(summary(new, paths) | {"refine": {k: v for k, v in record.items() if k != "loss_curve"}}))
        elif not quiet:
            print(f"refined {record['steps']} steps ({record['stopped']}) on {record['frames']} frames: PSNR of the "
                  f"held-back frames {record['psnr_val_before']} -> {record['psnr_val_after']} dB; wrote {out}",
                  file=sys.stderr)

    run_guarded(job, quiet=quiet or json_out, debug=debug)
