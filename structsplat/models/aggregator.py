"""The geometry encoder: VGGT's alternating-attention aggregator.

Pipeline for images [B, S, 3, H, W] in [0, 1]:

1. ImageNet normalisation inside the model (non-persistent buffers ``_resnet_mean/_resnet_std``).
2. DINOv2 ViT patch embed on every frame -> patch tokens [B*S, Hp*Wp, C].
3. Per frame, prepend one camera token and R register tokens. Both are learned with two slots:
   slot 0 for the first frame of each batch element, slot 1 for frames 1..S-1. The token layout
   of a frame is ``[camera, registers(R), patches(Hp*Wp, row-major)]``, so patches start at
   ``patch_start_idx = 1 + R``.
4. ``depth`` rounds of a frame block (attention within each frame, tokens [B*S, P, C]) followed by
   a global block (attention across all frames, tokens [B, S*P, C]); both use 2D RoPE on the
   per-frame positions (the global layout simply concatenates them; there is no frame embedding).
5. Layer i's output is ``cat(frame_out_i, global_out_i)`` [B, S, P, 2C]. Only the layers listed in
   ``output_layers`` (plus the last one, which the camera head reads) are kept in memory.

Parameter names match the official checkpoint keys ``aggregator.*`` (see
``tests/fixtures/vggt_small/keys_vggt_1b.json``), so ``load_state_dict(strict=True)`` works on
the ``aggregator.`` sub-dict with the prefix stripped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from structsplat.models.layers.rope import patch_positions, rope_tables
from structsplat.models.layers.transformer import Block, init_linear_weights
from structsplat.models.layers.vision_transformer import VisionTransformer, VisionTransformerConfig

__all__ = ["Aggregator", "AggregatorConfig", "AggregatorOutput"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class AggregatorConfig:
    """Constructor arguments of :class:`Aggregator`.

    Args:
        embed_dim: token channels C (equal to the patch embed's width).
        depth: number of frame blocks (= number of global blocks = number of layers).
        num_heads: attention heads of every frame/global block.
        mlp_ratio: MLP hidden width as a multiple of C.
        num_register_tokens: register tokens R per frame (two learned slots).
        qk_norm: per-head LayerNorm of q and k.
        rope_freq: 2D RoPE frequency base.
        init_values: initial LayerScale value of the blocks.
        patch_embed: the DINOv2 ViT configuration.
        output_layers: indices of the layers whose tokens are returned; the last layer is always
            added.
    """

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qk_norm: bool = True
    rope_freq: float = 100.0
    init_values: float = 0.01
    patch_embed: VisionTransformerConfig = field(default_factory=VisionTransformerConfig.vitl14_reg)
    output_layers: tuple[int, ...] = (4, 11, 17, 23)

    @classmethod
    def vggt_1b(cls) -> AggregatorConfig:
        """The VGGT-1B aggregator (909,112,320 parameters), keeping the DPT layers 4, 11, 17, 23."""
        return cls()

    @classmethod
    def vggt_small_fixture(cls) -> AggregatorConfig:
        """The 96-wide, 4-layer aggregator of the ``vggt_small`` fixture, keeping every layer."""
        return cls(
            embed_dim=96,
            depth=4,
            num_heads=4,
            patch_embed=VisionTransformerConfig.vggt_small_fixture(),
            output_layers=(0, 1, 2, 3),
        )


@dataclass
class AggregatorOutput:
    """Per-layer tokens of the aggregator.

    Args:
        tokens: layer index -> ``cat(frame, global)`` tokens; channels ``[:C]`` are the frame
            block's output, ``[C:]`` the global block's [B, S, P, 2C]
        patch_start_idx: index of the first patch token in P (1 camera + R registers before it).
        patch_grid: the patch grid (Hp, Wp); P = patch_start_idx + Hp*Wp.
    """

    tokens: dict[int, torch.Tensor]
    patch_start_idx: int
    patch_grid: tuple[int, int]

    @property
    def last(self) -> torch.Tensor:
        """Tokens of the last layer (what the camera head reads) [B, S, P, 2C]."""
        return self.tokens[max(self.tokens)]


def _expand_slots(token: torch.Tensor, batch: int, frames: int) -> torch.Tensor:
    """Slot 0 for the first frame, slot 1 for the others: [1, 2, K, C] -> [B*S, K, C]."""
    first = token[:, :1].expand(batch, 1, -1, -1)
    others = token[:, 1:].expand(batch, frames - 1, -1, -1)
    return torch.cat([first, others], dim=1).flatten(0, 1)


class Aggregator(nn.Module):
    """VGGT aggregator: DINOv2 patch embed, then alternating frame/global attention.

    Args:
        embed_dim: token channels C.
        depth: number of frame/global block pairs.
        num_heads: attention heads.
        mlp_ratio: MLP hidden width as a multiple of C.
        num_register_tokens: register tokens R per frame.
        qk_norm: per-head LayerNorm of q and k in the frame/global blocks.
        rope_freq: 2D RoPE frequency base; 0 disables RoPE.
        init_values: initial LayerScale value.
        patch_embed: the DINOv2 ViT configuration; its ``embed_dim`` must equal ``embed_dim``.
        output_layers: layers to return (the last layer is always added).
    """

    def __init__(
        self,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        qk_norm: bool = True,
        rope_freq: float = 100.0,
        init_values: float = 0.01,
        patch_embed: VisionTransformerConfig | None = None,
        output_layers: Sequence[int] = (4, 11, 17, 23),
    ) -> None:
        super().__init__()
        patch_embed = VisionTransformerConfig.vitl14_reg() if patch_embed is None else patch_embed
        if patch_embed.embed_dim != embed_dim:
            raise ValueError(f"patch embed width {patch_embed.embed_dim} != aggregator width {embed_dim}")
        bad = [i for i in output_layers if not 0 <= i < depth]
        if bad:
            raise ValueError(f"output_layers {bad} out of range for depth {depth}")
        self.embed_dim = embed_dim
        self.depth = depth
        self.num_heads = num_heads
        self.rope_freq = rope_freq
        self.patch_size = patch_embed.patch_size
        self.patch_start_idx = 1 + num_register_tokens
        self.output_layers: tuple[int, ...] = tuple(sorted({*output_layers, depth - 1}))

        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, embed_dim))
        self.register_token = nn.Parameter(torch.zeros(1, 2, num_register_tokens, embed_dim))
        self.patch_embed = VisionTransformer.from_config(patch_embed)

        def make_block() -> Block:
            return Block(embed_dim, num_heads, mlp_ratio=mlp_ratio, init_values=init_values, qk_norm=qk_norm)

        self.frame_blocks = nn.ModuleList(make_block() for _ in range(depth))
        self.global_blocks = nn.ModuleList(make_block() for _ in range(depth))
        # float32 constants, as in the official code: a .double() model normalises with the
        # float32-rounded values, exactly like the reference.
        mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(1, 1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(1, 1, 3, 1, 1)
        self.register_buffer("_resnet_mean", mean, persistent=False)
        self.register_buffer("_resnet_std", std, persistent=False)

        if not self.camera_token.is_meta:  # normal_ on the meta device imports torch._dynamo (a second)
            nn.init.normal_(self.camera_token, std=1e-6)
            nn.init.normal_(self.register_token, std=1e-6)
        init_linear_weights(self.frame_blocks)
        init_linear_weights(self.global_blocks)

    @classmethod
    def from_config(cls, config: AggregatorConfig) -> Aggregator:
        """Build from an :class:`AggregatorConfig`."""
        kwargs = asdict(config)
        kwargs["patch_embed"] = config.patch_embed
        return cls(**kwargs)

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """ImageNet-normalise images in the model's dtype.

        Args:
            images: RGB in [0, 1] [B, S, 3, H, W]

        Returns:
            ``(images - mean) / std`` in the dtype of the patch-embed weights (computed in float32
            for half-precision weights) [B, S, 3, H, W].
        """
        dtype = self.patch_embed.patch_embed.proj.weight.dtype
        if dtype in (torch.bfloat16, torch.float16):
            # half-precision weights: normalise in float32, then cast
            return ((images.float() - self._resnet_mean.float()) / self._resnet_std.float()).to(dtype)
        mean = self._resnet_mean.to(dtype)
        std = self._resnet_std.to(dtype)
        return (images.to(dtype) - mean) / std

    def forward(self, images: torch.Tensor) -> AggregatorOutput:
        """Aggregate multi-view tokens.

        Args:
            images: RGB in [0, 1], H and W multiples of the patch size (14); a missing batch
                dimension is added [B, S, 3, H, W] or [S, 3, H, W]

        Returns:
            The tokens of ``output_layers`` (each [B, S, P, 2C]) with ``patch_start_idx`` and the
            patch grid.
        """
        if images.ndim == 4:
            images = images[None]
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"expected images [B, S, 3, H, W], got {tuple(images.shape)}")
        b, s, _, h, w = images.shape
        grid_h, grid_w = h // self.patch_size, w // self.patch_size

        x = self.normalize(images).flatten(0, 1)
        patch_tokens = self.patch_embed(x)  # [B*S, Hp*Wp, C]
        tokens = torch.cat(
            [_expand_slots(self.camera_token, b, s), _expand_slots(self.register_token, b, s), patch_tokens],
            dim=1,
        )
        n_tok, c = tokens.shape[1], tokens.shape[2]
        dtype = tokens.dtype

        frame_rope = global_rope = None
        if self.rope_freq > 0:
            positions = patch_positions(grid_h, grid_w, self.patch_start_idx, device=tokens.device)
            table_dtype = torch.float64 if dtype == torch.float64 else torch.float32
            frame_rope = rope_tables(positions, c // self.num_heads, self.rope_freq, table_dtype)
            global_rope = frame_rope.repeat(s)

        keep = set(self.output_layers)
        outputs: dict[int, torch.Tensor] = {}
        for i in range(self.depth):
            tokens = self.frame_blocks[i](tokens, frame_rope)  # [B*S, P, C]
            frame_out = tokens
            tokens = self.global_blocks[i](tokens.view(b, s * n_tok, c), global_rope).view(b * s, n_tok, c)
            if i in keep:
                outputs[i] = torch.cat([frame_out.view(b, s, n_tok, c), tokens.view(b, s, n_tok, c)], dim=-1)
        return AggregatorOutput(
            tokens=outputs, patch_start_idx=self.patch_start_idx, patch_grid=(grid_h, grid_w)
        )
