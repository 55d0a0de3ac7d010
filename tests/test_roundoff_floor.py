"""The stiff phase carries the stress: incompressible laminates and columns at contrast 8e7.

Closed form (both cases). Two incompressible neo-Hookean phases, macro F33 = lam prescribed, every
other average stress zero. For a laminate normal to e3 the in-plane stretch is shared by the layers
(compatibility) and J = 1 in each fixes the normal stretch: F = diag(a, a, lam), a = lam^-1/2, in
every layer, the stiff one too. For a column along e3 spanning the cell, F33 = lam along every
column of voxels and the same homogeneous F satisfies J = 1 and compatibility. With a homogeneous
F the pressure of each phase can make P11 = P22 = 0 there: P = mu F - p F^-T (paper's convention),
p = mu a^2, and P33 = mu (lam - a^2 / lam) = mu (lam - lam^-2). Equilibrium holds (P33 is uniform
along e3, and P.n = 0 on the in-plane normals of a column's side), so this is the solution, of
the Q1 problem too (a homogeneous F is exact in Q1), and <P33> = <mu> (lam - lam^-2): the
parallel (Voigt) rule, exactly.
"""
import re

import numpy as np
import pytest

import fftmre
from fftmre import Step
from fftmre.solver import increment
from fftmre.solver.krylov import KrylovInfo

EPS = np.finfo(float).eps


def _materials():
    matrix, particle = fftmre.paper_materials()
    return [matrix.with_(mu_v=0.0), particle.with_(chi=0.0, mu0_ms=0.0)]


def _compression(lam, increments):
    return Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, lam]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                increments=increments)


def _column(n, radius=0.3):
    x = (np.arange(n) + 0.5) / n - 0.5
    X, Y = np.meshgrid(x, x, indexing="ij")
    return np.repeat((X ** 2 + Y ** 2 < radius ** 2)[:, :, None], n, axis=2).astype(np.int8)


def _exact_P33(mats, phase, lam):
    c = float(np.mean(phase == 1))
    return ((1 - c) * mats[0].mu + c * mats[1].mu) * (lam - lam ** -2)


def _dense_solve(A, b, M, rtol=1e-6, maxiter=500, **kw):
    """The Newton system solved exactly (small grids): A in the symmetric scaling M^1/2 A M^1/2,
    least squares discarding the exact null modes (Q1-P0 plane checkerboards of the pressure)."""
    n = b.size
    e = np.zeros(n)
    Ad, Md = np.empty((n, n)), np.empty((n, n))
    for i in range(n):
        e[i] = 1.0
        Ad[:, i], Md[:, i] = A(e), M(e)
        e[i] = 0.0
    w, V = np.linalg.eigh(0.5 * (Md + Md.T))
    Mh = (V * np.sqrt(np.maximum(w, 0.0))) @ V.T
    x = Mh @ np.linalg.lstsq(Mh @ Ad @ Mh, Mh @ b, rcond=1e-15)[0]
    info = KrylovInfo()
    info.iterations, info.converged, info.initial = 1, True, 1.0
    info.residual = float(np.linalg.norm(Mh @ (b - Ad @ x)) / max(np.linalg.norm(Mh @ b), 1e-300))
    return x, info


def test_laminate_normal_compression_8e7_newton_with_exact_linear_solves(monkeypatch):
    """With exact linear solves Newton converges to the closed form at 8e7 in one increment: the
    nonlinear problem is well posed and its converged state, at round-off, passes the floor. Plain
    pressures: with the jump term this least-squares solve does not converge (|J - 1 + G p| stays at
    0.13 from the first step; the operator matches finite differences of the residual there), while
    MINRES with the coarse pressure correction does (the next test, default options)."""
    monkeypatch.setattr(increment, "minres", _dense_solve)
    mats = _materials()
    phase = np.zeros((4, 4, 8), np.int8)
    phase[:, :, 3:5] = 1
    lam = 0.9
    res = fftmre.solve(phase, mats, _compression(lam, 1), tol=1e-10, max_cutbacks=0, pressure_filter=False,
                       pressure_stabilisation=0)
    assert res.P[-1][2, 2] == pytest.approx(_exact_P33(mats, phase, lam), rel=1e-9)
    np.testing.assert_allclose(np.diag(res.F[-1])[:2], lam ** -0.5, rtol=1e-10)
    assert np.abs(res.P[-1] - np.diag(np.diag(res.P[-1]))).max() < 1e-9 * abs(res.P[-1][2, 2])
    floor = res.info["equilibrium_floor"]
    assert len(floor) == res.n_increments + 1
    contrast = mats[1].mu / mats[0].mu
    assert floor[0] == pytest.approx(increment.ROUNDOFF_FACTOR * EPS * contrast, rel=1e-12)
    assert floor[1] > floor[0]  # the stiff layer's stretch and pressure raised it
    assert res.residual[-1] <= floor[-1]
    assert res.max_J_error[-1] <= 1e-6


@pytest.mark.parametrize("increments", [1, 2])
def test_laminate_normal_compression_8e7_closed_form(increments):
    """MINRES alone stalls here (the matrix's mean pressure is resisted only by the stiff layers'
    in-plane stretch: a preconditioned eigenvalue ~1.4e-6 against ~1e8); the coarse pressure
    correction, switched on by that stall, resolves it."""
    mats = _materials()
    rve = fftmre.laminate(0.25, 8, normal=2)
    lam = 0.9
    res = fftmre.solve(rve, mats, _compression(lam, increments), max_cutbacks=0)
    assert res.converged and res.n_increments == increments
    assert res.P[-1][2, 2] == pytest.approx(_exact_P33(mats, rve.phase, lam), rel=1e-6)
    np.testing.assert_allclose(np.diag(res.F[-1])[:2], lam ** -0.5, rtol=1e-8)
    assert np.abs(res.P[-1] - np.diag(np.diag(res.P[-1]))).max() < 1e-6 * abs(res.P[-1][2, 2])
    assert res.info["coarse_pressure"] is True
    assert np.all(res.residual[1:] <= np.asarray(res.info["equilibrium_floor"][1:]))


def test_laminate_normal_compression_8e7_stalls_without_coarse_pressure(monkeypatch):
    """The stall the coarse correction mends is reported, not accepted: far from round-off (|J-1|
    ~3e-4 in the matrix layers, their lateral stresses ~ +-6e6 matrix moduli where the exact ones
    are 0), the message names |J-1| above tol_J."""
    orig = increment.NewtonOptions.__init__
    monkeypatch.setattr(increment.NewtonOptions, "__init__",
                        lambda self, *a, **k: orig(self, *a, **{**k, "coarse_pressure": False}))
    mats = _materials()
    rve = fftmre.laminate(0.25, 8, normal=2)
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, mats, _compression(0.9, 1), max_cutbacks=0)
    assert err.value.reason == "stagnation"
    unmet = str(err.value).split("above tolerance: ")[1].split("; met:")[0]
    J = float(re.search(r"\|J-1\| ([0-9.e+-]+) \(tol_J", unmet).group(1))
    assert J > 1e-5
    assert err.value.result.n_increments == 0


@pytest.mark.parametrize("n, lam", [(8, 0.8), (12, 0.9)])
def test_column_compressed_along_axis_8e7(n, lam):
    """A particle column spanning the cell carries the load in parallel: the Voigt rule is exact."""
    mats = _materials()
    phase = _column(n)
    res = fftmre.solve(phase, mats, _compression(lam, 2))
    assert res.converged and res.n_increments == 2
    assert res.info["coarse_pressure"] is False  # the matrix deforms around the column: no mode to mend
    assert res.P[-1][2, 2] == pytest.approx(_exact_P33(mats, phase, lam), rel=1e-6)
    np.testing.assert_allclose(np.diag(res.F[-1])[:2], lam ** -0.5, rtol=1e-8)
    floor = np.asarray(res.info["equilibrium_floor"])
    assert np.all(res.residual[1:] <= floor[1:])
    assert np.all(np.diff(floor) > 0)  # stress, pressure and stretch grow with the compression
    fmax = lam ** -0.5  # the largest |F_ij| of the closed form
    contrast = mats[1].mu / mats[0].mu
    assert floor[-1] >= increment.ROUNDOFF_FACTOR * EPS * contrast * fmax ** 2 * (1 - 1e-9)


def test_tol_J_out_of_reach_names_J():
    """tol_J below what the solve reaches: the message names |J-1|, not the equilibrium that met its
    tolerance, and says how far tol_J can go."""
    mats = _materials()
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(_column(8), mats, _compression(0.9, 1), tol_J=1e-12, max_cutbacks=1)
    msg = str(err.value)
    assert err.value.reason == "stagnation"
    unmet, met = msg.split("above tolerance: ")[1].split("; met: ")
    assert unmet.startswith("|J-1|") and "tol_J 1.0e-12" in unmet and "equilibrium" not in unmet
    assert met.startswith("equilibrium residual")
    reached = float(re.search(r"did not go below ([0-9.e+-]+) in this attempt", msg).group(1))
    value = float(re.search(r"\|J-1\| ([0-9.e+-]+) \(tol_J", unmet).group(1))
    assert 1e-12 < reached <= value * (1 + 1e-2)
    assert f"raise tol_J above {reached:.1e}" in msg
    assert "smaller increments" not in msg


def test_stagnation_message_names_each_unmet_quantity():
    class Opts:
        tol, tol_J = 1e-8, 1e-6

    msg, hint = increment.stagnation_message(3e-6, 2e-7, 1e-9, 1e-8, Opts, 1e-12, 2e-7)
    assert msg.startswith("Newton stagnated above tolerance: equilibrium residual 3.00e-06 (tolerance 1.0e-08)")
    assert "met: |J-1| 2.00e-07 (tol_J 1.0e-06), stress-control residual 1.00e-09" in msg and hint is None
    msg, hint = increment.stagnation_message(1e-9, 2e-7, 5e-6, 1e-8, Opts, 1e-12, 2e-7)
    assert "tolerance: stress-control residual 5.00e-06" in msg and hint is None
    # the tolerance that applied is the floor: the message says so
    msg, _ = increment.stagnation_message(3e-6, 3e-4, 0.0, 8.8e-7, Opts, 8.8e-7, 3e-4)
    assert "equilibrium residual 3.00e-06 (tolerance 8.8e-07), |J-1| 3.00e-04 (tol_J 1.0e-06)" in msg
    assert "round-off floor" in msg and "met:" not in msg


def test_rigid_particles_do_not_raise_the_floor():
    """Particles solved as exact rigid bodies carry no stress in the reduced system, so their modulus
    is not in the floor: SC 20 % at 8e7 (rigid) converges to the requested tol, and its floor is
    the matrix's, the same at contrast 1e4 and 8e7 (where, with the particle modulus in it, it
    would be ~1e-6 and Newton would stop a hundred times above tol)."""
    mats = _materials()
    floors = {}
    for contrast in (1e4, 7.94e7):
        res = fftmre.solve(fftmre.lattice("sc", 0.2, 8), [mats[0], fftmre.Material(mu=contrast * mats[0].mu)],
                           _compression(0.98, 1), threads=1,
                           rigid_particles=True)
        assert res.info["rigid_particles"]
        floors[contrast] = res.info["equilibrium_floor"][-1]
        assert res.residual[-1] <= 1e-8
    assert floors[7.94e7] < 1e-12
    assert floors[7.94e7] == pytest.approx(floors[1e4], rel=1e-3)
