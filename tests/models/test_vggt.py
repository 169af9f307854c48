"""Golden tests of the VGGT aggregator and camera head against the official ``vggt_small`` fixture.

The fixture (tests/fixtures/vggt_small, README there) holds random weights and the outputs of the
official code for two float32 cases and one float64 rerun. Tolerances are the README's suggestions
for a float32 re-implementation; float64 reproduces the official float32 islands (position-embedding
interpolation, RoPE angles, float32 normalisation constants), so it is held to 1e-9.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from structsplat.models.aggregator import Aggregator, AggregatorConfig, AggregatorOutput
from structsplat.models.camera_head import CameraHead, CameraHeadConfig

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "vggt_small"
ATOL_TOKENS = 5e-5
ATOL_POSE = 1e-5
ATOL_F64 = 1e-9


def _sub_state_dict(weights: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in weights.items() if k.startswith(prefix)}


def _load_strict(module: torch.nn.Module, weights: dict[str, torch.Tensor], prefix: str) -> None:
    sub = _sub_state_dict(weights, prefix)
    ours = set(module.state_dict())
    assert not ours - set(sub), f"missing from the fixture: {sorted(ours - set(sub))}"
    assert not set(sub) - ours, f"unexpected in the fixture: {sorted(set(sub) - ours)}"
    module.load_state_dict(sub, strict=True)


@pytest.fixture(scope="module")
def models() -> tuple[Aggregator, CameraHead]:
    weights = load_file(FIXTURE / "weights.safetensors")
    agg = Aggregator.from_config(AggregatorConfig.vggt_small_fixture()).eval()
    head = CameraHead.from_config(CameraHeadConfig.vggt_small_fixture()).eval()
    _load_strict(agg, weights, "aggregator.")
    _load_strict(head, weights, "camera_head.")
    return agg, head


@pytest.fixture(scope="module")
def main_io() -> dict[str, torch.Tensor]:
    return load_file(FIXTURE / "io.safetensors")


def _run(agg: Aggregator, head: CameraHead, images: torch.Tensor):
    with torch.no_grad():
        out = agg(images)
        cam = head(out.last)
        patch_tokens = agg.patch_embed(agg.normalize(images).flatten(0, 1))
    return out, cam, patch_tokens


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    assert a.dtype == b.dtype, (a.dtype, b.dtype)
    return (a - b).abs().max().item()


@pytest.mark.parametrize("case", ["io", "io_rect"])
def test_float32_matches_official(models, case: str) -> None:
    agg, head = models
    io = load_file(FIXTURE / f"{case}.safetensors")
    images = io["images"]
    out, cam, patch_tokens = _run(agg, head, images)

    assert isinstance(out, AggregatorOutput)
    assert out.patch_start_idx == int(io["patch_start_idx"]) == 5
    grid = (images.shape[-2] // 14, images.shape[-1] // 14)
    assert out.patch_grid == grid
    assert sorted(out.tokens) == [0, 1, 2, 3]
    tokens = torch.stack([out.tokens[i] for i in range(4)])
    assert _max_diff(tokens, io["aggregated_tokens"]) <= ATOL_TOKENS
    assert _max_diff(patch_tokens, io["patch_tokens"]) <= ATOL_TOKENS
    pos = agg.patch_embed.interpolate_pos_embed(*grid)
    assert _max_diff(pos, io["dinov2_pos_embed_interp"]) <= ATOL_TOKENS

    assert len(cam.pose_enc_list) == 4
    assert _max_diff(torch.stack(cam.pose_enc_list), io["pose_enc_list"]) <= ATOL_POSE
    assert _max_diff(cam.pose_enc, io["pose_enc"]) <= ATOL_POSE


def test_float64_matches_official(models, main_io) -> None:
    agg, head = models
    ref = load_file(FIXTURE / "io_float64.safetensors")
    agg64 = Aggregator.from_config(AggregatorConfig.vggt_small_fixture()).eval()
    head64 = CameraHead.from_config(CameraHeadConfig.vggt_small_fixture()).eval()
    agg64.load_state_dict(agg.state_dict())
    head64.load_state_dict(head.state_dict())
    agg64.double()
    head64.double()
    out, cam, patch_tokens = _run(agg64, head64, main_io["images"].double())

    tokens = torch.stack([out.tokens[i] for i in range(4)])
    assert tokens.dtype == torch.float64
    assert _max_diff(tokens, ref["aggregated_tokens"]) <= ATOL_F64
    assert _max_diff(patch_tokens, ref["patch_tokens"]) <= ATOL_F64
    assert _max_diff(torch.stack(cam.pose_enc_list), ref["pose_enc_list"]) <= ATOL_F64
    assert _max_diff(cam.pose_enc, ref["pose_enc"]) <= ATOL_F64


def test_cameras_from_pose_encoding_match_official(models, main_io) -> None:
    from structsplat.geometry.pose_encoding import pose_encoding_to_cameras

    agg, head = models
    images = main_io["images"]
    _, cam, _ = _run(agg, head, images)
    extrinsics, intrinsics = pose_encoding_to_cameras(cam.pose_enc, images.shape[-2], images.shape[-1])
    assert extrinsics.shape == (1, 2, 3, 4) and intrinsics.shape == (1, 2, 3, 3)
    torch.testing.assert_close(extrinsics, main_io["extrinsic"], atol=1e-5, rtol=0)
    torch.testing.assert_close(intrinsics, main_io["intrinsic"], atol=1e-4, rtol=1e-5)


def test_output_layers_keep_only_requested_and_last(models, main_io) -> None:
    agg, _ = models
    sparse_only_1 = Aggregator(
        embed_dim=96,
        depth=4,
        num_heads=4,
        patch_embed=AggregatorConfig.vggt_small_fixture().patch_embed,
        output_layers=(1,),
    ).eval()
    sparse_only_1.load_state_dict(agg.state_dict())
    assert sparse_only_1.output_layers == (1, 3)
    images = main_io["images"][0]  # [S, 3, H, W]: batch dimension added inside
    with torch.no_grad():
        out = sparse_only_1(images)
    assert sorted(out.tokens) == [1, 3]
    ref = main_io["aggregated_tokens"]
    assert _max_diff(out.tokens[1], ref[1]) <= ATOL_TOKENS
    assert _max_diff(out.last, ref[3]) <= ATOL_TOKENS
    with pytest.raises(ValueError, match="out of range"):
        Aggregator.from_config(AggregatorConfig(output_layers=(24,)))


def test_camera_head_feeds_back_raw_accumulated_pose(models, main_io) -> None:
    """The fixture's FoVs are positive, so it cannot tell raw from activated feedback; this can."""
    agg, head = models
    head2 = CameraHead.from_config(CameraHeadConfig.vggt_small_fixture()).eval()
    head2.load_state_dict(head.state_dict())
    with torch.no_grad():
        head2.pose_branch.fc2.bias[7:9] -= 20.0  # raw FoV deltas become strongly negative
        tokens = agg(main_io["images"]).last
    seen: list[torch.Tensor] = []
    head2.embed_pose.register_forward_hook(lambda mod, args, out: seen.append(args[0].clone()))
    with torch.no_grad():
        cam = head2(tokens)
    assert len(seen) == 4
    raw_prev = seen[1:]  # the inputs of iterations 2..4 are the raw estimates of iterations 1..3
    for raw, activated in zip(raw_prev, cam.pose_enc_list[:3], strict=True):
        assert (raw[..., 7:] < 0).all()
        assert torch.equal(F.relu(raw[..., 7:]), activated[..., 7:])
        assert torch.equal(raw[..., :7], activated[..., :7])


def test_camera_head_runs_in_float32_under_bf16_autocast(models, main_io) -> None:
    agg, head = models
    images = main_io["images"]
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = agg(images)
        tokens_bf16 = out.last.to(torch.bfloat16)
        cam = head(tokens_bf16)
    with torch.no_grad():
        cam_fp32 = head(tokens_bf16.float())
    # The head ignores the autocast region: identical to a plain float32 run on the same tokens.
    for a, b in zip(cam.pose_enc_list, cam_fp32.pose_enc_list, strict=True):
        assert a.dtype == torch.float32
        assert torch.equal(a, b)
    # bf16 matmuls in the aggregator are coarse; this only guards against gross errors.
    assert _max_diff(cam.pose_enc, main_io["pose_enc"]) < 0.02


def test_full_size_names_shapes_and_counts_on_meta() -> None:
    manifest = json.loads((FIXTURE / "keys_vggt_1b.json").read_text())
    with torch.device("meta"):
        agg = Aggregator.from_config(AggregatorConfig.vggt_1b())
        head = CameraHead.from_config(CameraHeadConfig.vggt_1b())
    assert agg.camera_token.is_meta
    ours = [("aggregator." + n, list(p.shape)) for n, p in agg.named_parameters()]
    ours += [("camera_head." + n, list(p.shape)) for n, p in head.named_parameters()]
    ref = [(n, s) for n, s in manifest["parameters"] if n.startswith(("aggregator.", "camera_head."))]
    assert ours == ref  # same names, shapes and order
    state_keys = ["aggregator." + k for k in agg.state_dict()] + [
        "camera_head." + k for k in head.state_dict()
    ]
    assert state_keys == [n for n, _ in ref]  # no persistent buffers
    assert sum(p.numel() for p in agg.parameters()) == 909_112_320
    assert sum(p.numel() for p in head.parameters()) == 216_174_610
    assert manifest["parameters_per_top_level_child"]["aggregator"] == 909_112_320
    buffers = {"aggregator." + n: list(b.shape) for n, b in agg.named_buffers()}
    assert buffers == dict(manifest["non_persistent_buffers"])


def test_rejects_bad_image_shapes(models) -> None:
    agg, _ = models
    with pytest.raises(ValueError, match="multiple of the patch size"):
        agg(torch.rand(1, 2, 3, 112, 100))
    with pytest.raises(ValueError, match=r"\[B, S, 3, H, W\]"):
        agg(torch.rand(1, 2, 4, 112, 112))
