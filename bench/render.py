"""Rendering benchmark: the official output size, forward and forward+backward, per backend.

The scene is the feed-forward layout of the ``pixel_aligned`` fixture, scaled up: 2 source views, 7 Gaussians
per pixel of a 294×518 (H×W) depth map each, 2,132,088 Gaussians in all, rendered at 294×518 from source
camera 0. Every measurement runs in a fresh subprocess (``--child``) so that ``ru_maxrss`` is that
measurement's
peak resident memory (torch allocations included), with the thread count pinned for torch and numba.

Usage::

    python bench/render.py                       # cpu and torch, full size, 2 threads
    python bench/render.py --scale 0.25 --backends cpu --repeat 3
    python bench/render.py --child cpu fwd 1.0 3 2   # one measurement (used internally)

Prints a markdown table: wall seconds per frame (median of ``--repeat`` timed runs, after one warm-up run for
the numba backend), the process CPU time of the same run (both threads; on a shared machine it is the better
guide, wall time then includes waiting for a core), the peak RSS of the measurement's process, and the
1-minute load average at the end of the measurement.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

H_FULL, W_FULL, PER_PIXEL, VIEWS = 294, 518, 7, 2


def make_scene(scale: float = 1.0, seed: int = 0):
    """The benchmark scene: 2 views × 7 Gaussians per pixel, back-projected at integer pixel coordinates.

    Depth map of view v (like the fixture): a tilted, rippled plane at 3.0–4.45 with a box at 2.0–2.1;
    the 7 Gaussians of a pixel are jittered by up to half a pixel and ±1 % in depth. Scales give a screen
    footprint like the fixture's (σ ≈ 0.28–0.6 px); opacities sigmoid(1.5 + 1.5·N(0, 1)).

    Args:
        scale: linear image scale (1.0 = 294×518)
        seed: random seed

    Returns:
        dict with means [N, 3], quats [N, 4], scales [N, 3], opacities [N], colors [N, 3], viewmats [1, 4, 4],
        Ks [1, 3, 3], width, height
    """
    import torch

    g = torch.Generator().manual_seed(seed)
    H, W = max(16, round(H_FULL * scale)), max(16, round(W_FULL * scale))
    f = 80.0 * W / 98.0
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float32)
    vs, us = torch.meshgrid(
        torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij"
    )
    parts = []
    for view in range(VIEWS):
        d = (
            3.0
            + 1.2 * vs / H
            + 0.25 * torch.sin(4 * math.pi * us / W + view) * torch.cos(2 * math.pi * vs / H)
        )
        box = (us >= 0.3 * W) & (us < 0.57 * W) & (vs >= 0.25 * H) & (vs < 0.64 * H)
        d = torch.where(box, 2.0 + 0.1 * (us - 0.3 * W) / (0.27 * W), d)
        u = us[..., None] + torch.rand(H, W, PER_PIXEL, generator=g) - 0.5
        v = vs[..., None] + torch.rand(H, W, PER_PIXEL, generator=g) - 0.5
        z = d[..., None] * (1 + 0.01 * torch.randn(H, W, PER_PIXEL, generator=g))
        cam = torch.stack([(u - W / 2) / f * z, (v - H / 2) / f * z, z], dim=-1).reshape(-1, 3)
        if view == 1:  # source view 1 sits 0.3 to the right, turned inward; cam-to-world = (R, t)
            ang = -0.08
            R = torch.tensor(
                [[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]]
            )
            cam = cam @ R.T + torch.tensor([0.3, 0.0, 0.0])
        n = cam.shape[0]
        zz = cam[:, 2:3].clamp_min(0.5)
        scales = 0.005 * (80.0 / f) * zz * (0.7 + 0.8 * torch.rand(n, 3, generator=g))
        quats = torch.randn(n, 4, generator=g)
        quats = quats / quats.norm(dim=1, keepdim=True)
        opac = torch.sigmoid(1.5 + 1.5 * torch.randn(n, generator=g))
        ramp = torch.stack([us / W, vs / H, 0.5 + 0.5 * torch.sin(2 * math.pi * (us + vs) / 37)], dim=-1)
        colors = ramp[:, :, None, :].expand(H, W, PER_PIXEL, 3).reshape(-1, 3)
        colors = colors + 0.02 * torch.randn(n, 3, generator=g)
        parts.append((cam, quats, scales, opac, colors))
    means, quats, scales, opac, colors = (torch.cat(x).contiguous() for x in zip(*parts, strict=True))
    return {
        "means": means,
        "quats": quats,
        "scales": scales,
        "opacities": opac,
        "colors": colors,
        "viewmats": torch.eye(4)[None],
        "Ks": K[None],
        "width": W,
        "height": H,
    }


def child(backend: str, what: str, scale: float, repeat: int, threads: int) -> dict:
    """One measurement in this process; returns timings and peak RSS."""
    import resource

    import torch

    torch.set_num_threads(threads)
    from structsplat.render import rasterize

    sc = make_scene(scale)
    n = sc["means"].shape[0]
    grads = what == "fwdbwd"
    times, info = [], {}
    warm = (
        0 if backend == "torch" else 1
    )  # numba loads its cached kernels on the first call; torch has no JIT
    cpu_times = []
    for it in range(repeat + warm):
        leaves = [
            sc[k].clone().requires_grad_(grads) for k in ("means", "quats", "scales", "opacities", "colors")
        ]
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.set_grad_enabled(grads):
            r, a, meta = rasterize(
                *leaves, sc["viewmats"], sc["Ks"], sc["width"], sc["height"], mode="RGB+ED", backend=backend
            )
            if grads:
                (r.sum() + a.sum()).backward()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if it >= warm:
            times.append(dt)
            cpu_times.append(dc)
        info = {
            "n_isects": meta.n_isects,
            "alpha_mean": float(a.mean()),
            "mean_contrib": float(meta.n_contrib.float().mean()) if meta.n_contrib is not None else None,
        }
        del r, a, meta, leaves
    times.sort()
    cpu_times.sort()
    with open("/proc/loadavg") as fh:
        load = float(fh.read().split()[0])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB -> MiB on Linux
    return {
        "backend": backend,
        "what": what,
        "N": n,
        "width": sc["width"],
        "height": sc["height"],
        "threads": threads,
        "seconds": times[len(times) // 2],
        "all_seconds": times,
        "peak_rss_mib": peak,
        "cpu_seconds": cpu_times[len(cpu_times) // 2],
        "loadavg": load,
        **info,
    }


def run_child(backend: str, what: str, scale: float, repeat: int, threads: int) -> dict:
    env = dict(
        os.environ, NUMBA_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads)
    )
    cmd = [sys.executable, __file__, "--child", backend, what, str(scale), str(repeat), str(threads)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=1.0, help="linear image scale (1.0 = 294x518, 2.13 M)")
    ap.add_argument("--backends", default="cpu,torch")
    ap.add_argument("--what", default="fwd,fwdbwd")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per measurement (after one warm-up)")
    ap.add_argument("--torch-repeat", type=int, default=1, help="timed runs for the slow torch backend")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--child", nargs=5, metavar=("BACKEND", "WHAT", "SCALE", "REPEAT", "THREADS"))
    args = ap.parse_args()
    if args.child:
        b, w, s, r, t = args.child
        print(json.dumps(child(b, w, float(s), int(r), int(t))))
        return
    rows = []
    for backend in args.backends.split(","):
        for what in args.what.split(","):
            rep = args.torch_repeat if backend == "torch" else args.repeat
            res = run_child(backend, what, args.scale, rep, args.threads)
            rows.append(res)
            print(
                f"# {backend} {what}: {res['seconds']:.3f} s, peak {res['peak_rss_mib']:.0f} MiB",
                file=sys.stderr,
            )
    r0 = rows[0]
    print(
        f"Scene: {r0['N']:,} Gaussians, {r0['height']}x{r0['width']} (HxW), {r0['threads']} threads, "
        f"{r0['n_isects']:,} (Gaussian, tile) pairs, mean alpha {r0['alpha_mean']:.3f}"
    )
    print()
    print(
        "| backend | pass | wall s / frame (median) | runs (s) | CPU s (both threads) | peak RSS (MiB) "
        "| load avg |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        runs = ", ".join(f"{x:.3f}" for x in r["all_seconds"])
        print(
            f"| {r['backend']} | {r['what']} | {r['seconds']:.3f} | {runs} | {r['cpu_seconds']:.3f} | "
            f"{r['peak_rss_mib']:.0f} | {r['loadavg']:.1f} |"
        )
    by = {(r["backend"], r["what"]): r["seconds"] for r in rows}
    for what in args.what.split(","):
        if ("cpu", what) in by and ("torch", what) in by:
            print(f"\ntorch / cpu, {what}: {by[('torch', what)] / by[('cpu', what)]:.1f}x")


if __name__ == "__main__":
    main()
