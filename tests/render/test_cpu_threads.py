"""The cpu backend leaves torch's thread count as it found it (numba's OpenMP layer shares the runtime)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numba
import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="one core: nothing to change")
def test_first_cpu_render_of_a_process_keeps_torch_threads():
    """In a fresh process (numba's threading layer not started yet): torch at 1 thread, one render with the
    cpu backend, then torch still at 1 thread (it was at all cores before the fix)."""
    code = textwrap.dedent("""
        import torch
        torch.set_num_threads(1)
        from structsplat.render import rasterize
        means = torch.tensor([[0.0, 0.0, 2.0], [0.2, 0.1, 3.0]])
        quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2)
        scales = torch.full((2, 3), 0.1)
        opacities = torch.tensor([0.9, 0.8])
        colors = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        viewmat = torch.eye(4)[None]
        k = torch.tensor([[[20.0, 0.0, 8.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]]])
        img, _, _ = rasterize(means, quats, scales, opacities, colors, viewmat, k, 16, 16, backend="cpu",
                              tile_meta=False)
        assert float(img.sum()) > 0
        print(torch.get_num_threads())
    """)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in [str(REPO), os.environ.get("PYTHONPATH", "")] if p))
    env.pop("OMP_NUM_THREADS", None)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "1"
