"""Benchmark a 60-frame fly-through of the official-size scene (2.13 M Gaussians at 294x518).

Uses the scene of ``bench/render.py`` (2 source views x 7 Gaussians per pixel), its two source
cameras, the ``interpolate`` trajectory, the chosen backend, and the H.264 writer; prints the total
time, the time per frame and the peak RSS of this process.

    python bench/flythrough.py [--frames 60] [--backend cpu] [--depth]
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import resource
import tempfile
import time
from pathlib import Path

import torch

from structsplat.outputs.flythrough import FlythroughOptions, write_flythrough
from structsplat.types import Cameras, Gaussians


def _scene() -> tuple[Gaussians, Cameras]:
    spec = importlib.util.spec_from_file_location("bench_render", Path(__file__).with_name("render.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    s = mod.make_scene()
    g = Gaussians(s["means"], s["quats"], s["scales"], s["opacities"], s["colors"])
    ang = -0.08  # source view 1 of the scene: 0.3 to the right, turned inward (camera-to-world)
    r = torch.tensor([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]])
    t = torch.tensor([0.3, 0.0, 0.0])
    w2c1 = torch.cat([r.T, (-r.T @ t)[:, None]], dim=1)
    ext = torch.stack([torch.eye(4)[:3], w2c1])
    k = s["Ks"].expand(2, 3, 3).clone()
    return g, Cameras(ext, k, s["width"], s["height"], ["src0", "src1"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--depth", action="store_true", help="RGB beside colourised depth")
    args = ap.parse_args()
    gaussians, cameras = _scene()
    opts = FlythroughOptions(frames=args.frames, backend=args.backend, with_depth=args.depth)
    out = Path(tempfile.mkdtemp()) / "fly.mp4"
    write_flythrough(out, gaussians, cameras, FlythroughOptions(frames=2, backend=args.backend))  # warm-up
    start = time.perf_counter()
    write_flythrough(out, gaussians, cameras, opts)
    total = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"{len(gaussians):,} Gaussians, {args.frames} frames {cameras.width}x{cameras.height}, backend "
          f"{args.backend}{' + depth' if args.depth else ''}: total {total:.1f} s, {total / args.frames:.2f} s/frame, "
          f"peak RSS {peak:.2f} GiB, video {out.stat().st_size / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
