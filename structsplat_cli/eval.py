"""``structsplat eval MODEL SCENE...``: the paper's evaluation protocol on scenes with cameras.

Without ``--annotations``, each scene gives one case: ``--sources`` sources ``--gap`` frames apart
from frame 0 and ``--targets`` targets spread evenly between the first and the last source.
Gaussians from the sources; cameras from SfM on the source photos alone, each target registered against
it (``--cameras auto``, the default, where SfM registers the sources; ``sfm`` insists), or the model's own
with the targets by the two-stream alignment (``--cameras network``, or ``--align anysplat`` /
``umeyama``); frames resized to the model size as the official
loader does (``--resample official``, the default; ``area`` for ours), renders and ground truth resized
and centre-cropped to 256×256, PSNR / SSIM (and LPIPS-VGG when its files are given) on the targets only,
ATE of the target cameras (Sim(3) fitted on all cameras of a case, centres and orientations). Writes
``metrics.csv`` and ``metrics.json`` to ``--out`` and prints a summary table (with the targets SfM
registered). The numbers are those of :func:`structsplat.train.evaluate`.

``--hold-every K`` is the video-to-splat protocol instead: frames K//2, K//2 + K, K//2 + 2K, … of each
scene are the targets, every other frame an input; SfM runs on the inputs (up to 60, as ``reconstruct``),
``--views`` views (default 2) are chosen among the registered inputs by ``reconstruct``'s overlap rule,
and each target is registered against the inputs' SfM, rendered and scored (targets that do not
register are skipped and counted). It takes scenes with cameras (camera errors against them) and
inputs without (a photo folder, a video); it implies ``--cameras sfm`` and refuses ``--gap``,
``--sources``, ``--targets``, ``--annotations``, ``--cameras network`` and ``--align`` other
than ours. The table then adds the nearest-input baseline (the better PSNR of the two input frames
nearest in index to each target).
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from structsplat_cli import checks
from structsplat_cli.errors import UsageError, fail, guarded


def _fmt(value: float | None, digits: int = 4) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


@guarded
def eval_command(
    model: str = typer.Argument(..., help="Preset name (with --weights), a checkpoint folder or a training run folder."),
    data: list[Path] = typer.Argument(..., help="Scene folders (or, with --annotations, the dataset root)."),
    weights: str | None = typer.Option(None, "--weights", help="Weight file for a preset."),
    annotations: Path | None = typer.Option(None, "--annotations", help="Official evaluation JSON [{path, src, tar}]."),
    align: str = typer.Option("ours", "--align", help="Target camera alignment: ours, anysplat or umeyama."),
    resample: str = typer.Option("official", "--resample",
                                 help="Resize of the frames to the model size: official (the official evaluation "
                                      "loader: bilinear, align_corners, antialias) or area (ours, as reconstruct)."),
    cameras: str = typer.Option("auto", "--cameras", help="auto (sfm where SfM registers a case's sources and "
                                "--align is ours, network otherwise), sfm (SfM on the source photos alone, the "
                                "Gaussians placed on it, each target registered against it; needs --align ours), "
                                "or network (the paper: the model's cameras, targets by --align)."),
    target_poses: bool = typer.Option(False, "--target-poses", help="The paper's test-time optimisation of the "
                                      "target poses against the target images (Gaussians fixed)."),
    target_pose_steps: int = typer.Option(100, "--target-pose-steps", min=1, help="Target-pose iterations (Adam)."),
    target_pose_lr: float = typer.Option(5e-3, "--target-pose-lr", help="Target-pose learning rate."),
    refine: bool = typer.Option(False, "--refine", help="With --hold-every: refine the Gaussians on the input "
                                "frames (never a target), as reconstruct --refine does."),
    refine_steps: int = typer.Option(300, "--refine-steps", min=1, help="With --refine: the most steps."),
    refine_seconds: float | None = typer.Option(None, "--refine-seconds", help="With --refine: a time budget a "
                                                "case, in seconds."),
    densify: bool = typer.Option(False, "--densify", help="With --refine: clone and split Gaussians as "
                                 "reconstruct --densify does."),
    seeds: bool = typer.Option(True, "--seeds/--no-seeds", help="With --refine: a Gaussian at each SfM point of "
                               "the inputs that no view sees, as reconstruct --seeds does."),
    gap: int | None = typer.Option(None, "--gap", min=1, help="Without annotations: frames between consecutive "
                                   "sources (default 10)."),
    sources: int | None = typer.Option(None, "--sources", help="Without annotations: number of sources, at frames 0, "
                                       "gap, 2·gap, … (at least 2; default 2)."),
    targets: int | None = typer.Option(None, "--targets", min=1, help="Without annotations: targets spread evenly "
                                       "between the first and the last source, none on a source (default 4)."),
    hold_every: int | None = typer.Option(None, "--hold-every", min=2, help="Every K-th frame (K//2, K//2+K, …) a "
                                          "target, every other frame an input: SfM on the inputs, the views chosen "
                                          "among them by overlap, each target registered against it (implies "
                                          "--cameras sfm; not with --gap/--sources/--targets). Scenes with or "
                                          "without cameras (a photo folder, a video)."),
    views: int | None = typer.Option(None, "--views", help="With --hold-every: the model's views, chosen among the "
                                     "registered inputs (default 2)."),
    pose_free: bool = typer.Option(False, "--pose-free", help="Also take inputs without cameras (a video, a photo "
                                   "folder): PSNR/SSIM/LPIPS from the model's own cameras, no camera errors "
                                   "(--align ours)."),
    lpips_backbone: Path | None = typer.Option(None, "--lpips-backbone", help="torchvision vgg16-397923af.pth."),
    lpips_linear: Path | None = typer.Option(None, "--lpips-linear", help="lpips v0.1 vgg.pth."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Folder for metrics.csv and metrics.json."),
    backend: str = typer.Option("auto", "--backend", help="Render backend: auto, torch, cpu, gsplat."),
    device: str = typer.Option("cpu", "--device", help="Device of the model, e.g. cpu or cuda."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Print nothing but errors."),
    debug: bool = typer.Option(False, "--debug", help="Print tracebacks of errors."),
) -> None:
    """Evaluate novel-view synthesis on target views (PSNR, SSIM, LPIPS, ATE)."""
    from structsplat.train.evaluate import ALIGNMENTS, CAMERA_SOURCES, RESAMPLE_MODES

    checks.choice("--align", align, ALIGNMENTS)  # options before LPIPS or the model load
    if cameras == "matched":  # deprecated for one release: auto
        print(checks.MATCHED_NOTICE, file=sys.stderr)
        cameras = "auto"
    checks.choice("--cameras", cameras, CAMERA_SOURCES)
    if cameras == "sfm" and align != "ours":
        raise UsageError(f"--cameras {cameras} solves the target cameras itself: it needs --align ours, not {align}")
    checks.choice("--resample", resample, RESAMPLE_MODES)
    if pose_free and align != "ours":
        raise UsageError(f"--pose-free renders from the model's own cameras: it needs --align ours, not {align}")
    checks.at_least("--sources", sources, 2, "sources")
    if hold_every is not None:
        cameras = _hold_every_options(gap, sources, targets, annotations, cameras, align)
        checks.at_least("--views", views, 2, "views")
    elif views is not None:
        raise UsageError("--views is for --hold-every (the other protocols take --sources)")
    if densify and not refine:
        raise UsageError("--densify is a setting of --refine")
    if refine and hold_every is None:
        raise UsageError("--refine refines on the input frames of --hold-every; the other protocols have two "
                         "sources only (--target-poses is the paper's target-pose optimisation)")
    checks.positive_number("--target-pose-lr", target_pose_lr)
    checks.positive_number("--refine-seconds", refine_seconds)
    checks.device_and_dtype(device)
    checks.backend(backend, device)
    scene_refine = (refine_steps, refine_seconds, densify, seeds) if refine else None
    report = _run(model, data, weights, annotations, align, target_poses, target_pose_steps, target_pose_lr,
                  10 if gap is None else gap, 4 if targets is None else targets, lpips_backbone, lpips_linear,
                  backend, device, quiet, resample, pose_free, cameras, 2 if sources is None else sources,
                  hold_every, 2 if views is None else views, scene_refine)
    if out is not None:
        from structsplat.train.eval_report import write_report

        write_report(report, out)
    if not quiet:
        _print_table(report)


def _hold_every_options(gap, sources, targets, annotations, cameras: str, align: str) -> str:
    """The camera source of ``--hold-every`` ("sfm"), after refusing the options it cannot take."""
    given = [name for name, value in (("--gap", gap), ("--sources", sources), ("--targets", targets),
                                      ("--annotations", annotations)) if value is not None]
    if given:
        raise UsageError(f"--hold-every chooses the inputs and targets itself: drop {', '.join(given)}")
    if cameras == "network":
        raise UsageError(f"--hold-every registers the targets against the inputs' SfM: it needs --cameras sfm "
                         f"(or auto), not {cameras}")
    if align != "ours":
        raise UsageError(f"--hold-every registers the targets against the inputs' SfM: it needs --align ours, "
                         f"not {align}")
    return "sfm"


def _run(model, data, weights, annotations, align, refine, refine_steps, refine_lr, gap, targets, lpips_backbone,
         lpips_linear, backend, device, quiet, resample, pose_free=False, cameras="auto", sources=2, hold_every=None,
         views=2, scene_refine=None):
    from structsplat.models.presets import PRESETS, create_model
    from structsplat.render.metrics import LPIPS_EVAL_NET, load_lpips, lpips_available, lpips_missing_message
    from structsplat.train.checkpoint import find_latest
    from structsplat.train.eval_cameras import RefineConfig
    from structsplat.train.eval_cases import cases_from_data
    from structsplat.train.evaluate import SceneRefine, evaluate

    latest = find_latest(model) if Path(model).is_dir() else None
    if latest is not None:  # a training run folder: its latest checkpoint
        model = str(latest)
    if model in PRESETS and weights is None and PRESETS[model].bundled is None:
        raise fail(f"preset {model!r} needs --weights (or give a checkpoint folder)")
    # over many scenes a case its data cannot score is skipped with a line; one scene fails with it
    many = len(data) > 1
    skipped = [] if many else None
    cases = cases_from_data(data, annotations=annotations, gap=gap, num_targets=targets,  # the data first
                            num_sources=sources, pose_free=pose_free, hold_every=hold_every, views=views,
                            skipped=skipped)
    for c in skipped or ():
        print(f"skipped {c.reason}", file=sys.stderr)
    if not cases:
        raise fail(f"no case could be scored ({'; '.join(c.reason for c in skipped or ())})")
    lp = None
    files = [lpips_backbone, lpips_linear]
    if lpips_available(files):
        lp = load_lpips(lpips_backbone, lpips_linear, LPIPS_EVAL_NET).to(device)
    elif not quiet:
        print(lpips_missing_message(files, LPIPS_EVAL_NET) if any(files) else
              "LPIPS unavailable: no --lpips-backbone/--lpips-linear files given; LPIPS is reported as n/a",
              file=sys.stderr)
    net = create_model(model, weights=weights, progress=not quiet).model
    cfg = RefineConfig(iterations=refine_steps, lr=refine_lr) if refine else None
    scene_cfg = None
    if scene_refine is not None:
        from structsplat.refine.loop import RefineOptions

        steps, seconds, densify, seeds = scene_refine
        scene_cfg = SceneRefine(RefineOptions(steps=steps, seconds=seconds, backend=backend, densify=densify,
                                              seed_points=seeds))
    from structsplat.runtime.progress import Reporter, RichReporter

    with Reporter() if quiet else RichReporter() as reporter:
        task = reporter.task(f"evaluating {len(cases)} cases", total=len(cases))
        report = evaluate(net, cases, align=align, refine=cfg, lpips=lp, render_backend=backend, device=device,
                          progress=lambda i, res: reporter.advance(task), resample=resample, cameras=cameras,
                          scene_refine=scene_cfg, skip_unscorable=many)
        reporter.done(task)
    for c in report.skipped:
        print(f"skipped {c.reason}", file=sys.stderr)
    report.skipped[:0] = skipped or []
    return report


def _print_table(report) -> None:
    from rich.console import Console
    from rich.table import Table

    held = report.settings.get("hold_every")
    protocol = f"hold-every {held}, views {report.settings['views']}, " if held is not None else ""
    table = Table(title=f"structsplat eval ({protocol}cameras {report.settings['cameras']}, align "
                        f"{report.settings['align']}{', target poses optimised' if report.settings['refine'] else ''}{', Gaussians refined on the inputs' if report.settings.get('scene_refine') else ''}, resample "
                        f"{report.settings['resample']}; targets only, 256×256)")
    s = report.summary
    registration = "targets_registered" in s
    cols = ("case", "cams", "PSNR") + (("near. PSNR",) if held is not None else ()) + \
        ("SSIM", "LPIPS", "ATE rot °", "ATE pos", "rot err °") + (("reg.",) if registration else ())
    for col in cols:
        table.add_column(col, justify="left" if col in ("case", "cams") else "right")
    for c in report.cases:
        reg = ("n/a" if c.targets_registered is None else f"{c.targets_registered}/{len(c.targets)}",)
        near = (_fmt(c.nearest_psnr, 3),) if held is not None else ()
        table.add_row(c.name, c.cameras, _fmt(c.psnr, 3), *near, _fmt(c.ssim), _fmt(c.lpips), _fmt(c.ate_rot_deg, 3),
                      _fmt(c.ate_pos), _fmt(c.rot_err_deg, 3), *(reg if registration else ()))
    total = (f"{s['targets_registered']}/{s['targets_sfm']}",) if registration else ()
    near = (_fmt(s["nearest_psnr"], 3),) if held is not None else ()
    table.add_row(f"mean ({s['cases']} cases)", "", _fmt(s["psnr"], 3), *near, _fmt(s["ssim"]), _fmt(s["lpips"]),
                  _fmt(s["ate_rot_deg"], 3), _fmt(s["ate_pos"]), _fmt(s["rot_err_deg"], 3), *total, style="bold")
    Console().print(table)
