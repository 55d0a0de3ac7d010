"""Hard cases at CI size (issue #6): every named case of bench.cases converges or stops with a
documented ConvergenceError; no history holds a NaN, no counter runs past its bound; the answer
does not depend on the thread count.

The cases, their CI loads and their bounds are in bench/cases.py; bench/hard_cases.py runs
the same cases at larger sizes and writes bench/STABILITY.md.
"""
import inspect
import json
import os
import subprocess
import sys

import numba
import numpy as np
import pytest

import fftmre
from bench import cases as hc

CI = hc.names("ci")
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _floor(materials, rve, rigid=False):
    """The solver's rounding floor on the equilibrium tolerance at rest (increment.equilibrium_floor):
    50 eps times the stiffest deformable phase's rest modulus over the softest's; with the particles
    as rigid bodies only the matrix (the softest phase) deforms."""
    present = np.unique(rve.phase)
    mod = [materials[i].mu + materials[i].mu_v for i in present]
    return 50.0 * np.finfo(float).eps * (min(mod) if rigid else max(mod)) / min(mod)


def _run(name, **changes):
    rve, materials, steps, opts = hc.case(name, "ci")
    opts.update(changes)
    seen = []

    def watch(result, k):  # every accepted increment, as the solve goes
        seen.append((k, result.newton_iterations[-1], result.krylov_iterations[-1], result.residual[-1]))

    try:
        res = fftmre.solve(rve, materials, steps, on_increment=watch, **opts)
        err = None
    except fftmre.ConvergenceError as e:
        res, err = e.result, e
    return rve, materials, steps, opts, res, err, seen


@pytest.mark.parametrize("name", CI)
def test_hard_case_converges_or_fails_documented(name):
    rve, materials, steps, opts, res, err, seen = _run(name)
    n_total = sum(s.increments for s in steps)
    assert res is not None, "a ConvergenceError must carry the partial result"
    bad = hc.check_bounds(res, steps, opts)
    assert not bad, f"{name}: {bad}"
    assert [k for k, *_ in seen] == list(range(1, res.n_increments + 1))
    assert all(np.isfinite(v) for row in seen for v in row)
    if err is None:
        assert res.converged and res.error == ""
        assert res.n_increments == n_total
        last = steps[-1]
        np.testing.assert_allclose(res.F[-1][last.F_given], last.F_value[last.F_given], atol=1e-12)
    else:
        assert not hc.CASES[name].must_converge, f"{name} must converge at CI size: {err}"
        assert err.reason in hc.REASONS, f"undocumented reason {err.reason!r}: {err}"
        assert str(err) and res.error and not res.converged
        assert 1 <= err.increment <= n_total
        assert res.n_increments == err.increment - 1, "the result holds every increment before the failing one"
        assert err.iteration is None or 0 <= err.iteration <= opts["max_newton"]
        if err.voxel is not None:
            assert len(err.voxel) == 3 and all(0 <= v < n for v, n in zip(err.voxel, rve.shape))
    # every accepted increment met the tolerances: tol, or the round-off floor that applied, which
    # is never below the stiffest deformable modulus's (its value at rest)
    floor = np.asarray(res.info["equilibrium_floor"])
    assert np.all(floor >= _floor(materials, rve, res.info["rigid_particles"]) * (1 - 1e-9)), floor
    tol = np.maximum(opts["tol"], floor[1:]) * (1 + 1e-9)
    assert np.all(res.residual[1:] <= tol), res.residual
    assert np.all(res.max_J_error[1:] <= opts["tol_J"] * (1 + 1e-9)), res.max_J_error


def test_bounds_checker_flags_violations():
    """check_bounds is what the suite relies on: it must see a counter past its bound and a NaN."""
    rve, materials, steps, opts = hc.case("contrast8e7_sc_20", "ci")
    r = fftmre.Result()
    for k, (n, kr, c) in enumerate([(0, 0, 0), (opts["max_newton"] + 1, 10, 0)]):
        r.append(time=float(k), F=np.eye(3), P=np.zeros((3, 3)), P_mech=np.zeros((3, 3)), newton_iterations=n,
                 krylov_iterations=kr, cutbacks=c, wall_time=0.0, max_J_error=0.0, residual=np.nan if k else 0.0,
                 H=np.zeros(3), B=np.zeros(3), b=np.zeros(3), h=np.zeros(3), m=np.zeros(3))
    r.finalize()
    bad = hc.check_bounds(r, steps, opts)
    assert any("Newton" in b for b in bad) and any("residual" in b for b in bad)


@pytest.mark.parametrize("size", hc.SIZES)
def test_every_case_builds(size):
    """Every case of every size (the paper ones are not solved in CI) builds a valid load and only
    options that fftmre.solve takes; the close-particle RVEs have their closest pair where asked."""
    accepted = set(inspect.signature(fftmre.solve).parameters)
    for name in hc.names(size):
        rve, materials, steps, opts = hc.case(name, size)
        assert set(opts) <= accepted, (name, set(opts) - accepted)
        if "partial_volume" in rve.info:  # a scene's default voxels: one material per interface bin
            assert len(materials) == int(rve.phase.max()) + 1 > 2 and {0, 1} <= set(np.unique(rve.phase)), name
        else:
            assert len(materials) == 2 and set(np.unique(rve.phase)) == {0, 1}, name
        assert sum(s.increments for s in steps) >= 1
        assert hc.describe(name, size)
        if name == "random_gap_1voxel":
            assert 1.0 - 1e-9 <= rve.info["min_gap_voxels"] < 1.5, rve.info
        if name == "random_min_gap":
            gap, asked = rve.info["min_gap_voxels"], rve.info["min_gap_requested_voxels"]
            assert asked - 1e-9 <= gap <= asked + 0.5, rve.info


_THREADS_SCRIPT = """
import json, sys, numba, numpy as np, fftmre
from bench import cases as hc
name = sys.argv[1]
out = {"before": numba.get_num_threads(), "runs": []}
for t in (1, 2):
    rve, materials, steps, opts = hc.case(name, "ci")
    opts.update(threads=t, tol=1e-8)
    r = fftmre.solve(rve, materials, steps, **opts)
    out["runs"].append({k: np.asarray(getattr(r, k)).tolist() for k in r._HISTORY})
    out["runs"][-1]["threads_used"] = r.info["threads"]
out["after"] = numba.get_num_threads()
print("RESULT " + json.dumps(out))
"""


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 numba threads")
@pytest.mark.parametrize("name", ["contrast8e7_sc_20", "magnetostriction_15mT"])
def test_thread_count_does_not_change_the_answer(name):
    """threads=1 and threads=2 (numba kernels and FFTs) give the same converged answer to solver
    tolerance: only the summation order differs.

    Both solves run in one fresh process with two numba threads and OMP_WAIT_POLICY=PASSIVE: with
    the OpenMP layer's default spin-waiting, a 2-thread solve of a tiny grid on a machine whose
    cores are busy with other work is 30-100x slower than with one thread (measured: 70 s instead
    of 0.6 s), which is the scheduler's cost, not the solver's.
    """
    env = dict(os.environ, NUMBA_NUM_THREADS="2", OMP_WAIT_POLICY="PASSIVE",
               PYTHONPATH=os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    proc = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT, name], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-3000:]
    out = json.loads(lines[-1][7:])
    assert out["before"] == out["after"] == 2, "solve must restore the numba thread count"
    a, b = ({k: np.asarray(v) for k, v in run.items()} for run in out["runs"])
    assert (int(a["threads_used"]), int(b["threads_used"])) == (1, 2)
    assert a["time"].shape == b["time"].shape
    # F: tol is an rms strain; P and b: relative to their size
    np.testing.assert_allclose(b["F"], a["F"], rtol=0, atol=1e-6)
    for key in ("P", "P_mech"):
        np.testing.assert_allclose(b[key], a[key], rtol=0, atol=1e-5 * np.abs(a[key]).max())
    np.testing.assert_allclose(b["b"], a["b"], rtol=0, atol=1e-6 * max(np.abs(a["b"]).max(), 1e-30))
    np.testing.assert_allclose(b["max_J_error"], a["max_J_error"], rtol=0, atol=1e-6)
