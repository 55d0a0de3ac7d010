"""Saint-Venant-Kirchhoff: W = lambda/2 (tr E)^2 + mu E:E, E = (F^T F - I)/2, lambda = K - 2 mu / 3.

A purely elastic test material for comparisons with other codes, selected by
``Material(law="svk", K=...)``. A polynomial in F: defined at any F, also det F <= 0.
"""
from __future__ import annotations

import math

import numpy as np

from .. import neohooke as nh
from .base import Law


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
        nh.saint_venant_kirchhoff(F, pts, K - 2.0 * mu / 3.0, mu, P, A)
