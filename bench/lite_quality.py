"""Benchmark: quality of structsplat-lite on held-out procedural scenes and on the bundled real scene.

Run: ``python bench/lite_quality.py [--model structsplat-lite|CHECKPOINT] [--cases 50] [--json OUT]``.

Held-out cases are the procedural scenes ``synthetic:1000000+N`` (training uses seeds below
900000): sources at frames 0 and 10, 2 to 4 targets between (by seed), the paper's protocol
(:func:`structsplat.train.evaluate.evaluate`, two-stream camera alignment, 256×256 centre crops)
at the model's size, textures mipmapped (``--point-sampled``: as stage 1 of the recipe drew them). For each
model it prints target PSNR and SSIM, the nearest-source baseline
(the closest source image shown at the target), source depth AbsRel (median-scaled; over the pixels
that see a surface, and over every pixel with the sky dome at its drawn radius), and the
rotation and centre-direction errors of the target cameras, with the network's cameras; the same
model with random weights (same seed) is the untrained reference. ``examples/fox`` (real photos with COLMAP poses; never
trained on) is evaluated the same way, without depth (it has no ground-truth depth), and the
bundled video ``examples/apple_video/apple.mp4`` (no poses: sources at frames 0 and 10, 4 targets
between, rendering metrics only, read as ``reconstruct`` reads it).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
HELD_OUT = 1_000_000
COLUMNS = ("psnr", "ssim", "nearest_psnr", "nearest_ssim", "depth_absrel", "depth_absrel_all", "rot_err_deg",
           "rot_identity_deg", "trans_err_rel")


def _row(label: str, summary: dict) -> str:
    cells = [f"{summary[c]:.3f}" if isinstance(summary.get(c), float) else "-" for c in COLUMNS]
    return f"| {label} | {summary['cases']} | " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="structsplat-lite", help="preset (bundled weights) or checkpoint folder")
    ap.add_argument("--cases", type=int, default=50, help="held-out procedural scenes")
    ap.add_argument("--first-seed", type=int, default=HELD_OUT,
                    help=f"first procedural seed (default {HELD_OUT}, the held-out set; 3000000: the development "
                         "seeds, used neither in training nor held-out, to tune on)")
    ap.add_argument("--no-untrained", action="store_true", help="skip the random-weights reference")
    ap.add_argument("--no-fox", action="store_true", help="skip examples/fox")
    ap.add_argument("--no-video", action="store_true", help="skip examples/apple_video/apple.mp4")
    ap.add_argument("--point-sampled", action="store_true",
                    help="draw the held-out scenes with point-sampled textures (as stage 1 of the recipe drew them)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the summaries here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from structsplat.data.synthetic import SyntheticConfig
    from structsplat.models.presets import LITE_PRESET, create_model
    from structsplat.train.eval_cases import cases_from_data
    from structsplat.train.evaluate import evaluate

    loaded = create_model(args.model, progress=False)
    model = loaded.model
    syn = SyntheticConfig(size=tuple(model.image_size), mipmap=not args.point_sampled)
    cases = cases_from_data([f"synthetic:{args.first_seed}+{args.cases}"], gap=10, num_targets=0, synthetic=syn)
    runs = [(f"{loaded.name} (trained)", model, cases)]
    if not args.no_untrained:
        torch.manual_seed(0)
        preset = LITE_PRESET if args.model in (LITE_PRESET,) else json.loads(
            (Path(args.model) / "structsplat.json").read_text()).get("preset", LITE_PRESET)
        runs.append(("untrained (random init)", create_model(preset, random_init=True).model, cases))
    if not args.no_fox:
        fox = cases_from_data([ROOT / "examples/fox"], gap=10, num_targets=4)
        runs.append((f"{loaded.name} on examples/fox", model, fox))
    if not args.no_video:
        video = cases_from_data([ROOT / "examples/apple_video/apple.mp4"], gap=10, num_targets=4, pose_free=True)
        runs.append((f"{loaded.name} on examples/apple_video (no poses)", model, video))
    results = {}
    print("| model | cases | PSNR | SSIM | nearest-source PSNR | nearest-source SSIM | depth AbsRel | "
          "depth AbsRel, sky dome too | target rot. err (°) | no-rotation baseline (°) | "
          "target centre err (× scene depth) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    modes = ("network",)
    for label, net, cs in runs:
        for mode in modes:
            t0 = time.perf_counter()
            report = evaluate(net, cs, align="ours", render_backend="cpu", cameras=mode)
            report.summary["seconds"] = round(time.perf_counter() - t0, 1)
            name = f"{label}, {mode} cameras"
            results[name] = report.summary
            print(_row(name, report.summary), flush=True)
    print()
    for mode in modes:
        s = results[f"{runs[0][0]}, {mode} cameras"]
        print(f"{mode} cameras: trained vs nearest source {s['psnr'] - s['nearest_psnr']:+.2f} dB PSNR", end="")
        if not args.no_untrained:
            u = results[f"untrained (random init), {mode} cameras"]
            print(f", vs untrained {s['psnr'] - u['psnr']:+.2f} dB", end="")
        print()
    if args.json is not None:
        args.json.write_text(json.dumps({"model": args.model, "weights": loaded.weights, "sha256": loaded.sha256,
                                         "seeds": [args.first_seed, args.first_seed + args.cases - 1],
                                         "held_out": args.first_seed == HELD_OUT,
                                         "machine": platform.processor() or platform.machine(),
                                         "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
