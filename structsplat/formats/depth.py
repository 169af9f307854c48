"""Depth maps on disk: float32 ``.npy``, 16-bit PNG with a scale, and a colour preview.

Depth is the camera-space z (not the ray length) in model units, which are scale-free
(``docs/conventions.md``, "Depth"). A reconstruction writes, per view ``NAME``:

- ``depth/NAME.npy``: the exact float32 depth map [H, W] (``np.save`` format).
- ``depth/NAME.png``: 16-bit grey, ``depth = value * scale``; value 0 means invalid (no depth,
  non-finite, or <= 0). The scale is chosen per image so that the largest finite positive depth
  maps to 65535, and it is returned so the caller records it (``cameras.json`` holds it as
  ``depth_png_scale``). The quantisation error is at most ``scale / 2``; a valid depth never
  becomes 0 (values that would round to 0 are stored as 1).
- ``depth/NAME_preview.png`` (optional): 8-bit RGB, the turbo colormap between a near and a far
  depth taken from robust percentiles of the valid depths; near is red, far is blue, invalid
  pixels are black.

Every writer is atomic (:mod:`structsplat.runtime.atomic`). Arrays may be numpy arrays or torch tensors.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np
import torch

from structsplat.runtime.atomic import write_bytes_atomic

__all__ = [
    "PNG_MAX",
    "DepthFileError",
    "depth_png_scale",
    "encode_depth_png16",
    "decode_depth_png16",
    "write_depth_npy",
    "read_depth_npy",
    "write_depth_png16",
    "read_depth_png16",
    "robust_near_far",
    "colorize_depth",
    "write_depth_preview",
    "write_depth_maps",
]

PNG_MAX = 65535


class DepthFileError(ValueError):
    """A depth file that cannot be read as a depth map; the message names the file."""


def _as_depth(depth: np.ndarray | torch.Tensor) -> np.ndarray:
    """A float32 [H, W] numpy array from a numpy array or tensor ([1, H, W] is squeezed)."""
    if isinstance(depth, torch.Tensor):
        depth = depth.detach().to("cpu", torch.float32).numpy()
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise ValueError(f"depth must be [H, W] (or [1, H, W]), got shape {d.shape}")
    return d


def _valid(d: np.ndarray) -> np.ndarray:
    return np.isfinite(d) & (d > 0)


def depth_png_scale(depth: np.ndarray | torch.Tensor) -> float:
    """The PNG scale for a depth map: max finite positive depth / 65535 (1.0 if none is valid).

    Args:
        depth: depth map [H, W]
    """
    d = _as_depth(depth)
    valid = _valid(d)
    if not valid.any():
        return 1.0
    return float(np.float64(d[valid].max()) / PNG_MAX)


def encode_depth_png16(depth: np.ndarray | torch.Tensor,
                       scale: float | None = None) -> tuple[np.ndarray, float]:
    """Quantise a depth map to uint16 values with ``depth ≈ value * scale``.

    Args:
        depth: depth map [H, W]
        scale: depth units per PNG step (default :func:`depth_png_scale`); depths above
            ``65535 * scale`` are clipped to 65535

    Returns:
        The uint16 image [H, W] (0 = invalid) and the scale used.
    """
    d = _as_depth(depth)
    if scale is None:
        scale = depth_png_scale(d)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"depth PNG scale must be finite and > 0, got {scale}")
    valid = _valid(d)
    q = np.zeros(d.shape, dtype=np.uint16)
    steps = np.rint(d[valid].astype(np.float64) / scale)
    q[valid] = np.clip(steps, 1, PNG_MAX).astype(np.uint16)
    return q, float(scale)


def decode_depth_png16(values: np.ndarray, scale: float, invalid: float = float("nan")) -> np.ndarray:
    """Depth from uint16 PNG values: ``value * scale``, and ``invalid`` where the value is 0.

    Args:
        values: PNG values [H, W]
        scale: the scale recorded when the PNG was written
        invalid: depth returned for value 0 (NaN by default; 0.0 to keep the PNG's own convention)

    Returns:
        float32 depth [H, W].
    """
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"depth PNG scale must be finite and > 0, got {scale}")
    v = np.asarray(values)
    out = (v.astype(np.float64) * scale).astype(np.float32)
    out[v == 0] = invalid
    return out


def write_depth_npy(path: str | os.PathLike[str], depth: np.ndarray | torch.Tensor) -> Path:
    """Write a float32 depth map as ``.npy``, atomically.

    Args:
        path: output file (``.npy``)
        depth: depth map in model units [H, W]
    """
    buf = io.BytesIO()
    np.save(buf, _as_depth(depth), allow_pickle=False)
    return write_bytes_atomic(path, buf.getbuffer())


def read_depth_npy(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a depth map written by :func:`write_depth_npy`.

    Args:
        path: a ``.npy`` file holding a 2-D float array

    Returns:
        float32 depth [H, W].
    """
    try:
        d = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise DepthFileError(f"{path}: not a .npy depth map: {e}") from e
    if d.ndim != 2 or d.dtype.kind != "f":
        raise DepthFileError(f"{path}: expected a 2-D float array, got {d.dtype} {d.shape}")
    return d.astype(np.float32, copy=False)


def write_depth_png16(path: str | os.PathLike[str], depth: np.ndarray | torch.Tensor,
                      scale: float | None = None) -> float:
    """Write a 16-bit PNG depth map, atomically, and return its scale.

    Args:
        path: output file (``.png``)
        depth: depth map in model units [H, W]
        scale: depth units per PNG step (default: from the max finite depth)

    Returns:
        The scale: ``depth = png_value * scale``; record it next to the file.
    """
    q, scale = encode_depth_png16(depth, scale)
    ok, data = cv2.imencode(".png", q)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode the depth PNG for {path}")
    write_bytes_atomic(path, data.tobytes())
    return scale


def read_depth_png16(path: str | os.PathLike[str], scale: float,
                     invalid: float = float("nan")) -> np.ndarray:
    """Read a 16-bit depth PNG back to float32 depth.

    Args:
        path: a PNG written by :func:`write_depth_png16`
        scale: its recorded scale
        invalid: depth for value 0 (NaN by default)

    Returns:
        float32 depth [H, W].
    """
    values = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if values is None:
        raise DepthFileError(f"{path}: cannot be read as an image")
    if values.dtype != np.uint16 or values.ndim != 2:
        raise DepthFileError(f"{path}: expected a single-channel 16-bit PNG, got {values.dtype} "
                             f"with shape {values.shape}")
    return decode_depth_png16(values, scale, invalid)


def robust_near_far(depth: np.ndarray | torch.Tensor,
                    percentiles: tuple[float, float] = (2.0, 98.0)) -> tuple[float, float]:
    """Near and far depths for display: percentiles of the valid depths.

    Args:
        depth: depth map [H, W]
        percentiles: lower and upper percentile, in [0, 100]

    Returns:
        ``(near, far)`` with ``near < far`` (widened by a tiny amount for constant depth;
        ``(0, 1)`` when no depth is valid).
    """
    d = _as_depth(depth)
    v = d[_valid(d)]
    if v.size == 0:
        return 0.0, 1.0
    near, far = (float(x) for x in np.percentile(v.astype(np.float64), percentiles))
    if not far > near:
        pad = max(abs(near) * 1e-6, 1e-12)
        near, far = near - pad, far + pad
    return near, far


def colorize_depth(depth: np.ndarray | torch.Tensor, near: float | None = None,
                   far: float | None = None) -> np.ndarray:
    """Turbo-colourised depth: near is red, far is blue, invalid is black.

    Args:
        depth: depth map [H, W]
        near: depth shown at the red end (default: 2nd percentile of the valid depths)
        far: depth shown at the blue end (default: 98th percentile)

    Returns:
        uint8 RGB image [H, W, 3].
    """
    d = _as_depth(depth)
    if near is None or far is None:
        auto_near, auto_far = robust_near_far(d)
        near = auto_near if near is None else near
        far = auto_far if far is None else far
    if not far > near:
        raise ValueError(f"far ({far}) must be greater than near ({near})")
    valid = _valid(d)
    t = np.zeros(d.shape, dtype=np.float64)
    t[valid] = (d[valid].astype(np.float64) - near) / (far - near)
    levels = np.rint(255.0 * (1.0 - np.clip(t, 0.0, 1.0))).astype(np.uint8)
    bgr = cv2.applyColorMap(levels, cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    return np.ascontiguousarray(bgr[..., ::-1])


def write_depth_preview(path: str | os.PathLike[str], depth: np.ndarray | torch.Tensor,
                        near: float | None = None, far: float | None = None) -> tuple[float, float]:
    """Write a colourised 8-bit RGB PNG of a depth map, atomically.

    Args:
        path: output file (``.png``)
        depth: depth map [H, W]
        near: red end (default: robust percentile, see :func:`robust_near_far`)
        far: blue end (default: robust percentile)

    Returns:
        The ``(near, far)`` that were used.
    """
    d = _as_depth(depth)
    auto_near, auto_far = robust_near_far(d)
    near = auto_near if near is None else near
    far = auto_far if far is None else far
    rgb = colorize_depth(d, near, far)
    ok, data = cv2.imencode(".png", rgb[..., ::-1])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode the depth preview for {path}")
    write_bytes_atomic(path, data.tobytes())
    return near, far


def write_depth_maps(folder: str | os.PathLike[str], names: list[str],
                     depths: np.ndarray | torch.Tensor, *, preview: bool = False) -> dict[str, float]:
    """Write ``NAME.npy`` and ``NAME.png`` (and ``NAME_preview.png``) for every view.

    Args:
        folder: output folder (created if missing), conventionally ``OUT/depth``
        names: one file stem per view [S]
        depths: depth maps [S, H, W]
        preview: also write the colour previews

    Returns:
        The PNG scale of each view, by name (for ``cameras.json``).
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    if len(names) != len(depths):
        raise ValueError(f"{len(names)} names for {len(depths)} depth maps")
    if len(set(names)) != len(names):
        raise ValueError("depth map names must be unique")
    scales = {}
    for name, depth in zip(names, depths, strict=True):
        write_depth_npy(out / f"{name}.npy", depth)
        scales[name] = write_depth_png16(out / f"{name}.png", depth)
        if preview:
            write_depth_preview(out / f"{name}_preview.png", depth)
    return scales
