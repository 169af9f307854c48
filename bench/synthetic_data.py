"""Benchmark: how fast the procedural scenes are made, against a training step.

Run: ``python bench/synthetic_data.py [--size 112 196] [--examples 20] [--threads 2]``.

Times building a scene from its seed (layout, textures, camera path) and rendering the six views
of a training example (2 sources + 4 targets) by ray casting, over ``--examples`` seeds, the way
:class:`structsplat.train.training_data.TrainingData` draws them. Prints milliseconds per example and per
view, split into scene construction and rendering.
"""

from __future__ import annotations

import argparse
import statistics
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, nargs=2, default=(112, 196), metavar=("H", "W"))
    ap.add_argument("--examples", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from structsplat.data.sampling import sample_training_views, step_rng
    from structsplat.data.synthetic import SyntheticConfig, SyntheticScene

    cfg = SyntheticConfig(size=tuple(args.size))
    SyntheticScene(0, cfg).render(0)  # warm caches (photos)
    build, render = [], []
    for seed in range(args.examples):
        t0 = time.perf_counter()
        scene = SyntheticScene(seed, cfg)
        t1 = time.perf_counter()
        sample = sample_training_views(len(scene), gap=10, num_targets=4, rng=step_rng(0, seed))
        scene.views(sample, tuple(args.size))
        t2 = time.perf_counter()
        build.append(t1 - t0)
        render.append(t2 - t1)
    views = 6
    total = [a + b for a, b in zip(build, render, strict=True)]
    print(f"procedural examples at {args.size[0]}x{args.size[1]}, {views} views each, {args.examples} seeds, "
          f"{args.threads} threads")
    print(f"  scene construction: median {1e3 * statistics.median(build):.0f} ms")
    print(f"  rendering:          median {1e3 * statistics.median(render):.0f} ms "
          f"({1e3 * statistics.median(render) / views:.0f} ms a view)")
    print(f"  example:            median {1e3 * statistics.median(total):.0f} ms, max {1e3 * max(total):.0f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
