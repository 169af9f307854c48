"""Numba kernels of the ``cpu`` backend: compositing and its backward; the design notes of all of them.

The projection kernels live in ``cpu_projection``, the binning kernels in ``cpu_binning``; both are
re-exported here.

Why numba: it is already a dependency, compiles at first use with no toolchain on the user's machine,
caches the machine code on disk (``cache=True``), and its ``prange`` gives OpenMP/TBB/workqueue threads
with no extension build to ship per platform. A C++ extension would need a compiler at install time (or
wheels for every platform and torch ABI) for a speed-up we do not need: numba hands the same loops to
LLVM, which compiles (and, for the compositing lanes, vectorises) them as a C compiler would. ``fastmath``
stays off so that the skip/stop decisions are IEEE.

Projection and gradient arithmetic is float64; compositing (σ, alpha, transmittance, the accumulated
channels) is in the working dtype, as gsplat's kernel: float32 for float32 inputs, float64 for float64
inputs (each is its own compiled specialisation). The thresholds are gsplat's float32 constants.
Conventions and the math follow README sections 1-8 of ``tests/fixtures/raster``:

- projection: one Gaussian per iteration (blocks of 256 for per-thread scratch), every camera;
- binning: per-Gaussian tile boxes and the depth keys of the rows with pairs in one pass; one sort of those
  keys (float32 depth, flatten id); then a stable parallel counting sort of the pairs by global tile id
  (camera-major) that takes the rows in that order, so every tile's run comes out depth-sorted and equal
  depths keep flatten-id order, as gsplat's stable CUB radix sort of (camera | tile | depth) keys does;
- compositing: one tile per parallel iteration; Gaussians are walked in depth order and each one visits the
  rows of its box that still have live pixels, in each row the half tile rows its box reaches, as 8 masked
  lanes that LLVM vectorises (the float32 exponential of ``cpu_math`` keeps the loop free of calls). That is
  equivalent to gsplat's per-pixel walk, because the box holds every pixel where alpha ≥ 1/255 is possible
  and every pixel still sees the same Gaussians in the same order with the same tests; a tile ends when all
  its pixels stopped;
- backward: the same walk back to front (per row, only the chord of the ellipse σ ≤ ln(o·255), slightly
  widened, where alpha ≥ 1/255 is possible), per pixel from its last composited Gaussian, recovering the
  transmittance from the final one (T ← T / (1 − α)); gradients are written per (Gaussian, tile) pair, so
  threads never write the same slot, and then summed per Gaussian, deterministically.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from structsplat.render.cpu_binning import bin_pairs, tile_counts
from structsplat.render.cpu_math import exp_neg, int_to_slot, prefetch_row, slot_to_int
from structsplat.render.cpu_projection import project_backward, project_forward
from structsplat.render.meta import ALPHA_CAP, ALPHA_THRESHOLD, T_STOP, TILE_SIZE

__all__ = [
    "bin_pairs",
    "composite_backward",
    "composite_forward",
    "project_backward",
    "project_forward",
    "reduce_pairs",
    "tile_counts",
]


# ----------------------------------------------------------------------------------------------------
# compositing


@njit(cache=True, inline="always", error_model="numpy")
def _pixel_span(m, r, lo, hi):
    """Pixel indices [i0, i1) in [lo, hi) whose centre lies within m ± r."""
    i0 = max(lo, math.ceil(m - r - 0.5))
    i1 = min(hi, math.floor(m + r - 0.5) + 1)
    return i0, i1


@njit(cache=True, inline="always", error_model="numpy")
def _log_reach(o):
    """σ bound ln(o / (1/255)), slightly widened: pixels with σ above it have alpha < 1/255 for sure."""
    tau = math.log(o / ALPHA_THRESHOLD)
    return tau + 1e-9 * max(1.0, abs(tau))


@njit(cache=True, inline="always", error_model="numpy")
def _row_span(mx, dy, cA, cB, cC, tau, lo, hi):
    """Columns [j0, j1) in [lo, hi) of the pixels in row offset dy with σ ≤ tau (the exact ellipse chord).

    σ(dx) = ½(A·dx² + C·dy²) + B·dx·dy ≤ tau is a quadratic in dx = mx − (j + 0.5); A > 0 for a valid conic.
    The chord is widened by 1e-4 px; the compositing test itself still decides every pixel.
    """
    disc = cB * cB * dy * dy - cA * (cC * dy * dy - 2.0 * tau)
    if disc < 0.0:
        return lo, lo
    sq = math.sqrt(disc)
    dx_lo = (-cB * dy - sq) / cA - 1e-4
    dx_hi = (-cB * dy + sq) / cA + 1e-4
    j0 = max(lo, math.ceil(mx - 0.5 - dx_hi))
    j1 = min(hi, math.floor(mx - 0.5 - dx_lo) + 1)
    return j0, max(j0, j1)


# Per-tile compositing state of the forward: one block of _NQ working-dtype values per tile row, the 16
# lanes of each quantity contiguous, so that the lane loop reads and writes constant offsets from one base
# (LLVM vectorises it without run-time alias checks). The last composited slot and the count are integers
# kept in float slots (``cpu_math.int_to_slot``). Offsets are uint64 so numba emits no negative-index
# wraparound, which would make the accesses non-affine and stop the vectoriser.
_LANES = TILE_SIZE  # one lane per pixel of a tile row
# T, Σw, live flag, this Gaussian's w, last composited slot + 1, count, accumulated channels 0-3
_Q_T, _Q_ASUM, _Q_LIVE, _Q_W, _Q_LAST, _Q_CNT, _Q_ACC = (q * _LANES for q in range(7))
_NQ = 10 * _LANES
_HALF = _LANES // 2  # lanes of one call of the lane loop: 8 float32 lanes fill a 256-bit register
_AHEAD = 4  # pairs ahead whose Gaussian is prefetched (a pair's rows take longer than a cache miss)
_RECOUNT = 32  # pairs between recounts of the live pixels of a tile (stops are rare: at most 256 a tile)


@njit(cache=True, inline="always", error_model="numpy")
def _work_constants(like):
    """gsplat's compositing constants in the dtype of ``like``: (½, alpha cap, alpha threshold, 0, 1, T stop)."""
    cst = np.empty(6, dtype=like.dtype)
    cst[0] = 0.5
    cst[1] = ALPHA_CAP
    cst[2] = ALPHA_THRESHOLD
    cst[3] = 0.0
    cst[4] = 1.0
    cst[5] = T_STOP
    return cst


@njit(cache=True, inline="always", error_model="numpy")
def _sigma(half, cA, cB, dx, dy, cdy):
    """σ = ½(A·dx² + C·dy²) + B·dx·dy, with cdy = C·dy²: one expression, so forward and backward agree bitwise."""
    return half * (cA * dx * dx + cdy) + cB * dx * dy


@njit(cache=True, fastmath=False, error_model="numpy", inline="always")
def _composite_row(st, b, xl, mx, dy, cdy, cA, cB, o, f0, f1, f2, f3, kk, cst):
    """Composite one Gaussian into 8 pixels of one tile row (half a tile row), branch-free (masks).

    Per pixel this is gsplat's rule: σ = ½(A·dx² + C·dy²) + B·dx·dy in the working dtype, alpha =
    min(0.999, o·exp(−σ)); skipped when σ < 0, alpha < 1/255 or the pixel already stopped; the pixel stops
    (and this Gaussian is not composited) when T·(1 − alpha) ≤ 1e-4.

    Args:
        st: working-dtype tile state; this half row's first lane at offset b (uint64) [16 · _NQ]
        xl: x of the centre of the half row's first column, working dtype
        mx: mean x, working dtype
        dy: my − row centre y, working dtype
        cdy: C·dy², working dtype
        cA: conic A
        cB: conic B
        o: opacity
        f0: feature channel 0 (f1, f2, f3: channels 1-3; 0 where the features have fewer)
        kk: exclusive end slot to record for composited pixels, int32
        cst: working-dtype constants (½, alpha cap, alpha threshold, 0, 1, T stop) [6]
    """
    half = cst[0]
    cap = cst[1]
    thr = cst[2]
    zero = cst[3]
    one = cst[4]
    tstop = cst[5]
    k_slot = int_to_slot(kk, zero)
    for lane in range(np.uint64(_HALF)):
        dx = mx - (np.float32(lane) + xl)
        sigma = _sigma(half, cA, cB, dx, dy, cdy)
        alpha = min(cap, o * exp_neg(max(sigma, zero)))
        live = st[b + np.uint64(_Q_LIVE) + lane]
        ok = (sigma >= zero) & (alpha >= thr) & (live != zero)
        t_cur = st[b + np.uint64(_Q_T) + lane]
        t_next = t_cur * (one - alpha)
        stop = ok & (t_next <= tstop)
        comp = ok & (t_next > tstop)
        w = alpha * t_cur if comp else zero
        st[b + np.uint64(_Q_T) + lane] = t_next if comp else t_cur
        st[b + np.uint64(_Q_ASUM) + lane] += w
        st[b + np.uint64(_Q_LIVE) + lane] = zero if stop else live
        st[b + np.uint64(_Q_W) + lane] = w
        st[b + np.uint64(_Q_ACC) + lane] += w * f0
        st[b + np.uint64(_Q_ACC + _LANES) + lane] += w * f1
        st[b + np.uint64(_Q_ACC + 2 * _LANES) + lane] += w * f2
        st[b + np.uint64(_Q_ACC + 3 * _LANES) + lane] += w * f3
        st[b + np.uint64(_Q_LAST) + lane] = k_slot if comp else st[b + np.uint64(_Q_LAST) + lane]
        n = slot_to_int(st[b + np.uint64(_Q_CNT) + lane])
        st[b + np.uint64(_Q_CNT) + lane] = int_to_slot(n + 1 if comp else n, zero)


@njit(parallel=True, cache=True, fastmath=False, error_model="numpy")
def composite_forward(
    pack,
    colors,
    depths,
    use_depth,
    sorted_fid,
    tile_offsets,
    width,
    height,
    tile_w,
    tile_h,
    out_feat,
    out_alpha,
    out_t,
    out_last,
    out_count,
):
    """Front-to-back compositing of every tile (gsplat's alpha cap, skip and stop rules), 16-pixel tiles.

    One tile per parallel iteration; its Gaussians in depth order, each over the rows of its box that still
    have live pixels and, in each, the half tile rows its box reaches, 8 masked lanes each
    (``_composite_row``). Arithmetic is in the working dtype (float32 for float32 inputs, as gsplat's
    kernel; float64 for float64 inputs); a tile ends once all its pixels stopped (checked every
    ``_RECOUNT`` pairs; later pairs cannot change a stopped pixel).

    Args:
        pack: (mx, my, A, B, C, opacity, rx, ry) from ``project_forward`` [C*N, 8]
        colors: colour features [N, D]
        depths: camera z, the extra channel when ``use_depth`` [C*N]
        use_depth: 1 to composite camera z as a last channel
        sorted_fid: flatten id of each sorted pair [M]
        tile_offsets: first sorted slot of each tile [C*th*tw + 1]
        width: image width
        height: image height
        tile_w: tiles per row
        tile_h: tiles per column
        out_feat: output Σwᵢfᵢ [C, H, W, D + use_depth]
        out_alpha: output Σwᵢ, which equals 1 − T_final but keeps its precision where alpha is small [C, H, W]
        out_t: output final transmittance [C, H, W]
        out_last: output exclusive end (sorted slot) of each pixel's composited run [C, H, W] int32
        out_count: output composited Gaussians per pixel [C, H, W] int32
    """
    n_tiles = tile_offsets.shape[0] - 1
    N = colors.shape[0]
    D = colors.shape[1]
    DO = D + use_depth
    NX = max(DO - 4, 0)  # channels past the four of the lane loop
    per_cam = tile_w * tile_h
    cst = _work_constants(pack)
    for t in prange(n_tiles):
        half = cst[0]
        thr = cst[2]
        c = t // per_cam
        ty = (t - c * per_cam) // tile_w
        tx = t - c * per_cam - ty * tile_w
        x_lo = tx * _LANES
        y_lo = ty * _LANES
        pw = min(x_lo + _LANES, width) - x_lo
        ph = min(y_lo + _LANES, height) - y_lo
        s, e = tile_offsets[t], tile_offsets[t + 1]
        st = np.zeros(_LANES * _NQ, dtype=pack.dtype)
        accx = np.zeros(_LANES * max(NX, 1) * _LANES, dtype=pack.dtype)
        alive = np.zeros(_LANES, dtype=np.int64)
        for r in range(ph):
            for lane in range(_LANES):
                st[r * _NQ + _Q_T + lane] = 1.0
                st[r * _NQ + _Q_LIVE + lane] = 1.0 if lane < pw else 0.0
                st[r * _NQ + _Q_LAST + lane] = int_to_slot(np.int32(s), cst[3])
                st[r * _NQ + _Q_CNT + lane] = int_to_slot(np.int32(0), cst[3])
            alive[r] = pw
        feat = np.zeros(max(DO, 4), dtype=pack.dtype)
        xl = half + np.float32(x_lo)
        r_lo = 0
        r_hi = ph
        for k in range(s, e):
            if (k - s) % _RECOUNT == _RECOUNT - 1:
                for r in range(r_lo, r_hi):
                    n_live = 0
                    for lane in range(pw):
                        n_live += st[r * _NQ + _Q_LIVE + lane] != 0.0
                    alive[r] = n_live
                while r_lo < r_hi and alive[r_lo] == 0:
                    r_lo += 1
                while r_hi > r_lo and alive[r_hi - 1] == 0:
                    r_hi -= 1
                if r_lo >= r_hi:
                    break
            if k + _AHEAD < e:
                fa = sorted_fid[k + _AHEAD]
                prefetch_row(pack, fa)
                prefetch_row(colors, fa % N)
                prefetch_row(depths, fa)
            f = sorted_fid[k]
            o = pack[f, 5]
            if o < thr:
                continue
            my = pack[f, 1]
            ry = pack[f, 7]
            i0 = max(r_lo, math.ceil(my - ry - 0.5) - y_lo)
            i1 = min(r_hi, math.floor(my + ry - 0.5) + 1 - y_lo)
            if i0 >= i1:
                continue
            mx = pack[f, 0]
            rx = pack[f, 6]
            # the halves of the tile row that the box's columns reach (the box holds every pixel with alpha
            # ≥ 1/255, as it holds the rows)
            l_lo = max(0, math.ceil(mx - rx - 0.5) - x_lo) // _HALF
            l_hi = min(2, (math.floor(mx + rx - 0.5) + _HALF - x_lo) // _HALF)
            if l_lo >= l_hi:
                continue
            cA, cB, cC = pack[f, 2], pack[f, 3], pack[f, 4]
            g = f % N
            for ch in range(D):
                feat[ch] = colors[g, ch]
            if use_depth:
                feat[D] = depths[f]
            kk = np.int32(k + 1)
            for r in range(i0, i1):
                if alive[r] == 0:
                    continue
                dy = my - (half + np.float32(y_lo + r))
                cdy = cC * dy * dy
                for h in range(l_lo, l_hi):
                    _composite_row(st, np.uint64(r * _NQ + h * _HALF), xl + np.float32(h * _HALF), mx, dy, cdy,
                                   cA, cB, o, feat[0], feat[1], feat[2], feat[3], kk, cst)
                    for x in range(NX):
                        fx = feat[4 + x]
                        bx = (r * NX + x) * _LANES
                        for lane in range(h * _HALF, (h + 1) * _HALF):
                            accx[bx + lane] += st[r * _NQ + _Q_W + lane] * fx
        for r in range(ph):
            b = r * _NQ
            for lane in range(pw):
                i = y_lo + r
                j = x_lo + lane
                for ch in range(min(DO, 4)):
                    out_feat[c, i, j, ch] = st[b + _Q_ACC + ch * _LANES + lane]
                for x in range(NX):
                    out_feat[c, i, j, 4 + x] = accx[(r * NX + x) * _LANES + lane]
                out_alpha[c, i, j] = st[b + _Q_ASUM + lane]
                out_t[c, i, j] = st[b + _Q_T + lane]
                out_last[c, i, j] = slot_to_int(st[b + _Q_LAST + lane])
                out_count[c, i, j] = slot_to_int(st[b + _Q_CNT + lane])


@njit(parallel=True, cache=True, fastmath=False, error_model="numpy")
def composite_backward(
    pack,
    colors,
    depths,
    use_depth,
    sorted_fid,
    perm,
    tile_offsets,
    width,
    height,
    tile_w,
    tile_h,
    out_t,
    out_last,
    v_feat,
    v_alpha,
    g_pair,
):
    """Back-to-front gradient pass, per pair (Gaussian, tile), 16-pixel tiles; alpha = Σwᵢ = 1 − T_final.

    Args:
        pack: (mx, my, A, B, C, opacity, rx, ry) from ``project_forward`` [C*N, 8]
        colors: colour features [N, D]
        depths: camera z [C*N]
        use_depth: 1 when a depth channel was composited
        sorted_fid: flatten id of each sorted pair [M]
        perm: unsorted index of each sorted slot (where its gradient is written) [M]
        tile_offsets: first sorted slot of each tile [C*th*tw + 1]
        width: image width
        height: image height
        tile_w: tiles per row
        tile_h: tiles per column
        out_t: final transmittance from the forward [C, H, W]
        out_last: exclusive end of each pixel's composited run [C, H, W]
        v_feat: dL/d Σwᵢfᵢ [C, H, W, D + use_depth]
        v_alpha: dL/d alpha [C, H, W]
        g_pair: output per unsorted pair: dL/d (mx, my, A, B, C, opacity, features...) [M, 6 + D + use_depth]
    """
    n_tiles = tile_offsets.shape[0] - 1
    N = colors.shape[0]
    D = colors.shape[1]
    DO = D + use_depth
    per_cam = tile_w * tile_h
    cst = _work_constants(pack)
    for t in prange(n_tiles):
        half = cst[0]
        cap = cst[1]
        thr = cst[2]
        zero = cst[3]
        s, e = tile_offsets[t], tile_offsets[t + 1]
        if e == s:
            continue
        c = t // per_cam
        ty = (t - c * per_cam) // tile_w
        tx = t - c * per_cam - ty * tile_w
        x_lo = tx * _LANES
        y_lo = ty * _LANES
        x_hi = min(x_lo + _LANES, width)
        y_hi = min(y_lo + _LANES, height)
        pw = x_hi - x_lo
        npix = pw * (y_hi - y_lo)
        T = np.empty(npix)
        t_fin = np.empty(npix)
        last = np.empty(npix, dtype=np.int64)
        vf = np.empty((npix, DO))
        va = np.empty(npix)
        buf = np.zeros((npix, DO))
        feat = np.empty(DO)
        gf = np.empty(DO)
        k_end = s
        for i in range(y_lo, y_hi):
            for j in range(x_lo, x_hi):
                p = (i - y_lo) * pw + (j - x_lo)
                T[p] = out_t[c, i, j]
                t_fin[p] = out_t[c, i, j]
                last[p] = out_last[c, i, j]
                k_end = max(k_end, last[p])
                va[p] = v_alpha[c, i, j]
                for ch in range(DO):
                    vf[p, ch] = v_feat[c, i, j, ch]
        for k in range(k_end, e):
            g_pair[perm[k], :] = 0.0
        for k in range(k_end - 1, s - 1, -1):
            if k - _AHEAD >= s:
                fa = sorted_fid[k - _AHEAD]
                prefetch_row(pack, fa)
                prefetch_row(colors, fa % N)
                prefetch_row(depths, fa)
                prefetch_row(g_pair, perm[k - _AHEAD])
            f = sorted_fid[k]
            g = f % N
            mx, my = pack[f, 0], pack[f, 1]
            cA, cB, cC = pack[f, 2], pack[f, 3], pack[f, 4]
            o = pack[f, 5]
            for ch in range(D):
                feat[ch] = colors[g, ch]
            if use_depth:
                feat[D] = depths[f]
            tau = _log_reach(max(o, ALPHA_THRESHOLD))
            i0, i1 = _pixel_span(my, pack[f, 7], y_lo, y_hi)
            gmx = 0.0
            gmy = 0.0
            gA = 0.0
            gB = 0.0
            gC = 0.0
            go = 0.0
            gf[:] = 0.0
            for i in range(i0, i1):
                dy = my - (half + np.float32(i))
                cdy = cC * dy * dy
                j0, j1 = _row_span(mx, my - (i + 0.5), cA, cB, cC, tau, x_lo, x_hi)  # float64 chord
                for j in range(j0, j1):
                    p = (i - y_lo) * pw + (j - x_lo)
                    if k >= last[p]:
                        continue
                    dx = mx - (half + np.float32(j))
                    sigma = _sigma(half, cA, cB, dx, dy, cdy)
                    if sigma < zero:
                        continue
                    ex = exp_neg(sigma)
                    vis = o * ex
                    alpha = min(cap, vis)
                    if alpha < thr:
                        continue
                    ra = 1.0 / (1.0 - alpha)
                    T[p] *= ra
                    fac = alpha * T[p]
                    v_a = t_fin[p] * ra * va[p]
                    for ch in range(DO):
                        gf[ch] += fac * vf[p, ch]
                        v_a += (feat[ch] * T[p] - buf[p, ch] * ra) * vf[p, ch]
                        buf[p, ch] += feat[ch] * fac
                    if vis <= cap:
                        go += ex * v_a
                        v_sig = -vis * v_a
                        gmx += v_sig * (cA * dx + cB * dy)
                        gmy += v_sig * (cB * dx + cC * dy)
                        gA += 0.5 * v_sig * dx * dx
                        gB += v_sig * dx * dy
                        gC += 0.5 * v_sig * dy * dy
            u = perm[k]
            g_pair[u, 0] = gmx
            g_pair[u, 1] = gmy
            g_pair[u, 2] = gA
            g_pair[u, 3] = gB
            g_pair[u, 4] = gC
            g_pair[u, 5] = go
            for ch in range(DO):
                g_pair[u, 6 + ch] = gf[ch]


@njit(parallel=True, cache=True, fastmath=False, error_model="numpy")
def reduce_pairs(gauss_offsets, g_pair, v_sum):
    """Sum the per-pair gradients of each flatten id (its pairs are contiguous in the unsorted order).

    Args:
        gauss_offsets: first unsorted pair of each flatten id [C*N + 1]
        g_pair: per-pair gradients from ``composite_backward`` [M, K]
        v_sum: output per flatten id [C*N, K]
    """
    K = g_pair.shape[1]
    for f in prange(gauss_offsets.shape[0] - 1):
        for q in range(K):
            acc = 0.0
            for k in range(gauss_offsets[f], gauss_offsets[f + 1]):
                acc += g_pair[k, q]
            v_sum[f, q] = acc
