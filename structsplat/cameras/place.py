"""The model's views placed with the SfM cameras, their depths fitted, their Gaussians moved with them.

Given one prediction on S views and the SfM result of the frames they came from:

- **cameras**: each registered view's SfM intrinsics are scaled per axis from the size SfM saw to
  the model's size (the model's resize does not keep the aspect ratio); for a transposed (portrait)
  set, x and y swap in the image and in the world (``K → P K P``, ``[R | t] → [P R P | P t]``,
  :mod:`structsplat.inputs.preprocess`). The world becomes the reference view's camera (the first
  registered view; ``docs/conventions.md``: world = first view's camera) and SfM's arbitrary scale is
  set so that the SfM points the reference view sees have the median depth the network gave them, so
  the scene keeps the model's units;
- **depths**: each registered view's network depth is corrected to the points it sees
  (:func:`structsplat.cameras.depth_fit.fit_depth`);
- **Gaussians**: each pixel-aligned Gaussian is moved onto its pixel's ray in the SfM camera (the ray
  through the pixel's centre, half a pixel from the integer position the network back-projects), at
  its depth times its pixel's correction; its size scales with depth over focal length and its
  orientation turns with the camera;
- a view SfM did not register keeps the network's camera: brought onto the registered views by the
  similarity that takes their network cameras onto their SfM ones (centres and orientations; its
  depth scaled with it) where two or more views registered, else expressed relative to the reference
  view (the network's world is its first view's camera, in about the same units).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from structsplat.geometry.quaternions import matrix_to_quat, quat_multiply

from .depth_fit import DepthFitOptions, fit_depth, sample_map
from .sfm import SfmError, SfmResult

__all__ = ["PlacedScene", "model_space_cameras", "network_focal", "observations_in_model", "place_prediction",
           "place_views"]

_SWAP = np.array([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


@dataclass
class PlacedScene:
    """Gaussians, cameras and depths of a prediction placed with SfM cameras.

    Args:
        means: world positions [N, 3]
        quats: world rotations, w,x,y,z [N, 4]
        scales: linear scales [N, 3]
        extrinsics: world-to-camera per view [S, 3, 4]
        intrinsics: pixel intrinsics per view, model size [S, 3, 3]
        depth: each view's depth [S, H, W]
        camera_sources: where each view's camera came from ("sfm" or "network") [S]
        fits: per view, the depth fit's record (None where not fitted) [S]
        units_per_sfm: model units per SfM unit
        reference: position in the SfM result of the view whose camera is the world (the first registered)
    """

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    extrinsics: torch.Tensor
    intrinsics: torch.Tensor
    depth: torch.Tensor
    camera_sources: list[str]
    fits: list[dict | None]
    units_per_sfm: float
    reference: int = 0


def model_space_cameras(sfm: SfmResult, frames: list[int], size: tuple[int, int],
                        transposed: bool) -> tuple[np.ndarray, np.ndarray]:
    """SfM cameras of the given frames in the model's pixel grid and (mirrored, where transposed) world.

    Args:
        sfm: the SfM result
        frames: positions of the views' frames in ``sfm`` [S]
        size: the model's (height, width)
        transposed: the views were transposed to landscape

    Returns:
        ``(K [S, 3, 3], w2c [S, 4, 4])`` in SfM's world (NaN for unregistered frames).
    """
    h, w = size
    ks, es = [], []
    for f in frames:
        k, e = sfm.intrinsics[f].copy(), sfm.extrinsics[f].copy()
        ws, hs = sfm.sizes[f]
        if transposed:
            k = _SWAP[:3, :3] @ k @ _SWAP[:3, :3]
            e = _SWAP @ e @ _SWAP
            ws, hs = hs, ws
        k = np.diag([w / ws, h / hs, 1.0]) @ k
        ks.append(k)
        es.append(e)
    return np.stack(ks), np.stack(es)


def observations_in_model(sfm: SfmResult, f: int, size: tuple[int, int], transposed: bool) -> tuple[np.ndarray, np.ndarray]:
    """A frame's observed point indices and their pixel positions in the model's grid.

    Args:
        sfm: the SfM result
        f: the frame's position in it
        size: the model's (height, width)
        transposed: the views were transposed to landscape

    Returns:
        ``(point indices [K], pixel positions [K, 2])``.
    """
    idx, xy = sfm.observations[f]
    ws, hs = sfm.sizes[f]
    h, w = size
    if transposed:
        xy, ws, hs = xy[:, ::-1], hs, ws
    return idx, xy * np.array([w / ws, h / hs])


def network_focal(pred, sfm: SfmResult, frame: int, transposed: bool) -> float | None:
    """The network's focal length of the first view, in pixels of its frame as SfM saw it.

    Args:
        pred: the prediction (batch size 1)
        sfm: the SfM result
        frame: the first view's position in ``sfm``
        transposed: the views were transposed to landscape

    Returns:
        The focal length, or None where the network's is not one (not finite or not positive).
    """
    k = pred.intrinsics[0, 0].float().cpu()
    ws, hs = sfm.sizes[frame]
    if transposed:
        ws, hs = hs, ws
    h, w = pred.depth.shape[-2:]
    focal = float(0.5 * (k[0, 0] * ws / w + k[1, 1] * hs / h))
    return focal if np.isfinite(focal) and focal > 0 else None


def place_prediction(pred, sfm: SfmResult, frames: list[int], transposed: bool,
                     fit_options: DepthFitOptions | None = None) -> tuple[SfmResult, PlacedScene]:
    """:func:`place_views` after the two-view rule, the one ``reconstruct`` and ``eval`` share.

    A two-view result whose focal length is no EXIF prior is solved again with the network's focal length
    (:func:`network_focal`) as the prior; where that fails, or the network's is not a focal length, it is
    kept as it is.

    Returns:
        ``(the SfM the views were placed with, the placed scene)``.
    """
    if sfm.pair is not None and sfm.focal_prior != "exif":
        focal = network_focal(pred, sfm, frames[0], transposed)
        if focal is not None:
            try:
                sfm = sfm.with_focal(focal)
            except SfmError:
                pass
    return sfm, place_views(pred, sfm, frames, transposed, fit_options)


def place_views(pred, sfm: SfmResult, frames: list[int], transposed: bool,
                fit_options: DepthFitOptions | None = None) -> PlacedScene:
    """Place one prediction's views with their SfM cameras (the module doc).

    Args:
        pred: a :class:`~structsplat.models.structsplat.Prediction` of batch size 1 on S views
        sfm: SfM over the frames the views were chosen from
        frames: each view's position in ``sfm`` [S]
        transposed: the views were transposed to landscape for the model
        fit_options: settings of the depth fit

    Returns:
        The placed scene; needs at least one registered view.
    """
    s, h, w = pred.depth.shape[1:]
    net_depth = pred.depth[0].float().cpu().numpy().astype(np.float64)
    net_ext = pred.extrinsics[0].float().cpu().numpy().astype(np.float64)
    net_k = pred.intrinsics[0].float().cpu().numpy().astype(np.float64)
    k_sfm, e_sfm = model_space_cameras(sfm, frames, (h, w), transposed)
    registered = [sfm.registered[f] for f in frames]
    if not any(registered):
        raise ValueError("none of the views is registered by SfM")
    ref = registered.index(True)
    world_points = sfm.points @ (_SWAP[:3, :3] if transposed else np.eye(3)).T
    # world -> the reference camera; scale from the reference view's points
    to_ref = e_sfm[ref]
    pts_ref = world_points @ to_ref[:3, :3].T + to_ref[:3, 3]
    idx0, uv0 = observations_in_model(sfm, frames[ref], (h, w), transposed)
    z0 = pts_ref[idx0, 2]
    ok = z0 > 0
    d0 = sample_map(net_depth[ref], uv0[ok])
    scale = float(np.median(d0) / np.median(z0[ok])) if ok.sum() else 1.0
    inv_ref = np.linalg.inv(to_ref)
    net4 = np.concatenate([net_ext, np.tile([[[0, 0, 0, 1.0]]], (s, 1, 1))], axis=1)
    net_ref_inv = np.linalg.inv(net4[ref])
    ext = np.zeros((s, 4, 4))
    intr = np.zeros((s, 3, 3))
    depth = net_depth.copy()
    fits: list[dict | None] = [None] * s
    for i in range(s):
        if registered[i]:
            e = e_sfm[i] @ inv_ref
            e[:3, 3] *= scale
            ext[i], intr[i] = e, k_sfm[i]
            idx, uv = observations_in_model(sfm, frames[i], (h, w), transposed)
            cam = (world_points[idx] @ e_sfm[i][:3, :3].T + e_sfm[i][:3, 3]) * scale
            fit = fit_depth(net_depth[i], uv, cam[:, 2], fit_options)
            depth[i] = fit.depth
            fits[i] = {"points": fit.points, "scale": round(fit.scale, 6), "levels_px": [round(x, 2) for x in fit.levels]}
        else:
            ext[i], intr[i] = net4[i] @ net_ref_inv, net_k[i]
    reg = [i for i in range(s) if registered[i]]
    if 2 <= len(reg) < s:
        _align_unregistered(net4, ext, depth, net_depth, reg)
    means, quats, scales = _move(pred, net4, net_k, net_depth, ext, intr, depth)
    return PlacedScene(means=means, quats=quats, scales=scales,
                       extrinsics=torch.from_numpy(ext[:, :3]).float(), intrinsics=torch.from_numpy(intr).float(),
                       depth=torch.from_numpy(depth).float(),
                       camera_sources=["sfm" if r else "network" for r in registered], fits=fits,
                       units_per_sfm=scale, reference=frames[ref])


def _align_unregistered(net4: np.ndarray, ext: np.ndarray, depth: np.ndarray, net_depth: np.ndarray,
                        reg: list[int]) -> None:
    """The network's cameras of the unregistered views brought onto the registered ones, in place.

    The similarity (scale, rotation, offset) that takes the registered views' network cameras onto their
    SfM cameras, fitted on centres and orientations (:func:`structsplat.geometry.alignment.sim3_from_poses`),
    is applied to every other view's network camera, and its depth scaled by the similarity's scale.
    """
    from structsplat.geometry.alignment import sim3_from_poses

    c2w_net = torch.from_numpy(np.linalg.inv(net4))
    c2w_new = torch.from_numpy(np.linalg.inv(ext[reg]))
    scale, rot, offset = sim3_from_poses(c2w_net[reg, :3, 3], c2w_new[:, :3, 3], c2w_net[reg, :3, :3],
                                         c2w_new[:, :3, :3], with_scale=True)
    sc, q, d = float(scale), rot.numpy(), offset.numpy()
    for i in range(len(ext)):
        if i in reg:
            continue
        c2w = np.eye(4)
        c2w[:3, :3] = q @ c2w_net[i, :3, :3].numpy()
        c2w[:3, 3] = sc * q @ c2w_net[i, :3, 3].numpy() + d
        ext[i] = np.linalg.inv(c2w)
        depth[i] = net_depth[i] * sc


def _move(pred, net4: np.ndarray, net_k: np.ndarray, net_depth: np.ndarray, ext: np.ndarray, intr: np.ndarray,
          depth: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every Gaussian onto its pixel's ray in its view's new camera, at its corrected depth (module doc)."""
    dev = pred.means.device
    means, quats, scales = pred.means[0].double(), pred.quats[0].double(), pred.scales[0].double()
    s, h, w = net_depth.shape
    n = means.shape[0]
    view = torch.arange(n, device=dev) // (n // s)
    pixel = torch.arange(n, device=dev) % (h * w)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(dev, torch.float64)  # noqa: E731
    e_old, e_new, k_old, k_new = t(net4)[view], t(ext)[view], t(net_k)[view], t(intr)[view]
    ratio = (t(depth) / t(np.maximum(net_depth, 1e-8))).reshape(s, -1)[view, pixel]
    cam = torch.einsum("nij,nj->ni", e_old[:, :3, :3], means) + e_old[:, :3, 3]
    z = cam[:, 2].clamp_min(1e-8)
    u = k_old[:, 0, 0] * cam[:, 0] / z + k_old[:, 0, 2] + 0.5
    v = k_old[:, 1, 1] * cam[:, 1] / z + k_old[:, 1, 2] + 0.5
    z_new = z * ratio
    x_new = (u - k_new[:, 0, 2]) / k_new[:, 0, 0] * z_new
    y_new = (v - k_new[:, 1, 2]) / k_new[:, 1, 1] * z_new
    cam_new = torch.stack([x_new, y_new, z_new], dim=1)
    r_new, t_new = e_new[:, :3, :3], e_new[:, :3, 3]
    world = torch.einsum("nji,nj->ni", r_new, cam_new - t_new)
    f_old = torch.sqrt(k_old[:, 0, 0] * k_old[:, 1, 1])
    f_new = torch.sqrt(k_new[:, 0, 0] * k_new[:, 1, 1])
    grow = ratio * f_old / f_new
    turn = matrix_to_quat(r_new.transpose(1, 2) @ e_old[:, :3, :3])
    new_quats = quat_multiply(turn, quats)
    return world.float(), new_quats.float(), (scales * grow[:, None]).float()
