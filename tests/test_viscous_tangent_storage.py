"""The stored viscous tangents in float32: the float64 tangent rounded once, and the same converged solves."""
import numpy as np
import pytest

import fftmre
from fftmre import Material, Step
from fftmre.discretization import make_discretization
from fftmre.grid import Grid
from fftmre.materials import model as model_module
from fftmre.materials.model import MechanicsModel

MATRIX = Material(mu=1.03e3, mu_v=1.52e3, tau_v=0.22e3)
PARTICLE = Material(mu=2.0e4, chi=30.0, mu0_ms=2.5)
STRESS_FREE = dict(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]])


def _tangents(disc, dtype, symmetric):
    rng = np.random.default_rng(4)
    phase = (rng.random((4, 5, 6)) < 0.3).astype(np.int8)
    d = make_discretization(disc, Grid(phase.shape, planner="estimate"))
    model = MechanicsModel([Material(mu=1.0, mu_v=1.5, tau_v=0.2), Material(mu=50.0)], phase, d.nq, d.weights,
                           1.0)
    model.viscous_tangent_dtype = dtype
    model.symmetric_tangent = symmetric
    model.begin_increment(0.05)
    F = np.eye(3) + 0.15 * rng.standard_normal((phase.size * d.nq, 3, 3))
    p = 0.3 * rng.standard_normal(phase.size)
    P = np.zeros_like(F)
    model.stress(F, p, P, np.ones(phase.size))
    return model._A_v, P


@pytest.mark.parametrize("disc", ["fe", "fourier"])
@pytest.mark.parametrize("symmetric", [True, False])
def test_stored_tangent_is_the_float64_one_rounded_once(disc, symmetric):
    assert model_module.VISCOUS_TANGENT_DTYPE == np.float32
    A32, P32 = _tangents(disc, np.float32, symmetric)
    A64, P64 = _tangents(disc, np.float64, symmetric)
    assert A32.dtype == np.float32 and A32.shape == A64.shape == (A64.shape[0], 45 if symmetric else 81)
    assert A32.nbytes * 2 == A64.nbytes
    assert np.array_equal(A32, A64.astype(np.float32))
    assert np.array_equal(P32, P64)  # the stress does not pass through the stored tangent


def _viscous_solves(monkeypatch, disc, steps):
    phase = np.zeros((6, 6, 6), int)
    phase[1:4, 1:4, 1:4] = 1
    out = {}
    for dtype in (np.float64, np.float32):
        monkeypatch.setattr(model_module, "VISCOUS_TANGENT_DTYPE", dtype)
        out[dtype] = fftmre.solve(phase, [MATRIX, PARTICLE], steps, discretization=disc, tol=1e-9)
    return out[np.float64], out[np.float32]


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_float32_tangent_keeps_the_newton_path_of_a_relaxing_compression(monkeypatch, disc):
    """MINRES with the packed symmetric part: the same state to the tolerance and, where Newton converges
    at its own rate (fe), the same Newton counts. The fourier solve of this cube takes line-searched
    steps whose lengths a round-off change can move, so its counts are compared in total only."""
    steps = [Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.95]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                  duration=0.1, increments=3)]
    r64, r32 = _viscous_solves(monkeypatch, disc, steps)
    if disc == "fe":
        assert list(r32.newton_iterations) == list(r64.newton_iterations)
    else:
        assert abs(int(np.sum(r32.newton_iterations)) - int(np.sum(r64.newton_iterations))) <= 2
    scale = np.abs(r64.P).max()
    assert np.abs(r32.P - r64.P).max() <= 1e-8 * scale
    assert abs(r64.P[-1, 2, 2]) > 100.0  # the branch is loaded: hundreds of Pa


def test_float32_tangent_keeps_the_newton_path_under_a_field(monkeypatch):
    """GMRES with the exact nonsymmetric tangent (stress-free magnetostriction of a viscous composite)."""
    steps = [Step(b=[0, 0, 0.03], duration=0.05, increments=2, **STRESS_FREE)]
    r64, r32 = _viscous_solves(monkeypatch, "fe", steps)
    assert list(r32.newton_iterations) == list(r64.newton_iterations)
    assert abs(r64.F[-1, 2, 2] - 1.0) > 1e-5  # the cell deforms under the field
    assert np.abs(r32.F - r64.F).max() <= 1e-9
    assert np.abs(r32.m - r64.m).max() <= 1e-7 * np.abs(r64.m).max()
