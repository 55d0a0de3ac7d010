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
