"""``structsplat render SCENE_DIR``: re-render saved views or a new fly-through, without the model."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from structsplat_cli import checks
from structsplat_cli import options as opt
from structsplat_cli.errors import fail, guarded, run_guarded


@guarded
def render(
    scene: Path = typer.Argument(None, help="A reconstruct output folder (gaussians.ply + cameras.json)."),
    ply: Path = typer.Option(None, "--ply", help="Gaussians file (PLY or .spz), instead of SCENE/gaussians.ply."),
    cameras: Path = typer.Option(None, "--cameras", help="cameras.json, transforms.json or a COLMAP text folder."),
    out: Path = typer.Option(None, "--out", "-o", help="Output folder (default SCENE/renders)."),
    views: bool = typer.Option(True, "--views/--no-views", help="Render every camera to NAME.png."),
    flythrough: bool = typer.Option(False, "--flythrough", help="Render a new fly-through video."),
    trajectory: str = opt.TRAJECTORY,
    frames: int = opt.FRAMES,
    fps: float = opt.FPS,
    size: str = opt.SIZE,
    depth_video: bool = opt.DEPTH_VIDEO,
    backend: str = opt.BACKEND,
    device: str = typer.Option("auto", "--device", help="Where the Gaussians are rendered: auto "
                               "(CUDA when present, so --backend auto takes gsplat there), cpu or cuda."),
    export: str = typer.Option(None, "--export", help="Also write the Gaussians into the output folder, a comma "
                               "list: ply (gaussians.ply), spz (scene.spz, Niantic's compressed format)."),
    viewer: bool = typer.Option(False, "--viewer", help="Also write viewer.html into the output folder: the scene "
                                "in one offline web page (from its scene.spz when --export spz, else made here)."),
    force: bool = typer.Option(False, "--force", help="Replace existing renders."),
    quiet: bool = opt.QUIET,
    json_out: bool = opt.JSON,
    debug: bool = opt.DEBUG,
) -> None:
    """Re-render a saved scene: its views, or a new fly-through."""
    if scene is None and (ply is None or cameras is None):
        raise fail("give SCENE_DIR, or both --ply and --cameras")
    checks.device_and_dtype(device)  # every option before any file is read or written
    fly_size = checks.flythrough(trajectory, frames, fps, size, backend, device)
    formats = checks.export(export) if export is not None else ()
    target = out or (scene / "renders" if scene is not None else Path("renders"))
    if target.exists() and any(target.iterdir()) and not force:
        raise fail(f"{target}: output folder exists and is not empty; pass --force to replace its files")

    def job(reporter):
        from structsplat.formats.scene import load_scene
        from structsplat.outputs.flythrough import FlythroughOptions
        from structsplat.outputs.rerender import render_flythrough, write_views
        from structsplat.runtime.device import resolve_device

        host, cams = load_scene(scene, ply=ply, cameras=cameras)
        gaussians = host.to(resolve_device(device))  # the files are read on the CPU; rendered there
        written = []
        if views:
            written += [str(p) for p in write_views(gaussians, cams, target, backend=backend, reporter=reporter)]
        if flythrough:
            opts = FlythroughOptions(trajectory, frames, fps, fly_size, depth_video, backend)
            written.append(str(render_flythrough(gaussians, cams, target / "flythrough.mp4", opts, reporter)))
        if formats:
            from structsplat.outputs.exports import write_exports

            target.mkdir(parents=True, exist_ok=True)
            written += [str(target / name) for name in write_exports(target, host, formats).values()]
        if viewer:
            from structsplat.outputs.viewer import scene_target, spz_bytes, write_viewer

            target.mkdir(parents=True, exist_ok=True)
            spz = target / "scene.spz" if "spz" in formats else spz_bytes(host)
            title = (scene if scene is not None else target).absolute().name
            written.append(str(write_viewer(target / "viewer.html", spz, cams, title=title,
                                            target=scene_target(host))))
        if json_out:
            print(json.dumps({"gaussians": len(gaussians), "cameras": len(cams), "written": written}, indent=2))
        elif not quiet:
            print(f"wrote {len(written)} files to {target}", file=sys.stderr)

    run_guarded(job, quiet=quiet or json_out, debug=debug)
