"""The ``gsplat`` backend: ``gsplat.rasterization`` (CUDA) behind the same interface.

gsplat is imported lazily, only when this backend runs, and only CUDA inputs are accepted. It is called in
classic mode with the unpacked layout, no SH and no background (``rasterize`` adds the background itself, the
same way for every backend), and asked for the accumulated depth ("D" or "RGB+D"); ``rasterize`` divides by
alpha for "ED", so all three backends share that code too.
"""

from __future__ import annotations

import torch

from structsplat.render.meta import EPS2D, TILE_SIZE, RasterMeta


class GsplatUnavailableError(RuntimeError):
    """The gsplat backend was requested where it cannot run."""


def _import_gsplat():
    if not torch.cuda.is_available():
        raise GsplatUnavailableError(
            "backend='gsplat' needs CUDA, and torch sees no CUDA device here; use backend='cpu' or 'auto'"
        )
    try:
        import gsplat
    except ImportError as e:
        raise GsplatUnavailableError(
            "backend='gsplat' needs the gsplat package (pip install 'structsplat[cuda]'); "
            "use backend='cpu' or 'auto'"
        ) from e
    return gsplat


def rasterize_gsplat(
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
    tile_meta: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, RasterMeta]:
    """Accumulated features and alpha with gsplat's CUDA kernels.

    Args:
        means: world positions, on CUDA [N, 3]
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
        tile_meta: keep the tile tensors in meta (False sets them None; gsplat computes them anyway)

    Returns:
        (Σwᵢfᵢ with the depth channel last when asked, alpha, meta) [C, H, W, D(+1)], [C, H, W, 1]
    """
    gsplat = _import_gsplat()
    if means.device.type != "cuda":
        raise GsplatUnavailableError(f"backend='gsplat' needs CUDA tensors, got {means.device}")
    D = colors.shape[-1]
    if D == 0 and not use_depth:
        raise ValueError("nothing to render: no colour channels and no depth")
    if D == 0:
        feats_in, mode = colors.new_zeros(colors.shape[0], 1), "D"
    else:
        feats_in, mode = colors, ("RGB+D" if use_depth else "RGB")
    renders, alphas, info = gsplat.rasterization(
        means,
        quats,
        scales,
        opacities,
        feats_in,
        viewmats,
        Ks,
        width,
        height,
        near_plane=near,
        far_plane=far,
        radius_clip=0.0,
        eps2d=EPS2D,
        sh_degree=None,
        packed=False,
        tile_size=TILE_SIZE,
        backgrounds=None,
        render_mode=mode,
        rasterize_mode="classic",
    )
    radii = info["radii"]
    if radii.ndim == 2:  # gsplat < 1.5 reports one radius per Gaussian
        radii = torch.stack([radii, radii], dim=-1)
    flatten_ids = info.get("flatten_ids")
    meta = RasterMeta(
        backend="gsplat",
        width=width,
        height=height,
        tile_size=TILE_SIZE,
        radii=radii.to(torch.int32),
        means2d=info["means2d"],
        depths=info["depths"],
        conics=info["conics"],
        n_isects=None if flatten_ids is None else int(flatten_ids.numel()),
        tiles_per_gauss=info.get("tiles_per_gauss"),
        isect_ids=info.get("isect_ids"),
        flatten_ids=flatten_ids,
        isect_offsets=info.get("isect_offsets"),
        n_contrib=None,
    )
    return renders, alphas, meta if tile_meta else meta.without_tiles()
