"""Fly-through trajectories: end points, orthonormal rotations, orbits around the centre, sizes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from structsplat.geometry.trajectory import KINDS, average_up, look_at, make_trajectory, scene_center
from structsplat.types import Cameras

FOX = Path(__file__).resolve().parents[2] / "examples" / "fox" / "cameras.json"


def _ring_cameras(n: int = 5, target=(0.3, -0.2, 4.0), dist: float = 3.0, arc: float = 120.0,
                  elev: float = 0.2) -> Cameras:
    """Cameras on an arc around ``target``, all looking at it, world up = -y (OpenCV)."""
    target_t = torch.tensor(target, dtype=torch.float64)
    up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
    phi = torch.linspace(-math.radians(arc) / 2, math.radians(arc) / 2, n, dtype=torch.float64)
    eye = target_t + dist * torch.stack([torch.sin(phi), elev * torch.ones_like(phi), -torch.cos(phi)], -1)
    r = look_at(eye, target_t, up)
    w2c = torch.cat([r.transpose(1, 2), -(r.transpose(1, 2) @ eye[..., None])], 2)
    k = torch.tensor([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]).expand(n, 3, 3).clone()
    k[:, 0, 0] += torch.arange(n) * 10.0  # distinct focal lengths to check blending
    return Cameras(extrinsics=w2c.float(), intrinsics=k, width=320, height=240)


def _fox() -> Cameras:
    data = json.loads(FOX.read_text())
    c2w = torch.tensor([f["c2w"] for f in data["frames"]], dtype=torch.float64)
    k = torch.tensor([[[f["fx"], 0, f["cx"]], [0, f["fy"], f["cy"]], [0, 0, 1]] for f in data["frames"]])
    return Cameras(extrinsics=torch.linalg.inv(c2w)[:, :3].float(), intrinsics=k.float(), width=360, height=640)


def _check_rotations(cams: Cameras) -> None:
    r = cams.extrinsics[:, :, :3].double()
    eye = torch.eye(3, dtype=torch.float64).expand_as(r)
    torch.testing.assert_close(r @ r.transpose(1, 2), eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(len(cams), dtype=torch.float64), atol=1e-5, rtol=0)


def _camera_coords(cams: Cameras, point: torch.Tensor) -> torch.Tensor:
    return (cams.extrinsics[:, :, :3] @ point.float() + cams.extrinsics[:, :, 3])  # [N, 3]


def test_scene_center_and_up():
    cams = _ring_cameras()
    torch.testing.assert_close(scene_center(cams), torch.tensor([0.3, -0.2, 4.0], dtype=torch.float64),
                               atol=1e-4, rtol=0)
    level = _ring_cameras(elev=0.0)  # cameras level with the target: their up is the world up
    torch.testing.assert_close(average_up(level), torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64),
                               atol=1e-6, rtol=0)
    tilt = torch.rad2deg(torch.acos(-average_up(cams)[1]))
    assert 0.5 < float(tilt) < 12.0  # looking down at the target from 11 degrees above
    # Parallel axes (forward-facing rig): no convergence point, fall back in front of the cameras.
    w2c = torch.zeros(3, 3, 4)
    w2c[:, :, :3] = torch.eye(3)
    w2c[:, 0, 3] = torch.tensor([-1.0, 0.0, 1.0])  # centres at x = 1, 0, -1
    flat = Cameras(extrinsics=w2c, intrinsics=torch.eye(3).expand(3, 3, 3).clone(), width=4, height=4)
    c = scene_center(flat)
    assert c[2] > 0.5 and abs(float(c[0])) < 1e-9
    one = flat.subset([1])
    torch.testing.assert_close(scene_center(one), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))


def test_interpolate_passes_through_the_sources():
    src = _ring_cameras(5)
    path = make_trajectory(src, "interpolate", 200)
    assert len(path) == 200 and path.roles == ["target"] * 200 and path.names[0] == "interpolate_0000"
    torch.testing.assert_close(path.extrinsics[0], src.extrinsics[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(path.extrinsics[-1], src.extrinsics[-1], atol=1e-5, rtol=0)
    torch.testing.assert_close(path.intrinsics[[0, -1]], src.intrinsics[[0, -1]])
    _check_rotations(path)
    # Every interior source is visited: some frame is within a small fraction of the spacing.
    spacing = (src.centers[1] - src.centers[0]).norm()
    for c in src.centers[1:-1]:
        assert (path.centers - c).norm(dim=1).min() < 0.03 * spacing
    # Smooth: no jumps between consecutive frames, at rest at both ends (ease in/out).
    steps = (path.centers[1:] - path.centers[:-1]).norm(dim=1)
    assert steps.max() < 3.0 * steps.mean()
    assert steps[0] < 0.2 * steps.mean() and steps[-1] < 0.2 * steps.mean()
    # The spline stays near the circle the sources lie on (centripetal: no overshoot).
    dist = (path.centers.double() - torch.tensor([0.3, -0.2, 4.0], dtype=torch.float64)).norm(dim=1)
    radius = 3.0 * math.sqrt(1 + 0.2**2)
    assert float(dist.min()) > 0.97 * radius and float(dist.max()) < 1.001 * radius
    # Focal lengths are blended between the sources.
    fx = path.intrinsics[:, 0, 0]
    assert float(fx.min()) >= 300 - 1e-3 and float(fx.max()) <= 340 + 1e-3
    assert bool((fx[1:] >= fx[:-1] - 1e-3).all())


def test_two_sources_ease_and_single_source():
    src = _ring_cameras(2)
    path = make_trajectory(src, "interpolate", 11)
    torch.testing.assert_close(path.extrinsics[[0, -1]], src.extrinsics, atol=1e-5, rtol=0)
    a, b = src.centers
    offsets = ((path.centers - a) @ (b - a)) / (b - a).norm() ** 2  # fraction along the segment
    torch.testing.assert_close(offsets[5], torch.tensor(0.5), atol=1e-4, rtol=0)
    assert offsets[1] < 0.05 and offsets[9] > 0.95  # smoothstep: slow start and end
    _check_rotations(path)
    linear = make_trajectory(src, "interpolate", 11, ease=False)
    off = ((linear.centers - a) @ (b - a)) / (b - a).norm() ** 2
    assert 0.05 < off[1] < 0.15
    still = make_trajectory(src.subset([0]), "interpolate", 4)
    torch.testing.assert_close(still.extrinsics, src.extrinsics[:1].expand(4, 3, 4))


@pytest.mark.parametrize("arc", [360.0, 90.0])
def test_orbit_constant_distance_and_looks_at_the_centre(arc):
    src = _ring_cameras()
    centre = torch.tensor([0.3, -0.2, 4.0], dtype=torch.float64)
    path = make_trajectory(src, "orbit", 36, arc=arc)
    assert len(path) == 36
    _check_rotations(path)
    dist = (path.centers.double() - centre).norm(dim=1)
    torch.testing.assert_close(dist, torch.full_like(dist, float(dist[0])), atol=1e-4, rtol=0)
    torch.testing.assert_close(dist[0], (src.centers[0].double() - centre).norm(), atol=1e-4, rtol=0)
    torch.testing.assert_close(path.centers[0], src.centers[0], atol=1e-4, rtol=0)  # starts at the first camera
    cam = _camera_coords(path, centre)
    assert bool((cam[:, 2] > 0).all())
    torch.testing.assert_close(cam[:, :2], torch.zeros(36, 2), atol=1e-4, rtol=0)  # centre on the optical axis
    # The orbit is perpendicular to up: constant height.
    height = path.centers.double() @ average_up(src)
    torch.testing.assert_close(height, torch.full_like(height, float(height[0])), atol=1e-4, rtol=0)
    up = average_up(src).float()
    flat = path.centers - centre.float()
    flat = flat - (flat @ up)[:, None] * up  # azimuth: the angle in the plane perpendicular to up
    swept = torch.rad2deg(torch.acos(torch.nn.functional.cosine_similarity(flat[0], flat[-1], dim=0)))
    expected = 350.0 if arc == 360.0 else 90.0  # a closed loop does not repeat its first frame
    assert abs(float(swept) - min(expected, 360 - expected)) < 0.5
    bigger = make_trajectory(src, "orbit", 8, radius=5.0, center=centre)
    torch.testing.assert_close((bigger.centers.double() - centre).norm(dim=1), torch.full((8,), 5.0,
                               dtype=torch.float64), atol=1e-4, rtol=0)


def test_spiral_and_wander():
    src = _ring_cameras()
    centre = scene_center(src)
    spiral = make_trajectory(src, "spiral", 40)
    _check_rotations(spiral)
    cam = _camera_coords(spiral, centre)
    assert bool((cam[:, 2] > 0).all())
    torch.testing.assert_close(cam[:, :2], torch.zeros(40, 2), atol=1e-4, rtol=0)
    assert (spiral.centers - src.centers.mean(0)).norm(dim=1).min() > 0.1  # it moves around the mean

    wander = make_trajectory(src, "wander", 23)
    assert len(wander) == 23
    _check_rotations(wander)
    starts = [0, 5, 10, 15, 19]  # 23 frames over 5 sources: 5, 5, 5, 4, 4
    for i, s in enumerate(starts):
        torch.testing.assert_close(wander.extrinsics[s], src.extrinsics[i], atol=1e-5, rtol=0)
        torch.testing.assert_close(wander.extrinsics[s, :, :3], wander.extrinsics[s + 2, :, :3])
    reach = (wander.centers - src.centers.repeat_interleave(torch.tensor([5, 5, 5, 4, 4]), 0)).norm(dim=1)
    assert 0.05 < float(reach.max()) < 0.2  # ~5% of the 3-unit distance to the centre


def test_sizes_counts_and_errors():
    src = _ring_cameras()
    for kind in KINDS:
        path = make_trajectory(src, kind, 7, width=640)
        assert len(path) == 7 and (path.width, path.height) == (640, 480)
        torch.testing.assert_close(path.intrinsics[:, 0, 2], torch.full((7,), 320.0))
        assert path.extrinsics.dtype == torch.float32
    path = make_trajectory(src, "orbit", 3, width=100, height=50)
    k = src.intrinsics.mean(0)
    torch.testing.assert_close(path.intrinsics[0, 0, 0], k[0, 0] * 100 / 320)
    torch.testing.assert_close(path.intrinsics[0, 1, 1], k[1, 1] * 50 / 240)
    assert make_trajectory(src, "interpolate", 1).extrinsics.shape == (1, 3, 4)
    with pytest.raises(ValueError, match="unknown trajectory kind"):
        make_trajectory(src, "zigzag", 5)
    with pytest.raises(ValueError, match="n_frames"):
        make_trajectory(src, "orbit", 0)


def test_real_fox_cameras_keep_the_subject_in_view():
    fox = _fox()
    centre = scene_center(fox)
    for kind in KINDS:
        path = make_trajectory(fox, kind, 24, width=180)
        _check_rotations(path)
        cam = _camera_coords(path, centre)
        uv = (path.intrinsics @ cam[..., None])[..., 0]
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        assert bool((cam[:, 2] > 0).all()), kind
        assert bool(((u > 0) & (u < path.width) & (v > 0) & (v < path.height)).all()), kind
