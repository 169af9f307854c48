"""The refinement loop on a tiny scene: it sharpens a wrong guess on frames it never fitted, keeps the best
state on the validation frames, stops on its budgets and on Ctrl-C with a consistent scene, repeats."""

from __future__ import annotations

import pytest
import torch
from refine_scenes import frames_of, perturbed, truth

from structsplat.refine import RefineOptions, refine_gaussians, render_frame, split_frames
from structsplat.refine.params import GaussianParams
from structsplat.runtime.progress import Reporter
from structsplat.types import Gaussians


def _setup(count=7):
    t = truth()
    frames = split_frames(frames_of(t, count=count), 2)
    return perturbed(t), frames


@torch.no_grad()
def _val_psnr(g, frames):
    from structsplat.render.metrics import psnr

    p = GaussianParams(g)
    w2c = frames.w2c_4x4()
    out = []
    for i in frames.indices("val"):
        img, _, _ = render_frame(p, w2c[i], frames.intrinsics[i], frames.size, None, "cpu")
        out.append(float(psnr(img.clamp(0, 1)[None], frames.images[i][None])[0]))
    return sum(out) / len(out)


def test_refinement_raises_psnr_on_held_out_frames():
    start, frames = _setup()
    assert frames.indices("val") == [2, 4]
    before = _val_psnr(start, frames)
    res = refine_gaussians(start, frames, RefineOptions(steps=150, val_every=25, backend="cpu", poses=False,
                                                        lr_scale=4.0))
    after = _val_psnr(res.gaussians, frames)
    assert res.record["psnr_val_before"] == pytest.approx(before, abs=1e-3)
    assert res.record["psnr_val_after"] == pytest.approx(after, abs=1e-3)
    assert after > before + 4.0, (before, after)
    assert res.record["steps"] == 150 and res.record["stopped"] == "steps"
    assert res.record["psnr_fit_after"] > res.record["psnr_fit_before"] + 4.0


def test_never_ends_worse_on_validation():
    start, frames = _setup()
    # a learning rate that wrecks the scene: the start is kept
    res = refine_gaussians(start, frames, RefineOptions(steps=30, val_every=10, backend="cpu", lr_scale=300.0))
    assert res.record["kept_step"] == 0
    assert res.record["psnr_val_after"] >= res.record["psnr_val_before"] - 1e-6
    assert len(res.gaussians) <= len(start)


def test_budgets_stop_the_run():
    start, frames = _setup()
    none = refine_gaussians(start, frames, RefineOptions(steps=0, backend="cpu"))
    assert none.record["steps"] == 0 and torch.allclose(none.gaussians.means, start.means)
    timed = refine_gaussians(start, frames, RefineOptions(steps=10_000, seconds=0.0, backend="cpu"))
    assert timed.record["steps"] == 0 and timed.record["stopped"] == "seconds"
    five = refine_gaussians(start, frames, RefineOptions(steps=5, backend="cpu"))
    assert five.record["steps"] == 5 and len(five.record["loss_curve"]) >= 1


class _Interrupt(Reporter):
    def __init__(self, at: int):
        self.at, self.n = at, 0

    def advance(self, task, amount: float = 1.0) -> None:
        self.n += 1
        if self.n == self.at:
            raise KeyboardInterrupt


@pytest.mark.parametrize("val", [0, 2])
def test_ctrl_c_returns_a_consistent_scene(val):
    t = truth()
    frames = split_frames(frames_of(t, count=6), val)
    res = refine_gaussians(perturbed(t), frames, RefineOptions(steps=100, val_every=3, backend="cpu"),
                           reporter=_Interrupt(7))
    assert res.record["stopped"] == "interrupted"
    assert res.record["steps"] == 7  # the interrupt came in the 7th step's progress update
    g = res.gaussians
    assert all(bool(torch.isfinite(x).all()) for x in (g.means, g.quats, g.scales, g.opacities, g.colors))
    assert len({len(x) for x in (g.means, g.quats, g.scales, g.opacities, g.colors)}) == 1


def test_same_seed_same_result_and_pruning():
    start, frames = _setup()
    opts = RefineOptions(steps=20, backend="cpu", prune_every=10)
    a = refine_gaussians(start, frames, opts)
    b = refine_gaussians(start, frames, opts)
    assert torch.equal(a.gaussians.means, b.gaussians.means)
    assert a.record["loss_curve"] == b.record["loss_curve"]
    faint = perturbed(truth())
    faint.opacities[::3] = 1e-4  # a third of the Gaussians invisible: pruned at step 10
    c = refine_gaussians(faint, frames, opts)
    assert c.record["gaussians_after"] <= len(faint) - len(faint) // 3


def test_pose_deltas_fix_the_reference_and_correct_a_moved_frame():
    t = truth()
    frames = frames_of(t, count=5)
    moved = frames.extrinsics.clone()
    moved[3, :, 3] += torch.tensor([0.03, -0.02, 0.0])  # one frame's camera a little off
    from dataclasses import replace

    frames = replace(frames, extrinsics=moved)
    res = refine_gaussians(t, frames, RefineOptions(steps=120, backend="cpu", lr_scale=3.0), reference=0)
    assert torch.allclose(res.extrinsics[0], frames.extrinsics[0], atol=1e-6)
    err_before = float((moved[3, :, 3] - frames_of(t, count=5).extrinsics[3, :, 3]).norm())
    err_after = float((res.extrinsics[3, :, 3] - frames_of(t, count=5).extrinsics[3, :, 3]).norm())
    assert err_after < 0.85 * err_before, (err_before, err_after)


def test_footprint_floor_widens_every_axis_to_a_pixel_of_the_nearest_frame():
    from structsplat.refine.loop import _floor_scales

    t = truth()
    frames = frames_of(t, count=3)
    tiny = Gaussians(t.means, t.quats, torch.full_like(t.scales, 1e-4) * torch.tensor([1.0, 2.0, 0.5]),
                     t.opacities, t.colors)
    out = _floor_scales(tiny, frames, 1.0)
    # the nearest frame is at distance ~3 with focal 40: one pixel is ~3/40 units
    assert float(out.scales.min()) > 0.5 * 3 / 40  # the thinnest axis too: a needle in the image plane is a stripe
    assert torch.equal(_floor_scales(tiny, frames, 0.0).scales, tiny.scales)
    big = _floor_scales(t, frames, 1e-3)  # already wider than the floor: unchanged
    assert torch.equal(big.scales, t.scales)


def test_the_widened_start_leaves_no_screen_door_when_seen_larger():
    """Needles on the model's pixel grid (the thinnest axis in the image plane, as the network predicts many)
    cover a view three times the frames' size without gaps once widened; as they come they are stripes."""
    from structsplat.refine.loop import _floor_scales
    from structsplat.render import rasterize

    frames = frames_of(truth(), count=1)  # focal 40 at distance 3: a frame pixel is 0.075 units on the plane
    step = 2 * 3 / 40  # the model's grid: two frame pixels, as the refinement frames are twice the views' size
    u = torch.arange(-12, 13) * step
    yy, xx = torch.meshgrid(u, u, indexing="ij")
    n = xx.numel()
    means = torch.stack([xx.ravel(), yy.ravel(), torch.full((n,), 3.0)], 1)
    scales = torch.tensor([1e-4, 0.1, 2e-4]).expand(n, 3).clone()  # thin across x, long in y, thin along z
    quats = torch.tensor([1.0, 0, 0, 0]).expand(n, 4).clone()
    needles = Gaussians(means, quats, scales, torch.full((n,), 0.95), torch.full((n, 3), 0.5))
    k = torch.tensor([[[120.0, 0, 72], [0, 120.0, 48], [0, 0, 1]]])  # three times the frame's focal length
    w2c = torch.eye(4)[None]

    def coverage(g):
        _, alpha, _ = rasterize(g.means, g.quats, g.scales, g.opacities, g.colors, w2c, k, 144, 96, backend="cpu")
        return alpha[0, 24:72, 36:108, 0]  # the centre, well inside the grid

    assert float(coverage(needles).min()) < 0.5  # stripes: the background shows between them
    assert float(coverage(_floor_scales(needles, frames, 1.0)).min()) > 0.85  # σ half the grid: no gap
