"""Benchmark: training throughput and peak memory of the small presets on CPU.

Run: ``python bench/train.py [--presets structsplat-small structsplat-cpu] [--steps 3] [--threads 2]``.
Each preset runs in its own subprocess (so its peak RSS is its own): one warm-up step, then
``--steps`` timed optimizer steps of the real training step (:class:`structsplat.train.step.TrainStep`:
source forward, two-stream target cameras, cpu-backend renders of sources + targets, the
official loss, backward through the decoder, AdamW) on examples/fox with the official view
sampling (2 sources 10 frames apart, 4 targets between, batch 1). Prints steps/s, images/s
(rendered views: sources + targets) and the peak resident memory of the process.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = {"structsplat-small": ROOT / "tests/fixtures/structsplat_small/weights.safetensors"}


def run_one(preset: str, steps: int, threads: int, targets: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from structsplat.models.presets import create_model
    from structsplat.train.config import DataConfig, LossConfig
    from structsplat.train.losses import StructSplatLoss
    from structsplat.train.step import TrainStep, freeze, trainable_parameters
    from structsplat.train.training_data import TrainingData

    torch.manual_seed(0)
    weights = WEIGHTS.get(preset)
    model = (create_model(preset, weights=weights) if weights else create_model(preset, random_init=True)).model
    freeze(model)
    step = TrainStep(model, StructSplatLoss(LossConfig(), announce=False), "cpu").train()
    params = [p for _, p in trainable_parameters(model)]
    opt = torch.optim.AdamW(params, lr=1e-5)
    data = TrainingData.from_config(DataConfig(roots=[str(ROOT / "examples/fox")], num_targets=targets),
                                    model.image_size)
    times = []
    for i in range(steps + 1):
        batch = data.batch(i, 1)
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        terms = step(batch.sources, batch.targets, batch.frame_order)
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        times.append(time.perf_counter() - t0)
    timed = times[1:]
    views = 2 + targets
    mean = sum(timed) / len(timed)
    return {"preset": preset, "size": list(model.image_size), "trainable": sum(p.numel() for p in params),
            "warmup_s": times[0], "step_s": mean, "best_step_s": min(timed), "steps_per_s": 1 / mean,
            "images_per_s": views / mean, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "threads": threads, "views": views}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["structsplat-small", "structsplat-cpu"])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--targets", type=int, default=4)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one, args.steps, args.threads, args.targets)))
        return
    import torch

    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} threads, "
          f"batch 1, 2 sources + {args.targets} targets, cpu render backend")
    print("| preset | size | trainable | warm-up s | step s (mean / best) | steps/s | images/s | peak RSS MiB |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for preset in args.presets:
        out = subprocess.run([sys.executable, __file__, "--one", preset, "--steps", str(args.steps), "--threads",
                              str(args.threads), "--targets", str(args.targets)], capture_output=True, text=True,
                             cwd=ROOT)
        if out.returncode != 0:
            print(f"| {preset} | failed: {out.stderr.strip().splitlines()[-1]} |")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"| {preset} | {r['size'][0]}×{r['size'][1]} | {r['trainable'] / 1e6:.2f} M | {r['warmup_s']:.1f} | "
              f"{r['step_s']:.2f} / {r['best_step_s']:.2f} | {r['steps_per_s']:.3f} | {r['images_per_s']:.2f} | "
              f"{r['peak_rss_mib']:.0f} |")


if __name__ == "__main__":
    main()
