"""Cameras solved from feature matches and the model's depth (a refinement of the predicted cameras).

The network predicts every view's depth and camera; when its camera head is weak (``structsplat-lite``,
trained from scratch on a CPU: ``docs/training.md``) the depths are still informative, and a
camera can be solved from them the way a visual-odometry front end does: SIFT matches between a view
and views already placed, 3-D points from the placed views' depths, and a perspective-n-point pose
(OpenCV's EPnP inside RANSAC, then Levenberg-Marquardt on the inliers). This is the light version of
VGGT's demo refining its predicted cameras by bundle adjustment on tracked points.

What is solved, per view:

- **pose** from PnP against the 3-D points of the views placed before it;
- **focal length**: the predicted intrinsics times one factor in 0.7–1.4, searched on a log grid
  and then a finer one for the least truncated squared reprojection error (MSAC's cost; the lite
  network's fields of view are often 20 % off). Source views share one factor (found on the first
  view pair that solves); each target view gets its own;
- **depth scale** of each source view: the median ratio of its matched points' depths in the solved
  pose to its own predicted depths, so that every view's Gaussians agree in scale with the first's.

A source view PnP does not place (too few inliers, a depth scale beyond ``max_depth_scale``, or the
reverse check) is tried once more from the **essential matrix** of its matches with the placed view it
shares the most with: rotation and direction of the move from the matches, the length of the move
from the placed view's depths at the triangulated points, kept only when those depths agree with the
triangulation up to that one factor (``essential_max_spread``); it needs the depth right in scale only.
A view SIFT leaves unplaced gets a **second try with ASIFT keypoints** (``affine_tilt``), which match
across wider turns at several times the detection time, so only those views pay for it. A target that
no source places is **turned from a placed target** it overlaps (``chain_min_inliers``), by the
essential matrix or homography of their matches. The target solve is in
:mod:`structsplat.geometry.target_cameras`; figures are in ``docs/benchmarks.md`` ("structsplat-lite").

A view that none of this places keeps the network's camera (and depth scale 1); ``solved`` says which
did, ``method`` how and ``keypoints`` with which. The first view is the reference and keeps the
network's camera.

Source views are solved from source views only, so the Gaussians never depend on a target's pixels
(the paper's leakage-free split). A target's camera is solved from the sources and, where they do not
place it, from the other targets: the paper's target stream, too, estimates the target cameras with
all the views together.

Pixel conventions (:mod:`structsplat.geometry.backproject`): the model back-projects integer pixel
indices, so source keypoints are used as OpenCV gives them (centre at the integer); target cameras
are used by the rasterizer, whose pixel centres are at +0.5, so target keypoints are shifted by half
a pixel before their PnP.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch

from .features import Features, detect, match
from .quaternions import matrix_to_quat, quat_multiply
from .two_view import essential_pose, sample_depth

__all__ = ["MatchConfig", "SolvedCameras", "solve_source_cameras", "move_gaussians"]


@dataclass
class MatchConfig:
    """Settings of the camera solve.

    Args:
        upsample: scale the keypoints are detected at (:func:`structsplat.geometry.features.detect`)
        ratio: Lowe's ratio test
        reprojection_px: RANSAC inlier threshold, in pixels of the model's input
        min_inliers: fewest inliers for a view to count as solved
        focal_range: smallest and largest factor on the predicted focal length searched
        focal_steps: grid points of that search (log-spaced; 1 disables it)
        ransac_iterations: RANSAC iterations of each PnP
        reverse_check_deg: a source view's pose is kept only if the reverse solve (its own depths
            matched back to the reference it shares the most matches with) places that reference
            within this many degrees of where it is (0: no check). On 20 held-out procedural cases it
            turned the mean target rotation error from 5.6° to 5.3° (false consensus on repeated
            textures: the two depths disagree)
        max_depth_scale: a source view's pose is kept only if its depth scale is within
            ``[1 / max_depth_scale, max_depth_scale]`` (0: no bound). The network predicts the source
            depths together, in one frame: on 50 development scenes every solved source's scale was
            0.79–1.10, while a false consensus on the fox's repeated wallpaper asked for 0.49
        essential_min_inliers: fewest inliers (in front of both cameras) for the essential-matrix
            fallback of a source view PnP did not place (0: no fallback)
        essential_max_spread: the fallback's pose is kept only if the median absolute deviation of
            ``log(depth / triangulated depth)`` over its inliers is at most this (the depths must agree
            with the triangulation up to one factor; measured 0.03–0.2 where the pose was right)
        affine_tilt: views that neither places are tried again with affine-simulated SIFT keypoints
            (ASIFT up to this tilt: :func:`structsplat.geometry.features.detect`), sources and targets
            alike (0 or 1: no second try)
        affine_detail: those keypoints are detected on copies at most this many times the model size
            (ASIFT costs 3–10× SIFT's time: 0.5 s a view at 224×392, 1.9 s at 448×784)
        affine_essential: a source ASIFT matches but PnP does not place may be placed from the essential
            matrix too (False: PnP alone). Such poses are often 15–30° off (3 of 3 on 40 development
            scenes; and the fox's second view, 11.5° where the truth is 80°, on an AMD processor), yet
            with them off those scenes' target PSNR fell from 24.82 to 24.37 dB and the rotation error
            rose from 4.69 to 4.83°: a view 20° off still beats the network's camera
        chain_min_inliers: a target that no source places is turned from a placed target it matches,
            by the two-view geometry of their matches, when that has at least this many inliers (0: never)
        chain_homography_share: that turn is read from the homography of the matches, not the essential
            matrix, when the homography explains at least this share of the essential matrix's inliers
            (a turn with little move, where the essential matrix is ill-posed)...
        chain_homography_spread: ...and its largest singular value is at most this times its smallest
            (a rotation's are equal; a plane's homography between two places is not)
        target_parallax_deg: a target's PnP takes the points two placed sources triangulate where their
            rays meet at this angle or more, in place of those from a source's depth (0: the depths
            alone; :func:`structsplat.geometry.target_cameras._triangulated`). Mean target rotation error,
            one thread, the bundled weights: 80 development scenes 4.92° → 4.65° (1°: 4.63°, 4°: 4.70°),
            50 held-out scenes 4.86° → 4.26°
    """

    upsample: float = 2.0
    ratio: float = 0.8
    reprojection_px: float = 1.5
    min_inliers: int = 15
    focal_range: tuple[float, float] = (0.7, 1.4)
    focal_steps: int = 13
    ransac_iterations: int = 1000
    reverse_check_deg: float = 3.0
    max_depth_scale: float = 1.5
    essential_min_inliers: int = 20
    essential_max_spread: float = 0.25
    affine_tilt: int = 3
    affine_detail: float = 2.0
    affine_essential: bool = True
    chain_min_inliers: int = 20
    chain_homography_share: float = 0.8
    chain_homography_spread: float = 1.1
    target_parallax_deg: float = 2.0

    def grid(self) -> np.ndarray:
        if self.focal_steps <= 1:
            return np.ones(1)
        return np.geomspace(self.focal_range[0], self.focal_range[1], self.focal_steps)


@dataclass
class SolvedCameras:
    """Cameras of a set of views after the solve.

    Args:
        extrinsics: world-to-camera [R | t] [V, 3, 4]
        intrinsics: pixel intrinsics [V, 3, 3]
        depth_scale: factor on each view's predicted depth (1 for targets and unsolved views) [V]
        solved: whether each view was solved from matches (else it keeps the network's camera) [V]
        inliers: RANSAC inliers of each view's pose (0 for the reference and unsolved views) [V]
        focal_factor: the factor on the predicted focal lengths (sources: shared; targets: each its own) [V]
        method: how each view was placed: "reference", "pnp", "essential", "chained" (a target turned from
            another target: :mod:`structsplat.geometry.target_cameras`) or "network" (not solved) [V]
        keypoints: "asift" for a view placed by the second try with ASIFT keypoints, else "sift" [V]
    """

    extrinsics: torch.Tensor
    intrinsics: torch.Tensor
    depth_scale: torch.Tensor
    solved: list[bool]
    inliers: list[int]
    focal_factor: list[float]
    method: list[str] = field(default_factory=list)
    keypoints: list[str] = field(default_factory=list)
    features: list[Features] = field(default_factory=list, repr=False)
    affine_features: list[Features] = field(default_factory=list, repr=False)

    def summary(self) -> dict:
        """For reports: which views solved, their inliers, focal factors and depth scales."""
        return {"solved": list(self.solved), "method": list(self.method), "keypoints": list(self.keypoints),
                "inliers": list(self.inliers),
                "focal_factor": [round(f, 4) for f in self.focal_factor],
                "depth_scale": [round(float(s), 4) for s in self.depth_scale]}


@dataclass
class _Pose:
    rot: np.ndarray
    trans: np.ndarray
    inliers: np.ndarray
    error: float
    cost: float


def _scaled(k: np.ndarray, c: float) -> np.ndarray:
    out = k.copy()
    out[0, 0] *= c
    out[1, 1] *= c
    return out


def _unproject(points: np.ndarray, z: np.ndarray, k: np.ndarray, ext: np.ndarray) -> np.ndarray:
    cam = np.stack([(points[:, 0] - k[0, 2]) / k[0, 0] * z, (points[:, 1] - k[1, 2]) / k[1, 1] * z, z], axis=1)
    return (cam - ext[:, 3]) @ ext[:, :3]


def _pnp(world: np.ndarray, pixels: np.ndarray, k: np.ndarray, config: MatchConfig) -> _Pose | None:
    import cv2

    if len(world) < max(6, config.min_inliers // 2):
        return None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(world, pixels, k, None, iterationsCount=config.ransac_iterations,
                                             reprojectionError=config.reprojection_px, confidence=0.999,
                                             flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 6:
        return None
    idx = inl[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(world[idx], pixels[idx], k, None, rvec, tvec)
    proj, _ = cv2.projectPoints(world, rvec, tvec, k, None)
    err = np.linalg.norm(proj[:, 0] - pixels, axis=1)
    inliers = err < config.reprojection_px
    rot = cv2.Rodrigues(rvec)[0]
    in_front = (world @ rot.T + tvec[:, 0])[:, 2] > 0
    inliers &= in_front
    if not inliers.any():
        return None
    cost = float(np.minimum(err, config.reprojection_px) ** 2 @ np.ones(len(err)))  # MSAC: truncated squares
    return _Pose(rot, tvec[:, 0].copy(), inliers, float(np.median(err[inliers])), cost)


def _score(pose: _Pose, total: int) -> tuple[float, float]:
    """Rank candidate poses: inliers weighted by their share (a large, mostly wrong set loses), then error."""
    n = int(pose.inliers.sum())
    return (n / max(total, 1) * min(n, 60), -pose.error)


def _best_over_focal(points_for, pixels: np.ndarray, k: np.ndarray, grid: np.ndarray,
                     config: MatchConfig) -> tuple[_Pose, float] | None:
    """The least-cost pose and its focal factor over the grid, then over a finer grid about the best."""
    found = _best_on_grid(points_for, pixels, k, grid, config)
    if found is None or len(grid) < 2:
        return found
    step = float(grid[1] / grid[0])
    fine = found[1] * step ** np.array([-0.6, -0.3, 0.0, 0.3, 0.6])
    return _best_on_grid(points_for, pixels, k, fine, config) or found


def _best_on_grid(points_for, pixels: np.ndarray, k: np.ndarray, grid: np.ndarray,
                  config: MatchConfig) -> tuple[_Pose, float] | None:
    """The least-cost pose over the focal factors of ``grid``.

    The PnPs of the grid are independent and OpenCV releases the GIL, so they run on as many
    threads as torch uses (each RANSAC draws from its own fixed seed: the same poses as one by one).
    """
    def solve(c: float) -> _Pose | None:
        return _pnp(points_for(c), pixels, _scaled(k, float(c)), config)

    workers = min(len(grid), torch.get_num_threads())
    if workers > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            poses = list(pool.map(solve, grid))
    else:
        poses = [solve(c) for c in grid]
    best = None
    for c, pose in zip(grid, poses, strict=True):
        if pose is None or int(pose.inliers.sum()) < config.min_inliers:
            continue
        if best is None or pose.cost < best[0].cost:  # one point set: inlier counts alone are too flat
            best = (pose, float(c))
    return best


def _scale_ok(scale: float, config: MatchConfig) -> bool:
    return config.max_depth_scale <= 0 or 1.0 / config.max_depth_scale <= scale <= config.max_depth_scale


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0))))


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().cpu().numpy()


def _place_by_pnp(points_for, pairs: list, pixels: np.ndarray, feats: list[Features], d: list[np.ndarray],
                  k: list[np.ndarray], ext: list[np.ndarray], v: int, grid: np.ndarray,
                  config: MatchConfig) -> tuple[np.ndarray, float, int, float] | None:
    """Source view ``v`` by PnP against the placed views' points: ``(world-to-camera, depth scale, inliers,
    focal factor)``, or None when it has too few inliers, a depth scale out of bounds or fails the reverse check."""
    found = _best_over_focal(points_for, pixels, k[v], grid, config)
    if found is None:
        return None
    pose, c = found
    world = points_for(c)[pose.inliers]
    z_pose = (world @ pose.rot.T + pose.trans)[:, 2]
    z_own = sample_depth(d[v], pixels[pose.inliers])
    ok = z_own > 1e-6
    if ok.sum() < config.min_inliers:
        return None
    ext_v = np.concatenate([pose.rot, pose.trans[:, None]], axis=1)
    scale_v = float(np.median(z_pose[ok] / z_own[ok]))
    if not _scale_ok(scale_v, config):
        return None  # its depths would have to change by more than jointly predicted depths do
    if config.reverse_check_deg > 0:
        r, m = max(pairs, key=lambda rm: len(rm[1]))
        p = feats[v].points[m[:, 1]]
        back = _pnp(_unproject(p, sample_depth(d[v], p) * scale_v, _scaled(k[v], c), ext_v), feats[r].points[m[:, 0]],
                    _scaled(k[r], c), config)
        if back is not None and _angle_deg(back.rot, ext[r][:, :3]) > config.reverse_check_deg:
            return None  # the other view's depth places the reference elsewhere: a false consensus
    return ext_v, scale_v, int(pose.inliers.sum()), c


def solve_source_cameras(images: torch.Tensor, depths: torch.Tensor, extrinsics: torch.Tensor,
                         intrinsics: torch.Tensor, config: MatchConfig | None = None,
                         match_images: torch.Tensor | None = None) -> SolvedCameras:
    """Solve the cameras of source views in order, each against the views placed before it.

    Args:
        images: RGB in [0, 1] [S, 3, H, W]
        depths: the model's depth of each view (first Gaussian layer) [S, H, W]
        extrinsics: the network's world-to-camera cameras (the first is the reference; the fallback) [S, 3, 4]
        intrinsics: the network's intrinsics [S, 3, 3]
        config: settings
        match_images: the same views at an integer multiple of the model size, to detect keypoints on
            (more detail than the model's input: wider baselines match), or None [S, 3, f·H, f·W]

    Returns:
        The solved cameras (keypoints kept for :func:`structsplat.geometry.target_cameras.solve_target_cameras`).
    """
    config = config or MatchConfig()
    s = images.shape[0]
    factor = 1.0 if match_images is None else match_images.shape[-1] / images.shape[-1]
    detail = images if match_images is None else match_images
    feats = [detect(detail[i], upsample=config.upsample, scale=factor) for i in range(s)]
    d = [_np(depths[i]) for i in range(s)]
    ext = [_np(extrinsics[i]) for i in range(s)]
    k = [_np(intrinsics[i]) for i in range(s)]
    scale = [1.0] * s
    solved, inliers, c_shared = [True] + [False] * (s - 1), [0] * s, None
    method, keypoints = ["reference"] + ["network"] * (s - 1), ["sift"] * s

    def place(v: int, feats: list[Features], refs: list[int], distinct_px: float, essential: bool) -> bool:
        nonlocal c_shared
        pairs = [(r, match(feats[r], feats[v], ratio=config.ratio, distinct_px=distinct_px)) for r in refs]
        pixels = np.concatenate([feats[v].points[m[:, 1]] for _, m in pairs]) if pairs else np.zeros((0, 2))

        def points_for(c: float) -> np.ndarray:
            chunks = []
            for r, m in pairs:
                p = feats[r].points[m[:, 0]]
                chunks.append(_unproject(p, sample_depth(d[r], p) * scale[r], _scaled(k[r], c), ext[r]))
            return np.concatenate(chunks) if chunks else np.zeros((0, 3))

        grid = config.grid() if c_shared is None else np.array([c_shared])
        placed = _place_by_pnp(points_for, pairs, pixels, feats, d, k, ext, v, grid, config)
        how = "pnp"
        if placed is None and essential and config.essential_min_inliers > 0 and pairs:
            r, m = max(pairs, key=lambda rm: len(rm[1]))
            c = 1.0 if c_shared is None else c_shared
            found_e = essential_pose(feats[r].points[m[:, 0]], feats[v].points[m[:, 1]], _scaled(k[r], c),
                                     _scaled(k[v], c), ext[r], d[r] * scale[r], d[v], config.reprojection_px,
                                     config.essential_min_inliers, config.essential_max_spread)
            if found_e is not None and _scale_ok(found_e[1], config):
                placed, how = (*found_e, None), "essential"
        if placed is None:
            return False
        ext_v, scale_v, n_inliers, c = placed
        if c is not None and c_shared is None:
            c_shared = c
        ext[v], scale[v] = ext_v, scale_v
        solved[v], inliers[v], method[v] = True, n_inliers, how
        return True

    for v in range(1, s):
        place(v, feats, [r for r in range(v) if solved[r]], 0.0, True)
    affine: list[Features] = []
    if config.affine_tilt > 1 and not all(solved):
        affine = _affine_features(detail, images.shape[-2:], config)
        for v in range(1, s):
            if not solved[v] and place(v, affine, [r for r in range(s) if solved[r]], 1.0, config.affine_essential):
                keypoints[v] = "asift"
    c_shared = 1.0 if c_shared is None else c_shared
    dtype = extrinsics.dtype
    return SolvedCameras(
        extrinsics=torch.tensor(np.stack(ext), dtype=dtype),
        intrinsics=torch.tensor(np.stack([_scaled(kk, c_shared) for kk in k]), dtype=intrinsics.dtype),
        depth_scale=torch.tensor(scale, dtype=dtype), solved=solved, inliers=inliers,
        focal_factor=[c_shared] * s, method=method, keypoints=keypoints, features=feats, affine_features=affine)


def _affine_features(detail: torch.Tensor, size: tuple[int, int], config: MatchConfig) -> list[Features]:
    """ASIFT keypoints of each view, detected on copies at most ``config.affine_detail`` times ``size``.

    Args:
        detail: the views at an integer multiple of the model size (or at it) [V, 3, f·H, f·W]
        size: the model size (H, W)
        config: settings
    """
    h, w = int(size[0]), int(size[1])
    f = detail.shape[-1] / w
    if f > config.affine_detail:
        f = max(1, int(config.affine_detail))
        detail = torch.nn.functional.interpolate(detail.float(), size=(h * f, w * f), mode="area")
    return [detect(detail[i], upsample=config.upsample, scale=detail.shape[-1] / w, max_tilt=config.affine_tilt)
            for i in range(detail.shape[0])]


def move_gaussians(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, view: torch.Tensor,
                   old_extrinsics: torch.Tensor, new_extrinsics: torch.Tensor, depth_scale: torch.Tensor,
                   focal_factor: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Re-place pixel-aligned Gaussians with new cameras: each stays on its pixel's ray, its depth scaled.

    A Gaussian of view ``i`` at world point ``p`` sits at ``p_cam = R_old p + t_old`` in its camera.
    With the view's focal length multiplied by ``c`` the same pixel's ray is ``(x/c, y/c, z)``; with its
    depth scale ``s`` the point moves to ``R_newᵀ(s·(x/c, y/c, z) − t_new)``, its size times ``s`` and
    its orientation turned by ``R_newᵀ R_old`` (the anisotropy the focal change would add is left out).

    Args:
        means: world positions [N, 3]
        quats: world rotations, w,x,y,z [N, 4]
        scales: linear scales [N, 3]
        view: the source view of each Gaussian [N]
        old_extrinsics: the cameras the Gaussians were placed with [S, 3, 4]
        new_extrinsics: the solved cameras [S, 3, 4]
        depth_scale: factor on each view's depths [S]
        focal_factor: factor on each view's focal length (None: 1) [S]

    Returns:
        ``(means, quats, scales)`` with the input shapes.
    """
    r_old, t_old = old_extrinsics[view, :, :3].to(means.dtype), old_extrinsics[view, :, 3].to(means.dtype)
    r_new, t_new = new_extrinsics[view, :, :3].to(means.dtype), new_extrinsics[view, :, 3].to(means.dtype)
    s = depth_scale.to(means.dtype)[view]
    cam = torch.einsum("nij,nj->ni", r_old, means) + t_old
    if focal_factor is not None:
        c = focal_factor.to(means.dtype)[view]
        cam = torch.cat([cam[:, :2] / c[:, None], cam[:, 2:]], dim=1)
    new_means = torch.einsum("nji,nj->ni", r_new, s[:, None] * cam - t_new)
    turn = matrix_to_quat(r_new.transpose(1, 2) @ r_old)
    new_quats = quat_multiply(turn.to(quats.dtype), quats)
    return new_means, new_quats, scales * s[:, None].to(scales.dtype)
