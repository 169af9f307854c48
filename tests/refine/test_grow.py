"""Pruning and densification: Adam's moments follow the Gaussians, the view-space gradient is the projected
centre's, clone/split follow the size rule, the cap holds, and a sparse start grows where it must."""

from __future__ import annotations

import pytest
import torch
from refine_scenes import frames_of, look_at, truth

from structsplat.refine import RefineOptions, refine_gaussians, split_frames
from structsplat.refine.grow import SPLIT_SHRINK, DensifyStats, densify, prune, resize, seed_gaussians
from structsplat.refine.params import GaussianParams
from structsplat.types import Gaussians


def _params(n=6, scale=0.01):
    g = torch.Generator().manual_seed(0)
    means = torch.randn(n, 3, generator=g)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    scales = torch.full((n, 3), scale)
    return GaussianParams(Gaussians(means, quats, scales, torch.full((n,), 0.5), torch.rand(n, 3, generator=g)))


def _adam(params):
    groups = [{"params": [p], "lr": 1e-2, "name": name} for name, p in params.named_parameters()]
    opt = torch.optim.Adam(groups)
    loss = sum((p * p).sum() for p in params.parameters())
    loss.backward()
    opt.step()
    return opt


def test_resize_keeps_the_moments_of_the_kept_and_zeros_the_new():
    params = _params()
    opt = _adam(params)
    before = {name: opt.state[p]["exp_avg"].clone() for name, p in params.named_parameters()}
    keep = torch.tensor([True, False, True, True, False, True])
    extra = {name: torch.ones(2, *p.shape[1:]) for name, p in params.named_parameters()}
    resize(params, opt, keep, extra)
    assert len(params) == 6
    for name, p in params.named_parameters():
        state = opt.state[p]
        assert torch.equal(state["exp_avg"][:4], before[name][keep])
        assert torch.equal(state["exp_avg"][4:], torch.zeros(2, *p.shape[1:]))
        assert torch.equal(p.detach()[4:], torch.ones(2, *p.shape[1:]))
        group = next(g for g in opt.param_groups if g["name"] == name)
        assert group["params"][0] is p
    # the optimiser steps on the new tensors
    sum((p * p).sum() for p in params.parameters()).backward()
    opt.step()


def test_prune_drops_the_faint():
    params = _params()
    opt = _adam(params)
    with torch.no_grad():
        params.logit_opacities[[1, 4]] = -20.0
    keep = prune(params, opt, 0.005)
    assert keep.tolist() == [True, False, True, True, False, True] and len(params) == 4
    assert prune(params, opt, 0.005) is None


def test_view_space_gradient_is_that_of_the_projected_centre():
    """For a loss linear in each centre's pixel position, the stats hold |∂L/∂pixel| · (W/2, H/2)."""
    torch.manual_seed(0)
    w2c = look_at(torch.tensor([0.5, -0.3, -1.0], dtype=torch.float64), torch.tensor([0.0, 0.0, 3.0],
                                                                                      dtype=torch.float64))
    k = torch.tensor([[60.0, 0, 24], [0, 55.0, 16], [0, 0, 1]], dtype=torch.float64)
    means = (torch.randn(20, 3, dtype=torch.float64) * 0.5 + torch.tensor([0, 0, 3.0])).requires_grad_()
    cam = means @ w2c[:3, :3].T + w2c[:3, 3]
    u = k[0, 0] * cam[:, 0] / cam[:, 2] + k[0, 2]
    v = k[1, 1] * cam[:, 1] / cam[:, 2] + k[1, 2]
    a, b = torch.randn(20, dtype=torch.float64), torch.randn(20, dtype=torch.float64)
    (a * u + b * v).sum().backward()
    h, w = 32, 48
    stats = DensifyStats.zeros(20)
    stats.grad = stats.grad.double()
    visible = torch.ones(20, dtype=torch.bool)
    visible[3] = False
    stats.add(means.detach(), means.grad, w2c, k, (h, w), visible)
    # x and y of the camera gradient carry the pixel gradient exactly; z's part of ∂u/∂z is not used
    want = torch.sqrt((a * w / 2) ** 2 + (b * h / 2) ** 2)
    cam_g = means.grad @ w2c[:3, :3].T
    z = cam.detach()[:, 2]
    exact_xy = torch.sqrt((cam_g[:, 0] * z / k[0, 0] * w / 2) ** 2 + (cam_g[:, 1] * z / k[1, 1] * h / 2) ** 2)
    assert torch.allclose(stats.grad[visible], exact_xy[visible])
    assert torch.allclose(stats.grad[visible], want[visible], rtol=1e-9)
    assert stats.grad[3] == 0 and stats.seen.tolist() == [float(x) for x in visible]


def test_small_ones_clone_large_ones_split_under_the_cap():
    params = _params(n=4)
    with torch.no_grad():
        params.log_scales[2:] = torch.tensor(0.5).log()  # large: split
    opt = _adam(params)
    stats = DensifyStats(torch.tensor([1.0, 0.0, 1.0, 0.0]), torch.ones(4))
    means0, scales0 = params.means.detach().clone(), params.log_scales.detach().exp()
    out = densify(params, opt, stats, extent=2.0, grad_threshold=0.5, dense_fraction=0.01, max_gaussians=None,
                  generator=torch.Generator().manual_seed(0))
    assert out == {"cloned": 1, "split": 1}
    assert len(params) == 6  # 4 − 1 split + 1 clone + 2 children
    m = params.means.detach()
    assert torch.equal(m[:3], means0[[0, 1, 3]]) and torch.equal(m[3], means0[0])
    children = params.log_scales.detach().exp()[4:]
    assert children.shape == (2, 3)
    assert torch.allclose(children, scales0[2].expand(2, 3) / SPLIT_SHRINK)
    assert float((m[4] - means0[2]).norm()) < 3 * 0.5 * 3 ** 0.5 and not torch.equal(m[4], means0[2])

    params = _params(n=4)
    opt = _adam(params)
    stats = DensifyStats(torch.tensor([1.0, 3.0, 2.0, 0.0]), torch.ones(4))
    out = densify(params, opt, stats, extent=2.0, grad_threshold=0.5, dense_fraction=0.01, max_gaussians=5,
                  generator=torch.Generator().manual_seed(0))
    assert out == {"cloned": 1, "split": 0} and len(params) == 5  # the largest gradient only
    assert torch.equal(params.means.detach()[4], params.means.detach()[1])


def test_a_sparse_start_grows_and_fits_better_within_the_cap():
    t = truth()
    frames = split_frames(frames_of(t, count=7), 2)
    sparse = t.subset(torch.arange(len(t)) % 4 == 0)  # a quarter of the Gaussians: holes
    base = RefineOptions(steps=120, backend="cpu", poses=False, lr_scale=3.0, val_every=20)
    plain = refine_gaussians(sparse, frames, base)
    opts = RefineOptions(steps=120, backend="cpu", poses=False, lr_scale=3.0, val_every=20, densify=True, densify_every=20,
                         densify_until=0.7, grad_threshold=1e-4, max_gaussians=2 * len(sparse) - 10)
    grown = refine_gaussians(sparse, frames, opts)
    rec = grown.record
    assert rec["densified"] and sum(c + s for _, c, s in rec["densified"]) > 0
    assert [r[0] for r in rec["densified"]] == [20, 40, 60, 80]
    assert len(grown.gaussians) <= 2 * len(sparse) - 10
    assert rec["psnr_val_after"] > plain.record["psnr_val_after"] + 0.5, (rec["psnr_val_after"],
                                                                          plain.record["psnr_val_after"])
    assert "densified" not in plain.record
    again = refine_gaussians(sparse, frames, opts)
    assert torch.equal(again.gaussians.means, grown.gaussians.means)


def test_densify_options_are_checked():
    with pytest.raises(ValueError, match="densify_every"):
        RefineOptions(densify_every=0)
    with pytest.raises(ValueError, match="max_gaussians"):
        RefineOptions(max_gaussians=0)


def test_seeds_are_isotropic_at_the_distance_of_their_three_nearest_points():
    grid = torch.stack(torch.meshgrid(torch.arange(5.0), torch.arange(5.0), torch.arange(2.0) * 10, indexing="ij"),
                       -1).reshape(-1, 3) * 0.5
    colours = torch.rand(len(grid), 3)
    g = seed_gaussians(grid, colours, opacity=0.2, chunk=7)  # chunks that do not divide the count
    # an inner point of each 5×5 layer has 4 neighbours at 0.5: σ = 0.5; a corner has 2 at 0.5 and 1 at 0.5·√2
    corner = int(((grid == torch.tensor([0.0, 0.0, 0.0])).all(1)).nonzero())
    inner = int(((grid == torch.tensor([1.0, 1.0, 0.0])).all(1)).nonzero())
    assert torch.allclose(g.scales[inner], torch.full((3,), 0.5))
    assert torch.allclose(g.scales[corner], torch.full((3,), ((0.25 + 0.25 + 0.5) / 3) ** 0.5))
    assert torch.equal(g.colors, colours) and bool((g.opacities == 0.2).all())
    assert torch.equal(g.quats[:, 0], torch.ones(len(grid)))


def test_seed_points_join_the_start_and_are_recorded():
    from dataclasses import replace

    t = truth()
    frames = split_frames(frames_of(t, count=5), 1)
    half = t.subset(t.means[:, 0] < 0)  # the left half given; the right half's centres are the seeds
    right = t.subset(t.means[:, 0] >= 0)
    frames = replace(frames, seeds=(right.means, right.colors))
    opts = RefineOptions(steps=60, backend="cpu", poses=False, lr_scale=3.0, val_every=20, seed_points=True)
    res = refine_gaussians(half, frames, opts)
    assert res.record["seeded"] == len(right) and res.record["gaussians_before"] == len(half)
    plain = refine_gaussians(half, frames, replace(opts, seed_points=False))
    assert "seeded" not in plain.record
    assert res.record["psnr_val_after"] > plain.record["psnr_val_after"] + 1.0, (res.record, plain.record)
    # given Gaussians with higher SH bands: the seeds join with theirs at zero
    banded = replace(half, sh_rest=torch.full((len(half), 3, 3), 0.01))
    sh = refine_gaussians(banded, frames, replace(opts, steps=2, sh_degree=1))
    assert sh.record["seeded"] == len(right) and sh.gaussians.sh_rest.shape[1:] == (3, 3)
