"""The paper's evaluation view transform and the target-view metrics computed after it.

Evaluation compares rendered target views with the ground-truth target images at 256×256: both
are resized so that the shorter side is 256 (the other side ``round(side · 256 / shorter)``) and
centre-cropped to 256×256 (``rescale_and_crop`` in the StructSplat code). The resize is torch's
bilinear interpolation with ``align_corners=True`` and ``antialias=True``, as upstream; the crop
starts at ``(H' − 256) // 2``, ``(W' − 256) // 2``. Note what that torch call computes (its
antialiased kernel, up- and downscaling alike): with ``s = (n − 1)/(n' − 1)``, output i is centred
at ``s·(i + ½)`` in pixel-edge coordinates and input j (centre ``j + ½``) weighs
``max(0, 1 − |j + ½ − centre| / max(s, 1))``, normalised; this is not the align-corners sampling
``i·s`` of the plain bilinear mode. We keep it because the official numbers were made with it. The same function is applied to renders and to
ground truth, which upstream has at the model size (294×518 → 256×451 → 256×256).

:func:`target_metrics` is the official evaluation of one case: clip both to [0, 1], apply the
transform, then per target PSNR (MSE over channels and pixels), SSIM as
``skimage.metrics.structural_similarity(win_size=11, gaussian_weights=True, data_range=1)``
(valid windows, sample covariance; see :mod:`structsplat.render.metrics`) and LPIPS-VGG with inputs in
[0, 1]. Upstream averages these over the targets of a case, then over cases.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from structsplat.render.metrics import LPIPS, psnr, ssim

__all__ = ["EVAL_SIZE", "EvalSummary", "TargetMetrics", "eval_crop", "eval_resize_shape", "target_metrics"]

EVAL_SIZE = (256, 256)


def eval_resize_shape(height: int, width: int, size: tuple[int, int] = EVAL_SIZE) -> tuple[int, int]:
    """The (height, width) an image is resized to before the centre crop.

    The scale is ``max(out_h / height, out_w / width)``, so the resized image covers the crop.

    Args:
        height: input height
        width: input width
        size: crop (height, width)
    """
    out_h, out_w = size
    scale = max(out_h / height, out_w / width)
    h, w = round(height * scale), round(width * scale)
    # float rounding may leave the covering side one short; the covering side is exact by definition
    if out_h / height >= out_w / width:
        h = out_h
    else:
        w = out_w
    return max(h, out_h), max(w, out_w)


def eval_crop(images: torch.Tensor, size: int | tuple[int, int] = EVAL_SIZE) -> torch.Tensor:
    """Resize (shorter side to the crop) and centre-crop images, as the official evaluation.

    Differentiable; applied identically to renders and ground truth.

    Args:
        images: images [..., C, H, W]
        size: crop side, or (height, width)

    Returns:
        The cropped images [..., C, size_h, size_w], in the input dtype.
    """
    if isinstance(size, int):
        size = (size, size)
    if images.ndim < 3:
        raise ValueError(f"eval_crop: expected images [..., C, H, W], got shape {tuple(images.shape)}")
    *lead, c, h, w = images.shape
    rh, rw = eval_resize_shape(h, w, size)
    x = images.reshape(-1, c, h, w)
    dtype = x.dtype
    if (rh, rw) != (h, w):
        work = x if dtype in (torch.float32, torch.float64) else x.float()
        x = F.interpolate(work, size=(rh, rw), mode="bilinear", align_corners=True, antialias=True).to(dtype)
    top, left = (rh - size[0]) // 2, (rw - size[1]) // 2
    x = x[:, :, top:top + size[0], left:left + size[1]]
    return x.reshape(*lead, c, size[0], size[1])


@dataclass
class TargetMetrics:
    """Metrics of the target views of one evaluation case.

    Args:
        psnr: PSNR in dB per target [T]
        ssim: SSIM per target [T]
        lpips: LPIPS per target, or None when LPIPS is unavailable (never a made-up value) [T]
    """

    psnr: torch.Tensor
    ssim: torch.Tensor
    lpips: torch.Tensor | None

    def means(self) -> dict[str, float | None]:
        """Per-case averages (as upstream logs them); LPIPS None when unavailable."""
        return {"psnr": float(self.psnr.mean()), "ssim": float(self.ssim.mean()),
                "lpips": None if self.lpips is None else float(self.lpips.mean())}


@torch.no_grad()
def target_metrics(rendered: torch.Tensor, target: torch.Tensor, lpips: LPIPS | None = None, *,
                   size: int | tuple[int, int] = EVAL_SIZE) -> TargetMetrics:
    """PSNR, SSIM and LPIPS of rendered targets against ground truth, the official way.

    Args:
        rendered: rendered target views, any size (renders and truth must match) [T, 3, H, W]
        target: ground-truth target views [T, 3, H, W]
        lpips: the LPIPS metric (VGG for the official numbers), or None when unavailable
        size: evaluation crop

    Returns:
        :class:`TargetMetrics` with one value per target.
    """
    if rendered.shape != target.shape:
        raise ValueError(f"rendered {tuple(rendered.shape)} and target {tuple(target.shape)} differ in shape")
    pred = eval_crop(rendered.float().clamp(0.0, 1.0), size)
    gt = eval_crop(target.float().clamp(0.0, 1.0), size)
    return TargetMetrics(
        psnr=psnr(pred, gt),
        ssim=ssim(pred.double(), gt.double(), padding="valid", sample_covariance=True).float(),
        lpips=None if lpips is None else lpips(pred, gt, normalize=True),
    )


@dataclass
class EvalSummary:
    """Running averages over evaluation cases, as upstream reports them: each case's metrics are
    first averaged over its targets, then the case means are averaged with equal weight.

    LPIPS is averaged only when every case has it; otherwise it is reported as None (unavailable),
    never as a partial or made-up mean.

    Args:
        cases: (case name, per-case means) in the order added
    """

    cases: list[tuple[str, dict[str, float | None]]] = field(default_factory=list)

    def add(self, name: str, metrics: TargetMetrics) -> dict[str, float | None]:
        """Record one case; returns its means.

        Args:
            name: the case (scene path or key)
            metrics: its per-target metrics
        """
        means = metrics.means()
        self.cases.append((name, means))
        return means

    def summary(self) -> dict[str, float | int | None]:
        """``{"cases", "psnr", "ssim", "lpips"}``: the number of cases and the means over cases."""
        if not self.cases:
            raise ValueError("no evaluation cases were added")
        out: dict[str, float | int | None] = {"cases": len(self.cases)}
        for key in ("psnr", "ssim", "lpips"):
            values = [m[key] for _, m in self.cases]
            out[key] = None if any(v is None for v in values) else sum(values) / len(values)  # type: ignore[arg-type]
        return out
