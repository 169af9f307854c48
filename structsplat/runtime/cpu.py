"""What this CPU computes fast: its vector ISA and whether bfloat16 is native.

PyTorch runs bfloat16 matrix products and convolutions through oneDNN; on a CPU without native
bf16 instructions (AMX-BF16, AVX512_BF16, or Arm's BF16) oneDNN emulates them, which is many times
slower than float32 (on an AVX2 AMD EPYC a 1024³ matmul took 3.0 s in bf16 against 0.05 s in fp32,
issue 13). So ``--dtype auto`` stays float32 on such a CPU (bf16 where it is native), an explicit ``--dtype bf16`` on such a
CPU is told so in one line, and no hint suggests bf16 there.

A cap on oneDNN's instruction set (``ONEDNN_MAX_CPU_ISA`` / ``DNNL_MAX_CPU_ISA``, e.g. ``AVX2``, which
also simulates an AVX2 machine on an AVX-512 one) below ``AVX512_CORE_BF16`` makes bf16 emulated
whatever the flags say, so it counts as not native.

Why not ``torch.ops.mkldnn._is_mkldnn_bf16_supported()``: it is true on every AVX-512 CPU,
emulated or not. The flags come from ``/proc/cpuinfo`` (Linux); elsewhere Apple silicon (M2 and
later) counts as native through ``sysctl hw.optional.arm.FEAT_BF16``.
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from dataclasses import asdict, dataclass

__all__ = ["CpuInfo", "bf16_slow_note", "cpu_info", "onednn_isa_cap"]

_NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16", "bf16")
#: oneDNN ISA caps (``ONEDNN_MAX_CPU_ISA`` values) under which bf16 kernels are still native
_BF16_ISA_CAPS = ("ALL", "DEFAULT", "AVX512_CORE_BF16", "AVX512_CORE_FP16", "AVX10_1_512", "AVX512_CORE_AMX",
                  "AVX512_CORE_AMX_FP16", "AVX10_2_512", "AVX10_2_512_AMX_2")


@dataclass(frozen=True)
class CpuInfo:
    """The CPU as the numeric paths see it.

    Args:
        model: the processor's name
        capability: PyTorch's CPU capability ("AVX512", "AVX2", "DEFAULT", ...)
        bf16_native: whether bfloat16 arithmetic is native (not emulated)
        bf16_flags: the CPU flags that make it native [K]
        onednn_isa_cap: the value of ``ONEDNN_MAX_CPU_ISA`` (or ``DNNL_MAX_CPU_ISA``), or None
    """

    model: str
    capability: str
    bf16_native: bool
    bf16_flags: tuple[str, ...] = ()
    onednn_isa_cap: str | None = None

    def as_dict(self) -> dict:
        return asdict(self)


def _linux_flags() -> tuple[str, set[str]]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            text = f.read()
    except OSError:
        return "", set()
    model, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "cpu model") and not model:
            model = value.strip()
        elif key in ("flags", "features"):
            flags |= set(value.split())
    return model, flags


def _apple_bf16() -> bool:
    try:
        out = subprocess.run(["sysctl", "-n", "hw.optional.arm.FEAT_BF16"], capture_output=True, text=True, timeout=2)
    except (OSError, subprocess.SubprocessError):
        return False
    return out.stdout.strip() == "1"


def onednn_isa_cap() -> str | None:
    """oneDNN's instruction-set cap from the environment (upper case), or None when unset."""
    value = os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA")
    return value.strip().upper() if value and value.strip() else None


@functools.lru_cache(maxsize=1)
def cpu_info() -> CpuInfo:
    """This machine's :class:`CpuInfo` (cached)."""
    import torch

    capability = str(torch.backends.cpu.get_cpu_capability())
    model, flags = _linux_flags()
    found = tuple(f for f in _NATIVE_BF16_FLAGS if f in flags)
    native = bool(found)
    if not flags and platform.system() == "Darwin" and platform.machine() == "arm64":
        native = _apple_bf16()
        found = ("FEAT_BF16",) if native else ()
    cap = onednn_isa_cap()
    if cap is not None and cap not in _BF16_ISA_CAPS:
        native = False
    return CpuInfo(model or platform.processor() or platform.machine(), capability, native, found, cap)


def bf16_slow_note(info: CpuInfo | None = None) -> str | None:
    """The one line for ``--dtype bf16`` on a CPU without native bf16, or None where it is native."""
    info = info or cpu_info()
    if info.bf16_native:
        return None
    why = f"oneDNN capped at {info.onednn_isa_cap}" if info.bf16_flags and info.onednn_isa_cap else "no native bf16"
    return (f"--dtype bf16 on this CPU ({info.model}, {info.capability}, {why}) is emulated and runs many "
            "times slower than fp32; use --dtype fp32 (the default here)")
