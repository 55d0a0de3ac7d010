"""Property-based tests (hypothesis) of the constitutive kernels (issue #6).

Random deformations near and far from the identity, random fields up to saturation:

* finite stress, induction and tangents;
* tangent symmetry where it must hold: dP/dF major-symmetric (a symmetric 9x9 matrix) for the
  hyperelastic kernels, dB/dH symmetric, and the mixed blocks consistent, dB/dF = -(dP/dH)^T
  (fftmre/materials/magnetic.py's docstring), and the viscous branch of incompressible phases
  with the exponential update (an incremental potential); the paper's backward-Euler update and
  the plain branch (rate ~ J^-1) are not symmetric, so only the small-strain limit is required of
  them; tangent actions against central differences (P = dPsi/dF, B = -dPsi/dH included);
* kernels on point-index lists touch their points only;
* objectivity under a rotation Q of the current configuration: P(QF) = Q P(F); for the magnetic
  terms with the Lagrangian H unchanged, P_m(QF, H) = Q P_m(F, H) and B(QF, H) = B(F, H); for the
  viscous branch with Fv unchanged, Fv_new(QF) = Fv_new(F) and P_v(QF) = Q P_v(F);
* material symmetry of the isotropic phases: P(F Q^T) = P(F) Q^T, with H -> Q H (then
  B -> Q B) and Fv_old -> Q Fv_old Q^T (then Fv_new -> Q Fv_new Q^T).

Deformations F = R1 diag(lambda) R2 with stretches lambda in [0.3, 3] (drawn before the
isochoric scaling) and rotations from scipy's Rotation.random seeded by hypothesis, or
F = I + eps G with eps <= 1e-3 (including F = I exactly).  Isochoric F, for the incompressible
kernels, are scaled by det^(-1/3) and carry |J - 1| <= 1e-8.  Fields are drawn as their
Eulerian value h = F^-T H with chi |h|/ms exactly 0 or in [1e-12, 5] (the knee of tanh at 1), then
H = F^T h: physical ranges only, no subnormal numbers (a field of 1e-309 A/m is no field).  Bounds
carry an absolute floor, so that a tiny scale cannot underflow them.  Runs are derandomized with the
profile of tests/conftest.py (reproducible in CI).
"""
import math

import numba
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fftmre.materials import magnetic as mg
from fftmre.materials import neohooke as nh
from fftmre.materials import viscous as vs

EPS = np.finfo(float).eps
I3 = np.eye(3)
MU = 1.03e3
MU_V, TAU_V = 1.52e3, 0.22e3                      # Table 1 (Pa, Pa s)
RELAX = TAU_V / (math.sqrt(2.0) * MU_V)           # small-strain relaxation time (s)
MU0_SI = 4e-7 * math.pi
UNITS = [(MU0_SI, 2.5 / MU0_SI), (0.4 * math.pi, 2.5 / (0.4 * math.pi))]   # SI; MPa, MA/m, T
CHIS = [0.0, 0.5, 29.0, 1e3]

FD_REL = 1e-6          # central-difference step, relative
FD_TOL = 2e-6          # relative tolerance of a tangent action against central differences
VISCOUS_FD_TOL = 1e-5  # the return map converges to ~1e-13 relative, which FD divides by the step
ROUND = 1e-12          # relative tolerance of identities that hold up to round-off
# absolute round-off of one operation near underflow (the spacing of subnormal numbers): the floor of
# every bound below, so that a bound rtol x scale with a tiny scale does not round to zero
UNDERFLOW = np.finfo(float).smallest_subnormal

PROPS = settings(max_examples=300, deadline=None, derandomize=True)
FEW = settings(max_examples=150, deadline=None, derandomize=True)

seeds = st.integers(0, 2**32 - 1)


@pytest.fixture(autouse=True, scope="module")
def one_numba_thread():
    """The kernels run here on 1 to 600 points per call, thousands of calls: waking a thread pool
    for each costs more than the work (and is slow on a shared, loaded machine)."""
    n = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(n)


# --------------------------------------------------------------------------- strategies


def rotation(seed):
    return Rotation.random(rng=np.random.default_rng(seed)).as_matrix()


@st.composite
def deformations(draw, isochoric, lo=0.3, hi=3.0):
    """One deformation gradient, near (F = I + eps G) or far (R1 diag R2) from the identity."""
    rng = np.random.default_rng(draw(seeds))
    if draw(st.booleans()):
        eps = draw(st.one_of(st.just(0.0), st.floats(1e-12, 1e-3)))
        F = I3 + eps * rng.standard_normal((3, 3))
    else:
        lam = [draw(st.floats(lo, hi)) for _ in range(3)]
        F = rotation(draw(seeds)) @ np.diag(lam) @ rotation(draw(seeds))
    if isochoric:
        F = F * np.linalg.det(F) ** (-1.0 / 3.0)
        F = F * (1.0 + draw(st.floats(-1e-8, 1e-8, allow_subnormal=False))) ** (1.0 / 3.0)
    return F


@st.composite
def eulerian_fields(draw, knee):
    """h with chi |h|/ms exactly 0, small (1e-12 to 1e-6) or in [1e-6, 5] (knee = ms/chi): physical
    magnitudes only, never a subnormal one."""
    x = draw(st.one_of(st.just(0.0), st.floats(1e-12, 1e-6), st.floats(1e-6, 5.0)))
    d = Rotation.random(rng=np.random.default_rng(draw(seeds))).apply([0.0, 0.0, 1.0])
    return x * knee * d


def isochoric_F():
    return deformations(isochoric=True)


def general_F():
    return deformations(isochoric=False)


# --------------------------------------------------------------------------- helpers


def close(a, b, rtol, scale=None):
    """max |a - b| <= rtol * scale + UNDERFLOW (scale: the largest entry of a or b by default, at least
    1e-300)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if scale is None:
        scale = max(np.max(np.abs(a)), np.max(np.abs(b)))
    err = np.max(np.abs(a - b))
    return err <= rtol * max(scale, 1e-300) + UNDERFLOW, (err, scale)


def assert_close(a, b, rtol, scale=None, what=""):
    ok, (err, sc) = close(a, b, rtol, scale)
    assert ok, f"{what}: max error {err:.3e} > {rtol:.1e} x {sc:.3e}"


def assert_fd(action, plus, minus, h, rtol, scale, what):
    """Tangent action against the central difference (plus - minus)/(2h), allowing for its
    truncation (rtol x scale, scale = size of the tangent block times that of the direction)
    and for its round-off, ~(eps max|plus, minus| + UNDERFLOW) / h: the absolute floor keeps the
    bound from underflowing with the values (a field near zero makes them tiny)."""
    fd = (np.asarray(plus) - np.asarray(minus)) / (2.0 * h)
    roundoff = 50.0 * (EPS * max(np.max(np.abs(plus)), np.max(np.abs(minus))) + UNDERFLOW) / h
    err = np.max(np.abs(np.asarray(action) - fd))
    assert err <= rtol * scale + roundoff, f"{what}: max error {err:.3e} > {rtol:.1e} x {scale:.3e} + {roundoff:.1e}"


def basis9():
    """The 9 unit directions E_kl as an array (9, 3, 3)."""
    return np.eye(9).reshape(9, 3, 3)


def as_matrix(A):
    """dP_ij/dF_kl (3,3,3,3) as the 9x9 matrix M[3i+j, 3k+l]."""
    return np.asarray(A).reshape(9, 9)


def rotate_tangent(Q, A):
    """The tangent at QF of an objective stress, P(QF) = Q P(F): A'_ijkl = Q_ia Q_kc A_ajcl."""
    return np.einsum("ia,kc,ajcl->ijkl", Q, Q, A)


def assert_major_symmetric(A, what):
    M = as_matrix(A)
    assert np.all(np.isfinite(M)), what
    assert_close(M, M.T, 1e-13, what=f"{what} major symmetry")


def fd_step(F):
    return FD_REL * max(1.0, np.max(np.abs(F)))


# --------------------------------------------------------------- elastic kernels (numba, idx lists)


def neohooke(F, mu=MU):
    """Isochoric neo-Hookean P at one point."""
    P = np.full((1, 3, 3), np.nan)
    nh.neohooke_stress(np.ascontiguousarray(F[None]), np.zeros(1, dtype=np.int64), mu, P)
    return P[0]


def neohooke_tangent(F, mu=MU):
    """9x9 tangent of the isochoric neo-Hookean, by applying the kernel to the 9 unit directions."""
    Fs = np.ascontiguousarray(np.broadcast_to(F, (9, 3, 3)))
    dP = np.full((9, 3, 3), np.nan)
    nh.neohooke_tangent_apply(Fs, np.arange(9, dtype=np.int64), mu, basis9(), dP)
    # column (kl) = A : E_kl
    return np.moveaxis(dP, 0, -1).reshape(3, 3, 3, 3)


def neohooke_apply(F, dF, mu=MU):
    dP = np.full((1, 3, 3), np.nan)
    nh.neohooke_tangent_apply(np.ascontiguousarray(F[None]), np.zeros(1, dtype=np.int64), mu,
                              np.ascontiguousarray(dF[None]), dP)
    return dP[0]


def stored_law(law):
    def evaluate(F):
        P = np.full((1, 3, 3), np.nan)
        A = np.full((1, 3, 3, 3, 3), np.nan)
        idx = np.zeros(1, dtype=np.int64)
        Fc = np.ascontiguousarray(F[None])
        if law == "cnh":
            nh.compressible_neohooke(Fc, idx, MU, 50.0 * MU, P, A)
        else:
            nh.saint_venant_kirchhoff(Fc, idx, 20.0 * MU, MU, P, A)
        return P[0], A[0]
    return evaluate


LAWS = {"neohooke": None, "cnh": stored_law("cnh"), "svk": stored_law("svk")}


def elastic(law, F):
    if law == "neohooke":
        return neohooke(F), neohooke_tangent(F)
    return LAWS[law](F)


def check_elastic_law(law, F, dF, Q):
    P, A = elastic(law, F)
    assert np.all(np.isfinite(P)) and np.all(np.isfinite(A)), law
    # hyperelastic: dP/dF is a Hessian
    assert_major_symmetric(A, law)
    # tangent action against central differences
    h = fd_step(F)
    assert_fd(np.einsum("ijkl,kl->ij", A, dF), elastic(law, F + h * dF)[0], elastic(law, F - h * dF)[0], h,
              FD_TOL, np.max(np.abs(A)) * np.max(np.abs(dF)), f"{law} tangent vs FD")
    # balance of angular momentum: P F^T symmetric
    tau = P @ F.T
    assert_close(tau, tau.T, ROUND, scale=(np.max(np.abs(P)) + np.max(np.abs(A)) * np.max(np.abs(F)))
                 * np.max(np.abs(F)), what=f"{law} P F^T")
    # objectivity, stress and tangent
    PQ, AQ = elastic(law, Q @ F)
    # round-off scale of P: the terms it sums are of the size of A : F (P itself may vanish)
    sP = np.max(np.abs(P)) + np.max(np.abs(A)) * np.max(np.abs(F))
    assert_close(PQ, Q @ P, ROUND, scale=sP, what=f"{law} P(QF) = Q P(F)")
    assert_close(AQ, rotate_tangent(Q, A), ROUND, scale=np.max(np.abs(A)), what=f"{law} A(QF)")
    # isotropy: P(F Q^T) = P(F) Q^T
    PR, _ = elastic(law, F @ Q.T)
    assert_close(PR, P @ Q.T, ROUND, scale=sP, what=f"{law} P(F Q^T) = P(F) Q^T")
    return P, A


@PROPS
@given(F=isochoric_F(), q=seeds, d=seeds)
def test_isochoric_neohooke_properties(F, q, d):
    Q = rotation(q)
    dF = np.random.default_rng(d).standard_normal((3, 3))
    P, A = check_elastic_law("neohooke", F, dF, Q)
    # the kernel's action equals the assembled 9x9 (same kernel, direction by direction)
    assert_close(neohooke_apply(F, dF), np.einsum("ijkl,kl->ij", A, dF), ROUND,
                 scale=np.max(np.abs(A)) * np.max(np.abs(dF)), what="apply vs 9x9")
    # W(alpha F) = W(F): P is homogeneous of degree -1, so P : F = 0 and A : F = -P
    sF = (np.max(np.abs(P)) + np.max(np.abs(A)) * np.max(np.abs(F))) * np.max(np.abs(F))
    assert abs(np.sum(P * F)) <= 1e-12 * sF, "P : F = 0 for an isochoric energy"
    assert_close(np.einsum("ijkl,kl->ij", A, F), -P, 1e-12, scale=max(np.max(np.abs(A)) * np.max(np.abs(F)),
                                                                      1e-300), what="A : F = -P")
    # stress-free reference state, to the size of F - I
    if np.max(np.abs(F - I3)) < 1e-6:
        assert np.max(np.abs(P)) <= 10.0 * MU * max(np.max(np.abs(F - I3)), 1e-8)


@PROPS
@given(F=general_F(), law=st.sampled_from(["cnh", "svk"]), q=seeds, d=seeds)
def test_compressible_laws_properties(F, law, q, d):
    Q = rotation(q)
    dF = np.random.default_rng(d).standard_normal((3, 3))
    P, A = check_elastic_law(law, F, dF, Q)
    if np.max(np.abs(F - I3)) == 0.0:
        assert np.all(P == 0.0), "P(I) = 0"


# --------------------------------------------------------------- per-voxel pressure term


def pressure(F, w, p, gamma):
    """Pressure stress of one voxel with nq = len(w) points; returns (P, Jbar)."""
    nq = len(w)
    P = np.zeros((nq, 3, 3))
    Jbar = np.full(1, np.nan)
    nh.pressure_stress(np.ascontiguousarray(F), np.zeros(1, dtype=np.int64), nq, w, np.array([p]),
                       np.array([gamma]), P, Jbar)
    return P, Jbar[0]


def pressure_apply(F, w, p, gamma, Jbar, dF, dp):
    nq = len(w)
    dP = np.zeros((nq, 3, 3))
    dc = np.full(1, np.nan)
    nh.pressure_tangent_apply(np.ascontiguousarray(F), np.zeros(1, dtype=np.int64), nq, w, np.array([p]),
                              np.array([gamma]), np.array([Jbar]), np.ascontiguousarray(dF), np.array([dp]),
                              dP, dc)
    return dP, dc[0]


@FEW
@given(F=st.lists(general_F(), min_size=1, max_size=8), wseed=seeds,
       p=st.one_of(st.just(0.0), st.floats(1e-6, 10.0), st.floats(-10.0, -1e-6)),
       gamma=st.one_of(st.just(0.0), st.floats(1e-6, 100.0)), q=seeds, d=seeds)
def test_pressure_term_properties(F, wseed, p, gamma, q, d):
    """P = -(p - gamma (Jbar - 1)) cof F per point of a voxel, Jbar = sum_q w_q J_q."""
    F = np.array(F)
    nq = F.shape[0]
    rng = np.random.default_rng(wseed)
    w = rng.uniform(0.2, 1.0, nq)
    w /= w.sum()
    P, Jbar = pressure(F, w, p, gamma)
    J = np.linalg.det(F)
    assert np.all(np.isfinite(P))
    assert abs(Jbar - np.dot(w, J)) <= 1e-14 * np.dot(w, np.abs(J))
    cof = J[:, None, None] * np.linalg.inv(F).transpose(0, 2, 1)
    assert_close(P, -(p - gamma * (Jbar - 1.0)) * cof, 1e-13,
                 scale=(abs(p) + gamma * abs(Jbar - 1.0)) * np.max(np.abs(cof)), what="pressure stress")

    # tangent: the voxel's operator weighted by w is symmetric (a Hessian of sum_q w_q W_q) ...
    n = 9 * nq
    K = np.empty((n, n))
    for c in range(n):
        dF = np.zeros(n)
        dF[c] = 1.0
        dP, _ = pressure_apply(F, w, p, gamma, Jbar, dF.reshape(nq, 3, 3), 0.0)
        K[:, c] = dP.reshape(n)
    WK = np.repeat(w, 9)[:, None] * K
    assert np.all(np.isfinite(K))
    assert_close(WK, WK.T, 1e-13, what="weighted pressure tangent symmetric")
    # ... and the derivative of the stress (central differences, p held)
    dF = np.random.default_rng(d).standard_normal((nq, 3, 3))
    h = fd_step(F)
    (Pp, Jp), (Pm, Jm) = pressure(F + h * dF, w, p, gamma), pressure(F - h * dF, w, p, gamma)
    dP, dc = pressure_apply(F, w, p, gamma, Jbar, dF, 0.0)
    assert_fd(dP, Pp, Pm, h, FD_TOL, np.max(np.abs(K)) * np.max(np.abs(dF)), "pressure tangent vs FD")
    assert_fd(dc, Jp, Jm, h, FD_TOL, np.sum(np.abs(cof)) * np.max(np.abs(dF)), "d Jbar vs FD")
    # a pressure increment dp adds -dp cof F
    dPp, _ = pressure_apply(F, w, p, gamma, Jbar, np.zeros_like(F), 1.0)
    assert_close(dPp, -cof, 1e-13, what="dP/dp")
    # objectivity: cof(QF) = Q cof(F), J unchanged
    Q = rotation(q)
    PQ, JbarQ = pressure(np.einsum("ij,mjk->mik", Q, F), w, p, gamma)
    assert abs(JbarQ - Jbar) <= 1e-13 * np.dot(w, np.abs(J))
    # P is (p - gamma (Jbar - 1)) cof: relative round-off, plus that of Jbar (~eps |F|^3) times gamma
    err = np.max(np.abs(PQ - np.einsum("ij,mjk->mik", Q, P)))
    tol = (ROUND * (abs(p) + gamma * abs(Jbar - 1.0)) + gamma * 10.0 * EPS * np.max(np.abs(F)) ** 3) \
        * np.max(np.abs(cof))
    assert err <= tol, f"pressure P(QF) = Q P(F): {err:.3e} > {tol:.3e}"


# --------------------------------------------------------------- magnetic kernels


def magnetic(F, H, chi, ms, mu0):
    """(P, B) of magnetic_stress_induction and (P, B, dPdF, dPdH, dBdH) of magnetic_tangents."""
    Fc = np.ascontiguousarray(F[None], dtype=float)
    Hc = np.ascontiguousarray(H[None], dtype=float)
    P1 = np.full((1, 3, 3), np.nan)
    B1 = np.full((1, 3), np.nan)
    mg.magnetic_stress_induction(Fc, Hc, chi, ms, mu0, P1, B1)
    out = [np.full(s, np.nan) for s in ((1, 3, 3), (1, 3), (1, 3, 3, 3, 3), (1, 3, 3, 3), (1, 3, 3))]
    mg.magnetic_tangents(Fc, Hc, chi, ms, mu0, *out)
    return (P1[0], B1[0]), tuple(o[0] for o in out)


def magnetic_PB(F, H, chi, ms, mu0):
    return magnetic(F, H, chi, ms, mu0)[0]


@st.composite
def magnetic_states(draw):
    mu0, ms = draw(st.sampled_from(UNITS))
    chi = draw(st.sampled_from(CHIS))
    F = draw(st.one_of(isochoric_F(), general_F()))
    knee = ms / (chi if chi > 0 else 29.0)
    h = draw(eulerian_fields(knee))
    H = F.T @ h
    return F, H, chi, ms, mu0, knee


# a subnormal field (mu0 ms = 2.5 T in SI, chi = 0.5): outside the drawn, physical range, it is here to keep
# the bounds' absolute floor (without it the FD bound rtol x scale underflowed to below the round-off)
_KNEE = UNITS[0][1] / 0.5
SUBNORMAL_FIELD = (I3, 5e-324 * _KNEE * np.array([0.0, 0.6, 0.8]), 0.5, UNITS[0][1], UNITS[0][0], _KNEE)


@PROPS
@given(state=magnetic_states(), d=seeds)
@example(state=SUBNORMAL_FIELD, d=1)
def test_magnetic_finite_symmetric_consistent(state, d):
    F, H, chi, ms, mu0, knee = state
    (P1, B1), (P, B, dPdF, dPdH, dBdH) = magnetic(F, H, chi, ms, mu0)
    for name, v in (("P", P), ("B", B), ("dPdF", dPdF), ("dPdH", dPdH), ("dBdH", dBdH)):
        assert np.all(np.isfinite(v)), name
    # both kernels return the same P and B (documented: bit for bit)
    assert np.array_equal(P1, P) and np.array_equal(B1, B)
    # Hessian of Psi_m: symmetric to the last bit (documented)
    M = as_matrix(dPdF)
    assert np.array_equal(M, M.T), "dP/dF major symmetry"
    assert np.array_equal(dBdH, dBdH.T), "dB/dH symmetry"
    # B . H >= 0 and dB/dH positive definite (psi_m convex increasing in |h|)
    assert B @ H >= -1e-15 * np.linalg.norm(B) * np.linalg.norm(H) - UNDERFLOW
    assert np.all(np.linalg.eigvalsh(dBdH) > 0.0)

    rng = np.random.default_rng(d)
    dF = rng.standard_normal((3, 3))
    dH = knee * rng.standard_normal(3)
    hF = fd_step(F)
    hH = FD_REL
    PpF, BpF = magnetic_PB(F + hF * dF, H, chi, ms, mu0)
    PmF, BmF = magnetic_PB(F - hF * dF, H, chi, ms, mu0)
    PpH, BpH = magnetic_PB(F, H + hH * dH, chi, ms, mu0)
    PmH, BmH = magnetic_PB(F, H - hH * dH, chi, ms, mu0)
    # relative tolerances on the scale of each block times the size of the direction
    sPF = np.max(np.abs(dPdF)) * np.max(np.abs(dF))
    sPH = np.max(np.abs(dPdH)) * np.max(np.abs(dH))
    sBH = np.max(np.abs(dBdH)) * np.max(np.abs(dH))
    sBF = np.max(np.abs(dPdH)) * np.max(np.abs(dF))
    assert_fd(np.einsum("ijkl,kl->ij", dPdF, dF), PpF, PmF, hF, FD_TOL, sPF, "dP/dF vs FD")
    assert_fd(np.einsum("ijk,k->ij", dPdH, dH), PpH, PmH, hH, FD_TOL, sPH, "dP/dH vs FD")
    assert_fd(dBdH @ dH, BpH, BmH, hH, FD_TOL, sBH, "dB/dH vs FD")
    # P and B derive from the energy: P : dF = dPsi_m[dF], B . dH = -dPsi_m[dH] (why the blocks are symmetric)
    def psi(Fx, Hx):
        return mg.energy(Fx[None], Hx[None], chi, ms, mu0)

    assert_fd(np.sum(P * dF), psi(F + hF * dF, H), psi(F - hF * dF, H), hF, FD_TOL,
              np.max(np.abs(P)) * np.max(np.abs(dF)), "P = dPsi_m/dF")
    assert_fd(-B @ dH, psi(F, H + hH * dH), psi(F, H - hH * dH), hH, FD_TOL,
              np.max(np.abs(B)) * np.max(np.abs(dH)), "B = -dPsi_m/dH")
    # mixed block: dB_i/dF_kl = -dP_kl/dH_i, checked against differences of B in F
    dBdF = mg.induction_deformation_tangent(dPdH[None])[0]
    assert_close(dBdF, -np.moveaxis(dPdH, 2, 0), 0.0, scale=1.0, what="induction_deformation_tangent")
    assert_fd(np.einsum("ikl,kl->i", dBdF, dF), BpF, BmF, hF, FD_TOL, sBF, "dB/dF = -(dP/dH)^T vs FD")


@PROPS
@given(state=magnetic_states(), q=seeds)
def test_magnetic_objectivity_and_isotropy(state, q):
    F, H, chi, ms, mu0, knee = state
    Q = rotation(q)
    _, (P, B, dPdF, dPdH, dBdH) = magnetic(F, H, chi, ms, mu0)
    sP = max(np.max(np.abs(P)), 1e-300)
    sB = max(np.max(np.abs(B)), 1e-300)
    # rotation of the current configuration, Lagrangian H unchanged
    _, (PQ, BQ, dPdFQ, dPdHQ, dBdHQ) = magnetic(Q @ F, H, chi, ms, mu0)
    assert_close(PQ, Q @ P, ROUND, scale=sP, what="P_m(QF, H) = Q P_m(F, H)")
    assert_close(BQ, B, ROUND, scale=sB, what="B(QF, H) = B(F, H)")
    assert_close(dPdFQ, rotate_tangent(Q, dPdF), ROUND, scale=np.max(np.abs(dPdF)), what="dP/dF(QF)")
    assert_close(dPdHQ, np.einsum("ia,ajk->ijk", Q, dPdH), ROUND, scale=max(np.max(np.abs(dPdH)), 1e-300),
                 what="dP/dH(QF)")
    assert_close(dBdHQ, dBdH, ROUND, scale=np.max(np.abs(dBdH)), what="dB/dH(QF)")
    # material symmetry of the isotropic phase: F -> F Q^T, H -> Q H
    _, (PR, BR, _, _, dBdHR) = magnetic(F @ Q.T, Q @ H, chi, ms, mu0)
    assert_close(PR, P @ Q.T, ROUND, scale=sP, what="P_m(F Q^T, Q H) = P_m(F, H) Q^T")
    assert_close(BR, Q @ B, ROUND, scale=sB, what="B(F Q^T, Q H) = Q B(F, H)")
    assert_close(dBdHR, Q @ dBdH @ Q.T, ROUND, scale=np.max(np.abs(dBdH)), what="dB/dH(F Q^T, Q H)")


# --------------------------------------------------------------- viscous branch


@st.composite
def viscous_states(draw):
    F = draw(st.one_of(isochoric_F(), general_F()))
    if draw(st.booleans()):
        Fv_old = I3.copy()
    else:
        Fv_old = draw(deformations(isochoric=True, lo=0.5, hi=2.0))
    dt = draw(st.one_of(st.just(0.0), st.floats(1e-3 * RELAX, 10.0 * RELAX)))
    method = draw(st.sampled_from(["backward_euler", "exponential"]))
    return F, Fv_old, dt, method


def branch(F, Fv_old, dt, method):
    Fv, P, A, flag = vs.viscous_step(F, Fv_old, MU_V, TAU_V, dt, method)
    return Fv, P, A, int(flag)


@FEW
@given(state=viscous_states(), q=seeds, d=seeds)
def test_viscous_update_properties(state, q, d):
    F, Fv_old, dt, method = state
    Fv, P, A, flag = branch(F, Fv_old, dt, method)
    assert flag == vs.CONVERGED, f"viscous update flag {flag}"
    assert np.all(np.isfinite(Fv)) and np.all(np.isfinite(P)) and np.all(np.isfinite(A))
    # P_v = mu_v Fe Fv^-T, so P_v F^T = mu_v Fe Fe^T is symmetric
    sA = np.max(np.abs(P)) + np.max(np.abs(A)) * np.max(np.abs(F))
    tau = P @ F.T
    assert_close(tau, tau.T, ROUND, scale=sA * np.max(np.abs(F)), what="P_v F^T")
    if method == "exponential":
        assert abs(np.linalg.det(Fv) - np.linalg.det(Fv_old)) <= 1e-12 * abs(np.linalg.det(Fv_old))
    # consistent tangent (including dFv/dF) against central differences of the converged update
    dF = np.random.default_rng(d).standard_normal((3, 3))
    h = fd_step(F)
    _, Pp, _, fp = branch(F + h * dF, Fv_old, dt, method)
    _, Pm, _, fm = branch(F - h * dF, Fv_old, dt, method)
    assert fp == fm == vs.CONVERGED
    assert_fd(np.einsum("ijkl,kl->ij", A, dF), Pp, Pm, h, VISCOUS_FD_TOL, np.max(np.abs(A)) * np.max(np.abs(dF)),
              f"{method} tangent vs FD")
    # objectivity: F -> QF with Fv_old unchanged
    Q = rotation(q)
    FvQ, PQ, AQ, flagQ = branch(Q @ F, Fv_old, dt, method)
    assert flagQ == vs.CONVERGED
    assert_close(FvQ, Fv, 1e-11, scale=np.max(np.abs(Fv)), what="Fv_new(QF) = Fv_new(F)")
    assert_close(PQ, Q @ P, 1e-11, scale=sA, what="P_v(QF) = Q P_v(F)")
    assert_close(AQ, rotate_tangent(Q, A), 1e-10, scale=np.max(np.abs(A)), what="A_v(QF)")
    # isotropy: F -> F Q^T, Fv_old -> Q Fv_old Q^T
    FvR, PR, _, flagR = branch(F @ Q.T, Q @ Fv_old @ Q.T, dt, method)
    assert flagR == vs.CONVERGED
    assert_close(FvR, Q @ Fv @ Q.T, 1e-11, scale=np.max(np.abs(Fv)), what="Fv_new(F Q^T) = Q Fv_new Q^T")
    assert_close(PR, P @ Q.T, 1e-11, scale=sA, what="P_v(F Q^T) = P_v(F) Q^T")
    if dt == 0.0:
        assert np.array_equal(Fv, Fv_old), "dt = 0 freezes the branch"


def isochoric_branch(F, Fv_old, dt, method):
    code = vs.method_code(method)
    P = np.zeros((1, 3, 3))
    Fv = np.full((1, 3, 3), np.nan)
    A = np.full((1, 3, 3, 3, 3), np.nan)
    flags = np.full(1, -1, dtype=np.int32)
    vs.isochoric_branch(np.ascontiguousarray(F[None]), np.zeros(1, dtype=np.int64),
                        np.ascontiguousarray(Fv_old[None]), MU_V, TAU_V, dt, code, Fv, P, A, flags)
    return Fv[0], P[0], A[0], int(flags[0])


@FEW
@given(state=viscous_states(), q=seeds, d=seeds)
def test_isochoric_viscous_branch_properties(state, q, d):
    """The branch of incompressible phases, evaluated on J^-1/3 F (fftmre.materials.viscous)."""
    F, Fv_old, dt, method = state
    Fv, P, A, flag = isochoric_branch(F, Fv_old, dt, method)
    assert flag == vs.CONVERGED
    assert np.all(np.isfinite(P)) and np.all(np.isfinite(A))
    # round-off scale: P sums terms of the size of A : F (P itself may nearly vanish)
    sA = np.max(np.abs(P)) + np.max(np.abs(A)) * np.max(np.abs(F))
    sP = sA * np.max(np.abs(F))
    # invariant under F -> alpha F: P : F = 0, P F^T symmetric
    assert abs(np.sum(P * F)) <= 1e-12 * sP
    tau = P @ F.T
    assert_close(tau, tau.T, ROUND, scale=sP, what="isochoric branch P F^T")
    # at fixed J the exponential update is the stationarity condition of an incremental potential:
    # its consistent tangent is a Hessian (measured: symmetric to round-off); the paper's backward
    # Euler is not (asymmetry ~1e-3 of |A| at |F - I| ~ 0.3, dt ~ tau), nor is either update of the
    # plain branch, whose rate carries J^-1 (test_viscous_tangent_symmetric_in_the_small_strain_limit)
    if method == "exponential":
        assert_major_symmetric(A, "isochoric exponential branch")
    # on an isochoric F it is the plain branch
    Fh = F * np.linalg.det(F) ** (-1.0 / 3.0)
    Fv_plain, _, _, _ = branch(Fh, Fv_old, dt, method)
    assert_close(Fv, Fv_plain, 1e-12, scale=np.max(np.abs(Fv)), what="Fv of the isochoric part")
    dF = np.random.default_rng(d).standard_normal((3, 3))
    h = fd_step(F)
    Pp = isochoric_branch(F + h * dF, Fv_old, dt, method)[1]
    Pm = isochoric_branch(F - h * dF, Fv_old, dt, method)[1]
    assert_fd(np.einsum("ijkl,kl->ij", A, dF), Pp, Pm, h, VISCOUS_FD_TOL, np.max(np.abs(A)) * np.max(np.abs(dF)),
              "isochoric branch tangent vs FD")
    Q = rotation(q)
    _, PQ, AQ, _ = isochoric_branch(Q @ F, Fv_old, dt, method)
    assert_close(PQ, Q @ P, 1e-11, scale=sA, what="isochoric branch P(QF) = Q P(F)")
    assert_close(AQ, rotate_tangent(Q, A), 1e-10, scale=np.max(np.abs(A)), what="isochoric branch A(QF)")


@FEW
@given(eps=st.floats(1e-6, 1e-3), dt=st.floats(1e-3 * RELAX, 10.0 * RELAX),
       method=st.sampled_from(["backward_euler", "exponential"]), d=seeds)
def test_viscous_tangent_symmetric_in_the_small_strain_limit(eps, dt, method, d):
    """The paper's update of Fv is not the stationarity condition of an incremental potential, so its
    consistent tangent is not major-symmetric at finite strain (measured: asymmetry ~ |F - I| min(k, 1),
    17 % of |A| at |F - I| ~ 0.3, k = 0.5); linear viscoelasticity is, so the asymmetry must vanish
    with the strain from a virgin state: |A - A^T| <= 5 |F - I| |A| (max norms; measured constant
    at most 2.6 over 4000 random points with k = 5e-4..5)."""
    G = np.random.default_rng(d).standard_normal((3, 3))
    F = I3 + eps * G
    _, _, A, flag = branch(F, I3.copy(), dt, method)
    assert flag == vs.CONVERGED
    M = as_matrix(A)
    assert np.max(np.abs(M - M.T)) <= 5.0 * np.max(np.abs(F - I3)) * np.max(np.abs(M))


# --------------------------------------------------------------- point-index lists


@st.composite
def point_lists(draw):
    """M points (across the kernels' parallel chunk sizes) and a random subset idx in random order."""
    M = draw(st.sampled_from([1, 2, 7, 257, 600]))
    rng = np.random.default_rng(draw(seeds))
    n = int(rng.integers(1, M + 1))
    idx = rng.permutation(M)[:n].astype(np.int64)
    lam = rng.uniform(0.3, 3.0, (M, 3))
    R1 = Rotation.random(M, rng=rng).as_matrix()
    R2 = Rotation.random(M, rng=rng).as_matrix()
    F = np.einsum("mij,mj,mjk->mik", R1, lam, R2)
    return F, idx, rng


@settings(max_examples=25, deadline=None, derandomize=True)
@given(pl=point_lists())
def test_kernels_touch_only_their_points(pl):
    """Each kernel writes the listed points only, each with its single-point result; tangents stored
    per phase are indexed by list position; accumulating kernels add."""
    F, idx, rng = pl
    M = F.shape[0]
    other = np.setdiff1d(np.arange(M), idx)
    Fi = F * np.linalg.det(F)[:, None, None] ** (-1.0 / 3.0)
    dF = rng.standard_normal(F.shape)

    P = np.full(F.shape, np.nan)
    nh.neohooke_stress(Fi, idx, MU, P)
    dP = np.full(F.shape, np.nan)
    nh.neohooke_tangent_apply(Fi, idx, MU, dF, dP)
    assert np.all(np.isnan(P[other])) and np.all(np.isnan(dP[other]))
    for n in (0, idx.size // 2, idx.size - 1):
        m = idx[n]
        assert np.array_equal(P[m], neohooke(Fi[m]))
        assert np.array_equal(dP[m], neohooke_apply(Fi[m], dF[m]))

    for law in ("cnh", "svk"):
        P = np.full(F.shape, np.nan)
        A = np.full((idx.size, 3, 3, 3, 3), np.nan)
        if law == "cnh":
            nh.compressible_neohooke(F, idx, MU, 50.0 * MU, P, A)
        else:
            nh.saint_venant_kirchhoff(F, idx, 20.0 * MU, MU, P, A)
        assert np.all(np.isnan(P[other])) and np.all(np.isfinite(A))
        for n in (0, idx.size - 1):
            P1, A1 = LAWS[law](F[idx[n]])
            assert np.array_equal(P[idx[n]], P1) and np.array_equal(A[n], A1)
        dP = np.full(F.shape, np.nan)
        nh.stored_tangent_apply(A, idx, dF, dP, False)
        assert np.all(np.isnan(dP[other]))
        ref = np.einsum("nijkl,nkl->nij", A, dF[idx])
        assert_close(dP[idx], ref, 1e-14, what="stored_tangent_apply")
        nh.stored_tangent_apply(A, idx, dF, dP, True)
        assert_close(dP[idx], 2.0 * ref, 1e-14, what="stored_tangent_apply accumulate")

    Fv_old = np.ascontiguousarray(np.broadcast_to(I3, (idx.size, 3, 3)))
    P = np.zeros(F.shape)
    Fv = np.full((idx.size, 3, 3), np.nan)
    A = np.full((idx.size, 3, 3, 3, 3), np.nan)
    flags = np.full(idx.size, -1, dtype=np.int32)
    vs.isochoric_branch(F, idx, Fv_old, MU_V, TAU_V, RELAX, vs.BACKWARD_EULER, Fv, P, A, flags)
    assert np.all(flags == vs.CONVERGED)
    assert np.all(P[other] == 0.0)
    for n in (0, idx.size - 1):
        Fv1, P1, A1, _ = isochoric_branch(F[idx[n]], I3.copy(), RELAX, "backward_euler")
        assert np.array_equal(Fv[n], Fv1) and np.array_equal(P[idx[n]], P1) and np.array_equal(A[n], A1)


def test_hypothesis_profile_is_the_reproducible_one():
    """tests/conftest.py loads one profile for every test: derandomized, no example database (nothing
    carried over from an earlier run), failing examples printed with their blob."""
    current = settings()
    assert current.derandomize and current.database is None and current.print_blob
    assert PROPS.derandomize and PROPS.database is None
