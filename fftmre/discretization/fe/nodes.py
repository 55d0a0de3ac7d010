"""Nodes of the Q1 voxel grid: node (i, j, k) is the corner shared by the voxels (i, j, k) - a,
a in {0, 1}^3, so nodal and voxel fields have the same shape on a periodic grid (docs/physics.md
section 8.1)."""
from __future__ import annotations

import numpy as np

_CORNERS = np.array([(a1, a2, a3) for a1 in (0, 1) for a2 in (0, 1) for a3 in (0, 1)], dtype=np.int64)


def node_max(voxel_values):
    """Per node, the largest value of the 8 voxels that share it (periodic; same shape)."""
    v = np.asarray(voxel_values)
    out = v.copy()
    for o in _CORNERS:  # node (i,j,k) is corner o of voxel (i,j,k) - o
        np.maximum(out, np.roll(v, tuple(o), axis=(0, 1, 2)), out=out)
    return out


def corner_sum(node_values):
    """Per voxel, the sum of its 8 corner nodes' values (periodic; same shape, int for bool input)."""
    v = np.asarray(node_values)
    out = np.zeros(v.shape, dtype=np.int64 if v.dtype == bool else v.dtype)
    for o in _CORNERS:  # voxel (i,j,k) has node (i,j,k) + o
        out += np.roll(v, tuple(-x for x in o), axis=(0, 1, 2))
    return out
