"""The fixture checker works on any folder in the fixture format, not only the shipped one.

``tests/fixtures/structsplat_variant`` (written by ``tools/make_structsplat_variant_fixture.py``) is such a
folder, committed: 28x42, 3 sources and 2 targets, a 5-layer aggregator caching more layers than the
decoder reads (stored as ``geo_tokens_{layer index}``), decoder layers (0, 2, 3, 4), 2 Gaussians a pixel,
and crops of rank-6 Gaussian maps on other views and rows.

Another folder is generated here with another size (70x126), 3 sources and 2 targets in an interleaved frame
order, another aggregator depth and other decoder layers, and other random weights saved under the
official key names (transformers-5.0 DINOv3 naming). Its stored outputs come from a float64 run of the
same weights, so the float32 check must agree within the fixture tolerance without being the same
computation.
"""

import copy
import json
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from structsplat.models.compat import (
    _INPUTS,
    check_fixture_with_bounds,
    main,
    structsplat_config_from_fixture,
    structsplat_outputs,
)
from structsplat.models.structsplat import StructSplat
from structsplat.weights.loading import load_into
from structsplat.weights.remap import remap_structsplat_official

SMALL = Path(__file__).parents[1] / "fixtures" / "structsplat_small"
VARIANT = Path(__file__).parents[1] / "fixtures" / "structsplat_variant"


def _official_names(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in state.items():
        k = k.replace("aggregator.", "geo_encoder.", 1) if k.startswith("aggregator.") else k
        k = k.replace("camera_head.", "camera_decoder.", 1) if k.startswith("camera_head.") else k
        k = k.replace("sem_encoder.extractor.model.stages.", "sem_encoder.extractor.stages.")
        out[k] = v.contiguous()
    return out


def test_generated_folder_with_other_size_views_order_and_layers(tmp_path):
    config = json.loads((SMALL / "config.json").read_text())
    variant = copy.deepcopy(config)
    c = variant["constructors"]
    c.update({"H": 70, "W": 126, "S_src": 3, "S_tar": 2})
    c["aggregator"]["depth"] = 5
    c["gaussian_predictor"]["intermediate_layer_idx"] = [1, 2, 3, 4]
    folder = tmp_path / "variant"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(variant))
    for name in ("README.md", "LICENSE-VGGT.txt", "LICENSE-StructSplat.txt"):
        shutil.copy(SMALL / name, folder / name)

    torch.manual_seed(7)
    model = StructSplat(structsplat_config_from_fixture(variant)).eval()
    with torch.no_grad():  # non-degenerate weights: perturb every parameter a little
        g = torch.Generator().manual_seed(8)
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
        fc2 = model.camera_head.pose_branch.fc2  # sane cameras: fields of view near 1 rad, as the fixture
        fc2.weight.mul_(0.3)
        fc2.bias.copy_(torch.tensor([0.02, -0.03, 0.05, 0.02, -0.015, 0.01, 0.25, 1.0, 1.1]))
    save_file(_official_names(model.state_dict()), str(folder / "weights.safetensors"))

    g = torch.Generator().manual_seed(9)
    src = torch.rand(1, 3, 3, 70, 126, generator=g)
    tar = torch.rand(1, 2, 3, 70, 126, generator=g)
    order = torch.tensor([[0, 3, 1, 4, 2]])  # src0, tar0, src1, tar1, src2
    inputs = {"source_images": src, "target_images": tar, "input_sorting_idx": order,
              "input_images": torch.cat([src, tar], 1)}
    reference = structsplat_outputs(model.double(), {k: v.double() if v.is_floating_point() else v
                                                     for k, v in inputs.items()})
    stored = {k: v.float().contiguous().clone() for k, v in reference.items() if k not in ("decoder_out", "tex_out",
                                                                                   "proj_out")}
    stored["decoder_out_crop_v2_r3to5"] = reference["decoder_out"][:, 2, :, 3:6].float().contiguous().clone()
    stored["proj_out_crop_v0_r60to69"] = reference["proj_out"][:, 0, :, 60:70].float().contiguous().clone()
    stored.update(inputs)
    save_file(stored, str(folder / "io.safetensors"))

    diffs, bounds = check_fixture_with_bounds(folder)
    assert "decoder_out_crop_v2_r3to5" in diffs and "tar_pose_enc" in diffs and "gs_means_world" in diffs
    assert diffs["tar_pose_enc"] > 0  # float32 against float64: close, not the same computation
    bad = {k: (v, bounds[k]) for k, v in diffs.items() if not v <= bounds[k]}
    assert not bad
    assert reference["tar_pose_enc"].shape == (1, 2, 9) and reference["gs_means_world"].shape[1] == 3 * 7 * 70 * 126


def test_committed_variant_folder_every_stored_tensor_within_tolerance(capsys):
    stored = load_file(str(VARIANT / "io.safetensors"))
    diffs, bounds = check_fixture_with_bounds(VARIANT)
    compared = {k for k in stored if k not in _INPUTS}
    assert set(diffs) == compared  # every stored output is compared, none skipped
    # geo_tokens_{i} is aggregator layer i: layers 0-3 are cached, 4 is the last, the decoder reads 0, 2, 3, 4
    assert {k for k in diffs if k.startswith("geo_tokens_")} == {f"geo_tokens_{i}" for i in range(5)}
    six = [k for k in diffs if "_crop_" in k and k.startswith(("raw_", "act_"))]
    assert len(six) >= 6 and all(stored[k].ndim == 5 for k in six)  # rank-6 maps cropped to one view
    assert "decoder_out_crop_v2_r26to27" in diffs and "tar_pose_enc" in diffs
    bad = {k: (v, bounds[k]) for k, v in diffs.items() if not v <= bounds[k]}
    assert not bad
    assert diffs["geo_tokens_1"] > 0  # float32 against a float64 reference: close, not the same computation

    assert main([str(VARIANT)]) == 0
    out = capsys.readouterr().out
    assert f"{len(compared)} passed, 0 failed" in out


def test_variant_geo_tokens_are_named_by_layer_index():
    """Each stored geo_tokens_{i} is closest to our layer i, and no other layer is within tolerance."""
    stored = load_file(str(VARIANT / "io.safetensors"))
    config = json.loads((VARIANT / "config.json").read_text())
    model = StructSplat(structsplat_config_from_fixture(config)).eval()
    load_into(model, remap_structsplat_official(load_file(str(VARIANT / "weights.safetensors"))), "variant")
    model.aggregator.output_layers = tuple(range(5))
    with torch.no_grad():
        tokens = model.aggregator(stored["source_images"]).tokens
    for i in range(5):
        ref = stored[f"geo_tokens_{i}"]
        errors = {j: (t - ref).abs().max().item() for j, t in tokens.items()}
        assert errors[i] <= 1e-4 + 1e-4 * ref.abs().max().item()
        assert min(e for j, e in errors.items() if j != i) > 1e-2
