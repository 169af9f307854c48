"""The vectorisable exponential of the ``cpu`` compositing kernels, and the lane loop's channel blocks."""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit
from raster_helpers import KINDS, random_scene

from structsplat.render import rasterize
from structsplat.render.cpu_math import exp_neg, int_to_slot, slot_to_int


@njit(cache=False)
def _eval(x, out):
    for i in range(x.shape[0]):
        out[i] = exp_neg(x[i])


def _ulps(x: np.ndarray) -> np.ndarray:
    out = np.empty_like(x)
    _eval(x, out)
    ref = np.exp(-x.astype(np.float64))
    return np.abs(out.astype(np.float64) - ref) / np.spacing(ref.astype(np.float32)).astype(np.float64)


def test_float32_exp_is_within_1_25_ulp_over_its_range():
    grid = np.linspace(0.0, 80.0, 400_001, dtype=np.float32)
    rand = np.random.default_rng(0).uniform(0.0, 8.0, 200_000).astype(np.float32)  # where alpha ≥ 1/255 lives
    ends = np.array([0.0, np.float32(1e-30), np.float32(1e-7), np.log(255.0), 80.0], dtype=np.float32)
    assert float(_ulps(np.concatenate([grid, rand, ends])).max()) <= 1.25


def test_float32_exp_clamps_large_arguments_to_a_tiny_normal_float():
    x = np.array([80.0, 100.0, 1e30, np.inf], dtype=np.float32)
    out = np.empty_like(x)
    _eval(x, out)
    expected = np.float32(math.exp(-80.0))
    assert np.all(out > 0) and np.all(out == out[0])
    assert abs(float(out[0]) - float(expected)) <= float(np.spacing(expected))


def test_float64_exp_is_libm_exp():
    x = np.random.default_rng(1).uniform(0.0, 50.0, 10_000)
    out = np.empty_like(x)
    _eval(x, out)
    assert np.array_equal(out, np.array([math.exp(-v) for v in x]))


def test_features_past_four_channels_match_the_torch_reference():
    """The lane loop carries four channels; further ones take the per-channel loop (D = 7, plus depth)."""
    ins, vm, K = random_scene(3, ["bulk"] * 10 + list(KINDS), 35, 21)
    g = torch.Generator().manual_seed(4)
    ins[4] = torch.rand((ins[0].shape[0], 7), generator=g, dtype=ins[0].dtype)
    outs = {}
    for backend in ("torch", "cpu"):
        leaves = [t.clone().requires_grad_(True) for t in ins]
        r, a, meta = rasterize(*leaves, vm, K, 35, 21, mode="RGB+ED", backend=backend)
        (r.square().sum() + a.sum()).backward()
        outs[backend] = (r.detach(), a.detach(), meta.n_contrib, [t.grad for t in leaves])
    (rt, at, nt, gt), (rc, ac, nc, gc) = outs["torch"], outs["cpu"]
    assert rc.shape[-1] == 8
    assert torch.equal(nt, nc)
    assert (rt - rc).abs().max() < 1e-9 and (at - ac).abs().max() < 1e-10
    for a, b in zip(gt, gc, strict=True):
        assert float((a - b).abs().max() / a.abs().max().clamp_min(1e-12)) < 1e-8


@njit(cache=False)
def _roundtrip(values, like):
    out = np.empty(values.shape[0], dtype=np.int64)
    slots = np.empty(values.shape[0], dtype=like.dtype)
    for i in range(values.shape[0]):
        slots[i] = int_to_slot(values[i], like[0])
    for i in range(values.shape[0]):
        out[i] = slot_to_int(slots[i])
    return out


def test_integers_survive_float_slots_exactly():
    """Slot indices past 2^24 (where float32 values would round) come back exactly from float32 slots."""
    values = np.array([0, 1, 7, 2**24 + 1, 2**31 - 1, 123_456_789], dtype=np.int32)
    for like in (np.zeros(1, np.float32), np.zeros(1, np.float64)):
        assert np.array_equal(_roundtrip(values, like), values.astype(np.int64))
