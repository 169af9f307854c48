"""Write ``tests/fixtures/structsplat_variant``: a StructSplat fixture folder made by our own modules.

    .venv/bin/python tools/make_structsplat_variant_fixture.py [OUT_FOLDER]

The folder has the layout of ``tests/fixtures/structsplat_small`` (``config.json`` with
``constructors``, ``weights.safetensors`` under the official key names, ``io.safetensors``), but
another configuration, so that ``python -m structsplat.models.compat`` is tested on a folder that is not the
shipped one: 28x42 images, 3 source and 2 target views interleaved in the joint run's frame
order, a 5-layer aggregator that caches layers 0-3 (and the last, as the official Aggregator does) while the
decoder reads layers (0, 2, 3, 4), 2 Gaussians a pixel, other widths and another seed.

What it exercises in the checker:

- ``geo_tokens_{i}`` is named by the aggregator layer index ``i`` (the official output list), and
  layer 1 is cached but read by no head;
- ``NAME_crop_v{view}_r{first}to{last}`` crops of rank-6 maps (``[B, S, G, C, H, W]``: raw and
  activated Gaussian maps) and of rank-5 decoder maps, on other views and rows (the last rows too).

The stored outputs come from a float64 run of the float32 weights, stored as float32: the checker's
float32 run agrees within the fixture tolerance without being the same computation. This is not a
check against the official code (``structsplat_small`` is); it checks that the checker reads any
folder of the format. Nothing here is downloaded and no official code is used.
"""

from __future__ import annotations

import copy
import json
import math
import platform
import sys
from pathlib import Path

import safetensors
import torch
from safetensors.torch import save_file

from structsplat.models.compat import structsplat_config_from_fixture, structsplat_outputs
from structsplat.models.structsplat import StructSplat

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "fixtures" / "structsplat_small"
OUT = ROOT / "tests" / "fixtures" / "structsplat_variant"

SEED = 23
H, W = 28, 42
S_SRC, S_TAR = 3, 2
#: frame order of the joint run: src0, tar1, src1, tar0, src2 (input order is sources then targets).
#: src0 stays first (the reference slot) in both runs; with random weights the camera head tells the
#: views apart mostly by that slot, and a joint run whose sources all sit in the other slot makes the
#: scale fit of the alignment ill-conditioned (float32 and float64 then disagree by far more than 1e-4).
SORTING_IDX = [[0, 4, 1, 3, 2]]
CACHED_LAYERS = [0, 1, 2, 3]  # plus the last layer (4), which the official Aggregator always returns
DECODER_LAYERS = [0, 2, 3, 4]
#: rank-6 maps [B, S, G, C, H, W] and rank-5 decoder maps [B, S, C, H, W] stored as crops only
CROPS = {
    "raw_color": (2, 25, 27), "raw_scale": (0, 10, 12), "raw_rotation": (1, 0, 2),
    "act_color": (1, 26, 27), "act_scale": (2, 0, 0), "act_rotation_cam_wxyz": (0, 13, 15),
    "act_depth": (2, 20, 27),
    "decoder_out": (2, 26, 27), "tex_out": (0, 0, 1), "proj_out": (1, 14, 14),
}
#: FoV rows of the pose branch bias: cameras with fields of view near 1 rad
POSE_BIAS = [0.02, -0.03, 0.05, 0.02, -0.015, 0.01, 0.25, 0.24, 0.34]


def constructors() -> dict:
    """The small fixture's constructor arguments with this folder's changes."""
    c = copy.deepcopy(json.loads((SMALL / "config.json").read_text())["constructors"])
    c.update(H=H, W=W, B=1, S_src=S_SRC, S_tar=S_TAR)
    c["aggregator"].update(embed_dim=16, depth=5, cached_layer_indices=CACHED_LAYERS)
    c["patch_embed"].update(embed_dim=16, depth=1, img_size=224)
    c["camera_head"].update(dim_in=32, trunk_depth=1, num_heads=2)
    c["dinov3"].update(hidden_sizes=[8, 16, 24, 32], depths=[1, 1, 1, 1])
    c["gaussian_predictor"].update(dim_in=32, features=4, out_channels=[4, 4, 8, 8],
                                   intermediate_layer_idx=DECODER_LAYERS, sem_channels=[8, 16, 24, 32],
                                   gaussians_per_pixel=2)
    return c


def perturb(model: StructSplat, g: torch.Generator) -> None:
    """Non-degenerate random weights (the small fixture's recipe, on our module names)."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            flat = p.flatten()
            constant = bool((flat == flat[0]).all())
            if name.endswith("gamma"):  # LayerScale and the ConvNeXt layer scale
                p.copy_(0.2 + 0.6 * torch.rand(p.shape, generator=g))
            elif name.endswith(("camera_token", "register_token")):
                p.copy_(0.5 * torch.randn(p.shape, generator=g))
            elif constant and float(flat[0]) == 1.0:  # LayerNorm weights
                p.copy_(1 + 0.1 * torch.randn(p.shape, generator=g))
            elif constant and float(flat[0]) == 0.0:  # biases, empty pose tokens
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
        fc2 = model.camera_head.pose_branch.fc2
        fc2.weight.mul_(0.3)
        fc2.bias.copy_(torch.tensor(POSE_BIAS) + 0.01 * torch.randn(9, generator=g))


def images(views: int, first: int) -> torch.Tensor:
    """Smooth per-view RGB patterns in [0, 1], float32 [1, views, 3, H, W] (view ``first`` onwards)."""
    y = torch.arange(H, dtype=torch.float64)[:, None] / H
    x = torch.arange(W, dtype=torch.float64)[None, :] / W
    out = []
    for s in range(first, first + views):
        out.append(torch.stack([
            0.5 + 0.35 * torch.sin(2 * math.pi * ((1 + 0.7 * s + 0.4 * c) * x + (0.5 + 0.9 * s) * y) + 1.3 * c + 0.8 * s)
            + 0.15 * torch.cos(2 * math.pi * (3 * x * y + 0.3 * s)) for c in range(3)]).clamp(0, 1))
    return torch.stack(out)[None].float()


def official_names(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Our state dict under the official GaussianWrapper key names (transformers 5.0 DINOv3 naming)."""
    out = {}
    for k, v in state.items():
        for ours, official in (("aggregator.", "geo_encoder."), ("camera_head.", "camera_decoder.")):
            if k.startswith(ours):
                k = official + k[len(ours):]
        k = k.replace("sem_encoder.extractor.model.stages.", "sem_encoder.extractor.stages.")
        out[k] = v.detach().contiguous()
    return out


def generate(out: Path) -> dict:
    torch.set_num_threads(1)
    c = constructors()
    config = {"constructors": c, "official_cfg_values_used": {"gs_setting.scale_modifier": 0.005}}
    torch.manual_seed(SEED)
    model = StructSplat(structsplat_config_from_fixture(config)).eval()
    perturb(model, torch.Generator().manual_seed(SEED + 1))
    weights = official_names(model.state_dict())

    src, tar = images(S_SRC, 0), images(S_TAR, S_SRC)
    inputs = {"input_images": torch.cat([src, tar], 1), "input_sorting_idx": torch.tensor(SORTING_IDX),
              "source_images": src, "target_images": tar}

    model.double()
    inputs64 = {k: v.double() if v.is_floating_point() else v for k, v in inputs.items()}
    ref = structsplat_outputs(model, inputs64)
    # geo_tokens_{i}: entry i of the official output list, every cached layer and the last one
    ref = {k: v for k, v in ref.items() if not k.startswith("geo_tokens_")}
    model.aggregator.output_layers = tuple(sorted({*CACHED_LAYERS, c["aggregator"]["depth"] - 1}))
    with torch.no_grad():
        tokens = model.aggregator(inputs64["source_images"]).tokens
    ref.update({f"geo_tokens_{i}": t for i, t in tokens.items()})
    for name, (view, first, last) in CROPS.items():
        full = ref.pop(name)
        ref[f"{name}_crop_v{view}_r{first}to{last}"] = full[:, view, ..., first:last + 1, :]

    io = {k: v.float().contiguous().clone() for k, v in ref.items()}
    io.update({k: v.contiguous() for k, v in inputs.items()})
    out.mkdir(parents=True, exist_ok=True)
    save_file(weights, str(out / "weights.safetensors"))
    save_file(io, str(out / "io.safetensors"))

    counts = {top: sum(v.numel() for k, v in weights.items() if k.startswith(top + "."))
              for top in ("geo_encoder", "camera_decoder", "gaussian_predictor", "sem_encoder")}
    counts["total"] = sum(counts.values())
    meta = {
        "what": "Fixture of our own StructSplat modules in a configuration other than structsplat_small "
                "(random weights, float64 reference stored as float32, CPU); tests the fixture checker "
                "on any folder of the format. Not an official output.",
        "generator": "tools/make_structsplat_variant_fixture.py",
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "safetensors": safetensors.__version__},
        "seed": SEED,
        "construction": [
            f"torch.manual_seed({SEED}); StructSplat(structsplat_config_from_fixture(config)).eval()",
            f"perturbation (torch.Generator seed {SEED + 1}): every '*gamma' = 0.2+0.6*U; camera_token and "
            "register_token = 0.5*N; every other all-one parameter = 1+0.1*N; every other all-zero "
            "parameter = 0.05*N; camera_head.pose_branch.fc2.weight *= 0.3 and its bias = "
            f"{POSE_BIAS} + 0.01*N",
            "weights saved under the official key names (geo_encoder, camera_decoder, gaussian_predictor, "
            "sem_encoder.extractor.stages); every value is in weights.safetensors",
        ],
        "constructors": c,
        "official_cfg_values_used": config["official_cfg_values_used"],
        "inputs": {"B": 1, "S_src": S_SRC, "S_tar": S_TAR, "H": H, "W": W,
                   "layout": "[src0, src1, src2, tar0, tar1]", "sorting_idx": SORTING_IDX,
                   "images": "view s (sources 0-2, then targets 3-4), channel c, x = col/W, y = row/H: "
                             "clamp(0.5 + 0.35 sin(2pi((1 + 0.7s + 0.4c)x + (0.5 + 0.9s)y) + 1.3c + 0.8s) "
                             "+ 0.15 cos(2pi(3xy + 0.3s)), 0, 1) in float64, then float32 (the stored "
                             "tensors are authoritative)"},
        "calls": ["the model in float64 on the float32 inputs: structsplat.models.compat.structsplat_outputs "
                  "(sources forward, two-stream target cameras on the sorted joint run)",
                  f"geo_tokens_i: aggregator layers {CACHED_LAYERS} + last, named by layer index",
                  "crops: NAME_crop_v{view}_r{first}to{last} = NAME[:, view, ..., first:last+1, :]",
                  "all outputs cast to float32"],
        "cached_layers_returned": sorted(tokens),
        "io_tensors": {k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")}
                       for k, v in sorted(io.items())},
        "param_counts_small": counts,
    }
    (out / "config.json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else OUT
    meta = generate(out)
    sizes = {p.name: p.stat().st_size for p in sorted(out.iterdir())}
    print(f"wrote {out}: {len(meta['io_tensors'])} io tensors, {meta['param_counts_small']['total']} parameters, "
          f"{sum(sizes.values())} bytes {sizes}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
