"""The evaluation view transform (shorter side to 256, centre crop) and the target metrics after it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from structsplat.data.eval_crop import (
    EVAL_SIZE,
    EvalSummary,
    TargetMetrics,
    eval_crop,
    eval_resize_shape,
    target_metrics,
)
from structsplat.render.metrics import LPIPS, psnr, ssim


def _aa_weights(n_in: int, n_out: int) -> np.ndarray:
    """torch's antialiased bilinear resampling along one axis with align_corners=True, written out:
    s = (n_in − 1)/(n_out − 1); output i is centred at s·(i + ½) in pixel-edge coordinates; input j
    (centre j + ½) weighs max(0, 1 − |j + ½ − centre| / max(s, 1)), normalised over the row."""
    s = (n_in - 1) / (n_out - 1)
    support = max(s, 1.0)
    w = np.zeros((n_out, n_in))
    for i in range(n_out):
        centre = s * (i + 0.5)
        for j in range(n_in):
            w[i, j] = max(0.0, 1.0 - abs(j + 0.5 - centre) / support)
        w[i] /= w[i].sum()
    return w


def _reference_resize(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """[C, H0, W0] -> [C, h, w] with the separable weights above (float64)."""
    wh, ww = _aa_weights(img.shape[1], h), _aa_weights(img.shape[2], w)
    return np.stack([wh @ ch @ ww.T for ch in img])


def test_resize_shapes():
    assert eval_resize_shape(294, 518) == (256, 451)
    assert eval_resize_shape(518, 294) == (451, 256)
    assert eval_resize_shape(640, 360) == (455, 256)
    assert eval_resize_shape(256, 256) == (256, 256)
    assert eval_resize_shape(100, 100) == (256, 256)
    assert eval_resize_shape(300, 400, (128, 256)) == (192, 256)  # width is the covering side


def test_crop_without_resize_is_a_centre_slice():
    x = torch.rand(2, 3, 256, 301)
    out = eval_crop(x)
    assert out.shape == (2, 3, 256, 256)
    assert torch.equal(out, x[..., :, 22:278])  # (301 - 256) // 2 = 22
    y = torch.rand(3, 257, 256, dtype=torch.float64)
    assert torch.equal(eval_crop(y), y[:, 0:256])


def test_resize_matches_written_out_reference():
    g = torch.Generator().manual_seed(0)
    for shape, size, crop in (((20, 30), (32, 32), (0, 8)),  # upscale to 32×48, crop columns 8..40
                              ((60, 150), (32, 32), (0, 24)),  # downscale to 32×80, crop columns 24..56
                              ((90, 40), (32, 32), (20, 0))):  # portrait: 72×32, crop rows 20..52
        x = torch.rand(1, 3, *shape, generator=g, dtype=torch.float64)
        rh, rw = eval_resize_shape(*shape, size)
        ref = _reference_resize(x[0].numpy(), rh, rw)[:, crop[0]:crop[0] + 32, crop[1]:crop[1] + 32]
        assert np.allclose(eval_crop(x, size)[0].numpy(), ref, atol=1e-12), shape
    # downscaling keeps constants and roughly the mean of a smooth image
    const = torch.full((3, 294, 518), 0.375)
    assert torch.allclose(eval_crop(const), torch.full((3, 256, 256), 0.375), atol=1e-6)
    ramp = torch.linspace(0, 1, 294)[:, None].expand(3, 294, 518).contiguous()
    out = eval_crop(ramp)
    assert out[:, :, 0].diff().min() > 0 and abs(out.mean().item() - 0.5) < 1e-2


def test_portrait_crop_keeps_the_centre_rows():
    x = torch.zeros(1, 3, 640, 360)
    x[..., 300:340, :] = 1.0  # a band across the middle
    out = eval_crop(x)
    assert out.shape == (1, 3, 256, 256)
    rows = out[0, 0, :, 128]
    assert rows[120:136].min() > 0.9 and rows[:100].max() < 1e-6 and rows[-100:].max() < 1e-6


def test_eval_crop_is_differentiable_and_keeps_leading_dims():
    x = torch.rand(2, 2, 3, 60, 80, requires_grad=True)
    out = eval_crop(x, 32)
    assert out.shape == (2, 2, 3, 32, 32)
    out.sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    with pytest.raises(ValueError):
        eval_crop(torch.rand(10, 10))


def test_target_metrics():
    g = torch.Generator().manual_seed(1)
    gt = torch.rand(2, 3, 294, 518, generator=g)
    same = target_metrics(gt, gt)
    assert torch.isinf(same.psnr).all() and torch.allclose(same.ssim, torch.ones(2)) and same.lpips is None
    assert same.means()["lpips"] is None
    # renders outside [0, 1] are clipped first, as upstream
    gt[gt > 0.9] = 1.0
    over = gt.clone()
    over[gt == 1.0] = 1.7
    assert torch.isinf(target_metrics(over, gt).psnr).all()
    noisy = (gt + 0.2 * torch.randn(gt.shape, generator=g)).clamp(0, 1)
    lp = LPIPS("alex")
    for lin in lp.lins:
        lin.model[1].weight.data.abs_()  # lpips' linear weights are non-negative
    m = target_metrics(noisy, gt, lp)
    a, b = eval_crop(noisy), eval_crop(gt)
    assert a.shape[-2:] == EVAL_SIZE
    assert torch.allclose(m.psnr, psnr(a, b))
    skimage_like = ssim(a.double(), b.double(), sample_covariance=True)
    assert torch.allclose(m.ssim.double(), skimage_like, atol=1e-6)
    assert not torch.allclose(m.ssim.double(), ssim(a.double(), b.double()), atol=1e-6)
    assert m.lpips is not None and m.lpips.shape == (2,) and (m.lpips > 0).all()
    means = m.means()
    assert means["psnr"] == pytest.approx(float(m.psnr.mean())) and 0 < means["ssim"] < 1
    with pytest.raises(ValueError, match="differ"):
        target_metrics(gt[:1], gt)


def test_eval_summary_averages_case_means():
    acc = EvalSummary()
    with pytest.raises(ValueError, match="no evaluation cases"):
        acc.summary()
    acc.add("a", TargetMetrics(torch.tensor([20.0, 30.0]), torch.tensor([0.5, 0.7]), torch.tensor([0.1, 0.3])))
    acc.add("b", TargetMetrics(torch.tensor([10.0, 10.0, 10.0, 10.0]), torch.tensor([0.9] * 4), torch.tensor([0.5] * 4)))
    got = acc.summary()
    # case means (25, 0.6, 0.2) and (10, 0.9, 0.5), equally weighted (not per target: that would give 15)
    assert got["cases"] == 2 and got["psnr"] == pytest.approx(17.5)
    assert got["ssim"] == pytest.approx(0.75) and got["lpips"] == pytest.approx(0.35)
    acc.add("c", TargetMetrics(torch.tensor([40.0]), torch.tensor([1.0]), None))
    got = acc.summary()
    assert got["lpips"] is None and got["psnr"] == pytest.approx(25.0)
