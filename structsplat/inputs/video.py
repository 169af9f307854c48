"""Video inputs: frame-exact reading (the writer is ``structsplat.outputs.video``).

Reading maps frame numbers to presentation timestamps with one demux pass (no decoding), cached
per file; ``read_frames`` then seeks to the keyframe before each requested frame and decodes
forward only as far as needed, with threaded decoding. The display-matrix rotation (phone videos)
is applied to every returned frame, so sizes and pixels are as a player shows them.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # PyAV is imported where a video is opened: a reconstruction from photos never needs it
    import av

__all__ = [
    "VideoError",
    "VideoInfo",
    "frame_timestamps",
    "iter_frames",
    "keyframe_indices",
    "probe_video",
    "read_frames",
]

VIDEO_EXTENSIONS = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v")


class VideoError(ValueError):
    """A video that cannot be opened, decoded or written; the message names the file."""


@dataclass(frozen=True)
class VideoInfo:
    """What a video file holds, as a player shows it (rotation applied to width and height).

    Args:
        path: the file
        fps: average frame rate in frames per second
        n_frames: number of frames, counted from the packets (not trusted from the header)
        duration: seconds from the first frame to the end of the last one
        width: displayed width in pixels (after rotation)
        height: displayed height in pixels (after rotation)
        rotation: counter-clockwise display rotation in degrees (0, 90, 180 or 270)
        codec: decoder name, e.g. "h264"
    """

    path: Path
    fps: float
    n_frames: int
    duration: float
    width: int
    height: int
    rotation: int
    codec: str


@dataclass(frozen=True)
class _FrameTable:
    """Presentation timestamps of every frame, in display order, and which frames are keyframes."""

    pts: np.ndarray  # int64 [F], sorted
    keyframes: np.ndarray  # int64 [K], frame numbers of keyframes, sorted
    time_base: Fraction
    start_pts: int


def _open(path: Path) -> av.container.InputContainer:
    import av

    if not path.exists():
        raise VideoError(f"{path}: no such video file")
    if path.stat().st_size == 0:
        raise VideoError(f"{path}: the file is empty (0 bytes)")
    try:
        container = av.open(str(path), mode="r")
    except (av.error.FFmpegError, UnicodeDecodeError) as exc:
        raise VideoError(f"{path}: not a readable video ({exc})") from exc
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path}: the file has no video stream")
    return container


@functools.lru_cache(maxsize=32)
def _frame_table_cached(path_str: str, mtime_ns: int, size: int) -> _FrameTable:
    import av

    path = Path(path_str)
    with _open(path) as container:
        stream = container.streams.video[0]
        header_frames = int(stream.frames or 0)
        pts_list: list[int] = []
        key_pts: list[int] = []
        try:
            for packet in container.demux(stream):
                ts = packet.pts if packet.pts is not None else packet.dts  # AVI may only carry dts
                if ts is None or packet.size == 0:
                    continue
                pts_list.append(int(ts))
                if packet.is_keyframe:
                    key_pts.append(int(ts))
        except av.error.FFmpegError as exc:
            raise VideoError(f"{path}: the file is damaged after {len(pts_list)} frames ({exc})") from exc
        time_base = stream.time_base or Fraction(1, 1)
    if not pts_list:
        raise VideoError(f"{path}: the video stream holds no frames")
    if header_frames and len(pts_list) < header_frames:
        raise VideoError(
            f"{path}: the file is truncated: its header lists {header_frames} frames but only "
            f"{len(pts_list)} are present; re-export or re-download it"
        )
    pts = np.unique(np.asarray(pts_list, dtype=np.int64))
    keyframes = np.searchsorted(pts, np.unique(np.asarray(key_pts or [pts[0]], dtype=np.int64)))
    if keyframes[0] != 0:  # frames before the first keyframe decode from the first keyframe anyway
        keyframes = np.concatenate([[0], keyframes])
    return _FrameTable(pts=pts, keyframes=keyframes.astype(np.int64), time_base=Fraction(time_base),
                       start_pts=int(pts[0]))


def _frame_table(path: Path) -> _FrameTable:
    path = Path(path)
    if not path.exists():
        raise VideoError(f"{path}: no such video file")
    st = path.stat()
    return _frame_table_cached(str(path.resolve()), st.st_mtime_ns, st.st_size)


def frame_timestamps(path: str | os.PathLike) -> np.ndarray:
    """Presentation time of every frame in seconds from the first frame, in display order.

    Args:
        path: video file

    Returns:
        float64 seconds [F].
    """
    table = _frame_table(Path(path))
    return (table.pts - table.start_pts).astype(np.float64) * float(table.time_base)


def keyframe_indices(path: str | os.PathLike) -> np.ndarray:
    """Frame numbers of the keyframes (where decoding can start), from the demuxed packets.

    Args:
        path: video file

    Returns:
        int64 frame numbers, increasing [K].
    """
    return _frame_table(Path(path)).keyframes.copy()


def _configure_threads(stream: av.video.stream.VideoStream, threads: int | None) -> None:
    stream.thread_type = "AUTO"
    stream.codec_context.thread_count = 0 if threads is None else max(1, int(threads))


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """Read a video's frame rate, frame count, duration, displayed size and rotation.

    Decodes only the first frame (to check that the stream decodes and to read its rotation).

    Args:
        path: video file (mp4, mov, mkv, avi, webm)

    Returns:
        A ``VideoInfo``; raises ``VideoError`` for a missing, empty, unreadable or truncated file.
    """
    path = Path(path)
    table = _frame_table(path)
    with _open(path) as container:
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        first = _first_frame(path, container, stream)
        rotation = int(round(first.rotation or 0)) % 360
        codec = stream.codec_context.name
        width, height = first.width, first.height
    n = len(table.pts)
    if rate:
        fps = float(rate)
    elif n > 1:
        fps = (n - 1) / float((table.pts[-1] - table.pts[0]) * table.time_base)
    else:
        fps = 0.0
    span = float((table.pts[-1] - table.start_pts) * table.time_base)
    duration = span + (1.0 / fps if fps > 0 else 0.0)
    if rotation in (90, 270):
        width, height = height, width
    return VideoInfo(path=path, fps=fps, n_frames=n, duration=duration, width=width, height=height,
                     rotation=rotation, codec=codec)


def _first_frame(path: Path, container, stream) -> av.VideoFrame:
    import av

    try:
        for frame in container.decode(stream):
            return frame
    except av.error.FFmpegError as exc:
        raise VideoError(f"{path}: the first frame does not decode ({exc})") from exc
    raise VideoError(f"{path}: the video stream holds no decodable frame")


def _to_array(frame: av.VideoFrame, size: tuple[int, int] | None, gray: bool) -> np.ndarray:
    """Convert a decoded frame to uint8 [H, W, 3] (or [H, W] grey), rotation applied."""
    turns = int(round((frame.rotation or 0) / 90.0)) % 4
    fmt = "gray" if gray else "rgb24"
    if size is None:
        out = frame.to_ndarray(format=fmt)
    else:
        h, w = size
        if turns % 2 == 1:
            h, w = w, h
        out = frame.reformat(width=w, height=h, format=fmt, interpolation="AREA").to_ndarray()
    if turns:
        out = np.ascontiguousarray(np.rot90(out, k=turns))
    return out


def iter_frames(
    path: str | os.PathLike,
    indices: Iterable[int],
    *,
    size: tuple[int, int] | None = None,
    gray: bool = False,
    threads: int | None = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """Decode selected frames in increasing frame order, seeking only where it saves decoding.

    For each requested frame the decoder seeks to the keyframe before it unless that keyframe
    lies at or before the frame last decoded, in which case it decodes forward from there. When
    every requested frame is a keyframe, non-key frames are skipped without decoding.

    Args:
        path: video file
        indices: frame numbers in display order, any order, duplicates ignored [N]
        size: optional output (height, width) after rotation, scaled in the decoder with area averaging
        gray: return single-channel luma [H, W] instead of RGB
        threads: decoder threads (None: FFmpeg's automatic choice)

    Yields:
        (frame number, uint8 image [H, W, 3] or [H, W]) in increasing frame number.
    """
    import av

    path = Path(path)
    table = _frame_table(path)
    n = len(table.pts)
    wanted = sorted({int(i) for i in indices})
    bad = [i for i in wanted if i < 0 or i >= n]
    if bad:
        raise VideoError(f"{path}: frame {bad[0]} requested but the video has frames 0..{n - 1}")
    if not wanted:
        return
    pts_to_index = {int(p): k for k, p in enumerate(table.pts)}
    # Only keyframes wanted: the decoder drops every other packet unread, so running forward is
    # cheaper than seeking (no decoder flush) and nothing between keyframes is decoded.
    keyframes_only = set(wanted) <= set(table.keyframes.tolist())
    with _open(path) as container:
        stream = container.streams.video[0]
        _configure_threads(stream, threads)
        if keyframes_only:
            stream.codec_context.skip_frame = "NONKEY"
        decoder: Iterator[av.VideoFrame] | None = None
        current = -1  # frame number last decoded
        for target in wanted:
            key = int(table.keyframes[np.searchsorted(table.keyframes, target, side="right") - 1])
            if decoder is None or target <= current or (key > current and not keyframes_only):
                container.seek(int(table.pts[key]), stream=stream, backward=True, any_frame=False)
                decoder = container.decode(stream)
                current = -1
            found = None
            try:
                for frame in decoder:
                    ts = frame.pts if frame.pts is not None else frame.best_effort_timestamp
                    if ts is None:
                        continue
                    k = pts_to_index.get(int(ts))
                    if k is None:
                        k = int(np.searchsorted(table.pts, int(ts)))
                    current = k
                    if k >= target:
                        found = frame
                        break
            except av.error.FFmpegError as exc:
                raise VideoError(f"{path}: decoding failed near frame {target} ({exc})") from exc
            if found is None:
                raise VideoError(f"{path}: frame {target} could not be decoded (the file may be truncated)")
            yield target, _to_array(found, size, gray)


def read_frames(
    path: str | os.PathLike,
    indices: Sequence[int],
    *,
    size: tuple[int, int] | None = None,
    threads: int | None = None,
) -> list[np.ndarray]:
    """Decode the given frames of a video (rotation applied), without decoding the whole file.

    Args:
        path: video file
        indices: frame numbers in display order, in the order wanted (repeats allowed) [N]
        size: optional output (height, width), scaled in the decoder with area averaging
        threads: decoder threads (None: automatic)

    Returns:
        One uint8 RGB image [H, W, 3] per entry of ``indices``, in that order.
    """
    decoded = dict(iter_frames(path, indices, size=size, threads=threads))
    return [decoded[int(i)] for i in indices]
