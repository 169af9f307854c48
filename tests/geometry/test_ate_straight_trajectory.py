"""ATE of the targets of a case whose cameras move along a line: the Sim(3) is fitted on all cameras,
centres and orientations, and pins the rotation that the collinear centres leave free."""

from __future__ import annotations

import math

import torch

from structsplat.geometry.alignment import ate
from structsplat.geometry.pose_encoding import camera_centers
from structsplat.geometry.quaternions import quat_normalize, quat_to_matrix

SOURCES = [0, 5]  # positions in the camera list of the two sources (frames 0 and 10)
TARGETS = [1, 2, 3, 4]  # frames 2, 4, 6, 8 between them


def _rotation(axis, degrees: float) -> torch.Tensor:
    axis = torch.as_tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    half = math.radians(degrees) / 2
    return quat_to_matrix(torch.cat([torch.tensor([math.cos(half)], dtype=torch.float64), math.sin(half) * axis]))


def _small_turns(n: int, degrees: float, gen: torch.Generator) -> torch.Tensor:
    """n random rotations of about ``degrees`` [n, 3, 3]."""
    vec = torch.randn(n, 3, generator=gen, dtype=torch.float64) * math.radians(degrees) / 2
    q = quat_normalize(torch.cat([torch.ones(n, 1, dtype=torch.float64), vec], dim=-1))
    return quat_to_matrix(q)


def _extrinsics(c2w: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """World-to-camera ``[Rᵀ | −Rᵀ·C]`` [N, 3, 4]."""
    r = c2w.transpose(-1, -2)
    return torch.cat([r, -(r @ centres[..., None])], dim=-1)


def _copy(gt_c2w: torch.Tensor, gt_centres: torch.Tensor, s: float, q: torch.Tensor, d: torch.Tensor,
          centre_noise: torch.Tensor, turn_noise: torch.Tensor) -> torch.Tensor:
    """The cameras in a world with ``x_gt = s·q·x_pred + d``, plus noise: world-to-camera [N, 3, 4]."""
    centres = ((gt_centres - d) @ q) / s + centre_noise
    return _extrinsics(q.T @ turn_noise @ gt_c2w, centres)


def test_target_ate_rotation_is_pinned_on_a_straight_trajectory():
    gen = torch.Generator().manual_seed(3)
    n = 6
    # Ground truth: centres on the x axis (frames 0, 2, ..., 10), every camera looking sideways (+y),
    # its up along −z, each turned by ~2° of noise.
    centres_gt = torch.zeros(n, 3, dtype=torch.float64)
    centres_gt[:, 0] = torch.arange(n, dtype=torch.float64) * 0.2
    sideways = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    assert abs(torch.linalg.det(sideways).item() - 1.0) < 1e-12
    c2w_gt = _small_turns(n, 2.0, gen) @ sideways
    gt = _extrinsics(c2w_gt, centres_gt)
    # Two predictions: the truth under a similarity (s, Q, d) plus tiny noise, and its copy turned by
    # 120° about the line of the centres (Q' = R_x(120°)·Q, d on the line): the same centres, other
    # orientations. Each is exactly the truth in some world.
    s, d = 0.37, torch.tensor([0.4, 0.0, 0.0], dtype=torch.float64)
    q = _rotation([0.3, 1.0, -0.5], 40.0)
    q_turned = _rotation([1.0, 0.0, 0.0], 120.0) @ q
    centre_noise = 1e-6 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    turn_noise = _small_turns(n, 0.02, gen)
    pred = _copy(c2w_gt, centres_gt, s, q, d, centre_noise, turn_noise)
    turned = _copy(c2w_gt, centres_gt, s, q_turned, d, centre_noise, turn_noise)
    assert torch.allclose(camera_centers(pred), camera_centers(turned), atol=1e-12)

    # The evaluation's ATE: fitted on all cameras (centres and orientations), reported on the targets.
    for p, truth in ((pred, q), (turned, q_turned)):
        fixed = ate(p, gt, report=TARGETS, fit_orientations=True)
        assert fixed.rotation_errors_deg.shape == (len(TARGETS),)
        assert fixed.rotation_deg.item() < 1.0 and fixed.rotation_errors_deg.max().item() < 1.0
        assert fixed.position.item() < 1e-3 and abs(fixed.scale.item() - s) < 1e-3
        fit_angle = torch.arccos((((fixed.rotation @ truth.T).trace() - 1) / 2).clamp(-1, 1))
        assert math.degrees(fit_angle.item()) < 1.0

    # Umeyama on the collinear target centres alone sees the same centres in both and fits one
    # alignment to both, so their orientations, 120° apart, cannot both match: the geodesic angles
    # sum to at least 120° per camera, and one of the two ATEs is at least 60°.
    only_pred, only_turned = ate(pred[TARGETS], gt[TARGETS]), ate(turned[TARGETS], gt[TARGETS])
    assert torch.allclose(only_pred.rotation, only_turned.rotation, atol=1e-6)
    assert max(only_pred.rotation_deg.item(), only_turned.rotation_deg.item()) > 59.0
    # Nor do all the centres pin it: the sources are on the same line. The orientations are what does.
    all_pred, all_turned = ate(pred, gt, report=TARGETS), ate(turned, gt, report=TARGETS)
    assert max(all_pred.rotation_deg.item(), all_turned.rotation_deg.item()) > 59.0
    # The positions were never the problem: every one of these fits matches the centres.
    assert max(r.position.item() for r in (only_pred, only_turned, all_pred, all_turned)) < 1e-3


def test_report_selects_cameras_and_keeps_the_fit():
    gen = torch.Generator().manual_seed(5)
    n = 5
    centres = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    c2w = _small_turns(n, 30.0, gen)
    gt = _extrinsics(c2w, centres)
    pred = gt.clone()
    pred[3, :, 3] += torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)  # one camera off
    full = ate(pred, gt, fit_orientations=True)
    part = ate(pred, gt, report=slice(2, None), fit_orientations=True)
    assert torch.equal(part.position_errors, full.position_errors[2:])
    assert torch.equal(part.rotation_errors_deg, full.rotation_errors_deg[2:])
    assert torch.equal(part.rotation, full.rotation) and torch.equal(part.scale, full.scale)
    mask = torch.tensor([False, True, False, True, False])
    assert torch.equal(ate(pred, gt, report=mask).position_errors, ate(pred, gt).position_errors[[1, 3]])
    # An exact copy is recovered exactly with the orientations in the fit, also batched and in float32.
    exact = ate(torch.stack([gt, gt]).float(), torch.stack([gt, gt]).float(), fit_orientations=True)
    assert exact.rotation_deg.shape == (2,)
    assert exact.rotation_deg.max() < 1e-2 and exact.position.max() < 1e-5
