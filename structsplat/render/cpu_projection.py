"""Numba kernels of the ``cpu`` backend, part 1: EWA projection and its vector-Jacobian product.

See ``cpu_kernels`` for the design notes; the math is README sections 1-5 and 8 of ``tests/fixtures/raster``.
Small dense helpers work on per-thread scratch arrays (one allocation per block of Gaussians) and index the
camera matrices in place, so the hot loops create no array views (no reference-count traffic).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from structsplat.render.meta import ALPHA_THRESHOLD, RADIUS_K_MAX

_BLOCK = 256


# ----------------------------------------------------------------------------------------------------
# small dense helpers (scratch arrays, no allocation)


@njit(cache=True, inline="always", error_model="numpy")
def _mm(a, b, out):
    """out = a @ b for small matrices."""
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            s = 0.0
            for k in range(a.shape[1]):
                s += a[i, k] * b[k, j]
            out[i, j] = s


@njit(cache=True, inline="always", error_model="numpy")
def _mm_nt(a, b, out):
    """out = a @ b.T for small matrices."""
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            s = 0.0
            for k in range(a.shape[1]):
                s += a[i, k] * b[j, k]
            out[i, j] = s


@njit(cache=True, inline="always", error_model="numpy")
def _mm_tn(a, b, out):
    """out = a.T @ b for small matrices."""
    for i in range(a.shape[1]):
        for j in range(b.shape[1]):
            s = 0.0
            for k in range(a.shape[0]):
                s += a[k, i] * b[k, j]
            out[i, j] = s


@njit(cache=True, inline="always", error_model="numpy")
def _sandwich(viewmats, c, S, T1, out):
    """out = Rv·S·Rvᵀ with Rv the rotation of camera c (indexed in place: no array views in hot loops)."""
    for i in range(3):
        for j in range(3):
            T1[i, j] = viewmats[c, i, 0] * S[0, j] + viewmats[c, i, 1] * S[1, j] + viewmats[c, i, 2] * S[2, j]
    for i in range(3):
        for j in range(3):
            out[i, j] = (
                T1[i, 0] * viewmats[c, j, 0] + T1[i, 1] * viewmats[c, j, 1] + T1[i, 2] * viewmats[c, j, 2]
            )


@njit(cache=True, inline="always", error_model="numpy")
def _sandwich_t(viewmats, c, S, T1, out):
    """out = Rvᵀ·S·Rv with Rv the rotation of camera c."""
    for i in range(3):
        for j in range(3):
            T1[i, j] = viewmats[c, 0, i] * S[0, j] + viewmats[c, 1, i] * S[1, j] + viewmats[c, 2, i] * S[2, j]
    for i in range(3):
        for j in range(3):
            out[i, j] = (
                T1[i, 0] * viewmats[c, 0, j] + T1[i, 1] * viewmats[c, 1, j] + T1[i, 2] * viewmats[c, 2, j]
            )


@njit(cache=True, inline="always", error_model="numpy")
def _to_camera(viewmats, c, means, n):
    """Camera-space position of Gaussian n in camera c."""
    x, y, z = means[n, 0], means[n, 1], means[n, 2]
    return (
        viewmats[c, 0, 0] * x + viewmats[c, 0, 1] * y + viewmats[c, 0, 2] * z + viewmats[c, 0, 3],
        viewmats[c, 1, 0] * x + viewmats[c, 1, 1] * y + viewmats[c, 1, 2] * z + viewmats[c, 1, 3],
        viewmats[c, 2, 0] * x + viewmats[c, 2, 1] * y + viewmats[c, 2, 2] * z + viewmats[c, 2, 3],
    )


@njit(cache=True, inline="always", error_model="numpy")
def _unit_quat(quats, n):
    """|q| and the unit quaternion (w, x, y, z) of Gaussian n."""
    qw, qx, qy, qz = quats[n, 0], quats[n, 1], quats[n, 2], quats[n, 3]
    qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    return qn, qw / qn, qx / qn, qy / qn, qz / qn


@njit(cache=True, inline="always", error_model="numpy")
def _rot_entries(w, x, y, z):
    """The rotation matrix of a unit quaternion (w, x, y, z), row by row (nine scalars)."""
    return (
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )


@njit(cache=True, inline="always", error_model="numpy")
def _rotmat(w, x, y, z, R):
    """Rotation matrix of a unit quaternion (w, x, y, z) into R [3, 3]."""
    R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2] = _rot_entries(w, x, y, z)


@njit(cache=True, inline="always", error_model="numpy")
def _world_covar(quats, scales, n, R, M, S):
    """Fill R (rotation), M = R·diag(s) and S = M·Mᵀ for Gaussian n; returns |q| and the unit quaternion."""
    qn, w, x, y, z = _unit_quat(quats, n)
    _rotmat(w, x, y, z, R)
    for i in range(3):
        for j in range(3):
            M[i, j] = R[i, j] * scales[n, j]
    _mm_nt(M, M, S)
    return qn, w, x, y, z


@njit(cache=True, inline="always", error_model="numpy")
def _clamp_limits(K, c, width, height):
    """gsplat's Jacobian clamp limits (lim_x−, lim_x+, lim_y−, lim_y+) for camera c."""
    fx, fy, cx, cy = K[c, 0, 0], K[c, 1, 1], K[c, 0, 2], K[c, 1, 2]
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    return (
        cx / fx + 0.3 * tan_fovx,
        (width - cx) / fx + 0.3 * tan_fovx,
        cy / fy + 0.3 * tan_fovy,
        (height - cy) / fy + 0.3 * tan_fovy,
    )


@njit(cache=True, inline="always", error_model="numpy")
def _world_covar_sym(quats, scales, n):
    """The six distinct entries (00, 01, 02, 11, 12, 22) of S = M·Mᵀ, M = R·diag(s), in scalar registers.

    The same products and sums in the same order as ``_world_covar`` (S is exactly symmetric there too),
    so the values are bit-identical; scalars let LLVM keep them in registers.
    """
    _, w, x, y, z = _unit_quat(quats, n)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rot_entries(w, x, y, z)
    sx, sy, sz = scales[n, 0], scales[n, 1], scales[n, 2]
    m00, m01, m02 = r00 * sx, r01 * sy, r02 * sz
    m10, m11, m12 = r10 * sx, r11 * sy, r12 * sz
    m20, m21, m22 = r20 * sx, r21 * sy, r22 * sz
    s00 = 0.0 + m00 * m00 + m01 * m01 + m02 * m02
    s01 = 0.0 + m00 * m10 + m01 * m11 + m02 * m12
    s02 = 0.0 + m00 * m20 + m01 * m21 + m02 * m22
    s11 = 0.0 + m10 * m10 + m11 * m11 + m12 * m12
    s12 = 0.0 + m10 * m20 + m11 * m21 + m12 * m22
    s22 = 0.0 + m20 * m20 + m21 * m21 + m22 * m22
    return s00, s01, s02, s11, s12, s22


@njit(cache=True, inline="always", error_model="numpy")
def _cov2d(viewmats, c, s00, s01, s02, s11, s12, s22, j00, j02, j11, j12):
    """J·(Rv·S·Rvᵀ)·Jᵀ with J = [[j00, 0, j02], [0, j11, j12]], as (c00, c01, c10, c11), in scalar registers.

    The same products and sums in the same order as ``_sandwich`` then ``_mm``/``_mm_nt`` (zero entries
    of J included), so the values are bit-identical to the matrix-helper path.
    """
    v00, v01, v02 = viewmats[c, 0, 0], viewmats[c, 0, 1], viewmats[c, 0, 2]
    v10, v11, v12 = viewmats[c, 1, 0], viewmats[c, 1, 1], viewmats[c, 1, 2]
    v20, v21, v22 = viewmats[c, 2, 0], viewmats[c, 2, 1], viewmats[c, 2, 2]
    t00 = v00 * s00 + v01 * s01 + v02 * s02
    t01 = v00 * s01 + v01 * s11 + v02 * s12
    t02 = v00 * s02 + v01 * s12 + v02 * s22
    t10 = v10 * s00 + v11 * s01 + v12 * s02
    t11 = v10 * s01 + v11 * s11 + v12 * s12
    t12 = v10 * s02 + v11 * s12 + v12 * s22
    t20 = v20 * s00 + v21 * s01 + v22 * s02
    t21 = v20 * s01 + v21 * s11 + v22 * s12
    t22 = v20 * s02 + v21 * s12 + v22 * s22
    c00 = t00 * v00 + t01 * v01 + t02 * v02
    c01 = t00 * v10 + t01 * v11 + t02 * v12
    c02 = t00 * v20 + t01 * v21 + t02 * v22
    c10 = t10 * v00 + t11 * v01 + t12 * v02
    c11 = t10 * v10 + t11 * v11 + t12 * v12
    c12 = t10 * v20 + t11 * v21 + t12 * v22
    c20 = t20 * v00 + t21 * v01 + t22 * v02
    c21 = t20 * v10 + t21 * v11 + t22 * v12
    c22 = t20 * v20 + t21 * v21 + t22 * v22
    js00 = 0.0 + j00 * c00 + 0.0 * c10 + j02 * c20
    js01 = 0.0 + j00 * c01 + 0.0 * c11 + j02 * c21
    js02 = 0.0 + j00 * c02 + 0.0 * c12 + j02 * c22
    js10 = 0.0 + 0.0 * c00 + j11 * c10 + j12 * c20
    js11 = 0.0 + 0.0 * c01 + j11 * c11 + j12 * c21
    js12 = 0.0 + 0.0 * c02 + j11 * c12 + j12 * c22
    return (
        0.0 + js00 * j00 + js01 * 0.0 + js02 * j02,
        0.0 + js00 * 0.0 + js01 * j11 + js02 * j12,
        0.0 + js10 * j00 + js11 * 0.0 + js12 * j02,
        0.0 + js10 * 0.0 + js11 * j11 + js12 * j12,
    )


# ----------------------------------------------------------------------------------------------------
# projection


@njit(parallel=True, cache=True, fastmath=False, error_model="numpy")
def project_forward(
    means, quats, scales, opacities, viewmats, Ks, width, height, near, far, eps2d, pack, depths
):
    """EWA projection of every Gaussian into every camera, with gsplat's CUDA culling rules.

    Args:
        means: world positions [N, 3]
        quats: w, x, y, z, any norm [N, 4]
        scales: linear scales [N, 3]
        opacities: activated opacities [N]
        viewmats: world-to-camera [C, 4, 4]
        Ks: intrinsics [C, 3, 3]
        width: image width
        height: image height
        near: near plane
        far: far plane
        eps2d: low-pass blur (px²)
        pack: output per (camera, Gaussian), one 64-byte row in float64: (mean2d x, y, conic A, B, C,
            opacity, radius x, y), radii 0 when culled; what compositing reads per pair [C, N, 8]
        depths: output camera z, written for every entry [C, N]
    """
    N = means.shape[0]
    C = viewmats.shape[0]
    lims = np.empty((C, 4))
    for c in range(C):
        lims[c, 0], lims[c, 1], lims[c, 2], lims[c, 3] = _clamp_limits(Ks, c, width, height)
    nblk = (N + _BLOCK - 1) // _BLOCK
    for blk in prange(nblk):
        for n in range(blk * _BLOCK, min(N, (blk + 1) * _BLOCK)):
            s00, s01, s02, s11, s12, s22 = _world_covar_sym(quats, scales, n)
            o = opacities[n]
            reach = math.log(o / ALPHA_THRESHOLD) if o >= ALPHA_THRESHOLD else 0.0
            for c in range(C):
                px, py, pz = _to_camera(viewmats, c, means, n)
                depths[c, n] = pz
                for q in range(8):
                    pack[c, n, q] = 0.0
                pack[c, n, 5] = o
                if pz < near or pz > far:
                    continue
                fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
                mx = fx * px / pz + cx
                my = fy * py / pz + cy
                pack[c, n, 0] = mx
                pack[c, n, 1] = my
                tx = pz * min(lims[c, 1], max(-lims[c, 0], px / pz))
                ty = pz * min(lims[c, 3], max(-lims[c, 2], py / pz))
                a, b, b2, d = _cov2d(viewmats, c, s00, s01, s02, s11, s12, s22, fx / pz, -fx * tx / (pz * pz),
                                     fy / pz, -fy * ty / (pz * pz))
                a = a + eps2d
                d = d + eps2d
                det = a * d - b * b2
                if det <= 0.0:
                    continue
                pack[c, n, 2] = d / det
                pack[c, n, 3] = -b / det
                pack[c, n, 4] = a / det
                if o < ALPHA_THRESHOLD:
                    continue
                k = min(RADIUS_K_MAX, math.sqrt(2.0 * reach))
                rx = math.ceil(k * math.sqrt(a))
                ry = math.ceil(k * math.sqrt(d))
                if rx <= 0.0 and ry <= 0.0:
                    continue
                if mx + rx <= 0.0 or mx - rx >= width or my + ry <= 0.0 or my - ry >= height:
                    continue
                pack[c, n, 6] = rx
                pack[c, n, 7] = ry


@njit(parallel=True, cache=True, fastmath=False, error_model="numpy")
def project_backward(
    means,
    quats,
    scales,
    viewmats,
    Ks,
    width,
    height,
    eps2d,
    pack,
    v_means2d,
    v_depths,
    v_conics,
    v_means,
    v_quats,
    v_scales,
):
    """Vector-Jacobian product of ``project_forward`` for the visible entries.

    Gradients flow through mean2d, the camera z (depth channel and J), the clamped Jacobian (outside the
    clamp J depends on z only, through tx = z·lim), the conic, the covariance, the scale and the
    quaternion normalisation. Culled entries contribute nothing.

    Args:
        means: world positions [N, 3]
        quats: w, x, y, z, any norm [N, 4]
        scales: linear scales [N, 3]
        viewmats: world-to-camera [C, 4, 4]
        Ks: intrinsics [C, 3, 3]
        width: image width
        height: image height
        eps2d: low-pass blur (px²)
        pack: the forward's per-(camera, Gaussian) rows; radii in columns 6, 7 [C, N, 8]
        v_means2d: dL/d means2d [C, N, 2]
        v_depths: dL/d camera z [C, N]
        v_conics: dL/d conics [C, N, 3]
        v_means: output dL/d means [N, 3]
        v_quats: output dL/d quats [N, 4]
        v_scales: output dL/d scales [N, 3]
    """
    N = means.shape[0]
    C = viewmats.shape[0]
    nblk = (N + _BLOCK - 1) // _BLOCK
    for blk in prange(nblk):
        R = np.empty((3, 3))
        M = np.empty((3, 3))
        S = np.empty((3, 3))
        T1 = np.empty((3, 3))
        Sc = np.empty((3, 3))
        J = np.zeros((2, 3))
        JS = np.empty((2, 3))
        cov = np.empty((2, 2))
        vcov = np.empty((2, 2))
        tmp2 = np.empty((2, 2))
        vJ = np.empty((2, 3))
        vSc = np.empty((3, 3))
        t32 = np.empty((3, 2))
        vS = np.empty((3, 3))
        vM = np.empty((3, 3))
        for n in range(blk * _BLOCK, min(N, (blk + 1) * _BLOCK)):
            qn, w, x, y, z = _world_covar(quats, scales, n, R, M, S)
            vS[:, :] = 0.0
            vm0 = 0.0
            vm1 = 0.0
            vm2 = 0.0
            any_vis = False
            for c in range(C):
                if pack[c, n, 6] <= 0 or pack[c, n, 7] <= 0:
                    continue
                any_vis = True
                px, py, pz = _to_camera(viewmats, c, means, n)
                fx, fy = Ks[c, 0, 0], Ks[c, 1, 1]
                _sandwich(viewmats, c, S, T1, Sc)
                lxn, lxp, lyn, lyp = _clamp_limits(Ks, c, width, height)
                rxz = px / pz
                ryz = py / pz
                x_in = (rxz >= -lxn) and (rxz <= lxp)
                y_in = (ryz >= -lyn) and (ryz <= lyp)
                tx = pz * min(lxp, max(-lxn, rxz))
                ty = pz * min(lyp, max(-lyn, ryz))
                iz = 1.0 / pz
                iz2 = iz * iz
                J[0, 0] = fx * iz
                J[0, 2] = -fx * tx * iz2
                J[1, 1] = fy * iz
                J[1, 2] = -fy * ty * iz2
                _mm(J, Sc, JS)
                _mm_nt(JS, J, cov)
                a = cov[0, 0] + eps2d
                b = cov[0, 1]
                d = cov[1, 1] + eps2d
                det = a * d - b * cov[1, 0]
                cA, cB, cC = d / det, -b / det, a / det
                # conic = inv(Σ′): v_Σ′ = −inv·G·inv with G the symmetric gradient of (A, B, C)
                gA, gB, gC = v_conics[c, n, 0], 0.5 * v_conics[c, n, 1], v_conics[c, n, 2]
                tmp2[0, 0] = cA * gA + cB * gB
                tmp2[0, 1] = cA * gB + cB * gC
                tmp2[1, 0] = cB * gA + cC * gB
                tmp2[1, 1] = cB * gB + cC * gC
                vcov[0, 0] = -(tmp2[0, 0] * cA + tmp2[0, 1] * cB)
                vcov[0, 1] = -(tmp2[0, 0] * cB + tmp2[0, 1] * cC)
                vcov[1, 0] = -(tmp2[1, 0] * cA + tmp2[1, 1] * cB)
                vcov[1, 1] = -(tmp2[1, 0] * cB + tmp2[1, 1] * cC)
                # cov2d = J·Σc·Jᵀ
                _mm(vcov, JS, vJ)
                for i in range(2):
                    for j in range(3):
                        vJ[i, j] *= 2.0
                _mm_tn(J, vcov, t32)
                _mm(t32, J, vSc)
                # J, mean2d and depth -> camera point
                vu, vv = v_means2d[c, n, 0], v_means2d[c, n, 1]
                vpx = fx * iz * vu
                vpy = fy * iz * vv
                vpz = v_depths[c, n] - fx * px * iz2 * vu - fy * py * iz2 * vv
                vpz += -fx * iz2 * vJ[0, 0] - fy * iz2 * vJ[1, 1]
                vpz += 2.0 * fx * tx * iz2 * iz * vJ[0, 2] + 2.0 * fy * ty * iz2 * iz * vJ[1, 2]
                vtx = -fx * iz2 * vJ[0, 2]
                vty = -fy * iz2 * vJ[1, 2]
                if x_in:
                    vpx += vtx
                else:
                    vpz += (tx * iz) * vtx
                if y_in:
                    vpy += vty
                else:
                    vpz += (ty * iz) * vty
                vm0 += viewmats[c, 0, 0] * vpx + viewmats[c, 1, 0] * vpy + viewmats[c, 2, 0] * vpz
                vm1 += viewmats[c, 0, 1] * vpx + viewmats[c, 1, 1] * vpy + viewmats[c, 2, 1] * vpz
                vm2 += viewmats[c, 0, 2] * vpx + viewmats[c, 1, 2] * vpy + viewmats[c, 2, 2] * vpz
                # Σc = Rv·Σ·Rvᵀ  ->  v_Σ += Rvᵀ·v_Σc·Rv
                _sandwich_t(viewmats, c, vSc, T1, Sc)
                for i in range(3):
                    for j in range(3):
                        vS[i, j] += Sc[i, j]
            v_means[n, 0] = vm0
            v_means[n, 1] = vm1
            v_means[n, 2] = vm2
            if not any_vis:
                v_quats[n, :] = 0.0
                v_scales[n, :] = 0.0
                continue
            # Σ = M·Mᵀ -> v_M = (v_Σ + v_Σᵀ)·M ; M = R·diag(s)
            for i in range(3):
                for j in range(3):
                    T1[i, j] = vS[i, j] + vS[j, i]
            _mm(T1, M, vM)
            for j in range(3):
                v_scales[n, j] = vM[0, j] * R[0, j] + vM[1, j] * R[1, j] + vM[2, j] * R[2, j]
            for i in range(3):
                for j in range(3):
                    vM[i, j] *= scales[n, j]  # now v_R
            g = vM
            gw = 2.0 * (-z * g[0, 1] + y * g[0, 2] + z * g[1, 0] - x * g[1, 2] - y * g[2, 0] + x * g[2, 1])
            gx = 2.0 * (
                y * g[0, 1]
                + z * g[0, 2]
                + y * g[1, 0]
                - 2.0 * x * g[1, 1]
                - w * g[1, 2]
                + z * g[2, 0]
                + w * g[2, 1]
                - 2.0 * x * g[2, 2]
            )
            gy = 2.0 * (
                -2.0 * y * g[0, 0]
                + x * g[0, 1]
                + w * g[0, 2]
                + x * g[1, 0]
                + z * g[1, 2]
                - w * g[2, 0]
                + z * g[2, 1]
                - 2.0 * y * g[2, 2]
            )
            gz = 2.0 * (
                -2.0 * z * g[0, 0]
                - w * g[0, 1]
                + x * g[0, 2]
                + w * g[1, 0]
                - 2.0 * z * g[1, 1]
                + y * g[1, 2]
                + x * g[2, 0]
                + y * g[2, 1]
            )
            dot = gw * w + gx * x + gy * y + gz * z
            v_quats[n, 0] = (gw - dot * w) / qn
            v_quats[n, 1] = (gx - dot * x) / qn
            v_quats[n, 2] = (gy - dot * y) / qn
            v_quats[n, 3] = (gz - dot * z) / qn
