"""Export a structsplat-lite training checkpoint as the weights shipped in the package.

    python tools/export_lite.py runs/lite

Writes ``structsplat/weights/bundled/structsplat-lite.safetensors`` (float16 storage, every
floating tensor; loaded back as float32) and ``structsplat-lite.json``: its sha256 and size, the
training step, CPU time, the command that reproduces it, and every training source with its
licence. Both files are written to temporary names and renamed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from safetensors.torch import save_file

from structsplat.data.textures import PHOTO_SOURCES
from structsplat.io.atomic import atomic_path, write_json_atomic
from structsplat.models.presets import BUNDLED_DIR, LITE_PRESET, load_checkpoint
from structsplat.train.checkpoint import find_latest
from structsplat.weights.sources import sha256_file


def _cpu_hours(run_dir: Path, step: int, start: int = 0) -> float | None:
    """CPU-hours (unrounded) from ``start`` to ``step`` from metrics.jsonl (2 cores × wall time between records).

    Steps redone after a stop (a resume from the last checkpoint) are counted once.
    """
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return None
    seconds, last = 0.0, start
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        if rec["step"] > step:
            break
        if rec.get("steps_per_s") and rec["step"] > last:
            seconds += (rec["step"] - last) / rec["steps_per_s"]
            last = rec["step"]
    return seconds * 2 / 3600


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="the lite run folder (its latest checkpoint) or a checkpoint folder")
    ap.add_argument("--out", type=Path, default=BUNDLED_DIR, help="output folder (default: the package's)")
    ap.add_argument("--config", default="examples/train_lite.yaml", help="the config the run trained with")
    ap.add_argument("--after", type=Path, default=None, metavar="RUN",
                    help="the run this one was started from (--resume-from RUN/checkpoints/step_N): its "
                         "CPU-hours to that step are added, and the record names both stages")
    ap.add_argument("--after-step", type=int, default=None, help="the step of --after the run started from")
    ap.add_argument("--after-config", default="examples/train_lite.yaml", help="the config of --after")
    args = ap.parse_args(argv)
    if (args.after is None) != (args.after_step is None):
        print("--after and --after-step go together", file=sys.stderr)
        return 2
    folder = args.checkpoint.resolve()
    if not (folder / "structsplat.json").is_file():
        latest = find_latest(folder)
        if latest is None:
            print(f"{folder}: neither a checkpoint folder nor a run folder with a checkpoint", file=sys.stderr)
            return 2
        folder = latest.resolve()
    loaded = load_checkpoint(folder, progress=False)
    meta = json.loads((folder / "structsplat.json").read_text())
    if meta.get("preset") != LITE_PRESET:
        print(f"{folder}: a checkpoint of {meta.get('preset')!r}, not {LITE_PRESET!r}", file=sys.stderr)
        return 2
    state = {k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in loaded.model.state_dict().items()}
    args.out.mkdir(parents=True, exist_ok=True)
    weights = args.out / f"{LITE_PRESET}.safetensors"
    with atomic_path(weights) as tmp:
        save_file(state, str(tmp), metadata={"format": "structsplat-bundled", "preset": LITE_PRESET})
    step = int(meta.get("training_step", 0))
    run_dir = folder.parent.parent  # RUN/checkpoints/step_N
    command = (f"structsplat train {args.config} --output_dir=RUN (then --resume, or tools/train_lite.sh RUN "
               f"1 {args.config}, until done); python tools/export_lite.py RUN")
    hours = _cpu_hours(run_dir, step)
    training = {"step": step, "cpu_hours": None if hours is None else round(hours, 2), "config": args.config,
                "command": command}
    if args.after is not None:
        first = _cpu_hours(args.after, args.after_step)
        then = _cpu_hours(run_dir, step, start=args.after_step)
        training["cpu_hours"] = None if first is None or then is None else round(first + then, 2)
        training["stages"] = [{"config": args.after_config, "steps": [0, args.after_step]},
                              {"config": args.config, "steps": [args.after_step, step]}]
        training["command"] = (f"structsplat train {args.after_config} --output_dir=RUN0 --stop_after="
                               f"{args.after_step}; structsplat train {args.config} --resume-from "
                               f"RUN0/checkpoints/step_{args.after_step:07d} --output_dir=RUN (then --resume until "
                               f"done); python tools/export_lite.py RUN --config {args.config} --after RUN0 "
                               f"--after-step {args.after_step}")
    record = {
        "preset": LITE_PRESET,
        "sha256": sha256_file(weights),
        "bytes": weights.stat().st_size,
        "storage": "float16",
        "parameters": sum(v.numel() for v in state.values()),
        "training": training,
        "licence": "MIT (as structsplat)",
        "training_sources": [
            {"source": "structsplat.data.synthetic procedural scenes, seeds 0-899999", "licence": "MIT (our code)"},
            *({"source": f"scikit-image skimage/data/{name} ({author})", "licence": lic}
              for name, (lic, author) in PHOTO_SOURCES.items()),
        ],
    }
    write_json_atomic(args.out / f"{LITE_PRESET}.json", record)
    weights.chmod(0o644)
    print(f"wrote {weights} ({record['bytes'] / 1e6:.1f} MB, step {step}, sha256 {record['sha256'][:12]}…)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
