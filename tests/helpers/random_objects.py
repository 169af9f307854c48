"""Random Gaussians and cameras for the io tests (deterministic, seeded)."""

from __future__ import annotations

import math

import torch

from structsplat.geometry.quaternions import quat_normalize, quat_to_matrix
from structsplat.types import Cameras, Gaussians


def random_gaussians(n: int, sh_degree: int = 0, seed: int = 0) -> Gaussians:
    """N Gaussians with activated parameters in their valid ranges."""
    g = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2 - 1
    return Gaussians(
        means=torch.randn(n, 3, generator=g) * 3.0,
        quats=quat_normalize(torch.randn(n, 4, generator=g)),
        scales=torch.exp(torch.randn(n, 3, generator=g) * 1.5 - 4.0),
        opacities=torch.rand(n, generator=g).clamp(1e-4, 1 - 1e-4),
        colors=torch.rand(n, 3, generator=g) * 1.2 - 0.1,
        sh_rest=torch.randn(n, k, 3, generator=g) * 0.3 if k else None,
    )


def random_cameras(s: int, seed: int = 0, width: int = 518, height: int = 294,
                   shared_k: bool = False, roles: list[str] | None = None) -> Cameras:
    """S cameras with random rotations, translations and plausible intrinsics."""
    g = torch.Generator().manual_seed(seed)
    r = quat_to_matrix(quat_normalize(torch.randn(s, 4, generator=g, dtype=torch.float64)))
    t = torch.randn(s, 3, 1, generator=g, dtype=torch.float64) * 2.0
    f = 300.0 + 200.0 * torch.rand(s, 2, generator=g, dtype=torch.float64)
    c = torch.tensor([width / 2.0, height / 2.0], dtype=torch.float64) + torch.randn(s, 2, generator=g,
                                                                                     dtype=torch.float64)
    if shared_k:
        f[:] = f[0]
        c[:] = c[0]
    k = torch.zeros(s, 3, 3, dtype=torch.float64)
    k[:, 0, 0], k[:, 1, 1] = f[:, 0], f[:, 1]
    k[:, 0, 2], k[:, 1, 2] = c[:, 0], c[:, 1]
    k[:, 2, 2] = 1.0
    return Cameras(
        extrinsics=torch.cat([r, t], dim=2).float(),
        intrinsics=k.float(),
        width=width,
        height=height,
        names=[f"frame_{i:04d}" for i in range(s)],
        roles=roles or ["source"] * s,
    )


def ulp32(x: torch.Tensor) -> torch.Tensor:
    """The float32 spacing at |x| (as float64)."""
    a = x.abs().to(torch.float32)
    return (torch.nextafter(a, torch.tensor(math.inf)) - a).double()
