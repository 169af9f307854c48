"""Helpers of writing a reconstruction's folder: the report's records, write failures, the preview
sheet and the rerun recording. :func:`structsplat.outputs.reconstruction.save_reconstruction` drives
them; they live here so that module keeps to the order of the writes and publishing the folder.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np
import torch

import structsplat
from structsplat.outputs.flythrough import FlythroughOptions
from structsplat.runtime.atomic import final_name
from structsplat.types import Cameras, Gaussians
from structsplat.weights.hashes import file_sha256
from structsplat.weights.sources import cache_blob_sha256

__all__ = ["OutputWriteError", "first_missing", "image_u8", "log_rerun", "remove_created", "versions",
           "weights_record", "write_failure", "write_reconstruction_preview", "write_reconstruction_viewer",
           "NESTED_TIMINGS", "stage_seconds"]


def image_u8(view: torch.Tensor) -> np.ndarray:
    return (view.permute(1, 2, 0).clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()


def weights_record(weights: dict[str, str], known: dict[str, str] | None = None) -> dict[str, dict]:
    out = {}
    for role, path in weights.items():
        p = Path(path)
        # known on load, named by the hub cache's blob, or from the hash cache (hashed once per size and mtime)
        sha = (known or {}).get(role) or cache_blob_sha256(p) or (file_sha256(p) if p.is_file() else None)
        out[role] = {"path": str(p), "sha256": sha, "bytes": p.stat().st_size if p.is_file() else None}
    return out


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"structsplat": structsplat.__version__, "python": platform.python_version()}
    for dist in ("torch", "numpy", "transformers", "gsplat", "numba", "av", "opencv-python-headless"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            pass
    return out


class OutputWriteError(OSError):
    """Writing the outputs failed (disk full, quota, I/O error): a failure while running (exit 1).

    The message names the output file as it would have been called and says that nothing was published
    (or that the folder replaced with ``force`` is unchanged).
    """

    def __str__(self) -> str:
        return str(self.strerror)


def write_failure(exc: OSError, tmp: Path, out: Path) -> OutputWriteError:
    where = out
    if exc.filename:
        path = Path(os.fsdecode(exc.filename))
        try:
            rel = path.relative_to(tmp)
        except ValueError:
            where = path
        else:
            where = out / rel.parent / final_name(rel.name)
    kept = f"{out} is unchanged" if out.exists() else f"nothing was written to {out}"
    return OutputWriteError(exc.errno, f"{where}: {exc.strerror or exc} while writing the outputs; {kept}")


def first_missing(folder: Path) -> Path | None:
    """The highest missing folder on the way to ``folder`` (None when it exists)."""
    folder = folder.absolute()
    top = None
    while not folder.exists() and folder != folder.parent:
        top, folder = folder, folder.parent
    return top


def remove_created(top: Path | None, folder: Path) -> None:
    """Remove the empty folders from ``folder`` up to ``top`` (those this run made)."""
    if top is None:
        return
    folder = folder.absolute()
    while True:
        try:
            folder.rmdir()
        except OSError:
            return
        if folder == top:
            return
        folder = folder.parent


NESTED_TIMINGS = ("sfm",)
"""Keys of a reconstruction's ``timings`` that time a part of another stage: ``sfm`` runs inside ``decode``."""


def stage_seconds(timings: dict[str, float], leave_out: tuple[str, ...] = ()) -> float:
    """The seconds of the stages in ``timings``, each counted once (:data:`NESTED_TIMINGS` are parts of
    another stage), without the stages named in ``leave_out``."""
    return float(sum(v for k, v in timings.items() if k not in NESTED_TIMINGS and k not in leave_out))


def write_reconstruction_preview(path: Path, rec, fly_frames: list[np.ndarray],
                   flythrough: FlythroughOptions | None, gaussians: Gaussians) -> None:
    """``preview.png``: the views, their depths and four frames of the fly-through (rendered here from
    ``gaussians``, on their device, when no video was made, on the default path)."""
    from structsplat.geometry.trajectory import make_trajectory
    from structsplat.outputs.flythrough import gaussians_center, render_frames
    from structsplat.outputs.preview import novel_view_indices, write_preview

    if fly_frames:
        novel = [fly_frames[i] for i in novel_view_indices(len(fly_frames))]
    else:
        opts = flythrough or FlythroughOptions()
        path_cams = make_trajectory(rec.cameras, opts.trajectory, opts.frames,
                                    center=gaussians_center(gaussians).to(rec.cameras.extrinsics))
        idx = novel_view_indices(len(path_cams))
        picked = Cameras(path_cams.extrinsics[idx], path_cams.intrinsics[idx], path_cams.width, path_cams.height)
        novel = [rgb for rgb, _, _ in render_frames(gaussians, picked, backend=opts.backend)]
    seconds = stage_seconds(rec.timings, leave_out=("preview",))
    title = (f"{rec.model} | {len(rec.gaussians):,} Gaussians | {len(rec.frames)} views | "
             f"{seconds:.1f} s")
    write_preview(path, [image_u8(v) for v in rec.views], [d.numpy() for d in rec.depths], novel,
                  view_names=list(rec.cameras.names), title=title)


def write_reconstruction_viewer(tmp: Path, title: str, rec, written: dict[str, str]) -> None:
    """``viewer.html`` in ``tmp``: the scene in one offline page, from ``scene.spz`` when it was exported
    (else the SPZ is encoded in memory), starting at the first source camera, orbiting the scene's centre."""
    from structsplat.outputs.viewer import scene_target, spz_bytes, write_viewer

    spz = tmp / written["spz"] if "spz" in written else spz_bytes(rec.gaussians)
    write_viewer(tmp / "viewer.html", spz, rec.cameras, title=title, target=scene_target(rec.gaussians))


def log_rerun(rec, tmp: Path, mode: str, fly_cams: Cameras | None,
               fly_frames: list[np.ndarray] | None) -> dict[str, str]:
    from structsplat.outputs.rerun import log_reconstruction

    target = f"save:{tmp / 'scene.rrd'}" if mode == "save" else mode
    views = np.stack([image_u8(v) for v in rec.views])
    log_reconstruction(target, images=views, cameras=rec.cameras, depths=rec.depths.numpy(),
                       gaussians=rec.gaussians, flythrough_frames=fly_frames,
                       flythrough_cameras=fly_cams if fly_frames else None)
    return {"rerun": "scene.rrd"} if mode == "save" else {}
