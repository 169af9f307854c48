"""The Python API gives the same files and numbers as the CLI."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import structsplat
from structsplat.formats.ply import read_ply
from structsplat_cli.app import app


def test_reconstruct_api_matches_cli(tmp_path, fox, small_checkpoint):
    model = structsplat.create_model(small_checkpoint)
    rec = structsplat.reconstruct(fox, views=2, model=model)
    assert isinstance(rec, structsplat.Reconstruction)
    assert len(rec.gaussians) == 2 * 7 * 56 * 98
    assert rec.cameras.names == [f.name for f in rec.frames]
    assert rec.depths.shape == (2, 98, 56) and rec.views.shape == (2, 3, 98, 56)
    paths = rec.save(tmp_path / "api", flythrough=None)
    assert Path(paths["gaussians"]).is_file() and "flythrough" not in paths
    result = CliRunner().invoke(app, ["reconstruct", str(fox), "--out", str(tmp_path / "cli"), "--model",
                                      str(small_checkpoint), "--no-flythrough", "--quiet"])
    assert result.exit_code == 0, result.output
    a, b = read_ply(tmp_path / "api" / "gaussians.ply"), read_ply(tmp_path / "cli" / "gaussians.ply")
    assert torch.equal(a.means, b.means) and torch.equal(a.colors, b.colors)
    ja = json.loads((tmp_path / "api" / "cameras.json").read_text())
    jb = json.loads((tmp_path / "cli" / "cameras.json").read_text())
    assert ja == jb


def test_batch_example_script_runs(tmp_path, fox, small_checkpoint):
    root = tmp_path / "scenes"
    (root / "fox").mkdir(parents=True)
    for p in sorted(fox.iterdir())[:3]:
        (root / "fox" / p.name).write_bytes(p.read_bytes())
    script = Path(__file__).parents[2] / "examples" / "batch_api.py"
    cmd = [sys.executable, str(script), str(root), str(tmp_path / "outs"), "--model", str(small_checkpoint)]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert (tmp_path / "outs" / "fox" / "flythrough.mp4").is_file()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert "done already, skipped" in again.stdout


@pytest.fixture
def head_chunks(monkeypatch) -> list[int]:
    """The number of views in each chunk the Gaussian head decodes, recorded as the model runs."""
    from structsplat.models.gaussian_head import GaussianHead

    chunks: list[int] = []
    original = GaussianHead._raw_chunk

    def spy(self, tokens, images, *args, **kwargs):
        chunks.append(images.shape[1])
        return original(self, tokens, images, *args, **kwargs)

    monkeypatch.setattr(GaussianHead, "_raw_chunk", spy)
    return chunks


def test_low_memory_decodes_view_by_view_within_fixture_tolerance(tmp_path, fox, small_checkpoint, head_chunks):
    model = structsplat.create_model(small_checkpoint)
    chunks = head_chunks
    full = structsplat.reconstruct(fox, views=3, model=model, dtype="fp32")
    assert chunks == [3]
    chunks.clear()
    low = structsplat.reconstruct(fox, views=3, model=model, dtype="fp32", low_memory=True)
    assert chunks == [1, 1, 1]
    assert low.settings["low_memory"] is True and full.settings["low_memory"] is False
    for name in ("means", "colors", "opacities", "scales", "quats"):
        a, b = getattr(full.gaussians, name), getattr(low.gaussians, name)
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4 + 1e-4 * float(a.abs().max())), name
    assert torch.allclose(full.cameras.intrinsics, low.cameras.intrinsics)
    result = CliRunner().invoke(app, ["reconstruct", str(fox), "--out", str(tmp_path / "cli"), "--model",
                                      str(small_checkpoint), "--no-flythrough", "--quiet", "--low-memory",
                                      "--views", "3", "--dtype", "fp32"])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "cli" / "report.json").read_text())
    assert report["settings"]["low_memory"] is True
    assert report["settings"]["head_views_per_chunk"] == 1


def test_bf16_on_the_cpu_decodes_view_by_view(fox, small_checkpoint, head_chunks):
    chunks = head_chunks
    rec = structsplat.reconstruct(fox, views=3, model=structsplat.create_model(small_checkpoint), dtype="bf16",
                                  device="cpu")
    assert chunks == [1, 1, 1]
    assert rec.settings["low_memory"] is False and rec.settings["head_views_per_chunk"] == 1
