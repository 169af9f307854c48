"""The trainable form: pose deltas applied to the Gaussians render as the moved camera, their gradients on
the cpu backend match the torch reference, the SH basis is orthonormal, the fast SSIM is the metric's."""

from __future__ import annotations

import math

import pytest
import torch
from refine_scenes import frames_of, truth

from structsplat.refine.loop import _delta_matrix
from structsplat.refine.loss import fast_ssim
from structsplat.refine.params import (
    GaussianParams,
    apply_pose_delta,
    axis_angle_to_quat,
    sh_basis,
    view_colors,
)
from structsplat.render import rasterize
from structsplat.render.metrics import ssim


def _render(g, w2c, k, size, backend, means=None, quats=None, colors=None):
    h, w = size
    img, _, _ = rasterize(g.means if means is None else means, g.quats if quats is None else quats, g.scales,
                          g.opacities, g.colors if colors is None else colors, w2c[None], k[None], w, h,
                          backend=backend)
    return img[0]


def test_pose_delta_renders_as_the_moved_camera():
    g = truth(12).to(torch.float64)
    fr = frames_of(truth(12), count=2)
    w2c = fr.w2c_4x4()[1].double()
    k = fr.intrinsics[1].double()
    delta = torch.tensor([0.03, -0.02, 0.05, 0.04, -0.03, 0.02], dtype=torch.float64)
    moved_cam = _delta_matrix(delta) @ w2c
    means, quats = apply_pose_delta(g.means, g.quats, w2c, delta)
    a = _render(g, w2c, k, fr.size, "torch", means, quats)
    b = _render(g, moved_cam, k, fr.size, "torch")
    assert (a - b).abs().max() < 1e-6
    assert (b - _render(g, w2c, k, fr.size, "torch")).abs().max() > 0.05  # the delta does move the view


@pytest.mark.parametrize("what", ["delta", "sh"])
def test_cpu_gradients_match_torch_reference(what):
    g = truth(12)
    fr = frames_of(g, count=2)
    w2c, k = fr.w2c_4x4()[1], fr.intrinsics[1]
    target = fr.images[0].permute(1, 2, 0)
    grads = {}
    for backend in ("torch", "cpu"):
        delta = torch.tensor([0.01, -0.02, 0.015, 0.02, 0.01, -0.01], requires_grad=True)
        rest = (0.1 * torch.randn(len(g), 3, 3, generator=torch.Generator().manual_seed(0))).requires_grad_(True)
        means, quats = apply_pose_delta(g.means, g.quats, w2c, delta)
        colors = view_colors(g.colors, rest, means, torch.linalg.inv(w2c)[:3, 3])
        img = _render(g, w2c, k, fr.size, backend, means, quats, colors)
        ((img - target) ** 2).sum().backward()
        grads[backend] = delta.grad if what == "delta" else rest.grad
    ref, got = grads["torch"], grads["cpu"]
    assert ref.abs().max() > 1e-3
    assert torch.allclose(got, ref, rtol=2e-3, atol=2e-4 * float(ref.abs().max()))


def test_pose_delta_gradient_matches_finite_differences():
    g = truth(10).to(torch.float64)
    fr = frames_of(truth(10), count=2)
    w2c, k = fr.w2c_4x4()[1].double(), fr.intrinsics[1].double()
    target = fr.images[0].permute(1, 2, 0).double()

    def loss(d):
        means, quats = apply_pose_delta(g.means, g.quats, w2c, d)
        return ((_render(g, w2c, k, fr.size, "torch", means, quats) - target) ** 2).sum()

    d0 = torch.tensor([0.01, -0.02, 0.015, 0.02, 0.01, -0.01], dtype=torch.float64, requires_grad=True)
    loss(d0).backward()
    eps = 1e-6
    for j in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[j] = eps
        fd = (loss(d0.detach() + e) - loss(d0.detach() - e)) / (2 * eps)
        assert abs(float(fd) - float(d0.grad[j])) <= 1e-5 * max(1.0, abs(float(fd)))


def test_axis_angle_is_a_unit_quaternion_of_the_angle():
    v = torch.tensor([0.3, -0.4, 1.2])
    q = axis_angle_to_quat(v)
    assert abs(float(q.norm()) - 1) < 1e-6
    assert abs(2 * math.acos(float(q[0])) - float(v.norm())) < 1e-5
    assert torch.allclose(axis_angle_to_quat(torch.zeros(3)), torch.tensor([1.0, 0, 0, 0]))


def test_sh_basis_is_orthonormal_on_the_sphere():
    n = 200_000
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + 5**0.5) * i
    r = torch.sqrt(1 - z * z)
    dirs = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], 1)
    basis = torch.cat([torch.full((n, 1), 0.28209479177387814, dtype=torch.float64), sh_basis(dirs, 3)], 1)
    gram = 4 * math.pi * basis.T @ basis / n
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=2e-3)


def test_view_colors_degree_zero_is_the_colour():
    g = truth(6)
    assert view_colors(g.colors, None, g.means, torch.zeros(3)) is g.colors
    p = GaussianParams(g, sh_degree=2)
    assert p.sh_rest.shape == (len(g), 8, 3)
    assert torch.equal(view_colors(p.colors, p.sh_rest, p.means, torch.zeros(3)), p.colors)


def test_params_round_trip():
    g = truth(6)
    back = GaussianParams(g).gaussians()
    for name in ("means", "quats", "scales", "opacities", "colors"):
        assert torch.allclose(getattr(back, name), getattr(g, name), atol=1e-5), name


def test_fast_ssim_is_the_metric():
    gen = torch.Generator().manual_seed(0)
    a, b = torch.rand(2, 3, 40, 56, generator=gen), torch.rand(2, 3, 40, 56, generator=gen)
    b = 0.6 * a + 0.4 * b
    assert torch.allclose(fast_ssim(a, b), ssim(a, b, padding="same"), atol=1e-5)
    assert torch.allclose(fast_ssim(a, a), torch.ones(2), atol=1e-5)
