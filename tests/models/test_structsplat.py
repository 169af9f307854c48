"""The composed model: golden parity, full-size layout, leakage, presets and checkpoints."""

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from structsplat.errors import CheckpointError
from structsplat.models.compat import check_fixture_with_bounds, main
from structsplat.models.presets import (
    check_official_layout,
    create_model,
    expected_shapes,
    list_presets,
    save_checkpoint,
)
from structsplat.models.structsplat import StructSplat, StructSplatConfig

FIXTURES = Path(__file__).parents[1] / "fixtures"
SMALL = FIXTURES / "structsplat_small"
VGGT = FIXTURES / "vggt_small"
BUNDLED = Path(__file__).parents[2] / "structsplat" / "weights" / "bundled"


@pytest.fixture(scope="module")
def small_model():
    return create_model("structsplat-small", weights=SMALL / "weights.safetensors").model


@pytest.fixture(scope="module")
def io():
    return load_file(str(SMALL / "io.safetensors"))


@pytest.mark.parametrize("folder", [SMALL, VGGT], ids=["structsplat_small", "vggt_small"])
def test_every_stored_output_within_tolerance(folder):
    diffs, bounds = check_fixture_with_bounds(folder)
    assert len(diffs) >= (58 if folder == SMALL else 18)
    bad = {k: (v, bounds[k]) for k, v in diffs.items() if not v <= bounds[k]}
    assert not bad


def test_compat_cli_passes_and_fails(tmp_path, capsys):
    assert main([str(SMALL)]) == 0
    out = capsys.readouterr().out
    assert "gs_means_world" in out and out.strip().endswith("58 passed, 0 failed")
    broken = tmp_path / "broken"
    shutil.copytree(SMALL, broken)
    weights = load_file(str(broken / "weights.safetensors"))
    weights["gaussian_predictor.output_convs.0.bias"] = weights["gaussian_predictor.output_convs.0.bias"] + 0.01
    save_file(weights, str(broken / "weights.safetensors"))
    assert main([str(broken)]) == 1
    out = capsys.readouterr().out
    assert "raw_depth" in out and "FAIL" in out
    assert main([str(tmp_path / "nowhere")]) == 2


def test_official_preset_matches_the_checkpoint_manifests_without_allocating():
    assert check_official_layout() == []
    with torch.device("meta"):
        model = StructSplat(StructSplatConfig())
    total = sum(p.numel() for p in model.parameters())
    assert abs(total - 1.535e9) <= 0.005 * 1.535e9
    assert total == 1_535_006_438
    parts = {name: sum(p.numel() for p in child.parameters()) for name, child in model.named_children()}
    assert parts == {"aggregator": 909_112_320, "camera_head": 216_174_610, "sem_encoder": 196_227_264,
                     "gaussian_predictor": 213_492_244}


def test_sources_only_gaussians_do_not_depend_on_targets(small_model, io):
    src, tar = io["source_images"], io["target_images"]
    with torch.no_grad():
        pred = small_model(src)
        cams_a = small_model.predict_target_cameras(src, tar, frame_order=io["input_sorting_idx"],
                                                    source_pose_enc=pred.pose_enc)
        other = torch.rand(tar.shape, generator=torch.Generator().manual_seed(3))
        pred_b = small_model(src)
        cams_b = small_model.predict_target_cameras(src, other, frame_order=io["input_sorting_idx"])
    for name in ("means", "quats", "scales", "opacities", "colors", "extrinsics", "intrinsics"):
        assert torch.equal(getattr(pred, name), getattr(pred_b, name)), name
    # the targets did change what the joint run saw, so their cameras differ
    assert not torch.allclose(cams_a.extrinsics, cams_b.extrinsics)
    torch.testing.assert_close(cams_a.pose_enc, io["tar_pose_enc"], atol=1e-4, rtol=1e-4)  # fixture tolerance


def test_alignment_needs_two_sources(small_model, io):
    with pytest.raises(ValueError, match="at least 2 source views"):
        small_model.predict_target_cameras(io["source_images"][:, :1], io["target_images"])
    with pytest.raises(ValueError, match="permutation"):
        small_model.predict_target_cameras(io["source_images"], io["target_images"], frame_order=[0, 0, 1])


def test_prediction_fields(small_model, io):
    with torch.no_grad():
        pred = small_model(io["source_images"])
    b, s, _, h, w = io["source_images"].shape
    n = s * 7 * h * w
    g = pred.gaussians(0)
    assert len(g) == n and g.means.shape == (n, 3)
    assert pred.depth.shape == (b, s, h, w) and pred.depth_opacity.shape == (b, s, h, w)
    # The first of the 7 per-pixel layers, against the stored official maps at the fixture tolerance
    # (tests/fixtures/structsplat_small/README.md: atol 1e-4, rtol 1e-4); layers 0 and 1 differ by up to 2.2.
    torch.testing.assert_close(pred.depth, io["act_depth"][:, :, 0, 0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(pred.depth_opacity, io["act_opacity"][:, :, 0, 0], atol=1e-4, rtol=1e-4)


def test_presets_checkpoint_round_trip(tmp_path, small_model, io):
    assert {"structsplat-dl3dv", "structsplat-small", "structsplat-cpu"} <= set(list_presets())
    save_checkpoint(small_model, tmp_path / "ckpt", preset="structsplat-small")
    loaded = create_model(tmp_path / "ckpt")
    with torch.no_grad():
        a = small_model(io["source_images"])
        b = loaded.model(io["source_images"])
    assert torch.equal(a.means, b.means)
    assert loaded.weights["model"].endswith("model.safetensors")


def test_weights_stay_in_memory_once(small_model):
    loaded = create_model("structsplat-small", weights=SMALL / "weights.safetensors").model
    raw = load_file(str(SMALL / "weights.safetensors"))
    assert loaded.gaussian_predictor.proj[0].weight.is_contiguous()
    # assign=True: parameters are the checkpoint tensors, not copies of freshly initialised ones
    assert not any(p.is_meta for p in loaded.parameters())
    assert torch.equal(loaded.aggregator.camera_token, raw["geo_encoder.camera_token"])


def test_bad_model_specs(tmp_path):
    with pytest.raises(CheckpointError, match="unknown model 'nope'"):
        create_model("nope")
    with pytest.raises(CheckpointError, match="has no released weights"):
        create_model("structsplat-small")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="not a structsplat checkpoint"):
        create_model(tmp_path / "empty")
    vggt_only = load_file(str(VGGT / "weights.safetensors"))
    save_file(vggt_only, str(tmp_path / "other.safetensors"))
    with pytest.raises(CheckpointError, match="other.safetensors: a VGGT checkpoint .* give it as the vggt role"):
        create_model("structsplat-small", weights=tmp_path / "other.safetensors")
    vggt_only["gaussian_predictor.extra"] = torch.zeros(1)  # not VGGT alone: the keys are compared
    save_file(vggt_only, str(tmp_path / "other.safetensors"))
    with pytest.raises(CheckpointError, match="other.safetensors: keys do not fit"):
        create_model("structsplat-small", weights=tmp_path / "other.safetensors")


def _dinov3_under_the_official_names(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The small model's DINOv3 tensors under the names of the official checkpoint file (the bundled
    manifest, made from transformers, not from our modules): each manifest name the small ConvNeXt has
    (its stages are shallower), by transformers 5.27's own rule ``stages.`` -> ``model.stages.``, plus
    the final ``layer_norm`` that the hub file carries and a backbone has not."""
    manifest = json.loads((BUNDLED / "dinov3_convnext_large_manifest.json").read_text())
    prefix = "sem_encoder.extractor."
    out, used = {}, set()
    for name, _ in manifest["tensors"]:
        if name.startswith("layer_norm."):
            width = state[prefix + "model.stages.3.layers.0.pointwise_conv2.bias"].shape[0]
            out[name] = torch.full((width,), 7.0)  # dropped on load: no module of ours holds it
        elif prefix + "model." + name in state:
            out[name] = state[prefix + "model." + name]
            used.add(prefix + "model." + name)
    assert used == {k for k in state if k.startswith(prefix)}, "our DINOv3 names that the official file lacks"
    return out


def test_official_trio_loads_from_local_files(tmp_path, small_model):
    """The three-checkpoint path, exercised with small stand-ins laid out like the official files."""
    state = small_model.state_dict()
    vggt = {k: v for k, v in state.items() if k.startswith(("aggregator.", "camera_head."))}
    vggt["depth_head.extra"] = torch.zeros(1)  # the real VGGT file carries heads we do not use
    save_file(vggt, str(tmp_path / "model.safetensors"))
    dino_dir = tmp_path / "dinov3"
    dino_dir.mkdir()
    save_file(_dinov3_under_the_official_names(state), str(dino_dir / "model.safetensors"))
    (dino_dir / "config.json").write_text("{}")
    torch.save({k: v for k, v in state.items() if k.startswith("gaussian_predictor.")}
               | {"geo_encoder.ignored": torch.zeros(1)}, tmp_path / "pytorch_model.bin")
    from structsplat.models import presets

    preset = presets.Preset("small-trio", "test", presets.PRESETS["structsplat-small"].config)
    loaded = presets._load_official_trio(preset, {"vggt": str(tmp_path / "model.safetensors"),
                                                  "dinov3": str(dino_dir),
                                                  "structsplat": str(tmp_path / "pytorch_model.bin")}, False)
    assert set(loaded.weights) == {"vggt", "dinov3", "structsplat"}
    for k, v in loaded.model.state_dict().items():
        assert torch.equal(v, state[k]), k
    assert set(expected_shapes(preset.config())) == set(state)
