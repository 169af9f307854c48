"""Which cameras a reconstruction uses: SfM's, the network's, or those of a camera file.

``cameras`` of :func:`structsplat.pipeline.reconstruct`, ``batch``, the CLI and
:func:`structsplat.train.evaluate.evaluate`:

- ``network``: the predicted cameras (the paper's method, unchanged);
- ``sfm``: structure from motion over the input's frames (:mod:`structsplat.cameras`);
- ``auto`` (the default): ``sfm`` where SfM registers the frames, ``network`` elsewhere, for every model;
- ``matched`` (deprecated, for one release): ``auto``, with a notice. It was a hand-written solve
  from feature matches on the network's depths, removed for SfM (10.48 dB target PSNR on real
  captures against 15–17 dB with SfM's cameras).

This module imports nothing heavy (no torch, no pycolmap).
"""

from __future__ import annotations

import warnings

__all__ = ["CAMERA_CHOICES", "DEPRECATED_CAMERAS", "MATCHED_NOTICE", "choose_cameras", "undeprecated_cameras"]

CAMERA_CHOICES = ("auto", "sfm", "network")
#: camera choices still accepted for one release, and what they run as
DEPRECATED_CAMERAS = {"matched": "auto"}
MATCHED_NOTICE = "--cameras matched is deprecated: the cameras come from structure from motion (auto)"


def undeprecated_cameras(requested: str, *, stacklevel: int = 3) -> str:
    """``requested``, or what a deprecated choice runs as (``"matched"``: ``"auto"``, with a DeprecationWarning)."""
    if requested in DEPRECATED_CAMERAS:
        warnings.warn(f"cameras={requested!r} is deprecated: the cameras come from structure from motion "
                      f"({DEPRECATED_CAMERAS[requested]})", DeprecationWarning, stacklevel=stacklevel)
        return DEPRECATED_CAMERAS[requested]
    return requested


def choose_cameras(requested: str, model_name: str, *, sfm: bool = False) -> tuple[str, str]:
    """Resolve ``auto`` and check the name.

    Args:
        requested: "auto", "sfm", "network", or a camera file (read into the SfM result)
        model_name: the loaded model's name (preset or path)
        sfm: whether structure from motion registered the views (:mod:`structsplat.cameras.prepare`)

    Returns:
        ``(mode, reason)``: "sfm", "known" or "network", and why, for the report.
    """
    if requested not in CAMERA_CHOICES:
        if not sfm:
            raise ValueError(f"cameras must be one of {', '.join(CAMERA_CHOICES)} or a camera file, got {requested!r}")
        return "known", f"given: {requested}"
    if requested == "sfm" or (requested == "auto" and sfm):
        if not sfm:
            raise ValueError("cameras 'sfm': structure from motion did not register these views")
        return "sfm", ("asked for" if requested == "sfm" else
                       "auto: structure from motion (COLMAP through pycolmap) registered the frames")
    if requested != "auto":
        return requested, "asked for"
    return "network", (f"auto: structure from motion registered no two frames; {model_name}'s own cameras")
