"""The magnetic energy of a whole RVE: Maxwell term everywhere, magnetization where chi > 0.

Used only when a load step applies a field (``H``, ``B`` or ``b``); a purely
mechanical run never builds it. Fields are scaled so that the magnetic and
mechanical energies share one unit: with the stress unit sigma0 (Pa),

    H0 = sqrt(sigma0 / mu0)  (A/m),   B0 = mu0 H0  (T),

the scaled vacuum permeability is 1 and |H| ~ 1 means a Maxwell stress ~ sigma0.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from . import magnetic as mk
from .material import MU0


@numba.njit(cache=True, parallel=True)
def coupled_tangent_apply(dPdF, dPdH, dBdH, dF, dH, dP, dB):
    """dP += dP/dF : dF + dP/dH . dH and dB = -dP/dH^T : dF + dB/dH . dH at every point.

    Physics: the Hessian of Psi_m(F, H), with dB/dF = -(dP/dH)^T (both mixed second derivatives).
    """
    M = dF.shape[0]
    for m in numba.prange(M):
        for i in range(3):
            bi = 0.0
            for k in range(3):
                bi += dBdH[m, i, k] * dH[m, k]
            for k in range(3):
                for l in range(3):
                    bi -= dPdH[m, k, l, i] * dF[m, k, l]
            dB[m, i] = bi
            for j in range(3):
                s = 0.0
                for k in range(3):
                    s += dPdH[m, i, j, k] * dH[m, k]
                    for l in range(3):
                        s += dPdF[m, i, j, k, l] * dF[m, k, l]
                dP[m, i, j] += s


@numba.njit(cache=True, parallel=True)
def magnetic_state(F, H, pts, chi, ms, P, B, S, add):
    """P, B of the magnetic energy at the points pts and the scalars S = (mu0 J (1+g), mu0 J g'/s, J psi_m).

    ``add``: P += P_mag (the total stress built in place, no per-point magnetic stress array), else P = P_mag.

    Physics: P = cc h (x) F^-1 h - J psi_m F^-T, B = cc F^-1 h (mu0 = 1), as magnetic_tangents; the
    three scalars are all the Hessian needs beyond F and H (see :func:`magnetic_tangent_action`).
    """
    n = pts.size
    nchunk = (n + 1023) // 1024
    for c in numba.prange(nchunk):
        Fi = np.empty((3, 3))
        h = np.empty(3)
        k = np.empty(3)
        for r in range(c * n // nchunk, (c + 1) * n // nchunk):
            m = pts[r]
            J = mk._kinematics(F, H, m, Fi, h, k)
            s2 = h[0] * h[0] + h[1] * h[1] + h[2] * h[2]
            a, gam, psi = mk.saturation_scalars(s2, chi, ms, 1.0)
            cc = J * a
            Jpsi = J * psi
            for i in range(3):
                for j in range(3):
                    v = cc * (h[i] * k[j]) - Jpsi * Fi[j, i]
                    if add:
                        P[m, i, j] += v
                    else:
                        P[m, i, j] = v
                B[m, i] = cc * k[i]
            S[m, 0] = cc
            S[m, 1] = J * gam
            S[m, 2] = Jpsi


@numba.njit(cache=True, parallel=True)
def magnetic_tangent_action(F, H, S, dF, dH, dP, dB):
    """dP += d2Psi/dF2 : dF + d2Psi/dFdH . dH and dB = linearized induction, matrix-free, at every point.

    Physics: the Hessian of magnetic_tangents contracted analytically (h = F^-T H, k = F^-1 h,
    Ci = F^-1 F^-T, t = h (x) k; S = (cc, cg, J psi) of :func:`magnetic_state`)::

        dP = cc [t tr(F^-1 dF) + F^-T (h.dF k) - (F^-T dF^T h) (x) k - h (x) F^-1 dF k - h (x) Ci dF^T h]
             - cg t (h.dF k) + J psi [(F^-1 dF F^-1)^T - F^-T tr(F^-1 dF)]
             + cg t (k.dH) + cc [(F^-T dH) (x) k + h (x) Ci dH - (k.dH) F^-T]
        dB = cc Ci dH + cg k (k.dH) - cg (h.dF k) k - cc [F^-1 dF k + Ci dF^T h - k tr(F^-1 dF)]
    """
    M = F.shape[0]
    nchunk = (M + 1023) // 1024
    for c in numba.prange(nchunk):
        Fi = np.empty((3, 3))
        h = np.empty(3)
        k = np.empty(3)
        X = np.empty((3, 3))
        for m in range(c * M // nchunk, (c + 1) * M // nchunk):
            mk._kinematics(F, H, m, Fi, h, k)
            cc = S[m, 0]
            cg = S[m, 1]
            Jpsi = S[m, 2]
            D = dF[m]
            e = dH[m]
            trFD = 0.0  # tr(F^-1 dF)
            tD = 0.0  # h . dF k
            for a in range(3):
                for b in range(3):
                    trFD += Fi[b, a] * D[a, b]
                    tD += h[a] * D[a, b] * k[b]
            ke = k[0] * e[0] + k[1] * e[1] + k[2] * e[2]
            # X = dF F^-1; av = F^-T dF^T h = X^T h; bv = F^-1 dF k; w = dF^T h; cv = Ci w
            for a in range(3):
                for b in range(3):
                    X[a, b] = D[a, 0] * Fi[0, b] + D[a, 1] * Fi[1, b] + D[a, 2] * Fi[2, b]
            av0 = X[0, 0] * h[0] + X[1, 0] * h[1] + X[2, 0] * h[2]
            av1 = X[0, 1] * h[0] + X[1, 1] * h[1] + X[2, 1] * h[2]
            av2 = X[0, 2] * h[0] + X[1, 2] * h[1] + X[2, 2] * h[2]
            Dk0 = D[0, 0] * k[0] + D[0, 1] * k[1] + D[0, 2] * k[2]
            Dk1 = D[1, 0] * k[0] + D[1, 1] * k[1] + D[1, 2] * k[2]
            Dk2 = D[2, 0] * k[0] + D[2, 1] * k[1] + D[2, 2] * k[2]
            w0 = D[0, 0] * h[0] + D[1, 0] * h[1] + D[2, 0] * h[2]
            w1 = D[0, 1] * h[0] + D[1, 1] * h[1] + D[2, 1] * h[2]
            w2 = D[0, 2] * h[0] + D[1, 2] * h[1] + D[2, 2] * h[2]
            # F^-T w and F^-T e, then Ci (.) = F^-1 (F^-T .)
            g0 = Fi[0, 0] * w0 + Fi[1, 0] * w1 + Fi[2, 0] * w2
            g1 = Fi[0, 1] * w0 + Fi[1, 1] * w1 + Fi[2, 1] * w2
            g2 = Fi[0, 2] * w0 + Fi[1, 2] * w1 + Fi[2, 2] * w2
            fe0 = Fi[0, 0] * e[0] + Fi[1, 0] * e[1] + Fi[2, 0] * e[2]
            fe1 = Fi[0, 1] * e[0] + Fi[1, 1] * e[1] + Fi[2, 1] * e[2]
            fe2 = Fi[0, 2] * e[0] + Fi[1, 2] * e[1] + Fi[2, 2] * e[2]
            av = (av0, av1, av2)
            fe = (fe0, fe1, fe2)
            for j in range(3):
                bj = Fi[j, 0] * Dk0 + Fi[j, 1] * Dk1 + Fi[j, 2] * Dk2
                cj = Fi[j, 0] * g0 + Fi[j, 1] * g1 + Fi[j, 2] * g2
                Cej = Fi[j, 0] * fe0 + Fi[j, 1] * fe1 + Fi[j, 2] * fe2
                dB[m, j] = cc * Cej + cg * k[j] * ke - cg * tD * k[j] - cc * (bj + cj - k[j] * trFD)
                for i in range(3):
                    tij = h[i] * k[j]
                    # (F^-1 dF F^-1)_ji = sum_a Fi[j, a] X[a, i]
                    FXji = Fi[j, 0] * X[0, i] + Fi[j, 1] * X[1, i] + Fi[j, 2] * X[2, i]
                    dP[m, i, j] += (cc * (tij * trFD + Fi[j, i] * tD - av[i] * k[j] - h[i] * bj - h[i] * cj)
                                    - cg * tij * tD + Jpsi * (FXji - Fi[j, i] * trFD)
                                    + cg * tij * ke + cc * (fe[i] * k[j] + h[i] * Cej - ke * Fi[j, i]))


class MagneticModel:
    """Magnetic stress, induction and tangents at all quadrature points (scaled units).

    Parameters
    ----------
    phases : list of (phase id, Material, voxel idx, point idx), as :class:`MechanicsModel` builds it
    n_points : total number of quadrature points
    stress_scale : sigma0 (Pa)
    """

    # the tangent is the matrix-free action of magnetic_tangent_action from (F, H) and the scalars S
    # of every point: a fused operator that compiles that arithmetic in may apply it instead
    # (fftmre.discretization.fe.fused_coupled)
    matrix_free = True

    def __init__(self, phases, n_points, stress_scale):
        self.scale = float(stress_scale)
        self.H0 = math.sqrt(self.scale / MU0)  # A/m
        self.B0 = MU0 * self.H0  # T
        self.groups = []
        for pid, mat, vox, pts in phases:
            chi = float(mat.chi)
            ms = float(mat.mu0_ms) / MU0 / self.H0 if chi > 0 else 0.0
            self.groups.append((pts, chi, ms))
        M = int(n_points)
        self.M = M
        # no per-point magnetic stress is kept (72 bytes a point): evaluate adds it into the total
        # stress, and stress() recomputes it for the output
        self.B = np.zeros((M, 3))
        # the Hessian is applied matrix-free from (F, H) and three scalars per point: 24 bytes a point
        # instead of the 936 of stored dP/dF, dP/dH, dB/dH, and faster than reading those back
        self.S = np.zeros((M, 3))
        self._F = self._H = None

    def evaluate(self, F, H, P):
        """P += P_mag(F, H); self.B = B(F, H); the state is kept for :meth:`tangent_apply`.

        F (M, 3, 3), H (M, 3) at all points (held by reference: they must not change before the
        tangent is applied); returns P (M, 3, 3), the total stress.
        """
        for pts, chi, ms in self.groups:
            magnetic_state(F, H, pts, chi, ms, P, self.B, self.S, True)
        self._F, self._H = F, H
        return P

    def stress(self):
        """The magnetic part of the stress (M, 3, 3) at the state of the last :meth:`evaluate` (a new array)."""
        P = np.zeros((self.M, 3, 3))
        B, S = np.empty_like(self.B), np.empty_like(self.S)  # the state's B, S stay as they are
        for pts, chi, ms in self.groups:
            magnetic_state(self._F, self._H, pts, chi, ms, P, B, S, False)
        return P

    def stored_tangents(self):
        """dP/dF, dP/dH, dB/dH at every point of the last state (reference and tests; allocates ~1 kB a point)."""
        M = self.M
        dPdF = np.empty((M, 3, 3, 3, 3))
        dPdH = np.empty((M, 3, 3, 3))
        dBdH = np.empty((M, 3, 3))
        for pts, chi, ms in self.groups:
            Fp = np.ascontiguousarray(self._F[pts])
            Hp = np.ascontiguousarray(self._H[pts])
            n = pts.size
            a, b, c = np.empty((n, 3, 3, 3, 3)), np.empty((n, 3, 3, 3)), np.empty((n, 3, 3))
            mk.magnetic_tangents(Fp, Hp, chi, ms, 1.0, np.empty_like(Fp), np.empty_like(Hp), a, b, c)
            dPdF[pts], dPdH[pts], dBdH[pts] = a, b, c
        return dPdF, dPdH, dBdH

    def tangent_apply(self, dF, dH, dP, dB):
        """dP += magnetic part of dP; dB = linearized induction (all points, state of the last evaluate)."""
        magnetic_tangent_action(self._F, self._H, self.S, dF, dH, dP, dB)
        return dB

    def reference_permeability(self):
        """Scaled permeability for the preconditioner: the vacuum's, which every phase exceeds or equals."""
        return 1.0
