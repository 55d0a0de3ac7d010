"""Saint-Venant-Kirchhoff: W = lambda/2 (tr E)^2 + mu E:E, E = (F^T F - I)/2, lambda = K - 2 mu / 3.

A purely elastic test material for comparisons with other codes, selected by
``Material(law="svk", K=...)``. A polynomial in F: defined at any F, also det F <= 0
(docs/physics.md section 2).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ..kinematics import CHUNK as _CHUNK
from .base import Law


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


class SaintVenantKirchhoff(Law):
    name = "svk"
    requires_positive_J = False

    def problems(self, material):
        out = []
        if material.K is None or not (math.isfinite(material.K) and material.K > 0):
            out.append("the 'svk' law needs a bulk modulus K > 0 (Pa)")
        if material.mu_v > 0 or material.chi > 0:
            out.append("the 'svk' law is a purely elastic test material (mu_v = chi = 0)")
        return out

    def rest_bulk(self, material):
        return material.K

    def energy(self, F, material, scale):
        mu = material.mu / scale
        lam = material.K / scale - 2.0 * mu / 3.0
        E = 0.5 * (np.einsum("mki,mkj->mij", F, F) - np.eye(3))
        trE = np.einsum("mii->m", E)
        return 0.5 * lam * trE ** 2 + mu * np.einsum("mij,mij->m", E, E)

    def stress(self, F, pts, material, scale, P, A):
        mu = material.mu / scale
        K = material.K / scale
        saint_venant_kirchhoff(F, pts, K - 2.0 * mu / 3.0, mu, P, A)
