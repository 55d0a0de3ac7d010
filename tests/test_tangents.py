"""Finite-difference checks of every stress kernel and of the assembled Newton operator."""
import numpy as np
import pytest

from fftmre import Material
from fftmre.discretization import make_discretization
from fftmre.grid import Grid
from fftmre.materials import neohooke as nh
from fftmre.materials.model import MechanicsModel
from fftmre.preconditioner import MechanicalPreconditioner
from fftmre.solver.increment import CellProblem

rng = np.random.default_rng(42)


def _random_F(M, amp=0.25):
    F = np.eye(3) + amp * rng.standard_normal((M, 3, 3))
    return F[np.linalg.det(F) > 0.2]


def _fd(stress, F, dF, eps=1e-6):
    Pp, Pm = np.empty_like(F), np.empty_like(F)
    stress(F + eps * dF, Pp)
    stress(F - eps * dF, Pm)
    return (Pp - Pm) / (2 * eps)


def test_isochoric_neohooke_tangent():
    F = _random_F(40)
    dF = rng.standard_normal(F.shape)
    idx = np.arange(F.shape[0])
    fd = _fd(lambda X, P: nh.neohooke_stress(X, idx, 1.7, P), F, dF)
    dP = np.empty_like(F)
    nh.neohooke_tangent_apply(F, idx, 1.7, dF, dP)
    assert np.abs(fd - dP).max() < 1e-7 * np.abs(dP).max()


def test_isochoric_neohooke_is_energy_gradient():
    """P = dW/dF for W = mu/2 (J^-2/3 I1 - 3), and P(QF) = Q P(F)."""
    F = _random_F(20)
    dF = rng.standard_normal(F.shape)
    idx = np.arange(F.shape[0])
    mu, eps = 2.1, 1e-6
    W = lambda X: mu / 2 * (np.linalg.det(X) ** (-2 / 3) * (X * X).sum(axis=(1, 2)) - 3)  # noqa: E731
    P = np.empty_like(F)
    nh.neohooke_stress(F, idx, mu, P)
    dW = (W(F + eps * dF) - W(F - eps * dF)) / (2 * eps)
    assert np.allclose(dW, (P * dF).sum(axis=(1, 2)), rtol=1e-7, atol=1e-9)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    PQ = np.empty_like(F)
    nh.neohooke_stress(np.einsum("ij,mjk->mik", Q, F), idx, mu, PQ)
    assert np.allclose(PQ, np.einsum("ij,mjk->mik", Q, P), atol=1e-12)


@pytest.mark.parametrize("law", ["cnh", "svk"])
def test_stored_tangents(law):
    F = _random_F(30)
    dF = rng.standard_normal(F.shape)
    idx = np.arange(F.shape[0])
    A = np.empty((F.shape[0], 3, 3, 3, 3))

    def stress(X, P):
        B = np.empty_like(A)
        if law == "cnh":
            nh.compressible_neohooke(X, idx, 1.3, 4.0, P, B)
        else:
            nh.saint_venant_kirchhoff(X, idx, 2.0, 1.3, P, B)

    P = np.empty_like(F)
    if law == "cnh":
        nh.compressible_neohooke(F, idx, 1.3, 4.0, P, A)
    else:
        nh.saint_venant_kirchhoff(F, idx, 2.0, 1.3, P, A)
    fd = _fd(stress, F, dF)
    dP = np.empty_like(F)
    nh.stored_tangent_apply(A, idx, dF, dP, False)
    assert np.abs(fd - dP).max() < 1e-7 * np.abs(dP).max()
    # hyperelastic: the tangent is symmetric in (ij) <-> (kl)
    assert np.allclose(A, A.transpose(0, 3, 4, 1, 2), atol=1e-12 * np.abs(A).max())


def test_cofactor_derivative():
    F = _random_F(10, 0.5)
    dF = rng.standard_normal(F.shape)
    eps = 1e-6
    cof = lambda X: np.linalg.det(X)[:, None, None] * np.linalg.inv(X).transpose(0, 2, 1)  # noqa: E731
    fd = (cof(F + eps * dF) - cof(F - eps * dF)) / (2 * eps)
    from numba import njit

    @njit
    def run(F, dF, out):
        for m in range(F.shape[0]):
            nh.dcof3(F[m], dF[m], out[m])

    out = np.empty_like(F)
    run(F, dF, out)
    assert np.abs(fd - out).max() < 1e-7


def _problem(disc, mats, mixed, free):
    n = 6
    phase = np.zeros((n, n, n), np.int8)
    phase[1:4, 2:5, 1:3] = 1
    g = Grid((n,) * 3, planner="estimate")
    d = make_discretization(disc, g)
    model = MechanicsModel(mats, phase, d.nq, d.weights, 1.0, penalty=7.0)
    inc = model.inc_vox.size > 0
    pre = MechanicalPreconditioner(d, 1.0, model.ref_modulus, lam0=-2 / 3 if inc else 0.5, gamma0=7.0 if inc else 0)
    pb = CellProblem(d, model, pre, mixed=mixed)
    pb.set_control(free, np.zeros((3, 3)))
    return pb


@pytest.mark.parametrize("disc", ["fe", "fourier"])
@pytest.mark.parametrize("mixed", [True, False])
@pytest.mark.parametrize("compressible", [False, True])
def test_newton_operator_is_the_residual_derivative(disc, mixed, compressible):
    """A v equals the directional derivative of the residual R(u, p, Fbar_free); A is symmetric."""
    mats = ([Material(mu=1.0, kappa=3.0), Material(law="svk", mu=2.0, K=5.0)] if compressible
            else [Material(mu=1.0), Material(mu=3.0)])
    free = np.array([[1, 1, 0], [0, 1, 0], [0, 0, 0]], bool)
    pb = _problem(disc, mats, mixed, free)
    rng = np.random.default_rng(7)
    pb.u[...] = 0.005 * rng.standard_normal(pb.u.shape)
    pb.p[pb.inc] = 0.1 * rng.standard_normal(pb.inc.size)
    Fb = np.eye(3) + 0.05 * rng.standard_normal((3, 3))
    u0, p0 = pb.u.copy(), pb.p.copy()

    def R(x):
        u = u0 + x[pb.slices[0]].reshape(u0.shape)
        p = p0 + x[pb.slices[1]] if pb.has_p else p0
        df = np.zeros(9)
        df[pb.free_idx] = x[pb.slices[2]]
        return pb.evaluate(u, p, Fb + df.reshape(3, 3))[0]

    v = rng.standard_normal(pb.size)
    if pb.has_p:
        v[pb.slices[1]][~pb.model.incompressible_mask] = 0
    eps = 1e-6
    fd = (R(eps * v) - R(-eps * v)) / (2 * eps)
    R(0 * v)
    Av = pb.apply(v)
    assert np.abs(fd - Av).max() < 1e-6 * np.abs(Av).max()
    w = rng.standard_normal(pb.size)
    if pb.has_p:
        w[pb.slices[1]][~pb.model.incompressible_mask] = 0
    assert abs(w @ pb.apply(v) - v @ pb.apply(w)) < 1e-11 * abs(w @ pb.apply(v)) + 1e-12


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_preconditioner_inverts_the_homogeneous_reference(disc):
    """For a homogeneous incompressible phase at rest, the u-block of A is exactly the reference
    operator whose FFT inverse the preconditioner applies."""
    pb = _problem(disc, [Material(mu=1.0), Material(mu=1.0)], True, np.zeros((3, 3), bool))
    pb.evaluate(pb.u, pb.p, np.eye(3))
    x = np.zeros(pb.size)
    du = rng.standard_normal((3,) + pb.grid.shape)
    du -= du.mean(axis=(1, 2, 3), keepdims=True)
    x[pb.slices[0]] = du.ravel()
    y = pb.apply(x)
    z = pb.apply_preconditioner(y)
    zu = z[pb.slices[0]].reshape(du.shape)
    if disc == "fourier":  # Nyquist modes carry no strain: compare the rest
        uh, zh = np.fft.rfftn(du, axes=(1, 2, 3)), np.fft.rfftn(zu, axes=(1, 2, 3))
        uh[:, 3], uh[:, :, 3], uh[..., 3] = 0, 0, 0
        zh[:, 3], zh[:, :, 3], zh[..., 3] = 0, 0, 0
        du, zu = np.fft.irfftn(uh, s=du.shape[1:], axes=(1, 2, 3)), np.fft.irfftn(zh, s=du.shape[1:], axes=(1, 2, 3))
    assert np.abs(zu - du).max() < 1e-10 * np.abs(du).max()
