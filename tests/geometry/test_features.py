"""Keypoints and matches: the ratio test against another place, and affine simulation for oblique views."""

from __future__ import annotations

import cv2
import numpy as np

from structsplat.data.textures import make_texture
from structsplat.geometry.features import Features, detect, match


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
