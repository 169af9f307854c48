"""Scenes on disk with ground-truth cameras, and the official annotation files.

A scene is a folder of frames plus cameras in one of these forms (first match wins):

1. ``cameras.json`` written by structsplat (``"format": "structsplat.cameras"``), read with
   :func:`structsplat.formats.cameras.read_scene_cameras`;
2. ``cameras.json`` in the data-folder form used by ``shared/data`` and ``tests/fixtures/scenes``:
   ``{"frames": [{"file", "w", "h", "fx", "fy", "cx", "cy", "c2w"}, ...]}`` with ``c2w`` the 4×4
   OpenCV camera-to-world and K in pixels of a ``w``×``h`` image (sizes may differ per frame);
3. nerfstudio / instant-ngp ``transforms.json``, read with
   :func:`structsplat.formats.nerfstudio.read_transforms_json`;
4. a COLMAP text model in ``sparse/0``, ``colmap/sparse/0``, ``colmap`` or ``sparse``, read with
   :func:`structsplat.formats.colmap.read_colmap_text`, images in ``images/``.

Lens distortion is refused unless ``allow_distortion=True`` (then it is ignored and a note says so).
The folder may also be the image folder itself (``scene/images_4``, as the official annotations
name scenes): the cameras are then taken from its parent and each frame is looked up by file name
in the given folder. When an image's size differs from the size its camera was written for (a
downscaled copy such as DL3DV's ``images_4``), K is rescaled per axis, ``fx, cx`` by
``W_image / W_camera`` and ``fy, cy`` by ``H_image / H_camera`` (pixel-corner convention, as
:mod:`structsplat.inputs.preprocess`). Sizes are read from the PNG/JPEG headers (EXIF orientation
applied, as :func:`structsplat.inputs.frames.load_image` does); other formats are decoded.

Frames are returned in natural order of their file names, as the official loader sorts them, so
frame index = time order for video-like captures. Poses stay in the dataset's world frame and
units; :func:`structsplat.data.sampling.load_scene_views` re-bases them on the first view.

Official annotations (``dataset_annotations/*.json`` in the StructSplat code): evaluation files are
a JSON list of ``{"path": "data/dl3dv/2K/<hash>/images_4", "src": ["frame_00001.png", ...],
"tar": ["frame_00004.png", ...]}`` with ``path`` relative to the dataset root and frame names
inside it (:class:`EvalEntry`); training files are a list of ``{"path", "length"}``
(:class:`TrainEntry`). A dict ``{name: {"src", "tar"[, "path"]}}`` is also read (``path``
defaulting to the name).
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import torch

from structsplat.errors import CamerasFileError
from structsplat.formats.cameras import FORMAT_NAME, read_scene_cameras
from structsplat.formats.colmap import read_colmap_text
from structsplat.formats.nerfstudio import read_transforms_json, transforms_from_json
from structsplat.inputs.frames import IMAGE_EXTENSIONS, image_size, natural_key
from structsplat.runtime.atomic import write_json_atomic
from structsplat.types import Cameras

__all__ = [
    "COLMAP_FOLDERS",
    "EvalEntry",
    "Scene",
    "TrainEntry",
    "eval_entries_from_json",
    "read_eval_annotations",
    "read_scene",
    "read_train_annotations",
    "write_eval_annotations",
]

COLMAP_FOLDERS = ("sparse/0", "colmap/sparse/0", "colmap", "sparse")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


@dataclass
class Scene:
    """Frames of one scene and their ground-truth cameras.

    Args:
        name: scene name (the scene folder's name)
        root: the folder the cameras were found in
        frame_paths: image file of each frame, in natural name order [S]
        cameras: ground-truth cameras, OpenCV axes, world-to-camera; K of frame i is in pixels of
            ``image_sizes[i]``; ``width``/``height`` are the most common size [S]
        image_sizes: (height, width) of each frame's image as loaded [S]
        source: the camera file that was read
        notes: what was adapted on the way (rescaled intrinsics, ignored distortion, ...)
    """

    name: str
    root: Path
    frame_paths: list[Path]
    cameras: Cameras
    image_sizes: list[tuple[int, int]]
    source: Path
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.frame_paths)

    @property
    def names(self) -> list[str]:
        """View names (unique file stems) [S]."""
        return list(self.cameras.names)

    def index_of(self, frame: str) -> int:
        """Index of a frame given by file name (``frame_00004.png``), relative path or view name."""
        want = PurePosixPath(frame.replace("\\", "/")).parts
        for i, p in enumerate(self.frame_paths):
            if want and tuple(p.parts[-len(want):]) == want:
                return i
        if frame in self.cameras.names:
            return self.cameras.names.index(frame)
        raise KeyError(f"scene {self.name!r} has no frame {frame!r} (it has {len(self)} frames, "
                       f"e.g. {self.frame_paths[0].name!r})")


def _num(fail, value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise fail(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _frames_form(doc: dict, source: Path) -> tuple[Cameras, list[str], list[tuple[int, int]]]:
    """Cameras of a data-folder ``cameras.json`` (``frames`` with ``c2w`` OpenCV and fx..cy)."""

    def fail(msg: str) -> CamerasFileError:
        return CamerasFileError(f"{source}: {msg}")

    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise fail("'frames' must be a non-empty list")
    exts, ks, files, sizes = [], [], [], []
    for i, fr in enumerate(frames):
        where = f"frame {i}"
        if not isinstance(fr, dict):
            raise fail(f"{where} must be an object")
        for key in ("file", "w", "h", "fx", "fy", "cx", "cy", "c2w"):
            if key not in fr:
                raise fail(f"{where} lacks {key!r}")
        if not isinstance(fr["file"], str) or not fr["file"]:
            raise fail(f"{where} 'file' must be a non-empty string")
        w, h = fr["w"], fr["h"]
        if any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in (w, h)):
            raise fail(f"{where} 'w' and 'h' must be positive integers, got {w!r}, {h!r}")
        fx, fy, cx, cy = (_num(fail, fr[k], f"{where} {k!r}") for k in ("fx", "fy", "cx", "cy"))
        if fx <= 0 or fy <= 0:
            raise fail(f"{where} focal lengths must be positive, got fx={fx}, fy={fy}")
        m = fr["c2w"]
        if not (isinstance(m, list) and len(m) == 4 and all(isinstance(r, list) and len(r) == 4 for r in m)):
            raise fail(f"{where} 'c2w' must be 4×4")
        c2w = torch.tensor([[_num(fail, x, f"{where} 'c2w'") for x in r] for r in m], dtype=torch.float64)
        r = c2w[:3, :3]
        if (r.T @ r - torch.eye(3, dtype=r.dtype)).abs().max() > 1e-4 or torch.det(r) <= 0:
            raise fail(f"{where} 'c2w' rotation is not orthonormal with det +1")
        if c2w[3].tolist() != [0.0, 0.0, 0.0, 1.0]:
            raise fail(f"{where} 'c2w' last row must be [0, 0, 0, 1]")
        exts.append(torch.cat([r.T, -r.T @ c2w[:3, 3:]], dim=1))
        ks.append(torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64))
        files.append(fr["file"])
        sizes.append((h, w))
    (h0, w0), _ = Counter(sizes).most_common(1)[0]
    cams = Cameras(extrinsics=torch.stack(exts).float(), intrinsics=torch.stack(ks).float(),
                   width=w0, height=h0, names=_unique_stems(files))
    return cams, files, sizes


def _unique_stems(files: Sequence[str | Path]) -> list[str]:
    names: list[str] = []
    for i, f in enumerate(files):
        stem = Path(f).stem or f"view_{i:03d}"
        names.append(stem if stem not in names else f"{stem}_{i:03d}")
    return names


def _without_distortion(doc: dict) -> dict:
    doc = {k: v for k, v in doc.items() if k not in _DISTORTION_KEYS}
    doc["frames"] = [{k: v for k, v in f.items() if k not in _DISTORTION_KEYS} if isinstance(f, dict) else f
                     for f in doc.get("frames") or []]
    return doc


def _read_cameras(root: Path, allow_distortion: bool, notes: list[str]):
    """(cameras, image paths, camera sizes (h, w), source file) from the first form found."""
    cj = root / "cameras.json"
    if cj.is_file():
        try:
            doc = json.loads(cj.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CamerasFileError(f"{cj}: not valid JSON ({e})") from e
        if isinstance(doc, dict) and doc.get("format") == FORMAT_NAME:
            sc = read_scene_cameras(root)
            missing = [n for n, p in zip(sc.cameras.names, sc.image_paths, strict=True) if p is None]
            if missing:
                raise CamerasFileError(f"{cj}: view {missing[0]!r} names no image file")
            size = (sc.cameras.height, sc.cameras.width)
            return sc.cameras, list(sc.image_paths), [size] * len(sc.cameras), cj
        if isinstance(doc, dict) and "frames" in doc:
            cams, files, sizes = _frames_form(doc, cj)
            return cams, [root / f for f in files], sizes, cj
        raise CamerasFileError(f"{cj}: neither a structsplat cameras.json nor a 'frames' list")
    tj = root / "transforms.json"
    if tj.is_file():
        if allow_distortion:
            doc = json.loads(tj.read_text(encoding="utf-8"))
            if not isinstance(doc, dict):
                raise CamerasFileError(f"{tj}: top level must be a JSON object")
            stripped = _without_distortion(doc)
            if stripped != doc:
                notes.append(f"{tj.name}: lens distortion ignored")
            cams, files = transforms_from_json(stripped, str(tj))
        else:
            cams, files = read_transforms_json(tj)
        return cams, [root / f for f in files], [(cams.height, cams.width)] * len(cams), tj
    for sub in COLMAP_FOLDERS:
        model = root / sub
        if (model / "cameras.txt").is_file() and (model / "images.txt").is_file():
            cams, names = read_colmap_text(model, allow_distortion=allow_distortion)
            return cams, [root / "images" / n for n in names], [(cams.height, cams.width)] * len(cams), model
    return None


def _find_image(folder: Path, name: str) -> Path | None:
    p = folder / Path(name).name
    if p.is_file():
        return p
    for ext in IMAGE_EXTENSIONS:
        for cand in (folder / (Path(name).stem + ext), folder / (Path(name).stem + ext.upper())):
            if cand.is_file():
                return cand
    return None


def read_scene(folder: str | os.PathLike[str], *, images: str | os.PathLike[str] | None = None,
               allow_distortion: bool = False, skip_missing: bool = False) -> Scene:
    """Read a scene folder: frames, ground-truth cameras and image sizes.

    Args:
        folder: the scene folder, or its image folder (cameras then come from the parent)
        images: image folder relative to the scene folder (e.g. ``"images_4"``); frames are then
            looked up there by file name (then by stem with any image extension)
        allow_distortion: ignore lens distortion instead of refusing the cameras
        skip_missing: drop frames whose image is missing (with a note) instead of failing

    Returns:
        The :class:`Scene`; raises ``FileNotFoundError`` when no cameras or images are found and
        ``CamerasFileError`` (a ``ValueError``) for malformed camera files.
    """
    given = Path(folder)
    notes: list[str] = []
    image_dir = None if images is None else given / images
    found = _read_cameras(given, allow_distortion, notes)
    root = given
    if found is None and given.parent != given:
        found = _read_cameras(given.parent, allow_distortion, notes)
        root = given.parent
        if image_dir is None:
            image_dir = given
    if found is None:
        raise FileNotFoundError(f"{given}: no cameras (cameras.json, transforms.json or a COLMAP text model in "
                                f"{', '.join(COLMAP_FOLDERS)}) here or in the parent folder")
    cams, paths, cam_sizes, source = found
    resolved: list[Path | None] = []
    for p in paths:
        if image_dir is None:
            resolved.append(p if p.is_file() else None)
        else:
            resolved.append(_find_image(image_dir, p.name))
    missing = [str(paths[i]) for i, p in enumerate(resolved) if p is None]
    if missing and not skip_missing:
        where = image_dir if image_dir is not None else root
        raise FileNotFoundError(f"{where}: {len(missing)} of {len(paths)} frames have no image, e.g. "
                                f"{missing[0]}; pass skip_missing=True to drop them")
    if missing:
        notes.append(f"{len(missing)} frames without an image dropped")
    keep = [i for i, p in enumerate(resolved) if p is not None]
    if not keep:
        raise FileNotFoundError(f"{root}: none of the {len(paths)} frames has an image")
    keep.sort(key=lambda i: natural_key(str(resolved[i].relative_to(root) if resolved[i].is_relative_to(root)
                                         else resolved[i])))
    cams = cams.subset(keep)
    frame_paths = [resolved[i] for i in keep]
    cam_sizes = [cam_sizes[i] for i in keep]
    sizes = [image_size(p) for p in frame_paths]
    k = cams.intrinsics.clone()
    rescaled = 0
    for i, ((hc, wc), (hi, wi)) in enumerate(zip(cam_sizes, sizes, strict=True)):
        if (hc, wc) != (hi, wi):
            k[i, 0, :] *= wi / wc
            k[i, 1, :] *= hi / hc
            rescaled += 1
            if abs((wi / wc) / (hi / hc) - 1.0) > 0.01:
                notes.append(f"{frame_paths[i].name}: image {wi}×{hi} and camera {wc}×{hc} differ in aspect "
                             "ratio; intrinsics scaled per axis (a crop would need a shift)")
    k[:, 2] = torch.tensor([0.0, 0.0, 1.0])
    if rescaled:
        notes.append(f"intrinsics of {rescaled} frames rescaled to their image size")
    (h0, w0), _ = Counter(sizes).most_common(1)[0]
    cameras = Cameras(extrinsics=cams.extrinsics, intrinsics=k, width=w0, height=h0, names=cams.names,
                      roles=cams.roles)
    name = root.name or root.resolve().name
    return Scene(name=name, root=root, frame_paths=frame_paths, cameras=cameras, image_sizes=sizes,
                 source=source, notes=notes)


# --- annotation files -------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalEntry:
    """One evaluation case of an official annotation file.

    Args:
        path: the scene's image folder, relative to the dataset root (as written)
        src: source frame file names, in the order the model sees them [S_src]
        tar: target frame file names [S_tar]
    """

    path: str
    src: tuple[str, ...]
    tar: tuple[str, ...]

    def scene_dir(self, root: str | os.PathLike[str] = ".") -> Path:
        """The image folder under a dataset root."""
        return Path(root) / self.path

    def as_dict(self) -> dict[str, Any]:
        return {"path": self.path, "src": list(self.src), "tar": list(self.tar)}


@dataclass(frozen=True)
class TrainEntry:
    """One training scene of an official annotation file.

    Args:
        path: the scene's image folder, relative to the dataset root
        length: number of frames in it
    """

    path: str
    length: int


def _names(fail, value: Any, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
        raise fail(f"{where} must be a non-empty list of frame names")
    if len(set(value)) != len(value):
        raise fail(f"{where} repeats a frame")
    return tuple(value)


def eval_entries_from_json(doc: Any, source: str = "annotations") -> list[EvalEntry]:
    """Validate a parsed evaluation annotation document (list, or dict keyed by scene).

    Args:
        doc: parsed JSON
        source: name used in error messages

    Returns:
        The entries, in file order.
    """

    def fail(msg: str) -> ValueError:
        return ValueError(f"{source}: {msg}")

    if isinstance(doc, dict):
        items = [(f"entry {k!r}", {"path": k, **v} if isinstance(v, dict) else v) for k, v in doc.items()]
    elif isinstance(doc, list):
        items = [(f"entry {i}", v) for i, v in enumerate(doc)]
    else:
        raise fail("must be a JSON list of {path, src, tar} objects (or a dict of them)")
    if not items:
        raise fail("holds no entries")
    out = []
    for where, e in items:
        if not isinstance(e, dict):
            raise fail(f"{where} must be an object with 'path', 'src' and 'tar'")
        if not isinstance(e.get("path"), str) or not e["path"]:
            raise fail(f"{where} 'path' must be a non-empty string")
        src = _names(fail, e.get("src"), f"{where} 'src'")
        tar = _names(fail, e.get("tar"), f"{where} 'tar'")
        both = set(src) & set(tar)
        if both:
            raise fail(f"{where} uses {sorted(both)[0]!r} as both source and target")
        out.append(EvalEntry(path=e["path"], src=src, tar=tar))
    return out


def _load_json(path: str | os.PathLike[str]) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from e


def read_eval_annotations(path: str | os.PathLike[str]) -> list[EvalEntry]:
    """Read an evaluation annotation file such as ``dl3dv_eva_src-2_tar-2.json``.

    Args:
        path: the JSON file

    Returns:
        The entries, in file order.
    """
    return eval_entries_from_json(_load_json(path), str(path))


def write_eval_annotations(path: str | os.PathLike[str], entries: Sequence[EvalEntry]) -> Path:
    """Write entries in the official list form, atomically.

    Args:
        path: output file
        entries: the entries [N]
    """
    return write_json_atomic(path, [e.as_dict() for e in entries], indent=4)


def read_train_annotations(path: str | os.PathLike[str]) -> list[TrainEntry]:
    """Read a training annotation file such as ``dl3dv_train_clean.json`` (``[{path, length}]``).

    Args:
        path: the JSON file

    Returns:
        The entries, in file order.
    """
    doc = _load_json(path)
    if not isinstance(doc, list) or not doc:
        raise ValueError(f"{path}: must be a non-empty JSON list of {{path, length}} objects")
    out = []
    for i, e in enumerate(doc):
        ok = (isinstance(e, dict) and isinstance(e.get("path"), str) and e["path"]
              and isinstance(e.get("length"), int) and not isinstance(e["length"], bool) and e["length"] > 0)
        if not ok:
            raise ValueError(f"{path}: entry {i} must be {{'path': non-empty string, 'length': positive integer}}")
        out.append(TrainEntry(path=e["path"], length=e["length"]))
    return out
