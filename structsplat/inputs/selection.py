"""View sampling: which of the candidate frames the model sees, and why.

``sample_views`` first restricts the candidates to a range (``start``/``end`` as frame numbers or
seconds) and keeps every K-th, then applies a strategy:

- ``uniform``: evenly spaced over the range, exact indices ``round(linspace(0, M-1, n))``;
- ``sharp``: the range is cut into n equal windows, and in each the frame with the largest
  variance of the Laplacian on a downscaled grey image is chosen (blur-free views). A window
  longer than its share of ``max_candidates`` is scored on a run of consecutive frames at its
  centre: neighbouring frames see the same place and differ in blur, and a short run decodes a
  few GOPs instead of the whole video;
- ``spread``: greedy farthest-point selection on small colour thumbnails, starting from the first
  candidate, so every new view is the one most different from all views chosen so far. On a video
  with at least max(3n, 8) keyframes in the range, the candidates are those keyframes (each
  decodes alone, so scoring costs a fraction of a full decode); otherwise candidates are spread
  evenly (at most ``max_candidates``).

Every returned frame carries a ``reason`` and, where one exists, a ``score`` for report.json.
Thumbnails are scaled inside the video decoder.

``check_distinct`` refuses a set of decoded views that all show the same picture (a static video,
the same photo twice): with no parallax there is nothing to reconstruct.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from structsplat.inputs.frames import Frame, FramesError, load_image, with_reason
from structsplat.inputs.video import VideoError, iter_frames, keyframe_indices, probe_video

__all__ = ["STRATEGIES", "check_distinct", "in_range", "sample_views", "sharpness"]

STRATEGIES = ("uniform", "sharp", "spread")
SHARP_SIDE = 320  # longest side of the grey image the sharpness is measured on
THUMB_SIZE = (36, 64)  # (height, width) of the colour thumbnails compared by "spread"
SAME_PICTURE = 1.0 / 255  # mean thumbnail difference below which two views show the same picture


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of a grey image (higher is sharper).

    Args:
        gray: grey image, uint8 or float in [0, 1] [H, W]

    Returns:
        The variance, on a 0..255 intensity scale.
    """
    g = np.asarray(gray, dtype=np.float32)
    if gray.dtype != np.uint8:
        g = g * 255.0
    return float(cv2.Laplacian(g, cv2.CV_32F, ksize=3).var())


def _parse_bound(value, name: str) -> tuple[str, float] | None:
    """("frame", number) or ("seconds", time); ints are frame numbers, floats and "1.5s" seconds."""
    if value is None:
        return None
    if isinstance(value, bool):
        raise FramesError(f"{name}={value!r}: give a frame number (int) or seconds (float or '2.5s')")
    if isinstance(value, (int, np.integer)):
        return "frame", float(value)
    if isinstance(value, float):
        return "seconds", value
    text = str(value).strip().lower()
    try:
        if text.endswith("s"):
            return "seconds", float(text[:-1])
        return "frame", float(int(text))
    except ValueError:
        raise FramesError(f"{name}={value!r}: give a frame number ('30') or seconds ('2.5s')") from None


def in_range(frames: list[Frame], start, end) -> list[Frame]:
    lo, hi = _parse_bound(start, "start"), _parse_bound(end, "end")
    for bound in (lo, hi):
        if bound is not None and bound[0] == "seconds" and any(f.timestamp is None for f in frames):
            raise FramesError(f"{frames[0].source}: start/end in seconds need a video; "
                              "give image positions as integers")

    def position(f: Frame, unit: str) -> float:
        return float(f.timestamp) if unit == "seconds" else float(f.index)

    tol = 1e-6
    return [f for f in frames
            if (lo is None or position(f, lo[0]) >= lo[1] - tol)
            and (hi is None or position(f, hi[0]) <= hi[1] + tol)]


def _describe_input(frames: list[Frame]) -> str:
    sources = {f.source for f in frames}
    return str(next(iter(sources))) if len(sources) == 1 else f"{len(sources)} image files"


def _small_images(frames: list[Frame], kind: str) -> list[np.ndarray]:
    """Decode frames small: grey at SHARP_SIDE (kind "sharp") or colour THUMB_SIZE ("thumb"), float32."""
    out: list[np.ndarray | None] = [None] * len(frames)
    by_video: dict[Path, list[int]] = {}
    for k, f in enumerate(frames):
        if f.video:
            by_video.setdefault(f.source, []).append(k)
            continue
        image = load_image(f.source, min_side=SHARP_SIDE if kind == "sharp" else max(THUMB_SIZE))
        if kind == "sharp":
            g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
            s = SHARP_SIDE / max(g.shape)
            if s < 1:
                g = cv2.resize(g, (max(1, round(g.shape[1] * s)), max(1, round(g.shape[0] * s))),
                               interpolation=cv2.INTER_AREA)
            out[k] = g
        else:
            out[k] = cv2.resize(image, THUMB_SIZE[::-1], interpolation=cv2.INTER_AREA)
    for source, ks in by_video.items():
        try:
            if kind == "sharp":
                info = probe_video(source)
                s = min(1.0, SHARP_SIDE / max(info.width, info.height))
                size = (max(2, round(info.height * s)), max(2, round(info.width * s)))
            else:
                size = THUMB_SIZE
            by_index = {}
            for k in ks:
                by_index.setdefault(frames[k].index, []).append(k)
            for index, image in iter_frames(source, by_index, size=size, gray=kind == "sharp"):
                for k in by_index[index]:
                    out[k] = image.astype(np.float32) / 255.0
        except VideoError as exc:
            raise FramesError(str(exc)) from exc
    return out  # type: ignore[return-value]


def _evenly(m: int, k: int) -> np.ndarray:
    """k distinct positions spread evenly over 0..m-1 (all of them when k >= m)."""
    if k >= m:
        return np.arange(m)
    return np.unique(np.rint(np.linspace(0, m - 1, k)).astype(np.int64))


def _centred_run(m: int, k: int) -> np.ndarray:
    """The k consecutive positions at the centre of 0..m-1 (all of them when k >= m)."""
    if k >= m:
        return np.arange(m)
    start = (m - k) // 2
    return np.arange(start, start + k)


def _sample_sharp(pool: list[Frame], n: int, max_candidates: int) -> list[Frame]:
    windows = np.array_split(np.arange(len(pool)), n)
    per_window = max(1, max_candidates // n)
    picks = [w[_centred_run(len(w), per_window)] for w in windows]
    flat = [int(i) for p in picks for i in p]
    scores = dict(zip(flat, (sharpness(g) for g in _small_images([pool[i] for i in flat], "sharp")), strict=True))
    chosen = []
    for w, p in zip(windows, picks, strict=True):
        best = max(p, key=lambda i: scores[int(i)])
        a, b = pool[int(w[0])].index, pool[int(w[-1])].index
        chosen.append(with_reason(pool[int(best)], f"sharpest of {len(p)} candidates in window {a}-{b} "
                                  f"(variance of Laplacian {scores[int(best)]:.1f})", scores[int(best)]))
    return chosen


def _spread_candidates(pool: list[Frame], n: int, max_candidates: int) -> tuple[np.ndarray, str]:
    """Positions in ``pool`` to compare: a single video's keyframes when there are enough of them
    (each decodes on its own, so no GOP is decoded in full), else positions spread evenly."""
    sources = {f.source for f in pool}
    if len(sources) == 1 and pool[0].video:
        try:
            keys = set(keyframe_indices(pool[0].source).tolist())
        except VideoError as exc:
            raise FramesError(str(exc)) from exc
        on_key = np.array([i for i, f in enumerate(pool) if f.index in keys], dtype=np.int64)
        if len(on_key) >= max(3 * n, 8):
            return on_key[_evenly(len(on_key), max_candidates)], "keyframe, "
    return _evenly(len(pool), max_candidates), ""


def _sample_spread(pool: list[Frame], n: int, max_candidates: int) -> list[Frame]:
    sub, note = _spread_candidates(pool, n, max_candidates)
    thumbs = np.stack(_small_images([pool[int(i)] for i in sub], "thumb")).reshape(len(sub), -1)
    chosen = [0]
    nearest = np.abs(thumbs - thumbs[0]).mean(axis=1)  # distance of each candidate to the chosen set
    out = [with_reason(pool[int(sub[0])], f"{note}first candidate of the range (spread seed)", 0.0)]
    while len(chosen) < n:
        nearest[chosen] = -1.0
        k = int(np.argmax(nearest))
        d = float(nearest[k])
        out.append(with_reason(pool[int(sub[k])], f"{note}most different from the views already chosen "
                               f"(mean thumbnail difference {d:.4f}, {len(sub)} candidates)", d))
        chosen.append(k)
        nearest = np.minimum(nearest, np.abs(thumbs - thumbs[k]).mean(axis=1))
    return out


def sample_views(
    candidates: list[Frame],
    n: int,
    strategy: str = "uniform",
    *,
    start: int | float | str | None = None,
    end: int | float | str | None = None,
    every: int = 1,
    max_candidates: int = 300,
) -> list[Frame]:
    """Choose n views from the candidates; each result records why it was chosen.

    Args:
        candidates: frames from ``gather_frames``, in time / file order [M]
        n: number of views wanted
        strategy: "uniform", "sharp" or "spread" (see the module docstring)
        start: first frame kept: an int frame number (image position), or seconds as a float or "2.5s"
        end: last frame kept (inclusive), same forms as ``start``
        every: keep only every K-th frame of the range before choosing
        max_candidates: most frames that "sharp" and "spread" decode and score

    Returns:
        The n chosen frames in time / file order, with ``reason`` and ``score`` set.
    """
    if strategy not in STRATEGIES:
        raise FramesError(f"unknown sampling strategy {strategy!r}; use one of {', '.join(STRATEGIES)}")
    if n < 1:
        raise FramesError(f"{n} views asked; ask for at least 1")
    if every < 1:
        raise FramesError(f"every={every}: keep every K-th frame with K >= 1")
    if not candidates:
        raise FramesError("no candidate frames to sample from; check the input")
    what = _describe_input(candidates)
    pool = in_range(list(candidates), start, end)[::every]
    if len(pool) < n:
        video = candidates[0].video
        noun = "frames" if video else "images"
        limits = f" between start={start} and end={end}" if start is not None or end is not None else ""
        step = f" taking every {every}th" if every > 1 else ""
        fix = "widen start/end, lower every, or ask for fewer views" if (limits or step) else (
            "use a longer video or ask for fewer views" if video else "add images or ask for fewer views")
        raise FramesError(f"{what}: {len(pool)} {noun}{limits}{step} but {n} views were asked; {fix}")
    if strategy == "uniform":
        positions = _evenly(len(pool), n)
        chosen = [with_reason(pool[int(p)], f"uniform: view {k + 1} of {n}, evenly spaced over "
                              f"{len(pool)} candidates") for k, p in enumerate(positions)]
    elif strategy == "sharp":
        chosen = _sample_sharp(pool, n, max_candidates)
    else:
        if max_candidates < n:
            raise FramesError(f"max_candidates={max_candidates} is below the {n} views asked")
        chosen = _sample_spread(pool, n, max_candidates)
    return sorted(chosen, key=lambda f: (f.timestamp if f.timestamp is not None else f.index, f.index))


def check_distinct(frames: list[Frame], images: list[np.ndarray]) -> None:
    """Refuse views that all show the same picture (a static video, one photo twice): no parallax.

    Two views are the same picture when their colour thumbnails (``THUMB_SIZE``, area averaged) differ
    by less than ``SAME_PICTURE`` on average; one view, or any view that differs from the first, passes.

    Args:
        frames: the chosen views [S]
        images: their decoded RGB images in [0, 1] [S][H, W, 3]
    """
    if len(images) < 2:
        return
    thumbs = [cv2.resize(np.asarray(im, np.float32), THUMB_SIZE[::-1], interpolation=cv2.INTER_AREA) for im in images]
    diffs = [float(np.abs(t - thumbs[0]).mean()) for t in thumbs[1:]]
    if max(diffs) >= SAME_PICTURE:
        return
    first, last = frames[0], frames[-1]
    if first.video and first.source == last.source:
        raise FramesError(f"{first.source}: the {len(frames)} chosen frames ({first.index} to {last.index}) show the "
                          f"same picture (mean difference {max(diffs):.4f}); the video looks static, and a still "
                          "camera gives no parallax: use a clip where the camera moves")
    every = f" (as do all {len(frames)} views)" if len(frames) > 2 else ""
    raise FramesError(f"{last.source}: shows the same picture as {first.source.name}{every}; duplicate photos "
                      "give no parallax: give photos taken from different places")
