"""SemanticEncoder (frozen DINOv3 ConvNeXt) against the official StructSplat golden fixture."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from structsplat.models.semantic import (
    SemanticEncoder,
    dinov3_convnext_fixture_config,
    dinov3_convnext_large_config,
    semantic_input_size,
)
from structsplat.weights.remap import remap_dinov3_backbone, select_prefix

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "structsplat_small"
ATOL = RTOL = 1e-4


@pytest.fixture(scope="module")
def io() -> dict[str, torch.Tensor]:
    return load_file(FIXTURE / "io.safetensors")


@pytest.fixture(scope="module")
def backbone_state() -> dict[str, torch.Tensor]:
    """The fixture's backbone parameters, as transformers 5.0 named them (``stages.*``)."""
    return select_prefix(load_file(FIXTURE / "weights.safetensors"), "sem_encoder.extractor.")


@pytest.fixture(scope="module")
def encoder(backbone_state) -> SemanticEncoder:
    enc = SemanticEncoder.from_config(dinov3_convnext_fixture_config())
    result = enc.load_backbone_state_dict(backbone_state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    return enc


def _close(name: str, got: torch.Tensor, want: torch.Tensor) -> None:
    assert tuple(got.shape) == tuple(want.shape), f"{name}: shape {tuple(got.shape)} != {tuple(want.shape)}"
    diff = (got - want).abs().max().item()
    assert torch.allclose(got, want, atol=ATOL, rtol=RTOL), f"{name}: max abs diff {diff:.3e}"


def test_fixture_naming_is_transformers_5_0(backbone_state):
    assert all(k.startswith("stages.") for k in backbone_state)
    assert len(backbone_state) == 61


def test_fixture_config_matches():
    cfg = json.loads((FIXTURE / "config.json").read_text())
    want = cfg["constructors"]["dinov3"]
    ours = dinov3_convnext_fixture_config()
    for key in ("hidden_sizes", "depths", "hidden_act", "layer_norm_eps", "layer_scale_init_value", "num_channels"):
        assert getattr(ours, key) == want[key], key
    enc = SemanticEncoder.from_config(ours)
    assert sum(p.numel() for p in enc.parameters()) == cfg["param_counts_small"]["sem_encoder"]
    assert enc.stage_channels == (16, 32, 64, 128)


def test_input_size():
    assert semantic_input_size(294, 518) == (320, 544)
    assert semantic_input_size(56, 98) == (64, 128)
    assert semantic_input_size(64, 96) == (64, 96)


def test_preprocess_matches_fixture(encoder, io):
    _close("sem_input_normalized", encoder.preprocess(io["source_images"]), io["sem_input_normalized"])


def test_stage_maps_match_fixture(encoder, io):
    with torch.no_grad():
        maps = encoder(io["source_images"])
    assert len(maps) == 4
    for i, m in enumerate(maps):
        _close(f"sem_feature_{i}", m, io[f"sem_feature_{i}"])


def test_size_from_overrides_input_size(encoder, io):
    enc = SemanticEncoder(encoder.extractor, size_from=(70, 130))
    assert enc.preprocess(io["source_images"]).shape[-2:] == (96, 160)


def test_frozen_and_stays_in_eval(encoder):
    assert all(not p.requires_grad for p in encoder.parameters())
    parent = nn.ModuleDict({"sem_encoder": encoder, "other": nn.Linear(2, 2)})
    parent.train()
    assert parent.training and parent["other"].training and encoder.training
    assert not encoder.extractor.training
    assert all(not m.training for m in encoder.extractor.modules())
    parent.eval()
    assert not encoder.extractor.training


def test_state_dict_holds_only_the_backbone(encoder, backbone_state):
    keys = list(encoder.state_dict())
    assert all(k.startswith("extractor.") for k in keys)  # mean/std are not persistent
    assert len(keys) == len(backbone_state)


def test_loads_either_naming(encoder, backbone_state, io):
    both = [backbone_state, remap_dinov3_backbone(backbone_state, prefixed=True)]
    img = io["source_images"][:, :1]
    with torch.no_grad():
        ref = encoder(img)
        for state in both:
            enc = SemanticEncoder.from_config(dinov3_convnext_fixture_config())
            enc.load_backbone_state_dict(state)
            assert all(torch.equal(a, b) for a, b in zip(enc(img), ref, strict=True))


def test_from_pretrained_local_folder_in_5_0_naming(tmp_path, backbone_state, io):
    """A folder written by transformers 5.0 (``stages.*`` keys) loads into 5.27 and reproduces the maps."""
    cfg = json.loads((FIXTURE / "config.json").read_text())["dinov3_config_json"]
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    save_file({k: v.contiguous() for k, v in backbone_state.items()}, tmp_path / "model.safetensors")
    enc = SemanticEncoder.from_pretrained(tmp_path)
    assert all(not p.requires_grad for p in enc.parameters()) and not enc.extractor.training
    assert enc.extractor.dtype == torch.float32
    with torch.no_grad():
        maps = enc(io["source_images"])
    for i, m in enumerate(maps):
        _close(f"sem_feature_{i}", m, io[f"sem_feature_{i}"])


def test_from_pretrained_rejects_non_folders(tmp_path):
    with pytest.raises(FileNotFoundError, match="structsplat.weights"):
        SemanticEncoder.from_pretrained("facebook/dinov3-convnext-large-pretrain-lvd1689m")
    with pytest.raises(FileNotFoundError):
        SemanticEncoder.from_pretrained(tmp_path)


def test_rejects_bad_image_shape(encoder):
    with pytest.raises(ValueError, match=r"\[B, S, 3, H, W\]"):
        encoder(torch.zeros(2, 3, 32, 32))


def test_convnext_large_on_meta_device():
    manifest = json.loads((FIXTURE / "keys_structsplat_full.json").read_text())
    with torch.device("meta"):
        enc = SemanticEncoder.from_config(dinov3_convnext_large_config())
    total = sum(p.numel() for p in enc.parameters())
    assert total == manifest["param_counts_per_top_level_module"]["sem_encoder"] == 196_227_264
    assert len(enc.state_dict()) == manifest["sem_encoder_extractor_state_dict_len"] == 340
    assert enc.stage_channels == (192, 384, 768, 1536)
