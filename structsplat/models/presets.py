"""The preset registry: named configurations and the weights that go with them.

``list_presets()`` names them; ``create_model(name, weights=...)`` builds one. Official weights come
as three checkpoints (VGGT-1B, DINOv3 ConvNeXt-L, the StructSplat decoder); our own checkpoints are a
folder with ``structsplat.json`` (the config) and ``model.safetensors`` (the whole state dict).

The model is built on the meta device and takes the memory-mapped checkpoint tensors directly
(``load_state_dict(assign=True)``), so weights sit in memory once; only a randomly initialised model
is materialised.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch

from structsplat.errors import CheckpointError
from structsplat.models.aggregator import AggregatorConfig
from structsplat.models.camera_head import CameraHeadConfig
from structsplat.models.gaussian_head import GaussianHeadConfig
from structsplat.models.layers.vision_transformer import VisionTransformerConfig
from structsplat.models.semantic import IMAGENET_MEAN, IMAGENET_STD
from structsplat.models.structsplat import SemanticConfig, StructSplat, StructSplatConfig
from structsplat.weights.loading import compare_keys, load_into, load_state_dict
from structsplat.weights.remap import remap_dinov3_backbone, remap_structsplat_official
from structsplat.weights.sources import OFFICIAL, HubUnreachable, is_hub_spec, resolve

AUTO_MODEL = "auto"
LITE_PRESET = "structsplat-lite"
BUNDLED_DIR = Path(__file__).resolve().parents[1] / "weights" / "bundled"
CHECKPOINT_CONFIG = "structsplat.json"
CHECKPOINT_WEIGHTS = "model.safetensors"
CHECKPOINT_FORMAT = "structsplat-checkpoint"


@dataclass(frozen=True)
class Preset:
    """A named model configuration.

    Args:
        name: registry name
        description: one line for ``structsplat info``
        config: builds the configuration
        official_weights: role -> weight spec of the official trio (None: no released weights)
        bundled: stem of the weights shipped in ``structsplat/weights/bundled`` (``STEM.safetensors``
            with its record ``STEM.json``), or None
    """

    name: str
    description: str
    config: Callable[[], StructSplatConfig]
    official_weights: Mapping[str, str] | None = None
    bundled: str | None = None


def _official() -> StructSplatConfig:
    return StructSplatConfig()


def _small() -> StructSplatConfig:
    """The structure of the official model at the size of the ``structsplat_small`` golden fixture."""
    vit = VisionTransformerConfig(embed_dim=32, depth=2, num_heads=2)
    return StructSplatConfig(
        image_size=(56, 98),
        aggregator=AggregatorConfig(embed_dim=32, depth=4, num_heads=2, patch_embed=vit, output_layers=(0, 1, 2, 3)),
        camera_head=CameraHeadConfig(dim_in=64, trunk_depth=4, num_heads=4),
        semantic=SemanticConfig(hidden_sizes=(16, 32, 64, 128), depths=(1, 1, 2, 1)),
        head=GaussianHeadConfig.fixture_small(),
    )


def _cpu() -> StructSplatConfig:
    """A CPU-sized model at the official resolution (for training and fine-tuning experiments)."""
    vit = VisionTransformerConfig(embed_dim=128, depth=4, num_heads=4)
    return StructSplatConfig(
        image_size=(294, 518),
        aggregator=AggregatorConfig(embed_dim=128, depth=8, num_heads=4, patch_embed=vit, output_layers=(1, 3, 5, 7)),
        camera_head=CameraHeadConfig(dim_in=256, trunk_depth=2, num_heads=4),
        semantic=SemanticConfig(hidden_sizes=(32, 64, 128, 256), depths=(1, 1, 3, 1)),
        head=GaussianHeadConfig(dim_in=256, features=32, out_channels=(16, 32, 64, 64),
                                intermediate_layer_idx=(1, 3, 5, 7), sem_channels=(32, 64, 128, 256)),
    )


def _lite() -> StructSplatConfig:
    """structsplat-lite: the official structure sized to train from scratch on a CPU (112x196).

    Every tower is there (patch-embed ViT, frame/global aggregator, camera head, DINOv3-style
    ConvNeXt, texture encoder, grouped DPT decoder), narrower and shallower, with 3 Gaussians per
    pixel instead of 7. Trained here with ``structsplat train examples/train_lite.yaml``
    (``docs/training.md``).
    """
    vit = VisionTransformerConfig(img_size=196, embed_dim=128, depth=2, num_heads=4)
    return StructSplatConfig(
        image_size=(112, 196),
        aggregator=AggregatorConfig(embed_dim=128, depth=6, num_heads=4, patch_embed=vit, output_layers=(1, 3, 4, 5)),
        camera_head=CameraHeadConfig(dim_in=256, trunk_depth=2, num_heads=4),
        semantic=SemanticConfig(hidden_sizes=(24, 48, 96, 192), depths=(1, 1, 2, 1)),
        head=GaussianHeadConfig(dim_in=256, features=40, out_channels=(32, 64, 96, 96),
                                intermediate_layer_idx=(1, 3, 4, 5), sem_channels=(24, 48, 96, 192),
                                gaussians_per_pixel=3),
    )


PRESETS: dict[str, Preset] = {
    p.name: p for p in (
        Preset("structsplat-dl3dv", "official StructSplat (VGGT-1B + DINOv3 ConvNeXt-L + decoder), 294x518, "
               "1.535 B parameters", _official,
               {role: f"hf://{spec.repo_id}" for role, spec in OFFICIAL.items()}),
        Preset("structsplat-small", "the official structure at golden-fixture size (56x98, 1.4 M parameters)",
               _small),
        Preset("structsplat-cpu", "a CPU-sized model at 294x518 for training experiments", _cpu),
        Preset(LITE_PRESET, "a small StructSplat trained here on synthetic scenes, 112x196, shipped in the "
               "package (works offline)", _lite, bundled=LITE_PRESET),
    )
}
DEFAULT_PRESET = "structsplat-dl3dv"


def list_presets() -> list[str]:
    """Names of the registered presets."""
    return list(PRESETS)


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise CheckpointError(f"unknown model {name!r}; presets: {', '.join(PRESETS)} "
                              "(or give a checkpoint folder, file or hf:// id)")
    return PRESETS[name]


@dataclass
class LoadedModel:
    """A model with a record of where its weights came from.

    Args:
        model: the network, in eval mode
        name: preset name or checkpoint path
        weights: role -> resolved local path of each checkpoint used (empty for random weights)
        sha256: role -> sha256 of that file where already known (checked on load), so reports need not
            hash it again
        reason: why this model was chosen, for ``--model auto`` (None when it was named)
    """

    model: StructSplat
    name: str
    weights: dict[str, str] = field(default_factory=dict)
    sha256: dict[str, str] = field(default_factory=dict)
    reason: str | None = None


def create_model(name: str | os.PathLike = DEFAULT_PRESET, *, weights: str | os.PathLike | Mapping[str, str]
                 | None = None, random_init: bool = False, progress: bool = True) -> LoadedModel:
    """Build a model from a preset name, a checkpoint folder or file, or an hf:// id.

    Args:
        name: a preset name, a folder with ``structsplat.json`` + ``model.safetensors``, or
            ``hf://OWNER/REPO`` holding such a checkpoint
        weights: for a preset: a single official-layout state dict file (``geo_encoder.*``,
            ``camera_decoder.*``, ``gaussian_predictor.*``, ``sem_encoder.extractor.*``), or a mapping
            role -> spec for the official trio ("vggt", "dinov3", "structsplat"); None takes the
            preset's released weights. The vggt role takes VGGT-1B's ``model.safetensors`` or its
            ``model.pt`` (read with ``torch.load(weights_only=True)``): the file, a folder holding either,
            or ``hf://facebook/VGGT-1B`` with either in the local cache
        random_init: ignore weights and initialise randomly (tests, benchmarks)
        progress: show download progress

    Returns:
        The model in eval mode with the record of its weights.
    """
    spec = os.fspath(name)
    if spec == AUTO_MODEL:
        chosen, reason = choose_auto_model()
        loaded = create_model(chosen, random_init=random_init, progress=progress)
        loaded.reason = reason
        return loaded
    if spec in PRESETS:
        preset = PRESETS[spec]
        if random_init:
            return LoadedModel(StructSplat(preset.config()).eval(), spec)
        if weights is None and preset.bundled is not None:
            return load_bundled(preset)
        if weights is None:
            if preset.official_weights is None:
                raise CheckpointError(f"preset {spec!r} has no released weights; pass a checkpoint or random_init")
            weights = preset.official_weights
        if isinstance(weights, Mapping):
            return _load_official_trio(preset, weights, progress)
        return _load_single_file(preset, weights, progress)
    if is_hub_spec(spec) or Path(spec).exists():
        return load_checkpoint(spec, progress=progress)
    raise CheckpointError(f"unknown model {spec!r}; presets: {', '.join(PRESETS)} "
                          "(or give a checkpoint folder, file or hf:// id)")


def official_weights_present(cache: Path | None = None) -> bool:
    """Whether every file of the official model is in the local huggingface_hub cache (no network)."""
    from structsplat.weights.sources import official_cache_status

    return all(p is not None for files in official_cache_status(cache).values() for p in files.values())


def choose_auto_model(cache: Path | None = None) -> tuple[str, str]:
    """What ``--model auto`` runs: the official model when its weights are on this machine, else the
    bundled ``structsplat-lite``; never a download.

    Returns:
        (preset name, the reason in one line)
    """
    if official_weights_present(cache):
        return DEFAULT_PRESET, "the official weights are in the local cache"
    return LITE_PRESET, (f"the official weights are not on this machine, so the bundled {LITE_PRESET} runs "
                         f"(for the official model: 'structsplat weights download', then --model {DEFAULT_PRESET})")


def bundled_record(preset: Preset) -> tuple[Path, dict]:
    """The shipped weight file of a preset and its record (sha256, training, sources and licences)."""
    if preset.bundled is None:
        raise CheckpointError(f"preset {preset.name!r} ships no weights")
    path = BUNDLED_DIR / f"{preset.bundled}.safetensors"
    record_file = BUNDLED_DIR / f"{preset.bundled}.json"
    if not path.is_file() or not record_file.is_file():
        raise CheckpointError(f"{path}: the bundled weights of {preset.name!r} are missing from this installation "
                              "(reinstall structsplat)")
    try:
        record = json.loads(record_file.read_text())
        record["sha256"], record["bytes"]  # noqa: B018 - both must be present
    except (ValueError, KeyError) as exc:
        raise CheckpointError(f"{record_file}: not a valid weights record ({exc})") from None
    return path, record


def load_bundled(preset: Preset) -> LoadedModel:
    """Load a preset's shipped weights after checking their sha256; float16 storage becomes float32."""
    from structsplat.weights.sources import sha256_file

    path, record = bundled_record(preset)
    digest = sha256_file(path)
    if digest != record["sha256"]:
        raise CheckpointError(f"{path}: sha256 {digest[:12]}… does not match the record's {record['sha256'][:12]}… "
                              "(the file is damaged or was replaced; reinstall structsplat)")
    state = {k: v.float() if v.is_floating_point() else v for k, v in load_state_dict(path).items()}
    model = _assemble(preset.config(), state, str(path))
    return LoadedModel(model, preset.name, {"model": str(path)}, {"model": digest})


def _meta_model(config: StructSplatConfig) -> StructSplat:
    with torch.device("meta"):
        model = StructSplat(config)
    return model


#: values of the non-persistent buffers (normalisation constants), which checkpoints do not hold
_CONSTANT_BUFFERS = {"_resnet_mean": IMAGENET_MEAN, "_resnet_std": IMAGENET_STD,
                     "mean": IMAGENET_MEAN, "std": IMAGENET_STD}


def _materialise_constants(model: StructSplat) -> None:
    """Give the buffers left on the meta device after loading their constant values."""
    for mod_name, module in model.named_modules():
        for key, buf in list(module._buffers.items()):
            if buf is None or not buf.is_meta:
                continue
            if key not in _CONSTANT_BUFFERS:
                raise CheckpointError(f"buffer {mod_name}.{key} is neither in the checkpoint nor a known constant")
            module._buffers[key] = torch.tensor(_CONSTANT_BUFFERS[key], dtype=torch.float32).view(buf.shape)


def _assemble(config: StructSplatConfig, state: dict[str, torch.Tensor], label: str) -> StructSplat:
    model = _meta_model(config)
    load_into(model, state, label, assign=True)
    _materialise_constants(model)
    return model.eval()


def _load_official_trio(preset: Preset, specs: Mapping[str, str], progress: bool) -> LoadedModel:
    missing = [r for r in OFFICIAL if r not in specs]
    if missing:
        raise CheckpointError(f"official weights need {', '.join(OFFICIAL)}; missing {', '.join(missing)}")
    paths: dict[str, Path] = {}
    missing_files: list[str] = []
    for role, spec in specs.items():
        try:
            paths[role] = resolve(spec, files=OFFICIAL[role].files, alternatives=OFFICIAL[role].alternatives,
                                  progress=progress)
        except HubUnreachable:
            missing_files += [f"{OFFICIAL[role].repo_id}/{f}" for f in OFFICIAL[role].files]
    if missing_files:
        from structsplat.weights.sources import cache_dir

        raise CheckpointError(
            f"model {preset.name!r}: official weights not on this machine and the hub is unreachable: "
            f"{', '.join(missing_files)}; run 'structsplat weights download' where online and copy the cache "
            f"({cache_dir()}) here, or pass local files as weights")
    state: dict[str, torch.Tensor] = {}
    vggt = _weight_file(paths["vggt"], OFFICIAL["vggt"].files + OFFICIAL["vggt"].alternatives)
    for key, value in load_state_dict(vggt).items():
        if key.startswith(("aggregator.", "camera_head.")):
            state[key] = value
    dino = _weight_file(paths["dinov3"], ("model.safetensors",))
    for key, value in remap_dinov3_backbone(load_state_dict(dino)).items():
        state["sem_encoder.extractor." + key] = value
    decoder = _weight_file(paths["structsplat"], OFFICIAL["structsplat"].files)
    decoder_state = load_state_dict(decoder, prefix="gaussian_predictor.")
    state.update(decoder_state)
    model = _assemble(preset.config(), state, f"{vggt} + {dino} + {decoder}")
    return LoadedModel(model, preset.name, {"vggt": str(vggt), "dinov3": str(dino), "structsplat": str(decoder)})


def _weight_file(path: Path, names: tuple[str, ...]) -> Path:
    if path.is_file():
        return path
    for name in names:
        if (path / name).is_file():
            return path / name
    raise CheckpointError(f"{path}: none of {', '.join(names)} found in this folder")


def _load_single_file(preset: Preset, spec: str | os.PathLike, progress: bool) -> LoadedModel:
    path = resolve(spec, progress=progress)
    if path.is_dir():
        return load_checkpoint(path, progress=progress)
    raw = load_state_dict(path)
    if not any(k.startswith(("geo_encoder.", "gaussian_predictor.")) for k in raw) and \
            any(k.startswith("aggregator.") for k in raw):
        vggt = OFFICIAL["vggt"]
        raise CheckpointError(
            f"{path}: a VGGT checkpoint ({vggt.repo_id} {'/'.join(vggt.files + vggt.alternatives)}) holds the "
            f"geometry encoder only; give it as the vggt role of the three official checkpoints: "
            f"weights={{'vggt': '{path}', 'dinov3': ..., 'structsplat': ...}}")
    if any(k.startswith("geo_encoder.") for k in raw):
        try:
            state = remap_structsplat_official(raw)
        except ValueError as exc:
            raise CheckpointError(f"{path}: {exc}") from None
    else:
        state = raw
    return LoadedModel(_assemble(preset.config(), state, str(path)), preset.name, {"model": str(path)})


def save_checkpoint(model: StructSplat, folder: str | os.PathLike, *, preset: str | None = None,
                    extra: Mapping[str, object] | None = None) -> Path:
    """Write our checkpoint format: ``structsplat.json`` + ``model.safetensors``, each atomically.

    Args:
        model: the network
        folder: output folder (created)
        preset: preset the config came from, recorded for information
        extra: more JSON-serialisable metadata (e.g. training step)
    """
    from safetensors.torch import save_file

    from structsplat.runtime.atomic import atomic_path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    with atomic_path(folder / CHECKPOINT_WEIGHTS) as tmp:
        save_file(state, str(tmp), metadata={"format": CHECKPOINT_FORMAT})
    meta = {"format": CHECKPOINT_FORMAT, "version": 1, "preset": preset, "config": model.config.to_dict(),
            **(dict(extra) if extra else {})}
    with atomic_path(folder / CHECKPOINT_CONFIG) as tmp:
        Path(tmp).write_text(json.dumps(meta, indent=2))
    return folder


def load_checkpoint(spec: str | os.PathLike, *, progress: bool = True) -> LoadedModel:
    """Load our checkpoint format from a folder or an hf:// repository.

    A file spec (``FOLDER/model.safetensors``, or a torch file such as ``FOLDER/model.pt`` holding the
    same state dict) loads that file, with the ``structsplat.json`` beside it.
    """
    path = resolve(spec, files=(CHECKPOINT_CONFIG, CHECKPOINT_WEIGHTS), progress=progress)
    folder = path if path.is_dir() else path.parent
    cfg_file = folder / CHECKPOINT_CONFIG
    if not cfg_file.is_file():
        raise CheckpointError(f"{folder}: not a structsplat checkpoint ({CHECKPOINT_CONFIG} missing)")
    try:
        meta = json.loads(cfg_file.read_text())
        if meta.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"format is {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
        config = StructSplatConfig.from_dict(meta["config"])
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{cfg_file}: not a valid structsplat checkpoint config ({exc})") from None
    weights = path if path.is_file() and path.name != CHECKPOINT_CONFIG else folder / CHECKPOINT_WEIGHTS
    state = load_state_dict(weights)
    return LoadedModel(_assemble(config, state, str(weights)), str(spec), {"model": str(weights)})


def expected_shapes(config: StructSplatConfig) -> dict[str, tuple[int, ...]]:
    """Parameter names and shapes of a configuration, computed on the meta device (no memory)."""
    return {k: tuple(v.shape) for k, v in _meta_model(config).state_dict().items()}


def check_official_layout(config: StructSplatConfig | None = None) -> list[str]:
    """Problems between a configuration and the bundled official manifests (empty when identical)."""
    from structsplat.weights.loading import manifest_shapes

    shapes = expected_shapes(config or _official())
    problems = []
    for section, prefixes in (("vggt_1b", ("aggregator.", "camera_head.")), ("structsplat_dl3dv", ("gaussian_predictor.",))):
        report = compare_keys(manifest_shapes(section), {k: v for k, v in shapes.items() if k.startswith(prefixes)},
                              section)
        if not report.ok:
            problems.append(report.message())
    return problems
