"""Fly-through camera paths made from the source cameras (OpenCV axes, world-to-camera extrinsics).

Kinds (``make_trajectory(cameras, kind, n_frames)``):

- ``interpolate``: through the source cameras in order. Centres follow a centripetal Catmull-Rom
  spline (no overshoot or cusps with uneven spacing); with two sources the path is the straight
  segment. Rotations are slerped between neighbouring sources, intrinsics blended linearly. Frames
  are spread by path length (position and angle), with an ease-in/out so the video starts and ends
  at rest. The first and last frames are exactly the first and last source cameras.
- ``orbit``: a horizontal circle around the scene centre (perpendicular to the average camera up),
  at the first camera's distance and height, starting at the first camera, looking at the centre.
- ``spiral``: a forward-facing spiral (as for LLFF scenes) around the mean source position, its
  radii from the spread of the source centres, swinging in depth, looking at the centre.
- ``wander``: a small figure-eight around each source in turn (in its image plane, about 5% of the
  distance to the centre), each loop starting and ending at the source, source rotation kept.

The scene centre is ``center`` when given (e.g. a robust median of the Gaussian means), else the
point nearest to all optical axes (least squares) when the axes converge in front of the cameras,
else a point on the mean viewing direction. Output intrinsics are rescaled to ``width``/``height``.
"""

from __future__ import annotations

import math

import torch

from structsplat.geometry.quaternions import matrix_to_quat, quat_slerp, quat_to_matrix
from structsplat.types import Cameras

__all__ = ["KINDS", "average_up", "look_at", "make_trajectory", "scene_center"]

KINDS = ("interpolate", "orbit", "spiral", "wander")


def _c2w(cameras: Cameras) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-to-world rotations [S, 3, 3] and centres [S, 3], in float64."""
    r = cameras.extrinsics[:, :, :3].double()
    t = cameras.extrinsics[:, :, 3].double()
    rt = r.transpose(1, 2)
    return rt, -(rt @ t[..., None])[..., 0]


def _w2c(r_c2w: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """World-to-camera [R | t] [N, 3, 4] from camera-to-world rotations [N, 3, 3] and centres [N, 3]."""
    r = r_c2w.transpose(1, 2)
    t = -(r @ centres[..., None])
    return torch.cat([r, t], dim=2)


def average_up(cameras: Cameras) -> torch.Tensor:
    """World up direction: the normalised mean of the cameras' up axes (-y in OpenCV) [3]."""
    r, _ = _c2w(cameras)
    up = -r[:, :, 1].mean(0)
    n = up.norm()
    return up / n if n > 1e-9 else -r[0, :, 1]


def scene_center(cameras: Cameras, *, depth: float | None = None) -> torch.Tensor:
    """The point the cameras look at [3].

    The least-squares point nearest to all optical axes, if it is well defined and in front of
    every camera; otherwise the mean centre moved along the mean viewing direction by ``depth``
    (default: twice the camera spread, or 1 model unit for a single camera).

    Args:
        cameras: source cameras [S]
        depth: fallback distance along the mean viewing direction

    Returns:
        World point, float64 [3].
    """
    r, c = _c2w(cameras)
    d = r[:, :, 2]  # optical axes in world space [S, 3]
    if len(cameras) >= 2:
        proj = torch.eye(3, dtype=d.dtype) - d[:, :, None] * d[:, None, :]  # [S, 3, 3]
        a = proj.sum(0)
        b = (proj @ c[..., None]).sum(0)[:, 0]
        eig = torch.linalg.eigvalsh(a)
        if eig[0] > 1e-3 * eig[-1]:
            p = torch.linalg.solve(a, b)
            if bool((((p - c) * d).sum(-1) > 0).all()):
                return p
    spread = float((c - c.mean(0)).norm(dim=1).max()) if len(cameras) >= 2 else 0.0
    if depth is None:
        depth = 2.0 * spread if spread > 1e-9 else 1.0
    forward = d.mean(0)
    forward = forward / forward.norm().clamp_min(1e-12)
    return c.mean(0) + depth * forward


def look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """Camera-to-world rotations of cameras at ``eye`` looking at ``target`` (OpenCV axes).

    Args:
        eye: camera centres [N, 3]
        target: points looked at [N, 3] or [3]
        up: world up direction [3]; the image's y axis points against it

    Returns:
        Rotations whose columns are the camera x, y, z axes in world space [N, 3, 3].
    """
    z = target - eye
    z = z / z.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    up = up.to(z).expand_as(z)
    x = torch.linalg.cross(z, up)
    bad = x.norm(dim=-1) < 1e-6  # looking straight along up: pick any perpendicular
    if bad.any():
        alt = torch.tensor([1.0, 0.0, 0.0], dtype=z.dtype).expand_as(z)
        x = torch.where(bad[:, None], torch.linalg.cross(z, alt), x)
    x = x / x.norm(dim=-1, keepdim=True)
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], dim=-1)


def _ease(u: torch.Tensor) -> torch.Tensor:
    return u * u * (3.0 - 2.0 * u)


def _catmull_rom(points: torch.Tensor, seg: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Centripetal Catmull-Rom (Barry-Goldman) through ``points`` [S, 3] at segment ``seg`` [N], local ``t`` [N]."""
    ext = torch.cat([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]])  # [S+2, 3]
    p0, p1, p2, p3 = (ext[seg + k] for k in range(4))
    dt = [((b - a).norm(dim=-1).clamp_min(1e-9)) ** 0.5 for a, b in ((p0, p1), (p1, p2), (p2, p3))]
    t0 = torch.zeros_like(t)
    t1 = t0 + dt[0]
    t2 = t1 + dt[1]
    t3 = t2 + dt[2]
    tt = (t1 + t * dt[1])[:, None]
    t0, t1, t2, t3 = (x[:, None] for x in (t0, t1, t2, t3))
    a1 = (t1 - tt) / (t1 - t0) * p0 + (tt - t0) / (t1 - t0) * p1
    a2 = (t2 - tt) / (t2 - t1) * p1 + (tt - t1) / (t2 - t1) * p2
    a3 = (t3 - tt) / (t3 - t2) * p2 + (tt - t2) / (t3 - t2) * p3
    b1 = (t2 - tt) / (t2 - t0) * a1 + (tt - t0) / (t2 - t0) * a2
    b2 = (t3 - tt) / (t3 - t1) * a2 + (tt - t1) / (t3 - t1) * a3
    return (t2 - tt) / (t2 - t1) * b1 + (tt - t1) / (t2 - t1) * b2


def _interpolate(cameras: Cameras, n: int, ease: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r, c = _c2w(cameras)
    k = cameras.intrinsics.double()
    s = len(cameras)
    if s == 1:
        return r.expand(n, 3, 3), c.expand(n, 3), k.expand(n, 3, 3)
    q = matrix_to_quat(r)
    step = (c[1:] - c[:-1]).norm(dim=1)
    angle = 2 * torch.acos((q[1:] * q[:-1]).sum(-1).abs().clamp(max=1.0))
    weight = step / step.sum() if step.sum() > 1e-12 else torch.zeros_like(step)
    if angle.sum() > 1e-9:
        weight = weight + angle / angle.sum()
    if weight.sum() <= 0:
        weight = torch.ones_like(step)
    knots = torch.cat([torch.zeros(1, dtype=weight.dtype), torch.cumsum(weight, 0)])
    u = torch.linspace(0.0, 1.0, n, dtype=torch.float64)
    u = (_ease(u) if ease else u) * knots[-1]
    seg = torch.searchsorted(knots, u, right=True).sub(1).clamp(0, s - 2)
    t = ((u - knots[seg]) / (knots[seg + 1] - knots[seg]).clamp_min(1e-12)).clamp(0.0, 1.0)
    centres = _catmull_rom(c, seg, t) if s > 2 else c[0] + t[:, None] * (c[1] - c[0])
    rot = quat_to_matrix(quat_slerp(q[seg], q[seg + 1], t))
    intr = k[seg] + t[:, None, None] * (k[seg + 1] - k[seg])
    centres[0], centres[-1], rot[0], rot[-1] = c[0], c[-1], r[0], r[-1]  # exact at the ends
    return rot, centres, intr


def _basis(up: torch.Tensor, towards: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors spanning the plane perpendicular to ``up``; the first along ``towards``."""
    e1 = towards - (towards @ up) * up
    if e1.norm() < 1e-9:
        e1 = torch.linalg.cross(up, torch.tensor([1.0, 0.0, 0.0], dtype=up.dtype))
        if e1.norm() < 1e-9:
            e1 = torch.linalg.cross(up, torch.tensor([0.0, 1.0, 0.0], dtype=up.dtype))
    e1 = e1 / e1.norm()
    return e1, torch.linalg.cross(up, e1)


def _orbit(cameras: Cameras, n: int, center: torch.Tensor, up: torch.Tensor, radius: float | None,
           arc: float) -> tuple[torch.Tensor, torch.Tensor]:
    _, c = _c2w(cameras)
    offset = c[0] - center
    height = float(offset @ up)
    e1, e2 = _basis(up, offset)
    flat = float((offset - height * up).norm())
    if radius is not None:  # keep the first camera's elevation angle at the given distance
        dist = max(float(offset.norm()), 1e-12)
        flat, height = radius * flat / dist, radius * height / dist
    if flat < 1e-9:
        flat = max(abs(height), 1.0)
    phi = torch.linspace(0.0, math.radians(arc), n + (1 if abs(arc) >= 360 else 0), dtype=torch.float64)[:n]
    eye = center + height * up + flat * (torch.cos(phi)[:, None] * e1 + torch.sin(phi)[:, None] * e2)
    return look_at(eye, center, up), eye


def _spiral(cameras: Cameras, n: int, center: torch.Tensor, up: torch.Tensor, radius: float | None,
            turns: float) -> tuple[torch.Tensor, torch.Tensor]:
    _, c = _c2w(cameras)
    mean = c.mean(0)
    forward = center - mean
    dist = float(forward.norm().clamp_min(1e-9))
    forward = forward / dist
    right = torch.linalg.cross(forward, up)
    right = right / right.norm().clamp_min(1e-12)
    down = torch.linalg.cross(forward, right)
    rel = c - mean
    rx = float((rel @ right).abs().max())
    ry = float((rel @ down).abs().max())
    base = radius if radius is not None else max(rx, ry, 0.05 * dist)
    rx, ry = max(rx, 0.5 * base), max(ry, 0.5 * base)
    if radius is not None:
        rx = ry = radius
    theta = torch.linspace(0.0, 2 * math.pi * turns, n + 1, dtype=torch.float64)[:n]
    depth = 0.25 * min(rx, ry) * torch.sin(theta / turns) if turns else torch.zeros_like(theta)
    eye = (mean + torch.cos(theta)[:, None] * rx * right + torch.sin(theta)[:, None] * ry * down
           + depth[:, None] * forward)
    return look_at(eye, center, up), eye


def _wander(cameras: Cameras, n: int, center: torch.Tensor, radius: float | None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r, c = _c2w(cameras)
    s = len(cameras)
    counts = [n // s + (1 if i < n % s else 0) for i in range(s)]
    rots, eyes, owner = [], [], []
    for i, m in enumerate(counts):
        if m == 0:
            continue
        amp = radius if radius is not None else 0.05 * float((center - c[i]).norm().clamp_min(1e-9))
        t = torch.linspace(0.0, 1.0, m + 1, dtype=torch.float64)[:m]
        dx = amp * torch.sin(2 * math.pi * t)
        dy = 0.5 * amp * torch.sin(4 * math.pi * t)
        eyes.append(c[i] + dx[:, None] * r[i, :, 0] + dy[:, None] * r[i, :, 1])
        rots.append(r[i].expand(m, 3, 3))
        owner += [i] * m
    return torch.cat(rots), torch.cat(eyes), torch.as_tensor(owner)


def _output_size(cameras: Cameras, width: int | None, height: int | None) -> tuple[int, int]:
    w0, h0 = cameras.width, cameras.height
    if width is None and height is None:
        return w0, h0
    if width is None:
        width = max(1, round(w0 * height / h0))
    if height is None:
        height = max(1, round(h0 * width / w0))
    if width <= 0 or height <= 0:
        raise ValueError(f"output size must be positive, got {width}x{height}")
    return int(width), int(height)


def make_trajectory(
    cameras: Cameras,
    kind: str = "interpolate",
    n_frames: int = 120,
    *,
    width: int | None = None,
    height: int | None = None,
    center: torch.Tensor | None = None,
    up: torch.Tensor | None = None,
    radius: float | None = None,
    arc: float = 360.0,
    turns: float = 2.0,
    ease: bool = True,
) -> Cameras:
    """A camera path for a fly-through video, made from the source cameras.

    Args:
        cameras: source cameras, in path order for ``interpolate`` [S]
        kind: "interpolate", "orbit", "spiral" or "wander" (see the module docstring)
        n_frames: number of output cameras
        width: output image width (None: the sources'; the height follows the aspect if not given)
        height: output image height (None: the sources', or from ``width`` and the aspect)
        center: scene centre looked at, e.g. a robust median of the Gaussian means [3]
        up: world up direction (None: the average camera up) [3]
        radius: orbit distance / spiral radius / wander amplitude (None: from the cameras)
        arc: degrees swept by ``orbit`` (360: a closed loop without a repeated frame)
        turns: number of loops of ``spiral``
        ease: ease in and out along ``interpolate`` (start and end at rest)

    Returns:
        ``Cameras`` with ``n_frames`` views, role "target", names "<kind>_NNNN", intrinsics
        rescaled to the output size, in the dtype of the input extrinsics.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown trajectory kind {kind!r}; use one of {', '.join(KINDS)}")
    if n_frames < 1:
        raise ValueError(f"n_frames must be at least 1, got {n_frames}")
    if len(cameras) == 0:
        raise ValueError("a trajectory needs at least one source camera")
    dtype = cameras.extrinsics.dtype
    up_v = average_up(cameras) if up is None else torch.as_tensor(up, dtype=torch.float64)
    up_v = up_v / up_v.norm().clamp_min(1e-12)
    ctr = scene_center(cameras) if center is None else torch.as_tensor(center, dtype=torch.float64).reshape(3)
    k_mean = cameras.intrinsics.double().mean(0)
    if kind == "interpolate":
        rot, eye, intr = _interpolate(cameras, n_frames, ease)
    elif kind == "wander":
        rot, eye, owner = _wander(cameras, n_frames, ctr, radius)
        intr = cameras.intrinsics.double()[owner]
    else:
        if kind == "orbit":
            rot, eye = _orbit(cameras, n_frames, ctr, up_v, radius, arc)
        else:
            rot, eye = _spiral(cameras, n_frames, ctr, up_v, radius, turns)
        intr = k_mean.expand(n_frames, 3, 3)
    out_w, out_h = _output_size(cameras, width, height)
    scale = torch.tensor([out_w / cameras.width, out_h / cameras.height, 1.0], dtype=torch.float64)
    intr = intr * scale[None, :, None]
    intr[:, 2] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    return Cameras(
        extrinsics=_w2c(rot, eye).to(dtype).contiguous(),
        intrinsics=intr.to(cameras.intrinsics.dtype).contiguous(),
        width=out_w,
        height=out_h,
        names=[f"{kind}_{i:04d}" for i in range(n_frames)],
        roles=["target"] * n_frames,
    )
