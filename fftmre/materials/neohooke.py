"""Elastic kernels: neo-Hookean (incompressible and compressible), Saint-Venant-Kirchhoff,
and the pressure term of the per-voxel incompressibility constraint.

Conventions: point-major arrays, F[m, i, j] = dx_i/dX_j, P[m, i, j], tangent
A[m, i, j, k, l] = dP_ij / dF_kl. Kernels act on the points listed in ``idx`` so
that each phase only touches its own points and pays only for its own law.
"""
from __future__ import annotations

import numba
import numpy as np


_CHUNK = 256  # points per parallel task: scratch arrays are allocated once per chunk


@numba.njit(cache=True, inline="always")
def det3(F):
    return (F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1])
            - F[0, 1] * (F[1, 0] * F[2, 2] - F[1, 2] * F[2, 0])
            + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]))


@numba.njit(cache=True, inline="always")
def cof3(F, C):
    """Cofactor C = J F^-T (no division, exact at J = 0)."""
    C[0, 0] = F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]
    C[0, 1] = F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2]
    C[0, 2] = F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]
    C[1, 0] = F[0, 2] * F[2, 1] - F[0, 1] * F[2, 2]
    C[1, 1] = F[0, 0] * F[2, 2] - F[0, 2] * F[2, 0]
    C[1, 2] = F[0, 1] * F[2, 0] - F[0, 0] * F[2, 1]
    C[2, 0] = F[0, 1] * F[1, 2] - F[0, 2] * F[1, 1]
    C[2, 1] = F[0, 2] * F[1, 0] - F[0, 0] * F[1, 2]
    C[2, 2] = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]


@numba.njit(cache=True, inline="always")
def dcof3(F, dF, out):
    """Directional derivative of the cofactor: d(J F^-T)[dF]."""
    out[0, 0] = dF[1, 1] * F[2, 2] + F[1, 1] * dF[2, 2] - dF[1, 2] * F[2, 1] - F[1, 2] * dF[2, 1]
    out[0, 1] = dF[1, 2] * F[2, 0] + F[1, 2] * dF[2, 0] - dF[1, 0] * F[2, 2] - F[1, 0] * dF[2, 2]
    out[0, 2] = dF[1, 0] * F[2, 1] + F[1, 0] * dF[2, 1] - dF[1, 1] * F[2, 0] - F[1, 1] * dF[2, 0]
    out[1, 0] = dF[0, 2] * F[2, 1] + F[0, 2] * dF[2, 1] - dF[0, 1] * F[2, 2] - F[0, 1] * dF[2, 2]
    out[1, 1] = dF[0, 0] * F[2, 2] + F[0, 0] * dF[2, 2] - dF[0, 2] * F[2, 0] - F[0, 2] * dF[2, 0]
    out[1, 2] = dF[0, 1] * F[2, 0] + F[0, 1] * dF[2, 0] - dF[0, 0] * F[2, 1] - F[0, 0] * dF[2, 1]
    out[2, 0] = dF[0, 1] * F[1, 2] + F[0, 1] * dF[1, 2] - dF[0, 2] * F[1, 1] - F[0, 2] * dF[1, 1]
    out[2, 1] = dF[0, 2] * F[1, 0] + F[0, 2] * dF[1, 0] - dF[0, 0] * F[1, 2] - F[0, 0] * dF[1, 2]
    out[2, 2] = dF[0, 0] * F[1, 1] + F[0, 0] * dF[1, 1] - dF[0, 1] * F[1, 0] - F[0, 1] * dF[1, 0]


# -- incompressible neo-Hookean, isochoric form: W = mu/2 (J^-2/3 I1 - 3), pressure added separately --
# At J = 1 it gives the same stress as mu/2 (I1 - 3) up to a hydrostatic term that the pressure
# absorbs (p_paper = p + mu I1/3). Unlike mu F - p J F^-T at every quadrature point, its tangent
# has no negative dilatational stiffness, which a per-voxel (mean-dilatation) constraint would
# leave uncontrolled inside the voxel.

@numba.njit(cache=True, parallel=True)
def neohooke_stress(F, idx, mu, P):
    """P = mu J^-2/3 (F - I1/3 F^-T) at the points idx (overwrites)."""
    nchunk = (idx.size + _CHUNK - 1) // _CHUNK
    for ch in numba.prange(nchunk):
        C = np.empty((3, 3))
        for n in range(ch * _CHUNK, min(idx.size, (ch + 1) * _CHUNK)):
            m = idx[n]
            f = F[m]
            cof3(f, C)
            J = det3(f)
            I1 = 0.0
            for i in range(3):
                for j in range(3):
                    I1 += f[i, j] * f[i, j]
            a = mu * J ** (-2.0 / 3.0)
            b = I1 / (3.0 * J)
            for i in range(3):
                for j in range(3):
                    P[m, i, j] = a * (f[i, j] - b * C[i, j])


@numba.njit(cache=True, parallel=True)
def neohooke_tangent_apply(F, idx, mu, dF, dP):
    """dP = A : dF for the isochoric neo-Hookean at the points idx (overwrites).

    A = mu J^-2/3 [I4 - 2/3 (F (x) F^-T + F^-T (x) F) + 2/9 I1 F^-T (x) F^-T + 1/3 I1 F^-T [x] F^-T]
    """
    nchunk = (idx.size + _CHUNK - 1) // _CHUNK
    for ch in numba.prange(nchunk):
        C = np.empty((3, 3))
        Fit = np.empty((3, 3))
        T = np.empty((3, 3))
        for n in range(ch * _CHUNK, min(idx.size, (ch + 1) * _CHUNK)):
            m = idx[n]
            f = F[m]
            d = dF[m]
            cof3(f, C)
            J = det3(f)
            for i in range(3):
                for j in range(3):
                    Fit[i, j] = C[i, j] / J
            I1 = 0.0
            a_tr = 0.0  # F^-T : dF
            f_d = 0.0  # F : dF
            for i in range(3):
                for j in range(3):
                    I1 += f[i, j] * f[i, j]
                    a_tr += Fit[i, j] * d[i, j]
                    f_d += f[i, j] * d[i, j]
            # F^-T dF^T F^-T
            for i in range(3):
                for j in range(3):
                    s = 0.0
                    for a in range(3):
                        for b in range(3):
                            s += Fit[i, a] * d[b, a] * Fit[b, j]
                    T[i, j] = s
            c = mu * J ** (-2.0 / 3.0)
            for i in range(3):
                for j in range(3):
                    dP[m, i, j] = c * (d[i, j] - 2.0 / 3.0 * (a_tr * f[i, j] + f_d * Fit[i, j])
                                       + 2.0 / 9.0 * I1 * a_tr * Fit[i, j] + I1 / 3.0 * T[i, j])


# -- kernels of the fused operators (fftmre.discretization.fe_fused, fourier): points in tiles --

@numba.njit(cache=True, parallel=True)
def isochoric_factor(F, mu_vox, nq, out):
    """out[m] = mu_e J^-2/3 at every point m of voxel e (the neo-Hookean prefactor; 0 where mu_e = 0)."""
    for m in numba.prange(F.shape[0]):
        mu = mu_vox[m // nq]
        out[m] = mu * det3(F[m]) ** (-2.0 / 3.0) if mu != 0.0 else 0.0


# Tiles: ``ws`` is a flat work array of blocks of 31 rows of TILE points each (row r of the block at
# offset q0 is ws[q0 + r * TILE : ... + TILE]): F_ij in rows 3 i + j, dF in 9 + (3 i + j), the output
# dP in 18 + (3 i + j), mu J^-2/3 in 27, a in 28, pt in 29, cof : dF in 30. With the row stride a
# compile-time constant every access is a constant distance from every other, so the loops below
# compile to SIMD without runtime alias checks (error_model="numpy": 1/J needs no zero test, which
# would also stop it). About 2x faster per point than the same code on separate 2-D arrays.
TILE = 32  # fe_fused and fourier compile it in as a constant: clear the numba cache after changing it
TILE_ROWS = 31


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")
def tile_cof_dot(ws, q0, L):
    """Row 30 = cof(F_k) : dF_k of the tile block at q0 (the linearized volume change of point k)."""
    w = ws[q0:q0 + TILE_ROWS * TILE]  # a view: constant offsets from its start (SIMD)
    for k in range(L):
        f00 = w[0 * TILE + k]
        f01 = w[1 * TILE + k]
        f02 = w[2 * TILE + k]
        f10 = w[3 * TILE + k]
        f11 = w[4 * TILE + k]
        f12 = w[5 * TILE + k]
        f20 = w[6 * TILE + k]
        f21 = w[7 * TILE + k]
        f22 = w[8 * TILE + k]
        w[30 * TILE + k] = ((f11 * f22 - f12 * f21) * w[9 * TILE + k]
                                  + (f12 * f20 - f10 * f22) * w[10 * TILE + k]
                                  + (f10 * f21 - f11 * f20) * w[11 * TILE + k]
                                  + (f02 * f21 - f01 * f22) * w[12 * TILE + k]
                                  + (f00 * f22 - f02 * f20) * w[13 * TILE + k]
                                  + (f01 * f20 - f00 * f21) * w[14 * TILE + k]
                                  + (f01 * f12 - f02 * f11) * w[15 * TILE + k]
                                  + (f02 * f10 - f00 * f12) * w[16 * TILE + k]
                                  + (f00 * f11 - f01 * f10) * w[17 * TILE + k])


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")
def tile_neohooke_pressure_tangent(ws, q0, L):
    """Rows 18-26 = c (isochoric neo-Hookean tangent / (mu J^-2/3)) : dF + a cof - pt dcof[dF] per point k.

    Same terms as neohooke_tangent_apply (c = mu J^-2/3) plus pressure_tangent_apply (a = gamma dc - dp,
    pt = p - gamma (Jbar - 1)), on a tile block of ``ws`` at q0 (see TILE).
    """
    w = ws[q0:q0 + TILE_ROWS * TILE]  # a view: constant offsets from its start (SIMD)
    for k in range(L):
        f00 = w[0 * TILE + k]
        f01 = w[1 * TILE + k]
        f02 = w[2 * TILE + k]
        f10 = w[3 * TILE + k]
        f11 = w[4 * TILE + k]
        f12 = w[5 * TILE + k]
        f20 = w[6 * TILE + k]
        f21 = w[7 * TILE + k]
        f22 = w[8 * TILE + k]
        d00 = w[9 * TILE + k]
        d01 = w[10 * TILE + k]
        d02 = w[11 * TILE + k]
        d10 = w[12 * TILE + k]
        d11 = w[13 * TILE + k]
        d12 = w[14 * TILE + k]
        d20 = w[15 * TILE + k]
        d21 = w[16 * TILE + k]
        d22 = w[17 * TILE + k]
        C00 = f11 * f22 - f12 * f21
        C01 = f12 * f20 - f10 * f22
        C02 = f10 * f21 - f11 * f20
        C10 = f02 * f21 - f01 * f22
        C11 = f00 * f22 - f02 * f20
        C12 = f01 * f20 - f00 * f21
        C20 = f01 * f12 - f02 * f11
        C21 = f02 * f10 - f00 * f12
        C22 = f00 * f11 - f01 * f10
        J = f00 * C00 + f01 * C01 + f02 * C02
        iJ = 1.0 / J
        I1 = (f00 * f00 + f01 * f01 + f02 * f02 + f10 * f10 + f11 * f11 + f12 * f12
              + f20 * f20 + f21 * f21 + f22 * f22)
        atr = (C00 * d00 + C01 * d01 + C02 * d02 + C10 * d10 + C11 * d11 + C12 * d12
               + C20 * d20 + C21 * d21 + C22 * d22) * iJ  # F^-T : dF
        fd = (f00 * d00 + f01 * d01 + f02 * d02 + f10 * d10 + f11 * d11 + f12 * d12
              + f20 * d20 + f21 * d21 + f22 * d22)
        # M = cof dF^T; F^-T dF^T F^-T = M cof / J^2
        M00 = C00 * d00 + C01 * d01 + C02 * d02
        M01 = C00 * d10 + C01 * d11 + C02 * d12
        M02 = C00 * d20 + C01 * d21 + C02 * d22
        M10 = C10 * d00 + C11 * d01 + C12 * d02
        M11 = C10 * d10 + C11 * d11 + C12 * d12
        M12 = C10 * d20 + C11 * d21 + C12 * d22
        M20 = C20 * d00 + C21 * d01 + C22 * d02
        M21 = C20 * d10 + C21 * d11 + C22 * d12
        M22 = C20 * d20 + C21 * d21 + C22 * d22
        # dcof[dF] = atr cof - (M cof) / J, so that the pressure terms join the neo-Hookean ones:
        # dP = c dF + kf F + kc cof + kt (M cof)
        cc = w[27 * TILE + k]
        pk = w[29 * TILE + k]
        kf = -2.0 / 3.0 * atr * cc
        kc = (2.0 / 9.0 * I1 * atr - 2.0 / 3.0 * fd) * iJ * cc + w[28 * TILE + k] - pk * atr
        kt = (I1 / 3.0 * iJ * cc + pk) * iJ
        w[18 * TILE + k] = cc * d00 + kf * f00 + kc * C00 + kt * (M00 * C00 + M01 * C10 + M02 * C20)
        w[19 * TILE + k] = cc * d01 + kf * f01 + kc * C01 + kt * (M00 * C01 + M01 * C11 + M02 * C21)
        w[20 * TILE + k] = cc * d02 + kf * f02 + kc * C02 + kt * (M00 * C02 + M01 * C12 + M02 * C22)
        w[21 * TILE + k] = cc * d10 + kf * f10 + kc * C10 + kt * (M10 * C00 + M11 * C10 + M12 * C20)
        w[22 * TILE + k] = cc * d11 + kf * f11 + kc * C11 + kt * (M10 * C01 + M11 * C11 + M12 * C21)
        w[23 * TILE + k] = cc * d12 + kf * f12 + kc * C12 + kt * (M10 * C02 + M11 * C12 + M12 * C22)
        w[24 * TILE + k] = cc * d20 + kf * f20 + kc * C20 + kt * (M20 * C00 + M21 * C10 + M22 * C20)
        w[25 * TILE + k] = cc * d21 + kf * f21 + kc * C21 + kt * (M20 * C01 + M21 * C11 + M22 * C21)
        w[26 * TILE + k] = cc * d22 + kf * f22 + kc * C22 + kt * (M20 * C02 + M21 * C12 + M22 * C22)


@numba.njit(cache=True)
def tile_stored_add(A, r, ws, q0, k):
    """dP rows of point k of the tile block at q0 += A[r] : dF (laws without a matrix-free kernel)."""
    for i in range(3):
        for j in range(3):
            s = 0.0
            for a in range(3):
                for b in range(3):
                    s += A[r, i, j, a, b] * ws[q0 + (9 + 3 * a + b) * TILE + k]
            ws[q0 + (18 + 3 * i + j) * TILE + k] += s


# -- per-voxel incompressibility: Lagrangian -p (Jbar - 1) + gamma/2 (Jbar - 1)^2 --

@numba.njit(cache=True, parallel=True)
def pressure_stress(F, vox, nq, w, p, gamma, P, Jbar):
    """P -= (p - gamma (Jbar - 1)) J F^-T at every point of the voxels vox; Jbar = sum_q w_q J_q.

    Jbar (per voxel, all voxels array) is written for the listed voxels.
    """
    nchunk = (vox.size + _CHUNK - 1) // _CHUNK
    for ch in numba.prange(nchunk):
        C = np.empty((3, 3))
        for n in range(ch * _CHUNK, min(vox.size, (ch + 1) * _CHUNK)):
            e = vox[n]
            jb = 0.0
            for q in range(nq):
                jb += w[q] * det3(F[e * nq + q])
            Jbar[e] = jb
            pt = p[e] - gamma[e] * (jb - 1.0)
            for q in range(nq):
                m = e * nq + q
                cof3(F[m], C)
                for i in range(3):
                    for j in range(3):
                        P[m, i, j] -= pt * C[i, j]


@numba.njit(cache=True, parallel=True)
def pressure_tangent_apply(F, vox, nq, w, p, gamma, Jbar, dF, dp, dP, dc):
    """Linearized pressure term at the voxels vox.

    dP += -pt dcof[dF] + gamma dc cof - dp cof, with pt = p - gamma (Jbar - 1) and
    dc = sum_q w_q cof : dF (the linearized voxel volume change), written to dc[e].
    """
    nchunk = (vox.size + _CHUNK - 1) // _CHUNK
    for ch in numba.prange(nchunk):
        C = np.empty((3, 3))
        dC = np.empty((3, 3))
        for n in range(ch * _CHUNK, min(vox.size, (ch + 1) * _CHUNK)):
            e = vox[n]
            s = 0.0
            for q in range(nq):
                m = e * nq + q
                cof3(F[m], C)
                t = 0.0
                for i in range(3):
                    for j in range(3):
                        t += C[i, j] * dF[m, i, j]
                s += w[q] * t
            dc[e] = s
            pt = p[e] - gamma[e] * (Jbar[e] - 1.0)
            a = gamma[e] * s - dp[e]
            for q in range(nq):
                m = e * nq + q
                cof3(F[m], C)
                dcof3(F[m], dF[m], dC)
                for i in range(3):
                    for j in range(3):
                        dP[m, i, j] += a * C[i, j] - pt * dC[i, j]


@numba.njit(cache=True, parallel=True)
def cofactors(F, out):
    """out[m] = J F^-T at every point."""
    for m in numba.prange(F.shape[0]):
        cof3(F[m], out[m])


@numba.njit(cache=True, parallel=True)
def jacobians(F, out):
    """out[m] = det F[m]."""
    for m in numba.prange(F.shape[0]):
        out[m] = det3(F[m])


# -- compressible neo-Hookean: W = mu/2 (J^-2/3 I1 - 3) + kappa/2 (ln J)^2 --

@numba.njit(cache=True, parallel=True)
def compressible_neohooke(F, idx, mu, kappa, P, A):
    """P and tangent A of the isochoric-split neo-Hookean at the points idx (A rows by idx order)."""
    nchunk = (idx.size + _CHUNK - 1) // _CHUNK
    for ch in numba.prange(nchunk):
        C = np.empty((3, 3))
        Fit = np.empty((3, 3))
        for n in range(ch * _CHUNK, min(idx.size, (ch + 1) * _CHUNK)):
            m = idx[n]
            f = F[m]
            J = det3(f)
            cof3(f, C)
            I1 = 0.0
            for i in range(3):
                for j in range(3):
                    Fit[i, j] = C[i, j] / J  # F^-T
                    I1 += f[i, j] * f[i, j]
            a = mu * J ** (-2.0 / 3.0)
            lnJ = np.log(J)
            for i in range(3):
                for j in range(3):
                    P[m, i, j] = a * (f[i, j] - I1 / 3.0 * Fit[i, j]) + kappa * lnJ * Fit[i, j]
            for i in range(3):
                for j in range(3):
                    for k in range(3):
                        for l in range(3):
                            v = a * ((1.0 if (i == k and j == l) else 0.0)
                                     - 2.0 / 3.0 * (f[i, j] * Fit[k, l] + Fit[i, j] * f[k, l])
                                     + 2.0 / 9.0 * I1 * Fit[i, j] * Fit[k, l]
                                     + I1 / 3.0 * Fit[i, l] * Fit[k, j])
                            v += kappa * (Fit[i, j] * Fit[k, l] - lnJ * Fit[i, l] * Fit[k, j])
                            A[n, i, j, k, l] = v


# -- Saint-Venant-Kirchhoff: W = lambda/2 (tr E)^2 + mu E:E --

@numba.njit(cache=True, parallel=True)
def saint_venant_kirchhoff(F, idx, lam, mu, P, A):
    """P = F S, S = lambda tr(E) I + 2 mu E, and its tangent at the points idx."""
    nchunk = (idx.size + _CHUNK - 1) // _CHUNK
    for ch in numba.prange(nchunk):
        S = np.empty((3, 3))
        FFt = np.empty((3, 3))
        for n in range(ch * _CHUNK, min(idx.size, (ch + 1) * _CHUNK)):
            m = idx[n]
            f = F[m]
            for i in range(3):
                for j in range(3):
                    c = 0.0  # (F^T F)_ij
                    b = 0.0  # (F F^T)_ij
                    for k in range(3):
                        c += f[k, i] * f[k, j]
                        b += f[i, k] * f[j, k]
                    S[i, j] = mu * (c - (1.0 if i == j else 0.0))  # 2 mu E
                    FFt[i, j] = b
            trE = 0.5 * (FFt[0, 0] + FFt[1, 1] + FFt[2, 2] - 3.0)  # tr E = (tr F F^T - 3)/2
            for i in range(3):
                S[i, i] += lam * trE
            for i in range(3):
                for j in range(3):
                    c = 0.0
                    for k in range(3):
                        c += f[i, k] * S[k, j]
                    P[m, i, j] = c
            for i in range(3):
                for j in range(3):
                    for k in range(3):
                        for l in range(3):
                            v = lam * f[i, j] * f[k, l] + mu * f[i, l] * f[k, j]
                            if i == k:
                                v += S[l, j]
                            if j == l:
                                v += mu * FFt[i, k]
                            A[n, i, j, k, l] = v


@numba.njit(cache=True, parallel=True)
def stored_tangent_apply(A, idx, dF, dP, accumulate):
    """dP[idx[n]] (+)= A[n] : dF[idx[n]] for a tangent stored per point of a phase."""
    for n in numba.prange(idx.size):
        m = idx[n]
        for i in range(3):
            for j in range(3):
                s = 0.0
                for k in range(3):
                    for l in range(3):
                        s += A[n, i, j, k, l] * dF[m, k, l]
                if accumulate:
                    dP[m, i, j] += s
                else:
                    dP[m, i, j] = s


# -- stored tangents as flat rows: full (81 entries, A[3 i + j, 3 k + l] row-major) or, for a symmetric
# tangent, its upper triangle (45 entries: 45 % less memory, the same action) --

def _sym_index():
    S = np.zeros((9, 9), np.int64)
    r = 0
    for a in range(9):
        for b in range(a, 9):
            S[a, b] = S[b, a] = r
            r += 1
    return S


SYM9 = _sym_index()  # entry of (3 i + j, 3 k + l) in a packed symmetric row


@numba.njit(cache=True, parallel=True)
def pack_symmetric(A, out):
    """out[n] = upper triangle of (A[n] + A[n]^T) / 2 (A (n, 3, 3, 3, 3) read as 9 x 9), the symmetric part."""
    for n in numba.prange(A.shape[0]):
        r = 0
        for a in range(9):
            for b in range(a, 9):
                out[n, r] = (A[n, a // 3, a % 3, b // 3, b % 3] + A[n, b // 3, b % 3, a // 3, a % 3]) * 0.5
                r += 1


@numba.njit(cache=True, inline="always")
def _flat_entry(A, n, a, b, sym):
    return A[n, SYM9[a, b]] if sym else A[n, 9 * a + b]


@numba.njit(cache=True, parallel=True)
def flat_tangent_apply(A, idx, dF, dP, accumulate, sym):
    """dP[idx[n]] (+)= A[n] : dF[idx[n]] for flat stored rows (sym: packed upper triangles)."""
    for n in numba.prange(idx.size):
        m = idx[n]
        for i in range(3):
            for j in range(3):
                s = 0.0
                for k in range(3):
                    for l in range(3):
                        s += _flat_entry(A, n, 3 * i + j, 3 * k + l, sym) * dF[m, k, l]
                if accumulate:
                    dP[m, i, j] += s
                else:
                    dP[m, i, j] = s


@numba.njit(cache=True)
def tile_flat_add(A, r, ws, q0, k, sym):
    """dP rows of point k of the tile block at q0 += A[r] : dF for a flat stored row (see flat_tangent_apply)."""
    for a in range(9):
        s = 0.0
        for b in range(9):
            s += _flat_entry(A, r, a, b, sym) * ws[q0 + (9 + b) * TILE + k]
        ws[q0 + (18 + a) * TILE + k] += s
