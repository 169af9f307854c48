"""Target cameras solved from matches against the solved sources, and from each other.

The second half of the camera solve of :mod:`structsplat.geometry.matched_cameras` (which has the
settings, :class:`~structsplat.geometry.matched_cameras.MatchConfig`, and the PnP it shares): each
target is placed by PnP against the sources' points (SIFT, then ASIFT keypoints), each from the
source's depth or, where two placed sources see it with enough parallax, from their triangulation
(:func:`_triangulated`); a target no source places is turned from a placed target it overlaps
(:func:`_chain_targets`). The Gaussians never depend on a target's pixels: the sources are solved
before and without them (the paper's leakage-free split).

Pixel conventions: source keypoints at the integer (the depth's back-projection), target keypoints
at +0.5 (the rasterizer that uses these cameras has its pixel centres there).
"""

from __future__ import annotations

import numpy as np
import torch

from .features import Features, detect, match
from .matched_cameras import (
    MatchConfig,
    SolvedCameras,
    _affine_features,
    _best_over_focal,
    _np,
    _scaled,
    _score,
    _unproject,
)
from .two_view import relative_turn, sample_depth, triangulate

__all__ = ["solve_target_cameras"]


def solve_target_cameras(images: torch.Tensor, sources: SolvedCameras, source_depths: torch.Tensor,
                         extrinsics: torch.Tensor, intrinsics: torch.Tensor,
                         config: MatchConfig | None = None, match_images: torch.Tensor | None = None,
                         source_images: torch.Tensor | None = None) -> SolvedCameras:
    """Solve each target view's camera against the solved sources alone (leakage-free).

    Candidates are the points of each solved source alone and of all of them together; the pose with
    the best inlier count and share wins (a wrongly placed source then cannot drag a target along).
    A source keypoint's point is the one two placed sources triangulate where they can
    (:func:`_triangulated`), else its depth's.
    A target SIFT does not place is tried again with ASIFT keypoints (``config.affine_tilt``), for
    which the sources' own are needed: those of their solve, else detected on ``source_images``.

    Args:
        images: target RGB in [0, 1] [T, 3, H, W]
        sources: :func:`solve_source_cameras`' result for the sources [S]
        source_depths: the model's source depths [S, H, W]
        extrinsics: the network's target cameras in the sources' frame (the fallback) [T, 3, 4]
        intrinsics: the network's target intrinsics [T, 3, 3]
        config: settings
        match_images: the targets at an integer multiple of the model size, to detect keypoints on (as
            for the sources), or None [T, 3, f·H, f·W]
        source_images: the sources as the sources' solve detected on (its ``match_images``, else its
            images), for the ASIFT fallback; None: no fallback unless that solve detected ASIFT
            keypoints itself [S, 3, f·H, f·W]

    Returns:
        The target cameras (``depth_scale`` all 1).
    """
    config = config or MatchConfig()
    src_ext = [_np(e) for e in sources.extrinsics]
    src_k = [_np(kk) for kk in sources.intrinsics]
    src_d = [_np(source_depths[i]) * float(sources.depth_scale[i]) for i in range(len(src_ext))]
    placed = [i for i, ok in enumerate(sources.solved) if ok]
    t = images.shape[0]
    ext = [_np(extrinsics[i]) for i in range(t)]
    k = [_np(intrinsics[i]) for i in range(t)]
    solved, inliers, factor, keypoints = [False] * t, [0] * t, [1.0] * t, ["sift"] * t
    detail_scale = 1.0 if match_images is None else match_images.shape[-1] / images.shape[-1]
    detail = images if match_images is None else match_images

    def place(v: int, feats: Features, src_feats: list[Features], distinct_px: float,
              tri: list[np.ndarray | None]) -> bool:
        sets = []
        for r in placed:
            m = match(src_feats[r], feats, ratio=config.ratio, distinct_px=distinct_px)
            if len(m) == 0:
                continue
            p = src_feats[r].points[m[:, 0]]
            world = _unproject(p, sample_depth(src_d[r], p), src_k[r], src_ext[r])
            if tri[r] is not None:
                known = tri[r][m[:, 0]]
                have = np.isfinite(known[:, 0])
                world[have] = known[have]
            sets.append((world, feats.points[m[:, 1]] + 0.5))
        if len(sets) > 1:
            sets.append((np.concatenate([w for w, _ in sets]), np.concatenate([p for _, p in sets])))
        best = None
        for world, pixels in sets:
            found = _best_over_focal(lambda c, w=world: w, pixels, k[v], config.grid(), config)
            if found is not None and (best is None or _score(found[0], len(world)) > best[0]):
                best = (_score(found[0], len(world)), found[0], found[1])
        if best is None:
            return False
        _, pose, c = best
        ext[v] = np.concatenate([pose.rot, pose.trans[:, None]], axis=1)
        k[v] = _scaled(k[v], c)
        solved[v], inliers[v], factor[v] = True, int(pose.inliers.sum()), c
        return True

    sift = [detect(detail[v], upsample=config.upsample, scale=detail_scale) for v in range(t)]
    tri = _triangulated(sources.features, src_ext, src_k, placed, 0.0, config)
    for v in range(t):
        place(v, sift[v], sources.features, 0.0, tri)
    method = ["pnp" if ok else "network" for ok in solved]
    left = [v for v in range(t) if not solved[v]]
    affine: dict[int, Features] = {}
    if config.affine_tilt > 1 and left and placed:
        src_affine = sources.affine_features
        if not src_affine and source_images is not None:
            src_affine = _affine_features(source_images, images.shape[-2:], config)
        if src_affine:
            affine.update(zip(left, _affine_features(detail[left], images.shape[-2:], config), strict=True))
            tri_affine = _triangulated(src_affine, src_ext, src_k, placed, 1.0, config)
            for v in left:
                if place(v, affine[v], src_affine, 1.0, tri_affine):
                    keypoints[v], method[v] = "asift", "pnp"
    if config.chain_min_inliers > 0 and not all(solved) and any(solved):
        _chain_targets(sift, affine, detail, images.shape[-2:], ext, k, solved, inliers, factor, method,
                       keypoints, config)
    return SolvedCameras(torch.tensor(np.stack(ext), dtype=extrinsics.dtype),
                         torch.tensor(np.stack(k), dtype=intrinsics.dtype),
                         torch.ones(t, dtype=extrinsics.dtype), solved, inliers, factor,
                         method=method, keypoints=keypoints)


def _triangulated(feats: list[Features], ext: list[np.ndarray], k: list[np.ndarray], placed: list[int],
                  distinct_px: float, config: MatchConfig) -> list[np.ndarray | None]:
    """Each source keypoint's world point as two placed sources triangulate it (NaN where they do not).

    The network's depth of a view is right in scale but often wrong in shape (a tilted wall, a room
    pressed flat), and a PnP through such points trades the error into the target's rotation: with the
    true depths (median-scaled) in place of the network's, the mean rotation error of the 32 targets of
    the 9 development scenes with the worst targets fell from 14.3° to 6.5°. Where two
    placed sources see a point with enough parallax (``config.target_parallax_deg``) their cameras fix
    it without any depth; the depth is used elsewhere. Source pairs are taken in order; a keypoint of
    several keeps its first.

    Args:
        feats: keypoints of each source [S]
        ext: world-to-camera of each source [S] of [3, 4]
        k: intrinsics of each source [S] of [3, 3]
        placed: the sources solved from matches (the others' cameras are the network's guesses)
        distinct_px: as for :func:`~structsplat.geometry.features.match`
        config: settings

    Returns:
        Per source, world points of its keypoints [N_s, 3] (NaN rows where not triangulated), or None
        where there is nothing to triangulate with.
    """
    out: list[np.ndarray | None] = [None] * len(ext)
    if config.target_parallax_deg <= 0 or len(placed) < 2:
        return out
    for r in placed:
        out[r] = np.full((len(feats[r]), 3), np.nan)
    for i, a in enumerate(placed):
        for b in placed[i + 1:]:
            m = match(feats[a], feats[b], ratio=config.ratio, distinct_px=distinct_px)
            world, ok = triangulate(feats[a].points[m[:, 0]], feats[b].points[m[:, 1]], k[a], k[b], ext[a], ext[b],
                                    config.reprojection_px, config.target_parallax_deg)
            for view, idx in ((a, m[:, 0]), (b, m[:, 1])):
                fresh = ok & np.isnan(out[view][idx, 0])
                out[view][idx[fresh]] = world[fresh]
    return out


def _chain_targets(sift: list[Features], affine: dict[int, Features], detail: torch.Tensor, size: tuple[int, int],
                   ext: list[np.ndarray], k: list[np.ndarray], solved: list[bool], inliers: list[int],
                   factor: list[float], method: list[str], keypoints: list[str], config: MatchConfig) -> None:
    """Turn each target that no source placed from a placed target it matches (in place, on the lists).

    The targets of a wide turn between two sources often see neither well enough for PnP, yet each
    overlaps its neighbour: its rotation is then the neighbour's times their relative turn
    (:func:`~structsplat.geometry.two_view.relative_turn`, SIFT keypoints first, then ASIFT), its focal length the neighbour's, and
    its centre the neighbour's (two views alone do not give the length of the move; the turn is
    what such views are about). The camera of a target depends on the pixels of other targets then,
    as in the paper's target stream (the sources and the targets through the aggregator together);
    the Gaussians never do. Repeated until no more targets are placed.

    Args:
        sift: each target's SIFT keypoints [T]
        affine: the ASIFT keypoints detected so far, by target (filled in as needed)
        detail: the targets as keypoints are detected on [T, 3, f·H, f·W]
        size: the model size (H, W)
        ext: world-to-camera of each target [T] of [3, 4]
        k: intrinsics of each target [T] of [3, 3]
        solved: whether each target is placed [T]
        inliers: inliers of each target's pose [T]
        factor: focal factor of each target [T]
        method: how each target was placed [T]
        keypoints: which keypoints placed it [T]
        config: settings
    """
    def asift(v: int) -> Features:
        if v not in affine:
            affine[v] = _affine_features(detail[v:v + 1], size, config)[0]
        return affine[v]

    progress = True
    while progress:
        progress = False
        for v in [v for v in range(len(ext)) if not solved[v]]:
            best = None
            for kind, feats_of, distinct_px in (("sift", sift.__getitem__, 0.0), ("asift", asift, 1.0)):
                if kind == "asift" and (config.affine_tilt <= 1 or best is not None):
                    break
                for u in [u for u in range(len(ext)) if solved[u]]:
                    m = match(feats_of(u), feats_of(v), ratio=config.ratio, distinct_px=distinct_px)
                    k_v = _scaled(k[v], float(k[u][0, 0] / k[v][0, 0]))
                    # target pixels: centres at +0.5, as the rasterizer that uses these cameras has them
                    found = relative_turn(feats_of(u).points[m[:, 0]] + 0.5, feats_of(v).points[m[:, 1]] + 0.5,
                                          k[u], k_v, config.reprojection_px, config.chain_min_inliers,
                                          config.chain_homography_share,
                                          config.chain_homography_spread) if len(m) else None
                    if found is not None and (best is None or found[1] > best[1]):
                        best = (found[0], found[1], u, kind, k_v)
            if best is None:
                continue
            rot, n_in, u, kind, k_v = best
            rot = rot @ ext[u][:, :3]
            centre = -ext[u][:, :3].T @ ext[u][:, 3]
            ext[v] = np.concatenate([rot, (-rot @ centre)[:, None]], axis=1)
            factor[v] *= float(k_v[0, 0] / k[v][0, 0])
            k[v] = k_v
            solved[v], inliers[v], method[v], keypoints[v] = True, n_in, "chained", kind
            progress = True
