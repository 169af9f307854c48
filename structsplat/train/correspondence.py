"""Dense correspondence supervision of the geometry towers (training only, procedural scenes).

VGGT does not learn its cameras from the camera loss alone: its aggregator is trained with camera,
depth, point-map and track losses, the last two dense and across views. ``structsplat-lite``
trains that aggregator from random weights, where the nine numbers of the camera loss per view
proved too weak a signal for the tokens to learn cross-view correspondence at this project's budget
(``docs/training.md``). This module gives the tokens the dense signal instead of VGGT's tracking
head (a CoTracker-style refiner, far heavier than the model it would train): a small head on the
last aggregator layer predicts, for every patch of every view, where the patch centre's surface
point appears in the reference view (the first in frame order, the world of the camera loss) and
whether it is visible there. The targets come from the exact depths and cameras of the procedural
scenes; the head is dropped when the weights are exported, so the shipped model keeps the official
structure.

Conventions (``docs/conventions.md``): pixel centres at ``(j + 0.5, i + 0.5)``; image positions are
normalised by the image size, ``(u / W, v / H)``, so (0, 0) is the top-left corner and (1, 1) the
bottom-right one. The head predicts the displacement from the patch's own centre, so an untrained
head starts at "no motion".

The second signal acts inside the aggregator: :func:`attention_match_loss` asks one head of one
global-attention block to attend, from every patch of every other view, to the reference patch that
holds the same surface point (a cross-entropy over all tokens of all views, the target being that
patch). A token cannot tell its own view's patches from the reference's by anything but content and
position, so without this signal the global attention has to discover cross-view matching from the
nine pose numbers per view; measured on a toy (a view and its copy shifted by whole patches), the
camera head then stays at "no motion" for thousands of pairs, while with it the head attends to the
right patch within a few hundred steps and the shift follows (``docs/training.md``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["AttentionMatch", "CorrespondenceHead", "attention_match_loss", "correspondence_loss", "same_place_share",
           "correspondence_targets", "patch_centres"]


def patch_centres(height: int, width: int, patch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer pixel (row, column) of each patch's centre pixel and its normalised centre.

    Args:
        height: image height (a multiple of ``patch``)
        width: image width (a multiple of ``patch``)
        patch: patch size in pixels

    Returns:
        (rows, cols) of the centre pixels [Hp, Wp] each, and the normalised pixel-centre positions
        ``((col + 0.5) / W, (row + 0.5) / H)`` in row-major patch order [Hp·Wp, 2].
    """
    if height % patch or width % patch:
        raise ValueError(f"image size {height}x{width} is not a multiple of the patch size {patch}")
    rows = torch.arange(height // patch) * patch + patch // 2
    cols = torch.arange(width // patch) * patch + patch // 2
    r, c = torch.meshgrid(rows, cols, indexing="ij")
    own = torch.stack([(c + 0.5) / width, (r + 0.5) / height], -1).reshape(-1, 2)
    return r, c, own


def correspondence_targets(depth: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor, patch: int,
                           *, reference: int = 0, occlusion_tol: float = 0.03) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each patch centre of each view lands in the reference view, and whether it is seen there.

    A patch centre is back-projected with its exact depth, moved into the reference camera and
    projected. It counts as visible when it lies in front of the reference camera, inside its image
    and not behind the reference view's own surface at that pixel (depth more than
    ``occlusion_tol`` relative beyond it).

    Args:
        depth: camera-space depths of every view, at pixel centres [S, H, W]
        extrinsics: world-to-camera [S, 3, 4]
        intrinsics: pixel intrinsics [S, 3, 3]
        patch: patch size in pixels
        reference: index of the reference view in ``depth``
        occlusion_tol: relative depth margin of the occlusion test

    Returns:
        (positions in the reference view, normalised [S, P, 2]; visibility 0/1 [S, P]), P = Hp·Wp in
        row-major order, float32.
    """
    s, h, w = depth.shape
    rows, cols, _ = patch_centres(h, w, patch)
    d = depth.double()
    ext, k = extrinsics.double(), intrinsics.double()
    z = d[:, rows, cols]  # [S, Hp, Wp]
    pix = torch.stack([cols + 0.5, rows + 0.5, torch.ones_like(rows)], -1).double()  # [Hp, Wp, 3]
    rays = torch.einsum("sij,hwj->shwi", torch.linalg.inv(k), pix)
    cam = rays * z[..., None]
    world = torch.einsum("shwi,sij->shwj", cam - ext[:, None, None, :, 3], ext[:, :, :3])  # R^T (p - t)
    ref = torch.einsum("ij,shwj->shwi", ext[reference, :, :3], world) + ext[reference, :, 3]
    proj = torch.einsum("ij,shwj->shwi", k[reference], ref)
    zr = proj[..., 2]
    uv = proj[..., :2] / zr.clamp_min(1e-9)[..., None]
    pos = torch.stack([uv[..., 0] / w, uv[..., 1] / h], -1)
    inside = (zr > 1e-6) & (pos >= 0).all(-1) & (pos < 1).all(-1)
    ui = uv[..., 0].floor().clamp(0, w - 1).long()
    vi = uv[..., 1].floor().clamp(0, h - 1).long()
    surface = d[reference][vi, ui]
    visible = inside & (zr <= surface * (1 + occlusion_tol))
    return pos.reshape(s, -1, 2).float(), visible.reshape(s, -1).float()


class CorrespondenceHead(nn.Module):
    """Per patch token: displacement to its point in the reference view (2) and a visibility logit (1).

    Args:
        dim_in: channels of the aggregator's tokens (2C: frame and global halves)
        hidden: width of the hidden layer
    """

    def __init__(self, dim_in: int, hidden: int = 256) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim_in)
        self.fc1 = nn.Linear(dim_in, hidden)
        self.fc2 = nn.Linear(hidden, 3)

    def forward(self, patch_tokens: torch.Tensor, own: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predicted positions in the reference view and visibility logits.

        Args:
            patch_tokens: the last layer's patch tokens (camera and register tokens removed) [B, S, P, 2C]
            own: each patch's own normalised centre [P, 2]

        Returns:
            (positions [B, S, P, 2], visibility logits [B, S, P]), float32.
        """
        out = self.fc2(F.gelu(self.fc1(self.norm(patch_tokens)))).float()
        return out[..., :2] + own.to(out.device, out.dtype), out[..., 2]


def correspondence_loss(positions: torch.Tensor, logits: torch.Tensor, gt_positions: torch.Tensor,
                        gt_visible: torch.Tensor, visibility_weight: float = 0.1) -> torch.Tensor:
    """L1 of the positions over the visible patches plus ``visibility_weight`` × the visibility BCE.

    Args:
        positions: predicted positions in the reference view [B, S, P, 2]
        logits: predicted visibility logits [B, S, P]
        gt_positions: true positions [B, S, P, 2]
        gt_visible: true visibility 0/1 [B, S, P]
        visibility_weight: weight of the visibility term
    """
    err = (positions - gt_positions).abs().sum(-1)
    l1 = (err * gt_visible).sum() / gt_visible.sum().clamp_min(1.0)
    return l1 + visibility_weight * F.binary_cross_entropy_with_logits(logits, gt_visible)


class AttentionMatch:
    """Captures the input of one global-attention block during a forward pass (a context manager).

    Args:
        attention: the block's :class:`~structsplat.models.layers.transformer.Attention`
    """

    def __init__(self, attention: nn.Module) -> None:
        self.attention = attention
        self.inputs: tuple[torch.Tensor, object] | None = None
        self._handle = None

    def __enter__(self) -> AttentionMatch:
        def keep(_module: nn.Module, args: tuple) -> None:
            self.inputs = (args[0], args[1] if len(args) > 1 else None)

        self._handle = self.attention.register_forward_pre_hook(keep)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._handle is not None:
            self._handle.remove()
            self._handle = None


def _nearest_patch(positions: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Index (row-major) of the patch whose centre is nearest each position [..., 2] -> [...] (long)."""
    hp, wp = grid
    gx = (positions[..., 0] * wp - 0.5).clamp(0, wp - 1).round()
    gy = (positions[..., 1] * hp - 0.5).clamp(0, hp - 1).round()
    return (gy * wp + gx).long()


def attention_match_loss(attention: nn.Module, tokens: torch.Tensor, rope, gt_positions: torch.Tensor,
                         gt_visible: torch.Tensor, *, views: int, patch_start: int, grid: tuple[int, int],
                         head: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy of one head's global attention against the true reference patch.

    Queries: the patch tokens of every view but the reference (view 0 in the order fed). Keys: every
    token of every view, as the block attends. Target: the query's true position in the reference
    view, shared between the four nearest reference patch centres by bilinear weights (a point between
    patches is not forced onto one); visible patches only. The accuracy counts a query right when its
    most attended token is the reference patch nearest the true position.

    Args:
        attention: the global block's attention module (with ``project``)
        tokens: the block's input tokens, views flattened [B, S·N, C]
        rope: the block's RoPE tables (or None) [S·N, head_dim]
        gt_positions: true positions in the reference view, in the order fed [B, S, P, 2]
        gt_visible: their visibility [B, S, P]
        views: S
        patch_start: index of the first patch token in a view's N tokens
        grid: the patch grid (Hp, Wp), P = Hp·Wp
        head: which head is supervised

    Returns:
        (the loss [], the fraction of visible queries whose most attended token is the nearest
        reference patch []).
    """
    b, total, _ = tokens.shape
    n = total // views
    hp, wp = grid
    q, k, _ = attention.project(tokens, rope)
    q, k = q[:, head].float(), k[:, head].float()  # [B, S·N, d]
    idx = torch.arange(1, views, device=tokens.device)[:, None] * n + patch_start + \
        torch.arange(hp * wp, device=tokens.device)[None]
    logp = (torch.einsum("bqd,bkd->bqk", q[:, idx.reshape(-1)], k) * q.shape[-1] ** -0.5).log_softmax(-1)
    pos = gt_positions[:, 1:].reshape(b, -1, 2)
    # the true position in patch-centre units, shared bilinearly between the four nearest patches
    gx = (pos[..., 0] * wp - 0.5).clamp(0, wp - 1)
    gy = (pos[..., 1] * hp - 0.5).clamp(0, hp - 1)
    x0, y0 = gx.floor().clamp(max=wp - 2 if wp > 1 else 0), gy.floor().clamp(max=hp - 2 if hp > 1 else 0)
    fx, fy = gx - x0, gy - y0
    ce = torch.zeros_like(gx)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            tok = (patch_start + (y0 + dy).clamp(max=hp - 1) * wp + (x0 + dx).clamp(max=wp - 1)).long()
            ce = ce - wy * wx * logp.gather(-1, tok[..., None])[..., 0]
    nearest = patch_start + _nearest_patch(pos, grid)
    vis = gt_visible[:, 1:].reshape(b, -1)
    denom = vis.sum().clamp_min(1.0)
    hit = (logp.argmax(-1) == nearest).float()
    return (ce * vis).sum() / denom, ((hit * vis).sum() / denom).detach()


def same_place_share(gt_positions: torch.Tensor, gt_visible: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Share of visible queries (patches of every view but the reference) whose nearest reference patch
    is the one at their own place in the grid.

    What a head that attends to the same place in the reference view scores on
    :func:`attention_match_loss`'s accuracy, with no look at the content: with small motions most
    patches stay where they were, so the accuracy is read against this floor.

    Args:
        gt_positions: true positions in the reference view, in the order fed [B, S, P, 2]
        gt_visible: their visibility [B, S, P]
        grid: the patch grid (Hp, Wp), P = Hp·Wp

    Returns:
        the share [] (0 with no visible query)
    """
    hp, wp = grid
    own = torch.arange(hp * wp, device=gt_positions.device)
    same = (_nearest_patch(gt_positions[:, 1:], grid) == own).float()
    vis = gt_visible[:, 1:]
    return ((same * vis).sum() / vis.sum().clamp_min(1.0)).detach()
