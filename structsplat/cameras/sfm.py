"""Structure from motion over every frame the input offers: COLMAP's pipeline through pycolmap.

:func:`run_sfm` writes the frames (already decoded, shrunk to at most ``max_side`` pixels on the
longer side) into a temporary folder and runs COLMAP's own steps on them: SIFT extraction
(``extract_features``, one shared camera where the frames come from one video or one camera and
size), matching (``match_exhaustive`` for small sets, ``match_sequential`` without loop detection for a
video's frames beyond that) and incremental mapping (``incremental_mapping``). The largest model is
kept. Beyond :attr:`SfmOptions.upsample_up_to` frames SIFT runs on the images as they are (about 7×
faster), and again on doubled ones where that registered too few of them (a sparse photo set). Its
poses, intrinsics, lens distortion and points come back as :class:`SfmResult`, in the order of the
frames given, with each frame's observations (which point, where) so that views can be chosen by
overlap (:mod:`structsplat.cameras.views`) and depths fitted to the points each view sees
(:mod:`structsplat.cameras.depth_fit`).

Two frames: COLMAP's mappers return no model for two images (the initial pair keeps no two-view
tracks by default). :func:`two_view_sfm` then takes the verified matches from the same database and
pycolmap's ``estimate_two_view_geometry`` with ``compute_relative_pose`` on two pinhole cameras whose
focal length is a prior (the network's, or 1.2× the longer side as COLMAP assumes without EXIF), and
triangulates the inliers with OpenCV's ``triangulatePoints`` (kept only in front of both cameras,
within 4 px and at 1° of parallax or more; at least
:data:`MIN_TWO_VIEW_POINTS` of them). The verified pairs are tried by their number of inlier
matches, up to :data:`TWO_VIEW_TRIES`, until one triangulates: where the mapper keeps no model of more
frames either, the best pair is often two near-identical frames. The mapper's initial-pair calls were
the other way; they refine the focal length freely on two views, which drifts (590 for a true 400 in
pycolmap's own check), so the prior is held fixed here instead.

Conventions (``docs/conventions.md``): intrinsics in pixels of the image SfM saw
(``SfmResult.sizes``), pixel (0, 0)'s centre at (0.5, 0.5) as in COLMAP; extrinsics world-to-camera,
OpenCV axes, in SfM's arbitrary world and scale.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

__all__ = ["MIN_TWO_VIEW_POINTS", "SfmError", "SfmOptions", "SfmResult", "extract_and_match", "run_sfm", "two_view_sfm", "verified_pairs"]


class SfmError(RuntimeError):
    """Structure from motion could not register two frames (textureless, static or too few frames)."""


@dataclass
class SfmOptions:
    """Settings of :func:`run_sfm`.

    Args:
        max_side: frames are shrunk to at most this many pixels on the longer side
        max_features: SIFT features per frame
        first_octave: SIFT's first octave: -1 (the image doubled first, COLMAP's default: about 2.5× the
            points), 0 (as it is: extraction about 7× and the whole SfM about 4× faster on 50 video
            frames, ``bench/sfm.py``), or None: -1 up to ``upsample_up_to`` frames, 0 beyond
        upsample_up_to: the most frames for which ``first_octave=None`` doubles the images
        upsample_retry_below: with ``first_octave=None`` and more frames than ``upsample_up_to``, SfM runs
            again on doubled images where it registered fewer than this fraction of the frames, and the
            result that registers more is kept: sparse photo sets need the features (11 of 17 frames of
            a wide-baseline capture registered instead of 5), a video's overlapping frames do not, so only
            a poor first run pays for the slower extraction
        exhaustive_up_to: match every pair up to this many frames, sequentially beyond (videos only;
            photos are always matched exhaustively)
        sequential_overlap: sequential matching pairs each frame with this many following ones
        min_model_size: fewest registered frames for COLMAP to keep a model
        seed: random seed of the mapper's RANSAC (with the thread count, a run is repeatable)
        threads: threads of extraction, matching and mapping. 1 by default: with more, COLMAP's results
            change from run to run (the fox photos' poses by about 1e-4: features, pairs and RANSAC draws
            are ordered as the threads finish), and a scene must come out the same wherever it runs (a
            local batch and a Ray worker, bit for bit); on the 12 fox photos 2 threads save 1.4 s of 10 s
            on a busy 2-core machine (``bench/sfm.py --threads``)
    """

    max_side: int = 640
    max_features: int = 4096
    first_octave: int | None = None
    upsample_up_to: int = 16
    upsample_retry_below: float = 0.8
    exhaustive_up_to: int = 40
    sequential_overlap: int = 10
    min_model_size: int = 2
    seed: int = 0
    threads: int = 1

    def octave_for(self, frames: int) -> int:
        """SIFT's first octave for a set of ``frames`` frames (see ``first_octave``)."""
        if self.first_octave is not None:
            return self.first_octave
        return -1 if frames <= self.upsample_up_to else 0


@dataclass
class SfmResult:
    """Cameras and points that SfM found for a set of frames, in the order the frames were given.

    Args:
        names: the frames' names [F]
        sizes: (width, height) of each frame as SfM saw it [F]
        registered: whether SfM placed the frame [F]
        intrinsics: pixel intrinsics at ``sizes`` (NaN where not registered) [F, 3, 3]
        extrinsics: world-to-camera, OpenCV axes (NaN where not registered) [F, 4, 4]
        distortion: the camera model's distortion coefficients by name (None: none) [F]
        points: triangulated points, SfM's world [P, 3]
        colors: their colours, RGB uint8 [P, 3]
        observations: per frame, the indices into ``points`` it sees and where, in pixels at its size
            ``(point_index [k], xy [k, 2])`` [F]
        method: "incremental" or "two-view"
        camera_model: COLMAP's camera model name
        seconds: wall time per step (extract, match, map)
        pair: the two-view path's frames and matched keypoints ``(i, j, x1 [M, 2], x2 [M, 2])`` (None otherwise)
        descriptors: per frame, the SIFT descriptors of its observations, in their order, uint8 [k, 128]
            (for registering other images against the points) [F]
        kept: the two-view path's matches that became points [P]
        first_octave: SIFT's first octave the frames were extracted with (images registered against
            the result use the same)
        focal_prior: where the focal length SfM started from came from: "exif", "network" (the
            two-view path solved again with the network's) or "default" (1.2× the longer side)
    """

    names: list[str]
    sizes: list[tuple[int, int]]
    registered: list[bool]
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    distortion: list[dict[str, float] | None]
    points: np.ndarray
    colors: np.ndarray
    observations: list[tuple[np.ndarray, np.ndarray]]
    method: str
    camera_model: str = "SIMPLE_RADIAL"
    seconds: dict[str, float] = field(default_factory=dict)
    pair: tuple[int, int, np.ndarray, np.ndarray] | None = None
    descriptors: list[np.ndarray] | None = None
    kept: np.ndarray | None = None
    first_octave: int = -1
    focal_prior: str = "default"

    def with_focal(self, focal: float | None) -> SfmResult:
        """A two-view result solved again with ``focal`` (pixels at ``sizes``) as the prior (itself otherwise,
        and for None)."""
        if self.pair is None or focal is None:
            return self
        i, j, x1, x2 = self.pair
        again = two_view_sfm(x1, x2, self.sizes, i, j, self.names, focal)
        again.seconds, again.first_octave, again.focal_prior = self.seconds, self.first_octave, "network"
        if self.descriptors is not None and self.kept is not None:
            full1 = np.zeros((len(x1), 128), np.uint8)
            full2 = np.zeros((len(x1), 128), np.uint8)
            full1[self.kept], full2[self.kept] = self.descriptors[i], self.descriptors[j]
            again.descriptors = _pair_descriptors(again, i, j, full1, full2)
        return again

    @property
    def num_registered(self) -> int:
        return int(sum(self.registered))

    def covisibility(self) -> np.ndarray:
        """How many points each pair of frames shares [F, F] (the diagonal: each frame's own count)."""
        f, p = len(self.names), len(self.points)
        seen = np.zeros((f, p), dtype=np.float32)
        for i, (idx, _) in enumerate(self.observations):
            seen[i, idx] = 1.0
        return (seen @ seen.T).astype(np.int64)

    def summary(self) -> dict:
        """JSON-ready record for ``report.json``."""
        return {"method": self.method, "frames": len(self.names), "registered": self.num_registered,
                "points": int(len(self.points)), "camera_model": self.camera_model, "focal_prior": self.focal_prior,
                "unregistered": [n for n, r in zip(self.names, self.registered, strict=True) if not r],
                "seconds": {k: round(v, 3) for k, v in self.seconds.items()}}


def _shrink(image: np.ndarray, max_side: int) -> np.ndarray:
    """An RGB float [0, 1] or uint8 frame as uint8 BGR, at most ``max_side`` on the longer side."""
    img = image if image.dtype == np.uint8 else (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    h, w = img.shape[:2]
    f = max_side / max(h, w)
    if f < 1:
        img = cv2.resize(img, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)


def _write_frames(folder: Path, images: Sequence[np.ndarray], max_side: int) -> tuple[list[str], list[tuple[int, int]]]:
    files, sizes = [], []
    for i, image in enumerate(images):
        bgr = _shrink(image, max_side)
        name = f"{i:05d}.png"  # lossless: SIFT sees the pixels the model's views come from
        if not cv2.imwrite(str(folder / name), bgr):
            raise OSError(f"{folder / name}: could not write a frame for SfM")
        files.append(name)
        sizes.append((int(bgr.shape[1]), int(bgr.shape[0])))
    return files, sizes


_DISTORTION_NAMES = {"SIMPLE_RADIAL": ("k1",), "RADIAL": ("k1", "k2"), "OPENCV": ("k1", "k2", "p1", "p2")}


def _camera_arrays(camera) -> tuple[np.ndarray, dict[str, float] | None]:
    k = np.asarray(camera.calibration_matrix(), dtype=np.float64)
    names = _DISTORTION_NAMES.get(camera.model_name, ())
    params = np.asarray(camera.params, dtype=np.float64)
    extra = params[len(params) - len(names):] if names else []
    dist = {n: float(v) for n, v in zip(names, extra, strict=True) if v != 0.0}
    return k, dist or None


def _from_reconstruction(rec, files: list[str], names: list[str], sizes: list[tuple[int, int]]) -> SfmResult:
    f = len(files)
    k_all = np.full((f, 3, 3), np.nan)
    e_all = np.full((f, 4, 4), np.nan)
    registered = [False] * f
    distortion: list[dict[str, float] | None] = [None] * f
    point_ids = sorted(rec.points3D.keys())
    index_of = {pid: i for i, pid in enumerate(point_ids)}
    points = np.array([rec.points3D[pid].xyz for pid in point_ids], dtype=np.float64).reshape(-1, 3)
    colors = np.array([rec.points3D[pid].color for pid in point_ids], dtype=np.uint8).reshape(-1, 3)
    obs: list[tuple[np.ndarray, np.ndarray]] = [(np.zeros(0, np.int64), np.zeros((0, 2)))] * f
    slot = {name: i for i, name in enumerate(files)}
    model = "SIMPLE_RADIAL"
    for image in rec.images.values():
        i = slot.get(image.name)
        if i is None or not image.has_pose:
            continue
        camera = rec.cameras[image.camera_id]
        model = camera.model_name
        k_all[i], distortion[i] = _camera_arrays(camera)
        e_all[i] = np.eye(4)
        e_all[i, :3] = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        registered[i] = True
        idx, xy = [], []
        for p2d in image.points2D:
            if p2d.has_point3D():
                idx.append(index_of[p2d.point3D_id])
                xy.append(p2d.xy)
        obs[i] = (np.asarray(idx, dtype=np.int64), np.asarray(xy, dtype=np.float64).reshape(-1, 2))
    return SfmResult(names=list(names), sizes=sizes, registered=registered, intrinsics=k_all, extrinsics=e_all,
                     distortion=distortion, points=points, colors=colors, observations=obs,
                     method="incremental", camera_model=model)


def run_sfm(images: Sequence[np.ndarray], names: Sequence[str], *, video: bool = False,
            shared_camera: bool = True, options: SfmOptions | None = None,
            prior_focal: float | None = None) -> SfmResult:
    """COLMAP's incremental SfM over ``images`` (see the module doc).

    Args:
        images: the frames, RGB float in [0, 1] or uint8 [H, W, 3] each [F]
        names: their names (kept in the result) [F]
        video: the frames are a video's, in order (sequential matching beyond ``exhaustive_up_to``)
        shared_camera: one camera for all frames (a video, or photos of one camera and size)
        options: settings
        prior_focal: the focal length in pixels of the frames as given (e.g. from EXIF): the shared
            camera's starting value for the mapper, and the two-view path's (None: 1.2× the longer side)

    Returns:
        The largest model, or the two-view result where the mapper keeps none (the better of two runs
        where ``SfmOptions.upsample_retry_below`` asks for a second one on doubled images).

    Raises:
        SfmError: fewer than two frames could be registered.
    """
    opts = options or SfmOptions()
    if len(images) < 2:
        raise SfmError(f"structure from motion needs two frames or more, got {len(images)}")
    octave = opts.octave_for(len(images))
    try:
        result = _solve(images, names, replace(opts, first_octave=octave), video, shared_camera, prior_focal)
    except SfmError:
        if opts.first_octave is not None or octave == -1:
            raise
        result = None
    if opts.first_octave is None and octave == 0 and (
            result is None or result.num_registered < opts.upsample_retry_below * len(images)):
        try:
            again = _solve(images, names, replace(opts, first_octave=-1), video, shared_camera, prior_focal)
        except SfmError:
            if result is None:
                raise
            again = None
        if again is not None and (result is None or (again.num_registered, len(again.points))
                                  > (result.num_registered, len(result.points))):
            again.seconds = {**{f"{k}_octave0": v for k, v in (result.seconds if result else {}).items()},
                             **again.seconds}
            result = again
    return result


def _solve(images: Sequence[np.ndarray], names: Sequence[str], opts: SfmOptions, video: bool, shared_camera: bool,
           prior_focal: float | None) -> SfmResult:
    """One run of the pipeline at ``opts.first_octave`` (set)."""
    import pycolmap

    work = Path(tempfile.mkdtemp(prefix="structsplat-sfm-"))
    seconds: dict[str, float] = {}
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3  # COLMAP's own log lines (glog) would flood the progress bar; errors raise
    try:
        db, image_dir, files, sizes = extract_and_match(work, images, opts, video=video, shared_camera=shared_camera,
                                                        seconds=seconds, prior_focal=prior_focal)
        t2 = time.perf_counter()
        mapping = pycolmap.IncrementalPipelineOptions()
        mapping.min_model_size = opts.min_model_size
        mapping.random_seed = opts.seed
        mapping.num_threads = opts.threads
        models = pycolmap.incremental_mapping(db, image_dir, work / "sparse", mapping)
        seconds["map"] = time.perf_counter() - t2
        best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), default=None)
        if best is not None and best.num_reg_images() >= 2:
            result = _from_reconstruction(best, files, list(names), sizes)
            result.descriptors = _observed_descriptors(db, files, best)
        else:
            t3 = time.perf_counter()
            result = _two_view_from_database(db, files, list(names), sizes, prior_focal)
            seconds["two_view"] = time.perf_counter() - t3
        result.seconds = seconds
        result.first_octave = opts.octave_for(len(files))
        return result
    finally:
        pycolmap.logging.minloglevel = level
        shutil.rmtree(work, ignore_errors=True)


def extract_and_match(work: Path, images: Sequence[np.ndarray], opts: SfmOptions, *, video: bool, shared_camera: bool,
                      seconds: dict[str, float] | None = None,
                      prior_focal: float | None = None) -> tuple[Path, Path, list[str], list[tuple[int, int]]]:
    """Write the frames into ``work/images``, extract SIFT into ``work/database.db`` and match them.

    Args:
        work: an empty folder
        images: the frames, RGB float in [0, 1] or uint8 [H, W, 3] each [F]
        opts: settings
        video: the frames are a video's, in order
        shared_camera: one camera for all frames
        seconds: receives the time of each step ("extract", "match")
        prior_focal: the shared camera's focal length in pixels, as COLMAP takes an EXIF focal length
            (a prior the mapper refines; None: COLMAP's 1.2× the longer side)

    Returns:
        ``(database, image folder, the frames' file names there, their (width, height))``.
    """
    import pycolmap

    seconds = {} if seconds is None else seconds
    t0 = time.perf_counter()
    image_dir = work / "images"
    image_dir.mkdir()
    files, sizes = _write_frames(image_dir, images, opts.max_side)
    db = work / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_side
    extraction.num_threads = opts.threads
    extraction.sift.max_num_features = opts.max_features
    extraction.sift.first_octave = opts.octave_for(len(files))
    mode = pycolmap.CameraMode.SINGLE if shared_camera else pycolmap.CameraMode.PER_IMAGE
    reader = pycolmap.ImageReaderOptions()
    if prior_focal is not None and shared_camera and len({tuple(sz) for sz in sizes}) == 1:
        w, h = sizes[0]
        reader.camera_params = f"{prior_focal},{w / 2},{h / 2},0"  # SIMPLE_RADIAL: f, cx, cy, k
    pycolmap.extract_features(db, image_dir, camera_mode=mode, reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    seconds["extract"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = opts.threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = opts.seed  # -1 (COLMAP's default) seeds from the clock: runs would differ
    if video and len(files) > opts.exhaustive_up_to:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = opts.sequential_overlap
        pairing.loop_detection = False
        pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    seconds["match"] = time.perf_counter() - t1
    return db, image_dir, files, sizes


def _observed_descriptors(db_path: Path, files: list[str], rec) -> list[np.ndarray]:
    """Each frame's descriptors of the keypoints that observe a point, in the order of its observations."""
    import pycolmap

    out = [np.zeros((0, 128), np.uint8)] * len(files)
    slot = {name: i for i, name in enumerate(files)}
    db = pycolmap.Database.open(str(db_path))
    try:
        for image in rec.images.values():
            i = slot.get(image.name)
            if i is None or not image.has_pose:
                continue
            desc = np.asarray(db.read_descriptors(image.image_id).data)
            keep = [k for k, p2d in enumerate(image.points2D) if p2d.has_point3D()]
            out[i] = desc[keep]
    finally:
        db.close()
    return out


def verified_pairs(db) -> list[tuple[int, int, np.ndarray]]:
    """Every verified image pair of an open COLMAP database: ``(image_id1, image_id2, inlier matches [M, 2])``."""
    out = []
    pairs = db.read_two_view_geometries()
    items = zip(*pairs, strict=True) if isinstance(pairs, tuple) else pairs.items()
    for pair_ids, geometry in items:
        m = np.asarray(geometry.inlier_matches)
        if len(m):
            i1, i2 = pair_ids if isinstance(pair_ids, tuple) else _pair_from_id(int(pair_ids))
            out.append((int(i1), int(i2), m))
    return out


def _pair_from_id(pair_id: int) -> tuple[int, int]:
    """COLMAP's pair id (``2147483647·id1 + id2``) back to the two image ids."""
    image_id2 = pair_id % 2147483647
    return (pair_id - image_id2) // 2147483647, image_id2


TWO_VIEW_TRIES = 5
"""Verified pairs tried, most inlier matches first, before the two-view path gives up: the pair with the
most matches is often two near-identical frames (a video's neighbours) that triangulate nothing."""


MIN_TWO_VIEW_POINTS = 30
"""Fewest points a two-view result keeps, as many as an image needs to register against SfM points
(:data:`structsplat.cameras.register.MIN_INLIERS`). A relative pose that only a handful of matches
agree with is a guess, and most of those matches then fall outside the 4 px and 1° of
:func:`_good_points`: pairs 30° and 80° apart of two facades, 56 and 38 verified matches, kept 15 and
19 points under rotations 14° and 15° from the truth. Fewer points: the pair is not solved, and the
views keep the network's cameras (``reconstruct``, ``eval --cameras auto``) rather than a wrong pose."""


def _two_view_from_database(db_path: Path, files: list[str], names: list[str], sizes: list[tuple[int, int]],
                            prior_focal: float | None) -> SfmResult:
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        pairs = sorted(verified_pairs(db), key=lambda p: -len(p[2]))
        by_id = {img.image_id: img.name for img in db.read_all_images()}
        error: SfmError | None = None  # the best pair's, where every pair tried fails
        for id1, id2, matches in pairs[:TWO_VIEW_TRIES]:
            if len(matches) < 15:
                break
            kp1 = np.asarray(db.read_keypoints(id1))[:, :2].astype(np.float64)
            kp2 = np.asarray(db.read_keypoints(id2))[:, :2].astype(np.float64)
            i, j = files.index(by_id[id1]), files.index(by_id[id2])
            try:
                result = two_view_sfm(kp1[matches[:, 0]], kp2[matches[:, 1]], sizes, i, j, names, prior_focal)
            except SfmError as exc:
                error = error or exc
                continue
            d1 = np.asarray(db.read_descriptors(id1).data)[matches[:, 0]]
            d2 = np.asarray(db.read_descriptors(id2).data)[matches[:, 1]]
            result.pair = (i, j, kp1[matches[:, 0]], kp2[matches[:, 1]])
            result.descriptors = _pair_descriptors(result, i, j, d1, d2)
            return result
        raise error or SfmError(f"structure from motion registered no two frames ({len(pairs[0][2]) if pairs else 0} "
                                "verified matches at best; textureless, static or unrelated frames)")
    finally:
        db.close()


def _pair_descriptors(result: SfmResult, i: int, j: int, d1: np.ndarray, d2: np.ndarray) -> list[np.ndarray]:
    """Descriptors of a two-view result's observations (``result.kept``: which matches became points)."""
    out = [np.zeros((0, 128), np.uint8)] * len(result.names)
    out[i], out[j] = d1[result.kept], d2[result.kept]
    return out


def two_view_sfm(x1: np.ndarray, x2: np.ndarray, sizes: list[tuple[int, int]], i: int, j: int,
                 names: list[str], prior_focal: float | None) -> SfmResult:
    """Cameras and points of frames ``i`` and ``j`` from their matches alone (the module doc).

    Args:
        x1: matched keypoints in frame i, pixels (centre of pixel (0, 0) at (0.5, 0.5)) [M, 2]
        x2: the same matches in frame j [M, 2]
        sizes: (width, height) of every frame [F]
        i: the first frame (the world is its camera)
        j: the second frame
        names: the frames' names [F]
        prior_focal: focal length in pixels at ``sizes`` (None: 1.2× the longer side)
    """
    import pycolmap

    cams, ks = [], []
    for idx in (i, j):
        w, h = sizes[idx]
        f = prior_focal if prior_focal is not None else 1.2 * max(w, h)
        cams.append(pycolmap.Camera.create_from_model_name(idx + 1, "PINHOLE", float(f), int(w), int(h)))
        ks.append(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]))
    geo_opts = pycolmap.TwoViewGeometryOptions()
    geo_opts.compute_relative_pose = True
    geo_opts.ransac.random_seed = 0
    m = np.stack([np.arange(len(x1)), np.arange(len(x1))], axis=1).astype(np.uint32)
    geo = pycolmap.estimate_two_view_geometry(cams[0], x1, cams[1], x2, m, geo_opts)
    inl = np.asarray(geo.inlier_matches)
    if len(inl) < 15:
        raise SfmError(f"structure from motion: frames {names[i]!r} and {names[j]!r} share {len(inl)} consistent "
                       "matches (15 needed)")
    pose = np.asarray(geo.cam2_from_cam1.matrix(), dtype=np.float64)
    if not np.isfinite(pose).all() or np.linalg.norm(pose[:, 3]) < 1e-9:
        raise SfmError(f"structure from motion: frames {names[i]!r} and {names[j]!r} show no camera motion "
                       "(a rotation only, or a static camera)")
    a, b = x1[inl[:, 0]], x2[inl[:, 1]]
    p1 = ks[0] @ np.hstack([np.eye(3), np.zeros((3, 1))])
    p2 = ks[1] @ pose
    hom = cv2.triangulatePoints(p1, p2, a.T, b.T)  # both in COLMAP's pixel frame, as K
    pts = (hom[:3] / hom[3]).T
    keep = _good_points(pts, a, b, ks, pose)
    if keep.sum() < MIN_TWO_VIEW_POINTS:
        raise SfmError(f"structure from motion: frames {names[i]!r} and {names[j]!r} triangulate {int(keep.sum())} "
                       f"points ({MIN_TWO_VIEW_POINTS} needed: too little parallax, or too few matches for their pose)")
    kept = inl[:, 0][keep]  # which of the given matches became points
    pts, a, b = pts[keep], a[keep], b[keep]
    f = len(names)
    k_all = np.full((f, 3, 3), np.nan)
    e_all = np.full((f, 4, 4), np.nan)
    k_all[i], k_all[j] = ks
    e_all[i] = np.eye(4)
    e_all[j] = np.vstack([pose, [0, 0, 0, 1]])
    registered = [n in (i, j) for n in range(f)]
    obs = [(np.zeros(0, np.int64), np.zeros((0, 2)))] * f
    idx = np.arange(len(pts))
    obs[i], obs[j] = (idx, a), (idx, b)
    return SfmResult(names=list(names), sizes=sizes, registered=registered, intrinsics=k_all, extrinsics=e_all,
                     distortion=[None] * f, points=pts, colors=np.full((len(pts), 3), 128, np.uint8),
                     observations=obs, method="two-view", camera_model="PINHOLE", pair=(i, j, x1, x2),
                     kept=kept)


def _good_points(pts: np.ndarray, a: np.ndarray, b: np.ndarray, ks: list[np.ndarray], pose: np.ndarray,
                 max_px: float = 4.0, min_angle_deg: float = 1.0) -> np.ndarray:
    """Points in front of both cameras, within ``max_px`` of both keypoints, with enough parallax [M]."""
    c2 = pts @ pose[:, :3].T + pose[:, 3]
    ok = (pts[:, 2] > 0) & (c2[:, 2] > 0)
    for k, cam, x in ((ks[0], pts, a), (ks[1], c2, b)):
        proj = cam @ k.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = proj[:, :2] / proj[:, 2:3]
        ok &= np.linalg.norm(uv - x, axis=1) < max_px
    centre2 = -pose[:, :3].T @ pose[:, 3]
    r1 = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    r2 = pts - centre2
    r2 /= np.linalg.norm(r2, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip((r1 * r2).sum(1), -1, 1)))
    return ok & (angle >= min_angle_deg)

