"""Kinematics kernels shared by the laws and the pressure constraint: det F, the cofactor J F^-T and
its directional derivative, per point or over all points.

Point-major arrays, F[m, i, j] = dx_i/dX_j. numba's cache keys a kernel on its own file only: after
changing an inline function here, clear the cache (``__pycache__``) of the modules that call it.
"""
from __future__ import annotations

import numba

CHUNK = 256  # points per parallel task of the kernels: scratch arrays are allocated once per chunk


@numba.njit(cache=True, inline="always")
def det3(F):
    return (F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1])
            - F[0, 1] * (F[1, 0] * F[2, 2] - F[1, 2] * F[2, 0])
            + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]))


@numba.njit(cache=True, inline="always")
def cof3(F, C):
    """Cofactor C = J F^-T (no division, exact at J = 0)."""
    C[0, 0] = F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]
    C[0, 1] = F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2]
    C[0, 2] = F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]
    C[1, 0] = F[0, 2] * F[2, 1] - F[0, 1] * F[2, 2]
    C[1, 1] = F[0, 0] * F[2, 2] - F[0, 2] * F[2, 0]
    C[1, 2] = F[0, 1] * F[2, 0] - F[0, 0] * F[2, 1]
    C[2, 0] = F[0, 1] * F[1, 2] - F[0, 2] * F[1, 1]
    C[2, 1] = F[0, 2] * F[1, 0] - F[0, 0] * F[1, 2]
    C[2, 2] = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]


@numba.njit(cache=True, inline="always")
def dcof3(F, dF, out):
    """Directional derivative of the cofactor: d(J F^-T)[dF]."""
    out[0, 0] = dF[1, 1] * F[2, 2] + F[1, 1] * dF[2, 2] - dF[1, 2] * F[2, 1] - F[1, 2] * dF[2, 1]
    out[0, 1] = dF[1, 2] * F[2, 0] + F[1, 2] * dF[2, 0] - dF[1, 0] * F[2, 2] - F[1, 0] * dF[2, 2]
    out[0, 2] = dF[1, 0] * F[2, 1] + F[1, 0] * dF[2, 1] - dF[1, 1] * F[2, 0] - F[1, 1] * dF[2, 0]
    out[1, 0] = dF[0, 2] * F[2, 1] + F[0, 2] * dF[2, 1] - dF[0, 1] * F[2, 2] - F[0, 1] * dF[2, 2]
    out[1, 1] = dF[0, 0] * F[2, 2] + F[0, 0] * dF[2, 2] - dF[0, 2] * F[2, 0] - F[0, 2] * dF[2, 0]
    out[1, 2] = dF[0, 1] * F[2, 0] + F[0, 1] * dF[2, 0] - dF[0, 0] * F[2, 1] - F[0, 0] * dF[2, 1]
    out[2, 0] = dF[0, 1] * F[1, 2] + F[0, 1] * dF[1, 2] - dF[0, 2] * F[1, 1] - F[0, 2] * dF[1, 1]
    out[2, 1] = dF[0, 2] * F[1, 0] + F[0, 2] * dF[1, 0] - dF[0, 0] * F[1, 2] - F[0, 0] * dF[1, 2]
    out[2, 2] = dF[0, 0] * F[1, 1] + F[0, 0] * dF[1, 1] - dF[0, 1] * F[1, 0] - F[0, 1] * dF[1, 0]


@numba.njit(cache=True, parallel=True)
def cofactors(F, out):
    """out[m] = J F^-T at every point."""
    for m in numba.prange(F.shape[0]):
        cof3(F[m], out[m])


@numba.njit(cache=True, parallel=True)
def jacobians(F, out):
    """out[m] = det F[m]."""
    for m in numba.prange(F.shape[0]):
        out[m] = det3(F[m])
