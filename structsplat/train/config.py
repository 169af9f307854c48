"""Training configuration: typed sections, YAML files and dotted command-line overrides.

A run is described by one :class:`TrainConfig`. On disk it is YAML with one mapping per section::

    model: {preset: structsplat-small, weights: tests/fixtures/structsplat_small/weights.safetensors}
    data: {roots: [examples/fox], gap: 10, num_targets: 4, seed: 0}
    loss: {mse: 1.0, ssim: 0.1, lpips: 0.1, depth: 0.1}
    optim: {lr: 1.0e-5, betas: [0.9, 0.999], weight_decay: 0.0}
    schedule: {warmup_steps: 100, stable_ratio: 0.9, decay_ratio: 0.05}
    steps: 60000
    output_dir: runs/fox

Overrides use dotted keys, ``data.gap=5`` or ``optim.betas=[0.9,0.95]``; values are parsed as
YAML scalars/flow sequences. Unknown keys are errors (a typo must not silently train something
else). The defaults are the official recipe of ``DESIGN.md`` section 2: 2 sources 10 frames
apart, 4 targets between, loss weights 1.0 / 0.1 / 0.1 / 0.1, lr 1e-5, WSD schedule (warm-up 100,
stable 0.9, decay 0.05), bf16, gradient clipping 1.0, 60 000 steps, batch 4.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from structsplat.errors import StructsplatError

__all__ = [
    "ConfigError",
    "DataConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "ScheduleConfig",
    "TrainConfig",
    "apply_overrides",
    "dump_config",
    "load_config",
]

UNFREEZABLE = ("aggregator", "camera_head", "sem_encoder")
PRECISIONS = ("auto", "bf16", "fp32")
STRATEGIES = ("ddp", "deepspeed")
DECAY_TYPES = ("cosine", "linear", "1-sqrt")


class ConfigError(StructsplatError, ValueError):
    """A training configuration that cannot be used; the message names the key."""


RENDER_CAMERAS = ("predicted", "ground_truth")
SYNTHETIC_SCALES = ("all", "surfaces")


@dataclass
class ModelConfig:
    """Which network to train and what of it.

    Args:
        preset: preset name or a structsplat checkpoint folder
        weights: weight file for a preset (None: its released weights; ``random`` for random init)
        unfreeze: frozen towers to train as well: any of "aggregator", "camera_head", "sem_encoder"
            (the Gaussian decoder always trains)
        render_backend: rasterizer backend, "auto", "torch", "cpu" or "gsplat"
        render_camera_grad: let the rendering loss reach trainable cameras (False: detach them
            before rendering, so they learn from the camera loss only)
        render_cameras: the cameras the rendering loss places and views the Gaussians with:
            "predicted" (the paper: the model's own) or "ground_truth" (the data's; needs procedural
            data or poses, and trains the decoder's depth and appearance for right cameras whatever the
            camera head does yet; docs/training.md)
        geometry_only: a geometry stage of a curriculum: only the aggregator and camera head run, on
            every view of a sample in frame order, trained by the camera loss alone (no decoder, no
            rendering: about a quarter of a full step); needs ground-truth poses (procedural data)
        layer_scale: with ``weights: random``, the initial LayerScale of every aggregator and camera
            head block instead of the preset's (VGGT's 0.01, made for fine-tuning from a pretrained
            DINO; from scratch its blocks then barely touch the tokens, docs/training.md); None keeps it
    """

    preset: str = "structsplat-small"
    weights: str | None = None
    unfreeze: list[str] = field(default_factory=list)
    render_backend: str = "auto"
    render_camera_grad: bool = True
    render_cameras: str = "predicted"
    geometry_only: bool = False
    layer_scale: float | None = None


@dataclass
class DataConfig:
    """Scenes and the official view sampling.

    Args:
        roots: scene folders, folders whose sub-folders are scenes, or procedural scenes
            ``synthetic:FIRST-LAST`` (seeds, inclusive; :mod:`structsplat.data.synthetic`) [R]
        gap: frame distance between the two sources
        num_sources: number of source views (2 officially; more are spread over the gap)
        num_targets: targets per sample, drawn between the sources
        seed: seed of the view sampling (each sample's draw is a function of seed, step and rank)
        allow_distortion: ignore lens distortion in camera files (e.g. the fox example)
        synthetic_frames: frames on each synthetic camera path
        synthetic_supersample: rays per pixel side of the synthetic renders
        synthetic_mipmap: mipmapped texture filtering of the synthetic renders (False: point sampling,
            as stage 1 of the structsplat-lite recipe drew them)
        synthetic_look_jitter: each synthetic frame's own random turn about its centre, in degrees
            (``SyntheticConfig.look_jitter_deg``; 0: the camera path alone)
        synthetic_sky_depth: the sky dome's pixels are supervised at the dome's depth (the
            structsplat-lite recipe). False: only with a band, from the depth of the nearest dome the
            generator draws to that of the farthest (``SyntheticScene.render``; ``depth_loss`` charges
            only a sky outside it): the dome's radius is drawn per scene (25–40 m) and cannot be seen
            in the images. The scene's scale is ``synthetic_scale``'s either way
        synthetic_scale: what the scene is scaled by, so that its mean is 1: ``"all"``, the depth of
            every source pixel, the sky dome's too (stages 1-4 of the structsplat-lite recipe); ``"surfaces"``, the
            pixels that see a surface. Under an open sky the first mean is mostly the dome's radius,
            drawn per scene and invisible in the images, so it sets the scale of every depth and
            camera of the scene at random; rooms are the same under both (docs/training.md)
        prefetch: draw the next batch in a background thread while a step computes
            (:class:`~structsplat.train.runtime.BatchPrefetch`; the same batches either way). None
            (the default): only where the step's torch threads leave a core free. Without a free core
            it costs steps, so set false where runs share a machine (figures: docs/benchmarks.md,
            "Training")
    """

    roots: list[str] = field(default_factory=list)
    gap: int = 10
    num_sources: int = 2
    num_targets: int = 4
    seed: int = 0
    allow_distortion: bool = True
    synthetic_frames: int = 24
    synthetic_supersample: int = 1
    synthetic_mipmap: bool = True
    synthetic_look_jitter: float = 0.0
    synthetic_sky_depth: bool = True
    synthetic_scale: str = "all"
    prefetch: bool | None = None


@dataclass
class LossConfig:
    """Loss weights: ``mse·L2 + ssim·(1 − SSIM) + lpips·LPIPS + depth·mean(log1p(relu(d − max))²)``.

    Args:
        mse: weight of the mean squared error
        ssim: weight of 1 − SSIM
        lpips: weight of LPIPS (used only when both files below exist; otherwise 0, logged once)
        depth: weight of the far-depth penalty
        depth_max: depth beyond which Gaussians are penalised (model units)
        lpips_backbone: torchvision AlexNet/VGG16 state dict file
        lpips_linear: lpips v0.1 linear-layer file
        camera: weight of the camera supervision (needs ground-truth poses: synthetic data)
        depth_gt: weight of the depth supervision (needs ground-truth depths: synthetic data)
        depth_spread: weight of the scale-invariant log-depth term on the same depths
            (:func:`structsplat.train.losses.log_depth_spread`)
        camera_gamma: weight decay over the camera head's refinement iterations
        correspondence: weight of the dense correspondence supervision of the geometry stage
            (needs ``model.geometry_only`` and procedural data; :mod:`structsplat.train.correspondence`)
        attention_match: weight of the attention-matching supervision of the geometry stage (same needs)
        attention_match_layer: index of the global-attention block whose first head it supervises
    """

    mse: float = 1.0
    ssim: float = 0.1
    lpips: float = 0.1
    depth: float = 0.1
    depth_max: float = 20.0
    lpips_backbone: str | None = None
    lpips_linear: str | None = None
    camera: float = 0.0
    depth_gt: float = 0.0
    depth_spread: float = 0.0
    camera_gamma: float = 0.6
    correspondence: float = 0.0
    attention_match: float = 0.0
    attention_match_layer: int = 1


@dataclass
class OptimConfig:
    """AdamW and gradient handling.

    Args:
        lr: peak learning rate
        betas: Adam betas [2]
        weight_decay: decoupled weight decay
        eps: Adam epsilon
        grad_clip: max global gradient norm (0 disables)
        decay_matrices_only: apply the weight decay only to weight matrices and kernels (parameters
            of 2 or more dimensions, learned tokens excepted); biases, norms, LayerScales and tokens
            get none (the usual rule for ViTs trained from scratch)
    """

    lr: float = 1e-5
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    weight_decay: float = 0.0
    eps: float = 1e-8
    grad_clip: float = 1.0
    decay_matrices_only: bool = False


@dataclass
class ScheduleConfig:
    """Warm-up / stable / decay (WSD) learning-rate schedule.

    Args:
        warmup_steps: linear warm-up from 0 to the peak
        stable_ratio: fraction of all steps at the peak (after the warm-up)
        decay_ratio: fraction of all steps of linear decay at the end
        decay_type: "cosine" (transformers' default), "linear" or "1-sqrt"
        min_lr_ratio: the learning rate after the decay, as a fraction of the peak
    """

    warmup_steps: int = 100
    stable_ratio: float = 0.9
    decay_ratio: float = 0.05
    decay_type: str = "cosine"
    min_lr_ratio: float = 0.0


@dataclass
class TrainConfig:
    """One training run.

    Args:
        model: network section
        data: data section
        loss: loss section
        optim: optimizer section
        schedule: learning-rate schedule section
        steps: optimizer steps of the whole run (the schedule spans them)
        stop_after: end this invocation after this many steps (checkpointed; continue with
            ``--resume``), or None to run to ``steps``
        batch_size: samples per process per micro-step
        grad_accum: micro-steps per optimizer step
        precision: "auto" (bf16 autocast where supported, i.e. CUDA with bf16; fp32 on CPU), "bf16"
            or "fp32"
        strategy: "ddp" (DistributedDataParallel when launched with torchrun) or "deepspeed"
        zero_stage: DeepSpeed ZeRO stage (strategy "deepspeed")
        device: "auto", "cpu", "cuda" or "cuda:N"
        seed: seed of the model-side randomness (torch RNG)
        log_every: steps between metric records
        ckpt_every: steps between checkpoints (the last step always saves)
        keep_checkpoints: number of step checkpoints kept (``last`` is always kept)
        output_dir: run folder (checkpoints, metrics.jsonl, config.yaml)
        tensorboard: also log to TensorBoard when installed
        eval_every: steps between held-out evaluations logged to ``metrics.jsonl`` (0: none)
        eval_data: held-out scene folders or ``synthetic:FIRST+COUNT`` ranges for those evaluations [R]
        eval_gap: frames between the two sources of an evaluation case
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    steps: int = 60000
    stop_after: int | None = None
    batch_size: int = 4
    grad_accum: int = 1
    precision: str = "auto"
    strategy: str = "ddp"
    zero_stage: int = 2
    device: str = "auto"
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 1000
    keep_checkpoints: int = 2
    output_dir: str = "runs/structsplat"
    tensorboard: bool = True
    eval_every: int = 0
    eval_data: list[str] = field(default_factory=list)
    eval_gap: int = 10

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def validate(self) -> TrainConfig:
        """Check ranges and names; raises :class:`ConfigError` naming the key."""
        checks = [
            ("steps", self.steps >= 1), ("stop_after", self.stop_after is None or self.stop_after >= 1),
            ("batch_size", self.batch_size >= 1), ("grad_accum", self.grad_accum >= 1),
            ("log_every", self.log_every >= 1), ("ckpt_every", self.ckpt_every >= 1),
            ("keep_checkpoints", self.keep_checkpoints >= 0), ("eval_every", self.eval_every >= 0),
            ("eval_data", self.eval_every == 0 or bool(self.eval_data)), ("eval_gap", self.eval_gap >= 2),
            ("data.gap", self.data.gap >= 1), ("data.num_sources", self.data.num_sources >= 2),
            ("data.num_targets", self.data.num_targets >= 0),
            ("data.synthetic_frames", self.data.synthetic_frames >= 2),
            ("data.synthetic_supersample", 1 <= self.data.synthetic_supersample <= 4),
            ("data.synthetic_look_jitter", 0 <= self.data.synthetic_look_jitter <= 45),
            ("data.synthetic_scale", self.data.synthetic_scale in SYNTHETIC_SCALES), ("optim.lr", self.optim.lr > 0),
            ("optim.betas", len(self.optim.betas) == 2 and all(0 <= b < 1 for b in self.optim.betas)),
            ("optim.grad_clip", self.optim.grad_clip >= 0), ("schedule.warmup_steps", self.schedule.warmup_steps >= 0),
            ("schedule.stable_ratio", 0 <= self.schedule.stable_ratio <= 1),
            ("schedule.decay_ratio", 0 <= self.schedule.decay_ratio <= 1),
            ("schedule.min_lr_ratio", 0 <= self.schedule.min_lr_ratio <= 1),
            ("schedule.decay_type", self.schedule.decay_type in DECAY_TYPES),
            ("precision", self.precision in PRECISIONS), ("strategy", self.strategy in STRATEGIES),
            ("zero_stage", self.zero_stage in (0, 1, 2, 3)),
            ("model.render_cameras", self.model.render_cameras in RENDER_CAMERAS),
        ]
        for key, ok in checks:
            if not ok:
                raise ConfigError(f"config key {key!r} has an invalid value {_get(self, key)!r}")
        for name in ("mse", "ssim", "lpips", "depth", "camera", "depth_gt", "depth_spread", "camera_gamma"):
            if getattr(self.loss, name) < 0:
                raise ConfigError(f"config key 'loss.{name}' must be >= 0")
        bad = [u for u in self.model.unfreeze if u not in UNFREEZABLE]
        if bad:
            raise ConfigError(f"config key 'model.unfreeze': {bad[0]!r} is not one of {', '.join(UNFREEZABLE)}")
        if self.data.gap < self.data.num_sources - 1:
            raise ConfigError(f"config key 'data.gap' ({self.data.gap}) is too small for "
                              f"{self.data.num_sources} sources")
        return self


def _get(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def _coerce(value: Any, typ: Any, key: str) -> Any:
    """Check/convert one YAML value against a dataclass field type (given as a string annotation)."""
    t = str(typ)
    if value is None:
        if "None" in t:
            return None
        raise ConfigError(f"config key {key!r} must not be null")
    if t.startswith("list"):
        if not isinstance(value, (list, tuple)):
            value = [value]
        inner = t[t.index("[") + 1:t.rindex("]")]
        return [_coerce(v, inner, key) for v in value]
    if t.startswith("bool"):
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key {key!r} must be true or false, got {value!r}")
    if t.startswith("int"):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"config key {key!r} must be an integer, got {value!r}")
    if t.startswith("float"):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"config key {key!r} must be a number, got {value!r}")
    if t.startswith("str"):
        if isinstance(value, (str, int, float)) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(f"config key {key!r} must be a string, got {value!r}")
    return value


def _fill(obj: Any, data: dict[str, Any], prefix: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"config section {prefix.rstrip('.') or 'top level'!r} must be a mapping")
    known = {f.name: f for f in fields(obj)}
    for key, value in data.items():
        full = prefix + str(key)
        if key not in known:
            raise ConfigError(f"unknown config key {full!r} (known here: {', '.join(known)})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            _fill(current, value or {}, full + ".")
        else:
            setattr(obj, key, _coerce(value, known[key].type, full))


def apply_overrides(config: TrainConfig, overrides: list[str] | dict[str, Any]) -> TrainConfig:
    """Set dotted keys, e.g. ``["data.gap=5", "steps=20"]`` or ``{"data.gap": 5}``.

    Args:
        config: the configuration, changed in place
        overrides: ``KEY=VALUE`` strings (values parsed as YAML) or a mapping [K]

    Returns:
        The same configuration, validated.
    """
    items = overrides.items() if isinstance(overrides, dict) else [_split(o) for o in overrides]
    for key, value in items:
        key = key.lstrip("-").replace("-", "_")
        node: dict[str, Any] = {}
        cursor = node
        parts = key.split(".")
        for part in parts[:-1]:
            cursor = cursor.setdefault(part, {})
        cursor[parts[-1]] = value
        _fill(config, node, "")
    return config.validate()


def _split(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not KEY=VALUE (e.g. data.gap=5)")
    key, raw = text.split("=", 1)
    try:
        value = yaml.safe_load(raw) if raw != "" else None
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {text!r}: value is not valid YAML ({exc})") from None
    return key.strip(), value


def load_config(path: str | os.PathLike[str] | None = None, overrides: list[str] | dict[str, Any] | None = None,
                ) -> TrainConfig:
    """Read a YAML training configuration and apply overrides.

    Relative paths in ``data.roots``, ``model.weights``, ``model.preset`` (when it is a folder),
    the LPIPS files and ``output_dir`` are taken relative to the current directory, as typed.

    Args:
        path: YAML file, or None for the defaults
        overrides: dotted ``KEY=VALUE`` strings or a mapping [K]

    Returns:
        The validated configuration.
    """
    config = TrainConfig()
    if path is not None:
        p = Path(path)
        try:
            doc = yaml.safe_load(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{p}: config file not found") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: not valid YAML ({exc})") from None
        try:
            _fill(config, doc or {}, "")
        except ConfigError as exc:
            raise ConfigError(f"{p}: {exc}") from None
    return apply_overrides(config, overrides or [])


def dump_config(config: TrainConfig) -> str:
    """The configuration as YAML text (what ``load_config`` reads back to an equal config)."""
    return yaml.safe_dump(config.to_dict(), sort_keys=False)
