"""GaussianHead against the official StructSplat golden fixture (tests/fixtures/structsplat_small)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from structsplat.models import dpt_blocks
from structsplat.models.gaussian_head import (
    DecoderTrace,
    GaussianHead,
    GaussianHeadConfig,
    GaussianMaps,
    RawGaussianMaps,
)
from structsplat.weights.remap import select_prefix

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "structsplat_small"
ATOL = RTOL = 1e-4
ATTRS = ("depth", "opacity", "color", "scale", "rotation")


@pytest.fixture(scope="module")
def io() -> dict[str, torch.Tensor]:
    return load_file(FIXTURE / "io.safetensors")


@pytest.fixture(scope="module")
def head() -> GaussianHead:
    weights = load_file(FIXTURE / "weights.safetensors")
    model = GaussianHead(GaussianHeadConfig.fixture_small()).eval()
    model.load_state_dict(select_prefix(weights, "gaussian_predictor."), strict=True)
    return model


def _run(head: GaussianHead, io: dict[str, torch.Tensor], **kwargs) -> GaussianMaps:
    tokens = [io[f"geo_tokens_{i}"] for i in range(4)]
    sem = [io[f"sem_feature_{i}"] for i in range(4)]
    with torch.no_grad():
        return head(tokens, io["source_images"], 5, sem, **kwargs)


@pytest.fixture(scope="module")
def traced(head, io) -> tuple[GaussianMaps, DecoderTrace]:
    trace = DecoderTrace()
    return _run(head, io, return_raw=True, trace=trace), trace


def _close(name: str, got: torch.Tensor, want: torch.Tensor) -> None:
    assert tuple(got.shape) == tuple(want.shape), f"{name}: shape {tuple(got.shape)} != {tuple(want.shape)}"
    diff = (got - want).abs().max().item()
    assert torch.allclose(got, want, atol=ATOL, rtol=RTOL), f"{name}: max abs diff {diff:.3e}"


def _crop(t: torch.Tensor, view: int, rows: tuple[int, int]) -> torch.Tensor:
    """[B, S, C, H, W] -> the fixture's ``_crop_v{view}_r{first}to{last}`` layout [B, C, rows, W]."""
    return t[:, view, :, rows[0]:rows[1] + 1]


def test_fixture_config_matches_constructor():
    cfg = json.loads((FIXTURE / "config.json").read_text())
    ctor = cfg["constructors"]["gaussian_predictor"]
    ours = GaussianHeadConfig.fixture_small()
    assert ours.dim_in == ctor["dim_in"] and ours.features == ctor["features"]
    assert list(ours.out_channels) == ctor["out_channels"]
    assert list(ours.intermediate_layer_idx) == ctor["intermediate_layer_idx"]
    assert list(ours.sem_channels) == ctor["sem_channels"]
    assert ours.gaussians_per_pixel == ctor["gaussians_per_pixel"] and ours.padding_mode == ctor["padding_mode"]
    assert ours.conv_features == 16
    assert ours.scale_modifier == cfg["official_cfg_values_used"]["gs_setting.scale_modifier"]
    n = sum(p.numel() for p in GaussianHead(ours).parameters())
    assert n == cfg["param_counts_small"]["gaussian_predictor"]


@pytest.mark.parametrize("level", range(4))
def test_levels_fused(traced, io, level):
    _, trace = traced
    _close(f"dpt_level{level}_fused", trace.levels_fused[level].flatten(0, 1), io[f"dpt_level{level}_fused"])


@pytest.mark.parametrize("index,name", [(0, "refinenet4"), (1, "refinenet3"), (2, "refinenet2")])
def test_refinenet_outputs(traced, io, index, name):
    _, trace = traced
    _close(name, trace.refinenet[index].flatten(0, 1), io[f"{name}_out"])


@pytest.mark.parametrize("field", ["decoder_out", "tex_out", "proj_out"])
def test_full_resolution_crops(traced, io, field):
    _, trace = traced
    name = f"{field}_crop_v1_r0to3"
    _close(name, _crop(getattr(trace, field), 1, (0, 3)), io[name])


@pytest.mark.parametrize("attr", ATTRS)
def test_raw_maps(traced, io, attr):
    maps, _ = traced
    _close(f"raw_{attr}", getattr(maps.raw, attr), io[f"raw_{attr}"])


def test_activated_maps(traced, io):
    maps, _ = traced
    _close("act_depth", maps.depth.unsqueeze(3), io["act_depth"])
    _close("act_opacity", maps.opacity.unsqueeze(3), io["act_opacity"])
    _close("act_color", maps.color, io["act_color"])
    _close("act_rotation_cam_wxyz", maps.rotation, io["act_rotation_cam_wxyz"])
    # The fixture's act_scale is before the modifier; ours has it applied (compare both ways).
    _close("act_scale", maps.scale / 0.005, io["act_scale"])
    _close("gs_scales", maps.scale.permute(0, 1, 2, 4, 5, 3).reshape(1, -1, 3), io["gs_scales"])
    assert torch.allclose(maps.rotation.norm(dim=3), torch.ones(()), atol=1e-6)


def test_activation_values_at_zero():
    head = GaussianHead(GaussianHeadConfig.fixture_small())
    zeros = [torch.zeros(1, 1, 7, c, 2, 2) for c in (1, 1, 3, 3, 4)]
    zeros[4][:, :, :, 0] = 2.0  # rotation (2, 0, 0, 0) -> identity quaternion
    maps = head.activate(RawGaussianMaps(*zeros))
    assert torch.allclose(maps.depth, torch.ones(()))  # 2 * log(2) / (2 ln 2)
    assert torch.allclose(maps.opacity, torch.sigmoid(torch.tensor(-2.0)))
    assert torch.equal(maps.color, torch.zeros_like(maps.color))
    assert torch.allclose(maps.scale, torch.full((), 0.005))
    assert torch.equal(maps.rotation[:, :, :, 0], torch.ones(1, 1, 7, 2, 2))
    assert maps.raw is None and maps.depth.shape == (1, 1, 7, 2, 2)


def test_chunking_does_not_change_results(head, io, traced):
    maps, trace = traced
    trace1 = DecoderTrace()
    chunked = _run(head, io, return_raw=True, trace=trace1, frames_chunk_size=1)
    # Only float reassociation differs (convolution algorithms depend on the batch size).
    for attr in ATTRS:
        assert torch.allclose(getattr(chunked, attr), getattr(maps, attr), atol=2e-5)
        assert torch.allclose(getattr(chunked.raw, attr), getattr(maps.raw, attr), atol=2e-5)
    assert torch.allclose(trace1.tex_out, trace.tex_out, atol=2e-5)
    assert [t.shape for t in trace1.refinenet] == [t.shape for t in trace.refinenet]


def test_tokens_as_layer_mapping(head, io, traced):
    """The aggregator may return only the needed layers, keyed by layer index."""
    maps, _ = traced
    tokens = {i: io[f"geo_tokens_{i}"] for i in range(4)}
    sem = [io[f"sem_feature_{i}"] for i in range(4)]
    with torch.no_grad():
        got = head(tokens, io["source_images"], 5, sem, frames_chunk_size=1)
    assert torch.allclose(got.depth, maps.depth, atol=2e-5)
    del tokens[2]
    with pytest.raises(KeyError):
        head(tokens, io["source_images"], 5, sem)


def test_residual_unit_skip_adds_input_not_its_relu(head, io, monkeypatch):
    """The fixture discriminates the VGGT in-place-ReLU quirk: with a relu(x) skip it must fail."""

    def relu_skip(self, x):
        return self.conv_block(x) + torch.relu(x)

    monkeypatch.setattr(dpt_blocks.ResidualConvUnit, "forward", relu_skip)
    maps = _run(head, io, return_raw=True)
    assert not torch.allclose(maps.raw.depth, io["raw_depth"], atol=ATOL, rtol=RTOL)


def test_channels_last_and_bfloat16(head, io):
    """Memory format does not change the numerics; bfloat16 stays within about 1% (L2, relative)."""
    model = GaussianHead(GaussianHeadConfig.fixture_small()).eval()
    model.load_state_dict(head.state_dict())
    model.to(memory_format=torch.channels_last)
    maps = _run(model, io, return_raw=True)
    for attr in ATTRS:
        _close(f"raw_{attr} (channels_last)", getattr(maps.raw, attr), io[f"raw_{attr}"])
    model.to(torch.bfloat16)
    maps = _run(model, io, return_raw=True)
    for attr in ATTRS:
        got, want = getattr(maps.raw, attr), io[f"raw_{attr}"]
        assert got.dtype == torch.float32
        assert ((got - want).norm() / want.norm()).item() < 2e-2, attr


def test_without_texture_encoder(io):
    cfg = GaussianHeadConfig(**{**GaussianHeadConfig.fixture_small().__dict__, "with_tex_encoder": False})
    model = GaussianHead(cfg).eval()
    assert not any(k.startswith("tex_encoder.") for k in model.state_dict())
    trace = DecoderTrace()
    maps = _run(model, io, trace=trace)
    assert trace.tex_out is None and trace.proj_out.shape == (1, 2, 80, 56, 98)
    assert maps.color.shape == (1, 2, 7, 3, 56, 98) and torch.isfinite(maps.depth).all()


def test_input_validation(head, io):
    tokens = [io[f"geo_tokens_{i}"] for i in range(4)]
    sem = [io[f"sem_feature_{i}"] for i in range(4)]
    with pytest.raises(ValueError, match="multiple of the patch size"):
        head(tokens, io["source_images"][..., :55, :], 5, sem)
    with pytest.raises(ValueError, match="4 semantic"):
        head(tokens, io["source_images"], 5, sem[:3])
    with pytest.raises(ValueError, match="patch tokens"):
        head(tokens, io["source_images"], 4, sem)


def test_backward_reaches_every_parameter(io):
    torch.manual_seed(0)
    model = GaussianHead(GaussianHeadConfig.fixture_small())
    tokens = [io[f"geo_tokens_{i}"][:, :1] for i in range(4)]
    sem = [io[f"sem_feature_{i}"][:, :1] for i in range(4)]
    maps = model(tokens, io["source_images"][:, :1], 5, sem)
    loss = sum(getattr(maps, a).square().mean() for a in ATTRS)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing


def test_official_config_keys_shapes_and_counts():
    manifest = json.loads((FIXTURE / "keys_structsplat_full.json").read_text())
    with torch.device("meta"):
        model = GaussianHead(GaussianHeadConfig.official())
    ours = [(f"gaussian_predictor.{k}", list(v.shape)) for k, v in model.state_dict().items()]
    want = [(e["name"], e["shape"]) for e in manifest["gaussian_predictor_state_dict"]]
    assert ours == want  # names, shapes and module-tree order
    assert len(ours) == manifest["n_gaussian_predictor_tensors"] == 101
    total = sum(p.numel() for p in model.parameters())
    assert total == manifest["param_counts_per_top_level_module"]["gaussian_predictor"] == 213_492_244
    by_child = manifest["gaussian_predictor_param_counts_by_child"]
    for name, count in by_child.items():
        module = model.get_submodule(name)
        assert sum(p.numel() for p in module.parameters()) == count, name
    ctor = manifest["gaussian_predictor_constructor"]
    cfg = GaussianHeadConfig.official()
    assert cfg.dim_in == ctor["dim_in"] and cfg.features == ctor["features"]
    assert cfg.conv_features == ctor["conv_features"]
    assert list(cfg.out_channels) == ctor["out_channels_default"]
    assert list(cfg.intermediate_layer_idx) == ctor["intermediate_layer_idx_default"]
    assert list(cfg.sem_channels) == ctor["sem_channels_default"]
