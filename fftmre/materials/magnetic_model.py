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


class MagneticModel:
    """Magnetic stress, induction and tangents at all quadrature points (scaled units).

    Parameters
    ----------
    phases : list of (phase id, Material, voxel idx, point idx), as :class:`MechanicsModel` builds it
    n_points : total number of quadrature points
    stress_scale : sigma0 (Pa)
    """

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
        self.P = np.zeros((M, 3, 3))
        self.B = np.zeros((M, 3))
        self.dPdF = np.zeros((M, 3, 3, 3, 3))
        self.dPdH = np.zeros((M, 3, 3, 3))
        self.dBdH = np.zeros((M, 3, 3))

    def evaluate(self, F, H, P):
        """P += P_mag(F, H); self.B = B(F, H); tangents stored for :meth:`tangent_apply`.

        F (M, 3, 3), H (M, 3) at all points; returns the magnetic part of the stress (M, 3, 3).
        """
        for pts, chi, ms in self.groups:
            Fp = np.ascontiguousarray(F[pts])
            Hp = np.ascontiguousarray(H[pts])
            Pm = np.empty_like(Fp)
            Bm = np.empty_like(Hp)
            dPdF = np.empty((pts.size, 3, 3, 3, 3))
            dPdH = np.empty((pts.size, 3, 3, 3))
            dBdH = np.empty((pts.size, 3, 3))
            mk.magnetic_tangents(Fp, Hp, chi, ms, 1.0, Pm, Bm, dPdF, dPdH, dBdH)
            self.P[pts] = Pm
            self.B[pts] = Bm
            self.dPdF[pts] = dPdF
            self.dPdH[pts] = dPdH
            self.dBdH[pts] = dBdH
        P += self.P
        return self.P

    def tangent_apply(self, dF, dH, dP, dB):
        """dP += magnetic part of dP; dB = linearized induction (all points)."""
        coupled_tangent_apply(self.dPdF, self.dPdH, self.dBdH, dF, dH, dP, dB)
        return dB

    def reference_permeability(self):
        """Scaled permeability for the preconditioner: the vacuum's, which every phase exceeds or equals."""
        return 1.0
