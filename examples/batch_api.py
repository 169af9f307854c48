"""Scripted batch reconstruction with the Python API.

Loads the model once and reconstructs every scene folder (or video) under a root, writing one
output folder per input. Usage:

    python examples/batch_api.py INPUT_ROOT OUTPUT_ROOT [--model NAME_OR_CHECKPOINT] [--views N]

``--model auto`` (the default) takes the official model when its weights are in the local
huggingface_hub cache and the bundled structsplat-lite otherwise; a preset name, a checkpoint folder
or an ``hf://`` id picks one. A scene whose output folder has a ``report.json`` is skipped.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import structsplat
from structsplat.outputs.flythrough import FlythroughOptions

VIDEO_SUFFIXES = {".mp4", ".mov", ".mkv", ".avi", ".webm"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("inputs", type=Path)
    parser.add_argument("outputs", type=Path)
    parser.add_argument("--model", default="auto")
    parser.add_argument("--views", type=int, default=2)
    args = parser.parse_args()

    model = structsplat.create_model(args.model)  # loaded once, reused for every scene
    scenes = sorted(p for p in args.inputs.iterdir() if p.is_dir() or p.suffix.lower() in VIDEO_SUFFIXES)
    for scene in scenes:
        out = args.outputs / scene.stem
        if (out / "report.json").exists():
            print(f"{scene.name}: done already, skipped")
            continue
        rec = structsplat.reconstruct(scene, views=args.views, model=model)
        rec.save(out, force=True, flythrough=FlythroughOptions(frames=30))
        print(f"{scene.name}: {len(rec.gaussians):,} Gaussians, cameras {rec.cameras.names} -> {out}")


if __name__ == "__main__":
    main()
