"""Which cameras a reconstruction uses: SfM's, the network's, or those solved from matches on its depths.

``cameras`` of :func:`structsplat.pipeline.reconstruct`, ``batch``, the CLI and
:func:`structsplat.train.evaluate.evaluate`:

- ``network``: the predicted cameras (the paper's method, unchanged);
- ``matched``: :mod:`structsplat.geometry.matched_cameras`: each view's pose, the shared focal
  length and each view's depth scale solved from SIFT matches and the predicted depths; the
  Gaussians are moved with them (each stays on its pixel's ray). Views that do not solve keep the
  network's camera;
- ``sfm``: structure from motion over the input's frames (:mod:`structsplat.cameras`);
- ``auto`` (the default): ``sfm`` where SfM registers the frames, ``network`` elsewhere, for every model.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from structsplat.geometry.matched_cameras import (
    MatchConfig,
    SolvedCameras,
    move_gaussians,
    solve_source_cameras,
)

__all__ = ["CAMERA_CHOICES", "MatchedScene", "choose_cameras", "matched_scene"]

CAMERA_CHOICES = ("auto", "sfm", "network", "matched")


def choose_cameras(requested: str, model_name: str, *, sfm: bool = False) -> tuple[str, str]:
    """Resolve ``auto`` and check the name.

    Args:
        requested: "auto", "sfm", "network", "matched", or a camera file (read into the SfM result)
        model_name: the loaded model's name (preset or path)
        sfm: whether structure from motion registered the views (:mod:`structsplat.cameras.prepare`)

    Returns:
        ``(mode, reason)``: "sfm", "known", "network" or "matched", and why, for the report.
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


@dataclass
class MatchedScene:
    """A prediction's Gaussians and cameras after the matched-camera solve.

    Args:
        means: world positions [N, 3]
        quats: world rotations, w,x,y,z [N, 4]
        scales: linear scales [N, 3]
        extrinsics: world-to-camera per view [S, 3, 4]
        intrinsics: pixel intrinsics per view [S, 3, 3]
        depth: each view's depth, scaled [S, H, W]
        solved: the solve (which views solved, inliers, focal factor, depth scales)
    """

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    extrinsics: torch.Tensor
    intrinsics: torch.Tensor
    depth: torch.Tensor
    solved: SolvedCameras


def matched_scene(pred, images: torch.Tensor, config: MatchConfig | None = None,
                  match_images: torch.Tensor | None = None) -> MatchedScene:
    """Solve the cameras of one prediction's views from matches and move its Gaussians with them.

    Args:
        pred: a :class:`~structsplat.models.structsplat.Prediction` of batch size 1 on S views
        images: the views the model saw, RGB in [0, 1] [S, 3, H, W]
        config: solve settings
        match_images: the views at an integer multiple of the model size, to match on, or None [S, 3, f·H, f·W]

    Returns:
        The moved Gaussians and the solved cameras.
    """
    depth = pred.depth[0].float().cpu()
    ext, k = pred.extrinsics[0].float().cpu(), pred.intrinsics[0].float().cpu()
    solved = solve_source_cameras(images.float().cpu(), depth, ext, k, config, match_images)
    s, n = images.shape[0], pred.means.shape[1]
    view = torch.arange(n, device=pred.means.device) // (n // s)  # the official order: view-major
    dev = pred.means.device
    means, quats, scales = move_gaussians(pred.means[0], pred.quats[0], pred.scales[0], view, ext.to(dev),
                                          solved.extrinsics.to(dev), solved.depth_scale.to(dev),
                                          torch.tensor(solved.focal_factor, device=dev))
    return MatchedScene(means, quats, scales, solved.extrinsics, solved.intrinsics,
                        depth * solved.depth_scale[:, None, None], solved)
