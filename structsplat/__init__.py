"""structsplat: feed-forward 3D Gaussian Splatting from uncalibrated photos or video.

The library lives here; the command-line tool is a thin layer in ``structsplat_cli``.
Conventions (frames, quaternion order, parameterisations) are in ``docs/conventions.md``.
The public names are lazy attributes (PEP 562) on purpose, not a convenience: ``import structsplat``
must not import torch, since the CLI imports this package for ``--version`` and ``--help`` and those
answer in a fraction of a second; the first use of a name imports its module. ``tests/test_imports.py``
holds which heavy modules each path imports.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "Cameras": "structsplat.types",
    "Gaussians": "structsplat.types",
    "reconstruct": "structsplat.pipeline",
    "Reconstruction": "structsplat.outputs.reconstruction",
    "refine": "structsplat.refine",
    "create_model": "structsplat.models.presets",
    "list_presets": "structsplat.models.presets",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name == "refine":  # the callable subpackage itself (structsplat/refine/__init__.py says why)
        return importlib.import_module("structsplat.refine")
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'structsplat' has no attribute {name!r}")
