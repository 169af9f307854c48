"""The ``cpu`` backend: numba kernels (``cpu_kernels``) behind a ``torch.autograd.Function``.

Forward: project, bin into tiles (stable sort by tile, then by float32 depth), composite every tile in
parallel. Backward is hand-written: the back-to-front pass per pixel (transmittance recovered from the final
one), per-pair gradients summed per Gaussian, then the projection VJP (conic, clamped Jacobian, covariance,
scale, quaternion normalisation, mean). The expected-depth division happens in ``rasterize`` with torch ops,
so its gradient (numerator and alpha) reaches this backward as gradients of Σwᵢzᵢ and of alpha.

Gradients flow to means, quats, scales, opacities and colors; not to viewmats or Ks (use ``backend="torch"``
to optimise cameras). Outputs come back in the
input dtype and on the input device. Large arrays are stored in float32 for float32 inputs (scalar
arithmetic stays float64) and in float64 for float64 inputs; each dtype is its own compiled specialisation.
Meta tensors ``means2d`` and ``conics`` are views of the saved projection: read them, do not write them.
"""

from __future__ import annotations

import threading

import numba
import numpy as np
import torch

from structsplat.render import cpu_kernels as ck
from structsplat.render.cpu_binning import BOX_BITS, NO_KEY
from structsplat.render.meta import EPS2D, TILE_SIZE, RasterMeta


def _work_dtype(t: torch.Tensor) -> np.dtype:
    """float64 inputs run in float64, everything else in float32 (scalar arithmetic is float64 either way)."""
    return np.float64 if t.dtype == torch.float64 else np.float32


_TORCH_DTYPE = {np.float32: torch.float32, np.float64: torch.float64}


def _host_array(t: torch.Tensor, dtype) -> np.ndarray:
    """A numpy view of a tensor, converted only when needed (zero-copy for contiguous CPU inputs)."""
    return np.ascontiguousarray(t.detach().to(device="cpu", dtype=_TORCH_DTYPE[np.dtype(dtype).type]).numpy())


def _set_threads() -> None:
    """numba's kernels use as many threads as torch. Starting numba's OpenMP layer (on the first call in a
    process) sets the OpenMP runtime it shares with torch to all cores, so torch's own count is put back:
    otherwise every model pass after the first render of a process ran with all cores, whatever
    ``OMP_NUM_THREADS`` or ``torch.set_num_threads`` said (and a batch's scenes after the first got other bits)."""
    n = torch.get_num_threads()
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


class _Workspace(threading.local):
    """Scratch buffers reused across calls (per thread): first-touch page faults of large fresh arrays cost
    about as much as the kernels that fill them. Only buffers that do not outlive a call live here."""

    def __init__(self):
        self.bufs: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        size = int(np.prod(shape))
        buf = self.bufs.get(name)
        if buf is None or buf.dtype != dtype or buf.size < size:
            buf = np.empty(max(size, int(size * 1.25)), dtype=dtype)
            self.bufs[name] = buf
        return buf[:size].reshape(shape)


_WS = _Workspace()


class _Saved:
    """Forward state kept for the backward pass (numpy)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _forward_arrays(means, quats, scales, opac, colors, viewmats, Ks, width, height, near, far, use_depth,
                    want_perm=True, want_keys=True):
    C, N = viewmats.shape[0], means.shape[0]
    wd = means.dtype
    pack = np.empty((C, N, 8), dtype=wd)
    depths = np.empty((C, N), dtype=wd)
    ck.project_forward(
        means, quats, scales, opac, viewmats, Ks, width, height, near, far, EPS2D, pack, depths
    )
    packf = pack.reshape(C * N, 8)
    tw = (width + TILE_SIZE - 1) // TILE_SIZE
    th = (height + TILE_SIZE - 1) // TILE_SIZE
    n_tiles = C * tw * th
    if max(tw, th) >= 1 << BOX_BITS:
        raise ValueError(f"the cpu backend renders at most {TILE_SIZE * ((1 << BOX_BITS) - 1)} pixels a side")
    goff = np.empty(C * N + 1, dtype=np.int64)
    row_info = _WS.get("row_info", (C * N, 2), np.int64)
    row_keys = _WS.get("row_keys", (C * N,), np.int64)
    ck.tile_counts(packf, depths.reshape(-1), TILE_SIZE, tw, th, goff, row_info, row_keys)
    M = int(goff[-1])
    row_keys.sort()
    n_rows = int(np.searchsorted(row_keys, NO_KEY))
    tile_offsets = np.empty(n_tiles + 1, dtype=np.int64)
    perm = np.empty(M if want_perm else 0, dtype=np.int32)
    sorted_fid = np.empty(M, dtype=np.int32)
    sorted_keys = np.empty(M if want_keys else 0, dtype=np.int64)
    ck.bin_pairs(row_keys, n_rows, row_info, N, tw, th, (tw * th).bit_length(), numba.get_num_threads(),
                 int(want_perm), int(want_keys), tile_offsets, perm, sorted_fid, sorted_keys)
    DO = colors.shape[1] + int(use_depth)
    out_feat = np.empty((C, height, width, DO), dtype=wd)
    out_alpha = np.empty((C, height, width, 1), dtype=wd)
    out_t = np.empty((C, height, width), dtype=wd)
    out_last = np.empty((C, height, width), dtype=np.int32)
    out_count = np.empty((C, height, width), dtype=np.int32)
    ck.composite_forward(
        packf,
        colors,
        depths.reshape(-1),
        int(use_depth),
        sorted_fid,
        tile_offsets,
        width,
        height,
        tw,
        th,
        out_feat,
        out_alpha[..., 0],
        out_t,
        out_last,
        out_count,
    )
    return _Saved(
        pack=pack,
        depths=depths,
        goff=goff,
        perm=perm,
        sorted_fid=sorted_fid,
        sorted_keys=sorted_keys,
        tile_offsets=tile_offsets,
        tw=tw,
        th=th,
        out_feat=out_feat,
        out_alpha=out_alpha,
        out_t=out_t,
        out_last=out_last,
        out_count=out_count,
    )


class _Options:
    """What the caller wants beyond the images; ``st`` receives the forward state (for the tile tensors)."""

    def __init__(self, needs_grad: bool, tile_meta: bool):
        self.needs_grad = needs_grad
        self.tile_meta = tile_meta
        self.st: _Saved | None = None


class _CpuRasterize(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx, means, quats, scales, opacities, colors, viewmats, Ks, width, height, near, far, use_depth, opts
    ):
        _set_threads()
        wd = _work_dtype(means)
        ins = [_host_array(t, wd) for t in (means, quats, scales, opacities, colors, viewmats, Ks)]
        st = _forward_arrays(*ins, width, height, near, far, use_depth, want_perm=opts.needs_grad,
                             want_keys=opts.tile_meta)
        opts.st = st
        if opts.needs_grad:
            ctx.ins = ins
            ctx.st = st
        ctx.geom = (width, height, bool(use_depth))
        ctx.like = (means.dtype, means.device)
        dt, dev = ctx.like

        def out(a: np.ndarray, dtype=dt) -> torch.Tensor:
            return torch.from_numpy(a).to(device=dev, dtype=dtype)

        pack = torch.from_numpy(st.pack)
        extras = (
            pack[..., 6:8].to(device=dev, dtype=torch.int32),
            pack[..., 0:2].to(device=dev, dtype=dt),
            out(st.depths),
            pack[..., 2:5].to(device=dev, dtype=dt),
            out(st.out_count, torch.int32),
        )
        ctx.mark_non_differentiable(*extras)
        return (out(st.out_feat), out(st.out_alpha), *extras)

    @staticmethod
    def backward(ctx, v_feat, v_alpha, *_unused):
        _set_threads()
        means, quats, scales, opac, colors, viewmats, Ks = ctx.ins
        st = ctx.st
        width, height, use_depth = ctx.geom
        dt, dev = ctx.like
        wd = means.dtype
        C, N = st.depths.shape
        D = colors.shape[1]
        DO = D + int(use_depth)
        vf = _host_array(v_feat, wd) if v_feat is not None else np.zeros((C, height, width, DO), dtype=wd)
        va = (
            np.ascontiguousarray(_host_array(v_alpha, wd)[..., 0])
            if v_alpha is not None
            else np.zeros((C, height, width), dtype=wd)
        )
        M = st.sorted_fid.shape[0]
        g_pair = _WS.get("g_pair", (M, 6 + DO), wd)
        ck.composite_backward(
            st.pack.reshape(C * N, 8),
            colors,
            st.depths.reshape(-1),
            int(use_depth),
            st.sorted_fid,
            st.perm,
            st.tile_offsets,
            width,
            height,
            st.tw,
            st.th,
            st.out_t,
            st.out_last,
            vf,
            va,
            g_pair,
        )
        v_sum = _WS.get("v_sum", (C * N, 6 + DO), wd)
        ck.reduce_pairs(st.goff, g_pair, v_sum)
        v_sum = v_sum.reshape(C, N, 6 + DO)
        v_depths = np.ascontiguousarray(v_sum[..., 6 + D]) if use_depth else np.zeros((C, N), dtype=wd)
        v_means = np.empty((N, 3), dtype=wd)
        v_quats = np.empty((N, 4), dtype=wd)
        v_scales = np.empty((N, 3), dtype=wd)
        ck.project_backward(
            means,
            quats,
            scales,
            viewmats,
            Ks,
            width,
            height,
            EPS2D,
            st.pack,
            np.ascontiguousarray(v_sum[..., 0:2]),
            v_depths,
            np.ascontiguousarray(v_sum[..., 2:5]),
            v_means,
            v_quats,
            v_scales,
        )
        v_opac = v_sum[..., 5].sum(0)
        v_colors = v_sum[..., 6 : 6 + D].sum(0)

        def out(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device=dev, dtype=dt)

        return (
            out(v_means),
            out(v_quats),
            out(v_scales),
            out(v_opac),
            out(v_colors),
            None,
            None,
            None,
            None,
            None,
            None,
            None,
            None,
        )


def rasterize_cpu(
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
        tile_meta: fill the tile tensors of meta (False skips gsplat's 64-bit keys and the per-Gaussian tile
            counts); without gradients the backward's pair permutation is skipped too

    Returns:
        (Σwᵢfᵢ with the depth channel last when asked, Σwᵢ = 1 − T_final, meta) [C, H, W, D(+1)], [C, H, W, 1]
    """
    if viewmats.requires_grad or Ks.requires_grad:
        raise ValueError(
            "the cpu backend does not differentiate viewmats or Ks; use backend='torch' to optimise cameras"
        )
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (means, quats, scales, opacities, colors))
    opts = _Options(needs_grad, tile_meta)
    feats, alphas, radii, means2d, depths, conics, n_contrib = _CpuRasterize.apply(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmats,
        Ks,
        int(width),
        int(height),
        float(near),
        float(far),
        bool(use_depth),
        opts,
    )
    st = opts.st
    C, N = st.depths.shape
    dev = means.device
    tiles = {}
    if tile_meta:
        tiles = {
            "tiles_per_gauss": torch.from_numpy(np.diff(st.goff).reshape(C, N)).to(device=dev, dtype=torch.int32),
            "isect_ids": torch.from_numpy(st.sorted_keys).to(device=dev),
            "flatten_ids": torch.from_numpy(st.sorted_fid).to(device=dev),
            "isect_offsets": torch.from_numpy(st.tile_offsets[:-1].reshape(C, st.th, st.tw)).to(
                device=dev, dtype=torch.int32
            ),
        }
    meta = RasterMeta(
        backend="cpu",
        width=int(width),
        height=int(height),
        tile_size=TILE_SIZE,
        radii=radii,
        means2d=means2d,
        depths=depths,
        conics=conics,
        n_isects=int(st.sorted_fid.shape[0]),
        n_contrib=n_contrib,
        **tiles,
    )
    return feats, alphas, meta
