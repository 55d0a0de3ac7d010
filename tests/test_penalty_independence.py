"""Laminates at contrast 8e7: the answer does not depend on the augmentation modulus (penalty).

The stiff layers (8e7 x the matrix) stay rigid to ~1e-9, so the matrix layers are in simple shear
gamma_m = gbar / (1 - c) with F11 = F22 = F33 = 1, and the shear traction P13, continuous across the
layers, is that of a homogeneous matrix cell with F = I + gamma_m e1 (x) e3 prescribed, on the same
time steps (P13 does not involve the pressure: (F^-T)_13 = 0).
"""
import numpy as np
import pytest

import fftmre
from fftmre import Step

G = 0.2


def _materials():
    matrix, particle = fftmre.paper_materials()
    return matrix, particle.with_(chi=0.0, mu0_ms=0.0)


def _laminate():
    phase = np.zeros((2, 2, 8), np.int8)
    phase[:, :, 6:] = 1
    return phase, float(phase.mean())


def _laminate_shear(penalty):
    phase, _ = _laminate()
    F = [["x", "x", G], [0, "x", "x"], [0, 0, "x"]]
    P = [[0, 0, "x"], ["x", 0, 0], ["x", "x", 0]]
    steps = [Step(F=F, P=P, increments=4, duration=0.5), Step(F=F, P=P, increments=4, duration=2.0)]
    # tol_J below the comparison: the stress is fixed to ~tol_J by the constraint's tolerance
    return fftmre.solve(phase, list(_materials()), steps, penalty=penalty, tol=1e-10, tol_J=1e-9)


def _matrix_reference():
    _, c = _laminate()
    F = [[1.0, 0, G / (1 - c)], [0, 1.0, 0], [0, 0, 1.0]]
    P = [["x"] * 3 for _ in range(3)]
    steps = [Step(F=F, P=P, increments=4, duration=0.5), Step(F=F, P=P, increments=4, duration=2.0)]
    return fftmre.solve(np.zeros((2, 2, 2), np.int8), [_materials()[0]], steps, tol=1e-11)


def test_viscous_laminate_shear_8e7_matches_homogeneous_matrix():
    res = _laminate_shear(50.0)
    # the comparison needs the same time steps: a cut-back would sub-step the viscous update
    assert not res.cutbacks.any(), res.cutbacks
    ref = _matrix_reference()
    scale = np.abs(ref.P[:, 0, 2]).max()
    # to 1e-6: the stiff layers raise the equilibrium tolerance to its round-off floor (50 eps 8e7
    # = 8.9e-7 in strain), which a Newton step from a predicted start meets at once (3.8e-7 here;
    # 1.1e-8 with predictor="none", whose last step happens to overshoot the floor)
    np.testing.assert_allclose(res.P[:, 0, 2], ref.P[:, 0, 2], rtol=0, atol=1e-6 * scale)


@pytest.mark.parametrize("penalty", [10.0, 1000.0])
def test_viscous_laminate_shear_8e7_independent_of_penalty(penalty):
    """At penalty 1000 the stiff layers' augmentation term gamma (Jbar - 1) is rounded to ~1e-5 of the
    matrix modulus: Newton accepts that floor instead of cutting back (which would sub-step the
    viscous update and move P13 by up to 6.7 Pa of 355)."""
    a, b = _laminate_shear(50.0), _laminate_shear(penalty)
    assert not b.cutbacks.any(), b.cutbacks
    scale = np.abs(a.P[:, 0, 2]).max()
    np.testing.assert_allclose(b.P[:, 0, 2], a.P[:, 0, 2], rtol=0, atol=1e-6 * scale)


def _field_laminate(penalty, discretization, viscous, b1=0.5):
    """Layers normal to e3 at 8e7 (paper materials), all of Fbar held at I, b ramped along the layers."""
    matrix, particle = fftmre.paper_materials()
    if not viscous:
        matrix = matrix.with_(mu_v=0.0)
    phase = np.zeros((2, 2, 8), np.int8)
    phase[:, :, 5:] = 1
    step = Step(F=np.eye(3).tolist(), b=[b1, 0, 0], increments=4, duration=4.0)
    return fftmre.solve(phase, [matrix, particle], [step], penalty=penalty, tol=1e-10,
                        discretization=discretization), particle, float(phase.mean())


@pytest.mark.parametrize("discretization", ["fe", "fourier"])
@pytest.mark.parametrize("viscous", [False, True])
@pytest.mark.parametrize("penalty", [10.0, 50.0, 1000.0])
def test_field_laminate_8e7_closed_form_at_every_penalty(penalty, discretization, viscous):
    """H1 = h is the same in both layers, which stay undeformed; <B1> = b1 = mu0 (h + c m(h)) with
    m(h) = Ms tanh(chi h / Ms) the particles' magnetization, and the stress difference across the
    field is P11 - P33 = mu0 h^2 + c mu0 m(h) h (the field's Maxwell stress, the particles' share)."""
    from scipy.optimize import brentq
    res, particle, c = _field_laminate(penalty, discretization, viscous)
    ms = particle.mu0_ms / fftmre.MU0

    def m(h):
        return ms * np.tanh(particle.chi * h / ms)

    h = brentq(lambda h: fftmre.MU0 * (h + c * m(h)) - 0.5, 0.0, 0.5 / fftmre.MU0)
    expected = fftmre.MU0 * h * h + c * fftmre.MU0 * m(h) * h
    P = res.P[-1]
    assert P[0, 0] - P[2, 2] == pytest.approx(expected, rel=1e-6)
    assert P[0, 0] - P[1, 1] == pytest.approx(expected, rel=1e-6)
    assert not res.cutbacks.any()


def _oblique(penalty=50.0, discretization="fe", viscous=False, n=10, measure="danas"):
    """Stress-free magnetostriction, field at 45 degrees to the layers (15 mT), layers 40 % of the cell."""
    matrix, particle = fftmre.paper_materials()
    if not viscous:
        matrix = matrix.with_(mu_v=0.0)
    phase = np.zeros((2, 2, n), np.int8)
    phase[:, :, (3 * n) // 5:] = 1
    b = 0.015 / np.sqrt(2.0)
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]],
                b=[b, 0, b], increments=4, duration=4.0)
    return fftmre.solve(phase, [matrix, particle], [step], penalty=penalty, tol=1e-10,
                        discretization=discretization, stress_measure=measure)


@pytest.mark.parametrize("viscous", [False, True])
def test_oblique_magnetostriction_of_a_laminate_converges_to_one_answer(viscous):
    """The oblique field shears the laminate (Danas's measure: F13 ~ 0.05 at 15 mT); the sheared
    layers stay planes normal to e3, so the answer is the same on every grid that resolves the
    layers, with both schemes and at every augmentation modulus."""
    ref = _oblique(viscous=viscous)
    assert not ref.cutbacks.any()
    assert abs(ref.F[-1, 0, 2]) > 0.02
    others = [_oblique(penalty=10.0, viscous=viscous), _oblique(penalty=1000.0, viscous=viscous),
              _oblique(discretization="fourier", viscous=viscous), _oblique(n=5, viscous=viscous)]
    for res in others:
        assert not res.cutbacks.any()
        np.testing.assert_allclose(res.F[-1], ref.F[-1], rtol=0, atol=1e-6 * abs(ref.F[-1, 0, 2]) + 1e-9)
