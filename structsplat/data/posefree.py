"""Scenes without ground-truth cameras (a video, a folder of photos), for rendering metrics only.

The paper's protocol renders the targets from the model's own cameras (the two-stream
alignment, ``align="ours"``), so target PSNR / SSIM need no ground-truth poses; only the camera
errors and the other alignments do. A :class:`PoseFreeScene` is such an input: its frames are
gathered and decoded exactly as ``reconstruct`` reads its input (:func:`structsplat.inputs.frames.gather_frames`,
:func:`~structsplat.inputs.frames.load_frames`) and resized to the model as ``reconstruct`` does
(:func:`structsplat.inputs.preprocess.preprocess_images`, a mostly-portrait set transposed), so what
is measured is what a user of the CLI gets.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from structsplat.inputs.frames import Frame, gather_frames, load_frames

__all__ = ["PoseFreeScene", "read_pose_free"]


@dataclass
class PoseFreeScene:
    """Frames of a scene without cameras, in time / name order.

    Args:
        name: the input's name
        root: the input (folder or video)
        frames: the gathered frames [S]
    """

    name: str
    root: Path
    frames: list[Frame]

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def names(self) -> list[str]:
        """Frame names [S]."""
        return [f.name for f in self.frames]

    def images(self, indices: list[int] | tuple[int, ...], size: tuple[int, int]) -> torch.Tensor:
        """Frames ``indices`` at the model size, as ``reconstruct`` feeds them.

        Args:
            indices: frame indices [K]
            size: model (height, width)

        Returns:
            RGB in [0, 1] [K, 3, size[0], size[1]].
        """
        from structsplat.inputs.preprocess import preprocess_images

        if max(indices) >= len(self):
            raise IndexError(f"frame {max(indices)} is out of range: {self.root} has {len(self)} frames")
        decoded = load_frames([self.frames[i] for i in indices])
        return preprocess_images(decoded, size).images


def read_pose_free(path: str | os.PathLike[str]) -> PoseFreeScene:
    """Gather the frames of a folder, glob, list file or video without cameras.

    Args:
        path: the input, as ``reconstruct`` takes it

    Returns:
        The :class:`PoseFreeScene` (at least 2 frames).
    """
    root = Path(path)
    frames = gather_frames(root, min_frames=2)
    return PoseFreeScene(root.stem if root.is_file() else root.name, root, frames)
