"""The training loop: ``train(config)`` for one process or many (torchrun + DDP).

Per optimizer step: set the WSD learning rate; for each of ``grad_accum`` micro-steps draw a
batch (a pure function of seed and example number, :mod:`structsplat.train.training_data`), run
:class:`~structsplat.train.step.TrainStep` and back-propagate ``loss / grad_accum`` (DDP
synchronises gradients on the last micro-step only); clip the global gradient norm; AdamW step.
Every ``log_every`` steps the loss terms (averaged over micro-steps and processes), learning
rate, gradient norm and throughput go to ``metrics.jsonl``; every ``ckpt_every`` steps and at
the end a checkpoint is written (:mod:`structsplat.train.checkpoint`). Resuming restores model,
optimizer, schedule step and RNG state, so N steps straight and N/2 + resume + N/2 give the same
parameters.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

import structsplat
from structsplat.data.synthetic import SyntheticConfig
from structsplat.models.presets import PRESETS, create_model
from structsplat.models.structsplat import StructSplat
from structsplat.train.checkpoint import (
    find_latest,
    load_correspondence_head,
    load_training_state,
    prune_checkpoints,
    restore_rng,
    save_correspondence_head,
    save_training_checkpoint,
)
from structsplat.train.config import ConfigError, TrainConfig, dump_config
from structsplat.train.engines import make_engine, require_strategy
from structsplat.train.losses import GeometryLoss, StructSplatLoss, wsd_factor
from structsplat.train.runtime import (
    BatchPrefetch,
    DistInfo,
    MetricsLog,
    autocast_dtype,
    init_distributed,
    pick_device,
    prefetch_wanted,
    shutdown_distributed,
)
from structsplat.train.step import TrainStep, freeze, trainable_parameters
from structsplat.train.training_data import TrainingData, example_index

__all__ = ["TrainResult", "train"]

log = logging.getLogger("structsplat.train")


@dataclass
class TrainResult:
    """What a run did.

    Args:
        run_dir: the run folder
        step: optimizer steps done
        checkpoint: the last checkpoint folder
        last: the last logged metric record
        notes: one-line notes (LPIPS off, TensorBoard skipped, ...)
        model: the trained network (this process's copy)
    """

    run_dir: Path
    step: int
    checkpoint: Path | None
    last: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    model: StructSplat | None = None


def held_out_cases(eval_data: list[str], gap: int, synthetic_frames: int, size: tuple[int, int],
                   mipmap: bool = True):
    """The held-out evaluation cases of a run (``eval_data``, sources ``gap`` frames apart).

    Args:
        eval_data: the run's ``eval_data`` roots [R]
        gap: the run's ``eval_gap``
        synthetic_frames: the run's ``data.synthetic_frames`` (procedural paths get at least gap + 1)
        size: the model (height, width)
        mipmap: the run's ``data.synthetic_mipmap`` (held-out scenes are drawn as the training ones)
    """
    from structsplat.train.eval_cases import cases_from_data

    syn = SyntheticConfig(num_frames=max(synthetic_frames, gap + 1), size=size, mipmap=mipmap)
    return cases_from_data(eval_data, gap=gap, num_targets=0, synthetic=syn)


def set_layer_scale(model: StructSplat, value: float) -> int:
    """Fill every LayerScale of the aggregator's and camera head's blocks with ``value``.

    The patch embedding's ViT keeps its own (1.0). Returns the number of LayerScales set.
    """
    n = 0
    with torch.no_grad():
        for tower in (model.aggregator, model.camera_head):
            for name, p in tower.named_parameters():
                if name.endswith(".gamma") and not name.startswith("patch_embed."):
                    p.fill_(value)
                    n += 1
    return n


def _load_model(config: TrainConfig, resume_folder: Path | None):
    if resume_folder is not None:
        return create_model(resume_folder, progress=False).model
    spec = config.model.preset
    if config.model.layer_scale is not None and not (spec in PRESETS and config.model.weights == "random"):
        raise ConfigError("model.layer_scale sets the initial LayerScale: it needs a preset with weights: random")
    if spec in PRESETS:
        if config.model.weights == "random":
            model = create_model(spec, random_init=True).model
            if config.model.layer_scale is not None:
                set_layer_scale(model, config.model.layer_scale)
            return model
        return create_model(spec, weights=config.model.weights, progress=False).model
    return create_model(spec, progress=False).model


class _Progress:
    """Rich progress bar with loss and throughput on stderr, or nothing."""

    def __init__(self, enabled: bool, total: int, start: int) -> None:
        self.bar = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                            TimeRemainingColumn(), console=Console(stderr=True))
        self.bar.start()
        self.task = self.bar.add_task("train", total=total, completed=start, info="")

    def update(self, step: int, info: str | None = None) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=step, **({"info": info} if info is not None else {}))

    def print(self, text: str) -> None:
        if self.bar is not None:
            self.bar.console.print(text)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def train(config: TrainConfig, *, resume: bool | str | os.PathLike[str] = False, quiet: bool = False,
          say: Callable[[str], None] | None = None) -> TrainResult:
    """Train (or fine-tune) a StructSplat decoder; one process, or each process of a torchrun job.

    Args:
        config: the validated configuration
        resume: True continues from the latest checkpoint in ``config.output_dir``; a path names a
            checkpoint folder (or run folder); False starts fresh
        quiet: no progress bar and no notes on the terminal (files are still written)
        say: where notes go (default: the progress console, or ``logging``)

    Returns:
        The :class:`TrainResult` (on every rank; metrics only on rank 0).
    """
    config.validate()
    info = init_distributed(config.device)
    try:
        return _train(config, info, resume, quiet, say)
    finally:
        shutdown_distributed(info)


#: keys that may differ between a run and its resumption without changing what is trained
_RESUME_FREE = {"stop_after", "output_dir", "log_every", "ckpt_every", "keep_checkpoints", "tensorboard",
                "eval_every", "eval_data", "eval_gap", "data.prefetch"}

#: summary keys of a held-out evaluation, as logged (``eval_`` + key)
_EVAL_KEYS = ("psnr", "ssim", "nearest_psnr", "depth_absrel", "depth_absrel_all", "rot_err_deg", "rot_identity_deg",
              "trans_err_rel")


def _held_out_eval(model: StructSplat, cases, backend: str) -> dict[str, float]:
    """One evaluation of the held-out cases (model in eval mode, then back in train mode), with the network's
    own cameras: training judges the camera head too, which SfM cameras would hide."""
    from structsplat.train.evaluate import evaluate

    was_training = model.training
    try:
        summary = evaluate(model, cases, align="ours", render_backend=backend, cameras="network",
                           device=next(model.parameters()).device).summary
    finally:
        model.train(was_training)
    return {f"eval_{k}": round(float(summary[k]), 6) for k in _EVAL_KEYS if summary.get(k) is not None}


def _save_extra(engine, head: torch.nn.Module | None, folder: Path) -> None:
    """The engine's own state and, on the main rank, the correspondence head beside the model."""
    engine.save_extra(folder)
    if head is not None:
        save_correspondence_head(head, folder)


def _changed_keys(saved: dict[str, Any], current: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two config dicts (ignoring bookkeeping keys)."""
    out = []
    for key in sorted(set(saved) | set(current)):
        full = prefix + key
        a, b = saved.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _changed_keys(a, b, full + ".")
        elif a != b and full not in _RESUME_FREE:
            out.append(full)
    return out


def _mean_over_ranks(values: dict[str, float], info: DistInfo, device: torch.device) -> dict[str, float]:
    if not info.distributed:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return {k: float(v) / info.world_size for k, v in zip(keys, t.tolist(), strict=True)}


def _train(config: TrainConfig, info: DistInfo, resume, quiet: bool, say) -> TrainResult:
    """One training run on this process: build, restore, record the run, then the steps."""
    require_strategy(config)
    run_dir = Path(config.output_dir)
    device = pick_device(config.device, info.local_rank)
    torch.manual_seed(config.seed)
    state = _resume_state(run_dir, resume, info)
    net = _build(config, state, device)
    engine = make_engine(net.module, net.params, config, info, device)
    notes = [net.loss.note, *_precision_notes(net.amp, device)]
    start = _restore(engine, state, config, info, device, notes) if state is not None else 0
    wants_corr = net.head is not None or config.loss.attention_match > 0
    model = net.model
    data = TrainingData.from_config(config.data, model.image_size, model.aggregator.patch_size if wants_corr else None)
    logs = MetricsLog(run_dir, resume_step=start if state else None, tensorboard=config.tensorboard,
                      enabled=info.main)
    notes += logs.notes
    if info.main:
        _write_run_files(run_dir, config, info, device, net, data, state, notes)
    bar = _Progress(not quiet and info.main, config.steps, start)
    emit = say or (bar.print if bar.bar is not None else log.info)
    if info.main and not quiet:
        for n in notes:
            emit(n)
    eval_cases = []
    if config.eval_every and info.main:
        eval_cases = held_out_cases(config.eval_data, config.eval_gap, config.data.synthetic_frames,
                                    tuple(model.image_size), config.data.synthetic_mipmap)
    end = config.steps if config.stop_after is None else min(config.steps, config.stop_after)
    checkpoint, last = _steps(config, info, device, net, engine, data, logs, bar, eval_cases, run_dir, start, end,
                              state.folder if state else None)
    return TrainResult(run_dir, max(end, start), checkpoint, last, notes, model)


def _resume_state(run_dir: Path, resume, info: DistInfo):
    """The training state ``resume`` names (True: the run folder's latest checkpoint), or None."""
    if not resume:
        return None
    source = run_dir if resume is True else Path(resume)
    if resume is True and find_latest(run_dir) is None:
        raise ConfigError(f"--resume: {run_dir} has no checkpoint to resume from")
    return load_training_state(source, info.rank)


@dataclass
class _Net:
    """What a run trains: the model, its training step (loss, autocast, geometry terms) and its parameters.

    Args:
        model: the network, on the device
        frozen: the frozen parts (``freeze``)
        loss: the rendering loss
        amp: the autocast dtype (None: fp32)
        module: the training step around the model
        params: the trainable parameters (the model's and the correspondence head's)
        head: the correspondence head (None without the correspondence loss)
    """

    model: StructSplat
    frozen: Any
    loss: StructSplatLoss
    amp: torch.dtype | None
    module: TrainStep
    params: list[torch.nn.Parameter]
    head: torch.nn.Module | None


def _build(config: TrainConfig, state, device: torch.device) -> _Net:
    """The model (from the checkpoint of ``state`` where resuming), frozen as configured, and its training step."""
    model = _load_model(config, state.folder if state else None).to(device)
    frozen = freeze(model, config.model.unfreeze)
    loss = StructSplatLoss(config.loss, announce=False)
    amp = autocast_dtype(config.precision, device)
    geometry = GeometryLoss(config.loss.camera, config.loss.depth_gt, config.loss.camera_gamma,
                            config.loss.depth_spread) \
        if config.loss.camera > 0 or config.loss.depth_gt > 0 or config.loss.depth_spread > 0 else None
    module = TrainStep(model, loss, config.model.render_backend, amp, geometry,
                       render_camera_grad=config.model.render_camera_grad,
                       render_cameras=config.model.render_cameras,
                       geometry_only=config.model.geometry_only, correspondence=config.loss.correspondence,
                       attention_match=config.loss.attention_match,
                       attention_match_layer=config.loss.attention_match_layer).to(device)
    module.train()
    params = [p for _, p in trainable_parameters(model)]
    head = module.correspondence_head
    if head is not None:
        params += list(head.parameters())
        if state is not None:
            load_correspondence_head(head, state.folder)
    return _Net(model, frozen, loss, amp, module, params, head)


def _precision_notes(amp: torch.dtype | None, device: torch.device) -> list[str]:
    """A note where bf16 autocast on this CPU is emulated (many times slower than fp32)."""
    if amp is None or device.type != "cpu":
        return []
    from structsplat.runtime.cpu import cpu_info

    if cpu_info().bf16_native:
        return []
    return [f"precision bf16 on this CPU ({cpu_info().capability}, no native bf16) is emulated and many "
            "times slower than fp32: resume with --precision=fp32"]


def _restore(engine, state, config: TrainConfig, info: DistInfo, device: torch.device, notes: list[str]) -> int:
    """The optimiser, the engine's extras and the RNG restored from ``state``; what differs from the saved run
    noted. Returns the step to start from."""
    engine.load_state_dict(state.optimizer)
    engine.load_extra(state.folder)
    start = int(state.schedule.get("step", state.step))
    restore_rng(state.rng, device)
    changed = _changed_keys(state.config, config.to_dict())
    if changed:
        notes.append(f"resuming with changed config keys: {', '.join(changed)}")
    if state.world_size != info.world_size:
        notes.append(f"resumed a {state.world_size}-process run on {info.world_size} processes: "
                     "later examples differ from an uninterrupted run")
    return start


def _write_run_files(run_dir: Path, config: TrainConfig, info: DistInfo, device: torch.device, net: _Net,
                     data: TrainingData, state, notes: list[str]) -> None:
    """``config.yaml`` and ``run.json`` (versions, device, what is frozen and trained, scenes, notes)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(dump_config(config))
    (run_dir / "run.json").write_text(json.dumps({
        "structsplat": structsplat.__version__, "torch": torch.__version__, "python": platform.python_version(),
        "device": str(device), "world_size": info.world_size, "autocast": str(net.amp) if net.amp else "fp32",
        "frozen": net.frozen, "trainable_parameters": sum(p.numel() for p in net.params),
        "scenes": data.names(), "resumed_from": str(state.folder) if state else None,
        "notes": notes}, indent=2))


def _steps(cfg: TrainConfig, info: DistInfo, device: torch.device, net: _Net, engine, data: TrainingData, logs,
           bar: _Progress, eval_cases, run_dir: Path, start: int, end: int,
           checkpoint: Path | None) -> tuple[Path | None, dict[str, Any]]:
    """The optimisation steps ``start`` to ``end``: gradient accumulation, logging, held-out evaluation and
    checkpoints. Returns the last checkpoint and the last logged record."""
    model, module, head = net.model, net.module, net.head
    views_per_step = cfg.batch_size * cfg.grad_accum * info.world_size * (cfg.data.num_sources + cfg.data.num_targets)
    last: dict[str, Any] = {}
    t_log, steps_since = time.perf_counter(), 0

    def index(step: int, micro: int) -> int:
        return example_index(step, micro, info.rank, 0, grad_accum=cfg.grad_accum, world_size=info.world_size,
                             batch_size=cfg.batch_size)

    def following(step: int, micro: int) -> int | None:
        if micro + 1 < cfg.grad_accum:
            return index(step, micro + 1)
        return index(step + 1, 0) if step + 1 < end else None

    batches = BatchPrefetch(lambda i: data.batch(i, cfg.batch_size), enabled=prefetch_wanted(cfg.data.prefetch))
    try:
        for step in range(start, end):
            lr = cfg.optim.lr * wsd_factor(step, cfg.steps, cfg.schedule)
            engine.set_lr(lr)
            engine.zero_grad()
            sums: dict[str, float] = {}
            for micro in range(cfg.grad_accum):
                batch = batches.get(index(step, micro), following(step, micro))
                terms = engine.micro_step(batch.to(device), micro)
                for k, v in terms.as_floats().items():
                    sums[k] = sums.get(k, 0.0) + v / cfg.grad_accum
            grad_norm = engine.finish()
            done = step + 1
            steps_since += 1
            if done % cfg.log_every == 0 or done == end:
                now = time.perf_counter()
                rate = steps_since / max(now - t_log, 1e-9)
                t_log, steps_since = now, 0
                avg = _mean_over_ranks(sums, info, device)
                last = {"step": done, **{k: round(v, 8) for k, v in avg.items()}, "lr": lr,
                        "grad_norm": grad_norm if math.isfinite(grad_norm) else None,
                        "steps_per_s": rate, "images_per_s": rate * views_per_step}
                logs.write(last)
                shown = f"psnr {avg['psnr']:.2f}" if "psnr" in avg else f"camera {avg.get('camera', 0.0):.4f}"
                bar.update(done, f"loss {avg['loss']:.4f}  {shown}  {rate:.2f} step/s  "
                                 f"{rate * views_per_step:.1f} img/s")
            else:
                bar.update(done)
            if eval_cases and done % cfg.eval_every == 0:
                t_eval = time.perf_counter()
                record = {"step": done, **_held_out_eval(model, eval_cases, cfg.model.render_backend),
                          "eval_seconds": round(time.perf_counter() - t_eval, 2)}
                module.train()
                logs.write(record)
                t_log += time.perf_counter() - t_eval  # the throughput figure is of training alone
            if done % cfg.ckpt_every == 0 or done == end:
                checkpoint = save_training_checkpoint(
                    run_dir, done, model, engine.state_dict(), {"kind": "wsd", "step": done, "base_lr": cfg.optim.lr},
                    cfg.to_dict(), rank=info.rank, world_size=info.world_size, device=device,
                    preset=cfg.model.preset if cfg.model.preset in PRESETS else None,
                    barrier=info.barrier if info.distributed else None, save_extra=partial(
                        _save_extra, engine, head if info.main else None))
                if info.main:
                    prune_checkpoints(run_dir, cfg.keep_checkpoints)
    finally:
        batches.close()
        bar.close()
        logs.close()
    return checkpoint, last
