"""The scalar-register projection helpers give the same bits as the matrix helpers the backward uses."""

from __future__ import annotations

import numpy as np
from numba import njit

from structsplat.render.cpu_projection import _cov2d, _mm, _mm_nt, _sandwich, _world_covar, _world_covar_sym


@njit(cache=False)
def _both(quats, scales, viewmats, js, out_sym, out_mat):
    R = np.empty((3, 3))
    M = np.empty((3, 3))
    S = np.empty((3, 3))
    T1 = np.empty((3, 3))
    Sc = np.empty((3, 3))
    J = np.zeros((2, 3))
    JS = np.empty((2, 3))
    cov = np.empty((2, 2))
    for n in range(quats.shape[0]):
        s00, s01, s02, s11, s12, s22 = _world_covar_sym(quats, scales, n)
        c = n % viewmats.shape[0]
        a, b, b2, d = _cov2d(viewmats, c, s00, s01, s02, s11, s12, s22, js[n, 0], js[n, 1], js[n, 2], js[n, 3])
        out_sym[n, 0], out_sym[n, 1], out_sym[n, 2], out_sym[n, 3] = a, b, b2, d
        _world_covar(quats, scales, n, R, M, S)
        _sandwich(viewmats, c, S, T1, Sc)
        J[0, 0], J[0, 2], J[1, 1], J[1, 2] = js[n, 0], js[n, 1], js[n, 2], js[n, 3]
        _mm(J, Sc, JS)
        _mm_nt(JS, J, cov)
        out_mat[n, 0], out_mat[n, 1], out_mat[n, 2], out_mat[n, 3] = cov[0, 0], cov[0, 1], cov[1, 0], cov[1, 1]


def test_scalar_projection_is_bit_identical_to_the_matrix_path():
    rng = np.random.default_rng(0)
    n = 5000
    for dtype in (np.float32, np.float64):
        quats = rng.normal(size=(n, 4)).astype(dtype)
        scales = np.exp(rng.normal(-2, 2, size=(n, 3))).astype(dtype)
        q, _ = np.linalg.qr(rng.normal(size=(3, 3, 3)))
        viewmats = np.zeros((3, 4, 4), dtype=dtype)
        viewmats[:, :3, :3] = q
        viewmats[:, 3, 3] = 1
        js = rng.normal(0, 100, size=(n, 4))
        out_sym = np.empty((n, 4))
        out_mat = np.empty((n, 4))
        _both(quats, scales, viewmats, js, out_sym, out_mat)
        assert np.array_equal(out_sym, out_mat)
