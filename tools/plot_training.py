"""Learning curves of a training run as one PNG: loss terms and held-out metrics against steps and CPU-hours.

    python tools/plot_training.py runs/lite --out docs/images/lite_training.png
    python tools/plot_training.py runs/lite-gtcam --after runs/lite --after-step 1600 --out ...   # two stages
    python tools/plot_training.py runs/c --after runs/a --after-step 1600 --after runs/b --after-step 3700 ...

Reads ``metrics.jsonl`` of the run: the training records (loss, camera and depth terms, PSNR of the
rendered source and target views) and the held-out evaluation records (``eval_*``: target PSNR
against the nearest-source baseline, source depth AbsRel, target rotation error). CPU-hours are
wall time between training records × the cores used (``--cores``, 2 here); evaluation time is
not counted.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from structsplat.train.runtime import read_metrics


def _records(run: Path, after: Sequence[Path], after_step: Sequence[int]) -> list[dict]:
    """The run's records, after those of the runs it descends from (each to its step); redone steps once."""
    lines = []
    for stage, step in zip(after, after_step, strict=True):
        lines += [r for r in read_metrics(stage) if r["step"] <= step]
    lines += read_metrics(run)
    out, last_train, last_eval = [], -1, -1
    for rec in lines:
        if "loss" in rec:
            if rec["step"] <= last_train:
                continue  # logged again after a resume from the last checkpoint
            last_train = rec["step"]
        elif any(k.startswith("eval_") for k in rec):
            if rec["step"] <= last_eval:
                continue
            last_eval = rec["step"]
        out.append(rec)
    return out


def _read(run: Path, cores: int, after: Sequence[Path] = (), after_step: Sequence[int] = ()):
    train, evals = [], []
    seconds, last = 0.0, 0
    for rec in _records(run, after, after_step):
        if "loss" in rec:
            if rec.get("steps_per_s"):
                seconds += (rec["step"] - last) / rec["steps_per_s"]
            last = rec["step"]
            rec["cpu_hours"] = seconds * cores / 3600
            train.append(rec)
        elif any(k.startswith("eval_") for k in rec):
            rec["cpu_hours"] = seconds * cores / 3600
            evals.append(rec)
    return train, evals


def _no_rotation_baseline(run: Path) -> float | None:
    """The held-out cases' no-rotation baseline, for runs logged before it was (procedural eval data only)."""
    import yaml

    latest = run / "checkpoints" / "latest"
    cfg_path = run / "config.yaml"
    if not latest.is_file() or not cfg_path.is_file():
        return None
    cfg = yaml.safe_load(cfg_path.read_text())
    spec = cfg.get("eval_data") or []
    if not spec or not all(str(s).startswith("synthetic:") for s in spec):
        return None
    folder = run / "checkpoints" / latest.read_text().strip()
    size = tuple(json.loads((folder / "structsplat.json").read_text())["config"]["image_size"])
    from structsplat.train.eval_cameras import identity_rotation_error
    from structsplat.train.loop import held_out_cases

    values = []
    for case in held_out_cases(spec, int(cfg.get("eval_gap", 10)), int(cfg.get("data", {}).get("synthetic_frames", 24)),
                               size):
        views, _ = case.scene.views(case.views, size)
        values.append(identity_rotation_error(views.cameras.extrinsics, len(case.views.sources)))
    return sum(values) / len(values)


def _smooth(values: list[float], k: int = 20) -> list[float]:
    out, acc = [], []
    for v in values:
        acc.append(v)
        if len(acc) > k:
            acc.pop(0)
        out.append(sum(acc) / len(acc))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="run folder with metrics.jsonl")
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--after", type=Path, action="append", default=[], metavar="RUN0",
                    help="a run this one descends from (--resume-from RUN0/checkpoints/step_N), drawn first; "
                         "repeat for a chain, oldest first")
    ap.add_argument("--after-step", type=int, action="append", default=[],
                    help="the step of each --after the next stage started from")
    args = ap.parse_args(argv)
    if len(args.after) != len(args.after_step):
        raise SystemExit("--after and --after-step go together, one --after-step for each --after")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train, evals = _read(args.run, args.cores, args.after, args.after_step)
    if not train:
        raise SystemExit(f"{args.run}/metrics.jsonl has no training records")
    steps = [r["step"] for r in train]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    ax = axes[0, 0]
    for key, label in (("loss", "total"), ("camera", "camera"), ("depth_gt", "depth (rel.)"), ("mse", "L2")):
        rows = [r for r in train if key in r]
        if rows:
            ax.plot([r["step"] for r in rows], _smooth([r[key] for r in rows]), label=label)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title("training loss terms (moving mean of 20 records)")
    ax.legend()
    top = ax.secondary_xaxis("top", functions=(lambda s: s * train[-1]["cpu_hours"] / max(steps[-1], 1),
                                                lambda h: h * max(steps[-1], 1) / max(train[-1]["cpu_hours"], 1e-9)))
    top.set_xlabel("CPU-hours")
    ax = axes[0, 1]
    rendered = [r for r in train if "psnr" in r]  # geometry-only stages render nothing
    if rendered:
        ax.plot([r["step"] for r in rendered], _smooth([r["psnr"] for r in rendered]),
                label="train views (sources + targets)")
    if evals:
        es = [r["step"] for r in evals]
        ax.plot(es, [r["eval_psnr"] for r in evals], "o-", label="held-out targets")
        ax.plot(es, [r["eval_nearest_psnr"] for r in evals], "--", label="nearest-source baseline")
    ax.set_xlabel("step")
    ax.set_ylabel("PSNR (dB)")
    ax.set_title("PSNR")
    ax.legend()
    if evals:
        es = [r["step"] for r in evals]
        ax = axes[1, 0]
        # records without eval_depth_absrel_all hold the AbsRel over every pixel (the sky dome too) in
        # eval_depth_absrel; records with it hold the AbsRel over surfaces there
        ax.plot(es, [r.get("eval_depth_absrel_all", r["eval_depth_absrel"]) for r in evals], "o-",
                label="every pixel (the sky dome too)")
        surf = [r for r in evals if "eval_depth_absrel_all" in r]
        if surf:
            ax.plot([r["step"] for r in surf], [r["eval_depth_absrel"] for r in surf], "s-",
                    label="surfaces (the sky left out)")
        ax.axhline(0.15, color="gray", ls=":", label="goal 0.15")
        ax.set_xlabel("step")
        ax.set_title("held-out source depth AbsRel")
        ax.legend()
        ax = axes[1, 1]
        ax.plot(es, [r["eval_rot_err_deg"] for r in evals], "o-", label="rotation (°)")
        with_t = [r for r in evals if "eval_trans_err_rel" in r]  # logged from step 500 on
        ax.plot([r["step"] for r in with_t], [100 * r["eval_trans_err_rel"] for r in with_t], "s-",
                label="centre (% of scene depth)")
        ident = [r["eval_rot_identity_deg"] for r in evals if "eval_rot_identity_deg" in r]
        baseline = ident[-1] if ident else _no_rotation_baseline(args.run)
        if baseline is not None:  # the same held-out cases every time: one line
            ax.axhline(baseline, color="tab:blue", ls="--", label="no-rotation baseline (°)")
        ax.axhline(5.0, color="gray", ls=":", label="goal 5°")
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_title("held-out target camera error")
        ax.legend()
    else:
        for a in axes[1]:
            a.set_visible(False)
    fig.suptitle(f"{args.run.name}: {steps[-1]} steps, {train[-1]['cpu_hours']:.1f} CPU-hours")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=90)
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
