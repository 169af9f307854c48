"""``bench/gpu_check.py`` runs end to end on the CPU and its JSON has every row the issue asks for."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "gpu_check.py"
FIXTURES = sorted(p.stem for p in (ROOT / "tests" / "fixtures" / "raster").glob("*.safetensors"))


def _module():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _expected_rows() -> set[str]:
    rows = {"gsplat.first_call_s", "model.build_s", "model.host_syncs", "tests.gpu",
            "reconstruct.flythrough_ms_per_frame", "reconstruct.flythrough_backend", "reconstruct.gaussians"}
    for name in FIXTURES:
        rows |= {f"raster.{name}.{k}" for k in ("ref_vs_stored", "torch_vs_ref", "cpu_vs_ref", "fwd_ms",
                                                "fwd_bwd_ms")}
    for dt in ("bf16", "fp16", "fp32"):
        for views in (2, 8, 32):
            rows |= {f"model.{dt}.{views}v.ms", f"model.{dt}.{views}v.peak_gib"}
    rows |= {f"reconstruct.{k}_s" for k in ("load_model", "decode", "inference", "refine", "write", "flythrough",
                                            "preview",
                                            "total")}
    rows |= {f"refine.{layout}.{k}" for layout in ("lite", "official") for k in ("step_ms", "peak_gb")}
    return rows


@pytest.mark.slow
def test_gpu_check_runs_on_the_cpu_and_writes_every_row(tmp_path):
    out = tmp_path / "check.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    cmd = [sys.executable, str(SCRIPT), "--device", "cpu", "--quick", "--json", str(out), "--cpu-views", "2",
           "--cpu-repeat", "1", "--raster-repeat", "1", "--frames", "2", "--no-reconstruct-warmup",
           "--reconstruct-refine", "2", "--refine-steps", "1", "--refine-warmup", "0"]  # the least work, every row
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(out.read_text())
    rows = {r["id"]: r for r in report["rows"]}
    assert set(rows) == _expected_rows() == set(_module().row_ids())
    assert report["failures"] == [] and report["settings"]["preset"] == "structsplat-small"
    for rid in rows:  # the printed table holds every row too
        assert f"| {rid}" in proc.stdout, rid
    no_cuda = "n/a (no CUDA)" if not torch.cuda.is_available() else "n/a (--device cpu)"
    assert {rid: r["cuda"] for rid, r in rows.items() if r["cuda"] != no_cuda} == {}
    assert rows["gsplat.first_call_s"]["cpu"] == "- (gsplat is CUDA only)" and rows["tests.gpu"]["cpu"] == "-"
    assert rows["refine.lite.step_ms"]["cpu"] > 0 and rows["refine.lite.peak_gb"]["cpu"] > 0
    for name in FIXTURES:
        assert rows[f"raster.{name}.cpu_vs_ref"]["cpu"].startswith("ok "), rows[f"raster.{name}.cpu_vs_ref"]
        assert rows[f"raster.{name}.fwd_ms"]["cpu"] > 0
        with_weights = name in ("tiny", "small")  # the fixtures with loss weights: the backward ran too
        bwd = rows[f"raster.{name}.fwd_bwd_ms"]["cpu"]
        assert (isinstance(bwd, float) and bwd > 0) if with_weights else bwd == "- (no loss weights)", (name, bwd)
    for dt in ("fp32", "bf16"):
        assert rows[f"model.{dt}.2v.ms"]["cpu"] > 0
    assert rows["model.fp16.2v.ms"]["cpu"].startswith("-")
    assert isinstance(rows["model.host_syncs"]["cpu"], int)
    steps = [rows[f"reconstruct.{k}_s"]["cpu"] for k in ("load_model", "inference", "write", "flythrough")]
    assert all(isinstance(s, float) and s > 0 for s in steps), steps
    assert rows["reconstruct.total_s"]["cpu"] >= sum(steps[1:])
    assert isinstance(rows["reconstruct.refine_s"]["cpu"], float) and rows["reconstruct.refine_s"]["cpu"] > 0
    assert rows["reconstruct.flythrough_backend"]["cpu"] == "cpu"
    assert rows["reconstruct.gaussians"]["cpu"] > 0
    assert rows["raster.tiny.fwd_ms"]["cpu_over_cuda"] is None  # no CUDA number, no ratio


def test_host_syncs_are_counted_from_the_profiler():
    mod = _module()

    class Net(torch.nn.Module):
        def forward(self, x):
            scale = float(x.abs().max())  # one .item()-like sync
            keep = x[0, 0] > 0.5  # boolean indexing: a nonzero
            return x * scale, x[0, 0][keep], (x > 0).any().item()  # another sync

    total, counts = mod.count_host_syncs(Net(), torch.rand(2, 3, 4, 4), torch.device("cpu"), torch.float32)
    assert counts.get("aten::_local_scalar_dense") == 2 and counts.get("aten::nonzero", 0) >= 1
    assert total == sum(counts.values())

    class Quiet(torch.nn.Module):
        def forward(self, x):
            return x * 2

    assert mod.count_host_syncs(Quiet(), torch.rand(2, 3, 4, 4), torch.device("cpu"), torch.float32) == (0, {})
