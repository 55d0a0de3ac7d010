"""Matrix-free Krylov methods on flat float64 vectors.

Stopping tests use the preconditioner norm ||r||_M = sqrt(r . M r), in which a
residual is measured as the displacement (strain) a reference medium would need
to remove it: it means the same at stiffness contrast 10 and 1e8, unlike the raw
residual that stiff particles dominate.
"""
from __future__ import annotations

import inspect
import math

import numba
import numpy as np


# -- vector work: in place, one pass per update; the same elementwise arithmetic (and so the same
# rounding) as the numpy expressions they replace, without full-size temporaries. Serial: these
# loops are memory bound, one core streams nearly the full bandwidth, and a thread pool's barrier
# costs more than the loop whenever the other core is busy (measured 12 ms vs 0.8 ms per axpy of
# 1M doubles on the shared 2-core machine) --

@numba.njit(cache=True)
def _axpy(y, a, x):
    """y -= a x (in place)."""
    for i in range(y.size):
        y[i] -= a * x[i]


@numba.njit(cache=True)
def _xpay(p, a, z):
    """p = p a + z (the CG direction update)."""
    for i in range(p.size):
        p[i] = p[i] * a + z[i]


@numba.njit(cache=True)
def _lanczos_axpy_dot(y, s, a, r, z):
    """y = y s - a r, returning z . y: the first Lanczos update of A z (s = 1/beta) and its dot with z."""
    acc = 0.0
    for i in range(y.size):
        t = y[i] * s - a * r[i]
        y[i] = t
        acc += z[i] * t
    return acc


@numba.njit(cache=True)
def _minres_step(w, w1, w2, z, iz, oldeps, delta, igamma, x, phi):
    """w = (z iz - oldeps w1 - delta w2) / gamma, then x += phi w: MINRES's direction and solution
    update (v = z iz, the normalised Lanczos vector, is never stored)."""
    for i in range(w.size):
        t = ((w1[i] * -oldeps + z[i] * iz) - delta * w2[i]) * igamma
        w[i] = t
        x[i] += phi * t


# the chunk of w and pw that a GMRES update keeps in L2 while the basis rows stream past it (32 kB)
_CHUNK = 4096


@numba.njit(cache=True, inline="always")
def _subtract_rows(y, h, i, B, c0, c1):
    """y[c0:c1] -= sum_{r < 8} h[i + r] B[i + r, c0:c1], eight basis rows per pass over the chunk."""
    a0, a1, a2, a3, a4, a5, a6, a7 = h[i], h[i + 1], h[i + 2], h[i + 3], h[i + 4], h[i + 5], h[i + 6], h[i + 7]
    b0, b1, b2, b3, b4, b5, b6, b7 = B[i], B[i + 1], B[i + 2], B[i + 3], B[i + 4], B[i + 5], B[i + 6], B[i + 7]
    for t in range(c0, c1):
        y[t] -= ((a0 * b0[t] + a1 * b1[t]) + (a2 * b2[t] + a3 * b3[t])) \
            + ((a4 * b4[t] + a5 * b5[t]) + (a6 * b6[t] + a7 * b7[t]))


@numba.njit(cache=True, fastmath={"contract"})
def _subtract_combination(y, h, B):
    """y -= B[:k]^T h (k = h.size): the Gram-Schmidt update of GMRES's new vector, in one pass over
    the basis. Chunked along the vectors, eight basis rows at a time, so that y is read and written
    once per eight rows from L2 rather than once per row from memory."""
    k = h.size
    n = y.size
    for c0 in range(0, n, _CHUNK):
        c1 = min(n, c0 + _CHUNK)
        i = 0
        while i + 8 <= k:
            _subtract_rows(y, h, i, B, c0, c1)
            i += 8
        while i < k:
            a = h[i]
            v = B[i]
            for t in range(c0, c1):
                y[t] -= a * v[t]
            i += 1


def _empty(*shape):
    """An uninitialised float64 array whose rows start on 64-byte boundaries.

    FFT plans (pyFFTW) read and write the operator's blocks in place only when they are as aligned
    as the arrays they were planned on; otherwise they go through a copy.
    """
    n = shape[-1]
    npad = -(-n // 8) * 8
    rows = int(np.prod(shape[:-1], dtype=np.int64))
    buf = np.empty(rows * npad + 8)
    off = (-buf.ctypes.data % 64) // 8
    return buf[off:off + rows * npad].reshape(shape[:-1] + (npad,))[..., :n]


def _zeros(n):
    z = _empty(n)
    z[...] = 0.0
    return z


def _copy(a):
    c = _empty(a.size)
    c[...] = a
    return c


def _start(A, b, x0):
    """Initial iterate and residual b - A x0 (x0 = 0 when not given), in fresh aligned vectors."""
    n = b.size
    x = _zeros(n) if x0 is None else _copy(x0)
    r = _empty(n)
    if x0 is not None:
        A(x, r)
        np.subtract(b, r, out=r)
    else:
        r[...] = b
    return x, r


def _with_out(op):
    """op(x, out): in place when ``op`` takes an ``out`` keyword, else a copy of its result into out."""
    try:
        takes = "out" in inspect.signature(op).parameters
    except (TypeError, ValueError):  # pragma: no cover - builtins
        takes = False
    if takes:
        return lambda x, out: op(x, out=out)

    def call(x, out):
        out[...] = op(x)
        return out
    return call


class KrylovInfo:
    """What a Krylov solve did. ``ritz`` (MINRES, when it did not converge): (smallest |theta|, largest
    |theta|, number of distinct negative theta) of the Ritz values of its last Lanczos cycle, i.e. estimates
    of the extreme eigenvalues of the preconditioned operator M^1/2 A M^1/2: a stall with a tiny
    smallest |theta| is a near-singular system, not a solver fault."""
    __slots__ = ("iterations", "converged", "residual", "initial", "breakdown", "negative_curvature", "ritz",
                 "reorthogonalizations")

    def __init__(self):
        self.iterations = 0
        self.converged = False
        self.residual = math.nan
        self.initial = math.nan
        self.breakdown = ""
        self.negative_curvature = False
        self.ritz = None
        self.reorthogonalizations = 0  # GMRES: iterations whose Gram-Schmidt pass was repeated


def _ritz(alphas, betas):
    """(min |theta|, max |theta|, negatives) of the Lanczos tridiagonal (diagonal alphas, off-diagonal betas)."""
    from scipy.linalg import eigvalsh_tridiagonal
    k = len(alphas)
    if k == 0:
        return None
    d = np.asarray(alphas, float)
    e = np.asarray(betas[:k - 1], float)
    if not (np.all(np.isfinite(d)) and np.all(np.isfinite(e))):
        return None
    th = eigvalsh_tridiagonal(d, e) if k > 1 else d
    a = np.abs(th)
    # finite-precision Lanczos repeats converged Ritz values ("ghosts"): count distinct negatives
    neg = np.sort(th[th < 0])
    distinct = int(neg.size and 1 + np.count_nonzero(np.diff(neg) > 1e-6 * a.max()))
    return float(a.min()), float(a.max()), distinct


def _minres_cycle(A, b, M, rtol, maxiter, x0, check, drift):
    """One MINRES recursion from x0 (A, M already in (x, out) form). Every ``check`` iterations (and
    where the recursion claims convergence) the true residual b - A x is measured in the M-norm; the
    best iterate is kept. Returns (x, info, tracking): ``tracking`` is False when the recursion was
    abandoned because it no longer followed the true residual, and ``x`` is then the best iterate."""
    n = b.size
    info = KrylovInfo()
    x, r1 = _start(A, b, x0)
    y = M(r1, _empty(n))
    beta1 = float(r1 @ y)
    if beta1 < 0:
        info.breakdown = "preconditioner is not positive definite"
        return x, info, True
    beta1 = math.sqrt(beta1)
    info.initial = beta1
    if beta1 == 0.0:
        info.converged, info.residual = True, 0.0
        return x, info, True
    oldb, beta, dbar, epsln, phibar = 0.0, beta1, 0.0, 0.0, beta1
    cs, sn = -1.0, 0.0
    best_x, best, rt, zt = None, math.inf, None, None
    if check:
        best_x, best = _copy(x), beta1
        rt, zt = _empty(n), _empty(n)
    tracking = True
    w = _zeros(n)
    w1 = _zeros(n)
    w2 = _zeros(n)
    r2 = _copy(r1)
    z, y = y, _empty(n)  # z = M r2 = beta v: A is applied to it and v = z / beta is never formed
    alphas, betas = [], []  # the Lanczos tridiagonal, for the Ritz values of a solve that stalls
    for k in range(1, maxiter + 1):
        A(z, y)  # y = beta A v
        # y = A v - (beta / oldb) r1 and alfa = v . y in one pass, then y -= (alfa / beta) r2
        alfa = _lanczos_axpy_dot(y, 1.0 / beta, beta / oldb if k >= 2 else 0.0, r1, z) / beta
        _axpy(y, alfa / beta, r2)
        r1, r2, y = r2, y, r1  # the old r1 buffer receives M r2
        M(r2, y)
        oldb = beta
        beta2 = float(r2 @ y)
        if beta2 < 0:
            info.breakdown = "preconditioner is not positive definite"
            break
        beta = math.sqrt(beta2)
        alphas.append(alfa)
        betas.append(beta)
        oldeps = epsln
        delta = cs * dbar + sn * alfa
        gbar = sn * dbar - cs * alfa
        epsln = sn * beta
        dbar = -cs * beta
        gamma = max(math.hypot(gbar, beta), 1e-300)
        cs, sn = gbar / gamma, beta / gamma
        phi = cs * phibar
        phibar = sn * phibar
        # w_new = (v - oldeps w1 - delta w2) / gamma, rotating the three buffers in place
        w1, w2, w = w2, w, w1
        _minres_step(w, w1, w2, z, 1.0 / oldb, oldeps, delta, 1.0 / gamma, x, phi)
        z, y = y, z
        info.iterations = k
        info.residual = phibar
        if not math.isfinite(phibar):
            info.breakdown = "non-finite residual"
            break
        done = phibar <= rtol * beta1 or beta == 0.0  # beta = 0: exact invariant subspace
        if check and (done or k % check == 0):
            A(x, rt)
            np.subtract(b, rt, out=rt)
            M(rt, zt)
            true = math.sqrt(max(float(rt @ zt), 0.0))
            if true < best:
                best = true
                best_x[...] = x
            if done and true > 10.0 * max(rtol * beta1, phibar) or \
                    not done and true > drift * phibar and true > 1.5 * best:
                # rounding has decoupled the recursion from the true residual (it keeps falling
                # while b - A x grows: MINRES's gap grows like eps kappa^2): the rest is noise
                tracking = False
                x[...] = best_x
                info.residual = best
                break
        if done:
            info.converged = True
            break
    if not info.converged:
        info.ritz = _ritz(alphas, betas)
    return x, info, tracking


def minres(A, b, M, rtol=1e-6, maxiter=500, x0=None, check=50, drift=2.0):
    """Preconditioned MINRES for symmetric (indefinite) A with SPD preconditioner M.

    Stops when the M-norm of the residual falls below rtol times that of b.
    Returns (x, KrylovInfo).

    ``check`` > 0: every ``check`` iterations, and where the recursion claims convergence, the true
    residual b - A x is computed (one extra A and M product) and the best iterate kept. At stiffness
    contrast 8e7 the recursive residual of MINRES can keep falling while the true one grows past
    the right-hand side (BCC 20 %, 8^3: recursive 1e-4, true 35 x |b|; bench/STABILITY.md); the
    recursion then restarts from the best iterate (residual replacement) and ``info.residual`` is
    the true residual of the returned iterate, ``info.converged`` that of the true residual.
    ``check=0``: the plain recursion.
    """
    info = KrylovInfo()
    A, M = _with_out(A), _with_out(M)
    if not check:
        x, info, _ = _minres_cycle(A, b, M, rtol, maxiter, x0, 0, drift)
        return x, info
    n = b.size
    z = _empty(n)
    M(b, z)
    nb = math.sqrt(max(float(b @ z), 0.0))
    target = rtol * nb
    x, used, start = (None if x0 is None else _copy(x0)), 0, math.inf
    while True:
        x, ci, tracking = _cycle_to(A, b, nb, M, target, maxiter - used, x, check, drift)
        used += ci.iterations
        if math.isnan(info.initial):
            info.initial = ci.initial
        info.iterations, info.residual, info.breakdown = used, ci.residual, ci.breakdown
        info.converged = ci.converged or ci.residual <= target
        info.ritz = None if info.converged else (ci.ritz or info.ritz)
        if info.converged or tracking or ci.breakdown or used >= maxiter or not ci.residual < 0.9 * start:
            return x, info
        start = ci.residual


def _cycle_to(A, b, nb, M, target, maxiter, x, check, drift):
    """A checked MINRES cycle on b - A x to the absolute M-norm ``target`` (``nb``: the M-norm of b);
    returns (x, info, tracking) with ``info.initial`` = nb and ``info.residual`` the true residual of x."""
    n = b.size
    r = _empty(n)
    z = _empty(n)
    if x is None:
        x = _zeros(n)
        r[...] = b
        r0 = nb
    else:
        A(x, r)
        np.subtract(b, r, out=r)
        M(r, z)
        r0 = math.sqrt(max(float(r @ z), 0.0))
    if r0 <= target or r0 == 0.0:
        info = KrylovInfo()
        info.initial, info.residual, info.converged = nb, r0, True
        return x, info, True
    dx, info, tracking = _minres_cycle(A, r, M, target / r0, maxiter, None, check, drift)
    x += dx
    A(x, r)
    np.subtract(b, r, out=r)
    M(r, z)
    info.residual = math.sqrt(max(float(r @ z), 0.0))
    info.initial = nb
    info.converged = info.residual <= 10.0 * target
    return x, info, tracking


def cg(A, b, M, rtol=1e-6, maxiter=500, x0=None, truncate=False):
    """Preconditioned conjugate gradients for SPD A; stops on the M-norm of the residual.

    Returns (x, KrylovInfo). A negative curvature p.Ap <= 0 (the tangent lost definiteness,
    e.g. at a buckling point, or far from the solution) stops the iteration: with ``breakdown`` set,
    or, with ``truncate=True`` (truncated Newton, Steihaug), with ``negative_curvature`` set and the
    iterate reached so far (the first direction scaled by rho/|p.Ap| if there is none), which is
    still a descent direction for the line search.
    """
    info = KrylovInfo()
    A, M = _with_out(A), _with_out(M)
    n = b.size
    x, r = _start(A, b, x0)
    z = M(r, _empty(n))
    rho = float(r @ z)
    if rho < 0:
        info.breakdown = "preconditioner is not positive definite"
        return x, info
    info.initial = math.sqrt(rho)
    target = rtol * info.initial
    if rho == 0.0:
        info.converged, info.residual = True, 0.0
        return x, info
    p = _copy(z)
    q = _empty(n)
    for k in range(1, maxiter + 1):
        A(p, q)
        pq = float(p @ q)
        if not pq > 0.0:
            if truncate and pq <= 0.0:
                info.negative_curvature = True
                if k == 1:
                    x += (rho / max(abs(pq), 1e-300 * rho)) * p
                break
            info.breakdown = "negative curvature of the tangent (loss of stability)" if pq <= 0 else \
                "non-finite operator"
            break
        alpha = rho / pq
        _axpy(x, -alpha, p)
        _axpy(r, alpha, q)
        M(r, z)
        rho_new = float(r @ z)
        info.iterations = k
        info.residual = math.sqrt(max(rho_new, 0.0))
        if not math.isfinite(rho_new):
            info.breakdown = "non-finite residual"
            break
        if info.residual <= target:
            info.converged = True
            break
        _xpay(p, rho_new / rho, z)
        rho = rho_new
    return x, info


# GMRES repeats its Gram-Schmidt pass when the pass left less than this share of the new vector's
# M-norm squared, i.e. when the new vector's norm fell tenfold (the Daniel-Gragg-Kaufman-Stewart test
# with eta = 0.1; "twice is enough" takes 1/sqrt(2)). On fftmre's coupled Newton systems the first
# pass leaves 1.5-80 % (median 31 %) of it, so 1/sqrt(2) repeats nearly every pass, and skipping
# them gave the same iterations and answers (bench/studies/GMRES_COST.md). The loss of orthogonality
# this admits can only slow GMRES down, not fool it: a cycle ends on the true residual, not on the
# Hessenberg estimate.
REORTH = 0.01


def gmres(A, b, M, rtol=1e-6, maxiter=500, x0=None, restart=40, reorthogonalize="selective"):
    """Right-preconditioned restarted GMRES minimizing the M-norm of the residual.

    For the nonsymmetric Newton systems (macroscopic rows of magnetic problems). The Arnoldi basis
    is M-orthonormal, v_i . M v_j = delta_ij, so that the residual norm is ||r||_M exactly, the same
    stopping measure as the symmetric solvers. Only the v_i are stored (one vector per iteration):
    A is applied to z_j = M v_j, which comes out of the M application that measures the new vector's
    norm, and the solution update is x += M (V^T y), one more M per cycle. An iteration thus costs
    one A, two M and two passes over the basis (the inner products <v_i, w>_M = v_i . M w and the
    update) where keeping Z = M V beside V cost one M and three passes and twice the memory; M is
    linear and cheap beside the basis passes at the long restarts these systems need.

    Classical Gram-Schmidt, repeated where the pass cancelled more than 1 - REORTH of the new
    vector's squared M-norm (``reorthogonalize="selective"``) or always (``"always"``). A cycle that
    ends by the Hessenberg estimate (converged, or out of iterations) is judged on the true residual
    b - A x at the head of the next one. Requires M linear and symmetric positive definite.
    """
    if reorthogonalize not in ("selective", "always"):
        raise ValueError(f"reorthogonalize must be 'selective' or 'always', got {reorthogonalize!r}")
    always = reorthogonalize == "always"
    n = b.size
    info = KrylovInfo()
    A, M = _with_out(A), _with_out(M)
    x = _zeros(n) if x0 is None else _copy(x0)
    m = max(1, int(restart))
    V = _empty(m + 1, n)
    w = _empty(n)
    pw = _empty(n)
    z = _empty(n)  # z_j = M v_j, the vector A is applied to next
    b_norm = None
    while True:
        if x0 is not None or info.iterations:
            A(x, w)
            np.subtract(b, w, out=w)
        else:
            w[...] = b
        M(w, pw)
        beta = float(w @ pw)
        if beta < 0:
            info.breakdown = "preconditioner is not positive definite"
            return x, info
        beta = math.sqrt(beta)
        if b_norm is None:
            b_norm = beta
            info.initial = beta
        info.residual = beta
        if beta <= rtol * b_norm or beta == 0.0:
            info.converged = True
            return x, info
        if info.iterations >= maxiter:
            return x, info
        np.divide(w, beta, out=V[0])
        np.divide(pw, beta, out=z)
        H = np.zeros((m + 1, m))
        cs = np.zeros(m)
        sn = np.zeros(m)
        g = np.zeros(m + 1)
        g[0] = beta
        k = 0
        for j in range(m):
            A(z, w)
            M(w, pw)
            hn0 = float(w @ pw)
            for sweep in range(2):
                h = V[: j + 1] @ pw  # <v_i, w>_M
                _subtract_combination(w, h, V)
                M(w, pw)
                hn = float(w @ pw)
                H[: j + 1, j] += h
                if not always and hn >= REORTH * hn0:
                    break
                hn0 = hn
            info.iterations += 1
            info.reorthogonalizations += sweep
            hn = math.sqrt(hn) if hn > 0 else 0.0
            H[j + 1, j] = hn
            for i in range(j):  # apply the previous rotations to the new column
                t = cs[i] * H[i, j] + sn[i] * H[i + 1, j]
                H[i + 1, j] = -sn[i] * H[i, j] + cs[i] * H[i + 1, j]
                H[i, j] = t
            d = math.hypot(H[j, j], H[j + 1, j])
            if d == 0.0:
                info.breakdown = "GMRES breakdown (zero Hessenberg column)"
                break
            cs[j], sn[j] = H[j, j] / d, H[j + 1, j] / d
            H[j, j], H[j + 1, j] = d, 0.0
            g[j + 1] = -sn[j] * g[j]
            g[j] = cs[j] * g[j]
            k = j + 1
            info.residual = abs(g[j + 1])
            if info.residual <= rtol * b_norm or info.iterations >= maxiter or hn == 0.0:
                break
            np.divide(w, hn, out=V[j + 1])
            np.divide(pw, hn, out=z)
        if k:
            y = np.linalg.solve(np.triu(H[:k, :k]), g[:k])
            w[...] = 0.0
            _subtract_combination(w, -y, V)  # w = V^T y
            M(w, pw)
            x += pw
        if info.breakdown:
            return x, info
        # converged or out of iterations by the Hessenberg estimate: the loop's head decides on the
        # true residual (one more A and M per cycle), which a basis that lost M-orthogonality can
        # make differ from the estimate
