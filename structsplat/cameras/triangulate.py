"""Points for known cameras: SIFT matches between the frames, triangulated with the given poses.

With ``--cameras FILE`` the poses and intrinsics are the user's, so no mapper runs: the frames go
through the same extraction and verified matching as SfM (:func:`structsplat.cameras.sfm.extract_and_match`),
and every verified pair's inlier matches are triangulated with the two given cameras (OpenCV's
``triangulatePoints``), keeping a point only in front of both cameras, within ``max_px`` of both
keypoints and with at least ``min_angle_deg`` between its rays. Each pair gives its own points (no
track merging): the depth fit needs each view's points with their depths, not one point per track, and
a pair's point is as good as the two cameras. COLMAP's ``triangulate_points`` would merge tracks, but
needs a reconstruction built by hand with rigs and frames for the given poses; the pairwise way is
shorter and checks itself (the reprojection bound drops matches the given poses disagree with).

The result is an :class:`~structsplat.cameras.sfm.SfmResult` (``method="known"``, every frame
registered) so the views are chosen and placed as with SfM.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from .sfm import SfmOptions, SfmResult, extract_and_match, verified_pairs

__all__ = ["sfm_from_known"]


def _scaled(k: np.ndarray, size: tuple[int, int], to: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an image of ``size`` (width, height) for the same image resized to ``to``."""
    return np.diag([to[0] / size[0], to[1] / size[1], 1.0]) @ k


def sfm_from_known(images: Sequence[np.ndarray], names: Sequence[str], intrinsics: np.ndarray,
                   extrinsics: np.ndarray, sizes: Sequence[tuple[int, int]], *, options: SfmOptions | None = None,
                   max_px: float = 4.0, min_angle_deg: float = 1.5) -> SfmResult:
    """Triangulated points for frames whose cameras are given (the module doc).

    Args:
        images: the frames, RGB float in [0, 1] or uint8 [H, W, 3] each [F]
        names: their names [F]
        intrinsics: the given K of each frame at ``sizes`` [F, 3, 3]
        extrinsics: the given world-to-camera of each frame, OpenCV axes [F, 4, 4]
        sizes: (width, height) the given intrinsics belong to [F]
        options: extraction and matching settings
        max_px: largest reprojection error in either frame, pixels at the SfM size
        min_angle_deg: smallest angle between a point's two rays

    Returns:
        Every frame registered with its given camera (at the SfM size) and the triangulated points.
    """
    import pycolmap

    opts = options or SfmOptions()
    work = Path(tempfile.mkdtemp(prefix="structsplat-known-"))
    seconds: dict[str, float] = {}
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3
    try:
        db_path, _, files, small = extract_and_match(work, images, opts, video=False, shared_camera=False,
                                                     seconds=seconds)
        t0 = time.perf_counter()
        ks = np.stack([_scaled(intrinsics[i], sizes[i], small[i]) for i in range(len(files))])
        db = pycolmap.Database.open(str(db_path))
        try:
            slot = {img.image_id: files.index(img.name) for img in db.read_all_images()}
            keypoints = {iid: np.asarray(db.read_keypoints(iid))[:, :2].astype(np.float64) for iid in slot}
            descriptors = {iid: np.asarray(db.read_descriptors(iid).data) for iid in slot}
            pairs = verified_pairs(db)
        finally:
            db.close()
        points, obs_idx, obs_xy, obs_desc = [], [[] for _ in files], [[] for _ in files], [[] for _ in files]
        count = 0
        for id1, id2, m in pairs:
            i, j = slot[id1], slot[id2]
            a, b = keypoints[id1][m[:, 0]], keypoints[id2][m[:, 1]]
            pts = _triangulate(a, b, ks[i], ks[j], extrinsics[i], extrinsics[j], max_px, min_angle_deg)
            keep = np.flatnonzero(np.isfinite(pts[:, 0]))
            if not len(keep):
                continue
            idx = np.arange(count, count + len(keep))
            count += len(keep)
            points.append(pts[keep])
            for f, x, d, col in ((i, a, descriptors[id1], m[:, 0]), (j, b, descriptors[id2], m[:, 1])):
                obs_idx[f].append(idx)
                obs_xy[f].append(x[keep])
                obs_desc[f].append(d[col[keep]])
        seconds["triangulate"] = time.perf_counter() - t0
    finally:
        pycolmap.logging.minloglevel = level
        shutil.rmtree(work, ignore_errors=True)
    f = len(files)
    observations = [(np.concatenate(obs_idx[k]) if obs_idx[k] else np.zeros(0, np.int64),
                     np.concatenate(obs_xy[k]) if obs_xy[k] else np.zeros((0, 2))) for k in range(f)]
    desc = [np.concatenate(obs_desc[k]) if obs_desc[k] else np.zeros((0, 128), np.uint8) for k in range(f)]
    pts_all = np.concatenate(points) if points else np.zeros((0, 3))
    return SfmResult(names=list(names), sizes=list(small), registered=[True] * f, intrinsics=ks,
                     extrinsics=np.asarray(extrinsics, dtype=np.float64).copy(), distortion=[None] * f,
                     points=pts_all, colors=np.full((len(pts_all), 3), 128, np.uint8), observations=observations,
                     method="known", camera_model="given", seconds=seconds, descriptors=desc,
                     first_octave=opts.octave_for(f))


def _triangulate(a: np.ndarray, b: np.ndarray, k1: np.ndarray, k2: np.ndarray, e1: np.ndarray, e2: np.ndarray,
                 max_px: float, min_angle_deg: float) -> np.ndarray:
    """World points of matched pixels under two given cameras; NaN rows where a check fails [M, 3]."""
    hom = cv2.triangulatePoints(k1 @ e1[:3], k2 @ e2[:3], a.T, b.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = (hom[:3] / hom[3]).T
    ok = np.isfinite(pts).all(1)
    rays = []
    for k, e, x in ((k1, e1, a), (k2, e2, b)):
        cam = pts @ e[:3, :3].T + e[:3, 3]
        ok &= cam[:, 2] > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ k.T)[:, :2] / cam[:, 2:3]
        ok &= np.linalg.norm(uv - x, axis=1) < max_px
        centre = -e[:3, :3].T @ e[:3, 3]
        r = pts - centre
        rays.append(r / np.linalg.norm(r, axis=1, keepdims=True))
    angle = np.degrees(np.arccos(np.clip((rays[0] * rays[1]).sum(1), -1, 1)))
    ok &= angle >= min_angle_deg
    pts[~ok] = np.nan
    return pts
