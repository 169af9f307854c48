"""The refinement loss: ``(1 − λ)·L1 + λ·(1 − SSIM)``, and the SSIM it uses.

:func:`structsplat.render.metrics.ssim` computes its local sums as matrix products for the accuracy that
evaluation numbers need; at one step per frame that costs as much as the rasteriser's backward. The
loss uses the same definition (Gaussian window 11×11, σ = 1.5, zero padding, Wang et al.'s constants)
with separable depthwise convolutions instead, a fifth of the time forward and backward; the two agree
to float32 rounding (a test holds them together).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["fast_ssim", "photometric_loss"]

_WINDOWS: dict[tuple, torch.Tensor] = {}


def _window(channels: int, dtype: torch.dtype, device: torch.device, size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    key = (channels, dtype, device, size, sigma)
    if key not in _WINDOWS:
        x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
        g = torch.exp(-(x * x) / (2 * sigma * sigma))
        _WINDOWS[key] = (g / g.sum()).to(dtype=dtype, device=device).repeat(channels, 1)[:, None, None, :]
    return _WINDOWS[key]


def _blur(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    c, pad = x.shape[1], g.shape[-1] // 2
    x = F.conv2d(x, g, padding=(0, pad), groups=c)
    return F.conv2d(x, g.transpose(-1, -2), padding=(pad, 0), groups=c)


def fast_ssim(pred: torch.Tensor, target: torch.Tensor, k1: float = 0.01, k2: float = 0.03) -> torch.Tensor:
    """SSIM per image, zero-padded ("same"), for images in [0, 1].

    Args:
        pred: rendered images [B, C, H, W]
        target: reference images [B, C, H, W]
        k1: luminance constant
        k2: contrast constant

    Returns:
        SSIM [B]
    """
    g = _window(pred.shape[1], pred.dtype, pred.device)
    c1, c2 = k1 * k1, k2 * k2
    mu_x, mu_y = _blur(pred, g), _blur(target, g)
    sxx = _blur(pred * pred, g) - mu_x * mu_x
    syy = _blur(target * target, g) - mu_y * mu_y
    sxy = _blur(pred * target, g) - mu_x * mu_y
    m = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x * mu_x + mu_y * mu_y + c1) * (sxx + syy + c2))
    return m.mean(dim=(1, 2, 3))


def photometric_loss(pred: torch.Tensor, target: torch.Tensor, ssim_weight: float = 0.2) -> torch.Tensor:
    """``(1 − λ)·mean|pred − target| + λ·(1 − SSIM)``.

    Args:
        pred: rendered image [3, H, W]
        target: reference image [3, H, W]
        ssim_weight: λ

    Returns:
        the loss (scalar)
    """
    l1 = (pred - target).abs().mean()
    if ssim_weight == 0:
        return l1
    return (1 - ssim_weight) * l1 + ssim_weight * (1 - fast_ssim(pred[None], target[None])[0])
