"""Log a reconstruction to the Rerun viewer or to an ``.rrd`` recording (rerun-sdk 0.46).

:func:`log_reconstruction` writes one self-contained recording through its own
``rr.RecordingStream`` (never the global one, so several calls do not interfere). Entity layout:

- ``world``: ``ViewCoordinates.RDF`` (static). The world is OpenCV-like, the first source camera's
  frame (``docs/conventions.md``), in scale-free model units.
- ``world/cameras/NAME`` (static, one per input view): ``Transform3D`` camera-to-world
  (``mat3x3 = Rᵀ``, ``translation = -Rᵀt`` = the camera centre, relation ``ParentFromChild``,
  i.e. the transform maps the camera's space into ``world``) and ``Pinhole``
  (``image_from_camera = K``, ``resolution = [W, H]``, ``camera_xyz = RDF``).
- ``world/cameras/NAME/image``: the RGB view (``Image``, uint8).
- ``world/cameras/NAME/depth``: the depth map (``DepthImage``, ``meter = 1.0``: one model unit per
  "meter"). Non-finite and non-positive depths are written as 0, which Rerun shows as invalid.
- ``world/gaussians/points``: the Gaussian centres as ``Points3D``; colours clamped to [0, 1] and
  rounded to uint8, radius = the mean of the three standard deviations. At most ``max_points``,
  the most opaque ones.
- ``world/gaussians/ellipsoids``: the ``max_ellipsoids`` most opaque Gaussians as solid
  ``Ellipsoids3D`` with half sizes of :data:`ELLIPSOID_SIGMAS` (= 2) standard deviations,
  quaternions in Rerun's x, y, z, w order, RGBA colours with alpha = opacity.
- ``world/flythrough`` on the sequence timeline ``frame`` (0, 1, ...): ``Transform3D`` and
  ``Pinhole`` of the moving camera, and its rendered frame at ``world/flythrough/image``.

Camera names are escaped with ``rr.escape_entity_path_part`` (a name such as ``img 01.jpg`` stays
one path part). Gaussians with non-finite means, scales, opacities or quaternions are not logged.
Selection by opacity is deterministic: a stable sort, ties keep the input order, and the chosen
Gaussians are logged in input order. The automatic ``log_time`` timeline is disabled, so
``frame`` is the only timeline.

Targets: ``"save:PATH"`` writes the recording atomically (a hidden temporary ``.rrd`` in the same
folder, renamed over ``PATH`` only after the stream is closed; see :mod:`structsplat.runtime.atomic`),
``"spawn"`` starts a viewer, ``"connect"`` / ``"connect=ADDR"`` streams to a running one
(ADDR like ``rerun+http://127.0.0.1:9876/proxy``; without it Rerun's default address).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rerun as rr
import torch

from structsplat.geometry.quaternions import wxyz_to_xyzw
from structsplat.runtime.atomic import atomic_path
from structsplat.types import Cameras, Gaussians

__all__ = ["ELLIPSOID_SIGMAS", "FRAME_TIMELINE", "parse_target", "log_reconstruction"]

ELLIPSOID_SIGMAS = 2.0
"""Half sizes of the logged ellipsoids, in standard deviations (2σ along each axis)."""

FRAME_TIMELINE = "frame"
"""Name of the sequence timeline that carries the fly-through."""

_NETWORK_FLUSH_TIMEOUT_S = 120.0  # rerun itself gives up on an unreachable viewer after a few seconds

_TARGET_FORMS = "'save:PATH', 'spawn', 'connect' or 'connect=ADDR'"


def parse_target(target: str) -> tuple[str, str | None]:
    """Split a target string into its kind and argument.

    Args:
        target: ``"save:PATH"``, ``"spawn"``, ``"connect"`` or ``"connect=ADDR"``

    Returns:
        ``("save", PATH)``, ``("spawn", None)``, ``("connect", None)`` or ``("connect", ADDR)``.

    Raises:
        ValueError: for any other string, or an empty PATH / ADDR.
    """
    if not isinstance(target, str):
        raise ValueError(f"rerun target must be a string ({_TARGET_FORMS}), got {type(target).__name__}")
    if target.startswith("save:"):
        path = target[len("save:"):]
        if not path.strip():
            raise ValueError(f"rerun target {target!r} has no file name; expected 'save:PATH'")
        return "save", path
    if target == "spawn":
        return "spawn", None
    if target == "connect":
        return "connect", None
    if target.startswith("connect="):
        addr = target[len("connect="):].strip()
        if not addr:
            raise ValueError(f"rerun target {target!r} has no address; expected 'connect=ADDR'")
        return "connect", addr
    raise ValueError(f"unknown rerun target {target!r}; expected {_TARGET_FORMS}")


def _as_numpy(x: torch.Tensor | np.ndarray, dtype: type = np.float32) -> np.ndarray:
    """A numpy copy of a tensor or array, cast to ``dtype``."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _check_inputs(images: np.ndarray, cameras: Cameras, depths: np.ndarray | None,
                  flythrough_frames: list[np.ndarray] | None, flythrough_cameras: Cameras | None,
                  max_points: int, max_ellipsoids: int) -> None:
    """Raise ``ValueError`` for inconsistent inputs, before anything is opened or written."""
    s, h, w = len(cameras), cameras.height, cameras.width
    if not isinstance(images, np.ndarray) or images.dtype != np.uint8 or images.shape != (s, h, w, 3):
        got = (images.shape, images.dtype) if isinstance(images, np.ndarray) else type(images).__name__
        raise ValueError(f"images must be uint8 [S, H, W, 3] = [{s}, {h}, {w}, 3] to match the cameras, got {got}")
    if depths is not None and np.shape(depths) != (s, h, w):
        raise ValueError(f"depths must be [S, H, W] = [{s}, {h}, {w}], got {np.shape(depths)}")
    if (flythrough_frames is None) != (flythrough_cameras is None):
        raise ValueError("flythrough_frames and flythrough_cameras must be given together")
    if flythrough_frames is not None and flythrough_cameras is not None:
        if len(flythrough_frames) != len(flythrough_cameras):
            raise ValueError(f"{len(flythrough_frames)} fly-through frames but {len(flythrough_cameras)} cameras")
        fh, fw = flythrough_cameras.height, flythrough_cameras.width
        for i, frame in enumerate(flythrough_frames):
            a = np.asarray(frame)
            if a.dtype != np.uint8 or a.shape != (fh, fw, 3):
                raise ValueError(f"fly-through frame {i} must be uint8 [{fh}, {fw}, 3], got {a.shape} {a.dtype}")
    if max_points < 0 or max_ellipsoids < 0:
        raise ValueError(f"max_points and max_ellipsoids must be >= 0, got {max_points}, {max_ellipsoids}")


def _camera_poses(cameras: Cameras) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-to-world rotations [S, 3, 3], translations [S, 3] and intrinsics [S, 3, 3] (float64)."""
    c2w = _as_numpy(cameras.c2w_4x4.double(), np.float64)
    return c2w[:, :3, :3], c2w[:, :3, 3], _as_numpy(cameras.intrinsics.double(), np.float64)


def _log_camera(rec: rr.RecordingStream, path: str, rot: np.ndarray, trans: np.ndarray, k: np.ndarray,
                width: int, height: int, *, static: bool) -> None:
    """Log a camera-to-world ``Transform3D`` and a ``Pinhole`` at ``path``."""
    rec.log(path, rr.Transform3D(translation=trans, mat3x3=rot, relation=rr.TransformRelation.ParentFromChild),
            static=static)
    rec.log(path, rr.Pinhole(image_from_camera=k, resolution=[width, height], camera_xyz=rr.ViewCoordinates.RDF),
            static=static)


def _clean_depth(depth: np.ndarray | torch.Tensor) -> np.ndarray:
    """Float32 depth with non-finite and non-positive values set to 0 (invalid) [H, W]."""
    d = _as_numpy(depth)
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def _most_opaque(opacities: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` largest opacities, in ascending index order (stable on ties) [min(k, N)]."""
    if k >= opacities.shape[0]:
        return np.arange(opacities.shape[0])
    order = np.argsort(-opacities, kind="stable")[:k]
    return np.sort(order)


def _gaussian_arrays(gaussians: Gaussians) -> dict[str, np.ndarray]:
    """Numpy views of the finite Gaussians: means, xyzw quats, scales, opacities, colours."""
    means = _as_numpy(gaussians.means)
    quats = _as_numpy(wxyz_to_xyzw(gaussians.quats))
    scales = _as_numpy(gaussians.scales)
    opac = _as_numpy(gaussians.opacities)
    colors = _as_numpy(gaussians.colors)
    ok = (np.isfinite(means).all(1) & np.isfinite(quats).all(1) & np.isfinite(scales).all(1)
          & np.isfinite(opac) & np.isfinite(colors).all(1))
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    ok &= norm[:, 0] > 0
    quats = quats / np.where(norm > 0, norm, 1.0)
    return {"means": means[ok], "quats": quats[ok], "scales": np.abs(scales[ok]), "opacities": opac[ok],
            "colors": colors[ok]}


def _to_rgb8(colors: np.ndarray) -> np.ndarray:
    """Linear RGB clamped to [0, 1] and rounded to uint8 [N, 3]."""
    return np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)


def _log_gaussians(rec: rr.RecordingStream, gaussians: Gaussians, max_points: int, max_ellipsoids: int) -> None:
    """Log the most opaque Gaussians as points and as ellipsoids (both static)."""
    g = _gaussian_arrays(gaussians)
    if max_points > 0 and g["means"].shape[0] > 0:
        idx = _most_opaque(g["opacities"], max_points)
        rec.log("world/gaussians/points",
                rr.Points3D(g["means"][idx], colors=_to_rgb8(g["colors"][idx]), radii=g["scales"][idx].mean(axis=1)),
                static=True)
    if max_ellipsoids > 0 and g["means"].shape[0] > 0:
        idx = _most_opaque(g["opacities"], max_ellipsoids)
        alpha = np.round(np.clip(g["opacities"][idx], 0.0, 1.0) * 255.0).astype(np.uint8)
        rgba = np.concatenate([_to_rgb8(g["colors"][idx]), alpha[:, None]], axis=1)
        rec.log("world/gaussians/ellipsoids",
                rr.Ellipsoids3D(centers=g["means"][idx], half_sizes=ELLIPSOID_SIGMAS * g["scales"][idx],
                                quaternions=g["quats"][idx], colors=rgba, fill_mode=rr.components.FillMode.Solid),
                static=True)


def _log_all(rec: rr.RecordingStream, images: np.ndarray, cameras: Cameras, depths: np.ndarray | None,
             gaussians: Gaussians | None, flythrough_frames: list[np.ndarray] | None,
             flythrough_cameras: Cameras | None, max_points: int, max_ellipsoids: int) -> None:
    """Log every part of the scene into ``rec`` (see the module docstring for the entity paths)."""
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    rots, trans, ks = _camera_poses(cameras)
    for i, name in enumerate(cameras.names):
        base = f"world/cameras/{rr.escape_entity_path_part(name)}"
        _log_camera(rec, base, rots[i], trans[i], ks[i], cameras.width, cameras.height, static=True)
        rec.log(f"{base}/image", rr.Image(images[i]), static=True)
        if depths is not None:
            rec.log(f"{base}/depth", rr.DepthImage(_clean_depth(depths[i]), meter=1.0), static=True)
    if gaussians is not None:
        _log_gaussians(rec, gaussians, max_points, max_ellipsoids)
    if flythrough_frames is not None and flythrough_cameras is not None:
        frots, ftrans, fks = _camera_poses(flythrough_cameras)
        for i, frame in enumerate(flythrough_frames):
            rec.set_time(FRAME_TIMELINE, sequence=i)
            _log_camera(rec, "world/flythrough", frots[i], ftrans[i], fks[i], flythrough_cameras.width,
                        flythrough_cameras.height, static=False)
            rec.log("world/flythrough/image", rr.Image(np.ascontiguousarray(frame)))


def log_reconstruction(
    target: str,
    *,
    images: np.ndarray,
    cameras: Cameras,
    depths: np.ndarray | None,
    gaussians: Gaussians | None,
    flythrough_frames: list[np.ndarray] | None = None,
    flythrough_cameras: Cameras | None = None,
    max_points: int = 200_000,
    max_ellipsoids: int = 20_000,
    app_id: str = "structsplat",
) -> Path | None:
    """Log input views, cameras, depths, Gaussians and a fly-through to Rerun.

    All inputs are checked before any file or connection is opened. With ``save:`` the recording
    is complete (stream closed, footer written, fsync-ed) before it appears under ``PATH``; if
    logging raises, no file is left under ``PATH`` nor a temporary one, and an existing ``PATH``
    is not touched. The parent folder of ``PATH`` is created when missing.

    Args:
        target: ``"save:PATH"``, ``"spawn"``, ``"connect"`` or ``"connect=ADDR"``
        images: input views, RGB, matching the cameras' size [S, H, W, 3] uint8
        cameras: the input cameras (OpenCV, world-to-camera) [S]
        depths: camera-space z depth per view in model units, or None [S, H, W] float32
        gaussians: activated Gaussians in world space, or None [N]
        flythrough_frames: rendered fly-through frames, all the fly-through cameras' size [F] of [h, w, 3] uint8
        flythrough_cameras: the fly-through's cameras, one per frame [F]
        max_points: most Gaussian centres logged as points (0: none)
        max_ellipsoids: most Gaussians logged as ellipsoids (0: none)
        app_id: Rerun application id

    Returns:
        The path of the written ``.rrd`` for ``save:``, otherwise ``None``.

    Raises:
        ValueError: for a bad target string or inconsistent inputs.
        ConnectionError: ``spawn`` / ``connect`` when the viewer cannot be reached.
    """
    kind, arg = parse_target(target)
    _check_inputs(images, cameras, depths, flythrough_frames, flythrough_cameras, max_points, max_ellipsoids)
    rec = rr.RecordingStream(app_id, make_default=False, make_thread_default=False)
    rec.set_log_time_enabled(False)
    args = (images, cameras, depths, gaussians, flythrough_frames, flythrough_cameras, max_points, max_ellipsoids)
    if kind == "save":
        assert arg is not None
        final = Path(os.path.expanduser(arg))
        final.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(final) as tmp:
            try:
                rec.save(tmp)
                _log_all(rec, *args)
                rec.flush()
            finally:
                rec.disconnect()  # closes the file sink (writes the footer) before the rename or removal
        return final
    try:
        if kind == "spawn":
            rec.spawn(connect=True)
        else:
            rec.connect_grpc(arg)
        _log_all(rec, *args)
        try:
            rec.flush(timeout_sec=_NETWORK_FLUSH_TIMEOUT_S)
        except RuntimeError as err:  # rerun reports an unreachable viewer this way
            where = arg or "the default address"
            raise ConnectionError(f"could not send the recording to the Rerun viewer at {where}: {err}") from err
    finally:
        rec.disconnect()
    return None
