"""Accuracy versus wall time: what each setting buys (issue #8, item 2).

    python -m bench.accuracy --quick                 # every part, small sizes (~10 min on 2 cores)
    python -m bench.accuracy --quick --reanalyze     # recompute references/errors from the stored rows
    python -m bench.accuracy                         # full mode (larger grids, both schemes everywhere)
    python -m bench.accuracy --quick --parts permeability,timestep

Parts (each one point per setting: error against a reference, wall time)
-----
permeability   SC 20 %, linear particles mu_p = 31, H along z, `solve_magnetic`, n = 16..128:
               mu_eff against a Richardson extrapolation of the same scheme (and against Rayleigh's
               formula, imported from bench/magnetic.py); observed order per scheme.
modulus        effective small-strain uniaxial modulus of the SC 20 % lattice (incompressible phases,
               particle/matrix contrast CAPPED at 1e2, 0.2 % compression, stress-free sides),
               n = 10..24 (..48 full); Richardson reference per scheme; observed order.
magnetostriction  stretch F33 - 1 of the stress-free SC 20 % cell at b = 15 mT (elastic matrix
               1.03 kPa, particles chi = 30, mu0 ms = 2.5 T, particle modulus capped at 1e2 x the
               matrix's), n = 8..16 (..24 full); Richardson reference; observed order.
tolerance      Newton tolerance `tol` 1e-3..1e-9 (and the Krylov forcing cap) against a tol = 1e-11
               solve: P33 error vs time (SC 20 %, 12^3, contrast 1e2, 5 % compression).
timestep       ramp (0.1 s) and hold (0.4 s) to F33 = 0.9 of the SC 20 % cell with the paper's
               viscous matrix: P33(t) error against a Richardson extrapolation in dt, for increments
               x1, x2, x4, x8 (x16 full): first order shown. Quick: 8^3 fourier, particles capped at
               1e1; full: 8^3 fe, cap 1e2; backward Euler and the exponential update in both.
cap            particle stiffness cap 1e1..8e7 x the matrix modulus against the 8e7 answer for a
               SMALL load (12^3, 2 % compression): what converges, iterations, time.
cap_large      the same sweep at the paper's 20 % compression in 4 increments (12^3), fe and
               fourier (quick), where the column gaps close and the cap costs far more accuracy.
               Not at 8^3: there the 2-voxel gaps of the fe mesh lock as they close (P33 at 8e7
               -10.3 kPa at 8^3 against -3.2 kPa at 12^3), so a sweep would measure the locking.

Voxelised volume fractions differ from 0.2 by up to several % on small grids, which moves a
modulus by more than the discretization error; the modulus and magnetostriction series are
corrected to c = 0.2 to first order with a sensitivity d(value)/dc measured on one grid (two
radii), the permeability series with the slope of Rayleigh's formula. Raw values are kept.

Every case runs in a subprocess with a wall-time cap. Results go to bench/results/accuracy.json
(merged per mode and part); `python -m bench.report` turns every results file into bench/REPORT.md.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
import warnings

from .core import _machine, store_json
from .core import load_json as load

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS_DIR = os.path.join(HERE, "results")
RESULTS = os.path.join(RESULTS_DIR, "accuracy.json")
MATRIX_MU = 1.03e3
# Every worker runs with single-threaded OpenBLAS: numpy's multi-threaded dot products in the Krylov
# loops cost ~30 ms each on this shared 2-core machine (a 24^3 magnetic solve took 1.65 s with the
# default, 0.15 s with this); bench/timing.py --parts blas measures the effect. numba and FFTW threads
# are not affected.
BENCH_ENV = {"OPENBLAS_NUM_THREADS": "1"}
PARTS = ("permeability", "modulus", "magnetostriction", "tolerance", "timestep", "cap_large", "cap")

MODES = {
    "quick": dict(
        perm_sizes=[16, 24, 32, 40, 48, 56, 64, 96, 128], perm_discs=["fe", "fourier"],
        mod_sizes=[10, 12, 14, 16, 20, 24], mod_discs=["fe", "fourier"], mod_sens_n=12,
        ms_sizes=[8, 10, 12, 14, 16], ms_discs=["fe", "fourier"], ms_sens_n=10,
        tol_n=12, tol_values=[1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-9], tol_discs=["fe", "fourier"],
        krylov_values=[3e-1, 1e-1, 1e-2, 1e-3], krylov_discs=["fe"],
        ts_n=8, ts_factors=[1, 2, 4, 8], ts_methods=["backward_euler", "exponential"], ts_contrast=1e1, ts_disc="fourier",
        cap_n=12, cap_strain=0.02, cap_contrasts=[1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 8e7],
        cap_series=[("fe", "mixed")], case_cap=240.0,
        capl_n=12, capl_strain=0.2, capl_increments=4, capl_series=[("fe", "mixed"), ("fourier", "mixed")]),
    "full": dict(
        perm_sizes=[16, 24, 32, 40, 48, 56, 64, 96, 128], perm_discs=["fe", "fourier"],
        mod_sizes=[10, 12, 14, 16, 20, 24, 28, 32, 40, 48], mod_discs=["fe", "fourier"], mod_sens_n=16,
        ms_sizes=[8, 10, 12, 14, 16, 20, 24], ms_discs=["fe", "fourier"], ms_sens_n=12,
        tol_n=16, tol_values=[1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9], tol_discs=["fe", "fourier"],
        krylov_values=[3e-1, 1e-1, 3e-2, 1e-2, 1e-3, 1e-4], krylov_discs=["fe", "fourier"],
        ts_n=8, ts_factors=[1, 2, 4, 8, 16], ts_methods=["backward_euler", "exponential"], ts_contrast=1e2,
        ts_disc="fe",
        cap_n=12, cap_strain=0.02, cap_contrasts=[1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 8e7],
        cap_series=[("fe", "mixed"), ("fe", "penalty"), ("fourier", "mixed")], case_cap=300.0, sweep_cap=90.0,
        capl_n=12, capl_strain=0.2, capl_increments=4, capl_series=[("fe", "mixed")]),
}


# ----------------------------------------------------------------------------------------------
# shared plumbing (also used by bench/goose.py and bench/timing.py)
# ----------------------------------------------------------------------------------------------

def say(msg):
    print(msg, flush=True)


def emit(rec):
    """Worker side: one result line on stdout."""
    print("RESULT " + json.dumps(rec, default=_jsonable), flush=True)


def _jsonable(o):
    try:
        import numpy as np
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
    except ImportError:  # pragma: no cover
        pass
    return str(o)


DEADLINE_ENV = "FFTMRE_BENCH_DEADLINE"
BUDGET_CUTS = 0  # cases of this process stopped at the suite's budget


def budget_left():
    """Seconds left of the suite's time budget (``python -m bench``), or None outside a budgeted run."""
    d = os.environ.get(DEADLINE_ENV)
    return None if not d else float(d) - time.time()


def run_case(module, kind, spec, timeout, env=None, python=None):
    """Run ``python -m module _case kind spec`` in a subprocess started here, killed after ``timeout`` s.

    ``python``: the interpreter of the worker (default: this one), e.g. a virtual environment that holds a
    peer code. Returns (list of RESULT dicts printed before the end, status, stderr tail, elapsed s).
    """
    cmd = [python or sys.executable, "-m", module, "_case", kind, json.dumps(spec)]
    global BUDGET_CUTS
    left = budget_left()
    budget_cut = left is not None and left < timeout
    if budget_cut:
        timeout = max(1.0, left)
    e = dict(os.environ)
    e.update(BENCH_ENV)
    for k, v in (env or {}).items():
        if v is None:
            e.pop(k, None)
        else:
            e[k] = v
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
        status = "ok" if proc.returncode == 0 else f"exit code {proc.returncode}"
    except subprocess.TimeoutExpired:
        proc.kill()  # the worker this function started, by its handle
        out, err = proc.communicate()
        status = (f"killed at the suite's time budget ({timeout:.0f} s left)" if budget_cut
                  else f"killed after the {timeout:.0f} s cap")
        BUDGET_CUTS += budget_cut
    res = [json.loads(line[7:]) for line in out.splitlines() if line.startswith("RESULT ")]
    return res, status, err[-1500:], time.perf_counter() - t0


def save_part(path, mode, part, out, machine=True):
    """Merge one part's output into ``path`` under data[mode][part] (re-read first: other runs may write)."""
    data = load(path)
    if machine:
        data.setdefault("machine", {})[mode] = _machine()
    data.setdefault(mode, {})[part] = out
    store_json(data, path, default=_jsonable)


def run_parts(ap, args, bench, path, runners, parts_all, cfg, env=None):
    """Run the requested parts of a benchmark in order, saving each as it finishes.

    ``env(part)`` gives the environment recorded with a part (default: BENCH_ENV).
    """
    mode = "quick" if args.quick else "full"
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    for p in parts:  # every name checked before the first (long) part starts
        if p not in runners:
            ap.error(f"unknown part {p!r}; use {', '.join(parts_all)}")
    for p in parts:
        left = budget_left()
        if left is not None and left <= 0:
            # the stored result of an earlier run stays; the suite log says this part was not rerun
            say(f"[{p}] skipped: the suite's time budget is spent")
            _suite_log(bench, mode, p, "skipped (time budget spent)", 0.0)
            continue
        t0 = time.perf_counter()
        cuts = BUDGET_CUTS
        out = runners[p](cfg)
        out["elapsed"] = time.perf_counter() - t0
        out["command"] = f"python -m bench.{bench}{' --quick' if args.quick else ''} --parts {p}"
        out["env"] = env(p) if env else dict(BENCH_ENV)
        save_part(path, mode, p, out)
        _suite_log(bench, mode, p, "run" if BUDGET_CUTS == cuts else "run, cut short at the budget", out["elapsed"])
        say(f"[{p}] done in {out['elapsed']:.0f} s -> {path}")
    return 0


SUITE_LOG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "suite.json")


def _suite_log(bench, mode, part, status, elapsed):
    """Inside ``python -m bench``: record what each part of this run did (bench/results/suite.json)."""
    if budget_left() is None:
        return
    data = load(SUITE_LOG)
    run = data.setdefault(mode, {})
    run.setdefault("parts", []).append({"bench": bench, "part": part, "status": status, "elapsed": elapsed})
    store_json(data, SUITE_LOG)


def fit_power(ns, vals, orders=None):
    """Least-squares fit vals = f_inf + C n^-p over p in a scan; returns (f_inf, C, p, rms residual)."""
    import numpy as np
    ns = np.asarray(ns, float)
    vals = np.asarray(vals, float)
    best = None
    for p in (orders if orders is not None else np.linspace(0.3, 3.0, 271)):
        A = np.stack([np.ones_like(ns), ns ** -p], axis=1)
        coef, *_ = np.linalg.lstsq(A, vals, rcond=None)
        r = float(np.sqrt(np.mean((A @ coef - vals) ** 2)))
        if best is None or r < best[3] - 1e-15:
            best = (float(coef[0]), float(coef[1]), float(p), r)
    return best


def extrapolate(ns, vals, k=4):
    """Richardson-type reference from the ``k`` finest grids: fitted order, and order 1 for comparison."""
    order = sorted(range(len(ns)), key=lambda i: ns[i])[-k:]
    n_f = [ns[i] for i in order]
    v_f = [vals[i] for i in order]
    f_p, C_p, p, r_p = fit_power(n_f, v_f)
    f_1, C_1, _, r_1 = fit_power(n_f, v_f, orders=[1.0])
    # a fitted order outside [0.5, 2.5] means the points do not resolve an order: keep order 1
    use_fit = 0.5 <= p <= 2.5
    return {"grids": n_f, "ref_fitted_order": f_p, "fitted_order": p, "fit_rms": r_p,
            "ref_order1": f_1, "fit_rms_order1": r_1, "reference": f_p if use_fit else f_1,
            "reference_kind": f"fit f_inf + C n^-p over n = {n_f}, p = {p:.2f}" if use_fit
            else f"fit f_inf + C/n over n = {n_f} (fitted p = {p:.2f} outside [0.5, 2.5])"}


def extrapolate_joint(per_scheme, k=4):
    """One continuum reference for several schemes: fit f_inf + C_s n^-p_s jointly over each scheme's ``k``
    finest grids (the schemes must converge to the same value), orders scanned in [0.5, 2.5]."""
    import itertools
    import numpy as np
    data = []
    for ns, vals in per_scheme:
        idx = sorted(range(len(ns)), key=lambda i: ns[i])[-k:]
        data.append((np.array([ns[i] for i in idx], float), np.array([vals[i] for i in idx], float)))
    m = len(data)
    y = np.concatenate([v for _, v in data])

    def solve(ps):
        cols = [np.ones_like(y)]
        off = 0
        for j, (n, _) in enumerate(data):
            c = np.zeros_like(y)
            c[off:off + n.size] = n ** -ps[j]
            cols.append(c)
            off += n.size
        A = np.stack(cols, axis=1)
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        return coef, float(np.sqrt(np.mean((A @ coef - y) ** 2)))

    grid = np.linspace(0.5, 2.5, 41)
    best = None
    for ps in itertools.product(grid, repeat=m):
        coef, r = solve(ps)
        if best is None or r < best[2] - 1e-15:
            best = (coef, ps, r)
    coef1, r1 = solve([1.0] * m)
    return {"grids": [d[0].astype(int).tolist() for d in data], "reference": float(best[0][0]),
            "fitted_orders": [float(p) for p in best[1]], "fit_rms": best[2], "ref_order1": float(coef1[0]),
            "fit_rms_order1": r1,
            "reference_kind": "joint fit f_inf + C_s n^-p_s over the schemes' finest grids "
                              f"{[d[0].astype(int).tolist() for d in data]}, p_s = "
                              f"{', '.join(f'{p:.2f}' for p in best[1])}"}


def observed_orders(ns, errs):
    """Local orders log(e_i/e_{i+1}) / log(n_{i+1}/n_i) and a least-squares slope."""
    import numpy as np
    loc = []
    for i in range(1, len(ns)):
        a, b = abs(errs[i - 1]), abs(errs[i])
        loc.append(math.log(a / b) / math.log(ns[i] / ns[i - 1]) if a > 0 and b > 0 else None)
    ok = [(n, abs(e)) for n, e in zip(ns, errs) if e and abs(e) > 0]
    slope = None
    if len(ok) >= 2:
        x = np.log([o[0] for o in ok])
        y = np.log([o[1] for o in ok])
        slope = float(-np.polyfit(x, y, 1)[0])
    return loc, slope


def _quiet():
    warnings.simplefilter("ignore")


def _sc(n, vf=0.2):
    import fftmre
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fftmre.lattice("sc", vf, n)


def _other_fraction(n, target=0.2):
    """A second SC geometry at the same grid with a different voxelised fraction (for d/dc)."""
    c0 = _sc(n).volume_fraction
    best = None
    for k in range(1, 60):
        for v in (0.2 - 0.0025 * k, 0.2 + 0.0025 * k):
            c = _sc(n, v).volume_fraction
            if abs(c - c0) > 1e-9:
                if best is None or abs(c - target) < abs(best[1] - target):
                    best = (v, c)
        if best is not None:
            return best
    raise RuntimeError(f"no second fraction at n = {n}")


def _uniaxial(strain, increments=1, duration=1.0):
    import fftmre
    return [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 1.0 - strain]],
                        P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]], duration=duration, increments=increments)]


def _timed_solve(rve, mats, steps, **kw):
    """fftmre.solve with wall time split into set-up (incl. FFT plans) and solve; never raises."""
    import numpy as np
    import fftmre
    t0 = time.perf_counter()
    rec = {"converged": True, "error": ""}
    try:
        res = fftmre.solve(rve, mats, steps, **kw)
    except fftmre.ConvergenceError as e:
        res = e.result
        rec.update(converged=False, error=str(e)[:300])
    rec["wall"] = time.perf_counter() - t0
    info = res.info or {}
    rec["setup_time"] = info.get("setup_time")
    rec["plan_time"] = info.get("plan_time")
    rec["solve_time"] = rec["wall"] - (info.get("setup_time") or 0.0)
    rec["threads"] = info.get("threads")
    rec["newton"] = int(np.sum(res.newton_iterations)) if len(res.newton_iterations) else 0
    rec["krylov"] = int(np.sum(res.krylov_iterations)) if len(res.krylov_iterations) else 0
    rec["cutbacks"] = int(np.sum(res.cutbacks)) if len(res.cutbacks) else 0
    rec["increments_done"] = int(res.n_increments)
    rec["time_per_increment"] = rec["solve_time"] / max(1, rec["increments_done"])
    return res, rec


def _warmup(disc, magnetic=False, viscous=False):
    """Tiny solve so that numba kernels are loaded before anything is timed."""
    import fftmre
    mats = _materials(1e1, chi=30.0 if magnetic else 0.0, viscous=viscous)
    steps = _uniaxial(0.01)
    if magnetic:
        steps = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]],
                             P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]], b=[0, 0, 0.01], increments=1)]
    try:
        fftmre.solve(_sc(8), mats, steps, discretization=disc, tol=1e-5, max_cutbacks=1)
    except fftmre.ConvergenceError:
        pass


def _materials(contrast, chi=0.0, viscous=False):
    import fftmre
    m = fftmre.Material(mu=MATRIX_MU, mu_v=1.52e3 if viscous else 0.0, tau_v=0.22e3, name="matrix")
    p = fftmre.Material(mu=contrast * MATRIX_MU, chi=chi, mu0_ms=2.5, name="particle")
    return [m, p]


# ----------------------------------------------------------------------------------------------
# workers
# ----------------------------------------------------------------------------------------------

def case_permeability(spec):
    from fftmre.magnetostatics import solve_magnetic
    from .magnetic import H_APPLIED, _materials as mag_materials, rayleigh_sc
    disc = spec["disc"]
    solve_magnetic(_sc(8), mag_materials(30.0), H=[0, 0, H_APPLIED], discretization=disc, linear=True)  # warm-up
    for n in spec["sizes"]:
        rve = _sc(n)
        t0 = time.perf_counter()
        res = solve_magnetic(rve, mag_materials(30.0), H=[0, 0, H_APPLIED], discretization=disc, linear=True,
                             tol=spec.get("tol", 1e-8))
        wall = time.perf_counter() - t0
        mu = float(res.B[2] / (4e-7 * math.pi * H_APPLIED))
        c = float(rve.volume_fraction)
        emit({"disc": disc, "n": n, "c_vox": c, "mu_eff": mu, "mu_eff_c02": mu + rayleigh_sc(31.0, 0.2) - rayleigh_sc(31.0, c),
              "rayleigh_cvox": rayleigh_sc(31.0, c), "cg": res.cg, "converged": bool(res.converged), "wall": wall,
              "setup_time": res.setup_time, "solve_time": res.time, "plan_time": res.problem.grid.plan_time
              if hasattr(res.problem, "grid") else None, "threads": res.problem.grid.threads if hasattr(res.problem, "grid") else None})


def _modulus_value(res, strain):
    return float(-res.P[-1][2, 2] / strain / (3.0 * MATRIX_MU))


def case_modulus(spec):
    _quiet()
    disc, strain, contrast = spec["disc"], spec["strain"], spec["contrast"]
    _warmup(disc)
    mats = _materials(contrast)
    runs = [(n, 0.2) for n in spec["sizes"]]
    if spec.get("sens_n"):
        v, _ = _other_fraction(spec["sens_n"])
        runs.append((spec["sens_n"], v))
    for n, vf in runs:
        rve = _sc(n, vf)
        res, rec = _timed_solve(rve, mats, _uniaxial(strain), discretization=disc, tol=spec["tol"], max_krylov=5000,
                                max_cutbacks=2)
        rec.update(disc=disc, n=n, requested_vf=vf, c_vox=float(rve.volume_fraction), contrast=contrast,
                   value=_modulus_value(res, strain) if rec["converged"] else None, sensitivity_case=vf != 0.2)
        emit(rec)


def _ms_steps(b3=0.015, increments=1):
    import fftmre
    return [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]],
                        b=[0, 0, b3], increments=increments)]


def case_magnetostriction(spec):
    _quiet()
    disc = spec["disc"]
    _warmup(disc, magnetic=True)
    mats = _materials(spec["contrast"], chi=30.0)
    runs = [(n, 0.2) for n in spec["sizes"]]
    if spec.get("sens_n"):
        v, _ = _other_fraction(spec["sens_n"])
        runs.append((spec["sens_n"], v))
    for n, vf in runs:
        rve = _sc(n, vf)
        res, rec = _timed_solve(rve, mats, _ms_steps(), discretization=disc, tol=spec["tol"], max_krylov=5000,
                                max_cutbacks=2)
        rec.update(disc=disc, n=n, requested_vf=vf, c_vox=float(rve.volume_fraction), contrast=spec["contrast"],
                   value=float(res.F[-1][2, 2] - 1.0) if rec["converged"] else None, sensitivity_case=vf != 0.2,
                   lateral=float(res.F[-1][0, 0] - 1.0) if rec["converged"] else None)
        emit(rec)


def case_tolerance(spec):
    """Newton tol sweep (kind "newton") or Krylov forcing-cap sweep (kind "krylov") on one problem."""
    _quiet()
    from fftmre.solver import increment, stepping
    disc = spec["disc"]
    _warmup(disc)
    mats = _materials(spec["contrast"])
    rve = _sc(spec["n"])
    steps = _uniaxial(spec["strain"])
    base = increment.NewtonOptions

    def with_cap(cap):
        def make(*a, **k):
            k.setdefault("krylov_tol_max", cap)
            return base(*a, **k)
        return make

    for kind, val in [("reference", spec["ref_tol"])] + [(spec["kind"], v) for v in spec["values"]]:
        stepping.NewtonOptions = with_cap(val) if kind == "krylov" else base
        tol = spec["krylov_newton_tol"] if kind == "krylov" else val
        res, rec = _timed_solve(rve, mats, steps, discretization=disc, tol=tol, max_krylov=5000, max_cutbacks=2)
        stepping.NewtonOptions = base
        rec.update(disc=disc, kind=kind, value=val, tol=tol, n=spec["n"],
                   P33=float(res.P[-1][2, 2]) if rec["converged"] else None,
                   residual=float(res.residual[-1]) if len(res.residual) else None)
        emit(rec)


def case_timestep(spec):
    _quiet()
    import numpy as np
    disc, method = spec["disc"], spec["method"]
    _warmup(disc, viscous=True)
    mats = _materials(spec["contrast"], viscous=True)
    rve = _sc(spec["n"])
    for k in spec["factors"]:
        steps = _uniaxial(0.1, increments=5 * k, duration=0.1) + _uniaxial(0.1, increments=20 * k, duration=0.4)
        res, rec = _timed_solve(rve, mats, steps, discretization=disc, tol=1e-9, viscous_update=method,
                                max_krylov=5000, max_cutbacks=0)
        # the coarsest schedule's times (every k-th row) are common to every run
        rec.update(disc=disc, method=method, factor=k, dt_ramp=0.1 / (5 * k), dt_hold=0.4 / (20 * k),
                   t_common=np.asarray(res.time)[::k].tolist() if rec["converged"] else None,
                   P33_common=np.asarray(res.P)[::k, 2, 2].tolist() if rec["converged"] else None,
                   n=spec["n"], contrast=spec["contrast"])
        emit(rec)


def case_cap(spec):
    _quiet()
    disc, inc = spec["disc"], spec["incompressibility"]
    _warmup(disc)
    rve = _sc(spec["n"])
    for c in spec["contrasts"]:
        res, rec = _timed_solve(rve, _materials(c), _uniaxial(spec["strain"], spec.get("increments", 1)),
                                discretization=disc,
                                incompressibility=inc, tol=spec["tol"], max_krylov=spec.get("max_krylov", 5000),
                                max_cutbacks=2)
        rec.update(disc=disc, incompressibility=inc, contrast=c, n=spec["n"], strain=spec["strain"],
                   P33=float(res.P[-1][2, 2]) if rec["converged"] else None,
                   max_J_error=float(res.max_J_error[-1]) if rec["converged"] else None)
        emit(rec)
        if not rec["converged"]:
            break


CASES = {"permeability": case_permeability, "modulus": case_modulus, "magnetostriction": case_magnetostriction,
         "tolerance": case_tolerance, "timestep": case_timestep, "cap": case_cap}


# ----------------------------------------------------------------------------------------------
# orchestration: run the workers, then errors, references and orders
# ----------------------------------------------------------------------------------------------

def _series(module, kind, spec, cap, label):
    say(f"[{label}] {json.dumps(spec)[:160]} ...")
    res, status, err, el = run_case(module, kind, spec, cap)
    for r in res:
        say("   " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()
                              if k in ("disc", "n", "value", "mu_eff", "wall", "krylov", "cg", "converged", "contrast",
                                       "kind", "factor", "method", "P33")))
    if status != "ok":
        say(f"   {status}: {err[-400:]}")
    return res, status, err, el


def run_permeability(cfg):
    from .magnetic import maxwell_garnett, rayleigh_sc
    out = {"problem": "SC 20 %, linear particles mu_p = 31 (chi = 30), matrix mu = 1 (vacuum), H = (0, 0, 1e3) A/m, "
                      "solve_magnetic tol 1e-8", "series": [],
           "rayleigh_02": rayleigh_sc(31.0, 0.2), "maxwell_garnett_02": maxwell_garnett(31.0, 0.2)}
    for disc in cfg["perm_discs"]:
        res, status, err, el = _series("bench.accuracy", "permeability", {"disc": disc, "sizes": cfg["perm_sizes"]},
                                       cfg["case_cap"] * 2, "permeability")
        out["series"].append({"disc": disc, "rows": res, "status": status, "elapsed": el})
    return analyze_permeability(out)


def analyze_permeability(out):
    for s in out["series"]:
        for r in s["rows"]:
            r["value_c02"] = r["mu_eff_c02"]
            r["value"] = r["mu_eff"]
    # Richardson at the theoretical order of a voxelised interface (first order): the free-order fit
    # over 56-128^3 (orders 0.5-0.65) lands 0.6 % below Rayleigh's formula, which at c = 0.2 is exact to
    # about 1e-4 (tests/test_magnetostatics.py), while the order-1 value agrees with it to 0.07 % and the errors against it fall at
    # order 1.0 from 64^3 to 128^3 in both schemes; the free fit stays in the report as a sensitivity
    _analyze_joint(out, order1=True)
    for s in out["series"]:
        if s.get("reference") is not None:
            s["ref_vs_rayleigh"] = (s["reference"] - out["rayleigh_02"]) / out["rayleigh_02"]
            for r in s["rows"]:
                if r.get("err_rel") is not None:
                    r["err_rel_chi"] = (r["value_c02"] - s["reference"]) / (s["reference"] - 1.0)
                r["err_raw_vs_rayleigh_cvox"] = (r["mu_eff"] - r["rayleigh_cvox"]) / r["rayleigh_cvox"]
    return out


def _analyze_joint(out, order1=False):
    """Errors of every scheme's series against one joint Richardson reference (per-scheme fits kept).

    ``order1``: the reference is the joint fit at order 1 (the free-order fit is kept beside it)."""
    usable = []
    for s in out["series"]:
        main = [r for r in s["rows"] if not r.get("sensitivity_case") and r.get("value_c02") is not None]
        if len(main) >= 3:
            ns = [r["n"] for r in main]
            s["extrapolation_own"] = extrapolate(ns, [r["value_c02"] for r in main])
            usable.append((s, main))
    if not usable:
        return out
    joint = extrapolate_joint([([r["n"] for r in m], [r["value_c02"] for r in m]) for _, m in usable])
    if order1:
        joint = dict(joint, reference_free_order=joint["reference"], reference=joint["ref_order1"],
                     reference_kind="joint Richardson extrapolation f_inf + C_s / n (first order) over the schemes' "
                                    f"finest grids {joint['grids']}; free-order fit {joint['reference']:.6g} "
                                    f"(p_s = {', '.join(f'{p:.2f}' for p in joint['fitted_orders'])})")
    out["joint_extrapolation"] = joint
    ref = joint["reference"]
    for s, main in usable:
        s["extrapolation"] = dict(joint, fitted_order=1.0 if order1 else joint["fitted_orders"][usable.index((s, main))])
        s["reference"] = ref
        for r in main:
            r["err_rel"] = (r["value_c02"] - ref) / abs(ref)
            r["err_rel_raw"] = (r["value"] - ref) / abs(ref)
        loc, slope = observed_orders([r["n"] for r in main], [r["err_rel"] for r in main])
        s.update(local_orders=loc, observed_order=slope)
    return out


def _corrected_series(res, label):
    """Sensitivity-corrected values (to c = 0.2), reference, errors and orders of one scheme's series."""
    main = [r for r in res if not r.get("sensitivity_case") and r.get("value") is not None]
    sens = [r for r in res if r.get("sensitivity_case") and r.get("value") is not None]
    S = None
    if sens:
        a = sens[0]
        b = next((r for r in main if r["n"] == a["n"]), None)
        if b is not None and abs(a["c_vox"] - b["c_vox"]) > 0:
            S = (a["value"] - b["value"]) / (a["c_vox"] - b["c_vox"])
    for r in main:
        r["value_c02"] = r["value"] + (S * (0.2 - r["c_vox"]) if S is not None else 0.0)
    return {"sensitivity_dvalue_dc": S, "sensitivity_case": sens[0] if sens else None}


def run_modulus(cfg):
    out = {"problem": "SC 20 %, incompressible neo-Hookean phases, matrix mu = 1.03 kPa, particle contrast CAPPED at "
                      "1e2, uniaxial compression 0.2 % in one increment with stress-free sides, tol 1e-8; "
                      "value = -P33 / (0.002 * 3 mu_matrix) (effective Young's modulus over the matrix's)",
           "contrast": 1e2, "strain": 0.002, "series": []}
    for disc in cfg["mod_discs"]:
        spec = {"disc": disc, "sizes": cfg["mod_sizes"], "strain": 0.002, "contrast": 1e2, "tol": 1e-8,
                "sens_n": cfg["mod_sens_n"]}
        res, status, err, el = _series("bench.accuracy", "modulus", spec, cfg["case_cap"] * 3, "modulus")
        s = {"disc": disc, "rows": res, "status": status, "elapsed": el}
        out["series"].append(s)
    return analyze_corrected(out)


def analyze_corrected(out):
    for s in out["series"]:
        s.update(_corrected_series(s["rows"], ""))
    return _analyze_joint(out)


def run_magnetostriction(cfg):
    out = {"problem": "SC 20 %, elastic incompressible matrix mu = 1.03 kPa, particles chi = 30, mu0 ms = 2.5 T, "
                      "particle modulus CAPPED at 1e2 x the matrix's, b = (0, 0, 15 mT) in one increment, "
                      "stress free, tol 1e-6; value = F33 - 1", "contrast": 1e2, "series": []}
    for disc in cfg["ms_discs"]:
        spec = {"disc": disc, "sizes": cfg["ms_sizes"], "contrast": 1e2, "tol": 1e-6, "sens_n": cfg["ms_sens_n"]}
        res, status, err, el = _series("bench.accuracy", "magnetostriction", spec, cfg["case_cap"] * 3,
                                       "magnetostriction")
        s = {"disc": disc, "rows": res, "status": status, "elapsed": el}
        out["series"].append(s)
    return analyze_corrected(out)


def run_tolerance(cfg):
    out = {"problem": f"SC 20 %, {cfg['tol_n']}^3, incompressible, contrast 1e2, 5 % compression in one increment "
                      "(mixed, MINRES); error = |P33 - P33(tol = 1e-11)| / |P33(tol = 1e-11)|. The Krylov sweep "
                      "changes the forcing cap krylov_tol_max of NewtonOptions (default 1e-2; not a solve() "
                      "option, set in the benchmark process) at Newton tol 1e-8", "series": []}
    jobs = [("newton", d, cfg["tol_values"]) for d in cfg["tol_discs"]] + \
           [("krylov", d, cfg["krylov_values"]) for d in cfg["krylov_discs"]]
    for kind, disc, values in jobs:
        spec = {"disc": disc, "n": cfg["tol_n"], "contrast": 1e2, "strain": 0.05, "kind": kind, "values": values,
                "ref_tol": 1e-11, "krylov_newton_tol": 1e-8}
        res, status, err, el = _series("bench.accuracy", "tolerance", spec, cfg["case_cap"] * 2, "tolerance")
        ref = next((r for r in res if r["kind"] == "reference" and r["converged"]), None)
        for r in res:
            if ref is not None and r.get("P33") is not None:
                r["err_rel"] = abs(r["P33"] - ref["P33"]) / abs(ref["P33"])
        out["series"].append({"kind": kind, "disc": disc, "rows": res, "status": status, "elapsed": el})
    return out


def run_timestep(cfg):
    import numpy as np
    out = {"problem": f"SC 20 %, {cfg['ts_n']}^3, {cfg['ts_disc']}, paper's viscous matrix (mu 1.03 kPa, mu_v 1.52 kPa, "
                      f"tau_v 0.22 kPa s), particles capped at {cfg['ts_contrast']:.0e} x mu, F33 ramped to 0.9 in 0.1 s (5 k increments) and held 0.4 s "
                      "(20 k increments), stress-free sides, tol 1e-9; error = max_t |P33 - P33_ref| / max_t |P33_ref| "
                      "on the coarsest schedule's times; P33_ref = Richardson extrapolation (order 1) of the two "
                      "finest runs", "series": []}
    for method in cfg["ts_methods"]:
        spec = {"disc": cfg["ts_disc"], "method": method, "n": cfg["ts_n"], "contrast": cfg["ts_contrast"],
                "factors": cfg["ts_factors"]}
        res, status, err, el = _series("bench.accuracy", "timestep", spec, cfg["case_cap"] * 3, "timestep")
        ok = [r for r in res if r["converged"]]
        s = {"method": method, "disc": cfg["ts_disc"], "rows": res, "status": status, "elapsed": el}
        if len(ok) >= 3:
            a, b = np.array(ok[-2]["P33_common"]), np.array(ok[-1]["P33_common"])
            ref = 2.0 * b - a
            scale = float(np.abs(ref).max())
            for r in ok:
                r["err_rel"] = float(np.abs(np.array(r["P33_common"]) - ref).max() / scale)
            loc, slope = observed_orders([r["factor"] for r in ok[:-1]], [r["err_rel"] for r in ok[:-1]])
            s.update(local_orders=loc, observed_order=slope, P33_ref=ref.tolist(), t_common=ok[0]["t_common"])
        out["series"].append(s)
    return out


def _cap_sweep(cfg, key, n, strain, increments, series, load):
    """P33 against the particle/matrix modulus ratio, error relative to the stiffest (8e7) answer."""
    out = {"problem": f"SC 20 %, {n}^3, incompressible phases, uniaxial compression {100 * strain:.0f} % in "
                      f"{'one increment' if increments == 1 else f'{increments} increments'} ({load}), tol 1e-8, "
                      "max_krylov 5000; error = P33(cap) / P33(8e7) - 1", "series": []}
    for disc, inc in series:
        spec = {"disc": disc, "incompressibility": inc, "n": n, "strain": strain, "increments": increments,
                "contrasts": cfg["cap_contrasts"], "tol": 1e-8}
        # a series stops at its cap: a scheme that fails at one contrast fails at the stiffer ones too
        res, status, err, el = _series("bench.accuracy", "cap", spec, cfg.get("sweep_cap", cfg["case_cap"]) * 4, key)
        ref = next((r for r in res if r["contrast"] == max(cfg["cap_contrasts"]) and r["converged"]), None)
        for r in res:
            if ref is not None and r.get("P33") is not None:
                r["err_rel"] = r["P33"] / ref["P33"] - 1.0
        done = {r["contrast"] for r in res}
        out["series"].append({"disc": disc, "incompressibility": inc, "rows": res, "status": status, "elapsed": el,
                              "not_run": [c for c in cfg["cap_contrasts"] if c not in done],
                              "reference_contrast": ref["contrast"] if ref else None})
    return out


def run_cap(cfg):
    return _cap_sweep(cfg, "cap", cfg["cap_n"], cfg["cap_strain"], 1, cfg["cap_series"],
                      "SMALL load; the 20 % compression sweep follows in the next table")


def run_cap_large(cfg):
    """The cap sweep at the paper's 20 % compression, where the gaps between particles close."""
    return _cap_sweep(cfg, "cap_large", cfg["capl_n"], cfg["capl_strain"], cfg["capl_increments"],
                      cfg["capl_series"], "LARGE load: the column gaps close, so the particles' deformation "
                      "matters more than at 2 %")


RUNNERS = {"permeability": run_permeability, "modulus": run_modulus, "magnetostriction": run_magnetostriction,
           "tolerance": run_tolerance, "timestep": run_timestep, "cap": run_cap, "cap_large": run_cap_large}


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "_case":
        CASES[argv[1]](json.loads(argv[2]))
        return 0
    ap = argparse.ArgumentParser(prog="python -m bench.accuracy", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--parts", default=",".join(PARTS))
    ap.add_argument("--reanalyze", action="store_true", help="recompute references and errors from the stored rows")
    args = ap.parse_args(argv)
    mode = "quick" if args.quick else "full"
    if args.reanalyze:
        data = load(RESULTS).get(mode, {})
        for p, fn in (("permeability", analyze_permeability), ("modulus", analyze_corrected),
                      ("magnetostriction", analyze_corrected)):
            if p in data:
                save_part(RESULTS, mode, p, fn(data[p]), machine=False)
        say(f"re-analysed {RESULTS}")
        return 0
    return run_parts(ap, args, "accuracy", RESULTS, RUNNERS, PARTS, MODES[mode])


if __name__ == "__main__":
    sys.exit(main())
