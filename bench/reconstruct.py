"""Benchmark ``reconstruct`` end to end: total wall time and peak memory, split by step.

Usage:
    python bench/reconstruct.py [--model structsplat-dl3dv] [--random-init] [--views 2] [--frames 60]
                                [--input examples/fox] [--dtype fp32]

With ``--random-init`` the preset is built with random weights (where the official weights are not on
this machine): the time and memory of every step are those of the real model. ``--checkpoint DIR``
instead saves such a model once as a checkpoint and loads it from disk, as a user with weights does
(memory-mapped safetensors), so "load_model" is a load rather than a random initialisation. Runs
under mimalloc as the CLI does (``--allocator system`` for the system malloc). Each run happens in a
fresh subprocess so the peak RSS is that run's alone. Prints one table row per run.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _sane_cameras(model) -> None:
    """Random weights give degenerate cameras (FoV 0 or past 180°): bias the pose branch to sane ones.

    The camera head adds ``pose_branch``'s output over its 4 refinement iterations, so the bias is a
    quarter of the wanted encoding: t = (0.02, -0.03, 0.05), identity rotation, FoV 0.9 x 1.2 rad.
    """
    import torch

    fc2 = model.camera_head.pose_branch.fc2
    with torch.no_grad():
        fc2.weight.mul_(1e-3)
        fc2.bias.copy_(torch.tensor([0.02, -0.03, 0.05, 0.0, 0.0, 0.0, 1.0, 0.9, 1.2]) / 4)


def _child(args: argparse.Namespace) -> None:
    import torch

    import structsplat
    from structsplat.outputs.flythrough import FlythroughOptions

    t0 = time.perf_counter()
    if args.make_checkpoint:
        from structsplat.models.presets import save_checkpoint

        torch.manual_seed(0)
        model = structsplat.create_model(args.model, random_init=True)
        _sane_cameras(model.model)
        save_checkpoint(model.model, args.make_checkpoint, preset=args.model)
        return
    model = structsplat.create_model(args.model, random_init=args.random_init)
    if args.random_init:
        _sane_cameras(model.model)
    load = time.perf_counter() - t0
    rec = structsplat.reconstruct(args.input, views=args.views, model=model, dtype=args.dtype,
                                  low_memory=args.low_memory)
    out = Path(tempfile.mkdtemp()) / "out"
    fly = FlythroughOptions(frames=args.frames) if args.frames > 0 else None
    rec.save(out, flythrough=fly)
    total = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    print(json.dumps({"model": args.model, "views": args.views, "dtype": args.dtype, "frames": args.frames,
                      "gaussians": len(rec.gaussians), **rec.timings, "load_model": load, "total": total,
                      "peak_rss_gib": peak, "threads": torch.get_num_threads(),
                      "allocator": rec.settings.get("allocator")}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="structsplat-dl3dv")
    parser.add_argument("--random-init", action="store_true")
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--input", default=str(ROOT / "examples" / "fox"))
    parser.add_argument("--dtype", default="fp32")
    parser.add_argument("--low-memory", action="store_true", help="one view at a time through the head")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="load the model from this checkpoint folder (made once from random weights with "
                             "--model's preset when missing): the load path of real weights, memory-mapped")
    parser.add_argument("--make-checkpoint", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--allocator", default="mimalloc", choices=["mimalloc", "system"],
                        help="run under mimalloc (as the CLI does) or the system malloc")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args)
        return
    cmd = [sys.executable, __file__, "--child", "--model", args.model, "--views", str(args.views), "--frames",
           str(args.frames), "--input", args.input, "--dtype", args.dtype] + (["--random-init"] if args.random_init else []) \
        + (["--low-memory"] if args.low_memory else [])
    sys.path.insert(0, str(ROOT))
    from structsplat.runtime.allocator import child_environment

    try:
        env = child_environment(args.allocator)
    except RuntimeError as exc:
        sys.exit(str(exc))
    if args.checkpoint is not None:
        if not (args.checkpoint / "model.safetensors").is_file():
            subprocess.run([sys.executable, __file__, "--child", "--model", args.model, "--make-checkpoint",
                            str(args.checkpoint)], check=True, env=env)
        i = cmd.index("--model")
        cmd[i + 1] = str(args.checkpoint)
        cmd = [c for c in cmd if c != "--random-init"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        sys.exit(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "benchmark failed")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    keys = ["decode", "load_model", "inference", "write", "flythrough", "total"]
    print(f"allocator {row['allocator']}  low memory {args.low_memory}  model {row['model']}  views {row['views']}  dtype {row['dtype']}  fly-through frames {row['frames']}  "
          f"Gaussians {row['gaussians']:,}  threads {row['threads']}")
    print("  ".join(f"{k} {row[k]:.2f} s" for k in keys if k in row) + f"  peak RSS {row['peak_rss_gib']:.2f} GiB")


if __name__ == "__main__":
    main()
