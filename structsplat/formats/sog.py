"""PlayCanvas SOG (Spatially Ordered Gaussians, meta version 2) as one bundled ``scene.sog`` file.

Written by our own numpy code from the public format description (PlayCanvas's SOG page and
splat-transform's reader, read for the facts): a ZIP holding ``meta.json`` and lossless WebP
images in which pixel ``i`` (row-major) is Gaussian ``i``:

- ``means_l.webp`` / ``means_u.webp``: low / high byte of each position axis, 16 bits over the
  per-axis range of ``sign(x)·ln(|x| + 1)`` (``meta.means.mins/maxs``);
- ``quats.webp``: the three smallest components of the unit quaternion (w, x, y, z with the
  largest made positive), each ``round((c·√2 + 1)/2·255)``, and ``252 + index of the largest``;
- ``scales.webp``: indices into a 256-entry codebook of log scales (all three axes share it);
- ``sh0.webp``: indices into a 256-entry codebook of the DC coefficients ``f_dc`` (as in our PLY,
  :func:`structsplat.formats.ply.rgb_to_f_dc`), and the opacity as ``round(255·opacity)``.

Gaussians are stored in Morton order of their positions (neighbours in space are neighbours in the
images, which is what makes WebP compress them); :func:`write_sog` returns that order. Positions
are in the PLY's axes (OpenCV), as splat-transform reads and writes SOG. Codebooks come from 1-D
k-means (quantile start, Lloyd iterations on a sample, the end entries moved to the extremes, so
every value is within half the widest codebook gap of its entry). Images are encoded by Pillow with
``exact=True``: libwebp's lossless mode otherwise rewrites the colour of fully transparent pixels,
which here are the colour indices of Gaussians with opacity below 1/510. Spherical harmonics
beyond the DC term are not written (our model predicts none).

Why hand-written: the only SOG writer is splat-transform (node); the project writes its outputs
with no node at run time.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from structsplat.formats.ply import OPACITY_MAX, OPACITY_MIN, f_dc_to_rgb, rgb_to_f_dc
from structsplat.runtime.atomic import atomic_path
from structsplat.types import Gaussians

__all__ = ["SOG_FILES", "SogScene", "read_sog", "write_sog"]

SOG_FILES = ("means_l.webp", "means_u.webp", "quats.webp", "scales.webp", "sh0.webp")
_QUAT_OTHERS = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])  # kept components per largest index


@dataclass
class SogScene:
    """What :func:`read_sog` decodes.

    Args:
        gaussians: the decoded scene, in file (Morton) order [N]
        meta: the parsed ``meta.json``
    """

    gaussians: Gaussians
    meta: dict


def _log_transform(x: np.ndarray) -> np.ndarray:
    return np.sign(x) * np.log1p(np.abs(x))


def _inv_log_transform(v: np.ndarray) -> np.ndarray:
    return np.sign(v) * np.expm1(np.abs(v))


def _morton_order(means: np.ndarray) -> np.ndarray:
    """Indices sorting points by their 30-bit Morton code in the bounding box [N]."""
    if len(means) == 0:
        return np.zeros(0, np.int64)
    lo, hi = means.min(0), means.max(0)
    q = ((means - lo) / np.maximum(hi - lo, 1e-30) * 1023).astype(np.uint64)

    def spread(v: np.ndarray) -> np.ndarray:  # 10 bits -> every third bit of 30
        v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
        return (v | (v << np.uint64(2))) & np.uint64(0x09249249)

    code = spread(q[:, 0]) | (spread(q[:, 1]) << np.uint64(1)) | (spread(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


def _codebook(values: np.ndarray, k: int = 256, iters: int = 12, sample: int = 1 << 20,
              seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A k-entry codebook of scalar values (1-D k-means) and each value's index.

    Args:
        values: the values, any shape [...]
        k: codebook size
        iters: Lloyd iterations on the sample
        sample: at most this many values fit the codebook (all are then assigned)
        seed: sampling seed

    Returns:
        (sorted codebook float32 [k], uint8 indices shaped like ``values``).
    """
    flat = values.astype(np.float64).ravel()
    if flat.size == 0:
        return np.zeros(k, np.float32), np.zeros(values.shape, np.uint8)
    fit = flat if flat.size <= sample else np.random.default_rng(seed).choice(flat, sample, replace=False)
    fit = np.sort(fit)
    centers = np.quantile(fit, (np.arange(k) + 0.5) / k)
    for _ in range(iters):
        idx = np.searchsorted((centers[1:] + centers[:-1]) / 2, fit)
        counts = np.bincount(idx, minlength=k)
        sums = np.bincount(idx, weights=fit, minlength=k)
        centers = np.sort(np.where(counts > 0, sums / np.maximum(counts, 1), centers))
    # the ends at the extremes, so no value is further than half the widest gap from its entry
    centers[0], centers[-1] = min(centers[0], flat.min()), max(centers[-1], flat.max())
    labels = np.searchsorted((centers[1:] + centers[:-1]) / 2, flat).astype(np.uint8)
    return centers.astype(np.float32), labels.reshape(values.shape)


def _pack_quats(quats: np.ndarray) -> np.ndarray:
    """Smallest-three packing of w,x,y,z quaternions [N, 4] -> uint8 [N, 4]."""
    q = quats.astype(np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-30)
    largest = np.abs(q).argmax(axis=1)
    q = q * np.where(q[np.arange(len(q)), largest] < 0, -1.0, 1.0)[:, None]
    others = np.take_along_axis(q, _QUAT_OTHERS[largest], axis=1)
    out = np.empty((len(q), 4), np.uint8)
    out[:, :3] = np.clip(np.rint((others * math.sqrt(2) + 1) / 2 * 255), 0, 255)
    out[:, 3] = 252 + largest
    return out


def _unpack_quats(packed: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_pack_quats`: uint8 [N, 4] -> unit w,x,y,z [N, 4]."""
    largest = packed[:, 3].astype(np.int64) - 252
    if np.any((largest < 0) | (largest > 3)):
        raise ValueError("quats.webp holds a largest-component tag outside 252..255")
    others = (packed[:, :3].astype(np.float64) / 255 * 2 - 1) / math.sqrt(2)
    q = np.zeros((len(packed), 4))
    np.put_along_axis(q, _QUAT_OTHERS[largest], others, axis=1)
    q[np.arange(len(q)), largest] = np.sqrt(np.maximum(0.0, 1 - (others ** 2).sum(1)))
    return q


def _webp(pixels: np.ndarray, width: int, height: int) -> bytes:
    """Lossless, exact WebP of per-Gaussian pixels [N, C] (C = 3 or 4) laid out row-major."""
    from PIL import Image

    c = pixels.shape[1]
    img = np.zeros((width * height, c), np.uint8)
    img[:len(pixels)] = pixels
    if c == 4:
        img[len(pixels):, 3] = 255
    buf = io.BytesIO()
    Image.fromarray(img.reshape(height, width, c), "RGBA" if c == 4 else "RGB").save(
        buf, "WEBP", lossless=True, exact=True, quality=75, method=2)  # as small as effort 100/4, 14x faster
    return buf.getvalue()


def write_sog(path: str | os.PathLike[str], gaussians: Gaussians) -> np.ndarray:
    """Write a bundled SOG file atomically.

    Args:
        path: output file (``scene.sog``)
        gaussians: the scene (SH beyond DC is not written) [N]

    Returns:
        The Morton order: file position i holds Gaussian ``order[i]`` [N].
    """
    g = gaussians
    means = g.means.detach().float().cpu().numpy()
    order = _morton_order(means)
    means = means[order].astype(np.float64)
    n = len(means)
    width = max(1, math.ceil(math.sqrt(n)))
    height = max(1, math.ceil(n / width))
    t = _log_transform(means)
    mins = t.min(0) if n else np.zeros(3)
    maxs = t.max(0) if n else np.zeros(3)
    q16 = np.rint((t - mins) / np.where(maxs > mins, maxs - mins, 1.0) * 65535).astype(np.uint16)
    log_scales = np.log(np.maximum(g.scales.detach().double().cpu().numpy()[order], 1e-30))
    scale_book, scale_idx = _codebook(log_scales)
    f_dc = rgb_to_f_dc(g.colors.detach().double().cpu().numpy()[order])
    color_book, color_idx = _codebook(f_dc)
    opacity = np.clip(g.opacities.detach().double().cpu().numpy()[order], OPACITY_MIN, OPACITY_MAX)
    sh0 = np.concatenate([color_idx, np.rint(opacity * 255).astype(np.uint8)[:, None]], axis=1)
    images = {
        "means_l.webp": _webp((q16 & 0xFF).astype(np.uint8), width, height),
        "means_u.webp": _webp((q16 >> 8).astype(np.uint8), width, height),
        "quats.webp": _webp(_pack_quats(g.quats.detach().double().cpu().numpy()[order]), width, height),
        "scales.webp": _webp(scale_idx, width, height),
        "sh0.webp": _webp(sh0, width, height),
    }
    import structsplat

    meta = {
        "version": 2, "asset": {"generator": f"structsplat {structsplat.__version__}"}, "count": n,
        "means": {"mins": mins.tolist(), "maxs": maxs.tolist(), "files": ["means_l.webp", "means_u.webp"]},
        "scales": {"codebook": scale_book.tolist(), "files": ["scales.webp"]},
        "quats": {"files": ["quats.webp"]},
        "sh0": {"codebook": color_book.tolist(), "files": ["sh0.webp"]},
    }
    path = Path(path)
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as z:
        z.writestr("meta.json", json.dumps(meta))
        for name, data in images.items():
            z.writestr(name, data)
    return order


def read_sog(path: str | os.PathLike[str]) -> SogScene:
    """Read a bundled SOG (meta version 2) written by us or by splat-transform (DC colour only).

    Args:
        path: the ``.sog`` file

    Returns:
        The decoded Gaussians in file order and the meta.
    """
    from PIL import Image

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            meta = json.loads(z.read("meta.json"))
            if meta.get("version") != 2:
                raise ValueError(f"{path}: SOG meta version {meta.get('version')!r}; this reader reads version 2")
            n = int(meta["count"])

            def pixels(name: str, channels: int) -> np.ndarray:
                img = np.asarray(Image.open(io.BytesIO(z.read(name))).convert("RGBA"))
                flat = img.reshape(-1, 4)
                if len(flat) < n:
                    raise ValueError(f"{path}: {name} has {len(flat)} pixels for {n} Gaussians")
                return flat[:n, :channels]

            lo = pixels(meta["means"]["files"][0], 3).astype(np.uint32)
            hi = pixels(meta["means"]["files"][1], 3).astype(np.uint32)
            quats = _unpack_quats(pixels(meta["quats"]["files"][0], 4))
            scale_idx = pixels(meta["scales"]["files"][0], 3)
            sh0 = pixels(meta["sh0"]["files"][0], 4)
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a SOG bundle ({exc})") from None
    mins, maxs = np.asarray(meta["means"]["mins"]), np.asarray(meta["means"]["maxs"])
    t = mins + (maxs - mins) * ((lo | (hi << 8)) / 65535.0)
    scale_book = np.asarray(meta["scales"]["codebook"], np.float64)
    color_book = np.asarray(meta["sh0"]["codebook"], np.float64)
    g = Gaussians(
        means=torch.from_numpy(_inv_log_transform(t).astype(np.float32)),
        quats=torch.from_numpy(quats.astype(np.float32)),
        scales=torch.from_numpy(np.exp(scale_book[scale_idx]).astype(np.float32)),
        opacities=torch.from_numpy((sh0[:, 3] / 255.0).astype(np.float32)),
        colors=torch.from_numpy(f_dc_to_rgb(color_book[sh0[:, :3]]).astype(np.float32)),
    )
    return SogScene(g, meta)
