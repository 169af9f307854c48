"""Keypoints and matches: the ratio test against another place, and affine simulation for oblique views."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from structsplat.data.textures import make_texture
from structsplat.geometry.features import Features, detect, match, match_opencv, nearest

FOX = Path(__file__).resolve().parents[2] / "examples" / "fox" / "images"


def _features(points, descriptors) -> Features:
    return Features(np.asarray(points, np.float64), np.asarray(descriptors, np.float32))


def test_a_point_found_twice_passes_the_ratio_test_against_another_place():
    rng = np.random.default_rng(0)
    d = rng.random((3, 128)).astype(np.float32) * 10
    a = _features([[10.0, 10.0]], d[:1])
    # in b the point is there twice (two orientations or two simulated views), plus an unrelated point
    b = _features([[30.0, 20.0], [30.2, 20.1], [80.0, 50.0]], [d[0] + 0.1, d[0] - 0.1, d[2]])
    pairs = match(a, b, distinct_px=1.0)
    assert len(pairs) == 1 and pairs[0, 0] == 0 and pairs[0, 1] in (0, 1)
    assert len(match(a, b)) == 0  # the plain test's literal second neighbour is the same point again
    # at another place the same twin is ambiguous, and rejected either way
    twin_elsewhere = _features([[30.0, 20.0], [70.0, 60.0], [80.0, 50.0]], [d[0] + 0.1, d[0] - 0.1, d[2]])
    assert len(match(a, twin_elsewhere, distinct_px=1.0)) == 0


def test_each_pair_of_places_is_matched_once():
    rng = np.random.default_rng(1)
    d = rng.random((2, 128)).astype(np.float32) * 10
    a = _features([[5.0, 5.0], [5.1, 5.0], [40.0, 40.0]], [d[0], d[0] + 0.05, d[1]])
    b = _features([[7.0, 9.0], [7.1, 9.0], [60.0, 30.0]], [d[0] + 0.1, d[0] + 0.12, d[1] + 0.1])
    pairs = match(a, b, distinct_px=1.0)
    places = {(tuple(a.points[i].round()), tuple(b.points[j].round())) for i, j in pairs}
    assert len(pairs) == len(places) == 2


def test_nearest_neighbours_are_the_exact_ones_in_order_with_ties_by_index():
    rng = np.random.default_rng(5)
    # SIFT-like descriptors: whole numbers 0-255, so exact ties happen; more rows than one block
    b = rng.integers(0, 256, (700, 128)).astype(np.float32)
    a = np.concatenate([b[rng.integers(0, 700, 2600)] + rng.integers(-3, 4, (2600, 128)), b[:5]]).astype(np.float32)
    b = np.concatenate([b, b[:3]])  # rows 700-702 repeat rows 0-2: an exact tie
    idx, dist = nearest(a, b, 3)
    full = np.sqrt(((a[:, None, :].astype(np.float64) - b[None].astype(np.float64)) ** 2).sum(-1))
    want = np.lexsort((np.broadcast_to(np.arange(len(b)), full.shape), full), axis=1)[:, :3]
    np.testing.assert_array_equal(idx, want)
    np.testing.assert_allclose(dist, np.take_along_axis(full, want, 1), rtol=1e-12)
    assert list(idx[-5, :2]) == [0, 700] and dist[-5, 0] == dist[-5, 1] == 0  # the tie: lower index first
    assert nearest(a[:4], b[:2], 8)[0].shape == (4, 2)  # never more neighbours than there are


def test_matches_are_those_of_opencvs_brute_force_matcher_on_real_keypoints():
    one, two = (cv2.cvtColor(cv2.resize(cv2.imread(str(FOX / name)), (294, 168), interpolation=cv2.INTER_AREA),
                             cv2.COLOR_BGR2RGB).astype(np.float32) / 255 for name in ("0004.jpg", "0007.jpg"))
    for tilt, distinct_px in ((0, 0.0), (2, 1.0)):
        a, b = detect(one, max_tilt=tilt), detect(two, max_tilt=tilt)
        ours = match(a, b, distinct_px=distinct_px)
        assert len(a) > 1000 and len(ours) > 100
        np.testing.assert_array_equal(ours, match_opencv(a, b, distinct_px=distinct_px))


def _tilted_pair(tilt_deg: float):
    """A textured plane seen head-on and from ``tilt_deg`` away, and the homography between the two."""
    tex = make_texture(np.random.default_rng(3), size=384, kind="noise", photos=())
    tex = np.clip(tex + 0.5 * make_texture(np.random.default_rng(4), size=384, kind="blocks", photos=()), 0, 1)
    h, w = 224, 392
    front = cv2.resize(tex, (w, h), interpolation=cv2.INTER_AREA)
    f = 300.0
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    t = np.radians(tilt_deg)
    rot = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    # the plane z = 1 in the first camera; the second turns about the plane's centre
    centre = np.array([0, 0, 1.0])
    trans = centre - rot @ centre
    homography = k @ (rot + np.outer(trans, [0, 0, 1.0])) @ np.linalg.inv(k)
    oblique = cv2.warpPerspective(front, homography, (w, h), flags=cv2.INTER_AREA)
    return front, oblique, homography


def _right_matches(front, oblique, homography, max_tilt: int) -> int:
    a = detect(front, upsample=1.0, max_tilt=max_tilt)
    b = detect(oblique, upsample=1.0, max_tilt=max_tilt)
    pairs = match(a, b, distinct_px=1.0 if max_tilt > 1 else 0.0)
    if len(pairs) == 0:
        return 0
    p = cv2.perspectiveTransform(a.points[pairs[:, 0]][None].astype(np.float64), homography)[0]
    return int((np.linalg.norm(p - b.points[pairs[:, 1]], axis=1) < 2.0).sum())


def test_affine_simulation_matches_a_steeply_tilted_surface():
    """A plane turned 65°: plain SIFT finds 8 right matches, ASIFT (tilt 3) 118 (measured)."""
    front, oblique, homography = _tilted_pair(65.0)
    plain = _right_matches(front, oblique, homography, 0)
    affine = _right_matches(front, oblique, homography, 3)
    assert affine >= 40 and affine > 3 * plain, (plain, affine)
