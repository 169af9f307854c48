"""Pure key remapping per checkpoint origin (structsplat.weights.remap)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from structsplat.models.gaussian_head import GaussianHead, GaussianHeadConfig
from structsplat.models.semantic import SemanticEncoder, dinov3_convnext_fixture_config
from structsplat.weights.remap import remap_dinov3_backbone, remap_structsplat_official, select_prefix

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "structsplat_small"


@pytest.fixture(scope="module")
def official() -> dict[str, torch.Tensor]:
    return load_file(FIXTURE / "weights.safetensors")


def _t(i: float = 0.0) -> torch.Tensor:
    return torch.full((2,), i)


def test_dinov3_plain_to_prefixed_and_back():
    plain = {"stages.0.layers.0.gamma": _t(1), "stages.3.downsample_layers.1.weight": _t(2)}
    prefixed = remap_dinov3_backbone(plain)
    assert list(prefixed) == ["model.stages.0.layers.0.gamma", "model.stages.3.downsample_layers.1.weight"]
    assert prefixed["model.stages.0.layers.0.gamma"] is plain["stages.0.layers.0.gamma"]  # no copies
    assert remap_dinov3_backbone(prefixed) == prefixed  # idempotent
    back = remap_dinov3_backbone(prefixed, prefixed=False)
    assert list(back) == list(plain)
    assert list(plain) == ["stages.0.layers.0.gamma", "stages.3.downsample_layers.1.weight"]  # input untouched


def test_dinov3_mixed_naming_and_model_head():
    mixed = {"stages.0.layers.0.gamma": _t(), "model.stages.1.layers.0.gamma": _t(),
             "layer_norm.weight": _t(), "layer_norm.bias": _t()}
    out = remap_dinov3_backbone(mixed)
    assert sorted(out) == ["model.stages.0.layers.0.gamma", "model.stages.1.layers.0.gamma"]
    with pytest.raises(ValueError, match="layer_norm.weight"):
        remap_dinov3_backbone(mixed, drop_model_head=False)


def test_dinov3_rejects_unknown_and_duplicate_keys():
    with pytest.raises(ValueError, match="pool.weight"):
        remap_dinov3_backbone({"stages.0.layers.0.gamma": _t(), "pool.weight": _t()})
    with pytest.raises(ValueError, match="both namings"):
        remap_dinov3_backbone({"stages.0.layers.0.gamma": _t(), "model.stages.0.layers.0.gamma": _t()})


def test_dinov3_matches_installed_transformers_naming(official):
    plain = select_prefix(official, "sem_encoder.extractor.")
    enc = SemanticEncoder.from_config(dinov3_convnext_fixture_config())
    installed = set(enc.extractor.state_dict())
    assert set(remap_dinov3_backbone(plain, prefixed=True)) == installed or \
        set(remap_dinov3_backbone(plain, prefixed=False)) == installed


def test_structsplat_official_prefixes(official):
    out = remap_structsplat_official(official)
    assert len(out) == len(official) == 413
    counts: dict[str, int] = {}
    for key, value in out.items():
        top = key.split(".")[0]
        counts[top] = counts.get(top, 0) + value.numel()
    cfg = json.loads((FIXTURE / "config.json").read_text())["param_counts_small"]
    assert counts == {"aggregator": cfg["geo_encoder"], "camera_head": cfg["camera_decoder"],
                      "gaussian_predictor": cfg["gaussian_predictor"], "sem_encoder": cfg["sem_encoder"]}
    assert out["aggregator.camera_token"] is official["geo_encoder.camera_token"]
    assert "camera_head.trunk.0.norm1.weight" in out
    assert all(k.startswith("sem_encoder.extractor.model.stages.") for k in out if k.startswith("sem_encoder."))
    plain = remap_structsplat_official(official, dinov3_prefixed=False)
    assert "sem_encoder.extractor.stages.0.layers.0.gamma" in plain


def test_structsplat_official_loads_strictly(official):
    out = remap_structsplat_official(official)
    head = GaussianHead(GaussianHeadConfig.fixture_small())
    head.load_state_dict(select_prefix(out, "gaussian_predictor."), strict=True)
    enc = SemanticEncoder.from_config(dinov3_convnext_fixture_config())
    enc.load_state_dict(select_prefix(out, "sem_encoder."), strict=True)
    assert torch.equal(enc.extractor.state_dict()["model.stages.0.layers.0.gamma"],
                       official["sem_encoder.extractor.stages.0.layers.0.gamma"])


def test_structsplat_official_full_manifest_keys_pass_through():
    manifest = json.loads((FIXTURE / "keys_structsplat_full.json").read_text())
    names = [e["name"] for e in manifest["gaussian_predictor_state_dict"]]
    state = {n: torch.empty(0) for n in names}
    assert list(remap_structsplat_official(state)) == names


def test_structsplat_official_drops_loss_and_rejects_unknown():
    state = {"gaussian_predictor.proj.0.bias": _t(), "gaussian_loss.lpips.net.0.weight": _t()}
    assert list(remap_structsplat_official(state)) == ["gaussian_predictor.proj.0.bias"]
    with pytest.raises(ValueError, match="optimizer.step"):
        remap_structsplat_official({"gaussian_predictor.proj.0.bias": _t(), "optimizer.step": _t()})
    with pytest.raises(ValueError, match="pool"):
        remap_structsplat_official({"sem_encoder.extractor.pool.weight": _t()})


def test_select_prefix():
    state = {"a.b": _t(), "a.c": _t(), "ab.d": _t()}
    assert list(select_prefix(state, "a.")) == ["b", "c"]
