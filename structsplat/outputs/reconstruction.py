"""A :class:`Reconstruction` and its scene folder: written by :meth:`Reconstruction.save`, read back by
:func:`load_reconstruction`.

:func:`save_reconstruction` writes every output into a temporary sibling folder that is renamed into
place at the end (:func:`structsplat.runtime.atomic.replace_folder`), so a killed run leaves no
half-written output folder: the scene files (views, PLY / SPZ, depths, cameras.json, transforms.json,
COLMAP), then the optional sinks (fly-through, Rerun, preview, viewer page), then ``report.json``.
:func:`load_reconstruction` reads such a folder back (for ``structsplat refine``); the save and the
load live together so no stage below the pipeline has to import it to read its folder.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from structsplat.errors import PartialOutputError, StructsplatError, first_line
from structsplat.formats.cameras import ViewMeta, write_cameras_json
from structsplat.formats.colmap import write_colmap_text
from structsplat.formats.depth import robust_near_far, write_depth_maps
from structsplat.formats.nerfstudio import write_transforms_json
from structsplat.formats.scene import load_scene, read_report
from structsplat.inputs.frames import Frame, load_image
from structsplat.inputs.video import VideoError
from structsplat.outputs.exports import DEFAULT_EXPORT, write_exports
from structsplat.outputs.flythrough import FlythroughOptions, write_flythrough
from structsplat.outputs.folder import (
    OutputWriteError,
    first_missing,
    image_u8,
    log_rerun,
    remove_created,
    versions,
    weights_record,
    write_failure,
    write_reconstruction_preview,
    write_reconstruction_viewer,
)
from structsplat.refine.scene import FrameSource
from structsplat.runtime.atomic import replace_folder, write_bytes_atomic, write_json_atomic
from structsplat.runtime.progress import Reporter
from structsplat.types import Cameras, Gaussians

__all__ = ["OutputExistsError", "Reconstruction", "dumps", "load_reconstruction", "prepare_output",
           "save_reconstruction", "summary"]


class OutputExistsError(StructsplatError, FileExistsError):
    """The output folder exists and ``force`` was not given."""


@dataclass
class Reconstruction:
    """The result of one reconstruction.

    ``gaussians``, ``cameras`` and ``depths`` stay on the device the model ran on (``settings["device"]``,
    CUDA by default where there is one), so a fly-through renders them there (gsplat with ``auto``);
    ``views`` are the decoded inputs, on the CPU. :meth:`cpu` gives the same reconstruction with every
    tensor on the CPU; :meth:`save` makes that copy once and writes from it.

    Args:
        gaussians: world Gaussians after pruning [N]
        cameras: one camera per view, in the output orientation [S]
        depths: depth of the first Gaussian layer per pixel [S, H, W]
        views: the exact model inputs, in the output orientation [S, 3, H, W]
        frames: the sampled frames, with why each was chosen [S]
        model: preset or checkpoint name
        weights: role -> weight file used
        transposed: the views were portrait and were transposed for the model and back
        settings: the options used (JSON-ready)
        timings: seconds per step
        weights_sha256: role -> sha256 of the weight file, where checked on load
        model_reason: why ``--model auto`` chose this model (None when it was named)
        frame_source: the SfM the views were placed with, for :func:`structsplat.refine.refine_reconstruction`
            (in memory only; None without SfM)
    """

    gaussians: Gaussians
    cameras: Cameras
    depths: torch.Tensor
    views: torch.Tensor
    frames: list[Frame]
    model: str
    weights: dict[str, str] = field(default_factory=dict)
    transposed: bool = False
    settings: dict = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    weights_sha256: dict[str, str] = field(default_factory=dict)
    model_reason: str | None = None
    frame_source: FrameSource | None = field(default=None, repr=False)

    def cpu(self) -> Reconstruction:
        """This reconstruction with every tensor on the CPU (itself when they are all there already)."""
        tensors = (self.gaussians.means, self.cameras.extrinsics, self.depths, self.views)
        if all(t.device.type == "cpu" for t in tensors):
            return self
        return replace(self, gaussians=self.gaussians.to("cpu"), cameras=self.cameras.to("cpu"),
                       depths=self.depths.cpu(), views=self.views.cpu())

    def save(self, out: str | os.PathLike, *, force: bool = False, colmap: bool = True, depth: bool = True,
             flythrough: FlythroughOptions | None = FlythroughOptions(), rerun: str | None = None,
             reporter: Reporter | None = None, preview: bool = True,
             export: Sequence[str] = DEFAULT_EXPORT, viewer: bool = True) -> dict[str, str]:
        """Write the outputs of DESIGN.md section 6 into ``out``, atomically as a folder.

        The files are written from one CPU copy (:meth:`cpu`); the fly-through and the preview's novel
        views are rendered from the Gaussians where they are (gsplat on CUDA with backend ``auto``).

        Args:
            out: output folder (must not exist unless ``force``)
            force: replace an existing folder
            colmap: write ``colmap/``
            depth: write ``depth/``
            flythrough: fly-through settings, or None for no video
            rerun: None, "save" (writes ``scene.rrd``), "spawn" or "connect[=ADDR]"
            reporter: progress reporter
            preview: write ``preview.png`` (views, depths, four novel views; :mod:`structsplat.outputs.preview`)
            export: Gaussian files, from ``ply`` (``gaussians.ply``) and ``spz`` (``scene.spz``);
                see :mod:`structsplat.outputs.exports`
            viewer: write ``viewer.html``, the scene in one offline web page (:mod:`structsplat.outputs.viewer`)

        Returns:
            output kind -> path (inside the final folder)

        Raises:
            PartialOutputError: the folder is published but an optional output failed: the fly-through
                encoder (no ``flythrough.mp4``), or ``spawn`` / ``connect`` found no Rerun viewer. The
                error holds the written paths; ``report.json`` lists the failures under ``failed``.
        """
        return save_reconstruction(self, Path(out), force=force, colmap=colmap, depth=depth,
                                   flythrough=flythrough, rerun=rerun, reporter=reporter or Reporter(),
                                   preview=preview, export=export, viewer=viewer)


def prepare_output(out: Path, force: bool) -> Path:
    """Check the output folder can be written; return the temporary sibling folder to fill."""
    if out.exists() and not force:
        raise OutputExistsError(f"{out}: output folder exists; pass --force to replace it or choose another --out")
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out}: exists and is not a folder")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StructsplatError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    if not os.access(parent, os.W_OK):
        raise StructsplatError(f"{out}: cannot write into {parent} (permission denied)")
    tmp = parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    return tmp


def save_reconstruction(rec: Reconstruction, out: Path, *, force: bool, colmap: bool, depth: bool,
                        flythrough: FlythroughOptions | None, rerun: str | None, reporter: Reporter,
                        preview: bool = True, export: Sequence[str] = DEFAULT_EXPORT,
                        viewer: bool = True) -> dict[str, str]:
    """See :meth:`Reconstruction.save`."""
    t0 = time.perf_counter()
    created = first_missing(out.parent)  # folders above out that this run creates, removed if it fails
    try:
        tmp = prepare_output(out, force)
    except BaseException:
        remove_created(created, out.parent)
        raise
    written: dict[str, str] = {}
    try:
        task = reporter.task("writing outputs", total=6)
        on_device = rec.gaussians  # rendered where they are
        rec = rec.cpu()  # the writers' copy, made once (it shares the caller's timings dict)
        _write_scene_files(tmp, rec, written, reporter, task, colmap=colmap, depth=depth, export=export)
        rec.timings["write"] = time.perf_counter() - t0
        failures = _write_optional_sinks(tmp, out, rec, on_device, written, reporter, flythrough=flythrough,
                                         rerun=rerun, preview=preview, viewer=viewer)
        write_json_atomic(tmp / "report.json", _report(rec, written, failures))
        replace_folder(tmp, out)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        remove_created(created, out.parent)
        if isinstance(exc, OSError) and not isinstance(exc, OutputWriteError) and exc.errno is not None:
            raise write_failure(exc, tmp, out) from exc
        raise
    paths = {k: str(out / v) for k, v in written.items()}
    if failures:
        raise PartialOutputError(str(out), failures, paths)
    return paths


def _write_scene_files(tmp: Path, rec: Reconstruction, written: dict[str, str], reporter: Reporter, task, *,
                       colmap: bool, depth: bool, export: Sequence[str]) -> None:
    """The scene itself, the six steps of the "writing outputs" task: ``views/``, the exports (PLY, SPZ),
    ``depth/``, ``cameras.json`` and ``transforms.json``, ``colmap/``; each one's entry added to ``written``."""
    import cv2

    names = rec.cameras.names
    views_dir = tmp / "views"
    views_dir.mkdir()
    for name, view in zip(names, rec.views, strict=True):
        ok, png = cv2.imencode(".png", cv2.cvtColor(image_u8(view), cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError(f"views/{name}.png: PNG encoding failed")
        write_bytes_atomic(views_dir / f"{name}.png", png.tobytes())  # a full disk raises OSError here
    written["views"] = "views/"
    reporter.advance(task)
    written.update(write_exports(tmp, rec.gaussians, export))  # gaussians.ply, scene.spz
    reporter.advance(task)
    scales: dict[str, float] = {}
    if depth:
        scales = write_depth_maps(tmp / "depth", names, rec.depths.numpy(), preview=True)
        written["depth"] = "depth/"
    reporter.advance(task)
    metas = [ViewMeta(name=f.name, source_file=str(f.source), frame_index=f.index if f.video else None,
                      depth_png_scale=scales.get(f.name)) for f in rec.frames]
    write_cameras_json(tmp / "cameras.json", rec.cameras, metas, model_id=rec.model,
                       weights_id=";".join(f"{k}={v}" for k, v in rec.weights.items()) or None)
    write_transforms_json(tmp / "transforms.json", rec.cameras, [f"views/{n}.png" for n in names],
                          ply_file_path="gaussians.ply" if "gaussians" in written else None)
    written["cameras"] = "cameras.json"
    written["transforms"] = "transforms.json"
    reporter.advance(task)
    if colmap:
        write_colmap_text(tmp / "colmap", rec.cameras, rec.gaussians, image_names=[f"{n}.png" for n in names])
        written["colmap"] = "colmap/"
    reporter.advance(task)
    reporter.done(task)


def _write_optional_sinks(tmp: Path, out: Path, rec: Reconstruction, on_device: Gaussians, written: dict[str, str],
                          reporter: Reporter, *, flythrough: FlythroughOptions | None, rerun: str | None,
                          preview: bool, viewer: bool) -> dict[str, str]:
    """The fly-through, the Rerun recording, the preview and the viewer page, each timed in ``rec.timings``.

    A failed fly-through encoder or an unreachable Rerun viewer keeps the scene: the failure is returned
    (output kind -> one-line reason) instead of raised.
    """
    failures: dict[str, str] = {}
    fly_frames: list[np.ndarray] | None = [] if (rerun or preview) else None
    fly_cams = None
    if flythrough is not None:
        t1 = time.perf_counter()
        near_far = robust_near_far(rec.depths.reshape(-1, rec.depths.shape[-1]).numpy())
        try:
            _, fly_cams = write_flythrough(tmp / "flythrough.mp4", on_device, rec.cameras, flythrough,
                                           reporter=reporter, depth_range=near_far, keep_frames=fly_frames)
        except VideoError as exc:  # the writer removed its temporary file; no video, the rest goes on
            failures["flythrough"] = first_line(exc).replace(str(tmp), str(out))  # the name it would have had
            fly_cams = None
            if fly_frames is not None:
                fly_frames.clear()  # the preview renders its own novel views, rerun logs no fly-through
        else:
            written["flythrough"] = "flythrough.mp4"
        rec.timings["flythrough"] = time.perf_counter() - t1
    if rerun:
        t2 = time.perf_counter()
        try:
            written.update(log_rerun(rec, tmp, rerun, fly_cams, fly_frames or None))
        except ConnectionError as exc:
            if rerun == "save":
                raise
            failures["rerun"] = first_line(exc)  # spawn / connect: no viewer could be reached
        rec.timings["rerun"] = time.perf_counter() - t2
    if preview:
        t3 = time.perf_counter()
        write_reconstruction_preview(tmp / "preview.png", rec, fly_frames or [], flythrough, on_device)
        written["preview"] = "preview.png"
        rec.timings["preview"] = time.perf_counter() - t3
    if viewer:
        t4 = time.perf_counter()
        write_reconstruction_viewer(tmp, out.name, rec, written)
        written["viewer"] = "viewer.html"
        rec.timings["viewer"] = time.perf_counter() - t4
    return failures


def _report(rec: Reconstruction, written: dict[str, str], failures: dict[str, str]) -> dict:
    """The content of ``report.json``: inputs, sampled frames, settings, model, weights, outputs, versions,
    timings."""
    return {
        "format": "structsplat-report", "version": 1,
        "inputs": sorted({str(f.source) for f in rec.frames}),
        "frames": [{"name": f.name, "source": str(f.source), "index": f.index, "timestamp": f.timestamp,
                    "reason": f.reason, "score": f.score} for f in rec.frames],
        "settings": rec.settings, "model": rec.model,
        "model_choice": rec.model_reason or "named by the caller",
        "weights": weights_record(rec.weights, rec.weights_sha256),
        "counts": {"views": len(rec.frames), "gaussians": len(rec.gaussians)},
        "outputs": written, "failed": failures, "transposed": rec.transposed,
        "units": "model units (scale-free); world frame = first view's camera; OpenCV axes",
        "versions": versions(), "timings": rec.timings,
    }


def load_reconstruction(folder: str | os.PathLike) -> Reconstruction:
    """A scene folder written by :meth:`Reconstruction.save` read back: ``gaussians.ply`` (or ``scene.spz``),
    ``cameras.json``, ``views/``, ``depth/*.npy`` (zeros where absent) and ``report.json`` (frames, model,
    settings).

    Args:
        folder: the scene folder

    Returns:
        The reconstruction, on the CPU, without ``frame_source``, weights or timings.

    Raises:
        StructsplatError: not a scene folder, or a view or ``report.json`` is missing or unreadable.
    """
    root = Path(folder)
    if not root.is_dir():
        raise StructsplatError(f"{root}: not a scene folder")
    report = read_report(root)
    gaussians, cameras = load_scene(root, cameras=root / "cameras.json" if (root / "cameras.json").is_file() else None)
    views, depths = [], []
    for name in cameras.names:
        png = root / "views" / f"{name}.png"
        if not png.is_file():
            raise StructsplatError(f"{png}: the view is missing (refine needs the scene's views/)")
        views.append(torch.from_numpy(load_image(png)).permute(2, 0, 1))
        npy = root / "depth" / f"{name}.npy"
        depths.append(torch.from_numpy(np.load(npy)).float() if npy.is_file()
                      else torch.zeros(cameras.height, cameras.width))
    frames = [Frame(source=Path(f["source"]), index=int(f["index"]), timestamp=f.get("timestamp"), name=f["name"],
                    video=bool(f.get("video", False)), reason=f.get("reason", ""), score=f.get("score"))
              for f in report.get("frames", [])]
    return Reconstruction(gaussians=gaussians, cameras=cameras, depths=torch.stack(depths), views=torch.stack(views),
                          frames=frames, model=str(report.get("model", "unknown")), transposed=bool(report.get("transposed")),
                          settings=dict(report.get("settings", {})), timings={})


def summary(rec: Reconstruction, paths: dict[str, str]) -> dict:
    """The machine-readable summary ``--json`` prints."""
    return {"model": rec.model, "views": [f.name for f in rec.frames], "gaussians": len(rec.gaussians),
            "transposed": rec.transposed, "outputs": paths, "timings": rec.timings,
            "allocator": rec.settings.get("allocator", "system")}


def dumps(obj: dict) -> str:
    return json.dumps(obj, indent=2, default=str)
