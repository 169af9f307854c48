"""DINOv2 vision transformer with registers, used as the VGGT aggregator's patch embed.

The module tree matches the DINOv2 checkpoints as nested in VGGT (``aggregator.patch_embed.*``):

    cls_token [1, 1, C], pos_embed [1, 1 + M*M, C], register_tokens [1, R, C], mask_token [1, C],
    patch_embed.proj (Conv2d 14x14 / stride 14), blocks.N (pre-LN, eps 1e-6), norm (eps 1e-6)

Forward: conv patchify, prepend cls, add the (interpolated) position embedding, insert the
registers after cls (registers get no position embedding), run the blocks, apply the final norm
and keep only the patch tokens (DINOv2's ``x_norm_patchtokens``). ``mask_token`` is never used at
inference; it exists so that checkpoints load strictly.

Position embedding interpolation follows DINOv2 exactly: bicubic with antialiasing from the
M x M training grid (37 x 37 for img_size 518), computed in float32 and cast back, with
``size=(Hp, Wp)`` when ``interpolate_offset == 0``. It is skipped when the grid is already M x M.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from structsplat.models.layers.transformer import Block, init_linear_weights

__all__ = ["PatchEmbed", "VisionTransformer", "VisionTransformerConfig"]


@dataclass(frozen=True)
class VisionTransformerConfig:
    """Constructor arguments of :class:`VisionTransformer`.

    Args:
        img_size: training image side; fixes the position grid M = img_size // patch_size.
        patch_size: patch side in pixels.
        embed_dim: channels C.
        depth: number of blocks.
        num_heads: attention heads.
        mlp_ratio: MLP hidden width as a multiple of C.
        num_register_tokens: register tokens R inserted after cls.
        init_values: initial LayerScale value.
        interpolate_antialias: antialiasing in the bicubic position-embedding interpolation.
        interpolate_offset: DINOv2's legacy offset; 0 means interpolate to an explicit size.
    """

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    init_values: float = 1.0
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0

    @classmethod
    def vitl14_reg(cls) -> VisionTransformerConfig:
        """DINOv2 ViT-L/14 with 4 registers, as in VGGT-1B (304 M parameters)."""
        return cls()

    @classmethod
    def vggt_small_fixture(cls) -> VisionTransformerConfig:
        """The 96-wide, 2-block ViT of the ``vggt_small`` test fixture."""
        return cls(embed_dim=96, depth=2, num_heads=4)


class PatchEmbed(nn.Module):
    """Non-overlapping conv patchify: [N, 3, H, W] -> [N, Hp*Wp, C] (row-major patches).

    Args:
        patch_size: patch side P in pixels (kernel and stride).
        in_chans: input channels.
        embed_dim: output channels C.
    """

    def __init__(self, patch_size: int = 14, in_chans: int = 3, embed_dim: int = 1024) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Patchify.

        Args:
            x: normalised images, H and W multiples of the patch size [N, 3, H, W]

        Returns:
            Patch embeddings [N, Hp*Wp, C].
        """
        h, w = x.shape[-2:]
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {self.patch_size}")
        return self.proj(x).flatten(2).transpose(1, 2)


class VisionTransformer(nn.Module):
    """DINOv2 ViT with registers; returns the normalised patch tokens.

    Args:
        img_size: training image side (sets the M x M position grid).
        patch_size: patch side in pixels.
        embed_dim: channels C.
        depth: number of blocks.
        num_heads: attention heads.
        mlp_ratio: MLP hidden width as a multiple of C.
        num_register_tokens: register tokens R.
        init_values: initial LayerScale value.
        interpolate_antialias: antialiasing in the position-embedding interpolation.
        interpolate_offset: legacy DINOv2 offset (0 = interpolate to an explicit size).
    """

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        init_values: float = 1.0,
        interpolate_antialias: bool = True,
        interpolate_offset: float = 0.0,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.num_register_tokens = num_register_tokens
        self.pos_grid = img_size // patch_size
        self.interpolate_antialias = interpolate_antialias
        self.interpolate_offset = interpolate_offset

        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.pos_grid**2, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))
        self.patch_embed = PatchEmbed(patch_size=patch_size, in_chans=3, embed_dim=embed_dim)
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio=mlp_ratio, init_values=init_values, norm_eps=1e-6)
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self._init_weights()

    @classmethod
    def from_config(cls, config: VisionTransformerConfig) -> VisionTransformer:
        """Build from a :class:`VisionTransformerConfig`."""
        return cls(**asdict(config))

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        if not self.cls_token.is_meta:  # normal_ on the meta device imports torch._dynamo (a second)
            nn.init.normal_(self.cls_token, std=1e-6)
            nn.init.normal_(self.register_tokens, std=1e-6)
        init_linear_weights(self.blocks)

    def interpolate_pos_embed(
        self, grid_h: int, grid_w: int, dtype: torch.dtype | None = None
    ) -> torch.Tensor:
        """Position embedding for a Hp x Wp patch grid (cls entry first).

        Interpolated bicubically with antialiasing from the M x M grid in float32, as DINOv2 does,
        then cast to ``dtype``. Returned unchanged (no float32 round trip) when Hp = Wp = M.

        Args:
            grid_h: patch rows Hp.
            grid_w: patch columns Wp.
            dtype: dtype of the result; defaults to the parameter dtype.

        Returns:
            The embedding [1, 1 + Hp*Wp, C].
        """
        dtype = self.pos_embed.dtype if dtype is None else dtype
        m = self.pos_grid
        if grid_h == m and grid_w == m:
            return self.pos_embed.to(dtype)
        pos = self.pos_embed.float()
        grid = pos[:, 1:].reshape(1, m, m, self.embed_dim).permute(0, 3, 1, 2)
        if self.interpolate_offset:
            scale = ((grid_h + self.interpolate_offset) / m, (grid_w + self.interpolate_offset) / m)
            grid = F.interpolate(
                grid, scale_factor=scale, mode="bicubic", antialias=self.interpolate_antialias
            )
        else:
            grid = F.interpolate(
                grid, size=(grid_h, grid_w), mode="bicubic", antialias=self.interpolate_antialias
            )
        if tuple(grid.shape[-2:]) != (grid_h, grid_w):
            raise RuntimeError(
                f"position grid interpolated to {tuple(grid.shape[-2:])}, not {(grid_h, grid_w)}"
            )
        grid = grid.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, self.embed_dim)
        return torch.cat([pos[:, :1], grid], dim=1).to(dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Embed images into normalised patch tokens.

        Args:
            images: ImageNet-normalised images, H and W multiples of the patch size [N, 3, H, W]

        Returns:
            Patch tokens after the final norm, row-major (DINOv2 ``x_norm_patchtokens``)
            [N, Hp*Wp, C].
        """
        n = images.shape[0]
        grid_h, grid_w = images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size
        x = self.patch_embed(images)
        # torch.cat promotes dtypes: under bf16 autocast the float32 cls token lifts the stream to
        # float32 before the position embedding is added, as in DINOv2.
        x = torch.cat([self.cls_token.expand(n, -1, -1), x], dim=1)
        x = x + self.interpolate_pos_embed(grid_h, grid_w, x.dtype)
        registers = self.register_tokens.expand(n, -1, -1)
        x = torch.cat([x[:, :1], registers, x[:, 1:]], dim=1)
        for block in self.blocks:
            x = block(x)
        return self.norm(x[:, 1 + self.num_register_tokens :])
