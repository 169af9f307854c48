"""Keypoints and matches between views: OpenCV's SIFT (or affine-simulated SIFT) with Lowe's ratio test.

Used by :mod:`structsplat.geometry.matched_cameras` to solve cameras from image evidence. OpenCV
does the detection (``SIFT``, and ``AffineFeature`` for ASIFT's simulated tilts) and description; the
nearest-neighbour search is a matrix product in torch (:func:`nearest`: OpenCV's brute-force matcher's
answer in 0.3–0.4 of its time); this module converts images, rescales coordinates and keeps the
matches that pass the ratio test.

Coordinates are OpenCV's: pixel ``(row i, column j)`` has its centre at ``(j, i)``. That is also the
model's back-projection convention (integer pixel indices, :mod:`structsplat.geometry.backproject`);
the rasterizer's is ``(j + 0.5, i + 0.5)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["Features", "detect", "match", "match_opencv", "nearest"]


@dataclass
class Features:
    """Keypoints of one view.

    Args:
        points: keypoint positions (x, y) in pixels of the input image [N, 2]
        descriptors: SIFT descriptors [N, 128]
    """

    points: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def _gray_u8(image: torch.Tensor | np.ndarray) -> np.ndarray:
    import cv2

    arr = image.detach().float().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image, np.float32)
    if arr.ndim == 3 and arr.shape[0] == 3:
        arr = arr.transpose(1, 2, 0)
    u8 = (arr * 255.0).round().clip(0, 255).astype(np.uint8)
    return cv2.cvtColor(u8, cv2.COLOR_RGB2GRAY) if u8.ndim == 3 else u8


def detect(image: torch.Tensor | np.ndarray, *, upsample: float = 2.0, max_features: int = 4000,
           contrast_threshold: float = 0.01, scale: float = 1.0, max_tilt: int = 0,
           features_per_view: int = 800) -> Features:
    """SIFT keypoints and descriptors of an RGB image.

    The model's inputs are small (112×196 for ``structsplat-lite``): detecting on the image
    upsampled (bicubic) finds several times more stable keypoints than at the native size, and a
    lower contrast threshold than OpenCV's 0.04 keeps those of low-contrast procedural and indoor
    textures.

    Args:
        image: RGB in [0, 1] [3, H, W] (or [H, W, 3])
        upsample: detection scale (1: the native size)
        max_features: most keypoints kept (strongest first)
        contrast_threshold: SIFT's contrast threshold
        scale: ``image`` is this many times the size the points are wanted at (a sharper copy of a
            small view: detected at ``upsample / scale``, at least 1; points in the small view's pixels)
        max_tilt: above 1, affine-simulated SIFT (ASIFT, OpenCV's ``AffineFeature``): the image is also
            seen tilted by √2, 2, … up to this factor at several in-plane angles, so that surfaces seen
            from directions 40–60° apart still match (on ten procedural source pairs 17–120° apart,
            tilt 3 found 1,417 right matches where plain SIFT found 144; 3–10× the detection time).
            Match such keypoints with ``match(..., distinct_px=1)``. 0 or 1: plain SIFT
        features_per_view: with ``max_tilt``, the most keypoints of each simulated view

    Returns:
        The keypoints, in pixels of ``image`` divided by ``scale``.
    """
    import cv2

    gray = _gray_u8(image)
    upsample = max(1.0, upsample / scale)
    if upsample != 1.0:
        gray = cv2.resize(gray, None, fx=upsample, fy=upsample, interpolation=cv2.INTER_CUBIC)
    if max_tilt > 1:
        sift = cv2.SIFT_create(nfeatures=features_per_view, contrastThreshold=contrast_threshold)
        detector = cv2.AffineFeature_create(sift, maxTilt=int(max_tilt), minTilt=0)
    else:
        detector = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=contrast_threshold)
    keypoints, descriptors = detector.detectAndCompute(gray, None)
    if descriptors is None or not keypoints:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
    points = np.array([k.pt for k in keypoints], np.float64)
    # centre-at-integer in both images: x_small = (x_large + 0.5) / s - 0.5
    points = (points + 0.5) / (upsample * scale) - 0.5
    return Features(points, descriptors.astype(np.float32))


#: rows of ``a`` per block of the distance search (a block of distances is ``CHUNK × len(b)`` floats)
CHUNK = 2048
#: candidates ranked by the fast distances before the exact ones decide (ties and rounding: a margin)
_EXTRA = 4


def nearest(a: np.ndarray, b: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest descriptors of ``b`` to each of ``a`` (L2), and their distances.

    The same answer as OpenCV's brute-force matcher (``cv2.BFMatcher(NORM_L2).knnMatch``), found
    through a matrix product in torch: ``|a|² + |b|² − 2·a·bᵀ`` ranks ``k + 4`` candidates of each row
    block by block, and their exact distances, recomputed in float64, decide the order. Why not the
    library's: it is the slow part of the camera solve. Matching two photos of the fox at one thread
    (``bench/matching.py``, an AMD EPYC): 14,000 ASIFT keypoints a view 4.65 s with OpenCV's
    matcher, 1.85 s with this; 4,000 SIFT keypoints 0.36 s and 0.11 s; the same pairs.

    Args:
        a: query descriptors [Na, D]
        b: train descriptors [Nb, D]
        k: neighbours per query (at most ``Nb``)

    Returns:
        ``(indices into b [Na, k], distances [Na, k])``, nearest first.
    """
    k = min(int(k), len(b))
    ta = torch.from_numpy(np.ascontiguousarray(a, np.float32))
    tb = torch.from_numpy(np.ascontiguousarray(b, np.float32))
    b_sq = (tb * tb).sum(1)
    wide = min(k + _EXTRA, len(b))
    out_idx, out_dist = np.empty((len(a), k), np.int64), np.empty((len(a), k), np.float64)
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    for lo in range(0, len(a), CHUNK):
        block = ta[lo:lo + CHUNK]
        approx = torch.addmm(b_sq[None, :], block, tb.T, alpha=-2.0)  # |b|² − 2ab (|a|² ranks nothing)
        cand = torch.topk(approx, wide, dim=1, largest=False).indices.numpy()
        exact = np.sqrt(((a64[lo:lo + CHUNK, None, :] - b64[cand]) ** 2).sum(-1))
        order = np.lexsort((cand, exact), axis=1)[:, :k]  # nearest first; ties by index, as OpenCV's
        rows = np.arange(len(cand))[:, None]
        out_idx[lo:lo + CHUNK] = cand[rows, order]
        out_dist[lo:lo + CHUNK] = exact[rows, order]
    return out_idx, out_dist


def match(a: Features, b: Features, *, ratio: float = 0.8, distinct_px: float = 0.0) -> np.ndarray:
    """Nearest-neighbour matches from ``a`` to ``b`` that pass Lowe's ratio test.

    With ``distinct_px`` above 0 the second neighbour of the test is the nearest one at another place
    of ``b`` (more than ``distinct_px`` from the best, among the 8 nearest), and a pair of places is
    kept once: affine simulation finds one point in several simulated views, so the literal second
    neighbour is often the same point again and the plain test would reject the surest matches.

    Args:
        a: keypoints of the first view [Na]
        b: keypoints of the second view [Nb]
        ratio: the best match's distance must be under ``ratio`` times the second best's
        distinct_px: how far (pixels of ``b``) a neighbour must lie from the best to count as the
            second; 0: the literal second neighbour (plain SIFT)

    Returns:
        Index pairs (into ``a``, into ``b``) [M, 2]
    """
    if len(a) < 1 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    idx, dist = nearest(a.descriptors, b.descriptors, 2 if distinct_px <= 0 else 8)
    if distinct_px <= 0:
        keep = dist[:, 0] < ratio * dist[:, 1]
    else:
        far = np.abs(b.points[idx[:, 1:]] - b.points[idx[:, :1]]).max(-1) > distinct_px  # [Na, k - 1]
        second = dist[np.arange(len(idx)), 1 + far.argmax(1)]
        keep = ~far.any(1) | (dist[:, 0] < ratio * second)
    return _unique(a, b, np.stack([np.nonzero(keep)[0], idx[keep, 0]], axis=1), distinct_px)


def match_opencv(a: Features, b: Features, *, ratio: float = 0.8, distinct_px: float = 0.0) -> np.ndarray:
    """:func:`match` through OpenCV's brute-force matcher, one ``DMatch`` at a time: its reference twin.

    The same rules and the same pairs, 2.5–3.3 times slower (``bench/matching.py``); for the tests
    and the benchmark.
    """
    import cv2

    if len(a) < 1 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.descriptors, b.descriptors, k=min(2 if distinct_px <= 0 else 8, len(b)))
    pairs = []
    for m in knn:
        far = [n for n in m[1:] if distinct_px <= 0 or np.abs(b.points[n.trainIdx] - b.points[m[0].trainIdx]).max()
               > distinct_px][:1]
        if (not far and distinct_px > 0) or (far and m[0].distance < ratio * far[0].distance):
            pairs.append((m[0].queryIdx, m[0].trainIdx))
    return _unique(a, b, np.array(pairs, np.int64).reshape(-1, 2), distinct_px)


def _unique(a: Features, b: Features, out: np.ndarray, distinct_px: float) -> np.ndarray:
    """Matches [M, 2] with each keypoint of ``b`` once and, with ``distinct_px``, each pair of places once."""
    out = out.astype(np.int64).reshape(-1, 2)
    # one keypoint of b for one of a: keep the first (best-ranked by a's order) of duplicates
    _, first = np.unique(out[:, 1], return_index=True)
    out = out[np.sort(first)]
    if distinct_px > 0:  # and one pair of places once (a point found in several simulated views)
        key = np.round(np.concatenate([a.points[out[:, 0]], b.points[out[:, 1]]], axis=1) / distinct_px)
        _, first = np.unique(key, axis=0, return_index=True)
        out = out[np.sort(first)]
    return out
