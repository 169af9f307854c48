"""``cameras.json``: the cameras of a reconstruction, with their conventions spelled out.

Layout (``format_version`` 1)::

    {
      "format": "structsplat.cameras",
      "format_version": 1,
      "conventions": {...},            # axes, w2c meaning, units, quaternion order (checked on read)
      "model_id": "structsplat-official", "weights_id": "hf://...",   # strings or null
      "width": 518, "height": 294,
      "views": [
        {"name": "view_000", "source_file": "in/IMG_1.jpg", "frame_index": null,
         "role": "source", "width": 518, "height": 294,
         "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
         "w2c": 4×4, "c2w": 4×4, "qvec_w2c": [w, x, y, z],
         "depth_png_scale": 0.0001}    # optional: depth = png_value * scale
      ]
    }

Numbers are written as the shortest decimal that round-trips the float32 value (via float64), so
reading a file back gives bit-identical ``Cameras`` tensors. The reader validates everything and
raises :class:`CamerasFileError` naming the file, the view and the problem, e.g.
``out/cameras.json: view 2 'K' must be 3×3``.

:func:`read_scene_cameras` loads the cameras of a scene folder in any of the formats this package
writes: ``cameras.json``, nerfstudio ``transforms.json`` or a COLMAP text model.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from structsplat.errors import CamerasFileError
from structsplat.formats.colmap import read_colmap_text
from structsplat.formats.nerfstudio import read_transforms_json
from structsplat.geometry.quaternions import matrix_to_quat, quat_angle
from structsplat.runtime.atomic import write_json_atomic
from structsplat.types import Cameras

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "CONVENTIONS",
    "CamerasFileError",
    "ViewMeta",
    "CamerasMeta",
    "SceneCameras",
    "cameras_to_json",
    "cameras_from_json",
    "write_cameras_json",
    "read_cameras_json",
    "read_scene_cameras",
]

FORMAT_NAME = "structsplat.cameras"
FORMAT_VERSION = 1
CONVENTIONS: dict[str, str] = {
    "axes": "opencv",
    "axes_description": "camera x right, y down, z forward (OpenCV)",
    "w2c": "world-to-camera: p_camera = w2c @ [p_world, 1] (column vectors); c2w = inverse(w2c)",
    "world": "the first source camera's frame",
    "units": "model units: scale-free, not metres",
    "quaternion_order": "wxyz",
    "quaternion": "qvec_w2c is the rotation of w2c, Hamilton, w >= 0",
    "intrinsics": "K in pixels; pixel (row i, column j) has its centre at (j + 0.5, i + 0.5)",
    "depth": "depth/NAME.npy float32 z-depth; depth/NAME.png uint16 with depth = value * depth_png_scale, "
             "0 = invalid",
}
# Checked on read: a file that states other values here is not in our conventions.
_CHECKED_CONVENTIONS = ("axes", "quaternion_order")
_ROT_TOL = 1e-4  # orthonormality and w2c/c2w consistency, relative to the matrix scale


@dataclass
class ViewMeta:
    """Per-view facts that ``Cameras`` does not hold.

    Args:
        name: view name (same as ``Cameras.names``)
        source_file: the input file the view came from (image or video), or None
        frame_index: frame number inside a video source, or None for still images
        depth_png_scale: ``depth = png_value * scale`` for ``depth/NAME.png``, or None
    """

    name: str
    source_file: str | None = None
    frame_index: int | None = None
    depth_png_scale: float | None = None


@dataclass
class CamerasMeta:
    """File-level facts of a ``cameras.json``.

    Args:
        views: per-view metadata, in view order [S]
        model_id: the model preset that produced the cameras, or None
        weights_id: the weights (path, hf:// id or hash), or None
        format_version: the file's format version
        conventions: the file's conventions block
    """

    views: list[ViewMeta]
    model_id: str | None = None
    weights_id: str | None = None
    format_version: int = FORMAT_VERSION
    conventions: dict[str, str] = field(default_factory=lambda: dict(CONVENTIONS))


@dataclass
class SceneCameras:
    """Cameras of a scene folder and the image of each view.

    Args:
        cameras: the cameras, OpenCV axes [S]
        image_paths: image file of each view (None where the format names none) [S]
        source: the file the cameras were read from
    """

    cameras: Cameras
    image_paths: list[Path | None]
    source: Path


def cameras_to_json(cameras: Cameras, views: Sequence[ViewMeta] | None = None, *,
                    model_id: str | None = None, weights_id: str | None = None) -> dict[str, Any]:
    """The ``cameras.json`` document of a camera set.

    Args:
        cameras: the cameras [S]
        views: per-view metadata matching ``cameras.names`` (default: names only) [S]
        model_id: model preset id
        weights_id: weights id

    Returns:
        A JSON-serialisable dict.
    """
    s = len(cameras)
    if views is None:
        views = [ViewMeta(name) for name in cameras.names]
    if len(views) != s:
        raise ValueError(f"{len(views)} ViewMeta for {s} cameras")
    for i, (v, name) in enumerate(zip(views, cameras.names, strict=True)):
        if v.name != name:
            raise ValueError(f"ViewMeta {i} is named {v.name!r} but camera {i} is {name!r}")
    exact = Cameras(cameras.extrinsics.detach().cpu().double(), cameras.intrinsics.detach().cpu().double(),
                    cameras.width, cameras.height, list(cameras.names), list(cameras.roles))
    w2c = exact.w2c_4x4  # float64 from the float32 values: c2w is the inverse to float64 precision
    c2w = exact.c2w_4x4
    k = exact.intrinsics
    q = matrix_to_quat(w2c[:, :3, :3])
    for name, t in (("extrinsics", w2c), ("intrinsics", k)):
        if not torch.isfinite(t).all():
            raise ValueError(f"Cameras.{name} has non-finite values")
    out_views = []
    for i, v in enumerate(views):
        entry: dict[str, Any] = {
            "name": v.name,
            "source_file": v.source_file,
            "frame_index": v.frame_index,
            "role": cameras.roles[i],
            "width": int(cameras.width),
            "height": int(cameras.height),
            "K": k[i].tolist(),
            "w2c": w2c[i].tolist(),
            "c2w": c2w[i].tolist(),
            "qvec_w2c": q[i].tolist(),
        }
        if v.depth_png_scale is not None:
            entry["depth_png_scale"] = float(v.depth_png_scale)
        out_views.append(entry)
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "conventions": dict(CONVENTIONS),
        "model_id": model_id,
        "weights_id": weights_id,
        "width": int(cameras.width),
        "height": int(cameras.height),
        "views": out_views,
    }


def write_cameras_json(path: str | os.PathLike[str], cameras: Cameras,
                       views: Sequence[ViewMeta] | None = None, *, model_id: str | None = None,
                       weights_id: str | None = None) -> Path:
    """Write ``cameras.json`` atomically (see the module doc for the layout).

    Args:
        path: output file
        cameras: the cameras [S]
        views: per-view metadata matching ``cameras.names`` [S]
        model_id: model preset id
        weights_id: weights id (path, hf:// id or sha256)

    Returns:
        ``path`` as a ``Path``.
    """
    doc = cameras_to_json(cameras, views, model_id=model_id, weights_id=weights_id)
    return write_json_atomic(path, doc)


class _Checker:
    """Validation helpers that raise CamerasFileError with the file name in front."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, msg: str) -> CamerasFileError:
        return CamerasFileError(f"{self.source}: {msg}")

    def matrix(self, value: Any, rows: int, cols: int, where: str) -> torch.Tensor:
        shape_ok = (isinstance(value, list) and len(value) == rows
                    and all(isinstance(r, list) and len(r) == cols for r in value))
        if not shape_ok:
            raise self.fail(f"{where} must be {rows}×{cols}")
        for r in value:
            for x in r:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                    raise self.fail(f"{where} must hold finite numbers, found {x!r}")
        return torch.tensor(value, dtype=torch.float64)

    def integer(self, value: Any, where: str, minimum: int, optional: bool = False) -> int | None:
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.fail(f"{where} must be an integer >= {minimum}, got {value!r}")
        return value

    def string(self, value: Any, where: str, optional: bool = False) -> str | None:
        if value is None and optional:
            return None
        if not isinstance(value, str) or (not optional and not value):
            raise self.fail(f"{where} must be a {'string' if optional else 'non-empty string'}, got {value!r}")
        return value


def _check_view(c: _Checker, i: int, v: Any, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate one view; return (K [3, 3], w2c [3, 4]) in float64."""
    where = f"view {i}"
    if not isinstance(v, dict):
        raise c.fail(f"{where} must be an object")
    for key in ("name", "role", "width", "height", "K", "w2c", "c2w"):
        if key not in v:
            raise c.fail(f"{where} lacks {key!r}")
    w = c.integer(v["width"], f"{where} 'width'", 1)
    h = c.integer(v["height"], f"{where} 'height'", 1)
    if (w, h) != (width, height):
        raise c.fail(f"{where} is {w}×{h} but the file says {width}×{height}; all views must share a size")
    k = c.matrix(v["K"], 3, 3, f"{where} 'K'")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise c.fail(f"{where} 'K' must have positive focal lengths, got fx={k[0, 0].item()}, fy={k[1, 1].item()}")
    if k[0, 1] != 0 or k[1, 0] != 0 or k[2].tolist() != [0.0, 0.0, 1.0]:
        raise c.fail(f"{where} 'K' must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    w2c = c.matrix(v["w2c"], 4, 4, f"{where} 'w2c'")
    c2w = c.matrix(v["c2w"], 4, 4, f"{where} 'c2w'")
    for name, m in (("w2c", w2c), ("c2w", c2w)):
        if m[3].tolist() != [0.0, 0.0, 0.0, 1.0]:
            raise c.fail(f"{where} '{name}' last row must be [0, 0, 0, 1]")
    r = w2c[:3, :3]
    if (r @ r.T - torch.eye(3, dtype=r.dtype)).abs().max() > _ROT_TOL or torch.det(r) <= 0:
        raise c.fail(f"{where} 'w2c' rotation is not a rotation matrix (orthonormal, det +1)")
    scale = 1.0 + w2c[:3, 3].abs().max().item()
    if (c2w @ w2c - torch.eye(4, dtype=r.dtype)).abs().max() > _ROT_TOL * scale:
        raise c.fail(f"{where} 'c2w' is not the inverse of 'w2c'")
    if "qvec_w2c" in v:
        if not (isinstance(v["qvec_w2c"], list) and len(v["qvec_w2c"]) == 4):
            raise c.fail(f"{where} 'qvec_w2c' must be 4 numbers [w, x, y, z]")
        q = c.matrix([v["qvec_w2c"]], 1, 4, f"{where} 'qvec_w2c'")[0]
        if q.norm() == 0 or quat_angle(q, matrix_to_quat(r)).item() > 1e-3:
            raise c.fail(f"{where} 'qvec_w2c' does not match the rotation of 'w2c' (w,x,y,z order?)")
    return k, w2c[:3]


def cameras_from_json(doc: Any, source: str = "cameras.json") -> tuple[Cameras, CamerasMeta]:
    """Validate a parsed ``cameras.json`` document and build ``Cameras`` and metadata.

    Args:
        doc: the parsed JSON
        source: file name used in error messages

    Returns:
        ``(cameras, meta)``: float32 cameras [S] and the per-view and file-level metadata.
    """
    c = _Checker(source)
    if not isinstance(doc, dict):
        raise c.fail("top level must be a JSON object")
    if doc.get("format") != FORMAT_NAME:
        raise c.fail(f"'format' must be {FORMAT_NAME!r}, got {doc.get('format')!r}")
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        raise c.fail(f"unsupported format_version {version!r} (this reader knows {FORMAT_VERSION})")
    conv = doc.get("conventions")
    if not isinstance(conv, dict):
        raise c.fail("lacks the 'conventions' object")
    for key in _CHECKED_CONVENTIONS:
        if conv.get(key) != CONVENTIONS[key]:
            raise c.fail(f"conventions.{key} is {conv.get(key)!r}; only {CONVENTIONS[key]!r} is supported")
    model_id = c.string(doc.get("model_id"), "'model_id'", optional=True)
    weights_id = c.string(doc.get("weights_id"), "'weights_id'", optional=True)
    width = c.integer(doc.get("width"), "'width'", 1)
    height = c.integer(doc.get("height"), "'height'", 1)
    views = doc.get("views")
    if not isinstance(views, list) or not views:
        raise c.fail("'views' must be a non-empty list")
    ks, exts, names, roles, metas = [], [], [], [], []
    for i, v in enumerate(views):
        k, ext = _check_view(c, i, v, width, height)
        name = c.string(v["name"], f"view {i} 'name'")
        if name in names:
            raise c.fail(f"view {i} 'name' {name!r} repeats view {names.index(name)}")
        if v["role"] not in ("source", "target"):
            raise c.fail(f"view {i} 'role' must be 'source' or 'target', got {v['role']!r}")
        scale = v.get("depth_png_scale")
        if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float))
                                  or not math.isfinite(scale) or scale <= 0):
            raise c.fail(f"view {i} 'depth_png_scale' must be a positive number, got {scale!r}")
        metas.append(ViewMeta(
            name=name,
            source_file=c.string(v.get("source_file"), f"view {i} 'source_file'", optional=True),
            frame_index=c.integer(v.get("frame_index"), f"view {i} 'frame_index'", 0, optional=True),
            depth_png_scale=None if scale is None else float(scale),
        ))
        ks.append(k)
        exts.append(ext)
        names.append(name)
        roles.append(v["role"])
    cameras = Cameras(
        extrinsics=torch.stack(exts).to(torch.float32),
        intrinsics=torch.stack(ks).to(torch.float32),
        width=width,
        height=height,
        names=names,
        roles=roles,
    )
    meta = CamerasMeta(views=metas, model_id=model_id, weights_id=weights_id,
                       format_version=version, conventions=dict(conv))
    return cameras, meta


def read_cameras_json(path: str | os.PathLike[str]) -> tuple[Cameras, CamerasMeta]:
    """Read and validate a ``cameras.json``.

    Args:
        path: the file

    Returns:
        ``(cameras, meta)``; raises :class:`CamerasFileError` (a ``ValueError``) on any problem.
    """
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except json.JSONDecodeError as e:
        raise CamerasFileError(f"{path}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from e
    except UnicodeDecodeError as e:
        raise CamerasFileError(f"{path}: not UTF-8 text") from e
    return cameras_from_json(doc, str(path))


def read_scene_cameras(folder: str | os.PathLike[str], *, allow_distortion: bool = False) -> SceneCameras:
    """Load the cameras of a scene folder, whichever supported format it holds.

    Looked for, in this order: ``cameras.json`` (images ``views/NAME.png`` when present, else the
    recorded source file), ``transforms.json`` (nerfstudio; images from ``file_path``), a COLMAP
    text model in ``sparse/0``, ``colmap``, ``sparse`` or the folder itself (images in ``images/``).

    Args:
        folder: the scene folder
        allow_distortion: for nerfstudio and COLMAP scenes, ignore lens distortion (with a
            warning) instead of refusing it

    Returns:
        The cameras, one image path per view, and the file they came from.
    """
    root = Path(folder)
    if (root / "cameras.json").is_file():
        cams, meta = read_cameras_json(root / "cameras.json")
        paths: list[Path | None] = []
        for v in meta.views:
            view_png = root / "views" / f"{v.name}.png"
            paths.append(view_png if view_png.is_file() else
                         (root / v.source_file if v.source_file is not None else None))
        return SceneCameras(cams, paths, root / "cameras.json")
    if (root / "transforms.json").is_file():
        cams, file_paths = read_transforms_json(root / "transforms.json", allow_distortion=allow_distortion)
        return SceneCameras(cams, [root / p for p in file_paths], root / "transforms.json")
    for sub in ("sparse/0", "colmap", "sparse", "."):
        model = root / sub
        if (model / "cameras.txt").is_file() and (model / "images.txt").is_file():
            cams, image_names = read_colmap_text(model, allow_distortion=allow_distortion)
            return SceneCameras(cams, [root / "images" / n for n in image_names], model / "images.txt")
    raise FileNotFoundError(f"{root}: no cameras.json, transforms.json or COLMAP text model "
                            "(cameras.txt + images.txt in sparse/0, colmap, sparse or the folder)")
