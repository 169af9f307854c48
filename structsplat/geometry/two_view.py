"""Two views related by their matches alone: the essential matrix and the homography.

Used by :mod:`structsplat.geometry.matched_cameras`: the essential matrix places a source view PnP does
not (scaled by the placed view's depth, sampled at the keypoints), and the relative turn places a
target from a placed target it overlaps; by :mod:`structsplat.geometry.target_cameras`: two placed
sources triangulate the points a target's PnP uses. All go through OpenCV
(five-point RANSAC, ``findHomography``, ``triangulatePoints``); what is written here is the choice between the four
decompositions of an essential matrix and between the essential matrix and the homography, and which
triangulated points to trust.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sample_depth", "decompose_essential", "essential_pose", "relative_turn", "triangulate"]


def sample_depth(depth: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear depth at sub-pixel points (integer = pixel centre), clamped at the border.

    Written out rather than ``cv2.remap``, which quantises the bilinear weights to 1/32 of a pixel.
    """
    h, w = depth.shape
    x = np.clip(points[:, 0], 0, w - 1)
    y = np.clip(points[:, 1], 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2) if w > 1 else np.zeros(len(x), np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2) if h > 1 else np.zeros(len(y), np.int64)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    top = depth[y0, x0] * (1 - fx) + depth[y0, x1] * fx
    bottom = depth[y1, x0] * (1 - fx) + depth[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def decompose_essential(e: np.ndarray, n_a: np.ndarray, n_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                      np.ndarray, np.ndarray]:
    """The one of an essential matrix's four decompositions with the most points in front of both cameras.

    Written out rather than ``cv2.recoverPose``, whose default drops points beyond 50 baselines: most
    of a view that turns more than it moves.

    Args:
        e: the essential matrix [3, 3]
        n_a: inlier matches in normalised coordinates of camera a [M, 2]
        n_b: the same in camera b [M, 2]

    Returns:
        ``(in front [M] bool, R [3, 3], unit t [3, 1], depths in a [M], depths in b [M])``, with b = R·a + t.
    """
    import cv2

    rot_a, rot_b, t_unit = cv2.decomposeEssentialMat(e)
    best = None
    for rot, t in ((rot_a, t_unit), (rot_a, -t_unit), (rot_b, t_unit), (rot_b, -t_unit)):
        x = cv2.triangulatePoints(np.eye(3, 4), np.concatenate([rot, t], axis=1), n_a.T, n_b.T)
        x = x[:3] / x[3]
        z_a, z_b = x[2], (rot @ x + t)[2]
        front = (z_a > 0) & (z_b > 0)
        if best is None or front.sum() > best[0].sum():
            best = (front, rot, t, z_a, z_b)
    return best


def essential_pose(p_ref: np.ndarray, p_v: np.ndarray, k_ref: np.ndarray, k_v: np.ndarray, ext_ref: np.ndarray,
                   d_ref: np.ndarray, d_v: np.ndarray, threshold_px: float, min_inliers: int,
                   max_spread: float) -> tuple[np.ndarray, float, int] | None:
    """A view's camera from the essential matrix of its matches with a placed view, scaled by that view's depth.

    Args:
        p_ref: matched keypoints in the placed view [M, 2]
        p_v: the same matches in the view to place [M, 2]
        k_ref: the placed view's intrinsics [3, 3]
        k_v: the view's intrinsics [3, 3]
        ext_ref: the placed view's world-to-camera [3, 4]
        d_ref: the placed view's depth, in the world's scale [H, W]
        d_v: the view's own predicted depth [H, W]
        threshold_px: RANSAC inlier threshold, in pixels of the view to place
        min_inliers: fewest inliers in front of both cameras
        max_spread: largest median absolute deviation of ``log(depth / triangulated depth)``

    Returns:
        ``(world-to-camera [3, 4], depth scale, inliers)``, or None where it does not hold.
    """
    import cv2

    if len(p_ref) < max(min_inliers, 8):
        return None
    n_ref = (p_ref - k_ref[:2, 2]) / np.diag(k_ref)[:2]
    n_v = (p_v - k_v[:2, 2]) / np.diag(k_v)[:2]
    try:
        e, mask = cv2.findEssentialMat(n_ref, n_v, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                       threshold=threshold_px / float(k_v[0, 0]))
    except cv2.error:  # the five-point solver fails outright on an exact pure turn
        return None
    if e is None or e.shape[0] < 3:
        return None
    inl = mask[:, 0] > 0
    front, rot, t, z_ref, z_v = decompose_essential(e[:3], n_ref[inl], n_v[inl])
    own_ref, own_v = sample_depth(d_ref, p_ref[inl]), sample_depth(d_v, p_v[inl])
    good = front & (own_ref > 1e-6) & (own_v > 1e-6)
    if good.sum() < min_inliers:
        return None
    log_ratio = np.log(own_ref[good] / z_ref[good])
    centre = float(np.median(log_ratio))
    if float(np.median(np.abs(log_ratio - centre))) > max_spread:
        return None  # the depths disagree with the triangulation: no single scale, no pose
    s = float(np.exp(centre))
    scale_v = float(np.median(z_v[good] * s / own_v[good]))
    # x_v = rot · x_ref + s·t with x_ref = R_ref · X + t_ref
    ext_v = np.concatenate([rot @ ext_ref[:, :3], (rot @ ext_ref[:, 3] + s * t[:, 0])[:, None]], axis=1)
    return ext_v, scale_v, int(good.sum())


def relative_turn(p_a: np.ndarray, p_b: np.ndarray, k_a: np.ndarray, k_b: np.ndarray, threshold_px: float,
                  min_inliers: int, homography_share: float,
                  homography_spread: float) -> tuple[np.ndarray, int] | None:
    """The rotation from camera ``a`` to camera ``b`` from their matches alone: ``(R, inliers)`` or None.

    From the essential matrix (OpenCV's five-point RANSAC; of its four decompositions the one with the
    most points in front of both cameras), or from the homography of the matches where it explains
    nearly as many (``homography_share``) and is itself nearly a rotation (singular values within
    ``homography_spread`` of each other): the views turned more than they moved, the essential
    matrix is ill-posed there, and for a pure turn ``H ∝ R`` in normalised coordinates (the nearest
    rotation is taken, by SVD). A plane seen from two places fits a homography just as well, but one
    far from a rotation (measured: singular values 1.16 : 1 : 0.86 for a 30° step in a procedural scene).

    Args:
        p_a: matched keypoints in view a [M, 2]
        p_b: the same matches in view b [M, 2]
        k_a: view a's intrinsics [3, 3]
        k_b: view b's intrinsics [3, 3]
        threshold_px: RANSAC inlier threshold, in pixels of view b
        min_inliers: fewest inliers for an answer
        homography_share: the homography is read when it explains at least this share of the essential
            matrix's inliers...
        homography_spread: ...and its largest singular value is at most this times its smallest
    """
    import cv2

    if len(p_a) < max(min_inliers, 8):
        return None
    n_a = (p_a - k_a[:2, 2]) / np.diag(k_a)[:2]
    n_b = (p_b - k_b[:2, 2]) / np.diag(k_b)[:2]
    threshold = threshold_px / float(k_b[0, 0])
    essential = None
    try:
        e, mask = cv2.findEssentialMat(n_a, n_b, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=threshold)
    except cv2.error:  # its five-point solver fails outright on an exact pure turn (no baseline)
        e = None
    if e is not None and e.shape[0] >= 3:
        inl = mask[:, 0] > 0
        front, rot = decompose_essential(e[:3], n_a[inl], n_b[inl])[:2]
        essential = (rot, int(front.sum()), int(inl.sum()))
    h, h_mask = cv2.findHomography(n_a, n_b, cv2.RANSAC, threshold)
    found = None if essential is None else essential[:2]
    if h is not None and h_mask.sum() >= homography_share * (0 if essential is None else essential[2]):
        u, sv, vt = np.linalg.svd(h)
        if sv[0] <= homography_spread * sv[2]:  # else a plane seen from two places
            rot = u @ vt
            found = (rot if np.linalg.det(rot) > 0 else -rot, int(h_mask.sum()))
    if found is None or found[1] < min_inliers:
        return None
    return found


def triangulate(p_a: np.ndarray, p_b: np.ndarray, k_a: np.ndarray, k_b: np.ndarray, ext_a: np.ndarray,
                ext_b: np.ndarray, max_px: float, min_parallax_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """World points of the matches of two placed views (OpenCV's linear triangulation) and which to trust.

    A point is trusted when it lies in front of both cameras, reprojects within ``max_px`` in both, and
    the two rays meet at ``min_parallax_deg`` or more: the relative error of the depth along a ray is
    about the keypoints' angular noise (their pixel noise over the focal length) over the parallax.

    Args:
        p_a: matched keypoints in view a [M, 2]
        p_b: the same matches in view b [M, 2]
        k_a: view a's intrinsics [3, 3]
        k_b: view b's intrinsics [3, 3]
        ext_a: view a's world-to-camera [3, 4]
        ext_b: view b's world-to-camera [3, 4]
        max_px: largest reprojection error in either view, in pixels
        min_parallax_deg: smallest angle between the two rays at the point

    Returns:
        ``(world points [M, 3], trusted [M] bool)``.
    """
    import cv2

    if len(p_a) == 0:
        return np.zeros((0, 3)), np.zeros(0, bool)
    x = cv2.triangulatePoints(k_a @ ext_a, k_b @ ext_b, np.asarray(p_a, np.float64).T, np.asarray(p_b, np.float64).T)
    with np.errstate(divide="ignore", invalid="ignore"):
        world = (x[:3] / x[3]).T
    ok = np.isfinite(world).all(axis=1)
    world = np.where(ok[:, None], world, 0.0)
    rays = []
    for k, ext, p in ((k_a, ext_a, p_a), (k_b, ext_b, p_b)):
        cam = world @ ext[:, :3].T + ext[:, 3]
        ok &= cam[:, 2] > 0
        uv = cam[:, :2] / np.maximum(cam[:, 2:], 1e-12) * np.diag(k)[:2] + k[:2, 2]
        ok &= np.linalg.norm(uv - p, axis=1) <= max_px
        rays.append(world + ext[:, :3].T @ ext[:, 3])  # the point minus the camera's centre
    norms = np.linalg.norm(rays[0], axis=1) * np.linalg.norm(rays[1], axis=1)
    cos = (rays[0] * rays[1]).sum(axis=1) / np.maximum(norms, 1e-300)
    ok &= np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) >= min_parallax_deg
    return world, ok
