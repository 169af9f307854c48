"""The ``cpu`` backend: numba kernels (``cpu_kernels``) behind a ``torch.autograd.Function``.

Forward: project, bin into tiles (stable sort by tile, then by float32 depth), composite every tile in
parallel. Backward is hand-written: the back-to-front pass per pixel (transmittance recovered from the final
one), per-pair gradients summed per Gaussian, then the projection VJP (conic, clamped Jacobian, covariance,
scale, quaternion normalisation, mean). The expected-depth division happens in ``rasterize`` with torch ops,
so its gradient (numerator and alpha) reaches this backward as gradients of Σwᵢzᵢ and of alpha.

Gradients flow to means, quats, scales, opacities and colors; not to viewmats or Ks (use ``backend="torch"``
to optimise cameras). The kernels compute in float64 whatever the input dtype; outputs come back in the
input dtype and on the input device.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from structsplat.render import cpu_kernels as ck
from structsplat.render.meta import EPS2D, TILE_SIZE, RasterMeta


def _np(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to(device="cpu", dtype=torch.float64).numpy())


def _set_threads() -> None:
    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


class _Saved:
    """Forward state kept for the backward pass (numpy, float64)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _forward_arrays(means, quats, scales, opac, colors, viewmats, Ks, width, height, near, far, use_depth):
    C, N = viewmats.shape[0], means.shape[0]
    means2d = np.empty((C, N, 2))
    depths = np.empty((C, N))
    conics = np.empty((C, N, 3))
    radii = np.empty((C, N, 2), dtype=np.int32)
    ck.project_forward(means, quats, scales, opac, viewmats, Ks, width, height, near, far, EPS2D,
                       means2d, depths, conics, radii)
    tw = (width + TILE_SIZE - 1) // TILE_SIZE
    th = (height + TILE_SIZE - 1) // TILE_SIZE
    n_tiles = C * tw * th
    boxes = np.empty((C * N, 4), dtype=np.int32)
    counts = np.empty(C * N, dtype=np.int64)
    ck.tile_boxes(means2d, radii, TILE_SIZE, tw, th, boxes, counts)
    goff = np.zeros(C * N + 1, dtype=np.int64)
    np.cumsum(counts, out=goff[1:])
    M = int(goff[-1])
    pair_tile = np.empty(M, dtype=np.int32)
    pair_fid = np.empty(M, dtype=np.int32)
    ck.fill_pairs(boxes, goff, N, tw, th, pair_tile, pair_fid)
    del boxes
    tile_offsets = np.empty(n_tiles + 1, dtype=np.int64)
    perm = np.empty(M, dtype=np.int32)
    ck.bucket_by_tile(pair_tile, n_tiles, tile_offsets, perm)
    del pair_tile
    sorted_fid = np.empty(M, dtype=np.int32)
    sorted_keys = np.empty(M, dtype=np.int64)
    ck.sort_tiles_by_depth(tile_offsets, perm, pair_fid, depths.reshape(-1), tw * th, (tw * th).bit_length(),
                           sorted_fid, sorted_keys)
    del pair_fid
    DO = colors.shape[1] + int(use_depth)
    out_feat = np.empty((C, height, width, DO))
    out_t = np.empty((C, height, width))
    out_last = np.empty((C, height, width), dtype=np.int32)
    out_count = np.empty((C, height, width), dtype=np.int32)
    m2f, cof, raf = means2d.reshape(C * N, 2), conics.reshape(C * N, 3), radii.reshape(C * N, 2)
    ck.composite_forward(m2f, cof, opac, raf, colors, depths.reshape(-1), int(use_depth), sorted_fid,
                         tile_offsets, width, height, TILE_SIZE, tw, th, out_feat, out_t, out_last, out_count)
    return _Saved(
        means2d=means2d, depths=depths, conics=conics, radii=radii, counts=counts, goff=goff, perm=perm,
        sorted_fid=sorted_fid, sorted_keys=sorted_keys, tile_offsets=tile_offsets, tw=tw, th=th,
        out_feat=out_feat, out_t=out_t, out_last=out_last, out_count=out_count,
    )


class _CpuRasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, colors, viewmats, Ks, width, height, near, far, use_depth):
        _set_threads()
        ins = [_np(t) for t in (means, quats, scales, opacities, colors, viewmats, Ks)]
        st = _forward_arrays(*ins, width, height, near, far, use_depth)
        ctx.ins = ins
        ctx.st = st
        ctx.geom = (width, height, bool(use_depth))
        ctx.like = (means.dtype, means.device)
        dt, dev = ctx.like

        def out(a: np.ndarray, dtype=dt) -> torch.Tensor:
            return torch.from_numpy(a).to(device=dev, dtype=dtype)

        C, N = st.depths.shape
        feats = out(st.out_feat)
        alphas = out(1.0 - st.out_t[..., None])
        extras = (
            out(st.radii, torch.int32), out(st.means2d), out(st.depths), out(st.conics),
            out(st.out_count, torch.int32), out(st.counts.reshape(C, N), torch.int32),
            out(st.sorted_keys, torch.int64), out(st.sorted_fid, torch.int64),
            out(st.tile_offsets[:-1].reshape(C, st.th, st.tw), torch.int64),
        )
        ctx.mark_non_differentiable(*extras)
        return (feats, alphas, *extras)

    @staticmethod
    def backward(ctx, v_feat, v_alpha, *_unused):
        _set_threads()
        means, quats, scales, opac, colors, viewmats, Ks = ctx.ins
        st = ctx.st
        width, height, use_depth = ctx.geom
        dt, dev = ctx.like
        C, N = st.depths.shape
        D = colors.shape[1]
        DO = D + int(use_depth)
        vf = _np(v_feat) if v_feat is not None else np.zeros((C, height, width, DO))
        va = _np(v_alpha)[..., 0] if v_alpha is not None else np.zeros((C, height, width))
        M = st.sorted_fid.shape[0]
        g_m2 = np.empty((M, 2))
        g_co = np.empty((M, 3))
        g_op = np.empty(M)
        g_ft = np.empty((M, DO))
        m2f, cof, raf = st.means2d.reshape(C * N, 2), st.conics.reshape(C * N, 3), st.radii.reshape(C * N, 2)
        ck.composite_backward(m2f, cof, opac, raf, colors, st.depths.reshape(-1), int(use_depth), st.sorted_fid,
                              st.perm, st.tile_offsets, width, height, TILE_SIZE, st.tw, st.th, st.out_t,
                              st.out_last, vf, va, g_m2, g_co, g_op, g_ft)
        v_m2 = np.empty((C * N, 2))
        v_co = np.empty((C * N, 3))
        v_op = np.empty(C * N)
        v_ft = np.empty((C * N, DO))
        ck.reduce_pairs(st.goff, g_m2, g_co, g_op, g_ft, v_m2, v_co, v_op, v_ft)
        del g_m2, g_co, g_op, g_ft
        v_ft = v_ft.reshape(C, N, DO)
        v_depths = np.ascontiguousarray(v_ft[..., D]) if use_depth else np.zeros((C, N))
        v_means = np.empty((N, 3))
        v_quats = np.empty((N, 4))
        v_scales = np.empty((N, 3))
        ck.project_backward(means, quats, scales, viewmats, Ks, width, height, EPS2D, st.radii,
                            v_m2.reshape(C, N, 2), v_depths, v_co.reshape(C, N, 3), v_means, v_quats, v_scales)

        def out(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device=dev, dtype=dt)

        return (out(v_means), out(v_quats), out(v_scales), out(v_op.reshape(C, N).sum(0)),
                out(v_ft[..., :D].sum(0)), None, None, None, None, None, None, None)


def rasterize_cpu(
    means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
    colors: torch.Tensor, viewmats: torch.Tensor, Ks: torch.Tensor, width: int, height: int,
    near: float, far: float, use_depth: bool,
) -> tuple[torch.Tensor, torch.Tensor, RasterMeta]:
    """Accumulated features and alpha with the numba kernels.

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

    Returns:
        (Σwᵢfᵢ with the depth channel last when asked, 1 − T_final, meta) [C, H, W, D(+1)], [C, H, W, 1]
    """
    if viewmats.requires_grad or Ks.requires_grad:
        raise NotImplementedError(
            "the cpu backend does not differentiate viewmats or Ks; use backend='torch' to optimise cameras"
        )
    feats, alphas, radii, means2d, depths, conics, n_contrib, tpg, keys, fids, offs = _CpuRasterize.apply(
        means, quats, scales, opacities, colors, viewmats, Ks, int(width), int(height), float(near),
        float(far), bool(use_depth),
    )
    meta = RasterMeta(
        backend="cpu", width=int(width), height=int(height), tile_size=TILE_SIZE, radii=radii,
        means2d=means2d, depths=depths, conics=conics, n_isects=int(fids.numel()), tiles_per_gauss=tpg,
        isect_ids=keys, flatten_ids=fids, isect_offsets=offs, n_contrib=n_contrib,
    )
    return feats, alphas, meta
