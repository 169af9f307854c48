"""One gzip member deflated in independent pieces on several threads (a plain ``gunzip`` reads it).

Each piece after the first is primed with the 32 KiB before it (``zdict``), ends on a sync flush
and may use its own zlib strategy; the CRC-32 runs beside the pieces. The bytes depend on the
piece size, not on the thread count. Why not ``gzip``/``zlib`` alone: they compress on one thread,
and SPZ's writer (``structsplat/formats/spz.py``) must write 2 M Gaussians in about a second on 2 cores.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["gzip_parallel", "worker_threads"]


def worker_threads(threads: int | None) -> int:
    """``threads`` when given, else the CPUs this process may use."""
    if threads is not None:
        return max(1, int(threads))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def gzip_parallel(data: bytes | bytearray | memoryview | np.ndarray, *, level: int = 1,
                  threads: int | None = None, chunk_size: int = 4 << 20,
                  strategies: Sequence[tuple[int, int]] | None = None) -> list[bytes]:
    """One gzip member of ``data``, deflated in independent pieces on several threads.

    Args:
        data: the bytes to compress
        level: zlib level 0-9
        threads: worker threads (default: the CPUs this process may use)
        chunk_size: at most this many bytes per piece (the output depends on it, not on ``threads``)
        strategies: ``(end, zlib strategy)`` pairs with increasing ends: the bytes before the
            first end use the first strategy and so on; pieces never straddle an end. Default:
            ``zlib.Z_DEFAULT_STRATEGY`` throughout.

    Returns:
        The member as a list of byte strings to write in order: gzip header (no name, mtime 0),
        the deflate pieces, the trailer (CRC-32 and length mod 2**32).
    """
    view = memoryview(data).cast("B")
    size = len(view)
    if chunk_size < 1:
        raise ValueError("chunk_size must be positive")
    segments = list(strategies) if strategies else [(size, zlib.Z_DEFAULT_STRATEGY)]
    if any(b[0] < a[0] for a, b in zip(segments, segments[1:], strict=False)) or segments[-1][0] != size:
        raise ValueError("strategies must have increasing ends, the last one the size of the data")
    pieces_at: list[tuple[int, int, int]] = []  # (start, end, strategy)
    lo = 0
    for end, strategy in segments:
        for start in range(lo, end, chunk_size):
            pieces_at.append((start, min(start + chunk_size, end), strategy))
        lo = end
    if not pieces_at:
        pieces_at = [(0, 0, zlib.Z_DEFAULT_STRATEGY)]
    window = 32768

    def deflate(i: int) -> bytes:
        lo, hi, strategy = pieces_at[i]
        last = i == len(pieces_at) - 1
        if lo:  # prime with the window before the piece: references may reach back into it
            comp = zlib.compressobj(level, zlib.DEFLATED, -15, 9, strategy, zdict=view[max(0, lo - window):lo])
        else:
            comp = zlib.compressobj(level, zlib.DEFLATED, -15, 9, strategy)
        return comp.compress(view[lo:hi]) + comp.flush(zlib.Z_FINISH if last else zlib.Z_SYNC_FLUSH)

    workers = min(worker_threads(threads), len(pieces_at))
    if workers == 1:
        crc = zlib.crc32(view)
        pieces = [deflate(i) for i in range(len(pieces_at))]
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            crc_future = pool.submit(zlib.crc32, view)
            pieces = list(pool.map(deflate, range(len(pieces_at))))
            crc = crc_future.result()
    head = b"\x1f\x8b\x08\x00" + b"\x00\x00\x00\x00" + b"\x00\xff"  # deflate, no flags, mtime 0, OS unknown
    tail = struct.pack("<II", crc & 0xFFFFFFFF, size & 0xFFFFFFFF)
    return [head, *pieces, tail]
