r"""Pointwise magnetic energy of an fftmre phase, its stress, induction and tangents.

Every phase carries the Maxwell (vacuum) energy; phases with ``chi > 0`` add the
saturating (Langevin-like ``tanh``) magnetization energy::

    Psi_m(F, H) = - mu0/2 J I5 - mu0 J ms^2/chi log cosh(chi/ms sqrt(I5))
                = - J psi_m(s),          h = F^-T H,  s = |h| = sqrt(I5),  J = det F
    psi_m(s)    = mu0 s^2/2 + mu0 ms^2/chi log cosh(chi s/ms)
    psi_m'(s)   = mu0 s (1 + g(s)),      g(s) = ms tanh(chi s/ms)/s,  g(0) = chi

Conventions (shared with the solver): arrays are point-major, ``F[m, i, j] =
dx_i/dX_j`` with shape (M, 3, 3), ``H`` (M, 3); ``P`` (M, 3, 3), ``B`` (M, 3);
``dPdF[m, i, j, k, l] = dP_ij/dF_kl``, ``dPdH[m, i, j, k] = dP_ij/dH_k``,
``dBdH[m, i, k] = dB_i/dH_k``.  The induction's derivative in ``F`` is not stored:
``dB_i/dF_kl = -dP_kl/dH_i`` (both are mixed second derivatives of ``-Psi_m``),
see :func:`induction_deformation_tangent`.  Units are whatever the caller uses
consistently (SI with ``mu0 = 4 pi 1e-7``, or MPa / MA/m / T with ``mu0 = 0.4 pi``).

Derivation
----------
With ``Fi = F^-1``, ``Ci = C^-1 = Fi Fi^T``, ``k = Fi h = C^-1 H`` and the
identities (index notation, summation over repeated indices)::

    dFi_ab/dF_kl = -Fi_ak Fi_lb          dJ/dF_kl  = J Fi_lk
    dh_i/dF_kl   = -h_k Fi_li            dh_i/dH_k = Fi_ki
    dk_j/dF_kl   = -Fi_jk k_l - h_k Ci_jl
    dk_j/dH_k    =  Ci_jk
    ds/dF_kl     = -h_k k_l / s          ds/dH_k   = k_k / s

the first derivatives are (``a = 1 + g(s)``)::

    P_ij = dPsi_m/dF_ij  = mu0 J a h_i k_j - J psi_m Fi_ji
    B_i  = -dPsi_m/dH_i  = mu0 J a k_i

Differentiating once more, with ``gam = g'(s)/s`` (finite at ``s = 0``:
``gam(0) = -2/3 chi^3/ms^2``), ``da/dF_kl = -gam h_k k_l``, ``da/dH_k = gam k_k``,
``dpsi_m/dF_kl = -mu0 a h_k k_l``, ``dpsi_m/dH_k = mu0 a k_k``, and the dyad
``t_ij = h_i k_j``, ``c = mu0 J a``, ``cg = mu0 J gam``::

    dP_ij/dF_kl = c (t_ij Fi_lk + t_kl Fi_ji - t_kj Fi_li - t_il Fi_jk - h_i h_k Ci_jl)
                  - cg t_ij t_kl + J psi_m (Fi_jk Fi_li - Fi_lk Fi_ji)
    dP_ij/dH_k  = cg t_ij k_k + c (Fi_ki k_j + h_i Ci_jk - k_k Fi_ji)
    dB_i/dH_k   = c Ci_ik + cg k_i k_k
    dB_i/dF_kl  = -dP_kl/dH_i

Each term of ``dP/dF`` is either invariant under ``(ij) <-> (kl)`` or pairs with
another one that is its swap, so the block is major-symmetric; the kernel sums
those pairs first, which makes the stored Hessian symmetric to the last bit.

Stable scalar functions
-----------------------
With ``x = chi s/ms`` everything is written so that ``chi`` is a factor and
never a divisor: ``g = chi T(x)``, ``gam = chi (chi/ms)^2 U(x)``,
``psi_m = mu0 s^2 (1/2 + chi Lam(x))`` with ``T = tanh(x)/x``,
``U = T'(x)/x``, ``Lam = log cosh(x)/x^2``.  Hence ``chi = 0`` (or ``ms = 0``)
gives the pure Maxwell response exactly, and ``ms = inf`` a linear magnetic
phase of susceptibility ``chi``.  ``chi >= 0`` and ``ms >= 0`` are assumed.
"""

import math

import numpy as np
from numba import njit, prange

__all__ = [
    "magnetic_stress_induction",
    "magnetic_tangents",
    "magnetic_energy",
    "energy",
    "induction_deformation_tangent",
    "eulerian",
    "magnetization",
    "saturation_scalars",
    "tanhc",
    "tanhc_deriv_over_x",
    "logcosh",
    "logcosh_over_x2",
]

_LOG2 = math.log(2.0)

# R(y) = sum_n y^(2n)/(2n+3)!  ->  (sinh y - y)/y^3 without cancellation.
# Thirteen terms reach round-off for y = 2x <= 2.
_R0 = 1.0 / 6.0
_R1 = 1.0 / 120.0
_R2 = 1.0 / 5040.0
_R3 = 1.0 / 362880.0
_R4 = 1.0 / 39916800.0
_R5 = 1.0 / 6227020800.0
_R6 = 1.0 / 1307674368000.0
_R7 = 1.0 / 355687428096000.0
_R8 = 1.0 / 121645100408832000.0
_R9 = 1.0 / 51090942171709440000.0
_R10 = 1.0 / 25852016738884976640000.0
_R11 = 1.0 / 15511210043330985984000000.0
_R12 = 1.0 / 10888869450418352160768000000.0


# ---------------------------------------------------------------------------
# scalar functions of x = chi |h| / ms
# ---------------------------------------------------------------------------


@njit(cache=True)
def tanhc(x):
    """T(x) = tanh(x)/x, T(0) = 1: the secant susceptibility g/chi."""
    x = abs(x)
    if x < 1e-4:
        # truncation error 17/315 x^6 < 1e-25
        x2 = x * x
        return 1.0 - x2 / 3.0 + (2.0 / 15.0) * x2 * x2
    return math.tanh(x) / x


@njit(cache=True)
def tanhc_deriv_over_x(x):
    """U(x) = T'(x)/x = (x sech^2 x - tanh x)/x^3, U(0) = -2/3: curvature of g."""
    x = abs(x)
    if x < 1.0:
        # the closed form loses eps/x^2 to cancellation; use
        # x sech^2 x - tanh x = -(sinh 2x - 2x)/(2 cosh^2 x), a series of
        # positive terms
        y2 = 4.0 * x * x
        r = _R12
        r = r * y2 + _R11
        r = r * y2 + _R10
        r = r * y2 + _R9
        r = r * y2 + _R8
        r = r * y2 + _R7
        r = r * y2 + _R6
        r = r * y2 + _R5
        r = r * y2 + _R4
        r = r * y2 + _R3
        r = r * y2 + _R2
        r = r * y2 + _R1
        r = r * y2 + _R0
        c = math.cosh(x)
        return -4.0 * r / (c * c)
    # sech^2 from exp(-2x): cosh overflows past x ~ 710
    e = math.exp(-2.0 * x)
    sech2 = 4.0 * e / ((1.0 + e) * (1.0 + e))
    return (x * sech2 - math.tanh(x)) / (x * x * x)


@njit(cache=True)
def logcosh(x):
    """log cosh(x) without overflow (large x) or loss of relative accuracy (small x)."""
    x = abs(x)
    if x < 1.0:
        # cosh x - 1 = 2 sinh^2(x/2) keeps the digits that log(cosh x) loses
        sh = math.sinh(0.5 * x)
        return math.log1p(2.0 * sh * sh)
    return x + math.log1p(math.exp(-2.0 * x)) - _LOG2


@njit(cache=True)
def logcosh_over_x2(x):
    """Lam(x) = log cosh(x)/x^2, Lam(0) = 1/2: reduced magnetization energy."""
    x = abs(x)
    if x < 1e-3:
        # sinh^2(x/2) underflows long before x^2 does; truncation 17/2520 x^6
        x2 = x * x
        return 0.5 - x2 / 12.0 + x2 * x2 / 45.0
    return logcosh(x) / (x * x)


@njit(cache=True)
def saturation_scalars(s2, chi, ms, mu0):
    """(a, gam, psi) at I5 = s2: a = 1 + g(s), gam = g'(s)/s, psi = psi_m(s).

    chi = 0 or ms = 0 switch the magnetization off exactly (vacuum response).
    """
    if chi == 0.0 or ms == 0.0:
        return 1.0, 0.0, 0.5 * mu0 * s2
    r = chi / ms
    x = r * math.sqrt(s2)
    a = 1.0 + chi * tanhc(x)
    gam = chi * r * r * tanhc_deriv_over_x(x)
    psi = mu0 * s2 * (0.5 + chi * logcosh_over_x2(x))
    return a, gam, psi


# ---------------------------------------------------------------------------
# per-point kinematics
# ---------------------------------------------------------------------------


@njit(cache=True)
def _inverse3(F, f, Fi):
    """Fi = F[f]^-1 = cof(F)^T / J; returns J = det F[f]."""
    f00 = F[f, 0, 0]
    f01 = F[f, 0, 1]
    f02 = F[f, 0, 2]
    f10 = F[f, 1, 0]
    f11 = F[f, 1, 1]
    f12 = F[f, 1, 2]
    f20 = F[f, 2, 0]
    f21 = F[f, 2, 1]
    f22 = F[f, 2, 2]
    c00 = f11 * f22 - f12 * f21
    c01 = f12 * f20 - f10 * f22
    c02 = f10 * f21 - f11 * f20
    J = f00 * c00 + f01 * c01 + f02 * c02
    iJ = 1.0 / J
    Fi[0, 0] = c00 * iJ
    Fi[1, 0] = c01 * iJ
    Fi[2, 0] = c02 * iJ
    Fi[0, 1] = (f02 * f21 - f01 * f22) * iJ
    Fi[1, 1] = (f00 * f22 - f02 * f20) * iJ
    Fi[2, 1] = (f01 * f20 - f00 * f21) * iJ
    Fi[0, 2] = (f01 * f12 - f02 * f11) * iJ
    Fi[1, 2] = (f02 * f10 - f00 * f12) * iJ
    Fi[2, 2] = (f00 * f11 - f01 * f10) * iJ
    return J


@njit(cache=True)
def _kinematics(F, H, m, Fi, h, k):
    """Fill Fi = F^-1, h = F^-T H, k = F^-1 h at point m; return J = det F."""
    J = _inverse3(F, m, Fi)
    H0 = H[m, 0]
    H1 = H[m, 1]
    H2 = H[m, 2]
    for i in range(3):
        h[i] = Fi[0, i] * H0 + Fi[1, i] * H1 + Fi[2, i] * H2
    for i in range(3):
        k[i] = Fi[i, 0] * h[0] + Fi[i, 1] * h[1] + Fi[i, 2] * h[2]
    return J


# Points per parallel work item: large enough that the per-chunk work arrays
# cost nothing, small enough to balance threads on one RVE slice.
_CHUNK = 1024


@njit(cache=True)
def _chunk_count(M):
    """Number of contiguous point ranges of at most _CHUNK points."""
    return (M + _CHUNK - 1) // _CHUNK


@njit(cache=True)
def _check_shapes(F, H):
    M = F.shape[0]
    if F.shape[1] != 3 or F.shape[2] != 3:
        raise ValueError("F must have shape (M, 3, 3)")
    if H.shape[0] != M or H.shape[1] != 3:
        raise ValueError("H must have shape (M, 3)")
    return M


# ---------------------------------------------------------------------------
# kernels
# ---------------------------------------------------------------------------


@njit(cache=True, parallel=True)
def magnetic_energy(F, H, chi, ms, mu0, psi):
    """psi[m] = Psi_m(F, H) = -J psi_m(|F^-T H|) at every point (overwrites psi)."""
    M = _check_shapes(F, H)
    if psi.shape[0] != M:
        raise ValueError("psi must have shape (M,)")
    nchunk = _chunk_count(M)
    for c in prange(nchunk):
        Fi = np.empty((3, 3))
        h = np.empty(3)
        k = np.empty(3)
        for m in range(c * M // nchunk, (c + 1) * M // nchunk):
            J = _kinematics(F, H, m, Fi, h, k)
            s2 = h[0] * h[0] + h[1] * h[1] + h[2] * h[2]
            a, gam, p = saturation_scalars(s2, chi, ms, mu0)
            psi[m] = -J * p


@njit(cache=True, parallel=True)
def magnetic_stress_induction(F, H, chi, ms, mu0, P, B):
    """P = mu0 J (1+g) h (x) F^-1 h - J psi_m F^-T,  B = mu0 J (1+g) F^-1 h (overwrites P, B)."""
    M = _check_shapes(F, H)
    if P.shape[0] != M or B.shape[0] != M:
        raise ValueError("P, B must have shapes (M, 3, 3), (M, 3)")
    nchunk = _chunk_count(M)
    for c in prange(nchunk):
        Fi = np.empty((3, 3))
        h = np.empty(3)
        k = np.empty(3)
        for m in range(c * M // nchunk, (c + 1) * M // nchunk):
            J = _kinematics(F, H, m, Fi, h, k)
            s2 = h[0] * h[0] + h[1] * h[1] + h[2] * h[2]
            a, gam, psi = saturation_scalars(s2, chi, ms, mu0)
            cc = mu0 * J * a
            Jpsi = J * psi
            for i in range(3):
                for j in range(3):
                    # same rounding as magnetic_tangents, so both kernels agree bit for bit
                    P[m, i, j] = cc * (h[i] * k[j]) - Jpsi * Fi[j, i]
                B[m, i] = cc * k[i]


@njit(cache=True, parallel=True)
def magnetic_tangents(F, H, chi, ms, mu0, P, B, dPdF, dPdH, dBdH):
    """P, B and the tangents dP/dF, dP/dH, dB/dH in one pass (overwrites all outputs).

    Physics: the Hessian of Psi_m(F, H) (see the module docstring), with
    dPdF[m, i, j, k, l] == dPdF[m, k, l, i, j] and dBdH[m] == dBdH[m].T exactly.
    """
    M = _check_shapes(F, H)
    if P.shape[0] != M or B.shape[0] != M or dPdF.shape[0] != M:
        raise ValueError("outputs must have M points")
    if dPdH.shape[0] != M or dBdH.shape[0] != M:
        raise ValueError("outputs must have M points")
    nchunk = _chunk_count(M)
    for c in prange(nchunk):
        Fi = np.empty((3, 3))
        Ci = np.empty((3, 3))
        t = np.empty((3, 3))
        h = np.empty(3)
        k = np.empty(3)
        for m in range(c * M // nchunk, (c + 1) * M // nchunk):
            J = _kinematics(F, H, m, Fi, h, k)
            s2 = h[0] * h[0] + h[1] * h[1] + h[2] * h[2]
            a, gam, psi = saturation_scalars(s2, chi, ms, mu0)
            cc = mu0 * J * a
            cg = mu0 * J * gam
            Jpsi = J * psi
            for i in range(3):
                for j in range(3):
                    Ci[i, j] = Fi[i, 0] * Fi[j, 0] + Fi[i, 1] * Fi[j, 1] + Fi[i, 2] * Fi[j, 2]
                    t[i, j] = h[i] * k[j]
            for i in range(3):
                for j in range(3):
                    P[m, i, j] = cc * t[i, j] - Jpsi * Fi[j, i]
                B[m, i] = cc * k[i]
            # Every sum below is grouped into pairs that map onto each other
            # under (ij) <-> (kl) (resp. i <-> k); IEEE + and * commute, so the
            # stored Hessian is symmetric bit for bit without a mirroring pass.
            for i in range(3):
                for kk in range(3):
                    dBdH[m, i, kk] = cc * Ci[i, kk] + cg * (k[i] * k[kk])
            for i in range(3):
                for j in range(3):
                    tij = t[i, j]
                    for kk in range(3):
                        dPdH[m, i, j, kk] = cg * tij * k[kk] + cc * (
                            Fi[kk, i] * k[j] + h[i] * Ci[j, kk] - k[kk] * Fi[j, i]
                        )
            for i in range(3):
                for j in range(3):
                    tij = t[i, j]
                    Fji = Fi[j, i]
                    for kk in range(3):
                        Fjk = Fi[j, kk]
                        hh = h[i] * h[kk]
                        for ll in range(3):
                            tkl = t[kk, ll]
                            Fli = Fi[ll, i]
                            Flk = Fi[ll, kk]
                            dPdF[m, i, j, kk, ll] = (
                                cc
                                * (
                                    (tij * Flk + tkl * Fji)
                                    - (t[kk, j] * Fli + t[i, ll] * Fjk)
                                    - hh * Ci[j, ll]
                                )
                                - cg * (tij * tkl)
                                + Jpsi * (Fjk * Fli - Flk * Fji)
                            )


# ---------------------------------------------------------------------------
# numpy-level helpers
# ---------------------------------------------------------------------------


def energy(F, H, chi, ms, mu0):
    """Magnetic energy density Psi_m(F, H) at every point, shape (M,)."""
    F = np.ascontiguousarray(F, dtype=np.float64)
    H = np.ascontiguousarray(H, dtype=np.float64)
    out = np.empty(F.shape[0])
    magnetic_energy(F, H, float(chi), float(ms), float(mu0), out)
    return out


def induction_deformation_tangent(dPdH, out=None):
    """dB/dF with dBdF[m, i, k, l] = dB_i/dF_kl = -dP_kl/dH_i, shape (M, 3, 3, 3)."""
    dPdH = np.asarray(dPdH)
    if out is None:
        out = np.empty_like(dPdH)
    np.negative(np.moveaxis(dPdH, 3, 1), out=out)
    return out


def eulerian(F, H, B, mu0):
    """Spatial fields at every point: h = F^-T H, b = J^-1 F B, m = b/mu0 - h."""
    F = np.asarray(F, dtype=np.float64)
    H = np.asarray(H, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    J = np.linalg.det(F)
    h = np.linalg.solve(np.swapaxes(F, -1, -2), H[..., None])[..., 0]
    b = np.einsum("...ij,...j->...i", F, B) / J[..., None]
    m = b / mu0 - h
    return h, b, m


def magnetization(h, chi, ms):
    """Constitutive Eulerian magnetization m(h) = ms tanh(chi|h|/ms) h/|h| (m(0) = 0).

    ``h`` has shape (..., 3); written as chi T(x) h so that h = 0 and chi = 0
    give exact zeros and ms = inf the linear law m = chi h.
    """
    h = np.asarray(h, dtype=np.float64)
    if chi == 0.0 or ms == 0.0:
        return np.zeros_like(h)
    s = np.sqrt(np.sum(h * h, axis=-1))
    x = (chi / ms) * s
    small = x < 1e-4
    xs = np.where(small, 1.0, x)
    x2 = x * x
    T = np.where(small, 1.0 - x2 / 3.0 + (2.0 / 15.0) * x2 * x2, np.tanh(xs) / xs)
    return chi * T[..., None] * h
