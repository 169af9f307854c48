"""The frames refinement fits: every registered frame of the input, with its camera in the scene's world.

A reconstruction's world is its first registered view's camera, in the network's depth units
(:mod:`structsplat.cameras.place`). An SfM frame's camera comes into it with the same map the views'
cameras took: ``[R | t] → [R | t]·T_ref⁻¹`` with the translation times the scene's units per SfM unit,
where ``T_ref`` is the reference view's SfM camera. In the output orientation this holds for portrait
inputs too: the transposition to the model's landscape grid and back cancel (``P·(E·T⁻¹)·P`` mirrored
again by :func:`structsplat.models.postprocess.transpose_scene`).

Each frame is decoded at the refinement size (the scene's view size times ``scale``, so the frames
share the views' pixel grid up to that factor; the intrinsics are scaled per axis as the model's resize
does) and keeps the SfM points it observes, in its own camera, for the depth term of the loss. The
SfM points that no model view observes come along in the scene's world (``RefineFrames.seeds``).

Which frames are held back: :func:`split_frames` keeps ``val`` frames out of the fit, evenly among the
frames that are not model views (the model already saw those), so the state kept is the one that does
best on frames it never fitted.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from structsplat.inputs.frames import Frame, load_frames
from structsplat.types import homogeneous

__all__ = ["RefineFrames", "Similarity", "frames_from_sfm", "frames_from_views", "split_frames"]


@dataclass
class RefineFrames:
    """Images with cameras in a scene's world, each marked for fitting or for validation.

    Args:
        images: RGB in [0, 1] [F, 3, H, W]
        extrinsics: world-to-camera [R | t] [F, 3, 4]
        intrinsics: pixel intrinsics at the images' size [F, 3, 3]
        names: one name per frame [F]
        roles: "fit" or "val" per frame [F]
        points: per frame, the SfM points it observes as (pixel positions [K, 2], camera depths [K]),
            or None where there are none [F]
        views: per frame, whether it is one of the model's views [F]
        seeds: the SfM points that no model view observes, in the scene's world, with their colours in
            [0, 1] (``(positions [P, 3], colours [P, 3])``), or None: where the views' Gaussians have
            nothing, :class:`~.loop.RefineOptions` ``seed_points`` starts Gaussians from them
    """

    images: torch.Tensor
    extrinsics: torch.Tensor
    intrinsics: torch.Tensor
    names: list[str]
    roles: list[str]
    points: list[tuple[torch.Tensor, torch.Tensor] | None] = field(default_factory=list)
    views: list[bool] = field(default_factory=list)
    seeds: tuple[torch.Tensor, torch.Tensor] | None = None

    def __post_init__(self) -> None:
        f = self.images.shape[0]
        if self.images.ndim != 4 or self.images.shape[1] != 3:
            raise ValueError(f"RefineFrames.images has shape {tuple(self.images.shape)}, expected [F, 3, H, W]")
        if tuple(self.extrinsics.shape) != (f, 3, 4) or tuple(self.intrinsics.shape) != (f, 3, 3):
            raise ValueError(f"RefineFrames: extrinsics {tuple(self.extrinsics.shape)} / intrinsics "
                             f"{tuple(self.intrinsics.shape)}, expected [{f}, 3, 4] / [{f}, 3, 3]")
        if not self.points:
            self.points = [None] * f
        if not self.views:
            self.views = [False] * f
        if not (len(self.names) == len(self.roles) == len(self.points) == len(self.views) == f):
            raise ValueError(f"RefineFrames has {f} images but {len(self.names)} names, {len(self.roles)} roles")
        bad = [r for r in self.roles if r not in ("fit", "val")]
        if bad:
            raise ValueError(f"RefineFrames.roles must be 'fit' or 'val', got {bad[0]!r}")

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the images."""
        return int(self.images.shape[2]), int(self.images.shape[3])

    def indices(self, role: str) -> list[int]:
        """Positions of the frames with the given role."""
        return [i for i, r in enumerate(self.roles) if r == role]

    def w2c_4x4(self) -> torch.Tensor:
        """World-to-camera matrices [F, 4, 4]."""
        return homogeneous(self.extrinsics)


def split_frames(frames: RefineFrames, val: int) -> RefineFrames:
    """The same frames with ``val`` of them held back for validation (the module doc).

    Args:
        frames: the frames, all "fit" or already split
        val: how many to hold back; at most the frames that are not views, and never all fitting frames

    Returns:
        A copy with new roles.
    """
    pool = [i for i in range(len(frames)) if not frames.views[i]]
    val = max(0, min(val, len(pool), len(frames) - 1))
    roles = ["fit"] * len(frames)
    if val:
        # evenly inside the pool, away from its ends (the ends have one neighbour only)
        picks = np.round(np.linspace(0, len(pool) - 1, val + 2)[1:-1]).astype(int) if len(pool) > val else range(val)
        for k in sorted(set(int(p) for p in picks)):
            roles[pool[k]] = "val"
    return replace(frames, roles=roles)


def _resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    h, w = size
    if image.shape[:2] == (h, w):
        return image
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)


@dataclass
class Similarity:
    """The map ``x_scene = s·Q·x_sfm + d`` from SfM's world to a scene's.

    Args:
        scale: s
        rotation: Q [3, 3]
        offset: d [3]
    """

    scale: float
    rotation: np.ndarray
    offset: np.ndarray

    @staticmethod
    def from_reference(w2c: np.ndarray, units_per_sfm: float) -> Similarity:
        """The world of a scene placed on SfM: the reference view's camera, in scene units (module doc).

        Args:
            w2c: the reference view's SfM world-to-camera (in the scene's orientation) [4, 4]
            units_per_sfm: the scene's units per SfM unit
        """
        return Similarity(units_per_sfm, w2c[:3, :3].copy(), units_per_sfm * w2c[:3, 3])

    def points(self, x: np.ndarray) -> np.ndarray:
        """SfM-world points in the scene's world [P, 3] -> [P, 3]."""
        return self.scale * x @ self.rotation.T + self.offset

    def camera(self, w2c: np.ndarray) -> np.ndarray:
        """An SfM world-to-camera as the scene's: ``R' = R·Qᵀ``, ``t' = s·t − R·Qᵀ·d`` [4, 4] -> [4, 4]."""
        out = np.eye(4)
        out[:3, :3] = w2c[:3, :3] @ self.rotation.T
        out[:3, 3] = self.scale * w2c[:3, 3] - out[:3, :3] @ self.offset
        return out


def frames_from_sfm(sfm, sfm_frames: list[Frame], reference: int | Similarity, units_per_sfm: float,
                    size: tuple[int, int], *, transposed: bool = False, view_positions: list[int] | None = None,
                    max_frames: int | None = None, images: list[np.ndarray] | None = None) -> RefineFrames:
    """Every registered SfM frame as a refinement frame in the scene's world (the module doc).

    Args:
        sfm: the :class:`~structsplat.cameras.sfm.SfmResult` the scene was placed with
        sfm_frames: the frames it saw [F]
        reference: position in ``sfm`` of the view that defines the world, or the map from SfM's world to
            the scene's (a scene saved earlier, aligned on its views)
        units_per_sfm: the scene's units per SfM unit (the map's scale where a map is given)
        size: (height, width) of the refinement images, in the scene's orientation
        transposed: the scene is in the model's landscape grid of portrait frames (``eval``); False for a
            scene in the output orientation (``reconstruct``'s result)
        view_positions: positions in ``sfm`` of the model's views (marked as views)
        max_frames: the most frames kept (evenly among the registered ones; views always kept)
        images: the frames already decoded (float RGB [h, w, 3], as SfM saw them) [F], else decoded here

    Returns:
        The frames, all with role "fit" (see :func:`split_frames`).
    """
    from structsplat.cameras.place import model_space_cameras, observations_in_model

    if isinstance(reference, Similarity):
        world = reference
    elif not sfm.registered[reference]:
        raise ValueError("the reference view is not registered by SfM")
    registered = [i for i, r in enumerate(sfm.registered) if r]
    views = set(view_positions or []) & set(registered)
    if max_frames is not None and len(registered) > max_frames:
        others = [i for i in registered if i not in views]
        room = max(0, max_frames - len(views))
        keep = [others[int(k)] for k in np.round(np.linspace(0, len(others) - 1, room))] if room else []
        registered = sorted(set(keep) | views)
    ks, es = model_space_cameras(sfm, registered, size, transposed)
    if not isinstance(reference, Similarity):
        world = Similarity.from_reference(model_space_cameras(sfm, [reference], size, transposed)[1][0], units_per_sfm)
    swap = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 1.0]]) if transposed else np.eye(3)
    world_points = sfm.points @ swap.T
    if images is None:
        decoded = load_frames([sfm_frames[i] for i in registered], size=(size[1], size[0]) if transposed else size)
    else:
        decoded = [images[i] for i in registered]
    ims, exts, pts = [], [], []
    seen_by_views = np.zeros(len(world_points), dtype=bool)
    for i in views:
        seen_by_views[sfm.observations[i][0]] = True
    seeds = None
    if views and len(world_points) and not seen_by_views.all():
        rest = ~seen_by_views
        seeds = (torch.from_numpy(world.points(world_points[rest])).float(),
                 torch.from_numpy(np.asarray(sfm.colors)[rest] / 255.0).float())
    for k, i in enumerate(registered):
        e = world.camera(es[k])
        idx, uv = observations_in_model(sfm, i, size, transposed)
        z = (world_points[idx] @ es[k][:3, :3].T + es[k][:3, 3])[:, 2] * world.scale
        ok = z > 0
        pts.append((torch.from_numpy(uv[ok]).float(), torch.from_numpy(z[ok]).float()) if ok.any() else None)
        image = np.asarray(decoded[k], dtype=np.float32)
        if transposed:
            image = np.ascontiguousarray(image.transpose(1, 0, 2))
        ims.append(torch.from_numpy(np.ascontiguousarray(_resize(image, size))).permute(2, 0, 1).float())
        exts.append(torch.from_numpy(e[:3]).float())
    return RefineFrames(images=torch.stack(ims).clamp(0, 1), extrinsics=torch.stack(exts),
                        intrinsics=torch.from_numpy(ks).float(), names=[sfm_frames[i].name for i in registered],
                        roles=["fit"] * len(registered), points=pts, views=[i in views for i in registered],
                        seeds=seeds)


def frames_from_views(views: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor,
                      names: list[str], scale: float = 1.0) -> RefineFrames:
    """A reconstruction's own views as refinement frames (where no other frame has a camera).

    Args:
        views: the model's inputs in [0, 1] [S, 3, H, W]
        extrinsics: their cameras [S, 3, 4]
        intrinsics: their intrinsics at the views' size [S, 3, 3]
        names: view names [S]
        scale: size factor of the refinement images (the views are resized; intrinsics scaled with them)

    Returns:
        The views as frames, all "fit" and marked as views.
    """
    ims = views.float().cpu()
    k = intrinsics.float().cpu().clone()
    if scale != 1.0:
        h, w = ims.shape[-2:]
        size = (max(1, round(h * scale)), max(1, round(w * scale)))
        ims = torch.nn.functional.interpolate(ims, size=size, mode="bilinear", align_corners=False, antialias=True)
        k[:, 0] *= size[1] / w
        k[:, 1] *= size[0] / h
    return RefineFrames(images=ims.clamp(0, 1), extrinsics=extrinsics.float().cpu(), intrinsics=k, names=list(names),
                        roles=["fit"] * len(names), views=[True] * len(names))
