"""EWA projection of 3D Gaussians to screen space, in plain differentiable PyTorch.

This is the readable reference for the projection step of gsplat 1.5.3's classic mode (README sections 1-5 of
``tests/fixtures/raster``): quaternion + scale to covariance, world to camera, the pinhole projection with
gsplat's clamped perspective Jacobian, the 0.3 px² low-pass, the conic and the opacity-aware radius rule that
gsplat's CUDA kernel reports as ``radii``. It runs on any device and in any float dtype; autograd gives the
gradients. Culled entries are computed with safe stand-in values so that no NaN or inf ever reaches autograd.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from structsplat.render.meta import ALPHA_THRESHOLD, EPS2D, RADIUS_K_MAX


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from (not necessarily unit) quaternions.

    Args:
        quats: w, x, y, z, any non-zero norm [..., 4]

    Returns:
        rotation matrices of the normalised quaternions [..., 3, 3]
    """
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*quats.shape[:-1], 3, 3)


def quat_scale_to_covar(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """World-space covariances Σ = R·diag(s)·diag(s)·Rᵀ.

    Args:
        quats: w, x, y, z rotations [N, 4]
        scales: linear standard deviations along the rotated axes [N, 3]

    Returns:
        covariances [N, 3, 3]
    """
    m = quat_to_rotmat(quats) * scales[..., None, :]
    return m @ m.transpose(-1, -2)


@dataclass
class Projection:
    """Screen-space Gaussians for every camera.

    Args:
        means2d: projected means in pixels [C, N, 2]
        depths: camera-space z [C, N]
        conics: (A, B, C) of the inverse blurred 2D covariance [C, N, 3]
        covars2d: J·Σ_c·Jᵀ before the blur [C, N, 2, 2]
        radii: box half-extents in pixels, CUDA rule, 0 when culled [C, N, 2] int32
    """

    means2d: torch.Tensor
    depths: torch.Tensor
    conics: torch.Tensor
    covars2d: torch.Tensor
    radii: torch.Tensor


def cuda_rule_radii(sigma_xx: torch.Tensor, sigma_yy: torch.Tensor, opacities: torch.Tensor) -> torch.Tensor:
    """gsplat's opacity-aware radius rule, before culling.

    Args:
        sigma_xx: blurred 2D variance along x [C, N]
        sigma_yy: blurred 2D variance along y [C, N]
        opacities: activated opacities [N]

    Returns:
        ceil(k·sqrt(Σ′ii)) with k = min(3.33, sqrt(2·ln(o / (1/255)))), 0 where o < 1/255 [C, N, 2] int32
    """
    o = opacities.detach().expand_as(sigma_xx)
    ratio = (o / ALPHA_THRESHOLD).clamp_min(1.0)
    k = torch.sqrt(2.0 * torch.log(ratio)).clamp_max(RADIUS_K_MAX)
    rx = torch.ceil(k * torch.sqrt(sigma_xx.detach().clamp_min(0)))
    ry = torch.ceil(k * torch.sqrt(sigma_yy.detach().clamp_min(0)))
    r = torch.stack([rx, ry], dim=-1)
    r = torch.where((o < ALPHA_THRESHOLD)[..., None], torch.zeros_like(r), r)
    return r.to(torch.int32)


def project_gaussians(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    near: float = 0.01,
    far: float = 1e10,
    eps2d: float = EPS2D,
) -> Projection:
    """Project Gaussians into every camera (gsplat classic mode, pinhole).

    Culling follows gsplat's CUDA kernel: z outside [near, far], det′ ≤ 0, opacity < 1/255, both radii 0,
    or a box entirely off the image all give radii (0, 0).

    Args:
        means: world positions [N, 3]
        quats: w, x, y, z rotations, any norm [N, 4]
        scales: linear standard deviations [N, 3]
        opacities: activated opacities [N]
        viewmats: world-to-camera transforms [C, 4, 4]
        Ks: pixel intrinsics [C, 3, 3]
        width: image width in pixels
        height: image height in pixels
        near: near plane (camera z)
        far: far plane (camera z)
        eps2d: low-pass blur added to the 2D covariance diagonal, px²

    Returns:
        the screen-space Gaussians of every camera
    """
    covars = quat_scale_to_covar(quats, scales)
    rot = viewmats[:, :3, :3]
    trans = viewmats[:, :3, 3]
    p = torch.einsum("cij,nj->cni", rot, means) + trans[:, None, :]
    cov_c = torch.einsum("cij,njk,clk->cnil", rot, covars, rot)
    x, y, z = p.unbind(-1)
    valid_z = (z >= near) & (z <= far)
    zs = torch.where(valid_z, z, torch.ones_like(z))

    fx, fy = Ks[:, 0, 0][:, None], Ks[:, 1, 1][:, None]
    cx, cy = Ks[:, 0, 2][:, None], Ks[:, 1, 2][:, None]
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], dim=-1)

    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_xp = (width - cx) / fx + 0.3 * tan_fovx
    lim_xn = cx / fx + 0.3 * tan_fovx
    lim_yp = (height - cy) / fy + 0.3 * tan_fovy
    lim_yn = cy / fy + 0.3 * tan_fovy
    tx = zs * torch.clamp(x / zs, min=-lim_xn, max=lim_xp)
    ty = zs * torch.clamp(y / zs, min=-lim_yn, max=lim_yp)
    zero = torch.zeros_like(zs)
    jac = torch.stack(
        [fx / zs, zero, -fx * tx / (zs * zs), zero, fy / zs, -fy * ty / (zs * zs)], dim=-1
    ).reshape(*zs.shape, 2, 3)
    covars2d = jac @ cov_c @ jac.transpose(-1, -2)

    a = covars2d[..., 0, 0] + eps2d
    b = covars2d[..., 0, 1]
    b2 = covars2d[..., 1, 0]
    d = covars2d[..., 1, 1] + eps2d
    det = a * d - b * b2
    valid_det = det > 0
    dets = torch.where(valid_det, det, torch.ones_like(det))
    conics = torch.stack([d / dets, -b / dets, a / dets], dim=-1)

    with torch.no_grad():
        radii = cuda_rule_radii(a, d, opacities)
        rx, ry = radii[..., 0], radii[..., 1]
        mx, my = means2d[..., 0], means2d[..., 1]
        on_image = (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
        keep = valid_z & valid_det & ((rx > 0) | (ry > 0)) & on_image
        radii = torch.where(keep[..., None], radii, torch.zeros_like(radii))
    return Projection(means2d=means2d, depths=z, conics=conics, covars2d=covars2d, radii=radii)
