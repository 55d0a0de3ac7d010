"""Checks of fftmre's pointwise magnetic kernels (fftmre.materials.magnetic).

Finite-difference tolerances follow from the step: a central difference with
relative step d has truncation error ~ d^2 |f'''| L^2 / 6 and round-off
~ eps |f| / (d L) relative to |f'|, L being the length over which the
function changes (sigma_min(F) in F, the knee field ms/chi in H).  FD_TOL
multiplies that estimate by a safety factor covering the O(1..100) constants
of the third derivatives at stretches within [0.5, 2].
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from fftmre.materials import magnetic as mg

EPS = np.finfo(float).eps

# code units of the published example: MPa, MA/m, T
MU0 = 0.4 * np.pi
MS = 2.5 / MU0  # mu0 ms = 2.5 T
CHI = 30.0
HC = MS / CHI  # knee of the magnetization curve

# SI units
MU0_SI = 4e-7 * np.pi
MS_SI = 2.5 / MU0_SI

FD_STEP = 1e-5
FD_SAFETY = 1e2
FD_TOL = FD_SAFETY * (FD_STEP**2 + EPS / FD_STEP)
assert FD_TOL < 1e-6

UNITS = [(MU0, MS), (MU0_SI, MS_SI)]


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def rotation(q):
    q = np.asarray(q, dtype=float)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_F(rng, M, lo=0.5, hi=2.0):
    """F = R1 diag(stretches) R2 with stretches in [lo, hi]."""
    F = np.empty((M, 3, 3))
    for m in range(M):
        lam = rng.uniform(lo, hi, 3)
        F[m] = rotation(rng.standard_normal(4)) @ np.diag(lam) @ rotation(rng.standard_normal(4))
    return F


def random_H(rng, M, scale):
    d = rng.standard_normal((M, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * scale


def evaluate(F, H, chi, ms, mu0):
    F = np.ascontiguousarray(F, dtype=float)
    H = np.ascontiguousarray(H, dtype=float)
    M = F.shape[0]
    out = dict(
        P=np.full((M, 3, 3), np.nan),
        B=np.full((M, 3), np.nan),
        dPdF=np.full((M, 3, 3, 3, 3), np.nan),
        dPdH=np.full((M, 3, 3, 3), np.nan),
        dBdH=np.full((M, 3, 3), np.nan),
    )
    mg.magnetic_tangents(F, H, chi, ms, mu0, out["P"], out["B"], out["dPdF"], out["dPdH"], out["dBdH"])
    return out


def stress_induction(F, H, chi, ms, mu0):
    F = np.ascontiguousarray(F, dtype=float)
    H = np.ascontiguousarray(H, dtype=float)
    P = np.full(F.shape, np.nan)
    B = np.full(H.shape, np.nan)
    mg.magnetic_stress_induction(F, H, chi, ms, mu0, P, B)
    return P, B


def rel_err(approx, exact):
    """Max error per point relative to the largest entry of the exact block at that point."""
    M = exact.shape[0]
    a = approx.reshape(M, -1)
    e = exact.reshape(M, -1)
    scale = np.max(np.abs(e), axis=1)
    return np.max(np.max(np.abs(a - e), axis=1) / scale)


def h_scale(chi, ms, H):
    """Field length over which the response is nonlinear."""
    if chi > 0:
        return ms / chi
    return np.max(np.abs(H))


def maxwell_reference(F, H, mu0):
    """Independent (np.linalg) vacuum response: P = mu0 J (h (x) Fi h - I5/2 F^-T), B = mu0 J C^-1 H."""
    J = np.linalg.det(F)
    Fi = np.linalg.inv(F)
    h = np.einsum("mji,mj->mi", Fi, H)
    k = np.einsum("mij,mj->mi", Fi, h)
    I5 = np.sum(h * h, axis=1)
    P = mu0 * J[:, None, None] * (
        np.einsum("mi,mj->mij", h, k) - 0.5 * I5[:, None, None] * np.swapaxes(Fi, 1, 2)
    )
    Ci = np.linalg.inv(np.einsum("mki,mkj->mij", F, F))
    B = mu0 * J[:, None] * np.einsum("mij,mj->mi", Ci, H)
    return P, B, Ci, J


# field magnitudes in units of the knee field: linear, knee, saturated, 10x
FIELD_LEVELS = [0.05, 1.0, 3.0, 10.0]
CASES = [(CHI, lvl) for lvl in FIELD_LEVELS] + [(0.0, 1.0), (0.7, 2.0)]


# ---------------------------------------------------------------------------
# scalar functions
# ---------------------------------------------------------------------------


def test_scalar_functions_against_high_precision():
    import mpmath as mp  # in the test extras (pyproject.toml): CI runs this test, never skips it
    mp.mp.dps = 40
    branch_points = [1e-4, 1e-3, 1.0]
    xs = list(np.logspace(-12, 3, 300))
    for b in branch_points:
        xs += [b * (1 - 1e-15), b, b * (1 + 1e-15)]
    refs = [
        (mg.tanhc, lambda x: mp.tanh(x) / x),
        (mg.tanhc_deriv_over_x, lambda x: (x * mp.sech(x) ** 2 - mp.tanh(x)) / x**3),
        (mg.logcosh_over_x2, lambda x: mp.log(mp.cosh(x)) / x**2),
    ]
    # a few ulp from libm plus at most ~2 eps/x^2 of cancellation at x >= 1
    tol = 8 * EPS
    for f, ref in refs:
        for x in xs:
            r = float(ref(mp.mpf(float(x))))
            assert abs(f(x) - r) <= tol * abs(r), (f, x)
            assert f(-x) == f(x)
    assert mg.tanhc(0.0) == 1.0
    assert mg.tanhc_deriv_over_x(0.0) == -2.0 / 3.0
    assert mg.logcosh_over_x2(0.0) == 0.5


def test_logcosh_large_argument_finite():
    for x in [700.0, 1e3, 1e8, 1e300]:
        assert mg.logcosh(x) == pytest.approx(x - np.log(2.0), rel=4 * EPS)
    assert mg.logcosh(0.0) == 0.0
    assert mg.logcosh(1e-200) == 0.0
    assert np.isfinite(mg.tanhc_deriv_over_x(1e300))


@pytest.mark.parametrize("mu0, ms", UNITS)
def test_saturation_scalars_derivatives(mu0, ms):
    """a = 1 + g = psi_m'(s)/(mu0 s) and gam = g'(s)/s, by central differences in s."""
    hc = ms / CHI
    for s in hc * np.array([0.01, 0.3, 1.0, 2.0, 10.0]):
        d = FD_STEP * hc
        a, gam, _ = mg.saturation_scalars(s * s, CHI, ms, mu0)
        psi_p = mg.saturation_scalars((s + d) ** 2, CHI, ms, mu0)[2]
        psi_m = mg.saturation_scalars((s - d) ** 2, CHI, ms, mu0)[2]
        a_p = mg.saturation_scalars((s + d) ** 2, CHI, ms, mu0)[0]
        a_m = mg.saturation_scalars((s - d) ** 2, CHI, ms, mu0)[0]
        assert (psi_p - psi_m) / (2 * d) == pytest.approx(mu0 * s * a, rel=FD_TOL)
        # g' is compared to the scale of g itself: g' ~ chi/hc
        assert abs((a_p - a_m) / (2 * d) - gam * s) <= FD_TOL * CHI / hc
    a0, gam0, psi0 = mg.saturation_scalars(0.0, CHI, ms, mu0)
    assert (a0, psi0) == (1.0 + CHI, 0.0)
    assert gam0 == pytest.approx(-2.0 / 3.0 * CHI**3 / ms**2, rel=4 * EPS)


def test_vacuum_scalars_exact():
    for s2 in [0.0, 1e-30, 1.0, 1e30]:
        assert mg.saturation_scalars(s2, 0.0, MS, MU0) == (1.0, 0.0, 0.5 * MU0 * s2)
        assert mg.saturation_scalars(s2, CHI, 0.0, MU0) == (1.0, 0.0, 0.5 * MU0 * s2)


def test_linear_phase_at_infinite_saturation():
    s2 = 0.3
    a, gam, psi = mg.saturation_scalars(s2, CHI, np.inf, MU0)
    assert (a, gam) == (1.0 + CHI, 0.0)
    assert psi == pytest.approx(0.5 * MU0 * (1 + CHI) * s2, rel=4 * EPS)


# ---------------------------------------------------------------------------
# first derivatives of the energy
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("mu0, ms", UNITS)
@pytest.mark.parametrize("chi, level", CASES)
def test_stress_and_induction_are_energy_derivatives(chi, level, mu0, ms):
    rng = np.random.default_rng(1)
    M = 8
    F = random_F(rng, M)
    H = random_H(rng, M, level * ms / CHI)
    P, B = stress_induction(F, H, chi, ms, mu0)
    dF = FD_STEP  # F has unit scale, sigma_min >= 0.5
    P_fd = np.empty_like(P)
    for k in range(3):
        for l in range(3):
            Fp, Fm = F.copy(), F.copy()
            Fp[:, k, l] += dF
            Fm[:, k, l] -= dF
            P_fd[:, k, l] = (mg.energy(Fp, H, chi, ms, mu0) - mg.energy(Fm, H, chi, ms, mu0)) / (2 * dF)
    dH = FD_STEP * h_scale(chi, ms, H)
    B_fd = np.empty_like(B)
    for k in range(3):
        Hp, Hm = H.copy(), H.copy()
        Hp[:, k] += dH
        Hm[:, k] -= dH
        B_fd[:, k] = -(mg.energy(F, Hp, chi, ms, mu0) - mg.energy(F, Hm, chi, ms, mu0)) / (2 * dH)
    assert rel_err(P_fd, P) < FD_TOL
    assert rel_err(B_fd, B) < FD_TOL


# ---------------------------------------------------------------------------
# tangents
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("mu0, ms", UNITS)
@pytest.mark.parametrize("chi, level", CASES)
def test_tangents_against_finite_differences(chi, level, mu0, ms):
    rng = np.random.default_rng(2)
    M = 8
    F = random_F(rng, M)
    H = random_H(rng, M, level * ms / CHI)
    t = evaluate(F, H, chi, ms, mu0)
    P, B = stress_induction(F, H, chi, ms, mu0)
    np.testing.assert_array_equal(t["P"], P)
    np.testing.assert_array_equal(t["B"], B)

    dF = FD_STEP
    dPdF_fd = np.empty_like(t["dPdF"])
    dBdF_fd = np.empty((M, 3, 3, 3))
    for k in range(3):
        for l in range(3):
            Fp, Fm = F.copy(), F.copy()
            Fp[:, k, l] += dF
            Fm[:, k, l] -= dF
            Pp, Bp = stress_induction(Fp, H, chi, ms, mu0)
            Pm, Bm = stress_induction(Fm, H, chi, ms, mu0)
            dPdF_fd[:, :, :, k, l] = (Pp - Pm) / (2 * dF)
            dBdF_fd[:, :, k, l] = (Bp - Bm) / (2 * dF)
    dH = FD_STEP * h_scale(chi, ms, H)
    dPdH_fd = np.empty_like(t["dPdH"])
    dBdH_fd = np.empty_like(t["dBdH"])
    for k in range(3):
        Hp, Hm = H.copy(), H.copy()
        Hp[:, k] += dH
        Hm[:, k] -= dH
        Pp, Bp = stress_induction(F, Hp, chi, ms, mu0)
        Pm, Bm = stress_induction(F, Hm, chi, ms, mu0)
        dPdH_fd[:, :, :, k] = (Pp - Pm) / (2 * dH)
        dBdH_fd[:, :, k] = (Bp - Bm) / (2 * dH)

    assert rel_err(dPdF_fd, t["dPdF"]) < FD_TOL
    assert rel_err(dPdH_fd, t["dPdH"]) < FD_TOL
    assert rel_err(dBdH_fd, t["dBdH"]) < FD_TOL
    dBdF = mg.induction_deformation_tangent(t["dPdH"])
    assert rel_err(dBdF_fd, dBdF) < FD_TOL


def assert_hessian_symmetric(t):
    np.testing.assert_array_equal(t["dPdF"], np.transpose(t["dPdF"], (0, 3, 4, 1, 2)))
    np.testing.assert_array_equal(t["dBdH"], np.swapaxes(t["dBdH"], 1, 2))


def test_hessian_symmetric_and_mixed_blocks_consistent():
    rng = np.random.default_rng(3)
    M = 50
    F = random_F(rng, M, 0.3, 3.0)
    H = random_H(rng, M, rng.uniform(0, 10 * HC, (M, 1)))
    t = evaluate(F, H, CHI, MS, MU0)
    assert_hessian_symmetric(t)
    dBdF = mg.induction_deformation_tangent(t["dPdH"])
    for i in range(3):
        for k in range(3):
            for l in range(3):
                assert np.array_equal(dBdF[:, i, k, l], -t["dPdH"][:, k, l, i])


# ---------------------------------------------------------------------------
# limits
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("mu0, ms", UNITS)
def test_vacuum_phase_is_pure_maxwell(mu0, ms):
    rng = np.random.default_rng(4)
    M = 20
    F = random_F(rng, M, 0.3, 3.0)
    H = random_H(rng, M, rng.uniform(0, 10 * ms / CHI, (M, 1)))
    P_ref, B_ref, Ci, J = maxwell_reference(F, H, mu0)
    # the references are built from np.linalg inverses: a few hundred eps of
    # accumulated round-off at condition numbers up to 10
    tol = 1e3 * EPS
    for chi, msv in [(0.0, ms), (CHI, 0.0)]:
        t = evaluate(F, H, chi, msv, mu0)
        assert rel_err(t["B"], B_ref) < tol
        assert rel_err(t["P"], P_ref) < tol
        assert rel_err(t["dBdH"], mu0 * J[:, None, None] * Ci) < tol
        I5 = np.sum(np.einsum("mji,mj->mi", np.linalg.inv(F), H) ** 2, axis=1)
        np.testing.assert_allclose(mg.energy(F, H, chi, msv, mu0), -0.5 * mu0 * J * I5, rtol=tol)
        h, b, m = mg.eulerian(F, H, t["B"], mu0)
        assert np.max(np.abs(m)) <= tol * np.max(np.abs(h))
        assert np.all(mg.magnetization(h, chi, msv) == 0.0)


@pytest.mark.parametrize("chi", [0.0, 0.7, CHI])
def test_zero_field_gives_exact_zeros(chi):
    rng = np.random.default_rng(5)
    M = 10
    F = random_F(rng, M, 0.3, 3.0)
    H = np.zeros((M, 3))
    t = evaluate(F, H, chi, MS, MU0)
    for key in ["P", "B", "dPdF", "dPdH"]:
        assert np.all(t[key] == 0.0), key
    assert np.all(mg.energy(F, H, chi, MS, MU0) == 0.0)
    _, _, Ci, J = maxwell_reference(F, H, MU0)
    assert np.all(np.isfinite(t["dBdH"]))
    assert rel_err(t["dBdH"], MU0 * (1 + chi) * J[:, None, None] * Ci) < 1e3 * EPS
    assert np.all(mg.magnetization(np.zeros((4, 3)), chi, MS) == 0.0)


def test_small_field_limit_is_linear():
    rng = np.random.default_rng(6)
    M = 20
    F = random_F(rng, M)
    H = random_H(rng, M, 1e-3 * HC)
    _, B = stress_induction(F, H, CHI, MS, MU0)
    _, B_lin, _, _ = maxwell_reference(F, H, MU0)
    B_lin *= 1 + CHI
    # g(s) = chi (1 - x^2/3 + ...), x = chi |h| / ms
    h = np.einsum("mji,mj->mi", np.linalg.inv(F), H)
    x = CHI * np.linalg.norm(h, axis=1) / MS
    bound = CHI / (1 + CHI) * x**2 / 3
    err = np.linalg.norm(B - B_lin, axis=1) / np.linalg.norm(B_lin, axis=1)
    assert np.all(err <= 1.01 * bound + 1e3 * EPS)
    assert np.all(err >= 0.99 * bound - 1e3 * EPS)


@pytest.mark.parametrize("mu0, ms", UNITS)
def test_saturation(mu0, ms):
    rng = np.random.default_rng(7)
    hc = ms / CHI
    levels = np.array([0.5, 1.0, 3.0, 10.0, 30.0, 1e3])
    h = random_H(rng, len(levels), levels[:, None] * hc)
    m = mg.magnetization(h, CHI, ms)
    mag = np.linalg.norm(m, axis=1)
    assert np.all(np.diff(mag) >= 0)
    assert np.all(mag <= ms * (1 + 4 * EPS))
    # 1 - tanh(x) = 2 e^-2x / (1 + e^-2x)
    deficit = 1.0 - mag / ms
    assert np.all(deficit <= 2 * np.exp(-2 * levels) + 4 * EPS)
    # collinear with h
    np.testing.assert_allclose(np.cross(m, h), 0.0, atol=8 * EPS * ms * np.max(levels) * hc)

    # the kernel's induction carries the same magnetization
    F = random_F(rng, len(levels))
    H = np.einsum("mji,mj->mi", F, h)  # H = F^T h
    _, B = stress_induction(F, H, CHI, ms, mu0)
    hh, b, mm = mg.eulerian(F, H, B, mu0)
    np.testing.assert_allclose(hh, h, rtol=1e3 * EPS)
    # m = b/mu0 - h cancels |h| against itself
    atol = 1e3 * EPS * (np.linalg.norm(h, axis=1) + ms)
    assert np.all(np.linalg.norm(mm - m, axis=1) <= atol)


@pytest.mark.parametrize("chi, level", [(CHI, 0.5), (CHI, 10.0), (0.0, 1.0)])
def test_objectivity(chi, level):
    rng = np.random.default_rng(8)
    M = 10
    F = random_F(rng, M, 0.3, 3.0)
    H = random_H(rng, M, level * HC)
    Q = np.stack([rotation(rng.standard_normal(4)) for _ in range(M)])
    QF = Q @ F
    t = evaluate(F, H, chi, MS, MU0)
    tq = evaluate(QF, H, chi, MS, MU0)
    tol = 1e3 * EPS
    assert rel_err(tq["P"], Q @ t["P"]) < tol
    assert rel_err(tq["B"], t["B"]) < tol
    assert rel_err(tq["dBdH"], t["dBdH"]) < tol
    assert rel_err(tq["dPdH"], np.einsum("mia,majk->mijk", Q, t["dPdH"])) < tol
    assert rel_err(tq["dPdF"], np.einsum("mia,mkc,majcl->mijkl", Q, Q, t["dPdF"])) < tol
    np.testing.assert_allclose(mg.energy(QF, H, chi, MS, MU0), mg.energy(F, H, chi, MS, MU0), rtol=tol)


def test_eulerian_fields():
    rng = np.random.default_rng(9)
    M = 10
    F = random_F(rng, M)
    H = random_H(rng, M, 2 * HC)
    _, B = stress_induction(F, H, CHI, MS, MU0)
    h, b, m = mg.eulerian(F, H, B, MU0)
    J = np.linalg.det(F)
    np.testing.assert_allclose(np.einsum("mij,mj->mi", F, B) / J[:, None], b, rtol=1e3 * EPS)
    np.testing.assert_allclose(b, MU0 * (h + m), rtol=1e3 * EPS)
    np.testing.assert_allclose(m, mg.magnetization(h, CHI, MS), rtol=1e-12)


def test_large_fields_stay_finite():
    rng = np.random.default_rng(10)
    M = 20
    F = random_F(rng, M, 0.3, 3.0)
    for mu0, ms in UNITS:
        for level in [10.0, 1e3, 1e8]:
            H = random_H(rng, M, level * ms / CHI)
            t = evaluate(F, H, CHI, ms, mu0)
            for key, v in t.items():
                assert np.all(np.isfinite(v)), (key, level)
            assert np.all(np.isfinite(mg.energy(F, H, CHI, ms, mu0)))


def test_shape_mismatch_raises():
    F = np.tile(np.eye(3), (4, 1, 1))
    with pytest.raises(ValueError):
        stress_induction(F, np.zeros((3, 3)), CHI, MS, MU0)


# ---------------------------------------------------------------------------
# property tests
# ---------------------------------------------------------------------------

unit_quat = st.lists(st.floats(-1, 1, allow_subnormal=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1)
stretch = st.floats(0.3, 3.0)


@st.composite
def deformations(draw):
    """F = R1 diag(stretches) R2, stretches in [0.3, 3]; half of them with |J - 1| <= 1e-8."""
    l1, l2 = draw(stretch), draw(stretch)
    if draw(st.booleans()):
        l3 = 1.0 / (l1 * l2)
        assume(0.3 <= l3 <= 3.0)
        lam = (1.0 + draw(st.floats(-1e-8, 1e-8, allow_subnormal=False))) ** (1.0 / 3.0) * np.array([l1, l2, l3])
    else:
        lam = np.array([l1, l2, draw(stretch)])
    return rotation(draw(unit_quat)) @ np.diag(lam) @ rotation(draw(unit_quat))


@st.composite
def fields(draw, hc):
    """A field of magnitude exactly 0, small (1e-12 to 1e-6 hc) or up to 10 hc: physical magnitudes
    only, never a subnormal one (whose few significant bits break bounds relative to the field)."""
    d = np.array(draw(unit_quat)[:3])
    if np.linalg.norm(d) < 1e-3:
        d = np.array([0.0, 0.0, 1.0])
    level = draw(st.one_of(st.just(0.0), st.floats(1e-12, 1e-6), st.floats(1e-6, 10.0)))
    return level * hc * d / np.linalg.norm(d)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    F=st.lists(deformations(), min_size=1, max_size=6),
    data=st.data(),
    chi=st.sampled_from([0.0, 0.5, CHI, 1e3]),
    units=st.sampled_from(UNITS),
)
def test_property_finite_symmetric_stable(F, data, chi, units):
    mu0, ms = units
    F = np.array(F)
    H = np.array([data.draw(fields(ms / CHI)) for _ in range(len(F))])
    t = evaluate(F, H, chi, ms, mu0)
    for key, v in t.items():
        assert np.all(np.isfinite(v)), key
    assert_hessian_symmetric(t)
    # -Psi_m is convex in H (psi_m convex increasing in |F^-T H|): dB/dH > 0
    assert np.all(np.linalg.eigvalsh(t["dBdH"]) > 0)
    psi = mg.energy(F, H, chi, ms, mu0)
    assert np.all(np.isfinite(psi)) and np.all(psi <= 0)
    # B . H = mu0 J (1+g) |h|^2 >= 0
    assert np.all(np.einsum("mi,mi->m", t["B"], H) >= 0)
