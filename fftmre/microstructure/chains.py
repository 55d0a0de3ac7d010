"""Chain-like and perturbed-lattice microstructures.

Field-cured MREs form particle chains along the curing field; these
generators give the idealised building blocks (a straight, possibly tilted
chain; a BCC cell with a displaced centre particle) used to study how chain
orientation and particle proximity drive magnetostriction.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from .rve import RVE, _check_axis, _check_diameter, _check_fraction, _cube_edge, _grid_shape, _warn_fraction
from .voxelize import voxelize_spheres

__all__ = ["particle_chain", "bcc_offset"]

# Lattice translations around the minimum image; the nearest image other
# than a sphere itself is always among them.
_IMAGES = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=float)


def _min_surface_distance(centres: np.ndarray, radius: float, L: float):
    """Smallest surface-to-surface distance (m) between distinct spheres or images.

    Returns ``(distance, i, j)``; a sphere's own images count (``i == j``).
    """
    best = (math.inf, -1, -1)
    for i in range(len(centres)):
        d = centres - centres[i]
        # Reduce to the minimum image first so that the 27 translations
        # around it contain every candidate nearest image.
        d -= L * np.round(d / L)
        d = d[None, :, :] + L * _IMAGES[:, None, :]
        dist = np.sqrt(np.einsum("abk,abk->ab", d, d))
        # The untranslated copy of sphere i itself is not a neighbour.
        dist[13, i] = math.inf
        a, j = np.unravel_index(np.argmin(dist), dist.shape)
        if dist[a, j] - 2.0 * radius < best[0]:
            best = (float(dist[a, j] - 2.0 * radius), i, int(j))
    return best


def particle_chain(
    n,
    k: int = 3,
    *,
    volume_fraction: float,
    tilt_deg: float = 0.0,
    axis: int = 2,
    gap: float = 0.1,
    size: float = 1.0,
) -> RVE:
    """Straight chain of ``k`` equal spheres through the centre of a cubic cell.

    The chain direction is ``cos(t) e_axis + sin(t) e_other`` with
    ``t = tilt_deg`` and ``e_other`` the first axis other than ``axis``
    (axis 0 -> 1, 1 -> 0, 2 -> 0). Neighbouring spheres have a surface gap
    of ``gap * r``; the radius makes the continuum fraction equal to
    ``volume_fraction``: ``r = size (3 c / (4 pi k))^(1/3)``. The chain is
    centred on the cell centre, so periodic repetition makes an (untilted)
    chain of period ``size`` along ``axis``.

    Parameters
    ----------
    n : int or 3 ints
        Number of voxels per axis.
    k : int
        Number of spheres (>= 1).
    volume_fraction : float
        Continuum particle fraction, in (0, 1). Keyword-only.
    tilt_deg : float
        Tilt of the chain from ``axis`` (degrees).
    axis : int
        Nominal chain direction (0, 1 or 2).
    gap : float
        Surface gap between chain neighbours in units of the radius (> 0).
    size : float
        Cell edge (m).

    Raises
    ------
    ValueError
        Invalid arguments; a sphere overlapping or touching a periodic image
        of any sphere (the chain does not fit in the cell); particle diameter
        below 2 voxels.
    """
    if isinstance(k, bool) or int(k) != k or int(k) < 1:
        raise ValueError(f"k (number of spheres in the chain) must be an integer >= 1, got {k!r}")
    k = int(k)
    c = _check_fraction(volume_fraction)
    axis = _check_axis(axis)
    g = float(gap)
    if not (math.isfinite(g) and g > 0.0):
        raise ValueError(f"gap must be a positive number (in units of the radius), got {gap!r}")
    t = math.radians(float(tilt_deg))
    if not math.isfinite(t):
        raise ValueError(f"tilt_deg must be finite, got {tilt_deg!r}")
    shape = _grid_shape(n)
    L = _cube_edge(size)
    cell = (L, L, L)
    r = L * (3.0 * c / (4.0 * math.pi * k)) ** (1.0 / 3.0)
    other = min(a for a in range(3) if a != axis)
    direction = np.zeros(3)
    direction[axis] = math.cos(t)
    direction[other] = math.sin(t)
    spacing = (2.0 + g) * r
    offsets = (np.arange(k) - 0.5 * (k - 1)) * spacing
    centres = 0.5 * L + offsets[:, None] * direction[None, :]
    # Tolerate round-off so that a chain exactly commensurate with the cell
    # (images at the neighbour gap) is accepted.
    dist, i, j = _min_surface_distance(centres, r, L)
    if dist <= 1e-12 * L:
        who = "its own periodic image" if i == j else f"a periodic image of sphere {j}"
        raise ValueError(
            f"chain of {k} spheres (radius {r:.4g} m, gap {g} r, tilt {tilt_deg} deg) does not fit "
            f"in the cell of edge {L} m: sphere {i} touches or overlaps {who} "
            f"(surface distance {dist:.3g} m); use fewer spheres, a lower volume_fraction or a smaller gap"
        )
    _check_diameter(r, shape, cell)
    centres = np.mod(centres, L)
    radii = np.full(k, r)
    phase = voxelize_spheres(shape, cell, centres, radii)
    rve = RVE(
        phase=phase,
        size=cell,
        centres=centres,
        radii=radii,
        info={
            "generator": "particle_chain",
            "requested_volume_fraction": c,
            "k": k,
            "tilt_deg": float(tilt_deg),
            "axis": axis,
            "gap": g,
            "min_image_surface_distance": dist,
        },
    )
    _warn_fraction(c, rve.volume_fraction, "particle_chain")
    return rve


def bcc_offset(volume_fraction: float, n, offset=(0.0, 0.0, 0.0), size: float = 1.0) -> RVE:
    """BCC cell whose centre particle is displaced by ``offset``.

    The corner particle stays at the origin; the body-centre particle sits
    at ``(0.5 + dx, 0.5 + dy, 0.5 + dz) * size``. Both spheres have the BCC
    radius ``size (3 c / (8 pi))^(1/3)``, so the continuum fraction is
    ``volume_fraction`` whatever the offset. ``offset=(0, 0, 0)`` is
    :func:`lattice` ("bcc").

    Parameters
    ----------
    volume_fraction : float
        Continuum particle fraction, in (0, 1).
    n : int or 3 ints
        Number of voxels per axis.
    offset : 3 floats
        Displacement of the centre particle, in units of the cell edge.
    size : float
        Cell edge (m).

    Raises
    ------
    ValueError
        Invalid arguments; the two spheres (or their periodic images)
        overlap or touch; particle diameter below 2 voxels.
    """
    c = _check_fraction(volume_fraction)
    off = np.asarray(offset, dtype=float).reshape(-1)
    if off.shape != (3,) or not np.all(np.isfinite(off)):
        raise ValueError(f"offset must be 3 finite numbers (fractions of the cell edge), got {offset!r}")
    shape = _grid_shape(n)
    L = _cube_edge(size)
    cell = (L, L, L)
    r = L * (3.0 * c / (8.0 * math.pi)) ** (1.0 / 3.0)
    centres = np.array([(0.5 + off) * L, np.zeros(3)])
    dist, i, j = _min_surface_distance(centres, r, L)
    if dist <= 0.0:
        raise ValueError(
            f"bcc_offset with offset {tuple(off)} and volume_fraction {c}: particles overlap or touch "
            f"(sphere {i} and an image of sphere {j}, surface distance {dist:.3g} m); "
            "reduce the offset or the volume fraction"
        )
    _check_diameter(r, shape, cell)
    centres = np.mod(centres, L)
    radii = np.full(2, r)
    phase = voxelize_spheres(shape, cell, centres, radii)
    rve = RVE(
        phase=phase,
        size=cell,
        centres=centres,
        radii=radii,
        info={
            "generator": "bcc_offset",
            "requested_volume_fraction": c,
            "offset": tuple(float(v) for v in off),
            "min_image_surface_distance": dist,
        },
    )
    _warn_fraction(c, rve.volume_fraction, "bcc_offset")
    return rve
