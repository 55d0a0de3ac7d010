"""Maxwell branch of the matrix: implicit update of ``Fv`` and its consistent tangent.

Branch energy ``mu_v/2 (tr(Fe Fe^T) - 3)`` with ``F = Fe Fv``; its stress and flow rule
(docs/physics.md section 3, paper eqs. 21-22 and 33)::

    P_v     = mu_v Fe Fv^-T = mu_v F Cv^-1
    sigma_v = J^-1 mu_v Fe Fe^T,   D_v = dev(sigma_v) / (sqrt(2) tau_v)
    dFv/dt  = L_v Fv,              L_v = Fe^-1 D_v Fe

Because ``Fe^-1 (Fe Fe^T) Fe = Fe^T Fe``, the flow generator is simply

    L_v = c dev(Ce),   Ce = Fe^T Fe,   c = mu_v / (sqrt(2) tau_v J),

a symmetric traceless tensor.  Every formula below is written in terms of ``Ce``;
``k = c dt`` is the dimensionless step size of the branch.

Two implicit updates over a step, both solved per point by Newton's method with
the analytic Jacobian of the residual:

* ``BACKWARD_EULER`` (0, the paper's eq. 33)::

      R = Fv - Fv_old - k dev(Ce) Fv = 0          (9 unknowns Fv, 9x9 Jacobian)

  ``det Fv`` drifts by O(k^2) per step (the update is not isochoric).  For
  ``k |dev Ce| >> 1`` this residual cancels O(k) terms, so ``Fv`` carries an error of
  ~ eps k (finite-difference checks of the tangent lose digits beyond k ~ 1e3).

* ``EXPONENTIAL`` (1)::

      Fv = exp(X) Fv_old,   R = X - k dev(Ce(Fv)) = 0

  solved for the six components of the symmetric traceless ``X = dt L_v`` (at t+dt;
  6x6 Jacobian), so ``det Fv = det Fv_old`` holds by construction, to round-off, and
  the residual stays well scaled for any ``k``.  The exponential of a symmetric
  matrix and its Frechet derivative are taken spectrally (cyclic Jacobi
  eigen-decomposition, Daleckii-Krein divided differences ``(e^a - e^b)/(a - b)``
  evaluated with ``expm1``): no truncation, no scaling and squaring, an error of
  about |X| ulps, the conditioning of exp itself (measured against 40-digit
  arithmetic: 2e-16 at |X|_2 = 4 and 1.2e-14 at |X|_2 = 32, where scipy.linalg.expm
  gives 1.2e-13 and 4.6e-12).  The eigenvalues are shifted to exact zero mean, so
  ``det exp(X) = 1``.

Both return the consistent tangent ``dP_v/dF``, including ``dFv/dF`` from the
implicit function theorem on the converged residual.

Conventions: point-major arrays, ``F[m, i, j] = dx_i/dX_j``,
``dPdF[m, i, j, k, l] = dP_ij/dF_kl``.

Convergence: ``|R| <= RTOL * S`` (Frobenius), where ``S`` is the size of the terms
summed in ``R`` (``|Fv| + |Fv_old| + k |Ce| |Fv|``, resp. ``|X| + k |Ce|``), so the test
stays meaningful, and reachable in floating point, for any ``k``; one more Newton
step is taken unless ``|R|`` is already at round-off.  Newton starts from the
update linearized in the elastic strain, is damped by backtracking on ``|R|`` and
bounded in iterations; should it fail (backward Euler with huge ``k`` and large
strains), the update is reached by continuation in ``k`` from the frozen branch
(factors of 4, each stage started from the previous one).

Flags: ``CONVERGED`` (0), ``NOT_CONVERGED`` (1, iteration limit), ``BREAKDOWN`` (2,
non-finite values, singular Jacobian, ``det F <= 0`` or failed line search).  On a
non-zero flag the outputs hold the frozen-branch response (``Fv = Fv_old``, its
elastic stress and tangent), finite whenever the inputs are, so the caller can
cut the step back.
"""

import math

import numba
import numpy as np

BACKWARD_EULER = 0
EXPONENTIAL = 1
METHODS = {"backward_euler": BACKWARD_EULER, "exponential": EXPONENTIAL}

CONVERGED = 0
NOT_CONVERGED = 1
BREAKDOWN = 2

RTOL = 1e-13
# A residual this small needs no polishing step (a few ulps of the term scale).
FLOOR = 1e-15
# Continuation stages only need to bring the iterate into the next stage's basin.
STAGE_RTOL = 1e-8
MAX_NEWTON = 40
MAX_LINE_SEARCH = 30
MAX_STAGES = 60
STAGE_FACTOR = 4.0
# Newton from Fv_old is reliable while the step changes Fv by O(1) at most.
STAGE_THRESHOLD = 1.0

SQRT2 = math.sqrt(2.0)

# slots of the 3x3 scratch stack
_FINV, _FVI, _G, _FE, _CE, _CF, _CG, _E, _Q, _PHI, _H, _T1, _T2, _DE, _FVT, _X = range(16)
_N33 = 16


def method_code(method):
    """Integer code of an update method given by name or code."""
    if isinstance(method, str):
        try:
            return METHODS[method]
        except KeyError:
            raise ValueError(f"unknown viscous update {method!r}; choose from {sorted(METHODS)}") from None
    code = int(method)
    if code not in METHODS.values():
        raise ValueError(f"unknown viscous update code {method!r}")
    return code


# ---------------------------------------------------------------- 3x3 algebra


@numba.njit(cache=True)
def _inv3(A, out):
    """out = A^-1 (adjugate over determinant); returns det A, NaNs in out if det A = 0."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    if det == 0.0 or not math.isfinite(det):
        out[:, :] = np.nan
        return det
    r = 1.0 / det
    out[0, 0] = c00 * r
    out[1, 0] = c01 * r
    out[2, 0] = c02 * r
    out[0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) * r
    out[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) * r
    out[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) * r
    out[0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) * r
    out[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) * r
    out[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) * r
    return det


@numba.njit(cache=True)
def _mm(A, B, out):
    """out = A B."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@numba.njit(cache=True)
def _mtm(A, B, out):
    """out = A^T B."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]


@numba.njit(cache=True)
def _norm(A):
    """Frobenius norm of a 3x3 array."""
    s = 0.0
    for i in range(3):
        for j in range(3):
            s += A[i, j] * A[i, j]
    return math.sqrt(s)


@numba.njit(cache=True)
def _sym_eig3(A, w, Q, a):
    """A = Q diag(w) Q^T for symmetric A by cyclic Jacobi rotations (a: scratch)."""
    a[:, :] = A
    Q[:, :] = 0.0
    for i in range(3):
        Q[i, i] = 1.0
    scale = _norm(A)
    for sweep in range(50):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        if off <= (1e-18 * scale) ** 2:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for r in range(3):
                    arp = a[r, p]
                    arq = a[r, q]
                    a[r, p] = c * arp - s * arq
                    a[r, q] = s * arp + c * arq
                for r in range(3):
                    apr = a[p, r]
                    aqr = a[q, r]
                    a[p, r] = c * apr - s * aqr
                    a[q, r] = s * apr + c * aqr
                for r in range(3):
                    qrp = Q[r, p]
                    qrq = Q[r, q]
                    Q[r, p] = c * qrp - s * qrq
                    Q[r, q] = s * qrp + c * qrq
    for i in range(3):
        w[i] = a[i, i]


@numba.njit(cache=True)
def _expm_sym(X, E, Q, Phi, w, a):
    """E = exp(X) for symmetric traceless X; Phi[p, q] = (e^wp - e^wq)/(wp - wq) in the eigenbasis Q.

    The eigenvalues are shifted to zero mean so that det E = exp(0) exactly."""
    _sym_eig3(X, w, Q, a)
    mean = (w[0] + w[1] + w[2]) / 3.0
    for i in range(3):
        w[i] -= mean
    for p in range(3):
        for q in range(3):
            if p == q:
                Phi[p, q] = math.exp(w[p])
            else:
                lo = min(w[p], w[q])
                d = abs(w[p] - w[q])
                Phi[p, q] = math.exp(lo) * (math.expm1(d) / d if d > 0.0 else 1.0)
    for i in range(3):
        for j in range(3):
            s = 0.0
            for p in range(3):
                s += Q[i, p] * Phi[p, p] * Q[j, p]
            E[i, j] = s


@numba.njit(cache=True)
def _expm_dir(Q, Phi, H, t1, t2, out):
    """Frechet derivative of exp at X = Q diag Q^T in direction H: Q (Phi o (Q^T H Q)) Q^T."""
    _mtm(Q, H, t1)
    _mm(t1, Q, t2)
    for p in range(3):
        for q in range(3):
            t2[p, q] *= Phi[p, q]
    _mm(Q, t2, t1)
    for i in range(3):
        for j in range(3):
            out[i, j] = t1[i, 0] * Q[j, 0] + t1[i, 1] * Q[j, 1] + t1[i, 2] * Q[j, 2]


# ------------------------------------------------------- small dense solves


@numba.njit(cache=True)
def _lu_factor(A, piv):
    """In-place LU with partial pivoting of a small square array; False if singular."""
    n = A.shape[0]
    for c in range(n):
        p = c
        big = abs(A[c, c])
        for r in range(c + 1, n):
            if abs(A[r, c]) > big:
                big = abs(A[r, c])
                p = r
        piv[c] = p
        if big == 0.0 or not math.isfinite(big):
            return False
        if p != c:
            for j in range(n):
                tmp = A[c, j]
                A[c, j] = A[p, j]
                A[p, j] = tmp
        inv = 1.0 / A[c, c]
        for r in range(c + 1, n):
            f = A[r, c] * inv
            A[r, c] = f
            if f != 0.0:
                for j in range(c + 1, n):
                    A[r, j] -= f * A[c, j]
    return True


@numba.njit(cache=True)
def _lu_solve(LU, piv, b):
    """Solve in place for one right-hand side (b: vector) after _lu_factor."""
    n = LU.shape[0]
    for c in range(n):
        p = piv[c]
        if p != c:
            tmp = b[c]
            b[c] = b[p]
            b[p] = tmp
    for r in range(n):
        s = b[r]
        for j in range(r):
            s -= LU[r, j] * b[j]
        b[r] = s
    for r in range(n - 1, -1, -1):
        s = b[r]
        for j in range(r + 1, n):
            s -= LU[r, j] * b[j]
        b[r] = s / LU[r, r]


@numba.njit(cache=True)
def _lu_solve_cols(LU, piv, B, col):
    """Solve in place for every column of B (col: scratch vector)."""
    n = LU.shape[0]
    for j in range(B.shape[1]):
        for i in range(n):
            col[i] = B[i, j]
        _lu_solve(LU, piv, col)
        for i in range(n):
            B[i, j] = col[i]


# --------------------------------------------------------- branch physics

# symmetric 3x3 <-> 6-vector (unknowns of the exponential update)
_SYM_I = (0, 1, 2, 0, 0, 1)
_SYM_J = (0, 1, 2, 1, 2, 2)


def viscous_workspace():
    """Scratch arrays for :func:`viscous_point` (allocate once, reuse for every point)."""
    return _workspace()


@numba.njit(cache=True)
def _workspace():
    s33 = np.empty((_N33, 3, 3))
    m99 = np.empty((4, 9, 9))
    v9 = np.empty((4, 9))
    piv = np.empty(9, dtype=np.int64)
    v3 = np.empty(3)
    return s33, m99, v9, piv, v3


@numba.njit(cache=True)
def _sym_from6(u, X):
    """X = symmetric matrix with components u = (X00, X11, X22, X01, X02, X12)."""
    for p in range(6):
        X[_SYM_I[p], _SYM_J[p]] = u[p]
        X[_SYM_J[p], _SYM_I[p]] = u[p]


@numba.njit(cache=True)
def _branch_stress(F, Fv, mu_v, s33, P):
    """P_v = mu_v F Fv^-1 Fv^-T (also leaves Fv^-1, Fv^-T, Fe in the scratch stack)."""
    Fvi = s33[_FVI]
    G = s33[_G]
    Fe = s33[_FE]
    _inv3(Fv, Fvi)
    for i in range(3):
        for j in range(3):
            G[i, j] = Fvi[j, i]
    _mm(F, Fvi, Fe)
    for i in range(3):
        for j in range(3):
            P[i, j] = mu_v * (Fe[i, 0] * G[0, j] + Fe[i, 1] * G[1, j] + Fe[i, 2] * G[2, j])


@numba.njit(cache=True)
def _frozen(F, Fvo, mu_v, Fv, P, T, s33):
    """Branch response with Fv held at Fv_old: dP_ij/dF_kl = mu_v delta_ik Cv^-1_lj."""
    Fv[:, :] = Fvo
    _branch_stress(F, Fv, mu_v, s33, P)
    Fvi = s33[_FVI]
    T[:, :, :, :] = 0.0
    for i in range(3):
        for j in range(3):
            for l in range(3):
                T[i, j, i, l] = mu_v * (Fvi[l, 0] * Fvi[j, 0] + Fvi[l, 1] * Fvi[j, 1] + Fvi[l, 2] * Fvi[j, 2])


@numba.njit(cache=True)
def _state(F, u, Fvo, kv, method, Fv, s33, R, w):
    """Fv, kinematics and residual R from the unknowns u; returns (|R|, term scale S).

    Backward Euler, u = Fv (9):        R = Fv - Fv_old - k dev(Ce) Fv,    S = |Fv| + |Fv_old| + k|Ce||Fv|
    exponential, u = sym(X) (6):       R = X - k dev(Ce),  Fv = exp(X) Fv_old,   S = |X| + k|Ce|"""
    Fvi = s33[_FVI]
    G = s33[_G]
    Fe = s33[_FE]
    Ce = s33[_CE]
    CF = s33[_CF]
    if method == EXPONENTIAL:
        X = s33[_X]
        _sym_from6(u, X)
        _expm_sym(X, s33[_E], s33[_Q], s33[_PHI], w, s33[_T1])
        _mm(s33[_E], Fvo, Fv)
    else:
        for i in range(3):
            for j in range(3):
                Fv[i, j] = u[3 * i + j]
    if _inv3(Fv, Fvi) == 0.0:
        return np.inf, 1.0
    for i in range(3):
        for j in range(3):
            G[i, j] = Fvi[j, i]
    _mm(F, Fvi, Fe)
    _mtm(Fe, Fe, Ce)
    trc = Ce[0, 0] + Ce[1, 1] + Ce[2, 2]
    rn = 0.0
    if method == EXPONENTIAL:
        for p in range(6):
            i = _SYM_I[p]
            j = _SYM_J[p]
            d = Ce[i, j] - (trc / 3.0 if i == j else 0.0)
            R[p] = u[p] - kv * d
            rn += R[p] * R[p]
        scale = _norm(s33[_X]) + kv * _norm(Ce)
    else:
        _mm(Ce, Fv, CF)
        for i in range(3):
            for j in range(3):
                r = Fv[i, j] - Fvo[i, j] - kv * (CF[i, j] - trc / 3.0 * Fv[i, j])
                R[3 * i + j] = r
                rn += r * r
        nfv = _norm(Fv)
        scale = nfv + _norm(Fvo) + kv * _norm(Ce) * nfv
    rn = math.sqrt(rn)
    if not math.isfinite(rn) or not math.isfinite(scale):
        return np.inf, 1.0
    return rn, scale


@numba.njit(cache=True)
def _jacobian(Fv, Fvo, kv, method, s33, jac):
    """dR/du at the state left by _state (9x9 for backward Euler, 6x6 block for exponential).

    Backward Euler, G = Fv^-T: dR_ij/dFv_kl = delta_ik delta_jl (1 + k tr Ce/3)
                                             + k (G_il (Ce Fv)_kj - 2/3 (Ce G)_kl Fv_ij)."""
    Ce = s33[_CE]
    if method == EXPONENTIAL:
        # In the eigenbasis Q of X, with Fv_old Fv^-1 = exp(-X):
        #   dCe = -(Y + Y^T),  Y = Ce dE exp(-X) = (Ce Q) M Q^T,
        #   M_pr = Phi_pr (Q^T H Q)_pr / Phi_rr   (Phi_rr = e^(w_r)),
        # which for a basis direction H needs no 3x3 product but the last two.
        Q = s33[_Q]
        Phi = s33[_PHI]
        CeQ = s33[_H]
        M = s33[_DE]
        t = s33[_FVT]
        dCe = s33[_CG]
        _mm(Ce, Q, CeQ)
        for q in range(6):
            a = _SYM_I[q]
            b = _SYM_J[q]
            for p in range(3):
                for r in range(3):
                    h = Q[a, p] * Q[b, r]
                    if a != b:
                        h += Q[b, p] * Q[a, r]
                    M[p, r] = Phi[p, r] * h / Phi[r, r]
            _mm(CeQ, M, t)
            for i in range(3):
                for j in range(i, 3):
                    yij = t[i, 0] * Q[j, 0] + t[i, 1] * Q[j, 1] + t[i, 2] * Q[j, 2]
                    yji = t[j, 0] * Q[i, 0] + t[j, 1] * Q[i, 1] + t[j, 2] * Q[i, 2]
                    dCe[i, j] = -(yij + yji)
                    dCe[j, i] = dCe[i, j]
            tr = (dCe[0, 0] + dCe[1, 1] + dCe[2, 2]) / 3.0
            for p in range(6):
                i = _SYM_I[p]
                j = _SYM_J[p]
                v = -kv * (dCe[i, j] - (tr if i == j else 0.0))
                if p == q:
                    v += 1.0
                jac[p, q] = v
    else:
        G = s33[_G]
        CF = s33[_CF]
        CG = s33[_CG]
        _mm(Ce, G, CG)
        trc = Ce[0, 0] + Ce[1, 1] + Ce[2, 2]
        diag = 1.0 + kv * trc / 3.0
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    for l in range(3):
                        v = kv * (G[i, l] * CF[k, j] - 2.0 / 3.0 * CG[k, l] * Fv[i, j])
                        if i == k and j == l:
                            v += diag
                        jac[3 * i + j, 3 * k + l] = v


@numba.njit(cache=True)
def _jac_f(F, Fv, kv, method, s33, out):
    """out[:, 3k+l] = dR/dF_kl at fixed unknowns; k = c dt carries 1/J, so dk/dF = -k F^-T.

    At fixed Fv: dCe_cd/dF_kl = G_cl Fe_kd + Fe_kc G_dl."""
    Finv = s33[_FINV]
    G = s33[_G]
    Fe = s33[_FE]
    Ce = s33[_CE]
    trc = Ce[0, 0] + Ce[1, 1] + Ce[2, 2]
    if method == EXPONENTIAL:
        for k in range(3):
            for l in range(3):
                for p in range(6):
                    c = _SYM_I[p]
                    d = _SYM_J[p]
                    v = Finv[l, k] * Ce[c, d] - G[c, l] * Fe[k, d] - Fe[k, c] * G[d, l]
                    if c == d:
                        # dev of the bracket: the trace of dCe/dF_kl is 2 (Fe G)_kl
                        fg = Fe[k, 0] * G[0, l] + Fe[k, 1] * G[1, l] + Fe[k, 2] * G[2, l]
                        v += -Finv[l, k] * trc / 3.0 + 2.0 * fg / 3.0
                    out[p, 3 * k + l] = kv * v
    else:
        CF = s33[_CF]
        FeG = s33[_CG]
        _mm(Fe, G, FeG)
        for i in range(3):
            for j in range(3):
                nij = CF[i, j] - trc / 3.0 * Fv[i, j]
                for k in range(3):
                    for l in range(3):
                        v = Finv[l, k] * nij - G[i, l] * F[k, j] + 2.0 / 3.0 * FeG[k, l] * Fv[i, j]
                        if j == l:
                            v -= Fe[k, i]
                        out[3 * i + j, 3 * k + l] = kv * v


@numba.njit(cache=True)
def _newton(F, Fvo, kv, method, rtol, u, Fv, s33, m99, v9, piv, v3):
    """Damped Newton on R(u) = 0 from the u given; leaves dR/du (m99[0]) at the solution."""
    n = 6 if method == EXPONENTIAL else 9
    jac = m99[0][:n, :n]
    lu = m99[1][:n, :n]
    R = v9[0][:n]
    step = v9[1][:n]
    ut = v9[3][:n]
    rn, scale = _state(F, u, Fvo, kv, method, Fv, s33, R, v3)
    if not math.isfinite(rn):
        return BREAKDOWN
    polished = False
    for it in range(MAX_NEWTON):
        _jacobian(Fv, Fvo, kv, method, s33, jac)
        converged = rn <= rtol * scale
        if converged and (polished or rn <= FLOOR * scale):
            return CONVERGED
        lu[:, :] = jac
        if not _lu_factor(lu, piv):
            return CONVERGED if converged else BREAKDOWN
        for a in range(n):
            step[a] = -R[a]
        _lu_solve(lu, piv, step)
        if converged:
            # One undamped step more: S contains k|Ce|, so for large k a residual below
            # rtol*S still leaves an error ~|R| along the directions in which the
            # Jacobian is O(1) (rotations and scaling of a relaxed Fe).
            polished = True
            for a in range(n):
                ut[a] = u[a] + step[a]
            rt, st = _state(F, ut, Fvo, kv, method, Fv, s33, R, v3)
            if math.isfinite(rt) and rt <= rtol * st:
                u[:n] = ut
                rn = rt
                scale = st
            else:
                rn, scale = _state(F, u, Fvo, kv, method, Fv, s33, R, v3)
            continue
        alpha = 1.0
        accepted = False
        rt = rn
        st = scale
        for ls in range(MAX_LINE_SEARCH):
            for a in range(n):
                ut[a] = u[a] + alpha * step[a]
            rt, st = _state(F, ut, Fvo, kv, method, Fv, s33, R, v3)
            if math.isfinite(rt) and (rt <= (1.0 - 1e-4 * alpha) * rn or rt <= rtol * st):
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            return BREAKDOWN
        u[:n] = ut
        rn = rt
        scale = st
    _jacobian(Fv, Fvo, kv, method, s33, jac)
    return CONVERGED if rn <= rtol * scale else NOT_CONVERGED


@numba.njit(cache=True)
def viscous_point(F, Fvo, mu_v, tau_v, dt, method, Fv, P, T, ws):
    """One point: Fv at t+dt from F (t+dt) and Fv_old, P_v = mu_v F Cv^-1 and dP_v/dF; returns a flag.

    F, Fvo, Fv, P: (3, 3); T: (3, 3, 3, 3); ws from viscous_workspace()."""
    s33, m99, v9, piv, v3 = ws
    J = _inv3(F, s33[_FINV])
    if not (J > 0.0 and math.isfinite(J)):
        _frozen(F, Fvo, mu_v, Fv, P, T, s33)
        return BREAKDOWN
    kv = dt * mu_v / (SQRT2 * tau_v * J)
    if kv == 0.0:
        _frozen(F, Fvo, mu_v, Fv, P, T, s33)
        return CONVERGED
    if not math.isfinite(kv):
        _frozen(F, Fvo, mu_v, Fv, P, T, s33)
        return BREAKDOWN

    # dev Ce of the frozen branch (Fv = Fv_old)
    u = v9[2]
    for i in range(3):
        for j in range(3):
            u[3 * i + j] = Fvo[i, j]
    _state(F, u, Fvo, 0.0, BACKWARD_EULER, Fv, s33, v9[0], v3)
    X = s33[_X]
    Ce = s33[_CE]
    trc = Ce[0, 0] + Ce[1, 1] + Ce[2, 2]
    for i in range(3):
        for j in range(3):
            X[i, j] = Ce[i, j] - (trc / 3.0 if i == j else 0.0)
    dn = _norm(X)

    # Predictor X0 = k/(1 + 2k) dev Ce(Fv_old): the solution of the update linearized
    # in the elastic strain, for any k, so Newton starts O(strain^2) from the answer.
    f = kv / (1.0 + 2.0 * kv)
    for i in range(3):
        for j in range(3):
            X[i, j] *= f
    if method == EXPONENTIAL:
        for p in range(6):
            u[p] = X[_SYM_I[p], _SYM_J[p]]
    else:
        # Fv0 = (I - X0)^-1 Fv_old, the backward-Euler form Fv = Fv_old + X Fv
        for i in range(3):
            X[i, i] = 1.0 - X[i, i]
            for j in range(3):
                if i != j:
                    X[i, j] = -X[i, j]
        if _inv3(X, s33[_T1]) > 0.0:
            _mm(s33[_T1], Fvo, s33[_T2])
            for i in range(3):
                for j in range(3):
                    u[3 * i + j] = s33[_T2][i, j]
    flag = _newton(F, Fvo, kv, method, RTOL, u, Fv, s33, m99, v9, piv, v3)

    if flag != CONVERGED:
        # continuation in k from the frozen branch, factors of STAGE_FACTOR, starting
        # with the smallest stage for which k |dev Ce(Fv_old)| <= STAGE_THRESHOLD
        stages = 0
        ks = kv
        while ks * dn > STAGE_THRESHOLD and stages < MAX_STAGES:
            ks /= STAGE_FACTOR
            stages += 1
        if method == EXPONENTIAL:
            u[:] = 0.0
        else:
            for i in range(3):
                for j in range(3):
                    u[3 * i + j] = Fvo[i, j]
        for st in range(stages, -1, -1):
            ks = kv / STAGE_FACTOR ** st
            flag = _newton(F, Fvo, ks, method, RTOL if st == 0 else STAGE_RTOL, u, Fv, s33, m99, v9, piv, v3)
            if flag != CONVERGED:
                break
    if flag != CONVERGED:
        _frozen(F, Fvo, mu_v, Fv, P, T, s33)
        return flag

    # du/dF = -(dR/du)^-1 dR/dF at the converged point, then dFv/dF
    n = 6 if method == EXPONENTIAL else 9
    jac = m99[0][:n, :n]
    dR = m99[2][:n, :]
    dFv = m99[3]
    _jac_f(F, Fv, kv, method, s33, dR)
    if not _lu_factor(jac, piv):
        _frozen(F, Fvo, mu_v, Fv, P, T, s33)
        return BREAKDOWN
    _lu_solve_cols(jac, piv, dR, v9[1])
    if method == EXPONENTIAL:
        H = s33[_H]
        DE = s33[_DE]
        dfv = s33[_FVT]
        for c in range(9):
            for p in range(6):
                v9[1][p] = -dR[p, c]
            _sym_from6(v9[1], H)
            _expm_dir(s33[_Q], s33[_PHI], H, s33[_T1], s33[_T2], DE)
            _mm(DE, Fvo, dfv)
            for i in range(3):
                for j in range(3):
                    dFv[3 * i + j, c] = dfv[i, j]
    else:
        for a in range(9):
            for c in range(9):
                dFv[a, c] = -dR[a, c]

    _branch_stress(F, Fv, mu_v, s33, P)
    Fvi = s33[_FVI]
    Fe = s33[_FE]
    Cvi = s33[_CF]
    A = m99[1]
    for i in range(3):
        for j in range(3):
            Cvi[i, j] = Fvi[i, 0] * Fvi[j, 0] + Fvi[i, 1] * Fvi[j, 1] + Fvi[i, 2] * Fvi[j, 2]
    # dP_ij/dFv_ab = -mu_v Fe_ia Cv^-1_bj - Fv^-1_ja P_ib
    for i in range(3):
        for j in range(3):
            for a in range(3):
                for b in range(3):
                    A[3 * i + j, 3 * a + b] = -mu_v * Fe[i, a] * Cvi[b, j] - Fvi[j, a] * P[i, b]
    for i in range(3):
        for j in range(3):
            r = 3 * i + j
            for k in range(3):
                for l in range(3):
                    c = 3 * k + l
                    s = 0.0
                    for q in range(9):
                        s += A[r, q] * dFv[q, c]
                    if i == k:
                        s += mu_v * Cvi[l, j]
                    T[i, j, k, l] = s
    return CONVERGED


# points per parallel work item: enough to amortize one workspace per chunk
_CHUNK = 1024


@numba.njit(cache=True, parallel=True)
def viscous_update(F, Fv_old, mu_v, tau_v, dt, method, Fv_new, P_v, dPdF, flags):
    """Maxwell branch over a step at every point: Fv_new, P_v = mu_v Fe Fv^-T, dP_v/dF, flags.

    F, Fv_old, Fv_new, P_v: (M, 3, 3); dPdF: (M, 3, 3, 3, 3); flags: (M,) integers;
    method: 0 backward Euler (paper eq. 33), 1 exponential.  Points are independent,
    so contiguous chunks run in parallel, each with its own workspace."""
    M = F.shape[0]
    nchunk = (M + _CHUNK - 1) // _CHUNK
    for c in numba.prange(nchunk):
        ws = _workspace()
        for m in range(c * M // nchunk, (c + 1) * M // nchunk):
            flags[m] = viscous_point(F[m], Fv_old[m], mu_v, tau_v, dt, method, Fv_new[m], P_v[m], dPdF[m], ws)


def viscous_step(F, Fv_old, mu_v, tau_v, dt, method="backward_euler"):
    """Allocating wrapper of :func:`viscous_update` for arrays of shape (..., 3, 3).

    Returns ``(Fv_new, P_v, dPdF, flags)`` with the batch shape of ``F``; ``method`` is
    ``"backward_euler"`` (default, the paper's) or ``"exponential"``."""
    code = method_code(method)
    F = np.asarray(F, dtype=float)
    Fv_old = np.asarray(Fv_old, dtype=float)
    if F.shape[-2:] != (3, 3) or Fv_old.shape != F.shape:
        raise ValueError(f"F and Fv_old must both have shape (..., 3, 3); got {F.shape} and {Fv_old.shape}")
    if not (mu_v >= 0.0 and math.isfinite(mu_v)):
        raise ValueError(f"mu_v must be finite and >= 0, got {mu_v}")
    if not tau_v > 0.0:
        raise ValueError(f"tau_v must be > 0 (Pa s), got {tau_v}")
    if not (dt >= 0.0 and math.isfinite(dt)):
        raise ValueError(f"dt must be finite and >= 0, got {dt}")
    batch = F.shape[:-2]
    Fm = np.ascontiguousarray(F.reshape(-1, 3, 3))
    Fvm = np.ascontiguousarray(Fv_old.reshape(-1, 3, 3))
    M = Fm.shape[0]
    Fv_new = np.empty((M, 3, 3))
    P_v = np.empty((M, 3, 3))
    dPdF = np.empty((M, 3, 3, 3, 3))
    flags = np.empty(M, dtype=np.int32)
    viscous_update(Fm, Fvm, float(mu_v), float(tau_v), float(dt), code, Fv_new, P_v, dPdF, flags)
    return (Fv_new.reshape(batch + (3, 3)), P_v.reshape(batch + (3, 3)),
            dPdF.reshape(batch + (3, 3, 3, 3)), flags.reshape(batch))


# -- isochoric form for incompressible phases ---------------------------------------------------

@numba.njit(cache=True, parallel=True)
def isochoric_branch(F, idx, Fv_old, mu_v, tau_v, dt, method, Fv_new, P, A, flags):
    """Branch of an incompressible phase, evaluated on the isochoric part of F: P[idx] += P_v, A = dP_v/dF.

    psi_v(F) = psi_v^paper(J^-1/3 F): identical to the paper's branch where J = 1, and free of the
    dilatational stiffness that a pressure per voxel (not per point) could not control.
    With Fh = J^-1/3 F, Ph = P_v^paper(Fh), s = Ph : Fh (physics in one line)::

        P = J^-1/3 Ph - s/3 F^-T

    and A follows by the chain rule through Fh(F), including dFv/dF of the return map.
    F, P: (M, 3, 3) all points; idx: (n,) points of the phase; Fv_old, Fv_new (n, 3, 3);
    A (n, 3, 3, 3, 3); flags (n,) as :func:`viscous_update`.
    """
    n = idx.size
    nchunk = (n + _CHUNK - 1) // _CHUNK
    for c in numba.prange(nchunk):
        ws = _workspace()
        Fh = np.empty((3, 3))
        Ph = np.empty((3, 3))
        Ah = np.empty((3, 3, 3, 3))
        Fi = np.empty((3, 3))
        G = np.empty((3, 3))
        H = np.empty((3, 3))
        ds = np.empty((3, 3))
        for r in range(c * n // nchunk, (c + 1) * n // nchunk):
            m = idx[r]
            J = _inv3(F[m], Fi)  # Fi = F^-1, so F^-T_kl = Fi[l, k]
            if not (J > 0.0 and math.isfinite(J)):
                flags[r] = BREAKDOWN
                for i in range(3):
                    for j in range(3):
                        Fv_new[r, i, j] = Fv_old[r, i, j]
                        for k in range(3):
                            for l in range(3):
                                A[r, i, j, k, l] = 0.0
                continue
            a = J ** (-1.0 / 3.0)
            for i in range(3):
                for j in range(3):
                    Fh[i, j] = a * F[m, i, j]
            flags[r] = viscous_point(Fh, Fv_old[r], mu_v, tau_v, dt, method, Fv_new[r], Ph, Ah, ws)
            s = 0.0
            for i in range(3):
                for j in range(3):
                    s += Ph[i, j] * Fh[i, j]
            # G = Ah : F, H_kl = F : Ah[:, :, k, l]; GF = G : F
            GF = 0.0
            for i in range(3):
                for j in range(3):
                    g = 0.0
                    h = 0.0
                    for k in range(3):
                        for l in range(3):
                            g += Ah[i, j, k, l] * F[m, k, l]
                            h += F[m, k, l] * Ah[k, l, i, j]
                    G[i, j] = g
                    H[i, j] = h
            for i in range(3):
                for j in range(3):
                    GF += G[i, j] * F[m, i, j]
            PF = s / a  # Ph : F
            for k in range(3):
                for l in range(3):
                    ds[k, l] = a * a * (H[k, l] - Fi[l, k] * GF / 3.0) + a * (Ph[k, l] - Fi[l, k] * PF / 3.0)
            for i in range(3):
                for j in range(3):
                    P[m, i, j] += a * Ph[i, j] - s / 3.0 * Fi[j, i]
                    for k in range(3):
                        for l in range(3):
                            A[r, i, j, k, l] = (-a * Fi[l, k] * Ph[i, j] / 3.0
                                                + a * a * (Ah[i, j, k, l] - Fi[l, k] * G[i, j] / 3.0)
                                                - ds[k, l] * Fi[j, i] / 3.0
                                                + s / 3.0 * Fi[l, i] * Fi[j, k])
