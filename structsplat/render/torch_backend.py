"""The ``torch`` backend: projection + tiles + compositing in plain PyTorch, differentiable by autograd."""

from __future__ import annotations

import torch

from structsplat.render.meta import TILE_SIZE, RasterMeta
from structsplat.render.projection_torch import project_gaussians
from structsplat.render.raster_torch import composite_tiles, intersect_tiles


def rasterize_torch(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    near: float,
    far: float,
    use_depth: bool,
    chunk_elems: int = 1 << 22,
    tile_meta: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, RasterMeta]:
    """Accumulated features and alpha, reference implementation.

    Args:
        means: world positions [N, 3]
        quats: w, x, y, z rotations [N, 4]
        scales: linear scales [N, 3]
        opacities: activated opacities [N]
        colors: features to composite, possibly zero channels [N, D]
        viewmats: world-to-camera [C, 4, 4]
        Ks: intrinsics [C, 3, 3]
        width: image width in pixels
        height: image height in pixels
        near: near plane
        far: far plane
        use_depth: append camera z as a last composited channel
        chunk_elems: memory bound of one compositing intermediate (elements)
        tile_meta: keep the tile tensors in meta (False sets them None; they are computed anyway)

    Returns:
        (Σwᵢfᵢ with the depth channel last when asked, Σwᵢ, meta) [C, H, W, D(+1)], [C, H, W, 1]
    """
    C, N = viewmats.shape[0], means.shape[0]
    proj = project_gaussians(means, quats, scales, opacities, viewmats, Ks, width, height, near, far)
    feats = colors[None].expand(C, N, colors.shape[-1])
    if use_depth:
        feats = torch.cat([feats, proj.depths[..., None]], dim=-1)
    bins = intersect_tiles(proj.means2d, proj.radii, proj.depths, width, height, TILE_SIZE)
    img, alpha, n_contrib = composite_tiles(
        proj.means2d,
        proj.conics,
        opacities,
        feats,
        bins,
        width,
        height,
        TILE_SIZE,
        chunk_elems,
        radii=proj.radii,
    )
    meta = RasterMeta(
        backend="torch",
        width=width,
        height=height,
        tile_size=TILE_SIZE,
        radii=proj.radii,
        means2d=proj.means2d,
        depths=proj.depths,
        conics=proj.conics,
        n_isects=bins.n_isects,
        tiles_per_gauss=bins.tiles_per_gauss,
        isect_ids=bins.isect_ids,
        flatten_ids=bins.flatten_ids.to(torch.int32),
        isect_offsets=bins.isect_offsets.to(torch.int32),
        n_contrib=n_contrib,
    )
    return img, alpha, meta if tile_meta else meta.without_tiles()
