"""Video files: H.264 writing (fly-throughs, depth side by side) and frame-exact reading of inputs.

Writing uses PyAV with libx264, yuv420p, ``+faststart``. yuv420p needs even sizes: an odd width
or height is padded by one pixel, by edge replication (default) or with black (``pad="black"``).
The file is written under a temporary name in the same folder and renamed when the writer closes
(``structsplat.io.atomic``), so a killed run never leaves a half-written video. Depth is
colourised with ``structsplat.io.depth.colorize_depth`` (turbo, near red, invalid black).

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

import cv2
import numpy as np

from structsplat.io.atomic import atomic_path, write_bytes_atomic
from structsplat.io.depth import colorize_depth

if TYPE_CHECKING:  # PyAV is imported where a video is opened: a reconstruction from photos never needs it
    import av

__all__ = [
    "VideoError",
    "VideoInfo",
    "VideoWriter",
    "colorize_depth",
    "frame_timestamps",
    "iter_frames",
    "keyframe_indices",
    "probe_video",
    "read_frames",
    "write_video",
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


def _as_uint8_rgb(frame, what: str = "frame") -> np.ndarray:
    if hasattr(frame, "detach"):  # torch tensor
        frame = frame.detach().cpu().numpy()
    arr = np.asarray(frame)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"a video {what} must be [H, W, 3], got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if np.issubdtype(arr.dtype, np.floating):
        return np.clip(np.rint(np.nan_to_num(arr) * 255.0), 0, 255).astype(np.uint8)
    raise ValueError(f"a video {what} must be uint8 or float in [0, 1], got dtype {arr.dtype}")


def _pad_even(image: np.ndarray, mode: str) -> np.ndarray:
    h, w = image.shape[:2]
    ph, pw = h % 2, w % 2
    if not (ph or pw):
        return image
    if mode == "edge":
        return np.pad(image, ((0, ph), (0, pw), (0, 0)), mode="edge")
    return np.pad(image, ((0, ph), (0, pw), (0, 0)), mode="constant")


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise VideoError(f"{path}: PNG encoding failed")
    write_bytes_atomic(path, buf.tobytes())


class VideoWriter:
    """Streaming H.264 (libx264, yuv420p) mp4 writer; a context manager.

    The size is fixed by the first frame. Frames go to a hidden temporary file beside the target and
    the file is renamed to its final name on a clean ``close``; on an exception inside the
    ``with`` block the temporary file is deleted and no video appears.

    Args:
        path: output .mp4 file
        fps: frames per second
        crf: x264 constant rate factor (0 lossless .. 51; 18 is visually near-lossless)
        preset: x264 speed preset
        pad: how odd sizes are made even: "edge" (replicate the last row/column) or "black"
        frames_dir: if given, every written frame is also saved there as NNNNN.png (before padding)
        depth_range: fixed (near, far) for colourising depth in every frame; None: per frame
        gop: keyframe interval in frames (None: x264's default, 250)
        threads: encoder threads (None: automatic)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        fps: float = 30.0,
        *,
        crf: int = 18,
        preset: str = "medium",
        pad: str = "edge",
        frames_dir: str | os.PathLike | None = None,
        depth_range: tuple[float, float] | None = None,
        gop: int | None = None,
        threads: int | None = None,
    ) -> None:
        if pad not in ("edge", "black"):
            raise ValueError(f"pad must be 'edge' or 'black', got {pad!r}")
        if not fps or fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.path = Path(path)
        self.fps = float(fps)
        self.crf = int(crf)
        self.preset = preset
        self.pad = pad
        self.frames_dir = None if frames_dir is None else Path(frames_dir)
        self.depth_range = depth_range
        self.gop = gop
        self.threads = threads
        self.n_written = 0
        self.size: tuple[int, int] | None = None  # (height, width) of frames as given
        self._atomic = None
        self._tmp: Path | None = None
        self._container = None
        self._stream = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _start(self, height: int, width: int) -> None:
        import av

        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.frames_dir is not None:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        try:
            self._container = av.open(str(self._tmp), mode="w", format="mp4",
                                      options={"movflags": "+faststart"})
            rate = Fraction(self.fps).limit_denominator(1001)
            stream = self._container.add_stream("libx264", rate=rate)
            stream.width = width + width % 2
            stream.height = height + height % 2
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": str(self.crf), "preset": self.preset}
            stream.codec_context.thread_count = 0 if self.threads is None else int(self.threads)
            if self.gop is not None:
                stream.codec_context.gop_size = int(self.gop)
            self._stream = stream
        except av.error.FFmpegError as exc:
            self.abort()
            raise VideoError(f"{self.path}: cannot start the H.264 encoder ({exc})") from exc
        self.size = (height, width)

    def write(self, frame, depth=None, valid=None) -> None:
        """Append one frame, optionally with its depth colourised beside it (depth on the right).

        Args:
            frame: RGB image, uint8 or float in [0, 1] [H, W, 3]
            depth: optional depth map, resized to the frame's size if it differs [h, w]
            valid: optional mask of pixels with a meaningful depth [h, w]
        """
        import av

        rgb = _as_uint8_rgb(frame)
        if depth is not None:
            if hasattr(depth, "detach"):
                depth = depth.detach().cpu().numpy()
            if valid is not None and hasattr(valid, "detach"):
                valid = valid.detach().cpu().numpy()
            depth = np.asarray(depth, dtype=np.float32)
            if valid is not None:
                depth = np.where(np.asarray(valid, dtype=bool), depth, np.nan)
            near, far = self.depth_range if self.depth_range is not None else (None, None)
            colour = colorize_depth(depth, near, far)
            if colour.shape[:2] != rgb.shape[:2]:
                colour = cv2.resize(colour, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
            rgb = np.concatenate([rgb, colour], axis=1)
        if self._container is None:
            self._start(*rgb.shape[:2])
        elif rgb.shape[:2] != self.size:
            raise ValueError(f"{self.path}: frame {self.n_written} is {rgb.shape[1]}x{rgb.shape[0]}, "
                             f"the video is {self.size[1]}x{self.size[0]}")
        if self.frames_dir is not None:
            _write_png(self.frames_dir / f"{self.n_written:05d}.png", rgb)
        video_frame = av.VideoFrame.from_ndarray(_pad_even(rgb, self.pad), format="rgb24")
        try:
            for packet in self._stream.encode(video_frame):
                self._container.mux(packet)
        except av.error.FFmpegError as exc:
            self.abort()
            raise VideoError(f"{self.path}: encoding frame {self.n_written} failed ({exc})") from exc
        self.n_written += 1

    def close(self) -> Path:
        """Flush the encoder and move the finished file to its final name; returns that path."""
        import av

        if self._container is None:
            raise VideoError(f"{self.path}: no frames were written, so no video was made")
        try:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
        except av.error.FFmpegError as exc:
            self.abort()
            raise VideoError(f"{self.path}: finishing the video failed ({exc})") from exc
        self._container = None
        self._atomic.__exit__(None, None, None)  # fsync and rename onto the final name
        self._atomic = self._tmp = None
        return self.path

    def abort(self) -> None:
        """Stop without producing a file (the temporary file is removed)."""
        import av

        if self._container is not None:
            try:
                self._container.close()
            except av.error.FFmpegError:
                pass
            self._container = None
        if self._atomic is not None:
            aborted = RuntimeError("video writing aborted")
            self._atomic.__exit__(RuntimeError, aborted, None)  # removes the temporary file
            self._atomic = self._tmp = None


def write_video(
    path: str | os.PathLike,
    frames: Iterable,
    fps: float = 30.0,
    *,
    depths: Iterable | None = None,
    valids: Iterable | None = None,
    **kwargs,
) -> Path:
    """Write a whole sequence as an H.264 mp4 (see ``VideoWriter`` for the options).

    Args:
        path: output .mp4 file
        frames: RGB images, uint8 or float in [0, 1] [T, H, W, 3]
        fps: frames per second
        depths: optional depth maps shown beside the frames [T, h, w]
        valids: optional validity masks for the depths [T, h, w]
        **kwargs: passed to ``VideoWriter`` (crf, preset, pad, frames_dir, depth_range, gop, threads)

    Returns:
        The written path.
    """
    with VideoWriter(path, fps, **kwargs) as writer:
        depth_iter = iter(depths) if depths is not None else None
        valid_iter = iter(valids) if valids is not None else None
        for frame in frames:
            depth = next(depth_iter) if depth_iter is not None else None
            valid = next(valid_iter) if valid_iter is not None else None
            writer.write(frame, depth, valid)
    return writer.path
