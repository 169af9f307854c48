"""Where and in what precision the network runs: ``--device`` and ``--dtype`` resolved for this machine.

``resolve_device`` turns "auto" into CUDA where there is one, else the CPU; ``dtype_choice`` picks the
compute dtype for a device and says why (``report.json`` records the reason). The CPU's bf16 capability
comes from :mod:`structsplat.runtime.cpu`.
"""

from __future__ import annotations

import torch

from structsplat.errors import StructsplatError
from structsplat.runtime.cpu import cpu_info

__all__ = ["dtype_choice", "resolve_device", "resolve_dtype"]


def resolve_device(device: str) -> torch.device:
    """"auto" is CUDA when available, else the CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise StructsplatError(f"--device {device}: CUDA is not available on this machine; use --device cpu")
    return torch.device(device)


def dtype_choice(dtype: str, device: torch.device) -> tuple[torch.dtype, str]:
    """The compute dtype for ``--dtype`` on ``device``, and why (recorded in ``report.json``).

    "auto" is bf16 on CUDA (as the official demo) and on a CPU whose bf16 is native (AMX-BF16 or
    AVX512-BF16: the official preset's forward 16.6 s against 94.7 s in fp32 on this project's
    Xeon, docs/benchmarks.md), else float32 (emulated bf16 is many times slower, issue 13).
    """
    table = {"fp32": torch.float32, "float32": torch.float32, "bf16": torch.bfloat16, "bfloat16": torch.bfloat16}
    if dtype == "auto":
        if device.type == "cuda":
            return torch.bfloat16, "auto: bf16 on CUDA"
        if device.type == "cpu":
            info = cpu_info()
            if info.bf16_native:
                return torch.bfloat16, f"auto: bf16, native on this CPU ({', '.join(info.bf16_flags)})"
            return torch.float32, f"auto: fp32, bf16 would be emulated on this CPU ({info.capability})"
        return torch.float32, f"auto: fp32 on {device.type}"
    if dtype not in table:
        raise StructsplatError(f"--dtype {dtype}: choose auto, fp32 or bf16")
    return table[dtype], "asked for"


def resolve_dtype(dtype: str, device: torch.device) -> torch.dtype:
    """The compute dtype of :func:`dtype_choice` (without the reason)."""
    return dtype_choice(dtype, device)[0]
