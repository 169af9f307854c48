"""Benchmark: sampling N views from a long 1080p video, per strategy, against the video's length.

Makes (once, cached under /tmp) a synthetic 1920x1080, 30 fps, 60 s H.264 video with the project's
own writer: a panning textured scene with slowly changing brightness, every 7th frame blurred (so
"sharp" has something to avoid). Then, for N in (2, 16) and each strategy, it times:

- sample: ``gather_frames`` + ``sample_views`` (frame table, and for sharp/spread the small decodes
  used to score candidates);
- load: decoding the N chosen frames at full resolution (``load_frames``, seeking);

and, for reference, one sequential decode of every frame. Run: ``python bench/video_decode.py``
(``--gop`` sets the keyframe interval of the synthetic video; phones use about 1 s).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import av
import cv2
import numpy as np

from structsplat.inputs import video as video_io
from structsplat.inputs.frames import gather_frames, load_frames
from structsplat.inputs.selection import sample_views
from structsplat.inputs.video import probe_video
from structsplat.outputs.video import VideoWriter

WIDTH, HEIGHT, FPS, SECONDS = 1920, 1080, 30, 60


def make_video(path: Path, gop: int) -> Path:
    """Write the synthetic video if it is not cached yet."""
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    n = FPS * SECONDS
    cells = rng.integers(0, 256, (HEIGHT // 24 + 1, (WIDTH + 2 * n) // 24 + 1, 3), dtype=np.uint8)
    texture = cv2.resize(cells, (cells.shape[1] * 24, cells.shape[0] * 24), interpolation=cv2.INTER_NEAREST)
    texture = cv2.GaussianBlur(texture, (0, 0), 1.0)[:HEIGHT]
    t0 = time.perf_counter()
    with VideoWriter(path, FPS, preset="veryfast", crf=23, gop=gop) as writer:
        for i in range(n):
            frame = texture[:, 2 * i: 2 * i + WIDTH]
            gain = 0.75 + 0.25 * np.sin(2 * np.pi * i / (FPS * 20))
            frame = cv2.convertScaleAbs(frame, alpha=gain)
            if i % 7 == 3:
                frame = cv2.GaussianBlur(frame, (0, 0), 4.0)
            writer.write(frame)
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB) in {time.perf_counter() - t0:.1f} s")
    return path


def decode_all(path: Path) -> float:
    t0 = time.perf_counter()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        count = sum(1 for _ in container.decode(stream))
    assert count == FPS * SECONDS, count
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gop", type=int, default=30, help="keyframe interval of the synthetic video (frames)")
    parser.add_argument("--views", type=int, nargs="+", default=[2, 16])
    parser.add_argument("--strategies", nargs="+", default=["uniform", "sharp", "spread"])
    parser.add_argument("--max-candidates", type=int, default=300)
    args = parser.parse_args()
    path = make_video(Path(tempfile.gettempdir()) / "structsplat_bench" / f"synthetic_1080p_{SECONDS}s_gop{args.gop}.mp4", args.gop)
    info = probe_video(path)
    print(f"video: {info.width}x{info.height}, {info.n_frames} frames, {info.fps:g} fps, "
          f"{info.duration:.1f} s, keyframe every {args.gop} frames")
    full = decode_all(path)
    print(f"sequential decode of all frames: {full:.2f} s ({info.duration / full:.1f}x real time)")
    print(f"{'N':>3} {'strategy':>8} {'sample s':>9} {'load s':>7} {'total s':>8} {'x real time':>12}  chosen")
    for n in args.views:
        for strategy in args.strategies:
            video_io._frame_table_cached.cache_clear()  # every row pays for its own frame table
            t0 = time.perf_counter()
            frames = gather_frames(path)
            chosen = sample_views(frames, n, strategy, max_candidates=args.max_candidates)
            t1 = time.perf_counter()
            images = load_frames(chosen)
            t2 = time.perf_counter()
            assert len(images) == n and images[0].shape == (HEIGHT, WIDTH, 3)
            blurred = sum(f.index % 7 == 3 for f in chosen)
            shown = ",".join(str(f.index) for f in chosen[:6]) + ("..." if n > 6 else "")
            print(f"{n:>3} {strategy:>8} {t1 - t0:>9.2f} {t2 - t1:>7.2f} {t2 - t0:>8.2f} "
                  f"{info.duration / (t2 - t0):>12.1f}  [{shown}] blurred={blurred}")


if __name__ == "__main__":
    main()
