"""SOG (meta v2, bundled): our reader round-trips our writer within the format's quantisation, and
splat-transform (a real client) decodes our files to the same Gaussians."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from structsplat.formats.ply import C0, read_ply
from structsplat.formats.sog import SOG_FILES, read_sog, write_sog
from structsplat.outputs.exports import parse_export, write_exports
from structsplat.types import Gaussians

REPO = Path(__file__).resolve().parents[2]
CLI = REPO / "tools" / "npm" / "node_modules" / ".bin" / "splat-transform"


def _scene(n: int = 4000, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([2.0, 1.0, 5.0]) + torch.tensor([0.0, 0.0, 4.0])
    return Gaussians(means, torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
                     torch.exp(torch.randn(n, 3, generator=g) * 0.7 - 4.0), torch.rand(n, generator=g),
                     torch.rand(n, 3, generator=g))


def _errors(got: Gaussians, ref: Gaussians, meta: dict) -> dict[str, tuple[float, float]]:
    """Per attribute (max error, the format's bound for it)."""
    mins, maxs = np.asarray(meta["means"]["mins"]), np.asarray(meta["means"]["maxs"])
    step = (maxs - mins) / 65535  # in log-transformed units; d x / d t = |x| + 1
    pos_bound = 0.5 * step * (np.abs(ref.means.numpy()) + 1) * (1 + 1e-3) + 1e-6
    pos_ratio = float((np.abs(got.means.numpy() - ref.means.numpy()) / pos_bound).max())
    dot = (got.quats.double() * ref.quats.double()).sum(-1).abs().clamp(max=1)
    rot = float(torch.rad2deg(2 * torch.acos(dot)).max())
    scale_gap = float(np.diff(meta["scales"]["codebook"]).max())
    color_gap = float(np.diff(meta["sh0"]["codebook"]).max())
    return {
        "position (× its bound)": (pos_ratio, 1.0),
        "rotation (°)": (rot, 0.9),  # 8 bits on each of the smallest three, ±1/√2
        "log-scale": (float((got.scales.log() - ref.scales.log()).abs().max()), scale_gap / 2 + 1e-6),
        "opacity": (float((got.opacities - ref.opacities).abs().max()), 0.5 / 255 + 1e-6),
        "colour": (float((got.colors - ref.colors).abs().max()), C0 * color_gap / 2 + 1e-6),
    }


def test_round_trip_within_the_quantisation(tmp_path):
    g = _scene()
    g.opacities[:50] = 0.0  # fully transparent: their colour indices must survive (exact WebP)
    order = torch.from_numpy(write_sog(tmp_path / "scene.sog", g))
    assert sorted(order.tolist()) == list(range(len(g)))
    with zipfile.ZipFile(tmp_path / "scene.sog") as z:
        assert set(z.namelist()) == {"meta.json", *SOG_FILES}
    back = read_sog(tmp_path / "scene.sog")
    assert back.meta["version"] == 2 and back.meta["count"] == len(g)
    ref = Gaussians(g.means[order], g.quats[order], g.scales[order], g.opacities[order], g.colors[order])
    errors = _errors(back.gaussians, ref, back.meta)
    over = {k: v for k, v in errors.items() if not v[0] <= v[1]}
    assert not over, f"beyond the SOG bounds (error, bound): {over}"
    # Morton order: neighbours in the file are near in space (far nearer than a random order)
    m = back.gaussians.means
    assert (m[1:] - m[:-1]).norm(dim=-1).median() < 0.25 * (m[torch.randperm(len(m))] - m).norm(dim=-1).median()


def test_splat_transform_decodes_our_file_as_we_do(tmp_path):
    if shutil.which("node") is None:
        pytest.skip("node not installed")
    if not CLI.exists():
        pytest.fail(f"{CLI} is missing: run `make install` to install @playcanvas/splat-transform")
    g = _scene(3000, seed=3)
    write_sog(tmp_path / "scene.sog", g)
    out = tmp_path / "from_sog.ply"
    proc = subprocess.run([str(CLI), "-q", "-w", str(tmp_path / "scene.sog"), str(out)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    theirs = read_ply(out)
    ours = read_sog(tmp_path / "scene.sog").gaussians
    assert len(theirs) == len(ours)
    for name, tol in (("means", 1e-5), ("scales", 1e-5), ("colors", 1e-5)):
        a, b = getattr(theirs, name).double(), getattr(ours, name).double()
        assert float(((a - b).abs() / (b.abs() + 1)).max()) < tol, name
    assert float((theirs.opacities - ours.opacities).abs().max()) < 1e-5  # their logit of our byte / 255
    dot = (theirs.quats.double() * ours.quats.double()).sum(-1).abs()
    assert float(dot.min()) > 1 - 1e-6


def test_sog_is_an_export_format(tmp_path):
    assert parse_export("ply,sog") == ("ply", "sog")
    g = _scene(500, seed=5)
    assert write_exports(tmp_path, g, ["sog"]) == {"sog": "scene.sog"}
    meta = read_sog(tmp_path / "scene.sog").meta
    assert meta["count"] == 500 and math.isclose(len(meta["scales"]["codebook"]), 256)
    bad = tmp_path / "bad.sog"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a SOG bundle"):
        read_sog(bad)
    json.dumps(meta)  # the meta is plain JSON
