"""The inference fast paths reproduce the golden fixture: float32 (official tolerance) and bfloat16 (looser).

Tolerances, per tensor, against the stored official float32 outputs of ``structsplat_small``:

- float32 paths (``to_inference(torch.float32)``, a channels-last float32 head): the fixture's own
  tolerance, ``|diff| <= 1e-4 + 1e-4 * max|stored|``;
- bfloat16 (``to_inference(torch.bfloat16)``): ``max|diff| <= 3e-2 * max|stored|`` and
  ``mean|diff| <= 5e-3 * max|stored|`` for means, colours, opacities, scales and pose encodings;
  unit quaternions ``max|diff| <= 0.2``, ``mean|diff| <= 0.01`` (a quaternion built from small raw
  components turns further per rounding). Measured: about 1% (max) and 0.1% (mean) of the largest
  value, quaternions 0.08 / 0.003.
"""

import gc
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from structsplat.models.dpt_blocks import _resize_channels_last, resize_bilinear
from structsplat.models.inference import run_model
from structsplat.models.presets import create_model, save_checkpoint

SMALL = Path(__file__).parents[1] / "fixtures" / "structsplat_small"
OUTPUTS = {"means": "gs_means_world", "colors": "gs_colors", "opacities": "gs_opacities", "scales": "gs_scales",
           "quats": "gs_quats_world_wxyz", "pose_enc": "src_pose_enc"}


@pytest.fixture(scope="module")
def io():
    return load_file(str(SMALL / "io.safetensors"))


def _model():
    return create_model("structsplat-small", weights=SMALL / "weights.safetensors").model


def _outputs(model, io) -> dict[str, torch.Tensor]:
    with torch.inference_mode():
        pred = model(io["source_images"], return_maps=True)
    out = {OUTPUTS[k]: getattr(pred, k) for k in OUTPUTS}
    out["raw_depth"], out["raw_color"] = pred.maps.raw.depth, pred.maps.raw.color
    return out


def _assert_fixture_tolerance(ours: dict[str, torch.Tensor], io) -> None:
    for name, mine in ours.items():
        ref = io[name].double()
        diff = (mine.double() - ref).abs().max().item()
        assert diff <= 1e-4 + 1e-4 * ref.abs().max().item(), (name, diff)


def test_float32_inference_is_the_official_path(io):
    model = _model().to_inference(torch.float32)
    assert all(p.dtype == torch.float32 and not p.requires_grad for p in model.parameters())
    _assert_fixture_tolerance(_outputs(model, io), io)


def test_channels_last_float32_head(io):
    model = _model().to_inference(torch.float32)
    model.gaussian_predictor.to(memory_format=torch.channels_last)
    _assert_fixture_tolerance(_outputs(model, io), io)


def test_bfloat16_inference_within_documented_tolerance(io):
    model = _model().to_inference(torch.bfloat16)
    assert model.aggregator.camera_token.dtype == torch.bfloat16
    assert next(model.sem_encoder.extractor.parameters()).dtype == torch.bfloat16
    w = model.gaussian_predictor.tex_encoder.output_res_conv_block.conv_block[1].weight
    assert w.dtype == torch.bfloat16 and w.is_contiguous(memory_format=torch.channels_last)
    assert all(p.dtype == torch.float32 for p in model.camera_head.parameters())
    assert model.aggregator._resnet_mean.dtype == torch.float32 and model.sem_encoder.std.dtype == torch.float32
    ours = _outputs(model, io)
    for name, mine in ours.items():
        assert mine.dtype == torch.float32, name
        ref = io[name]
        diff = (mine - ref).abs()
        if name == "gs_quats_world_wxyz":
            assert diff.max() <= 0.2 and diff.mean() <= 0.01, name
        elif not name.startswith("raw_"):
            scale = ref.abs().max()
            assert diff.max() <= 3e-2 * scale and diff.mean() <= 5e-3 * scale, (name, diff.max() / scale)
    # and the bfloat16 path is really different from float32 (the tolerance above is not vacuous)
    assert (ours["gs_means_world"] - io["gs_means_world"]).abs().max() > 1e-4


def test_back_to_float32_warns():
    model = _model().to_inference(torch.bfloat16)
    with pytest.warns(UserWarning, match="bfloat16-rounded"):
        model.to_inference(torch.float32)
    with pytest.raises(ValueError):
        model.to_inference(torch.float16)


@pytest.mark.parametrize(("src", "dst"), [((17, 29), (30, 52)), ((21, 37), (11, 19)), ((10, 17), (11, 19)),
                                          ((5, 3), (5, 9))])
def test_channels_last_resize_uses_the_antialias_weights(src, dst):
    torch.manual_seed(0)
    x = torch.randn(2, 7, *src, dtype=torch.float64)
    ref = F.interpolate(x, size=dst, mode="bilinear", align_corners=True, antialias=True)
    ours = _resize_channels_last(x.contiguous(memory_format=torch.channels_last), dst)
    assert ours.is_contiguous(memory_format=torch.channels_last)
    assert torch.allclose(ours, ref, rtol=0, atol=1e-12)
    # bfloat16 channels-last maps are resized in float32 and rounded once
    xb = x.bfloat16().contiguous(memory_format=torch.channels_last)
    got = resize_bilinear(xb, dst)
    assert got.dtype == torch.bfloat16 and got.is_contiguous(memory_format=torch.channels_last)
    exact = F.interpolate(xb.double().contiguous(), size=dst, mode="bilinear", align_corners=True, antialias=True)
    assert torch.allclose(got.double(), exact, rtol=2 ** -8, atol=1e-6)


def test_run_model_bf16_casts_through_to_inference(io):
    model = _model()
    pred = run_model(model, io["source_images"][0], torch.device("cpu"), torch.bfloat16, 2)
    assert model.aggregator.camera_token.dtype == torch.bfloat16
    assert model.camera_head.embed_pose.weight.dtype == torch.float32
    assert pred.means.dtype == torch.float32
    ref = io["gs_means_world"]
    assert (pred.means - ref).abs().max() <= 3e-2 * ref.abs().max()


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc/self/maps")
def test_bfloat16_cast_releases_the_memory_mapped_checkpoint(tmp_path):
    """After the cast, no float32 tensor keeps the loaded checkpoint mapped (weights once in memory)."""
    save_checkpoint(_model(), tmp_path / "ckpt")
    weights = str((tmp_path / "ckpt" / "model.safetensors").resolve())
    model = create_model(tmp_path / "ckpt").model
    assert weights in Path("/proc/self/maps").read_text()
    model.to_inference(torch.bfloat16)
    gc.collect()
    assert weights not in Path("/proc/self/maps").read_text()
