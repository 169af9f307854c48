"""Video files: H.264 writing (fly-throughs, depth side by side).

Writing uses PyAV with libx264, yuv420p, ``+faststart``. yuv420p needs even sizes: an odd width
or height is padded by one pixel, by edge replication (default) or with black (``pad="black"``).
The file is written under a temporary name in the same folder and renamed when the writer closes
(``structsplat.runtime.atomic``), so a killed run never leaves a half-written video. Depth is
colourised with ``structsplat.formats.depth.colorize_depth`` (turbo, near red, invalid black).
Reading video inputs is ``structsplat.inputs.video``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from structsplat.formats.depth import colorize_depth
from structsplat.inputs.video import VideoError
from structsplat.runtime.atomic import atomic_path, write_bytes_atomic

__all__ = ["VideoWriter", "write_video"]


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

    x264's macroblock-tree rate control is off (``mbtree=0``): with it, x264 read memory it had not
    written, and the same frames gave another video from run to run, whatever else had been allocated
    before (measured with PyAV 18.1's libx264: up to 30 levels of the decoded pixels changed). Without it
    the video is a function of the frames; at crf 18 a fly-through comes out 16 % larger and 0.1 dB closer
    to its frames.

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
            stream.options = {"crf": str(self.crf), "preset": self.preset, "x264-params": "mbtree=0"}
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
