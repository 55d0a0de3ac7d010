"""Named hard cases of the coupled solver (issue #6): the stress suite behind ``tests/hard`` and
``bench/hard_cases.py``. A test and benchmark registry, kept out of the installed package: import it
as ``bench.cases`` with the repository root on the path (``python -m pytest`` from the root does so).

Every case is built by ``case(name, size)``, which returns ``(rve, materials, steps, options)``
ready for ``fftmre.solve(rve, materials, steps, **options)``. Three sizes:

- ``"ci"``: tiny grids (6^3-8^3 voxels), one to three increments and tight iteration bounds
  (``max_newton``, ``max_krylov``, ``max_cutbacks``), so that the whole suite runs in CI in about a
  minute and a failing case costs seconds. Where the hard load is out of reach at this size the CI
  load is its beginning (a smaller strain, a lower field, the same rate) and the particle modulus is
  capped (10-1000 x the matrix's); the ``contrast8e7_*`` cases keep the real modulus with a 5 %
  compression.
- ``"quick"``: the paper's loads (20 % compression, field ramps to the target, shear to F_max = 0.3)
  in a few increments on 8^3 grids (12^3 for random RVEs, the chain and the real-contrast BCC and
  FCC lattices), the particle modulus capped at 1e3 x the matrix's as in the small
  :mod:`fftmre.scenes` (the ``contrast8e7_*`` cases: the real one). What
  ``python -m bench.hard_cases --quick`` runs, each case under a wall-clock cap.
- ``"paper"``: the grids, loads and materials of the reference study (particle modulus of Table 1,
  81.78 GPa, contrast 7.9e7 over the 1.03 kPa matrix): the list of issue #6 item 1.

``contrast`` (in :func:`case` and every builder) overrides the particle modulus
(mu_particle = contrast * mu_matrix). :data:`CASES` maps every name to its :class:`HardCase`,
:func:`names` lists the cases run at a size, :func:`describe` says in one line what a case does and
:func:`check_bounds` lists violations of the solver's documented bounds in a result.

Mixed control (``"x"`` = free) follows :mod:`fftmre.scenes`: with stress-free lateral faces the
lower triangle of F is fixed to 0 (no rigid rotation) and the stresses of the upper triangle and
the diagonal are 0.
"""
from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass

import numpy as np

from fftmre.discretization.fe import corner_sum, node_max
from fftmre.discretization.fe.rigid_bodies import RIGID_MIN_RATIO
from fftmre.loading import Step, validate_steps
from fftmre.materials.material import paper_materials
from fftmre.microstructure import RVE, lattice, particle_chain, random_spheres
from fftmre.microstructure.random import closest_pair

__all__ = ["CASES", "HardCase", "case", "names", "describe", "SIZES", "PAPER_CONTRAST", "REASONS",
           "real_contrast", "close_particles", "viscous_compression", "sc_buckling", "magnetostriction",
           "cyclic_shear", "tilted_chain", "min_surface_gap", "locked_voxels", "check_bounds"]

X = "x"
SIZES = ("ci", "quick", "paper")
_MATRIX, _PARTICLE = paper_materials()
PAPER_CONTRAST = _PARTICLE.mu / _MATRIX.mu  # 81.78 GPa / 1.03 kPa = 7.94e7
CAPPED_CONTRAST = 1e3  # the small scenes' cap (fftmre.scenes.DEFAULT_CONTRAST)
FASTEST_RATE = 1.0  # 1/s: the fastest of the three compression rates 0.01, 0.1, 1 1/s
SATURATION_B = 1.0  # T: at b3 = 1 T the particles of SC 20 % reach mu0 |M| = mu0 ms = 2.5 T locally
#                     (magnetic-only solve at F = I, 8^3 and 16^3: max mu0 |M| = 2.500 T, mean 2.1-2.2 T)

#: reasons a ConvergenceError may carry: the values of fftmre.Reason (kept here for the reports)
from fftmre.solver.errors import Reason as _Reason  # noqa: E402  (beside the list it defines)

REASONS = tuple(r.value for r in _Reason)


def _check_size(size):
    if size not in SIZES:
        raise ValueError(f"size must be one of {SIZES}, got {size!r}")
    return size


def _pick(size, ci, quick, paper):
    return {"ci": ci, "quick": quick, "paper": paper}[_check_size(size)]


# ------------------------------------------------------------------------------ solver options


def _options(size, **changes):
    """Solver options: tight bounds at CI size (a failing attempt is cheap), generous at paper size."""
    opts = _pick(size,
                 dict(tol=1e-6, tol_J=1e-6, max_newton=12, max_krylov=1000, max_cutbacks=1, threads=1),
                 dict(tol=1e-7, tol_J=1e-6, max_newton=20, max_krylov=2000, max_cutbacks=3),
                 dict(tol=1e-8, tol_J=1e-6, max_newton=30, max_krylov=4000, max_cutbacks=6))
    opts.update(changes)
    return opts


def _materials(contrast, *, viscous=True):
    """(matrix, particle) of Table 1; the particle shear modulus = contrast x the matrix's."""
    matrix, particle = _MATRIX, _PARTICLE
    if not viscous:
        matrix = matrix.with_(mu_v=0.0)
    return [matrix, particle.with_(mu=float(contrast) * matrix.mu)]


def _contrast(size, contrast, ci, quick=CAPPED_CONTRAST, paper=PAPER_CONTRAST):
    return _pick(size, ci, quick, paper) if contrast is None else float(contrast)


# ------------------------------------------------------------------------------ loads


def _uniaxial(F33, duration, increments, P13=0.0):
    """F33 prescribed, lateral faces stress free (P13 = ``P13``, an imperfection), lower triangle of
    F zero (eq. 34)."""
    return Step(F=[[X, X, X], [0, X, X], [0, 0, F33]], P=[[0, 0, P13], [X, 0, 0], [X, X, X]],
                duration=duration, increments=increments)


def _stress_free(duration, increments, b3):
    """Every stress of the upper triangle and the diagonal zero, Eulerian b = (0, 0, b3) (eq. 35)."""
    return Step(F=[[X, X, X], [0, X, X], [0, 0, X]], P=[[0, 0, 0], [X, 0, 0], [X, X, 0]],
                duration=duration, increments=increments, b=[0.0, 0.0, b3])


def _simple_shear(F23, duration, increments, b3):
    """F23 prescribed, F13 = F21 = F31 = F32 = 0, F33 = 1, P11 = P12 = P22 = 0 (eq. 37)."""
    return Step(F=[[X, X, 0], [0, X, F23], [0, 0, 1]], P=[[0, 0, X], [X, 0, X], [X, X, X]],
                duration=duration, increments=increments, b=[0.0, 0.0, b3])


# ------------------------------------------------------------------------------ geometry


def min_surface_gap(rve):
    """Smallest surface-to-surface distance between two spheres of ``rve`` (nearest periodic
    images), in voxel edges; inf with fewer than two spheres."""
    h = float(np.min(np.asarray(rve.size) / np.asarray(rve.shape)))
    return closest_pair(rve.centres, rve.radii, rve.size)[0] / h


def rigid_node_count(rve):
    """Per voxel: how many of its 8 corner nodes (Q1 nodes = voxel corners) touch a particle voxel;
    -1 in particle voxels. An (n1, n2, n3) int array."""
    P = np.asarray(rve.phase) > 0
    return np.where(P, -1, corner_sum(node_max(P)))


def locked_voxels(rve):
    """Matrix voxels whose 8 corner nodes all touch particle voxels (see :func:`rigid_node_count`).

    Such a voxel has no node of its own: near-rigid particles fix its deformation, so its J = 1 and
    its equilibrium are constraints on the particles' motion (sub-voxel gaps make them)."""
    return int(np.count_nonzero(rigid_node_count(rve) == 8))


def _quiet(fn, *a, **k):
    with warnings.catch_warnings():  # voxelised fraction off the request on coarse grids: expected
        warnings.simplefilter("ignore")
        return fn(*a, **k)


def _lattice(kind, volume_fraction, n):
    return _quiet(lattice, kind, volume_fraction, n)


@functools.lru_cache(maxsize=32)
def _closest_seed(n, k, c, g, first, last):
    """Among seeds first..last-1, the packing whose closest pair is nearest the minimum gap."""
    best = None
    for s in range(first, last):
        d = min_surface_gap(_quiet(random_spheres, n, k, c, min_gap=g, seed=s))
        if best is None or d < best[0]:
            best = (d, s)
    return best[1]


def _random(n, k, c, g, seeds=(1, 6)):
    s = _closest_seed(n, k, c, g, *seeds)
    rve = _quiet(random_spheres, n, k, c, min_gap=g, seed=s)
    r = (3.0 * c / (4.0 * math.pi * k)) ** (1.0 / 3.0)
    rve.info["min_gap_voxels"] = min_surface_gap(rve)
    rve.info["min_gap_requested_voxels"] = g * r * n
    return rve


# ------------------------------------------------------------------------------ the cases


def real_contrast(microstructure="sc", volume_fraction=0.2, size="ci", contrast=None):
    """The paper's particle modulus (81.78 GPa, contrast 7.9e7) in the incompressible elastic
    matrix (mu_v = 0: quasi-static), uniaxial compression with stress-free lateral faces, the
    default mixed formulation (MINRES; the CI-size non-SC cases fail fast in penalty form).

    paper: 32^3 lattices / 64^3 random (30 spheres, min gap 0.1 r), 20 % in 20 increments.
    quick: 8^3 SC / 12^3 BCC, FCC and random (5 spheres), 20 % in 4 increments. At 8^3 the BCC
    and FCC spheres (radius 2.3 and 2.0 voxels) leave per-voxel J = 1 constraints that only
    particle strain can satisfy at second order in the increment: |J-1| stalls near 1e-5 at the
    real contrast, while 12^3 and 16^3 converge in 16-20 Newton iterations (bench/STABILITY.md).
    ci: 8^3 (random: 4 spheres), 5 % in one increment; must converge on SC.
    """
    m = microstructure.lower()
    n = _pick(size, 8, 8 if m == "sc" else 12, 64 if m == "random" else 32)
    if m == "random":  # a plain draw (seed 1); the closest-pair packings are the close_particles cases
        rve = _quiet(random_spheres, n, _pick(size, 4, 5, 30), volume_fraction, min_gap=0.1, seed=1)
        rve.info["min_gap_voxels"] = min_surface_gap(rve)
    else:
        rve = _lattice(m, volume_fraction, n)
    contrast = PAPER_CONTRAST if contrast is None else contrast
    steps = [_pick(size, _uniaxial(0.95, 1.0, 1), _uniaxial(0.8, 1.0, 4), _uniaxial(0.8, 1.0, 20))]
    if size == "ci" and m == "sc":
        opts = _options(size, max_newton=20, max_krylov=1500)
    elif size == "ci":  # not expected to converge at 8^3 (see describe): fail fast
        opts = _options(size, incompressibility="penalty", max_cutbacks=0)
    elif size == "quick":
        # mixed with the per-voxel pressure block: SC 20 % converges in 16 s where penalty CG stagnated
        opts = _options(size, max_newton=40)
    else:
        opts = _options(size)
    if m != "random" and not (opts.get("incompressibility", "mixed") == "mixed" and contrast >= RIGID_MIN_RATIO):
        # the solver's default (rigid_particles="auto") makes particles this stiff in the mixed form
        # exact rigid bodies, which the particle split excludes; where that space does not engage (the
        # penalty form, a capped contrast) the split keeps MINRES from growing with the contrast
        # (SC 20 %, quick: 13118 Krylov iterations instead of 28464, bench/studies/PARTICLE_SPLIT.md). Random
        # draws with sub-voxel gaps gain nothing from the split
        opts["particle_split"] = True
    return rve, _materials(contrast, viscous=False), steps, opts


def close_particles(gap="min", size="ci", contrast=None):
    """Random RVE with particles at the minimum gap (``gap="min"``: 10 % of the radius) or at a
    gap of one voxel (``gap="voxel"``: min_gap = voxel edge / radius), uniaxial compression,
    elastic matrix. The seed (of five) is the one whose closest pair is nearest the minimum gap;
    ``rve.info["min_gap_voxels"]`` holds that gap.

    paper: 64^3, 30 spheres, 20 % particles (one-voxel gap: 15 %, about what random sequential
    addition packs with that gap), 20 % compression in 20 increments, real contrast.
    quick: 12^3, 5 spheres, 20 % compression in 4 increments, contrast 1e3.
    ci: 8^3, 4 spheres, 5 % compression in two increments, contrast 10.
    """
    if gap not in ("min", "voxel"):
        raise ValueError(f"gap must be 'min' or 'voxel', got {gap!r}")
    n, k = _pick(size, (8, 4), (12, 5), (64, 30))
    c = 0.2 if gap == "min" else 0.15
    r = (3.0 * c / (4.0 * math.pi * k)) ** (1.0 / 3.0)
    rve = _random(n, k, c, 0.1 if gap == "min" else (1.0 / n) / r)
    steps = [_pick(size, _uniaxial(0.95, 1.0, 2), _uniaxial(0.8, 1.0, 4), _uniaxial(0.8, 1.0, 20))]
    # the default pressure filter matters here: without it the minimum-gap draw stalls in
    # increment 1 and the one-voxel gap needs 42 Newton / 74410 Krylov instead of 16 / 15154
    # (bench/studies/PRESSURE_FILTER.md)
    return rve, _materials(_contrast(size, contrast, 10.0), viscous=False), steps, _options(size)


def resolved_random(size="quick", contrast=None):
    """``contrast8e7_random_20`` on a grid that resolves every gap: the closest pair of spheres at
    least 2 voxels apart and no matrix voxel with all 8 nodes on particles (:func:`locked_voxels`
    = 0), so that what it shows is the solver's, not the resolution's.

    quick: 20^3, 5 spheres, 20 % particles, the first seed of 1..8 whose draw has no locked voxel;
    paper: 64^3, 30 spheres. The load, materials and options of ``contrast8e7_random_20``. Not at
    CI size: no 8^3 or 12^3 grid packs 20 % with 2-voxel gaps.
    """
    if size == "ci":
        raise ValueError("resolved_random has no CI size (2-voxel gaps do not fit 20 % particles on 8^3-12^3)")
    n, k = _pick(size, None, (20, 5), (64, 30))
    c = 0.2
    r = (3.0 * c / (4.0 * math.pi * k)) ** (1.0 / 3.0)
    rve = None
    for seed in range(1, 9):
        try:
            cand = _quiet(random_spheres, n, k, c, min_gap=2.0 / (n * r), seed=seed)
        except RuntimeError:  # random sequential addition did not place every sphere with that gap
            continue
        if locked_voxels(cand) == 0:
            rve = cand
            break
    if rve is None:
        raise RuntimeError(f"no seed of 1..8 draws {k} spheres at 20 % on {n}^3 without a locked voxel")
    rve.info["min_gap_voxels"] = min_surface_gap(rve)
    rve.info["seed"] = seed
    _, materials, steps, opts = real_contrast("random", c, size, contrast)
    # no locked voxel: without the default pressure filter its plane-checkerboard pressures stall it
    # in increment 1 (bench/studies/PRESSURE_FILTER.md)
    return rve, materials, steps, opts


def paper_random(size="quick", contrast=None):
    """The paper's random RVE as a scene file gets it by default: 20 spheres, c = 0.2, minimum
    surface gap 0.1 r (seed 1, the draw of bench/studies/SUBVOXEL_GAPS.md), the real contrast, an
    elastic matrix, uniaxial compression; its gaps are under two voxels, so the voxels cut by a
    surface become partial-volume phases (``voxelisation = "auto"``, 4 Reuss bins).

    quick: 16^3 (closest pair 0.21 voxel), 20 % in 4 increments; paper: 32^3 (0.43 voxel), 20 % in
    the paper's 20 increments. Not at CI size: 20 spheres do not fit a CI grid (tests/test_subvoxel_gaps.py
    holds a 16^3 draw at 2 %).
    """
    from fftmre.microstructure import choose_voxelisation, voxelised

    if size == "ci":
        raise ValueError("paper_random has no CI size (20 spheres need >= 16^3)")
    n = _pick(size, None, 16, 32)
    plain = _quiet(random_spheres, n, 20, 0.2, min_gap=0.1, seed=1)
    matrix, particle = _materials(PAPER_CONTRAST if contrast is None else contrast, viscous=False)
    mode, _ = choose_voxelisation(plain, matrix, particle, gap_bound=0.1 * float(plain.radii.min()))
    rve, pv = voxelised(plain, mode)
    rve.info["min_gap_voxels"] = min_surface_gap(plain)
    materials = pv.materials(matrix, particle)[:int(rve.phase.max()) + 1] if pv else [matrix, particle]
    steps = [_pick(size, None, _uniaxial(0.8, 1.0, 4), _uniaxial(0.8, 1.0, 20))]
    return rve, materials, steps, _options(size)


def viscous_compression(size="ci", contrast=None):
    """Uniaxial compression at the fastest rate (1/s) with the viscous matrix of Table 1
    (relaxation time tau_v / mu_v = 0.145 s): the Maxwell branch stiffens the matrix up to 2.5x.

    paper: SC 20 %, 32^3, 20 % in 0.2 s, 20 increments, real contrast.
    quick: SC 20 %, 8^3, 20 % in 0.2 s, 4 increments, contrast 1e3.
    ci: SC 20 %, 8^3, the first 10 % of the same ramp (0.1 s) in two increments, contrast 1e3.
    """
    rve = _lattice("sc", 0.2, _pick(size, 8, 8, 32))
    steps = [_pick(size, _uniaxial(0.9, 0.1 / FASTEST_RATE, 2), _uniaxial(0.8, 0.2 / FASTEST_RATE, 4),
                   _uniaxial(0.8, 0.2 / FASTEST_RATE, 20))]
    return rve, _materials(_contrast(size, contrast, 1e3), viscous=True), steps, _options(size)


def sc_buckling(size="ci", contrast=None, incompressibility="penalty", imperfection=None):
    """The SC compression instability: SC 30 % compressed quasi-statically along its particle
    columns (elastic matrix) with the penalty formulation, whose truncated CG flags negative
    curvature of the tangent ("loss of stability"). With the shear faces stress free the macroscopic
    shear F13 is free: the columns' buckling mode. A shear stress P13 = 1e-3 mu_matrix (1 Pa) is the
    imperfection; the sign of F13 / P13 (the incremental shear compliance) flips where the
    homogenized shear stiffness goes through zero.

    paper: a 2x2x2 supercell of 32^3 cells (period-doubling modes admissible) with one sphere
    shifted by one voxel along x1 as a geometric imperfection, 30 % in 30 increments, real contrast.
    quick: one 8^3 cell, 30 % in 6 increments, contrast 1e2.
    ci: one 8^3 cell, 15 % in 3 increments, contrast 1e2.
    ``incompressibility="mixed"`` (case ``sc_buckling_mixed``): MINRES, which does not stop on an
    indefinite tangent, so the solve may pass the instability; the evidence is then F13 / P13.
    ``imperfection`` (case ``sc_buckling_imperfect``, mixed): fftmre.solve's seeded shear-stress
    imperfection, with which the solve follows the post-bifurcation (buckled) path.
    """
    P13 = 1e-3 * _MATRIX.mu
    if size == "paper":
        cell = _lattice("sc", 0.3, 32)
        phase = np.tile(cell.phase, (2, 2, 2))
        phase[:32, :32, :32] = np.roll(phase[:32, :32, :32], 1, axis=0)
        rve = RVE.from_phase_map(phase)
        rve.info.update(generator="sc_buckling", cells=(2, 2, 2), imperfection="one sphere shifted 1 voxel along x1")
    else:
        rve = _lattice("sc", 0.3, _pick(size, 8, 8, None))
    steps = [_pick(size, _uniaxial(0.85, 1.0, 3, P13), _uniaxial(0.7, 1.0, 6, P13), _uniaxial(0.7, 1.0, 30, P13))]
    if incompressibility == "penalty":  # the Newton count includes the iterations between Uzawa updates
        opts = _options(size, incompressibility="penalty", max_newton=_pick(size, 30, 40, 60))
    else:
        opts = _options(size, incompressibility=incompressibility)
    if imperfection is not None:
        opts["imperfection"] = imperfection
    return rve, _materials(_contrast(size, contrast, 1e2, quick=1e2), viscous=False), steps, opts


def magnetostriction(b=15e-3, size="ci", contrast=None):
    """Stress-free SC 20 % under a fast ramp of the Eulerian field b3 to ``b`` (T) in 0.15 s, the
    paper's fast ramp, viscous matrix. b = 15, 50, 100 mT and 1 T (particle saturation:
    mu0 |M| = 2.5 T reached locally).

    paper: 32^3, 20 increments, real contrast.  quick: 8^3, 4 increments (20 for 1 T), contrast 1e3.
    ci: 6^3 (sphere diameter 4.4 voxels), 2 increments (1 for 1 T), contrast 1e2.
    """
    rve = _lattice("sc", 0.2, _pick(size, 6, 8, 32))
    big = b > 0.06
    # saturation, quick: 50 mT increments, so that the path up to where the column gaps close is
    # recorded (the matrix's smallest principal stretch is 0.30 at 100 mT on 8^3)
    sat = b >= SATURATION_B
    steps = [_stress_free(0.15, _pick(size, 1 if sat else 2, 20 if sat else 4, 20), float(b))]
    opts = _options(size)
    if size == "ci" and big:  # expected to fail at CI size (the stress far above the matrix's modulus): fail fast
        opts.update(max_newton=8, max_krylov=600, max_cutbacks=0)
    return rve, _materials(_contrast(size, contrast, 1e2), viscous=True), steps, opts


def cyclic_shear(size="ci", contrast=None, b=50e-3):
    """Simple shear F23 under a held field b3 = 50 mT, SC 30 %, viscous matrix: the field ramped
    in 2 s, then shear cycles of amplitude F_max = 0.3 with a 1 s period.

    paper: 32^3, field in 8 increments, one full cycle F23 = 0.3 sin(2 pi t / 1 s) in 40
    piecewise-linear increments, real contrast.
    quick: 8^3, field in 2 increments, the first quarter cycle (F23 to 0.3 in 0.25 s) in 5, contrast 1e3.
    ci: 6^3, field in one increment, F23 to 0.02 in two increments of 0.01 s (the quarter-cycle
    rate), contrast 10.
    """
    rve = _lattice("sc", 0.3, _pick(size, 6, 8, 32))
    if size == "ci":
        steps = [_simple_shear(0.0, 2.0, 1, b), _simple_shear(0.02, 0.02, 2, b)]
    elif size == "quick":
        steps = [_simple_shear(0.0, 2.0, 2, b), _simple_shear(0.3, 0.25, 5, b)]
    else:
        steps = [_simple_shear(0.0, 2.0, 8, b)]
        n_per, T, Fm = 40, 1.0, 0.3
        for i in range(1, n_per + 1):
            steps.append(_simple_shear(round(Fm * math.sin(2 * math.pi * i / n_per), 12), T / n_per, 1, b))
    return rve, _materials(_contrast(size, contrast, 10.0), viscous=True), steps, _options(size)


def tilted_chain(size="ci", contrast=None, b=50e-3, tilt_deg=15.0):
    """Three spheres (5 %) in a chain tilted 15 deg from x3 towards x1, neighbour gap 0.1 r,
    stress free, under a vertical field b3 = 50 mT: the chain rotates toward the field (large
    local rotation; F13 is free). Viscous matrix.

    paper: 48^3, b3 to 50 mT in 1 s (20 increments), held 10 s (10 increments), real contrast.
    quick: 12^3 (sphere diameter 3.8 voxels), the ramp in 4 increments, contrast 1e3.
    ci: 8^3 (sphere diameter 2.5 voxels), the ramp in one increment, contrast 10.
    """
    n = _pick(size, 8, 12, 48)
    rve = _quiet(particle_chain, n, 3, volume_fraction=0.05, tilt_deg=tilt_deg, axis=2, gap=0.1)
    steps = _pick(size, [_stress_free(1.0, 1, b)], [_stress_free(1.0, 4, b)],
                  [_stress_free(1.0, 20, b), _stress_free(10.0, 10, b)])
    return rve, _materials(_contrast(size, contrast, 10.0), viscous=True), steps, _options(size)


# ------------------------------------------------------------------------------ the registry


@dataclass(frozen=True)
class HardCase:
    """A named hard case.

    sizes: the sizes it runs at (all three, except the 10 and 30 % contrast cases on BCC, FCC and
    random RVEs, only at paper size, and the resolved random RVE, at quick and paper size). must_converge: at CI size a ConvergenceError is a
    failure, not an admissible outcome. what: one line.
    """

    name: str
    fn: object
    kwargs: tuple = ()
    sizes: tuple = SIZES
    must_converge: bool = False
    what: str = ""

    def build(self, size="ci", contrast=None):
        rve, materials, steps, options = self.fn(size=_check_size(size), contrast=contrast, **dict(self.kwargs))
        return rve, materials, validate_steps(steps), options


def _registry():
    reg = {}

    def add(name, fn, what, sizes=SIZES, must_converge=False, **kw):
        reg[name] = HardCase(name, fn, tuple(sorted(kw.items())), sizes, must_converge, what)

    for m in ("sc", "bcc", "fcc", "random"):
        for c in (0.1, 0.2, 0.3):
            pct = int(round(100 * c))
            every = m == "sc" or c == 0.2
            add(f"contrast8e7_{m}_{pct}", real_contrast, f"real contrast 7.9e7, {m.upper()} {pct} %, uniaxial compression",
                sizes=SIZES if every else ("paper",), must_converge=m == "sc", microstructure=m, volume_fraction=c)
    add("random_min_gap", close_particles, "random RVE, closest pair at the minimum gap 0.1 r, compression", gap="min")
    add("random_gap_1voxel", close_particles, "random RVE, minimum gap one voxel, compression", gap="voxel")
    add("contrast8e7_random_resolved", resolved_random, "real contrast 7.9e7, RANDOM 20 %, every gap >= 2 voxels, "
        "no locked voxel", sizes=("quick", "paper"))
    add("paper_random_rve", paper_random, "the paper's random RVE (20 spheres, c = 0.2, gap 0.1 r) at 7.9e7 with a "
        "scene's default voxels (partial volume)", sizes=("quick", "paper"))
    add("viscous_fast_compression", viscous_compression, "compression at 1/s, viscous stiffening")
    add("sc_buckling", sc_buckling, "SC 30 % compression along the columns: buckling-type instability (penalty, CG)")
    add("sc_buckling_mixed", sc_buckling, "the same with the mixed formulation (MINRES)", incompressibility="mixed")
    add("sc_buckling_imperfect", sc_buckling, "the same, mixed, with imperfection=0.01 (fftmre.solve's seeded shear "
        "stress): the post-bifurcation path", sizes=("quick", "paper"), incompressibility="mixed", imperfection=0.01)
    for b, tag in ((15e-3, "15mT"), (50e-3, "50mT"), (100e-3, "100mT"), (SATURATION_B, "saturation")):
        add(f"magnetostriction_{tag}", magnetostriction, f"stress-free magnetostriction, fast ramp to b3 = {b * 1e3:g} mT",
            b=b)
    add("cyclic_shear_50mT", cyclic_shear, "simple shear (F_max 0.3) under b3 = 50 mT")
    add("tilted_chain", tilted_chain, "3-sphere chain tilted 15 deg under a vertical 50 mT field")
    return reg


CASES = _registry()


def names(size="ci"):
    """Names of the cases run at ``size``."""
    _check_size(size)
    return [n for n, c in CASES.items() if size in c.sizes]


def case(name, size="ci", contrast=None):
    """(rve, materials, steps, options) of the named case at ``size``."""
    if name not in CASES:
        raise KeyError(f"unknown hard case {name!r}; known: {', '.join(CASES)}")
    return CASES[name].build(size, contrast)


def describe(name, size="ci", built=None):
    """One line: what the case is and, at ``size``, its grid, particles, contrast, matrix and load."""
    rve, mats, steps, opts = built or case(name, size)
    contrast = mats[1].mu / mats[0].mu
    load = "; ".join(_step_text(s) for s in steps[:3]) + (f"; ... ({len(steps)} steps)" if len(steps) > 3 else "")
    gap = rve.info.get("min_gap_voxels")
    from fftmre.microstructure.partial_volume import represented_fraction

    pv = rve.info.get("partial_volume")
    return (f"{CASES[name].what}. {'x'.join(map(str, rve.shape))} voxels, particles {represented_fraction(rve):.3f}"
            + (f" ({pv['bins']} partial-volume bins)" if pv else "")
            + (f" (closest pair {gap:.2f} voxel apart)" if gap is not None else "")
            + f", contrast {contrast:.2g}, {'viscous' if mats[0].mu_v else 'elastic'} matrix, "
            f"{opts.get('incompressibility', 'mixed')}; {load}")


def _step_text(s):
    parts = []
    for i in range(3):
        for j in range(3):
            v = s.F_value[i, j]
            if s.F_given[i, j] and (v != 1.0 if i == j else v != 0.0):
                parts.append(f"F{i + 1}{j + 1} -> {v:g}")
    if s.magnetic is not None:
        kind, v = s.magnetic
        parts.append(f"{kind}3 = {v[2] * 1e3:g} mT")
    return f"{', '.join(parts) or 'hold'} in {s.duration:g} s / {s.increments} inc"


# ------------------------------------------------------------------------------ invariants


def check_bounds(result, steps, options):
    """Violations of the solver's documented bounds in a (possibly partial) result, as strings.

    Per nominal increment k the result sums its converged sub-increments, which it does not record
    separately. A cut-back halves the sub-increment and two successes double it back, so it never
    drops below dt_nom / 2^c, c = min(cut-backs so far in the step, max_cutbacks); an increment thus
    has at most S = 2^c converged sub-increments, each of at most max_newton Newton iterations, each
    of which makes one Krylov solve of at most krylov_growth x max_krylov iterations; and at most
    max_cutbacks + S cut-backs (every halving beyond max_cutbacks needs a doubling, i.e. two successes). Also: no
    non-finite value in any history.
    """
    max_newton = options.get("max_newton", 30)
    max_krylov = int(options.get("krylov_growth", 4.0) * options.get("max_krylov", 2000))
    max_cut = options.get("max_cutbacks", 6)
    bad = []
    for key in result._HISTORY:
        v = np.asarray(getattr(result, key), dtype=float)
        if v.size and not np.all(np.isfinite(v)):
            bad.append(f"non-finite entries in {key}")
    newton = np.asarray(result.newton_iterations)
    krylov = np.asarray(result.krylov_iterations)
    cut = np.asarray(result.cutbacks)
    if newton.size and (newton[0] != 0 or krylov[0] != 0):
        bad.append("row 0 (the initial state) has iterations")
    k = 1
    for s in steps:
        c_step = 0
        for _ in range(s.increments):
            if k >= len(newton):
                return bad
            c_step += int(cut[k])
            subs = 2 ** min(c_step, max_cut)
            if newton[k] < 0 or krylov[k] < 0 or cut[k] < 0:
                bad.append(f"increment {k}: negative counter")
            if cut[k] > max_cut + subs:
                bad.append(f"increment {k}: {cut[k]} cut-backs > {max_cut} + {subs}")
            if newton[k] > max_newton * subs:
                bad.append(f"increment {k}: {newton[k]} Newton iterations > {max_newton} x {subs} sub-increments")
            if krylov[k] > max_krylov * newton[k]:
                bad.append(f"increment {k}: {krylov[k]} Krylov iterations > {max_krylov} (the raised bound) x "
                           f"{newton[k]} Newton")
            k += 1
    if k < len(newton):
        bad.append(f"{len(newton) - 1} increments recorded, the load has {k - 1}")
    return bad
