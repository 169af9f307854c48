"""The shipped structsplat-lite weights: loaded offline, sha256 checked, chosen by --model auto."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from structsplat.errors import CheckpointError
from structsplat.models import presets
from structsplat.models.presets import LITE_PRESET, choose_auto_model, create_model
from structsplat.weights.sources import OFFICIAL, sha256_file

RECORD = presets.BUNDLED_DIR / f"{LITE_PRESET}.json"
WEIGHTS = presets.BUNDLED_DIR / f"{LITE_PRESET}.safetensors"


def test_shipped_weights_load_offline_with_their_sha256(network_spy):
    record = json.loads(RECORD.read_text())
    assert WEIGHTS.stat().st_size == record["bytes"] <= 20 * 1024 * 1024
    loaded = create_model(LITE_PRESET)
    assert not network_spy.touched
    assert loaded.name == LITE_PRESET and loaded.sha256["model"] == record["sha256"] == sha256_file(WEIGHTS)
    params = dict(loaded.model.named_parameters())
    assert sum(p.numel() for p in params.values()) == record["parameters"]
    assert all(p.dtype == torch.float32 for p in params.values())  # float16 storage, float32 compute
    assert record["training"]["step"] > 0  # trained, not an initialisation
    # every training source has a licence that lets the weights be MIT
    assert all(s["licence"] in ("MIT (our code)", "CC0", "public domain") for s in record["training_sources"])


def test_a_damaged_copy_is_refused(tmp_path, monkeypatch):
    for f in (WEIGHTS, RECORD):
        shutil.copy(f, tmp_path / f.name)
    data = bytearray((tmp_path / WEIGHTS.name).read_bytes())
    data[-100] ^= 0xFF
    (tmp_path / WEIGHTS.name).write_bytes(bytes(data))
    monkeypatch.setattr(presets, "BUNDLED_DIR", tmp_path)
    with pytest.raises(CheckpointError, match="sha256 .* does not match"):
        create_model(LITE_PRESET)
    (tmp_path / WEIGHTS.name).unlink()
    with pytest.raises(CheckpointError, match="missing from this installation"):
        create_model(LITE_PRESET)


def test_auto_takes_lite_without_official_weights_and_official_with_them(tmp_path, make_hub_cache):
    empty = tmp_path / "empty"
    name, reason = choose_auto_model(empty)
    assert name == LITE_PRESET and "structsplat weights download" in reason
    full = tmp_path / "full"
    for spec in OFFICIAL.values():
        make_hub_cache(full, spec.repo_id, {f: b"x" for f in spec.files})
    assert choose_auto_model(full)[0] == "structsplat-dl3dv"
    partial = tmp_path / "partial"
    spec = OFFICIAL["vggt"]
    make_hub_cache(partial, spec.repo_id, {f: b"x" for f in spec.files})
    assert choose_auto_model(partial)[0] == LITE_PRESET  # never a silent multi-GB download of the rest


def test_auto_loads_lite_with_its_reason_and_an_explicit_model_is_kept(monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "cache"))
    loaded = create_model("auto")
    assert loaded.name == LITE_PRESET and "not on this machine" in loaded.reason
    assert create_model(LITE_PRESET).reason is None
    with pytest.raises(CheckpointError, match="structsplat-dl3dv"):  # asked for the official one: no fallback
        monkeypatch.setenv("HF_HUB_OFFLINE", "1")
        create_model("structsplat-dl3dv")


def test_reconstruct_with_the_default_model_records_it(default_fox, tmp_path):
    from pathlib import Path

    rec, out, paths = default_fox  # structsplat.reconstruct("examples/fox"), every option its default
    assert rec.model == LITE_PRESET
    h, w = rec.views.shape[-2:]
    assert sorted((h, w)) == [112, 196]
    assert rec.settings["gaussians_predicted"] == 2 * 3 * 112 * 196
    # refined by default (--refine auto, the bundled model, 12 frames with cameras), never worse where held back
    refined = rec.settings["refine"]
    assert rec.settings["refine_plan"].startswith("auto") and refined["frames"] == 12 and refined["validation"] == 2
    assert refined["psnr_val_after"] >= refined["psnr_val_before"] and refined["steps"] > 0
    # the predicted Gaussians and a seed at each SfM point the two views do not see, pruned
    assert refined["seeded"] > 0
    assert len(rec.gaussians) == refined["gaussians_after"] <= 2 * 3 * 112 * 196 + refined["seeded"]
    assert torch.isfinite(rec.gaussians.means).all() and torch.isfinite(rec.depths).all()
    assert Path(paths["gaussians"]).is_file() and Path(paths["preview"]).is_file()
    assert "preview" not in rec.save(tmp_path / "bare", flythrough=None, preview=False, colmap=False, depth=False)
    report = json.loads((out / "report.json").read_text())
    record = json.loads(RECORD.read_text())
    assert report["model"] == LITE_PRESET and "not on this machine" in report["model_choice"]
    assert report["weights"]["model"]["sha256"] == record["sha256"]
