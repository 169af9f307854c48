"""Gaussian rasterization behind one interface; see ``rasterize``."""

from structsplat.render.probe import BackendStatus, backend_status

__all__ = ["BackendStatus", "backend_status"]
