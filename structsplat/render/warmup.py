"""Compile the ``cpu`` backend's numba kernels once, ahead of the first reconstruction.

numba compiles each kernel on its first call and caches the machine code next to the module; on a fresh
install that first call of the forward and backward kernels takes most of a minute, which the first
``reconstruct`` (whose refinement runs the backward) would otherwise pay. ``make install`` runs
``python -m structsplat.render.warmup``: a tiny scene rendered forward and backward in float32, in the
modes the product uses (colours; colours and depth; depth alone), so later processes load the cache.
"""

from __future__ import annotations

import time

import torch

from structsplat.render import rasterize

__all__ = ["warm_cpu_kernels"]


def warm_cpu_kernels() -> float:
    """Render a tiny scene with the cpu backend in every mode the product uses, with gradients.

    Returns:
        seconds taken
    """
    t0 = time.perf_counter()
    g = torch.Generator().manual_seed(0)
    n = 64
    means = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.full((n, 3), 0.05)
    opac = torch.full((n,), 0.5)
    colors = torch.rand(n, 3, generator=g)
    viewmat = torch.eye(4)[None]
    k = torch.tensor([[[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]])
    for mode in ("RGB", "RGB+ED", "ED"):
        for tile_meta in (False, True):
            leaves = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)]
            out, alpha, _ = rasterize(*leaves, viewmat, k, 32, 24, mode=mode, backend="cpu", tile_meta=tile_meta)
            (out.sum() + alpha.sum()).backward()
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"cpu rasteriser kernels compiled and cached in {warm_cpu_kernels():.1f} s")
