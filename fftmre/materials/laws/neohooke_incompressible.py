"""Incompressible neo-Hookean: W = mu/2 (J^-2/3 I1 - 3), J = 1 held by the per-voxel pressure.

The isochoric form gives at J = 1 the stress of mu/2 (I1 - 3) up to a hydrostatic term that the
pressure absorbs; unlike mu F - p J F^-T at every point its tangent has no negative dilatational
stiffness, which a per-voxel (mean-dilatation) constraint would leave uncontrolled inside the voxel.
Selected by ``Material(law="neohooke")`` with ``kappa=None``.
"""
from __future__ import annotations

import numpy as np

from .. import neohooke as nh
from .base import Law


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

    def stress(self, F, pts, material, scale, P, A):
        nh.neohooke_stress(F, pts, material.mu / scale, P)

    def tangent_apply(self, F, pts, material, scale, dF, dP):
        nh.neohooke_tangent_apply(F, pts, material.mu / scale, dF, dP)
