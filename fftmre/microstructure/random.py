"""Random periodic sphere packings by random sequential addition (RSA).

RSA places particles one after another at uniformly random positions,
rejecting any candidate that comes closer than the prescribed surface gap to
an already placed particle (through any periodic image). It yields isotropic
"random" MRE microstructures without the ordering that dynamic packing
algorithms introduce, at the price of an upper bound on the reachable
volume fraction (the RSA saturation limit).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from numba import njit

from .rve import RVE, UnresolvedGapWarning, _check_diameter, _check_fraction, _cube_edge, _grid_shape, _warn_fraction
from .voxelize import voxelize_spheres

__all__ = ["random_spheres", "rsa_limit", "RSA_SATURATION_FRACTION"]

# Saturation (jamming) volume fraction of RSA of equal hard spheres in 3-D,
# phi_s = 0.38413 (Torquato, Uche & Stillinger, Phys. Rev. E 74, 061308, 2006).
RSA_SATURATION_FRACTION = 0.38413

# Largest cell-list resolution; beyond it the head array costs more memory
# than the neighbour search saves.
_MAX_CELLS_PER_AXIS = 128


def rsa_limit(min_gap: float) -> float:
    """Highest volume fraction RSA can reach with surface gap ``min_gap * r``.

    A gap of ``g r`` between spheres of radius ``r`` is the same constraint
    as hard contact between "effective" spheres of radius ``r (1 + g/2)``;
    those saturate at :data:`RSA_SATURATION_FRACTION`, so the real spheres
    saturate at ``0.38413 * (1 + g/2)**-3`` (0.3318 for g = 0.1). The same
    mapping holds exactly for the polydisperse gap ``g (r_i + r_j) / 2``;
    polydisperse RSA saturates somewhat higher, so the bound is conservative
    there. The saturation value is an asymptotic, infinite-attempt limit:
    requests close to it can still run out of attempts.
    """
    g = float(min_gap)
    return RSA_SATURATION_FRACTION / (1.0 + 0.5 * g) ** 3


@njit(cache=True)
def _cell_of(x, m, L):
    i = int(x / L * m)
    if i >= m:
        i = m - 1
    if i < 0:
        i = 0
    return i


@njit(cache=True)
def _too_close(x, y, z, r_new, p, placed, radii, L, gapfac):
    dx = x - placed[p, 0]
    dy = y - placed[p, 1]
    dz = z - placed[p, 2]
    # Minimum-image displacement: the nearest periodic image decides.
    dx -= L * np.floor(dx / L + 0.5)
    dy -= L * np.floor(dy / L + 0.5)
    dz -= L * np.floor(dz / L + 0.5)
    dmin = (r_new + radii[p]) * gapfac
    return dx * dx + dy * dy + dz * dz < dmin * dmin


@njit(cache=True)
def _is_free(x, y, z, r_new, placed, radii, head, nxt, m, L, gapfac):
    if m < 3:
        # With fewer than 3 cells per axis the 27-neighbourhood would visit
        # cells twice; every cell is a neighbour anyway.
        for c in range(m * m * m):
            p = head[c]
            while p >= 0:
                if _too_close(x, y, z, r_new, p, placed, radii, L, gapfac):
                    return False
                p = nxt[p]
        return True
    ci = _cell_of(x, m, L)
    cj = _cell_of(y, m, L)
    ck = _cell_of(z, m, L)
    for di in range(-1, 2):
        a = (ci + di + m) % m
        for dj in range(-1, 2):
            b = (cj + dj + m) % m
            for dk in range(-1, 2):
                c = (ck + dk + m) % m
                p = head[(a * m + b) * m + c]
                while p >= 0:
                    if _too_close(x, y, z, r_new, p, placed, radii, L, gapfac):
                        return False
                    p = nxt[p]
    return True


@njit(cache=True)
def _first_free(cands, r_new, placed, radii, head, nxt, m, L, gapfac):
    for b in range(cands.shape[0]):
        if _is_free(cands[b, 0], cands[b, 1], cands[b, 2], r_new, placed, radii, head, nxt, m, L, gapfac):
            return b
    return -1


def _draw_radii(rng, particles: int, c: float, volume: float, cv: float) -> np.ndarray:
    if cv == 0.0:
        r = (3.0 * c * volume / (4.0 * math.pi * particles)) ** (1.0 / 3.0)
        return np.full(particles, r)
    sigma = math.sqrt(math.log1p(cv * cv))
    x = rng.lognormal(mean=0.0, sigma=sigma, size=particles)
    # Rescale so that the continuum fraction is met exactly, whatever the draw.
    scale = (3.0 * c * volume / (4.0 * math.pi * np.sum(x**3))) ** (1.0 / 3.0)
    # Largest first: big spheres are the hardest to fit late in the packing.
    return np.sort(x * scale)[::-1].copy()


def random_spheres(
    n,
    particles: int,
    volume_fraction: float,
    min_gap: float = 0.1,
    seed=None,
    size: float = 1.0,
    polydispersity: float = 0.0,
    max_attempts: int = 1_000_000,
) -> RVE:
    """Random periodic packing of spheres by random sequential addition.

    ``particles`` spheres are placed one by one at uniformly random
    positions in the periodic cube of edge ``size``; a candidate is rejected
    when its surface gap to any periodic image of a placed sphere is below
    ``min_gap * r`` (monodisperse) or ``min_gap * (r_i + r_j) / 2``
    (polydisperse), i.e. when the centre distance is below
    ``(r_i + r_j) (1 + min_gap / 2)``. Neighbours are searched with a
    periodic cell list, so each candidate costs O(1).

    Radii: monodisperse ``r = (3 c V / (4 pi N))^(1/3)``; polydisperse radii
    are drawn from a lognormal law with coefficient of variation
    ``polydispersity`` and rescaled so that the continuum fraction equals
    ``volume_fraction`` exactly, then placed largest first.

    Parameters
    ----------
    n : int or 3 ints
        Number of voxels per axis.
    particles : int
        Number of spheres ``N >= 1``.
    volume_fraction : float
        Continuum particle fraction ``c``, below :func:`rsa_limit` (min_gap).
    min_gap : float
        Minimum surface gap in units of the radius (dimensionless, >= 0).
    seed : int, np.random.SeedSequence or None
        Seed for ``np.random.default_rng``; the same seed gives the same
        packing.
    size : float
        Cell edge (m).
    polydispersity : float
        Coefficient of variation of the radii (0 = monodisperse).
    max_attempts : int
        Candidate positions tried per particle before giving up.

    Returns
    -------
    RVE with ``centres`` (m, in ``[0, size)``), ``radii`` (m, in placement
    order) and the centre-sampled phase map; the achieved voxelised fraction
    is ``RVE.volume_fraction`` and, with the attempts used, in ``info``.

    Raises
    ------
    ValueError
        Before any placement: invalid arguments, ``volume_fraction`` at or
        above :func:`rsa_limit` (0.38413 (1 + g/2)^-3, RSA saturation of the
        gap-inflated spheres) or a particle diameter below 2 voxels.
    RuntimeError
        If a particle cannot be placed within ``max_attempts`` candidates.

    Warns
    -----
    VoxelFractionWarning
        If the voxelised fraction differs from the request by > 10 %.
    """
    if isinstance(particles, bool) or int(particles) != particles or int(particles) < 1:
        raise ValueError(f"particles must be an integer >= 1, got {particles!r}")
    N = int(particles)
    c = _check_fraction(volume_fraction)
    g = float(min_gap)
    if not (math.isfinite(g) and g >= 0.0):
        raise ValueError(f"min_gap must be a finite number >= 0, got {min_gap!r}")
    cv = float(polydispersity)
    if not (math.isfinite(cv) and cv >= 0.0):
        raise ValueError(f"polydispersity (coefficient of variation of the radii) must be >= 0, got {polydispersity!r}")
    if isinstance(max_attempts, bool) or int(max_attempts) != max_attempts or int(max_attempts) < 1:
        raise ValueError(f"max_attempts must be an integer >= 1, got {max_attempts!r}")
    max_attempts = int(max_attempts)
    shape = _grid_shape(n)
    L = _cube_edge(size)
    cell = (L, L, L)
    limit = rsa_limit(g)
    if c >= limit:
        raise ValueError(
            f"volume_fraction {c} is not reachable by random sequential addition with "
            f"min_gap {g}: limit {limit:.4f} = 0.38413 * (1 + min_gap/2)^-3 "
            "(RSA saturation of equal spheres inflated by half the gap)"
        )

    gapfac = 1.0 + 0.5 * g
    rng = np.random.default_rng(seed)
    radii = _draw_radii(rng, N, c, L**3, cv)
    r_max, r_min = float(radii.max()), float(radii.min())
    # No sphere can touch its own periodic image: its volume is at most
    # c V < 0.38413 V (1 + g/2)^-3, so r (1 + g/2) < 0.451 L < L / 2.
    _check_diameter(r_min, shape, cell)

    m = max(1, min(_MAX_CELLS_PER_AXIS, int(L / (2.0 * r_max * gapfac))))
    head = np.full(m**3, -1, dtype=np.int64)
    nxt = np.full(N, -1, dtype=np.int64)
    placed = np.zeros((N, 3))
    attempts = np.zeros(N, dtype=np.int64)
    placed_volume = 0.0
    batch = 64
    for i in range(N):
        used = 0
        while used < max_attempts:
            B = min(batch, max_attempts - used)
            cands = rng.random((B, 3)) * L
            b = _first_free(cands, radii[i], placed, radii, head, nxt, m, L, gapfac)
            if b >= 0:
                used += b + 1
                placed[i] = cands[b]
                cid = (_cell_of(cands[b, 0], m, L) * m + _cell_of(cands[b, 1], m, L)) * m + _cell_of(
                    cands[b, 2], m, L
                )
                nxt[i] = head[cid]
                head[cid] = i
                placed_volume += 4.0 / 3.0 * math.pi * radii[i] ** 3
                # Keep batches near the current acceptance rate so that few
                # drawn candidates are wasted after an acceptance.
                batch = max(64, batch // 2)
                break
            used += B
            batch = min(2 * batch, 16384)
        else:
            raise RuntimeError(
                f"could not place particle {i + 1} of {N} after {max_attempts} attempts "
                f"(reached volume fraction {placed_volume / L**3:.4f} of the requested {c}; "
                f"RSA limit for min_gap {g} is {limit:.4f}); lower volume_fraction or "
                "min_gap, use more particles, or raise max_attempts"
            )
        attempts[i] = used

    # x * L can round up to L for x just below 1.
    placed[placed >= L] -= L
    phase = voxelize_spheres(shape, cell, placed, radii)
    rve = RVE(
        phase=phase,
        size=cell,
        centres=placed,
        radii=radii,
        info={
            "generator": "random_spheres",
            "requested_volume_fraction": c,
            "min_gap": g,
            "polydispersity": cv,
            "seed": seed,
            "rsa_limit": limit,
            "attempts": attempts,
        },
    )
    rve.info["volume_fraction"] = rve.volume_fraction
    _warn_fraction(c, rve.volume_fraction, "random_spheres")
    _check_gaps(rve, g)
    return rve


def closest_pair(centres, radii, size, below=0.0):
    """The closest pair of spheres (nearest periodic images): (surface gap in m, i, j, number of pairs
    with a gap under ``below`` m); (inf, -1, -1, 0) with fewer than two spheres. One row of pairs at a
    time: memory O(N) for the thousands of spheres of a large RVE."""
    c = np.asarray(centres, float)
    r = np.asarray(radii, float)
    L = np.asarray(size, float)
    best, bi, bj, count = math.inf, -1, -1, 0
    for i in range(len(r) - 1):
        d = c[i + 1:] - c[i]
        d -= L * np.round(d / L)
        g = np.linalg.norm(d, axis=1) - r[i] - r[i + 1:]
        count += int(np.count_nonzero(g < below))
        k = int(np.argmin(g))
        if g[k] < best:
            best, bi, bj = float(g[k]), i, i + 1 + k
    return best, bi, bj, count


def _check_gaps(rve, min_gap):
    """Record the closest surface gap in voxels (rve.info) and warn when a pair is under one voxel.

    Under one voxel the two spheres share grid nodes or sandwich single matrix voxels whose nodes
    all lie on particles: the voxel model joins them into one stiff cluster, which no longer
    measures the gap (and, at high contrast, makes the Newton systems far harder:
    bench/STABILITY.md, random cases)."""
    h = float(np.min(np.asarray(rve.size) / np.asarray(rve.shape)))
    gap, i, j, under = closest_pair(rve.centres, rve.radii, rve.size, below=h)
    if i < 0:
        return
    rve.info["min_gap_voxels"] = gap / h
    rve.info["pairs_under_one_voxel"] = under
    if under:
        r_min = float(np.min(rve.radii))
        L = float(np.max(rve.size))
        need = math.ceil(L / (min_gap * r_min)) if min_gap > 0 else None
        warnings.warn(
            f"random_spheres: {under} pair(s) of spheres are less than one voxel apart (closest: "
            f"spheres {i} and {j}, surface gap {gap / h:.2f} voxel); the grid does not resolve "
            "the matrix between them, which then behaves as one stiff cluster"
            + (f"; a grid of n >= {need} resolves the minimum gap min_gap * r = {min_gap:g} r by one voxel"
               if need else "")
            + ", or raise min_gap, or solve rve.with_partial_volume(rule=\"reuss\", fraction=\"midpoint\") "
              "(partial-volume interface voxels, what a scene file uses for such gaps by default)",
            UnresolvedGapWarning,
            stacklevel=3,
        )
