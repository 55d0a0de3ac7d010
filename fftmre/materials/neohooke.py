"""Kernels around the elastic laws: the fused operators' tile kernels of the incompressible
neo-Hookean with its pressure, the pressure term of the per-voxel incompressibility constraint, and
stored tangents (per point, or as flat rows). The laws' own kernels live in
:mod:`fftmre.materials.laws` and the kinematics (det, cofactor) in :mod:`fftmre.materials.kinematics`;
both are importable from here too.

Conventions: point-major arrays, F[m, i, j] = dx_i/dX_j, P[m, i, j], tangent
A[m, i, j, k, l] = dP_ij / dF_kl. Kernels act on the points listed in ``idx`` so
that each phase only touches its own points and pays only for its own law.
"""
from __future__ import annotations

import numba
import numpy as np


# moved to their own modules; named here as well, where the fused operators, the solver and the
# tests find them
from .kinematics import CHUNK as _CHUNK
from .kinematics import cof3, cofactors, dcof3, det3, jacobians  # noqa: F401
from .laws.neohooke_compressible import compressible_neohooke  # noqa: F401
from .laws.neohooke_incompressible import neohooke_stress, neohooke_tangent_apply  # noqa: F401
from .laws.svk import saint_venant_kirchhoff  # noqa: F401


# -- kernels of the fused operators (fftmre.discretization.fe.fused, fourier): points in tiles --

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
TILE = 32  # fe.fused and fourier compile it in as a constant: clear the numba cache after changing it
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
    """dP rows of point k of the tile block at q0 += A[r] : dF (laws without a matrix-free kernel; A the
    stored tangents as flat rows (n, 81), A[r, 9 (3 i + j) + 3 a + b] = dP_ij / dF_ab)."""
    _tile_full_add(A, r, ws, q0, k)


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


@numba.njit(cache=True, inline="always")
def _tile_packed_add(A, r, ws, q0, k):
    """dP rows of tile point k += S : dF, S the symmetric 9 x 9 whose upper triangle is the packed row A[r]."""
    # written out: the loop over (a, b) with a packed-index lookup ran 1.7x slower (bench/studies/VISCOUS_COST.md);
    # here each entry is read once and the nine sums are independent (the same sums, in the same order)
    a00, a01, a02, a03, a04 = A[r, 0], A[r, 1], A[r, 2], A[r, 3], A[r, 4]
    a05, a06, a07, a08 = A[r, 5], A[r, 6], A[r, 7], A[r, 8]
    a11, a12, a13, a14 = A[r, 9], A[r, 10], A[r, 11], A[r, 12]
    a15, a16, a17, a18 = A[r, 13], A[r, 14], A[r, 15], A[r, 16]
    a22, a23, a24, a25, a26, a27, a28 = A[r, 17], A[r, 18], A[r, 19], A[r, 20], A[r, 21], A[r, 22], A[r, 23]
    a33, a34, a35, a36, a37, a38 = A[r, 24], A[r, 25], A[r, 26], A[r, 27], A[r, 28], A[r, 29]
    a44, a45, a46, a47, a48 = A[r, 30], A[r, 31], A[r, 32], A[r, 33], A[r, 34]
    a55, a56, a57, a58 = A[r, 35], A[r, 36], A[r, 37], A[r, 38]
    a66, a67, a68 = A[r, 39], A[r, 40], A[r, 41]
    a77, a78 = A[r, 42], A[r, 43]
    a88 = A[r, 44]
    i = q0 + 9 * TILE + k
    d0, d1, d2 = ws[i], ws[i + TILE], ws[i + 2 * TILE]
    d3, d4, d5 = ws[i + 3 * TILE], ws[i + 4 * TILE], ws[i + 5 * TILE]
    d6, d7, d8 = ws[i + 6 * TILE], ws[i + 7 * TILE], ws[i + 8 * TILE]
    o = q0 + 18 * TILE + k
    ws[o] += a00 * d0 + a01 * d1 + a02 * d2 + a03 * d3 + a04 * d4 + a05 * d5 + a06 * d6 + a07 * d7 + a08 * d8
    ws[o + 1 * TILE] += a01 * d0 + a11 * d1 + a12 * d2 + a13 * d3 + a14 * d4 + a15 * d5 + a16 * d6 + a17 * d7 + a18 * d8
    ws[o + 2 * TILE] += a02 * d0 + a12 * d1 + a22 * d2 + a23 * d3 + a24 * d4 + a25 * d5 + a26 * d6 + a27 * d7 + a28 * d8
    ws[o + 3 * TILE] += a03 * d0 + a13 * d1 + a23 * d2 + a33 * d3 + a34 * d4 + a35 * d5 + a36 * d6 + a37 * d7 + a38 * d8
    ws[o + 4 * TILE] += a04 * d0 + a14 * d1 + a24 * d2 + a34 * d3 + a44 * d4 + a45 * d5 + a46 * d6 + a47 * d7 + a48 * d8
    ws[o + 5 * TILE] += a05 * d0 + a15 * d1 + a25 * d2 + a35 * d3 + a45 * d4 + a55 * d5 + a56 * d6 + a57 * d7 + a58 * d8
    ws[o + 6 * TILE] += a06 * d0 + a16 * d1 + a26 * d2 + a36 * d3 + a46 * d4 + a56 * d5 + a66 * d6 + a67 * d7 + a68 * d8
    ws[o + 7 * TILE] += a07 * d0 + a17 * d1 + a27 * d2 + a37 * d3 + a47 * d4 + a57 * d5 + a67 * d6 + a77 * d7 + a78 * d8
    ws[o + 8 * TILE] += a08 * d0 + a18 * d1 + a28 * d2 + a38 * d3 + a48 * d4 + a58 * d5 + a68 * d6 + a78 * d7 + a88 * d8


@numba.njit(cache=True, inline="always")
def _tile_full_add(A, r, ws, q0, k):
    """dP rows of tile point k += A[r] : dF for a full row (A[r, 9 a + b] = dP_a / dF_b)."""
    # written out like the packed one: with the loop here instead, tile_flat_add compiled both paths
    # slower (packed 20 ms against 14 on 210000 rows; the same sums in the same order either way)
    i = q0 + 9 * TILE + k
    d0, d1, d2 = ws[i], ws[i + TILE], ws[i + 2 * TILE]
    d3, d4, d5 = ws[i + 3 * TILE], ws[i + 4 * TILE], ws[i + 5 * TILE]
    d6, d7, d8 = ws[i + 6 * TILE], ws[i + 7 * TILE], ws[i + 8 * TILE]
    o = q0 + 18 * TILE + k
    ws[o] += (A[r, 0] * d0 + A[r, 1] * d1 + A[r, 2] * d2 + A[r, 3] * d3 + A[r, 4] * d4
              + A[r, 5] * d5 + A[r, 6] * d6 + A[r, 7] * d7 + A[r, 8] * d8)
    ws[o + 1 * TILE] += (A[r, 9] * d0 + A[r, 10] * d1 + A[r, 11] * d2 + A[r, 12] * d3 + A[r, 13] * d4
                         + A[r, 14] * d5 + A[r, 15] * d6 + A[r, 16] * d7 + A[r, 17] * d8)
    ws[o + 2 * TILE] += (A[r, 18] * d0 + A[r, 19] * d1 + A[r, 20] * d2 + A[r, 21] * d3 + A[r, 22] * d4
                         + A[r, 23] * d5 + A[r, 24] * d6 + A[r, 25] * d7 + A[r, 26] * d8)
    ws[o + 3 * TILE] += (A[r, 27] * d0 + A[r, 28] * d1 + A[r, 29] * d2 + A[r, 30] * d3 + A[r, 31] * d4
                         + A[r, 32] * d5 + A[r, 33] * d6 + A[r, 34] * d7 + A[r, 35] * d8)
    ws[o + 4 * TILE] += (A[r, 36] * d0 + A[r, 37] * d1 + A[r, 38] * d2 + A[r, 39] * d3 + A[r, 40] * d4
                         + A[r, 41] * d5 + A[r, 42] * d6 + A[r, 43] * d7 + A[r, 44] * d8)
    ws[o + 5 * TILE] += (A[r, 45] * d0 + A[r, 46] * d1 + A[r, 47] * d2 + A[r, 48] * d3 + A[r, 49] * d4
                         + A[r, 50] * d5 + A[r, 51] * d6 + A[r, 52] * d7 + A[r, 53] * d8)
    ws[o + 6 * TILE] += (A[r, 54] * d0 + A[r, 55] * d1 + A[r, 56] * d2 + A[r, 57] * d3 + A[r, 58] * d4
                         + A[r, 59] * d5 + A[r, 60] * d6 + A[r, 61] * d7 + A[r, 62] * d8)
    ws[o + 7 * TILE] += (A[r, 63] * d0 + A[r, 64] * d1 + A[r, 65] * d2 + A[r, 66] * d3 + A[r, 67] * d4
                         + A[r, 68] * d5 + A[r, 69] * d6 + A[r, 70] * d7 + A[r, 71] * d8)
    ws[o + 8 * TILE] += (A[r, 72] * d0 + A[r, 73] * d1 + A[r, 74] * d2 + A[r, 75] * d3 + A[r, 76] * d4
                         + A[r, 77] * d5 + A[r, 78] * d6 + A[r, 79] * d7 + A[r, 80] * d8)


@numba.njit(cache=True)
def tile_flat_add(A, r, ws, q0, k, sym):
    """dP rows of point k of the tile block at q0 += A[r] : dF for a flat stored row (see flat_tangent_apply)."""
    if sym:
        _tile_packed_add(A, r, ws, q0, k)
    else:
        _tile_full_add(A, r, ws, q0, k)
