"""nerfstudio ``transforms.json``: writer and reader.

The format (nerfstudio's "nerfstudio data" convention):

- ``frames[i].transform_matrix`` is the **camera-to-world** 4×4 in **OpenGL** camera axes (x right,
  y up, z backwards). From our OpenCV cameras: ``c2w_gl = c2w_cv @ diag(1, -1, -1, 1)``; the
  inverse map is the same product (the diagonal is its own inverse).
- Intrinsics ``fl_x, fl_y, cx, cy, w, h`` in pixels, either at the top level (shared by all
  frames) or inside each frame (a frame's values override the top level). ``camera_model`` is
  ``"OPENCV"`` (the distortion model; all distortion coefficients are zero and omitted).
- ``file_path`` of each frame, relative to the folder of ``transforms.json``.
- When some views are targets, ``train_filenames`` lists the sources and ``val_filenames`` /
  ``test_filenames`` the targets (nerfstudio uses these lists as its splits); the reader gives
  views named in ``val_filenames`` or ``test_filenames`` the role ``"target"``.

Pixel convention: nerfstudio puts pixel centres at ``(j + 0.5, i + 0.5)`` like our rasterizer
(``docs/conventions.md``, "Pixels"), so ``cx`` and ``cy`` are written and read unchanged.

A top-level ``"structsplat"`` object states the units (scale-free) and the world frame; nerfstudio
ignores it. Writes are atomic.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import torch

from structsplat.errors import CamerasFileError
from structsplat.runtime.atomic import write_json_atomic
from structsplat.types import Cameras

__all__ = [
    "OPENCV_TO_OPENGL",
    "opencv_c2w_to_opengl",
    "opengl_c2w_to_opencv",
    "transforms_to_json",
    "write_transforms_json",
    "transforms_from_json",
    "read_transforms_json",
]

OPENCV_TO_OPENGL = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")


def opencv_c2w_to_opengl(c2w: torch.Tensor) -> torch.Tensor:
    """OpenCV camera-to-world to OpenGL camera-to-world: ``c2w @ diag(1, -1, -1, 1)``.

    Args:
        c2w: camera-to-world, OpenCV axes [..., 4, 4]
    """
    return c2w @ OPENCV_TO_OPENGL.to(c2w)


def opengl_c2w_to_opencv(c2w_gl: torch.Tensor) -> torch.Tensor:
    """OpenGL camera-to-world to OpenCV camera-to-world (the same flip of y and z).

    Args:
        c2w_gl: camera-to-world, OpenGL axes [..., 4, 4]
    """
    return c2w_gl @ OPENCV_TO_OPENGL.to(c2w_gl)


def _intrinsics(k: torch.Tensor) -> dict[str, float]:
    return {"fl_x": float(k[0, 0]), "fl_y": float(k[1, 1]), "cx": float(k[0, 2]), "cy": float(k[1, 2])}


def transforms_to_json(cameras: Cameras, file_paths: Sequence[str] | None = None, *,
                       per_frame_intrinsics: bool | None = None,
                       ply_file_path: str | None = None) -> dict[str, Any]:
    """The ``transforms.json`` document of a camera set.

    Args:
        cameras: OpenCV cameras [S]
        file_paths: image of each view, relative to the JSON file (default ``views/NAME.png``) [S]
        per_frame_intrinsics: write ``fl_x ... h`` in every frame; default: only when the views'
            intrinsics differ (otherwise once, at the top level)
        ply_file_path: optional ``ply_file_path`` entry (nerfstudio's initial points for splatfacto)

    Returns:
        A JSON-serialisable dict.
    """
    s = len(cameras)
    if file_paths is None:
        file_paths = [f"views/{name}.png" for name in cameras.names]
    if len(file_paths) != s:
        raise ValueError(f"{len(file_paths)} file paths for {s} cameras")
    k = cameras.intrinsics.detach().cpu().double()
    c2w_gl = opencv_c2w_to_opengl(cameras.c2w_4x4.detach().cpu().double())
    if not (torch.isfinite(k).all() and torch.isfinite(c2w_gl).all()):
        raise ValueError("cameras have non-finite values")
    if per_frame_intrinsics is None:
        per_frame_intrinsics = not bool((k == k[:1]).all())
    size = {"w": int(cameras.width), "h": int(cameras.height)}
    doc: dict[str, Any] = {"camera_model": "OPENCV", **size}
    if not per_frame_intrinsics:
        doc.update(_intrinsics(k[0]))
    frames = []
    for i in range(s):
        frame: dict[str, Any] = {"file_path": str(PurePosixPath(file_paths[i]))}
        if per_frame_intrinsics:
            frame.update(_intrinsics(k[i]))
            frame.update(size)
        frame["transform_matrix"] = c2w_gl[i].tolist()
        frames.append(frame)
    doc["frames"] = frames
    if "target" in cameras.roles:
        targets = [frames[i]["file_path"] for i in range(s) if cameras.roles[i] == "target"]
        doc["train_filenames"] = [frames[i]["file_path"] for i in range(s) if cameras.roles[i] == "source"]
        doc["val_filenames"] = targets
        doc["test_filenames"] = targets
    if ply_file_path is not None:
        doc["ply_file_path"] = ply_file_path
    doc["structsplat"] = {
        "units": "model units: scale-free, not metres",
        "world": "the first source camera's frame (transform_matrix is OpenGL camera-to-world)",
        "names": list(cameras.names),
    }
    return doc


def write_transforms_json(path: str | os.PathLike[str], cameras: Cameras,
                          file_paths: Sequence[str] | None = None, *,
                          per_frame_intrinsics: bool | None = None,
                          ply_file_path: str | None = None) -> Path:
    """Write a nerfstudio ``transforms.json`` atomically.

    Args:
        path: output file
        cameras: OpenCV cameras [S]
        file_paths: image of each view, relative to the JSON file (default ``views/NAME.png``) [S]
        per_frame_intrinsics: see :func:`transforms_to_json`
        ply_file_path: optional initial point cloud for nerfstudio

    Returns:
        ``path`` as a ``Path``.
    """
    doc = transforms_to_json(cameras, file_paths, per_frame_intrinsics=per_frame_intrinsics,
                             ply_file_path=ply_file_path)
    return write_json_atomic(path, doc)


def _number(c_fail, value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise c_fail(f"{where} must be a finite number, got {value!r}")
    return float(value)


def frame_file_path(fail, frame: Any, i: int) -> str:
    """Frame ``i``'s ``file_path``, checked: the frame is an object and the path a non-empty string.

    Args:
        fail: makes the error to raise from a message (it names the file)
        frame: the frame's JSON value
        i: its position in ``frames``
    """
    if not isinstance(frame, dict):
        raise fail(f"frame {i} must be an object")
    fp = frame.get("file_path")
    if not isinstance(fp, str) or not fp:
        raise fail(f"frame {i} 'file_path' must be a non-empty string, got {fp!r}")
    return fp


def _frame_intrinsics(fail, doc: dict[str, Any], frame: dict[str, Any], i: int,
                      allow_distortion: bool) -> tuple[list[float], int, int, bool]:
    """fx, fy, cx, cy, w, h of frame i (frame values override the top level), and distortion seen."""

    def get(key: str) -> Any:
        return frame[key] if key in frame else doc.get(key)

    where = f"frame {i}"
    model = get("camera_model") or "OPENCV"
    if model not in _PINHOLE_MODELS:
        raise fail(f"{where} camera_model {model!r} is not a pinhole model ({', '.join(_PINHOLE_MODELS)})")
    distorted = False
    for key in _DISTORTION_KEYS:
        if get(key) not in (None, 0, 0.0):
            if not allow_distortion:
                raise fail(f"{where} has distortion {key}={get(key)!r}; undistort the images first "
                           "(or pass allow_distortion=True to ignore it)")
            distorted = True
    sizes = []
    for key in ("w", "h"):
        value = get(key)
        integral = isinstance(value, float) and value.is_integer()
        if isinstance(value, bool) or not (isinstance(value, int) or integral) or value < 1:
            raise fail(f"{where} '{key}' must be a positive integer, got {value!r}")
        sizes.append(int(value))
    w, h = sizes
    if get("fl_x") is not None:
        fx = _number(fail, get("fl_x"), f"{where} 'fl_x'")
    elif get("camera_angle_x") is not None:
        fx = 0.5 * w / math.tan(0.5 * _number(fail, get("camera_angle_x"), f"{where} 'camera_angle_x'"))
    else:
        raise fail(f"{where} has neither 'fl_x' nor 'camera_angle_x'")
    if get("fl_y") is not None:
        fy = _number(fail, get("fl_y"), f"{where} 'fl_y'")
    elif get("camera_angle_y") is not None:
        fy = 0.5 * h / math.tan(0.5 * _number(fail, get("camera_angle_y"), f"{where} 'camera_angle_y'"))
    else:
        fy = fx
    if fx <= 0 or fy <= 0:
        raise fail(f"{where} focal lengths must be positive, got fl_x={fx}, fl_y={fy}")
    cx = _number(fail, get("cx"), f"{where} 'cx'") if get("cx") is not None else w / 2.0
    cy = _number(fail, get("cy"), f"{where} 'cy'") if get("cy") is not None else h / 2.0
    return [fx, fy, cx, cy], w, h, distorted


def transforms_from_json(doc: Any, source: str = "transforms.json", *,
                         allow_distortion: bool = False) -> tuple[Cameras, list[str]]:
    """Cameras from a parsed ``transforms.json`` (see :func:`read_transforms_json`).

    Args:
        doc: the parsed JSON
        source: file name used in error messages
        allow_distortion: ignore non-zero distortion coefficients (with a warning)
    """

    def fail(msg: str) -> CamerasFileError:
        return CamerasFileError(f"{source}: {msg}")

    if not isinstance(doc, dict):
        raise fail("top level must be a JSON object")
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise fail("'frames' must be a non-empty list")
    held_out = set(doc.get("val_filenames") or []) | set(doc.get("test_filenames") or [])
    ks, exts, paths, roles = [], [], [], []
    size = None
    any_distortion = False
    for i, frame in enumerate(frames):
        fp = frame_file_path(fail, frame, i)
        (fx, fy, cx, cy), w, h, distorted = _frame_intrinsics(fail, doc, frame, i, allow_distortion)
        any_distortion |= distorted
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise fail(f"frame {i} is {w}×{h} but frame 0 is {size[0]}×{size[1]}; all views must share a size")
        m = frame.get("transform_matrix")
        ok = isinstance(m, list) and len(m) == 4 and all(isinstance(r, list) and len(r) == 4 for r in m)
        if not ok:
            raise fail(f"frame {i} 'transform_matrix' must be 4×4")
        c2w_gl = torch.tensor([[_number(fail, x, f"frame {i} 'transform_matrix'") for x in r] for r in m],
                              dtype=torch.float64)
        c2w = opengl_c2w_to_opencv(c2w_gl)
        r = c2w[:3, :3]
        if (r.T @ r - torch.eye(3, dtype=r.dtype)).abs().max() > 1e-4 or torch.det(r) <= 0:
            raise fail(f"frame {i} 'transform_matrix' rotation is not orthonormal with det +1")
        rt = r.T
        exts.append(torch.cat([rt, -rt @ c2w[:3, 3:]], dim=1))
        ks.append(torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64))
        paths.append(fp)
        roles.append("target" if fp in held_out else "source")
    if any_distortion:
        warnings.warn(f"{source}: lens distortion ignored; the cameras are treated as pinholes", stacklevel=3)
    names = _names(doc, paths)
    cameras = Cameras(
        extrinsics=torch.stack(exts).to(torch.float32),
        intrinsics=torch.stack(ks).to(torch.float32),
        width=size[0],
        height=size[1],
        names=names,
        roles=roles,
    )
    return cameras, paths


def _names(doc: dict[str, Any], paths: list[str]) -> list[str]:
    """View names: ours when the file records them, else file stems made unique."""
    recorded = (doc.get("structsplat") or {}).get("names") if isinstance(doc.get("structsplat"), dict) else None
    if (isinstance(recorded, list) and len(recorded) == len(paths) and len(set(recorded)) == len(paths)
            and all(isinstance(n, str) and n for n in recorded)):
        return list(recorded)
    names: list[str] = []
    for i, p in enumerate(paths):
        stem = PurePosixPath(p).stem or f"view_{i:03d}"
        names.append(stem if stem not in names else f"{stem}_{i:03d}")
    return names


def read_transforms_json(path: str | os.PathLike[str], *,
                         allow_distortion: bool = False) -> tuple[Cameras, list[str]]:
    """Read a nerfstudio (or instant-ngp / Blender-style) ``transforms.json``.

    Accepts global or per-frame intrinsics, ``camera_angle_x``/``camera_angle_y`` instead of
    focal lengths, and defaults ``fl_y = fl_x``, ``cx = w/2``, ``cy = h/2``. Refuses non-pinhole
    camera models, non-zero distortion and views of different sizes (``Cameras`` has one size).

    Args:
        path: the file
        allow_distortion: ignore non-zero distortion coefficients (with a warning) instead of
            refusing the file; only sensible for mild distortion

    Returns:
        ``(cameras, file_paths)``: float32 OpenCV cameras [S] and each frame's ``file_path`` as
        written (relative to the file's folder) [S].
    """
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except json.JSONDecodeError as e:
        raise CamerasFileError(f"{path}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from e
    return transforms_from_json(doc, str(path), allow_distortion=allow_distortion)
