"""Capability probes for the render backends: what can run on this machine, and why not.

Probes never import a heavy backend eagerly at package import time; they are called by
``rasterize(backend="auto")`` and by ``structsplat info``.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class BackendStatus:
    """Whether one backend can run here.

    Args:
        name: backend name ("torch", "cpu", "gsplat")
        usable: True when the backend can run on this machine
        detail: version or the reason it cannot run
    """

    name: str
    usable: bool
    detail: str


def _module_version(name: str) -> str | None:
    if importlib.util.find_spec(name) is None:
        return None
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:  # a module without distribution metadata
        return "unknown version"


def probe_gsplat() -> BackendStatus:
    if not torch.cuda.is_available():
        return BackendStatus("gsplat", False, "needs CUDA (none available)")
    ver = _module_version("gsplat")
    if ver is None:
        return BackendStatus("gsplat", False, "gsplat is not installed (pip install 'structsplat[cuda]')")
    return BackendStatus("gsplat", True, f"gsplat {ver}")


def probe_cpu() -> BackendStatus:
    ver = _module_version("numba")
    if ver is None:
        return BackendStatus("cpu", False, "numba is not installed")
    return BackendStatus("cpu", True, f"numba {ver}, {torch.get_num_threads()} threads")


def probe_torch() -> BackendStatus:
    return BackendStatus("torch", True, f"torch {torch.__version__} (reference, any device)")


def backend_status() -> list[BackendStatus]:
    """Status of every render backend, in the order ``auto`` prefers them."""
    return [probe_gsplat(), probe_cpu(), probe_torch()]
