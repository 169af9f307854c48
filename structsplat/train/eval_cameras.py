"""The camera side of the evaluation: the target cameras a case renders with, and how far off they are.

- test-time pose refinement of the target cameras (:func:`refine_target_poses`, the paper's pose
  post-optimisation; the comment above :class:`RefineConfig` says how);
- the errors against the ground truth: cameras (:func:`camera_errors`, :func:`identity_rotation_error`) and
  source depths (:func:`depth_absrel`); the ``umeyama`` alignment's target poses (``_umeyama_targets``);
- SfM cameras (``cameras="sfm"`` and hold-out cases): the sources placed on the SfM of their photos
  (:func:`place_sources`), each target photo registered against that SfM alone (:func:`register_targets`), a
  target that does not register keeping the alignment's camera (``_with_fallback``).

:mod:`structsplat.train.evaluate` uses them case by case; its doc is the protocol.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from structsplat.cameras.place import PlacedScene, model_space_cameras, place_prediction
from structsplat.cameras.register import register_image
from structsplat.cameras.sfm import SfmError, SfmOptions, SfmResult, run_sfm
from structsplat.geometry.alignment import umeyama_sim3
from structsplat.geometry.pose_encoding import camera_centers
from structsplat.geometry.quaternions import matrix_to_quat, quat_angle
from structsplat.render import rasterize
from structsplat.render.metrics import LPIPS
from structsplat.train.eval_cases import SFM_OPTIONS, EvalCase
from structsplat.train.step import gaussians_in_camera

__all__ = ["RefineConfig", "RefineResult", "SfmCameras", "camera_errors", "depth_absrel", "identity_rotation_error",
           "place_sources", "refine_target_poses", "register_targets", "rotation_6d_to_matrix"]


# --- test-time pose refinement ------------------------------------------------------------------
# Test-time pose refinement: optimise the target extrinsics against the target images.
#
# As in the paper's "pose post-optimization" (after NoPoSplat): the Gaussians stay fixed and each
# target camera gets a rotation delta in the 6D parameterisation (Zhou et al. 2019: two columns,
# Gram–Schmidt) and a translation delta, applied in the camera frame,
# ``R' = ΔR·R`` and ``t' = ΔR·t + Δt``. Adam (lr 5e-3) runs 100 iterations on
# ``L2 + 0.1·LPIPS`` (the LPIPS term only when LPIPS is available) between the render and the
# ground-truth target at the model size.
#
# The rasterizer's cpu backend does not differentiate cameras, so the deltas act on the Gaussians
# instead: every Gaussian is moved into the refined camera's frame (``x_c = R'·x + t'``,
# ``q_c = q(R') ⊗ q``) and rendered by a camera at the origin, which is the same image and
# differentiable on every backend.


@dataclass(frozen=True)
class RefineConfig:
    """Settings of the refinement.

    Args:
        iterations: Adam iterations
        lr: Adam learning rate
        lpips_weight: weight of the LPIPS term (used only with an LPIPS metric)
    """

    iterations: int = 100
    lr: float = 5e-3
    lpips_weight: float = 0.1


@dataclass
class RefineResult:
    """Refined cameras and the loss history.

    Args:
        extrinsics: refined world-to-camera [T, 3, 4]
        losses: loss per iteration (before each update), summed over targets [iterations]
    """

    extrinsics: torch.Tensor
    losses: list[float]


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from the 6D representation (the first two columns, Gram–Schmidt).

    Args:
        d6: two 3-vectors per rotation, concatenated [..., 6]

    Returns:
        Rotation matrices [..., 3, 3]; ``[1, 0, 0, 0, 1, 0]`` is the identity.
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def _render_in_camera(means, quats, scales, opacities, colors, rot, trans, k, height, width, backend):
    cam_means, cam_quats = gaussians_in_camera(means, quats, torch.cat([rot, trans[:, None]], dim=1))
    eye = torch.eye(4, dtype=means.dtype, device=means.device)[None]
    out, _, _ = rasterize(cam_means, cam_quats, scales, opacities, colors, eye, k[None], width, height,
                          mode="RGB", backend=backend, tile_meta=False)
    return out[0].permute(2, 0, 1)


def refine_target_poses(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
                        colors: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor,
                        targets: torch.Tensor, *, config: RefineConfig | None = None, lpips: LPIPS | None = None,
                        backend: str = "auto") -> RefineResult:
    """Optimise target extrinsics so that the fixed Gaussians render the target images.

    Args:
        means: world positions [N, 3]
        quats: rotations w,x,y,z [N, 4]
        scales: linear scales [N, 3]
        opacities: opacities [N]
        colors: RGB [N, 3]
        extrinsics: initial world-to-camera of the targets [T, 3, 4]
        intrinsics: pixel intrinsics of the targets [T, 3, 3]
        targets: ground-truth target images in [0, 1] [T, 3, H, W]
        config: iterations, learning rate, LPIPS weight
        lpips: LPIPS metric for the perceptual term, or None (L2 only)
        backend: rasterizer backend

    Returns:
        The refined extrinsics and the loss history.
    """
    config = config or RefineConfig()
    g = [t.detach().float() for t in (means, quats, scales, opacities, colors)]
    ext = extrinsics.detach().float()
    k = intrinsics.detach().float()
    gt = targets.detach().float()
    t_count, _, h, w = gt.shape
    d6 = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], device=ext.device).repeat(t_count, 1).requires_grad_(True)
    dt = torch.zeros(t_count, 3, device=ext.device, requires_grad=True)
    opt = torch.optim.Adam([d6, dt], lr=config.lr)
    losses: list[float] = []

    def current() -> tuple[torch.Tensor, torch.Tensor]:
        d_rot = rotation_6d_to_matrix(d6)
        rot = d_rot @ ext[:, :, :3]
        trans = (d_rot @ ext[:, :, 3:]).squeeze(-1) + dt
        return rot, trans

    for _ in range(config.iterations):
        opt.zero_grad(set_to_none=True)
        rot, trans = current()
        total = torch.zeros((), device=ext.device)
        for i in range(t_count):
            img = _render_in_camera(*g, rot[i], trans[i], k[i], h, w, backend)
            loss = (img - gt[i]).square().mean()
            if lpips is not None and config.lpips_weight > 0:
                loss = loss + config.lpips_weight * lpips(img[None], gt[i][None], normalize=True).mean()
            total = total + loss
        losses.append(float(total.detach()))
        total.backward()
        opt.step()
    with torch.no_grad():
        rot, trans = current()
    return RefineResult(torch.cat([rot, trans[..., None]], dim=-1), losses)


def camera_errors(pred: torch.Tensor, gt: torch.Tensor, n_src: int, scene_size: float | None = None,
                  ) -> tuple[float, float]:
    """Mean rotation error of the targets (degrees) and their mean centre error relative to the scene.

    All cameras are in the first source's camera frame (world-to-camera; that camera at the origin
    in both), so rotations compare directly. Centres are compared after the one scale that best maps
    the predicted centres of all views onto the true ones (least squares; the model's scale is its
    own); the error is divided by ``scene_size`` (the median true source depth where known), else
    by the true distance between the first and the last source, so it reads as a fraction of the
    scene (0.05: 5 % of the depth).

    Args:
        pred: predicted world-to-camera, sources then targets [S + T, 3, 4]
        gt: ground truth [S + T, 3, 4]
        n_src: number of sources S
        scene_size: the scene's size in ground-truth units, or None
    """
    pred, gt = pred.double().cpu(), gt.double().cpu()
    rot = torch.rad2deg(quat_angle(matrix_to_quat(pred[n_src:, :, :3]), matrix_to_quat(gt[n_src:, :, :3])))
    cp, cg = camera_centers(pred), camera_centers(gt)
    scale = (cp * cg).sum() / (cp * cp).sum().clamp_min(1e-12)
    size = scene_size if scene_size is not None else float((cg[n_src - 1] - cg[0]).norm())
    err = (scale * cp[n_src:] - cg[n_src:]).norm(dim=-1) / max(size, 1e-9)
    return float(rot.mean()), float(err.mean())


def identity_rotation_error(gt: torch.Tensor, n_src: int) -> float:
    """Mean rotation of the targets away from the first source (degrees): the error of a camera
    head that always answers "no rotation", the baseline against which ``rot_err_deg`` says whether
    the cameras were learned at all.

    Args:
        gt: ground-truth world-to-camera in the first source's frame, sources then targets [S + T, 3, 4]
        n_src: number of sources S
    """
    rot = gt.double().cpu()[n_src:, :, :3]
    eye = torch.eye(3, dtype=rot.dtype).expand_as(rot)
    return float(torch.rad2deg(quat_angle(matrix_to_quat(rot), matrix_to_quat(eye))).mean())


def depth_absrel(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None) -> float:
    """AbsRel ``mean(|s·d − d*| / d*)`` with ``s = median(d*) / median(d)``, both over the valid source pixels.

    Args:
        pred: predicted depths [S, H, W]
        gt: ground-truth depths (> 0) [S, H, W]
        valid: the pixels to score, or None for all [S, H, W] bool
    """
    pred, gt = pred.double(), gt.double()
    if valid is not None:
        if not valid.any():
            valid = None  # nothing but sky: score every pixel rather than none
        else:
            pred, gt = pred[valid], gt[valid]
    scale = gt.median() / pred.median().clamp_min(1e-12)
    return float(((scale * pred - gt).abs() / gt).mean())


def _extrinsics_4x4(ext: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros_like(ext[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([ext, bottom], dim=-2)


def _umeyama_targets(src_ext: torch.Tensor, tar_ext: torch.Tensor, gt: torch.Tensor, n_src: int) -> torch.Tensor:
    """GT target poses mapped into the prediction's frame by a Sim(3) on all camera centres."""
    pred_all = torch.cat([src_ext, tar_ext]).double()
    scale, rot, trans = umeyama_sim3(camera_centers(gt.double()), camera_centers(pred_all))
    gt_t = gt[n_src:].double()
    r_new = gt_t[:, :, :3] @ rot.T
    t_new = scale * gt_t[:, :, 3] - (r_new @ trans[:, None]).squeeze(-1)
    return torch.cat([r_new, t_new[..., None]], dim=-1).float()


@dataclass
class SfmCameras:
    """A case's sources placed on their own SfM and its targets registered against it (``cameras="sfm"``).

    Args:
        sfm: SfM over the source photos (on two sources solved again with the network's focal prior)
        placed: the sources' Gaussians, cameras and depths on the SfM cameras
        target_extrinsics: targets' world-to-camera in the placed world (NaN where not registered) [T, 3, 4]
        target_intrinsics: their pixel intrinsics at the model size (NaN where not registered) [T, 3, 3]
        registered: whether each target registered [T]
        inliers: each target's RANSAC inliers (0 where not registered) [T]
    """

    sfm: SfmResult
    placed: PlacedScene
    target_extrinsics: torch.Tensor
    target_intrinsics: torch.Tensor
    registered: list[bool]
    inliers: list[int]

    @property
    def reference(self) -> int:
        """The source whose camera is the placed world (the first registered)."""
        return self.sfm.registered.index(True)


def place_sources(pred, sfm: SfmResult, transposed: bool) -> tuple[SfmResult, PlacedScene]:
    """The sources' prediction placed on the SfM of their photos (``reconstruct``'s SfM placement).

    The sources are placed as ``reconstruct`` places its views (:func:`structsplat.cameras.place.place_prediction`:
    a two-view result without an EXIF prior solved again with the network's focal length).

    Args:
        pred: the model's prediction on the S sources, batch size 1
        sfm: SfM over the S source photos, in source order
        transposed: the sources were transposed to landscape for the model

    Returns:
        ``(the SfM the sources were placed with, the placed scene)``.
    """
    return place_prediction(pred, sfm, list(range(pred.depth.shape[1])), transposed)


def _registered_size(shape: tuple[int, ...], max_side: int) -> tuple[int, int]:
    """(width, height) of a photo of ``shape`` once shrunk to at most ``max_side`` (as ``run_sfm`` does)."""
    h, w = shape[:2]
    f = max_side / max(h, w)
    return (max(1, round(w * f)), max(1, round(h * f))) if f < 1 else (w, h)


def register_targets(sfm: SfmResult, placed: PlacedScene, photos: Sequence[np.ndarray], size: tuple[int, int],
                     transposed: bool, options: SfmOptions | None = None, reference: int | None = None,
                     ) -> tuple[torch.Tensor, torch.Tensor, list[bool], list[int]]:
    """Each target photo registered against the sources' SfM alone, its camera in the placed scene.

    The camera is expressed as :func:`~structsplat.cameras.place.place_views` expresses a source's
    (:func:`~structsplat.cameras.place.model_space_cameras`: K scaled per axis to the model size, x and
    y swapped where transposed; the reference frame's camera as the world; translation times
    ``placed.units_per_sfm``). The initial focal length is the reference frame's SfM focal length,
    scaled to the target's size. ``sfm`` and ``placed`` are read, never changed.

    Args:
        sfm: SfM over the source photos (the one the sources were placed with)
        placed: the placed sources
        photos: the target photos, RGB float in [0, 1] or uint8 [H, W, 3] each [T]
        size: the model's (height, width)
        transposed: the views were transposed to landscape for the model
        options: SfM settings (``max_side``, feature count, threads, seed)
        reference: position in ``sfm`` of the frame whose camera is the placed world (``place_views``: the
            first registered view's); None: the first registered frame (the sources' own SfM)

    Returns:
        ``(w2c [T, 3, 4], K [T, 3, 3], registered [T], inliers [T])``, NaN where not registered.
    """
    opts = options or SfmOptions()
    ref = sfm.registered.index(True) if reference is None else reference
    k_ref = sfm.intrinsics[ref]
    f_ref = float(np.sqrt(k_ref[0, 0] * k_ref[1, 1]))
    ext = torch.full((len(photos), 3, 4), float("nan"))
    intr = torch.full((len(photos), 3, 3), float("nan"))
    registered, inliers = [False] * len(photos), [0] * len(photos)
    for t, photo in enumerate(photos):
        prior = f_ref * max(_registered_size(photo.shape, opts.max_side)) / max(sfm.sizes[ref])
        reg = register_image(sfm, photo, prior_focal=prior, max_side=opts.max_side, options=opts)
        if reg is None:
            continue
        pair = replace(sfm, intrinsics=np.stack([k_ref, reg.intrinsics]),
                       extrinsics=np.stack([sfm.extrinsics[ref], reg.extrinsics]), sizes=[sfm.sizes[ref], reg.size])
        ks, es = model_space_cameras(pair, [0, 1], size, transposed)
        e = es[1] @ np.linalg.inv(es[0])
        e[:3, 3] *= placed.units_per_sfm
        ext[t], intr[t] = torch.from_numpy(e[:3]).float(), torch.from_numpy(ks[1]).float()
        registered[t], inliers[t] = True, reg.inliers
    return ext, intr, registered, inliers


def _sfm_cameras(case: EvalCase, pred, photos: list[np.ndarray], size: tuple[int, int], transposed: bool,
                 strict: bool) -> SfmCameras | None:
    """SfM on the case's source photos, the sources placed, the targets registered (None: ``auto`` falls
    back to the network's cameras)."""
    n_src = len(case.views.sources)
    names = [case.scene.names[i] for i in case.views.sources]
    src = photos[:n_src]
    try:
        sfm = run_sfm(src, names, shared_camera=len({im.shape[:2] for im in src}) == 1, options=SFM_OPTIONS)
    except SfmError as exc:
        if strict:
            raise ValueError(f"case {case.name!r}: {exc}; use cameras 'auto' or 'network'") from None
        return None
    if not strict and not all(sfm.registered):
        return None
    sfm, placed = place_sources(pred, sfm, transposed)
    ext, k, registered, inliers = register_targets(sfm, placed, photos[n_src:], size, transposed, SFM_OPTIONS)
    return SfmCameras(sfm, placed, ext, k, registered, inliers)


def _with_fallback(on_sfm: SfmCameras, pred, ext: torch.Tensor, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Registered targets' cameras; the others the alignment's, relative to the reference source
    (as ``place_views`` keeps an unregistered view's network camera)."""
    ref4 = _extrinsics_4x4(pred.extrinsics[0, on_sfm.reference].double().cpu())
    fallback = (_extrinsics_4x4(ext.double().cpu()) @ torch.linalg.inv(ref4))[:, :3].float()
    keep = torch.tensor(on_sfm.registered)
    out_ext = torch.where(keep[:, None, None], on_sfm.target_extrinsics, fallback)
    out_k = torch.where(keep[:, None, None], on_sfm.target_intrinsics, k.float().cpu())
    return out_ext.to(ext.device), out_k.to(ext.device)
