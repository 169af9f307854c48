"""Transformer building blocks shared by the DINOv2 patch embed, the aggregator and the camera head.

Module and parameter names follow the official VGGT / DINOv2 checkpoints, so state dicts load with
``strict=True`` and no remapping:

    Block:      norm1, attn (qkv, [q_norm, k_norm], proj), ls1 (gamma), norm2, mlp (fc1, fc2), ls2
    Attention:  qkv is Linear(C, 3C); q_norm/k_norm are LayerNorms over head_dim (shared by heads)

All blocks are pre-norm: ``x = x + ls1(attn(norm1(x))); x = x + ls2(mlp(norm2(x)))``. Attention goes
through ``torch.nn.functional.scaled_dot_product_attention`` (scale head_dim^-0.5), which picks a
fused kernel on GPU. Dropout and stochastic depth are not implemented: the towers are frozen and
used for inference only.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from structsplat.models.layers.rope import RopeTables, apply_rope_2d

__all__ = ["Attention", "Block", "LayerScale", "Mlp"]


class Mlp(nn.Module):
    """Two-layer perceptron with exact (erf) GELU: ``fc2(gelu(fc1(x)))``.

    Args:
        in_features: input channels C_in.
        hidden_features: hidden channels.
        out_features: output channels; defaults to ``in_features``.
        bias: whether both linear layers have a bias.
    """

    def __init__(
        self, in_features: int, hidden_features: int, out_features: int | None = None, bias: bool = True
    ) -> None:
        super().__init__()
        out_features = in_features if out_features is None else out_features
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the MLP.

        Args:
            x: features [..., C_in]

        Returns:
            Features [..., out_features].
        """
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel learnable scale ``x * gamma``.

    Args:
        dim: channels C.
        init_values: initial value of every entry of ``gamma``.
    """

    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Scale the channels.

        Args:
            x: features [..., C]

        Returns:
            ``x * gamma`` [..., C].
        """
        return x * self.gamma


class Attention(nn.Module):
    """Multi-head self-attention with optional qk-norm and 2D RoPE.

    The order of operations is: qkv projection, split into heads, LayerNorm of q and k over
    head_dim (qk-norm), RoPE on q and k, scaled dot-product attention, output projection.

    Args:
        dim: channels C; must be divisible by ``num_heads``.
        num_heads: number of heads.
        qkv_bias: whether ``qkv`` has a bias.
        proj_bias: whether ``proj`` has a bias.
        qk_norm: whether to normalise q and k per head (LayerNorm eps 1e-5, affine).
    """

    def __init__(
        self, dim: int, num_heads: int, qkv_bias: bool = True, proj_bias: bool = True, qk_norm: bool = False
    ) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.q_norm: nn.Module = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm: nn.Module = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: torch.Tensor, rope: RopeTables | None = None) -> torch.Tensor:
        """Attend over the token axis.

        Args:
            x: tokens [B, N, C]
            rope: cos/sin tables of the N tokens, or None for no positional rotation [N, head_dim]

        Returns:
            Attention output after ``proj`` [B, N, C].
        """
        b, n, c = x.shape
        q, k, v = self.project(x, rope)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))

    def project(self, x: torch.Tensor, rope: RopeTables | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Queries and keys (normalised and rotated, as attention uses them) and values.

        Args:
            x: tokens [B, N, C]
            rope: cos/sin tables of the N tokens, or None [N, head_dim]

        Returns:
            (q, k, v), each [B, heads, N, head_dim].
        """
        b, n, _ = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q = self.q_norm(q)
        k = self.k_norm(k)
        if rope is not None:
            q = apply_rope_2d(q, rope)
            k = apply_rope_2d(k, rope)
        return q, k, v


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale.

    Args:
        dim: channels C.
        num_heads: attention heads.
        mlp_ratio: hidden width of the MLP as a multiple of C.
        init_values: initial LayerScale value (0.01 in the aggregator and camera head, 1.0 in
            DINOv2).
        qkv_bias: whether the qkv projection has a bias.
        proj_bias: whether the attention output projection has a bias.
        ffn_bias: whether the MLP linears have biases.
        qk_norm: whether attention normalises q and k per head.
        norm_eps: epsilon of ``norm1``/``norm2`` (1e-5 in VGGT blocks, 1e-6 in DINOv2 blocks).
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        init_values: float = 0.01,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, rope: RopeTables | None = None) -> torch.Tensor:
        """Apply attention and MLP residual branches.

        Args:
            x: tokens [B, N, C]
            rope: RoPE tables for the N tokens, or None [N, head_dim]

        Returns:
            Updated tokens [B, N, C].
        """
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))


def init_linear_weights(module: nn.Module, std: float = 0.02) -> None:
    """Initialise every ``nn.Linear`` below ``module`` (truncated normal weights, zero biases).

    Works on the meta device (no value is read back).

    Args:
        module: the root module to walk.
        std: standard deviation of the truncated normal.
    """
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=std)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
