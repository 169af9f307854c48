"""What refinement optimises: Gaussians in unconstrained form, their view-dependent colour, and pose deltas.

- **Gaussians**: means as they are, scales as logarithms, rotations as unnormalised quaternions,
  opacities as logits, colours as the linear RGB the scene stores (the SH DC term's colour,
  ``c = C₀·f_dc + ½``), higher SH bands in the INRIA layout (channel-major, ``sh_rest`` of
  :class:`~structsplat.types.Gaussians`). The colour seen from a camera centre ``o`` is
  ``c + Σₗₘ Yₗₘ(d)·f_lm`` with ``d`` the unit direction from ``o`` to the mean (degrees 1–3, the real
  SH basis and sign convention of the 3DGS reference renderer, so the PLY opens the same in viewers).
- **Pose deltas**: each frame's camera is ``exp(δ)·T``, a small rotation and translation in the camera's
  own axes. Refinement renders one frame at a time, so the delta is applied to the Gaussians instead
  of the camera (``T⁻¹·exp(δ)·T`` moves the means and turns the rotations): the rendering is the same
  and the gradient reaches ``δ`` through torch on every backend, including the ``cpu`` rasteriser,
  whose hand-written backward gives no camera gradients.
"""

from __future__ import annotations

import math

import torch

from structsplat.geometry.quaternions import quat_to_matrix
from structsplat.types import Gaussians

__all__ = ["GaussianParams", "apply_pose_delta", "axis_angle_to_quat", "sh_basis", "view_colors"]

# real SH basis constants, degrees 0-3 (the 3DGS reference renderer's values and signs)
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
       1.445305721320277, -0.5900435899266435)


def sh_basis(dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """The real SH basis without the DC term, for unit directions.

    Args:
        dirs: unit directions [N, 3]
        degree: 1, 2 or 3

    Returns:
        basis values [N, (degree+1)² − 1]
    """
    x, y, z = dirs.unbind(-1)
    out = [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [_C2[0] * xy, _C2[1] * yz, _C2[2] * (2 * zz - xx - yy), _C2[3] * xz, _C2[4] * (xx - yy)]
    if degree >= 3:
        out += [_C3[0] * y * (3 * xx - yy), _C3[1] * xy * z, _C3[2] * y * (4 * zz - xx - yy),
                _C3[3] * z * (2 * zz - 3 * xx - 3 * yy), _C3[4] * x * (4 * zz - xx - yy),
                _C3[5] * z * (xx - yy), _C3[6] * x * (xx - 3 * yy)]
    return torch.stack(out, dim=-1)


def view_colors(colors: torch.Tensor, sh_rest: torch.Tensor | None, means: torch.Tensor,
                center: torch.Tensor) -> torch.Tensor:
    """Colours seen from a camera centre (module doc).

    Args:
        colors: DC colours, linear RGB [N, 3]
        sh_rest: higher bands, channel-major [N, K, 3], or None
        means: world positions [N, 3]
        center: the camera centre [3]

    Returns:
        colours [N, 3]
    """
    if sh_rest is None or sh_rest.shape[1] == 0:
        return colors
    degree = int(round(math.sqrt(sh_rest.shape[1] + 1))) - 1
    d = means.detach() - center
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    basis = sh_basis(d, degree)
    return colors + torch.einsum("nk,nkc->nc", basis, sh_rest)


def axis_angle_to_quat(v: torch.Tensor) -> torch.Tensor:
    """w, x, y, z unit quaternion of a rotation vector, smooth at zero.

    Args:
        v: rotation vector, angle times unit axis [3]

    Returns:
        quaternion [4]
    """
    theta2 = (v * v).sum()
    theta = torch.sqrt(theta2 + 1e-24)
    half = 0.5 * theta
    # sin(θ/2)/θ by its series below 1e-4 rad, where the ratio loses accuracy
    k = torch.where(theta < 1e-4, 0.5 - theta2 / 48.0, torch.sin(half) / theta)
    return torch.cat([torch.cos(half)[None], v * k])


def apply_pose_delta(means: torch.Tensor, quats: torch.Tensor, w2c: torch.Tensor,
                     delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussians moved so that the camera ``w2c`` sees them as the camera ``exp(δ)·w2c`` sees the originals.

    Args:
        means: world positions [N, 3]
        quats: rotations, w,x,y,z [N, 4]
        w2c: the frame's world-to-camera matrix (no gradient) [4, 4]
        delta: rotation vector then translation, in the camera's axes [6]

    Returns:
        (means, quats) [N, 3], [N, 4]
    """
    r, t = w2c[:3, :3], w2c[:3, 3]
    q_d = axis_angle_to_quat(delta[:3])
    r_d = quat_to_matrix(q_d)
    # M = T⁻¹·D·T: x ↦ Rᵀ(R_d(R x + t) + t_d − t)
    rot = r.T @ r_d @ r
    shift = r.T @ (r_d @ t + delta[3:] - t)
    moved = means @ rot.T + shift
    # the rotation Rᵀ·R_d·R as a quaternion: q_Rᵀ ⊗ q_d ⊗ q_R, from q_d's axis turned into the world;
    # its product with every rotation is one 4×4 matrix (left multiplication), a matmul forward and back
    w, (x, y, z) = q_d[0], r.T @ q_d[1:]
    left = torch.stack([torch.stack([w, -x, -y, -z]), torch.stack([x, w, -z, y]),
                        torch.stack([y, z, w, -x]), torch.stack([z, -y, x, w])])
    return moved, quats @ left.T


class GaussianParams(torch.nn.Module):
    """The trainable form of a set of Gaussians (module doc).

    Args:
        gaussians: the starting Gaussians [N]
        sh_degree: SH degree to optimise (0: the DC colour only; existing higher bands are kept and
            extended or cut to this degree)
    """

    def __init__(self, gaussians: Gaussians, sh_degree: int = 0) -> None:
        super().__init__()
        if not 0 <= sh_degree <= 3:
            raise ValueError(f"sh_degree must be 0 to 3, got {sh_degree}")
        g = gaussians.to(torch.float32)
        self.means = torch.nn.Parameter(g.means.clone())
        self.log_scales = torch.nn.Parameter(g.scales.clamp_min(1e-12).log())
        self.quats = torch.nn.Parameter(g.quats.clone())
        o = g.opacities.clamp(1e-6, 1 - 1e-6)
        self.logit_opacities = torch.nn.Parameter(torch.log(o) - torch.log1p(-o))
        self.colors = torch.nn.Parameter(g.colors.clone())
        k = (sh_degree + 1) ** 2 - 1
        rest = torch.zeros(len(g), k, 3)
        if g.sh_rest is not None and k:
            m = min(k, g.sh_rest.shape[1])
            rest[:, :m] = g.sh_rest[:, :m]
        self.sh_rest = torch.nn.Parameter(rest) if k else None
        self.sh_degree = sh_degree

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def activated(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(means, quats, scales, opacities) in the rasteriser's form [N, 3], [N, 4], [N, 3], [N]."""
        return self.means, self.quats, self.log_scales.exp(), torch.sigmoid(self.logit_opacities)

    @torch.no_grad()
    def gaussians(self) -> Gaussians:
        """The current state as :class:`~structsplat.types.Gaussians` (quaternions normalised)."""
        q = self.quats / self.quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        rest = None if self.sh_rest is None else self.sh_rest.detach().clone()
        return Gaussians(self.means.detach().clone(), q.detach().clone(), self.log_scales.exp().detach().clone(),
                         torch.sigmoid(self.logit_opacities).detach().clone(), self.colors.detach().clone(), rest)

    @torch.no_grad()
    def state(self) -> dict[str, torch.Tensor]:
        """A copy of every tensor, for :meth:`load_state`."""
        return {k: v.detach().clone() for k, v in self.named_parameters()}

    @torch.no_grad()
    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        """Put back a state of :meth:`state` (same count of Gaussians)."""
        for k, v in self.named_parameters():
            v.copy_(state[k])
