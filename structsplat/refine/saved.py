"""``structsplat refine SCENE --out NEW``: a saved scene folder refined into a new one.

The scene is read back as a :class:`~structsplat.pipeline.Reconstruction` (:func:`load_reconstruction`:
``gaussians.ply``, ``cameras.json``, ``views/``, ``depth/*.npy`` and ``report.json``). Its frames come from
SfM over an input (:func:`frames_for_scene`): ``--frames INPUT``, else the folder of the photos (or the
video) its ``report.json`` names. SfM's world is brought onto the scene's by the similarity that takes
the scene's views, found among the SfM frames by name, onto their saved cameras (centres and
orientations, :func:`structsplat.geometry.alignment.sim3_from_poses`); at least two views must register.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from structsplat.errors import StructsplatError
from structsplat.inputs.frames import Frame, load_image

from .frames import RefineFrames, Similarity, frames_from_sfm

__all__ = ["default_frames_input", "frames_for_scene", "load_reconstruction"]


def _report(folder: Path) -> dict:
    path = folder / "report.json"
    if not path.is_file():
        raise StructsplatError(f"{path}: not found (refine takes a folder written by structsplat reconstruct)")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise StructsplatError(f"{path}: not readable JSON ({str(exc).splitlines()[0]})") from None


def load_reconstruction(folder: str | os.PathLike):
    """A scene folder written by ``reconstruct`` read back (module doc).

    Args:
        folder: the scene folder

    Returns:
        The :class:`~structsplat.pipeline.Reconstruction` (no ``frame_source``).
    """
    from structsplat.formats.scene import load_scene
    from structsplat.pipeline import Reconstruction

    root = Path(folder)
    if not root.is_dir():
        raise StructsplatError(f"{root}: not a scene folder")
    report = _report(root)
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


def default_frames_input(folder: str | os.PathLike) -> str:
    """The input a scene's ``report.json`` names: its video, or the folder holding its photos."""
    report = _report(Path(folder))
    inputs = [Path(p) for p in report.get("inputs", [])]
    if not inputs:
        raise StructsplatError(f"{Path(folder) / 'report.json'}: names no inputs; give --frames INPUT")
    parents = {p.parent for p in inputs}
    if len(set(inputs)) == 1 and inputs[0].suffix.lower() not in (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif",
                                                                     ".tiff"):
        return str(inputs[0])  # one video
    if len(parents) != 1:
        raise StructsplatError(f"{Path(folder) / 'report.json'}: its inputs lie in several folders; give --frames INPUT")
    return str(parents.pop())


def frames_for_scene(rec, inputs: str | os.PathLike, size: tuple[int, int], *, max_frames: int = 60) -> RefineFrames:
    """Refinement frames for a saved scene: SfM over ``inputs``, brought onto the scene by its views (module doc).

    Args:
        rec: the scene (its cameras' names are the views' frame names)
        inputs: a photo folder, a glob, a list or a video
        size: (height, width) of the refinement images
        max_frames: the most frames SfM sees and refinement fits

    Returns:
        The frames, all "fit", the scene's views marked.
    """
    from structsplat.cameras.prepare import prepare_views
    from structsplat.geometry.alignment import sim3_from_poses

    prepared = prepare_views(inputs, views=2, cameras="sfm", max_frames=max_frames)
    sfm, sfm_frames = prepared.sfm, prepared.sfm_frames
    where = {f.name: i for i, f in enumerate(sfm_frames)}
    pairs = [(v, where[n]) for v, n in enumerate(rec.cameras.names) if n in where and sfm.registered[where[n]]]
    if len(pairs) < 2:
        raise StructsplatError(f"{inputs}: SfM registered {len(pairs)} of the scene's {len(rec.cameras)} views "
                               "(found by frame name); refine needs two to place the other frames")
    scene_c2w = rec.cameras.c2w_4x4.double()[[v for v, _ in pairs]]
    sfm_c2w = torch.from_numpy(np.linalg.inv(np.stack([sfm.extrinsics[i] for _, i in pairs])))
    s, q, d = sim3_from_poses(sfm_c2w[:, :3, 3], scene_c2w[:, :3, 3], sfm_c2w[:, :3, :3], scene_c2w[:, :3, :3],
                              with_scale=True)
    world = Similarity(float(s), q.numpy(), d.numpy())
    return frames_from_sfm(sfm, list(sfm_frames), world, float(s), size, view_positions=[i for _, i in pairs],
                           max_frames=max_frames)
