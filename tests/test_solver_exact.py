"""Exact solutions: homogeneous RVEs and two-phase laminates at finite strain."""
import numpy as np
import pytest
from scipy.optimize import brentq

import fftmre
from fftmre import Material, Step

UNIAXIAL = dict(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.8]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_homogeneous_incompressible_uniaxial(disc):
    lam = 0.8
    mu = 1.3e3
    res = fftmre.solve(np.zeros((6, 6, 6), np.int8), [Material(mu=mu)], Step(**UNIAXIAL, increments=2),
                       discretization=disc, tol=1e-10)
    F = res.F[-1]
    assert np.allclose(np.diag(F), [lam ** -0.5, lam ** -0.5, lam], atol=1e-9)
    assert np.allclose(F - np.diag(np.diag(F)), 0, atol=1e-9)
    P33 = mu * (lam - lam ** -2)
    assert res.P[-1][2, 2] == pytest.approx(P33, rel=1e-8)
    Pm = res.P[-1].copy()
    Pm[2, 2] = 0
    assert np.abs(Pm).max() < 1e-6 * mu
    assert res.time[-1] == pytest.approx(1.0)
    assert res.P.shape == (3, 3, 3) and res.newton_iterations.shape == (3,)


@pytest.mark.parametrize("law", ["cnh", "svk"])
def test_homogeneous_compressible_uniaxial(law):
    mu, K, lam = 1.0e3, 4.0e3, 0.8
    mat = Material(mu=mu, kappa=K) if law == "cnh" else Material(mu=mu, law="svk", K=K)

    def lateral_stress(l1):  # P11 of F = diag(l1, l1, lam)
        J = l1 * l1 * lam
        if law == "cnh":
            I1 = 2 * l1 ** 2 + lam ** 2
            return mu * J ** (-2 / 3) * (l1 - I1 / 3 / l1) + K * np.log(J) / l1, None
        E1, E3 = 0.5 * (l1 ** 2 - 1), 0.5 * (lam ** 2 - 1)
        la = K - 2 * mu / 3
        tr = 2 * E1 + E3
        return l1 * (la * tr + 2 * mu * E1), lam * (la * tr + 2 * mu * E3)

    l1 = brentq(lambda x: lateral_stress(x)[0], 0.8, 1.3, xtol=1e-15)
    res = fftmre.solve(np.zeros((4, 4, 4), np.int8), [mat], Step(**UNIAXIAL, increments=2),
                       tol=1e-11, discretization="fe")
    assert res.F[-1][0, 0] == pytest.approx(l1, rel=1e-9)
    if law == "cnh":
        J = l1 * l1 * lam
        I1 = 2 * l1 ** 2 + lam ** 2
        P33 = mu * J ** (-2 / 3) * (lam - I1 / 3 / lam) + K * np.log(J) / lam
    else:
        P33 = lateral_stress(l1)[1]
    assert res.P[-1][2, 2] == pytest.approx(P33, rel=1e-8)


def _laminate(n=8, c=0.25):
    rve = fftmre.laminate(c, n, normal=2)
    return rve, rve.volume_fraction


def _shear_along_layers(rve, c, disc, g=0.3):
    """Simple shear F13 = g of layers normal to e3 (contrast 20), the other stresses free:
    (result, materials, the closed-form traction tau = g / <1/mu>)."""
    mats = [Material(mu=1.0e3), Material(mu=2.0e4)]
    step = Step(F=[["x", "x", g], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, "x"], ["x", 0, 0], ["x", "x", 0]],
                increments=2)
    res = fftmre.solve(rve, mats, step, discretization=disc, tol=1e-10, fields=True)
    return res, mats, g / ((1 - c) / mats[0].mu + c / mats[1].mu)


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_laminate_shear_along_layers(disc):
    """Simple shear along incompressible layers: gamma_r = tau / mu_r, tau = gbar / <1/mu>."""
    rve, c = _laminate()
    res, mats, tau = _shear_along_layers(rve, c, disc)
    assert res.P[-1][0, 2] == pytest.approx(tau, rel=1e-7)
    F = res.fields["F"]
    gam = F[..., 0, 2]
    phase = rve.phase
    assert np.allclose(gam[phase == 0], tau / mats[0].mu, rtol=1e-6)
    assert np.allclose(gam[phase == 1], tau / mats[1].mu, rtol=1e-6)
    # normal stretches stay 1, every other shear stays 0
    Fm = res.F[-1]
    assert np.allclose(np.diag(Fm), 1.0, atol=1e-8)
    assert abs(Fm[0, 1]) < 1e-8 and abs(Fm[1, 2]) < 1e-8
    assert np.abs(res.P[-1] - np.diag(np.diag(res.P[-1]))).max() == pytest.approx(tau, rel=1e-7)
    # pressure in the paper's convention P = mu F - p F^-T: P33 = mu - p = 0 in every layer
    p = res.fields["pressure"]
    assert np.allclose(p[phase == 0], mats[0].mu, rtol=1e-6)
    assert np.allclose(p[phase == 1], mats[1].mu, rtol=1e-6)


@pytest.mark.parametrize("disc", ["fe", "fourier"])
@pytest.mark.parametrize("axis", [2, 0])
def test_laminate_uniaxial_normal_and_along(disc, axis):
    """Incompressible layers (normal e3) stretched along e3 or e1, lateral stresses free.

    Continuity of the in-plane deformation and J = 1 make F homogeneous; the load-direction
    stress is then the volume average of the moduli: P = <mu> (lam - lam^-2).
    """
    rve, c = _laminate()
    mats = [Material(mu=1.0e3), Material(mu=3.0e4)]
    lam = 1.15
    Fm = [["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]]
    Pm = [[0, 0, 0], ["x", 0, 0], ["x", "x", 0]]
    Fm[axis][axis], Pm[axis][axis] = lam, "x"
    res = fftmre.solve(rve, mats, Step(F=Fm, P=Pm, increments=2), discretization=disc, tol=1e-10)
    mubar = (1 - c) * mats[0].mu + c * mats[1].mu
    assert res.P[-1][axis, axis] == pytest.approx(mubar * (lam - lam ** -2), rel=1e-7)
    lat = [i for i in range(3) if i != axis]
    assert np.allclose(res.F[-1][lat, lat], lam ** -0.5, rtol=1e-8)


@pytest.mark.parametrize("n, first", [(8, 5), (8, 7), (8, 4), (9, 6)])
@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_laminate_exact_with_a_nyquist_component(disc, n, first):
    """Shear along the layers x3 >= first of an n-voxel period, exact for every pattern. With 3 or 1
    stiff voxels of 8 the strain has a Nyquist component, which "fourier" carries through the real
    symbol of its Nyquist line (with the symbol zero there, as before, it was 3.5 % and 1.9 % off)."""
    phase = np.zeros((2, 2, n), np.int8)
    phase[:, :, first:] = 1
    res, mats, tau = _shear_along_layers(phase, float(phase.mean()), disc)
    assert res.P[-1][0, 2] == pytest.approx(tau, rel=1e-8)
    gam = res.fields["F"][..., 0, 2]
    assert np.allclose(gam[phase == 0], tau / mats[0].mu, rtol=1e-7)
    assert np.allclose(gam[phase == 1], tau / mats[1].mu, rtol=1e-7)
