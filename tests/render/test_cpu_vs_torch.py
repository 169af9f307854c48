"""The ``cpu`` backend against the ``torch`` reference on random scenes of every edge-case kind."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from raster_helpers import KINDS, random_scene

from structsplat.render import rasterize

SETTINGS = settings(max_examples=12, deadline=None, derandomize=True, database=None)


def _render_both(seed, kinds, width, height, mode="RGB+ED", grads=True):
    ins, vm, K = random_scene(seed, kinds, width, height)
    out = {}
    g = torch.Generator().manual_seed(seed + 1)
    weights = None
    for backend in ("torch", "cpu"):
        leaves = [t.clone().requires_grad_(grads) for t in ins]
        r, a, meta = rasterize(*leaves, vm, K, width, height, mode=mode, backend=backend)
        if weights is None:
            weights = (
                torch.randn(r.shape, generator=g, dtype=r.dtype),
                torch.randn(a.shape, generator=g, dtype=r.dtype),
            )
        if grads:
            ((r * weights[0]).sum() + (a * weights[1]).sum()).backward()
        out[backend] = (r.detach(), a.detach(), meta, [t.grad for t in leaves])
    return out


scene = st.tuples(
    st.integers(0, 2**31 - 1),
    st.lists(st.sampled_from(KINDS), min_size=1, max_size=8),
    st.integers(17, 40),
    st.integers(13, 34),
)


@pytest.mark.slow
@SETTINGS
@given(scene)
def test_cpu_matches_torch_values_and_gradients(args):
    seed, kinds, width, height = args
    out = _render_both(seed, ["bulk", *kinds], width, height)
    (rt, at, mt, gt), (rc, ac, mc, gc) = out["torch"], out["cpu"]
    assert torch.equal(mt.radii, mc.radii)
    assert torch.equal(mt.n_contrib, mc.n_contrib)
    assert mt.n_isects == mc.n_isects
    assert torch.equal(mt.flatten_ids, mc.flatten_ids)
    vis = mt.visible
    assert torch.allclose(mt.means2d[vis], mc.means2d[vis], rtol=1e-12, atol=1e-9)
    assert torch.allclose(mt.conics[vis], mc.conics[vis], rtol=1e-9, atol=1e-12)
    assert (rt - rc).abs().max() < 1e-9 and (at - ac).abs().max() < 1e-10
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors"), gt, gc, strict=True):
        scale = a.abs().max().clamp_min(1e-12)
        assert float((a - b).abs().max() / scale) < 1e-8, name


@settings(max_examples=6, deadline=None, derandomize=True, database=None)
@given(scene, st.sampled_from(["RGB", "D", "ED", "RGB+D"]))
def test_cpu_matches_torch_every_mode(args, mode):
    seed, kinds, width, height = args
    out = _render_both(seed, ["bulk", *kinds], width, height, mode=mode)
    (rt, at, _, gt), (rc, ac, _, gc) = out["torch"], out["cpu"]
    assert rt.shape == rc.shape
    assert (rt - rc).abs().max() < 1e-9 and (at - ac).abs().max() < 1e-10
    for a, b in zip(gt, gc, strict=True):
        assert float((a - b).abs().max() / a.abs().max().clamp_min(1e-12)) < 1e-8


def test_cpu_float32_matches_torch_float32():
    ins, vm, K = random_scene(5, ["bulk"] * 20 + list(KINDS), 37, 29, dtype=torch.float32)
    rt, at, _ = rasterize(*ins, vm, K, 37, 29, mode="RGB+ED", backend="torch")
    rc, ac, _ = rasterize(*ins, vm, K, 37, 29, mode="RGB+ED", backend="cpu")
    assert rc.dtype == torch.float32
    assert (rt[..., :3] - rc[..., :3]).abs().max() < 5e-5 and (at - ac).abs().max() < 5e-5


def test_equal_depths_keep_flatten_order():
    """Exact duplicates (bitwise-equal depths) keep flatten-id order in both backends, as gsplat does."""
    ins, vm, K = random_scene(21, ["bulk"] * 3, 30, 22)
    dup = [torch.cat([t, t.flip(0), t]) for t in ins]
    dup[4] = torch.rand(dup[4].shape, generator=torch.Generator().manual_seed(0), dtype=dup[4].dtype)
    rt, at, mt = rasterize(*dup, vm, K, 30, 22, mode="RGB+ED", backend="torch")
    rc, ac, mc = rasterize(*dup, vm, K, 30, 22, mode="RGB+ED", backend="cpu")
    assert torch.equal(mt.isect_ids, mc.isect_ids) and torch.equal(mt.flatten_ids, mc.flatten_ids)
    keys = mc.isect_ids
    ties = (keys[1:] == keys[:-1]).nonzero()[:, 0]
    assert ties.numel() > 0
    assert bool((mc.flatten_ids[ties + 1] > mc.flatten_ids[ties]).all())
    assert (rt - rc).abs().max() < 1e-9 and (at - ac).abs().max() < 1e-10
