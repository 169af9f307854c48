"""Exact ray casting of the procedural scenes: analytic primitives, textures, baked Lambertian light.

Each primitive's ``intersect(o, d)`` takes rays in world space (origins [N, 3], unit directions
[N, 3]) and returns (t [N] with inf for a miss, normal [N, 3] facing the ray, uv [N, 2] in texture
repeats, texture id [N]); :func:`cast` keeps the nearest hit per ray and shades it. Everything is
vectorised numpy (see :mod:`structsplat.data.synthetic` for why this is hand-written).

Textures are filtered as a GPU filters them (:func:`mip_pyramid`, :func:`sample_texture_lod`): given
each ray's angular footprint, :func:`cast` picks the mip level whose texels match the pixel's
footprint on the surface and blends the two nearest levels (trilinear). A far or grazing surface
then shows its texture's average instead of aliased noise, as a camera's lens and sensor would, so
the same surface looks alike from views at different distances; point sampling (no footprint) is
kept for exactness tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Box", "Cylinder", "Layout", "Plane", "Sphere", "cast", "mip_pyramid", "sample_texture", "sample_texture_lod"]

_EPS = 1e-6
_INF = np.float32(np.inf)


@dataclass
class Box:
    center: np.ndarray
    half: np.ndarray
    yaw: float
    textures: tuple[int, ...]  # 1 (all faces) or 6 (-x, +x, -y, +y, -z, +z)
    texel_scale: float  # texture repeats per metre
    inside: bool = False  # a room: the rays start inside and hit the far walls

    def intersect(self, o: np.ndarray, d: np.ndarray):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rot = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]], np.float32)  # world -> local
        lo = (o - self.center) @ rot.T
        ld = d @ rot.T
        inv = 1.0 / np.where(np.abs(ld) < _EPS, _EPS, ld)
        t1 = (-self.half - lo) * inv
        t2 = (self.half - lo) * inv
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        near, far = tmin.max(axis=1), tmax.min(axis=1)
        if self.inside:
            t = np.where(far > _EPS, far, _INF)
            axis = tmax.argmin(axis=1)
        else:
            hit = (near <= far) & (near > _EPS)
            t = np.where(hit, near, _INF)
            axis = tmin.argmax(axis=1)
        n = len(o)
        p = lo + ld * np.where(np.isfinite(t), t, 0.0)[:, None]
        sign = np.sign(p[np.arange(n), axis])
        normal_l = np.zeros((n, 3), np.float32)
        normal_l[np.arange(n), axis] = -sign if self.inside else sign
        face = axis * 2 + (sign > 0)
        # uv: the two coordinates other than the face axis, in metres times the texel scale
        a = np.where(axis == 0, p[:, 2], p[:, 0])
        b = np.where(axis == 1, p[:, 2], p[:, 1])
        uv = np.stack([a, b], axis=1) * self.texel_scale
        tex = np.asarray(self.textures, np.int32)[face if len(self.textures) == 6 else np.zeros(n, np.int64)]
        return t, normal_l @ rot, uv, tex


@dataclass
class Sphere:
    center: np.ndarray
    radius: float
    texture: int
    texel_scale: float
    inside: bool = False  # the sky dome

    def intersect(self, o: np.ndarray, d: np.ndarray):
        oc = o - self.center
        b = (oc * d).sum(1)
        cterm = (oc * oc).sum(1) - self.radius ** 2
        disc = b * b - cterm
        root = np.sqrt(np.maximum(disc, 0.0))
        t = (-b + root) if self.inside else (-b - root)
        t = np.where((disc >= 0) & (t > _EPS), t, _INF)
        p = oc + d * np.where(np.isfinite(t), t, 0.0)[:, None]
        normal = p / self.radius
        if self.inside:
            normal = -normal
        lon = np.arctan2(p[:, 0], p[:, 2]) / (2 * np.pi) + 0.5
        lat = np.arccos(np.clip(p[:, 1] / self.radius, -1, 1)) / np.pi
        circ = 2 * np.pi * self.radius * self.texel_scale
        uv = np.stack([lon * max(1.0, round(circ)), lat * max(1.0, round(circ / 2))], axis=1)
        return t, normal, uv, np.full(len(o), self.texture, np.int32)


@dataclass
class Cylinder:
    base: np.ndarray  # centre of the bottom cap
    radius: float
    height: float
    texture: int
    texel_scale: float

    def intersect(self, o: np.ndarray, d: np.ndarray):
        lo = o - self.base
        a = d[:, 0] ** 2 + d[:, 2] ** 2
        b = lo[:, 0] * d[:, 0] + lo[:, 2] * d[:, 2]
        c = lo[:, 0] ** 2 + lo[:, 2] ** 2 - self.radius ** 2
        disc = b * b - a * c
        a_safe = np.where(a < _EPS, _EPS, a)
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a_safe
        y_side = lo[:, 1] + t_side * d[:, 1]
        side_ok = (disc >= 0) & (a > _EPS) & (t_side > _EPS) & (y_side >= 0) & (y_side <= self.height)
        t_side = np.where(side_ok, t_side, _INF)
        dy = np.where(np.abs(d[:, 1]) < _EPS, _EPS, d[:, 1])
        t_cap = np.full(len(o), _INF, np.float32)
        cap_up = np.zeros(len(o), bool)
        for y_cap, up in ((self.height, True), (0.0, False)):
            tc = (y_cap - lo[:, 1]) / dy
            pc = lo + d * tc[:, None]
            ok = (tc > _EPS) & (pc[:, 0] ** 2 + pc[:, 2] ** 2 <= self.radius ** 2) & (tc < t_cap)
            t_cap = np.where(ok, tc, t_cap)
            cap_up = np.where(ok, up, cap_up)
        use_cap = t_cap < t_side
        t = np.minimum(t_side, t_cap)
        p = lo + d * np.where(np.isfinite(t), t, 0.0)[:, None]
        normal = np.stack([p[:, 0], np.zeros_like(p[:, 0]), p[:, 2]], 1) / self.radius
        cap_n = np.zeros_like(normal)
        cap_n[:, 1] = np.where(cap_up, 1.0, -1.0)
        normal = np.where(use_cap[:, None], cap_n, normal)
        ang = (np.arctan2(p[:, 0], p[:, 2]) / (2 * np.pi) + 0.5) * max(1.0, round(2 * np.pi * self.radius
                                                                                  * self.texel_scale))
        uv_side = np.stack([ang, p[:, 1] * self.texel_scale], 1)
        uv = np.where(use_cap[:, None], np.stack([p[:, 0], p[:, 2]], 1) * self.texel_scale, uv_side)
        return t, normal, uv, np.full(len(o), self.texture, np.int32)


@dataclass
class Plane:
    height: float
    texture: int
    texel_scale: float

    def intersect(self, o: np.ndarray, d: np.ndarray):
        dy = np.where(np.abs(d[:, 1]) < _EPS, _EPS, d[:, 1])
        t = (self.height - o[:, 1]) / dy
        t = np.where(t > _EPS, t, _INF)
        p = o + d * np.where(np.isfinite(t), t, 0.0)[:, None]
        normal = np.zeros_like(o)
        normal[:, 1] = np.where(o[:, 1] > self.height, 1.0, -1.0)
        return t, normal, p[:, [0, 2]] * self.texel_scale, np.full(len(o), self.texture, np.int32)


@dataclass
class Layout:
    """A scene to cast rays into: primitives, their textures (``lit`` False: emissive, e.g. the sky)
    and one directional light with ambient."""

    kind: str
    prims: list
    textures: list[np.ndarray]
    light: np.ndarray
    ambient: float
    lit: list[bool] = field(default_factory=list)  # per texture: shaded (False: emissive sky)
    _mips: dict = field(default_factory=dict, repr=False, compare=False)

    def mips(self, k: int) -> list[np.ndarray]:
        """The mip pyramid of texture ``k`` (built on first use, then kept)."""
        if k not in self._mips:
            self._mips[k] = mip_pyramid(self.textures[k])
        return self._mips[k]


def sample_texture(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of texture repeats ``uv`` [N, 2] in ``tex`` [T, T, 3] -> [N, 3]."""
    size = tex.shape[0]
    x = uv[:, 0] * size - 0.5
    y = uv[:, 1] * size - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0 = x0.astype(np.int64) % size
    y0 = y0.astype(np.int64) % size
    x1, y1 = (x0 + 1) % size, (y0 + 1) % size
    top = tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx
    bottom = tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def mip_pyramid(tex: np.ndarray) -> list[np.ndarray]:
    """Mip levels of a square texture [T, T, 3]: level 0 is ``tex``, each next one the 2×2 box average of
    the previous (an odd side drops its last texel row and column), down to one texel."""
    levels = [np.ascontiguousarray(tex, dtype=np.float32)]
    while levels[-1].shape[0] > 1:
        t = levels[-1]
        n = t.shape[0] // 2
        t = t[:2 * n, :2 * n]
        levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    return levels


def sample_texture_lod(levels: list[np.ndarray], uv: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Trilinear lookup: bilinear in the two mip levels around ``lod`` [N] (0: full resolution), blended.

    Args:
        levels: :func:`mip_pyramid` of one texture
        uv: texture repeats [N, 2]
        lod: level of detail, log2 of texels per pixel footprint (clamped to the pyramid) [N]

    Returns:
        colours [N, 3]
    """
    lod = np.clip(lod, 0.0, len(levels) - 1)
    lo = np.floor(lod).astype(np.int64)
    frac = (lod - lo)[:, None].astype(np.float32)
    out = np.zeros((len(uv), 3), np.float32)
    for level in np.unique(lo):
        sel = lo == level
        c = sample_texture(levels[int(level)], uv[sel])
        if level + 1 < len(levels):
            c = c * (1 - frac[sel]) + sample_texture(levels[int(level) + 1], uv[sel]) * frac[sel]
        out[sel] = c
    return out


def cast(layout: Layout, origin: np.ndarray, dirs: np.ndarray,
         pixel_angle: np.ndarray | float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour [N, 3], ray length [N] and emissive hit [N] of rays from one origin [3] along unit ``dirs`` [N, 3].

    A ray's first hit is emissive where its texture is not lit (``Layout.lit``): the sky dome.

    Args:
        layout: the scene
        origin: the camera centre [3]
        dirs: unit ray directions [N, 3]
        pixel_angle: each ray's angular footprint in radians (a pixel's side seen from the camera),
            for mipmapped texture filtering; None samples textures at the hit point only [N] or scalar
    """
    n = len(dirs)
    o = np.broadcast_to(origin.astype(np.float32), (n, 3))
    best_t = np.full(n, _INF, np.float32)
    normal = np.zeros((n, 3), np.float32)
    uv = np.zeros((n, 2), np.float32)
    tex = np.zeros(n, np.int32)
    scale = np.ones(n, np.float32)
    for prim in layout.prims:
        t, nrm, puv, ptex = prim.intersect(o, dirs)
        closer = t < best_t
        best_t = np.where(closer, t, best_t)
        normal = np.where(closer[:, None], nrm, normal)
        uv = np.where(closer[:, None], puv, uv)
        tex = np.where(closer, ptex, tex)
        scale = np.where(closer, np.float32(prim.texel_scale), scale)
    if pixel_angle is not None:
        # the footprint's side on the surface: distance × angle, stretched by 1/cos of the incidence
        # along one axis; its geometric mean (the footprint's area) against the texel's side
        cos = np.clip(np.abs((normal * dirs).sum(1)), 0.02, 1.0)
        footprint = np.where(np.isfinite(best_t), best_t, 0.0) * pixel_angle / np.sqrt(cos)
    color = np.zeros((n, 3), np.float32)
    for k in np.unique(tex):
        sel = tex == k
        texture = layout.textures[int(k)]
        if pixel_angle is None:
            c = sample_texture(texture, uv[sel])
        else:
            texels = footprint[sel] * scale[sel] * texture.shape[0]
            c = sample_texture_lod(layout.mips(int(k)), uv[sel], np.log2(np.maximum(texels, 1.0)))
        if layout.lit[int(k)]:
            shade = layout.ambient + (1 - layout.ambient) * np.clip(normal[sel] @ layout.light, 0, None)
            c = c * shade[:, None]
        color[sel] = c
    emissive = ~np.asarray(layout.lit, bool)[tex]
    best_t = np.where(np.isfinite(best_t), best_t, 1e3)  # nothing escapes the room or the dome
    return np.clip(color, 0, 1), best_t, emissive
