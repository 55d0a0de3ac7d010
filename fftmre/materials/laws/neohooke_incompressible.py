"""Incompressible neo-Hookean: W = mu/2 (J^-2/3 I1 - 3), J = 1 held by the per-voxel pressure.

The isochoric form gives at J = 1 the stress of mu/2 (I1 - 3) up to a hydrostatic term that the
pressure absorbs; unlike mu F - p J F^-T at every point its tangent has no negative dilatational
stiffness, which a per-voxel (mean-dilatation) constraint would leave uncontrolled inside the voxel.
Selected by ``Material(law="neohooke")`` with ``kappa=None``. The equations: docs/physics.md
sections 2 and 4.
"""
from __future__ import annotations

import numba
import numpy as np

from ..kinematics import CHUNK as _CHUNK
from ..kinematics import cof3, det3
from .base import Law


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


class IncompressibleNeoHooke(Law):
    name = "neohooke"
    incompressible = True
    matrix_free = True

    def rest_bulk(self, material):
        return None

    def energy(self, F, material, scale):
        J = np.linalg.det(F)
        I1 = np.einsum("mij,mij->m", F, F)
        return 0.5 * (material.mu / scale) * (J ** (-2.0 / 3.0) * I1 - 3.0)

    def pressure_shift(self, F, material, scale):
        # the study writes P = mu F - p_paper J F^-T; the isochoric energy gives the same stress with
        # p_paper = p + mu J^-2/3 I1 / 3 (docs/physics.md section 4.5)
        J = np.linalg.det(F)
        I1 = (F ** 2).sum(axis=(1, 2))
        return (material.mu / scale) * (J ** (-2.0 / 3.0) * I1 / 3.0)

    def stress(self, F, pts, material, scale, P, A):
        neohooke_stress(F, pts, material.mu / scale, P)

    def tangent_apply(self, F, pts, material, scale, dF, dP):
        neohooke_tangent_apply(F, pts, material.mu / scale, dF, dP)
