"""structsplat: feed-forward 3D Gaussian Splatting from uncalibrated photos or video.

The library lives here; the command-line tool is a thin layer in ``structsplat_cli``.
Conventions (frames, quaternion order, parameterisations) are in ``docs/conventions.md``.
"""

__version__ = "0.1.0"

from structsplat.types import Cameras, Gaussians  # noqa: E402

__all__ = ["Cameras", "Gaussians", "__version__"]
