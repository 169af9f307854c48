"""Procedural multi-view scenes with exact ground truth, rendered by ray casting on the fly.

A scene is a pure function of its seed: a **room** (the inside of a box, with furniture-like
boxes, cylinders and spheres along the walls) or an **open** scene (objects on a ground plane
under a sky dome). Every surface has its own texture (:mod:`structsplat.data.textures`) with
Lambertian lighting baked in (one directional light plus ambient; no shadows). The cameras follow
a realistic path over ``num_frames`` frames: walk forward, pan, or orbit, each with hand-held
jitter (smooth sinusoidal noise on position, direction and roll), a horizontal field of view of
45–85°, landscape or portrait, and square or anisotropic pixels (a 4:3 or 3:2 photo resized to
the model's 16:9-like size, as ``reconstruct`` resizes without cropping).

Rays are cast exactly (analytic intersections with planes, boxes, spheres and capped cylinders,
vectorised in numpy) through pixel centres ``(col + 0.5, row + 0.5)`` (the rasterizer's
convention, ``docs/conventions.md``); depth is the camera-space z of the first hit, so every
pixel has a finite depth (the sky dome is a sphere far away, its radius drawn per scene in 25–40 m;
``with_sky`` says which pixels see it and how near the nearest dome the generator draws would be,
since its depth is not one a camera could measure: the evaluation's AbsRel leaves those pixels out,
and training can supervise them with that bound alone, ``data.synthetic_sky_depth``). Textures are mipmapped by each
ray's footprint (``SyntheticConfig.mipmap``), so colours are what a camera would record, not
aliased texel noise. Cameras are OpenCV axes, world-to-camera, in metres of a world with y up.

Why hand-written: the point is an unbounded, seedable stream of exact images, depths and poses at
a few milliseconds a view with no stored dataset; mesh renderers (pyrender, Open3D, Blender) need a
GL context or far heavier installs and give nothing here that analytic primitives do not.

:class:`SyntheticScene` reads like a :class:`~structsplat.data.scenes.Scene` for training and
evaluation (``len``, ``name``, :meth:`SyntheticScene.views`), and :func:`write_scene_folder`
writes one as a scene folder with PNG frames, ``transforms.json`` and depth maps.
"""

from __future__ import annotations

import math
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from structsplat.data.raycast import Box, Cylinder, Layout, Plane, Sphere, cast
from structsplat.data.textures import make_texture
from structsplat.types import Cameras

__all__ = ["SPEC_PREFIX", "SyntheticConfig", "SyntheticScene", "parse_synthetic_spec", "synthetic_scenes", "write_scene_folder"]

SPEC_PREFIX = "synthetic:"


@dataclass(frozen=True)
class SyntheticConfig:
    """How scenes are drawn.

    Args:
        num_frames: frames on each camera path
        size: rendered (height, width) of a landscape frame; portrait frames are (width, height)
        portrait_prob: chance of a portrait path
        room_prob: chance of a room (else an open scene)
        texture_size: side of each texture in texels
        supersample: rays per pixel side (2: 4 rays a pixel, averaged; depth from the centre-most ray)
        mipmap: filter textures by each ray's footprint (trilinear mipmapping, as a GPU does), so far
            and grazing surfaces show their average colour, not aliased noise that changes with every
            sub-pixel move of the camera; False samples each texture at the hit point only
        look_jitter_deg: each frame's camera also turns by its own random yaw and pitch, uniform in
            ±this many degrees (roll a third of it), about its centre: image motion between two
            frames that their position on the path does not predict (0: the path alone). Drawn from
            a generator of its own, so the scene and its path are the same at any value.
    """

    num_frames: int = 24
    size: tuple[int, int] = (112, 196)
    portrait_prob: float = 0.2
    room_prob: float = 0.5
    texture_size: int = 256
    supersample: int = 1
    mipmap: bool = True
    look_jitter_deg: float = 0.0


# --- scene layout -------------------------------------------------------------------------------------

SKY_RADIUS = (25.0, 40.0)  # the sky dome's radius in metres, drawn per open scene
SKY_SPAN = SKY_RADIUS[1] / SKY_RADIUS[0]  # a sky pixel's depth lies in [its bound, SKY_SPAN · bound] (render)


def _rand_texture(rng: np.random.Generator, cfg: SyntheticConfig, textures: list, lit: list,
                  kind: str | None = None, shade: bool = True) -> int:
    textures.append(make_texture(rng, cfg.texture_size, kind))
    lit.append(shade)
    return len(textures) - 1


def _sky(rng: np.random.Generator, size: int) -> np.ndarray:
    """A sky: a vertical gradient from horizon to zenith with soft clouds [T, T, 3]."""
    v = np.linspace(0, 1, size, dtype=np.float32)[:, None, None]  # 0 = zenith (lat 0), 1 = nadir
    zenith = np.array([rng.uniform(0.15, 0.45), rng.uniform(0.35, 0.6), rng.uniform(0.7, 0.95)], np.float32)
    horizon = np.array([0.85, 0.88, 0.92], np.float32) * rng.uniform(0.85, 1.0)
    w = np.clip(1.0 - np.abs(v - 0.5) * 2.0, 0, 1) ** 0.6
    sky = zenith * (1 - w) + horizon * w
    clouds = make_texture(rng, size, "noise")[..., :1].mean(-1, keepdims=True)
    cover = rng.uniform(0.0, 0.6)
    mask = np.clip((clouds - (1 - cover)) * 4, 0, 1)
    return np.clip(sky * (1 - mask) + 0.95 * mask, 0, 1).astype(np.float32) * np.ones((1, size, 1), np.float32)


def _room(rng: np.random.Generator, cfg: SyntheticConfig) -> tuple[Layout, dict]:
    textures: list[np.ndarray] = []
    lit: list[bool] = []
    wx, wz, hy = rng.uniform(3.5, 8.0), rng.uniform(3.5, 8.0), rng.uniform(2.4, 3.6)
    floor = _rand_texture(rng, cfg, textures, lit)
    ceiling = _rand_texture(rng, cfg, textures, lit, kind=str(rng.choice(["noise", "gradient", "blocks"])))
    walls = [_rand_texture(rng, cfg, textures, lit) for _ in range(2)]
    wall_ids = [walls[int(rng.integers(2))] for _ in range(4)]
    faces = (wall_ids[0], wall_ids[1], floor, ceiling, wall_ids[2], wall_ids[3])
    prims: list = [Box(np.array([0, hy / 2, 0], np.float32), np.array([wx / 2, hy / 2, wz / 2], np.float32), 0.0,
                        faces, rng.uniform(0.3, 1.0), inside=True)]
    # furniture along the walls: boxes mostly, some cylinders and spheres on top or beside
    margin = 1.1
    for _ in range(int(rng.integers(3, 9))):
        tex = _rand_texture(rng, cfg, textures, lit)
        side = int(rng.integers(4))
        depth = rng.uniform(0.3, 0.8)
        along = rng.uniform(-0.5, 0.5)
        if side < 2:
            x = (wx / 2 - depth / 2 - 0.02) * (1 if side else -1)
            z = along * (wz - 1.2)
        else:
            z = (wz / 2 - depth / 2 - 0.02) * (1 if side == 3 else -1)
            x = along * (wx - 1.2)
        kind = rng.random()
        if kind < 0.65:
            h = rng.uniform(0.4, 2.0)
            width = rng.uniform(0.5, 1.6)
            half = np.array([depth / 2, h / 2, width / 2] if side < 2 else [width / 2, h / 2, depth / 2], np.float32)
            prims.append(Box(np.array([x, h / 2, z], np.float32), half, rng.uniform(-0.15, 0.15), (tex,),
                              rng.uniform(0.5, 2.0)))
        elif kind < 0.85:
            r = depth / 2
            prims.append(Cylinder(np.array([x, 0, z], np.float32), r, rng.uniform(0.4, 1.6), tex,
                                   rng.uniform(0.5, 2.0)))
        else:
            r = depth / 2
            prims.append(Sphere(np.array([x, r, z], np.float32), r, tex, rng.uniform(0.5, 2.0)))
    light = np.array([rng.uniform(-0.5, 0.5), 1.0, rng.uniform(-0.5, 0.5)], np.float32)
    layout = Layout("room", prims, textures, light / np.linalg.norm(light), rng.uniform(0.35, 0.6), lit)
    # the camera region: the free middle of the room
    region = {"half_x": max(0.2, wx / 2 - margin), "half_z": max(0.2, wz / 2 - margin), "height": (1.0, min(1.9, hy - 0.5)),
              "center": np.zeros(3, np.float32)}
    return layout, region


def _open(rng: np.random.Generator, cfg: SyntheticConfig) -> tuple[Layout, dict]:
    textures: list[np.ndarray] = []
    lit: list[bool] = []
    ground = _rand_texture(rng, cfg, textures, lit)
    prims: list = [Plane(0.0, ground, rng.uniform(0.2, 0.8))]
    textures.append(_sky(rng, cfg.texture_size))
    lit.append(False)
    prims.append(Sphere(np.zeros(3, np.float32), rng.uniform(*SKY_RADIUS), len(textures) - 1, 0.02, inside=True))
    spread = rng.uniform(1.5, 3.0)
    for _ in range(int(rng.integers(3, 9))):
        tex = _rand_texture(rng, cfg, textures, lit)
        x, z = rng.uniform(-spread, spread, 2)
        kind = rng.random()
        scale = rng.uniform(0.5, 2.0)
        if kind < 0.45:
            half = rng.uniform(0.2, 0.9, 3).astype(np.float32)
            prims.append(Box(np.array([x, half[1], z], np.float32), half, rng.uniform(0, np.pi), (tex,), scale))
        elif kind < 0.75:
            r = rng.uniform(0.2, 0.8)
            prims.append(Sphere(np.array([x, r + rng.uniform(0, 0.5) * (rng.random() < 0.2), z], np.float32), r,
                                 tex, scale))
        elif kind < 0.92:
            prims.append(Cylinder(np.array([x, 0, z], np.float32), rng.uniform(0.15, 0.6), rng.uniform(0.4, 2.5),
                                   tex, scale))
        else:  # a standing panel (a thin box): a sign, a wall piece
            half = np.array([rng.uniform(0.4, 1.2), rng.uniform(0.4, 1.0), 0.03], np.float32)
            prims.append(Box(np.array([x, half[1], z], np.float32), half, rng.uniform(0, np.pi), (tex,), scale))
    light = np.array([rng.uniform(-1, 1), rng.uniform(0.6, 1.5), rng.uniform(-1, 1)], np.float32)
    layout = Layout("open", prims, textures, light / np.linalg.norm(light), rng.uniform(0.3, 0.55), lit)
    region = {"radius": (spread + 2.2, spread + 6.0), "height": (0.4, 2.8), "center": np.array([0, 0.6, 0], np.float32)}
    return layout, region


# --- cameras --------------------------------------------------------------------------------------------


def _look_rotation(forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World-to-camera rotation (rows: right, down, forward) of a camera looking along ``forward``."""
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, np.array([0.0, 1.0, 0.0]))
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, f])


def _jitter(rng: np.random.Generator, n: int, amp: float, dims: int) -> np.ndarray:
    """Smooth hand-held noise: a few sinusoids with random frequencies and phases [n, dims]."""
    t = np.arange(n, dtype=np.float64)[:, None]
    out = np.zeros((n, dims))
    for _ in range(3):
        freq = rng.uniform(0.05, 0.4, dims)
        out += np.sin(2 * np.pi * freq * t + rng.uniform(0, 2 * np.pi, dims)) * rng.uniform(0.3, 1.0, dims)
    return out * amp / 3.0


def _look_jitter(seed: int, n: int, degrees: float) -> np.ndarray:
    """Independent camera-frame turns of n frames (yaw, pitch uniform in ±degrees, roll ±degrees/3) [n, 3, 3]."""
    rng = np.random.default_rng(zlib.crc32(f"structsplat-synthetic-look:{seed}".encode()))
    yaw, pitch, roll = (np.radians(rng.uniform(-1, 1, n) * degrees * f) for f in (1.0, 1.0, 1 / 3))
    out = np.zeros((n, 3, 3))
    for i in range(n):
        cy, sy, cp, sp, cr, sr = (math.cos(yaw[i]), math.sin(yaw[i]), math.cos(pitch[i]), math.sin(pitch[i]),
                                  math.cos(roll[i]), math.sin(roll[i]))
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])  # about the camera's y (down) axis
        rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])  # about its x (right) axis
        rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])  # about its optical axis
        out[i] = rz @ rx @ ry
    return out


def _path(rng: np.random.Generator, layout: Layout, region: dict, n: int) -> tuple[np.ndarray, np.ndarray, str]:
    """Camera centres [n, 3] and world-to-camera rotations [n, 3, 3] along a path, and its kind."""
    kind = str(rng.choice(["walk", "pan", "orbit"], p=[0.35, 0.25, 0.4]))
    centers, forwards = np.zeros((n, 3)), np.zeros((n, 3))
    s = np.arange(n, dtype=np.float64)
    if layout.kind == "room":
        hx, hz = region["half_x"], region["half_z"]
        h = rng.uniform(*region["height"])
        if kind == "walk":
            yaw0 = rng.uniform(0, 2 * np.pi)
            direction = np.array([math.sin(yaw0), 0, math.cos(yaw0)])
            start = np.array([-direction[0] * hx * 0.8, h, -direction[2] * hz * 0.8])
            length = min(2 * hx, 2 * hz) * rng.uniform(0.3, 0.8)
            step = length / max(n - 1, 1)
            yaw = yaw0 + rng.uniform(-0.02, 0.02) * s
            centers = start + direction * step * s[:, None]
            forwards = np.stack([np.sin(yaw), np.full(n, rng.uniform(-0.25, 0.1)), np.cos(yaw)], 1)
        elif kind == "pan":
            c = np.array([rng.uniform(-hx, hx) * 0.5, h, rng.uniform(-hz, hz) * 0.5])
            yaw = rng.uniform(0, 2 * np.pi) + rng.choice([-1, 1]) * rng.uniform(0.04, 0.09) * s
            centers = np.repeat(c[None], n, 0)
            forwards = np.stack([np.sin(yaw), np.full(n, rng.uniform(-0.3, 0.1)), np.cos(yaw)], 1)
        else:  # an arc around a point of interest, looking at it
            target = np.array([rng.uniform(-hx, hx), rng.uniform(0.3, 1.2), rng.uniform(-hz, hz)]) * np.array([1.3, 1, 1.3])
            radius = rng.uniform(1.0, 2.2)
            a = rng.uniform(0, 2 * np.pi) + rng.choice([-1, 1]) * rng.uniform(0.04, 0.09) * s
            centers = np.stack([target[0] + radius * np.sin(a), np.full(n, h), target[2] + radius * np.cos(a)], 1)
            centers[:, 0] = np.clip(centers[:, 0], -hx, hx)
            centers[:, 2] = np.clip(centers[:, 2], -hz, hz)
            forwards = target - centers
    else:
        r_lo, r_hi = region["radius"]
        center = region["center"]
        h = rng.uniform(*region["height"])
        if kind == "orbit":
            radius = rng.uniform(r_lo, r_hi)
            a = rng.uniform(0, 2 * np.pi) + rng.choice([-1, 1]) * rng.uniform(0.04, 0.10) * s
            centers = np.stack([radius * np.sin(a), np.full(n, h), radius * np.cos(a)], 1)
            forwards = center + rng.uniform(-0.3, 0.3, 3) - centers
        elif kind == "walk":
            a = rng.uniform(0, 2 * np.pi)
            start = np.array([r_hi * math.sin(a), h, r_hi * math.cos(a)])
            direction = center - start
            direction[1] = 0
            direction /= np.linalg.norm(direction)
            yaw_off = rng.uniform(-0.4, 0.4)
            c, sn = math.cos(yaw_off), math.sin(yaw_off)
            direction = np.array([c * direction[0] + sn * direction[2], 0, -sn * direction[0] + c * direction[2]])
            step = (r_hi - r_lo) * rng.uniform(0.4, 1.0) / max(n - 1, 1)
            centers = start + direction * step * s[:, None]
            look = direction.copy()
            look[1] = rng.uniform(-0.35, 0.0)
            forwards = np.repeat(look[None], n, 0)
        else:
            radius = rng.uniform(r_lo, r_hi)
            a = rng.uniform(0, 2 * np.pi)
            c = np.array([radius * math.sin(a), h, radius * math.cos(a)])
            to_center = center - c
            yaw0 = math.atan2(to_center[0], to_center[2]) + rng.uniform(-0.5, 0.5)
            yaw = yaw0 + rng.choice([-1, 1]) * rng.uniform(0.04, 0.08) * s
            centers = np.repeat(c[None], n, 0)
            forwards = np.stack([np.sin(yaw), np.full(n, rng.uniform(-0.35, 0.0)), np.cos(yaw)], 1)
    amp_pos, amp_rot = rng.uniform(0.005, 0.03), rng.uniform(0.002, 0.015)
    centers = centers + _jitter(rng, n, amp_pos, 3)
    forwards = forwards / np.linalg.norm(forwards, axis=1, keepdims=True) + _jitter(rng, n, amp_rot * 2, 3)
    rolls = _jitter(rng, n, amp_rot, 1)[:, 0] + rng.uniform(-0.05, 0.05)
    rots = np.stack([_look_rotation(f, r) for f, r in zip(forwards, rolls, strict=True)])
    return centers, rots, kind


class SyntheticScene:
    """One procedural scene, deterministic from its seed.

    Args:
        seed: the scene's seed
        config: generator settings
    """

    def __init__(self, seed: int, config: SyntheticConfig | None = None) -> None:
        self.seed = int(seed)
        self.config = config or SyntheticConfig()
        rng = np.random.default_rng(zlib.crc32(f"structsplat-synthetic:{self.seed}".encode()))
        cfg = self.config
        self.layout, region = (_room if rng.random() < cfg.room_prob else _open)(rng, cfg)
        n = cfg.num_frames
        centers, rots, self.path_kind = _path(rng, self.layout, region, n)
        if cfg.look_jitter_deg > 0:
            rots = _look_jitter(self.seed, n, cfg.look_jitter_deg) @ rots
        self.portrait = bool(rng.random() < cfg.portrait_prob)
        h, w = cfg.size if not self.portrait else (cfg.size[1], cfg.size[0])
        # the photo's own aspect, resized (never cropped) to this frame size: fx / fy = (w / h) / photo_aspect
        photo_aspect = float(rng.choice([w / h, 16 / 9, 3 / 2, 4 / 3])) if not self.portrait else \
            float(rng.choice([w / h, 9 / 16, 2 / 3, 3 / 4]))
        fov_x = math.radians(rng.uniform(45.0, 85.0)) if not self.portrait else math.radians(rng.uniform(35.0, 65.0))
        fx = w / 2 / math.tan(fov_x / 2)
        fy = fx * photo_aspect / (w / h)
        k = np.array([[fx, 0, w / 2], [0, fy, h / 2], [0, 0, 1]], np.float64)
        ext = np.concatenate([rots, -np.einsum("nij,nj->ni", rots, centers)[:, :, None]], axis=2)
        self.cameras = Cameras(extrinsics=torch.from_numpy(ext).float(),
                               intrinsics=torch.from_numpy(np.repeat(k[None], n, 0)).float(), width=w, height=h,
                               names=[f"frame_{i:05d}" for i in range(n)])
        self.name = f"synthetic_{self.seed:08d}"
        self.notes: list[str] = []

    def __len__(self) -> int:
        return self.config.num_frames

    @property
    def names(self) -> list[str]:
        return list(self.cameras.names)

    def render(self, index: int, *, with_sky: bool = False):
        """Frame ``index``: RGB in [0, 1] [H, W, 3] float32 and camera-space depth [H, W] float32, and
        with ``with_sky`` the sky's bound [H, W] float32: where a pixel sees the sky dome, the depth at
        which its ray would meet the nearest dome the generator draws (radius ``SKY_RADIUS[0]``), else 0.
        The dome's own radius is drawn per scene and cannot be seen in the image, so its depth is not
        one a camera could measure; that bound is all the image says."""
        cam = self.cameras
        h, w, ss = cam.height, cam.width, self.config.supersample
        k = cam.intrinsics[index].double().numpy()
        ext = cam.extrinsics[index].double().numpy()
        rot, t = ext[:, :3], ext[:, 3]
        offsets = (np.arange(ss) + 0.5) / ss
        cols = (np.arange(w)[:, None] + offsets[None]).reshape(-1)
        rows = (np.arange(h)[:, None] + offsets[None]).reshape(-1)
        u, v = np.meshgrid(cols, rows)
        rays_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        norm = np.linalg.norm(rays_cam, axis=1)
        dirs = (rays_cam / norm[:, None]) @ rot  # camera -> world: R^T d, written as d @ R
        origin = -rot.T @ t
        # a pixel's angular side along each ray: 1 / f at the centre, shrinking off-axis with the ray's length
        angle = 1.0 / (math.sqrt(k[0, 0] * k[1, 1]) * ss * norm) if self.config.mipmap else None
        color, dist, sky = cast(self.layout, origin, dirs.astype(np.float32), angle)
        depth = (dist / norm).reshape(h * ss, w * ss)
        color = color.reshape(h * ss, w * ss, 3)
        if ss > 1:
            color = color.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
            depth = depth.reshape(h, ss, w, ss)[:, ss // 2, :, ss // 2]
        if not with_sky:
            return color.astype(np.float32), depth.astype(np.float32)
        near = np.zeros(len(dirs), np.float64)
        domes = [p for p in self.layout.prims if isinstance(p, Sphere) and p.inside]
        if domes:  # the far root of |origin + t·dir − centre| = SKY_RADIUS[0], as a z depth
            oc = origin - domes[0].center.astype(np.float64)
            b = dirs @ oc
            t_near = -b + np.sqrt(np.maximum(b * b - (oc @ oc - SKY_RADIUS[0] ** 2), 0.0))
            near = np.where(sky, np.maximum(t_near / norm, 1e-3), 0.0)
        near = near.reshape(h * ss, w * ss)[ss // 2::ss, ss // 2::ss]  # the ray the depth came from
        return color.astype(np.float32), depth.astype(np.float32), near.astype(np.float32)

    def views(self, sample, size: tuple[int, int] | None = None, *, rebase: bool = True, with_sky: bool = False):
        """Render the frames of a view sample as :class:`~structsplat.data.sampling.Views`, with depths.

        The frames are rendered at the scene's size; a portrait scene is transposed to landscape
        with its cameras mirrored, exactly as :func:`structsplat.data.sampling.load_scene_views` does for
        real portrait sets. ``size`` must then equal the landscape size (no resampling).

        Args:
            sample: a :class:`~structsplat.data.sampling.ViewSample` or frame indices [S]
            size: the model (height, width) (checked), or None
            rebase: express poses in the first view's camera frame
            with_sky: also return the sky's bound (:meth:`render`; > 0 where a pixel sees the sky)

        Returns:
            (views, depth [S, H, W]) at the landscape size, with ``with_sky`` also the sky's bound [S, H, W].
        """
        from structsplat.data.sampling import Views, ViewSample, rebase_on_first, transpose_cameras
        from structsplat.inputs.preprocess import Preprocessed

        sample = sample if isinstance(sample, ViewSample) else ViewSample(tuple(int(i) for i in sample))
        idx = sample.indices
        if max(idx) >= len(self):
            raise IndexError(f"frame {max(idx)} is out of range: scene {self.name!r} has {len(self)} frames")
        land = tuple(self.config.size)
        if size is not None and tuple(size) != land:
            raise ValueError(f"synthetic scenes render at {land[0]}x{land[1]}; asked for {size[0]}x{size[1]} "
                             "(set the synthetic size to the model size)")
        rendered = [self.render(i, with_sky=True) for i in idx]
        images = torch.from_numpy(np.stack([c for c, _, _ in rendered])).permute(0, 3, 1, 2)
        depth = torch.from_numpy(np.stack([d for _, d, _ in rendered]))
        sky_near = torch.from_numpy(np.stack([m for _, _, m in rendered]))
        k = self.cameras.intrinsics[idx].double()
        ext = self.cameras.extrinsics[idx].double()
        if self.portrait:
            images, depth, sky_near = images.transpose(-1, -2), depth.transpose(-1, -2), sky_near.transpose(-1, -2)
            k, ext = transpose_cameras(k, ext)
        if rebase:
            ext = rebase_on_first(ext)
        h, w = land
        cams = Cameras(extrinsics=ext.float(), intrinsics=k.float(), width=w, height=h,
                       names=[self.cameras.names[i] for i in idx], roles=sample.roles)
        pre = Preprocessed(images=images.contiguous(), original_sizes=[(self.cameras.height, self.cameras.width)] * len(idx),
                           transposed=self.portrait, size=(h, w), notes=[])
        views = Views(images=images.contiguous(), cameras=cams, indices=idx, preprocessed=pre, rebased=rebase)
        if with_sky:
            return views, depth.contiguous(), sky_near.contiguous()
        return views, depth.contiguous()


def parse_synthetic_spec(spec: str) -> tuple[int, int]:
    """``synthetic:FIRST-LAST`` (inclusive seed range) or ``synthetic:FIRST+COUNT`` -> (first, count)."""
    body = spec[len(SPEC_PREFIX):] if spec.startswith(SPEC_PREFIX) else spec
    try:
        if "+" in body:
            first, count = (int(x) for x in body.split("+", 1))
        else:
            first, last = (int(x) for x in body.split("-", 1))
            count = last - first + 1
    except ValueError:
        raise ValueError(f"synthetic data spec {spec!r} is not 'synthetic:FIRST-LAST' or 'synthetic:FIRST+COUNT'") \
            from None
    if first < 0 or count < 1:
        raise ValueError(f"synthetic data spec {spec!r}: seeds must be >= 0 and the range non-empty")
    return first, count


class synthetic_scenes:  # noqa: N801 - reads as a function returning a lazy sequence
    """A lazy sequence of :class:`SyntheticScene` over a seed range (a scene is built when indexed).

    Args:
        first: first seed
        count: number of scenes
        config: generator settings
    """

    def __init__(self, first: int, count: int, config: SyntheticConfig | None = None) -> None:
        self.first, self.count, self.config = first, count, config or SyntheticConfig()

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> SyntheticScene:
        if not 0 <= i < self.count:
            raise IndexError(i)
        return SyntheticScene(self.first + i, self.config)


def write_scene_folder(scene: SyntheticScene, folder: str | os.PathLike[str]) -> Path:
    """Write a scene as a folder: ``images/frame_NNNNN.png``, ``depth/frame_NNNNN.npy`` and
    nerfstudio ``transforms.json`` (OpenGL camera-to-world, per-frame intrinsics).

    Args:
        scene: the scene
        folder: output folder (created; files in it are replaced)

    Returns:
        The folder.
    """
    from structsplat.runtime.atomic import write_json_atomic

    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(exist_ok=True)
    cams = scene.cameras
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV -> OpenGL camera axes
    frames = []
    for i, name in enumerate(cams.names):
        color, depth = scene.render(i)
        bgr = cv2.cvtColor((np.clip(color, 0, 1) * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(folder / "images" / f"{name}.png"), bgr)
        np.save(folder / "depth" / f"{name}.npy", depth)
        c2w = cams.c2w_4x4[i].double().numpy() @ flip
        k = cams.intrinsics[i].double().numpy()
        frames.append({"file_path": f"images/{name}.png", "depth_file_path": f"depth/{name}.npy",
                       "transform_matrix": c2w.tolist(), "fl_x": k[0, 0], "fl_y": k[1, 1], "cx": k[0, 2],
                       "cy": k[1, 2], "w": cams.width, "h": cams.height})
    write_json_atomic(folder / "transforms.json", {
        "camera_model": "OPENCV", "frames": frames,
        "structsplat_synthetic": {"seed": scene.seed, "kind": scene.layout.kind, "path": scene.path_kind}})
    return folder
