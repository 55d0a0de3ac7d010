"""The law registry: every law owns its energy and stress, an unknown law is an error, and a law added
through the registry alone (defined here, in the test) is solved by the unchanged solver."""
import numpy as np
import pytest
from scipy.optimize import brentq

import fftmre
from fftmre import Material, Step
from fftmre.materials import laws
from fftmre.materials.laws import LAWS, Law, law_of


class SimoNeoHooke(Law):
    """W = mu/2 (I1 - 3) - mu ln J + lambda/2 (ln J)^2, lambda = K - 2 mu/3: a compressible neo-Hookean
    without the isochoric split, so none of the package's kernels computes it."""
    name = "test_simo_neohooke"

    def problems(self, material):
        return [] if material.K is not None and material.K > 0 else ["needs a bulk modulus K > 0 (Pa)"]

    def rest_bulk(self, material):
        return material.K

    @staticmethod
    def _moduli(material, scale):
        mu = material.mu / scale
        return mu, material.K / scale - 2.0 * mu / 3.0

    def energy(self, F, material, scale):
        mu, lam = self._moduli(material, scale)
        lnJ = np.log(np.linalg.det(F))
        return 0.5 * mu * (np.einsum("mij,mij->m", F, F) - 3.0) - mu * lnJ + 0.5 * lam * lnJ ** 2

    def stress(self, F, pts, material, scale, P, A):
        mu, lam = self._moduli(material, scale)
        f = F[pts]
        Fit = np.linalg.inv(f).transpose(0, 2, 1)
        lnJ = np.log(np.linalg.det(f))
        P[pts] = mu * f + (lam * lnJ - mu)[:, None, None] * Fit
        eye = np.eye(3)
        A[...] = (mu * np.einsum("ik,jl->ijkl", eye, eye)[None]
                  + lam * np.einsum("nij,nkl->nijkl", Fit, Fit)
                  + (mu - lam * lnJ)[:, None, None, None, None] * np.einsum("nil,nkj->nijkl", Fit, Fit))


@pytest.fixture
def simo():
    law = SimoNeoHooke()
    laws.register(law)
    yield law
    del LAWS[law.name]


def _materials(simo_law=None):
    mats = [Material(mu=1.3e3), Material(mu=1.3e3, kappa=5.0e3), Material(mu=1.3e3, law="svk", K=5.0e3)]
    if simo_law is not None:
        mats.append(Material(mu=1.3e3, law=simo_law.name, K=5.0e3))
    return mats


def test_unknown_law_is_an_error():
    with pytest.raises(ValueError, match=r"unknown law 'mooney'.*'neohooke', 'svk'"):
        Material(mu=1e3, law="mooney")
    with pytest.raises(ValueError, match="unknown law"):
        Material(mu=1e3, law=["svk"])


def test_registering_a_name_in_use_is_an_error(simo):
    with pytest.raises(ValueError, match="registered already"):
        laws.register(SimoNeoHooke())
    with pytest.raises(ValueError, match="'neohooke' is registered already"):
        laws.register(type("Other", (SimoNeoHooke,), {"name": "neohooke"})())
    assert law_of(Material(mu=1e3)).incompressible


def test_registered_law_checks_its_parameters(simo):
    with pytest.raises(ValueError, match="needs a bulk modulus K"):
        Material(mu=1e3, law=simo.name)
    assert law_of(Material(mu=1e3, law=simo.name, K=4e3)) is simo


def test_registry_resolves_the_neohooke_family():
    inc, comp, svk = _materials()
    assert law_of(inc).incompressible and law_of(inc).matrix_free and law_of(inc).rest_bulk(inc) is None
    assert not law_of(comp).incompressible and law_of(comp).rest_bulk(comp) == comp.kappa
    assert not law_of(svk).incompressible and law_of(svk).rest_bulk(svk) == svk.K
    assert not law_of(svk).requires_positive_J
    assert inc.incompressible and not comp.incompressible and not svk.incompressible


@pytest.mark.parametrize("index", range(4))
def test_energy_derivative_is_the_stress(simo, index):
    """dW/dF by central differences equals the law's stress at a generic finite strain."""
    mat = _materials(simo)[index]
    law = law_of(mat)
    scale = 1.3e3
    rng = np.random.default_rng(7 + index)
    F0 = np.eye(3) + 0.15 * rng.standard_normal((3, 3))
    assert np.linalg.det(F0) > 0.5
    P = np.zeros((1, 3, 3))
    law.stress(F0[None], np.array([0], np.int64), mat, scale, P, np.zeros((1, 3, 3, 3, 3)))
    h = 1e-6
    dW = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            Fp, Fm = F0.copy(), F0.copy()
            Fp[i, j] += h
            Fm[i, j] -= h
            dW[i, j] = (law.energy(Fp[None], mat, scale)[0] - law.energy(Fm[None], mat, scale)[0]) / (2 * h)
    assert np.allclose(dW, P[0], rtol=0, atol=1e-7 * np.abs(P[0]).max())
    assert law.energy(np.eye(3)[None], mat, scale)[0] == pytest.approx(0.0, abs=1e-14)


def test_test_law_tangent_is_the_stress_derivative(simo):
    """The toy law's own tangent is right (so the solve below tests the solver, not the test)."""
    mat = Material(mu=1.3e3, law=simo.name, K=5.0e3)
    rng = np.random.default_rng(3)
    F0 = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    idx = np.array([0], np.int64)
    A = np.zeros((1, 3, 3, 3, 3))
    simo.stress(F0[None], idx, mat, 1.0e3, np.zeros((1, 3, 3)), A)
    h = 1e-6
    for k in range(3):
        for l in range(3):
            Pp, Pm, scratch = np.zeros((1, 3, 3)), np.zeros((1, 3, 3)), np.zeros((1, 3, 3, 3, 3))
            Fp, Fm = F0.copy(), F0.copy()
            Fp[k, l] += h
            Fm[k, l] -= h
            simo.stress(Fp[None], idx, mat, 1.0e3, Pp, scratch)
            simo.stress(Fm[None], idx, mat, 1.0e3, Pm, scratch)
            assert np.allclose((Pp - Pm)[0] / (2 * h), A[0, :, :, k, l], atol=1e-7)


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_registered_law_solves_a_homogeneous_cell(simo, disc):
    """Uniaxial stress (F33 = 0.8, lateral faces free) of a cell of the toy law: the lateral stretch
    and P33 of its closed form."""
    mu, K, lam = 1.3e3, 5.0e3, 0.8
    la = K - 2 * mu / 3

    def P_diag(l1, l3):  # P of F = diag(l1, l1, l3): mu F + (la ln J - mu) F^-T
        c = la * np.log(l1 * l1 * l3) - mu
        return mu * l1 + c / l1, mu * l3 + c / l3

    l1 = brentq(lambda x: P_diag(x, lam)[0], 0.8, 1.3, xtol=1e-15)
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, lam]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                increments=2)
    res = fftmre.solve(np.zeros((4, 4, 4), np.int8), [Material(mu=mu, law=simo.name, K=K)], step,
                       discretization=disc, tol=1e-11, fields=True)
    F = res.F[-1]
    assert np.allclose(np.diag(F), [l1, l1, lam], rtol=1e-9)
    assert np.allclose(F - np.diag(np.diag(F)), 0, atol=1e-9)
    assert res.P[-1][2, 2] == pytest.approx(P_diag(l1, lam)[1], rel=1e-8)
    off = res.P[-1].copy()
    off[2, 2] = 0
    assert np.abs(off).max() < 1e-6 * mu
    # the energy field is the law's own (the neo-Hookean one would differ by O(mu strain^2))
    lnJ = np.log(l1 * l1 * lam)
    W = 0.5 * mu * (2 * l1 ** 2 + lam ** 2 - 3) - mu * lnJ + 0.5 * la * lnJ ** 2
    assert np.allclose(res.fields["energy"], W, rtol=1e-8)


class MultiplierNeoHooke(laws.neohooke_incompressible.IncompressibleNeoHooke):
    """The incompressible neo-Hookean law reporting the constraint's multiplier itself as its pressure."""
    name = "test_multiplier_neohooke"

    def pressure_shift(self, F, material, scale):
        return np.zeros(len(F))


def test_the_reported_pressure_is_the_laws():
    """Homogeneous incompressible cell, F = diag(a, a, lam), a = lam^-1/2, lateral faces free: the
    multiplier is p = mu (a^2 - I1/3) (P11 = 0), the study's pressure p + mu I1/3 = mu a^2; each law
    reports its own (Law.pressure_shift), the solution being the same."""
    law = MultiplierNeoHooke()
    laws.register(law)
    try:
        mu, lam = 1.3e3, 0.8
        a2 = 1.0 / lam
        I1 = 2.0 * a2 + lam ** 2
        step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, lam]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                    increments=2)
        out = {}
        for name in ("neohooke", law.name):
            res = fftmre.solve(np.zeros((4, 4, 4), np.int8), [Material(mu=mu, law=name)], step, tol=1e-11,
                               fields=True)
            assert np.allclose(np.diag(res.F[-1]), [a2 ** 0.5, a2 ** 0.5, lam], rtol=1e-9)
            out[name] = res.fields["pressure"]
        assert np.allclose(out["neohooke"], mu * a2, rtol=1e-8)
        assert np.allclose(out[law.name], mu * (a2 - I1 / 3.0), rtol=1e-8)
    finally:
        del LAWS[law.name]


def test_a_bad_parameter_is_named_by_a_material_error():
    """MaterialError.key names the parameter as the caller did; what a law refuses is on 'law'."""
    from fftmre.materials import MaterialError
    cases = [(dict(mu=-1.0), "mu"), (dict(mu=1.0, mu_v=-1.0), "mu_v"), (dict(mu=1.0, mu_v=1.0, eta_v=0.0), "eta_v"),
             (dict(mu=1.0, mu_v=1.0, tau_v=0.0), "tau_v"), (dict(mu=1.0, chi=1.0), "mu0_ms"),
             (dict(mu=1.0, kappa=-1.0), "kappa"), (dict(mu=1.0, law="nope"), "law"), (dict(mu=1.0, law="svk"), "law"),
             (dict(mu=float("nan")), "mu"), (dict(mu=1.0, eta_v=1.0, tau_v=1.0), "eta_v")]
    for kw, key in cases:
        with pytest.raises(MaterialError) as err:
            Material(**kw)
        assert err.value.key == key, (kw, err.value.key, str(err.value))
        assert isinstance(err.value, ValueError) and str(err.value).startswith(err.value.label + ": ")
