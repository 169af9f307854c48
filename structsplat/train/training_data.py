"""Training examples: scenes from the data roots and the official view sampling, reproducibly.

Every example is a pure function of ``(seed, index)``: its scene and frames are drawn with
:func:`structsplat.data.sampling.step_rng` (scene uniformly, then
:func:`~structsplat.data.sampling.sample_training_views`: 2 sources ``gap`` frames apart, the
targets between). ``index`` counts examples over the whole run — optimizer step, micro-step,
rank and batch position (:func:`example_index`) — so the data do not depend on how a run was split
by resuming, and each process of a distributed run draws different examples. Views are loaded at
the model size with :func:`~structsplat.data.sampling.load_scene_views` (resize, never crop; portrait
scenes transposed). Training uses no camera poses; scenes are read with ground truth only because the
scene reader needs a camera file to know the frames.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from structsplat.data.sampling import load_scene_views, sample_training_views, step_rng
from structsplat.data.scenes import Scene, read_scene
from structsplat.data.synthetic import (
    SPEC_PREFIX,
    SyntheticConfig,
    SyntheticScene,
    parse_synthetic_spec,
    synthetic_scenes,
)
from structsplat.geometry.pose_encoding import cameras_to_pose_encoding
from structsplat.train.config import DataConfig
from structsplat.train.correspondence import correspondence_targets
from structsplat.train.step import Batch

__all__ = ["TrainingData", "example_index", "find_scenes"]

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
    """Draws training batches from scenes on disk and procedural scenes.

    Args:
        scenes: the training scenes on disk (each with at least ``(num_sources − 1)·gap + 1`` frames) [K]
        config: view sampling settings
        size: model (height, width)
        synthetic: seed ranges of procedural scenes (lazy; a scene is built when drawn) [R]
        correspondence_patch: patch size of the correspondence targets of procedural scenes
            (:func:`~structsplat.train.correspondence.correspondence_targets`), or None for none
    """

    scenes: list[Scene]
    config: DataConfig
    size: tuple[int, int]
    synthetic: list[synthetic_scenes] = field(default_factory=list)
    correspondence_patch: int | None = None

    def __post_init__(self) -> None:
        need = (self.config.num_sources - 1) * self.config.gap + 1
        usable = [s for s in self.scenes if len(s) >= need]
        if self.scenes and not usable and not self.synthetic:
            raise ValueError(f"no scene has the {need} frames that {self.config.num_sources} sources "
                             f"{self.config.gap} frames apart need (longest: {max(len(s) for s in self.scenes)})")
        if self.synthetic and self.config.synthetic_frames < need:
            raise ValueError(f"data.synthetic_frames ({self.config.synthetic_frames}) is fewer than the {need} frames "
                             f"that {self.config.num_sources} sources {self.config.gap} frames apart need")
        self.scenes = usable
        if not self.scenes and not self.synthetic:
            raise ValueError("no training data: set data.roots (scene folders or folders of scenes)")

    @classmethod
    def from_config(cls, config: DataConfig, size: tuple[int, int], correspondence_patch: int | None = None
                    ) -> TrainingData:
        """Read the scenes of ``config.roots`` (``synthetic:FIRST-LAST`` entries stay lazy).

        Args:
            config: the run's data settings
            size: model (height, width)
            correspondence_patch: patch size of the correspondence targets, or None for none
        """
        if not config.roots:
            raise ValueError("no training data: set data.roots (scene folders or folders of scenes)")
        folders = [r for r in config.roots if not str(r).startswith(SPEC_PREFIX)]
        syn_cfg = SyntheticConfig(num_frames=config.synthetic_frames, size=tuple(size),
                                  supersample=config.synthetic_supersample, mipmap=config.synthetic_mipmap,
                                  look_jitter_deg=config.synthetic_look_jitter)
        synthetic = [synthetic_scenes(*parse_synthetic_spec(str(r)), syn_cfg) for r in config.roots
                     if str(r).startswith(SPEC_PREFIX)]
        return cls(find_scenes(folders, config.allow_distortion) if folders else [], config, size, synthetic,
                   correspondence_patch)

    def __len__(self) -> int:
        return len(self.scenes) + sum(len(s) for s in self.synthetic)

    def names(self) -> list[str]:
        """Scene names on disk and the synthetic seed ranges, for the run record."""
        return [s.name for s in self.scenes] + [f"{SPEC_PREFIX}{r.first}-{r.first + r.count - 1}"
                                                for r in self.synthetic]

    def _scene(self, i: int):
        if i < len(self.scenes):
            return self.scenes[i]
        i -= len(self.scenes)
        for rng in self.synthetic:
            if i < len(rng):
                return rng[i]
            i -= len(rng)
        raise IndexError(i)

    def example(self, index: int) -> tuple[torch.Tensor, int, list[int], dict[str, torch.Tensor]]:
        """Example ``index``: its images (sources then targets), views, frame order and ground truth.

        Args:
            index: example number within the run

        Returns:
            (images [S + T, 3, H, W], number of sources, frame order [S + T], ground truth: for
            synthetic scenes ``gt_pose_enc`` [S + T, 9] and ``gt_depth`` [S, H, W], with the scene
            scaled so the mean source depth is 1 (over ``data.synthetic_scale``'s pixels; where
            ``data.synthetic_sky_depth`` is off, the sky is given as minus its band's near end,
            ``SyntheticScene.render``), and with ``correspondence_patch`` set
            ``gt_corr`` [S + T, P, 2] and ``gt_corr_visible`` [S + T, P] (reference: the first source);
            empty for scenes on disk)
        """
        rng = step_rng(self.config.seed, index)
        scene = self._scene(rng.randrange(len(self)))
        sample = sample_training_views(len(scene), gap=self.config.gap, num_targets=self.config.num_targets,
                                       num_sources=self.config.num_sources, rng=rng)
        if not isinstance(scene, SyntheticScene):
            views = load_scene_views(scene, sample, self.size)
            return views.images, len(sample.sources), sample.frame_order, {}
        views, depth, sky_near = scene.views(sample, self.size, with_sky=True)
        n_src = len(sample.sources)
        src_depth = depth[:n_src]
        surface = sky_near[:n_src] == 0
        if self.config.synthetic_scale == "surfaces" and surface.any():
            scale = 1.0 / float(src_depth[surface].mean())  # the dome's radius is drawn, not seen
        else:
            scale = 1.0 / float(src_depth.mean())
        if not self.config.synthetic_sky_depth:
            # the sky: no depth, only a band from the nearest dome the generator draws (< 0: depth_loss)
            src_depth = torch.where(sky_near[:n_src] > 0, -sky_near[:n_src], src_depth)
        cams = views.cameras
        ext = cams.extrinsics.clone()
        ext[:, :, 3] *= scale
        h, w = self.size
        gt = {"gt_pose_enc": cameras_to_pose_encoding(ext, cams.intrinsics, h, w).float(),
              "gt_depth": (src_depth * scale).float()}
        if self.correspondence_patch:
            gt["gt_corr"], gt["gt_corr_visible"] = correspondence_targets(depth, cams.extrinsics, cams.intrinsics,
                                                                          self.correspondence_patch)
        return views.images, n_src, sample.frame_order, gt

    def batch(self, first_index: int, batch_size: int) -> Batch:
        """Examples ``first_index .. first_index + batch_size − 1`` stacked into a :class:`Batch`.

        Args:
            first_index: index of the first example
            batch_size: number of examples
        """
        images, orders, gts, n_src = [], [], [], 0
        for i in range(batch_size):
            im, n_src, order, gt = self.example(first_index + i)
            images.append(im)
            orders.append(order)
            gts.append(gt)
        stacked = torch.stack(images)
        extra: dict[str, torch.Tensor] = {}
        if gts and all(gts) and all(g.keys() == gts[0].keys() for g in gts):
            extra = {k: torch.stack([g[k] for g in gts]) for k in gts[0]}
        return Batch(stacked[:, :n_src].contiguous(), stacked[:, n_src:].contiguous(),
                     torch.tensor(orders, dtype=torch.long), **extra)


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

