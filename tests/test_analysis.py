"""Relaxation analysis (fftmre.analysis.relaxation_time): exact exponentials, noise, the closed
form of the settling time, histories that cannot be analysed, and the viscoelastic material point.

Model relation checked here (fftmre's matrix: neo-Hookean ``mu`` plus one Maxwell branch
``mu_v`` with viscosity ``tau_v`` in Pa s, D_v = dev(sigma_v)/(sqrt(2) tau_v)): linearizing
the flow rule at fixed strain, the elastic strain of the branch obeys
d(e_e)/dt = -(sqrt(2) mu_v/tau_v) e_e, so the stress relaxes with the time constant

    tau = tau_v / (sqrt(2) mu_v)        (0.1023 s for Table 1; tau_v itself is not a time)

exactly at small strain and for any ``mu``; the backward-Euler update with step dt decays by
1/(1 + dt/tau) per step, i.e. with the time constant dt / ln(1 + dt/tau).
"""
import math

import numpy as np
import pytest

from fftmre.analysis import Relaxation, relaxation_time
from fftmre.calibrate import uniaxial_response
from fftmre.materialpoint import uniaxial_ode

MU, MU_V, TAU_V = 1.03e3, 1.52e3, 0.22e3          # Table 1 (Pa, Pa, Pa s)
TAU_SMALL = TAU_V / (math.sqrt(2.0) * MU_V)        # small-strain relaxation time (s)


def ramp_hold(tau, s_inf, amp, t0=0.2, hold_taus=12.0, n_ramp=41, n_hold=3001):
    """Linear ramp from 0 to s0 = s_inf + amp on [0, t0], then s_inf + amp exp(-(t - t0)/tau).

    t0 is a sample, so the peak detection finds it exactly."""
    t = np.concatenate([np.linspace(0.0, t0, n_ramp), t0 + np.linspace(0.0, hold_taus * tau, n_hold)[1:]])
    s = np.where(t <= t0, (s_inf + amp) * t / t0, s_inf + amp * np.exp(-(t - t0) / tau))
    lam = np.where(t <= t0, 1.0 - 0.05 * t / t0, 0.95)
    return t, s, lam


# --------------------------------------------------------- exact exponentials


@pytest.mark.parametrize("tau, s_inf, amp", [(0.37, 1.0, 2.0), (0.1, -350.0, -120.0), (5.0, 2e-3, 4e-3),
                                             (0.02, 7.0, 0.5)])
def test_noiseless_exponential_recovered(tau, s_inf, amp):
    t, s, lam = ramp_hold(tau, s_inf, amp)
    r = relaxation_time(t, s)
    assert isinstance(r, Relaxation)
    assert r.hold_start == pytest.approx(0.2, abs=1e-15)
    assert r.tau == pytest.approx(tau, rel=1e-6)
    assert r.s_inf_fit == pytest.approx(s_inf, rel=1e-6)
    assert r.s0 == pytest.approx(s_inf + amp, rel=1e-6)
    assert r.steady == "last" and r.t_relax_source == "data"
    # a noiseless fit has a vanishing standard error
    assert 0.0 <= r.tau_std < 1e-6 * tau


def test_ramp_end_detection_agrees():
    """Stress peak, prescribed stretch history and an explicit hold_start give the same analysis."""
    t, s, lam = ramp_hold(0.37, 1.0, 2.0)
    a = relaxation_time(t, s)
    b = relaxation_time(t, s, prescribed=lam)
    c = relaxation_time(t, s, hold_start=0.2)
    for r in (b, c):
        assert r.hold_start == a.hold_start
        assert r.tau == pytest.approx(a.tau, rel=1e-12)
        assert r.t_relax == pytest.approx(a.t_relax, rel=1e-12)


def test_hold_start_between_samples_is_the_time_origin():
    """An explicit hold_start off the grid is the t0 of the model: s0 is the value there."""
    tau, t0 = 0.3, 0.2
    t = np.linspace(0.0, 5.0, 2001) + 0.00037
    s = 1.0 + 2.0 * np.exp(-(t - t0) / tau)
    r = relaxation_time(t, s, hold_start=t0)
    assert r.hold_start == t0
    assert r.s0 == pytest.approx(3.0, rel=1e-6)
    assert r.tau == pytest.approx(tau, rel=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_exponential_within_3_percent(seed):
    """1 % noise (of the peak stress), seeded: tau within 3 %, its standard error consistent."""
    tau = 0.37
    t, s, lam = ramp_hold(tau, 1.0, 2.0, hold_taus=10.0, n_hold=801)
    rng = np.random.default_rng(seed)
    noisy = s + 0.01 * np.max(np.abs(s)) * rng.standard_normal(s.size)
    r = relaxation_time(t, noisy, hold_start=0.2)
    assert abs(r.tau - tau) < 0.03 * tau
    assert 0.0 < r.tau_std < 0.03 * tau
    assert abs(r.tau - tau) < 4.0 * r.tau_std
    # noise (3 sigma = 9 %) much wider than the 1 % band: the settling time comes from the fit
    assert r.t_relax_source == "fit"
    assert r.noise == pytest.approx(0.03, rel=0.2)
    assert r.t_relax == pytest.approx(tau * math.log(100 * 2.0), rel=0.05)


# ------------------------------------------------ closed form of definition A


@pytest.mark.parametrize("tolerance", [0.01, 0.05])
def test_settling_time_closed_form_fitted_asymptote(tolerance):
    """Record of 4 tau: the steady value is the fitted asymptote (exact for an exponential) and the
    settling time is tau ln(|s0 - s_inf| / (tolerance |s_inf|)), read from the samples."""
    tau, s_inf, amp = 0.37, 1.0, 0.3
    t, s, _ = ramp_hold(tau, s_inf, amp, hold_taus=4.0, n_hold=401)
    r = relaxation_time(t, s, tolerance=tolerance)
    assert r.steady == "fit" and r.t_relax_source == "data"
    assert r.s_inf == pytest.approx(s_inf, rel=1e-9)
    exact = tau * math.log(abs(amp) / (tolerance * abs(s_inf)))
    assert r.t_relax == pytest.approx(exact, rel=1e-6)
    if tolerance == 0.01:
        assert r.t_relax == pytest.approx(tau * math.log(100 * abs(amp) / abs(s_inf)), rel=1e-6)


def test_settling_time_extrapolated_when_record_ends_before_settling():
    tau, s_inf, amp = 0.37, -1.0, -2.0
    t, s, _ = ramp_hold(tau, s_inf, amp, hold_taus=4.0, n_hold=401)
    r = relaxation_time(t, s)
    assert r.steady == "fit" and r.t_relax_source == "fit"
    assert r.t_relax > 4.0 * tau
    assert r.t_relax == pytest.approx(tau * math.log(100 * 2.0), rel=1e-6)


@pytest.mark.parametrize("s_true, amp", [(1.0, 2.0), (-1.0, -0.6)])
def test_settling_time_closed_form_last_value(s_true, amp):
    """Long record: s_inf is the settled tail of the record, off the asymptote by delta; the band
    |s - s_inf| <= tol |s_inf| is then left for good when amp e^(-T/tau) - delta = sign(amp) tol |s_inf|:

        T = tau ln(amp / (delta + sign(amp) tol |s_inf|)),   delta = s_inf - s_inf_true."""
    tau = 0.37
    t, s, _ = ramp_hold(tau, s_true, amp, hold_taus=12.0)
    r = relaxation_time(t, s)
    assert r.steady == "last"
    delta = r.s_inf - s_true
    assert delta * amp >= 0.0                    # the tail lies on the side the signal comes from
    assert abs(delta) <= 0.1 * 0.01 * abs(r.s_inf)  # within a tenth of the band
    exact = tau * math.log(amp / (delta + math.copysign(0.01 * abs(r.s_inf), amp)))
    assert r.t_relax == pytest.approx(exact, rel=1e-6)
    assert r.band == pytest.approx(0.01 * abs(r.s_inf), rel=1e-15)


def test_settling_time_zero_when_inside_band_from_start():
    t, s, _ = ramp_hold(0.37, 1.0, 0.005, hold_taus=12.0)
    r = relaxation_time(t, s, hold_start=0.2)
    assert r.t_relax == 0.0
    assert r.tau == pytest.approx(0.37, rel=1e-5)


def test_absolute_band_for_relaxation_to_zero():
    tau = 0.5
    t, s, _ = ramp_hold(tau, 0.0, 3.0, hold_taus=30.0)
    with pytest.raises(ValueError, match="band"):
        relaxation_time(t, s)
    r = relaxation_time(t, s, band=0.03)
    assert r.t_relax == pytest.approx(tau * math.log(3.0 / 0.03), rel=1e-5)


# --------------------------------------------------- histories that cannot be analysed


def test_rising_stress_under_relaxation_raises():
    tau = 0.37
    t, s, lam = ramp_hold(tau, 3.0, -2.0)          # 1 at the ramp end, then rising to 3
    with pytest.raises(ValueError, match="end of the record"):
        relaxation_time(t, s)                      # no stress peak
    with pytest.raises(ValueError, match="rises"):
        relaxation_time(t, s, prescribed=lam)
    with pytest.raises(ValueError, match="rises"):
        relaxation_time(t, -s, hold_start=0.2)     # compression alike
    # the same curve is a legitimate creep-type approach when asked for one
    r = relaxation_time(t, s, hold_start=0.2, kind="any")
    assert r.tau == pytest.approx(tau, rel=1e-6)


def test_non_monotone_hold_raises():
    t, s, lam = ramp_hold(0.37, 1.0, 2.0)
    x = np.clip(t - 0.2, 0.0, None)
    wobbly = s + np.where(t > 0.2, 0.5 * np.sin(2 * np.pi * x / 0.8) * np.exp(-x / 2.0), 0.0)
    with pytest.raises(ValueError, match="monotonically"):
        relaxation_time(t, wobbly, hold_start=0.2)
    overshoot = np.where(t > 0.2, 1.0 + 2.0 * np.exp(-x / 0.37) * np.cos(x / 0.37), s)
    with pytest.raises(ValueError, match="monotonically"):
        relaxation_time(t, overshoot, hold_start=0.2)


@pytest.mark.parametrize("where", ["s", "t"])
def test_nan_raises(where):
    t, s, _ = ramp_hold(0.37, 1.0, 2.0)
    (s if where == "s" else t)[500] = np.nan
    with pytest.raises(ValueError, match="non-finite.*index 500"):
        relaxation_time(t, s)


def test_too_short_raises():
    t, s, _ = ramp_hold(0.37, 1.0, 2.0)
    with pytest.raises(ValueError, match="too short"):
        relaxation_time(t[:5], s[:5])
    with pytest.raises(ValueError, match="hold too short"):
        relaxation_time(t[:44], s[:44])            # 4 samples after the ramp
    t, s, _ = ramp_hold(0.37, 1.0, 2.0, hold_taus=0.5, n_hold=200)
    with pytest.raises(ValueError, match="record too short"):
        relaxation_time(t, s)


def test_malformed_histories_raise():
    t, s, lam = ramp_hold(0.37, 1.0, 2.0)
    with pytest.raises(ValueError, match="same length"):
        relaxation_time(t, s[:-1])
    with pytest.raises(ValueError, match="increase strictly"):
        relaxation_time(t[::-1], s)
    with pytest.raises(ValueError, match="constant"):
        relaxation_time(t, np.full_like(t, 2.0))
    with pytest.raises(ValueError, match="does not change"):
        relaxation_time(t, np.where(t < 0.2, 3.0 * t / 0.2, 3.0))   # elastic: nothing relaxes
    with pytest.raises(ValueError, match="prescribed history is constant"):
        relaxation_time(t, s, prescribed=np.ones_like(t))
    with pytest.raises(ValueError, match="outside the record"):
        relaxation_time(t, s, hold_start=t[-1] + 1.0)
    with pytest.raises(ValueError, match="kind"):
        relaxation_time(t, s, kind="creep")


# ------------------------------------------------------ viscoelastic material point


def paper_ramp_hold(strain, ramp=0.1, hold=2.0, n_ramp=51, n_hold=2001):
    """Compression ramp lambda: 1 -> 1 - strain on [0, ramp], then held (paper section 4.2)."""
    t = np.concatenate([np.linspace(0.0, ramp, n_ramp), ramp + np.linspace(0.0, hold, n_hold)[1:]])
    lam = np.where(t < ramp, 1.0 - strain * t / ramp, 1.0 - strain)
    return t, lam


def test_material_point_small_strain_relaxation_time_is_tau_v_over_sqrt2_mu_v():
    t, lam = paper_ramp_hold(1e-4)
    P = uniaxial_ode(MU, MU_V, TAU_V, t, lam)
    r = relaxation_time(t, P)
    assert r.hold_start == pytest.approx(0.1, abs=1e-15)
    assert r.tau == pytest.approx(TAU_SMALL, rel=1e-4)
    # the equilibrium branch is what remains: P33 = mu (lambda - lambda^-2)
    lam_end = lam[-1]
    assert r.s_inf == pytest.approx(MU * (lam_end - lam_end ** -2), rel=1e-4)
    # and the 1 % settling time is that of the exponential
    assert r.t_relax == pytest.approx(r.tau * math.log(abs(r.s0 - r.s_inf) / r.band), rel=1e-3)


def test_material_point_relaxation_time_independent_of_mu():
    """At fixed (fully prescribed, incompressible) strain only the branch relaxes: tau does not
    depend on the equilibrium modulus, at any strain."""
    t, lam = paper_ramp_hold(0.05)
    taus = [relaxation_time(t, uniaxial_ode(mu, MU_V, TAU_V, t, lam)).tau for mu in (0.1 * MU, MU, 10 * MU)]
    assert taus[0] == pytest.approx(taus[1], rel=1e-7)
    assert taus[2] == pytest.approx(taus[1], rel=1e-7)


def test_material_point_finite_strain_drift_is_first_order():
    """At finite strain the decay is not exactly exponential: tau drifts from TAU_SMALL by O(strain)
    (measured: about +0.29 strain in compression); the paper's 5 % compression stays within 3 %."""
    drift = {}
    for strain in (1e-3, 1e-2, 0.05):
        t, lam = paper_ramp_hold(strain)
        drift[strain] = relaxation_time(t, uniaxial_ode(MU, MU_V, TAU_V, t, lam)).tau / TAU_SMALL - 1.0
    assert 0.0 < drift[0.05] < 0.03
    assert drift[1e-2] / drift[1e-3] == pytest.approx(10.0, rel=0.05)


@pytest.mark.parametrize("method", ["backward_euler", "exponential"])
def test_stepped_material_point_relaxes_with_discrete_time_constant(method):
    """The solver's kernel on a coarse grid (dt = tau/10) decays by 1/(1 + dt/tau) per step at small
    strain, a time constant dt/ln(1 + dt/tau), 4.9 % above tau: the analysis resolves the difference."""
    dt = TAU_SMALL / 10.0
    n_hold = int(round(2.0 / dt))
    t = np.concatenate([np.linspace(0.0, 0.1, 11), 0.1 + dt * np.arange(1, n_hold + 1)])
    lam = np.where(t < 0.1, 1.0 - 1e-4 * t / 0.1, 1.0 - 1e-4)
    P = uniaxial_response(MU, MU_V, TAU_V, t, lam, method=method)
    r = relaxation_time(t, P, prescribed=lam)
    discrete = dt / math.log1p(dt / TAU_SMALL)
    assert r.tau == pytest.approx(discrete, rel=2e-4)
    assert abs(r.tau / TAU_SMALL - 1.0) > 0.04
