"""Before the model loads: SfM over the frames the input offers, and the model's views chosen among them.

:func:`prepare_views` is the input stage of ``reconstruct`` (and of ``batch``, which runs it ahead):

- ``cameras="network"``: the views are sampled from the input as before (no SfM);
- ``cameras="sfm"`` or ``"auto"``: up to ``max_frames`` frames, evenly over the range the options keep,
  are decoded at most ``SfmOptions.max_side`` pixels on the longer side and given to
  :func:`structsplat.cameras.sfm.run_sfm` (one shared camera for a video, or for photos of one size);
  the model's views are then chosen among the registered frames (``strategy="auto"``: by overlap,
  :mod:`structsplat.cameras.views`; ``uniform``, ``sharp`` and ``spread`` sample the registered frames).
  Where SfM registers fewer frames than the views asked, the views are filled with unregistered
  frames (they keep the network's camera; a notice names them). Where SfM registers none, ``sfm``
  fails with one line and ``auto`` falls back to the network's cameras, with a notice;
- any other value is a camera file or folder (:mod:`structsplat.cameras.known`): the input's images
  are matched to its cameras by file name before anything is decoded (a missing or extra image, or a
  size that differs, fails with one line), and points are triangulated with the given cameras
  (:mod:`structsplat.cameras.triangulate`); the views are then chosen as with SfM.

``cameras="matched"`` is a deprecated alias of ``"auto"`` (:mod:`structsplat.cameras.choice`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from structsplat.errors import StructsplatError
from structsplat.inputs.frames import (
    DECODE_MIN_SIDE,
    Frame,
    gather_frames,
    image_size,
    load_frames,
    load_image,
    with_reason,
)
from structsplat.inputs.selection import check_distinct, in_range, sample_views

from .choice import CAMERA_CHOICES, undeprecated_cameras
from .known import match_known_cameras, read_known_cameras
from .sfm import SfmError, SfmOptions, SfmResult, run_sfm
from .triangulate import sfm_from_known
from .views import choose_overlapping

__all__ = ["CAMERA_KEYWORDS", "SFM_CAMERAS", "PreparedViews", "cached_sfm", "decode_small", "exif_focal",
           "prepare_views"]

#: camera choices that run SfM
SFM_CAMERAS = ("auto", "sfm")
#: the camera choices that are not a file
CAMERA_KEYWORDS = CAMERA_CHOICES
#: most frames SfM sees (evenly chosen beyond it)
MAX_SFM_FRAMES = 60


@dataclass
class PreparedViews:
    """The model's views, decoded, and the SfM they were chosen from.

    Unpacks as ``frames, images`` (what :func:`structsplat.pipeline.load_views` returned before SfM).

    Args:
        frames: the model's views, with why each was chosen [S]
        images: their decoded RGB float32 images [H, W, 3] [S]
        sfm: SfM over ``sfm_frames`` (None: no SfM ran or it registered nothing)
        sfm_frames: the frames SfM saw [F]
        positions: each view's position in ``sfm_frames`` [S]
        notes: one-line notices for the user (fallbacks, unregistered views)
        seconds: time of the SfM stage (decode and SfM)
    """

    frames: list[Frame]
    images: list[np.ndarray]
    sfm: SfmResult | None = None
    sfm_frames: list[Frame] = field(default_factory=list)
    positions: list[int] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def __iter__(self) -> Iterator:
        yield self.frames
        yield self.images


def decode_small(frames: list[Frame], max_side: int) -> list[np.ndarray]:
    """The frames as uint8 RGB, shrunk to at most ``max_side`` on the longer side (videos in the decoder)."""
    import cv2

    if frames and frames[0].video:
        from structsplat.inputs.video import probe_video

        info = probe_video(frames[0].source)
        f = min(1.0, max_side / max(info.width, info.height))
        size = (max(1, round(info.height * f)), max(1, round(info.width * f)))
        return [(np.clip(im, 0, 1) * 255 + 0.5).astype(np.uint8) for im in load_frames(frames, size=size)]
    out = []
    for frame in frames:
        image = load_image(frame.source, min_side=max_side)
        h, w = image.shape[:2]
        f = max_side / max(h, w)
        if f < 1:
            image = cv2.resize(image, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
        out.append((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8))
    return out


def prepare_views(inputs: str | os.PathLike, *, views: int | str = 2, strategy: str = "auto",
                  start: int | float | str | None = None, end: int | float | str | None = None, every: int = 1,
                  skip_bad: bool = False, cameras: str = "auto", sfm_options: SfmOptions | None = None,
                  max_frames: int = MAX_SFM_FRAMES, max_views: int = 8) -> PreparedViews:
    """Gather the input's frames, run SfM where the cameras come from it, choose and decode the views.

    Args:
        inputs: a folder of images, a glob, a list file, an image or a video
        views: the model's views, or "auto": as many as SfM registered, up to ``max_views`` (2 without SfM)
        strategy: "auto" (by overlap where SfM runs, else uniform), "uniform", "sharp" or "spread"
        start: first frame or time considered
        end: last frame or time considered
        every: consider only every K-th frame
        skip_bad: skip unreadable images instead of failing
        cameras: "auto", "sfm", "network", or a camera file or folder ("matched": "auto", deprecated)
        sfm_options: SfM settings
        max_frames: most frames SfM sees
        max_views: the most views "auto" gives (:func:`structsplat.models.view_budget.auto_views`)

    Returns:
        The views and the SfM they came from.
    """
    cameras = undeprecated_cameras(cameras)
    auto = views == "auto"
    if auto:
        views = 2  # at least; resolved once SfM says how many frames it placed
    elif not isinstance(views, int) or isinstance(views, bool):
        raise StructsplatError(f"views must be a whole number or 'auto', got {views!r}")
    candidates = gather_frames(inputs, min_frames=views, skip_bad=skip_bad)
    if cameras not in CAMERA_KEYWORDS:
        return _known(candidates, cameras, views=views, strategy=strategy, start=start, end=end, every=every,
                      opts=sfm_options or SfmOptions(), max_frames=max_frames, auto_max=max_views if auto else None)
    if cameras not in SFM_CAMERAS:
        return _sampled(candidates, views, "uniform" if strategy == "auto" else strategy, start, end, every)
    t0 = time.perf_counter()
    opts = sfm_options or SfmOptions()
    sfm_frames = _sfm_frames(candidates, views, start, end, every, max_frames)
    try:
        sfm = cached_sfm(sfm_frames, opts)
    except SfmError as exc:
        if cameras == "sfm":
            raise StructsplatError(f"{os.fspath(inputs)}: {exc}; try --cameras network") from None
        prepared = _sampled(candidates, views, "uniform" if strategy == "auto" else strategy, start, end, every)
        prepared.notes.append(f"cameras: {exc}; the views keep the network's cameras")
        prepared.seconds = time.perf_counter() - t0
        return prepared
    return _choose(sfm, sfm_frames, views, strategy, t0, max_views if auto else None)


_CACHE: dict[tuple, SfmResult | SfmError] = {}
_CACHE_SIZE = 4


def _frame_key(frames: list[Frame], opts: SfmOptions) -> tuple | None:
    """What an SfM result depends on: the files (path, size, modification time), the frames, the settings."""
    try:
        files = tuple(sorted({(str(f.source.resolve()), f.source.stat().st_size, f.source.stat().st_mtime_ns)
                              for f in frames}))
    except OSError:
        return None
    return files, tuple((str(f.source), f.index) for f in frames), repr(opts)


def cached_sfm(frames: list[Frame], opts: SfmOptions) -> SfmResult:
    """:func:`run_sfm` on the frames, remembered for the last few inputs of this process.

    A loop over the same input (the Python API with other ``views``, a test suite, ``batch`` retrying)
    then pays for SfM once; the key holds each file's size and modification time, so a changed file is
    solved again. Results are returned as stored: callers must not change them.
    """
    key = _frame_key(frames, opts)
    hit = _CACHE.get(key) if key is not None else None
    if hit is None:
        small = decode_small(frames, opts.max_side)
        video = bool(frames[0].video)
        shared = video or len({im.shape[:2] for im in small}) == 1
        focal = None if video or not shared else exif_focal(frames, small[0].shape[:2])
        try:
            hit = run_sfm(small, [f.name for f in frames], video=video, shared_camera=shared, options=opts,
                          prior_focal=focal)
            if focal is not None:
                hit.focal_prior = "exif"
        except SfmError as exc:
            hit = exc
        if key is not None:
            _CACHE[key] = hit
            while len(_CACHE) > _CACHE_SIZE:
                _CACHE.pop(next(iter(_CACHE)))
    if isinstance(hit, SfmError):
        raise SfmError(str(hit))
    return hit


#: the diagonal of a 35 mm film frame (36 × 24 mm), which EXIF's 35-mm-equivalent focal length refers to
FILM_DIAGONAL_MM = 43.2666


def exif_focal(frames: list[Frame], size: tuple[int, int]) -> float | None:
    """The photos' shared focal length in pixels at ``size`` (height, width), from EXIF, or None.

    Read from ``FocalLengthIn35mmFilm`` (the 35-mm-equivalent focal length: pixels = f35 · diagonal /
    43.27 mm, whatever the sensor), as phones and most cameras write it; None where a photo lacks it or
    the photos disagree (zoom, another camera): SfM then starts from COLMAP's guess.
    """
    from PIL import Image

    values = set()
    for frame in frames:
        try:
            with Image.open(frame.source) as im:
                exif = im.getexif().get_ifd(0x8769)  # the Exif sub-IFD
                f35 = exif.get(0xA405)
        except (OSError, ValueError, SyntaxError):
            return None
        if not f35:
            return None
        values.add(float(f35))
    if len(values) != 1:
        return None
    h, w = size
    return values.pop() * float(np.hypot(h, w)) / FILM_DIAGONAL_MM


def _choose(sfm: SfmResult, sfm_frames: list[Frame], views: int, strategy: str, t0: float,
            auto_max: int | None = None) -> PreparedViews:
    """The model's views among the frames SfM saw (the module doc), decoded; ``auto_max``: ``--views auto``'s
    limit (the views are then as many registered frames as it allows)."""
    registered = [i for i, r in enumerate(sfm.registered) if r]
    notes: list[str] = []
    if auto_max is not None:
        views = max(views, min(auto_max, len(registered)))
    if len(registered) >= views:
        if strategy == "auto":
            picks = choose_overlapping(sfm, views)
            positions = [p.index for p in picks]
            chosen = [with_reason(sfm_frames[p.index], p.reason, p.score) for p in picks]
        else:
            sub = sample_views([sfm_frames[i] for i in registered], views, strategy)
            where = {(f.source, f.index): i for i, f in enumerate(sfm_frames)}
            positions = [where[(f.source, f.index)] for f in sub]
            chosen = sub
    else:
        rest = [i for i in range(len(sfm_frames)) if not sfm.registered[i]]
        extra = [rest[int(k)] for k in np.round(np.linspace(0, len(rest) - 1, views - len(registered)))]
        positions = sorted(registered + extra)
        chosen = [with_reason(sfm_frames[i], "registered by SfM" if sfm.registered[i] else
                              "not registered by SfM: keeps the network's camera") for i in positions]
        names = [sfm_frames[i].name for i in extra]
        notes.append(f"cameras: SfM registered {len(registered)} of {len(sfm_frames)} frames; {len(extra)} views "
                     f"keep the network's camera ({', '.join(names[:3])}{' ...' if len(names) > 3 else ''})")
    images = load_frames(chosen, min_side=DECODE_MIN_SIDE)
    check_distinct(chosen, images)
    return PreparedViews(chosen, images, sfm, sfm_frames, positions, notes, time.perf_counter() - t0)


def _known(candidates: list[Frame], cameras: str, *, views: int, strategy: str, start, end, every: int,
           opts: SfmOptions, max_frames: int, auto_max: int | None) -> PreparedViews:
    """Views of an input whose cameras a file gives (the module doc)."""
    t0 = time.perf_counter()
    if candidates[0].video:
        raise StructsplatError(f"--cameras {cameras}: the input is a video; cameras from a file need the images "
                               "they name (extract the frames to a folder first)")
    known = read_known_cameras(cameras)
    sizes = [(w, h) for h, w in (image_size(f.source) for f in candidates)]  # as decoded: EXIF applied
    k_all, e_all = match_known_cameras(known, [f.source for f in candidates], sizes)
    sfm_frames = _sfm_frames(candidates, views, start, end, every, max_frames)
    at = [f.index for f in sfm_frames]  # gather_frames numbers images by their position
    small = decode_small(sfm_frames, opts.max_side)
    sfm = sfm_from_known(small, [f.name for f in sfm_frames], k_all[at], e_all[at], [sizes[i] for i in at],
                         options=opts)
    return _choose(sfm, sfm_frames, views, strategy, t0, auto_max)


def _sfm_frames(candidates: list[Frame], views: int, start, end, every: int, max_frames: int) -> list[Frame]:
    """The frames SfM sees: every frame the range and ``every`` keep, evenly chosen beyond ``max_frames``."""
    pool = in_range(candidates, start, end)[::every]
    return sample_views(candidates, min(max_frames, max(len(pool), views)), "uniform", start=start, end=end,
                        every=every)


def _sampled(candidates: list[Frame], views: int, strategy: str, start, end, every: int) -> PreparedViews:
    chosen = sample_views(candidates, views, strategy, start=start, end=end, every=every)
    images = load_frames(chosen, min_side=DECODE_MIN_SIDE)  # a 12000x9000 photo decodes at 1/4
    check_distinct(chosen, images)
    return PreparedViews(chosen, images)

