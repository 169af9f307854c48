"""Back-projection of depth maps and camera-space Gaussians to the world.

Pixel convention (the model's): pixel coordinates are the **integer** column and row indices,
``u = 0..W-1`` and ``v = 0..H-1``, with no +0.5, and the principal point is ``(W/2, H/2)``. This is
what the official VGGT (``depth_to_cam_coords_points`` at the fixture commit) and StructSplat code
do, and the checkpoints were trained with it. The rasterizer (gsplat, ``structsplat/render``)
instead puts pixel (row i, column j) at its centre ``(j + 0.5, i + 0.5)``. So a back-projected
point re-projects half a pixel up-left of the centre of the pixel it came from. That shift is part
of the official method; do not "fix" it here. (An early VGGT ``geometry.py`` did add +0.5 and cast
the camera points to float32; the released code and the fixtures do neither: a +0.5 shift moves
the fixture's point map by more than 1e-3.)

Camera model: OpenCV axes, world-to-camera ``[R | t]`` (``p_cam = R·p_world + t``), so
``p_world = Rᵀ(p_cam − t)``, and ``p_cam = ((u − cx)·d/fx, (v − cy)·d/fy, d)`` with ``d`` the
depth along the camera z axis (not the ray length). Intrinsics must have zero skew.
"""

from __future__ import annotations

import torch

from .quaternions import matrix_to_quat, quat_conjugate, quat_multiply

__all__ = ["pixel_grid", "depth_to_camera_points", "unproject_depth", "camera_gaussians_to_world"]


def pixel_grid(
    height: int,
    width: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Integer pixel coordinates of an image, in the model's convention (no +0.5).

    ``grid[v, u] = (u, v)``: the last dimension is (column, row). Add 0.5 to get the pixel centres
    the rasterizer uses.

    Args:
        height: image height H in pixels
        width: image width W in pixels
        dtype: floating dtype of the result
        device: device of the result

    Returns:
        Pixel coordinates (u, v) [H, W, 2].
    """
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack((u, v), dim=-1)


def _check_cameras(extrinsics: torch.Tensor, intrinsics: torch.Tensor) -> None:
    if extrinsics.shape[-1] != 4 or extrinsics.shape[-2] not in (3, 4):
        raise ValueError(
            f"extrinsics must have shape [..., 3, 4] or [..., 4, 4], got {tuple(extrinsics.shape)}"
        )
    if intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics must have shape [..., 3, 3], got {tuple(intrinsics.shape)}")


def depth_to_camera_points(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Camera-space points of a depth map: ``((u − cx)·d/fx, (v − cy)·d/fy, d)``.

    The arithmetic order, ``(u − cx)·d/fx``, is the official one. Skew is ignored (must be zero).

    Args:
        depth: depth along the camera z axis [..., H, W]
        intrinsics: intrinsics in pixels, broadcast against the leading dimensions [..., 3, 3]

    Returns:
        Points in the camera frame, OpenCV axes [..., H, W, 3].
    """
    height, width = depth.shape[-2:]
    grid = pixel_grid(height, width, dtype=depth.dtype, device=depth.device)
    u, v = grid[..., 0], grid[..., 1]
    k = intrinsics.to(depth.dtype)[..., None, None, :, :]  # [..., 1, 1, 3, 3]
    fx, fy, cx, cy = k[..., 0, 0], k[..., 1, 1], k[..., 0, 2], k[..., 1, 2]
    x = (u - cx) * depth / fx
    y = (v - cy) * depth / fy
    return torch.stack(torch.broadcast_tensors(x, y, depth), dim=-1)


def _camera_to_world(points: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """``Rᵀ(p − t)`` for points [..., H, W, 3] and extrinsics [..., 3|4, 4] (leading dims broadcast)."""
    rotation = extrinsics[..., :3, :3].to(points.dtype)[..., None, :, :]  # [..., 1, 3, 3]
    translation = extrinsics[..., :3, 3].to(points.dtype)[..., None, None, :]  # [..., 1, 1, 3]
    shifted = points - translation
    # Row vector times R is Rᵀ applied to the column vector; one matmul per camera.
    return shifted @ rotation


def unproject_depth(depth: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """World points of depth maps (official ``unproject_depth_map_to_point_map``, batched, in torch).

    Integer pixel coordinates (see the module docstring), ``world = Rᵀ(p_cam − t)``. The result has
    the dtype of ``depth``; cameras are cast to it. Upstream's numpy version promotes to float64
    (integer pixel grid minus a float32 principal point) and computes ``Rᵀp + (−Rᵀt)``; the two
    agree to rounding. Unlike upstream, no validity mask is returned: every pixel is unprojected,
    and a depth of 0 gives the camera centre.

    Args:
        depth: depth along the camera z axis (squeeze a trailing channel of 1 first) [..., H, W]
        extrinsics: world-to-camera ``[R | t]`` [..., 3, 4] or [..., 4, 4]
        intrinsics: intrinsics in pixels, zero skew [..., 3, 3]

    Returns:
        World points [..., H, W, 3].
    """
    _check_cameras(extrinsics, intrinsics)
    return _camera_to_world(depth_to_camera_points(depth, intrinsics), extrinsics)


def camera_gaussians_to_world(
    depths: torch.Tensor,
    local_quats: torch.Tensor,
    extrinsics: torch.Tensor,
    intrinsics: torch.Tensor,
    cam_quats: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Move pixel-aligned camera-space Gaussians to the world (official ``output2gaussian``).

    Each pixel carries G Gaussians, each with its own depth on the pixel's ray and its own
    rotation in the camera frame. Means are back-projected as in :func:`unproject_depth`.
    Rotations become ``q_world = conj(q_w2c) ⊗ q_local`` (camera-to-world, w,x,y,z, as gsplat
    expects), **not renormalised** (as upstream).

    ``cam_quats`` is the world-to-camera rotation quaternion of each camera. For parity with the
    official code pass ``camera_quats_from_pose_encoding(pose_enc)``: upstream takes
    ``normalize(q_xyzw)`` from the pose encoding and reorders it, keeping its sign. When omitted,
    it is derived from the extrinsic matrix with
    :func:`~structsplat.geometry.quaternions.matrix_to_quat` (canonical, ``w >= 0``): the same
    rotations, but each world quaternion may then be the negative of upstream's (``q`` and ``−q``
    are the same rotation).

    To flatten to the official Gaussian order ``n = ((s·G + g)·H + row)·W + col`` reshape the
    outputs of a [B, S, G, H, W] input to [B, S·G·H·W, 3|4].

    Args:
        depths: per-Gaussian depths along the camera z axis [..., G, H, W]
        local_quats: camera-frame rotations, w,x,y,z, unit (activated) [..., G, H, W, 4]
        extrinsics: world-to-camera ``[R | t]`` per camera [..., 3, 4] or [..., 4, 4]
        intrinsics: intrinsics in pixels per camera [..., 3, 3]
        cam_quats: world-to-camera rotations, w,x,y,z, unit, or None to derive them [..., 4]

    Returns:
        ``(means, quats)``: world positions [..., G, H, W, 3] and world rotations, w,x,y,z
        [..., G, H, W, 4].
    """
    _check_cameras(extrinsics, intrinsics)
    if local_quats.shape[-1] != 4 or local_quats.shape[-4:-1] != depths.shape[-3:]:
        raise ValueError(
            f"local_quats {tuple(local_quats.shape)} must be depths {tuple(depths.shape)} plus a last dimension of 4"
        )
    if cam_quats is None:
        cam_quats = matrix_to_quat(extrinsics[..., :3, :3])
    elif cam_quats.shape[-1] != 4:
        raise ValueError(f"cam_quats must have a last dimension of 4, got {tuple(cam_quats.shape)}")
    # One camera per [G, H, W] block: add the G axis to the per-camera tensors.
    means = unproject_depth(depths, extrinsics[..., None, :, :], intrinsics[..., None, :, :])
    c2w = quat_conjugate(cam_quats.to(local_quats.dtype))[..., None, None, None, :]
    quats = quat_multiply(c2w, local_quats)
    return means, quats
