import json
import time

import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from structsplat_cli.main import app

runner = CliRunner()


def test_download_offline_names_every_file_and_fails_fast(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    start = time.perf_counter()
    result = runner.invoke(app, ["weights", "download", "--cache", str(tmp_path), "--quiet"])
    assert time.perf_counter() - start < 1.0
    assert result.exit_code == 1
    err = result.stderr
    assert "Traceback" not in err
    for expected in ("facebook/VGGT-1B", "model.safetensors", "dinov3-convnext-large", "config.json",
                     "DazzlingSun/structsplat", "pytorch_model.bin", str(tmp_path)):
        assert expected in err


def test_download_is_a_noop_when_cached(tmp_path, monkeypatch, make_hub_cache):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    snap = make_hub_cache(tmp_path, "DazzlingSun/structsplat", {"pytorch_model.bin": b"x"})
    result = runner.invoke(app, ["weights", "download", "structsplat", "--cache", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert str(snap) in result.stderr


def test_unknown_role_is_a_usage_error():
    result = runner.invoke(app, ["weights", "download", "nope"])
    assert result.exit_code == 2
    assert "unknown weights 'nope'" in result.stderr


def test_list_shows_cached_files(tmp_path, make_hub_cache):
    make_hub_cache(tmp_path, "facebook/VGGT-1B", {"model.pt": b"x" * 10})
    result = runner.invoke(app, ["weights", "list", "--cache", str(tmp_path), "--json"])
    assert result.exit_code == 0, result.output
    files = {(f["role"], f["file"]): f for f in json.loads(result.stdout)["files"]}
    assert files[("vggt", "model.pt")]["bytes"] == 10  # the .pt alternative is recognised
    assert files[("structsplat", "pytorch_model.bin")]["path"] is None


def test_verify_reports_mismatch_and_missing(tmp_path):
    save_file({"gaussian_predictor.proj.weight": torch.zeros(3)}, tmp_path / "bad.safetensors")
    result = runner.invoke(app, ["weights", "verify", "structsplat", "--path", str(tmp_path / "bad.safetensors")])
    assert result.exit_code == 1
    assert "bad.safetensors: keys do not fit" in result.stderr
    assert "Traceback" not in result.stderr
    result = runner.invoke(app, ["weights", "verify", "vggt", "--cache", str(tmp_path)])
    assert result.exit_code == 1
    assert "not in the cache" in result.stderr
