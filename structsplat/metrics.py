"""Deprecated alias of :mod:`structsplat.render.metrics`; removed in the next release."""

import warnings

from structsplat.render.metrics import (  # noqa: F401
    LPIPS,
    LPIPS_DIR_ENV,
    LPIPS_EVAL_NET,
    LPIPS_FILES,
    LPIPS_TRAIN_NET,
    LpipsUnavailable,
    gaussian_window,
    load_lpips,
    lpips_available,
    lpips_from_features,
    lpips_missing_message,
    lpips_paths,
    psnr,
    ssim,
)

warnings.warn("structsplat.metrics is deprecated: import structsplat.render.metrics instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
