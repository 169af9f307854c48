"""Each view's depth made to follow the SfM points it sees: a smooth correction of the network's depth.

SfM gives, per registered view, a few hundred to a few thousand points with their true depth (up to
the scene's one scale); the network gives a dense depth whose shape cannot be trusted on real photos
(the bundled lite model's rank correlation with triangulated depth is −0.38 to +0.49 on real
captures). The fit keeps the network's depth as the dense prior and corrects it by a smooth factor,
``depth = network · exp(r(x))``, where ``r`` interpolates the log-ratios ``log(z_sfm / z_network)`` of
the points:

1. ``r₀``: the median log-ratio (one scale for the view);
2. then, coarse to fine, the residual log-ratios of the points are interpolated by normalised
   convolution (points splatted onto the pixel grid with weight 1, both the sums and the weights
   blurred with a Gaussian of width σ, divided, and a prior of ``prior_points`` points of zero
   residual per σ-disc so that a region without points keeps the coarser level) at σ = the longer
   side / 4, / 8, / 16, …, down to ``finest_px``; each level fits what the coarser ones left.

Where points are dense the depth follows them closely; between them it falls back to the coarser
correction and, far from any point, to the network's shape at the view's scale. Normalised
convolution was chosen over a global polynomial or spline fit because it is local (one bad region
cannot tilt the whole view), linear in the number of pixels (OpenCV's separable blur: 2 ms a level at
294×518) and has no system to solve; over multi-view stereo because it needs no further image access
and costs nothing beside the model's pass. ``bench/depth_fit.py`` prints the held-out rank correlation
and median relative error per view and the disagreement of overlapping views.

Pixel convention: the network's depth ``D[i, j]`` belongs to the pixel whose centre is at
``(j + 0.5, i + 0.5)`` in the (COLMAP / rasteriser) convention of the SfM observations.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["DepthFit", "DepthFitOptions", "fit_depth", "sample_map"]


@dataclass
class DepthFitOptions:
    """Settings of :func:`fit_depth`.

    Args:
        finest_px: the finest level's σ, in pixels of the depth map
        prior_points: how many points of zero residual a σ-disc holds a priori (higher: smoother)
        min_points: fewer points than this: one scale only (no shape correction)
        clip: largest absolute log-correction of a level (a factor of e^clip)
    """

    finest_px: float = 6.0
    prior_points: float = 1.0
    min_points: int = 8
    clip: float = 2.0


@dataclass
class DepthFit:
    """One view's fitted depth and what the fit saw.

    Args:
        depth: the corrected depth [H, W]
        scale: ``exp(r₀)``, the view's one scale on the network depth
        points: how many SfM points the fit used
        levels: σ of each level fitted, in pixels [L]
    """

    depth: np.ndarray
    scale: float
    points: int
    levels: list[float]


def sample_map(values: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of a per-pixel map at continuous pixel positions (centre of [0, 0] at 0.5).

    Args:
        values: the map [H, W]
        uv: positions, x then y [K, 2]

    Returns:
        The samples [K] (positions outside the map take the nearest edge value).
    """
    h, w = values.shape
    x = np.clip(uv[:, 0] - 0.5, 0, w - 1)
    y = np.clip(uv[:, 1] - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = values[y0, x0] * (1 - fx) + values[y0, x1] * fx
    bottom = values[y1, x0] * (1 - fx) + values[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _levels(h: int, w: int, finest: float) -> list[float]:
    sigmas, s = [], max(h, w) / 4.0
    while s >= finest * 0.999:
        sigmas.append(s)
        s /= 2.0
    return sigmas or [max(h, w) / 4.0]


def _interpolate(uv: np.ndarray, values: np.ndarray, shape: tuple[int, int], sigma: float, prior: float) -> np.ndarray:
    """Normalised convolution of point values onto the grid, with ``prior`` zero-valued points per σ-disc."""
    h, w = shape
    num = np.zeros((h, w), np.float64)
    den = np.zeros((h, w), np.float64)
    col = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 1)
    np.add.at(num, (row, col), values)
    np.add.at(den, (row, col), 1.0)
    k = int(2 * round(3 * sigma) + 1)
    num = cv2.GaussianBlur(num, (k, k), sigma, borderType=cv2.BORDER_CONSTANT)
    den = cv2.GaussianBlur(den, (k, k), sigma, borderType=cv2.BORDER_CONSTANT)
    return num / (den + prior / (2 * np.pi * sigma * sigma))


def fit_depth(network_depth: np.ndarray, uv: np.ndarray, z: np.ndarray,
              options: DepthFitOptions | None = None) -> DepthFit:
    """Correct one view's network depth towards the depths of the SfM points it sees.

    Args:
        network_depth: the network's depth, positive [H, W]
        uv: the points' pixel positions in this view, at the depth map's size [K, 2]
        z: their depths in this view's camera, in the units the result should have [K]
        options: settings

    Returns:
        The corrected depth (float32) and the fit's record.
    """
    opts = options or DepthFitOptions()
    net = np.maximum(np.asarray(network_depth, dtype=np.float64), 1e-8)
    h, w = net.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (z > 0) & np.isfinite(z)
    uv, z = uv[inside], z[inside]
    if len(z) == 0:
        return DepthFit(net.astype(np.float32), 1.0, 0, [])
    ratio = np.log(z) - np.log(sample_map(net, uv))
    r0 = float(np.median(ratio))
    field = np.full((h, w), r0)
    levels: list[float] = []
    if len(z) >= opts.min_points:
        fitted = np.full(len(z), r0)
        for sigma in _levels(h, w, opts.finest_px):
            level = np.clip(_interpolate(uv, ratio - fitted, (h, w), sigma, opts.prior_points), -opts.clip, opts.clip)
            field += level
            fitted += sample_map(level, uv)
            levels.append(float(sigma))
    return DepthFit((net * np.exp(field)).astype(np.float32), float(np.exp(r0)), int(len(z)), levels)
