"""A tiny scene for refinement tests: Gaussians on a textured plane and frames around it."""

from __future__ import annotations

import math

import torch

from structsplat.refine import RefineFrames
from structsplat.render import rasterize
from structsplat.types import Gaussians


def look_at(center: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """World-to-camera [4, 4] (OpenCV axes) of a camera at ``center`` looking at ``target``, y down."""
    f = target - center
    f = f / f.norm()
    up = torch.tensor([0.0, -1.0, 0.0], dtype=center.dtype)
    x = torch.linalg.cross(up, f)
    x = x / x.norm()
    y = torch.linalg.cross(f, x)
    r = torch.stack([x, y, f])
    w2c = torch.eye(4, dtype=center.dtype)
    w2c[:3, :3], w2c[:3, 3] = r, -r @ center
    return w2c


def truth(n_side: int = 24, seed: int = 0) -> Gaussians:
    """Opaque coloured Gaussians on the plane z = 3, about 2 units wide."""
    g = torch.Generator().manual_seed(seed)
    u = torch.linspace(-1, 1, n_side)
    yy, xx = torch.meshgrid(u, u, indexing="ij")
    means = torch.stack([xx.ravel(), yy.ravel(), torch.full((n_side * n_side,), 3.0)], 1)
    n = len(means)
    colors = 0.5 + 0.4 * torch.stack([torch.sin(3 * xx.ravel()), torch.cos(4 * yy.ravel()),
                                       torch.sin(2 * (xx + yy).ravel())], 1)
    colors = (colors + 0.05 * torch.randn(n, 3, generator=g)).clamp(0, 1)
    scales = torch.full((n, 3), 2.0 / n_side * 0.6)
    scales[:, 2] = 0.01
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    return Gaussians(means, quats, scales, torch.full((n,), 0.95), colors)


def frames_of(gaussians: Gaussians, count: int = 6, size: tuple[int, int] = (32, 48), roles=None) -> RefineFrames:
    """``count`` frames on an arc in front of the plane, rendered from ``gaussians``."""
    h, w = size
    k = torch.tensor([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]])
    exts, ims = [], []
    for i in range(count):
        a = math.radians(-20 + 40 * i / max(1, count - 1))
        center = torch.tensor([3 * math.sin(a), 0.1 * i, 3 - 3 * math.cos(a)])
        w2c = look_at(center, torch.tensor([0.0, 0.0, 3.0]))
        img, _, _ = rasterize(gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities,
                              gaussians.colors, w2c[None], k[None], w, h, backend="torch")
        exts.append(w2c[:3])
        ims.append(img[0].permute(2, 0, 1).clamp(0, 1))
    roles = roles or ["fit"] * count
    return RefineFrames(torch.stack(ims), torch.stack(exts), k.expand(count, 3, 3).clone(),
                        [f"f{i}" for i in range(count)], list(roles))


def perturbed(gaussians: Gaussians, seed: int = 1) -> Gaussians:
    """The same Gaussians with wrong colours, sizes and positions (a feed-forward guess)."""
    g = torch.Generator().manual_seed(seed)
    n = len(gaussians)
    colors = (gaussians.colors * 0.6 + 0.2 + 0.1 * torch.randn(n, 3, generator=g)).clamp(0, 1)
    means = gaussians.means + 0.02 * torch.randn(n, 3, generator=g)
    return Gaussians(means, gaussians.quats, gaussians.scales * 0.6, gaussians.opacities * 0.8, colors)
