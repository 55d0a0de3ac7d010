"""Compressible neo-Hookean: W = mu/2 (J^-2/3 I1 - 3) + kappa/2 (ln J)^2.

Selected by ``Material(law="neohooke", kappa=...)``; its tangent is stored per point
(docs/physics.md section 2).
"""
from __future__ import annotations

import numba
import numpy as np

from ..kinematics import CHUNK as _CHUNK
from ..kinematics import cof3, det3
from .base import Law
from .neohooke_incompressible import IncompressibleNeoHooke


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


class CompressibleNeoHooke(Law):
    name = "neohooke"

    def rest_bulk(self, material):
        return material.kappa

    def energy(self, F, material, scale):
        J = np.linalg.det(F)
        I1 = np.einsum("mij,mij->m", F, F)
        W = 0.5 * (material.mu / scale) * (J ** (-2.0 / 3.0) * I1 - 3.0)
        return W + 0.5 * material.kappa / scale * np.log(J) ** 2

    def stress(self, F, pts, material, scale, P, A):
        compressible_neohooke(F, pts, material.mu / scale, material.kappa / scale, P, A)


class NeoHookeFamily(Law):
    """The name "neohooke": incompressible without ``kappa``, compressible with it."""
    name = "neohooke"

    def __init__(self):
        self.incompressible_law = IncompressibleNeoHooke()
        self.compressible_law = CompressibleNeoHooke()

    def for_material(self, material):
        return self.incompressible_law if material.kappa is None else self.compressible_law
