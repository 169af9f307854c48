"""Camera alignment between two runs of the camera head, Umeyama Sim(3), and trajectory error.

Two-stream camera alignment (paper section 3.4 and its appendix "Solution for Camera Alignment";
official ``GaussianWrapper.get_tar_camera``). The aggregator and camera head run twice:

- run **B** on the source views only: these cameras define the frame of the Gaussians;
- run **A** on sources and targets together (in frame order): it sees the targets, but its world
  frame differs slightly from B's.

The source views are in both runs and anchor a closed-form map from A's frame to B's, which is
then applied to A's target cameras. Nothing from the targets reaches the Gaussian decoder. With
``q`` the unit world-to-camera rotation quaternion (w,x,y,z) and ``τ`` the world-to-camera
translation (the first 3 numbers of the pose encoding), for sources ``i = 1..n``:

- rotation: ``Δq = normalize(Σ_i canonical(q_B,i ⊗ conj(q_A,i)))``, each term flipped to ``w >= 0``
  before the sum. This is the maximiser of ``Σ_i Re(Δq ⊗ q_A,i ⊗ q_B,i⁻¹)`` over unit ``Δq``
  (Lagrange multiplier). The normalised sum equals the normalised mean.
- translation: ``(λ, Δτ) = argmin Σ_i |λ·τ_A,i + Δτ − τ_B,i|²`` (scalar λ, vector Δτ):
  ``λ = Σ(τ_A,i − τ̄_A)·(τ_B,i − τ̄_B) / Σ|τ_A,i − τ̄_A|²`` and ``Δτ = τ̄_B − λ·τ̄_A``. This is the
  appendix formula written around the means (better conditioned in float32; the same number).
- targets: ``q_B,t = Δq ⊗ q_A,t`` and ``τ_B,t = λ·τ_A,t + Δτ``; the FoVs are A's, unchanged.

Facts taken from the official code, which this module reproduces (fixture ``structsplat_small``):
the quaternions are ``normalize(q_xyzw)`` of each pose encoding, reordered, with their raw sign;
only the per-source products are made canonical; the rotation delta is **not** applied to the
translations (they are fitted independently, as in the paper); ``q_B,t`` is not renormalised
and not made canonical; ``Δq`` multiplies from the **left**.

About the model: left-multiplying the world-to-camera rotation is a rotation of the camera frame,
and one offset Δτ for all cameras is exact only if the two worlds differ by scale alone. A change
of world by a similarity would give ``R_B = R_A·Qᵀ`` and ``t_B = s·t_A − R_B·d`` instead. The
runs differ little in practice (the fixture: Δq ≈ 2.5°, λ ≈ 0.993), and the official method is
this one, so it is implemented as published.

Degenerate translations: with one source, or sources whose τ_A do not spread (all equal), λ is
not determined. Then ``λ = 1`` and ``Δτ = τ̄_B − τ̄_A`` (the mean difference), and the result's
``degenerate`` flag is set. No NaN is produced, also not in gradients.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .pose_encoding import camera_centers, camera_quats_from_pose_encoding
from .quaternions import (
    matrix_to_quat,
    quat_angle,
    quat_canonical,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    wxyz_to_xyzw,
)

__all__ = [
    "AlignmentResult",
    "align_cameras",
    "align_pose_encodings",
    "umeyama_sim3",
    "sim3_from_poses",
    "ATEResult",
    "ate",
]


@dataclass(frozen=True)
class AlignmentResult:
    """Closed-form map from the joint run A to the source-only run B, and the aligned targets.

    Args:
        rotation_delta: Δq, unit, w,x,y,z [..., 4]
        scale: λ [...]
        offset: Δτ [..., 3]
        relative_quats: canonical ``q_B,i ⊗ conj(q_A,i)`` per source, w,x,y,z [..., S, 4]
        target_quats: aligned target world-to-camera rotations ``Δq ⊗ q_A,t``, w,x,y,z [..., T, 4]
        target_translations: aligned target world-to-camera translations [..., T, 3]
        degenerate: True where λ was undetermined and the fallback (λ = 1) was used [...]
        target_pose_enc: aligned target pose encodings (x,y,z,w inside, A's FoVs), or None when
            no FoVs were given [..., T, 9]
    """

    rotation_delta: torch.Tensor
    scale: torch.Tensor
    offset: torch.Tensor
    relative_quats: torch.Tensor
    target_quats: torch.Tensor
    target_translations: torch.Tensor
    degenerate: torch.Tensor
    target_pose_enc: torch.Tensor | None = None


def _fit_scale_offset(
    tau_a: torch.Tensor, tau_b: torch.Tensor, spread_tol: float | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """λ [...], Δτ [..., 3] and the degenerate mask [...] for sources [..., S, 3]."""
    n = tau_a.shape[-2]
    mean_a = tau_a.mean(-2)
    mean_b = tau_b.mean(-2)
    da = tau_a - mean_a[..., None, :]
    db = tau_b - mean_b[..., None, :]
    spread = (da * da).sum((-1, -2))
    cross = (da * db).sum((-1, -2))
    if spread_tol is None:
        spread_tol = 64.0 * torch.finfo(tau_a.dtype).eps
    # Relative test: the spread of τ_A must be a resolvable fraction of its magnitude.
    magnitude = (tau_a * tau_a).sum((-1, -2))
    degenerate = (spread <= spread_tol * magnitude) | (spread <= torch.finfo(tau_a.dtype).tiny) | (n < 2)
    safe_spread = torch.where(degenerate, torch.ones_like(spread), spread)
    scale = torch.where(degenerate, torch.ones_like(spread), cross / safe_spread)
    offset = mean_b - scale[..., None] * mean_a
    return scale, offset, degenerate


def align_cameras(
    src_quats_b: torch.Tensor,
    src_trans_b: torch.Tensor,
    src_quats_a: torch.Tensor,
    src_trans_a: torch.Tensor,
    tar_quats_a: torch.Tensor,
    tar_trans_a: torch.Tensor,
    tar_fov_a: torch.Tensor | None = None,
    spread_tol: float | None = None,
) -> AlignmentResult:
    """Align target cameras of the joint run A into the frame of the source-only run B.

    Quaternions are used as given (pass unit quaternions; for official parity, the raw-signed
    ``normalize(q)`` of :func:`~structsplat.geometry.pose_encoding.camera_quats_from_pose_encoding`).
    See the module docstring for the formulas and the degenerate case.

    Args:
        src_quats_b: source rotations from run B, w,x,y,z [..., S, 4]
        src_trans_b: source world-to-camera translations from run B [..., S, 3]
        src_quats_a: the same sources' rotations from run A, w,x,y,z [..., S, 4]
        src_trans_a: the same sources' translations from run A [..., S, 3]
        tar_quats_a: target rotations from run A, w,x,y,z [..., T, 4]
        tar_trans_a: target translations from run A [..., T, 3]
        tar_fov_a: optional target (fov_h, fov_w) from run A, to build pose encodings [..., T, 2]
        spread_tol: relative tolerance on ``Σ|τ_A,i − τ̄_A|² / Σ|τ_A,i|²`` below which λ counts as
            undetermined (default 64·machine epsilon of the dtype)

    Returns:
        An :class:`AlignmentResult`.
    """
    s = src_quats_b.shape[-2]
    if s < 1:
        raise ValueError("camera alignment needs at least one source view (two for the scale)")
    for name, t, last in (
        ("src_quats_b", src_quats_b, 4),
        ("src_trans_b", src_trans_b, 3),
        ("src_quats_a", src_quats_a, 4),
        ("src_trans_a", src_trans_a, 3),
        ("tar_quats_a", tar_quats_a, 4),
        ("tar_trans_a", tar_trans_a, 3),
    ):
        if t.shape[-1] != last:
            raise ValueError(f"{name} must have a last dimension of {last}, got {tuple(t.shape)}")
        if name.startswith("src") and t.shape[-2] != s:
            raise ValueError(f"{name} has {t.shape[-2]} sources, src_quats_b has {s}")
    if tar_quats_a.shape[-2] != tar_trans_a.shape[-2]:
        raise ValueError("tar_quats_a and tar_trans_a must have the same number of targets")

    relative = quat_canonical(quat_multiply(src_quats_b, quat_conjugate(src_quats_a)))  # [..., S, 4]
    delta = quat_normalize(relative.sum(-2))  # [..., 4]
    target_quats = quat_multiply(delta[..., None, :], tar_quats_a)

    scale, offset, degenerate = _fit_scale_offset(src_trans_a, src_trans_b, spread_tol)
    target_trans = scale[..., None, None] * tar_trans_a + offset[..., None, :]

    target_pose_enc = None
    if tar_fov_a is not None:
        if tar_fov_a.shape[-1] != 2:
            raise ValueError(f"tar_fov_a must have a last dimension of 2, got {tuple(tar_fov_a.shape)}")
        target_pose_enc = torch.cat(
            (target_trans, wxyz_to_xyzw(target_quats), tar_fov_a.to(target_trans.dtype)), -1
        )
    return AlignmentResult(
        rotation_delta=delta,
        scale=scale,
        offset=offset,
        relative_quats=relative,
        target_quats=target_quats,
        target_translations=target_trans,
        degenerate=degenerate,
        target_pose_enc=target_pose_enc,
    )


def align_pose_encodings(
    source_pose_enc: torch.Tensor, joint_pose_enc: torch.Tensor, spread_tol: float | None = None
) -> AlignmentResult:
    """Camera alignment from pose encodings, as the official ``get_tar_camera``.

    ``joint_pose_enc`` must be in **input order with the S sources first**: if run A was fed the
    views in frame order (sources and targets interleaved), un-permute its output first (the
    official code does ``camera[sorting_idx.argsort()]``).

    Args:
        source_pose_enc: pose encodings of the source-only run B [..., S, 9]
        joint_pose_enc: pose encodings of the joint run A, sources first [..., S + T, 9]
        spread_tol: see :func:`align_cameras`

    Returns:
        An :class:`AlignmentResult` whose ``target_pose_enc`` holds the aligned targets
        ``[τ_B,t, q_B,t (x,y,z,w), fov_A,t]`` [..., T, 9].
    """
    s = source_pose_enc.shape[-2]
    if joint_pose_enc.shape[-2] < s:
        raise ValueError(f"joint_pose_enc has {joint_pose_enc.shape[-2]} views, fewer than the {s} sources")
    quats_a = camera_quats_from_pose_encoding(joint_pose_enc)
    return align_cameras(
        camera_quats_from_pose_encoding(source_pose_enc),
        source_pose_enc[..., :3],
        quats_a[..., :s, :],
        joint_pose_enc[..., :s, :3],
        quats_a[..., s:, :],
        joint_pose_enc[..., s:, :3],
        tar_fov_a=joint_pose_enc[..., s:, 7:9],
        spread_tol=spread_tol,
    )


def umeyama_sim3(
    src: torch.Tensor, dst: torch.Tensor, with_scale: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares similarity ``dst ≈ s·R·src + t`` (Umeyama 1991), batched.

    Minimises ``Σ_i |dst_i − (s·R·src_i + t)|²`` with ``R`` a proper rotation (the reflection
    case is corrected with the sign of ``det``). Degenerate inputs give a finite result: with no
    spread in ``src`` (one point, or all equal) ``s = 1`` and ``R = I``; with collinear points
    the rotation about their line is not determined and one valid rotation is returned. Not
    differentiable where singular values repeat (SVD).

    Args:
        src: source points, e.g. predicted camera centres [..., N, 3]
        dst: destination points, e.g. ground-truth camera centres [..., N, 3]
        with_scale: fit the scale (Sim(3)); if False, ``s = 1`` (SE(3))

    Returns:
        ``(s, R, t)``: scale [...], rotation [..., 3, 3], translation [..., 3].
    """
    if src.shape != dst.shape or src.shape[-1] != 3:
        raise ValueError(
            f"src and dst must have the same shape [..., N, 3], got {tuple(src.shape)}, {tuple(dst.shape)}"
        )
    mu_src = src.mean(-2)
    mu_dst = dst.mean(-2)
    a = src - mu_src[..., None, :]
    b = dst - mu_dst[..., None, :]
    n = src.shape[-2]
    cov = b.transpose(-1, -2) @ a / n  # [..., 3, 3]
    var_src = (a * a).sum((-1, -2)) / n
    u, sig, vh = torch.linalg.svd(cov)
    d = torch.ones_like(sig)
    d[..., 2] = torch.sign(torch.linalg.det(u) * torch.linalg.det(vh))
    d[..., 2] = torch.where(d[..., 2] == 0, torch.ones_like(d[..., 2]), d[..., 2])
    rotation = u @ torch.diag_embed(d) @ vh
    flat = (
        var_src <= torch.finfo(src.dtype).eps * ((src * src).sum((-1, -2)) / n) + torch.finfo(src.dtype).tiny
    )
    eye = torch.eye(3, dtype=src.dtype, device=src.device).expand_as(rotation)
    rotation = torch.where(flat[..., None, None], eye, rotation)
    if with_scale:
        safe_var = torch.where(flat, torch.ones_like(var_src), var_src)
        scale = torch.where(flat, torch.ones_like(var_src), (sig * d).sum(-1) / safe_var)
    else:
        scale = torch.ones_like(var_src)
    translation = mu_dst - scale[..., None] * (rotation @ mu_src[..., None]).squeeze(-1)
    return scale, rotation, translation


@dataclass(frozen=True)
class ATEResult:
    """Absolute trajectory error after aligning the predicted cameras to the ground truth (:func:`ate`).

    Args:
        rotation_deg: RMS over the reported cameras of the rotation error angle, degrees [...]
        position: RMS over the reported cameras of the camera-centre error, ground-truth units [...]
        rotation_errors_deg: per-camera rotation error angles of the reported cameras, degrees [..., R]
        position_errors: per-camera centre errors of the reported cameras [..., R]
        scale: alignment scale s [...]
        rotation: alignment rotation R [..., 3, 3]
        translation: alignment translation t [..., 3]
    """

    rotation_deg: torch.Tensor
    position: torch.Tensor
    rotation_errors_deg: torch.Tensor
    position_errors: torch.Tensor
    scale: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor


def sim3_from_poses(
    centres_pred: torch.Tensor, centres_gt: torch.Tensor, c2w_pred: torch.Tensor, c2w_gt: torch.Tensor,
    with_scale: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Similarity ``x_gt ≈ s·Q·x_pred + d`` fitted on camera centres and orientations (see :func:`ate`).

    Args:
        centres_pred: predicted camera centres [..., N, 3]
        centres_gt: ground-truth camera centres [..., N, 3]
        c2w_pred: predicted camera-to-world rotations [..., N, 3, 3]
        c2w_gt: ground-truth camera-to-world rotations [..., N, 3, 3]
        with_scale: fit the scale; if False, ``s = 1``

    Returns:
        ``(s, Q, d)``: scale [...], rotation [..., 3, 3], translation [..., 3].
    """
    n = centres_pred.shape[-2]
    mu_pred = centres_pred.mean(-2)
    mu_gt = centres_gt.mean(-2)
    a = centres_pred - mu_pred[..., None, :]
    b = centres_gt - mu_gt[..., None, :]
    var_a = (a * a).sum((-1, -2)) / n
    var_b = (b * b).sum((-1, -2)) / n
    eps, tiny = torch.finfo(a.dtype).eps, torch.finfo(a.dtype).tiny
    flat = (var_a <= eps * ((centres_pred * centres_pred).sum((-1, -2)) / n) + tiny) | (
        var_b <= eps * ((centres_gt * centres_gt).sum((-1, -2)) / n) + tiny
    )
    norm = torch.where(flat, torch.ones_like(var_a), (var_a * var_b).sqrt())
    weight = torch.where(flat, torch.zeros_like(var_a), 1.0 / norm)
    # Σ_i b_i a_iᵀ/(N·σ_a·σ_b) + Σ_i R_gt,i R_pred,iᵀ/N: Q maximises tr(Qᵀ·M) (orthogonal Procrustes).
    m = weight[..., None, None] * (b.transpose(-1, -2) @ a) / n + (c2w_gt @ c2w_pred.transpose(-1, -2)).mean(-3)
    u, _, vh = torch.linalg.svd(m)
    d = torch.ones(m.shape[:-1], dtype=m.dtype, device=m.device)
    d[..., 2] = torch.sign(torch.linalg.det(u) * torch.linalg.det(vh))
    d[..., 2] = torch.where(d[..., 2] == 0, torch.ones_like(d[..., 2]), d[..., 2])
    rotation = u @ torch.diag_embed(d) @ vh
    if with_scale:
        rotated = a @ rotation.transpose(-1, -2)
        safe_var = torch.where(flat, torch.ones_like(var_a), var_a)
        scale = torch.where(flat, torch.ones_like(var_a), (b * rotated).sum((-1, -2)) / n / safe_var)
    else:
        scale = torch.ones_like(var_a)
    translation = mu_gt - scale[..., None] * (rotation @ mu_pred[..., None]).squeeze(-1)
    return scale, rotation, translation


def ate(
    pred_extrinsics: torch.Tensor,
    gt_extrinsics: torch.Tensor,
    align: str = "sim3",
    *,
    report: slice | Sequence[int] | torch.Tensor | None = None,
    fit_orientations: bool = False,
) -> ATEResult:
    """Absolute trajectory error (ATE) of predicted cameras, rotation and position.

    The paper (Table 6, "ATE_rot" and "ATE_pos") cites the tutorial of Zhang & Scaramuzza (2018)
    and gives no further definition; this follows that tutorial:

    1. Align the predicted cameras to the ground-truth ones by a similarity ``x_gt = s·Q·x_pred + d``
       fitted on **all N cameras given**: ``align="sim3"`` (scale, rotation, translation; the
       default, since the model is scale-free), ``"se3"`` (no scale) or ``"none"`` (``s = 1``,
       ``Q = I``, ``d = 0``). By default the fit is Umeyama on the camera centres ``C = −Rᵀt``.
       Centres on one line (a straight trajectory) leave the rotation about that line free, and
       the rotation error then measures an arbitrary choice. ``fit_orientations=True`` fits ``Q``
       on the centres and the orientations together: it maximises
       ``Σ_i (C_gt,i − C̄_gt)·Q(C_pred,i − C̄_pred)/(N·σ_gt·σ_pred) + Σ_i tr(R_c2w,gt,i·(Q·R_c2w,pred,i)ᵀ)/N``
       (σ the RMS distance of the centres from their mean; orthogonal Procrustes, never a
       reflection), i.e. each camera's centre offset at unit spread and its three axes map onto
       the true ones, which pins ``Q`` for any trajectory. Then ``s`` and ``d`` are the least
       squares of the centres for that ``Q`` (with no spread in the centres: the orientations
       alone and ``s = 1``).
    2. Per camera, the position error is ``|C_gt − (s·Q·C_pred + d)|`` and the rotation error is
       the geodesic angle between the aligned predicted and the true orientation, that of
       ``R_c2w,gt · (Q·R_c2w,pred)ᵀ``.
    3. Report the root mean square of each over the cameras in ``report`` (default: all):
       ``ATE_pos`` in ground-truth units, ``ATE_rot`` in **degrees** (the paper does not state
       its unit).

    With fewer than 3 cameras and centres alone, the alignment rotation is not fully determined
    (see :func:`umeyama_sim3`), so the rotation error then depends on that choice.

    Args:
        pred_extrinsics: predicted world-to-camera ``[R | t]`` [..., N, 3, 4] or [..., N, 4, 4]
        gt_extrinsics: ground-truth world-to-camera ``[R | t]`` [..., N, 3, 4] or [..., N, 4, 4]
        align: "sim3", "se3" or "none"
        report: the cameras whose errors are returned and averaged (a slice, indices or a mask over
            the N cameras), e.g. the targets of a case whose alignment is fitted on sources and
            targets; None: all [R]
        fit_orientations: fit the alignment rotation on the orientations as well as the centres

    Returns:
        An :class:`ATEResult` (``rotation_errors_deg`` and ``position_errors`` over the ``report``
        cameras; the alignment is that fitted on all N).
    """
    if align not in ("sim3", "se3", "none"):
        raise ValueError(f"align must be 'sim3', 'se3' or 'none', got {align!r}")
    centres_pred = camera_centers(pred_extrinsics)
    centres_gt = camera_centers(gt_extrinsics).to(centres_pred.dtype)
    r_c2w_pred = pred_extrinsics[..., :3, :3].transpose(-1, -2)
    r_c2w_gt = gt_extrinsics[..., :3, :3].transpose(-1, -2).to(r_c2w_pred.dtype)
    if align == "none":
        batch = centres_pred.shape[:-2]
        scale = torch.ones(batch, dtype=centres_pred.dtype, device=centres_pred.device)
        rotation = torch.eye(3, dtype=centres_pred.dtype, device=centres_pred.device).expand(batch + (3, 3))
        translation = torch.zeros(batch + (3,), dtype=centres_pred.dtype, device=centres_pred.device)
    elif fit_orientations:
        scale, rotation, translation = sim3_from_poses(
            centres_pred, centres_gt, r_c2w_pred, r_c2w_gt, with_scale=align == "sim3"
        )
    else:
        scale, rotation, translation = umeyama_sim3(centres_pred, centres_gt, with_scale=align == "sim3")
    aligned = scale[..., None, None] * (centres_pred @ rotation.transpose(-1, -2)) + translation[..., None, :]
    position_errors = torch.linalg.vector_norm(aligned - centres_gt, dim=-1)
    c2w_pred = rotation[..., None, :, :] @ r_c2w_pred
    angles = quat_angle(matrix_to_quat(r_c2w_gt), matrix_to_quat(c2w_pred))
    rotation_errors = angles * (180.0 / math.pi)
    if report is not None:
        index = report if isinstance(report, (slice, torch.Tensor)) else list(report)
        rotation_errors = rotation_errors[..., index]
        position_errors = position_errors[..., index]
        if rotation_errors.shape[-1] == 0:
            raise ValueError("report selects no camera")
    return ATEResult(
        rotation_deg=rotation_errors.square().mean(-1).sqrt(),
        position=position_errors.square().mean(-1).sqrt(),
        rotation_errors_deg=rotation_errors,
        position_errors=position_errors,
        scale=scale,
        rotation=rotation,
        translation=translation,
    )
