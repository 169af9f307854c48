"""Benchmark ``reconstruct`` end to end: total wall time and peak memory, split by step.

Usage:
    python bench/reconstruct.py [--model structsplat-dl3dv] [--random-init] [--views 2] [--frames 60]
                                [--input examples/fox] [--dtype fp32]

With ``--random-init`` the preset is built with random weights (where the official weights are not on
this machine): the time and memory of every step are those of the real model. Each run happens in a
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


def _child(args: argparse.Namespace) -> None:
    import torch

    import structsplat
    from structsplat.flythrough import FlythroughOptions

    t0 = time.perf_counter()
    model = structsplat.create_model(args.model, random_init=args.random_init)
    if args.random_init:  # random weights give degenerate cameras (FoV 0): bias the pose branch to sane ones
        fc2 = model.model.camera_head.pose_branch.fc2
        with torch.no_grad():
            fc2.weight.mul_(0.01)
            fc2.bias.copy_(torch.tensor([0.02, -0.03, 0.05, 0.0, 0.0, 0.0, 1.0, 0.9, 1.2]))
    load = time.perf_counter() - t0
    rec = structsplat.reconstruct(args.input, views=args.views, model=model, dtype=args.dtype)
    out = Path(tempfile.mkdtemp()) / "out"
    fly = FlythroughOptions(frames=args.frames) if args.frames > 0 else None
    rec.save(out, flythrough=fly)
    total = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    print(json.dumps({"model": args.model, "views": args.views, "dtype": args.dtype, "frames": args.frames,
                      "gaussians": len(rec.gaussians), **rec.timings, "load_model": load, "total": total,
                      "peak_rss_gib": peak, "threads": torch.get_num_threads()}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="structsplat-dl3dv")
    parser.add_argument("--random-init", action="store_true")
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--input", default=str(ROOT / "examples" / "fox"))
    parser.add_argument("--dtype", default="fp32")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args)
        return
    cmd = [sys.executable, __file__, "--child", "--model", args.model, "--views", str(args.views), "--frames",
           str(args.frames), "--input", args.input, "--dtype", args.dtype] + (["--random-init"] if args.random_init else [])
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "benchmark failed")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    keys = ["decode", "load_model", "inference", "write", "flythrough", "total"]
    print(f"model {row['model']}  views {row['views']}  dtype {row['dtype']}  fly-through frames {row['frames']}  "
          f"Gaussians {row['gaussians']:,}  threads {row['threads']}")
    print("  ".join(f"{k} {row[k]:.2f} s" for k in keys if k in row) + f"  peak RSS {row['peak_rss_gib']:.2f} GiB")


if __name__ == "__main__":
    main()
