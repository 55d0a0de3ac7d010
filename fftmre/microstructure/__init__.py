"""Microstructure generators for fftmre: periodic voxel RVEs of MREs.

Every generator returns an :class:`RVE` (int8 phase map, cell size in m and,
for sphere-based geometries, the exact centres and radii). Geometry
convention: voxel ``(i, j, k)`` has its centre at ``((i + .5) h1, (j + .5)
h2, (k + .5) h3)`` with ``h = size / shape``; all cells are periodic.
"""

from .chains import bcc_offset, particle_chain
from .contact import ContactWarning, first_contact
from .lattices import laminate, lattice, single_sphere
from .partial_volume import MIXING_RULES, PartialVolume, mix_modulus, partial_volume
from .random import random_spheres
from .rve import RVE, UnresolvedGapWarning, VoxelFractionWarning, rotation90_matrix
from .voxelize import sphere_volume_fractions, voxelize_spheres

__all__ = [
    "ContactWarning",
    "MIXING_RULES",
    "PartialVolume",
    "RVE",
    "VoxelFractionWarning",
    "UnresolvedGapWarning",
    "bcc_offset",
    "first_contact",
    "laminate",
    "lattice",
    "mix_modulus",
    "partial_volume",
    "particle_chain",
    "random_spheres",
    "rotation90_matrix",
    "single_sphere",
    "sphere_volume_fractions",
    "voxelize_spheres",
]
