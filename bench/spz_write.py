"""Benchmark: write SPZ files (structsplat.formats.spz) of 2.13 M Gaussians; sizes against the PLY.

Run: ``python bench/spz_write.py [--n 2132088] [--repeat 3] [--threads 2] [--demo PLY]``.

Scenes (all ``--n`` Gaussians, the official output size 2 views x 7 per pixel x 294 x 518):

- ``pixel-aligned, SH 0``: the scene of ``bench/render.py`` (back-projected depth maps, colour
  ramps, random rotations and opacities), the layout our feed-forward model writes;
- ``random, SH 0`` and ``random, SH 3``: the scene of ``bench/ply_write.py`` (every attribute
  independent and random; SH rest N(0, 0.1)), close to the worst case for compression.

For each: the best and median wall time of ``write_spz`` (validation, quantisation, gzip on
``--threads`` threads, atomic write with fsync) and its median process CPU time (all threads;
on a shared machine the better guide), ``write_ply`` for reference, the file sizes and PLY / SPZ; and, for the pixel-aligned scene, the same with Niantic's fixed 12
fractional bits (``fractional_bits=12``) instead of our rule. ``--demo`` adds a saved
``gaussians.ply`` (e.g. ``outputs/fox-demo/gaussians.ply`` from ``make demo``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ply_write import make_gaussians  # noqa: E402
from render import make_scene  # noqa: E402

from structsplat.formats.ply import read_ply, write_ply  # noqa: E402
from structsplat.formats.spz import fractional_bits_for, write_spz  # noqa: E402
from structsplat.types import Gaussians  # noqa: E402


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float, float]:
    """Best and median wall seconds, and median process CPU seconds (all threads), of ``fn``."""
    fn()  # warm-up (page cache, allocator)
    times, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return min(times), statistics.median(times), statistics.median(cpu)


def pixel_aligned(n: int) -> Gaussians:
    scale = (n / 2_132_088) ** 0.5
    sc = make_scene(scale)
    return Gaussians(**{k: sc[k] for k in ("means", "quats", "scales", "opacities", "colors")})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2_132_088, help="number of Gaussians")
    parser.add_argument("--repeat", type=int, default=3, help="timed repetitions")
    parser.add_argument("--threads", type=int, default=2, help="gzip threads")
    parser.add_argument("--demo", type=Path, default=None, help="also a saved gaussians.ply")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"SPZ write, {args.repeat} runs after a warm-up; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, gzip threads {args.threads}, load average {os.getloadavg()[0]:.1f}")
    print("| scene | Gaussians | fractional bits | write_spz best / median s | CPU s | SPZ MB | "
          "write_ply best / median s | PLY MB | PLY / SPZ |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    scenes: list[tuple[str, Callable[[], Gaussians], list[int | None]]] = [
        ("pixel-aligned, SH 0", lambda: pixel_aligned(args.n), [None, 12]),
        ("random, SH 0", lambda: make_gaussians(args.n, 0), [None]),
        ("random, SH 3", lambda: make_gaussians(args.n, 3), [None]),
    ]
    if args.demo is not None:
        scenes.append((f"{args.demo}", lambda: read_ply(args.demo), [None, 12]))
    with tempfile.TemporaryDirectory() as tmp:
        spz, ply = Path(tmp) / "scene.spz", Path(tmp) / "gaussians.ply"
        for name, make, bits_list in scenes:
            g = make()
            ply_best, ply_median, _ = timed(lambda g=g: write_ply(ply, g), args.repeat)
            for bits in bits_list:
                spz_best, spz_median, spz_cpu = timed(
                    lambda g=g, bits=bits: write_spz(spz, g, fractional_bits=bits, threads=args.threads), args.repeat)
                used = fractional_bits_for(g.means) if bits is None else bits
                label = "rule" if bits is None else "fixed"
                print(f"| {name} | {len(g):,} | {used} ({label}) | {spz_best:.2f} / {spz_median:.2f} | "
                      f"{spz_cpu:.2f} | {spz.stat().st_size / 1e6:.1f} | {ply_best:.2f} / {ply_median:.2f} | "
                      f"{ply.stat().st_size / 1e6:.1f} | {ply.stat().st_size / spz.stat().st_size:.2f} |",
                      flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
