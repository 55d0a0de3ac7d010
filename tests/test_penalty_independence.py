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


def _field_laminate(penalty, discretization, viscous, direction, measure, b0=0.5):
    """Layers normal to e3 at 8e7 (paper materials), all of Fbar held at I, b ramped to b0 (T) along
    the layers (e1) or normal to them (e3)."""
    matrix, particle = fftmre.paper_materials()
    if not viscous:
        matrix = matrix.with_(mu_v=0.0)
    # 3 stiff layers of 8: the pattern has a Nyquist component, which "fourier" carries through
    # the real symbol of its Nyquist line (docs/physics.md section 8.2)
    phase = np.zeros((2, 2, 8), np.int8)
    phase[:, :, 5:] = 1
    b = [b0, 0.0, 0.0] if direction == "along" else [0.0, 0.0, b0]
    step = Step(F=np.eye(3).tolist(), b=b, increments=4, duration=4.0)
    return fftmre.solve(phase, [matrix, particle], [step], penalty=penalty, tol=1e-10,
                        discretization=discretization, stress_measure=measure), particle, float(phase.mean())


def _field_laminate_closed_form(particle, c, direction, b0=0.5):
    """(P11 - P33 of <P>, P11 - P33 of each measure, P11 - P22 of <P>) of the undeformed laminate.

    Both layers stay at F = I (the incompressible matrix and Fbar = I leave the stiff layer no
    stretch), so each layer's mechanical stress is a pressure and the deviatoric stress is the
    layers' Maxwell stress P_mag = b (x) h - psi(|h|) I averaged. Along the layers h = h1 e1 is
    continuous and b1 = mu0 (h + c m(h)); normal to them b3 = b0 is continuous, the matrix has
    h = b0 / mu0 and the particles h_p with b0 = mu0 (h_p + m(h_p)). The paper's measure <P_mech>
    is then isotropic; Danas's subtracts the vacuum Maxwell stress of bbar, (b (x) b - b^2/2 I) / mu0."""
    from scipy.optimize import brentq
    mu0 = fftmre.MU0
    ms = particle.mu0_ms / mu0

    def m(h):
        return ms * np.tanh(particle.chi * h / ms)

    if direction == "along":
        h = brentq(lambda h: mu0 * (h + c * m(h)) - b0, 0.0, b0 / mu0)
        total = mu0 * h * h + c * mu0 * m(h) * h        # P11 - P33 = P11 - P22
        danas = total - b0 * b0 / mu0                   # = -c m(h) b0
        return total, {"paper": 0.0, "danas": danas}, total
    hp = brentq(lambda h: mu0 * (h + m(h)) - b0, 0.0, b0 / mu0)
    total = -(1 - c) * b0 * b0 / mu0 - c * b0 * hp      # P11 - P33; P11 = P22
    danas = total + b0 * b0 / mu0                       # = c m(h_p) b0
    return total, {"paper": 0.0, "danas": danas}, 0.0


@pytest.mark.parametrize("measure", ["paper", "danas"])
@pytest.mark.parametrize("direction", ["along", "normal"])
@pytest.mark.parametrize("discretization", ["fe", "fourier"])
@pytest.mark.parametrize("viscous", [False, True])
@pytest.mark.parametrize("penalty", [10.0, 50.0, 1000.0])
def test_field_laminate_8e7_closed_form_at_every_penalty(penalty, viscous, discretization, direction, measure):
    """The deviatoric stress of the undeformed laminate under 0.5 T, along and normal to the layers,
    of the total stress and of the measured one, to 1e-6 of |<P>11 - <P>33| along the layers and
    1e-5 of the field's stress b0^2 / mu0 normal to them.

    Normal to the layers the stiff layers' in-plane stress is set by their stretch at 8.2e10 Pa per
    unit strain: the |J - 1| ~ 1e-11 that a converged solve leaves (fourier at penalty 10; 1e-14 at
    50) is ~1 Pa there, 4.7e-6 of b0^2 / mu0 (fe and the other penalties: <= 3e-7)."""
    res, particle, c = _field_laminate(penalty, discretization, viscous, direction, measure)
    total, measured, total_12 = _field_laminate_closed_form(particle, c, direction)
    scale = abs(total) if direction == "along" else 10.0 * 0.5 ** 2 / fftmre.MU0
    P, Pm = res.P[-1], res.P_mech[-1]
    assert P[0, 0] - P[2, 2] == pytest.approx(total, rel=0, abs=1e-6 * scale)
    assert P[0, 0] - P[1, 1] == pytest.approx(total_12, rel=0, abs=1e-6 * scale)
    assert Pm[0, 0] - Pm[2, 2] == pytest.approx(measured[measure], rel=0, abs=1e-6 * scale)
    assert Pm[0, 0] - Pm[1, 1] == pytest.approx(total_12 - (total - measured[measure]) * (direction == "along"),
                                                rel=0, abs=1e-6 * scale)
    np.testing.assert_allclose(res.F[-1], np.eye(3), rtol=0, atol=1e-9)
    assert not res.cutbacks.any()


B_OBLIQUE = 0.015 / np.sqrt(2.0)


def _oblique(penalty=50.0, discretization="fe", viscous=False, n=10, measure="danas"):
    """Stress-free magnetostriction, field at 45 degrees to the layers (15 mT), layers 40 % of the cell."""
    matrix, particle = fftmre.paper_materials()
    if not viscous:
        matrix = matrix.with_(mu_v=0.0)
    phase = np.zeros((2, 2, n), np.int8)
    phase[:, :, (3 * n) // 5:] = 1
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]],
                b=[B_OBLIQUE, 0, B_OBLIQUE], increments=4, duration=4.0)
    return fftmre.solve(phase, [matrix, particle], [step], penalty=penalty, tol=1e-10,
                        discretization=discretization, stress_measure=measure)


def _oblique_shear_stress(b1, b3, c):
    """The matrix layers' shear stress sigma13 (Pa) of the stress-free laminate under bbar = (b1, 0, b3)
    with Danas's measure.

    The stiff layers stay undeformed, so the matrix layers shear, F_m = I + a e1 (x) e3, and keep
    their normal e3 and thickness: the field is layer-wise uniform, b3 and h1 continuous,
    b1 = (1 - c) mu0 h1 + c mu0 (1 + g) h1 and b3 = mu0 (1 + g) h3p in the particles (g = m / |h|).
    The traction sigma e3 is continuous and <P> e3 equals it, so Danas's P13 = 0 asks it to equal
    the vacuum Maxwell traction b1 b3 / mu0; the matrix's Maxwell traction is b3 h1, which leaves
    sigma13 = b3 (b1 / mu0 - h1) to the matrix's elastic (and viscous) shear."""
    from scipy.optimize import fsolve
    _, particle = fftmre.paper_materials()
    mu0, ms, chi = fftmre.MU0, particle.mu0_ms / fftmre.MU0, particle.chi

    def g(s):
        return ms * np.tanh(chi * s / ms) / s

    def residual(x):
        h1, h3 = x * b3 / mu0
        gp = g(np.hypot(h1, h3))
        return [((1 - c) * mu0 * h1 + c * mu0 * (1 + gp) * h1) / b1 - 1.0, mu0 * (1 + gp) * h3 / b3 - 1.0]

    x = fsolve(residual, [1.0 / (1 + c * chi), 1.0 / (1 + chi)], xtol=1e-13)
    assert np.abs(residual(x)).max() < 1e-12
    return b3 * (b1 / mu0 - x[0] * b3 / mu0)


def _oblique_closed_form(res, viscous, c=0.4):
    """F13 at every increment of Danas's stress-free oblique magnetostriction: (1 - c) a, with the
    matrix layers' shear a from sigma13 (neo-Hookean: mu a; viscous: a homogeneous matrix cell
    under the same shear-stress history on the same time steps)."""
    tau = [_oblique_shear_stress(res.b[k, 0], res.b[k, 2], c) for k in range(1, len(res.time))]
    matrix, _ = fftmre.paper_materials()
    if not viscous:
        return (1 - c) * np.array(tau) / matrix.mu
    dts = np.diff(res.time)
    steps = [Step(F=[[1.0, 0, "x"], [0, 1.0, 0], [0, 0, 1.0]], P=[["x", "x", t], ["x"] * 3, ["x"] * 3],
                  increments=1, duration=dt) for t, dt in zip(tau, dts)]
    ref = fftmre.solve(np.zeros((2, 2, 2), np.int8), [matrix], steps, tol=1e-11)
    return (1 - c) * ref.F[1:, 0, 2]


@pytest.mark.parametrize("viscous", [False, True])
@pytest.mark.parametrize("discretization", ["fe", "fourier"])
@pytest.mark.parametrize("penalty", [10.0, 50.0, 1000.0])
def test_oblique_magnetostriction_of_a_laminate_closed_form(penalty, discretization, viscous):
    """The oblique field shears the laminate with Danas's measure (F13 ~ 0.05 at 15 mT): F13 matches
    the closed form at every increment to 2e-6 of itself (measured <= 1.1e-6: fourier at penalty
    10; fe <= 6.7e-7), the other components stay those of I; with the paper's measure the laminate
    does not deform (the layers' Maxwell tractions b3 h1 are equal).

    Both are at the equilibrium round-off floor at 8e7 (50 eps x contrast, 8.8e-7 of the matrix
    modulus): a shear stress of ~3e-4 Pa, 1.5e-7 in F13, ~3e-6 of Danas's shear, is below it."""
    res = _oblique(penalty=penalty, discretization=discretization, viscous=viscous)
    assert not res.cutbacks.any()
    expected = _oblique_closed_form(res, viscous)
    assert abs(expected[-1]) > 0.02
    np.testing.assert_allclose(res.F[1:, 0, 2], expected, rtol=0, atol=2e-6 * abs(expected[-1]))
    # and one answer to 1e-6 whatever the scheme and the augmentation modulus
    ref = _oblique(viscous=viscous)
    np.testing.assert_allclose(res.F[-1], ref.F[-1], rtol=0, atol=1e-6 * abs(ref.F[-1, 0, 2]) + 1e-9)
    rest = res.F[1:].copy()
    rest[:, 0, 2] = 0.0
    np.testing.assert_allclose(rest, np.broadcast_to(np.eye(3), rest.shape), rtol=0, atol=1e-8)
    paper = _oblique(penalty=penalty, discretization=discretization, viscous=viscous, measure="paper")
    assert not paper.cutbacks.any()
    np.testing.assert_allclose(paper.F, np.broadcast_to(np.eye(3), paper.F.shape), rtol=0,
                               atol=5e-6 * abs(expected[-1]))


def test_oblique_magnetostriction_on_a_coarser_grid():
    """The sheared layers stay planes normal to e3, so a 5-voxel laminate gives the same answer."""
    res = _oblique(n=5)
    np.testing.assert_allclose(res.F[1:, 0, 2], _oblique_closed_form(res, False), rtol=0,
                               atol=2e-6 * abs(res.F[-1, 0, 2]))
