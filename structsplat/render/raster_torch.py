"""Tile binning and front-to-back compositing in plain differentiable PyTorch (the reference backend).

The steps follow README sections 6-7 of ``tests/fixtures/raster``: every visible Gaussian is paired with the
16×16 tiles its box touches, the pairs are sorted by (camera, tile, float32 depth) with a stable sort, and
each
pixel walks its tile's run front to back with gsplat's alpha cap (0.999), skip (alpha < 1/255) and stop
(T·(1 − alpha) ≤ 1e-4, exclusive) rules.

Memory stays bounded on big scenes: tiles are processed in groups, and a long tile run in segments, so that no
[tiles, 256, run] tensor exceeds ``chunk_elems`` elements; the transmittance is carried from one segment to
the
next. When gradients are needed every (group, segment) is wrapped in activation checkpointing, so backward
keeps only the gathered inputs of each piece and recomputes the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.checkpoint import checkpoint

from structsplat.render.meta import ALPHA_CAP, ALPHA_THRESHOLD, T_STOP, TILE_SIZE


@dataclass
class TileBins:
    """Sorted (Gaussian, tile) pairs in gsplat's layout.

    Args:
        tiles_per_gauss: tiles touched by each Gaussian [C, N] int32
        isect_ids: sorted keys camera·2^(32+b) + tile·2^32 + bits32(depth) [M] int64
        flatten_ids: camera·N + gaussian of each sorted key [M] int64
        isect_offsets: start of each tile's run [C, th, tw] int64
        tile_width: tiles per row (tw)
        tile_height: tiles per column (th)
    """

    tiles_per_gauss: torch.Tensor
    isect_ids: torch.Tensor
    flatten_ids: torch.Tensor
    isect_offsets: torch.Tensor
    tile_width: int
    tile_height: int

    @property
    def n_isects(self) -> int:
        return int(self.flatten_ids.numel())


def float32_bits(x: torch.Tensor) -> torch.Tensor:
    """IEEE-754 float32 bit patterns as non-negative int64.

    Args:
        x: values, any float dtype (rounded to float32 first) [...]

    Returns:
        bit patterns read as unsigned 32-bit integers [...] int64
    """
    return x.detach().to(torch.float32).contiguous().view(torch.int32).to(torch.int64) & 0xFFFFFFFF


def intersect_tiles(
    means2d: torch.Tensor,
    radii: torch.Tensor,
    depths: torch.Tensor,
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
) -> TileBins:
    """Pair visible Gaussians with the tiles their boxes touch and sort the pairs (gsplat's keys).

    Args:
        means2d: projected means in pixels [C, N, 2]
        radii: box half-extents, 0 when culled [C, N, 2]
        depths: camera-space z [C, N]
        width: image width in pixels
        height: image height in pixels
        tile_size: tile edge in pixels

    Returns:
        the sorted pairs and the tile offsets
    """
    C, N = depths.shape
    dev = depths.device
    tw = (width + tile_size - 1) // tile_size
    th = (height + tile_size - 1) // tile_size
    with torch.no_grad():
        m = means2d.detach().to(torch.float32)
        r = radii.to(torch.float32)
        vis = (radii > 0).all(dim=-1)
        x0 = torch.floor(m[..., 0] / tile_size - r[..., 0] / tile_size).clamp(0, tw).to(torch.int64)
        x1 = torch.ceil(m[..., 0] / tile_size + r[..., 0] / tile_size).clamp(0, tw).to(torch.int64)
        y0 = torch.floor(m[..., 1] / tile_size - r[..., 1] / tile_size).clamp(0, th).to(torch.int64)
        y1 = torch.ceil(m[..., 1] / tile_size + r[..., 1] / tile_size).clamp(0, th).to(torch.int64)
        ntx = (x1 - x0).clamp_min(0)
        nty = (y1 - y0).clamp_min(0)
        counts = torch.where(vis, ntx * nty, torch.zeros_like(ntx))
        flat_counts = counts.reshape(-1)
        fids = torch.repeat_interleave(torch.arange(C * N, device=dev), flat_counts)
        starts = torch.cumsum(flat_counts, 0) - flat_counts
        local = torch.arange(fids.numel(), device=dev) - starts[fids]
        ntx_f = ntx.reshape(-1)[fids]
        tx = x0.reshape(-1)[fids] + local % ntx_f.clamp_min(1)
        ty = y0.reshape(-1)[fids] + local // ntx_f.clamp_min(1)
        cam = fids // N
        b = (tw * th).bit_length()
        keys = (cam << (32 + b)) | ((ty * tw + tx) << 32) | float32_bits(depths.reshape(-1)[fids])
        isect_ids, order = torch.sort(keys, stable=True)
        flatten_ids = fids[order]
        tile_global = cam[order] * (tw * th) + (isect_ids >> 32) - (cam[order] << b)
        offsets = torch.searchsorted(tile_global, torch.arange(C * th * tw, device=dev))
    return TileBins(
        tiles_per_gauss=counts.to(torch.int32),
        isect_ids=isect_ids,
        flatten_ids=flatten_ids,
        isect_offsets=offsets.reshape(C, th, tw),
        tile_width=tw,
        tile_height=th,
    )


def _composite_piece(
    px: torch.Tensor,
    py: torch.Tensor,
    valid: torch.Tensor,
    mean2d: torch.Tensor,
    conic: torch.Tensor,
    opac: torch.Tensor,
    feat: torch.Tensor,
    t_in: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Composite one segment of the depth-sorted runs of a group of tiles.

    Args:
        px: pixel-centre x of each tile pixel [G, P]
        py: pixel-centre y of each tile pixel [G, P]
        valid: whether each run slot holds a pair [G, L]
        mean2d: projected means of the run [G, L, 2]
        conic: conics of the run [G, L, 3]
        opac: opacities of the run [G, L]
        feat: features to composite [G, L, D]
        t_in: transmittance entering the segment [G, P]

    Returns:
        (features, weight sum, transmittance leaving, composited count) [G, P, D], [G, P], [G, P], [G, P]
    """
    dx = mean2d[:, None, :, 0] - px[:, :, None]
    dy = mean2d[:, None, :, 1] - py[:, :, None]
    a, b, c = conic[:, None, :, 0], conic[:, None, :, 1], conic[:, None, :, 2]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp_max(opac[:, None, :] * torch.exp(-sigma), ALPHA_CAP)
    keep = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD) & valid[:, None, :]
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    # Sequential product T, (1-α0), (1-α1), ...: the same order as the kernels' running transmittance.
    trans = torch.cumprod(torch.cat([t_in[..., None], 1.0 - alpha], dim=-1), dim=-1)
    t_excl, t_incl = trans[..., :-1], trans[..., 1:]
    included = keep & (t_incl > T_STOP)
    w = torch.where(included, alpha * t_excl, torch.zeros_like(alpha))
    out = torch.bmm(w, feat)
    return out, w.sum(-1), t_incl[..., -1], included.sum(-1)


def composite_tiles(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    bins: TileBins,
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
    chunk_elems: int = 1 << 22,
    radii: torch.Tensor | None = None,
    block: int = 8,
    prune_min_run: int = 128,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Front-to-back compositing of every tile's sorted run.

    With ``radii``, each tile is split into blocks of ``block``×``block`` pixels and every block walks only
    the
    pairs whose radius box contains one of its pixel centres (in order). The pairs left out can only be
    skipped there (alpha < 1/255 outside the box), so the same pairs are composited with the same weights;
    only the summation order of the weighted sums changes (float rounding).

    Args:
        means2d: projected means in pixels [C, N, 2]
        conics: (A, B, C) conics [C, N, 3]
        opacities: activated opacities [N]
        features: per-camera features to composite (colours, and camera z as a last channel) [C, N, D]
        bins: the sorted pairs from ``intersect_tiles``
        width: image width in pixels
        height: image height in pixels
        tile_size: tile edge in pixels
        chunk_elems: bound on the elements of one [tiles, pixels, run] intermediate
        radii: box half-extents used for the tiles, enables the per-block pruning [C, N, 2]
        block: pixel block edge (divides ``tile_size``)
        prune_min_run: prune only groups whose longest run has at least this many pairs (it costs a sort)

    Returns:
        (features Σwᵢfᵢ, alpha Σwᵢ, composited count) [C, H, W, D], [C, H, W, 1], [C, H, W] int32
    """
    C, N, D = features.shape
    dev, dt = means2d.device, means2d.dtype
    tw, th = bins.tile_width, bins.tile_height
    n_tiles = C * th * tw
    P = tile_size * tile_size
    offsets = bins.isect_offsets.reshape(-1)
    ends = torch.cat([offsets[1:], offsets.new_tensor([bins.n_isects])])
    lengths = (ends - offsets).tolist()
    starts = offsets.tolist()
    flat_ids = bins.flatten_ids
    gauss_ids = flat_ids % N
    m2 = means2d.reshape(C * N, 2)
    co = conics.reshape(C * N, 3)
    ft = features.reshape(C * N, D)
    if radii is None or tile_size % block:
        block = tile_size
    nb = (tile_size // block) ** 2
    PB = block * block
    rr = None if radii is None else radii.reshape(C * N, 2).to(dt)
    # tile-local pixel index of each (block, pixel-in-block) slot, and its inverse
    b_idx = torch.arange(nb * PB, device=dev)
    blk, inb = b_idx // PB, b_idx % PB
    per_row = tile_size // block
    loc_y = (blk // per_row) * block + inb // block
    loc_x = (blk % per_row) * block + inb % block
    to_tile = torch.argsort(loc_y * tile_size + loc_x)
    need_grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (means2d, conics, opacities, features)
    )

    out_tiles, alpha_tiles, count_tiles, tile_index = [], [], [], []
    t = 0
    while t < n_tiles:
        if lengths[t] == 0:
            t += 1
            continue
        group = [t]
        longest = lengths[t]
        t += 1
        while (
            t < n_tiles and lengths[t] > 0 and (len(group) + 1) * P * max(longest, lengths[t]) <= chunk_elems
        ):
            longest = max(longest, lengths[t])
            group.append(t)
            t += 1
        G = len(group)
        g_idx = torch.tensor(group, device=dev)
        g_start = torch.tensor([starts[i] for i in group], device=dev)
        g_len = torch.tensor([lengths[i] for i in group], device=dev)
        tile_y = (g_idx % (th * tw)) // tw
        tile_x = g_idx % tw
        # pixel centres of every (tile, block, pixel) [G, nb, PB]
        px = (tile_x[:, None] * tile_size + loc_x[None]).to(dt).reshape(G, nb, PB) + 0.5
        py = (tile_y[:, None] * tile_size + loc_y[None]).to(dt).reshape(G, nb, PB) + 0.5
        slot = torch.arange(longest, device=dev)
        valid = slot[None] < g_len[:, None]
        pos = torch.where(valid, g_start[:, None] + slot[None], torch.zeros_like(valid, dtype=torch.int64))
        valid = valid[:, None, :].expand(G, nb, longest)
        pos = pos[:, None, :].expand(G, nb, longest)
        if nb > 1 and longest >= prune_min_run:
            with torch.no_grad():
                fid = flat_ids[pos[:, 0]]
                m, r = m2[fid].detach(), rr[fid]
                lo_x, hi_x = px.amin(-1, keepdim=True), px.amax(-1, keepdim=True)
                lo_y, hi_y = py.amin(-1, keepdim=True), py.amax(-1, keepdim=True)
                hit = (
                    (m[:, None, :, 0] + r[:, None, :, 0] >= lo_x)
                    & (m[:, None, :, 0] - r[:, None, :, 0] <= hi_x)
                    & (m[:, None, :, 1] + r[:, None, :, 1] >= lo_y)
                    & (m[:, None, :, 1] - r[:, None, :, 1] <= hi_y)
                )
                keep = valid & hit
                n_keep = keep.sum(-1)
                longest_b = max(1, int(n_keep.max()))
                order = torch.argsort((~keep).to(torch.int8), dim=-1, stable=True)[..., :longest_b]
                pos = pos.gather(-1, order)
                valid = torch.arange(longest_b, device=dev) < n_keep[..., None]
        pos, valid = pos.reshape(G * nb, -1), valid.reshape(G * nb, -1)
        px, py = px.reshape(G * nb, PB), py.reshape(G * nb, PB)
        run = pos.shape[1]
        seg_max = max(1, chunk_elems // (G * P))
        t_run = torch.ones(G * nb, PB, device=dev, dtype=dt)
        acc_f, acc_a, acc_n = 0, 0, 0
        for s0 in range(0, run, seg_max):
            s1 = min(run, s0 + seg_max)
            p_seg, v_seg = pos[:, s0:s1], valid[:, s0:s1]
            fid = flat_ids[p_seg]
            args = (px, py, v_seg, m2[fid], co[fid], opacities[gauss_ids[p_seg]], ft[fid], t_run)
            if need_grad:
                f, a, t_run, n = checkpoint(_composite_piece, *args, use_reentrant=False)
            else:
                f, a, t_run, n = _composite_piece(*args)
            acc_f, acc_a, acc_n = acc_f + f, acc_a + a, acc_n + n
            if bool((t_run <= T_STOP).all()):
                break
        out_tiles.append(acc_f.reshape(G, nb * PB, D)[:, to_tile])
        alpha_tiles.append(acc_a.reshape(G, nb * PB)[:, to_tile])
        count_tiles.append(acc_n.reshape(G, nb * PB)[:, to_tile])
        tile_index.append(g_idx)

    full_f = torch.zeros(n_tiles, P, D, device=dev, dtype=dt)
    full_a = torch.zeros(n_tiles, P, device=dev, dtype=dt)
    full_n = torch.zeros(n_tiles, P, device=dev, dtype=torch.int64)
    if tile_index:
        idx = torch.cat(tile_index)
        full_f = full_f.index_copy(0, idx, torch.cat(out_tiles))
        full_a = full_a.index_copy(0, idx, torch.cat(alpha_tiles))
        full_n = full_n.index_copy(0, idx, torch.cat(count_tiles))
    elif need_grad:
        # nothing reaches the image: keep the (zero) outputs attached to the inputs, so backward works
        anchor = sum(t.sum() for t in (means2d, conics, opacities, features) if t.requires_grad)
        zero = torch.where(torch.zeros((), dtype=torch.bool, device=dev), anchor, torch.zeros((), dtype=dt))
        full_f, full_a = full_f + zero, full_a + zero

    def to_image(x: torch.Tensor) -> torch.Tensor:
        x = x.reshape(C, th, tw, tile_size, tile_size, -1).permute(0, 1, 3, 2, 4, 5)
        return x.reshape(C, th * tile_size, tw * tile_size, -1)[:, :height, :width]

    return to_image(full_f), to_image(full_a), to_image(full_n)[..., 0].to(torch.int32)
