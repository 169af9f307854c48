"""3D Gaussian Splatting PLY files in the INRIA layout (the format every 3DGS viewer reads).

On disk (see ``docs/conventions.md``, "PLY on disk"), one ``vertex`` element, binary
little-endian float32, properties in this order::

    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 [f_rest_0 ... f_rest_{3K-1}] opacity
    scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3

- ``opacity`` is the **logit** of the activated opacity, ``scale_*`` the **natural log** of the
  linear scales, ``rot_*`` the quaternion in **w, x, y, z** order, ``nx ny nz`` zeros (unused,
  kept because INRIA's loader and many viewers expect them).
- ``f_dc = (rgb - 0.5) / C0`` with ``C0 = 0.28209479177387814``, so a viewer that evaluates the
  degree-0 spherical harmonic (``C0 * f_dc + 0.5``) shows our direct RGB colour.
- ``f_rest`` is channel-major: ``f_rest_{c*K + k} = sh_rest[n, k, c]`` (all K coefficients of R,
  then G, then B), where ``Gaussians.sh_rest`` is ``[N, K, 3]``.

Infinite logs and logits. An opacity of exactly 0 or 1, or a scale of exactly 0, has no finite
logit/log. Before the conversion opacities are clamped to ``[OPACITY_MIN, OPACITY_MAX]`` =
``[2**-126, 1 - 2**-24]`` (the smallest normal float32 and the largest float32 below 1) and
scales to ``>= SCALE_MIN = 2**-126``. Stored logits therefore lie in about ``[-87.34, 16.64]``
and logs are ``>= -87.34``: finite, and harmless for viewers that evaluate ``exp`` in single
precision. Read back, they give ``~1.2e-38`` and ``1 - 6e-8`` (or 1.0), i.e. 0 and 1 to float32
precision. Opacities outside [0, 1], negative scales and non-finite values are refused.

Round trips. The values on disk round-trip exactly (``read_ply_array`` returns the stored
float32 numbers bit for bit, and ``write_ply_array`` writes them back byte-identical). The
activated values do not, in general: logit/sigmoid and log/exp are computed in float64, but the
stored logit/log is rounded to float32, which perturbs it by up to half an ulp. That gives a
relative error in the opacity of about ``(1 - p)·|logit(p)|·2**-24`` (a few float32 ulps for
typical values) and in a scale of about ``|log s|·2**-24``. Means, quaternions and SH
coefficients are stored as they are; colours pass through ``(c - 0.5)/C0`` and back, which costs
at most a couple of ulps.

Why a hand-written writer. The header is a few lines of ASCII and the body is one contiguous
``[N, F]`` float32 array, so :func:`write_ply_array` writes the header and then the array's bytes
with one ``write`` call (no copy). That is as fast as writing can be (plyfile, given the same records,
ends in the same kind of call; ``ndarray.tofile`` would too, but on a full disk it raises an
``OSError`` with no errno, "N requested and M written"), needs no PLY library at write time, writes through the atomic
file object of :mod:`structsplat.runtime.atomic`, and fixes the exact bytes ourselves: little-endian
float32 on any host, the INRIA property order, our header comments. Reading has a fast path
(``np.fromfile`` after a header check, with a size check against truncation) for binary
little-endian files whose first element is ``vertex`` with scalar properties only (every 3DGS
file we know), and falls back to plyfile for anything else (ASCII, big-endian, list properties,
other elements first). ``bench/ply_write.py`` measures both; ``docs/benchmarks.md`` has figures.

All writes go through :mod:`structsplat.runtime.atomic`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from structsplat.runtime.atomic import atomic_write
from structsplat.types import Gaussians

__all__ = [
    "C0",
    "OPACITY_MIN",
    "OPACITY_MAX",
    "SCALE_MIN",
    "PlyFormatError",
    "ply_property_names",
    "ply_dtype",
    "rgb_to_f_dc",
    "f_dc_to_rgb",
    "opacity_to_logit",
    "logit_to_opacity",
    "gaussians_to_ply_array",
    "ply_array_to_gaussians",
    "write_ply_array",
    "read_ply_array",
    "write_ply",
    "read_ply",
]

C0 = 0.28209479177387814
OPACITY_MIN = float(np.finfo(np.float32).tiny)  # 2**-126
OPACITY_MAX = float(np.nextafter(np.float32(1.0), np.float32(0.0)))  # 1 - 2**-24
SCALE_MIN = float(np.finfo(np.float32).tiny)

DEFAULT_COMMENTS = (
    "structsplat 3DGS (INRIA layout): opacity=logit scale=log rot=wxyz f_dc=(rgb-0.5)/C0",
    "world: OpenCV axes, first source camera; units: model units (scale-free)",
)

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_REQUIRED = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")


class PlyFormatError(ValueError):
    """A PLY file that is not a readable 3DGS file; the message names the file and the problem."""


def ply_property_names(num_rest: int = 0) -> list[str]:
    """Property names of the INRIA layout, in file order.

    Args:
        num_rest: number of ``f_rest_*`` properties (3·K, 0 for DC only)
    """
    if num_rest < 0 or num_rest % 3:
        raise ValueError(f"num_rest must be a non-negative multiple of 3, got {num_rest}")
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(num_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def ply_dtype(num_rest: int = 0) -> np.dtype:
    """The numpy structured dtype of one vertex (all little-endian float32).

    Args:
        num_rest: number of ``f_rest_*`` properties (3·K)
    """
    return np.dtype([(name, "<f4") for name in ply_property_names(num_rest)])


def rgb_to_f_dc(rgb: np.ndarray) -> np.ndarray:
    """Degree-0 SH coefficients of RGB colours, ``(rgb - 0.5) / C0``, as float32.

    Args:
        rgb: linear RGB colours [..., 3]
    """
    return ((np.asarray(rgb, dtype=np.float64) - 0.5) / C0).astype(np.float32)


def f_dc_to_rgb(f_dc: np.ndarray) -> np.ndarray:
    """RGB colours of degree-0 SH coefficients, ``C0 * f_dc + 0.5``, as float32.

    Args:
        f_dc: degree-0 SH coefficients [..., 3]
    """
    return (np.asarray(f_dc, dtype=np.float64) * C0 + 0.5).astype(np.float32)


def opacity_to_logit(opacity: np.ndarray) -> np.ndarray:
    """Logits of opacities in [0, 1] (clamped to [OPACITY_MIN, OPACITY_MAX] first), as float32.

    Args:
        opacity: activated opacities [...]
    """
    p = np.clip(np.asarray(opacity, dtype=np.float64), OPACITY_MIN, OPACITY_MAX)
    return (np.log(p) - np.log1p(-p)).astype(np.float32)


def logit_to_opacity(logit: np.ndarray) -> np.ndarray:
    """Numerically stable sigmoid of logits, computed in float64, returned as float32.

    Args:
        logit: opacity logits [...]
    """
    x = np.asarray(logit, dtype=np.float64)
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e)).astype(np.float32)


def _to_numpy(t: torch.Tensor) -> np.ndarray:
    t = t.detach()
    if t.dtype != torch.float32:
        t = t.to(torch.float32)
    return t.cpu().numpy()


def _check_finite(name: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"Gaussians.{name} has {int(bad.sum())} non-finite values; refusing to write a PLY")


def gaussians_to_ply_array(gaussians: Gaussians) -> np.ndarray:
    """The on-disk records of a set of Gaussians (conversions and clamps as in the module doc).

    Args:
        gaussians: activated Gaussians, N of them, with or without ``sh_rest`` [N, K, 3]

    Returns:
        A structured array of dtype ``ply_dtype(3K)`` [N], backed by one C-contiguous
        ``[N, F]`` float32 buffer.
    """
    means = _to_numpy(gaussians.means)
    quats = _to_numpy(gaussians.quats)
    scales = _to_numpy(gaussians.scales)
    opacities = _to_numpy(gaussians.opacities)
    colors = _to_numpy(gaussians.colors)
    rest = None if gaussians.sh_rest is None else _to_numpy(gaussians.sh_rest)
    for name, a in (("means", means), ("quats", quats), ("scales", scales),
                    ("opacities", opacities), ("colors", colors), ("sh_rest", rest)):
        if a is not None:
            _check_finite(name, a)
    if ((opacities < 0) | (opacities > 1)).any():
        raise ValueError("Gaussians.opacities must lie in [0, 1] (activated, not logits)")
    if (scales < 0).any():
        raise ValueError("Gaussians.scales must be >= 0 (linear, not logs)")
    if len(quats) and (np.abs(quats).max(axis=1) == 0).any():
        raise ValueError("Gaussians.quats contains a zero quaternion")

    n = means.shape[0]
    k = 0 if rest is None else rest.shape[1]
    m = 3 * k
    out = np.empty((n, 17 + m), dtype="<f4")
    out[:, 0:3] = means
    out[:, 3:6] = 0.0
    out[:, 6:9] = rgb_to_f_dc(colors)
    if m:
        # [N, K, 3] -> [N, 3, K] -> [N, 3K]: channel-major, as INRIA stores it.
        out[:, 9:9 + m] = rest.transpose(0, 2, 1).reshape(n, m)
    out[:, 9 + m] = opacity_to_logit(opacities)
    out[:, 10 + m:13 + m] = np.log(np.maximum(scales.astype(np.float64), SCALE_MIN)).astype(np.float32)
    out[:, 13 + m:17 + m] = quats
    return out.view(ply_dtype(m)).reshape(n)


def _columns(arr: np.ndarray):
    """A function ``cols(names) -> float32 [N, len(names)]`` over structured records.

    When every field is little-endian float32 with no padding (all our files and INRIA's), the
    records are viewed as one ``[N, F]`` matrix and columns are sliced from it, which is much
    faster than gathering fields one by one.
    """
    names = list(arr.dtype.names)
    f = len(names)
    uniform = (all(arr.dtype.fields[n][0] == np.dtype("<f4") for n in names)
               and arr.dtype.itemsize == 4 * f and arr.flags.c_contiguous)
    if uniform:
        mat = arr.view("<f4").reshape(arr.shape[0], f)
        position = {n: i for i, n in enumerate(names)}

        def cols(wanted: Sequence[str]) -> np.ndarray:
            idx = [position[w] for w in wanted]
            if idx == list(range(idx[0], idx[0] + len(idx))):
                return mat[:, idx[0]:idx[0] + len(idx)]
            return mat[:, idx]
    else:
        def cols(wanted: Sequence[str]) -> np.ndarray:
            return np.stack([np.asarray(arr[w], dtype=np.float32) for w in wanted], axis=1)
    return cols


def _num_rest(names: Sequence[str], source: str) -> int:
    rest = [n for n in names if n.startswith("f_rest_")]
    expected = [f"f_rest_{i}" for i in range(len(rest))]
    if sorted(rest, key=lambda s: int(s[7:]) if s[7:].isdigit() else -1) != expected:
        raise PlyFormatError(f"{source}: f_rest_* properties are not numbered 0..{len(rest) - 1}")
    m = len(rest)
    if m % 3:
        raise PlyFormatError(f"{source}: {m} f_rest_* properties is not a multiple of 3")
    k1 = m // 3 + 1
    if round(k1**0.5) ** 2 != k1:
        raise PlyFormatError(f"{source}: {m} f_rest_* properties do not match any SH degree "
                             "(expected 0, 9, 24 or 45)")
    return m


def ply_array_to_gaussians(arr: np.ndarray, *, normalize_quats: bool = True,
                           source: str = "PLY") -> Gaussians:
    """Activated Gaussians from on-disk records (the inverse of :func:`gaussians_to_ply_array`).

    Args:
        arr: structured records with at least the INRIA properties, any numeric dtypes [N]
        normalize_quats: divide ``rot_*`` by its norm (other trainers store raw quaternions);
            a zero quaternion becomes the identity
        source: name used in error messages

    Returns:
        Gaussians on the CPU in float32, with ``sh_rest`` [N, K, 3] when the file has ``f_rest_*``.
    """
    names = arr.dtype.names or ()
    missing = [n for n in _REQUIRED if n not in names]
    if missing:
        raise PlyFormatError(f"{source}: vertex element lacks {', '.join(missing)} "
                             "(not a 3D Gaussian Splatting PLY?)")
    m = _num_rest(names, source)
    n = arr.shape[0]

    stack = _columns(arr)
    means = np.array(stack(["x", "y", "z"]), dtype=np.float32)  # a copy: no view into arr
    colors = f_dc_to_rgb(stack(["f_dc_0", "f_dc_1", "f_dc_2"]))
    opacities = logit_to_opacity(stack(["opacity"])[:, 0])
    scales = np.exp(stack(["scale_0", "scale_1", "scale_2"]).astype(np.float64)).astype(np.float32)
    quats = stack(["rot_0", "rot_1", "rot_2", "rot_3"])
    if normalize_quats:
        q64 = quats.astype(np.float64)
        norm = np.linalg.norm(q64, axis=1, keepdims=True)
        identity = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (n, 1))
        quats = np.where(norm > 0, q64 / np.where(norm > 0, norm, 1.0), identity).astype(np.float32)
    sh_rest = None
    if m:
        flat = stack([f"f_rest_{i}" for i in range(m)])
        sh_rest = torch.from_numpy(np.ascontiguousarray(flat.reshape(n, 3, m // 3).transpose(0, 2, 1)))
    return Gaussians(
        means=torch.from_numpy(means),
        quats=torch.from_numpy(np.ascontiguousarray(quats)),
        scales=torch.from_numpy(scales),
        opacities=torch.from_numpy(opacities),
        colors=torch.from_numpy(colors),
        sh_rest=sh_rest,
    )


def _header(arr: np.ndarray, comments: Sequence[str]) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0"]
    for c in comments:
        if "\n" in c or "\r" in c:
            raise ValueError("PLY comments must be single lines")
        lines.append(f"comment {c}")
    lines.append(f"element vertex {arr.shape[0]}")
    inverse = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int",
               "u4": "uint", "f4": "float", "f8": "double"}
    for name in arr.dtype.names:
        dt = arr.dtype.fields[name][0]
        if dt.shape or dt.kind not in "iuf" or dt.str[1:] not in inverse:
            raise ValueError(f"PLY property {name!r} has unsupported dtype {dt}")
        lines.append(f"property {inverse[dt.str[1:]]} {name}")
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply_array(path: str | os.PathLike[str], arr: np.ndarray,
                    comments: Sequence[str] = DEFAULT_COMMENTS) -> Path:
    """Write structured vertex records as a binary little-endian PLY, atomically.

    Args:
        path: output file
        arr: structured records with scalar numeric fields (e.g. from
            :func:`gaussians_to_ply_array` or :func:`read_ply_array`) [N]
        comments: header comment lines

    Returns:
        ``path`` as a ``Path``.
    """
    if arr.ndim != 1 or arr.dtype.names is None:
        raise ValueError("arr must be a 1-D structured array")
    le = arr.dtype.newbyteorder("<")
    body = np.ascontiguousarray(arr.astype(le, copy=False))
    header = _header(body, comments)
    with atomic_write(path, "wb") as f:
        f.write(header)
        f.write(body.view(np.uint8))  # a full disk raises OSError(ENOSPC) here
    return Path(path)


def _read_header(path: Path) -> tuple[list[str], int]:
    """The header lines (without the final ``end_header``) and the byte offset of the body."""
    lines: list[str] = []
    with open(path, "rb") as f:
        first = f.readline(16)
        if first.rstrip(b"\r\n") != b"ply":
            raise PlyFormatError(f"{path}: not a PLY file (no 'ply' magic line)")
        while True:
            raw = f.readline(4096)
            if not raw:
                raise PlyFormatError(f"{path}: header has no 'end_header' line")
            line = raw.decode("ascii", errors="replace").strip()
            if line == "end_header":
                return lines, f.tell()
            lines.append(line)


def _fast_dtype(lines: list[str]) -> tuple[np.dtype, int] | None:
    """dtype and count of a leading ``vertex`` element in a binary LE file, else None."""
    fmt = [ln for ln in lines if ln.startswith("format ")]
    if fmt != ["format binary_little_endian 1.0"]:
        return None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for ln in lines:
        parts = ln.split()
        if parts[0] == "element" and len(parts) == 3 and parts[2].isdigit():
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property":
            if not elements or len(parts) != 3 or parts[1] not in _PLY_TYPES:
                return None  # list property or property before any element
            elements[-1][2].append((parts[2], "<" + _PLY_TYPES[parts[1]]))
        elif parts[0] not in ("format", "comment", "obj_info"):
            return None
    if not elements or elements[0][0] != "vertex":
        return None
    _, count, props = elements[0]
    try:
        return np.dtype(props), count
    except (ValueError, TypeError):  # e.g. duplicate property names
        return None


def read_ply_array(path: str | os.PathLike[str]) -> np.ndarray:
    """The raw ``vertex`` records of a PLY file, exactly as stored.

    Args:
        path: a PLY file (any PLY format; binary little-endian is read without plyfile)

    Returns:
        A structured array with one field per vertex property, in file order [N].
    """
    path = Path(path)
    lines, offset = _read_header(path)
    fast = _fast_dtype(lines)
    if fast is not None:
        dtype, count = fast
        available = path.stat().st_size - offset
        if available < count * dtype.itemsize:
            raise PlyFormatError(f"{path}: truncated: header promises {count} vertices "
                                 f"({count * dtype.itemsize} bytes), the file holds {available} bytes")
        return np.fromfile(path, dtype=dtype, count=count, offset=offset)
    from plyfile import PlyData  # robust general reader for everything else

    try:
        ply = PlyData.read(str(path))
    except Exception as e:  # plyfile raises several types for malformed files
        raise PlyFormatError(f"{path}: cannot parse PLY: {e}") from e
    if "vertex" not in ply:
        raise PlyFormatError(f"{path}: no 'vertex' element")
    return np.asarray(ply["vertex"].data)


def write_ply(path: str | os.PathLike[str], gaussians: Gaussians,
              comments: Sequence[str] = DEFAULT_COMMENTS) -> Path:
    """Write Gaussians as an INRIA-layout 3DGS PLY, atomically.

    Args:
        path: output file (conventionally ``gaussians.ply``)
        gaussians: activated Gaussians [N]; ``sh_rest`` [N, K, 3] adds ``f_rest_*``
        comments: header comment lines (default: the parameterisation, axes and units)

    Returns:
        ``path`` as a ``Path``.
    """
    return write_ply_array(path, gaussians_to_ply_array(gaussians), comments)


def read_ply(path: str | os.PathLike[str], *, normalize_quats: bool = True) -> Gaussians:
    """Read a 3DGS PLY (ours, INRIA's, or any trainer's with the same properties).

    Property order does not matter and extra properties are ignored; ``f_rest_*`` of any SH
    degree are returned as ``sh_rest`` [N, K, 3].

    Args:
        path: a PLY file
        normalize_quats: normalise ``rot_*`` to unit length

    Returns:
        Activated Gaussians on the CPU, float32.
    """
    return ply_array_to_gaussians(read_ply_array(path), normalize_quats=normalize_quats,
                                  source=str(path))
