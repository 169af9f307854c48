"""Cross-check our PLY files with an independent reader: PlayCanvas ``@playcanvas/splat-transform``.

The package is pinned in ``tools/npm/package.json`` and installed by ``make install``
(``npm install --prefix tools/npm``). Two invocations are used:

- ``splat-transform -q ours.ply --stats json null``: prints a JSON summary to stdout with
  ``numGaussians``, ``shBands`` and per-column min/max; its statistics are of the *activated*
  values (sigmoid of ``opacity``, exp of ``scale_*``), which independently checks that we store
  logits and logs.
- ``splat-transform -q -w ours.ply out.csv``: the raw stored values, one row per Gaussian, at full
  precision.

Without node the test is skipped ("node not installed"); with node but without the package it
fails and says how to install it.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from random_objects import random_gaussians

from structsplat.formats.ply import read_ply_array, write_ply

REPO = Path(__file__).resolve().parents[2]
CLI = REPO / "tools" / "npm" / "node_modules" / ".bin" / "splat-transform"


def _cli() -> Path:
    if shutil.which("node") is None:
        pytest.skip("node not installed")
    if not CLI.exists():
        pytest.fail(f"{CLI} is missing: run `npm install --no-audit --no-fund --prefix tools/npm` (make install)")
    return CLI


def _run(*args: str) -> str:
    proc = subprocess.run([str(_cli()), "-q", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, f"splat-transform {' '.join(args)} failed:\n{proc.stderr}\n{proc.stdout}"
    return proc.stdout


@pytest.mark.parametrize("degree", [0, 3])
def test_splat_transform_reads_same_count_and_bounds(tmp_path: Path, degree: int) -> None:
    g = random_gaussians(3000, sh_degree=degree, seed=40 + degree)
    path = write_ply(tmp_path / "gaussians.ply", g)
    stats = json.loads(_run(str(path), "--stats", "json", "null"))
    assert stats["format"] == "ply" and stats["gaussian"] is True
    assert stats["numGaussians"] == len(g)
    assert stats["shBands"] == degree
    lod0 = stats["stats"][0]
    assert lod0["numGaussians"] == len(g)
    col = {name: i for i, name in enumerate(lod0["columns"])}
    data = lod0["data"]
    means = g.means.numpy().astype(np.float64)
    for axis, name in enumerate("xyz"):  # bounds (printed with 6 decimals)
        assert data["min"][col[name]] == pytest.approx(means[:, axis].min(), abs=2e-6)
        assert data["max"][col[name]] == pytest.approx(means[:, axis].max(), abs=2e-6)
    assert all(data["nanCount"][col[c]] == 0 and data["infCount"][col[c]] == 0 for c in col)
    # Its statistics are of activated values: they match our opacities and scales, which a
    # file with post-sigmoid opacity or linear scales would not.
    op = g.opacities.numpy().astype(np.float64)
    assert data["min"][col["opacity"]] == pytest.approx(op.min(), abs=2e-6)
    assert data["max"][col["opacity"]] == pytest.approx(op.max(), abs=2e-6)
    s0 = g.scales[:, 0].numpy().astype(np.float64)
    assert data["max"][col["scale_0"]] == pytest.approx(s0.max(), rel=1e-5, abs=2e-6)


def test_splat_transform_csv_holds_our_stored_values(tmp_path: Path) -> None:
    g = random_gaussians(500, sh_degree=1, seed=50)
    path = write_ply(tmp_path / "gaussians.ply", g)
    out = tmp_path / "dump.csv"
    _run("-w", str(path), str(out))
    with out.open(newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], np.array(rows[1:], dtype=np.float64)
    raw = read_ply_array(path)
    assert len(body) == len(raw)
    assert set(header) == set(raw.dtype.names)
    for i, name in enumerate(header):  # float32 values written as their exact float64 expansions
        np.testing.assert_array_equal(body[:, i].astype(np.float32), raw[name], err_msg=name)
