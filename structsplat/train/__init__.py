"""Training and evaluation of the StructSplat decoder.

- :func:`train` (``structsplat train``): the official recipe (loss, WSD schedule, frozen towers,
  two-stream target cameras), checkpoints with exact resume, DDP under torchrun;
- :func:`evaluate` (``structsplat eval``): the paper's protocol on target views (256×256 crop,
  PSNR / SSIM / LPIPS, ATE), with ``ours`` / ``anysplat`` / ``umeyama`` alignments and optional
  test-time pose refinement.

Submodules import torch and the model lazily from here, so ``import structsplat.train`` is cheap.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "EvalReport",
    "TrainConfig",
    "TrainResult",
    "cases_from_data",
    "evaluate",
    "load_config",
    "train",
    "write_report",
]

_EXPORTS = {
    "TrainConfig": "structsplat.train.config",
    "load_config": "structsplat.train.config",
    "TrainResult": "structsplat.train.loop",
    "train": "structsplat.train.loop",
    "EvalReport": "structsplat.train.eval_report",
    "cases_from_data": "structsplat.train.eval_cases",
    "evaluate": "structsplat.train.evaluate",
    "write_report": "structsplat.train.eval_report",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'structsplat.train' has no attribute {name!r}")
