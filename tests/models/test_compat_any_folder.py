"""The fixture checker works on any folder in the fixture format, not only the shipped one.

A folder is generated here with another size (70x126), 3 sources and 2 targets in an interleaved frame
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
from safetensors.torch import save_file

from structsplat.compat import check_fixture_with_bounds, structsplat_config_from_fixture, structsplat_outputs
from structsplat.models.structsplat import StructSplat

SMALL = Path(__file__).parents[1] / "fixtures" / "structsplat_small"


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
