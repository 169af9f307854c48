"""Numba kernels of the ``cpu`` backend, part 2: binning the (Gaussian, tile) pairs in gsplat's order.

See ``cpu_kernels`` for the design notes; the layout of the sorted pairs is README section 6 of
``tests/fixtures/raster``. One pass computes every row's tile box, pair count and depth key; after one sort
of the keys, ``bin_pairs`` is a stable parallel counting sort by tile that writes gsplat's sorted keys,
flatten ids and offsets (and the backward's permutation) directly.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

_BLOCK = 256


@njit(cache=True, inline="always", error_model="numpy")
def _tile_range(pack, f, tile_size, tile_w, tile_h):
    """Tiles (x0, x1, y0, y1), ends exclusive, touched by the box of row f; empty when culled.

    float32 arithmetic, as gsplat computes the tile range: it decides ties on exact tile lines.
    """
    rx, ry = pack[f, 6], pack[f, 7]
    if rx <= 0 or ry <= 0:
        return 0, 0, 0, 0
    ts = np.float32(tile_size)
    mx, my = np.float32(pack[f, 0]) / ts, np.float32(pack[f, 1]) / ts
    ex, ey = np.float32(rx) / ts, np.float32(ry) / ts
    x0 = min(max(math.floor(mx - ex), 0), tile_w)
    x1 = min(max(math.ceil(mx + ex), 0), tile_w)
    y0 = min(max(math.floor(my - ey), 0), tile_h)
    y1 = min(max(math.ceil(my + ey), 0), tile_h)
    return x0, max(x0, x1), y0, max(y0, y1)


NO_KEY = np.iinfo(np.int64).max
BOX_BITS = 16  # a row's tile box packed as x0 | x1 << 16 | y0 << 32 | y1 << 48 (tile counts < 2^16 a side)
BOX_MASK = (1 << BOX_BITS) - 1


@njit(cache=True, inline="always", error_model="numpy")
def _box(x0, x1, y0, y1):
    """A tile box (x0, x1, y0, y1) packed into one int64."""
    return x0 | (x1 << BOX_BITS) | (y0 << 2 * BOX_BITS) | (y1 << 3 * BOX_BITS)


@njit(cache=True, inline="always", error_model="numpy")
def _unbox(box):
    """The tile box (x0, x1, y0, y1) of a packed int64."""
    return box & BOX_MASK, (box >> BOX_BITS) & BOX_MASK, (box >> 2 * BOX_BITS) & BOX_MASK, (box >> 3 * BOX_BITS) & BOX_MASK


@njit(parallel=True, cache=True, fastmath=False, error_model="numpy")
def tile_counts(pack, depths_flat, tile_size, tile_w, tile_h, gauss_offsets, row_info, row_keys):
    """Tile box of every (camera, Gaussian), the pair offsets, and the depth sort keys of the rows with pairs.

    Args:
        pack: per-row (mx, my, A, B, C, o, rx, ry) [C*N, 8]
        depths_flat: camera z of each flatten id [C*N]
        tile_size: tile edge in pixels
        tile_w: tiles per row
        tile_h: tiles per column
        gauss_offsets: output first pair of each row; entry 0 is 0, entry f+1 ends row f [C*N + 1] int64
        row_info: output (packed tile box, first pair) of each row, read in depth order by ``bin_pairs``
            [C*N, 2] int64
        row_keys: output sort keys, float32 depth bits << 32 | flatten id for rows with pairs and NO_KEY
            for the others: sorted, they order the rows by float32 depth, equal depths by flatten id, which is
            gsplat's order [C*N] int64
    """
    CN = pack.shape[0]
    gauss_offsets[0] = 0
    nblk = (CN + _BLOCK * 16 - 1) // (_BLOCK * 16)
    for blk in prange(nblk):
        one = np.empty(1, dtype=np.float32)
        bits = one.view(np.uint32)
        for f in range(blk * _BLOCK * 16, min(CN, (blk + 1) * _BLOCK * 16)):
            x0, x1, y0, y1 = _tile_range(pack, f, tile_size, tile_w, tile_h)
            n = (x1 - x0) * (y1 - y0)
            gauss_offsets[f + 1] = n
            row_info[f, 0] = _box(x0, x1, y0, y1)
            if n > 0:
                one[0] = np.float32(depths_flat[f])
                row_keys[f] = (np.int64(bits[0]) << 32) | f
            else:
                row_keys[f] = NO_KEY
    for f in range(CN):
        row_info[f, 1] = gauss_offsets[f]
        gauss_offsets[f + 1] += gauss_offsets[f]


@njit(parallel=True, cache=True, fastmath=False, error_model="numpy")
def bin_pairs(sorted_keys_rows, n_rows, row_info, N, tile_w, tile_h, key_bits, n_chunks, want_perm, want_keys,
              tile_offsets, perm, sorted_fid, sorted_keys):
    """Every (Gaussian, tile) pair in gsplat's sorted order: by camera, tile, float32 depth, flatten id.

    A stable parallel counting sort by global tile id (camera-major) of the pairs of the rows taken in depth
    order: the rows' records are gathered once in that order (the only random reads), each of ``n_chunks``
    consecutive runs of rows counts its pairs per tile, and then writes them from its own cursor per tile,
    so every tile's run comes out depth-sorted and equal depths keep flatten-id order, as gsplat's stable
    CUB radix sort of (camera | tile | depth) keys does. The result does not depend on ``n_chunks``.

    Args:
        sorted_keys_rows: ``tile_counts`` row keys, sorted ascending [C*N]
        n_rows: number of rows with pairs (the keys before the first NO_KEY)
        row_info: (packed tile box, first unsorted pair) of each flatten id, from ``tile_counts`` [C*N, 2]
        N: Gaussians per camera
        tile_w: tiles per row
        tile_h: tiles per column
        key_bits: b = bit_length(th·tw); keys are camera·2^(32+b) + tile·2^32 + bits32(depth)
        n_chunks: runs of rows sorted in parallel (≥ 1)
        want_perm: 1 to write ``perm`` (the backward needs it), 0 to leave it alone
        want_keys: 1 to write ``sorted_keys`` (gsplat's ``isect_ids``), 0 to leave it alone
        tile_offsets: output first sorted slot of each tile [C*th*tw + 1] int64
        perm: output unsorted pair index (flatten-id order, ``gauss_offsets``) of each sorted slot [M] int32
        sorted_fid: output flatten id of each sorted slot [M] int32
        sorted_keys: output gsplat's 64-bit key of each sorted slot [M] int64
    """
    n_tiles = tile_offsets.shape[0] - 1
    per_cam = tile_w * tile_h
    rec = np.empty((n_rows, 2), dtype=np.int64)
    nblk = (n_rows + _BLOCK * 16 - 1) // (_BLOCK * 16)
    for blk in prange(nblk):
        for r in range(blk * _BLOCK * 16, min(n_rows, (blk + 1) * _BLOCK * 16)):
            f = sorted_keys_rows[r] & 0xFFFFFFFF
            rec[r, 0] = row_info[f, 0]
            rec[r, 1] = row_info[f, 1]
    cursor = np.zeros((n_chunks, n_tiles), dtype=np.int64)
    step = (n_rows + n_chunks - 1) // n_chunks
    for q in prange(n_chunks):
        for r in range(q * step, min(n_rows, (q + 1) * step)):
            x0, x1, y0, y1 = _unbox(rec[r, 0])
            base = ((sorted_keys_rows[r] & 0xFFFFFFFF) // N) * per_cam
            for ty in range(y0, y1):
                for tx in range(x0, x1):
                    cursor[q, base + ty * tile_w + tx] += 1
    run = 0
    tile_offsets[0] = 0
    for t in range(n_tiles):
        for q in range(n_chunks):
            n = cursor[q, t]
            cursor[q, t] = run
            run += n
        tile_offsets[t + 1] = run
    for q in prange(n_chunks):
        for r in range(q * step, min(n_rows, (q + 1) * step)):
            key = sorted_keys_rows[r]
            f = key & 0xFFFFFFFF
            x0, x1, y0, y1 = _unbox(rec[r, 0])
            u = rec[r, 1]
            cam = f // N
            base = cam * per_cam
            head = (np.int64(cam) << (32 + key_bits)) | (key >> 32)
            for ty in range(y0, y1):
                for tx in range(x0, x1):
                    tl = ty * tile_w + tx
                    slot = cursor[q, base + tl]
                    cursor[q, base + tl] = slot + 1
                    sorted_fid[slot] = f
                    if want_perm:
                        perm[slot] = u
                    if want_keys:
                        sorted_keys[slot] = head | (np.int64(tl) << 32)
                    u += 1
