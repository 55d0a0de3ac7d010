"""Voxelisation of periodic sphere packings.

Two representations are offered:

* :func:`voxelize_spheres` -- a phase map, voxel ``(i, j, k)`` belongs to a
  particle when its centre ``((i + .5) h1, (j + .5) h2, (k + .5) h3)`` lies
  inside (distance <= radius) any periodic image of any sphere.
* :func:`sphere_volume_fractions` -- the particle volume fraction of every
  voxel estimated from ``s^3`` regularly spaced sub-samples, for
  composite-voxel (Voigt/Reuss/laminate) mixing rules in the solver.

Both work sphere by sphere on the voxel bounding box of each sphere, so the
cost scales with the particle volume and not with ``grid size x particles``.
Overlapping spheres give their union.
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import numpy as np
from numba import njit

__all__ = ["voxelize_spheres", "sphere_volume_fractions"]

# Largest phase id representable in the int8 phase map.
_MAX_PHASE_ID = int(np.iinfo(np.int8).max)


def _grid_shape(n) -> tuple[int, int, int]:
    """Normalise a grid specification (int or 3 ints) to a 3-tuple."""
    if isinstance(n, (Integral, np.integer)) and not isinstance(n, bool):
        shape = (int(n),) * 3
    else:
        try:
            items = tuple(n)
        except TypeError:
            raise ValueError(
                f"grid size n must be an int or a sequence of 3 ints, got {n!r}"
            ) from None
        if len(items) != 3 or not all(
            isinstance(v, (Integral, np.integer)) and not isinstance(v, bool)
            for v in items
        ):
            raise ValueError(
                f"grid size n must be an int or a sequence of 3 ints, got {n!r}"
            )
        shape = tuple(int(v) for v in items)
    if min(shape) < 1:
        raise ValueError(f"grid size n must be >= 1 along every axis, got {shape}")
    return shape  # type: ignore[return-value]


def _cell_size(size) -> tuple[float, float, float]:
    """Normalise a physical cell size (scalar or 3 values, m) to a 3-tuple."""
    if size is None:
        return (1.0, 1.0, 1.0)
    if isinstance(size, (Real, np.floating, np.integer)) and not isinstance(size, bool):
        vals = (float(size),) * 3
    else:
        try:
            vals = tuple(float(v) for v in size)
        except (TypeError, ValueError):
            raise ValueError(
                f"size must be a positive number or 3 positive numbers (m), got {size!r}"
            ) from None
        if len(vals) != 3:
            raise ValueError(
                f"size must be a positive number or 3 positive numbers (m), got {size!r}"
            )
    if not all(math.isfinite(v) and v > 0.0 for v in vals):
        raise ValueError(f"size must be positive and finite along every axis, got {vals}")
    return vals  # type: ignore[return-value]


def _check_spheres(centres, radii) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(centres, dtype=np.float64)
    if c.size == 0:
        c = np.zeros((0, 3))
    r = np.atleast_1d(np.asarray(radii, dtype=np.float64)).reshape(-1)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"centres must have shape (k, 3), got {c.shape}")
    if r.shape[0] == 1 and c.shape[0] > 1:
        # A single radius for all spheres is the common monodisperse case.
        r = np.full(c.shape[0], r[0])
    if r.shape[0] != c.shape[0]:
        raise ValueError(f"radii must have one entry per centre: {r.shape[0]} radii for {c.shape[0]} centres")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))):
        raise ValueError("centres and radii must be finite")
    if np.any(r < 0):
        raise ValueError("radii must be >= 0")
    return np.ascontiguousarray(c), np.ascontiguousarray(r)


def _check_subvoxel(subvoxel) -> int:
    if isinstance(subvoxel, bool) or int(subvoxel) != subvoxel or int(subvoxel) < 1:
        raise ValueError(f"subvoxel must be an integer >= 1, got {subvoxel!r}")
    return int(subvoxel)


@njit(cache=True)
def _wrap(i, n):
    # Explicit double modulo so the wrap does not depend on the sign
    # convention of integer % in the compiled code.
    return ((i % n) + n) % n


@njit(cache=True)
def _centre_kernel(phase, h, centres, radii, value):
    n0, n1, n2 = phase.shape
    for s in range(centres.shape[0]):
        r = radii[s]
        r2 = r * r
        cx, cy, cz = centres[s, 0], centres[s, 1], centres[s, 2]
        # Unwrapped index range of voxel centres within [c - r, c + r].
        i_lo = int(np.floor((cx - r) / h[0] - 0.5)) - 1
        i_hi = int(np.floor((cx + r) / h[0] - 0.5)) + 1
        j_lo = int(np.floor((cy - r) / h[1] - 0.5)) - 1
        j_hi = int(np.floor((cy + r) / h[1] - 0.5)) + 1
        k_lo = int(np.floor((cz - r) / h[2] - 0.5)) - 1
        k_hi = int(np.floor((cz + r) / h[2] - 0.5)) + 1
        for i in range(i_lo, i_hi + 1):
            dx = (i + 0.5) * h[0] - cx
            dx2 = dx * dx
            if dx2 > r2:
                continue
            iw = _wrap(i, n0)
            for j in range(j_lo, j_hi + 1):
                dy = (j + 0.5) * h[1] - cy
                dxy2 = dx2 + dy * dy
                if dxy2 > r2:
                    continue
                jw = _wrap(j, n1)
                for k in range(k_lo, k_hi + 1):
                    dz = (k + 0.5) * h[2] - cz
                    if dxy2 + dz * dz <= r2:
                        phase[iw, jw, _wrap(k, n2)] = value


@njit(cache=True)
def _box_dist2(lo, hi, c):
    # Squared distance from point c to the nearest point of [lo, hi].
    if c < lo:
        return (lo - c) * (lo - c)
    if c > hi:
        return (c - hi) * (c - hi)
    return 0.0


@njit(cache=True)
def _box_far2(lo, hi, c):
    # Squared distance from point c to the farthest point of [lo, hi].
    a = abs(c - lo)
    b = abs(hi - c)
    m = a if a > b else b
    return m * m


@njit(cache=True)
def _fraction_pass(shape, h, centres, radii, fill_pass, full, count, fill, pair_s, pair_c):
    # Counting pass (fill_pass False): mark voxels entirely inside a sphere
    # and count, per voxel, the sphere images that cut it. Fill pass: store
    # those images (CSR layout) so that each sub-sample can later be tested
    # against the union of the spheres cutting its voxel.
    n0, n1, n2 = shape[0], shape[1], shape[2]
    for sp in range(centres.shape[0]):
        r = radii[sp]
        r2 = r * r
        cx, cy, cz = centres[sp, 0], centres[sp, 1], centres[sp, 2]
        i_lo = int(np.floor((cx - r) / h[0]))
        i_hi = int(np.floor((cx + r) / h[0]))
        j_lo = int(np.floor((cy - r) / h[1]))
        j_hi = int(np.floor((cy + r) / h[1]))
        k_lo = int(np.floor((cz - r) / h[2]))
        k_hi = int(np.floor((cz + r) / h[2]))
        for i in range(i_lo, i_hi + 1):
            x0 = i * h[0]
            dn_x = _box_dist2(x0, x0 + h[0], cx)
            if dn_x > r2:
                continue
            df_x = _box_far2(x0, x0 + h[0], cx)
            iw = _wrap(i, n0)
            for j in range(j_lo, j_hi + 1):
                y0 = j * h[1]
                dn_xy = dn_x + _box_dist2(y0, y0 + h[1], cy)
                if dn_xy > r2:
                    continue
                df_xy = df_x + _box_far2(y0, y0 + h[1], cy)
                jw = _wrap(j, n1)
                for k in range(k_lo, k_hi + 1):
                    z0 = k * h[2]
                    dn = dn_xy + _box_dist2(z0, z0 + h[2], cz)
                    if dn > r2:
                        continue
                    kw = _wrap(k, n2)
                    v = (iw * n1 + jw) * n2 + kw
                    df = df_xy + _box_far2(z0, z0 + h[2], cz)
                    if df <= r2:
                        if not fill_pass:
                            full[v] = True
                    elif not fill_pass:
                        count[v + 1] += 1
                    else:
                        p = fill[v]
                        fill[v] = p + 1
                        pair_s[p] = sp
                        # Centre of the image that cuts the wrapped voxel.
                        pair_c[p, 0] = cx + (iw - i) * h[0]
                        pair_c[p, 1] = cy + (jw - j) * h[1]
                        pair_c[p, 2] = cz + (kw - k) * h[2]


@njit(cache=True)
def _fraction_samples(shape, h, radii, s, full, count, pair_s, pair_c):
    n0, n1, n2 = shape[0], shape[1], shape[2]
    nv = n0 * n1 * n2
    frac = np.zeros(nv, dtype=np.float64)
    inv = 1.0 / (s * s * s)
    for v in range(nv):
        if full[v]:
            frac[v] = 1.0
            continue
        a, b = count[v], count[v + 1]
        if a == b:
            continue
        i = v // (n1 * n2)
        j = (v // n2) % n1
        k = v % n2
        hits = 0
        for a0 in range(s):
            x = (i + (a0 + 0.5) / s) * h[0]
            for a1 in range(s):
                y = (j + (a1 + 0.5) / s) * h[1]
                for a2 in range(s):
                    z = (k + (a2 + 0.5) / s) * h[2]
                    for p in range(a, b):
                        dx = x - pair_c[p, 0]
                        dy = y - pair_c[p, 1]
                        dz = z - pair_c[p, 2]
                        rr = radii[pair_s[p]]
                        if dx * dx + dy * dy + dz * dz <= rr * rr:
                            hits += 1
                            break
        frac[v] = hits * inv
    return frac


def _fraction_kernel(shape, h, centres, radii, s):
    nv = int(np.prod(shape))
    full = np.zeros(nv, dtype=np.bool_)
    count = np.zeros(nv + 1, dtype=np.int64)
    no_s = np.zeros(0, dtype=np.int64)
    no_c = np.zeros((0, 3))
    _fraction_pass(shape, h, centres, radii, False, full, count, count, no_s, no_c)
    np.cumsum(count, out=count)
    total = int(count[-1])
    pair_s = np.empty(total, dtype=np.int64)
    pair_c = np.empty((total, 3))
    fill = count[:-1].copy()
    _fraction_pass(shape, h, centres, radii, True, full, count, fill, pair_s, pair_c)
    frac = _fraction_samples(shape, h, radii, s, full, count, pair_s, pair_c)
    return frac.reshape(tuple(int(v) for v in shape))


def sphere_volume_fractions(shape, size, centres, radii, subvoxel: int = 4) -> np.ndarray:
    """Particle volume fraction of every voxel from ``subvoxel**3`` sub-samples.

    Each voxel is split into ``s x s x s`` equal sub-cells and the fraction is
    the share of sub-cell centres that lie inside (distance <= radius) the
    union of all periodic images of all spheres. Voxels entirely inside a
    sphere get exactly 1 and voxels not touched get exactly 0; the error on
    cut voxels is O(1/s). The voxel-summed volume converges to the continuum
    volume much faster than the centre-sampled phase map.

    Parameters
    ----------
    shape : int or 3 ints
        Grid shape ``(n1, n2, n3)``.
    size : float or 3 floats
        Cell edge lengths (m).
    centres : (k, 3) array_like
        Sphere centres (m); any position, periodicity is applied.
    radii : (k,) array_like or scalar
        Sphere radii (m).
    subvoxel : int
        Sub-samples per voxel edge ``s >= 1``.

    Returns
    -------
    float64 ndarray of shape ``shape`` with values in [0, 1].
    """
    shape = _grid_shape(shape)
    size = _cell_size(size)
    s = _check_subvoxel(subvoxel)
    c, r = _check_spheres(centres, radii)
    h = np.array([L / n for L, n in zip(size, shape)])
    if c.shape[0] == 0:
        return np.zeros(shape)
    return _fraction_kernel(np.array(shape, dtype=np.int64), h, c, r, s)


def voxelize_spheres(shape, size, centres, radii, subvoxel: int = 1, value: int = 1):
    """Voxelise a periodic set of spheres into an int8 phase map.

    Spheres crossing the cell boundary wrap around (all periodic images are
    taken into account). The work is done on each sphere's voxel bounding
    box only.

    Parameters
    ----------
    shape : int or 3 ints
        Grid shape ``(n1, n2, n3)``.
    size : float or 3 floats
        Cell edge lengths (m).
    centres : (k, 3) array_like
        Sphere centres (m).
    radii : (k,) array_like or scalar
        Sphere radii (m).
    subvoxel : int
        ``1`` (default): a voxel is particle when its centre lies inside a
        sphere (distance <= radius). ``s > 1``: the per-voxel particle
        fraction is estimated from ``s**3`` sub-samples (see
        :func:`sphere_volume_fractions`) and a voxel is particle when that
        fraction is >= 0.5; the fractions are returned as well.
    value : int
        Phase id given to particle voxels (1..127).

    Returns
    -------
    phase : int8 ndarray of shape ``shape``
        ``value`` inside particles, 0 elsewhere.
    fractions : float64 ndarray, only when ``subvoxel > 1``
        Per-voxel particle volume fraction in [0, 1].
    """
    shape = _grid_shape(shape)
    size = _cell_size(size)
    s = _check_subvoxel(subvoxel)
    value = int(value)
    if not 1 <= value <= 127:
        raise ValueError(f"value (phase id of the particles) must lie in 1..127, got {value}")
    c, r = _check_spheres(centres, radii)
    if s > 1:
        frac = sphere_volume_fractions(shape, size, c, r, subvoxel=s)
        phase = np.where(frac >= 0.5, np.int8(value), np.int8(0)).astype(np.int8)
        return phase, frac
    phase = np.zeros(shape, dtype=np.int8)
    if c.shape[0]:
        h = np.array([L / n for L, n in zip(size, shape)])
        _centre_kernel(phase, h, c, r, np.int8(value))
    return phase
