"""Post-processing of predicted pixel-aligned Gaussians: pruning, capping, and portrait restore.

Pixel-aligned Gaussians come in the official flat order ``n = ((s·G + g)·H + row)·W + col``, which
lets pruning refer to the pixel and view each Gaussian came from.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from structsplat.types import Cameras, Gaussians


@dataclass(frozen=True)
class PruneOptions:
    """What to drop from the predicted Gaussians.

    Args:
        min_opacity: drop Gaussians with opacity below this
        border: drop Gaussians from pixels within this many pixels of the image border
        far_percentile: drop Gaussians whose depth in their own view is above this percentile
            (0-100) of all depths; None keeps all
        max_gaussians: keep at most this many, the most opaque; None keeps all
    """

    min_opacity: float = 0.0
    border: int = 0
    far_percentile: float | None = None
    max_gaussians: int | None = None

    def is_noop(self) -> bool:
        return (self.min_opacity <= 0 and self.border <= 0 and self.far_percentile is None
                and self.max_gaussians is None)


def prune_mask(opacities: torch.Tensor, depths: torch.Tensor, layout: tuple[int, int, int, int],
               options: PruneOptions) -> torch.Tensor:
    """Boolean keep-mask of pixel-aligned Gaussians.

    Args:
        opacities: opacity of every Gaussian, flat official order [N]
        depths: depth of every Gaussian in its own view, same order [N]
        layout: (S, G, H, W) with N = S·G·H·W
        options: what to drop

    Returns:
        keep-mask [N]
    """
    s, g, h, w = layout
    if opacities.numel() != s * g * h * w:
        raise ValueError(f"{opacities.numel()} Gaussians do not fit the layout {layout}")
    keep = opacities >= options.min_opacity
    if options.border > 0:
        b = int(options.border)
        rows = torch.arange(h, device=opacities.device)
        cols = torch.arange(w, device=opacities.device)
        inner = ((rows >= b) & (rows < h - b))[:, None] & ((cols >= b) & (cols < w - b))[None, :]
        keep &= inner.expand(s, g, h, w).reshape(-1)
    if options.far_percentile is not None:
        if not 0 < options.far_percentile <= 100:
            raise ValueError(f"far_percentile must be in (0, 100], got {options.far_percentile}")
        limit = torch.quantile(depths.float()[::max(1, depths.numel() // 1_000_000)], options.far_percentile / 100)
        keep &= depths <= limit
    if options.max_gaussians is not None and int(keep.sum()) > options.max_gaussians:
        score = torch.where(keep, opacities, torch.full_like(opacities, -1.0))
        top = torch.topk(score, int(options.max_gaussians)).indices
        capped = torch.zeros_like(keep)
        capped[top] = True
        keep = capped
    return keep


#: swaps the x and y axes (a reflection, det = -1)
_SWAP_XY = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def transpose_scene(gaussians: Gaussians, cameras: Cameras) -> tuple[Gaussians, Cameras]:
    """The same scene for images transposed back (portrait views restored), exactly.

    Transposing an image swaps the camera's x and y axes, a reflection. Applying the reflection P
    (swap x, y) to both the world and every camera gives a proper scene again whose renders are the
    transposes of the original renders: ``R' = P R P``, ``t' = P t``, means ``P μ``, scales with
    x and y swapped, and quaternions ``(w, -y, -x, -z)`` (the rotation ``P R P``); intrinsics swap
    fx/fy and cx/cy, and width/height swap.

    Args:
        gaussians: world Gaussians [N]
        cameras: cameras of the transposed (landscape) views [S]

    Returns:
        (gaussians, cameras) for the original orientation.
    """
    p = _SWAP_XY.to(gaussians.means)
    q = gaussians.quats
    quats = torch.stack([q[:, 0], -q[:, 2], -q[:, 1], -q[:, 3]], dim=1)
    g = Gaussians(gaussians.means[:, [1, 0, 2]], quats, gaussians.scales[:, [1, 0, 2]], gaussians.opacities,
                  gaussians.colors, gaussians.sh_rest)
    pc = p.to(cameras.extrinsics)
    r = cameras.extrinsics[:, :, :3]
    t = cameras.extrinsics[:, :, 3:]
    extrinsics = torch.cat([pc @ r @ pc, pc @ t], dim=2)
    k = cameras.intrinsics
    intrinsics = k[:, [1, 0, 2]][:, :, [1, 0, 2]]
    cams = Cameras(extrinsics, intrinsics, cameras.height, cameras.width, list(cameras.names), list(cameras.roles))
    return g, cams
