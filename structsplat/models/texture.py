"""Full-resolution stage of the Gaussian head: texture encoder, prediction layers and activations.

After the DPT decoder has produced ``features * 5`` channels at the image resolution, StructSplat

1. injects image texture (``TextureEncoder``): an ungrouped 3x3 convolution (no bias) from the raw RGB
   image in [0, 1] (not normalised) to ``features * 5`` channels, then a grouped residual unit; the
   result is added to the decoder output and passed through a second grouped residual unit;
2. projects each of the 5 groups to ``conv_features`` channels (``proj``: grouped 1x1 + exact GELU);
3. predicts ``7 * c`` channels per group with one 3x3 convolution each (``output_convs``), c = 1, 1, 3,
   3, 4 for depth, opacity, colour, scale and rotation; channel ``g * c + k`` is component k of the
   per-pixel Gaussian g;
4. activates the raw maps (the ``activate_*`` functions below).

Names follow the official module tree (``tex_encoder.img_res_conv_block.0``,
``tex_encoder.output_res_conv_block``, ``proj.0``, ``output_convs.i``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from structsplat.models.dpt_blocks import ResidualConvUnit

#: Components per Gaussian of the five prediction groups: depth, opacity, colour, scale, rotation.
GAUSSIAN_COMPONENTS: tuple[int, int, int, int, int] = (1, 1, 3, 3, 4)
#: Number of prediction groups (the decoder's convolution groups).
NUM_GROUPS: int = len(GAUSSIAN_COMPONENTS)

_LN2 = math.log(2.0)


class TextureEncoder(nn.Module):
    """Adds image texture to the decoder output at full resolution.

    ``out = rcu_out(rcu_img(conv(image)) + decoded)``, where ``conv`` is ungrouped (3 to
    ``features * groups`` channels, no bias) and both residual units are grouped.

    Args:
        features: per-group channels of the decoder output
        groups: number of prediction groups
        padding_mode: padding mode of all 3x3 convolutions
    """

    def __init__(self, features: int, groups: int = NUM_GROUPS, padding_mode: str = "zeros") -> None:
        super().__init__()
        width = features * groups
        self.img_res_conv_block = nn.Sequential(
            nn.Conv2d(3, width, kernel_size=3, stride=1, padding=1, bias=False, padding_mode=padding_mode),
            ResidualConvUnit(width, groups, padding_mode),
        )
        self.output_res_conv_block = ResidualConvUnit(width, groups, padding_mode)

    def forward(self, decoded: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """Inject the texture of ``image`` into ``decoded``.

        Args:
            decoded: decoder output at image resolution [N, features * groups, H, W]
            image: RGB in [0, 1], not normalised [N, 3, H, W]

        Returns:
            The texture-enhanced maps [N, features * groups, H, W].
        """
        return self.fuse(self.encode_image(image), decoded)

    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """The image branch ``rcu_img(conv(image))``, which does not depend on the decoder.

        Args:
            image: RGB in [0, 1], not normalised [N, 3, H, W]

        Returns:
            The texture maps [N, features * groups, H, W] (the layout of the weights).
        """
        conv, unit = self.img_res_conv_block
        if image.device.type == "cpu" and conv.weight.is_contiguous() and conv.padding_mode == "zeros":
            # oneDNN's 3-channel convolution is several times faster channels-last (same result); the
            # maps go back to the layout of the weights.
            texture = F.conv2d(image.contiguous(memory_format=torch.channels_last),
                               conv.weight.contiguous(memory_format=torch.channels_last), None, 1, 1)
            texture = texture.contiguous()
        else:
            texture = conv(image)
        return unit(texture)

    def fuse(self, texture: torch.Tensor, decoded: torch.Tensor) -> torch.Tensor:
        """``rcu_out(texture + decoded)``; the sum is written into ``texture``.

        Args:
            texture: output of ``encode_image`` (overwritten) [N, features * groups, H, W]
            decoded: decoder output at image resolution [N, features * groups, H, W]

        Returns:
            The texture-enhanced maps [N, features * groups, H, W].
        """
        return self.output_res_conv_block(texture.add_(decoded))


def conv_features_for(features: int) -> int:
    """Per-group width of the prediction layers: 64 when ``features >= 64``, else 16 (official rule).

    Args:
        features: per-group channels of the decoder output

    Returns:
        The per-group width of ``proj``'s output.
    """
    return 64 if features >= 64 else 16


def make_proj(features: int, conv_features: int, groups: int = NUM_GROUPS) -> nn.Sequential:
    """The grouped 1x1 projection followed by exact GELU (parameters ``proj.0.*``).

    Args:
        features: per-group input channels
        conv_features: per-group output channels
        groups: number of prediction groups

    Returns:
        ``nn.Sequential(Conv2d, GELU)``.
    """
    return nn.Sequential(
        nn.Conv2d(features * groups, conv_features * groups, kernel_size=1, groups=groups),
        nn.GELU(),
    )


def make_output_convs(conv_features: int, gaussians_per_pixel: int,
                      padding_mode: str = "zeros") -> nn.ModuleList:
    """One 3x3 convolution per prediction group, ``conv_features`` to ``gaussians_per_pixel * c``.

    Args:
        conv_features: per-group input channels
        gaussians_per_pixel: Gaussians predicted per pixel (7 in the official model)
        padding_mode: padding mode of the convolutions

    Returns:
        The five convolutions, in the order depth, opacity, colour, scale, rotation.
    """
    return nn.ModuleList(
        nn.Conv2d(conv_features, gaussians_per_pixel * c, kernel_size=3, stride=1, padding=1,
                  padding_mode=padding_mode)
        for c in GAUSSIAN_COMPONENTS
    )


def activate_depth(raw: torch.Tensor) -> torch.Tensor:
    """Depth along the pixel ray: ``2 * softplus(x, beta=2 ln 2)`` (1 at x = 0, always > 0).

    Args:
        raw: pre-activation depth [...]

    Returns:
        Positive depths [...].
    """
    return F.softplus(raw, beta=2.0 * _LN2).mul_(2.0)


def activate_opacity(raw: torch.Tensor) -> torch.Tensor:
    """Opacity probability: ``sigmoid(x - 2)``.

    Args:
        raw: pre-activation opacity [...]

    Returns:
        Opacities in (0, 1) [...].
    """
    return torch.sigmoid(raw - 2.0)


def activate_color(raw: torch.Tensor) -> torch.Tensor:
    """Direct linear RGB: ``0.25 * x`` (no SH offset, unclamped).

    Args:
        raw: pre-activation colour [..., 3, H, W]

    Returns:
        RGB colours [..., 3, H, W].
    """
    return raw * 0.25


def activate_scale(raw: torch.Tensor, scale_modifier: float) -> torch.Tensor:
    """Linear scale: ``softplus(x, beta=ln 2) * scale_modifier`` (equals the modifier at x = 0).

    Args:
        raw: pre-activation scale [..., 3, H, W]
        scale_modifier: global scale factor (0.005 in the official configuration)

    Returns:
        Positive linear scales [..., 3, H, W].
    """
    return F.softplus(raw, beta=_LN2).mul_(scale_modifier)


def activate_rotation(raw: torch.Tensor, dim: int = -3) -> torch.Tensor:
    """Unit quaternion (w, x, y, z, camera frame): ``F.normalize`` over the four components.

    Args:
        raw: pre-activation quaternion maps with the 4 components along ``dim`` [..., 4, H, W]
        dim: the component dimension

    Returns:
        Unit quaternions [..., 4, H, W].
    """
    return F.normalize(raw, dim=dim)
