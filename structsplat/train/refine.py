"""Test-time pose refinement: optimise the target extrinsics against the target images.

As in the paper's "pose post-optimization" (after NoPoSplat): the Gaussians stay fixed and each
target camera gets a rotation delta in the 6D parameterisation (Zhou et al. 2019: two columns,
Gram–Schmidt) and a translation delta, applied in the camera frame,
``R' = ΔR·R`` and ``t' = ΔR·t + Δt``. Adam (lr 5e-3) runs 100 iterations on
``L2 + 0.1·LPIPS`` (the LPIPS term only when LPIPS is available) between the render and the
ground-truth target at the model size.

The rasterizer's cpu backend does not differentiate cameras, so the deltas act on the Gaussians
instead: every Gaussian is moved into the refined camera's frame (``x_c = R'·x + t'``,
``q_c = q(R') ⊗ q``) and rendered by a camera at the origin, which is the same image and
differentiable on every backend.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from structsplat.metrics import LPIPS
from structsplat.render import rasterize
from structsplat.train.step import gaussians_in_camera

__all__ = ["RefineConfig", "RefineResult", "refine_target_poses", "rotation_6d_to_matrix"]


@dataclass(frozen=True)
class RefineConfig:
    """Settings of the refinement.

    Args:
        iterations: Adam iterations
        lr: Adam learning rate
        lpips_weight: weight of the LPIPS term (used only with an LPIPS metric)
    """

    iterations: int = 100
    lr: float = 5e-3
    lpips_weight: float = 0.1


@dataclass
class RefineResult:
    """Refined cameras and the loss history.

    Args:
        extrinsics: refined world-to-camera [T, 3, 4]
        losses: loss per iteration (before each update), summed over targets [iterations]
    """

    extrinsics: torch.Tensor
    losses: list[float]


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from the 6D representation (the first two columns, Gram–Schmidt).

    Args:
        d6: two 3-vectors per rotation, concatenated [..., 6]

    Returns:
        Rotation matrices [..., 3, 3]; ``[1, 0, 0, 0, 1, 0]`` is the identity.
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def _render_in_camera(means, quats, scales, opacities, colors, rot, trans, k, height, width, backend):
    cam_means, cam_quats = gaussians_in_camera(means, quats, torch.cat([rot, trans[:, None]], dim=1))
    eye = torch.eye(4, dtype=means.dtype, device=means.device)[None]
    out, _, _ = rasterize(cam_means, cam_quats, scales, opacities, colors, eye, k[None], width, height,
                          mode="RGB", backend=backend)
    return out[0].permute(2, 0, 1)


def refine_target_poses(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
                        colors: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor,
                        targets: torch.Tensor, *, config: RefineConfig | None = None, lpips: LPIPS | None = None,
                        backend: str = "auto") -> RefineResult:
    """Optimise target extrinsics so that the fixed Gaussians render the target images.

    Args:
        means: world positions [N, 3]
        quats: rotations w,x,y,z [N, 4]
        scales: linear scales [N, 3]
        opacities: opacities [N]
        colors: RGB [N, 3]
        extrinsics: initial world-to-camera of the targets [T, 3, 4]
        intrinsics: pixel intrinsics of the targets [T, 3, 3]
        targets: ground-truth target images in [0, 1] [T, 3, H, W]
        config: iterations, learning rate, LPIPS weight
        lpips: LPIPS metric for the perceptual term, or None (L2 only)
        backend: rasterizer backend

    Returns:
        The refined extrinsics and the loss history.
    """
    config = config or RefineConfig()
    g = [t.detach().float() for t in (means, quats, scales, opacities, colors)]
    ext = extrinsics.detach().float()
    k = intrinsics.detach().float()
    gt = targets.detach().float()
    t_count, _, h, w = gt.shape
    d6 = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], device=ext.device).repeat(t_count, 1).requires_grad_(True)
    dt = torch.zeros(t_count, 3, device=ext.device, requires_grad=True)
    opt = torch.optim.Adam([d6, dt], lr=config.lr)
    losses: list[float] = []

    def current() -> tuple[torch.Tensor, torch.Tensor]:
        d_rot = rotation_6d_to_matrix(d6)
        rot = d_rot @ ext[:, :, :3]
        trans = (d_rot @ ext[:, :, 3:]).squeeze(-1) + dt
        return rot, trans

    for _ in range(config.iterations):
        opt.zero_grad(set_to_none=True)
        rot, trans = current()
        total = torch.zeros((), device=ext.device)
        for i in range(t_count):
            img = _render_in_camera(*g, rot[i], trans[i], k[i], h, w, backend)
            loss = (img - gt[i]).square().mean()
            if lpips is not None and config.lpips_weight > 0:
                loss = loss + config.lpips_weight * lpips(img[None], gt[i][None], normalize=True).mean()
            total = total + loss
        losses.append(float(total.detach()))
        total.backward()
        opt.step()
    with torch.no_grad():
        rot, trans = current()
    return RefineResult(torch.cat([rot, trans[..., None]], dim=-1), losses)
