"""Model forward benchmark: per-module wall time, total and peak RSS, fp32 and bf16, plus equivalence.

``python bench/model.py`` builds the official preset (``structsplat-dl3dv``) with random weights
(``torch.manual_seed(0)``), runs the source-only forward ``model(images[None])`` on 2 random views at
294x518, and prints for each precision (each in its own subprocess, so the peak RSS is clean):

- the wall time of the aggregator, camera head, semantic encoder, DPT decoder, the texture
  encoder's two full-resolution residual units (image branch, fused output), the rest (the image
  convolution, ``proj``, ``output_convs``, activations, world transform) and the total;
- the resident memory after building, and the peak resident memory of the process.

Then it compares the bf16 outputs with the fp32 ones (max/mean |diff| of means, colours, opacities)
and runs the ``structsplat_small`` golden fixture through the bf16 path against its stored outputs.

Children run under mimalloc, as the CLI's heavy commands do (``structsplat/runtime/allocator.py``);
``--allocator system`` measures the system malloc instead. "first pass" is the first forward of the
process (it also pays for faulting in the peak memory once); the other rows are the best of ``--repeat``.

Options: ``--views N``, ``--modes fp32,bf16``, ``--repeat R`` (forward passes per subprocess, the
best is reported), ``--checkpoint`` (also write a random-weights checkpoint to /tmp once and measure
the RSS of loading it in a fresh process), ``--no-equivalence``, ``--src DIR`` (import structsplat
from another source tree, e.g. an export of an older commit, for a baseline; that tree has no
``to_inference``, so only its default fp32 path is measured).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "structsplat_small"
CHECKPOINT = Path(tempfile.gettempdir()) / "structsplat_bench_random_ckpt"
MODULES = ("aggregator", "camera_head", "sem_encoder", "gaussian_predictor.gaussian_decoder",
           "gaussian_predictor.tex_encoder.img_res_conv_block.1",
           "gaussian_predictor.tex_encoder.output_res_conv_block")
LABELS = {"aggregator": "aggregator", "camera_head": "camera head", "sem_encoder": "semantic",
          "gaussian_predictor.gaussian_decoder": "decoder",
          "gaussian_predictor.tex_encoder.img_res_conv_block.1": "texture img",
          "gaussian_predictor.tex_encoder.output_res_conv_block": "texture out",
          "rest": "rest", "total": "total", "first_total": "first pass"}


def child_environment(allocator: str) -> dict[str, str]:
    """The children's environment: mimalloc preloaded as ``structsplat`` does for its heavy commands."""
    sys.path.insert(0, str(ROOT))
    from structsplat.runtime.allocator import child_environment as environment

    try:
        return environment(allocator)
    except RuntimeError as exc:
        sys.exit(str(exc))


def rss_mb() -> float:
    """Current resident set size of this process in MB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _images(views: int, size: tuple[int, int]):
    import torch

    g = torch.Generator().manual_seed(1)
    return torch.rand(views, 3, *size, generator=g)


class _ModuleTimer:
    """Forward pre/post hooks accumulating the wall time of one module."""

    def __init__(self, module, name: str, times: dict[str, float]) -> None:
        self.name, self.times, self.start = name, times, 0.0
        self.handles = [module.register_forward_pre_hook(self.pre), module.register_forward_hook(self.post)]

    def pre(self, module, args) -> None:
        self.start = time.perf_counter()

    def post(self, module, args, output) -> None:
        self.times[self.name] = self.times.get(self.name, 0.0) + time.perf_counter() - self.start

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


def _timed_forward(model, images, repeat: int):
    """Best-of-``repeat`` wall time of the forward and of each module (hooks), and the last prediction."""
    import torch

    best: dict[str, float] = {}
    first = None
    for _ in range(repeat):
        times: dict[str, float] = {}
        timers = [_ModuleTimer(model.get_submodule(n), n, times) for n in MODULES if _has(model, n)]
        t0 = time.perf_counter()
        with torch.inference_mode():
            pred = model(images[None])
        times["total"] = time.perf_counter() - t0
        for t in timers:
            t.remove()
        times["rest"] = times["total"] - sum(times.get(n, 0.0) for n in MODULES)
        first = times["total"] if first is None else first
        times["first_total"] = first
        if not best or times["total"] < best["total"]:
            best = times
    return best, pred


def _has(model, name: str) -> bool:
    try:
        model.get_submodule(name)
        return True
    except AttributeError:
        return False


def child(mode: str, views: int, repeat: int, save: str | None, checkpoint: bool) -> None:
    import torch

    from structsplat.models.presets import create_model

    result: dict[str, object] = {"mode": mode, "rss_start_mb": rss_mb()}
    t0 = time.perf_counter()
    if checkpoint:
        model = create_model(str(CHECKPOINT)).model
    else:
        torch.manual_seed(0)
        model = create_model("structsplat-dl3dv", random_init=True).model
    result["build_s"] = time.perf_counter() - t0
    result["rss_built_mb"] = rss_mb()
    if mode == "bf16":
        model.to_inference(torch.bfloat16)
    elif hasattr(model, "to_inference"):
        model.to_inference(torch.float32)
    result["rss_ready_mb"] = rss_mb()
    result["weights_mb"] = sum(p.numel() * p.element_size() for p in model.parameters()) / 2**20
    images = _images(views, model.image_size)
    times, pred = _timed_forward(model, images, repeat)
    result["times"] = times
    result["rss_after_forward_mb"] = rss_mb()
    result["peak_rss_mb"] = peak_rss_mb()
    result["threads"] = torch.get_num_threads()
    if save:
        torch.save({k: getattr(pred, k).float() for k in ("means", "colors", "opacities", "scales", "quats")},
                   save)
    print("RESULT " + json.dumps(result), flush=True)


def run_child(mode: str, args: argparse.Namespace, save: str | None = None, checkpoint: bool = False) -> dict:
    cmd = [sys.executable, __file__, "--child", mode, "--views", str(args.views), "--repeat", str(args.repeat)]
    if save:
        cmd += ["--save", save]
    if checkpoint:
        cmd += ["--from-checkpoint"]
    env = child_environment(args.allocator)
    if args.src:
        env["PYTHONPATH"] = os.pathsep.join([args.src, env.get("PYTHONPATH", "")])
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    line = next(x for x in out.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[7:])


def write_checkpoint() -> None:
    """A random-weights official checkpoint in /tmp (written once)."""
    import torch

    from structsplat.models.presets import create_model, save_checkpoint

    if (CHECKPOINT / "model.safetensors").is_file():
        return
    torch.manual_seed(0)
    save_checkpoint(create_model("structsplat-dl3dv", random_init=True).model, CHECKPOINT,
                    preset="structsplat-dl3dv")


def fixture_bf16() -> dict[str, float]:
    """Max |diff| of the bf16 path against the small fixture's stored outputs, relative to max|stored|."""
    import torch
    from safetensors.torch import load_file

    from structsplat.models.presets import create_model

    model = create_model("structsplat-small", weights=FIXTURE / "weights.safetensors").model
    model.to_inference(torch.bfloat16)
    io = load_file(str(FIXTURE / "io.safetensors"))
    with torch.inference_mode():
        pred = model(io["source_images"], return_maps=True)
    ours = {"gs_means_world": pred.means, "gs_colors": pred.colors, "gs_opacities": pred.opacities,
            "gs_scales": pred.scales, "gs_quats_world_wxyz": pred.quats, "src_pose_enc": pred.pose_enc,
            "raw_depth": pred.maps.raw.depth, "raw_color": pred.maps.raw.color}
    return {k: float((v.float() - io[k]).abs().max() / io[k].abs().max()) for k, v in ours.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--child")
    p.add_argument("--save")
    p.add_argument("--from-checkpoint", action="store_true")
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--modes", default="fp32,bf16")
    p.add_argument("--checkpoint", action="store_true")
    p.add_argument("--no-equivalence", action="store_true")
    p.add_argument("--src")
    p.add_argument("--allocator", default="mimalloc", choices=["mimalloc", "system"],
                   help="run the children under mimalloc (as the CLI does) or the system malloc")
    args = p.parse_args()
    if args.child:
        child(args.child, args.views, args.repeat, args.save, args.from_checkpoint)
        return

    from structsplat.runtime.cpu import cpu_info

    cpu = cpu_info()
    print(f"CPU: {cpu.model}; capability {cpu.capability}; bf16 "
          + (f"native ({', '.join(cpu.bf16_flags)})" if cpu.bf16_native else "emulated")
          + (f"; oneDNN capped at {cpu.onednn_isa_cap}" if cpu.onednn_isa_cap else ""))
    with open("/proc/loadavg") as f:
        print(f"load average before: {f.read().split()[:3]}; {os.cpu_count()} cores; allocator {args.allocator}")
    results, saved = {}, {}
    for mode in args.modes.split(","):
        saved[mode] = str(Path(tempfile.gettempdir()) / f"structsplat_bench_{mode}.pt")
        results[mode] = run_child(mode, args, save=saved[mode])
        print(f"{mode}: {json.dumps(results[mode])}", flush=True)
    names = [*MODULES, "rest", "total", "first_total"]
    print(f"\n{args.views} views at 294x518, random weights, seconds (best of {args.repeat})")
    print(f"{'module':<14}" + "".join(f"{m:>10}" for m in results))
    for n in names:
        print(f"{LABELS[n]:<14}" + "".join(f"{r['times'].get(n, float('nan')):10.2f}" for r in results.values()))
    for key, label in (("weights_mb", "weights MB"), ("rss_ready_mb", "RSS ready MB"),
                       ("peak_rss_mb", "peak RSS MB")):
        print(f"{label:<14}" + "".join(f"{r[key]:10.0f}" for r in results.values()))
    with open("/proc/loadavg") as f:
        print(f"load average after: {f.read().split()[:3]}")

    if args.checkpoint:
        write_checkpoint()
        r = run_child("fp32", args, checkpoint=True)
        print(f"\nloaded checkpoint ({CHECKPOINT}), fp32: weights {r['weights_mb']:.0f} MB; RSS before load "
              f"{r['rss_start_mb']:.0f} MB, after load {r['rss_built_mb']:.0f} MB, after forward "
              f"{r['rss_after_forward_mb']:.0f} MB, peak {r['peak_rss_mb']:.0f} MB; forward {r['times']['total']:.1f} s")
        r = run_child("bf16", args, checkpoint=True)
        print(f"loaded checkpoint, bf16: weights {r['weights_mb']:.0f} MB; RSS after load {r['rss_built_mb']:.0f} MB, "
              f"after to_inference {r['rss_ready_mb']:.0f} MB, after forward {r['rss_after_forward_mb']:.0f} MB, "
              f"peak {r['peak_rss_mb']:.0f} MB; forward {r['times']['total']:.1f} s")

    if not args.no_equivalence and {"fp32", "bf16"} <= set(results):
        import torch

        a, b = torch.load(saved["fp32"]), torch.load(saved["bf16"])
        print("\nbf16 vs fp32 at full size (random weights): max |diff|, mean |diff|, max |fp32|")
        for k in ("means", "colors", "opacities", "scales"):
            d = (a[k] - b[k]).abs()
            print(f"  {k:<10} {d.max():10.3e} {d.mean():10.3e} {a[k].abs().max():10.3e}")
        print("\nbf16 path on the structsplat_small fixture: max |diff| / max |stored|")
        for k, v in fixture_bf16().items():
            print(f"  {k:<22} {v:10.3e}")


if __name__ == "__main__":
    main()
