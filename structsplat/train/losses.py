"""The StructSplat training loss and the WSD learning-rate schedule.

Loss (``DESIGN.md`` section 2, paper appendix "Training Loss"), over the rendered source **and**
target views of each sample::

    L = w1·MSE(I, Î) + w2·(1 − SSIM(I, Î)) + w3·LPIPS(I, Î) + w4·mean(log1p(relu(d − 20))²)

with w = (1.0, 0.1, 0.1, 0.1). MSE, SSIM and LPIPS are means over the rendered views (the paper
writes a sum over views; a mean only rescales the learning rate and keeps the numbers
independent of the view count, as the official code's ``mean()`` does). The depth term acts on
the decoder's per-Gaussian depths along the pixel rays (all G Gaussians of every source pixel):
it only pushes Gaussians that sit further than ``depth_max`` back in. SSIM is
:func:`structsplat.render.metrics.ssim` (valid windows, as torchmetrics in the official loss), LPIPS
the AlexNet variant of :mod:`structsplat.render.metrics` (torchmetrics' default, which the official
training uses). Without the LPIPS files, w3 = 0 and that is said once; no LPIPS number is ever
made up.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch

from structsplat.data.synthetic import SKY_SPAN
from structsplat.render.metrics import (
    LPIPS_TRAIN_NET,
    load_lpips,
    lpips_available,
    lpips_missing_message,
    ssim,
)
from structsplat.train.config import LossConfig, ScheduleConfig

__all__ = ["GeometryLoss", "LossTerms", "StructSplatLoss", "camera_loss", "depth_penalty", "depth_loss",
           "log_depth_spread", "wsd_factor"]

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
        mse: mean squared error over the rendered views, or None when nothing was rendered []
        ssim: mean SSIM over the rendered views (the loss uses 1 − this), or None likewise []
        lpips: mean LPIPS, or None when LPIPS is unavailable []
        depth: the far-depth penalty, or None likewise []
        psnr: PSNR of the mean squared error, for logs, or None likewise []
        camera: the camera supervision term, when the batch had ground-truth poses []
        depth_gt: the depth supervision term (mean relative error), when it had depths []
        depth_spread: the scale-invariant log-depth term (:func:`log_depth_spread`), when it is on []
        correspondence: the dense correspondence term of the geometry stage, when it is on []
        attention_match: the attention-matching term of the geometry stage, when it is on []
        attention_match_acc: the fraction of its queries whose most attended token is the right one []
        attention_match_prior: the fraction of those queries whose right token is at the query's own
            place in the grid: what attending to the same place in the reference scores, the floor
            that ``attention_match_acc`` must clear to show matching by content []
    """

    total: torch.Tensor
    mse: torch.Tensor | None
    ssim: torch.Tensor | None
    lpips: torch.Tensor | None
    depth: torch.Tensor | None
    psnr: torch.Tensor | None
    camera: torch.Tensor | None = None
    depth_gt: torch.Tensor | None = None
    depth_spread: torch.Tensor | None = None
    correspondence: torch.Tensor | None = None
    attention_match: torch.Tensor | None = None
    attention_match_acc: torch.Tensor | None = None
    attention_match_prior: torch.Tensor | None = None

    def as_floats(self) -> dict[str, float]:
        """The parts as Python floats (those that are None omitted)."""
        out = {"loss": float(self.total.detach())}
        for name in ("mse", "ssim", "depth", "psnr", "lpips", "camera", "depth_gt", "depth_spread", "correspondence",
                     "attention_match", "attention_match_acc", "attention_match_prior"):
            value = getattr(self, name)
            if value is not None:
                out[name] = float(value)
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


def camera_loss(pred: torch.Tensor, gt: torch.Tensor, *, fov_weight: float = 0.5, beta: float = 0.05) -> torch.Tensor:
    """Pose-encoding loss: Huber on translation, quaternion (sign-free) and fields of view, as VGGT trains
    its camera head (weights 1, 1, ``fov_weight``).

    Args:
        pred: predicted encodings ``[t, q_xyzw, fov_h, fov_w]`` [..., 9]
        gt: ground truth in the same frame and scale [..., 9]
        fov_weight: weight of the field-of-view term
        beta: Huber threshold

    Returns:
        The scalar loss (means over views).
    """
    pred, gt = pred.float(), gt.float()

    def huber(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.smooth_l1_loss(a, b, beta=beta, reduction="none").sum(-1)

    trans = huber(pred[..., :3], gt[..., :3])
    q, qg = pred[..., 3:7], gt[..., 3:7]
    rot = torch.minimum(huber(q, qg), huber(q, -qg))
    fov = huber(pred[..., 7:], gt[..., 7:])
    return (trans + rot + fov_weight * fov).mean()


def depth_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean relative depth error ``|d - d*| / d*`` plus the same on x/y gradients of log depth.

    Pixels with ``d* ≤ 0`` have no depth and count in neither term (a gradient needs both of its
    pixels). Where ``d* < 0`` the depth is only known to lie in ``[|d*|, SKY_SPAN·|d*|]`` (the synthetic
    sky with ``data.synthetic_sky_depth`` off: ``|d*|`` where the pixel's ray meets the nearest dome
    the generator draws, and ``SKY_SPAN``, the ratio of its largest radius to its smallest, holds the
    farthest to within a few per cent): such a pixel adds its log distance to that band, averaged over
    those pixels.

    Args:
        pred: predicted depths [..., H, W]
        gt: ground-truth depths (> 0; 0: none; < 0: the near end of a band) [..., H, W]

    Returns:
        The scalar loss.
    """
    pred, gt = pred.float(), gt.float()
    valid, beyond = gt > 0, gt < 0
    safe = torch.where(valid, gt, torch.ones_like(gt))
    rel = _masked_mean((pred - safe).abs() / safe, valid)
    lp, lg = torch.log(pred.clamp_min(1e-4)), torch.log(safe)
    vx, vy = valid[..., 1:] & valid[..., :-1], valid[..., 1:, :] & valid[..., :-1, :]
    grad = (_masked_mean((lp.diff(dim=-1) - lg.diff(dim=-1)).abs(), vx)
            + _masked_mean((lp.diff(dim=-2) - lg.diff(dim=-2)).abs(), vy))
    near = torch.log(torch.where(beyond, -gt, torch.ones_like(gt)))
    band = torch.relu(near - lp) + torch.relu(lp - near - math.log(SKY_SPAN))
    return rel + grad + _masked_mean(band, beyond)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` where ``mask`` (0 with no pixel: a loss that has nothing to say)."""
    return (x * mask).sum() / mask.sum().clamp_min(1)


def log_depth_spread(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Scale-invariant log-depth error: the variance over each view's pixels of ``log d − log d*``.

    Zero for any depth map that is the truth times one factor; a map with too little depth contrast
    (the lite model's rooms, ``docs/training.md``) pays the variance of what it misses. Eigen et
    al.'s scale-invariant loss with λ = 1, per view, then the mean over views. Pixels with
    ``d* ≤ 0`` (no depth, or only a bound: :func:`depth_loss`) are left out.

    Args:
        pred: predicted depths [..., H, W]
        gt: ground-truth depths (> 0; ≤ 0: none) [..., H, W]

    Returns:
        The scalar loss.
    """
    valid = (gt > 0).flatten(-2)
    diff = (torch.log(pred.float().clamp_min(1e-4)) - torch.log(torch.where(gt > 0, gt, 1.0).float())).flatten(-2)
    n = valid.sum(-1).clamp_min(1)
    mean = (diff * valid).sum(-1) / n
    return (((diff - mean[..., None]) ** 2 * valid).sum(-1) / n).mean()


class GeometryLoss(torch.nn.Module):
    """Camera and depth supervision from ground truth, for training the geometry towers from scratch.

    Camera: :func:`camera_loss` on each refinement iteration of the source-only run, weighted
    ``gamma^(n-1-i)`` (the last iteration weighs 1, as VGGT), plus the joint run's last-iteration
    encodings of sources and targets. Depth: :func:`depth_loss` on the decoder's first-layer depth,
    and :func:`log_depth_spread` on the same when ``spread`` > 0.

    Args:
        camera: weight of the camera term (0 off)
        depth: weight of the depth term (0 off)
        gamma: decay over refinement iterations
        spread: weight of the scale-invariant log-depth term (0 off)
    """

    def __init__(self, camera: float = 1.0, depth: float = 1.0, gamma: float = 0.6, spread: float = 0.0) -> None:
        super().__init__()
        self.camera_weight, self.depth_weight, self.gamma = float(camera), float(depth), float(gamma)
        self.spread_weight = float(spread)

    def iterations_loss(self, pose_list: list[torch.Tensor], gt: torch.Tensor) -> torch.Tensor:
        """:func:`camera_loss` of every refinement iteration, weighted ``gamma^(n-1-i)`` (the last weighs 1).

        Args:
            pose_list: encodings of every iteration, each [B, V, 9]
            gt: ground truth of the same views [B, V, 9]
        """
        n = len(pose_list)
        return sum(self.gamma ** (n - 1 - i) * camera_loss(p, gt) for i, p in enumerate(pose_list))

    def add_to(self, terms: LossTerms, pose_list: list[torch.Tensor], joint: torch.Tensor | None,
               depth: torch.Tensor, gt_pose_enc: torch.Tensor | None, gt_depth: torch.Tensor | None) -> LossTerms:
        """The terms with the geometry losses added to ``total``.

        Args:
            terms: the rendering loss terms
            pose_list: source-only encodings of every iteration, each [B, S, 9]
            joint: joint-run encodings, sources then targets, or None [B, S + T, 9]
            depth: predicted first-layer source depths [B, S, H, W]
            gt_pose_enc: ground truth, sources then targets, or None [B, S + T, 9]
            gt_depth: ground-truth source depths, or None [B, S, H, W]
        """
        total = terms.total
        cam = dep = None
        if gt_pose_enc is not None and self.camera_weight > 0:
            cam = self.iterations_loss(pose_list, gt_pose_enc[:, :pose_list[-1].shape[1]])
            if joint is not None:
                cam = cam + camera_loss(joint, gt_pose_enc)
            total = total + self.camera_weight * cam
        if gt_depth is not None and self.depth_weight > 0:
            dep = depth_loss(depth, gt_depth)
            total = total + self.depth_weight * dep
        spread = None
        if gt_depth is not None and self.spread_weight > 0:
            spread = log_depth_spread(depth, gt_depth)
            total = total + self.spread_weight * spread
        return LossTerms(total=total, mse=terms.mse, ssim=terms.ssim, lpips=terms.lpips, depth=terms.depth,
                         psnr=terms.psnr, camera=None if cam is None else cam.detach(),
                         depth_gt=None if dep is None else dep.detach(),
                         depth_spread=None if spread is None else spread.detach())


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
