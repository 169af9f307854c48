"""How one optimizer step is executed: plain / DDP with ``torch.optim.AdamW``, or DeepSpeed ZeRO.

Both engines expose the same four operations to the loop: ``set_lr``, ``micro_step`` (forward and
backward of one micro-batch), ``finish`` (clip + optimizer step, returning the gradient norm) and
``state_dict`` / ``load_state_dict`` / ``save_extra`` / ``load_extra`` for checkpoints.

- :class:`TorchEngine`: AdamW over the trainable parameters; under torchrun the
  :class:`~structsplat.train.step.TrainStep` is wrapped in ``DistributedDataParallel``, whose
  gradient all-reduce runs on the last micro-step only (``no_sync`` before).
- :class:`DeepSpeedEngine` (``strategy: deepspeed``, needs the ``deepspeed`` package): the same
  AdamW settings, gradient clipping and accumulation handed to ``deepspeed.initialize`` with
  ZeRO stage 1 or 2 (the parameters stay whole on every rank, so our safetensors export is
  unchanged; stage 3 is refused). Mixed precision stays our bf16 autocast, so the weights and
  master copies are float32 as in the plain engine. Its optimizer state is saved with
  ``engine.save_checkpoint`` in ``deepspeed/`` next to our files.
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch

from structsplat.train.config import ConfigError, TrainConfig
from structsplat.train.losses import LossTerms
from structsplat.train.runtime import DistInfo
from structsplat.train.step import Batch, TrainStep

__all__ = ["DeepSpeedEngine", "TorchEngine", "make_engine", "require_strategy"]

DEEPSPEED_TAG = "deepspeed"


class TorchEngine:
    """AdamW, optionally under DistributedDataParallel.

    Args:
        module: the train step (model + loss)
        params: the trainable parameters [P]
        config: the run configuration
        info: process placement
        device: the training device
    """

    def __init__(self, module: TrainStep, params: list[torch.nn.Parameter], config: TrainConfig, info: DistInfo,
                 device: torch.device) -> None:
        self.params = params
        self.config = config
        self.info = info
        self.wrapped: torch.nn.Module = module
        if info.distributed:
            from torch.nn.parallel import DistributedDataParallel

            self.wrapped = DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)
        o = config.optim
        self.optimizer = torch.optim.AdamW(param_groups(module, params, o), lr=o.lr, betas=tuple(o.betas),
                                           weight_decay=o.weight_decay, eps=o.eps)

    def set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def zero_grad(self) -> None:
        self.optimizer.zero_grad(set_to_none=True)

    def micro_step(self, batch: Batch, micro: int) -> LossTerms:
        """Forward and backward of micro-batch ``micro`` (loss scaled by 1/grad_accum)."""
        last = micro == self.config.grad_accum - 1
        sync = self.wrapped.no_sync() if self.info.distributed and not last else nullcontext()
        with sync:
            terms = self.wrapped(batch.sources, batch.targets, batch.frame_order, **batch.supervision())
            _check_finite(terms)
            (terms.total / self.config.grad_accum).backward()
        return terms

    def finish(self) -> float:
        """Clip the global gradient norm and step; returns the norm before clipping."""
        clip = self.config.optim.grad_clip
        if clip > 0:
            norm = float(torch.nn.utils.clip_grad_norm_(self.params, clip))
        else:
            grads = [torch.linalg.vector_norm(p.grad) for p in self.params if p.grad is not None]
            norm = float(torch.linalg.vector_norm(torch.stack(grads))) if grads else 0.0
        self.optimizer.step()
        return norm

    def state_dict(self) -> dict[str, Any]:
        return self.optimizer.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state)

    def save_extra(self, folder: Path) -> None:
        return None

    def load_extra(self, folder: Path) -> None:
        return None


class DeepSpeedEngine(TorchEngine):
    """DeepSpeed ZeRO (stage 1 or 2) behind the same interface.

    Args:
        module: the train step (model + loss)
        params: the trainable parameters [P]
        config: the run configuration
        info: process placement
        device: the training device
    """

    def __init__(self, module: TrainStep, params: list[torch.nn.Parameter], config: TrainConfig, info: DistInfo,
                 device: torch.device) -> None:
        import deepspeed

        self.params = params
        self.config = config
        self.info = info
        o = config.optim
        ds_config = {
            "train_micro_batch_size_per_gpu": config.batch_size,
            "gradient_accumulation_steps": config.grad_accum,
            "gradient_clipping": o.grad_clip,
            "zero_optimization": {"stage": config.zero_stage},
            "bf16": {"enabled": False},  # precision is our autocast; weights stay float32
            "steps_per_print": 2**31 - 1,
        }
        optimizer = torch.optim.AdamW(param_groups(module, params, o), lr=o.lr, betas=tuple(o.betas),
                                      weight_decay=o.weight_decay, eps=o.eps)
        self.engine, self.optimizer, _, _ = deepspeed.initialize(model=module, optimizer=optimizer,
                                                                 model_parameters=params, config=ds_config)
        self.wrapped = self.engine

    def zero_grad(self) -> None:
        return None  # the engine clears gradients after each boundary step

    def micro_step(self, batch: Batch, micro: int) -> LossTerms:
        terms = self.engine(batch.sources, batch.targets, batch.frame_order, **batch.supervision())
        _check_finite(terms)
        self.engine.backward(terms.total)  # scales by 1/grad_accum itself
        self.engine.step()  # steps the optimizer only at the accumulation boundary
        return terms

    def finish(self) -> float:
        norm = self.engine.get_global_grad_norm()
        return float(norm) if norm is not None else float("nan")

    def state_dict(self) -> dict[str, Any]:
        return {"deepspeed": DEEPSPEED_TAG}  # the partitioned state is in deepspeed/

    def load_state_dict(self, state: dict[str, Any]) -> None:
        return None

    def save_extra(self, folder: Path) -> None:
        self.engine.save_checkpoint(str(folder), tag=DEEPSPEED_TAG)

    def load_extra(self, folder: Path) -> None:
        self.engine.load_checkpoint(str(folder), tag=DEEPSPEED_TAG, load_optimizer_states=True,
                                    load_lr_scheduler_states=False)


def param_groups(module: torch.nn.Module, params: list[torch.nn.Parameter], optim) -> list[dict[str, Any]]:
    """AdamW parameter groups: one group, or with ``optim.decay_matrices_only`` the weight matrices
    and kernels (2+ dimensions; learned tokens and position embeddings excepted) with the decay and
    the rest without.

    Args:
        module: the module that owns ``params`` (for their names)
        params: the trainable parameters [P]
        optim: the :class:`~structsplat.train.config.OptimConfig`
    """
    if not optim.decay_matrices_only or optim.weight_decay == 0:
        return [{"params": list(params)}]
    names = {id(p): n for n, p in module.named_parameters()}
    decay, rest = [], []
    for p in params:
        name = names.get(id(p), "")
        leaf = name.rsplit(".", 1)[-1]
        (decay if p.ndim >= 2 and not leaf.endswith(("token", "pos_embed")) else rest).append(p)
    return [{"params": decay}, {"params": rest, "weight_decay": 0.0}]


def _check_finite(terms: LossTerms) -> None:
    if not torch.isfinite(terms.total):
        raise FloatingPointError(f"training loss is not finite ({terms.as_floats()}); lower optim.lr or check the data")


def require_strategy(config: TrainConfig) -> None:
    """Fail early and clearly when the configured strategy cannot run here (DeepSpeed missing)."""
    if config.strategy == "deepspeed":
        try:
            import deepspeed  # noqa: F401
        except ImportError:
            raise ConfigError("strategy 'deepspeed' needs the deepspeed package, which is not installed "
                              "(pip install deepspeed); use strategy: ddp") from None
        if config.zero_stage == 3:
            raise ConfigError("zero_stage 3 partitions the parameters, which the checkpoint export does not "
                              "gather; use zero_stage 1 or 2")


def make_engine(module: TrainStep, params: list[torch.nn.Parameter], config: TrainConfig, info: DistInfo,
                device: torch.device) -> TorchEngine:
    """The engine of ``config.strategy`` (see :func:`require_strategy` for the checks)."""
    require_strategy(config)
    if config.strategy == "deepspeed":
        return DeepSpeedEngine(module, params, config, info, device)
    return TorchEngine(module, params, config, info, device)
