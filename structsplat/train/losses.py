"""The StructSplat training loss and the WSD learning-rate schedule.

Loss (``DESIGN.md`` section 2, paper appendix "Training Loss"), over the rendered source **and**
target views of each sample::

    L = w1·MSE(I, Î) + w2·(1 − SSIM(I, Î)) + w3·LPIPS(I, Î) + w4·mean(log1p(relu(d − 20))²)

with w = (1.0, 0.1, 0.1, 0.1). MSE, SSIM and LPIPS are means over the rendered views (the paper
writes a sum over views; a mean only rescales the learning rate and keeps the numbers
independent of the view count, as the official code's ``mean()`` does). The depth term acts on
the decoder's per-Gaussian depths along the pixel rays (all G Gaussians of every source pixel):
it only pushes Gaussians that sit further than ``depth_max`` back in. SSIM is
:func:`structsplat.metrics.ssim` (valid windows, as torchmetrics in the official loss), LPIPS
the AlexNet variant of :mod:`structsplat.metrics` (torchmetrics' default, which the official
training uses). Without the LPIPS files, w3 = 0 and that is said once; no LPIPS number is ever
made up.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch

from structsplat.metrics import LPIPS_TRAIN_NET, load_lpips, lpips_available, lpips_missing_message, ssim
from structsplat.train.config import LossConfig, ScheduleConfig

__all__ = ["LossTerms", "StructSplatLoss", "depth_penalty", "wsd_factor"]

log = logging.getLogger("structsplat.train")


def depth_penalty(depth: torch.Tensor, depth_max: float = 20.0) -> torch.Tensor:
    """Far-depth regulariser ``mean(log1p(relu(d − depth_max))²)``.

    Args:
        depth: depths along the rays, any shape [...]
        depth_max: depths up to this value cost nothing

    Returns:
        The scalar penalty (0 when every depth is ≤ ``depth_max``).
    """
    return torch.log1p(torch.relu(depth.float() - depth_max)).square().mean()


@dataclass
class LossTerms:
    """The loss and its parts, each a scalar tensor (the parts detached).

    Args:
        total: the weighted sum, with gradient []
        mse: mean squared error over the rendered views []
        ssim: mean SSIM over the rendered views (the loss uses 1 − this) []
        lpips: mean LPIPS, or None when LPIPS is unavailable []
        depth: the far-depth penalty []
        psnr: PSNR of the mean squared error, for logs []
    """

    total: torch.Tensor
    mse: torch.Tensor
    ssim: torch.Tensor
    lpips: torch.Tensor | None
    depth: torch.Tensor
    psnr: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        """The parts as Python floats (``lpips`` omitted when unavailable)."""
        out = {"loss": float(self.total.detach()), "mse": float(self.mse), "ssim": float(self.ssim),
               "depth": float(self.depth), "psnr": float(self.psnr)}
        if self.lpips is not None:
            out["lpips"] = float(self.lpips)
        return out


class StructSplatLoss(torch.nn.Module):
    """The weighted rendering loss; LPIPS loads from local files when configured.

    Args:
        config: weights and LPIPS file paths
        announce: log the one line about LPIPS (weight 0 when its files are missing)
    """

    def __init__(self, config: LossConfig, announce: bool = True) -> None:
        super().__init__()
        self.config = config
        self.lpips = None
        self.lpips_weight = 0.0
        if config.lpips > 0:
            files = [config.lpips_backbone, config.lpips_linear]
            self.lpips = load_lpips(*files, LPIPS_TRAIN_NET) if lpips_available(files) else None
            if self.lpips is None and not (config.lpips_backbone and config.lpips_linear):
                self.note = (f"LPIPS loss off: w3 = 0 (configured {config.lpips}) because its weight files are not "
                             "configured (loss.lpips_backbone: torchvision alexnet-owt-7be5be79.pth, "
                             "loss.lpips_linear: lpips v0.1 alex.pth)")
            elif self.lpips is None:
                self.note = (lpips_missing_message([config.lpips_backbone, config.lpips_linear], LPIPS_TRAIN_NET)
                             + f" Training with w3 = 0 (configured {config.lpips}).")
            else:
                self.lpips.requires_grad_(False)
                self.lpips_weight = float(config.lpips)
                self.note = f"LPIPS ({LPIPS_TRAIN_NET}) loss on, w3 = {config.lpips}"
        else:
            self.note = "LPIPS loss weight is 0 (loss.lpips = 0)"
        if announce:
            log.info(self.note)

    def forward(self, rendered: torch.Tensor, target: torch.Tensor, depths: torch.Tensor) -> LossTerms:
        """Loss of rendered views against ground truth.

        Args:
            rendered: rendered RGB, any values [V, 3, H, W]
            target: ground-truth RGB in [0, 1] [V, 3, H, W]
            depths: decoder depths of the Gaussians [...]

        Returns:
            The loss and its parts.
        """
        rendered = rendered.float()
        target = target.float()
        c = self.config
        mse = (rendered - target).square().mean()
        ssim_v = ssim(rendered, target).mean()
        depth = depth_penalty(depths, c.depth_max)
        total = c.mse * mse + c.ssim * (1.0 - ssim_v) + c.depth * depth
        lp = None
        if self.lpips is not None:
            lp = self.lpips(rendered, target, normalize=True).mean()
            total = total + self.lpips_weight * lp
        psnr = -10.0 * torch.log10(mse.detach().clamp_min(1e-12))
        return LossTerms(total=total, mse=mse.detach(), ssim=ssim_v.detach(),
                         lpips=None if lp is None else lp.detach(), depth=depth.detach(), psnr=psnr)


def wsd_factor(step: int, total_steps: int, config: ScheduleConfig) -> float:
    """Learning-rate multiplier of the warm-up / stable / decay schedule at an optimizer step.

    The shape of transformers' ``get_wsd_schedule``: ``step / warmup_steps`` during the warm-up
    (so the first step has lr 0), the peak for ``round(stable_ratio·total_steps)`` steps, a decay
    over ``round(decay_ratio·total_steps)`` steps ("cosine", "linear" or "1-sqrt") down to
    ``min_lr_ratio``, then ``min_lr_ratio`` for what is left of the run. With the official ratios
    (warm-up 100, stable 0.9, decay 0.05 of 60 000 steps) the decay ends at step 57 100.

    Args:
        step: optimizer step, 0-based
        total_steps: steps of the run
        config: the schedule

    Returns:
        The multiplier in [0, 1].
    """
    warm = config.warmup_steps
    if step < warm:
        return step / max(1, warm)
    stable = int(round(config.stable_ratio * total_steps))
    decay = int(round(config.decay_ratio * total_steps))
    if step < warm + stable:
        return 1.0
    if step < warm + stable + decay:
        progress = (step - warm - stable) / decay
        if config.decay_type == "linear":
            factor = 1.0 - progress
        elif config.decay_type == "1-sqrt":
            factor = 1.0 - math.sqrt(progress)
        else:
            factor = 0.5 * (1.0 + math.cos(math.pi * progress))
        return max(0.0, factor * (1.0 - config.min_lr_ratio) + config.min_lr_ratio)
    return config.min_lr_ratio
