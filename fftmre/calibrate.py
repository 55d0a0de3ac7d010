"""Fit the matrix parameters (mu, mu_v, tau_v) to homogeneous uniaxial test curves.

The model is the material point of :mod:`fftmre.materialpoint`.  Its structure makes
the fit well posed: at a fixed branch rate ``c = mu_v/(sqrt(2) tau_v)`` the stress is
linear in the moduli,

    P33(t) = mu a(t) + mu_v b(t; c),    a = lambda - lambda^-2,

so the starting point comes from a one-dimensional scan over ``c`` with the moduli
by non-negative linear least squares, and the final fit is a
``scipy.optimize.least_squares`` on ``log(mu, mu_v, tau_v)`` (positivity) whose
Jacobian is exact: ``db/dlog c`` comes from forward sensitivities of the flow rule
(``model="ode"``) or from central differences of the stepped update.

Residuals are ``(P_model - P_data)/max|P_data|`` per curve, so curves of different
stress levels count alike.  Standard errors are those of the linearized model at
the optimum: ``cov(log p) = s^2 (J^T J)^-1`` with ``s^2`` the residual variance, mapped
to the parameters by ``se(p) = p se(log p)``.
"""

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares, nnls

from fftmre.materialpoint import SQRT2, _branch_ode, uniaxial_response

COLUMNS = ("time [s]", "stretch [-]", "nominal stress [Pa]")
_NAMES = (("time", "t"), ("stretch", "lambda", "lam", "stretch_ratio"), ("stress", "p", "p33", "nominal_stress"))

HOLD_STRETCH_TOL = 1e-6
HOLD_RISE_TOL = 0.03
SIGN_TOL = 0.05
MODELS = ("ode", "backward_euler", "exponential")


class CalibrationError(RuntimeError):
    """The least-squares fit did not converge."""


@dataclass
class MatrixCalibration:
    """Fitted matrix parameters (SI units) with their standard errors and the fit quality."""

    mu: float
    mu_v: float
    tau_v: float
    mu_se: float
    mu_v_se: float
    tau_v_se: float
    rms: float                      # residual RMS over all samples (Pa)
    nfev: int
    cov_log: np.ndarray = field(repr=False)
    curves: list = field(repr=False)     # validated (N, 3) tables
    fitted: list = field(repr=False)     # model P33 at the data instants
    labels: list = field(repr=False)

    @property
    def relaxation_time(self):
        """Small-strain relaxation time of the branch, tau_v/(sqrt(2) mu_v) (s)."""
        return self.tau_v / (SQRT2 * self.mu_v)

    def plot(self, path):
        """Write a figure of the fit against the data, one panel per curve; returns the path.

        Monotone ramps are drawn against stretch, other histories against time."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        n = len(self.curves)
        ncol = min(n, 3)
        nrow = -(-n // ncol)
        fig = Figure(figsize=(4.2 * ncol, 3.4 * nrow), constrained_layout=True)
        FigureCanvasAgg(fig)
        for k, (data, model, label) in enumerate(zip(self.curves, self.fitted, self.labels)):
            ax = fig.add_subplot(nrow, ncol, k + 1)
            t, lam, P = data.T
            d = np.diff(lam)
            ramp = np.all(d > 0) or np.all(d < 0)
            x = lam if ramp else t
            ax.plot(x, P * 1e-3, "o", ms=3, mfc="none", color="0.35", label="data")
            ax.plot(x, model * 1e-3, "-", color="C0", lw=1.6, label="fit")
            ax.set_xlabel("stretch [-]" if ramp else "time [s]")
            ax.set_ylabel("nominal stress P33 [kPa]")
            ax.set_title(label, fontsize=10)
            ax.grid(alpha=0.3)
            if k == 0:
                ax.legend(frameon=False)
        fig.suptitle(f"mu = {self.mu:.4g} Pa, mu_v = {self.mu_v:.4g} Pa, tau_v = {self.tau_v:.4g} Pa s, "
                     f"RMS = {self.rms:.3g} Pa", fontsize=10)
        path = Path(path)
        fig.savefig(path, dpi=120)
        return path


# ------------------------------------------------------------------ input


def _column_index(names):
    """Positions of time, stretch, stress among header names (None where not named)."""
    found = []
    for aliases in _NAMES:
        hit = None
        for i, name in enumerate(names):
            key = name.strip().lower().split("[")[0].split("(")[0].strip().replace(" ", "_")
            if key in aliases or any(key.startswith(a) for a in aliases if len(a) > 2):
                hit = i
                break
        found.append(hit)
    return found


def _read_csv(path, label):
    with open(path) as fh:
        header = fh.readline()
    if "," in header:
        delim = ","
    elif ";" in header:
        delim = ";"
    else:
        delim = None
    names = [h for h in (header.split(delim) if delim else header.split()) if h.strip()]
    try:
        table = np.loadtxt(path, delimiter=delim, skiprows=1, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{label}: cannot read numbers below the header row ({exc})") from None
    if any(_is_number(h) for h in names):
        raise ValueError(f"{label}: the first row must be a header naming the columns {COLUMNS}")
    idx = _column_index(names)
    if all(i is None for i in idx):
        if table.shape[1] < 3:
            raise ValueError(f"{label}: {table.shape[1]} column(s), expected 3 ({', '.join(COLUMNS)})")
        return table[:, :3]
    missing = [COLUMNS[k] for k, i in enumerate(idx) if i is None]
    if missing:
        raise ValueError(f"{label}: missing column {', '.join(missing)} (header: {header.strip()!r})")
    if max(idx) >= table.shape[1]:
        raise ValueError(f"{label}: the header names more columns than the data rows hold")
    return table[:, idx]


def _is_number(text):
    try:
        float(text)
        return True
    except ValueError:
        return False


def _load(curve, label):
    if isinstance(curve, (str, os.PathLike)):
        return _read_csv(curve, label)
    try:
        arr = np.array(curve, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{label}: not a numeric table ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        hint = " (missing column?)" if arr.ndim == 2 and arr.shape[1] < 3 else ""
        raise ValueError(f"{label}: expected an (N, 3) table with columns {', '.join(COLUMNS)}, "
                         f"got shape {arr.shape}{hint}")
    return arr


def _validate(arr, label, hold_rise_tol):
    """Reject tables this model cannot produce, before any fitting."""
    if arr.shape[0] < 3:
        raise ValueError(f"{label}: at least 3 samples needed, got {arr.shape[0]}")
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(f"{label}: non-finite value ({arr[row, col]}) in column {COLUMNS[col]!r}, row {row}")
    t, lam, P = arr.T
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        i = int(np.flatnonzero(dt <= 0.0)[0]) + 1
        raise ValueError(f"{label}: time must increase strictly; row {i} has t = {t[i]:g} s after {t[i - 1]:g} s")
    if np.any(lam <= 0.0):
        raise ValueError(f"{label}: stretch must be > 0")
    peak = np.max(np.abs(P))
    if peak == 0.0:
        raise ValueError(f"{label}: the stress is zero throughout; nothing to fit")

    # How far the loading has been monotone away from lambda = 1: before a reversal,
    # the branch stress has the sign of the loading and only relaxes at fixed stretch.
    d = np.diff(lam)
    direction = np.sign(lam - 1.0)
    mono = np.ones(lam.size, dtype=bool)
    for i in range(1, lam.size):
        step_ok = d[i - 1] * direction[i] >= -HOLD_STRETCH_TOL or abs(d[i - 1]) <= HOLD_STRETCH_TOL
        mono[i] = mono[i - 1] and step_ok and (direction[i] == direction[i - 1] or direction[i - 1] == 0)

    wrong = mono & (np.abs(lam - 1.0) > 1e-3) & (P * direction < 0.0) & (np.abs(P) > SIGN_TOL * peak)
    if wrong.any():
        i = int(np.flatnonzero(wrong)[0])
        raise ValueError(f"{label}: stress {P[i]:.4g} Pa has the wrong sign for stretch {lam[i]:.4g} "
                         f"(row {i}); this model gives P33 of the sign of lambda - 1 under monotone loading")

    i = 0
    n = lam.size
    while i < n - 2:
        j = i + 1
        while j < n and abs(lam[j] - lam[i]) <= HOLD_STRETCH_TOL:
            j += 1
        if j - i >= 3 and mono[i]:
            hold = np.abs(P[i:j])
            q = max(1, (j - i) // 4)
            rise = (hold[-q:].mean() - hold[:q].mean()) / peak
            if rise > hold_rise_tol:
                raise ValueError(
                    f"{label}: the stress magnitude rises by {rise:.1%} of its peak during the hold at "
                    f"stretch {lam[i]:.4g} (t = {t[i]:g} to {t[j - 1]:g} s); after monotone loading a "
                    f"Maxwell-type solid can only relax at fixed stretch")
        i = j if j - i >= 3 else i + 1


# --------------------------------------------------------------- model


class _Model:
    """Branch responses b(t; c) (and db/dlog c) for all curves, cached at the last c."""

    def __init__(self, curves, model, max_dt, rtol):
        self.curves = curves
        self.model = model
        self.max_dt = max_dt
        self.rtol = rtol
        self._key = None
        self._grids = [self._grid(arr) for arr in curves] if model != "ode" else None

    def _grid(self, arr):
        t, lam = arr[:, 0], arr[:, 1]
        if self.max_dt is None:
            return t, lam, np.arange(t.size)
        sub = np.maximum(1, np.ceil(np.diff(t) / self.max_dt).astype(int))
        idx = np.concatenate(([0], np.cumsum(sub)))
        tf = np.concatenate([np.linspace(a, b, m, endpoint=False) for a, b, m in zip(t[:-1], t[1:], sub)]
                            + [t[-1:]])
        return tf, np.interp(tf, t, lam), idx

    def _stepped(self, c):
        out = []
        for tf, lamf, idx in self._grids:
            P = uniaxial_response(0.0, 1.0, 1.0 / (SQRT2 * c), tf, lamf, method=self.model)
            out.append(P[idx])
        return out

    def branch(self, logc, derivative, rtol=None):
        rtol = self.rtol if rtol is None else rtol
        key = (logc, derivative, rtol)
        if self._key == key:
            return self._value
        c = math.exp(logc)
        if self.model == "ode":
            res = [_branch_ode(c, arr[:, 0], arr[:, 1], rtol, 1e-13, sensitivity=derivative)
                   for arr in self.curves]
            b = [r[1] for r in res]
            db = [r[2] for r in res] if derivative else None
        else:
            b = self._stepped(c)
            db = None
            if derivative:
                h = 1e-4
                bp = self._stepped(c * math.exp(h))
                bm = self._stepped(c * math.exp(-h))
                db = [(p - m) / (2 * h) for p, m in zip(bp, bm)]
        self._key = key
        self._value = (b, db)
        return self._value


def _start(model, curves, scales, elastic):
    """Best (mu, mu_v, c) on a log grid of c, moduli by non-negative linear least squares."""
    t_all = [arr[:, 0] for arr in curves]
    dt_min = min(np.min(np.diff(t)) for t in t_all)
    span = max(t[-1] - t[0] for t in t_all)
    # relaxation time 1/(2c) from a tenth of the finest sampling to ten times the longest test
    T = np.geomspace(0.1 * dt_min, 10.0 * span, 17)
    best = None
    data = np.concatenate([arr[:, 2] / s for arr, s in zip(curves, scales)])
    for Tk in T:
        c = 1.0 / (2.0 * Tk)
        # the scan only ranks candidates: a loose tolerance is enough
        b, _ = model.branch(math.log(c), False, rtol=1e-6)
        A = np.column_stack((np.concatenate([a / s for a, s in zip(elastic, scales)]),
                             np.concatenate([bb / s for bb, s in zip(b, scales)])))
        coef, rnorm = nnls(A, data)
        if best is None or rnorm < best[0]:
            best = (rnorm, coef, c)
    _, (mu, mu_v), c = best
    floor = 1e-3 * max(mu, mu_v, 1e-300)
    return max(mu, floor), max(mu_v, floor), c


def calibrate_matrix(curves, x0=None, *, model="ode", max_dt=None, labels=None,
                     hold_rise_tol=HOLD_RISE_TOL, rtol=1e-9, max_nfev=200):
    """Fit (mu, mu_v, tau_v) of the matrix to uniaxial curves; returns a :class:`MatrixCalibration`.

    Parameters
    ----------
    curves : list
        Tables of (time s, stretch -, nominal stress Pa): (N, 3) arrays, or paths of
        CSV files with a header row (columns found by name - time, stretch or lambda,
        stress or P - else taken in that order).  Each starts from a relaxed state.
    x0 : (mu, mu_v, tau_v), optional
        Starting point (Pa, Pa, Pa s); by default found by a scan (module docstring).
    model : {"ode", "backward_euler", "exponential"}
        "ode" fits the continuous model (time-step independent); the other two fit the
        stepped update of the solver on the data instants, refined to ``max_dt``.
    hold_rise_tol : float
        Rise of |stress| during a hold after monotone loading (fraction of the
        curve's peak, mean of the last vs first quarter of the hold) above which the
        curve is rejected as impossible for this model.
    rtol : float
        Relative tolerance of the ODE integration (``model="ode"``).
    max_nfev : int
        Limit on model evaluations of the least-squares iteration.

    Raises
    ------
    ValueError
        Before fitting, for a malformed table (shape, missing column, NaN, time not
        strictly increasing) or one this model cannot produce (stress of the wrong
        sign under monotone loading, stress rising during a hold).
    CalibrationError
        If the least-squares iteration does not converge.
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if isinstance(curves, (str, os.PathLike)) or (isinstance(curves, np.ndarray) and curves.ndim == 2):
        curves = [curves]
    if len(curves) == 0:
        raise ValueError("no curves given")
    if labels is None:
        labels = [Path(c).name if isinstance(c, (str, os.PathLike)) else f"curve {k}" for k, c in enumerate(curves)]
    tables = []
    for k, (curve, label) in enumerate(zip(curves, labels)):
        name = f"curve {k} ({label})" if label != f"curve {k}" else label
        arr = _load(curve, name)
        _validate(arr, name, hold_rise_tol)
        tables.append(arr)

    n_data = sum(arr.shape[0] for arr in tables)
    if n_data <= 3:
        raise ValueError("need more than 3 samples in total to fit 3 parameters")
    scales = [np.max(np.abs(arr[:, 2])) for arr in tables]
    elastic = [arr[:, 1] - arr[:, 1] ** -2.0 for arr in tables]
    data = np.concatenate([arr[:, 2] / s for arr, s in zip(tables, scales)])
    mdl = _Model(tables, model, max_dt, rtol)

    if x0 is None:
        mu0, muv0, c0 = _start(mdl, tables, scales, elastic)
        x0 = (mu0, muv0, muv0 / (SQRT2 * c0))
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (3,) or not np.all(np.isfinite(x0)) or np.any(x0 <= 0.0):
        raise ValueError(f"x0 must be three positive numbers (mu, mu_v, tau_v), got {x0}")
    z0 = np.log(x0)

    def split(z):
        mu, mu_v, tau_v = np.exp(z)
        return mu, mu_v, z[1] - z[2] - math.log(SQRT2)

    def fun(z):
        mu, mu_v, logc = split(z)
        b, _ = mdl.branch(logc, True)
        return np.concatenate([(mu * a + mu_v * bb) / s for a, bb, s in zip(elastic, b, scales)]) - data

    def jac(z):
        mu, mu_v, logc = split(z)
        b, db = mdl.branch(logc, True)
        cols = []
        for a, bb, dbb, s in zip(elastic, b, db, scales):
            cols.append(np.column_stack((mu * a, mu_v * (bb + dbb), -mu_v * dbb)) / s)
        return np.vstack(cols)

    res = least_squares(fun, z0, jac=jac, bounds=(z0 - 30.0, z0 + 30.0), method="trf",
                        ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=max_nfev)
    if not res.success or res.status <= 0 or not np.all(np.isfinite(res.x)):
        mu, mu_v, tau_v = np.exp(res.x)
        raise CalibrationError(
            f"the fit did not converge after {res.nfev} evaluations ({res.message}); last iterate "
            f"mu = {mu:.4g} Pa, mu_v = {mu_v:.4g} Pa, tau_v = {tau_v:.4g} Pa s. Try another x0 or "
            f"check that the curves span rates around the relaxation time")
    if np.any(np.abs(res.x - z0) > 29.0):
        raise CalibrationError("the fit ran to the edge of the search box (a parameter went to 0 or "
                               "infinity): the curves do not determine all three parameters")

    mu, mu_v, tau_v = np.exp(res.x)
    J = res.jac
    dof = max(n_data - 3, 1)
    s2 = 2.0 * res.cost / dof
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.inf)
    se = np.exp(res.x) * np.sqrt(np.clip(np.diag(cov), 0.0, None))

    logc = split(res.x)[2]
    b, _ = mdl.branch(logc, True)
    fitted = [mu * a + mu_v * bb for a, bb in zip(elastic, b)]
    resid = np.concatenate([f - arr[:, 2] for f, arr in zip(fitted, tables)])
    rms = float(np.sqrt(np.mean(resid ** 2)))
    return MatrixCalibration(float(mu), float(mu_v), float(tau_v), float(se[0]), float(se[1]), float(se[2]),
                             rms, int(res.nfev), cov, tables, fitted, list(labels))


def rve_response(mu, mu_v, tau_v, table, rve, particle, solve_options=None):
    """Nominal stress P33 (Pa) of an RVE with the matrix (mu, mu_v, tau_v) at the instants of a
    (time, stretch, stress) table: one increment per sample interval, stress-free lateral faces."""
    from .loading import Step
    from .materials import Material
    from .solver import solve

    t, lam = table[:, 0], table[:, 1]
    steps = [Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, float(lam[i])]],
                  P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]], duration=float(t[i] - t[i - 1]), increments=1)
             for i in range(1, t.size)]
    matrix = Material(mu=mu, mu_v=mu_v, tau_v=tau_v)
    res = solve(rve, [matrix, particle], steps, **(solve_options or {}))
    return res.P_mech[:, 2, 2]


def calibrate_rve(curves, rve, particle, x0=None, *, solve_options=None, labels=None, max_nfev=60):
    """Fit the matrix (mu, mu_v, tau_v) so that a particle-filled RVE reproduces uniaxial curves.

    The slow path of :func:`calibrate_matrix`: every model evaluation is a full ``fftmre.solve`` of
    ``rve`` (matrix = phase 0, ``particle`` = phase 1) over each curve's instants, so use small
    grids and few samples. ``x0`` defaults to the homogeneous fit of the same curves (an upper
    bound of the matrix moduli, the particles stiffening the RVE). Jacobians by finite differences
    in the logarithms of the parameters. Returns a :class:`MatrixCalibration`.
    """
    if isinstance(curves, (str, os.PathLike)) or (isinstance(curves, np.ndarray) and curves.ndim == 2):
        curves = [curves]
    if labels is None:
        labels = [f"curve {k}" for k in range(len(curves))]
    tables = []
    for k, (curve, label) in enumerate(zip(curves, labels)):
        arr = _load(curve, label)
        _validate(arr, label, HOLD_RISE_TOL)
        if abs(arr[0, 1] - 1.0) > 1e-12:
            raise ValueError(f"{label}: an RVE curve must start from the undeformed state (stretch 1), "
                             f"got {arr[0, 1]}")
        tables.append(arr)
    if x0 is None:
        h = calibrate_matrix(tables)
        x0 = (h.mu, h.mu_v, h.tau_v)
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (3,) or not np.all(np.isfinite(x0)) or np.any(x0 <= 0.0):
        raise ValueError(f"x0 must be three positive numbers (mu, mu_v, tau_v), got {x0}")
    scales = [np.max(np.abs(arr[:, 2])) for arr in tables]
    data = np.concatenate([arr[:, 2] / sc for arr, sc in zip(tables, scales)])

    def model(z):
        mu, mu_v, tau_v = np.exp(z)
        return [rve_response(mu, mu_v, tau_v, arr, rve, particle, solve_options) for arr in tables]

    def fun(z):
        return np.concatenate([m / sc for m, sc in zip(model(z), scales)]) - data

    z0 = np.log(x0)
    res = least_squares(fun, z0, jac="2-point", diff_step=1e-4, method="trf", x_scale=1.0,
                        ftol=1e-8, xtol=1e-8, gtol=1e-8, max_nfev=max_nfev)
    if not res.success or not np.all(np.isfinite(res.x)):
        raise CalibrationError(f"the RVE fit did not converge after {res.nfev} evaluations ({res.message})")
    mu, mu_v, tau_v = np.exp(res.x)
    n_data = data.size
    s2 = 2.0 * res.cost / max(n_data - 3, 1)
    try:
        cov = s2 * np.linalg.inv(res.jac.T @ res.jac)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.inf)
    se = np.exp(res.x) * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    fitted = model(res.x)
    resid = np.concatenate([f - arr[:, 2] for f, arr in zip(fitted, tables)])
    return MatrixCalibration(float(mu), float(mu_v), float(tau_v), float(se[0]), float(se[1]), float(se[2]),
                             float(np.sqrt(np.mean(resid ** 2))), int(res.nfev), cov, tables, fitted,
                             list(labels))


__all__ = ["calibrate_matrix", "calibrate_rve", "rve_response", "MatrixCalibration", "CalibrationError"]
