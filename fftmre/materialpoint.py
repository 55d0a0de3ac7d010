"""Homogeneous material point of the matrix under uniaxial loading.

Incompressible visco-hyperelastic neo-Hookean solid (elastic ``mu`` plus one Maxwell
branch ``mu_v``, ``tau_v``; docs/physics.md sections 2-3) stretched along axis 3 with
stress-free lateral faces::

    F   = diag(lambda^-1/2, lambda^-1/2, lambda)          (J = 1, transverse isotropy)
    P   = mu F + mu_v F Cv^-1 - p F^-T,   sigma_11 = sigma_22 = 0 fixes p
    P33 = mu (lambda - lambda^-2) + mu_v (Ce_33 - (Ce_11 + Ce_22)/2) / lambda

``Fv`` is kept a general (diagonal) state: nothing forces ``Fv_11 = Fv_22`` but the
symmetry of the load, so the pressure is taken from the mean of the two lateral
conditions.  The material is virgin (``Fv = I``) at the first instant; a first stretch
different from 1 is applied instantaneously.

Two integrators of the same model:

* :func:`uniaxial_response` steps the branch with the solver's kernel
  (:func:`fftmre.materials.viscous.viscous_point`) on the given time grid, so its
  error is that of the chosen update (first order in dt);
* :func:`uniaxial_ode` integrates the continuous flow rule with
  ``scipy.integrate.solve_ivp`` at tight tolerance, a reference for the first and
  the model used by :mod:`fftmre.calibrate`.
"""

import math

import numba
import numpy as np
from scipy.integrate import solve_ivp

from fftmre.materials.viscous import METHODS, method_code, viscous_point, viscous_workspace

SQRT2 = math.sqrt(2.0)


def _check_parameters(mu, mu_v, tau_v):
    for name, value in (("mu", mu), ("mu_v", mu_v)):
        if not (value >= 0.0 and math.isfinite(value)):
            raise ValueError(f"{name} must be finite and >= 0 (Pa), got {value}")
    if not (tau_v > 0.0):
        raise ValueError(f"tau_v must be > 0 (Pa s), got {tau_v}")


def _check_history(time, stretch):
    time = np.asarray(time, dtype=float)
    if time.ndim != 1 or time.size < 1:
        raise ValueError(f"time must be a 1-D array with at least one entry, got shape {time.shape}")
    if not np.all(np.isfinite(time)) or np.any(np.diff(time) <= 0.0):
        raise ValueError("time must be finite and strictly increasing")
    if stretch is None:
        return time, None
    stretch = np.asarray(stretch, dtype=float)
    if stretch.shape != time.shape:
        raise ValueError(f"stretch must have the shape of time {time.shape}, got {stretch.shape}")
    if not np.all(np.isfinite(stretch)) or np.any(stretch <= 0.0):
        raise ValueError("stretch must be finite and > 0")
    return time, stretch


@numba.njit(cache=True)
def _uniaxial_steps(time, stretch, mu, mu_v, tau_v, method, P33, Fv_hist, ws):
    """Time loop of the uniaxial point; returns the index of the first failed step or -1.

    P33 = mu lambda + P_v33 - p/lambda with p = mu lambda1^2 + lambda1 (P_v11 + P_v22)/2."""
    F = np.zeros((3, 3))
    Fv_old = np.eye(3)
    Fv = np.empty((3, 3))
    P = np.empty((3, 3))
    T = np.empty((3, 3, 3, 3))
    for n in range(time.shape[0]):
        lam = stretch[n]
        lat = 1.0 / math.sqrt(lam)
        F[0, 0] = lat
        F[1, 1] = lat
        F[2, 2] = lam
        dt = time[n] - time[n - 1] if n > 0 else 0.0
        flag = viscous_point(F, Fv_old, mu_v, tau_v, dt, method, Fv, P, T, ws)
        if flag != 0:
            return n
        p = mu * lat * lat + lat * 0.5 * (P[0, 0] + P[1, 1])
        P33[n] = mu * lam + P[2, 2] - p / lam
        Fv_hist[n] = Fv
        Fv_old[:, :] = Fv
    return -1


def uniaxial_response(mu, mu_v, tau_v, time, stretch, method="backward_euler", return_fv=False):
    """Nominal stress P33 (Pa) for a prescribed stretch history, stepped on the given time grid.

    Parameters
    ----------
    mu, mu_v : float
        Elastic and viscous-branch shear moduli (Pa).
    tau_v : float
        Branch viscosity (Pa s); the small-strain relaxation time is tau_v/(sqrt(2) mu_v).
    time, stretch : (N,) arrays
        Strictly increasing instants (s) and the stretch lambda_3 at each.
    method : {"backward_euler", "exponential"}
        Update of the branch over each interval (see :mod:`fftmre.materials.viscous`).
    return_fv : bool
        Also return the (N, 3, 3) history of Fv.
    """
    _check_parameters(mu, mu_v, tau_v)
    time, stretch = _check_history(time, stretch)
    code = method_code(method)
    P33 = np.empty(time.size)
    Fv = np.empty((time.size, 3, 3))
    failed = _uniaxial_steps(time, stretch, float(mu), float(mu_v), float(tau_v), code, P33, Fv,
                             viscous_workspace())
    if failed >= 0:
        raise RuntimeError(f"viscous update did not converge at step {failed} (t = {time[failed]:g} s, "
                           f"stretch = {stretch[failed]:g}, dt = {time[failed] - time[max(failed - 1, 0)]:g} s)")
    return (P33, Fv) if return_fv else P33


def _kinks(time, stretch):
    """Interior sample indices where the piecewise-linear stretch changes slope."""
    slope = np.diff(stretch) / np.diff(time)
    jump = np.abs(np.diff(slope))
    tol = 1e-9 * max(np.max(np.abs(slope)), 1e-300)
    return np.flatnonzero(jump > tol) + 1


# Beyond this many slope changes (measured, noisy stretch) the adaptive step control
# handles the kinks on its own; splitting would only add start-up cost per segment.
_MAX_SEGMENTS = 200


def _branch_ode(c, time, stretch, rtol, atol, sensitivity=False):
    """Integrate the branch in e = log diag(Fv): de_i/dt = c (Ce_i - mean Ce), Ce_i = lambda_i^2 e^(-2 e_i).

    Returns b(t) = (Ce_3 - (Ce_1 + Ce_2)/2)/lambda (P33 of the branch per unit mu_v) and,
    with ``sensitivity``, db/dlog(c) from the forward sensitivity s = de/dlog(c)."""
    if callable(stretch):
        lam_of_t = stretch
        breaks = np.array([time[0], time[-1]])
    else:
        lam_of_t = lambda t: np.interp(t, time, stretch)  # noqa: E731
        kinks = _kinks(time, stretch) if time.size > 2 else np.array([], dtype=int)
        if kinks.size + 1 > _MAX_SEGMENTS:
            kinks = kinks[:0]
        breaks = np.concatenate(([time[0]], time[kinks], [time[-1]]))

    def ce(t, e):
        lam = lam_of_t(t)
        lat2 = 1.0 / lam
        return np.array([lat2, lat2, lam * lam]) * np.exp(-2.0 * e[:3])

    def rhs(t, y):
        C = ce(t, y)
        f = c * (C - C.mean())
        if not sensitivity:
            return f
        # ds/dt = f + c df/de s,  df_i/de_j = -2 Ce_j (delta_ij - 1/3)
        w = -2.0 * C * y[3:]
        return np.concatenate((f, f + c * (w - w.mean())))

    def jac(t, y):
        C = ce(t, y)
        A = -2.0 * c * (np.diag(C) - C[None, :] / 3.0)
        if not sensitivity:
            return A
        Js = np.zeros((6, 6))
        Js[:3, :3] = A
        # d/de of c (w - mean w) with w_j = -2 Ce_j s_j, dCe_j/de_j = -2 Ce_j
        dw = 4.0 * C * y[3:]
        Js[3:, :3] = A + c * (np.diag(dw) - dw[None, :] / 3.0)
        Js[3:, 3:] = A
        return Js

    n = 6 if sensitivity else 3
    y = np.zeros(n)
    Y = np.empty((time.size, n))
    Y[0] = y
    for t0, t1 in zip(breaks[:-1], breaks[1:]):
        inside = (time > t0) & (time <= t1)
        if not np.any(inside):
            continue
        sol = solve_ivp(rhs, (t0, t1), y, method="LSODA", t_eval=time[inside], rtol=rtol,
                        atol=atol, jac=jac)
        if sol.status != 0:
            raise RuntimeError(f"uniaxial_ode: integration failed on [{t0:g}, {t1:g}] s: {sol.message}")
        Y[inside] = sol.y.T
        y = sol.y[:, -1]
    lam = np.array([lam_of_t(t) for t in time]) if callable(stretch) else stretch
    Ce1 = np.exp(-2.0 * Y[:, 0]) / lam
    Ce2 = np.exp(-2.0 * Y[:, 1]) / lam
    Ce3 = lam * lam * np.exp(-2.0 * Y[:, 2])
    b = (Ce3 - 0.5 * (Ce1 + Ce2)) / lam
    if not sensitivity:
        return lam, b
    db = -2.0 * (Ce3 * Y[:, 5] - 0.5 * (Ce1 * Y[:, 3] + Ce2 * Y[:, 4])) / lam
    return lam, b, db


def uniaxial_ode(mu, mu_v, tau_v, time, stretch, rtol=1e-10, atol=1e-13):
    """Nominal stress P33 (Pa) of the continuous model, integrated by ``solve_ivp`` (LSODA, stiff-aware).

    ``stretch`` is either a callable ``lambda(t)`` or an array of the stretch at ``time``
    (interpolated piecewise-linearly; the integration restarts at every change of
    slope, so ramps and holds are integrated to ``rtol`` without stepping across a kink).
    The state is the logarithm of the diagonal ``Fv``, whose sum stays exactly zero
    (isochoric flow)."""
    _check_parameters(mu, mu_v, tau_v)
    time, arr = _check_history(time, None if callable(stretch) else stretch)
    c = mu_v / (SQRT2 * tau_v)
    if c == 0.0:
        lam = np.array([stretch(t) for t in time]) if callable(stretch) else arr
        return mu * (lam - lam ** -2)
    lam, b = _branch_ode(c, time, stretch if callable(stretch) else arr, rtol, atol)
    if np.any(lam <= 0.0) or not np.all(np.isfinite(lam)):
        raise ValueError("stretch must be finite and > 0")
    return mu * (lam - lam ** -2) + mu_v * b


__all__ = ["uniaxial_response", "uniaxial_ode", "METHODS"]
