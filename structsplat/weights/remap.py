"""Key remapping, one pure ``remap_<origin>(state_dict)`` per checkpoint origin.

Each function takes a state dict as stored by one origin and returns a new dict whose keys are those of
structsplat's module tree, ready for ``load_state_dict(strict=True)``. They never modify their input,
never copy tensor data and raise ``ValueError`` on keys they do not understand, so that an unexpected
checkpoint is reported instead of half-loaded.

Our module tree (``structsplat.models``):

- ``aggregator.*``: VGGT aggregator (geometry encoder), VGGT's own names;
- ``camera_head.*``: VGGT camera head, VGGT's own names;
- ``gaussian_predictor.*``: ``GaussianHead``, the official StructSplat names;
- ``sem_encoder.extractor.*``: the transformers ``DINOv3ConvNextBackbone`` inside ``SemanticEncoder``, in
  the naming of transformers >= 5.x with the encoder under ``model.`` (``model.stages.*``).
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import torch

#: Prefix of the DINOv3 ConvNeXt stages in recent transformers (5.27): ``model.stages.*``.
DINOV3_STAGES_PREFIXED = "model.stages."
#: Prefix of the DINOv3 ConvNeXt stages in transformers 5.0 and in the Hugging Face checkpoint files.
DINOV3_STAGES_PLAIN = "stages."
# Parameters of DINOv3ConvNextModel that a Backbone does not have (final norm over the pooled tokens).
_DINOV3_MODEL_ONLY = re.compile(r"^(model\.)?layer_norm\.(weight|bias)$")

#: Official GaussianWrapper prefix -> structsplat prefix.
STRUCTSPLAT_OFFICIAL_PREFIXES: dict[str, str] = {
    "geo_encoder.": "aggregator.",
    "camera_decoder.": "camera_head.",
    "gaussian_predictor.": "gaussian_predictor.",
    "sem_encoder.extractor.": "sem_encoder.extractor.",
}


def remap_dinov3_backbone(state_dict: Mapping[str, torch.Tensor], *, prefixed: bool = True,
                          drop_model_head: bool = True) -> dict[str, torch.Tensor]:
    """Normalise a DINOv3 ConvNeXt state dict to one naming of the stage parameters.

    transformers 5.0 (and the Hugging Face checkpoint files) name the stages ``stages.*``; transformers
    5.27 nests them as ``model.stages.*``. Both inputs, and a mix of them, are accepted. The
    numerics do not depend on the naming.

    Args:
        state_dict: backbone or ``DINOv3ConvNextModel`` parameters, either naming (name -> tensor)
        prefixed: output ``model.stages.*`` (transformers 5.27) when True, ``stages.*`` when False
        drop_model_head: drop the final ``layer_norm.*`` of a ``DINOv3ConvNextModel`` checkpoint, which a
            backbone does not have

    Returns:
        A new dict with the remapped names (same tensor objects).

    Raises:
        ValueError: on a key that is neither a stage parameter nor (with ``drop_model_head``) the final
            norm, or when two input keys map to the same name.
    """
    target = DINOV3_STAGES_PREFIXED if prefixed else DINOV3_STAGES_PLAIN
    out: dict[str, torch.Tensor] = {}
    unknown: list[str] = []
    for key, value in state_dict.items():
        if key.startswith(DINOV3_STAGES_PREFIXED):
            rest = key[len(DINOV3_STAGES_PREFIXED):]
        elif key.startswith(DINOV3_STAGES_PLAIN):
            rest = key[len(DINOV3_STAGES_PLAIN):]
        elif drop_model_head and _DINOV3_MODEL_ONLY.match(key):
            continue
        else:
            unknown.append(key)
            continue
        name = target + rest
        if name in out:
            raise ValueError(f"DINOv3 state dict holds {name!r} under both namings")
        out[name] = value
    if unknown:
        raise ValueError(f"not DINOv3 ConvNeXt stage parameters: {_head(unknown)}")
    return out


def remap_structsplat_official(state_dict: Mapping[str, torch.Tensor], *,
                               dinov3_prefixed: bool = True) -> dict[str, torch.Tensor]:
    """Map an official StructSplat ``GaussianWrapper`` state dict to structsplat's module tree.

    ``geo_encoder.*`` becomes ``aggregator.*``, ``camera_decoder.*`` becomes ``camera_head.*``,
    ``gaussian_predictor.*`` is kept, and ``sem_encoder.extractor.*`` goes through
    ``remap_dinov3_backbone``. Keys under ``gaussian_loss.`` (training-loss networks such as LPIPS) are
    dropped: they are not part of the model. The released ``pytorch_model.bin`` may hold only some of
    the four parts; whatever is present is mapped.

    Args:
        state_dict: official parameters (name -> tensor)
        dinov3_prefixed: naming of the DINOv3 stages in the output (see ``remap_dinov3_backbone``)

    Returns:
        A new dict with structsplat names (same tensor objects).

    Raises:
        ValueError: on a key outside the known prefixes.
    """
    out: dict[str, torch.Tensor] = {}
    dinov3: dict[str, torch.Tensor] = {}
    unknown: list[str] = []
    sem_prefix = "sem_encoder.extractor."
    for key, value in state_dict.items():
        if key.startswith("gaussian_loss."):
            continue
        if key.startswith(sem_prefix):
            dinov3[key[len(sem_prefix):]] = value
            continue
        for src, dst in STRUCTSPLAT_OFFICIAL_PREFIXES.items():
            if key.startswith(src):
                out[dst + key[len(src):]] = value
                break
        else:
            unknown.append(key)
    if unknown:
        raise ValueError(f"keys outside the official StructSplat prefixes: {_head(unknown)}")
    for key, value in remap_dinov3_backbone(dinov3, prefixed=dinov3_prefixed).items():
        out[sem_prefix + key] = value
    return out


def select_prefix(state_dict: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The entries under ``prefix``, with the prefix removed (e.g. ``gaussian_predictor.``).

    Args:
        state_dict: parameters (name -> tensor)
        prefix: key prefix, usually ending with a dot

    Returns:
        A new dict of the selected entries (same tensor objects).
    """
    return {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}


def _head(names: list[str], limit: int = 5) -> str:
    """The first ``limit`` names and how many more there are."""
    more = f" (+{len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(repr(n) for n in names[:limit]) + more
