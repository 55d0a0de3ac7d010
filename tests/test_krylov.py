"""MINRES, CG and GMRES against dense solves."""
import numpy as np
import pytest

from fftmre.solver.krylov import _empty, _subtract_combination, cg, gmres, minres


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


def test_checked_minres_reports_the_true_residual_and_keeps_the_plain_answer():
    """check > 0: info.residual is ||b - A x||_M of the returned x, even where the recursion drifts."""
    A, D, b = _system(True, n=120)
    x0, i0 = minres(lambda v: A @ v, b, lambda r: D @ r, rtol=1e-10, maxiter=2000, check=0)
    x1, i1 = minres(lambda v: A @ v, b, lambda r: D @ r, rtol=1e-10, maxiter=2000, check=50)
    assert i1.converged and i1.iterations == i0.iterations
    assert np.allclose(x1, x0, rtol=1e-12, atol=1e-14)
    # an operator that is not quite symmetric breaks MINRES's recursive residual estimate
    rng = np.random.default_rng(5)
    E = rng.standard_normal(A.shape)
    for eps in (0.1, 1.0):
        Ab = A + eps * (E - E.T)
        xs = {}
        for check in (0, 50):
            x, info = minres(lambda v: Ab @ v, b, lambda r: D @ r, rtol=1e-10, maxiter=2000, check=check)
            r = b - Ab @ x
            xs[check] = (np.sqrt(r @ D @ r), info)
        true, info = xs[50]
        assert abs(info.residual - true) <= 1e-8 * true
        assert true <= 1.0001 * xs[0][0]  # the best iterate: never worse than the plain recursion
        assert abs(xs[0][1].residual - xs[0][0]) > 0.1 * xs[0][0]  # the plain estimate was off


def test_stalled_minres_reports_ritz_values_of_the_preconditioned_operator():
    # M^1/2 A M^1/2 has eigenvalues -0.5, 1e-6 and 198 values in [1, 50]: a MINRES cut short
    # (not converged) must report the extremes its Lanczos cycle found
    rng = np.random.default_rng(3)
    n = 200
    ev = np.concatenate([[-0.5, 1e-6], np.linspace(1.0, 50.0, n - 2)])
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    S = Q @ np.diag(ev) @ Q.T
    m = np.exp(rng.uniform(-2, 2, n))  # a diagonal SPD preconditioner M = diag(m)
    A = np.diag(1 / np.sqrt(m)) @ S @ np.diag(1 / np.sqrt(m))
    b = rng.standard_normal(n)
    x, info = minres(lambda v: A @ v, b, lambda r: m * r, rtol=1e-14, maxiter=120, check=0)
    assert not info.converged and info.ritz is not None
    lo, hi, neg = info.ritz
    assert abs(hi - 50.0) < 1e-6 * 50  # the largest eigenvalue is found to high accuracy
    assert neg == 1  # the one negative eigenvalue, and only it
    assert lo < 0.5  # below the rest of the spectrum: the near-null direction shows up
    x, info = minres(lambda v: A @ v, b, lambda r: m * r, rtol=1e-6, maxiter=5000)
    assert info.ritz is None or not info.converged


def _nonsymmetric(n=150, seed=1, rank=12, scale=30.0):
    """An SPD operator with a few nonsymmetric rows and columns, as the Newton systems under a field
    with free macroscopic components are, and an SPD preconditioner."""
    A, D, b = _system(False, n=n, seed=seed)
    rng = np.random.default_rng(seed + 1)
    E = np.zeros_like(A)
    E[:rank, :] = scale * rng.standard_normal((rank, n))
    return A + E, D, b


@pytest.mark.parametrize("n,k", [(1, 1), (37, 7), (4096, 8), (9000, 21), (20000, 64)])
def test_gmres_basis_update_matches_numpy(n, k):
    """The chunked Gram-Schmidt update equals its numpy form to round-off, for basis sizes on and
    off the 8-row unrolling and vectors on and off the chunk length."""
    rng = np.random.default_rng(n + k)
    V = _empty(k + 3, n)
    V[...] = rng.standard_normal(V.shape)
    w, h = rng.standard_normal(n), rng.standard_normal(k)
    w_ref = w - h @ V[:k]
    _subtract_combination(w, h, V)
    scale = np.abs(h) @ np.abs(V[:k]).max(axis=1) + np.abs(w_ref).max()
    assert np.abs(w - w_ref).max() <= 1e-14 * scale


@pytest.mark.parametrize("mode", ["selective", "always"])
@pytest.mark.parametrize("restart", [200, 15])
def test_gmres_solves_nonsymmetric_and_reports_the_true_residual(mode, restart):
    """Converged means ||b - A x||_M <= rtol ||b||_M for the returned x, restarted or not, whether or
    not the Gram-Schmidt pass was repeated; the answer is the dense solve's."""
    A, D, b = _nonsymmetric()
    x, info = gmres(lambda v: A @ v, b, lambda r: D @ r, rtol=1e-10, maxiter=3000, restart=restart,
                    reorthogonalize=mode)
    assert info.converged
    r = b - A @ x
    true = np.sqrt(r @ D @ r)
    assert true <= 1e-10 * info.initial * (1 + 1e-9)
    assert abs(info.residual - true) <= 1e-6 * true + 1e-300
    assert np.allclose(x, np.linalg.solve(A, b), rtol=1e-7, atol=1e-9)
    if mode == "always":
        assert info.reorthogonalizations == info.iterations


def test_selective_reorthogonalization_repeats_only_cancelled_passes():
    """A well-conditioned system: the first pass keeps most of every new vector and is never repeated,
    at the same iteration count as the repeated passes. A system whose Krylov vectors become nearly
    dependent (clustered, widely spread eigenvalues): the test repeats some passes, and GMRES still
    converges to the requested tolerance with its true residual."""
    A, D, b = _nonsymmetric(seed=4)
    its = {}
    for mode in ("selective", "always"):
        _, info = gmres(lambda v: A @ v, b, lambda r: D @ r, rtol=1e-8, maxiter=3000, restart=300,
                        reorthogonalize=mode)
        its[mode] = info
    assert its["selective"].converged and its["always"].converged
    assert abs(its["selective"].iterations - its["always"].iterations) <= 2
    # eigenvalues spread over six decades: late in the solve the new Krylov vectors lie nearly in the
    # span of the basis, the first pass cancels most of them and the test repeats it
    n = 200
    rng = np.random.default_rng(7)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    B = Q @ np.diag(np.logspace(0, 6, n)) @ Q.T
    B[0, :] += 10 * rng.standard_normal(n)
    c = rng.standard_normal(n)
    got = {}
    for mode in ("selective", "always"):
        x, info = gmres(lambda v: B @ v, c, lambda r: r.copy(), rtol=1e-9, maxiter=2000, restart=300,
                        reorthogonalize=mode)
        assert info.converged
        assert np.linalg.norm(c - B @ x) <= 1e-9 * np.linalg.norm(c) * (1 + 1e-9)
        got[mode] = info
    assert 0 < got["selective"].reorthogonalizations < got["selective"].iterations // 10
    assert got["selective"].iterations == got["always"].iterations


def test_gmres_rejects_an_unknown_reorthogonalization():
    A, D, b = _nonsymmetric(n=20)
    with pytest.raises(ValueError, match="reorthogonalize"):
        gmres(lambda v: A @ v, b, lambda r: D @ r, reorthogonalize="never")
