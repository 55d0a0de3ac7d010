"""Newton convergence rate, formulation agreement, invariance, grid refinement, failure handling."""
import numpy as np
import pytest

import fftmre
from fftmre import Material, Step
from fftmre.microstructure import rotation90_matrix

COMPRESS = dict(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.95]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])
MATS = [Material(mu=1.0e3), Material(mu=1.0e4)]


def test_newton_converges_quadratically(caplog):
    """Near the solution each residual is bounded by a constant times the square of the previous one."""
    rve = fftmre.lattice("sc", 0.2, 8)
    hist = []
    import logging

    with caplog.at_level(logging.INFO, logger="fftmre"):
        res = fftmre.solve(rve, MATS, Step(**COMPRESS), tol=1e-11, verbose=2)
    for rec in caplog.records:
        msg = rec.getMessage()
        if msg.strip().startswith("newton") and "applying" not in msg:
            hist.append(float(msg.split("equilibrium")[1].split()[0]))
    assert res.converged and len(hist) >= 3
    e = np.array(hist)
    # observed order from the last three residuals above the linear solves' floor: the last Newton
    # step's MINRES stops at 0.1 tol = 1e-12, so a residual within ~100x of that is the forcing's, not
    # Newton's (the history ends 2.9e-9 -> 7.3e-13)
    e = e[e > 1e-10]
    orders = np.log(e[2:] / 1.0) / np.log(e[1:-1])
    assert orders[-1] > 1.6, f"residual history {e}"


def test_mixed_and_penalty_formulations_agree():
    """The saddle-point (MINRES) and augmented-Lagrangian (CG + multiplier updates) solves are two
    routes to the same discrete problem: same stress, same J = 1 (the mixed one without its pressure-jump
    term, which the penalty formulation has no pressure unknowns for)."""
    rve = fftmre.lattice("sc", 0.2, 8)
    a = fftmre.solve(rve, MATS, Step(**COMPRESS), tol=1e-10, incompressibility="mixed", pressure_stabilisation=0)
    b = fftmre.solve(rve, MATS, Step(**COMPRESS), tol=1e-10, tol_J=1e-8, incompressibility="penalty",
                     max_newton=80)
    assert b.P[-1][2, 2] == pytest.approx(a.P[-1][2, 2], rel=1e-6)
    assert np.allclose(a.F[-1], b.F[-1], atol=1e-7)
    assert a.max_J_error[-1] <= 1e-6 and b.max_J_error[-1] <= 1e-8


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_rotating_rve_and_load_rotates_the_answer(disc):
    """An RVE without cubic symmetry, rotated by 90 degrees about e1 with its load: P' = R P R^T."""
    rve = fftmre.random_spheres(10, 3, 0.15, seed=3)
    R = rotation90_matrix(0, 1)
    rot = rve.rotated90(0, 1)
    a, b = 0.95, 1.02
    F = np.diag([a, b, 1 / (a * b)])
    Fr = R @ F @ R.T
    mats = [Material(mu=1.0e3), Material(mu=1.0e4)]
    r1 = fftmre.solve(rve, mats, Step(F=F.tolist(), P=[["x"] * 3] * 3), discretization=disc, tol=1e-10)
    r2 = fftmre.solve(rot, mats, Step(F=Fr.tolist(), P=[["x"] * 3] * 3), discretization=disc, tol=1e-10)
    P1, P2 = r1.P[-1], r2.P[-1]
    # the random RVE is anisotropic: shear stresses under a diagonal load
    assert np.abs(P1 - np.diag(np.diag(P1))).max() > 1e-3 * np.abs(P1).max()
    assert np.allclose(R @ P1 @ R.T, P2, atol=1e-6 * np.abs(P1).max())


def test_grid_refinement_converges():
    """SC lattice at 20 %: successive refinements change the stress less and less."""
    vals, ns = [], (8, 16, 24)
    for n in ns:
        rve = fftmre.lattice("sc", 0.2, n)
        r = fftmre.solve(rve, [Material(mu=1.0e3), Material(mu=1.0e4)], Step(**COMPRESS), tol=1e-9)
        vals.append(r.P[-1][2, 2])
    d1, d2 = abs(vals[1] - vals[0]), abs(vals[2] - vals[1])
    rate = np.log(d1 / d2) / np.log((1 / ns[0] - 1 / ns[1]) / (1 / ns[1] - 1 / ns[2]))
    print(f"P33 at n = {ns}: {vals}; observed order of the differences {rate:.2f}")
    assert d2 < d1


def test_fully_prescribed_gauge_zero_mean_hydrostatic_cauchy_stress():
    rve = fftmre.lattice("sc", 0.2, 8)
    a = 0.9
    F = np.diag([a ** -0.5, a ** -0.5, a])
    r = fftmre.solve(rve, MATS, Step(F=F.tolist(), P=[["x"] * 3] * 3), tol=1e-10)
    P = r.P[-1]
    assert abs(np.trace(P @ r.F[-1].T)) < 1e-8 * np.abs(P).max()
    # gauge-invariant part: the uniaxial stress difference is negative in compression
    assert P[2, 2] / F[2, 2] - P[0, 0] / F[0, 0] < 0


def test_failure_keeps_converged_increments():
    """A load the bounded Newton cannot follow stops with ConvergenceError and keeps the history."""
    steps = [Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.99]], P=COMPRESS["P"], increments=1),
             Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.45]], P=COMPRESS["P"], increments=1)]
    rve = fftmre.lattice("sc", 0.2, 8)
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, MATS, steps, max_newton=3, max_cutbacks=1)
    e = err.value
    assert e.increment == 2 and e.reason
    assert e.result.n_increments == 1 and not e.result.converged
    assert e.result.F[-1][2, 2] == pytest.approx(0.99)
    assert "cut-backs" in str(e)


def test_wall_time_budget_stops_at_once_and_keeps_converged_increments():
    """max_wall_time: the increment after the budget ran out stops without cut-backs; the history stays."""
    import time
    steps = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]], P=COMPRESS["P"], increments=3)
    rve = fftmre.lattice("sc", 0.2, 8)
    full = fftmre.solve(rve, MATS, steps, tol=1e-8)

    def slow(result, k):  # the budget runs out during increment 1's callback
        if k == 1:
            time.sleep(1.5)

    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, MATS, steps, tol=1e-8, max_wall_time=1.0, on_increment=slow)
    e = err.value
    assert e.reason == "wall_time" and e.increment == 2 and e.iteration == 0
    assert "max_wall_time" in str(e)
    assert e.result.n_increments == 1 and not e.result.converged
    assert e.result.P[-1][2, 2] == pytest.approx(full.P[1][2, 2], rel=1e-12)
    with pytest.raises(ValueError, match="max_wall_time"):
        fftmre.solve(rve, MATS, steps, max_wall_time=0)


def test_cutback_gives_the_same_answer_as_small_increments():
    rve = fftmre.lattice("sc", 0.2, 8)
    step = lambda k: Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.85]], P=COMPRESS["P"], increments=k)  # noqa
    big = fftmre.solve(rve, MATS, step(1), max_newton=4, max_cutbacks=4, tol=1e-10)
    small = fftmre.solve(rve, MATS, step(4), tol=1e-10)
    assert big.cutbacks[-1] >= 1
    assert big.P[-1][2, 2] == pytest.approx(small.P[-1][2, 2], rel=1e-7)


def test_failed_newton_keeps_its_iterate_consistent():
    """After a failed Newton solve, (u, p, Fbar_iterate) is the iterate the log described: evaluated
    there, the equilibrium norm is the last one logged (problem.Fbar is still the start state)."""
    import warnings

    from bench.core import build_problem
    from fftmre.solver.increment import NewtonFailure, NewtonOptions, newton_solve

    rve = fftmre.lattice("sc", 0.2, 8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pb, _ = build_problem(rve, [Material(mu=1.0), Material(mu=1e4)], threads=1)
    free = np.array([[True, True, True], [False, True, True], [False, False, False]])
    pb.set_control(free, np.zeros((3, 3)))
    lines = []
    F_target = np.diag([1.0, 1.0, 0.9])
    with pytest.raises(NewtonFailure):
        newton_solve(pb, F_target, NewtonOptions(tol=1e-12, max_newton=2, max_krylov=30), log=lines.append)
    logged = float([m for m in lines if m.strip().startswith("newton")][-1].split("equilibrium")[1].split()[0])
    assert np.allclose(pb.Fbar, np.eye(3)) and not np.allclose(pb.Fbar_iterate, np.eye(3))
    assert pb.Fbar_iterate[2, 2] == pytest.approx(0.9)
    R, _ = pb.evaluate(pb.u, pb.p, pb.Fbar_iterate)
    eu = pb.norms(R, pb.metric(R))[0]
    assert eu == pytest.approx(logged, rel=1e-3)


def _sc_compression(n=6, contrast=1e5):
    rve = fftmre.lattice("sc", 0.2, n)
    mats = [Material(mu=1030.0), Material(mu=contrast * 1030.0)]
    steps = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.8]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                 duration=1.0, increments=4)
    return rve, mats, [steps]


@pytest.mark.filterwarnings("ignore:sc lattice:UserWarning")  # 6^3 voxelises 15 % for 20 %: a small hard cell
def test_a_capped_krylov_solve_that_still_converges_raises_the_bound():
    """SC 20 % at contrast 1e5 under 20 % compression: with a Krylov bound of 80 the Newton steps are
    too inexact to converge in 30 iterations; doubling the bound after such solves (krylov_growth)
    converges to the answer of an unstarved solve, and never past krylov_growth x max_krylov."""
    from bench.cases import check_bounds

    rve, mats, steps = _sc_compression()
    common = dict(tol=1e-8, max_cutbacks=0, threads=1)
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, mats, steps, max_krylov=80, krylov_growth=1, **common)
    assert err.value.reason == "max_iterations"
    assert err.value.result.info["krylov_cap"] == 80
    assert "stopped at their largest bound (80 iterations) while still converging" in str(err.value)
    assert "raise max_krylov" in str(err.value)
    raised = fftmre.solve(rve, mats, steps, max_krylov=80, krylov_growth=4, **common)
    assert raised.converged and 80 < raised.info["krylov_cap"] <= 320
    assert check_bounds(raised, steps, dict(max_krylov=80, krylov_growth=4, max_cutbacks=0)) == []
    # and it was used: some increment averaged more than 80 Krylov iterations per Newton step
    assert any("Krylov iterations" in v for v in check_bounds(raised, steps, dict(max_krylov=80, krylov_growth=1,
                                                                                  max_cutbacks=0)))
    ref = fftmre.solve(rve, mats, steps, max_krylov=4000, krylov_growth=1, **common)
    assert raised.P[-1][2, 2] == pytest.approx(ref.P[-1][2, 2], rel=1e-6)


def test_krylov_bound_is_raised_only_after_progress_and_never_past_its_limit():
    from fftmre.solver.increment import KRYLOV_PROGRESS, NewtonOptions, _raise_krylov_cap
    from fftmre.solver.krylov import KrylovInfo

    def info(iterations, reached, converged=False):
        k = KrylovInfo()
        k.iterations, k.initial, k.residual, k.converged = iterations, 1.0, reached, converged
        return k

    opts = NewtonOptions(max_krylov=100, krylov_growth=3)
    _raise_krylov_cap(opts, info(100, KRYLOV_PROGRESS + 0.05))  # stalled: a longer solve would not help
    assert opts.krylov_cap == 100
    _raise_krylov_cap(opts, info(60, 0.1))  # quit before its bound: no progress over a cycle
    assert opts.krylov_cap == 100 and opts.stalled == [(60, 0.1)]
    curved = info(30, 0.2)
    curved.negative_curvature = True  # truncated CG: neither stalled nor capped
    _raise_krylov_cap(opts, curved)
    assert opts.stalled == [(60, 0.1)] and opts.capped == [(100, KRYLOV_PROGRESS + 0.05)]
    _raise_krylov_cap(opts, info(100, 1e-3, converged=True))
    assert opts.krylov_cap == 100
    _raise_krylov_cap(opts, info(100, 0.5))
    assert opts.krylov_cap == 200
    _raise_krylov_cap(opts, info(200, 0.5))
    assert opts.krylov_cap == 300  # 3 x max_krylov, not 400
    _raise_krylov_cap(opts, info(300, 0.5))
    assert opts.krylov_cap == 300
    _raise_krylov_cap(opts, info(300, float("nan")))
    assert opts.krylov_cap == 300
    with pytest.raises(ValueError, match="krylov_growth"):
        NewtonOptions(krylov_growth=0.5)


def test_the_error_message_tells_a_stalled_krylov_solve_from_a_short_one():
    from fftmre.solver.increment import krylov_hint

    assert krylov_hint([], 800) == ""
    assert krylov_hint([(400, 0.3)], 800) == ""  # the bound could still have grown
    short = krylov_hint([(800, 0.3), (800, 0.5)], 800)
    assert short.startswith("2 Krylov solves") and "raise max_krylov" in short and "0.5 of its start" in short
    stalled = krylov_hint([(800, 0.3), (800, 0.96)], 800)
    assert "stalled" in stalled and "near-singular" in stalled and "raise max_krylov" not in stalled
    assert "stalled" in krylov_hint([(100, float("inf"))], 800)
    # a solve that quit before its bound for lack of progress is a stall, whatever it had reached
    early = krylov_hint([(800, 0.3)], 800, stalled=[(450, 0.6)])
    assert early.startswith("2 Krylov solves") and "stalled" in early and "after 800 iterations" in early
    assert "stalled" in krylov_hint([], 800, stalled=[(450, 0.6)])


def test_aitken_relaxed_multiplier_updates_converge_faster_to_the_same_answer(monkeypatch):
    """Penalty formulation, SC 20 %, 12^3, contrast 10, 20 % compression: the Uzawa fixed point
    contracts by only ~0.85 per update on its slow modes; Aitken's relaxation needs fewer Newton
    iterations (each update costs one) for the same stress and J."""
    import functools

    import fftmre.solver.stepping as stepping

    rve, mats, steps = _sc_compression(n=12, contrast=10.0)
    common = dict(tol=1e-8, incompressibility="penalty", max_cutbacks=0, threads=1)
    fast = fftmre.solve(rve, mats, steps, **common)
    monkeypatch.setattr(stepping, "NewtonOptions", functools.partial(stepping.NewtonOptions, uzawa_aitken=False))
    plain = fftmre.solve(rve, mats, steps, **common)
    assert fast.newton_iterations.sum() < 0.9 * plain.newton_iterations.sum()
    assert fast.P[-1][2, 2] == pytest.approx(plain.P[-1][2, 2], rel=1e-5)
    assert fast.max_J_error[-1] < 1e-6 and plain.max_J_error[-1] < 1e-6


def test_the_wall_time_budget_also_stops_a_krylov_solve_in_flight(monkeypatch):
    """A budget that runs out inside a Krylov solve stops there (not after the whole solve: at paper
    size one solve can take minutes), as a wall_time stop with every converged increment kept."""
    from fftmre.solver import increment

    steps = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]], P=COMPRESS["P"], increments=3)
    rve = fftmre.lattice("sc", 0.2, 8)
    full = fftmre.solve(rve, MATS, steps, tol=1e-8)
    real = increment._with_deadline
    late = {"on": False}

    def run_out_in_flight(op, deadline):  # the clock passes the deadline at the 4th product of increment 2
        if not late["on"]:
            return real(op, deadline)
        return _expire_after(real(op, float("inf")), 3)

    def _expire_after(op, n):
        count = [0]

        def timed(x, out=None):
            count[0] += 1
            if count[0] > n:
                raise increment._OutOfTime(count[0] - 1)
            return op(x, out=out)
        return timed

    def after_first(result, k):
        late["on"] = k >= 1

    monkeypatch.setattr(increment, "_with_deadline", run_out_in_flight)
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, MATS, steps, tol=1e-8, max_wall_time=1e6, on_increment=after_first)
    e = err.value
    assert e.reason == "wall_time" and e.increment == 2
    assert "inside a Krylov solve, after 3 operator products" in str(e)
    assert e.result.n_increments == 1
    assert e.result.P[-1][2, 2] == pytest.approx(full.P[1][2, 2], rel=1e-12)


def test_a_deadline_operator_passes_products_through_until_the_clock_passes_it():
    import time

    from fftmre.solver.increment import _OutOfTime, _with_deadline

    A = np.array([[2.0, 1.0], [1.0, 3.0]])
    x = np.array([1.0, -1.0])
    for op in (lambda v: A @ v, lambda v, out=None: np.matmul(A, v, out=out)):
        timed = _with_deadline(op, time.perf_counter() + 3600.0)
        np.testing.assert_array_equal(timed(x), A @ x)
        out = np.empty(2)
        assert timed(x, out=out) is out and np.array_equal(out, A @ x)
        expired = _with_deadline(op, time.perf_counter() - 1.0)
        with pytest.raises(_OutOfTime) as exc:
            expired(x)
        assert exc.value.applications == 0
