"""The viscous tangent computed when the operator needs it: the same numbers to the bit as computing it
with every stress evaluation, and only at the states that are linearized."""
import numpy as np
import pytest

import fftmre
from fftmre import Material, Step
from fftmre.discretization import make_discretization
from fftmre.grid import Grid
from fftmre.materials import model as model_module
from fftmre.materials import viscous as vb
from fftmre.materials.model import MechanicsModel

MATRIX = Material(mu=1.03e3, mu_v=1.52e3, tau_v=0.22e3)
PARTICLE = Material(mu=2.0e4)


def _points(m, seed=0):
    rng = np.random.default_rng(seed)
    F = np.eye(3) + 0.2 * rng.standard_normal((m, 3, 3))
    F[3] *= -1.0  # det F < 0: BREAKDOWN, the zero tangent
    Fvo = np.eye(3) + 0.05 * rng.standard_normal((m, 3, 3))
    Fvo /= np.cbrt(np.linalg.det(Fvo))[:, None, None]
    return F, Fvo


@pytest.mark.parametrize("dt", [0.0, 0.05, 5.0, 1e4])
def test_stress_then_tangent_equals_the_branch_to_the_bit(dt):
    """isochoric_stress + isochoric_tangent against isochoric_branch: Fv, P, A and flags identical,
    including a point with det F < 0, dt = 0 (the frozen branch) and huge steps (continuation in k)."""
    m = 300
    F, Fvo = _points(m)
    idx = np.arange(m)[::-1].copy()
    args = (0.7, 0.2, dt)
    Fv1, P1, A1, f1 = np.empty_like(F), np.full_like(F, 0.25), np.empty((m, 3, 3, 3, 3)), np.empty(m, np.int32)
    vb.isochoric_branch(F, idx, Fvo, *args, vb.BACKWARD_EULER, Fv1, P1, A1, f1)
    Fv2, P2, A2, f2 = np.empty_like(F), np.full_like(F, 0.25), np.full((m, 3, 3, 3, 3), np.nan), np.empty(m, np.int32)
    vb.isochoric_stress(F, idx, Fvo, *args, Fv2, P2, f2)
    Fv_after_stress = Fv2.copy()
    fallbacks = vb.isochoric_tangent(F, idx, Fvo, *args, Fv2, f2, A2)
    assert fallbacks == 0
    assert np.array_equal(Fv2, Fv_after_stress)  # the tangent pass leaves Fv alone
    assert np.array_equal(f1, f2) and f1[m - 1 - 3] == vb.BREAKDOWN and np.count_nonzero(f1) >= 1
    assert np.array_equal(Fv1, Fv2)
    assert np.array_equal(P1, P2)
    assert np.array_equal(A1, A2)
    if dt == 0.0:  # the frozen branch: dP_ij/dF_kl of mu_v F at J^-1/3 F, nonzero
        assert np.abs(A1[0]).max() > 0.1


def _model(phase, disc="fe"):
    d = make_discretization(disc, Grid(phase.shape, planner="estimate"))
    model = MechanicsModel([Material(mu=1.0, mu_v=1.5, tau_v=0.2), Material(mu=50.0)], phase, d.nq, d.weights, 1.0)
    return model, d


def test_tangent_is_computed_once_per_state_and_only_when_asked(monkeypatch):
    rng = np.random.default_rng(2)
    phase = (rng.random((4, 5, 6)) < 0.3).astype(np.int8)
    model, d = _model(phase)
    calls = {"tangent": 0}
    orig = vb.isochoric_tangent

    def counted(*a):
        calls["tangent"] += 1
        return orig(*a)

    monkeypatch.setattr(vb, "isochoric_tangent", counted)
    model.begin_increment(0.05)
    F = np.eye(3) + 0.1 * rng.standard_normal((phase.size * d.nq, 3, 3))
    p = np.zeros(phase.size)
    P = np.zeros_like(F)
    for _ in range(3):  # stress evaluations without an operator: no tangent
        P[...] = 0.0
        model.stress(F, p, P, np.ones(phase.size))
    assert calls["tangent"] == 0
    A1 = model.voxel_laws(np.ones(phase.size), p)[7].copy()
    A2 = model.voxel_laws(np.ones(phase.size), p)[7]
    assert calls["tangent"] == 1 and np.array_equal(A1, A2)  # the second use finds it current
    dF = rng.standard_normal(F.shape)
    dP = np.zeros_like(F)
    model.tangent_apply(F, p, np.ones(phase.size), dF, np.zeros(phase.size), dP, np.zeros(phase.size))
    assert calls["tangent"] == 1
    # eager: the same rows at the stress call itself
    eager, _ = _model(phase)
    monkeypatch.setattr(type(eager), "lazy_viscous_tangent", False)
    eager.begin_increment(0.05)
    eager.stress(F, p, np.zeros_like(F), np.ones(phase.size))
    assert np.array_equal(eager._A_v, A1)


def test_a_tangent_lost_to_accept_is_an_error_not_a_wrong_operator():
    rng = np.random.default_rng(3)
    phase = np.zeros((3, 3, 4), np.int8)
    model, d = _model(phase)
    model.begin_increment(0.05)
    F = np.eye(3) + 0.1 * rng.standard_normal((phase.size * d.nq, 3, 3))
    p = np.zeros(phase.size)
    model.stress(F, p, np.zeros_like(F), np.ones(phase.size))
    model.accept()
    with pytest.raises(RuntimeError, match="evaluate the stress again"):
        model.voxel_laws(np.ones(phase.size), p)
    model.stress(F, p, np.zeros_like(F), np.ones(phase.size))
    model.voxel_laws(np.ones(phase.size), p)  # a new evaluation makes it available again


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_lazy_and_eager_viscous_solves_are_identical(monkeypatch, disc):
    """A relaxing compression of a viscous matrix around a stiff cube, two increments: every history
    the same to the bit whether the tangent is computed lazily (default) or with every evaluation."""
    phase = np.zeros((6, 6, 6), int)
    phase[1:4, 1:4, 1:4] = 1
    steps = [Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.95]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                  duration=0.1, increments=2)]
    out = {}
    for lazy in (True, False):
        monkeypatch.setattr(model_module.MechanicsModel, "lazy_viscous_tangent", lazy)
        out[lazy] = fftmre.solve(phase, [MATRIX, PARTICLE], steps, discretization=disc, tol=1e-9)
    a, b = out[True], out[False]
    assert np.array_equal(np.asarray(a.P), np.asarray(b.P))
    assert list(a.newton_iterations) == list(b.newton_iterations)
    assert list(a.krylov_iterations) == list(b.krylov_iterations)
    assert np.asarray(a.P)[-1, 2, 2] < 0.0
