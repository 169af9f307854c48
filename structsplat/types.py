"""Typed containers that cross module boundaries.

Every tensor follows ``docs/conventions.md``: OpenCV camera axes, world-to-camera extrinsics,
quaternions in w,x,y,z order, activated Gaussian parameters (linear scales, opacities in (0, 1),
linear RGB colours). Names say the parameterisation where it is not the activated one.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch


def homogeneous(extrinsics: torch.Tensor) -> torch.Tensor:
    """``[R | t]`` with the row ``[0, 0, 0, 1]`` below: [..., 3, 4] -> [..., 4, 4]."""
    bottom = torch.zeros_like(extrinsics[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([extrinsics, bottom], dim=-2)


@dataclass
class Gaussians:
    """A set of 3D Gaussians in world space.

    Args:
        means: world positions [N, 3]
        quats: unit rotations, w,x,y,z [N, 4]
        scales: linear standard deviations along the rotated axes [N, 3]
        opacities: activated opacities in (0, 1) [N]
        colors: linear RGB (direct colour, degree-0 only) [N, 3]
        sh_rest: optional higher-order SH coefficients, channel-major as in the INRIA PLY [N, K, 3]
    """

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor
    sh_rest: torch.Tensor | None = None

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        checks = {
            "means": (self.means, (n, 3)),
            "quats": (self.quats, (n, 4)),
            "scales": (self.scales, (n, 3)),
            "opacities": (self.opacities, (n,)),
            "colors": (self.colors, (n, 3)),
        }
        for name, (t, shape) in checks.items():
            if tuple(t.shape) != shape:
                raise ValueError(f"Gaussians.{name} has shape {tuple(t.shape)}, expected {shape}")
        if self.sh_rest is not None and (self.sh_rest.ndim != 3 or self.sh_rest.shape[0] != n
                                         or self.sh_rest.shape[2] != 3):
            raise ValueError(f"Gaussians.sh_rest has shape {tuple(self.sh_rest.shape)}, expected [{n}, K, 3]")

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        """SH degree implied by ``sh_rest`` (0 when only the DC colour is present)."""
        if self.sh_rest is None or self.sh_rest.shape[1] == 0:
            return 0
        k = self.sh_rest.shape[1] + 1
        degree = int(round(k**0.5)) - 1
        if (degree + 1) ** 2 != k:
            raise ValueError(f"sh_rest holds {k - 1} coefficients per channel, not (d+1)^2 - 1 for any d")
        return degree

    def subset(self, index: torch.Tensor) -> Gaussians:
        """Gaussians selected by a boolean mask or an index tensor [N] or [M]."""
        return Gaussians(
            means=self.means[index],
            quats=self.quats[index],
            scales=self.scales[index],
            opacities=self.opacities[index],
            colors=self.colors[index],
            sh_rest=None if self.sh_rest is None else self.sh_rest[index],
        )

    def to(self, *args, **kwargs) -> Gaussians:
        """Move or cast every tensor, as ``torch.Tensor.to``."""
        return replace(
            self,
            means=self.means.to(*args, **kwargs),
            quats=self.quats.to(*args, **kwargs),
            scales=self.scales.to(*args, **kwargs),
            opacities=self.opacities.to(*args, **kwargs),
            colors=self.colors.to(*args, **kwargs),
            sh_rest=None if self.sh_rest is None else self.sh_rest.to(*args, **kwargs),
        )

    @staticmethod
    def cat(parts: list[Gaussians]) -> Gaussians:
        """Concatenate several sets (all with or all without ``sh_rest``)."""
        has_sh = {p.sh_rest is not None for p in parts}
        if len(has_sh) > 1:
            raise ValueError("cannot concatenate Gaussians with and without sh_rest")
        return Gaussians(
            means=torch.cat([p.means for p in parts]),
            quats=torch.cat([p.quats for p in parts]),
            scales=torch.cat([p.scales for p in parts]),
            opacities=torch.cat([p.opacities for p in parts]),
            colors=torch.cat([p.colors for p in parts]),
            sh_rest=torch.cat([p.sh_rest for p in parts]) if has_sh == {True} else None,
        )


@dataclass
class Cameras:
    """Pinhole cameras in OpenCV axes (x right, y down, z forward).

    Args:
        extrinsics: world-to-camera [R | t] [S, 3, 4]
        intrinsics: pixel intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] [S, 3, 3]
        width: image width in pixels, shared by all views
        height: image height in pixels, shared by all views
        names: one name per view (used for file names) [S]
        roles: "source" or "target" per view [S]
    """

    extrinsics: torch.Tensor
    intrinsics: torch.Tensor
    width: int
    height: int
    names: list[str] = field(default_factory=list)
    roles: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        s = self.extrinsics.shape[0]
        if tuple(self.extrinsics.shape[1:]) != (3, 4):
            raise ValueError(f"Cameras.extrinsics has shape {tuple(self.extrinsics.shape)}, expected [S, 3, 4]")
        if tuple(self.intrinsics.shape) != (s, 3, 3):
            raise ValueError(f"Cameras.intrinsics has shape {tuple(self.intrinsics.shape)}, expected [{s}, 3, 3]")
        if not self.names:
            self.names = [f"view_{i:03d}" for i in range(s)]
        if not self.roles:
            self.roles = ["source"] * s
        if len(self.names) != s or len(self.roles) != s:
            raise ValueError(f"Cameras has {s} views but {len(self.names)} names and {len(self.roles)} roles")
        bad = [r for r in self.roles if r not in ("source", "target")]
        if bad:
            raise ValueError(f"Cameras.roles must be 'source' or 'target', got {bad[0]!r}")

    def __len__(self) -> int:
        return int(self.extrinsics.shape[0])

    @property
    def w2c_4x4(self) -> torch.Tensor:
        """World-to-camera matrices [S, 4, 4]."""
        return homogeneous(self.extrinsics)

    @property
    def c2w_4x4(self) -> torch.Tensor:
        """Camera-to-world matrices [S, 4, 4] (OpenCV axes)."""
        r = self.extrinsics[:, :, :3]
        t = self.extrinsics[:, :, 3:]
        rt = r.transpose(1, 2)
        top = torch.cat([rt, -rt @ t], dim=2)
        bottom = torch.zeros_like(top[:, :1, :])
        bottom[:, 0, 3] = 1.0
        return torch.cat([top, bottom], dim=1)

    @property
    def centers(self) -> torch.Tensor:
        """Camera centres in world coordinates [S, 3]."""
        return self.c2w_4x4[:, :3, 3]

    def to(self, *args, **kwargs) -> Cameras:
        """Move or cast the matrices, as ``torch.Tensor.to`` (width, height, names and roles unchanged)."""
        return replace(self, extrinsics=self.extrinsics.to(*args, **kwargs),
                       intrinsics=self.intrinsics.to(*args, **kwargs), names=list(self.names),
                       roles=list(self.roles))

    def subset(self, index: list[int]) -> Cameras:
        """The views at the given positions, in that order."""
        idx = torch.as_tensor(index, dtype=torch.long)
        return Cameras(
            extrinsics=self.extrinsics[idx],
            intrinsics=self.intrinsics[idx],
            width=self.width,
            height=self.height,
            names=[self.names[i] for i in index],
            roles=[self.roles[i] for i in index],
        )
