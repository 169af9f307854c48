"""Grouped DPT building blocks of the StructSplat Gaussian decoder.

The StructSplat decoder is VGGT's DPT head widened to ``groups`` = 5 parallel branches (depth, opacity,
colour, scale, rotation). Every convolution here is grouped, so branch ``i`` only ever sees channels
``[i * width, (i + 1) * width)`` of its input: the channel layout is ``(group, channel)``.

Module and attribute names (``conv_block.1``, ``resConfUnit1``, ``out_conv``, ``layer1_rn``,
``refinenet1`` ...) follow the official module tree so that the checkpoint's ``gaussian_predictor.*`` keys
load with ``strict=True``.

One behaviour differs from VGGT's ungrouped ``dpt_head``: there, the residual unit's first ReLU is
in-place, so its skip connection adds ``relu(x)``. The official grouped unit builds fresh, not-in-place
ReLUs, so its skip adds ``x`` itself. The golden fixture confirms the latter (see
``tests/models/test_decoder.py``).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

# F.interpolate indexes with 32-bit integers on some backends; the official code splits larger outputs
# along the batch dimension. Splitting along the batch is exact, so we do the same.
_INTERPOLATE_MAX_ELEMENTS = 1_610_612_736
# Output samples per band of the channels-last CPU resize.
_RESIZE_BLOCK = 32


@functools.lru_cache(maxsize=128)
def _resize_bands(n_in: int, n_out: int) -> tuple[tuple[int, int, int, int, torch.Tensor], ...]:
    """The 1-D antialiased ``align_corners=True`` bilinear resize ``n_in -> n_out`` as banded blocks.

    The weights are those of ``F.interpolate(..., antialias=True)`` itself, obtained in float64 by
    resizing the identity matrix. Outputs ``[o0, o1)`` only read inputs ``[i0, i1)``.

    Returns:
        ``(o0, o1, i0, i1, weights [o1 - o0, i1 - i0])`` for consecutive blocks of
        ``_RESIZE_BLOCK`` outputs (float64 weights)
    """
    eye = torch.eye(n_in, dtype=torch.float64).view(1, n_in, 1, n_in)
    m = F.interpolate(eye, size=(1, n_out), mode="bilinear", align_corners=True, antialias=True)[0, :, 0, :].T
    nonzero = m != 0
    first = nonzero.to(torch.int64).argmax(dim=1)
    last = n_in - 1 - nonzero.flip(1).to(torch.int64).argmax(dim=1)
    bands = []
    for o0 in range(0, n_out, _RESIZE_BLOCK):
        o1 = min(o0 + _RESIZE_BLOCK, n_out)
        i0, i1 = int(first[o0:o1].min()), int(last[o0:o1].max()) + 1
        bands.append((o0, o1, i0, i1, m[o0:o1, i0:i1].contiguous()))
    return tuple(bands)


def _resize_channels_last(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """The antialiased bilinear resize of a channels-last tensor, accumulated in float32 or float64.

    Same linear map as ``F.interpolate(x, size, mode="bilinear", align_corners=True, antialias=True)``
    (whose weights it uses), applied separably as products of the banded resize matrices with
    blocks of the ``[N, h, w, C]`` storage (widths first, then heights): the generic antialias
    kernel is slow on channels-last tensors and has no half-precision version. The result is
    channels-last, in the dtype of ``x``.
    """
    acc = torch.float64 if x.dtype == torch.float64 else torch.float32
    n, c, h, w = x.shape
    src = x.permute(0, 2, 3, 1).reshape(n * h, w, c)  # a view of the [N, h, w, C] storage
    rows = torch.empty(n * h, size[1], c, dtype=acc, device=x.device)
    for o0, o1, i0, i1, m in _resize_bands(w, size[1]):
        rows[:, o0:o1] = torch.matmul(m.to(acc), src[:, i0:i1].to(acc))
    rows = rows.view(n, h, size[1] * c)
    out = torch.empty(n, size[0], size[1], c, dtype=x.dtype, device=x.device)
    flat = out.view(n, size[0], size[1] * c)
    for o0, o1, i0, i1, m in _resize_bands(h, size[0]):
        m = m.to(acc)
        for i in range(n):
            flat[i, o0:o1] = torch.mm(m, rows[i, i0:i1])
    return out.permute(0, 3, 1, 2)


def resize_bilinear(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize with ``align_corners=True`` and ``antialias=True``, as everywhere in StructSplat.

    Float32/float64 maps go through ``F.interpolate`` (the official kernel); large outputs are
    computed in batch chunks (exact: every sample is resized independently). Half precision on the
    CPU, which that kernel does not support, is resized in float32: channels-last maps by
    ``_resize_channels_last`` (the same weights; the layout is kept), others by ``F.interpolate``
    on a float32 copy, and cast back.

    Args:
        x: feature maps [N, C, h, w]
        size: output height and width (H, W)

    Returns:
        The resized maps [N, C, H, W].
    """
    size = (int(size[0]), int(size[1]))
    if tuple(x.shape[-2:]) == size:
        # align_corners=True maps every output pixel onto its input pixel: the resize is the identity.
        return x
    if x.device.type == "cpu" and x.dtype in (torch.bfloat16, torch.float16):
        # The antialiased CPU kernel has no half-precision version: resize in float32.
        if x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous():
            return _resize_channels_last(x, size)
        return resize_bilinear(x.float(), size).to(x.dtype)
    elements = size[0] * size[1] * x.shape[0] * x.shape[1]
    if elements <= _INTERPOLATE_MAX_ELEMENTS:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True, antialias=True)
    chunks = torch.chunk(x, elements // _INTERPOLATE_MAX_ELEMENTS + 1, dim=0)
    return torch.cat(
        [F.interpolate(c, size=size, mode="bilinear", align_corners=True, antialias=True) for c in chunks]
    )


def grouped_conv(in_channels: int, out_channels: int, kernel_size: int, groups: int, *, bias: bool = True,
                 padding_mode: str = "zeros") -> nn.Conv2d:
    """A stride-1 grouped convolution with "same" padding.

    Args:
        in_channels: input channels, all groups together (groups * per-group width)
        out_channels: output channels, all groups together
        kernel_size: 1 or 3
        groups: number of independent branches
        bias: whether the convolution has a bias
        padding_mode: ``"zeros"`` (official) or another ``nn.Conv2d`` padding mode

    Returns:
        The convolution module.
    """
    return nn.Conv2d(in_channels, out_channels, kernel_size, stride=1, padding=kernel_size // 2, bias=bias,
                     groups=groups, padding_mode=padding_mode)


class ResidualConvUnit(nn.Module):
    """Grouped pre-activation residual unit: ``x + conv(relu(conv(relu(x))))``.

    ``conv_block`` is ``[ReLU, Conv3x3, ReLU, Conv3x3]`` so that its parameters are named
    ``conv_block.1.*`` and ``conv_block.3.*`` as in the official checkpoint. The skip adds the input
    itself, not its ReLU (see the module docstring).

    Args:
        channels: channels of input and output, all groups together
        groups: number of independent branches
        padding_mode: padding mode of both 3x3 convolutions
    """

    def __init__(self, channels: int, groups: int, padding_mode: str = "zeros") -> None:
        super().__init__()
        self.conv_block = nn.Sequential(
            nn.ReLU(inplace=False),
            grouped_conv(channels, channels, 3, groups, padding_mode=padding_mode),
            nn.ReLU(inplace=True),
            grouped_conv(channels, channels, 3, groups, padding_mode=padding_mode),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the unit.

        Args:
            x: feature maps [N, C, h, w]

        Returns:
            ``x`` plus the residual branch [N, C, h, w].
        """
        out = self.conv_block(x)
        return out.add_(x)


class FeatureFusionBlock(nn.Module):
    """Grouped RefineNet fusion block of the DPT decoder.

    ``out = out_conv(resize(rcu2(x + rcu1(skip))))``; the deepest block has no skip input and no
    ``resConfUnit1``. The resize goes to the given size, or doubles the size when none is given (the
    shallowest block, whose ``out_conv`` is a 3x3 instead of a 1x1 convolution).

    Args:
        channels: channels of inputs and output, all groups together (features * groups)
        groups: number of independent branches
        has_skip: whether the block fuses a skip input through ``resConfUnit1``
        shallow: whether this is the shallowest block (3x3 ``out_conv``)
        padding_mode: padding mode of the 3x3 convolutions
    """

    def __init__(self, channels: int, groups: int, *, has_skip: bool = True, shallow: bool = False,
                 padding_mode: str = "zeros") -> None:
        super().__init__()
        if shallow:
            self.out_conv = grouped_conv(channels, channels, 3, groups, padding_mode=padding_mode)
        else:
            self.out_conv = grouped_conv(channels, channels, 1, groups)
        self.has_skip = has_skip
        if has_skip:
            self.resConfUnit1 = ResidualConvUnit(channels, groups, padding_mode)
        self.resConfUnit2 = ResidualConvUnit(channels, groups, padding_mode)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None,
                size: tuple[int, int] | None = None) -> torch.Tensor:
        """Fuse, refine, resize and project.

        Args:
            x: output of the deeper block (or the deepest level) [N, C, h, w]
            skip: this level's features, required exactly when ``has_skip`` [N, C, h, w]
            size: output height and width; ``None`` doubles h and w (H, W)

        Returns:
            The fused maps [N, C, H, W].
        """
        if self.has_skip:
            if skip is None:
                raise ValueError("this fusion block needs a skip input")
            x = self.resConfUnit1(skip).add_(x)  # = x + rcu1(skip), without another buffer
        elif skip is not None:
            raise ValueError("this fusion block has no skip input")
        x = self.resConfUnit2(x)
        if size is None:
            size = (x.shape[-2] * 2, x.shape[-1] * 2)
        return self.out_conv(resize_bilinear(x, size))


class DPTScratch(nn.Module):
    """The "scratch" part of the DPT decoder: per-level 3x3 convolutions and the four fusion blocks.

    ``layer{k}_rn`` maps level k-1's ``out_channels[k-1] * groups`` channels to ``features * groups``
    (grouped, no bias). ``refinenet4`` starts from the deepest level; ``refinenet3..1`` each fuse one
    shallower level. The parameters are named as in the official checkpoint (``scratch.layer1_rn``,
    ``scratch.refinenet1.out_conv`` ...).

    Args:
        out_channels: per-group channels of the four levels (4 values)
        features: per-group channels of the fusion path
        groups: number of independent branches
        padding_mode: padding mode of the 3x3 convolutions
    """

    def __init__(self, out_channels: tuple[int, ...], features: int, groups: int,
                 padding_mode: str = "zeros") -> None:
        super().__init__()
        if len(out_channels) != 4:
            raise ValueError(f"the DPT decoder has 4 levels, got out_channels={out_channels}")
        width = features * groups
        self.layer1_rn = grouped_conv(out_channels[0] * groups, width, 3, groups, bias=False,
                                      padding_mode=padding_mode)
        self.layer2_rn = grouped_conv(out_channels[1] * groups, width, 3, groups, bias=False,
                                      padding_mode=padding_mode)
        self.layer3_rn = grouped_conv(out_channels[2] * groups, width, 3, groups, bias=False,
                                      padding_mode=padding_mode)
        self.layer4_rn = grouped_conv(out_channels[3] * groups, width, 3, groups, bias=False,
                                      padding_mode=padding_mode)
        self.refinenet1 = FeatureFusionBlock(width, groups, shallow=True, padding_mode=padding_mode)
        self.refinenet2 = FeatureFusionBlock(width, groups, padding_mode=padding_mode)
        self.refinenet3 = FeatureFusionBlock(width, groups, padding_mode=padding_mode)
        self.refinenet4 = FeatureFusionBlock(width, groups, has_skip=False, padding_mode=padding_mode)

    def forward(self, levels: list[torch.Tensor], trace: list[torch.Tensor] | None = None) -> torch.Tensor:
        """Fuse the four levels, deepest first.

        Args:
            levels: level maps, shallowest first; level k has ``out_channels[k] * groups`` channels
                (4 tensors [N, C_k, h_k, w_k])
            trace: optional list that receives the outputs of refinenet4, 3, 2 and 1, in that order
                (4 tensors [N, features * groups, h, w])

        Returns:
            The fused maps at twice the shallowest level's size [N, features * groups, 2 h_0, 2 w_0].
        """
        l1, l2, l3, l4 = levels
        r1 = self.layer1_rn(l1)
        r2 = self.layer2_rn(l2)
        r3 = self.layer3_rn(l3)
        r4 = self.layer4_rn(l4)
        out = self.refinenet4(r4, size=tuple(r3.shape[-2:]))
        if trace is not None:
            trace.append(out)
        out = self.refinenet3(out, r3, size=tuple(r2.shape[-2:]))
        if trace is not None:
            trace.append(out)
        out = self.refinenet2(out, r2, size=tuple(r1.shape[-2:]))
        if trace is not None:
            trace.append(out)
        out = self.refinenet1(out, r1)
        if trace is not None:
            trace.append(out)
        return out
