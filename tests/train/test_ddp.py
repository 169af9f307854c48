"""Two CPU processes (torchrun, gloo, DistributedDataParallel) keep identical parameters."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from structsplat.models.presets import create_model

ROOT = Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "tests/fixtures/structsplat_small/weights.safetensors"

SCRIPT = textwrap.dedent("""
    import sys
    import torch
    torch.set_num_threads(1)
    from structsplat.train.config import load_config
    from structsplat.train.loop import train
    cfg = load_config(sys.argv[1])
    result = train(cfg, quiet=True)
    params = {n: p.detach().clone() for n, p in result.model.named_parameters() if p.requires_grad}
    torch.save({"params": params, "last": result.last}, f"{cfg.output_dir}/params_rank{__import__('os').environ['RANK']}.pt")
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_cpu_processes_stay_identical(tmp_path):
    run = tmp_path / "run"
    cfg = tmp_path / "ddp.yaml"
    cfg.write_text(textwrap.dedent(f"""
        model: {{preset: structsplat-small, weights: {WEIGHTS}, render_backend: cpu}}
        data: {{roots: [{ROOT / 'examples/fox'}], gap: 3, num_targets: 1, seed: 3}}
        optim: {{lr: 1.0e-4}}
        schedule: {{warmup_steps: 0}}
        steps: 2
        batch_size: 1
        log_every: 1
        ckpt_every: 2
        device: cpu
        precision: fp32
        output_dir: {run}
    """))
    script = tmp_path / "worker.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(script), str(cfg)]
    proc = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r0 = torch.load(run / "params_rank0.pt", weights_only=True)
    r1 = torch.load(run / "params_rank1.pt", weights_only=True)
    init = create_model("structsplat-small", weights=WEIGHTS).model.state_dict()
    assert r0["params"].keys() == r1["params"].keys() and r0["params"]
    assert all(n.startswith("gaussian_predictor.") for n in r0["params"])
    moved = 0
    for name, p in r0["params"].items():
        assert torch.equal(p, r1["params"][name]), name
        moved += int(not torch.equal(p, init[name]))
    assert moved > len(r0["params"]) // 2  # the step really trained the decoder
    # both ranks log the same rank-averaged record; the checkpoint holds the same weights
    assert r0["last"]["loss"] == r1["last"]["loss"] and r0["last"]["step"] == 2
    saved = load_file(run / "checkpoints/step_0000002/model.safetensors")
    for name, p in r0["params"].items():
        assert torch.equal(saved[name], p), name
    rng_files = sorted(x.name for x in (run / "checkpoints/step_0000002").glob("rng_rank*.pt"))
    assert rng_files == ["rng_rank0.pt", "rng_rank1.pt"]
