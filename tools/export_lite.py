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
from structsplat.models.presets import BUNDLED_DIR, LITE_PRESET, load_checkpoint
from structsplat.runtime.atomic import atomic_path, write_json_atomic
from structsplat.train.checkpoint import find_latest
from structsplat.train.runtime import read_metrics
from structsplat.weights.sources import sha256_file


def _cpu_hours(run_dir: Path, step: int, start: int = 0) -> float | None:
    """CPU-hours (unrounded) from ``start`` to ``step`` from metrics.jsonl (2 cores × wall time between records).

    Steps redone after a stop (a resume from the last checkpoint) are counted once.
    """
    if not (run_dir / "metrics.jsonl").is_file():
        return None
    seconds, last = 0.0, start
    for rec in read_metrics(run_dir):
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
    ap.add_argument("--config", default="recipes/lite/scratch.yaml", help="the config the run trained with")
    ap.add_argument("--after", type=Path, action="append", default=[], metavar="RUN",
                    help="a run this one descends from (--resume-from RUN/checkpoints/step_N), oldest first; "
                         "repeat for a chain: their CPU-hours to those steps are added, and the record names "
                         "every stage")
    ap.add_argument("--after-step", type=int, action="append", default=[],
                    help="the step of each --after the next stage started from")
    ap.add_argument("--after-config", action="append", default=[],
                    help="the config of each --after (default recipes/lite/scratch.yaml for all)")
    ap.add_argument("--after-overrides", action="append", default=[],
                    help="the command-line overrides of each --after stage (--after-overrides=\"--steps=6400 ...\"; empty for none; default none for all)")
    ap.add_argument("--from-record", type=Path, default=None, metavar="JSON",
                    help="the structsplat-lite.json of the weights this run started from (model.weights, a fresh "
                         "optimiser): its stages and CPU-hours come first, and this run's steps are counted on "
                         "from its step")
    ap.add_argument("--overrides", default="",
                    help="the command-line overrides of this last stage, for the record (--overrides=\"--steps=6400 ...\")")
    args = ap.parse_args(argv)
    if len(args.after) != len(args.after_step):
        print("--after and --after-step go together, one --after-step for each --after", file=sys.stderr)
        return 2
    configs = args.after_config or ["recipes/lite/scratch.yaml"] * len(args.after)
    if len(configs) != len(args.after):
        print("give --after-config for every --after, or for none", file=sys.stderr)
        return 2
    after_overrides = args.after_overrides or [""] * len(args.after)
    if len(after_overrides) != len(args.after):
        print("give --after-overrides for every --after, or for none", file=sys.stderr)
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
    if args.after:  # a chain of stages: each --after, then this run (named RUN0, RUN1, ..., RUN)
        runs, names = [*args.after, run_dir], [f"RUN{i}" for i in range(len(args.after))] + ["RUN"]
        starts, ends = [0, *args.after_step], [*args.after_step, step]
        stage_configs, stage_overrides = [*configs, args.config], [*after_overrides, args.overrides]
        stages = list(zip(runs, names, stage_configs, starts, ends, stage_overrides, strict=True))
        hours = [_cpu_hours(run, end, start=start) for run, _, _, start, end, _ in stages]
        training["cpu_hours"] = None if any(h is None for h in hours) else round(sum(hours), 2)
        training["stages"] = [{"config": c, "steps": [a, b], **({"overrides": o} if o else {})}
                              for _, _, c, a, b, o in stages]
        parts = []
        for i, (_, name, c, a, b, o) in enumerate(stages):
            resume = f" --resume-from {names[i - 1]}/checkpoints/step_{a:07d}" if i else ""
            until = "(then --resume until done)" if i == len(stages) - 1 else f"--stop_after={b}"
            parts.append(f"structsplat train {c}{resume}{f' {o}' if o else ''} --output_dir={name} {until}")
        chain = "".join(f" --after {name} --after-step {b} --after-config {c}"
                        + (f" --after-overrides='{o}'" if any(after_overrides) else "")
                        for _, name, c, _, b, o in stages[:-1])
        parts.append(f"python tools/export_lite.py RUN --config {args.config}{chain}"
                     + (f" --overrides='{args.overrides}'" if args.overrides else ""))
        training["command"] = "; ".join(parts)
    if args.from_record is not None:  # the whole chain started from shipped weights: their stages first
        before_record = json.loads(args.from_record.read_text())
        before, sha = before_record["training"], before_record["sha256"]
        start = int(before["step"])
        stages = training.get("stages") or [{"config": args.config, "steps": [0, step],
                                             **({"overrides": args.overrides} if args.overrides else {})}]
        stages = [{**st, "steps": [start + st["steps"][0], start + st["steps"][1]]} for st in stages]
        stages[0]["from_weights_sha256"] = sha
        first = f"structsplat train {stages[0]['config']}"
        command = training["command"].replace(first, f"{first} --model.weights=START", 1)
        training = {
            "step": start + step,
            "cpu_hours": None if training["cpu_hours"] is None or before.get("cpu_hours") is None
            else round(before["cpu_hours"] + training["cpu_hours"], 2),
            "config": args.config,
            "command": (f"{before['command']}; {command} --from-record START.json (START: the weights the "
                        f"commands before export, sha256 {sha})"),
            "stages": [*before.get("stages", [{"config": before["config"], "steps": [0, start]}]), *stages],
        }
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
