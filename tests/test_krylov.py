"""MINRES and CG against dense solves."""
import numpy as np

from fftmre.solver.krylov import cg, minres


def _system(indefinite, n=60, seed=0):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    ev = np.linspace(1, 1e3, n)
    if indefinite:
        ev[: n // 3] *= -1
    A = Q @ np.diag(ev) @ Q.T
    D = np.diag(1.0 / np.abs(np.diag(A)))  # SPD Jacobi preconditioner
    b = rng.standard_normal(n)
    return A, D, b


def test_minres_solves_symmetric_indefinite():
    A, D, b = _system(True)
    x, info = minres(lambda v: A @ v, b, lambda r: D @ r, rtol=1e-12, maxiter=500)
    assert info.converged
    assert np.allclose(x, np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)
    # the reported residual is the preconditioner norm of the true residual
    r = b - A @ x
    assert np.sqrt(r @ D @ r) <= 1e-11 * info.initial * 10


def test_cg_solves_spd_and_flags_negative_curvature():
    A, D, b = _system(False)
    x, info = cg(lambda v: A @ v, b, lambda r: D @ r, rtol=1e-12, maxiter=500)
    assert info.converged and np.allclose(x, np.linalg.solve(A, b), rtol=1e-8)
    A, D, b = _system(True)
    _, info = cg(lambda v: A @ v, b, lambda r: D @ r, rtol=1e-12, maxiter=500)
    assert not info.converged and "negative curvature" in info.breakdown


def test_stopping_test_guarantees_the_requested_tolerance():
    A, D, b = _system(False, seed=3)
    for rtol in (1e-2, 1e-6):
        x, info = cg(lambda v: A @ v, b, lambda r: D @ r, rtol=rtol, maxiter=500)
        r = b - A @ x
        rel = np.sqrt(r @ D @ r) / info.initial
        assert rel <= rtol * (1 + 1e-9)


def test_truncated_cg_returns_a_descent_direction_on_negative_curvature():
    """Truncated Newton: on negative curvature CG stops with the iterate so far, along which the
    quadratic model q(x) = x.Ax/2 - b.x still decreases."""
    A, D, b = _system(True)
    x, info = cg(lambda v: A @ v, b, lambda r: D @ r, rtol=1e-12, maxiter=500, truncate=True)
    assert info.negative_curvature and not info.breakdown and not info.converged
    assert np.linalg.norm(x) > 0 and b @ x > 0
    assert 0.5 * x @ A @ x - b @ x < 0.0
