"""Homogeneous uniaxial material point and the calibration of the matrix parameters."""

import numpy as np
import pytest

from fftmre.calibrate import CalibrationError, calibrate_matrix
from fftmre.materialpoint import uniaxial_ode, uniaxial_response

MU, MU_V, TAU_V = 1.03e3, 1.52e3, 0.22e3      # paper, Table 1
RELAX = TAU_V / (np.sqrt(2) * MU_V)           # ~0.1 s
METHODS = ["backward_euler", "exponential"]


def compression(rate, n=101):
    t = np.linspace(0.0, 0.2 / rate, n)
    return t, 1.0 - rate * t


def relaxation(dt=None, t_hold=3.0):
    """To 0.95 in 0.1 s, then hold (docs/physics.md section 7.6)."""
    if dt is None:
        t = np.concatenate((np.linspace(0.0, 0.1, 21), np.linspace(0.1, t_hold, 146)[1:]))
    else:
        t = np.arange(0.0, t_hold + 1e-12, dt)
    return t, np.where(t < 0.1, 1.0 - 0.5 * t, 0.95)


def synthetic_curves(seed=2024, noise=0.01):
    rng = np.random.default_rng(seed)
    curves = []
    for t, lam in [compression(0.01), compression(0.1), compression(1.0), relaxation()]:
        P = uniaxial_ode(MU, MU_V, TAU_V, t, lam)
        curves.append(np.column_stack((t, lam, P * (1.0 + noise * rng.standard_normal(t.size)))))
    return curves


@pytest.mark.parametrize("method", METHODS)
def test_stepped_response_converges_to_ode_at_first_order(method):
    dts = [0.02, 0.01, 0.005, 0.0025]
    errors = []
    for dt in dts:
        t, lam = relaxation(dt, t_hold=1.0)
        P = uniaxial_response(MU, MU_V, TAU_V, t, lam, method=method)
        P_ref = uniaxial_ode(MU, MU_V, TAU_V, t, lam)
        errors.append(np.abs(P - P_ref).max() / np.abs(P_ref).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    print(f"\n{method}: max rel. error of P33 vs solve_ivp for dt = {dts}: "
          f"{', '.join(f'{e:.3e}' for e in errors)}; observed orders {np.round(orders, 3)}")
    assert np.all((orders > 0.8) & (orders < 1.2))


@pytest.mark.parametrize("method", METHODS + ["ode"])
def test_long_time_limit_is_the_elastic_answer(method):
    t = np.concatenate((np.linspace(0.0, 0.2, 41), np.linspace(0.2, 0.2 + 60 * RELAX, 400)[1:]))
    lam = np.where(t < 0.2, 1.0 - t, 0.8)
    if method == "ode":
        P = uniaxial_ode(MU, MU_V, TAU_V, t, lam)
    else:
        P = uniaxial_response(MU, MU_V, TAU_V, t, lam, method=method)
    elastic = MU * (0.8 - 0.8 ** -2)
    assert abs(P[-1] / elastic - 1.0) < 1e-9
    assert abs(P[40] / elastic - 1.0) > 0.1    # far from relaxed at the end of the ramp


@pytest.mark.parametrize("method", METHODS + ["ode"])
def test_fast_ramp_is_the_instantaneous_answer(method):
    t_ramp = 1e-6 * RELAX
    t = np.linspace(0.0, t_ramp, 11)
    lam = 1.0 - 0.2 * t / t_ramp
    if method == "ode":
        P = uniaxial_ode(MU, MU_V, TAU_V, t, lam)
    else:
        P = uniaxial_response(MU, MU_V, TAU_V, t, lam, method=method)
    instantaneous = (MU + MU_V) * (lam - lam ** -2)
    assert P[0] == 0.0
    assert np.abs(P[1:] / instantaneous[1:] - 1.0).max() < 1e-5


def test_calibration_recovers_paper_parameters(tmp_path):
    curves = synthetic_curves()
    # half of them through CSV files with a header, columns in another order
    paths = []
    for k, arr in enumerate(curves[2:]):
        path = tmp_path / f"curve{k}.csv"
        np.savetxt(path, arr[:, [2, 0, 1]], delimiter=",", header="stress [Pa],time [s],stretch [-]",
                   comments="")
        paths.append(path)
    fit = calibrate_matrix(curves[:2] + paths)
    truth = {"mu": MU, "mu_v": MU_V, "tau_v": TAU_V}
    rel = {k: getattr(fit, k) / v - 1.0 for k, v in truth.items()}
    print(f"\ncalibration, 1 % noise: relative errors "
          + ", ".join(f"{k} {v:+.2%} (se {getattr(fit, k + '_se') / truth[k]:.2%})" for k, v in rel.items())
          + f"; RMS {fit.rms:.3g} Pa; {fit.nfev} evaluations")
    assert all(abs(v) < 0.02 for v in rel.values())
    # the standard errors describe the scatter: the truth lies within 4 of them
    assert all(abs(getattr(fit, k) - v) < 4 * getattr(fit, k + "_se") for k, v in truth.items())
    # the residual is the noise (1 % of stresses up to ~1.3 kPa), not a misfit
    assert 2.0 < fit.rms < 10.0
    out = fit.plot(tmp_path / "fit.png")
    assert out.stat().st_size > 10_000


def test_calibration_rejects_rising_relaxation():
    t, lam = relaxation()
    P = uniaxial_ode(MU, MU_V, TAU_V, t, lam)
    hold = t > 0.1
    P[hold] = P[hold][0] * (1.0 + 0.3 * (t[hold] - 0.1) / (t[-1] - 0.1))   # |P| grows by 30 %
    curves = synthetic_curves()[:3] + [np.column_stack((t, lam, P))]
    with pytest.raises(ValueError, match=r"curve 3: the stress magnitude rises by .* during the hold"):
        calibrate_matrix(curves)


def test_calibration_rejects_malformed_curves(tmp_path):
    good = synthetic_curves()[1]
    bad_nan = good.copy()
    bad_nan[5, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        calibrate_matrix([bad_nan])
    bad_time = good.copy()
    bad_time[[10, 11], 0] = bad_time[[11, 10], 0]
    with pytest.raises(ValueError, match="time must increase strictly; row 11"):
        calibrate_matrix([bad_time])
    with pytest.raises(ValueError, match=r"expected an \(N, 3\) table.*missing column"):
        calibrate_matrix([good[:, :2]])
    bad_sign = good.copy()
    bad_sign[:, 2] *= -1.0
    with pytest.raises(ValueError, match="wrong sign"):
        calibrate_matrix([bad_sign])
    path = tmp_path / "two_columns.csv"
    np.savetxt(path, good[:, [0, 2]], delimiter=",", header="time,stress", comments="")
    with pytest.raises(ValueError, match="missing column stretch"):
        calibrate_matrix([path])


def test_calibration_reports_non_convergence():
    with pytest.raises(CalibrationError, match="did not converge after 1 evaluations"):
        calibrate_matrix(synthetic_curves(), max_nfev=1)


def test_rve_calibration_recovers_the_matrix_of_a_laminate():
    """Slow path: synthetic curves of a particle-filled RVE at two rates give back the matrix."""
    import fftmre
    from fftmre.calibrate import calibrate_rve, rve_response

    phase = np.zeros((2, 2, 4), int)
    phase[:, :, 3] = 1  # layers normal to the load: a stiff layer in series with the matrix
    particle = fftmre.Material(mu=20e3)
    true = (1.0e3, 1.5e3, 0.2e3)
    curves = []
    for t_end in (0.05, 0.5):
        t = np.linspace(0.0, t_end, 6)
        lam = 1.0 - 0.1 * t / t_end
        table = np.column_stack((t, lam, np.zeros_like(t)))
        table[:, 2] = rve_response(*true, table, phase, particle)
        curves.append(table)
    fit = calibrate_rve(curves, phase, particle, x0=(1.5e3, 1.0e3, 0.3e3))
    assert fit.mu == pytest.approx(true[0], rel=0.02)
    assert fit.mu_v == pytest.approx(true[1], rel=0.02)
    assert fit.tau_v == pytest.approx(true[2], rel=0.02)
