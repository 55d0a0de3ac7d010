"""Microstructure generators for fftmre: periodic voxel RVEs of MREs.

Every generator returns an :class:`RVE` (int8 phase map, cell size in m and,
for sphere-based geometries, the exact centres and radii). Geometry
convention: voxel ``(i, j, k)`` has its centre at ``((i + .5) h1, (j + .5)
h2, (k + .5) h3)`` with ``h = size / shape``; all cells are periodic.
"""

from .chains import bcc_offset, particle_chain
from .contact import ContactWarning, first_contact
from .lattices import laminate, lattice, single_sphere
from .partial_volume import (AUTO_PARTIAL_VOLUME, MIXING_RULES, RESOLVED_GAP_VOXELS, VOXELISATIONS, PartialVolume,
                             choose_voxelisation, closest_gap_voxels, mix_modulus, partial_volume, represented_fraction,
                             voxelised)
from .random import random_spheres
from .rve import RVE, UnresolvedGapWarning, VoxelFractionWarning, rotation90_matrix
from .voxelize import sphere_volume_fractions, voxelize_spheres

__all__ = [
    "AUTO_PARTIAL_VOLUME",
    "ContactWarning",
    "MIXING_RULES",
    "PartialVolume",
    "RESOLVED_GAP_VOXELS",
    "RVE",
    "VOXELISATIONS",
    "VoxelFractionWarning",
    "UnresolvedGapWarning",
    "bcc_offset",
    "choose_voxelisation",
    "closest_gap_voxels",
    "first_contact",
    "laminate",
    "lattice",
    "mix_modulus",
    "partial_volume",
    "particle_chain",
    "random_spheres",
    "represented_fraction",
    "rotation90_matrix",
    "single_sphere",
    "sphere_volume_fractions",
    "voxelised",
    "voxelize_spheres",
]
