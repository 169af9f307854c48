"""One more image placed in an SfM result's world from its matches to the points, the result unchanged.

:func:`register_image` is COLMAP's image registration done by hand for a single image that took no
part in the SfM (a held-out target of ``structsplat eval``):

- **features**: the image is shrunk as :func:`structsplat.cameras.sfm.run_sfm` shrinks its frames (at
  most ``max_side`` on the longer side, ``INTER_AREA``), turned grey with Rec. 709 weights rounded to
  uint8 (what COLMAP does to the PNG it reads: the same keypoints and descriptors, bit for bit) and
  given to pycolmap's SIFT (``FeatureExtractor.extract_from_uint8_array``, with the feature count and
  first octave of the ``SfmOptions`` the SfM ran with);
- **matches**: its descriptors against the descriptors of every registered frame's observations
  (``SfmResult.descriptors``), frame by frame, with OpenCV's brute-force matcher on the L2 distance of
  the float descriptors, Lowe's ratio 0.8 and a mutual nearest-neighbour check (COLMAP's own matcher
  keeps the ratio 0.8 and the cross check too). OpenCV's matcher, not pycolmap's ``FeatureMatcher``:
  it takes the stored descriptors alone (the observations keep no keypoint shapes), and it matches
  4 000 against 4 000 descriptors in tens of milliseconds where pycolmap's took 2.6–3 s a pair on 2
  cores. Each (keypoint, point) pair counts once, whichever frames it was found through;
- **pose**: ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC, 12 px as COLMAP's mapper, a
  fixed seed) with the focal length estimated and refined, on a SIMPLE_RADIAL camera where the SfM's
  cameras are SIMPLE_RADIAL and a SIMPLE_PINHOLE one otherwise (the two-view path), principal point at
  the centre of the image as registered, initial focal length the prior or 1.2× the longer side.

Fewer than :data:`MIN_INLIERS` inliers: None. Nothing is written into the :class:`SfmResult`: no
point, track or camera of it moves, so registering images can never change what the SfM frames give.

Conventions as :mod:`structsplat.cameras.sfm`: pixels of the image as registered (``size``), pixel
(0, 0)'s centre at (0.5, 0.5), world-to-camera in OpenCV axes in SfM's world and scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2  # before pycolmap: the other order crashes OpenCV's PNG writer (both bundle zlib)
import numpy as np

from .sfm import SfmOptions, SfmResult

__all__ = ["MIN_INLIERS", "RATIO", "RegisteredImage", "extract_sift", "match_to_points", "register_image"]

#: fewest RANSAC inliers for a registered image (COLMAP's mapper: ``abs_pose_min_num_inliers``)
MIN_INLIERS = 30
#: Lowe's ratio of the nearest to the second-nearest descriptor distance
RATIO = 0.8
#: RANSAC's reprojection threshold in pixels (COLMAP's mapper: ``abs_pose_max_error``)
MAX_ERROR_PX = 12.0
_REC709 = np.array([0.2126, 0.7152, 0.0722])


@dataclass
class RegisteredImage:
    """An image placed against an SfM result.

    Args:
        intrinsics: pixel intrinsics at ``size`` (principal point at the image centre) [3, 3]
        extrinsics: world-to-camera in SfM's world, OpenCV axes [4, 4]
        size: (width, height) of the image as registered (shrunk to at most ``max_side``)
        inliers: RANSAC inliers of the pose
        correspondences: 2D–3D correspondences given to RANSAC
        distortion: the refined radial coefficient ``{"k1": ...}`` (None: SIMPLE_PINHOLE)
        point_indices: the inliers' points, indices into ``SfmResult.points`` [inliers]
        xy: the inliers' keypoints, pixels at ``size`` [inliers, 2]
    """

    intrinsics: np.ndarray
    extrinsics: np.ndarray
    size: tuple[int, int]
    inliers: int
    correspondences: int
    distortion: dict[str, float] | None
    point_indices: np.ndarray
    xy: np.ndarray


def _grey(image: np.ndarray, max_side: int) -> np.ndarray:
    """An RGB float [0, 1] or uint8 image as uint8 grey, shrunk as ``run_sfm`` shrinks its frames."""
    img = image if image.dtype == np.uint8 else (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    h, w = img.shape[:2]
    f = max_side / max(h, w)
    if f < 1:
        img = cv2.resize(np.ascontiguousarray(img), (max(1, round(w * f)), max(1, round(h * f))),
                         interpolation=cv2.INTER_AREA)
    return np.clip(np.round(img.astype(np.float64) @ _REC709), 0, 255).astype(np.uint8)


def extract_sift(image: np.ndarray, *, max_side: int = 640, max_features: int = 4096, first_octave: int = -1,
                 threads: int = -1) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """SIFT of one image as ``run_sfm`` extracts it from its frames.

    Args:
        image: RGB float in [0, 1] or uint8 [H, W, 3] (or grey uint8 [H, W])
        max_side: the image is shrunk to at most this many pixels on the longer side
        max_features: most features kept
        first_octave: SIFT's first octave (-1: the image doubled first, COLMAP's default)
        threads: extraction threads (-1: all cores)

    Returns:
        ``(keypoints [K, 2] pixels at the shrunk size, descriptors uint8 [K, 128], (width, height))``.
    """
    import pycolmap

    grey = _grey(image, max_side)
    opts = pycolmap.FeatureExtractionOptions()
    opts.max_image_size = max_side
    opts.num_threads = threads
    opts.sift.max_num_features = max_features
    opts.sift.first_octave = first_octave
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3
    try:
        extractor = pycolmap.FeatureExtractor.create(opts, device=pycolmap.Device.cpu)
        kp, desc = extractor.extract_from_uint8_array(np.ascontiguousarray(grey))
    finally:
        pycolmap.logging.minloglevel = level
    xy = np.asarray(pycolmap.keypoints_to_matrix(kp), dtype=np.float64).reshape(-1, 4)[:, :2]
    return xy, np.asarray(desc.data, dtype=np.uint8).reshape(-1, 128), (int(grey.shape[1]), int(grey.shape[0]))


def _mutual_ratio_matches(query: np.ndarray, train: np.ndarray, ratio: float) -> np.ndarray:
    """Pairs ``(query index, train index)`` that pass the ratio test and are mutual nearest neighbours [M, 2]."""
    if len(query) < 2 or len(train) < 2:
        return np.zeros((0, 2), np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    q, t = np.ascontiguousarray(query, np.float32), np.ascontiguousarray(train, np.float32)
    forward = matcher.knnMatch(q, t, k=2)
    back = matcher.match(t, q)
    back_of = np.array([m.trainIdx for m in sorted(back, key=lambda m: m.queryIdx)])
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in forward
             if len(m) == 2 and m[0].distance < ratio * m[1].distance and back_of[m[0].trainIdx] == m[0].queryIdx]
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def match_to_points(sfm: SfmResult, descriptors: np.ndarray, *, ratio: float = RATIO) -> np.ndarray:
    """2D–3D correspondences of an image's descriptors with the points every registered frame observes.

    Args:
        sfm: an SfM result with ``descriptors``
        descriptors: the image's SIFT descriptors, uint8 [K, 128]
        ratio: Lowe's ratio

    Returns:
        Unique pairs ``(keypoint index, point index)`` [M, 2], sorted.
    """
    if sfm.descriptors is None:
        raise ValueError("the SfM result keeps no descriptors of its observations")
    found = []
    for f, registered in enumerate(sfm.registered):
        idx = sfm.observations[f][0]
        if not registered or len(idx) == 0:
            continue
        m = _mutual_ratio_matches(descriptors, sfm.descriptors[f], ratio)
        if len(m):
            found.append(np.stack([m[:, 0], idx[m[:, 1]]], axis=1))
    if not found:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.concatenate(found), axis=0)


def register_image(sfm: SfmResult, image: np.ndarray, *, prior_focal: float | None, max_side: int = 640,
                   options: SfmOptions | None = None, camera_model: str | None = None) -> RegisteredImage | None:
    """Place ``image`` in the world of ``sfm`` from its matches to the points (the module doc).

    Args:
        sfm: the SfM result (with ``descriptors``); never changed
        image: RGB float in [0, 1] or uint8 [H, W, 3]
        prior_focal: initial focal length in pixels of the image as registered (at most ``max_side`` on
            the longer side; None: 1.2× the longer side)
        max_side: the image is shrunk to at most this many pixels on the longer side (``SfmOptions.max_side``)
        options: the SfM's settings: feature count, threads, RANSAC seed (None: the
            defaults)
        camera_model: "SIMPLE_RADIAL" or "SIMPLE_PINHOLE" (None: SIMPLE_RADIAL where ``sfm``'s camera
            model is, SIMPLE_PINHOLE otherwise)

    Returns:
        The registered image, or None with fewer than :data:`MIN_INLIERS` inliers.
    """
    import pycolmap

    opts = options or SfmOptions()
    model = camera_model or ("SIMPLE_RADIAL" if sfm.camera_model == "SIMPLE_RADIAL" else "SIMPLE_PINHOLE")
    if model not in ("SIMPLE_RADIAL", "SIMPLE_PINHOLE"):
        raise ValueError(f"camera_model must be SIMPLE_RADIAL or SIMPLE_PINHOLE, got {model!r}")
    xy, desc, (w, h) = extract_sift(image, max_side=max_side, max_features=opts.max_features,
                                    first_octave=sfm.first_octave, threads=opts.threads)
    pairs = match_to_points(sfm, desc)
    if len(pairs) < MIN_INLIERS:
        return None
    focal = float(prior_focal) if prior_focal is not None and np.isfinite(prior_focal) and prior_focal > 0 \
        else 1.2 * max(w, h)
    params = [focal, w / 2, h / 2] + ([0.0] if model == "SIMPLE_RADIAL" else [])
    camera = pycolmap.Camera.create_from_model_name(1, model, focal, w, h)
    camera.params = params
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = True
    estimation.ransac.max_error = MAX_ERROR_PX
    estimation.ransac.random_seed = opts.seed
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = True
    refinement.refine_extra_params = model == "SIMPLE_RADIAL"
    p2d = np.ascontiguousarray(xy[pairs[:, 0]], dtype=np.float64)
    p3d = np.ascontiguousarray(sfm.points[pairs[:, 1]], dtype=np.float64)
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3
    try:
        answer = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, camera, estimation, refinement)
    finally:
        pycolmap.logging.minloglevel = level
    if answer is None or int(answer["num_inliers"]) < MIN_INLIERS:
        return None
    w2c = np.eye(4)
    w2c[:3] = np.asarray(answer["cam_from_world"].matrix(), dtype=np.float64)
    k = np.asarray(camera.calibration_matrix(), dtype=np.float64)
    if not (np.isfinite(w2c).all() and np.isfinite(k).all() and k[0, 0] > 0):
        return None
    mask = np.asarray(answer["inlier_mask"], dtype=bool)
    dist = {"k1": float(camera.params[3])} if model == "SIMPLE_RADIAL" else None
    return RegisteredImage(intrinsics=k, extrinsics=w2c, size=(w, h), inliers=int(answer["num_inliers"]),
                           correspondences=len(pairs), distortion=dist, point_indices=pairs[mask, 1],
                           xy=p2d[mask])
