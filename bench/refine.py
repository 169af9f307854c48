"""Refinement benchmark: one optimisation step (render, loss, backward, Adam) at the sizes the product runs.

Layouts (``--layout``):

- ``lite``: the bundled model's output, 2 views × 3 Gaussians per pixel of 112×196 (131,712 Gaussians),
  refined at twice the model size, 224×392 (``reconstruct --refine``'s default);
- ``official``: the official preset's, 2 views × 7 per pixel of 294×518 (2,132,088), at 294×518.

The scene is a rippled plane back-projected from two cameras (jittered, with random sizes and
opacities), the frames are renders of the same plane from four cameras around them with other colours,
so every step has real gradients. Each layout runs in a fresh subprocess so that ``ru_maxrss`` is its peak
resident memory. Prints a markdown table: the median wall time of a step and of its parts over
``--steps`` steps after ``--warmup`` (numba compiles on the first), the time 300 steps take at that rate,
the peak RSS and the load average.

Usage::

    python bench/refine.py                        # lite and official, cpu, 2 threads
    python bench/refine.py --layouts lite --steps 30
    python bench/refine.py --backend gsplat --device cuda   # on a GPU machine (bench/gpu_check.py)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time

LAYOUTS = {"lite": (112, 196, 3, 2.0), "official": (294, 518, 7, 1.0)}


def make_scene(h: int, w: int, per_pixel: int, seed: int = 0):
    """Gaussians of two views of a rippled plane (their count 2·h·w·per_pixel) and the camera intrinsics."""
    import torch

    from structsplat.types import Gaussians

    g = torch.Generator().manual_seed(seed)
    f = 0.8 * w
    vs, us = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    parts = []
    for view in range(2):
        d = 3.0 + 0.8 * vs / h + 0.2 * torch.sin(4 * math.pi * us / w + view)
        u = us[..., None] + torch.rand(h, w, per_pixel, generator=g) - 0.5
        v = vs[..., None] + torch.rand(h, w, per_pixel, generator=g) - 0.5
        z = d[..., None] * (1 + 0.01 * torch.randn(h, w, per_pixel, generator=g))
        cam = torch.stack([(u - w / 2) / f * z, (v - h / 2) / f * z, z], -1).reshape(-1, 3)
        cam[:, 0] += 0.3 * view
        parts.append(cam)
    means = torch.cat(parts)
    n = len(means)
    scales = 0.6 * means[:, 2:3] / f * (0.7 + 0.6 * torch.rand(n, 3, generator=g))
    quats = torch.randn(n, 4, generator=g)
    quats = quats / quats.norm(dim=1, keepdim=True)
    opac = torch.sigmoid(1.0 + torch.randn(n, generator=g))
    colors = torch.rand(n, 3, generator=g)
    k = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return Gaussians(means, quats, scales, opac, colors), k


def child(layout: str, backend: str, device: str, steps: int, warmup: int, threads: int) -> dict:
    import resource

    import torch

    torch.set_num_threads(threads)
    from structsplat.refine import RefineFrames, RefineOptions
    from structsplat.refine.loop import _extent, _optimizer, render_frame
    from structsplat.refine.loss import photometric_loss
    from structsplat.refine.params import GaussianParams
    from structsplat.render import rasterize, resolve_backend

    h, w, per_pixel, scale = LAYOUTS[layout]
    gaussians, k = make_scene(h, w, per_pixel)
    rh, rw = round(h * scale), round(w * scale)
    kr = k.clone()
    kr[:2] *= scale
    dev = torch.device(device)
    backend = resolve_backend(backend, dev)
    exts, ims = [], []
    other = torch.rand(len(gaussians), 3, generator=torch.Generator().manual_seed(1))
    for i in range(4):
        a = math.radians(-6 + 4 * i)
        e = torch.eye(4)
        e[:3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        e[0, 3] = -0.1 * i
        img, _, _ = rasterize(gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities, other,
                              e[None], kr[None], rw, rh, backend="torch" if backend == "torch" else "cpu")
        exts.append(e[:3])
        ims.append(img[0].permute(2, 0, 1).clamp(0, 1))
    frames = RefineFrames(torch.stack(ims), torch.stack(exts), kr.expand(4, 3, 3).clone(), [f"f{i}" for i in range(4)],
                          ["fit"] * 4)
    params = GaussianParams(gaussians.to(dev))
    deltas = torch.nn.Parameter(torch.zeros(4, 6, device=dev))
    opt = _optimizer(params, _extent(frames, gaussians.means), RefineOptions(), deltas)
    w2c, ks, targets = frames.w2c_4x4().to(dev), frames.intrinsics.to(dev), frames.images.to(dev)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    parts: dict[str, list[float]] = {"step": [], "render": [], "loss": [], "backward": [], "adam": []}
    for s in range(warmup + steps):
        i = s % 4
        sync()
        t0 = time.perf_counter()
        image, _, _ = render_frame(params, w2c[i], ks[i], (rh, rw), deltas[i], backend)
        sync()
        t1 = time.perf_counter()
        loss = photometric_loss(image, targets[i])
        sync()
        t2 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        sync()
        t3 = time.perf_counter()
        opt.step()
        sync()
        t4 = time.perf_counter()
        if s >= warmup:
            for key, v in zip(parts, (t4 - t0, t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                parts[key].append(v)
    med = {k: statistics.median(v) for k, v in parts.items()}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    return {"layout": layout, "gaussians": len(gaussians), "size": f"{rh}×{rw}", "backend": backend, **med,
            "peak_gb": peak, "load": os.getloadavg()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layouts", default="lite,official")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true", help="print one JSON line per layout")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.layouts, args.backend, args.device, args.steps, args.warmup, args.threads)))
        return
    rows = []
    for layout in args.layouts.split(","):
        cmd = [sys.executable, __file__, "--child", "--layouts", layout, "--backend", args.backend, "--device",
               args.device, "--steps", str(args.steps), "--warmup", str(args.warmup), "--threads", str(args.threads)]
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), NUMBA_NUM_THREADS=str(args.threads))
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True).stdout.strip().splitlines()[-1]
        rows.append(json.loads(out))
        if args.json:
            print(out)
    if args.json:
        return
    print(f"refinement step, {args.threads} threads, median of {args.steps} steps after {args.warmup}")
    print("| layout | Gaussians | size | backend | step s | render | loss | backward | Adam | 300 steps s | peak GB | load |")
    print("| --- | ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['layout']} | {r['gaussians']:,} | {r['size']} | {r['backend']} | {r['step']:.3f} | "
              f"{r['render']:.3f} | {r['loss']:.3f} | {r['backward']:.3f} | {r['adam']:.3f} | {300 * r['step']:.0f} | "
              f"{r['peak_gb']:.2f} | {r['load']:.2f} |")


if __name__ == "__main__":
    main()
