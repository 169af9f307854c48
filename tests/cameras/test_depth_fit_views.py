"""The depth fit follows the points it is given, and the view choice keeps chosen views overlapping."""

import numpy as np

from structsplat.cameras.depth_fit import DepthFitOptions, fit_depth, sample_map
from structsplat.cameras.sfm import SfmResult
from structsplat.cameras.views import choose_overlapping, view_overlaps


def _plane(h=120, w=200):
    """A tilted plane's depth: 2 at the top row to 6 at the bottom, and a box nearer in the middle."""
    rows = np.linspace(2.0, 6.0, h)[:, None] * np.ones((1, w))
    rows[40:80, 80:130] = 1.5
    return rows


def test_sample_map_is_bilinear_with_pixel_centres_at_half():
    m = np.arange(12, dtype=np.float64).reshape(3, 4)
    uv = np.array([[0.5, 0.5], [1.5, 0.5], [1.0, 0.5], [1.0, 1.0], [3.5, 2.5]])
    np.testing.assert_allclose(sample_map(m, uv), [0, 1, 0.5, 2.5, 11])


def test_fit_follows_the_points_where_the_network_depth_is_flat():
    truth = _plane()
    rng = np.random.default_rng(1)
    h, w = truth.shape
    uv = np.stack([rng.uniform(0, w, 900), rng.uniform(0, h, 900)], axis=1)
    z = sample_map(truth, uv) * 0.37  # SfM's scale is arbitrary
    fit_uv, fit_z, test_uv, test_z = uv[:700], z[:700], uv[700:], z[700:]
    net = np.full((h, w), 3.0)  # no shape at all
    fit = fit_depth(net, fit_uv, fit_z)
    pred = sample_map(fit.depth.astype(np.float64), test_uv)
    rel = np.abs(pred - test_z) / test_z
    assert np.median(rel) < 0.05  # held-out points
    one_scale = np.abs(3.0 * np.median(fit_z / 3.0) - test_z) / test_z
    assert np.median(rel) < np.median(one_scale) / 3
    assert fit.points == 700 and fit.levels[0] > fit.levels[-1] >= DepthFitOptions().finest_px * 0.999


def test_fit_keeps_the_network_shape_at_the_view_scale_far_from_points():
    truth = _plane()
    h, w = truth.shape
    net = truth / 2.0  # the right shape at half the scale
    uv = np.array([[10.5 + i, 10.5 + j] for i in range(0, 40, 4) for j in range(0, 20, 4)], dtype=np.float64)
    z = sample_map(truth, uv)
    fit = fit_depth(net, uv, z)
    np.testing.assert_allclose(fit.scale, 2.0, rtol=1e-6)
    np.testing.assert_allclose(fit.depth[100:, 150:], truth[100:, 150:], rtol=1e-3)  # far from every point


def test_few_points_give_one_scale_only():
    net = _plane()
    uv = np.array([[5.5, 5.5], [50.5, 60.5], [100.5, 20.5]])
    z = sample_map(net, uv) * np.array([2.0, 2.2, 1.8])
    fit = fit_depth(net, uv, z)
    assert fit.levels == []
    np.testing.assert_allclose(fit.depth, net * 2.0, rtol=1e-5)


def _sfm_with_views(seen: list[list[int]]) -> SfmResult:
    f = len(seen)
    obs = [(np.array(s, dtype=np.int64), np.zeros((len(s), 2))) for s in seen]
    return SfmResult(names=[f"v{i}" for i in range(f)], sizes=[(64, 48)] * f, registered=[True] * f,
                     intrinsics=np.zeros((f, 3, 3)), extrinsics=np.zeros((f, 4, 4)), distortion=[None] * f,
                     points=np.zeros((1000, 3)), colors=np.zeros((1000, 3), np.uint8), observations=obs,
                     method="incremental")


def test_overlap_choice_spreads_the_views_and_keeps_each_tied_to_another():
    # a trajectory: frame k sees points 40k .. 40k+99 (consecutive frames share 60 %)
    seen = [list(range(40 * k, 40 * k + 100)) for k in range(10)]
    seen[4] = seen[4][:50]  # a frame with few points
    sfm = _sfm_with_views(seen)
    picks = choose_overlapping(sfm, 3, min_share=0.3)
    idx = [p.index for p in picks]
    assert idx == sorted(idx) and len(set(idx)) == 3
    over = view_overlaps(sfm, idx)
    for a in range(3):  # each view shares at least 30 % with another chosen view
        assert max(over[a, b] for b in range(3) if b != a) >= 0.3
    assert all(p.reason.startswith("overlap:") for p in picks)
    # two views: frames two apart share 20 % (< 30 %), so the second view is the first one's neighbour
    assert [p.index for p in choose_overlapping(sfm, 2, min_share=0.3)] == [0, 1]
    # with a lower share the pair spreads as far as the share allows
    assert [p.index for p in choose_overlapping(sfm, 2, min_share=0.15)] == [0, 2]


def test_overlap_choice_skips_unregistered_frames():
    seen = [list(range(10 * k, 10 * k + 50)) for k in range(6)]
    sfm = _sfm_with_views(seen)
    sfm.registered[2] = sfm.registered[3] = False
    idx = [p.index for p in choose_overlapping(sfm, 3)]
    assert 2 not in idx and 3 not in idx
