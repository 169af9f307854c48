"""Known cameras: read cameras a user gives (``--cameras FILE_OR_FOLDER``) and match them to the input images.

Accepted inputs (:func:`read_known_cameras`):

- a nerfstudio ``transforms.json`` (the file, or a folder holding one): ``transform_matrix`` is the
  OpenGL camera-to-world 4×4; intrinsics at the top level or per frame (a frame's values override);
  distortion ``k1, k2, k3, k4, p1, p2`` is recorded. The view's name is its ``file_path``;
- a COLMAP model, text (``cameras.txt``, ``images.txt``) or binary (``cameras.bin``, ``images.bin``;
  binary wins where both are present): the model folder itself, one of its files, or a folder with
  the model in ``sparse/0`` or ``sparse``. Read with ``pycolmap.Reconstruction``; ``points3D`` is not
  needed (nor read). Models PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL (``k1``), RADIAL (``k1, k2``) and
  OPENCV (``k1, k2, p1, p2``); images without a pose are skipped. The view's name is COLMAP's NAME;
- our ``cameras.json`` (the file, or a folder holding one), validated by
  :func:`structsplat.formats.cameras.read_cameras_json`. The view's name is its ``source_file`` (when it is
  a still image), else its ``name``.

A folder is searched in that order of files: ``cameras.json``, ``transforms.json``, then a COLMAP model
in the folder, ``sparse/0``, ``sparse``. A JSON file is recognised by its content, whatever its name.

Conventions (``docs/conventions.md``, "Cameras" and "Pixels"): extrinsics are world-to-camera 4×4 in
OpenCV axes (x right, y down, z forward; nerfstudio's OpenGL ``c2w`` is converted by flipping y and z,
then inverted); intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels with the centre of pixel
(0, 0) at (0.5, 0.5). COLMAP, nerfstudio and ``cameras.json`` all use that pixel convention, so ``cx``,
``cy`` are taken unchanged. Everything is float64, so values come back as the file writes them.

:func:`match_known_cameras` orders the cameras as the input images: an image takes the camera whose
name has its basename (``0001.jpg``), else the one with its stem (``0001``, e.g. a model naming
``0001.png`` for ``0001.jpg``). Every image needs exactly one camera, every camera one image, and the
sizes must agree. Every problem raises :class:`KnownCamerasError` with a one-line message naming the
file, e.g. ``scene/transforms.json: no camera for 2 of 5 input images: c.jpg, d.jpg``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import struct
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import torch

from structsplat.formats.cameras import CamerasFileError, read_cameras_json
from structsplat.formats.nerfstudio import (
    _DISTORTION_KEYS,
    _frame_intrinsics,
    _number,
    frame_file_path,
    opengl_c2w_to_opencv,
)

__all__ = ["KnownCamerasError", "KnownCameras", "read_known_cameras", "match_known_cameras"]

# COLMAP models accepted: the names of their parameters after the focal length(s) and principal point.
_COLMAP_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": (), "PINHOLE": (), "SIMPLE_RADIAL": ("k1",), "RADIAL": ("k1", "k2"),
    "OPENCV": ("k1", "k2", "p1", "p2"),
}
_COLMAP_FILES = ("cameras", "images", "rigs", "frames", "points3D")
_ROT_TOL = 1e-4  # orthonormality of a transforms.json rotation (as structsplat.formats.nerfstudio)


class KnownCamerasError(ValueError):
    """A camera file that cannot be read or does not fit the input images; the message is one line
    that names the file and what is wrong."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).splitlines()))


@dataclass
class KnownCameras:
    """Cameras read from a file, in the file's order.

    Args:
        names: image file name of each camera as the file gives it ("images/0001.jpg", "0001.jpg") [N]
        intrinsics: pixel intrinsics, float64, pixel (0, 0)'s centre at (0.5, 0.5) [N, 3, 3]
        extrinsics: world-to-camera, float64, OpenCV axes (x right, y down, z forward) [N, 4, 4]
        sizes: (width, height) of each image as the file states it [N]
        distortion: per camera, the named non-zero distortion coefficients, else None [N]
        kind: "nerfstudio", "colmap" or "cameras.json"
        source: the file (or COLMAP model folder) read
    """

    names: list[str]
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    sizes: list[tuple[int, int]]
    distortion: list[dict[str, float] | None]
    kind: str
    source: str

    def __post_init__(self) -> None:
        n = len(self.names)
        if self.intrinsics.shape != (n, 3, 3) or self.extrinsics.shape != (n, 4, 4):
            raise ValueError(f"KnownCameras: {n} names but intrinsics {self.intrinsics.shape} and "
                             f"extrinsics {self.extrinsics.shape}")
        if len(self.sizes) != n or len(self.distortion) != n:
            raise ValueError(f"KnownCameras: {n} names but {len(self.sizes)} sizes and "
                             f"{len(self.distortion)} distortion entries")

    def __len__(self) -> int:
        return len(self.names)


def _one_line(e: BaseException) -> str:
    """The first non-empty line of an exception's message, without pycolmap's ``[file.cc:123]`` prefix."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    text = re.sub(r"^\[[^\]]*\]\s*", "", lines[0]) if lines else ""
    text = text if len(text) <= 160 else text[:159] + "…"
    return text or type(e).__name__


def _listed(items: Sequence[str], most: int = 3) -> str:
    """``a, b, c`` or ``a, b, c and 4 more``."""
    shown = ", ".join(items[:most])
    return shown if len(items) <= most else f"{shown} and {len(items) - most} more"


def _basename(name: str) -> str:
    return PurePosixPath(name.replace("\\", "/")).name


def _colmap_ext(folder: Path) -> str | None:
    """".bin" or ".txt" where the folder holds a COLMAP model of that kind, else None."""
    for ext in (".bin", ".txt"):
        if (folder / f"cameras{ext}").is_file() and (folder / f"images{ext}").is_file():
            return ext
    return None


def read_known_cameras(path: str | os.PathLike[str]) -> KnownCameras:
    """Read known cameras from a nerfstudio ``transforms.json``, a COLMAP model or a ``cameras.json``.

    Args:
        path: a camera file, a COLMAP model folder, or a folder holding one of them (see the module doc)

    Returns:
        The cameras in the file's order (COLMAP: increasing image id) [N].

    Raises:
        KnownCamerasError: the path is missing, holds none of these, or its file is unreadable or malformed.
    """
    p = Path(path)
    try:
        if p.is_file():
            if any(p.name == f"{stem}{ext}" for stem in _COLMAP_FILES for ext in (".txt", ".bin")):
                return _read_colmap(p.parent)
            return _read_json(p)
        if not p.is_dir():
            raise KnownCamerasError(f"{p}: no such file or folder")
        for name in ("cameras.json", "transforms.json"):
            if (p / name).is_file():
                return _read_json(p / name)
        for model in (p, p / "sparse" / "0", p / "sparse"):
            if _colmap_ext(model) is not None:
                return _read_colmap(model)
        raise KnownCamerasError(
            f"{p}: no cameras.json, transforms.json or COLMAP model (cameras.txt + images.txt or "
            "cameras.bin + images.bin in the folder, sparse/0 or sparse)")
    except KnownCamerasError:
        raise
    except CamerasFileError as e:
        raise KnownCamerasError(str(e)) from e
    except OSError as e:
        raise KnownCamerasError(f"{e.filename or p}: cannot read: {e.strerror or _one_line(e)}") from e
    except (KeyError, IndexError, TypeError, AttributeError, ValueError) as e:  # a reader's gap: still one line
        raise KnownCamerasError(f"{p}: malformed camera file ({type(e).__name__}: {_one_line(e)})") from e


def _read_json(p: Path) -> KnownCameras:
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise KnownCamerasError(f"{p}: not UTF-8 text") from e
    except json.JSONDecodeError as e:
        raise KnownCamerasError(f"{p}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from e
    if not isinstance(doc, dict):
        raise KnownCamerasError(f"{p}: top level must be a JSON object")
    if "frames" in doc:
        return _from_transforms(p, doc)
    if "views" in doc or "format" in doc or p.name == "cameras.json":
        return _from_cameras_json(p, doc)
    raise KnownCamerasError(f"{p}: neither a nerfstudio transforms.json (no 'frames') nor a structsplat "
                            "cameras.json (no 'format': 'structsplat.cameras')")


def _from_transforms(p: Path, doc: dict[str, Any]) -> KnownCameras:
    def fail(msg: str) -> KnownCamerasError:
        return KnownCamerasError(f"{p}: {msg}")

    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise fail("'frames' must be a non-empty list")
    names, ks, w2cs, sizes, dists = [], [], [], [], []
    for i, frame in enumerate(frames):
        fp = frame_file_path(fail, frame, i)
        (fx, fy, cx, cy), w, h, _ = _frame_intrinsics(fail, doc, frame, i, True)
        dist = {}
        for key in _DISTORTION_KEYS:
            value = frame[key] if key in frame else doc.get(key)
            if value is not None and _number(fail, value, f"frame {i} {key!r}") != 0.0:
                dist[key] = float(value)
        m = frame.get("transform_matrix")
        if not (isinstance(m, list) and len(m) == 4 and all(isinstance(r, list) and len(r) == 4 for r in m)):
            raise fail(f"frame {i} 'transform_matrix' must be 4×4")
        c2w_gl = np.array([[_number(fail, x, f"frame {i} 'transform_matrix'") for x in r] for r in m])
        c2w = opengl_c2w_to_opencv(torch.from_numpy(c2w_gl)).numpy()
        r = c2w[:3, :3]
        if np.abs(r.T @ r - np.eye(3)).max() > _ROT_TOL or np.linalg.det(r) <= 0:
            raise fail(f"frame {i} 'transform_matrix' rotation is not orthonormal with det +1")
        w2c = np.eye(4)
        w2c[:3, :3] = r.T
        w2c[:3, 3] = -r.T @ c2w[:3, 3]
        names.append(fp)
        ks.append([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        w2cs.append(w2c)
        sizes.append((w, h))
        dists.append(dist or None)
    return KnownCameras(names, np.array(ks, dtype=np.float64), np.stack(w2cs), sizes, dists,
                        "nerfstudio", str(p))


def _from_cameras_json(p: Path, doc: dict[str, Any]) -> KnownCameras:
    cams, meta = read_cameras_json(p)  # validates everything; CamerasFileError is wrapped by the caller
    # The file's own float64 numbers (read_cameras_json gives float32), in the validated layout.
    k = np.array([v["K"] for v in doc["views"]], dtype=np.float64)
    w2c = np.array([v["w2c"] for v in doc["views"]], dtype=np.float64)
    names = [v.source_file if v.source_file and v.frame_index is None else v.name for v in meta.views]
    n = len(names)
    return KnownCameras(names, k, w2c, [(cams.width, cams.height)] * n, [None] * n, "cameras.json", str(p))


def _read_colmap(folder: Path) -> KnownCameras:
    ext = _colmap_ext(folder)
    if ext is None:
        raise KnownCamerasError(f"{folder}: no COLMAP model (cameras.txt + images.txt or cameras.bin + images.bin)")
    import pycolmap

    kind = "binary" if ext == ".bin" else "text"
    # Only cameras, images (and rigs, frames) are read: points3D, often the largest file, is replaced by
    # an empty one, which also accepts models that lack it.
    with tempfile.TemporaryDirectory(prefix="structsplat-colmap-") as tmp:
        for stem in ("cameras", "images", "rigs", "frames"):
            src = folder / f"{stem}{ext}"
            if src.is_file():
                dst = Path(tmp) / src.name
                try:
                    os.symlink(src.resolve(), dst)
                except OSError:
                    shutil.copyfile(src, dst)
        (Path(tmp) / f"points3D{ext}").write_bytes(struct.pack("<Q", 0) if ext == ".bin" else b"")
        try:
            rec = pycolmap.Reconstruction(tmp)
        except Exception as e:  # pycolmap raises ValueError, IndexError, RuntimeError...
            raise KnownCamerasError(f"{folder}: not a readable COLMAP {kind} model: {_one_line(e)}") from e
    names, ks, w2cs, sizes, dists = [], [], [], [], []
    for iid in sorted(rec.images):
        image = rec.images[iid]
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        model = cam.model.name
        if model not in _COLMAP_MODELS:
            raise KnownCamerasError(f"{folder}: image {image.name} has camera model {model}; supported: "
                                    f"{', '.join(_COLMAP_MODELS)} (undistort the images first)")
        params = [float(x) for x in cam.params]
        k = np.asarray(cam.calibration_matrix(), dtype=np.float64)
        if not (np.isfinite(params).all() and k[0, 0] > 0 and k[1, 1] > 0 and cam.width > 0 and cam.height > 0):
            raise KnownCamerasError(f"{folder}: camera {image.camera_id} has a non-positive focal length or "
                                    "size, or non-finite parameters")
        extra = [params[i] for i in cam.extra_params_idxs()]
        dist = {key: v for key, v in zip(_COLMAP_MODELS[model], extra, strict=True) if v != 0.0}
        w2c = np.eye(4)
        w2c[:3] = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        names.append(image.name)
        ks.append(k)
        w2cs.append(w2c)
        sizes.append((int(cam.width), int(cam.height)))
        dists.append(dist or None)
    if not names:
        raise KnownCamerasError(f"{folder}: the COLMAP {kind} model has no images with a pose")
    return KnownCameras(names, np.stack(ks), np.stack(w2cs), sizes, dists, "colmap", str(folder))


def match_known_cameras(known: KnownCameras, image_paths: Sequence[Path],
                        image_sizes: Sequence[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """The known cameras of the input images, in the images' order.

    An image takes the camera whose name has the image's basename, else the one with its stem.

    Args:
        known: cameras read by :func:`read_known_cameras` [N]
        image_paths: the input images [S]
        image_sizes: (width, height) of each input image [S]

    Returns:
        ``(intrinsics, extrinsics)``: float64 pixel intrinsics [S, 3, 3] and world-to-camera OpenCV
        matrices [S, 4, 4].

    Raises:
        KnownCamerasError: an image has no camera or several, a camera has no image or two, or an
            image's size differs from its camera's.
    """
    if len(image_paths) != len(image_sizes):
        raise ValueError(f"{len(image_paths)} image paths but {len(image_sizes)} image sizes")
    src = known.source
    by_base: dict[str, list[int]] = {}
    by_stem: dict[str, list[int]] = {}
    for j, name in enumerate(known.names):
        base = _basename(name)
        by_base.setdefault(base, []).append(j)
        by_stem.setdefault(PurePosixPath(base).stem, []).append(j)
    paths = [Path(p) for p in image_paths]
    chosen: list[int] = []
    missing: list[str] = []
    taken: dict[int, Path] = {}
    for p in paths:
        hits = by_base.get(p.name) or by_stem.get(p.stem, [])
        if len(hits) > 1:
            raise KnownCamerasError(f"{src}: {len(hits)} cameras match image {p} "
                                    f"({_listed([known.names[j] for j in hits])}); the names are ambiguous")
        if not hits:
            missing.append(p.name)
            continue
        j = hits[0]
        if j in taken:
            raise KnownCamerasError(f"{src}: images {taken[j]} and {p} both match camera {known.names[j]}")
        taken[j] = p
        chosen.append(j)
    unused = [known.names[j] for j in range(len(known)) if j not in taken]
    if missing:
        also = f" (cameras matching no image: {_listed(unused)})" if unused else ""
        raise KnownCamerasError(f"{src}: no camera for {len(missing)} of {len(paths)} input images: "
                                f"{_listed(missing)}{also}")
    if unused:
        raise KnownCamerasError(f"{src}: {len(unused)} of {len(known)} cameras match no input image: "
                                f"{_listed(unused)}; give cameras for exactly the input images")
    bad = [(p, tuple(int(v) for v in size), j) for p, size, j in zip(paths, image_sizes, chosen, strict=True)
           if tuple(int(v) for v in size) != tuple(known.sizes[j])]
    if bad:
        p, (w, h), j = bad[0]
        cw, ch = known.sizes[j]
        more = f" (and {len(bad) - 1} more of the {len(paths)} images)" if len(bad) > 1 else ""
        raise KnownCamerasError(f"{src}: image {p} is {w}×{h} but its camera ({known.names[j]}) is "
                                f"{cw}×{ch}{more}")
    idx = np.asarray(chosen, dtype=np.int64)
    return known.intrinsics[idx].copy(), known.extrinsics[idx].copy()
