"""Compressible neo-Hookean: W = mu/2 (J^-2/3 I1 - 3) + kappa/2 (ln J)^2.

Selected by ``Material(law="neohooke", kappa=...)``; its tangent is stored per point.
"""
from __future__ import annotations

import numpy as np

from .. import neohooke as nh
from .base import Law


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
        nh.compressible_neohooke(F, pts, material.mu / scale, material.kappa / scale, P, A)


class NeoHookeFamily(Law):
    """The name "neohooke": incompressible without ``kappa``, compressible with it."""
    name = "neohooke"

    def __init__(self):
        from .neohooke_incompressible import IncompressibleNeoHooke
        self.incompressible_law = IncompressibleNeoHooke()
        self.compressible_law = CompressibleNeoHooke()

    def for_material(self, material):
        return self.incompressible_law if material.kappa is None else self.compressible_law
