"""Matrix-free Krylov methods on flat float64 vectors.

Stopping tests use the preconditioner norm ||r||_M = sqrt(r . M r), in which a
residual is measured as the displacement (strain) a reference medium would need
to remove it: it means the same at stiffness contrast 10 and 1e8, unlike the raw
residual that stiff particles dominate.
"""
from __future__ import annotations

import math

import numpy as np


class KrylovInfo:
    __slots__ = ("iterations", "converged", "residual", "initial", "breakdown", "negative_curvature")

    def __init__(self):
        self.iterations = 0
        self.converged = False
        self.residual = math.nan
        self.initial = math.nan
        self.breakdown = ""
        self.negative_curvature = False


def minres(A, b, M, rtol=1e-6, maxiter=500, x0=None):
    """Preconditioned MINRES for symmetric (indefinite) A with SPD preconditioner M.

    Stops when the M-norm of the residual falls below rtol times that of b.
    Returns (x, KrylovInfo).
    """
    n = b.size
    info = KrylovInfo()
    x = np.zeros(n) if x0 is None else x0.copy()
    r1 = b - A(x) if x0 is not None else b.copy()
    y = M(r1)
    beta1 = float(r1 @ y)
    if beta1 < 0:
        info.breakdown = "preconditioner is not positive definite"
        return x, info
    beta1 = math.sqrt(beta1)
    info.initial = beta1
    if beta1 == 0.0:
        info.converged, info.residual = True, 0.0
        return x, info
    oldb, beta, dbar, epsln, phibar = 0.0, beta1, 0.0, 0.0, beta1
    cs, sn = -1.0, 0.0
    w = np.zeros(n)
    w1 = np.zeros(n)
    w2 = np.zeros(n)
    r2 = r1.copy()
    v = np.empty(n)
    for k in range(1, maxiter + 1):
        np.multiply(y, 1.0 / beta, out=v)
        y = A(v)
        if k >= 2:
            y -= (beta / oldb) * r1
        alfa = float(v @ y)
        y -= (alfa / beta) * r2
        r1, r2 = r2, y
        y = M(r2)
        oldb = beta
        beta2 = float(r2 @ y)
        if beta2 < 0:
            info.breakdown = "preconditioner is not positive definite"
            break
        beta = math.sqrt(beta2)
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
        np.multiply(w1, -oldeps, out=w)
        w += v
        w -= delta * w2
        w *= 1.0 / gamma
        x += phi * w
        info.iterations = k
        info.residual = phibar
        if not math.isfinite(phibar):
            info.breakdown = "non-finite residual"
            break
        if phibar <= rtol * beta1:
            info.converged = True
            break
        if beta == 0.0:  # exact invariant subspace: x is the solution
            info.converged = True
            break
    return x, info


def cg(A, b, M, rtol=1e-6, maxiter=500, x0=None, truncate=False):
    """Preconditioned conjugate gradients for SPD A; stops on the M-norm of the residual.

    Returns (x, KrylovInfo). A negative curvature p.Ap <= 0 (the tangent lost definiteness,
    e.g. at a buckling point, or far from the solution) stops the iteration: with ``breakdown`` set,
    or, with ``truncate=True`` (truncated Newton, Steihaug), with ``negative_curvature`` set and the
    iterate reached so far (the first direction scaled by rho/|p.Ap| if there is none), which is
    still a descent direction for the line search.
    """
    info = KrylovInfo()
    x = np.zeros(b.size) if x0 is None else x0.copy()
    r = b - A(x) if x0 is not None else b.copy()
    z = M(r)
    rho = float(r @ z)
    if rho < 0:
        info.breakdown = "preconditioner is not positive definite"
        return x, info
    info.initial = math.sqrt(rho)
    target = rtol * info.initial
    if rho == 0.0:
        info.converged, info.residual = True, 0.0
        return x, info
    p = z.copy()
    for k in range(1, maxiter + 1):
        q = A(p)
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
        x += alpha * p
        r -= alpha * q
        z = M(r)
        rho_new = float(r @ z)
        info.iterations = k
        info.residual = math.sqrt(max(rho_new, 0.0))
        if not math.isfinite(rho_new):
            info.breakdown = "non-finite residual"
            break
        if info.residual <= target:
            info.converged = True
            break
        p *= rho_new / rho
        p += z
        rho = rho_new
    return x, info


def gmres(A, b, M, rtol=1e-6, maxiter=500, x0=None, restart=40):
    """Right-preconditioned restarted GMRES minimizing the M-norm of the residual.

    For the nonsymmetric Newton systems (macroscopic rows of magnetic problems). The Arnoldi basis
    is M-orthonormal: v_i . M v_j = delta_ij, with z_i = M v_i kept beside v_i so that every
    iteration costs one A and one M, like MINRES; the residual norm is then ||r||_M exactly, the
    same stopping measure as the symmetric solvers. Classical Gram-Schmidt with one
    re-orthogonalization (BLAS-2 on the stored basis).
    """
    n = b.size
    info = KrylovInfo()
    x = np.zeros(n) if x0 is None else x0.copy()
    m = max(1, int(restart))
    V = np.empty((m + 1, n))
    Z = np.empty((m + 1, n))
    b_norm = None
    while True:
        r = b - A(x) if (x0 is not None or info.iterations) else b.copy()
        z = M(r)
        beta = float(r @ z)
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
        V[0] = r / beta
        Z[0] = z / beta
        H = np.zeros((m + 1, m))
        cs = np.zeros(m)
        sn = np.zeros(m)
        g = np.zeros(m + 1)
        g[0] = beta
        k = 0
        for j in range(m):
            w = A(Z[j])
            pw = M(w)
            for _ in range(2):  # CGS2
                h = Z[: j + 1] @ w
                w -= h @ V[: j + 1]
                pw -= h @ Z[: j + 1]
                H[: j + 1, j] += h
            hn = float(w @ pw)
            info.iterations += 1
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
            V[j + 1] = w / hn
            Z[j + 1] = pw / hn
        if k:
            y = np.linalg.solve(np.triu(H[:k, :k]), g[:k])
            x += y @ Z[:k]
        if info.breakdown:
            return x, info
        if info.residual <= rtol * b_norm:
            info.converged = True
            return x, info
        if info.iterations >= maxiter:
            return x, info
