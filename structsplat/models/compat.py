"""Golden-fixture checker: our modules against stored outputs of the official implementations.

``check_fixture(folder)`` rebuilds the model described by ``folder/config.json``, loads
``weights.safetensors`` strictly under the official key names (through the per-origin remap), runs
the stored inputs and returns the maximum absolute difference of every stored output. Two folder
formats are understood, as written by the fixture generators:

- a **VGGT** folder (``config.json`` with a ``model.Aggregator`` entry): aggregator tokens, patch
  tokens, pose encodings of every iteration, extrinsics and intrinsics, for every ``io*.safetensors``
  (``io_float64`` runs in float64);
- a **StructSplat** folder (``config.json`` with ``constructors``): tokens, semantic features, every
  decoder intermediate, raw and activated maps, world Gaussians, and the two-stream target
  alignment, for any number of source and target views and any frame order.

A stored tensor named ``NAME_crop_v{view}_r{first}to{last}`` is ``NAME`` at that view (axis 1, dropped)
and the inclusive row range (the second-last axis), whatever the rank of ``NAME``. ``geo_tokens_{i}`` is
entry ``i`` of the official aggregator output list, i.e. layer ``i``: the check keeps every cached layer
(``cached_layer_indices`` and the last one), not only those the heads read.
``python -m structsplat.models.compat FOLDER`` prints the table and exits 1 when a difference is above its
tolerance.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file

from structsplat.geometry.pose_encoding import camera_quats_from_pose_encoding, pose_encoding_to_cameras
from structsplat.models.aggregator import Aggregator, AggregatorConfig
from structsplat.models.camera_head import CameraHead, CameraHeadConfig
from structsplat.models.gaussian_head import GaussianHeadConfig
from structsplat.models.layers.vision_transformer import VisionTransformerConfig
from structsplat.models.structsplat import ForwardTrace, SemanticConfig, StructSplat, StructSplatConfig
from structsplat.models.texture import activate_scale
from structsplat.weights.loading import load_into
from structsplat.weights.remap import remap_structsplat_official

_CROP = re.compile(r"^(?P<name>.+)_crop_v(?P<view>\d+)_r(?P<first>\d+)to(?P<last>\d+)$")
#: inputs stored in the fixtures, never compared
_INPUTS = {"images", "input_images", "input_sorting_idx", "source_images", "target_images", "patch_start_idx"}


@dataclass(frozen=True)
class Tolerance:
    """``|ours - stored| <= atol + rtol * max|stored|`` (a per-tensor bound).

    Args:
        atol: absolute tolerance
        rtol: tolerance relative to the largest stored magnitude
    """

    atol: float
    rtol: float = 0.0

    def bound(self, ref: torch.Tensor) -> float:
        return self.atol + self.rtol * float(ref.abs().max()) if ref.numel() else self.atol


def _vit_config(d: dict) -> VisionTransformerConfig:
    return VisionTransformerConfig(
        img_size=d["img_size"], patch_size=d["patch_size"], embed_dim=d["embed_dim"], depth=d["depth"],
        num_heads=d["num_heads"], mlp_ratio=float(d["mlp_ratio"]), num_register_tokens=d["num_register_tokens"],
        init_values=d["init_values"], interpolate_antialias=d["interpolate_antialias"],
        interpolate_offset=d["interpolate_offset"])


def _aggregator_config(d: dict, vit: dict, layers: tuple[int, ...]) -> AggregatorConfig:
    return AggregatorConfig(
        embed_dim=d["embed_dim"], depth=d["depth"], num_heads=d["num_heads"], mlp_ratio=float(d["mlp_ratio"]),
        num_register_tokens=d["num_register_tokens"], qk_norm=d["qk_norm"], rope_freq=float(d["rope_freq"]),
        init_values=d["init_values"], patch_embed=_vit_config(vit), output_layers=layers)


def _camera_head_config(d: dict, iterations: int = 4) -> CameraHeadConfig:
    return CameraHeadConfig(dim_in=d["dim_in"], trunk_depth=d["trunk_depth"], num_heads=d["num_heads"],
                            mlp_ratio=float(d["mlp_ratio"]), init_values=d["init_values"],
                            num_iterations=iterations, trans_act=d["trans_act"], quat_act=d["quat_act"],
                            fov_act=d["fl_act"])


def structsplat_config_from_fixture(config: dict) -> StructSplatConfig:
    """The ``StructSplatConfig`` of a StructSplat fixture's ``config.json``."""
    c = config["constructors"]
    gp = c["gaussian_predictor"]
    layers = tuple(gp["intermediate_layer_idx"])
    dino = c["dinov3"]
    return StructSplatConfig(
        image_size=(c["H"], c["W"]),
        aggregator=_aggregator_config(c["aggregator"], c["patch_embed"], layers),
        camera_head=_camera_head_config(c["camera_head"]),
        semantic=SemanticConfig(hidden_sizes=tuple(dino["hidden_sizes"]), depths=tuple(dino["depths"]),
                                layer_norm_eps=dino["layer_norm_eps"],
                                layer_scale_init_value=dino["layer_scale_init_value"]),
        head=GaussianHeadConfig(dim_in=gp["dim_in"], patch_size=gp["patch_size"], features=gp["features"],
                                out_channels=tuple(gp["out_channels"]), intermediate_layer_idx=layers,
                                sem_channels=tuple(gp["sem_channels"]),
                                gaussians_per_pixel=gp["gaussians_per_pixel"], padding_mode=gp["padding_mode"],
                                with_tex_encoder=gp["with_tex_encoder"],
                                scale_modifier=float(config.get("official_cfg_values_used", {})
                                                     .get("gs_setting.scale_modifier", 0.005))),
    )


def _crop(name: str, produce: dict[str, torch.Tensor]) -> torch.Tensor | None:
    """``NAME_crop_v{view}_r{first}to{last}``: ``NAME`` at one view (axis 1, dropped) and the inclusive
    row range (the second-last axis), whatever its rank ([B, S, C, H, W] decoder maps, [B, S, G, C, H, W]
    raw and activated maps)."""
    m = _CROP.match(name)
    if not m or m["name"] not in produce:
        return None
    full = produce[m["name"]]
    view, first, last = int(m["view"]), int(m["first"]), int(m["last"])
    if full.ndim < 4:
        raise ValueError(f"{name}: {m['name']} has shape {tuple(full.shape)}, no view and row axes to crop")
    if not (view < full.shape[1] and first <= last < full.shape[-2]):
        raise ValueError(f"{name}: view {view}, rows {first}..{last} outside {m['name']} of shape "
                         f"{tuple(full.shape)}")
    return full.select(1, view)[..., first:last + 1, :]


def _compare(stored: dict[str, torch.Tensor], ours: dict[str, torch.Tensor], prefix: str,
             tol: Callable[[str, torch.Tensor], Tolerance], out: dict[str, float],
             bounds: dict[str, float]) -> None:
    for name, ref in stored.items():
        if name in _INPUTS:
            continue
        mine = ours.get(name)
        if mine is None:
            mine = _crop(name, ours)
        if mine is None:
            raise KeyError(f"stored tensor {prefix}{name} has no counterpart in our outputs")
        if tuple(mine.shape) != tuple(ref.shape):
            raise ValueError(f"{prefix}{name}: shape {tuple(mine.shape)} differs from stored {tuple(ref.shape)}")
        ref64 = ref.double()
        diff = (mine.detach().double() - ref64).abs().max().item() if ref.numel() else 0.0
        out[prefix + name] = diff
        bounds[prefix + name] = tol(name, ref64).bound(ref64)


# ----------------------------------------------------------------------------------------------- VGGT
def _vggt_tol(float64: bool) -> Callable[[str, torch.Tensor], Tolerance]:
    def tol(name: str, ref: torch.Tensor) -> Tolerance:
        if float64:
            return Tolerance(1e-5, 1e-6) if name == "intrinsic" else Tolerance(1e-8)
        if name in ("aggregated_tokens", "patch_tokens", "dinov2_pos_embed_interp"):
            return Tolerance(5e-5)
        if name == "intrinsic":
            return Tolerance(0.0, 1e-5)
        return Tolerance(1e-5)
    return tol


def _check_vggt(folder: Path, config: dict, out: dict[str, float], bounds: dict[str, float]) -> None:
    m = config["model"]
    vit = m["Aggregator.patch_embed (DinoVisionTransformer)"]
    agg_d = m["Aggregator"]
    layers = tuple(agg_d.get("cached_layer_indices") or range(agg_d["depth"]))
    weights = load_file(str(folder / "weights.safetensors"))
    agg = Aggregator.from_config(_aggregator_config(agg_d, vit, layers))
    head = CameraHead.from_config(_camera_head_config(m["CameraHead"]))
    load_into(agg, {k[11:]: v for k, v in weights.items() if k.startswith("aggregator.")}, "aggregator.*")
    load_into(head, {k[12:]: v for k, v in weights.items() if k.startswith("camera_head.")}, "camera_head.*")
    images = load_file(str(folder / "io.safetensors"))["images"]
    for io_file in sorted(folder.glob("io*.safetensors")):
        stored = load_file(str(io_file))
        stored = {k: v for k, v in stored.items() if k in _VGGT_OUTPUTS}
        float64 = "float64" in io_file.stem
        x = load_file(str(io_file)).get("images", images)
        dtype = torch.float64 if float64 else torch.float32
        agg.to(dtype)
        head.to(dtype)
        with torch.no_grad():
            tokens = agg(x.to(dtype))
            pose_list = head(tokens.last).pose_enc_list
            patch_tokens = agg.patch_embed(agg.normalize(x.to(dtype)).flatten(0, 1))
        h, w = x.shape[-2:]
        extrinsic, intrinsic = pose_encoding_to_cameras(pose_list[-1], h, w)
        ours = {"aggregated_tokens": torch.stack([tokens.tokens[i] for i in sorted(tokens.tokens)]),
                "patch_tokens": patch_tokens, "pose_enc": pose_list[-1], "pose_enc_list": torch.stack(pose_list),
                "extrinsic": extrinsic, "intrinsic": intrinsic}
        _compare(stored, ours, f"{io_file.stem}/", _vggt_tol(float64), out, bounds)


#: the VGGT fixture's stored outputs that belong to the modules structsplat uses (the depth and
#: point DPT heads are not part of StructSplat)
_VGGT_OUTPUTS = {"aggregated_tokens", "patch_tokens", "pose_enc", "pose_enc_list", "extrinsic", "intrinsic"}


# ----------------------------------------------------------------------------------------- StructSplat
def _to_4x4(extrinsics: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros_like(extrinsics[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat([extrinsics, bottom], dim=-2)


def structsplat_outputs(model: StructSplat, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Every tensor a StructSplat fixture stores, computed by our model from the fixture's inputs.

    Args:
        model: the network, weights loaded, in eval mode
        inputs: ``source_images`` [B, S, 3, H, W], optionally ``target_images`` [B, T, 3, H, W] and
            ``input_sorting_idx`` (the frame order of the joint run) [B, S + T]

    Returns:
        name -> tensor, in the fixture's layouts (crops are derived by name at comparison time).
    """
    src, tar = inputs["source_images"], inputs.get("target_images")
    b = src.shape[0]
    trace = ForwardTrace()
    with torch.no_grad():
        pred = model(src, return_maps=True, trace=trace)
        targets = joint_sorted = None
        if tar is not None and tar.shape[1] > 0:
            order = inputs.get("input_sorting_idx")
            if order is None:
                order = torch.arange(src.shape[1] + tar.shape[1]).expand(b, -1)
            targets = model.predict_target_cameras(src, tar, frame_order=order, source_pose_enc=pred.pose_enc)
            joint = torch.cat([src, tar], 1)
            joint_sorted = model.encode_geometry(torch.gather(
                joint, 1, order[:, :, None, None, None].expand(-1, -1, *joint.shape[2:])))[1]
    ours: dict[str, torch.Tensor] = {}
    tokens = trace.tokens.tokens
    for layer in sorted(tokens):  # named by the aggregator layer index, as the official output list
        ours[f"geo_tokens_{layer}"] = tokens[layer]
    for i, p in enumerate(pred.pose_enc_list):
        ours[f"src_pose_enc_iter{i}"] = p
    ours["src_pose_enc"] = pred.pose_enc
    ours["src_extrinsic_w2c"] = _to_4x4(pred.extrinsics)
    ours["src_intrinsic"] = pred.intrinsics
    ours["src_cam_quat_wxyz"] = camera_quats_from_pose_encoding(pred.pose_enc)
    ours["sem_input_normalized"] = trace.sem_input
    for i, f in enumerate(trace.sem_features):
        ours[f"sem_feature_{i}"] = f
    dec = trace.decoder
    for i, f in enumerate(dec.levels_fused):
        ours[f"dpt_level{i}_fused"] = f.flatten(0, 1)
    for i, f in enumerate(dec.refinenet[:3]):
        ours[f"refinenet{4 - i}_out"] = f.flatten(0, 1)
    ours.update({"decoder_out": dec.decoder_out, "tex_out": dec.tex_out, "proj_out": dec.proj_out})
    maps = pred.maps
    for comp in ("depth", "opacity", "color", "scale", "rotation"):
        ours[f"raw_{comp}"] = getattr(maps.raw, comp)
    ours["act_depth"] = maps.depth[:, :, :, None]
    ours["act_opacity"] = maps.opacity[:, :, :, None]
    ours["act_color"] = maps.color
    ours["act_scale"] = activate_scale(maps.raw.scale, 1.0)  # stored before the scale modifier
    ours["act_rotation_cam_wxyz"] = maps.rotation
    ours.update({"gs_means_world": pred.means, "gs_quats_world_wxyz": pred.quats, "gs_scales": pred.scales,
                 "gs_opacities": pred.opacities, "gs_colors": pred.colors,
                 "depth_mean_over_gaussians": maps.depth.mean(dim=2)})
    if targets is not None:
        a = targets.alignment
        for i, p in enumerate(joint_sorted):
            ours[f"joint_pose_enc_sorted_iter{i}"] = p
        ours["joint_pose_enc"] = targets.joint_pose_enc
        ours["align_cam_quat_joint_wxyz"] = camera_quats_from_pose_encoding(targets.joint_pose_enc)
        ours["align_q_rel_wxyz"] = a.relative_quats
        ours["align_dq_wxyz"] = a.rotation_delta.reshape(b, 1, 4)  # the official replay keeps singleton axes
        ours["align_tar_quat_wxyz"] = a.target_quats
        ours["align_scale"] = a.scale.reshape(b, 1)
        ours["align_offset"] = a.offset.reshape(b, 3)
        ours["tar_pose_enc"] = targets.pose_enc
        all_pose = torch.cat([pred.pose_enc, targets.pose_enc], dim=1)
        ours["all_pose_enc"] = all_pose
        h, w = src.shape[-2:]
        ext, intr = pose_encoding_to_cameras(all_pose, h, w)
        ours["all_extrinsic_w2c"] = _to_4x4(ext)
        ours["all_intrinsic"] = intr
    return ours


def _cached_layers(config: dict) -> tuple[int, ...]:
    """The aggregator layers whose tokens an official run returns: ``cached_layer_indices`` and the last
    layer (every layer when the fixture does not say), with the layers the Gaussian head reads."""
    c = config["constructors"]
    depth = c["aggregator"]["depth"]
    cached = c["aggregator"].get("cached_layer_indices")
    layers = set(range(depth)) if cached is None else {*cached, depth - 1}
    return tuple(sorted(layers | set(c["gaussian_predictor"]["intermediate_layer_idx"])))


def _check_structsplat(folder: Path, config: dict, out: dict[str, float], bounds: dict[str, float]) -> None:
    model = StructSplat(structsplat_config_from_fixture(config)).eval()
    # Normal runs keep only the layers the heads read; the check keeps every cached layer, so that each
    # stored geo_tokens_{i} meets layer i.
    model.aggregator.output_layers = _cached_layers(config)
    weights = remap_structsplat_official(load_file(str(folder / "weights.safetensors")))
    load_into(model, weights, str(folder / "weights.safetensors"))
    for io_file in sorted(folder.glob("io*.safetensors")):
        stored = load_file(str(io_file))
        ours = structsplat_outputs(model, stored)
        _compare(stored, ours, "" if io_file.stem == "io" else f"{io_file.stem}/",
                 lambda name, ref: Tolerance(1e-4, 1e-4), out, bounds)


def check_fixture_with_bounds(folder: str | Path) -> tuple[dict[str, float], dict[str, float]]:
    """Like :func:`check_fixture`, also returning the tolerance bound of every tensor."""
    folder = Path(folder)
    config = json.loads((folder / "config.json").read_text())
    diffs: dict[str, float] = {}
    bounds: dict[str, float] = {}
    if "constructors" in config:
        _check_structsplat(folder, config, diffs, bounds)
    elif "model" in config and "Aggregator" in config["model"]:
        _check_vggt(folder, config, diffs, bounds)
    else:
        raise ValueError(f"{folder / 'config.json'}: neither a VGGT nor a StructSplat fixture config")
    return diffs, bounds


def check_fixture(folder: str | Path) -> dict[str, float]:
    """Maximum absolute difference between our outputs and every stored output of a fixture folder.

    Args:
        folder: a fixture folder (``config.json``, ``weights.safetensors``, ``io*.safetensors``)

    Returns:
        stored tensor name (prefixed by its io file stem when not ``io``) -> max |ours − stored|.
    """
    return check_fixture_with_bounds(folder)[0]


def main(argv: list[str] | None = None) -> int:
    """``python -m structsplat.models.compat FOLDER``: print the table, exit 1 above tolerance."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m structsplat.models.compat FOLDER", file=sys.stderr)
        return 2
    try:
        with torch.no_grad():
            diffs, bounds = check_fixture_with_bounds(args[0])
    except (OSError, ValueError, KeyError) as exc:
        print(f"structsplat.models.compat: error: {exc}", file=sys.stderr)
        return 2
    width = max(len(k) for k in diffs)
    failed = 0
    print(f"{'tensor':<{width}}  {'max |diff|':>12}  {'tolerance':>12}  status")
    for name, diff in diffs.items():
        ok = diff <= bounds[name]
        failed += not ok
        print(f"{name:<{width}}  {diff:12.3e}  {bounds[name]:12.3e}  {'ok' if ok else 'FAIL'}")
    print(f"{len(diffs) - failed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
