"""The viscous matrix inside the full solver: exact and limit solutions, cut-back, restart."""
import numpy as np
import pytest

import fftmre
from fftmre import Material, Step
from fftmre.materialpoint import uniaxial_ode, uniaxial_response
from fftmre.solver import stepping
from fftmre.solver.errors import NewtonFailure

MATRIX = Material(mu=1.03e3, mu_v=1.52e3, tau_v=0.22e3)  # relaxation time tau_v / (sqrt 2 mu_v) = 0.10 s
FREE_LATERAL = dict(P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])


def uniaxial(lam, duration, increments):
    return Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, lam]], duration=duration, increments=increments,
                **FREE_LATERAL)


def ramp_hold(lam=0.9, ramp=0.1, hold=0.4, n_ramp=10, n_hold=20):
    return [uniaxial(lam, ramp, n_ramp), uniaxial(lam, hold, n_hold)]


def test_homogeneous_equals_material_point_update():
    """Same backward-Euler steps as the homogeneous material point: identical stress history (to a
    tolerance below the comparison's: from a predicted start Newton stops as soon as it is within tol)."""
    res = fftmre.solve(np.zeros((4, 4, 4), int), [MATRIX], ramp_hold(), tol=1e-11)
    ref = uniaxial_response(MATRIX.mu, MATRIX.mu_v, MATRIX.tau_v, res.time, res.F[:, 2, 2])
    assert np.allclose(res.P[:, 2, 2], ref, rtol=1e-9, atol=1e-9 * abs(ref).max())
    assert "viscosity (backward_euler)" in res.info["physics"]
    # the lateral faces are stress free and the cell stays incompressible
    assert np.allclose(res.P_mech[:, 0, 0], 0.0, atol=1e-6 * abs(ref).max())
    assert np.allclose(np.linalg.det(res.F), 1.0, atol=1e-9)


def test_first_order_in_time_against_ode():
    """Backward Euler converges at first order to the continuous model (solve_ivp)."""
    errs = []
    for k in (1, 2, 4):
        res = fftmre.solve(np.zeros((2, 2, 2), int), [MATRIX], ramp_hold(n_ramp=5 * k, n_hold=10 * k))
        exact = uniaxial_ode(MATRIX.mu, MATRIX.mu_v, MATRIX.tau_v, res.time, res.F[:, 2, 2])
        errs.append(np.abs(res.P[:, 2, 2] - exact).max())
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > 0.8) and np.all(rates < 1.3), (errs, rates)


def test_long_time_and_instantaneous_limits():
    lam = 0.9
    phase = np.zeros((2, 2, 2), int)
    slow = fftmre.solve(phase, [MATRIX], [uniaxial(lam, 1e-3, 1), uniaxial(lam, 50.0, 10)])
    fast = fftmre.solve(phase, [MATRIX], [uniaxial(lam, 1e-7, 1)])
    nh = lam - lam ** -2
    assert slow.P[-1, 2, 2] == pytest.approx(MATRIX.mu * nh, rel=1e-6)
    assert fast.P[-1, 2, 2] == pytest.approx((MATRIX.mu + MATRIX.mu_v) * nh, rel=1e-5)


def test_viscous_laminate_normal_load():
    """Layers normal to the load: incompressibility and in-plane compatibility make F the same in
    both layers, so the cell responds as the volume average of the two homogeneous layer responses."""
    phase = np.zeros((2, 2, 8), int)
    phase[:, :, 5:] = 1
    soft = MATRIX
    other = Material(mu=3e3, mu_v=0.5e3, tau_v=0.05e3)
    res = fftmre.solve(phase, [soft, other], ramp_hold(lam=0.85, n_ramp=4, n_hold=6), fields=True)
    c1 = 3.0 / 8.0
    lam = res.F[:, 2, 2]
    exact = ((1 - c1) * uniaxial_response(soft.mu, soft.mu_v, soft.tau_v, res.time, lam)
             + c1 * uniaxial_response(other.mu, other.mu_v, other.tau_v, res.time, lam))
    assert np.allclose(res.P[:, 2, 2], exact, rtol=1e-8, atol=1e-8 * abs(exact).max())
    F = res.fields["F"]
    assert np.allclose(F, res.F[-1], atol=1e-8)  # uniform deformation in both layers
    P33 = res.fields["P"][..., 2, 2]
    assert np.allclose(P33, P33.mean(), rtol=1e-7)  # traction continuity across the layers


def test_exponential_update_keeps_det_Fv():
    phase = np.zeros((2, 2, 2), int)
    be = fftmre.solve(phase, [MATRIX], ramp_hold(n_ramp=4, n_hold=4))
    ex = fftmre.solve(phase, [MATRIX], ramp_hold(n_ramp=4, n_hold=4), viscous_update="exponential")
    assert ex.info["max_det_Fv_error"] < 1e-12
    assert be.info["max_det_Fv_error"] > 1e-6  # the paper's update drifts (reported, not hidden)
    exact = uniaxial_ode(MATRIX.mu, MATRIX.mu_v, MATRIX.tau_v, ex.time, ex.F[:, 2, 2])
    # both first order: comparable errors against the continuous model
    e_be = np.abs(be.P[:, 2, 2] - exact).max()
    e_ex = np.abs(ex.P[:, 2, 2] - exact).max()
    assert 0.2 < e_ex / e_be < 5.0


def test_no_viscous_state_without_branch():
    res = fftmre.solve(np.zeros((2, 2, 2), int), [MATRIX.with_(mu_v=0.0)], ramp_hold(n_ramp=2, n_hold=2))
    assert not any("viscosity" in p for p in res.info["physics"])
    assert "max_det_Fv_error" not in res.info


@pytest.mark.parametrize("predictor", ["none", "quadratic"])
def test_cut_back_matches_small_increments(monkeypatch, predictor):
    """A failed increment is halved; the run ends where a run with those halves from the start does.
    With the predictor, a failure from a predicted start is a miss: the halves start from the
    accepted state, not from another prediction."""
    phase = np.zeros((2, 2, 4), int)
    phase[:, :, 3] = 1
    mats = [MATRIX, Material(mu=20e3)]
    real = stepping.newton_solve
    calls = {"n": 0}

    def failing_once(problem, F_target, opts, log=None, **kw):
        calls["n"] += 1
        if calls["n"] == 2:  # the second increment fails once
            raise NewtonFailure("max_iterations", "forced failure", 0)
        return real(problem, F_target, opts, log, **kw)

    monkeypatch.setattr(stepping, "newton_solve", failing_once)
    lam, dt = 0.9, 0.025
    cut = fftmre.solve(phase, mats, [uniaxial(lam, 4 * dt, 4)], predictor=predictor, tol=1e-11)
    monkeypatch.setattr(stepping, "newton_solve", real)
    l1, l2 = 1 + (lam - 1) * 0.25, 1 + (lam - 1) * 0.5
    ref = fftmre.solve(phase, mats, [uniaxial(l1, dt, 1), uniaxial(l2, dt, 2), uniaxial(lam, 2 * dt, 2)],
                       predictor=predictor, tol=1e-11)
    assert cut.cutbacks[2] == 1
    assert cut.info.get("predictor_misses", 0) == (0 if predictor == "none" else 1)
    assert cut.P[-1, 2, 2] == pytest.approx(ref.P[-1, 2, 2], rel=1e-8)
    assert cut.P[2, 2, 2] == pytest.approx(ref.P[3, 2, 2], rel=1e-8)


def test_restart_from_checkpoint_continues_exactly():
    phase = np.zeros((2, 2, 4), int)
    phase[:, :, 3] = 1
    mats = [MATRIX, Material(mu=20e3)]
    steps = ramp_hold(n_ramp=3, n_hold=3)
    saved = {}

    def keep(result, k):
        if k == 4:  # inside the hold step
            saved.update(result.checkpoint())

    full = fftmre.solve(phase, mats, steps, on_increment=keep)
    rest = fftmre.solve(phase, mats, steps, restart=saved)
    assert rest.n_increments == 2
    assert np.allclose(rest.time, full.time[4:])
    # the checkpoint holds the predictor's states too: the restarted solve takes the same path
    assert np.array_equal(rest.P, full.P[4:])
    assert np.array_equal(rest.newton_iterations[1:], full.newton_iterations[5:])
    with pytest.raises(ValueError, match="increments"):
        fftmre.solve(phase, mats, ramp_hold(n_ramp=2, n_hold=3), restart=saved)
