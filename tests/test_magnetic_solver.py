"""The coupled magneto-mechanical solve: exact laminates, controls, energy consistency, skipping."""
import numpy as np
import pytest
from scipy.optimize import brentq

import fftmre
from fftmre import MU0, Material, Step
from fftmre import cell

MATRIX = Material(mu=1.0e3)
PARTICLE = Material(mu=1.0e5, chi=30.0, mu0_ms=2.5)
STRESS_FREE = dict(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]])


def induction(H, mat):
    """B(H) of a phase at F = I (T), H along one axis (A/m)."""
    if mat.chi == 0:
        return MU0 * H
    ms = mat.mu0_ms / MU0
    return MU0 * (H + ms * np.tanh(mat.chi * H / ms))


def laminate(n=8, layers=3):
    phase = np.zeros((2, 2, n), int)
    phase[:, :, n - layers:] = 1
    return phase, layers / n


@pytest.mark.parametrize("b3", [0.02, 0.6])  # linear regime and well into particle saturation
def test_laminate_across_layers(b3):
    """b normal to the layers: B3 is continuous, H3 differs per layer; with the paper's stress
    measure the stress-free laminate does not deform at all."""
    phase, c = laminate()
    res = fftmre.solve(phase, [MATRIX, PARTICLE], [Step(b=[0, 0, b3], increments=2, **STRESS_FREE)],
                       fields=True)
    H_m = b3 / MU0
    H_p = brentq(lambda H: induction(H, PARTICLE) - b3, 0.0, H_m)
    assert res.H[-1, 2] == pytest.approx((1 - c) * H_m + c * H_p, rel=1e-7)
    assert np.allclose(res.F[-1], np.eye(3), atol=1e-9)
    assert np.allclose(res.b[-1], [0, 0, b3], rtol=1e-9, atol=1e-12)
    Hz = res.fields["H"][..., 2]
    assert np.allclose(Hz[:, :, 0], H_m, rtol=1e-7) and np.allclose(Hz[:, :, -1], H_p, rtol=1e-7)
    assert res.m[-1, 2] == pytest.approx(res.b[-1, 2] / MU0 - res.h[-1, 2], rel=1e-12)


def test_laminate_along_layers():
    """b along the layers: H1 is continuous, <B1> = b1 is the volume average of the layers' B."""
    phase, c = laminate()
    b1 = 0.3
    res = fftmre.solve(phase, [MATRIX, PARTICLE], [Step(b=[b1, 0, 0], increments=2, **STRESS_FREE)],
                       fields=True)
    H1 = brentq(lambda H: (1 - c) * induction(H, MATRIX) + c * induction(H, PARTICLE) - b1, 0.0, b1 / MU0)
    assert res.H[-1, 0] == pytest.approx(H1, rel=1e-7)
    assert np.allclose(res.fields["H"][..., 0], H1, rtol=1e-7)
    assert np.allclose(res.F[-1], np.eye(3), atol=1e-9)


def test_danas_measure_deforms_the_laminate():
    """The vacuum-Maxwell measure loads the free laminate by the field's Maxwell stress."""
    phase, c = laminate()
    res = fftmre.solve(phase, [MATRIX, PARTICLE], [Step(b=[0, 0, 0.05], increments=2, **STRESS_FREE)],
                       stress_measure="danas")
    assert abs(res.F[-1, 2, 2] - 1.0) > 1e-4
    assert np.allclose(res.b[-1], [0, 0, 0.05], rtol=1e-8)
    assert np.allclose(res.P_mech[-1][~np.eye(3, dtype=bool)], 0.0, atol=1e-6)


def test_b_control_holds_in_a_deforming_lattice():
    rve = fftmre.lattice("sc", 0.2, 8)
    res = fftmre.solve(rve, [MATRIX, PARTICLE], [Step(b=[0, 0, 0.02], increments=1, **STRESS_FREE)])
    Fb, Bb = res.F[-1], res.B[-1]
    assert np.allclose(Fb @ Bb / np.linalg.det(Fb), [0, 0, 0.02], rtol=1e-7, atol=1e-10)
    assert Fb[2, 2] < 1.0 - 1e-3  # the lattice contracts along the field (magnetostriction)
    free = np.array([[1, 1, 1], [0, 1, 1], [0, 0, 1]], bool)
    assert np.allclose(res.P_mech[-1][free], 0.0, atol=1e-6 * MATRIX.mu)


def _energy_state(rve, mats, F, H):
    step = Step(F=F.tolist(), P=[["x"] * 3] * 3, H=list(H), increments=1)
    res = fftmre.solve(rve, mats, [step], fields=True, tol=1e-11)
    return res, float(res.fields["energy"].mean())


def test_averages_are_derivatives_of_the_homogenized_energy():
    """<B> = -dW/dHbar and <P> = dW/dFbar, by central differences over the macroscopic load."""
    rve = fftmre.lattice("sc", 0.2, 6)
    mats = [Material(mu=1e3, kappa=5e3), Material(mu=1e4, kappa=5e4, chi=5.0, mu0_ms=1.0)]
    F = np.array([[1.02, 0.03, 0.0], [0.0, 0.99, 0.0], [0.0, 0.0, 1.01]])
    H = np.array([0.0, 1.0e4, 3.0e4])
    res, _ = _energy_state(rve, mats, F, H)
    dH = 200.0
    e = np.eye(3)
    for k in (1, 2):
        Wp = _energy_state(rve, mats, F, H + dH * e[k])[1]
        Wm = _energy_state(rve, mats, F, H - dH * e[k])[1]
        assert -(Wp - Wm) / (2 * dH) == pytest.approx(res.B[-1, k], rel=2e-5)
    dF = 1e-5
    for i, j in ((0, 1), (2, 2)):
        E = np.zeros((3, 3))
        E[i, j] = dF
        Wp = _energy_state(rve, mats, F + E, H)[1]
        Wm = _energy_state(rve, mats, F - E, H)[1]
        assert (Wp - Wm) / (2 * dF) == pytest.approx(res.P[-1, i, j], rel=2e-5, abs=1e-3)


def test_no_field_means_no_magnetic_solve(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("a magnetic model was built for a load without a field")

    monkeypatch.setattr(cell, "MagneticModel", refuse)  # the set-up solve runs (fftmre.cell)
    rve = fftmre.lattice("sc", 0.2, 6)
    res = fftmre.solve(rve, [MATRIX, PARTICLE], [Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]],
                                                      P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])])
    assert not any("magnetic" in p for p in res.info["physics"])
    assert np.all(res.B == 0.0) and res.B.shape == (2, 3)


def test_field_result_histories_and_eulerian_maps():
    rve = fftmre.lattice("sc", 0.2, 6)
    res = fftmre.solve(rve, [MATRIX, PARTICLE], [Step(b=[0, 0, 0.05], increments=2, **STRESS_FREE)],
                       fields=True)
    for key in ("H", "B", "b", "h", "m"):
        assert getattr(res, key).shape == (3, 3)
        assert res.fields[key].shape == (6, 6, 6, 3)
    assert np.allclose(res.fields["b"].mean(axis=(0, 1, 2))[2], 0.05, rtol=0.05)
    # particles concentrate the field lines: b_z is higher inside them than in the matrix around
    bz = res.fields["b"][..., 2]
    ph = res.fields["phase"]
    assert bz[ph == 1].mean() > bz[ph == 0].mean()


def test_staggered_coupling_reaches_the_monolithic_answer():
    rve = fftmre.lattice("sc", 0.2, 6)
    step = [Step(b=[0, 0, 0.015], increments=1, **STRESS_FREE)]
    mono = fftmre.solve(rve, [MATRIX, PARTICLE], step)
    stag = fftmre.solve(rve, [MATRIX, PARTICLE], step, coupling="staggered", max_newton=60)
    assert stag.F[-1, 2, 2] == pytest.approx(mono.F[-1, 2, 2], abs=1e-7)
    # the transverse components vanish by symmetry: compare them on the scale of |H|
    assert np.allclose(stag.H[-1], mono.H[-1], rtol=1e-6, atol=1e-8 * np.abs(mono.H[-1]).max())
    assert stag.newton_iterations[-1] > mono.newton_iterations[-1]


def test_viscous_shear_under_strong_field_converges():
    """FCC 30 % at 6^3, b3 = 50 mT ramped in 2 s, then a first shear increment F23 = 0.0707 in 0.125 s
    (viscous matrix, stress-free lateral faces: the nonsymmetric GMRES path). With GMRES(40) the
    linear solves stalled at 1e-1 after 2000 iterations, and with the loose forcing cap Newton
    stagnated near 4e-3 at every cut-back; the unrestarted basis and the tighter linear solves of a
    retry converge it."""
    from fftmre import scenes
    from fftmre.scene import SceneStep
    from fftmre.solver.increment import NewtonOptions

    sc = scenes.cyclic_shear(period=1.0, F_max=0.1, b=50e-3, cycles=1, microstructure="fcc", volume_fraction=0.3,
                             n=6, increments_per_period=8, contrast=1e2)
    ramp, shear = sc.steps
    sc.steps[0] = SceneStep(F=ramp.F, P=ramp.P, duration=ramp.duration, increments=2, b=ramp.b)
    sc.steps[1] = SceneStep(F=shear.F, P=shear.P, duration=0.125, increments=1, waveform="sine", period=1.0,
                            b=shear.b)
    physics = sc.active_physics()
    assert physics.magnetic and physics.viscous
    res = fftmre.solve(sc.build_rve(), sc.solver_materials(physics), sc.solver_steps(physics), max_cutbacks=2)
    assert res.converged and res.n_increments == 3
    assert res.F[-1, 1, 2] == pytest.approx(0.1 * np.sin(2 * np.pi * 0.125), rel=1e-12)
    # the basis length the solve used at this size: the whole Krylov budget, not 40
    assert NewtonOptions().restart(6 ** 3 * 5 + 9) == 2000
