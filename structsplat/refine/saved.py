"""``structsplat refine SCENE --out NEW``: the frames a saved scene folder is refined on.

The scene is read back by :func:`structsplat.outputs.reconstruction.load_reconstruction` (next to the
save that writes the folder). Its frames come from SfM over an input (:func:`frames_for_scene`):
``--frames INPUT``, else the folder of the photos (or the video) its ``report.json`` names
(:func:`default_frames_input`). SfM's world is brought onto the scene's by the similarity that takes
the scene's views, found among the SfM frames by name, onto their saved cameras (centres and
orientations, :func:`structsplat.geometry.alignment.sim3_from_poses`); at least two views must register.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from structsplat.errors import StructsplatError
from structsplat.formats.scene import read_report
from structsplat.inputs.frames import IMAGE_EXTENSIONS

from .frames import RefineFrames, Similarity, frames_from_sfm

__all__ = ["default_frames_input", "frames_for_scene"]


def default_frames_input(folder: str | os.PathLike) -> str:
    """The input a scene's ``report.json`` names: its video, or the folder holding its photos."""
    report = read_report(folder)
    inputs = [Path(p) for p in report.get("inputs", [])]
    if not inputs:
        raise StructsplatError(f"{Path(folder) / 'report.json'}: names no inputs; give --frames INPUT")
    parents = {p.parent for p in inputs}
    if len(set(inputs)) == 1 and inputs[0].suffix.lower() not in IMAGE_EXTENSIONS:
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
