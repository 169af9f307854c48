"""Quaternion helpers: conventions, round trips, robustness near 180°, degenerate inputs."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from structsplat.geometry.quaternions import (
    matrix_to_quat,
    quat_angle,
    quat_canonical,
    quat_conjugate,
    quat_identity,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_slerp,
    quat_to_matrix,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
)

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 2e-6, torch.float64: 1e-12}


def random_quats(n: int, dtype: torch.dtype, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_normalize(torch.randn(n, 4, generator=g, dtype=torch.float64)).to(dtype)


def axis_angle_quat(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    axis = axis / axis.norm(dim=-1, keepdim=True)
    half = angle[..., None] / 2
    return torch.cat((torch.cos(half), torch.sin(half) * axis), dim=-1)


def rodrigues(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Reference rotation matrix, independent of the quaternion code."""
    axis = axis / axis.norm(dim=-1, keepdim=True)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), -1).reshape(axis.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=axis.dtype).expand_as(k)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    return eye + s * k + (1 - c) * (k @ k)


def test_converters_are_inverse_permutations():
    q = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert xyzw_to_wxyz(q).tolist() == [4.0, 1.0, 2.0, 3.0]
    assert wxyz_to_xyzw(q).tolist() == [2.0, 3.0, 4.0, 1.0]
    batch = torch.randn(5, 3, 4)
    assert torch.equal(wxyz_to_xyzw(xyzw_to_wxyz(batch)), batch)
    assert torch.equal(xyzw_to_wxyz(wxyz_to_xyzw(batch)), batch)
    with pytest.raises(ValueError):
        xyzw_to_wxyz(torch.zeros(3))


def test_hamilton_basis_products():
    one, i, j, k = torch.eye(4, dtype=torch.float64)
    assert torch.equal(quat_multiply(i, j), k)
    assert torch.equal(quat_multiply(j, k), i)
    assert torch.equal(quat_multiply(k, i), j)
    assert torch.equal(quat_multiply(j, i), -k)
    assert torch.equal(quat_multiply(i, i), -one)
    assert torch.equal(quat_multiply(one, k), k)


@pytest.mark.parametrize("dtype", DTYPES)
def test_multiply_matches_matrix_product(dtype):
    a, b = random_quats(64, dtype, 1), random_quats(64, dtype, 2)
    lhs = quat_to_matrix(quat_multiply(a, b))
    rhs = quat_to_matrix(a) @ quat_to_matrix(b)
    torch.testing.assert_close(lhs, rhs, atol=TOL[dtype] * 4, rtol=0)
    torch.testing.assert_close(
        quat_multiply(a, quat_conjugate(a)), quat_identity((64,), dtype), atol=TOL[dtype], rtol=0
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_to_matrix_against_rodrigues(dtype):
    g = torch.Generator().manual_seed(3)
    axis = torch.randn(50, 3, generator=g, dtype=torch.float64)
    angle = torch.rand(50, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
    q = axis_angle_quat(axis, angle).to(dtype)
    torch.testing.assert_close(
        quat_to_matrix(q), rodrigues(axis, angle).to(dtype), atol=TOL[dtype] * 4, rtol=0
    )
    v = torch.randn(50, 3, generator=g, dtype=torch.float64).to(dtype)
    torch.testing.assert_close(
        quat_rotate(q, v),
        (rodrigues(axis, angle).to(dtype) @ v[..., None])[..., 0],
        atol=TOL[dtype] * 8,
        rtol=0,
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_to_matrix_ignores_scale_and_sign(dtype):
    q = random_quats(32, dtype, 4)
    scale = torch.linspace(0.1, 7.0, 32, dtype=dtype)[:, None]
    torch.testing.assert_close(quat_to_matrix(q * scale), quat_to_matrix(q), atol=TOL[dtype] * 4, rtol=0)
    torch.testing.assert_close(quat_to_matrix(-q), quat_to_matrix(q), atol=0, rtol=0)


def test_identity_and_zero_quaternion():
    for dtype in DTYPES:
        eye = torch.eye(3, dtype=dtype)
        assert torch.equal(quat_to_matrix(quat_identity((), dtype)), eye)
        assert torch.equal(quat_to_matrix(torch.zeros(4, dtype=dtype)), eye)
        assert torch.equal(matrix_to_quat(eye), quat_identity((), dtype))
        assert torch.equal(quat_normalize(torch.zeros(2, 4, dtype=dtype)), quat_identity((2,), dtype))


def test_normalize_matches_functional_normalize_and_has_finite_gradient():
    q = torch.randn(100, 4)
    assert torch.equal(quat_normalize(q), torch.nn.functional.normalize(q, dim=-1))
    z = torch.zeros(3, 4, requires_grad=True)
    quat_normalize(z).sum().backward()
    assert torch.isfinite(z.grad).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_matrix_round_trip_random(dtype):
    q = quat_canonical(random_quats(500, dtype, 5))
    back = matrix_to_quat(quat_to_matrix(q))
    torch.testing.assert_close(back, q, atol=TOL[dtype] * 4, rtol=0)
    assert (back[..., 0] >= 0).all()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("offset", [0.0, 1e-7, 1e-5, 1e-3])
def test_matrix_round_trip_near_180_degrees(dtype, offset):
    g = torch.Generator().manual_seed(6)
    axis = torch.randn(200, 3, generator=g, dtype=torch.float64)
    angle = torch.full((200,), math.pi - offset, dtype=torch.float64)
    matrix = rodrigues(axis, angle).to(dtype)
    q = matrix_to_quat(matrix)
    assert torch.isfinite(q).all()
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(200, dtype=dtype), atol=TOL[dtype], rtol=0)
    torch.testing.assert_close(quat_to_matrix(q), matrix, atol=TOL[dtype] * 8, rtol=0)
    ref = quat_canonical(axis_angle_quat(axis, angle)).to(dtype)
    # At exactly 180° w = 0 and both signs are the same rotation: compare up to sign there.
    err = torch.minimum((q - ref).abs().amax(-1), (q + ref).abs().amax(-1))
    assert err.max() < TOL[dtype] * 8


def test_matrix_to_quat_gradient_is_finite_at_identity_and_180():
    for matrix in (
        torch.eye(3, dtype=torch.float64),
        torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)),
    ):
        m = matrix.clone().requires_grad_(True)
        matrix_to_quat(m).sum().backward()
        assert torch.isfinite(m.grad).all()


def test_canonical_hemisphere_and_ties():
    q = torch.tensor(
        [[-0.5, 0.5, 0.5, 0.5], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, -1.0], [0.0, 0.5, -0.5, 0.0]]
    )
    out = quat_canonical(q)
    assert out.tolist() == [
        [0.5, -0.5, -0.5, -0.5],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [0.0, 0.5, -0.5, 0.0],
    ]


def test_angle():
    a = axis_angle_quat(
        torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), torch.tensor(0.3, dtype=torch.float64)
    )
    b = quat_identity((), torch.float64)
    assert abs(quat_angle(a, b).item() - 0.3) < 1e-12
    assert abs(quat_angle(-a * 3.0, b).item() - 0.3) < 1e-12
    assert quat_angle(a, a).item() == 0.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_slerp_endpoints_midpoint_and_shortest_path(dtype):
    q0, q1 = random_quats(20, dtype, 7), random_quats(20, dtype, 8)
    torch.testing.assert_close(
        quat_angle(quat_slerp(q0, q1, 0.0), q0),
        torch.zeros(20, dtype=dtype),
        atol=1e-3 if dtype == torch.float32 else 1e-7,
        rtol=0,
    )
    torch.testing.assert_close(
        quat_angle(quat_slerp(q0, q1, 1.0), q1),
        torch.zeros(20, dtype=dtype),
        atol=1e-3 if dtype == torch.float32 else 1e-7,
        rtol=0,
    )
    mid = quat_slerp(q0, -q1, 0.5)  # the sign of q1 must not matter
    total = quat_angle(q0, q1)
    torch.testing.assert_close(quat_angle(mid, q0), total / 2, atol=TOL[dtype] * 100, rtol=0)
    torch.testing.assert_close(quat_angle(mid, q1), total / 2, atol=TOL[dtype] * 100, rtol=0)
    # t broadcast over a leading dimension
    ts = torch.linspace(0, 1, 5, dtype=dtype)[:, None]
    path = quat_slerp(q0[None], q1[None], ts)
    assert path.shape == (5, 20, 4)
    steps = quat_angle(path[1:], path[:-1])
    torch.testing.assert_close(steps, (total / 4).expand(4, 20), atol=TOL[dtype] * 100, rtol=0)


def test_slerp_nearly_equal_inputs_are_finite_with_gradients():
    q0 = quat_identity((1,), torch.float64).requires_grad_(True)
    q1 = quat_normalize(torch.tensor([[1.0, 1e-9, 0.0, 0.0]], dtype=torch.float64))
    out = quat_slerp(q0, q1, 0.25)
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(q0.grad).all()


finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=4, max_size=4), st.lists(finite, min_size=4, max_size=4))
def test_property_matrix_of_product(a, b):
    qa, qb = torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)
    if qa.norm() < 1e-3 or qb.norm() < 1e-3:
        return
    ra, rb = quat_to_matrix(qa), quat_to_matrix(qb)
    torch.testing.assert_close(ra @ ra.T, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    assert abs(torch.linalg.det(ra).item() - 1.0) < 1e-12
    torch.testing.assert_close(quat_to_matrix(quat_multiply(qa, qb)), ra @ rb, atol=1e-12, rtol=0)
    back = matrix_to_quat(ra)
    ref = quat_normalize(qa)
    assert back[0] >= 0
    # Up to sign: when w is ~0 the canonical sign is decided by rounding.
    err = min((back - ref).abs().max().item(), (back + ref).abs().max().item())
    assert err < 1e-10


def test_matrix_to_quat_gradcheck():
    m = quat_to_matrix(random_quats(3, torch.float64, 11)).requires_grad_(True)
    assert torch.autograd.gradcheck(matrix_to_quat, (m,))
