"""The physical cause of a stop, measured (fftmre.solver.diagnosis), and the imperfection option."""
import warnings

import numpy as np
import pytest

import fftmre
from fftmre.options import OptionError
from fftmre.solver.diagnosis import bifurcation_from_history, particle_gap, shear_compliance_change
from fftmre.solver.errors import NewtonFailure

MATRIX = fftmre.Material(mu=1.0e3)
RIGID = fftmre.Material(mu=8.0e7 * 1.0e3)
X = "x"


def uniaxial(F33, increments, P13=0.0):
    return [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, F33]],
                        P=[[0, 0, P13], ["x", 0, 0], ["x", "x", "x"]], increments=increments)]


def test_a_stop_at_contact_names_it_with_the_gap_in_voxels_and_the_contact_load():
    """SC 30 %, 8^3, rigid particles, F33 -> 0.8 in one increment that cannot converge (one Newton
    step): the attempt's Fbar, diag(0.8^-1/2, 0.8^-1/2, 0.8), brings the particle within 0.8 - 2 r of
    its own image along x3, negative: the stop names contact with that gap in voxels."""
    rve = fftmre.lattice("sc", 0.3, 8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(fftmre.ConvergenceError) as err:
            fftmre.solve(rve, [MATRIX, RIGID], uniaxial(0.8, 1), max_newton=1, max_cutbacks=0, threads=1)
    stop = err.value.result.info["stop"]
    two_r = 2.0 * rve.radii[0]
    assert stop["cause"] == "contact" and stop["increment"] == 1
    assert stop["gap"]["attempt"]["voxels"] == pytest.approx((0.8 - two_r) * 8, rel=1e-9)
    assert stop["gap"]["attempt"]["contact_ratio"] == pytest.approx(0.8 / two_r, rel=1e-9) and 0.8 / two_r < 1
    assert stop["gap"]["rest"]["voxels"] == pytest.approx((1.0 - two_r) * 8, rel=1e-9)
    np.testing.assert_array_equal(stop["load"]["F"], np.eye(3))  # nothing converged: the contact load is F = I
    msg = str(err.value)
    assert "physical cause: contact" in msg and f"{(0.8 - two_r) * 8:.2f} voxel" in msg


def test_a_wall_time_stop_in_an_increment_into_contact_names_the_contact():
    """The budget runs out at once (max_wall_time 1e-9 s): no cut-back, but the increment it ran out
    in would press the particle onto its image, and the stop says so with the measured gap."""
    rve = fftmre.lattice("sc", 0.3, 8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(fftmre.ConvergenceError) as err:
            fftmre.solve(rve, [MATRIX, RIGID], uniaxial(0.8, 1), max_wall_time=1e-9, threads=1)
    stop = err.value.result.info["stop"]
    assert err.value.reason == "wall_time" and stop["reason"] == "wall_time" and stop["cause"] == "contact"
    assert stop["gap"]["attempt"]["voxels"] == pytest.approx((0.8 - 2.0 * rve.radii[0]) * 8, rel=1e-9)
    assert "the increment the budget ran out in: physical cause: contact" in str(err.value)


def test_a_stop_after_the_gap_closed_below_a_voxel_measures_it_and_keeps_every_increment(monkeypatch):
    """SC 20 %, 8^3, F33 -> 0.92, 0.84, 0.76; the third increment forced to fail: the gap at the last
    converged Fbar (F33 = 0.84, lateral 0.84^-1/2) is (0.84 - 2 r) / h = 0.92 voxel, closing."""
    _forced_failure(monkeypatch, at=(3,))  # the predicted start of increment 3
    rve = fftmre.lattice("sc", 0.2, 8)
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, [MATRIX, fftmre.Material(mu=1.0e6)], uniaxial(0.76, 3), max_cutbacks=0, threads=1)
    res, stop = err.value.result, err.value.result.info["stop"]
    assert res.n_increments == 2 and len(res.info["negative_curvature"]) == 3
    np.testing.assert_allclose([res.F[k][2, 2] for k in range(3)], [1.0, 0.92, 0.84], rtol=1e-12)
    assert stop["cause"] == "gap_closing"
    assert stop["gap"]["last_converged"]["voxels"] == pytest.approx((0.84 - 2 * rve.radii[0]) * 8, rel=1e-6)
    assert stop["gap"]["attempt"]["voxels"] == pytest.approx((0.76 - 2 * rve.radii[0]) * 8, rel=1e-6)
    np.testing.assert_allclose(stop["load"]["F"], res.F[2], rtol=0, atol=0)
    np.testing.assert_allclose(stop["load"]["P"], res.P[2], rtol=0, atol=0)
    assert "physical cause: the load closes a particle gap" in str(err.value)


def test_a_stop_whose_attempt_closes_the_gap_below_two_voxels_is_gap_closing(monkeypatch):
    """SC 20 %, 8^3, F33 -> 0.96, 0.92; the second increment forced to fail: the gap at the last
    converged Fbar, (0.96 - 2 r) / h = 1.88 voxels, still above one voxel, but the attempt would close
    it to (0.92 - 2 r) / h = 1.56, under the two voxels the grid resolves: gap_closing, not numerical.
    The same failure with the attempt's gap above two voxels (F33 -> 0.995, 0.99: 2.11 voxels) is numerical."""
    def run(F33, increments):
        _forced_failure(monkeypatch)
        with pytest.raises(fftmre.ConvergenceError) as err:
            fftmre.solve(rve, [MATRIX, fftmre.Material(mu=1.0e6)], uniaxial(F33, increments), max_cutbacks=0,
                         threads=1)
        return err.value.result.info["stop"], str(err.value)

    rve = fftmre.lattice("sc", 0.2, 8)
    two_r = 2 * rve.radii[0]
    stop, msg = run(0.92, 2)
    assert stop["cause"] == "gap_closing"
    assert stop["gap"]["last_converged"]["voxels"] == pytest.approx((0.96 - two_r) * 8, rel=1e-6)
    assert stop["gap"]["attempt"]["voxels"] == pytest.approx((0.92 - two_r) * 8, rel=1e-6)
    assert 1.0 < stop["gap"]["attempt"]["voxels"] < 2.0
    assert "under 2 voxels the voxels do not resolve" in msg
    stop, msg = run(0.99, 2)
    assert stop["gap"]["attempt"]["voxels"] == pytest.approx((0.99 - two_r) * 8, rel=1e-6)
    assert stop["gap"]["attempt"]["voxels"] > 2.0
    assert stop["cause"] == "numerical" and "a numerical failure" in msg


def test_negative_curvature_in_the_failing_attempt_reports_the_bifurcation_load(monkeypatch):
    """A failure whose attempt met negative curvature of the tangent: cause "bifurcation", load the
    last converged state (the last one with a positive definite tangent)."""
    import fftmre.solver.stepping as stepping

    real, calls = stepping.newton_solve, [0]

    def failing(problem, F_target, opts, **k):
        calls[0] += 1
        if calls[0] == 2:  # the predicted start of increment 2 (cut back at once: the stop)
            opts.attempt = {"negative_curvature": 3}
            raise NewtonFailure("stagnation", "Newton stagnated (forced)", 4)
        return real(problem, F_target, opts, **k)

    monkeypatch.setattr(stepping, "newton_solve", failing)
    rve = fftmre.lattice("sc", 0.2, 6)
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, [MATRIX, fftmre.Material(mu=1.0e5)], uniaxial(0.9, 2), max_cutbacks=0, threads=1)
    res, stop = err.value.result, err.value.result.info["stop"]
    assert stop["cause"] == "bifurcation" and stop["negative_curvature"] == 3
    assert stop["bifurcation"]["time"] == res.time[1]
    np.testing.assert_array_equal(stop["bifurcation"]["F"], res.F[1])
    assert "bifurcation load" in str(err.value) and "imperfection=" in str(err.value)


def test_the_bifurcation_of_the_history_is_the_row_before_negative_curvature_or_a_compliance_sign_change():
    res = fftmre.Result()
    for k, F13 in enumerate([0.0, 1e-3, 3e-3, -2e-3, -1e-3]):
        F = np.eye(3)
        F[2, 2] = 1.0 - 0.05 * k
        F[0, 2] = F13
        P = np.zeros((3, 3))
        P[0, 2] = 0.5 * (k > 0)
        P[2, 2] = -100.0 * k
        res.append(time=0.1 * k, F=F, P=P, P_mech=P, newton_iterations=0, krylov_iterations=0, cutbacks=0,
                   wall_time=0.0, max_J_error=0.0, residual=0.0, H=0, B=0, b=0, h=0, m=0)
    assert shear_compliance_change(res.F, res.P_mech) == (2, 3, 0, 2)
    # the round-off of a prescribed zero shear stress and of its strain is no compliance to read
    for k in range(1, 5):
        res.F[k][0, 1], res.P_mech[k][0, 1] = (-1) ** k * 1e-12, 1e-8
    assert shear_compliance_change(res.F, res.P_mech) == (2, 3, 0, 2)
    bif = bifurcation_from_history(res, negative_curvature=[0, 0, 0, 0, 0])
    assert bif["increment"] == 2 and bif["F"][2][2] == pytest.approx(0.9) and bif["P"][2][2] == -200.0
    bif = bifurcation_from_history(res, negative_curvature=[0, 0, 1, 0, 0])  # negative curvature first
    assert bif["increment"] == 1 and "positive definite up to increment 1" in bif["evidence"]


def test_particle_gap_of_the_sc_lattice_is_the_cell_length_minus_the_diameter():
    rve = fftmre.lattice("sc", 0.2, 8)
    g = particle_gap(rve.centres, rve.radii, rve.size, 0.125, np.diag([1.2, 1.2, 0.9]))
    assert g["gap_voxels"] == pytest.approx((0.9 - 2 * rve.radii[0]) / 0.125, rel=1e-12)
    assert g["contact_ratio"] == pytest.approx(0.9 / (2 * rve.radii[0]), rel=1e-12)
    assert particle_gap(None, None, rve.size, 0.125, np.eye(3)) is None


@pytest.mark.parametrize("bad", [0, -0.01, 0.2, float("nan"), "small", True, {"amplitude": 0.01, "seed": -1},
                                 {"amplitude": 0.01, "seed": 0.5}, {"seed": 1}, {"amplitude": 0.01, "sed": 1}])
def test_bad_imperfections_raise_option_errors(bad):
    with pytest.raises(OptionError, match="imperfection"):
        fftmre.solve(np.zeros((4, 4, 4), int), [MATRIX], uniaxial(0.9, 1), imperfection=bad)


def test_an_imperfection_needs_a_stress_controlled_shear_component():
    steps = [fftmre.Step(F=[["x", 0, 0], [0, "x", 0], [0, 0, 0.9]], P=[[0, "x", "x"], ["x", 0, "x"], ["x", "x", "x"]])]
    with pytest.raises(OptionError, match="stress-controlled shear component"):
        fftmre.solve(np.zeros((4, 4, 4), int), [MATRIX], steps, imperfection=0.01)


def test_the_imperfection_is_seeded():
    from fftmre.solver.stepping import _imperfection_direction, _imperfection_stress
    from fftmre.loading import validate_steps

    steps = validate_steps(uniaxial(0.9, 1))
    a = _imperfection_direction({"amplitude": 0.02, "seed": 4}, steps, [MATRIX], 1.0)
    b = _imperfection_direction({"amplitude": 0.02, "seed": 4}, steps, [MATRIX], 1.0)
    c = _imperfection_direction({"amplitude": 0.02, "seed": 5}, steps, [MATRIX], 1.0)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    tau = _imperfection_stress(a, ~steps[0].F_given)
    assert np.linalg.norm(tau) == pytest.approx(0.02 * MATRIX.rest_modulus, rel=1e-12)
    assert tau[1, 0] == tau[2, 0] == tau[2, 1] == 0.0 and np.all(np.diag(tau) == 0.0)  # free shear components only


def test_sc_buckling_follows_the_post_bifurcation_path_with_an_imperfection():
    """SC 30 %, 8^3, contrast 100, F33 -> 0.7 in 6 increments, mixed formulation, P13 = 1e-3 mu.
    Without an imperfection the solve stays on the symmetric path past the bifurcation (the shear
    compliance F13 / P13 changes sign, reported as result.info["bifurcation"] at F33 = 0.9) and the
    columns carry P33 = -21.5 kPa at the end; with imperfection=0.01 the columns shear (|F13| > 0.3)
    and soften: under a third of that stress."""
    rve = fftmre.lattice("sc", 0.3, 8)
    mats = [fftmre.Material(mu=1.03e3), fftmre.Material(mu=1.03e5)]
    steps = uniaxial(0.7, 6, P13=1.03)
    opts = dict(tol=1e-7, max_newton=20, max_cutbacks=3, threads=1)
    plain = fftmre.solve(rve, mats, steps, **opts)
    bif = plain.info["bifurcation"]
    assert bif is not None and bif["F"][2][2] == pytest.approx(0.9) and "F13/P13 changes sign" in bif["evidence"]
    bent = fftmre.solve(rve, mats, steps, imperfection=0.01, **opts)
    assert bent.converged and bent.F[-1][2, 2] == pytest.approx(0.7)
    assert abs(bent.F[-1][0, 2]) > 0.3 and abs(bent.P[-1][2, 2]) < abs(plain.P[-1][2, 2]) / 3
    assert bent.info["bifurcation"] is None  # no compliance through zero on the path it followed


def test_a_state_that_jumps_off_the_imperfections_branch_is_cut_back():
    """The shear along the imperfection's direction, sum F_ij n_ij over the free shear components,
    changing sign between accepted states: NewtonFailure "branch" (cut back like a failed attempt);
    growing or shrinking with its sign kept: accepted."""
    from fftmre.solver.stepping import _check_branch

    bias = np.zeros((3, 3))
    bias[0, 2], bias[1, 2] = 2.0, -1.0
    free = np.ones((3, 3), bool)
    before, after = np.eye(3), np.eye(3)
    before[0, 2], before[1, 2] = 0.02, 0.01  # 2 * 0.02 - 0.01 = 0.03 > 0
    after[0, 2], after[1, 2] = 0.01, 0.03   # 0.02 - 0.03 < 0: the other branch
    with pytest.raises(NewtonFailure) as fail:
        _check_branch(bias, free, before, after, {"newton": 5})
    assert fail.value.reason == "branch" and fail.value.iteration == 5
    after[1, 2] = 0.0
    _check_branch(bias, free, before, after, {"newton": 5})  # still positive: accepted
    _check_branch(bias, free, np.eye(3), before, {"newton": 5})  # from the symmetric start: no sign yet


def test_the_stability_track_keeps_the_last_definite_state_before_negative_curvature():
    from fftmre.solver.diagnosis import StabilityTrack

    tr = StabilityTrack(0.0, np.eye(3), np.zeros((3, 3)))
    assert tr.bifurcation() is None
    tr.accept(0.25, 2 * np.eye(3), np.ones((3, 3)), 0)
    tr.accept(0.375, 3 * np.eye(3), np.ones((3, 3)), 2)  # negative curvature met: the search ends here
    tr.accept(0.5, 4 * np.eye(3), np.ones((3, 3)), 0)
    bif = tr.bifurcation()
    assert bif["time"] == 0.25 and bif["F"][0][0] == 2.0 and "t = 0.375 s" in bif["evidence"]


def _forced_failure(monkeypatch, at=(2,)):
    """Make the newton_solve calls numbered ``at`` of the next solve fail (stagnation)."""
    import fftmre.solver.stepping as stepping

    real, calls = stepping.newton_solve, [0]

    def failing(*a, **k):
        calls[0] += 1
        if calls[0] in at:  # by default the predicted start of increment 2, which is then cut back
            raise NewtonFailure("stagnation", "Newton stagnated (forced)", 1)
        return real(*a, **k)

    monkeypatch.setattr(stepping, "newton_solve", failing)


def test_a_numerical_stop_of_a_stress_free_field_ramp_names_the_possible_limit_point(monkeypatch):
    """A load-controlled field ramp that stops for no measured cause may have met states the field makes unstable:
    the stop says so and names the probe (fftmre.pull_in); a strain-controlled one does not."""
    _forced_failure(monkeypatch)
    rve = fftmre.lattice("sc", 0.2, 6)
    particle = fftmre.Material(mu=100.0 * MATRIX.mu, chi=30.0, mu0_ms=2.5)
    free = fftmre.Step(F=[[X, X, X], [0, X, X], [0, 0, X]], P=[[0, 0, 0], [X, 0, 0], [X, X, 0]],
                       duration=1.0, increments=2, b=[0.0, 0.0, 0.02])
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, [MATRIX, particle], free, max_cutbacks=0, threads=1)
    stop = err.value.result.info["stop"]
    assert stop["cause"] == "numerical" and stop["limit_point_possible"] is True
    assert "magnetic pull-in" in str(err.value) and "held_field_response" in str(err.value)
    _forced_failure(monkeypatch)
    held = fftmre.Step(F=[[1, 0, 0], [0, 1, 0], [0, 0, 1]], duration=1.0, increments=2, b=[0.0, 0.0, 0.02])
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, [MATRIX, particle], held, max_cutbacks=0, threads=1)
    stop = err.value.result.info["stop"]
    assert stop["cause"] == "numerical" and "limit_point_possible" not in stop
    assert "pull-in" not in str(err.value)
