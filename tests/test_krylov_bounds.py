"""Krylov iteration bounds of the default solver on near-rigid particles under large compression.

SC 20 %, the paper's matrix without its viscous branch, particles 7.94e7 x its modulus (exact rigid
bodies, ``rigid_particles="auto"``), F33: 1 -> 0.8 in 4 increments, lateral faces stress free, one
thread. The default reference medium there (``reference_medium="auto"``: the deformed matrix's
tangent, refreshed at every increment, where the particles are rigid bodies) needs a tenth fewer
MINRES iterations than the isotropic rest tangent (a quarter with plain Q1-P0 pressures,
bench/studies/RIGID_KNOBS.md); the bounds below
are the counts measured at this commit plus ~10 %, so a change that makes the method slower fails
here, and the reference medium must not move the answer beyond the Newton tolerances.
"""
import warnings

import pytest

import fftmre
from fftmre import Material, Step

MATRIX = fftmre.paper_materials()[0].with_(mu_v=0.0)
CONTRAST = 7.94e7
N = 12
#: (Newton, Krylov) bounds at 12^3 with the defaults: F33 = 0.8 in 4 increments (measured 13 / 457)
#: and F33 = 0.98 in one (3 / 67), converged to tol = 1e-8 (the round-off floor leaves the rigid
#: particles' modulus out). With plain Q1-P0 pressures (pressure_stabilisation=0) they were 16 / 1207
#: and 4 / 138: the jump-stabilised pressures halve them.
COMPRESSION_BOUND = (14, 505)
REST_BOUND = (3, 74)
#: Krylov per Newton step at rest, 24^3 over 12^3 (measured 30.3 / 22.3 = 1.36; plain pressures 73 / 34.5 = 2.1)
GRID_RATIO_BOUND = 1.45


def _solve(F33, increments, n=N, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rve = fftmre.lattice("sc", 0.2, n)
        step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, F33]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                    increments=increments)
        return fftmre.solve(rve, [MATRIX, Material(mu=CONTRAST * MATRIX.mu)], step, threads=1, **kw)


@pytest.fixture(scope="module")
def compressed():
    return _solve(0.8, 4)


def test_default_reference_with_rigid_particles(compressed):
    assert compressed.info["rigid_particles"] and compressed.info["reference_medium"] == "tangent"


def test_default_reference_without_rigid_particles():
    res = _solve(0.98, 1, rigid_particles=False, max_newton=1, tol=1.0, tol_J=1.0)
    assert not res.info["rigid_particles"] and res.info["reference_medium"] == "isotropic"


def test_compression_krylov_bound(compressed):
    newton, krylov = int(compressed.newton_iterations.sum()), int(compressed.krylov_iterations.sum())
    assert newton <= COMPRESSION_BOUND[0] and krylov <= COMPRESSION_BOUND[1], (newton, krylov)


def test_rest_krylov_bound():
    res = _solve(0.98, 1)
    newton, krylov = int(res.newton_iterations.sum()), int(res.krylov_iterations.sum())
    assert newton <= REST_BOUND[0] and krylov <= REST_BOUND[1], (newton, krylov)


def test_isotropic_reference_is_slower_and_solves_the_same_problem(compressed):
    old = _solve(0.8, 4, reference_medium="isotropic")
    assert old.info["reference_medium"] == "isotropic"
    # the tangent reference needs at most 0.95 of the isotropic one's iterations (measured 457 / 526 =
    # 0.87; 0.76 with plain Q1-P0 pressures, whose count the misfit of the deformed matrix raised more)
    assert compressed.krylov_iterations.sum() <= 0.95 * old.krylov_iterations.sum()
    # the same discrete problem: the load's stress and the lateral stretch agree to the Newton
    # tolerances (measured 3e-9 relative in P33; the shear reactions P31, P32 are round-off, ~1e-2 Pa)
    assert compressed.P[-1][2, 2] == pytest.approx(old.P[-1][2, 2], rel=1e-6)
    assert compressed.F[-1][0, 0] == pytest.approx(old.F[-1][0, 0], rel=1e-8)


def test_rest_krylov_count_is_nearly_flat_in_the_grid():
    """The pressure band of plain Q1-P0 made the count per Newton step double from 12^3 to 24^3; the
    jump-stabilised pressures keep it within GRID_RATIO_BOUND."""
    counts = {}
    for n in (12, 24):
        res = _solve(0.98, 1, n=n)
        counts[n] = res.krylov_iterations.sum() / res.newton_iterations.sum()
    assert counts[24] / counts[12] <= GRID_RATIO_BOUND, counts
