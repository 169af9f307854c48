"""How well the views' depths agree with each other: the check that no object is placed twice.

For each ordered pair of views (a, b), every ``step``-th pixel of a is lifted with its depth and its
camera into the world and projected into b; where it lands inside b and in front of it, its depth in
b is compared with b's own depth there. The pair's disagreement is the median of
``|z_in_b − depth_b| / depth_b`` over those pixels (a median, because pixels a sees that b sees
occluded disagree rightly); the scene's is the mean over the pairs that share at least ``min_share`` of
a's sampled pixels. Pixel centres at ``(j + 0.5, i + 0.5)`` as everywhere (``docs/conventions.md``).
"""

from __future__ import annotations

import numpy as np

from .depth_fit import sample_map

__all__ = ["depth_disagreement"]


def depth_disagreement(depths: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, *, step: int = 4,
                       min_share: float = 0.1) -> float | None:
    """Mean relative depth disagreement of overlapping views (module doc).

    Args:
        depths: each view's depth [S, H, W]
        intrinsics: pixel intrinsics [S, 3, 3]
        extrinsics: world-to-camera [S, 3, 4] or [S, 4, 4]
        step: sample every step-th pixel of each view along both axes
        min_share: fewest of a view's samples that must land in the other view for the pair to count

    Returns:
        The mean over overlapping pairs, or None when no pair overlaps.
    """
    s, h, w = depths.shape
    rows, cols = np.mgrid[0:h:step, 0:w:step]
    pix = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5, np.ones(rows.size)], axis=1)
    values = []
    for a in range(s):
        d = depths[a][rows.ravel(), cols.ravel()].astype(np.float64)
        cam = (pix @ np.linalg.inv(intrinsics[a]).T) * d[:, None]
        r, t = extrinsics[a][:3, :3], extrinsics[a][:3, 3]
        world = (cam - t) @ r
        for b in range(s):
            if a == b:
                continue
            rb, tb = extrinsics[b][:3, :3], extrinsics[b][:3, 3]
            cb = world @ rb.T + tb
            z = cb[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = (cb @ intrinsics[b].T)[:, :2] / z[:, None]
            inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            if inside.mean() < min_share:
                continue
            db = sample_map(depths[b].astype(np.float64), uv[inside])
            values.append(float(np.median(np.abs(z[inside] - db) / db)))
    return float(np.mean(values)) if values else None
