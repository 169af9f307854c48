"""The StructSplat Gaussian head: grouped DPT decoder with semantic fusion, texture and prediction layers.

``GaussianHead`` is the equivalent of the official ``GroupGaussianPredictor`` (with its
``GroupDPTHeadForDinoV3CL`` decoder); its parameter names are the checkpoint's ``gaussian_predictor.*``
keys without that prefix, so ``head.load_state_dict(..., strict=True)`` works on the official weights.

Data flow for each view (see the fixture README for the full description):

- level k in 0..3 takes aggregator layer ``intermediate_layer_idx[k]``'s patch tokens (frame | global,
  ``dim_in`` channels), applies the shared LayerNorm ``norm``, the ungrouped 1x1 ``projects[k]`` to
  ``out_channels[k] * 5`` and the grouped ``resize_layers[k]`` (x4, x2, x1, x1/2);
- the semantic stage-k map gets the channels-last LayerNorm ``sem_norms[k]``, the ungrouped 1x1
  ``sem_projects[k]`` and a bilinear resize to the geometry map; both are concatenated per group and
  the grouped 1x1 ``projects2[k]`` maps ``2 * out_channels[k]`` back to ``out_channels[k]`` per group;
- ``scratch`` fuses the four levels (RefineNet, deepest first), and a bilinear resize brings the result
  to the image size;
- ``tex_encoder``, ``proj`` and ``output_convs`` (``structsplat.models.texture``) produce the raw maps,
  which are activated into camera-space Gaussian maps.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields

import torch
import torch.nn.functional as F
from torch import nn

from structsplat.models.dpt_blocks import DPTScratch, resize_bilinear
from structsplat.models.texture import (
    GAUSSIAN_COMPONENTS,
    NUM_GROUPS,
    TextureEncoder,
    activate_color,
    activate_depth,
    activate_opacity,
    activate_rotation,
    activate_scale,
    conv_features_for,
    make_output_convs,
    make_proj,
)


@dataclass(frozen=True)
class GaussianHeadConfig:
    """Constructor arguments of ``GaussianHead``.

    Args:
        dim_in: channels of an aggregator token (frame | global, 2 * embed_dim)
        patch_size: ViT patch size of the aggregator; image sides must be multiples of it
        features: per-group channels of the fusion path (``channels`` in the official config)
        out_channels: per-group channels of the four token levels
        intermediate_layer_idx: aggregator layers used as the four levels
        sem_channels: channels of the four semantic (DINOv3 ConvNeXt) stages
        gaussians_per_pixel: Gaussians predicted per pixel, each at its own depth on the pixel ray
        padding_mode: padding mode of every 3x3 convolution (the official config uses ``"zeros"``)
        with_tex_encoder: whether the texture encoder is used (official: True)
        scale_modifier: factor applied to the activated scales (``gs_setting.scale_modifier``)
    """

    dim_in: int = 2048
    patch_size: int = 14
    features: int = 256
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, int, int, int] = (4, 11, 17, 23)
    sem_channels: tuple[int, int, int, int] = (192, 384, 768, 1536)
    gaussians_per_pixel: int = 7
    padding_mode: str = "zeros"
    with_tex_encoder: bool = True
    scale_modifier: float = 0.005

    @classmethod
    def official(cls) -> GaussianHeadConfig:
        """The official dl3dv configuration (VGGT-1B tokens, DINOv3 ConvNeXt-L, 213,492,244 parameters)."""
        return cls()

    @classmethod
    def fixture_small(cls) -> GaussianHeadConfig:
        """The small configuration of the ``structsplat_small`` golden fixture (760,508 parameters)."""
        return cls(dim_in=64, features=24, out_channels=(8, 16, 32, 32), intermediate_layer_idx=(0, 1, 2, 3),
                   sem_channels=(16, 32, 64, 128))

    @property
    def conv_features(self) -> int:
        """Per-group width of the prediction layers (64 when ``features >= 64``, else 16)."""
        return conv_features_for(self.features)


@dataclass
class RawGaussianMaps:
    """Pre-activation outputs of ``output_convs``, reshaped ``(b s) (g c) h w -> b s g c h w``.

    Args:
        depth: [B, S, G, 1, H, W]
        opacity: [B, S, G, 1, H, W]
        color: [B, S, G, 3, H, W]
        scale: [B, S, G, 3, H, W]
        rotation: [B, S, G, 4, H, W]
    """

    depth: torch.Tensor
    opacity: torch.Tensor
    color: torch.Tensor
    scale: torch.Tensor
    rotation: torch.Tensor


@dataclass
class GaussianMaps:
    """Activated per-pixel Gaussians in each view's camera frame (G Gaussians per pixel).

    Args:
        depth: depth along the pixel ray, > 0 [B, S, G, H, W]
        opacity: opacity in (0, 1) [B, S, G, H, W]
        color: direct linear RGB, unclamped [B, S, G, 3, H, W]
        scale: linear scales, ``scale_modifier`` applied [B, S, G, 3, H, W]
        rotation: unit quaternions w, x, y, z in the camera frame [B, S, G, 4, H, W]
        raw: the pre-activation maps, when requested
    """

    depth: torch.Tensor
    opacity: torch.Tensor
    color: torch.Tensor
    scale: torch.Tensor
    rotation: torch.Tensor
    raw: RawGaussianMaps | None = None


@dataclass
class DecoderTrace:
    """Intermediate tensors of one ``GaussianHead`` pass, filled when passed to ``forward``.

    Every tensor keeps the view axes [B, S, ...]. ``levels_fused[k]`` is level k after semantic fusion
    (the input of ``scratch.layer{k+1}_rn``); ``refinenet[j]`` is the output of ``scratch.refinenet{4-j}``.

    Args:
        levels_fused: 4 tensors [B, S, out_channels[k] * 5, h_k, w_k]
        refinenet: outputs of refinenet4, 3, 2, 1 (4 tensors [B, S, features * 5, h, w])
        decoder_out: decoder output resized to the image, before the texture encoder
            [B, S, features * 5, H, W]
        tex_out: texture encoder output [B, S, features * 5, H, W]
        proj_out: ``proj`` output (after GELU) [B, S, conv_features * 5, H, W]
    """

    levels_fused: list[torch.Tensor] = field(default_factory=list)
    refinenet: list[torch.Tensor] = field(default_factory=list)
    decoder_out: torch.Tensor | None = None
    tex_out: torch.Tensor | None = None
    proj_out: torch.Tensor | None = None

    def _extend(self, parts: list[DecoderTrace]) -> None:
        """Concatenate per-chunk traces along the view axis into ``self``."""
        for f in fields(self):
            values = [getattr(p, f.name) for p in parts]
            if isinstance(values[0], list):
                setattr(self, f.name, [torch.cat(items, dim=1) for items in zip(*values, strict=True)])
            elif values[0] is not None:
                setattr(self, f.name, torch.cat(values, dim=1))


def _views(x: torch.Tensor, b: int) -> torch.Tensor:
    """View a [(B S), ...] tensor as [B, S, ...]."""
    return x.view(b, x.shape[0] // b, *x.shape[1:])


class GroupDPTDecoder(nn.Module):
    """Grouped DPT decoder with per-level semantic fusion (official ``GroupDPTHeadForDinoV3CL``).

    Args:
        cfg: head configuration
    """

    def __init__(self, cfg: GaussianHeadConfig) -> None:
        super().__init__()
        g, oc = NUM_GROUPS, cfg.out_channels
        self.patch_size = cfg.patch_size
        self.out_channels = tuple(oc)
        self.intermediate_layer_idx = tuple(cfg.intermediate_layer_idx)
        self.norm = nn.LayerNorm(cfg.dim_in)
        self.projects = nn.ModuleList(nn.Conv2d(cfg.dim_in, c * g, kernel_size=1) for c in oc)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(oc[0] * g, oc[0] * g, kernel_size=4, stride=4, groups=g),
            nn.ConvTranspose2d(oc[1] * g, oc[1] * g, kernel_size=2, stride=2, groups=g),
            nn.Identity(),
            nn.Conv2d(oc[3] * g, oc[3] * g, kernel_size=3, stride=2, padding=1, groups=g,
                      padding_mode=cfg.padding_mode),
        ])
        self.scratch = DPTScratch(oc, cfg.features, g, cfg.padding_mode)
        self.sem_projects = nn.ModuleList(nn.Conv2d(s, c * g, kernel_size=1) for s, c in zip(cfg.sem_channels, oc, strict=True))
        self.projects2 = nn.ModuleList(nn.Conv2d(2 * c * g, c * g, kernel_size=1, groups=g) for c in oc)
        self.sem_norms = nn.ModuleList(nn.LayerNorm(s) for s in cfg.sem_channels)

    def _level(self, k: int, tokens: torch.Tensor, sem: torch.Tensor, patch_hw: tuple[int, int]) -> torch.Tensor:
        """Geometry branch, semantic branch and per-group fusion of level k.

        Args:
            k: level index
            tokens: patch tokens of the chosen aggregator layer [N, P, dim_in]
            sem: semantic stage-k map [N, C_sem, h_s, w_s]
            patch_hw: patch grid (h', w') with h' * w' = P

        Returns:
            The fused level [N, out_channels[k] * 5, h_k, w_k].
        """
        n = tokens.shape[0]
        x = self.norm(tokens).transpose(1, 2).reshape(n, -1, *patch_hw)
        x = self.resize_layers[k](self.projects[k](x))
        s = self.sem_norms[k](sem.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        s = resize_bilinear(self.sem_projects[k](s), tuple(x.shape[-2:]))
        g, c = NUM_GROUPS, self.out_channels[k]
        h, w = x.shape[-2:]
        proj = self.projects2[k]
        if x.dtype in (torch.bfloat16, torch.float16) and x.is_contiguous(memory_format=torch.channels_last) \
                and not x.is_contiguous():
            # Half-precision channels-last maps (the bf16 path): the per-group concatenation would copy
            # both maps through NCHW; apply each group's geometry and semantic halves of the 1x1 weights
            # separately and add instead. (float32 keeps the official concatenation and its rounding.)
            out = F.conv2d(x, proj.weight[:, :c], proj.bias, groups=g)
            return out.add_(F.conv2d(s.contiguous(memory_format=torch.channels_last), proj.weight[:, c:], None,
                                     groups=g))
        fused = torch.cat([x.reshape(n, g, c, h, w), s.reshape(n, g, c, h, w)], dim=2)
        return proj(fused.view(n, 2 * g * c, h, w))

    def forward(self, tokens: Sequence[torch.Tensor] | Mapping[int, torch.Tensor],
                sem_features: Sequence[torch.Tensor], image_hw: tuple[int, int], patch_start_idx: int,
                trace: DecoderTrace | None = None) -> torch.Tensor:
        """Decode one chunk of views to ``features * 5`` channels at the image resolution.

        Args:
            tokens: aggregator output list or layer -> tokens mapping, indexed by
                ``intermediate_layer_idx`` (each [B, S, patch_start_idx + P, dim_in])
            sem_features: the four semantic stage maps (each [B, S, C_k, h_k, w_k])
            image_hw: image height and width, multiples of ``patch_size`` (H, W)
            patch_start_idx: index of the first patch token
            trace: optional trace that receives ``levels_fused``, ``refinenet`` and ``decoder_out``

        Returns:
            The decoded maps [B * S, features * 5, H, W].
        """
        ph, pw = image_hw[0] // self.patch_size, image_hw[1] // self.patch_size
        levels = []
        for k, layer in enumerate(self.intermediate_layer_idx):
            t = tokens[layer][:, :, patch_start_idx:]
            b, s = t.shape[:2]
            if t.shape[2] != ph * pw:
                raise ValueError(f"layer {layer} has {t.shape[2]} patch tokens, expected {ph}x{pw}")
            levels.append(self._level(k, t.reshape(b * s, ph * pw, t.shape[-1]), sem_features[k].flatten(0, 1),
                                      (ph, pw)))
        fused_trace: list[torch.Tensor] | None = [] if trace is not None else None
        out = resize_bilinear(self.scratch(levels, fused_trace), (ph * self.patch_size, pw * self.patch_size))
        if trace is not None:
            b = tokens[self.intermediate_layer_idx[0]].shape[0]
            trace.levels_fused = [_views(x, b) for x in levels]
            trace.refinenet = [_views(x, b) for x in fused_trace]
            trace.decoder_out = _views(out, b)
        return out


def _select_views(tokens: Sequence[torch.Tensor] | Mapping[int, torch.Tensor],
                  views: slice) -> list[torch.Tensor] | dict[int, torch.Tensor]:
    """A chunk of views of every token layer; accepts a list or a layer -> tokens mapping."""
    if isinstance(tokens, Mapping):
        return {k: t[:, views] for k, t in tokens.items()}
    return [t[:, views] for t in tokens]


class GaussianHead(nn.Module):
    """StructSplat's Gaussian predictor (official ``GroupGaussianPredictor``).

    The head computes in the dtype of its parameters; inputs are cast to it and the raw maps are
    returned in float32, so the activations always run in float32. On CPUs with AMX, casting the
    module with ``.to(torch.bfloat16, memory_format=torch.channels_last)`` makes the grouped
    convolutions several times faster (about 1% relative error); float32 reproduces the official
    numerics.

    Args:
        cfg: head configuration; ``GaussianHeadConfig.official()`` for the released checkpoint
    """

    def __init__(self, cfg: GaussianHeadConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or GaussianHeadConfig.official()
        self.cfg = cfg
        self.gaussian_decoder = GroupDPTDecoder(cfg)
        if cfg.with_tex_encoder:
            self.tex_encoder = TextureEncoder(cfg.features, NUM_GROUPS, cfg.padding_mode)
        self.proj = make_proj(cfg.features, cfg.conv_features, NUM_GROUPS)
        self.output_convs = make_output_convs(cfg.conv_features, cfg.gaussians_per_pixel, cfg.padding_mode)

    def forward(self, tokens: Sequence[torch.Tensor] | Mapping[int, torch.Tensor], images: torch.Tensor,
                patch_start_idx: int,
                sem_features: Sequence[torch.Tensor], *, return_raw: bool = False,
                trace: DecoderTrace | None = None, frames_chunk_size: int | None = 8) -> GaussianMaps:
        """Predict per-pixel camera-space Gaussians for every view.

        Views are independent here, so they are processed in chunks of ``frames_chunk_size`` to bound
        memory; the result does not depend on the chunk size.

        Args:
            tokens: aggregator output list (at least ``max(intermediate_layer_idx) + 1`` entries), or
                a layer -> tokens mapping holding the ``intermediate_layer_idx`` layers (each
                [B, S, patch_start_idx + P, dim_in])
            images: RGB in [0, 1], sides multiples of ``patch_size`` [B, S, 3, H, W]
            patch_start_idx: index of the first patch token (5 for VGGT: camera + 4 registers)
            sem_features: the four semantic stage maps (each [B, S, C_k, h_k, w_k])
            return_raw: also return the pre-activation maps
            trace: optional ``DecoderTrace`` to fill with intermediates
            frames_chunk_size: views per chunk; ``None`` processes all views at once

        Returns:
            The activated Gaussian maps (with ``raw`` when requested).
        """
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, S, 3, H, W], got {tuple(images.shape)}")
        s, h, w = images.shape[1], images.shape[3], images.shape[4]
        if h % self.cfg.patch_size or w % self.cfg.patch_size:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {self.cfg.patch_size}")
        if len(sem_features) != 4:
            raise ValueError(f"expected 4 semantic feature maps, got {len(sem_features)}")
        step = s if not frames_chunk_size or frames_chunk_size >= s else frames_chunk_size
        raws, traces = [], []
        for start in range(0, s, step):
            views = slice(start, min(start + step, s))
            part = DecoderTrace() if trace is not None else None
            raws.append(self._raw_chunk(_select_views(tokens, views), images[:, views], patch_start_idx,
                                        [f[:, views] for f in sem_features], part))
            traces.append(part)
        if len(raws) == 1:
            raw = raws[0]
        else:
            raw = RawGaussianMaps(*(torch.cat([getattr(r, f.name) for r in raws], dim=1)
                                    for f in fields(RawGaussianMaps)))
        if trace is not None:
            trace._extend(traces)
        return self.activate(raw, keep_raw=return_raw)

    def _raw_chunk(self, tokens: list[torch.Tensor] | dict[int, torch.Tensor], images: torch.Tensor,
                   patch_start_idx: int,
                   sem_features: list[torch.Tensor], trace: DecoderTrace | None) -> RawGaussianMaps:
        """Raw maps of one chunk of views (arguments as in ``forward``)."""
        b, s, _, h, w = images.shape
        dtype = self.proj[0].weight.dtype
        tokens = ({k: t.to(dtype) for k, t in tokens.items()} if isinstance(tokens, Mapping)
                  else [t.to(dtype) for t in tokens])
        sem_features = [f.to(dtype) for f in sem_features]
        # the texture branch first: the decoder's full-resolution output then lives only until the fusion
        texture = (self.tex_encoder.encode_image(images.reshape(b * s, 3, h, w).to(dtype))
                   if self.cfg.with_tex_encoder else None)
        x = self.gaussian_decoder(tokens, sem_features, (h, w), patch_start_idx, trace)
        if texture is not None:
            texture.add_(x)
            del x
            x = self.tex_encoder.output_res_conv_block(texture)
            del texture
            if trace is not None:
                trace.tex_out = _views(x, b)
        x = self.proj(x)
        if trace is not None:
            trace.proj_out = _views(x, b)
        cf, gpp = self.cfg.conv_features, self.cfg.gaussians_per_pixel
        outs = []
        for i, (conv, c) in enumerate(zip(self.output_convs, GAUSSIAN_COMPONENTS, strict=True)):
            y = conv(x[:, i * cf:(i + 1) * cf]).float()
            outs.append(y.view(b, s, gpp, c, h, w))
        return RawGaussianMaps(*outs)

    def activate(self, raw: RawGaussianMaps, keep_raw: bool = False) -> GaussianMaps:
        """Apply the official activations to raw maps.

        Args:
            raw: pre-activation maps (each [B, S, G, c, H, W])
            keep_raw: attach ``raw`` to the result

        Returns:
            The activated maps.
        """
        return GaussianMaps(
            depth=activate_depth(raw.depth.squeeze(3)),
            opacity=activate_opacity(raw.opacity.squeeze(3)),
            color=activate_color(raw.color),
            scale=activate_scale(raw.scale, self.cfg.scale_modifier),
            rotation=activate_rotation(raw.rotation, dim=3),
            raw=raw if keep_raw else None,
        )
