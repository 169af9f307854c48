"""Transformer layers shared by the geometry encoder (VGGT aggregator) and the camera head."""

from structsplat.models.layers.rope import RopeTables, apply_rope_2d, patch_positions, rope_tables
from structsplat.models.layers.transformer import Attention, Block, LayerScale, Mlp, init_linear_weights
from structsplat.models.layers.vision_transformer import (
    PatchEmbed,
    VisionTransformer,
    VisionTransformerConfig,
)

__all__ = [
    "Attention",
    "Block",
    "LayerScale",
    "Mlp",
    "PatchEmbed",
    "RopeTables",
    "VisionTransformer",
    "VisionTransformerConfig",
    "apply_rope_2d",
    "init_linear_weights",
    "patch_positions",
    "rope_tables",
]
