"""Changing the number of Gaussians mid-optimisation: pruning, and 3DGS's densification by clone and split.

Both swap every tensor of :class:`~.params.GaussianParams` for a new one and carry Adam's moments along
(kept Gaussians keep theirs; new ones start at zero, as in 3DGS), so the optimiser goes on as if nothing
had happened to the Gaussians that stay.

Densification follows Kerbl et al. 2023 (section 5.2): a Gaussian whose view-space positional gradient,
averaged over the steps in which a frame saw it, is at least ``grad_threshold`` is under-reconstructed;
it is **cloned** (a copy at the same place) when its largest axis is at most ``dense_fraction`` of the
scene extent, and **split** in two otherwise (two samples of its own distribution, axes divided by
1.6, the original removed). The view-space gradient is that of the loss with respect to the
Gaussian's projected centre in normalised device coordinates (pixels times 2/W and 2/H, the
quantity 3DGS and gsplat threshold at 2e-4). The ``cpu`` rasteriser's backward returns gradients of the
3D means only, so it is taken from them here on every backend alike: the 3D gradient turned into the
camera's axes, its x and y components times ``z / f`` (the inverse of the projection's Jacobian in the
image plane, ignoring the small part that reaches the centre through the projected covariance), then
times ``W / 2`` and ``H / 2``. Where the candidates would take the count past ``max_gaussians``, those with
the largest gradients are kept.

Seeds (:func:`seed_gaussians`): SfM points that no model view observes start Gaussians as 3DGS starts
every Gaussian from its SfM points: isotropic, σ the root mean square distance to the three nearest
points, opacity 0.1, the point's colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from structsplat.geometry.quaternions import quat_to_matrix
from structsplat.types import Gaussians

from .params import GaussianParams

__all__ = ["DensifyStats", "densify", "prune", "resize", "seed_gaussians"]

SPLIT_SHRINK = 1.6
"""Axes of a split Gaussian's two children over the parent's (3DGS's 0.8·N with N = 2)."""


@torch.no_grad()
def resize(params: GaussianParams, opt: torch.optim.Optimizer, keep: torch.Tensor,
           extra: dict[str, torch.Tensor] | None = None) -> None:
    """Keep the Gaussians where ``keep`` is True and append ``extra`` ones; Adam's moments follow.

    Args:
        params: the Gaussians, changed in place
        opt: their optimiser (param groups named as the parameters)
        keep: which Gaussians stay [N]
        extra: new Gaussians by parameter name, each [M, ...] (None: none)
    """
    n = keep.shape[0]
    new = {}
    for name, p in params.named_parameters():
        kept = p.detach()[keep]
        if extra is not None:
            kept = torch.cat([kept, extra[name].to(kept)])
        new[name] = torch.nn.Parameter(kept.clone())
    added = 0 if extra is None else next(iter(extra.values())).shape[0]
    moved = {}
    for group in opt.param_groups:
        name = group["name"]
        if name not in new:
            continue
        state = opt.state.pop(group["params"][0], None)
        if state:
            moved[name] = {k: _resized(v, keep, added, n) for k, v in state.items()}
    for name, p in new.items():
        setattr(params, name, p)
    for group in opt.param_groups:
        if group["name"] in new:
            group["params"] = [new[group["name"]]]
            if group["name"] in moved:
                opt.state[new[group["name"]]] = moved[group["name"]]


def _resized(v, keep: torch.Tensor, added: int, n: int):
    if not (torch.is_tensor(v) and v.ndim and v.shape[0] == n):
        return v  # the step count
    kept = v[keep]
    if added:
        kept = torch.cat([kept, torch.zeros((added, *v.shape[1:]), dtype=v.dtype, device=v.device)])
    return kept.clone()


def prune(params: GaussianParams, opt: torch.optim.Optimizer, min_opacity: float) -> torch.Tensor | None:
    """Drop the Gaussians whose opacity is below ``min_opacity``; returns the mask kept, None if none went [N]."""
    with torch.no_grad():
        keep = torch.sigmoid(params.logit_opacities) >= min_opacity
    if bool(keep.all()):
        return None
    resize(params, opt, keep)
    return keep


@dataclass
class DensifyStats:
    """The view-space gradients gathered between two densifications.

    Args:
        grad: summed norms of the view-space positional gradient [N]
        seen: steps in which a frame saw each Gaussian [N]
    """

    grad: torch.Tensor
    seen: torch.Tensor

    @classmethod
    def zeros(cls, n: int, device: torch.device | str = "cpu") -> DensifyStats:
        return cls(torch.zeros(n, device=device), torch.zeros(n, device=device))

    @torch.no_grad()
    def add(self, means: torch.Tensor, grad: torch.Tensor, w2c: torch.Tensor, k: torch.Tensor,
            size: tuple[int, int], visible: torch.Tensor) -> None:
        """Add one step's gradients (the module doc says how the view-space one is taken).

        Args:
            means: the Gaussians' centres as the frame saw them [N, 3]
            grad: the loss's gradient with respect to them [N, 3]
            w2c: the frame's world-to-camera matrix [4, 4]
            k: its intrinsics [3, 3]
            size: its (height, width)
            visible: which Gaussians the frame did not cull [N]
        """
        h, w = size
        r, t = w2c[:3, :3].to(means), w2c[:3, 3].to(means)
        z = (means @ r[2] + t[2]).clamp_min(1e-6)
        g_cam = grad @ r.T
        gx = g_cam[:, 0] * z / k[0, 0] * (w / 2)
        gy = g_cam[:, 1] * z / k[1, 1] * (h / 2)
        v = visible.to(means.device)
        self.grad += torch.where(v, torch.sqrt(gx * gx + gy * gy), torch.zeros_like(gx))
        self.seen += v.to(self.seen.dtype)

    def subset(self, keep: torch.Tensor) -> DensifyStats:
        return DensifyStats(self.grad[keep], self.seen[keep])


@torch.no_grad()
def densify(params: GaussianParams, opt: torch.optim.Optimizer, stats: DensifyStats, extent: float, *,
            grad_threshold: float, dense_fraction: float, max_gaussians: int | None,
            generator: torch.Generator) -> dict[str, int]:
    """Clone and split the under-reconstructed Gaussians (the module doc).

    Args:
        params: the Gaussians, changed in place [N]
        opt: their optimiser
        stats: the gradients gathered since the last densification [N]
        extent: the scene extent (world units)
        grad_threshold: mean view-space gradient norm from which a Gaussian grows
        dense_fraction: largest axis, as a fraction of the extent, up to which a Gaussian is cloned
        max_gaussians: the most Gaussians after growing (None: no cap)
        generator: draws the split children's positions (seeded: the run is deterministic)

    Returns:
        ``{"cloned": C, "split": S}``
    """
    n = len(params)
    avg = stats.grad / stats.seen.clamp_min(1)
    grow = (avg >= grad_threshold) & (stats.seen > 0)
    scales = params.log_scales.exp()
    big = scales.max(dim=1).values > dense_fraction * extent
    room = None if max_gaussians is None else max(0, max_gaussians - n)
    if room is not None:  # a split adds one Gaussian net, a clone one
        idx = torch.nonzero(grow).squeeze(1)
        if len(idx) > room:
            top = avg[idx].topk(room).indices
            grow = torch.zeros_like(grow)
            grow[idx[top]] = True
    clone, split = grow & ~big, grow & big
    if not bool(grow.any()):
        return {"cloned": 0, "split": 0}
    named = dict(params.named_parameters())
    extra = {name: p.detach()[clone] for name, p in named.items()}
    # split: two children drawn from the parent's Gaussian, axes shrunk
    s = scales[split]
    rot = quat_to_matrix(params.quats.detach()[split] / params.quats.detach()[split].norm(dim=-1, keepdim=True))
    children = []
    for _ in range(2):
        noise = torch.randn(s.shape, generator=generator).to(s) * s
        child = {name: p.detach()[split].clone() for name, p in named.items()}
        child["means"] = params.means.detach()[split] + (rot @ noise[..., None])[..., 0]
        child["log_scales"] = (s / SPLIT_SHRINK).log()
        children.append(child)
    for name in extra:
        extra[name] = torch.cat([extra[name], children[0][name], children[1][name]])
    resize(params, opt, ~split, extra)
    return {"cloned": int(clone.sum()), "split": int(split.sum())}


@torch.no_grad()
def seed_gaussians(positions: torch.Tensor, colors: torch.Tensor, opacity: float = 0.1,
                   chunk: int = 1024) -> Gaussians:
    """Gaussians started from points (the module doc).

    Args:
        positions: the points [P, 3]
        colors: their colours in [0, 1] [P, 3]
        opacity: every seed's opacity
        chunk: rows of the distance matrix computed at once (memory: chunk × P floats)

    Returns:
        The seeds [P]
    """
    p = positions.float()
    n = len(p)
    k = min(3, n - 1)
    if k < 1:
        sigma = torch.full((n,), 1e-3)
    else:
        sq = []
        for a in range(0, n, chunk):
            d = torch.cdist(p[a:a + chunk], p)
            d[torch.arange(d.shape[0]), torch.arange(a, a + d.shape[0])] = float("inf")
            sq.append(d.topk(k, dim=1, largest=False).values.pow(2).mean(1))
        sigma = torch.cat(sq).sqrt().clamp_min(1e-7)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    return Gaussians(p.clone(), quats, sigma[:, None].expand(n, 3).clone(), torch.full((n,), float(opacity)),
                     colors.float().clamp(0, 1).clone())
