"""Two views related by their matches alone (structsplat.geometry.two_view), on exact synthetic matches."""

from __future__ import annotations

import math

import torch

from structsplat.geometry.matched_cameras import MatchConfig
from structsplat.geometry.two_view import relative_turn, triangulate

_C = MatchConfig()
_SETTINGS = (_C.reprojection_px, _C.chain_min_inliers, _C.chain_homography_share, _C.chain_homography_spread)


def _angle(a: torch.Tensor, b: torch.Tensor) -> float:
    c = ((a.double().T @ b.double()).trace() - 1) / 2
    return math.degrees(math.acos(float(c.clamp(-1, 1))))


def _turn(axis: list[float], deg: float) -> torch.Tensor:
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm() * math.radians(deg)
    x = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]], dtype=torch.float64)
    return torch.linalg.matrix_exp(x)


def _project(points: torch.Tensor, rot: torch.Tensor, t: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    cam = points @ rot.T + t
    return (cam @ k.T)[:, :2] / cam[:, 2:]


def test_the_relative_turn_of_two_views_comes_from_the_homography_or_the_essential_matrix():
    """A pure turn is read from the homography (the essential matrix has no baseline to work with);
    a plane seen from two places fits a homography as well, but one far from a rotation, so the
    essential matrix gives the turn there."""
    gen = torch.Generator().manual_seed(0)
    k = torch.tensor([[150.0, 0.0, 98.0], [0.0, 150.0, 56.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    rot = _turn([0.2, 1.0, 0.1], 25.0)
    zero = torch.zeros(3, dtype=torch.float64)
    depth = 2.0 + 6.0 * torch.rand(300, 1, generator=gen, dtype=torch.float64)
    pix = torch.rand(300, 2, generator=gen, dtype=torch.float64) * torch.tensor([196.0, 112.0], dtype=torch.float64)
    points = torch.cat([(pix - k[:2, 2]) / k[0, 0], torch.ones(300, 1, dtype=torch.float64)], dim=1) * depth
    b = _project(points, rot, zero, k)
    keep = (b[:, 0] > 0) & (b[:, 0] < 196) & (b[:, 1] > 0) & (b[:, 1] < 112)
    found = relative_turn(pix[keep].numpy(), b[keep].numpy(), k.numpy(), k.numpy(), *_SETTINGS)
    assert found is not None and found[1] >= 0.9 * int(keep.sum())
    assert _angle(torch.from_numpy(found[0]), rot) < 0.05
    # a plane (z = 4 + x / 2) seen from a second place 1.2 m to the side, turned 20°
    plane = torch.cat([(pix - k[:2, 2]) / k[0, 0], torch.ones(300, 1, dtype=torch.float64)], dim=1)
    plane = plane * (4.0 / (1.0 - 0.5 * plane[:, :1]))
    rot = _turn([0.0, 1.0, 0.0], -20.0)
    centre = torch.tensor([1.2, 0.0, 0.2], dtype=torch.float64)
    b = _project(plane, rot, -rot @ centre, k)
    found = relative_turn(pix.numpy(), b.numpy(), k.numpy(), k.numpy(), *_SETTINGS)
    assert found is not None and _angle(torch.from_numpy(found[0]), rot) < 0.5
    assert relative_turn(pix[:10].numpy(), b[:10].numpy(), k.numpy(), k.numpy(), *_SETTINGS) is None


def test_two_placed_views_triangulate_their_matches_and_trust_only_the_well_seen_ones():
    """Exact matches give back their points; a match 4 px off its epipolar line, a point behind a camera and points
    the two rays see at under the parallax bound are not trusted."""
    gen = torch.Generator().manual_seed(1)
    k = torch.tensor([[150.0, 0.0, 98.0], [0.0, 150.0, 56.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    world = torch.cat([torch.rand(200, 2, generator=gen, dtype=torch.float64) * 4 - 2,
                       3.0 + 5.0 * torch.rand(200, 1, generator=gen, dtype=torch.float64)], dim=1)
    world[-1] = torch.tensor([0.1, 0.0, 400.0], dtype=torch.float64)  # far: the rays all but parallel
    eye, zero = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    rot = _turn([0.0, 1.0, 0.0], -8.0)
    centre = torch.tensor([0.8, 0.1, 0.0], dtype=torch.float64)
    ext_a = torch.cat([eye, zero[:, None]], dim=1)
    ext_b = torch.cat([rot, (-rot @ centre)[:, None]], dim=1)
    p_a, p_b = _project(world, eye, zero, k), _project(world, rot, -rot @ centre, k)
    p_b[0] += torch.tensor([0.0, 4.0], dtype=torch.float64)  # a wrong match: off its epipolar line
    found, ok = triangulate(p_a.numpy(), p_b.numpy(), k.numpy(), k.numpy(), ext_a.numpy(), ext_b.numpy(), 1.5, 2.0)
    rays = [world - torch.zeros(3, dtype=torch.float64), world - centre]
    parallax = torch.rad2deg(torch.arccos((rays[0] * rays[1]).sum(1) / rays[0].norm(dim=1) / rays[1].norm(dim=1)))
    expect = parallax >= 2.0
    expect[0] = False
    assert int(expect.sum()) >= 100 and not bool(expect[-1])
    assert ok.tolist() == expect.tolist()
    torch.testing.assert_close(torch.from_numpy(found[ok]), world[expect], atol=1e-8, rtol=0)
    # a point behind the first camera (its mirror through the camera passes the reprojection)
    behind = -world[1:2]
    _, ok_behind = triangulate(_project(behind, eye, zero, k).numpy(), _project(behind, rot, -rot @ centre, k).numpy(),
                               k.numpy(), k.numpy(), ext_a.numpy(), ext_b.numpy(), 1.5, 0.0)
    assert ok_behind.tolist() == [False]
    empty = triangulate(p_a[:0].numpy(), p_b[:0].numpy(), k.numpy(), k.numpy(), ext_a.numpy(), ext_b.numpy(), 1.5, 2.0)
    assert empty[0].shape == (0, 3) and empty[1].shape == (0,)
