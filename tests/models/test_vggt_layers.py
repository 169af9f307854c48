"""Unit tests of the transformer layers behind the VGGT aggregator and camera head."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from structsplat.models.camera_head import CameraHead, activate_pose
from structsplat.models.layers import (
    Attention,
    Block,
    VisionTransformer,
    apply_rope_2d,
    patch_positions,
    rope_tables,
)


def _reference_rope(x: torch.Tensor, positions: torch.Tensor, base: float = 100.0) -> torch.Tensor:
    """Direct transcription of the documented formula: per axis half, half-split rotate_half."""
    d = x.shape[-1] // 2
    inv_freq = 1.0 / (base ** (torch.arange(0, d, 2).float() / d))
    table = torch.arange(int(positions.max()) + 1).float()[:, None] * inv_freq[None]
    table = torch.cat([table, table], dim=-1).to(x.dtype)
    cos, sin = table.cos(), table.sin()

    def rotate_half(t: torch.Tensor) -> torch.Tensor:
        return torch.cat([-t[..., d // 2 :], t[..., : d // 2]], dim=-1)

    out = []
    for axis, part in enumerate(x.split(d, dim=-1)):
        c, s = cos[positions[:, axis]], sin[positions[:, axis]]
        out.append(part * c + rotate_half(part) * s)
    return torch.cat(out, dim=-1)


def test_patch_positions_layout() -> None:
    pos = patch_positions(2, 3, num_special=5)
    assert pos.shape == (11, 2) and pos.dtype == torch.int64
    assert (pos[:5] == 0).all()
    expected = torch.tensor([[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3]])
    assert torch.equal(pos[5:], expected)  # (y, x), row-major, shifted by +1


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rope_matches_reference_formula_bit_for_bit(dtype: torch.dtype) -> None:
    gen = torch.Generator().manual_seed(0)
    positions = patch_positions(5, 9, num_special=5)
    x = torch.randn(2, 3, positions.shape[0], 24, generator=gen, dtype=dtype)
    out = apply_rope_2d(x, rope_tables(positions, 24, 100.0, dtype))
    assert out.dtype == dtype
    assert torch.equal(out, _reference_rope(x, positions))


def test_rope_is_identity_on_special_tokens_and_relative() -> None:
    gen = torch.Generator().manual_seed(1)
    positions = torch.tensor([[0, 0], [3, 7], [5, 2], [4, 8], [6, 3]])
    tables = rope_tables(positions, 32, dtype=torch.float64)
    q = torch.randn(32, generator=gen, dtype=torch.float64).expand(5, 32)
    k = torch.randn(32, generator=gen, dtype=torch.float64).expand(5, 32)
    rq, rk = apply_rope_2d(q, tables), apply_rope_2d(k, tables)
    torch.testing.assert_close(rq[0], q[0], rtol=0, atol=0)
    # Scores depend on the position difference only: (3,7)-(5,2) == (4,8)-(6,3) (up to the
    # float32 rounding of the angles).
    torch.testing.assert_close(rq[1] @ rk[2], rq[3] @ rk[4], rtol=0, atol=1e-6)
    assert not math.isclose(float(rq[1] @ rk[2]), float(q[1] @ k[2]), abs_tol=1e-6)
    with pytest.raises(ValueError, match="divisible by 4"):
        rope_tables(positions, 30)


def test_rope_angles_are_float32_in_float64_tables() -> None:
    positions = patch_positions(37, 21, num_special=1)
    t64 = rope_tables(positions, 64, dtype=torch.float64)
    t32 = rope_tables(positions, 64, dtype=torch.float32)
    # cos of float32-rounded angles, evaluated in float64: close to, but not exactly, the float32 table.
    torch.testing.assert_close(t64.cos.float(), t32.cos, rtol=0, atol=1e-6)
    row = positions[-1]
    angle32 = (row[0].float() * (1.0 / (100.0 ** (torch.arange(0, 32, 2).float() / 32))))[1]
    assert t64.cos[-1, 1].item() == math.cos(float(angle32))


def test_attention_matches_explicit_softmax_with_qk_norm_and_rope() -> None:
    torch.manual_seed(0)
    attn = Attention(48, 2, qk_norm=True).double()
    with torch.no_grad():
        for norm in (attn.q_norm, attn.k_norm):
            norm.weight.uniform_(0.5, 1.5)
            norm.bias.normal_()
    positions = patch_positions(2, 3, num_special=1)
    tables = rope_tables(positions, 24, dtype=torch.float64)
    x = torch.randn(3, positions.shape[0], 48, dtype=torch.float64)
    with torch.no_grad():
        out = attn(x, tables)
        q, k, v = attn.qkv(x).reshape(3, -1, 3, 2, 24).permute(2, 0, 3, 1, 4)
        q = apply_rope_2d(F.layer_norm(q, (24,), attn.q_norm.weight, attn.q_norm.bias, 1e-5), tables)
        k = apply_rope_2d(F.layer_norm(k, (24,), attn.k_norm.weight, attn.k_norm.bias, 1e-5), tables)
        weights = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(24), dim=-1)
        ref = attn.proj((weights @ v).transpose(1, 2).reshape(3, -1, 48))
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)


def test_block_is_residual_with_layer_scale() -> None:
    torch.manual_seed(0)
    block = Block(32, 4, init_values=0.0)
    x = torch.randn(2, 5, 32)
    with torch.no_grad():
        assert torch.equal(block(x), x)
        block.ls1.gamma.fill_(1.0)
        y = block(x)
        expected = x + block.attn(block.norm1(x))
        assert torch.equal(y, expected)  # ls2 is still 0
    assert block.norm1.eps == 1e-5 and Block(32, 4, norm_eps=1e-6).norm2.eps == 1e-6


def test_pos_embed_interpolation_float32_island_and_skip() -> None:
    torch.manual_seed(0)
    vit = VisionTransformer(img_size=70, patch_size=14, embed_dim=16, depth=1, num_heads=2)
    assert vit.pos_embed.shape == (1, 26, 16)
    torch.nn.init.normal_(vit.pos_embed)
    assert torch.equal(vit.interpolate_pos_embed(5, 5), vit.pos_embed)  # native grid: untouched
    pe32 = vit.interpolate_pos_embed(3, 7)
    assert pe32.shape == (1, 22, 16)
    assert torch.equal(pe32[:, 0], vit.pos_embed[:, 0])
    grid = vit.pos_embed[:, 1:].reshape(1, 5, 5, 16).permute(0, 3, 1, 2)
    ref = F.interpolate(grid, size=(3, 7), mode="bicubic", antialias=True)
    assert torch.equal(pe32[:, 1:], ref.permute(0, 2, 3, 1).reshape(1, 21, 16))
    vit.double()
    pe64 = vit.interpolate_pos_embed(3, 7)
    assert pe64.dtype == torch.float64
    assert torch.equal(pe64, pe32.double())  # computed in float32 even for a float64 model


def test_vision_transformer_output_is_patch_tokens_only() -> None:
    torch.manual_seed(0)
    vit = VisionTransformer(img_size=70, patch_size=14, embed_dim=16, depth=1, num_heads=2).eval()
    with torch.no_grad():
        out = vit(torch.randn(3, 3, 28, 42))
    assert out.shape == (3, 6, 16)
    torch.testing.assert_close(out.mean(-1), torch.zeros(3, 6), atol=1e-5, rtol=0)  # final LN, no affine yet


def test_activate_pose() -> None:
    raw = torch.tensor([[0.5, -1.0, 2.0, -0.1, 0.2, -0.3, 0.4, -0.7, 0.9]])
    out = activate_pose(raw)
    assert torch.equal(out[:, :7], raw[:, :7])
    assert torch.equal(out[:, 7:], torch.tensor([[0.0, 0.9]]))
    inv_log = activate_pose(raw, trans_act="inv_log")
    torch.testing.assert_close(inv_log[:, :3], torch.sign(raw[:, :3]) * torch.expm1(raw[:, :3].abs()))
    with pytest.raises(ValueError, match="unknown activation"):
        CameraHead(dim_in=16, trunk_depth=1, num_heads=2, fov_act="softplus")


def test_camera_head_iterations_refine_cumulatively() -> None:
    torch.manual_seed(0)
    head = CameraHead(dim_in=32, trunk_depth=1, num_heads=2, fov_act="linear").eval()
    tokens = torch.randn(2, 3, 7, 32)
    with torch.no_grad():
        four = head(tokens)
        two = head(tokens, num_iterations=2)
        cam_only = head(tokens[:, :, 0])
    assert len(four.pose_enc_list) == 4 and len(two.pose_enc_list) == 2
    assert four.pose_enc.shape == (2, 3, 9)
    for a, b in zip(two.pose_enc_list, four.pose_enc_list[:2], strict=True):
        assert torch.equal(a, b)
    assert torch.equal(cam_only.pose_enc, four.pose_enc)  # only token 0 is read
    assert not torch.equal(four.pose_enc_list[0], four.pose_enc_list[1])
