"""Relaxation analysis of a stress-time (or stretch-time) history after a ramp.

The paper's figure 7 marks with an "x" the instant at which the stress of a
compression-relaxation test has "stabilized"; :func:`relaxation_time` turns that
into two numbers, both measured from the end of the ramp ``t0`` (the hold start):

**Definition A, settling time** ``t_relax``: the time after ``t0`` from which the
signal stays for good within ``band`` of its steady value ``s_inf``,

    t_relax = inf{T >= 0 : |s(t) - s_inf| <= band for every sample t >= t0 + T},

``band = tolerance * |s_inf|`` (1 % by default) unless an absolute ``band`` is given.
It reads the samples, no model: the crossing between the last sample outside the
band and the next one is interpolated linearly in ``log|s - s_inf|``, which is exact
for an exponential approach (linearly in ``s`` if the signal crosses ``s_inf``
between the two samples).  If the record ends before the signal settles, the
crossing is extrapolated with the fitted exponential of definition B
(``t_relax_source="fit"``): ``t_relax = tau ln(|s0 - s_inf_fit| / band)``; the
same is done when the noise of the samples (3 standard deviations, estimated
robustly from second differences) is wider than the band, where reading the
samples would only time the last noise spike.

The steady value is

* ``steady="last"``: the value at the end of the record, when the record is long
  enough, i.e. when the fitted exponential says that the transient left at the end
  is below a tenth of the band.  To average out noise it is the mean of the final
  samples that are settled in that sense, at most the last quarter of the hold
  (at least the final sample); it then differs from the asymptote by less than a
  tenth of the band;
* ``steady="fit"``: otherwise, the asymptote ``s_inf`` of the fitted exponential.

**Definition B, time constant** ``tau``: least-squares fit
(``scipy.optimize.curve_fit``, Levenberg-Marquardt) over the hold ``t >= t0`` of

    s(t) = s_inf + (s0 - s_inf) exp(-(t - t0)/tau)

with ``s0``, ``s_inf`` and ``tau`` free; ``tau_std`` is its standard error from the
covariance of the fit scaled by the residual variance (``absolute_sigma=False``).
For an exactly exponential signal and ``band = tolerance |s_inf|`` the two are
related by ``t_relax = tau ln(|s0 - s_inf| / (tolerance |s_inf|))`` (``0`` if the
signal starts inside the band), e.g. ``tau ln(100 |s0 - s_inf| / |s_inf|)`` at 1 %.

For the matrix of fftmre (neo-Hookean plus one Maxwell branch ``mu_v``, viscosity
``tau_v`` in Pa s, flow rule of docs/physics.md section 3) held at fixed strain, at small
strain ``tau = tau_v / (sqrt(2) mu_v)`` independently of ``mu`` (~0.102 s for Table 1);
at finite strain the decay is not exactly exponential and ``tau`` drifts from it.

End of the ramp: ``hold_start`` if given; else, with ``prescribed`` (the history of
the controlled quantity, e.g. the applied stretch, at the same instants), the first
sample of the final constant stretch of it; else the extremum of the signal, the
sample farthest from the first one (the stress peak of a ramp-and-hold).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.optimize import OptimizeWarning, curve_fit

KINDS = ("relaxation", "any")
MIN_HOLD_SAMPLES = 6
TAIL_FRACTION = 0.25
# the record counts as "long enough" when the fitted transient left at its end is
# below this fraction of the band
LAST_VALUE_MARGIN = 0.1
# the hold must last at least this many fitted time constants
MIN_HOLD_TAUS = 1.0
# relative change of the prescribed quantity that still counts as "held"
HOLD_RTOL = 1e-6
# definition A reads the fitted curve when NOISE_FACTOR * noise exceeds the band
NOISE_FACTOR = 3.0


@dataclass(frozen=True)
class Relaxation:
    """Result of :func:`relaxation_time` (times in the unit of ``t``, values in that of ``s``)."""

    t_relax: float        # definition A: settling time into the band, after hold_start
    tau: float            # definition B: fitted exponential time constant
    tau_std: float        # standard error of tau
    s_inf: float          # steady value used for definition A
    hold_start: float     # t0, end of the ramp
    s0: float = math.nan  # fitted value at t0
    s_inf_fit: float = math.nan  # fitted asymptote
    band: float = math.nan  # half-width of the band of definition A
    steady: str = "last"  # how s_inf was estimated: "last" (tail of the record) or "fit"
    t_relax_source: str = "data"  # "data" (samples) or "fit" (record ends before settling, or noise > band)
    noise: float = 0.0    # robust estimate of the noise of s during the hold


def _as_history(t, s, prescribed):
    t = np.asarray(t, dtype=float)
    s = np.asarray(s, dtype=float)
    if t.ndim != 1 or s.shape != t.shape:
        raise ValueError(f"t and s must be 1-D arrays of the same length, got shapes {t.shape} and {s.shape}")
    for name, arr in (("t", t), ("s", s)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise ValueError(f"{name} has a non-finite value ({arr[bad[0]]}) at index {bad[0]}: "
                             f"cannot analyse the history")
    if t.size and np.any(np.diff(t) <= 0.0):
        i = int(np.flatnonzero(np.diff(t) <= 0.0)[0]) + 1
        raise ValueError(f"t must increase strictly; t[{i}] = {t[i]:g} follows {t[i - 1]:g}")
    if prescribed is not None:
        prescribed = np.asarray(prescribed, dtype=float)
        if prescribed.shape != t.shape:
            raise ValueError(f"prescribed must have the shape of t {t.shape}, got {prescribed.shape}")
        bad = np.flatnonzero(~np.isfinite(prescribed))
        if bad.size:
            raise ValueError(f"prescribed has a non-finite value at index {bad[0]}")
    return t, s, prescribed


def _hold_index(t, s, hold_start, prescribed):
    """Index of the first sample of the hold."""
    if hold_start is not None:
        hold_start = float(hold_start)
        if not math.isfinite(hold_start) or hold_start < t[0] or hold_start >= t[-1]:
            raise ValueError(f"hold_start = {hold_start:g} lies outside the record [{t[0]:g}, {t[-1]:g})")
        # the first sample at or after hold_start (a tiny tolerance for round-off of t)
        return int(np.searchsorted(t, hold_start - 1e-12 * max(abs(hold_start), t[-1] - t[0])))
    if prescribed is not None:
        x = prescribed
        span = np.max(x) - np.min(x)
        if span == 0.0:
            raise ValueError("the prescribed history is constant: there is no ramp to end")
        moving = np.flatnonzero(np.abs(x - x[-1]) > HOLD_RTOL * span)
        return int(moving[-1]) + 1
    dev = np.abs(s - s[0])
    i = int(np.argmax(dev))
    if dev[i] == 0.0:
        raise ValueError("the signal is constant: no ramp and nothing to relax")
    if i == s.size - 1:
        raise ValueError("the signal departs farthest from its first value at the end of the record, so no "
                         "ramp end (stress extremum) can be found: the signal never relaxes back (a rising "
                         "stress under relaxation?), or it keeps moving in the ramp's direction (creep); "
                         "pass hold_start or the prescribed history")
    return i


def _noise(y):
    """Robust estimate of white noise from second differences (var of d2 = 6 sigma^2)."""
    if y.size < 3:
        return 0.0
    d2 = np.diff(y, 2)
    return 1.4826 * float(np.median(np.abs(d2))) / math.sqrt(6.0)


def _fit(x, y, y0, yend):
    """Fit y = s_inf + a exp(-x/tau) on x >= 0; returns (s_inf, a, tau, std of tau, std of s_inf).

    Solved in scaled units (x / x_end, (y - y_end)/|y0 - y_end|) with log(tau) as the
    unknown (positivity); standard errors by the delta method from curve_fit's covariance."""
    scale = abs(y0 - yend)
    xs = x[-1]
    u = x / xs
    z = (y - yend) / scale
    # start: asymptote at the last sample, time constant from the 1/e point
    target = abs(z[0]) * math.exp(-1.0)
    below = np.flatnonzero(np.abs(z) <= target)
    T0 = u[below[0]] if below.size and u[below[0]] > 0 else 0.3
    T0 = min(max(T0, 0.5 * u[1]), 10.0)

    def model(u, c, a, q):
        return c + a * np.exp(-u * np.exp(-q))

    def jac(u, c, a, q):
        e = np.exp(-u * np.exp(-q))
        return np.column_stack((np.ones_like(u), e, a * e * u * np.exp(-q)))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptimizeWarning)
        try:
            p, cov = curve_fit(model, u, z, p0=(0.0, z[0], math.log(T0)), jac=jac, method="lm",
                               xtol=1e-13, ftol=1e-13, gtol=1e-13, maxfev=2000)
        except (RuntimeError, ValueError) as exc:
            raise ValueError(f"the exponential fit of the hold did not converge ({exc})") from None
    c, a, q = p
    if not np.all(np.isfinite(p)):
        raise ValueError("the exponential fit of the hold gave non-finite parameters")
    tau = math.exp(q) * xs
    cov = np.asarray(cov, dtype=float)
    finite = bool(np.all(np.isfinite(cov)))
    tau_std = tau * math.sqrt(max(cov[2, 2], 0.0)) if finite else math.inf
    c_std = scale * math.sqrt(max(cov[0, 0], 0.0)) if finite else math.inf
    return yend + c * scale, a * scale, tau, tau_std, c_std


def relaxation_time(t, s, hold_start=None, tolerance=0.01, *, prescribed=None, band=None,
                    kind="relaxation"):
    """Characteristic relaxation time of ``s(t)`` after a ramp; returns a :class:`Relaxation`.

    Parameters
    ----------
    t, s : (N,) arrays
        Strictly increasing instants and the signal (e.g. the average nominal stress
        ``res.P[:, 2, 2]`` of a compression-relaxation test, or a stretch).
    hold_start : float, optional
        End of the ramp ``t0``; by default detected (module docstring).
    tolerance : float
        Relative half-width of the band of definition A (0.01: within 1 % of ``s_inf``).
    prescribed : (N,) array, optional
        History of the controlled quantity, used to find the end of the ramp.
    band : float, optional
        Absolute half-width of the band instead of ``tolerance * |s_inf|`` (needed when
        the signal relaxes to zero).
    kind : {"relaxation", "any"}
        "relaxation" (default): ``|s|`` must decrease during the hold, as the stress of
        a Maxwell-type solid held at fixed strain after monotone loading does;
        "any": a monotone approach to a steady state from either side (creep of a
        stretch, say).

    Raises
    ------
    ValueError
        On a history that cannot be analysed: non-finite or misshaped input, time not
        increasing, no ramp end, fewer than 6 samples in the hold, a hold shorter than
        one fitted time constant, a signal that does not change, that does not
        approach its steady value monotonically, or (``kind="relaxation"``) whose
        magnitude grows during the hold; or a fit that does not converge.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if not (tolerance > 0.0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance must be a positive number, got {tolerance!r}")
    if band is not None and not (band > 0.0 and math.isfinite(band)):
        raise ValueError(f"band must be a positive number, got {band!r}")
    t, s, prescribed = _as_history(t, s, prescribed)
    if t.size < MIN_HOLD_SAMPLES:
        raise ValueError(f"history too short: {t.size} samples, at least {MIN_HOLD_SAMPLES} needed")

    i0 = _hold_index(t, s, hold_start, prescribed)
    th, sh = t[i0:], s[i0:]
    if th.size < MIN_HOLD_SAMPLES:
        raise ValueError(f"hold too short: {th.size} samples after the ramp end t0 = {t[i0]:g}, "
                         f"at least {MIN_HOLD_SAMPLES} needed")
    t0 = float(hold_start) if hold_start is not None else float(th[0])
    x = th - t0

    scale = max(float(np.max(np.abs(sh))), 1e-300)
    sigma = _noise(sh)
    change = abs(sh[0] - sh[-1])
    if change <= 8.0 * sigma + 1e-12 * scale:
        raise ValueError(f"the signal does not change during the hold (from {sh[0]:.6g} to {sh[-1]:.6g}, "
                         f"noise ~{sigma:.3g}): nothing relaxes")

    # the approach must be monotone (up to noise, and to fluctuations inside the band)
    end = sh[-1]
    slack = max(8.0 * sigma, 0.5 * (band if band is not None else tolerance * abs(end))) + 1e-12 * scale
    direction = math.copysign(1.0, end - sh[0])
    w = direction * sh
    drawdown = np.maximum.accumulate(w) - w
    k = int(np.argmax(drawdown))
    if drawdown[k] > slack:
        raise ValueError(f"the signal does not approach a steady value monotonically: at t = {th[k]:g} it "
                         f"has moved back by {drawdown[k]:.4g} against the direction of relaxation "
                         f"(tolerated {slack:.3g})")
    if kind == "relaxation" and abs(end) > abs(sh[0]) + slack:
        raise ValueError(f"the magnitude of the signal rises during the hold (from {sh[0]:.6g} at t0 = {t0:g} "
                         f"to {end:.6g}): a stress held at fixed strain can only relax; pass kind='any' "
                         f"for a creep-type history")

    s_inf_fit, amp, tau, tau_std, s_inf_std = _fit(x, sh, sh[0], sh[-1])
    s0 = s_inf_fit + amp
    hold = x[-1]
    if tau > hold / MIN_HOLD_TAUS:
        raise ValueError(f"record too short: the hold lasts {hold:.4g} after t0 = {t0:g}, less than "
                         f"{MIN_HOLD_TAUS:g} fitted time constant (tau = {tau:.4g}); the steady value "
                         f"cannot be estimated")

    # steady value: the tail of the record if it has settled, else the fitted asymptote
    band_fit = band if band is not None else tolerance * abs(s_inf_fit)
    settled = np.abs(amp) * np.exp(-x / tau) <= LAST_VALUE_MARGIN * band_fit
    if settled[-1]:
        n_tail = max(1, min(int(np.count_nonzero(settled)), int(TAIL_FRACTION * th.size)))
        s_inf = float(np.mean(sh[-n_tail:]))
        steady = "last"
    else:
        s_inf = s_inf_fit
        steady = "fit"
    width = band if band is not None else tolerance * abs(s_inf)
    if band is None and not width > max(3.0 * s_inf_std, 1e-9 * scale):
        if abs(s_inf) <= 3.0 * max(s_inf_std, 1e-9 * scale):
            raise ValueError(f"the steady value ({s_inf:.3g}) is zero to within its uncertainty "
                             f"({max(s_inf_std, 1e-9 * scale):.3g}), so a band relative to it is meaningless; "
                             f"pass an absolute band")
        raise ValueError(f"the {tolerance:.0%} band around the steady value {s_inf:.4g} (+-{width:.3g}) is narrower "
                         f"than three standard deviations of the fitted steady value ({s_inf_std:.3g}): record "
                         f"a longer or denser hold, or pass a wider tolerance or an absolute band")

    d = sh - s_inf
    outside = np.flatnonzero(np.abs(d) > width)
    source = "data"
    if outside.size and (outside[-1] == d.size - 1 or NOISE_FACTOR * sigma > width):
        # the band is not reached within the record, or noise blurs it: read the fitted curve
        source = "fit"
        t_relax = tau * math.log(abs(amp) / width) if abs(amp) > width else 0.0
    elif outside.size == 0:
        t_relax = 0.0
    else:
        j = int(outside[-1])
        da, db = d[j], d[j + 1]
        if db != 0.0 and (da > 0.0) == (db > 0.0):
            frac = (math.log(abs(da)) - math.log(width)) / (math.log(abs(da)) - math.log(abs(db)))
        else:
            frac = (da - math.copysign(width, da)) / (da - db)
        t_relax = float(x[j] + frac * (x[j + 1] - x[j]))

    return Relaxation(t_relax=float(t_relax), tau=float(tau), tau_std=float(tau_std), s_inf=float(s_inf),
                      hold_start=t0, s0=float(s0), s_inf_fit=float(s_inf_fit), band=float(width),
                      steady=steady, t_relax_source=source, noise=float(sigma))


__all__ = ["relaxation_time", "Relaxation"]
