"""Niantic's SPZ format (compressed 3D Gaussian splats), written and read by our own numpy code.

Written from the public description of the format in ``github.com/nianticlabs/spz`` (README,
"File Format"); ``tests/formats/test_spz.py`` checks it against PlayCanvas
``@playcanvas/splat-transform``'s JavaScript reader, Niantic's own C++ loader (compiled to
WebAssembly, npm ``@adobe/spz``) and Niantic's encoder. We write **version 3**: the newest
version that is a single gzip stream and that Niantic's current library (which writes version 4,
ZSTD streams, and still reads 1-3) and splat-transform (reads 2-4) both accept; it stores
rotations as "smallest three" (version 2 stored x, y, z of the quaternion in 8 bits each, a
step 5.6x coarser).

The file is one gzip member holding a 16-byte header and six attribute blocks, each for all
points in order (all little-endian)::

    u32 magic 0x5053474e ("NGSP")  u32 version (3)  u32 numPoints
    u8 shDegree  u8 fractionalBits  u8 flags  u8 reserved (0)
    positions  N x 3 x int24   round(x * 2**fractionalBits), two's complement
    alphas     N x u8          round(opacity * 255)
    colours    N x 3 x u8      round(f_dc * 0.15 * 255 + 127.5),  f_dc = (rgb - 0.5) / C0
    scales     N x 3 x u8      round((log(scale) + 10) * 16)
    rotations  N x u32         smallest three: bits 30-31 index of the largest |component| of
                               (x, y, z, w), sign-flipped so it is positive; then the other three
                               in index order, 10 bits each from bit 29 down (sign bit, then a
                               9-bit magnitude round(511 * |c| / sqrt(1/2)))
    sh         N x 3K x u8     round(c * 128 + 128) to a multiple of 2**(8 - bits), clamped to
                               0..255; coefficient-major, colour channel fastest

Every value is clamped to 0..255 (or the int24 range) after rounding. Choices (all readers
decode the same bytes whatever the writer chose):

- **Colours**: the SH DC coefficient exactly as :func:`structsplat.formats.ply.rgb_to_f_dc` stores it
  in ``gaussians.ply`` (our colours are linear RGB, shown by viewers as ``C0 * f_dc + 0.5``),
  so the PLY and the SPZ show the same colour. SPZ's colour scale 0.15 covers f_dc in
  [-3.33, 3.33], i.e. rgb in [-0.440, 1.440].
- **Positions**: ``fractionalBits`` is the largest value in [0, 30] for which every coordinate
  still fits the signed 24-bit range: ``floor(log2((2**23 - 1) / max|x|))``, lowered by one
  where rounding would overflow (30 for an empty scene or one at the origin; 30 keeps the
  ``1 << fractionalBits`` of 32-bit readers valid). The step is then about ``max|x| / 2**23``,
  the precision float32 has at the largest coordinate. A scene whose largest coordinate
  exceeds ``2**23 - 1`` model units cannot be stored and is refused. ``fractional_bits=``
  forces a value (Niantic's own writer always uses 12).
- **flags**: 0. Bit 0 means "trained with mip-splatting antialiasing" (a viewer then renders
  with the antialiased rasteriser and its opacity compensation); our Gaussians come from a
  classic, non-antialiased 3DGS rasteriser (``docs/conventions.md``, "Rendering"), so it is off.
- **Axes**: stored as they are (OpenCV axes of the first source camera, as in the PLY), which
  is what Niantic's library does with its default ``CoordinateSystem::UNSPECIFIED`` and what
  splat-transform reads and writes; the README's "RUB by default" is the conversion the library
  makes for callers that name their coordinate system. A viewer shows the PLY and the SPZ alike.
- **SH**: 5 bits for degree 1 and 4 bits for higher degrees (Niantic's and splat-transform's
  defaults), rounded once to the nearest kept level (Niantic rounds to 8 bits first, then to
  the bucket, which can add half an 8-bit step). SH degree 0-4 as in the scene (degree 4 is
  valid SPZ, but splat-transform reads only up to 3).
- **Empty scenes** are written (numPoints 0) and read back by :func:`read_spz`; Niantic's
  loader refuses files without points.

Quantisation bounds, i.e. what :func:`read_spz` returns against what was written (tested in
``tests/formats/test_spz.py``, with splat-transform's and Niantic's decoding held to the same bounds):

========== ===========================================================================
position   ``|dx| <= 2**-(fractionalBits + 1)`` per coordinate (exact rounding)
opacity    ``<= 0.5 / 255`` (opacities are stored activated, after the sigmoid)
colour     ``|d rgb| <= C0 * 0.5 / (0.15 * 255) = 0.00369`` for rgb in [-0.440, 1.440],
           clamped outside
scale      ``|d log s| <= 1/32`` (half the 1/16 step) for log s in [-10, 5.9375]
           (s in [4.5e-5, 379]), clamped outside
rotation   angle between the rotations ``<= 0.28`` degrees (first order: each stored
           component is within ``h = sqrt(1/2) / 1022``, the derived one within ``sqrt(3)|e|``
           of it since it is the largest, so ``|q - q'| <= 2 sqrt(3) h`` and the angle
           ``<= 4 sqrt(3) h`` rad)
SH rest    ``<= 1/32`` (degree 1) and ``<= 1/16`` (degrees 2-4) for coefficients in [-1, 1],
           clamped outside (the largest level is 127/128)
========== ===========================================================================

Speed. Encoding is a handful of vectorised numpy passes over blocks of 65 536 rows (small enough
to stay in the cache), on several threads (numpy releases the GIL); the gzip stream is compressed in
independent 4 MiB pieces on several threads (zlib releases the GIL) and joined into one
ordinary gzip member, as ``pigz`` does: each piece but the last ends with a sync flush (a
byte-aligned, non-final deflate block), each piece is primed with the 32 KiB before it, and
the CRC-32 of the whole is computed alongside. The bytes do not depend on the thread count.
zlib level 1; positions, rotations and SH use the ``Z_RLE`` strategy (Huffman coding and runs:
string matches find almost nothing in them; on 2.13 M Gaussians it is 1.7-3x faster and as small,
or 11 % smaller at SH degree 3), alphas, colours and scales the default one (its matches shrink
the near-constant scales of real scenes 3x). Level 6 with the default strategy throughout gave
files 0.5 % smaller at SH 0 for 1.4x the time, and larger ones than this at SH 3 for 7x the time.
``bench/spz_write.py`` measures it; ``docs/benchmarks.md`` has the figures.

All writes go through :mod:`structsplat.runtime.atomic`.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from structsplat.formats.gzip_parallel import gzip_parallel, worker_threads
from structsplat.formats.ply import f_dc_to_rgb, rgb_to_f_dc
from structsplat.runtime.atomic import atomic_write
from structsplat.types import Gaussians

__all__ = [
    "SPZ_MAGIC",
    "SPZ_VERSION",
    "COLOR_SCALE",
    "FLAG_ANTIALIASED",
    "MAX_FRACTIONAL_BITS",
    "SpzFormatError",
    "SpzHeader",
    "fractional_bits_for",
    "encode_spz",
    "decode_spz",
    "gzip_parallel",
    "block_strategies",
    "write_spz",
    "read_spz",
    "read_spz_header",
    "gunzip_spz",
]

SPZ_MAGIC = 0x5053474E
SPZ_VERSION = 3
COLOR_SCALE = 0.15
FLAG_ANTIALIASED = 0x1
MAX_FRACTIONAL_BITS = 30
SH1_BITS = 5
SH_REST_BITS = 4
MAX_SH_DEGREE = 4
HEADER_SIZE = 16
CHUNK_SIZE = 4 << 20
ROWS_PER_TASK = 1 << 16
_INT24_MAX = (1 << 23) - 1
_SQRT1_2 = math.sqrt(0.5)
_HEADER = struct.Struct("<IIIBBBB")
# For each index of the largest component, the indices of the other three, in order.
_OTHERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]], dtype=np.intp)


class SpzFormatError(ValueError):
    """A file that is not a readable SPZ file; the message names the file and the problem."""


@dataclass(frozen=True)
class SpzHeader:
    """The 16-byte SPZ header.

    Args:
        version: format version (we write 3, read 2 and 3)
        num_points: number of Gaussians
        sh_degree: SH degree 0-4
        fractional_bits: fractional bits of the 24-bit fixed-point positions
        flags: bit 0 antialiased (mip-splatting), bit 1 extensions (version 4 only)
    """

    version: int
    num_points: int
    sh_degree: int
    fractional_bits: int
    flags: int = 0

    @property
    def antialiased(self) -> bool:
        """Whether the scene was trained for antialiased (mip-splatting) rendering."""
        return bool(self.flags & FLAG_ANTIALIASED)

    def payload_size(self) -> int:
        """Bytes of the six attribute blocks that follow the header."""
        rot = 3 if self.version == 2 else 4
        per_point = 9 + 1 + 3 + 3 + rot + 3 * ((self.sh_degree + 1) ** 2 - 1)
        return self.num_points * per_point


def fractional_bits_for(means: np.ndarray | torch.Tensor) -> int:
    """The fractional bits of our rule: the most for which every coordinate fits 24 bits.

    Args:
        means: positions [N, 3]

    Returns:
        ``min(30, floor(log2((2**23 - 1) / max|x|)))``, lowered while ``round(max|x| * 2**bits)``
        would exceed ``2**23 - 1``; 30 when there are no points or all are at the origin.

    Raises:
        ValueError: when the largest coordinate exceeds ``2**23 - 1`` (does not fit even with 0).
    """
    if isinstance(means, torch.Tensor):
        means = means.detach().cpu().numpy()
    a = np.asarray(means)
    m = float(np.abs(a).max()) if a.size else 0.0
    if not math.isfinite(m):
        raise ValueError("positions must be finite")
    if m == 0.0:
        return MAX_FRACTIONAL_BITS
    bits = min(MAX_FRACTIONAL_BITS, math.floor(math.log2(_INT24_MAX / m)))
    while bits >= 0 and np.rint(m * 2.0**bits) > _INT24_MAX:
        bits -= 1
    if bits < 0:
        raise ValueError(f"the largest coordinate, {m:g}, exceeds SPZ's 24-bit range "
                         f"(at most {_INT24_MAX} model units from the origin)")
    return bits


def _numpy(t: torch.Tensor) -> np.ndarray:
    t = t.detach()
    if t.dtype != torch.float32:
        t = t.to(torch.float32)
    return t.cpu().numpy()


def _check(gaussians: Gaussians) -> dict[str, np.ndarray]:
    arrays = {"means": _numpy(gaussians.means), "quats": _numpy(gaussians.quats),
              "scales": _numpy(gaussians.scales), "opacities": _numpy(gaussians.opacities),
              "colors": _numpy(gaussians.colors)}
    if gaussians.sh_rest is not None and gaussians.sh_rest.shape[1]:
        arrays["sh_rest"] = _numpy(gaussians.sh_rest)
    for name, a in arrays.items():
        if np.isfinite(a).all():
            continue
        bad = int((~np.isfinite(a)).sum())
        if bad:
            raise ValueError(f"Gaussians.{name} has {bad} non-finite values; refusing to write an SPZ")
    op, sc = arrays["opacities"], arrays["scales"]
    if op.size and (op.min() < 0 or op.max() > 1):
        raise ValueError("Gaussians.opacities must lie in [0, 1] (activated, not logits)")
    if sc.size and sc.min() < 0:
        raise ValueError("Gaussians.scales must be >= 0 (linear, not logs)")
    return arrays  # zero quaternions are refused by _pack_rotations


def _u8(x: np.ndarray, out: np.ndarray) -> None:
    """Round float32 ``x`` to the nearest integer, clamp to 0..255, store into uint8 ``out``."""
    np.rint(x, out=x)
    np.clip(x, 0.0, 255.0, out=x)
    out[...] = x.reshape(out.shape)


def _pack_rotations(quats_wxyz: np.ndarray) -> np.ndarray:
    """Smallest-three packing of quaternions (w, x, y, z) [N, 4] (any norm but 0) -> uint32 [N].

    Works on the four components as separate rows (column passes over [N, 4] are several
    times slower in numpy).
    """
    q = np.ascontiguousarray(quats_wxyz[:, [1, 2, 3, 0]].T, dtype=np.float32)  # SPZ order x, y, z, w [4, N]
    mags = np.abs(q)
    largest = np.zeros(q.shape[1], dtype=np.uint32)
    best = mags[0].copy()
    for i in (1, 2, 3):  # the first of equal magnitudes wins, as in Niantic's writer
        bigger = mags[i] > best
        largest[bigger] = i
        np.maximum(best, mags[i], out=best)
    del mags
    # One factor per point: normalisation, the sign that makes the largest component positive,
    # and the 9-bit scale of the smallest three (each at most sqrt(1/2) in magnitude).
    norm = np.sqrt(np.einsum("ij,ij->j", q, q))
    if norm.size and norm.min() == 0:
        raise ValueError("Gaussians.quats contains a zero quaternion")
    flip = np.zeros(q.shape[1], dtype=bool)
    for i in range(4):
        flip |= (largest == i) & (q[i] < 0)
    factor = np.float32(511.0 / _SQRT1_2) / norm
    factor[flip] *= -1
    packed = largest << 30
    for j in range(3):  # slot j holds component j when j < largest, else component j + 1
        v = np.where(largest > j, q[j], q[j + 1])
        v *= factor
        field = np.minimum(np.floor(np.abs(v) + np.float32(0.5)), np.float32(511.0)).astype(np.uint32)
        field |= (v < 0).astype(np.uint32) << 9
        packed |= field << (20 - 10 * j)
    return packed


def _unpack_rotations(packed: np.ndarray) -> np.ndarray:
    """uint32 [N] smallest-three -> unit quaternions (w, x, y, z) float32 [N, 4]."""
    packed = packed.astype(np.uint32)
    largest = (packed >> 30).astype(np.intp)
    fields = np.stack([(packed >> 20) & 0x3FF, (packed >> 10) & 0x3FF, packed & 0x3FF], axis=1)
    small = (fields & 0x1FF).astype(np.float64) * (_SQRT1_2 / 511.0)
    small = np.where(fields & 0x200, -small, small)
    q = np.empty((len(packed), 4), dtype=np.float64)
    np.put_along_axis(q, _OTHERS[largest], small, axis=1)
    big = np.sqrt(np.maximum(0.0, 1.0 - (small * small).sum(axis=1)))
    np.put_along_axis(q, largest[:, None], big[:, None], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q[:, [3, 0, 1, 2]].astype(np.float32)


def _unpack_rotations_v2(b: np.ndarray) -> np.ndarray:
    """Version 2: x, y, z as uint8 [N, 3] (w >= 0 derived) -> (w, x, y, z) float32 [N, 4]."""
    xyz = b.astype(np.float64) / 127.5 - 1.0
    w = np.sqrt(np.maximum(0.0, 1.0 - (xyz * xyz).sum(axis=1)))
    q = np.concatenate([w[:, None], xyz], axis=1)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    return (q / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def encode_spz(gaussians: Gaussians, *, fractional_bits: int | None = None, sh1_bits: int = SH1_BITS,
               sh_rest_bits: int = SH_REST_BITS, antialiased: bool = False, threads: int | None = None
               ) -> tuple[SpzHeader, np.ndarray]:
    """The uncompressed SPZ stream (header and attribute blocks) of a set of Gaussians.

    Args:
        gaussians: activated Gaussians [N], SH degree 0-4
        fractional_bits: fixed-point fractional bits (default: :func:`fractional_bits_for`)
        sh1_bits: bits kept for degree-1 SH coefficients (1-8)
        sh_rest_bits: bits kept for degree-2+ SH coefficients (1-8)
        antialiased: set the antialiased flag (only for mip-splatting scenes)
        threads: worker threads over blocks of rows (default: the CPUs this process may use)

    Returns:
        The header and the stream as uint8 [16 + payload].
    """
    a = _check(gaussians)
    n = len(a["means"])
    if n > np.iinfo(np.int32).max:
        raise ValueError(f"{n} Gaussians: SPZ readers hold at most {np.iinfo(np.int32).max}")
    degree = gaussians.sh_degree
    if degree > MAX_SH_DEGREE:
        raise ValueError(f"SH degree {degree}: SPZ stores degrees 0-{MAX_SH_DEGREE}")
    for name, bits in (("sh1_bits", sh1_bits), ("sh_rest_bits", sh_rest_bits)):
        if not 1 <= bits <= 8:
            raise ValueError(f"{name} must be 1-8, got {bits}")
    if fractional_bits is None:
        fractional_bits = fractional_bits_for(a["means"])
    elif not 0 <= fractional_bits <= MAX_FRACTIONAL_BITS:
        raise ValueError(f"fractional_bits must be 0-{MAX_FRACTIONAL_BITS}, got {fractional_bits}")
    elif n and np.rint(float(np.abs(a["means"]).max()) * 2.0**fractional_bits) > _INT24_MAX:
        raise ValueError(f"fractional_bits={fractional_bits}: the positions do not fit 24 bits "
                         f"(at most {fractional_bits_for(a['means'])} fit)")
    header = SpzHeader(SPZ_VERSION, n, degree, fractional_bits, FLAG_ANTIALIASED if antialiased else 0)
    k = (degree + 1) ** 2 - 1
    buf = np.empty(HEADER_SIZE + header.payload_size(), dtype=np.uint8)
    buf[:HEADER_SIZE] = np.frombuffer(_HEADER.pack(SPZ_MAGIC, header.version, n, degree, fractional_bits,
                                                   header.flags, 0), dtype=np.uint8)
    off = HEADER_SIZE
    sizes = (("positions", 9), ("alphas", 1), ("colors", 3), ("scales", 3), ("rotations", 4), ("sh", 3 * k))
    block = {}
    for name, per in sizes:
        block[name] = buf[off:off + n * per].reshape(n, per)
        off += n * per

    def rows(lo: int, hi: int) -> None:
        _encode_rows({name: arr[lo:hi] for name, arr in a.items()}, {name: v[lo:hi] for name, v in block.items()},
                     fractional_bits, k, sh1_bits, sh_rest_bits)

    ranges = [(lo, min(lo + ROWS_PER_TASK, n)) for lo in range(0, n, ROWS_PER_TASK)]
    workers = min(worker_threads(threads), len(ranges))
    if workers <= 1:
        for lo, hi in ranges:
            rows(lo, hi)
    else:  # numpy releases the GIL in its loops; blocks of rows also stay in the cache
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for f in [pool.submit(rows, lo, hi) for lo, hi in ranges]:
                f.result()
    return header, buf


def _encode_rows(a: dict[str, np.ndarray], block: dict[str, np.ndarray], fractional_bits: int, k: int,
                 sh1_bits: int, sh_rest_bits: int) -> None:
    """Quantise some rows of the (checked) attributes ``a`` into the matching rows of ``block``."""
    n = len(a["means"])
    fixed = np.rint(np.multiply(a["means"], 2.0**fractional_bits, dtype=np.float64)).astype("<i4")
    block["positions"].reshape(n, 3, 3)[...] = fixed.view(np.uint8).reshape(n, 3, 4)[:, :, :3]
    _u8(a["opacities"] * np.float32(255.0), block["alphas"])
    f_dc = rgb_to_f_dc(a["colors"])  # exactly the f_dc of gaussians.ply
    _u8(f_dc * np.float32(COLOR_SCALE * 255.0) + np.float32(127.5), block["colors"])
    log_s = np.log(np.maximum(a["scales"], np.float32(np.finfo(np.float32).tiny)))
    _u8((log_s + np.float32(10.0)) * np.float32(16.0), block["scales"])
    block["rotations"][...] = _pack_rotations(a["quats"]).astype("<u4").view(np.uint8).reshape(n, 4)
    if k:
        src = a["sh_rest"].reshape(n, 3 * k)  # [N, K*3], colour channel fastest
        for lo, hi, bits in ((0, min(9, 3 * k), sh1_bits), (9, 3 * k, sh_rest_bits)):
            if hi > lo:  # nearest multiple of the step of round(c * 128 + 128), in 0..255
                step = 1 << (8 - bits)
                levels = np.multiply(src[:, lo:hi], np.float32(128.0 / step))
                np.rint(levels, out=levels)
                np.clip(levels, -128 // step, 128 // step, out=levels)
                levels *= np.float32(step)
                levels += np.float32(128.0)
                np.minimum(levels, np.float32(255.0), out=levels)
                block["sh"][:, lo:hi] = levels


def decode_spz(stream: bytes | bytearray | memoryview | np.ndarray, *, source: str = "SPZ"
               ) -> tuple[SpzHeader, Gaussians]:
    """Gaussians from an uncompressed SPZ stream of version 2 or 3.

    Args:
        stream: the gunzipped bytes (header and attribute blocks)
        source: name used in error messages

    Returns:
        The header and activated Gaussians on the CPU, float32 (``sh_rest`` [N, K, 3] when the
        degree is above 0).
    """
    raw = np.frombuffer(stream, dtype=np.uint8) if not isinstance(stream, np.ndarray) else stream.reshape(-1)
    if raw.size < HEADER_SIZE:
        raise SpzFormatError(f"{source}: {raw.size} bytes is too short for an SPZ header")
    magic, version, n, degree, bits, flags, _ = _HEADER.unpack(raw[:HEADER_SIZE].tobytes())
    if magic != SPZ_MAGIC:
        raise SpzFormatError(f"{source}: not an SPZ file (magic {magic:#010x}, expected {SPZ_MAGIC:#010x})")
    if version not in (2, 3):
        raise SpzFormatError(f"{source}: SPZ version {version} is not read here (versions 2 and 3 are)")
    if degree > MAX_SH_DEGREE:
        raise SpzFormatError(f"{source}: SH degree {degree} (SPZ has 0-{MAX_SH_DEGREE})")
    if bits > MAX_FRACTIONAL_BITS:
        raise SpzFormatError(f"{source}: {bits} fractional bits (at most {MAX_FRACTIONAL_BITS} are valid)")
    header = SpzHeader(version, n, degree, bits, flags)
    need = HEADER_SIZE + header.payload_size()
    if raw.size < need:
        raise SpzFormatError(f"{source}: truncated: the header promises {n} Gaussians of SH degree {degree} "
                             f"({need} bytes uncompressed), the stream holds {raw.size}")
    k = (degree + 1) ** 2 - 1
    off = HEADER_SIZE
    block = {}
    for name, per in (("positions", 9), ("alphas", 1), ("colors", 3), ("scales", 3),
                      ("rotations", 3 if version == 2 else 4), ("sh", 3 * k)):
        block[name] = raw[off:off + n * per].reshape(n, per)
        off += n * per

    p = block["positions"].reshape(n, 3, 3).astype(np.int32)
    fixed = p[..., 0] | (p[..., 1] << 8) | (p[..., 2] << 16)
    fixed = (fixed ^ 0x800000) - 0x800000  # sign-extend 24 -> 32 bits
    means = (fixed.astype(np.float64) / 2.0**bits).astype(np.float32)
    opacities = (block["alphas"][:, 0].astype(np.float64) / 255.0).astype(np.float32)
    f_dc = (block["colors"].astype(np.float64) / 255.0 - 0.5) / COLOR_SCALE
    colors = f_dc_to_rgb(f_dc)
    scales = np.exp(block["scales"].astype(np.float64) / 16.0 - 10.0).astype(np.float32)
    if version == 2:
        quats = _unpack_rotations_v2(block["rotations"])
    else:
        quats = _unpack_rotations(np.ascontiguousarray(block["rotations"]).view("<u4")[:, 0])
    sh_rest = None
    if k:
        sh = (block["sh"].astype(np.float32) - np.float32(128.0)) / np.float32(128.0)
        sh_rest = torch.from_numpy(np.ascontiguousarray(sh.reshape(n, k, 3)))
    return header, Gaussians(means=torch.from_numpy(means), quats=torch.from_numpy(quats),
                             scales=torch.from_numpy(scales), opacities=torch.from_numpy(opacities),
                             colors=torch.from_numpy(colors), sh_rest=sh_rest)


def block_strategies(header: SpzHeader) -> list[tuple[int, int]]:
    """The zlib strategy of each part of an uncompressed SPZ stream (see the module doc, "Speed").

    Header and positions, and rotations and SH: ``Z_RLE`` (Huffman coding plus runs; string
    matches find almost nothing in them, and it is 2-3x faster). Alphas, colours and scales:
    the default strategy, whose matches shrink the near-constant scales of real scenes.
    """
    positions_end = HEADER_SIZE + 9 * header.num_points
    scales_end = positions_end + 7 * header.num_points  # alphas 1, colours 3, scales 3 bytes each
    return [(positions_end, zlib.Z_RLE), (scales_end, zlib.Z_DEFAULT_STRATEGY),
            (HEADER_SIZE + header.payload_size(), zlib.Z_RLE)]


def write_spz(path: str | os.PathLike[str], gaussians: Gaussians, *, fractional_bits: int | None = None,
              sh1_bits: int = SH1_BITS, sh_rest_bits: int = SH_REST_BITS, level: int = 1,
              threads: int | None = None, chunk_size: int = CHUNK_SIZE) -> Path:
    """Write Gaussians as an SPZ file (version 3, gzip), atomically.

    Args:
        path: output file (conventionally ``scene.spz``)
        gaussians: activated Gaussians [N]; SH degree from ``sh_rest`` (0-4)
        fractional_bits: fixed-point fractional bits (default: our rule, see the module doc)
        sh1_bits: bits kept for degree-1 SH coefficients (1-8)
        sh_rest_bits: bits kept for degree-2+ SH coefficients (1-8)
        level: zlib compression level (1: see the module doc, "Speed")
        threads: encoding and compression threads (default: the CPUs this process may use)
        chunk_size: bytes per independently compressed piece

    Returns:
        ``path`` as a ``Path``.
    """
    header, stream = encode_spz(gaussians, fractional_bits=fractional_bits, sh1_bits=sh1_bits,
                                sh_rest_bits=sh_rest_bits, threads=threads)
    parts = gzip_parallel(stream, level=level, threads=threads, chunk_size=chunk_size,
                          strategies=block_strategies(header))
    with atomic_write(path, "wb") as f:
        for part in parts:
            f.write(part)
    return Path(path)


def _gunzip(path: Path) -> bytes:
    return gunzip_spz(path.read_bytes(), source=str(path))


def gunzip_spz(data: bytes, *, source: str = "SPZ") -> bytes:
    """The uncompressed stream of an SPZ file's bytes (one or several gzip members).

    Args:
        data: the file's bytes
        source: name used in error messages
    """
    if data[:2] != b"\x1f\x8b":
        if data[:4] == b"NGSP":
            raise SpzFormatError(f"{source}: SPZ version 4 (ZSTD streams) is not read here; versions 2 and 3 "
                                 "(gzip) are")
        raise SpzFormatError(f"{source}: not an SPZ file (no gzip stream)")
    out = []
    while data:  # gzip allows several members one after the other
        d = zlib.decompressobj(wbits=31)
        try:
            out.append(d.decompress(data))
        except zlib.error as exc:
            raise SpzFormatError(f"{source}: corrupt gzip stream ({exc})") from None
        if not d.eof:
            raise SpzFormatError(f"{source}: truncated gzip stream")
        data = d.unused_data.lstrip(b"\x00")
    return b"".join(out)


def read_spz_header(path: str | os.PathLike[str]) -> SpzHeader:
    """The header of an SPZ file (version 2 or 3).

    Args:
        path: an SPZ file
    """
    path = Path(path)
    d = zlib.decompressobj(wbits=31)
    got = b""
    with open(path, "rb") as f:
        chunk = f.read(65536)
        if chunk[:2] != b"\x1f\x8b":
            raise SpzFormatError(f"{path}: not a gzip-compressed SPZ file (versions 2 and 3 are read here)")
        while len(got) < HEADER_SIZE and chunk:
            try:
                got += d.decompress(chunk, HEADER_SIZE - len(got))
            except zlib.error as exc:
                raise SpzFormatError(f"{path}: corrupt gzip stream ({exc})") from None
            chunk = d.unconsumed_tail or f.read(65536)
    if len(got) < HEADER_SIZE:
        raise SpzFormatError(f"{path}: truncated before the end of the SPZ header")
    magic, version, n, degree, bits, flags, _ = _HEADER.unpack(got[:HEADER_SIZE])
    if magic != SPZ_MAGIC:
        raise SpzFormatError(f"{path}: not an SPZ file (magic {magic:#010x})")
    return SpzHeader(version, n, degree, bits, flags)


def read_spz(path: str | os.PathLike[str]) -> Gaussians:
    """Read an SPZ file of version 2 or 3 (ours, Niantic's legacy files, splat-transform's v3).

    Args:
        path: an SPZ file

    Returns:
        Activated Gaussians on the CPU, float32, with ``sh_rest`` [N, K, 3] when the SH degree
        is above 0.
    """
    path = Path(path)
    return decode_spz(_gunzip(path), source=str(path))[1]

