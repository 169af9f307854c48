"""How many views ``--views auto`` gives the model: as many as the model and the machine take.

- ``structsplat-lite`` (112×196, 8.6 M parameters): up to :data:`LITE_MAX_VIEWS`; its forward pass on
  8 views takes about a second on 2 cores and under 1 GB, so the limit is what the scene offers;
- the official preset (294×518): what the memory left beside the weights holds, at
  :data:`OFFICIAL_GB_PER_VIEW` a view, between 2 and :data:`OFFICIAL_MAX_VIEWS`. The figure is the
  measured peak of a 2-view CPU pass less its weights (``docs/benchmarks.md``, "Model forward":
  12.6 GB peak in float32, 9.3 GB in bfloat16, weights 5.0 GB / 2.5 GB, over 2 views); on CUDA the free
  device memory is read, on the CPU ``MemAvailable`` of ``/proc/meminfo``;
- any other checkpoint: 2 views, the paper's setting.

The views a scene offers cap it too (the frames SfM registered): :func:`auto_views` gives the model's
share, :func:`structsplat.cameras.prepare.prepare_views` the minimum of both.
"""

from __future__ import annotations

import os

__all__ = ["LITE_MAX_VIEWS", "OFFICIAL_GB_PER_VIEW", "OFFICIAL_MAX_VIEWS", "auto_views", "free_memory_gb"]

LITE_MAX_VIEWS = 8
OFFICIAL_MAX_VIEWS = 8
#: GB a view adds to the official model's pass, by dtype: (12.6 − 5.0) / 2 in float32, (9.3 − 2.5) / 2 in bf16
OFFICIAL_GB_PER_VIEW = {"float32": 3.8, "bfloat16": 3.4}
#: GB of the official weights in memory, by dtype
OFFICIAL_WEIGHTS_GB = {"float32": 5.0, "bfloat16": 2.5}


def free_memory_gb(device: str = "cpu") -> float | None:
    """Free memory in GB: the CUDA device's, or the CPU's ``MemAvailable`` (None where unknown)."""
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            return None
        free, _ = torch.cuda.mem_get_info(torch.device(device if ":" in device else "cuda:0"))
        return free / 1e9
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024 / 1e9
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 1e9
    except (ValueError, OSError, AttributeError):
        return None


def auto_views(model: str, device: str = "cpu", dtype: str = "float32") -> tuple[int, str]:
    """The most views ``--views auto`` gives ``model`` on this machine, and why.

    Args:
        model: a preset name, "auto" (resolved as ``--model auto`` would, without loading), or a checkpoint
        device: "cpu" or "cuda[:N]" (the memory that counts)
        dtype: "float32" or "bfloat16" (the official model's cost per view)

    Returns:
        ``(views, reason)``.
    """
    from structsplat.models.presets import DEFAULT_PRESET, LITE_PRESET, choose_auto_model

    name = choose_auto_model()[0] if model == "auto" else str(model)
    if name == LITE_PRESET:
        return LITE_MAX_VIEWS, f"{LITE_PRESET} takes up to {LITE_MAX_VIEWS} views"
    if name == DEFAULT_PRESET:
        free = free_memory_gb(device)
        per_view = OFFICIAL_GB_PER_VIEW.get(dtype, OFFICIAL_GB_PER_VIEW["float32"])
        if free is None:
            return 2, f"{name}: free memory unknown, the paper's 2 views"
        fits = int((free - OFFICIAL_WEIGHTS_GB.get(dtype, 5.0)) // per_view)
        n = max(2, min(OFFICIAL_MAX_VIEWS, fits))
        return n, f"{name}: {free:.1f} GB free on {device}, {per_view} GB a view"
    return 2, "a checkpoint of unknown cost: the paper's 2 views"
