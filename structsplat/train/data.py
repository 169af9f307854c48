"""Training examples: scenes from the data roots and the official view sampling, reproducibly.

Every example is a pure function of ``(seed, index)``: its scene and frames are drawn with
:func:`structsplat.data.sampling.step_rng` (scene uniformly, then
:func:`~structsplat.data.sampling.sample_training_views`: 2 sources ``gap`` frames apart, the
targets between). ``index`` counts examples over the whole run — optimizer step, micro-step,
rank and batch position — so the data do not depend on how a run was split by resuming, and
each process of a distributed run draws different examples. Views are loaded at the model size
with :func:`~structsplat.data.sampling.load_views` (resize, never crop; portrait scenes
transposed). Training uses no camera poses; scenes are read with ground truth only because the
scene reader needs a camera file to know the frames.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from structsplat.data.sampling import load_views, sample_training_views, step_rng
from structsplat.data.scenes import Scene, read_scene
from structsplat.train.config import DataConfig
from structsplat.train.step import Batch

__all__ = ["TrainingData", "find_scenes"]

_CAMERA_FILES = ("cameras.json", "transforms.json", "sparse", "colmap")


def _is_scene(folder: Path) -> bool:
    return any((folder / name).exists() for name in _CAMERA_FILES)


def find_scenes(roots: Sequence[str | os.PathLike[str]], allow_distortion: bool = True) -> list[Scene]:
    """Scenes under the data roots: each root is a scene, or a folder of scene folders.

    Args:
        roots: folders [R]
        allow_distortion: ignore lens distortion in the camera files

    Returns:
        The scenes, roots in order and sub-folders sorted by name.
    """
    scenes: list[Scene] = []
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"data root {root} is not a folder")
        folders = [root] if _is_scene(root) else sorted(p for p in root.iterdir() if p.is_dir() and _is_scene(p))
        if not folders:
            raise FileNotFoundError(f"data root {root}: neither a scene (cameras.json, transforms.json, COLMAP) "
                                    "nor a folder of scenes")
        scenes.extend(read_scene(f, allow_distortion=allow_distortion) for f in folders)
    return scenes


@dataclass
class TrainingData:
    """Draws training batches from scenes.

    Args:
        scenes: the training scenes (each with at least ``(num_sources − 1)·gap + 1`` frames) [K]
        config: view sampling settings
        size: model (height, width)
    """

    scenes: list[Scene]
    config: DataConfig
    size: tuple[int, int]

    def __post_init__(self) -> None:
        need = (self.config.num_sources - 1) * self.config.gap + 1
        usable = [s for s in self.scenes if len(s) >= need]
        if not usable:
            raise ValueError(f"no scene has the {need} frames that {self.config.num_sources} sources "
                             f"{self.config.gap} frames apart need (longest: {max(len(s) for s in self.scenes)})")
        self.scenes = usable

    @classmethod
    def from_config(cls, config: DataConfig, size: tuple[int, int]) -> TrainingData:
        """Read the scenes of ``config.roots``."""
        if not config.roots:
            raise ValueError("no training data: set data.roots (scene folders or folders of scenes)")
        return cls(find_scenes(config.roots, config.allow_distortion), config, size)

    def example(self, index: int) -> tuple[torch.Tensor, int, list[int]]:
        """Example ``index``: its images (sources then targets), views and frame order.

        Args:
            index: example number within the run

        Returns:
            (images [S + T, 3, H, W], number of sources, frame order [S + T])
        """
        rng = step_rng(self.config.seed, index)
        scene = self.scenes[rng.randrange(len(self.scenes))]
        sample = sample_training_views(len(scene), gap=self.config.gap, num_targets=self.config.num_targets,
                                       num_sources=self.config.num_sources, rng=rng)
        views = load_views(scene, sample, self.size)
        return views.images, len(sample.sources), sample.frame_order

    def batch(self, first_index: int, batch_size: int) -> Batch:
        """Examples ``first_index .. first_index + batch_size − 1`` stacked into a :class:`Batch`.

        Args:
            first_index: index of the first example
            batch_size: number of examples
        """
        images, orders, n_src = [], [], 0
        for i in range(batch_size):
            im, n_src, order = self.example(first_index + i)
            images.append(im)
            orders.append(order)
        stacked = torch.stack(images)
        return Batch(stacked[:, :n_src].contiguous(), stacked[:, n_src:].contiguous(),
                     torch.tensor(orders, dtype=torch.long))


def example_index(step: int, micro: int, rank: int, batch_pos: int, *, grad_accum: int, world_size: int,
                  batch_size: int) -> int:
    """The run-wide number of one example (see the module doc).

    Args:
        step: optimizer step, 0-based
        micro: micro-step within the step
        rank: process rank
        batch_pos: position in the micro-batch
        grad_accum: micro-steps per step
        world_size: number of processes
        batch_size: examples per micro-batch
    """
    return (((step * grad_accum + micro) * world_size + rank) * batch_size) + batch_pos
