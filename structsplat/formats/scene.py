"""A saved scene read back: Gaussians and cameras from a ``reconstruct`` output folder or from files.

A scene is a ``reconstruct`` output folder (``gaussians.ply``, or ``scene.spz`` where no PLY was
exported, + ``cameras.json``), or a Gaussians file (PLY or SPZ) plus a cameras file
(``cameras.json``, nerfstudio ``transforms.json`` or a COLMAP text folder). :func:`read_report` reads
the folder's ``report.json`` (what ``structsplat refine`` and :func:`structsplat.pipeline.load_reconstruction`
take from it: the inputs, the frames, the model and the settings).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from structsplat.errors import StructsplatError
from structsplat.formats.cameras import read_cameras_json, read_scene_cameras
from structsplat.formats.colmap import read_colmap_text
from structsplat.formats.nerfstudio import read_transforms_json
from structsplat.formats.ply import read_ply
from structsplat.formats.spz import read_spz
from structsplat.types import Cameras, Gaussians

__all__ = ["load_scene", "read_report"]


def load_scene(scene: str | os.PathLike | None = None, *, ply: str | os.PathLike | None = None,
               cameras: str | os.PathLike | None = None) -> tuple[Gaussians, Cameras]:
    """Read Gaussians and cameras from a scene folder, or from explicit files.

    Args:
        scene: a ``reconstruct`` output folder
        ply: the Gaussians file, PLY or ``.spz`` (default ``scene/gaussians.ply``, else ``scene/scene.spz``)
        cameras: ``cameras.json``, ``transforms.json`` or a COLMAP text folder (default: found in ``scene``)
    """
    if scene is None and (ply is None or cameras is None):
        raise StructsplatError("give a scene folder, or both --ply and --cameras")
    base = Path(scene) if scene is not None else None
    if base is not None and not base.is_dir():
        raise StructsplatError(f"{base}: not a scene folder")
    ply_path = Path(ply) if ply is not None else base / "gaussians.ply"
    if ply is None and not ply_path.is_file() and (base / "scene.spz").is_file():
        ply_path = base / "scene.spz"  # a scene exported with --export spz only
    if not ply_path.is_file():
        raise StructsplatError(f"{ply_path}: Gaussians file not found")
    try:
        gaussians = read_spz(ply_path) if ply_path.suffix.lower() == ".spz" else read_ply(ply_path)
    except ValueError as exc:
        raise StructsplatError(f"{ply_path}: {exc}") from None
    try:
        if cameras is None:
            cams = read_scene_cameras(base).cameras
        else:
            cpath = Path(cameras)
            if cpath.is_dir():
                cams = read_colmap_text(cpath)[0]
            elif cpath.name == "transforms.json" or _is_nerfstudio(cpath):
                cams = read_transforms_json(cpath)[0]
            else:
                cams = read_cameras_json(cpath)[0]
    except (ValueError, OSError) as exc:
        raise StructsplatError(str(exc).splitlines()[0]) from None
    return gaussians, cams


def _is_nerfstudio(path: Path) -> bool:
    try:
        head = path.read_text()[:4096]
    except OSError:
        return False
    return '"frames"' in head and '"transform_matrix"' in head


def read_report(folder: str | os.PathLike) -> dict:
    """The ``report.json`` of a scene folder written by ``reconstruct``, as a dict.

    Raises:
        StructsplatError: the file is missing or is not JSON (the message names it).
    """
    path = Path(folder) / "report.json"
    if not path.is_file():
        raise StructsplatError(f"{path}: not found (refine takes a folder written by structsplat reconstruct)")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise StructsplatError(f"{path}: not readable JSON ({str(exc).splitlines()[0]})") from None
