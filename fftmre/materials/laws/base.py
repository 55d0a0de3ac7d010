"""What the solver asks of an elastic law: the interface every law in :mod:`fftmre.materials.laws` implements.

A law is a stateless object; its parameters are read from the :class:`fftmre.Material` it is given.
The solver works in scaled units: every modulus is divided by ``scale`` (Pa), and energies and
stresses come out in units of ``scale``. Arrays are point-major: F (n_points, 3, 3), F[m, i, j] =
dx_i/dX_j, P the first Piola-Kirchhoff stress, tangent A[n, i, j, k, l] = dP_ij / dF_kl.
"""
from __future__ import annotations

import numpy as np


class Law:
    """An elastic law of a phase.

    Attributes
    ----------
    name : str
        What ``Material.law`` says to select it (the registry key).
    incompressible : bool
        J = 1 is held by a per-voxel pressure (mixed u-p); the law's energy is then isochoric.
    matrix_free : bool
        The tangent is applied from F by :meth:`tangent_apply` (no storage); only the incompressible
        neo-Hookean law, whose kernel the fused operators compile in. Otherwise :meth:`stress` fills
        a stored tangent per point.
    requires_positive_J : bool
        The energy is undefined at det F <= 0 (a Newton trial there is rejected).
    """

    name = ""
    incompressible = False
    matrix_free = False
    requires_positive_J = True

    def for_material(self, material) -> "Law":
        """The law that acts for this material (a family of laws under one name picks its member)."""
        return self

    def problems(self, material):
        """What in ``material`` this law cannot use (checked at Material construction): messages, or
        (key, message) pairs naming the parameter at fault (a message alone is put on ``law``)."""
        return []

    def rest_shear(self, material) -> float:
        """Small-strain shear modulus of the elastic law at rest (Pa)."""
        return material.mu

    def rest_bulk(self, material):
        """Small-strain bulk modulus at rest (Pa); None for an incompressible law."""
        raise NotImplementedError

    def energy(self, F, material, scale):
        """Strain energy density W(F) (units of ``scale``) at every point of F (n, 3, 3) -> (n,)."""
        raise NotImplementedError

    def pressure_shift(self, F, material, scale):
        """What ``fields["pressure"]`` adds to the constraint's multiplier p at every point of F
        (n, 3, 3) -> (n,), units of ``scale``: the pressure of the law's own stress form (docs/physics.md
        section 4.5). Zero unless the law writes its stress with a pressure other than p; only
        incompressible laws have a multiplier."""
        return np.zeros(len(F))

    def stress(self, F, pts, material, scale, P, A):
        """Write P[pts] and, unless :attr:`matrix_free`, the tangent rows A[n] of point pts[n]."""
        raise NotImplementedError

    def tangent_apply(self, F, pts, material, scale, dF, dP):
        """dP[pts] = A : dF[pts] without a stored tangent (only for :attr:`matrix_free` laws)."""
        raise NotImplementedError(f"law {self.name!r} stores its tangent")
