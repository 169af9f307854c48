"""COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``): writer and reader.

What COLMAP's text format holds, and how our cameras map to it:

- ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``; we write ``PINHOLE`` with
  ``fx fy cx cy``. Views with identical intrinsics share one camera.
- ``images.txt``: two lines per image. First ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``,
  where ``(qvec, tvec)`` is the **world-to-camera** pose in OpenCV axes (COLMAP uses the same
  axes) and ``qvec`` is w, x, y, z; then the 2D points line, which we leave empty (we have no
  keypoints). The empty line is required: readers take the lines in pairs.
- ``points3D.txt``: ``POINT3D_ID X Y Z R G B ERROR TRACK...``; we write a subset of the Gaussian
  centres with their colours in 0..255, error 0 and empty tracks (enough for 3DGS trainers that
  initialise from COLMAP points).

Pixel convention: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), as our rasterizer
does (``docs/conventions.md``, "Pixels"), so ``cx``, ``cy`` are written and read unchanged.

Numbers are written with ``repr`` of the float64 value (shortest round-trip form), so K and t
return bit-identical; R goes through a quaternion and returns to within float32 rounding.
Writes are atomic, file by file.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from structsplat.errors import CamerasFileError
from structsplat.geometry.quaternions import matrix_to_quat, quat_to_matrix
from structsplat.runtime.atomic import write_text_atomic
from structsplat.types import Cameras, Gaussians

__all__ = [
    "select_points",
    "write_colmap_text",
    "read_colmap_text",
    "read_colmap_points3d",
]

# Models whose extra parameters are distortion; accepted on read only when those are all zero.
_MODEL_PARAMS = {
    "SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "FULL_OPENCV": 12,
}


def _num(x: float) -> str:
    return repr(float(x))


def select_points(gaussians: Gaussians, max_points: int, *, min_opacity: float = 0.0,
                  seed: int = 0) -> torch.Tensor:
    """Indices of a deterministic subset of Gaussians for a sparse point cloud.

    Gaussians with opacity below ``min_opacity`` are dropped; if more than ``max_points`` remain,
    ``max_points`` of them are drawn uniformly without replacement (a seeded generator, so the
    same input gives the same subset). Indices are returned in increasing order.

    Args:
        gaussians: the Gaussians [N]
        max_points: the cap on the number of points (>= 0)
        min_opacity: opacity threshold
        seed: seed of the random draw

    Returns:
        Indices into the Gaussians, increasing [P] with P <= max_points.
    """
    if max_points < 0:
        raise ValueError(f"max_points must be >= 0, got {max_points}")
    keep = torch.nonzero(gaussians.opacities.detach().cpu() >= min_opacity).flatten()
    if keep.numel() > max_points:
        gen = torch.Generator().manual_seed(seed)
        keep = keep[torch.randperm(keep.numel(), generator=gen)[:max_points]].sort().values
    return keep


def _cameras_txt(cameras: Cameras, shared: bool) -> tuple[str, list[int]]:
    k = cameras.intrinsics.detach().cpu().double()
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    ids, rows = [], []
    for i in range(len(cameras)):
        params = (k[i, 0, 0].item(), k[i, 1, 1].item(), k[i, 0, 2].item(), k[i, 1, 2].item())
        if shared and params in rows:
            ids.append(rows.index(params) + 1)
            continue
        rows.append(params)
        ids.append(len(rows))
    lines.append(f"# Number of cameras: {len(rows)}")
    for cid, p in enumerate(rows, start=1):
        lines.append(f"{cid} PINHOLE {cameras.width} {cameras.height} " + " ".join(_num(x) for x in p))
    return "\n".join(lines) + "\n", ids


def _images_txt(cameras: Cameras, camera_ids: list[int], image_names: Sequence[str]) -> str:
    ext = cameras.extrinsics.detach().cpu().double()
    q = matrix_to_quat(ext[:, :, :3])
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(cameras)}, mean observations per image: 0"]
    for i in range(len(cameras)):
        name = image_names[i]
        if not name or any(ch.isspace() for ch in name):
            raise ValueError(f"COLMAP image names cannot be empty or contain spaces: {name!r}")
        nums = " ".join(_num(x) for x in q[i].tolist() + ext[i, :, 3].tolist())
        lines.append(f"{i + 1} {nums} {camera_ids[i]} {name}")
        lines.append("")  # the 2D points line: no keypoints
    return "\n".join(lines) + "\n"


def _points_txt(gaussians: Gaussians | None, index: torch.Tensor | None) -> str:
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    if gaussians is None or index is None or index.numel() == 0:
        lines.append("# Number of points: 0, mean track length: 0")
        return "\n".join(lines) + "\n"
    means = gaussians.means.detach().cpu()
    # 9 significant digits give a float32 back exactly (17 a float64); one format string for the whole
    # list, a third of the time of a line at a time (0.15 s against 0.53 s for the demo's 100,000)
    digits = 17 if means.dtype == torch.float64 else 9
    xyz = means.double()[index].tolist()
    rgb = (gaussians.colors.detach().cpu().double()[index].clamp(0.0, 1.0) * 255.0).round().to(torch.uint8).tolist()
    lines.append(f"# Number of points: {index.numel()}, mean track length: 0")
    values = [x for pid, (p, c) in enumerate(zip(xyz, rgb, strict=True), start=1) for x in (pid, *p, *c)]
    row = f"%d %.{digits}g %.{digits}g %.{digits}g %d %d %d 0\n"
    return "\n".join(lines) + "\n" + (row * len(xyz)) % tuple(values)


def write_colmap_text(folder: str | os.PathLike[str], cameras: Cameras, gaussians: Gaussians | None = None,
                      *, image_names: Sequence[str] | None = None, max_points: int = 100_000,
                      min_opacity: float = 0.0, seed: int = 0, share_cameras: bool = True) -> Path:
    """Write a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``).

    Args:
        folder: output folder (created if missing), conventionally ``OUT/colmap``
        cameras: OpenCV cameras [S]
        gaussians: Gaussians whose centres become the 3D points (None: an empty points3D.txt) [N]
        image_names: image file name of each view (default ``NAME.png``) [S]
        max_points: cap on the number of 3D points (see :func:`select_points`)
        min_opacity: only Gaussians at least this opaque become points
        seed: seed of the subset draw
        share_cameras: views with identical intrinsics share one COLMAP camera

    Returns:
        The folder as a ``Path``.
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    if image_names is None:
        image_names = [f"{name}.png" for name in cameras.names]
    if len(image_names) != len(cameras):
        raise ValueError(f"{len(image_names)} image names for {len(cameras)} cameras")
    for name, t in (("extrinsics", cameras.extrinsics), ("intrinsics", cameras.intrinsics)):
        if not torch.isfinite(t).all():
            raise ValueError(f"Cameras.{name} has non-finite values")
    cams_txt, ids = _cameras_txt(cameras, share_cameras)
    imgs_txt = _images_txt(cameras, ids, image_names)
    index = None if gaussians is None else select_points(gaussians, max_points, min_opacity=min_opacity,
                                                          seed=seed)
    pts_txt = _points_txt(gaussians, index)
    write_text_atomic(out / "cameras.txt", cams_txt)
    write_text_atomic(out / "points3D.txt", pts_txt)
    write_text_atomic(out / "images.txt", imgs_txt)  # last: readers look for images.txt
    return out


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the non-comment lines, blank lines included."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise CamerasFileError(f"{path}: not UTF-8 text") from e
    return [(n, ln.strip()) for n, ln in enumerate(text.splitlines(), start=1) if not ln.lstrip().startswith("#")]


def _parse_cameras(path: Path, allow_distortion: bool) -> dict[int, tuple[int, int, list[float]]]:
    cams: dict[int, tuple[int, int, list[float]]] = {}
    for n, line in _data_lines(path):
        if not line:
            continue
        parts = line.split()
        where = f"{path}: line {n}"
        try:
            cid, model, w, h = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = [float(x) for x in parts[4:]]
        except (ValueError, IndexError) as e:
            raise CamerasFileError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'") from e
        if model not in _MODEL_PARAMS:
            raise CamerasFileError(f"{where}: camera model {model} is not supported "
                                   f"({', '.join(_MODEL_PARAMS)}); undistort the images first")
        if len(params) != _MODEL_PARAMS[model]:
            raise CamerasFileError(f"{where}: {model} takes {_MODEL_PARAMS[model]} parameters, got {len(params)}")
        if model == "SIMPLE_PINHOLE" or model in ("SIMPLE_RADIAL", "RADIAL"):
            f, cx, cy, *dist = params
            fx = fy = f
        else:
            fx, fy, cx, cy, *dist = params
        if any(d != 0.0 for d in dist):
            if not allow_distortion:
                raise CamerasFileError(f"{where}: {model} camera {cid} has non-zero distortion; undistort "
                                       "first (colmap image_undistorter) or pass allow_distortion=True")
            warnings.warn(f"{where}: lens distortion of camera {cid} ignored", stacklevel=3)
        if fx <= 0 or fy <= 0 or w < 1 or h < 1:
            raise CamerasFileError(f"{where}: camera {cid} has a non-positive focal length or size")
        if cid in cams:
            raise CamerasFileError(f"{where}: camera id {cid} appears twice")
        cams[cid] = (w, h, [fx, fy, cx, cy])
    return cams


def read_colmap_text(folder: str | os.PathLike[str], *,
                     allow_distortion: bool = False) -> tuple[Cameras, list[str]]:
    """Read the cameras of a COLMAP text model.

    Images are returned in increasing ``IMAGE_ID`` order, named by their file stem. Pinhole
    models are accepted, and radial/OpenCV models only with zero distortion; all images must
    have the same size.

    Args:
        folder: the folder holding ``cameras.txt`` and ``images.txt``
        allow_distortion: ignore non-zero distortion (with a warning) instead of refusing it

    Returns:
        ``(cameras, image_names)``: float32 OpenCV cameras [S] and each image's NAME as written
        (relative to the image folder) [S].
    """
    root = Path(folder)
    cams = _parse_cameras(root / "cameras.txt", allow_distortion)
    path = root / "images.txt"
    lines = _data_lines(path)
    # Drop blank lines before the first image line (some writers leave some).
    while lines and not lines[0][1]:
        lines.pop(0)
    images = []
    for j in range(0, len(lines), 2):
        n, line = lines[j]
        parts = line.split()
        where = f"{path}: line {n}"
        if len(parts) < 10:
            raise CamerasFileError(f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
        try:
            iid = int(parts[0])
            qt = [float(x) for x in parts[1:8]]
            cid = int(parts[8])
        except ValueError as e:
            raise CamerasFileError(f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'") from e
        if cid not in cams:
            raise CamerasFileError(f"{where}: image {iid} uses camera {cid}, which cameras.txt lacks")
        if not np.all(np.isfinite(qt)) or not any(qt[:4]):
            raise CamerasFileError(f"{where}: image {iid} has a non-finite pose or a zero quaternion")
        images.append((iid, qt, cid, " ".join(parts[9:])))
    if not images:
        raise CamerasFileError(f"{path}: no images")
    images.sort(key=lambda im: im[0])
    ids = [im[0] for im in images]
    if len(set(ids)) != len(ids):
        raise CamerasFileError(f"{path}: repeated IMAGE_ID")
    sizes = {cams[im[2]][:2] for im in images}
    if len(sizes) > 1:
        raise CamerasFileError(f"{root / 'cameras.txt'}: images have different sizes {sorted(sizes)}; "
                               "all views must share a size")
    q = torch.tensor([im[1][:4] for im in images], dtype=torch.float64)
    t = torch.tensor([im[1][4:] for im in images], dtype=torch.float64)
    r = quat_to_matrix(q)
    k = torch.tensor([[[p[0], 0.0, p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]]
                      for p in (cams[im[2]][2] for im in images)], dtype=torch.float64)
    names_raw = [im[3] for im in images]
    stems: list[str] = []
    for i, nm in enumerate(names_raw):
        stem = Path(nm).stem or f"view_{i:03d}"
        stems.append(stem if stem not in stems else f"{stem}_{i:03d}")
    (w, h), = sizes
    cameras = Cameras(
        extrinsics=torch.cat([r, t[:, :, None]], dim=2).to(torch.float32),
        intrinsics=k.to(torch.float32),
        width=w,
        height=h,
        names=stems,
    )
    return cameras, names_raw


def read_colmap_points3d(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read ``points3D.txt``: positions and colours (tracks and errors are ignored).

    Args:
        path: the ``points3D.txt`` file

    Returns:
        ``(xyz, rgb)``: float64 positions [P, 3] and uint8 colours [P, 3].
    """
    p = Path(path)
    xyz, rgb = [], []
    for n, line in _data_lines(p):
        if not line:
            continue
        parts = line.split()
        try:
            xyz.append([float(x) for x in parts[1:4]])
            rgb.append([int(x) for x in parts[4:7]])
        except ValueError as e:
            raise CamerasFileError(f"{p}: line {n}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK...'") from e
        if len(xyz[-1]) != 3 or len(rgb[-1]) != 3 or not all(0 <= c <= 255 for c in rgb[-1]):
            raise CamerasFileError(f"{p}: line {n}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK...' "
                                   "with colours in 0..255")
    return np.asarray(xyz, dtype=np.float64).reshape(-1, 3), np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
