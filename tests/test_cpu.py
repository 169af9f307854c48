"""The CPU's bf16 support decides what --dtype bf16 is told and what hints suggest."""

from __future__ import annotations

import os
import subprocess
import sys

from structsplat.runtime.cpu import _BF16_ISA_CAPS, CpuInfo, bf16_slow_note, cpu_info


def test_this_cpu_is_described():
    info = cpu_info()
    assert info.capability and info.model
    capped = info.onednn_isa_cap is not None and info.onednn_isa_cap not in _BF16_ISA_CAPS
    assert info.bf16_native == (bool(info.bf16_flags) and not capped)
    assert set(info.as_dict()) == {"model", "capability", "bf16_native", "bf16_flags", "onednn_isa_cap"}


def test_an_avx2_cap_on_onednn_makes_bf16_emulated():
    """ONEDNN_MAX_CPU_ISA=AVX2 (how an AVX2 machine is simulated) must not count as native bf16."""
    code = "from structsplat.runtime.cpu import cpu_info, bf16_slow_note; i = cpu_info(); print(i.bf16_native, i.onednn_isa_cap); " \
           "print(bf16_slow_note(i))"
    for cap, native in (("AVX2", "False"), ("avx512_core", "False"), ("AVX512_CORE_AMX", None)):
        env = {**os.environ, "ONEDNN_MAX_CPU_ISA": cap}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
        first, note = out.splitlines()
        assert first.split()[1] == cap.upper()
        if native is not None:
            assert first.split()[0] == native
            assert "emulated" in note and "--dtype fp32" in note


def test_emulated_bf16_gets_one_line_and_native_none():
    note = bf16_slow_note(CpuInfo("AMD EPYC 7B13", "AVX2", False))
    assert note is not None and "\n" not in note
    assert "AMD EPYC 7B13" in note and "emulated" in note and "--dtype fp32" in note
    assert bf16_slow_note(CpuInfo("Xeon", "AVX512", True, ("amx_bf16",))) is None


def test_dtype_auto_follows_the_cpu_and_says_why(monkeypatch):
    import torch

    import structsplat.runtime.device as device

    cpu = torch.device("cpu")
    monkeypatch.setattr(device, "cpu_info", lambda: CpuInfo("AMD EPYC 7B13", "AVX2", False))
    dt, why = device.dtype_choice("auto", cpu)
    assert dt == torch.float32 and "emulated" in why
    assert device.dtype_choice("bf16", cpu) == (torch.bfloat16, "asked for")  # an explicit choice stands
    monkeypatch.setattr(device, "cpu_info", lambda: CpuInfo("Xeon", "AVX512", True, ("amx_bf16",)))
    dt, why = device.dtype_choice("auto", cpu)
    assert dt == torch.bfloat16 and "amx_bf16" in why
    assert device.dtype_choice("fp32", cpu)[0] == torch.float32
    assert device.dtype_choice("auto", torch.device("cuda"))[0] == torch.bfloat16
