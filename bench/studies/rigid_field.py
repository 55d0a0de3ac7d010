"""Rigid particles under a magnetic field: the paper's stress-free magnetostriction at its contrast.

    python -m bench.studies.rigid_field --grids 16 --modes rigid,full --cap 900
    python -m bench.studies.rigid_field --grids 32 --modes rigid --cap 900
    python -m bench.studies.rigid_field --grids 16 --ratio-only

SC 20 %, the paper's materials (``fftmre.paper_materials()``: viscous PDMS matrix, CIP particles
chi = 30, mu0 ms = 2.5 T, 7.94e7 x the matrix's modulus), as bench/studies/magnetostriction.py sets them up;
every stress of the upper triangle and the diagonal zero, the lower triangle of Fbar zero, the
Eulerian b3 ramped to 50 mT in 0.15 s (the scene's ramp, ``--increments`` equal increments, no hold).
One thread (NUMBA_NUM_THREADS=1, threads=1). Per run: Newton and Krylov (GMRES: the stress control
under a field is nonsymmetric) iterations, Krylov per Newton step, wall and CPU time
(time.process_time(); on the shared machine the CPU time is what a quiet machine's wall time would
be), the final stretches and <m>3. ``rigid`` forces rigid_particles=True (what "auto" now does
here), ``full`` rigid_particles=False; ``--cap`` is the run's max_wall_time (s): a capped run reports
the increments it finished.

The per-iteration cost ratio (``--ratio``, on by default; ``--ratio-only`` for it alone): at the
same grid, one rigid-space Krylov iteration's operator and preconditioner (RigidBodies.apply and
.metric) of the coupled problem at rest under 10 mT over those of the mechanical problem (no field:
the fused mechanical operator), interleaved repeats, the median of the per-pair ratios; and the CPU
time per Krylov iteration of the coupled solve over that of a mechanical solve of the same cell
(5 % compression in 2 increments, rigid particles), which adds the Krylov method's own work.

Results: bench/results/rigid_field.json (one entry per grid, mode and ratio), reported in
bench/studies/RIGID_FIELD.md.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "rigid_field.json")
B_END = 50e-3  # T
RAMP_TIME = 0.15  # s, the scene's


def _setup(n, contrast=None):
    import fftmre
    from bench.studies.magnetostriction import _materials, _rve
    matrix, particle = fftmre.paper_materials()
    mats = _materials(contrast or particle.mu / matrix.mu)
    return _rve(n), mats


def _steps(increments, b=B_END):
    import fftmre
    sc = fftmre.scenes.magnetostriction(b=b, ramp_time=RAMP_TIME, n=8, increments=increments)
    return sc.solver_steps()[:1]  # the ramp, without the hold


def run(n, mode, increments=5, cap=900.0, log=print):
    """One solve of the ramp; returns its row (converged or capped)."""
    import fftmre
    rve, mats = _setup(n)
    steps = _steps(increments)
    t0, c0 = time.perf_counter(), time.process_time()
    error = ""

    def on_inc(r, k):
        log(f"  {n}^3 {mode}: increment {k}: b3 {r.b[-1][2] * 1e3:.1f} mT, F33 {r.F[-1][2, 2]:.8f}, "
            f"{r.newton_iterations[-1]} Newton, {r.krylov_iterations[-1]} Krylov, "
            f"{time.process_time() - c0:.1f} s CPU")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = fftmre.solve(rve, mats, steps, threads=1, rigid_particles=mode == "rigid", max_wall_time=cap,
                               on_increment=on_inc)
        except fftmre.ConvergenceError as exc:
            res, error = exc.result, str(exc).splitlines()[0]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    newton, krylov = res.newton_iterations[1:], res.krylov_iterations[1:]
    per = krylov / np.maximum(newton, 1)
    done = res.n_increments
    return {"n": n, "mode": mode, "rigid": bool(res.info["rigid_particles"]), "increments": increments,
            "finished": int(done), "converged": bool(res.converged and not error), "error": error,
            "newton": newton.tolist(), "krylov": krylov.tolist(),
            "krylov_per_newton": float(krylov.sum() / max(newton.sum(), 1)) if done else None,
            "krylov_per_newton_max": float(per.max()) if done else None,
            "wall": wall, "cpu": cpu, "cap": cap, "b3_mT": float(res.b[-1][2] * 1e3),
            "F11": float(res.F[-1][0, 0]), "F33": float(res.F[-1][2, 2]),
            "m3": float(res.m[-1][2]), "B3": float(res.B[-1][2]), "P_mech_max": float(np.abs(res.P_mech[-1]).max()),
            "loadavg": os.getloadavg()[0]}


def _problem(n, field):
    from fftmre.cell import build_cell_problem
    from fftmre.options import validate_options
    rve, mats = _setup(n)
    pb = build_cell_problem(np.asarray(rve.phase), rve.size, mats, validate_options(threads=1, rigid_particles=True),
                            magnetic=field)
    free = np.array([[1, 1, 1], [0, 1, 1], [0, 0, 1]], bool)
    if field:
        b = np.array([0.0, 0.0, 10e-3]) / pb.magnetic.B0
        pb.set_control(free, np.zeros((3, 3)), H_free=np.ones(3, bool), B_target=b)
        pb.Hbar = b.copy()  # a field at rest: the linearization the first Krylov solve sees
    else:
        pb.set_control(free, np.zeros((3, 3)))
    pb.model.begin_increment(0.01)
    pb.newton_residual(pb.u, pb.p, pb.Fbar)
    return pb


def operator_ratio(n, repeats=7, calls=20):
    """Median over interleaved repeats of the time of ``calls`` rigid-space operator + preconditioner
    applications, coupled over mechanical (CPU time)."""
    pbs = {"coupled": _problem(n, True), "mechanical": _problem(n, False)}
    rng = np.random.default_rng(0)
    xs = {k: rng.standard_normal(pb.bodies.size) for k, pb in pbs.items()}

    def once(k):
        pb, x = pbs[k], xs[k]
        c0 = time.process_time()
        for _ in range(calls):
            pb.bodies.metric(pb.bodies.apply(x))
        return (time.process_time() - c0) / calls

    for k in pbs:  # warm-up: numba, FFT plans
        once(k)
    t = {k: [] for k in pbs}
    ratios = []
    for r in range(repeats):
        for k in (("coupled", "mechanical") if r % 2 == 0 else ("mechanical", "coupled")):
            t[k].append(once(k))
        ratios.append(t["coupled"][-1] / t["mechanical"][-1])
    return {"n": n, "kind": "operator", "repeats": repeats, "calls": calls,
            "coupled_s": statistics.median(t["coupled"]), "mechanical_s": statistics.median(t["mechanical"]),
            "ratio": statistics.median(ratios), "ratio_min": min(ratios), "ratio_max": max(ratios),
            "sizes": {k: int(pb.bodies.size) for k, pb in pbs.items()}, "loadavg": os.getloadavg()[0]}


def solve_ratio(n, increments=2):
    """CPU s per Krylov iteration of the magnetostriction ramp (2 increments to 20 mT) over that of a
    mechanical compression of the same cell (5 % in 2 increments), both with rigid particles, one run."""
    import fftmre
    from fftmre import Step
    rve, mats = _setup(n)
    out = {}
    for kind in ("coupled", "mechanical"):
        if kind == "coupled":
            steps = _steps(increments, b=20e-3)
        else:
            steps = [Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.95]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                          duration=RAMP_TIME, increments=increments)]
        c0 = time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = fftmre.solve(rve, mats, steps, threads=1, rigid_particles=True)
        cpu = time.process_time() - c0 - float(res.info.get("setup_time", 0.0))
        k = int(res.krylov_iterations.sum())
        out[kind] = {"cpu": cpu, "krylov": k, "newton": int(res.newton_iterations.sum()), "per_krylov": cpu / k}
    return {"n": n, "kind": "solve", **out, "ratio": out["coupled"]["per_krylov"] / out["mechanical"]["per_krylov"],
            "loadavg": os.getloadavg()[0]}


def _store(rows, path=RESULTS):
    import json
    data = []
    if os.path.exists(path):
        with open(path) as f:
            data = json.load(f)
    key = lambda r: (r["n"], r.get("mode"), r.get("kind"))  # noqa: E731
    new = {key(r) for r in rows}
    data = [r for r in data if key(r) not in new] + rows
    with open(path, "w") as f:
        json.dump(sorted(data, key=lambda r: (r["n"], str(r.get("kind")), str(r.get("mode")))), f, indent=1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", default="16")
    ap.add_argument("--modes", default="rigid,full")
    ap.add_argument("--increments", type=int, default=5)
    ap.add_argument("--cap", type=float, default=900.0, help="max_wall_time of each solve (s)")
    ap.add_argument("--ratio", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--ratio-only", action="store_true")
    ap.add_argument("--solve-ratio", action=argparse.BooleanOptionalAction, default=True,
                    help="also the per-Krylov CPU ratio of two whole solves (slow at 32^3)")
    ap.add_argument("--out", default=RESULTS, help="the json its rows are merged into")
    a = ap.parse_args(argv)
    for n in [int(v) for v in a.grids.split(",")]:
        rows = []
        if not a.ratio_only:
            for mode in a.modes.split(","):
                r = run(n, mode, a.increments, a.cap, log=lambda s: print(s, flush=True))
                print(f"{n}^3 {mode} (rigid {r['rigid']}): {r['finished']}/{r['increments']} increments"
                      f"{'' if r['converged'] else ' (' + r['error'] + ')'}, Newton {r['newton']}, "
                      f"Krylov {r['krylov']} "
                      f"({r['krylov_per_newton']}/Newton), {r['wall']:.1f} s wall, {r['cpu']:.1f} s CPU, "
                      f"b3 {r['b3_mT']:.1f} mT, F11 {r['F11']:.8f}, F33 {r['F33']:.8f}, <m>3 {r['m3']:.6g} A/m",
                      flush=True)
                rows.append(r)
                _store([r], a.out)
        if a.ratio or a.ratio_only:
            r = operator_ratio(n)
            print(f"{n}^3 operator + preconditioner, coupled / mechanical: {r['ratio']:.2f} "
                  f"({r['coupled_s'] * 1e3:.1f} / {r['mechanical_s'] * 1e3:.1f} ms, range {r['ratio_min']:.2f}-"
                  f"{r['ratio_max']:.2f})", flush=True)
            _store([r], a.out)
            if not a.solve_ratio:
                continue
            r = solve_ratio(n)
            print(f"{n}^3 CPU per Krylov iteration, coupled / mechanical solve: {r['ratio']:.2f} "
                  f"({r['coupled']['per_krylov'] * 1e3:.1f} ms over {r['coupled']['krylov']} / "
                  f"{r['mechanical']['per_krylov'] * 1e3:.1f} ms over {r['mechanical']['krylov']})", flush=True)
            _store([r], a.out)


if __name__ == "__main__":
    main()
