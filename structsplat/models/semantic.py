"""Frozen DINOv3 ConvNeXt semantic encoder (through transformers' ``DINOv3ConvNextBackbone``).

StructSplat fuses the four ConvNeXt stage maps into its Gaussian decoder. The encoder is frozen: its
parameters never require gradients and it stays in eval mode even when a parent module is put in
training mode.

Preprocessing, as in the official code: the RGB image in [0, 1] is resized bilinearly
(``align_corners=True``, ``antialias=True``) to ``ceil(h / 32) * 32`` x ``ceil(w / 32) * 32`` (294x518
becomes 320x544) and normalised with the ImageNet mean and std. The outputs are
``hidden_states[1:5]`` of the backbone: strides 4, 8, 16, 32 with ``hidden_sizes`` channels
([192, 384, 768, 1536] for ConvNeXt-L).

The backbone of an encoder built from a configuration is ``structsplat.models.convnext.ConvNextBackbone``,
transformers' class written with torch alone (same parameters and names, same maps bit for bit), so
that building a model (the bundled ``structsplat-lite`` included) does not import transformers; only
:meth:`SemanticEncoder.from_pretrained` (a transformers folder) does.

Key names depend on the transformers version (``stages.*`` in 5.0, ``model.stages.*`` in 5.27 and in
``ConvNextBackbone``); use ``SemanticEncoder.load_backbone_state_dict``, which remaps through
``structsplat.weights.remap.remap_dinov3_backbone``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import TYPE_CHECKING

import torch
from torch import nn

from structsplat.models.convnext import ConvNextBackbone, ConvNextConfig
from structsplat.models.dpt_blocks import resize_bilinear
from structsplat.weights.remap import DINOV3_STAGES_PREFIXED, remap_dinov3_backbone

if TYPE_CHECKING:  # transformers is imported by from_pretrained only
    from transformers import DINOv3ConvNextBackbone, DINOv3ConvNextConfig

#: ImageNet statistics used to normalise the semantic encoder's input.
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
#: Input sides are rounded up to a multiple of the ConvNeXt's total stride.
SEMANTIC_STRIDE: int = 32
#: The official checkpoint folder's Hugging Face id (resolved to a local folder by ``structsplat.weights``).
DINOV3_CONVNEXT_LARGE_ID = "facebook/dinov3-convnext-large-pretrain-lvd1689m"


def dinov3_convnext_large_config() -> ConvNextConfig:
    """Architecture of DINOv3 ConvNeXt-L (196,227,264 backbone parameters), as in the official model."""
    return ConvNextConfig(hidden_sizes=[192, 384, 768, 1536], depths=[3, 3, 27, 3], hidden_act="gelu",
                                layer_norm_eps=1e-6, layer_scale_init_value=1e-6, drop_path_rate=0.0)


def dinov3_convnext_fixture_config() -> ConvNextConfig:
    """The small random ConvNeXt of the ``structsplat_small`` golden fixture (268,752 parameters)."""
    return ConvNextConfig(hidden_sizes=[16, 32, 64, 128], depths=[1, 1, 2, 1], hidden_act="gelu",
                                layer_norm_eps=1e-6, layer_scale_init_value=1e-6, drop_path_rate=0.0)


def semantic_input_size(height: int, width: int) -> tuple[int, int]:
    """The encoder's input size for an image: both sides rounded up to a multiple of 32.

    Args:
        height: image height in pixels
        width: image width in pixels

    Returns:
        (height, width) of the resized input, e.g. (320, 544) for 294x518.
    """
    return (math.ceil(height / SEMANTIC_STRIDE) * SEMANTIC_STRIDE,
            math.ceil(width / SEMANTIC_STRIDE) * SEMANTIC_STRIDE)


class SemanticEncoder(nn.Module):
    """Frozen DINOv3 ConvNeXt returning its four stage maps for every view.

    The backbone sits in ``extractor`` so that the official ``sem_encoder.extractor.*`` keys map onto
    this module (after ``remap_dinov3_backbone``).

    Args:
        backbone: a DINOv3 ConvNeXt backbone: ``ConvNextBackbone`` (built from a config) or transformers'
            ``DINOv3ConvNextBackbone`` (loaded by ``from_pretrained``)
        size_from: image size (H, W) whose 32-multiple is the input size, as the official code does
            with its configured image size; ``None`` derives it from each input
    """

    def __init__(self, backbone: ConvNextBackbone | DINOv3ConvNextBackbone, size_from: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.extractor = backbone
        self.size_from = size_from
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(3, 1, 1), persistent=False)
        self.extractor.requires_grad_(False)
        self.extractor.eval()

    @classmethod
    def from_config(cls, config: ConvNextConfig | DINOv3ConvNextConfig | None = None,
                    size_from: tuple[int, int] | None = None) -> SemanticEncoder:
        """A randomly initialised encoder (tests, meta-device builds, before loading weights).

        Args:
            config: backbone architecture (ours or a transformers ``DINOv3ConvNextConfig``); ``None`` means
                ConvNeXt-L
            size_from: see the class docstring

        Returns:
            The encoder.
        """
        return cls(ConvNextBackbone(config or dinov3_convnext_large_config()), size_from)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, size_from: tuple[int, int] | None = None) -> SemanticEncoder:
        """Load a transformers DINOv3 ConvNeXt folder (``config.json`` + weights) as a backbone.

        The official folder is ``facebook/dinov3-convnext-large-pretrain-lvd1689m``; resolving a hub id
        to a local folder is the job of ``structsplat.weights``. Its ``DINOv3ConvNextModel`` final norm is
        not part of a backbone and is ignored.

        Args:
            path: local folder
            size_from: see the class docstring

        Returns:
            The frozen encoder, float32.

        Raises:
            FileNotFoundError: if ``path`` is not a folder with a ``config.json``.
        """
        from transformers import DINOv3ConvNextBackbone

        folder = os.fspath(path)
        if not os.path.isfile(os.path.join(folder, "config.json")):
            raise FileNotFoundError(
                f"{folder!r} is not a local transformers folder with config.json; resolve hub ids such as "
                f"{DINOV3_CONVNEXT_LARGE_ID!r} with structsplat.weights first")
        backbone = DINOv3ConvNextBackbone.from_pretrained(folder, dtype=torch.float32)
        return cls(backbone, size_from)

    @property
    def stage_channels(self) -> tuple[int, ...]:
        """Channels of the four stage maps."""
        return tuple(self.extractor.config.hidden_sizes)

    def train(self, mode: bool = True) -> SemanticEncoder:
        """Set the training flag of this module; the frozen backbone always stays in eval mode.

        Args:
            mode: training mode for this module

        Returns:
            ``self``.
        """
        super().train(mode)
        self.extractor.eval()
        return self

    def load_backbone_state_dict(self, state_dict: Mapping[str, torch.Tensor], strict: bool = True):
        """Load backbone parameters in either transformers naming (``stages.*`` or ``model.stages.*``).

        Args:
            state_dict: backbone parameters, e.g. the official ``sem_encoder.extractor.*`` entries with
                that prefix removed (name -> tensor)
            strict: passed to ``load_state_dict``

        Returns:
            The ``load_state_dict`` result (missing and unexpected keys).
        """
        prefixed = any(k.startswith(DINOV3_STAGES_PREFIXED) for k in self.extractor.state_dict())
        remapped = remap_dinov3_backbone(state_dict, prefixed=prefixed)
        return self.extractor.load_state_dict(remapped, strict=strict)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """Resize to the 32-multiple input size and normalise with the ImageNet statistics.

        Args:
            images: RGB in [0, 1] [B, S, 3, H, W]

        Returns:
            The encoder input [B, S, 3, H32, W32].
        """
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, S, 3, H, W], got {tuple(images.shape)}")
        b, s, _, h, w = images.shape
        size = semantic_input_size(*(self.size_from or (h, w)))
        x = resize_bilinear(images.reshape(b * s, 3, h, w), size)
        x = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        return x.view(b, s, 3, *size)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The four stage maps of every view.

        Args:
            images: RGB in [0, 1] [B, S, 3, H, W]

        Returns:
            Stage maps at strides 4, 8, 16 and 32 of the resized input (each [B, S, C_k, h_k, w_k]).
        """
        x = self.preprocess(images)
        b, s = x.shape[:2]
        dtype = next(self.extractor.parameters()).dtype  # preprocessed in float32, run in the weights' dtype
        hidden = self.extractor(x.flatten(0, 1).to(dtype), output_hidden_states=True).hidden_states
        if len(hidden) != 5:
            raise RuntimeError(f"expected 5 hidden states (input + 4 stages), got {len(hidden)}")
        maps = tuple(h.view(b, s, *h.shape[1:]) for h in hidden[1:])
        return maps  # type: ignore[return-value]
