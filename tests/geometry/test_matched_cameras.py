"""Cameras solved from feature matches and depth: exact procedural views, wrong guesses to start from."""

from __future__ import annotations

import math

import pytest
import torch

from structsplat.data.synthetic import SyntheticConfig, SyntheticScene
from structsplat.geometry.backproject import unproject_depth
from structsplat.geometry.features import detect, match
from structsplat.geometry.matched_cameras import (
    MatchConfig,
    move_gaussians,
    solve_source_cameras,
)
from structsplat.geometry.quaternions import quat_to_matrix
from structsplat.geometry.target_cameras import solve_target_cameras


def _angle(a: torch.Tensor, b: torch.Tensor) -> float:
    c = ((a.double().T @ b.double()).trace() - 1) / 2
    return math.degrees(math.acos(float(c.clamp(-1, 1))))


@pytest.fixture(scope="module")
def scene():
    views, depth = SyntheticScene(1_000_002, SyntheticConfig(size=(112, 196))).views([0, 6, 2, 4])
    return views, depth


def test_sift_matches_between_neighbouring_procedural_views_are_mostly_right(scene):
    views, depth = scene
    a, b = detect(views.images[0]), detect(views.images[2])
    pairs = match(a, b)
    assert len(a) > 100 and len(pairs) > 50
    # where frame 0's matched points land in frame 2 by the exact depth and cameras
    ext, k = views.cameras.extrinsics, views.cameras.intrinsics
    world = unproject_depth(depth[0], ext[0], k[0])  # depth at pixel centres, back-projected at integers
    pa = torch.from_numpy(a.points[pairs[:, 0]]).round().long().clamp(min=0)
    p = world[pa[:, 1].clamp(max=111), pa[:, 0].clamp(max=195)]
    cam = p @ ext[2, :, :3].T + ext[2, :, 3]
    uv = (cam @ k[2].T)[:, :2] / cam[:, 2:]
    err = (uv - torch.from_numpy(b.points[pairs[:, 1]]).float()).norm(dim=1)
    assert float((err < 2.0).float().mean()) > 0.8


def test_sources_and_targets_are_solved_from_a_wrong_start(scene):
    views, depth = scene
    ext, k = views.cameras.extrinsics, views.cameras.intrinsics
    guess_ext = torch.zeros(2, 3, 4)
    guess_ext[:, :, :3] = torch.eye(3)  # the network answers "no motion"
    guess_k = k[:2].clone()
    guess_k[:, 0, 0] *= 1.25  # and a focal length 25 % off
    guess_k[:, 1, 1] *= 1.25
    own = torch.stack([depth[0], 0.75 * depth[1]])  # the second view's depth at 3/4 of the scale
    src = solve_source_cameras(views.images[:2], own, guess_ext, guess_k)
    assert src.solved == [True, True] and src.inliers[1] >= 30 and src.method == ["reference", "pnp"]
    assert _angle(src.extrinsics[1, :, :3], ext[1, :, :3]) < 1.0
    assert float(src.intrinsics[0, 0, 0] / k[0, 0, 0]) == pytest.approx(1.0, abs=0.06)
    assert float(src.depth_scale[1]) == pytest.approx(4 / 3, rel=0.05)
    centre = -ext[1, :, :3].T @ ext[1, :, 3]
    solved_centre = -src.extrinsics[1, :, :3].T @ src.extrinsics[1, :, 3]
    assert float((solved_centre - centre).norm() / depth[0].median()) < 0.02  # this path turns more than it moves

    tar = solve_target_cameras(views.images[2:], src, own, torch.cat([guess_ext[:1]] * 2), torch.cat([guess_k[:1]] * 2))
    assert tar.solved == [True, True] and tar.method == ["pnp", "pnp"]
    for i in range(2):
        assert _angle(tar.extrinsics[i, :, :3], ext[2 + i, :, :3]) < 1.0
        assert float(tar.intrinsics[i, 0, 0] / k[2 + i, 0, 0]) == pytest.approx(1.0, abs=0.06)
    assert float(tar.depth_scale.sum()) == 2.0


def test_a_view_of_something_else_keeps_the_network_camera(scene):
    views, depth = scene
    other, _ = SyntheticScene(5, SyntheticConfig(size=(112, 196))).views([0])
    flat = torch.full_like(views.images[0], 0.5)
    ext = torch.zeros(3, 3, 4)
    ext[:, :, :3] = torch.eye(3)
    ext[2, 0, 3] = 0.3
    k = views.cameras.intrinsics[:3]
    src = solve_source_cameras(torch.stack([views.images[0], flat, views.images[1]]), depth[[0, 0, 1]], ext, k)
    assert src.solved == [True, False, True]  # the flat view is skipped; the third still solves against the first
    assert src.method == ["reference", "network", "pnp"]
    assert torch.equal(src.extrinsics[1], ext[1]) and float(src.depth_scale[1]) == 1.0
    tar = solve_target_cameras(other.images, src, depth[[0, 0, 1]], ext[2:], k[2:])
    assert tar.solved == [False] and torch.equal(tar.extrinsics, ext[2:]) and torch.equal(tar.intrinsics, k[2:])
    assert MatchConfig(focal_steps=1).grid().tolist() == [1.0]


def test_moved_gaussians_are_those_back_projected_with_the_new_cameras():
    torch.manual_seed(0)
    h, w = 6, 8
    depth = torch.rand(2, h, w) + 1.0
    k = torch.tensor([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]]).expand(2, 3, 3)
    old = torch.zeros(2, 3, 4)
    old[:, :, :3] = torch.eye(3)
    new = old.clone()
    a = math.radians(20)
    new[1, :, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    new[1, :, 3] = torch.tensor([0.2, -0.1, 0.3])
    scale, factor = torch.tensor([1.0, 1.7]), torch.tensor([1.0, 1.3])
    means = unproject_depth(depth, old, k).reshape(-1, 3)
    quats = torch.tensor([1.0, 0, 0, 0]).expand(len(means), 4)
    view = torch.arange(2).repeat_interleave(h * w)
    m, q, s = move_gaussians(means, quats, torch.ones(len(means), 3), view, old, new, scale, factor)
    k_new = k.clone()
    k_new[:, :2, :2] *= factor[:, None, None]
    expected = unproject_depth(depth * scale[:, None, None], new, k_new).reshape(-1, 3)
    torch.testing.assert_close(m, expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(s[view == 1], torch.full((h * w, 3), 1.7))
    # identity Gaussians of view 1 now have the orientation of its new camera-to-world rotation
    torch.testing.assert_close(quat_to_matrix(q[view == 1][0]), new[1, :, :3].T, atol=1e-6, rtol=1e-6)


def test_a_pose_the_other_views_depth_contradicts_is_not_kept():
    """The reverse check: view 1's depth, matched back, must place view 0 where it is."""
    views, depth = SyntheticScene(1_000_013, SyntheticConfig(size=(112, 196))).views([0, 10])  # 27° turn and a move
    ext, k = views.cameras.extrinsics, views.cameras.intrinsics
    fixed = MatchConfig(focal_steps=1)
    assert solve_source_cameras(views.images, depth, ext, k, fixed).solved == [True, True]
    wrong = torch.stack([depth[0], 1.0 / depth[1]])  # near and far swapped in the second view
    # measured: the reverse solve puts the first camera 18° off
    assert solve_source_cameras(views.images, wrong, ext, k, fixed).solved == [True, False]
    unchecked = MatchConfig(focal_steps=1, reverse_check_deg=0.0, max_depth_scale=0.0, essential_min_inliers=0)
    assert solve_source_cameras(views.images, wrong, ext, k, unchecked).solved == [True, True]
    # the depth-scale bound alone refuses it as well (it asks for a scale of about median(d)² = 5)
    bounded = MatchConfig(focal_steps=1, reverse_check_deg=0.0, essential_min_inliers=0)
    assert solve_source_cameras(views.images, wrong, ext, k, bounded).solved == [True, False]


def test_a_view_whose_depth_is_twice_off_in_scale_is_not_kept(scene):
    """Source depths are predicted together, in one frame: a pose that asks the second view's depth to
    double (a false consensus, as on the fox's repeated wallpaper: 0.49) is refused unless unbounded."""
    views, depth = scene
    ext, k = views.cameras.extrinsics[:2], views.cameras.intrinsics[:2]
    own = torch.stack([depth[0], 0.5 * depth[1]])
    fixed = MatchConfig(focal_steps=1)
    assert solve_source_cameras(views.images[:2], own, ext, k, fixed).solved == [True, False]
    unbounded = solve_source_cameras(views.images[:2], own, ext, k, MatchConfig(focal_steps=1, max_depth_scale=0))
    assert unbounded.solved == [True, True] and float(unbounded.depth_scale[1]) == pytest.approx(2.0, rel=0.05)


@pytest.fixture(scope="module")
def bent_reference():
    """A 35° turn whose reference depth is bent by a smooth bump (up to e^±0.5), the second view starting
    at the network's "no motion": (views, true depth, true cameras, intrinsics, bent depth, start)."""
    views, depth = SyntheticScene(1_000_006, SyntheticConfig(size=(112, 196))).views([0, 10])
    ext, k = views.cameras.extrinsics, views.cameras.intrinsics
    u = torch.linspace(-0.5, 0.5, 196)
    v = torch.linspace(-0.5, 0.5, 112)[:, None]
    bent = torch.stack([depth[0] * torch.exp(0.5 * torch.cos(6 * u) * torch.cos(6 * v)), depth[1]])
    start = ext.clone()
    start[1] = ext[0]
    return views, depth, ext, k, bent, start


def test_a_view_pnp_cannot_place_is_placed_from_the_essential_matrix(bent_reference):
    """With the bent reference depth PnP at the network's focal length finds no consensus; the essential
    matrix of the same matches places the view, and the bent depth still gives its scale. Measured: 89
    inliers, 1.80° off, depth scale 0.964."""
    views, depth, ext, k, bent, start = bent_reference
    assert _angle(start[1, :, :3], ext[1, :, :3]) > 30
    first_try = MatchConfig(focal_steps=1, essential_min_inliers=0, affine_tilt=0)
    without = solve_source_cameras(views.images, bent, start, k, first_try)
    assert without.solved == [True, False] and without.method == ["reference", "network"]
    src = solve_source_cameras(views.images, bent, start, k, MatchConfig(focal_steps=1))
    assert src.solved == [True, True] and src.method == ["reference", "essential"] and src.inliers[1] >= 50
    assert _angle(src.extrinsics[1, :, :3], ext[1, :, :3]) < 3.0
    assert float(src.depth_scale[1]) == pytest.approx(1.0, abs=0.1)
    centre = -ext[1, :, :3].T @ ext[1, :, 3]
    solved_centre = -src.extrinsics[1, :, :3].T @ src.extrinsics[1, :, 3]
    assert float((solved_centre - centre).norm() / depth[0].median()) < 0.05
    # a depth that disagrees with the triangulation beyond one factor gives no pose
    noisy = torch.stack([bent[0] * torch.exp(torch.randn(112, 196, generator=torch.Generator().manual_seed(0))),
                         depth[1]])
    sift_only = MatchConfig(focal_steps=1, affine_tilt=0)
    assert solve_source_cameras(views.images, noisy, start, k, sift_only).solved == [True, False]


def test_a_source_neither_sift_try_places_is_placed_with_asift_keypoints(bent_reference):
    """The bent reference with the essential matrix off: ASIFT's many more matches on this 35° turn give
    PnP its consensus. Measured: 588 inliers, 0.19° off, depth scale 0.965."""
    views, _, ext, k, bent, start = bent_reference
    src = solve_source_cameras(views.images, bent, start, k, MatchConfig(focal_steps=1, essential_min_inliers=0))
    assert src.solved == [True, True] and src.method == ["reference", "pnp"]
    assert src.keypoints == ["sift", "asift"] and src.inliers[1] >= 200
    assert _angle(src.extrinsics[1, :, :3], ext[1, :, :3]) < 1.0
    assert float(src.depth_scale[1]) == pytest.approx(1.0, abs=0.1)
    assert src.summary()["keypoints"] == ["sift", "asift"] and len(src.affine_features) == 2


def test_a_target_sift_cannot_place_is_placed_with_asift_keypoints():
    """A target 59° from its source, with a ratio test strict enough (0.6) that SIFT's matches give no pose:
    the second try with ASIFT keypoints (the sources' detected on ``source_images``) places it. Without
    those images there is no second try. Measured: 919 inliers, 0.33° off."""
    views, depth = SyntheticScene(1_000_013, SyntheticConfig(size=(112, 196))).views([0, 22])
    ext, k = views.cameras.extrinsics, views.cameras.intrinsics
    config = MatchConfig(focal_steps=1, ratio=0.6)
    src = solve_source_cameras(views.images[:1], depth[:1], ext[:1], k[:1], config)
    assert src.affine_features == []  # every source placed: no ASIFT keypoints detected
    plain = solve_target_cameras(views.images[1:], src, depth[:1], ext[:1], k[1:], config)
    assert plain.solved == [False] and plain.method == ["network"]
    torch.testing.assert_close(plain.extrinsics, ext[:1])  # the network's camera kept (here: the source's)
    t = solve_target_cameras(views.images[1:], src, depth[:1], ext[:1], k[1:], config, source_images=views.images[:1])
    assert t.solved == [True] and t.keypoints == ["asift"] and t.inliers[0] >= 200
    assert _angle(t.extrinsics[0, :, :3], ext[1, :, :3]) < 1.0


def test_a_target_no_source_places_is_turned_from_a_placed_target_it_overlaps():
    """Targets 33° and 63° from their one source, with a ratio test (0.6) strict enough that the far one
    matches the source too little for PnP (and no ASIFT try): it overlaps the near one, and their
    relative turn places it. Measured: 70 inliers, 1.5° off; without the chain it keeps the network's
    camera, 63.5° off. Its focal length and centre are the near one's."""
    views, depth = SyntheticScene(1_000_013, SyntheticConfig(size=(112, 196))).views([0, 12, 23])
    ext, k = views.cameras.extrinsics, views.cameras.intrinsics
    start = ext[:1].expand(2, 3, 4)
    off = MatchConfig(focal_steps=1, ratio=0.6, affine_tilt=0, chain_min_inliers=0)
    src = solve_source_cameras(views.images[:1], depth[:1], ext[:1], k[:1], off)
    plain = solve_target_cameras(views.images[1:], src, depth[:1], start, k[1:], off)
    assert plain.method == ["pnp", "network"] and _angle(plain.extrinsics[1, :, :3], ext[2, :, :3]) > 60
    config = MatchConfig(focal_steps=1, ratio=0.6, affine_tilt=0)
    t = solve_target_cameras(views.images[1:], src, depth[:1], start, k[1:], config)
    assert t.solved == [True, True] and t.method == ["pnp", "chained"] and t.keypoints == ["sift", "sift"]
    assert t.inliers[1] >= 40
    assert _angle(t.extrinsics[0, :, :3], ext[1, :, :3]) < 1.0
    assert _angle(t.extrinsics[1, :, :3], ext[2, :, :3]) < 3.0
    torch.testing.assert_close(t.intrinsics[1], t.intrinsics[0])
    centres = [-e[:, :3].T @ e[:, 3] for e in t.extrinsics]
    torch.testing.assert_close(centres[1], centres[0])
    assert t.summary()["method"] == ["pnp", "chained"]


def test_targets_are_placed_on_the_points_two_sources_triangulate_where_the_depth_is_wrong():
    """A depth pressed flat (``median · (d / median)^0.4``) on an orbit: PnP through it turns both targets
    2.6–2.8° off; with the points the two placed sources triangulate in place of the depth's where their
    rays meet at 2° or more, they are 1.05–1.07° off (measured). With one source nothing is triangulated."""
    views, depth = SyntheticScene(1_000_013, SyntheticConfig(size=(112, 196))).views([0, 10, 4, 7])
    ext, k = views.cameras.extrinsics, views.cameras.intrinsics
    src = solve_source_cameras(views.images[:2], depth[:2], ext[:2], k[:2], MatchConfig(focal_steps=1))
    assert src.method == ["reference", "pnp"] and _angle(src.extrinsics[1, :, :3], ext[1, :, :3]) < 0.5
    flat = depth[:2].median() * (depth[:2] / depth[:2].median()) ** 0.4
    start = ext[:1].expand(2, 3, 4)
    errors = {}
    for parallax in (0.0, 2.0):
        t = solve_target_cameras(views.images[2:], src, flat, start, k[2:],
                                 MatchConfig(focal_steps=1, target_parallax_deg=parallax))
        assert t.method == ["pnp", "pnp"]
        errors[parallax] = [_angle(t.extrinsics[i, :, :3], ext[2 + i, :, :3]) for i in range(2)]
    assert min(errors[0.0]) > 2.2 and max(errors[2.0]) < 1.4
    one = solve_source_cameras(views.images[:1], depth[:1], ext[:1], k[:1], MatchConfig(focal_steps=1))
    a = solve_target_cameras(views.images[2:], one, flat[:1], start, k[2:], MatchConfig(focal_steps=1))
    b = solve_target_cameras(views.images[2:], one, flat[:1], start, k[2:],
                             MatchConfig(focal_steps=1, target_parallax_deg=0.0))
    torch.testing.assert_close(a.extrinsics, b.extrinsics, atol=0, rtol=0)
