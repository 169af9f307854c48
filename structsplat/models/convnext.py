"""The DINOv3 ConvNeXt backbone written with torch alone: transformers' ``DINOv3ConvNextBackbone``, same
modules, same parameter names (``model.stages.*``, the naming of transformers 5.27), same arithmetic.

Why: importing transformers' model code costs seconds (its modeling utilities pull in much of torch's
distributed and compiler stack), and a model built from a configuration (every preset, the bundled
``structsplat-lite`` included, and the meta-device builds that checkpoints are loaded into) needs none
of it. Only ``SemanticEncoder.from_pretrained`` (a transformers folder, the official DINOv3 download)
still goes through transformers. ``tests/models/test_convnext.py`` holds this module to transformers'
class: the same parameters from the same seed, the same stage maps bit for bit in float32 and bfloat16.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


@dataclass
class ConvNextConfig:
    """The fields of transformers' ``DINOv3ConvNextConfig`` that the backbone reads.

    Args:
        hidden_sizes: channels of the four stages
        depths: blocks per stage
        hidden_act: the blocks' activation (only "gelu", exact, as transformers' ``ACT2FN["gelu"]``)
        layer_norm_eps: LayerNorm epsilon
        layer_scale_init_value: initial layer-scale value
        drop_path_rate: stochastic depth rate of the last block (linear from 0)
        num_channels: input channels
        initializer_range: standard deviation of the convolution and linear weights at initialisation
    """

    hidden_sizes: list[int] = field(default_factory=lambda: [96, 192, 384, 768])
    depths: list[int] = field(default_factory=lambda: [3, 3, 9, 3])
    hidden_act: str = "gelu"
    layer_norm_eps: float = 1e-6
    layer_scale_init_value: float = 1e-6
    drop_path_rate: float = 0.0
    num_channels: int = 3
    initializer_range: float = 0.02

    @property
    def num_stages(self) -> int:
        return len(self.hidden_sizes)

    @classmethod
    def from_any(cls, config: Any) -> ConvNextConfig:
        """This config, or one with the same fields read from a transformers ``DINOv3ConvNextConfig``."""
        if isinstance(config, cls):
            return config
        return cls(hidden_sizes=list(config.hidden_sizes), depths=list(config.depths), hidden_act=config.hidden_act,
                   layer_norm_eps=config.layer_norm_eps, layer_scale_init_value=config.layer_scale_init_value,
                   drop_path_rate=config.drop_path_rate, num_channels=config.num_channels,
                   initializer_range=getattr(config, "initializer_range", 0.02) or 0.02)


class BackboneOutput(NamedTuple):
    """What the backbone returns (the fields of transformers' ``BackboneOutput`` that are used).

    Args:
        feature_maps: the four stage maps
        hidden_states: the input, then the four stage maps
    """

    feature_maps: tuple[torch.Tensor, ...]
    hidden_states: tuple[torch.Tensor, ...]


class ConvNextLayerNorm(nn.LayerNorm):
    """LayerNorm over the channels of channels-last input, or of channels-first input (permuted around it)."""

    def __init__(self, *args, data_format: str = "channels_last", **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if data_format not in ("channels_last", "channels_first"):
            raise NotImplementedError(f"Unsupported data format: {data_format}")
        self.data_format = data_format

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if self.data_format == "channels_first":
            return super().forward(features.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        return super().forward(features)


class GELU(nn.Module):
    """Exact GELU (transformers' ``GELUActivation``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(x)


class DropPath(nn.Module):
    """Stochastic depth per sample; identity outside training."""

    def __init__(self, drop_prob: float = 0.0) -> None:
        super().__init__()
        self.drop_prob = drop_prob

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.drop_prob == 0.0 or not self.training:
            return x
        keep = 1 - self.drop_prob
        mask = torch.floor(torch.rand((x.shape[0],) + (1,) * (x.ndim - 1), dtype=x.dtype, device=x.device) + keep)
        return x.div(keep) * mask


class ConvNextLayer(nn.Module):
    """One block: 7x7 depthwise conv, channels-last LayerNorm, 4x MLP with GELU, layer scale, residual."""

    def __init__(self, config: ConvNextConfig, channels: int, drop_path: float = 0.0) -> None:
        super().__init__()
        if config.hidden_act != "gelu":
            raise ValueError(f"only the gelu activation is supported, got {config.hidden_act!r}")
        self.depthwise_conv = nn.Conv2d(channels, channels, kernel_size=7, padding=3, groups=channels)
        self.layer_norm = ConvNextLayerNorm(channels, eps=config.layer_norm_eps)
        self.pointwise_conv1 = nn.Linear(channels, 4 * channels)
        self.activation_fn = GELU()
        self.pointwise_conv2 = nn.Linear(4 * channels, channels)
        self.gamma = nn.Parameter(torch.full((channels,), config.layer_scale_init_value), requires_grad=True)
        self.drop_path = DropPath(drop_path) if drop_path > 0.0 else nn.Identity()

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        residual = features
        features = self.depthwise_conv(features).permute(0, 2, 3, 1)
        features = self.pointwise_conv2(self.activation_fn(self.pointwise_conv1(self.layer_norm(features))))
        features = (features * self.gamma).permute(0, 3, 1, 2)
        return residual + self.drop_path(features)


class ConvNextStage(nn.Module):
    """Downsampling (a 4x4 stem for the first stage, else LayerNorm and a 2x2 conv), then the blocks."""

    def __init__(self, config: ConvNextConfig, stage_idx: int) -> None:
        super().__init__()
        out_channels = config.hidden_sizes[stage_idx]
        eps = config.layer_norm_eps
        if stage_idx == 0:
            self.downsample_layers = nn.ModuleList([
                nn.Conv2d(config.num_channels, out_channels, kernel_size=4, stride=4),
                ConvNextLayerNorm(out_channels, eps=eps, data_format="channels_first"),
            ])
        else:
            in_channels = config.hidden_sizes[stage_idx - 1]
            self.downsample_layers = nn.ModuleList([
                ConvNextLayerNorm(in_channels, eps=eps, data_format="channels_first"),
                nn.Conv2d(in_channels, out_channels, kernel_size=2, stride=2),
            ])
        first = sum(config.depths[:stage_idx])
        rates = np.linspace(0, config.drop_path_rate, sum(config.depths)).tolist()
        self.layers = nn.ModuleList(ConvNextLayer(config, out_channels, drop_path=rates[i])
                                    for i in range(first, first + config.depths[stage_idx]))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        for layer in self.downsample_layers:
            features = layer(features)
        for layer in self.layers:
            features = layer(features)
        return features


class ConvNextEncoder(nn.Module):
    """The stages, in order."""

    def __init__(self, config: ConvNextConfig) -> None:
        super().__init__()
        self.stages = nn.ModuleList(ConvNextStage(config, i) for i in range(config.num_stages))


class ConvNextBackbone(nn.Module):
    """transformers' ``DINOv3ConvNextBackbone`` (all four stages out), without transformers.

    Built as transformers builds it: torch's default initialisation as the modules are made, then the
    convolution and linear weights drawn from N(0, ``initializer_range``) in module order with zero biases,
    LayerNorms at one and zero, layer scales at ``layer_scale_init_value`` (nothing is drawn on the meta
    device).

    Args:
        config: the architecture (a ``ConvNextConfig`` or a transformers ``DINOv3ConvNextConfig``)
    """

    def __init__(self, config: Any) -> None:
        super().__init__()
        self.config = ConvNextConfig.from_any(config)
        self.model = ConvNextEncoder(self.config)
        self._init_weights()

    @torch.no_grad()
    def _init_weights(self) -> None:
        std = self.config.initializer_range
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.Linear)):
                if module.weight.is_meta:
                    continue
                module.weight.normal_(mean=0.0, std=std)
                if module.bias is not None:
                    module.bias.zero_()
            elif isinstance(module, nn.LayerNorm) and not module.weight.is_meta:
                module.weight.fill_(1.0)
                module.bias.zero_()
            elif isinstance(module, ConvNextLayer) and not module.gamma.is_meta:
                module.gamma.fill_(self.config.layer_scale_init_value)

    @property
    def dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    def forward(self, pixel_values: torch.Tensor, output_hidden_states: bool = True, **_: Any) -> BackboneOutput:
        """The four stage maps (strides 4, 8, 16, 32) of NCHW images.

        Args:
            pixel_values: normalised images [N, C, H, W]
            output_hidden_states: accepted for transformers' signature; the hidden states are always returned

        Returns:
            The stage maps, and the hidden states (the input, then the stage maps).
        """
        hidden = [pixel_values]
        for stage in self.model.stages:
            hidden.append(stage(hidden[-1]))
        return BackboneOutput(feature_maps=tuple(hidden[1:]), hidden_states=tuple(hidden))
