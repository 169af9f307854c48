"""Capability probes for the render backends: what can run on this machine, and why not.

Probes never import a heavy backend (gsplat, numba) eagerly: they look for the packages' metadata only, and
cache the answer, so ``rasterize(backend="auto")`` can ask on every call. ``structsplat info`` shows them.

- ``gsplat``: needs CUDA and the gsplat package.
- ``cpu``: numba kernels (compiled on first use and cached on disk next to the module); needs numba.
- ``torch``: always usable, on any device.
"""

from __future__ import annotations

import functools
import importlib.util
import os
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


@functools.lru_cache(maxsize=1)
def probe_gsplat() -> BackendStatus:
    """Whether gsplat's CUDA rasterizer can run here."""
    if not torch.cuda.is_available():
        return BackendStatus("gsplat", False, "needs CUDA (none available)")
    ver = _module_version("gsplat")
    if ver is None:
        return BackendStatus("gsplat", False, "gsplat is not installed (pip install 'structsplat[cuda]')")
    return BackendStatus("gsplat", True, f"gsplat {ver}")


@functools.lru_cache(maxsize=1)
def probe_cpu() -> BackendStatus:
    """Whether the numba CPU kernels can run here, and with how many threads."""
    ver = _module_version("numba")
    if ver is None:
        return BackendStatus("cpu", False, "numba is not installed (pip install numba)")
    limit = os.environ.get("NUMBA_NUM_THREADS")
    threads = (
        min(torch.get_num_threads(), int(limit)) if limit and limit.isdigit() else torch.get_num_threads()
    )
    return BackendStatus("cpu", True, f"numba {ver} kernels, {threads} threads, compiled once and cached")


def probe_torch() -> BackendStatus:
    """The reference backend is always usable."""
    return BackendStatus("torch", True, f"torch {torch.__version__} (reference, any device)")


def backend_status() -> list[BackendStatus]:
    """Status of every render backend, in the order ``auto`` prefers them."""
    return [probe_gsplat(), probe_cpu(), probe_torch()]
