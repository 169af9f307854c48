"""Constants shared by every render backend, and the typed ``meta`` that ``rasterize`` returns.

The constants are gsplat 1.5.3's classic-mode values (see ``tests/fixtures/raster/README.md``). The
thresholds are the float32 values the CUDA kernels compare against.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

EPS2D = 0.3
"""Low-pass blur added to the diagonal of every 2D covariance, in px²."""
TILE_SIZE = 16
"""Tile edge in pixels."""
ALPHA_THRESHOLD = float(np.float32(1.0 / 255.0))
"""A (Gaussian, pixel) pair with alpha below this is skipped (0.003921568859368563)."""
ALPHA_CAP = float(np.float32(0.999))
"""Alpha is clamped to at most this (0.9990000128746033)."""
T_STOP = float(np.float32(1e-4))
"""Compositing stops (exclusively) when the transmittance would fall to or below this."""
RADIUS_K_MAX = 3.33
"""Largest extent, in standard deviations, of a Gaussian's screen-space box."""
ED_ALPHA_MIN = 1e-10
"""Expected depth divides by ``max(alpha, ED_ALPHA_MIN)``."""

MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
BACKENDS = ("auto", "torch", "cpu", "gsplat")


def mode_channels(mode: str) -> tuple[bool, bool, bool]:
    """Which outputs a render mode asks for.

    Args:
        mode: one of ``MODES``

    Returns:
        (use_colors, use_depth, expected): colour channels wanted, a depth channel wanted, and whether that
        depth is the expected depth (divided by alpha) rather than the accumulated one.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    use_colors = mode.startswith("RGB")
    use_depth = "D" in mode
    return use_colors, use_depth, "ED" in mode


@dataclass
class RasterMeta:
    """What a backend computed besides the images; ``backend`` says which one ran.

    Entries of culled Gaussians (``radii == 0`` in both axes) are meaningless in ``means2d``, ``depths`` and
    ``conics``. Tile tensors follow gsplat's layout (README section 6); a backend that does not expose one
    leaves it ``None``.

    Args:
        backend: name of the backend that ran ("torch", "cpu" or "gsplat")
        width: image width in pixels
        height: image height in pixels
        tile_size: tile edge in pixels
        radii: screen-space box half-extents in pixels, 0 when culled [C, N, 2] int32
        means2d: projected means in pixels [C, N, 2]
        depths: camera-space z [C, N]
        conics: inverse blurred 2D covariance (xx, xy, yy) [C, N, 3]
        n_isects: number of (Gaussian, tile) pairs, or None
        tiles_per_gauss: tiles touched by each Gaussian [C, N] int32 or None
        isect_ids: sorted 64-bit keys camera | tile | float32 depth bits [M] int64 or None
        flatten_ids: ``camera * N + gaussian`` for each sorted key [M] int32 or None
        isect_offsets: start of each tile's run in the sorted keys [C, th, tw] int32 or None
        n_contrib: Gaussians composited per pixel [C, H, W] or None
    """

    backend: str
    width: int
    height: int
    tile_size: int
    radii: torch.Tensor
    means2d: torch.Tensor
    depths: torch.Tensor
    conics: torch.Tensor
    n_isects: int | None = None
    tiles_per_gauss: torch.Tensor | None = None
    isect_ids: torch.Tensor | None = None
    flatten_ids: torch.Tensor | None = None
    isect_offsets: torch.Tensor | None = None
    n_contrib: torch.Tensor | None = None

    def without_tiles(self) -> RasterMeta:
        """This meta with the tile tensors (tiles_per_gauss, isect_ids, flatten_ids, isect_offsets) None."""
        return dataclasses.replace(self, tiles_per_gauss=None, isect_ids=None, flatten_ids=None,
                                   isect_offsets=None)

    @property
    def visible(self) -> torch.Tensor:
        """Whether each Gaussian reaches each camera's image (both radii > 0) [C, N] bool."""
        return (self.radii > 0).all(dim=-1)
