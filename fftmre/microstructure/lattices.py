"""Periodic lattice microstructures: cubic sphere lattices and laminates.

These are the reference geometries of MRE homogenisation: their effective
magneto-mechanical response is known from the literature and they isolate
the effect of particle arrangement at fixed volume fraction.
"""

from __future__ import annotations

import math

import numpy as np

from .rve import (
    RVE,
    _check_axis,
    _check_diameter,
    _check_fraction,
    _cube_edge,
    _grid_shape,
    _warn_fraction,
)
from .voxelize import voxelize_spheres

__all__ = ["lattice", "single_sphere", "laminate", "LATTICE_SITES", "TOUCHING_LIMITS"]

# Sphere centres in units of the cell edge. SC and FCC are shifted so that
# one sphere sits at the cell centre and none is cut by the boundary more
# than necessary; BCC keeps its corner site (shared by the 8 corners).
LATTICE_SITES = {
    "sc": np.array([[0.5, 0.5, 0.5]]),
    "bcc": np.array([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0]]),
    "fcc": np.array([[0.5, 0.5, 0.5], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5]]),
}

# Continuum volume fraction at which nearest neighbours touch.
TOUCHING_LIMITS = {
    "sc": math.pi / 6.0,
    "bcc": math.pi * math.sqrt(3.0) / 8.0,
    "fcc": math.pi * math.sqrt(2.0) / 6.0,
}

_LIMIT_TEXT = {"sc": "pi/6", "bcc": "pi*sqrt(3)/8", "fcc": "pi*sqrt(2)/6"}


def _kind(kind) -> str:
    k = str(kind).strip().lower()
    if k not in LATTICE_SITES:
        raise ValueError(f"unknown lattice kind {kind!r}; valid kinds are 'sc', 'bcc', 'fcc'")
    return k


def _radius(volume_fraction: float, n_spheres: int, edge: float) -> float:
    """Radius (m) of ``n_spheres`` equal spheres filling ``volume_fraction`` of a cube."""
    return edge * (3.0 * volume_fraction / (4.0 * math.pi * n_spheres)) ** (1.0 / 3.0)


def lattice(kind: str, volume_fraction: float, n, size: float = 1.0) -> RVE:
    """Cubic unit cell of a simple, body-centred or face-centred cubic lattice.

    The cell of edge ``size`` holds 1 (sc), 2 (bcc) or 4 (fcc) equal spheres
    whose radius makes the *continuum* volume fraction equal to
    ``volume_fraction``; the voxelised fraction is ``RVE.volume_fraction``.

    Sites (in units of ``size``): sc at the cell centre; bcc at the centre
    and the corner; fcc at the centre and the three face-centre-equivalent
    sites ``(.5, 0, 0), (0, .5, 0), (0, 0, .5)``.

    Parameters
    ----------
    kind : {"sc", "bcc", "fcc"}
        Lattice type, case-insensitive.
    volume_fraction : float
        Continuum particle volume fraction, in (0, touching limit).
    n : int or 3 ints
        Number of voxels per axis.
    size : float
        Cell edge (m).

    Returns
    -------
    RVE with ``centres`` (m) and ``radii`` (m) of the spheres.

    Raises
    ------
    ValueError
        Unknown kind; fraction outside (0, 1) or at/above the touching
        limit (sc pi/6, bcc pi*sqrt(3)/8, fcc pi*sqrt(2)/6); particle
        diameter below 2 voxels.

    Warns
    -----
    VoxelFractionWarning
        If the voxelised fraction differs from the request by > 10 %.
    """
    kind = _kind(kind)
    c = _check_fraction(volume_fraction)
    limit = TOUCHING_LIMITS[kind]
    if c >= limit:
        raise ValueError(
            f"volume_fraction {c} is at or above the touching limit of the {kind} lattice, "
            f"{_LIMIT_TEXT[kind]} = {limit:.6f}; the spheres would overlap"
        )
    shape = _grid_shape(n)
    a = _cube_edge(size)
    cell = (a, a, a)
    sites = LATTICE_SITES[kind]
    r = _radius(c, len(sites), a)
    _check_diameter(r, shape, cell)
    centres = sites * a
    radii = np.full(len(sites), r)
    phase = voxelize_spheres(shape, cell, centres, radii)
    rve = RVE(
        phase=phase,
        size=cell,
        centres=centres,
        radii=radii,
        info={"generator": "lattice", "kind": kind, "requested_volume_fraction": c},
    )
    _warn_fraction(c, rve.volume_fraction, f"{kind} lattice")
    return rve


def single_sphere(volume_fraction: float, n, size: float = 1.0) -> RVE:
    """One sphere at the centre of a cubic cell of edge ``size`` (m).

    Geometrically the sc lattice; the sphere radius is
    ``size * (3 c / (4 pi))^(1/3)`` so that the continuum fraction equals
    ``volume_fraction`` (which must be below pi/6, where the sphere touches
    its periodic images). Same errors and warning as :func:`lattice`.
    """
    rve = lattice("sc", volume_fraction, n, size)
    rve.info["generator"] = "single_sphere"
    return rve


def laminate(volume_fraction: float, n, normal: int = 2, size=1.0) -> RVE:
    """Periodic two-phase laminate with layers normal to axis ``normal``.

    A single particle layer of ``m = round(volume_fraction * n_normal)``
    (half up) voxel planes is centred in the cell (planes ``(n_normal - m) // 2`` to
    ``(n_normal - m) // 2 + m - 1``); the rest is matrix. The voxelised
    fraction ``m / n_normal`` is exact for the laminate that is built and is
    the one to use when comparing with the analytical laminate bounds; it is
    reported as ``RVE.volume_fraction`` and in ``info``.

    Parameters
    ----------
    volume_fraction : float
        Requested particle fraction, in (0, 1).
    n : int or 3 ints
        Number of voxels per axis.
    normal : int
        Lamination direction (0, 1 or 2).
    size : float or 3 floats
        Cell edge lengths (m).

    Raises
    ------
    ValueError
        Fraction outside (0, 1), or rounding to no plane or to all planes.

    Warns
    -----
    VoxelFractionWarning
        If ``m / n_normal`` differs from the request by > 10 %.
    """
    c = _check_fraction(volume_fraction)
    shape = _grid_shape(n)
    normal = _check_axis(normal)
    nn = shape[normal]
    # Half-up rounding, so that the result does not depend on the parity
    # rule of round().
    m = int(math.floor(c * nn + 0.5))
    if m == 0:
        raise ValueError(
            f"laminate with volume_fraction {c} on {nn} planes along axis {normal} rounds to 0 "
            f"particle planes; use n >= {math.ceil(0.5 / c)} along that axis"
        )
    if m == nn:
        raise ValueError(
            f"laminate with volume_fraction {c} on {nn} planes along axis {normal} rounds to all "
            f"{nn} planes (no matrix left); use n >= {math.floor(0.5 / (1.0 - c)) + 1} along that axis"
        )
    start = (nn - m) // 2
    phase = np.zeros(shape, dtype=np.int8)
    index = [slice(None)] * 3
    index[normal] = slice(start, start + m)
    phase[tuple(index)] = 1
    rve = RVE(
        phase=phase,
        size=size,
        info={
            "generator": "laminate",
            "normal": normal,
            "requested_volume_fraction": c,
            "particle_planes": (start, start + m),
            "volume_fraction": m / nn,
        },
    )
    _warn_fraction(c, rve.volume_fraction, "laminate")
    return rve
