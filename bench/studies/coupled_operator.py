"""Cost of one coupled (magneto-mechanical) Krylov iteration of the fe scheme against a mechanical one.

    python -m bench.studies.coupled_operator --sizes 16,32 --label after
    python -m bench.studies.coupled_operator --sizes 64 --label after --minres 20
    python -m bench.studies.coupled_operator --report-only

SC 20 %, fftmre.paper_materials() (viscous PDMS matrix, CIP particles chi = 30, mu0 ms = 2.5 T), fe
scheme, mixed pressures, Fbar fully prescribed (the symmetric system MINRES solves). One fixed state,
the same for both problems: Fbar = diag(lam^-1/2, lam^-1/2, lam), lam = 0.97, a random nodal u (1e-3
voxel), and for the coupled problem Hbar = (0, 0, 5) in the scaled field unit H0 = sqrt(sigma0 / mu0)
(~ 0.18 T, the particles partly saturated) plus a random nodal phi; the viscous branch at dt = 0.1 s.

Per size, in one process (ratios measured in one run):

- ``mech_apply``: one mechanical operator application (the fused Q1 operator);
- ``coupled_apply_unfused``: one coupled application by the per-point path (gradient -> mechanical
  tangent -> magnetic tangent -> divergence), with its breakdown: ``grad_u``, ``mech_tangent``,
  ``mean_dP``, ``grad_phi``, ``mag_tangent`` (the magnetic Hessian and the cross terms: one kernel),
  ``div_B``, ``mean_dB``, ``div_P``, ``p_rows``, and ``python`` = the rest. The fe operator does no
  FFT: the FFTs are all in the preconditioner (``mech_precond``, ``coupled_precond``);
- ``coupled_apply_fused``: the same application by the fused coupled kernel, when the problem has it;
- ``minres_*``: the time per iteration of a real MINRES solve (operator + preconditioner + vector work)
  of ``--minres`` iterations (check=0, rtol 0, so every run does the same count) from a random rhs.

Times are medians over ``--reps`` calls, wall (perf_counter) and CPU (process_time) beside each other;
FFT planning (set-up) and numba's first call (compile or cache load) are reported apart. Results merge
into bench/results/coupled_operator.json under the label; COUPLED_OPERATOR.md is written by hand from it.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "coupled_operator.json")


def _say(msg):
    print(msg, flush=True)


def _timed(fn, reps):
    """(median wall s, median cpu s) of ``reps`` calls of fn()."""
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def build(n, magnetic):
    """(problem, set-up wall s) at the study's fixed state (see the module docstring)."""
    import numpy as np

    import fftmre
    from fftmre.cell import build_cell_problem
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rve = fftmre.lattice("sc", 0.2, n)
    t0 = time.perf_counter()
    problem = build_cell_problem(np.asarray(rve.phase), rve.size, list(fftmre.paper_materials()),
                                 dict(rigid_particles=False), magnetic=magnetic)
    setup = time.perf_counter() - t0
    problem.model.begin_increment(0.1)
    lam = 0.97
    Fbar = np.diag([lam ** -0.5, lam ** -0.5, lam])
    problem.set_control(np.zeros((3, 3), bool), np.zeros((3, 3)))
    rng = np.random.default_rng(0)
    h = min(problem.grid.voxel_size)
    problem.u[...] = 1e-3 * h * rng.standard_normal(problem.u.shape)
    problem.Fbar = Fbar
    if magnetic:
        problem.phi[...] = 0.05 * h * rng.standard_normal(problem.phi.shape)
        problem.Hbar = np.array([0.0, 0.0, 5.0])
        problem.evaluate(problem.u, problem.p, Fbar, problem.phi, problem.Hbar)
    else:
        problem.evaluate(problem.u, problem.p, Fbar)
    return problem, setup


def _unfused_parts(problem, x, reps):
    """Times of the pieces of the per-point coupled application (CellProblem.apply, has_phi)."""
    import numpy as np
    s = problem.slices
    g = problem.grid
    disc, model, mag = problem.disc, problem.model, problem.magnetic
    du = x[s[0]].reshape(3, *g.shape)
    dp = x[s[1]] if problem.has_p else problem._zero_p
    dphi = x[s[3]].reshape(1, *g.shape)
    dFbar = np.zeros((3, 3))
    dHbar = np.zeros(3)
    y = np.zeros(problem.size)
    F, dF, dP, dH, dB = problem.F, problem.dF, problem.dP, problem.dH, problem.dB

    def grad_u():
        disc.gradient(du, dF)
        dF[...] += dFbar

    def mech():
        model.tangent_apply(F.reshape(-1, 3, 3), problem.p, problem.Jbar, dF.reshape(-1, 3, 3), dp,
                            dP.reshape(-1, 3, 3), problem.dc)

    def grad_phi():
        disc.gradient(dphi, dH)
        np.subtract(dHbar, dH, out=dH)

    parts = {
        "grad_u": grad_u,
        "mech_tangent": mech,
        "mean_dP": lambda: disc.mean(dP),
        "grad_phi": grad_phi,
        "mag_tangent": lambda: mag.tangent_apply(dF.reshape(-1, 3, 3), dH.reshape(-1, 3), dP.reshape(-1, 3, 3), dB),
        "div_B": lambda: disc.divergence(dB.reshape(problem.nv, problem.nq, 1, 3), y[s[3]].reshape(1, *g.shape)),
        "mean_dB": lambda: np.tensordot(problem.w, dB.reshape(problem.nv, problem.nq, 3).mean(axis=0), axes=(0, 0)),
        "div_P": lambda: disc.divergence(dP, y[s[0]].reshape(3, *g.shape)),
        "p_rows": lambda: problem._pressure_rows(y[s[1]]),
    }
    out = {}
    for name, fn in parts.items():
        fn()
        out[name] = _timed(fn, reps)
    return out


def _minres_per_iteration(problem, iters, seed=3):
    """(wall s, cpu s) per iteration of a MINRES solve of ``iters`` iterations (no early stop)."""
    import numpy as np

    from fftmre.solver.krylov import minres
    b = np.random.default_rng(seed).standard_normal(problem.size)
    minres(problem.apply, b, problem.apply_preconditioner, rtol=0.0, maxiter=2, check=0)  # warm
    t0, c0 = time.perf_counter(), time.process_time()
    _, info = minres(problem.apply, b, problem.apply_preconditioner, rtol=0.0, maxiter=iters, check=0)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    k = max(info.iterations, 1)
    return wall / k, cpu / k, int(info.iterations)


def measure(n, reps, minres_iters):
    import numpy as np
    rec = {"n": n, "reps": reps, "minres_iterations": minres_iters,
           "threads": os.environ.get("NUMBA_NUM_THREADS"), "loadavg_start": os.getloadavg()[0]}
    mech, rec["setup_mech"] = build(n, False)
    coup, rec["setup_coupled"] = build(n, True)
    rng = np.random.default_rng(1)
    xm = rng.standard_normal(mech.size)
    xc = rng.standard_normal(coup.size)
    ym, yc = np.empty(mech.size), np.empty(coup.size)
    zm, zc = np.empty(mech.size), np.empty(coup.size)

    # first calls apart (numba compile or cache load)
    t0 = time.perf_counter()
    mech.apply(xm, out=ym)
    rec["first_mech_apply"] = time.perf_counter() - t0
    has_fused = bool(getattr(coup, "fused", False))
    rec["coupled_has_fused"] = has_fused
    if has_fused:
        t0 = time.perf_counter()
        coup.apply(xc, out=yc)
        rec["first_coupled_fused_apply"] = time.perf_counter() - t0
        coup.fused = False
    t0 = time.perf_counter()
    coup.apply(xc, out=yc)
    rec["first_coupled_unfused_apply"] = time.perf_counter() - t0
    mech.apply_preconditioner(ym, out=zm)
    coup.apply_preconditioner(yc, out=zc)

    rec["mech_apply"] = _timed(lambda: mech.apply(xm, out=ym), reps)
    rec["mech_precond"] = _timed(lambda: mech.apply_preconditioner(ym, out=zm), reps)
    rec["coupled_precond"] = _timed(lambda: coup.apply_preconditioner(yc, out=zc), reps)
    rec["coupled_apply_unfused"] = _timed(lambda: coup.apply(xc, out=yc), reps)
    parts = _unfused_parts(coup, xc, reps)
    rec["unfused_parts"] = parts
    rec["unfused_python"] = tuple(a - sum(p[i] for p in parts.values()) for i, a in
                                  enumerate(rec["coupled_apply_unfused"]))
    y_unfused = yc.copy()
    rec["minres_mech"] = _minres_per_iteration(mech, minres_iters)
    rec["minres_coupled_unfused"] = _minres_per_iteration(coup, minres_iters)
    if has_fused:
        coup.fused = True
        rec["coupled_apply_fused"] = _timed(lambda: coup.apply(xc, out=yc), reps)
        rec["fused_vs_unfused_rel_diff"] = float(np.abs(yc - y_unfused).max() / np.abs(y_unfused).max())
        rec["minres_coupled_fused"] = _minres_per_iteration(coup, minres_iters)
    rec["loadavg_end"] = os.getloadavg()[0]
    m = rec["mech_apply"][0]
    _say(f"[{n}^3] mech apply {1e3 * m:.2f} ms, coupled unfused {1e3 * rec['coupled_apply_unfused'][0]:.2f} ms "
         f"({rec['coupled_apply_unfused'][0] / m:.1f}x)"
         + (f", fused {1e3 * rec['coupled_apply_fused'][0]:.2f} ms ({rec['coupled_apply_fused'][0] / m:.2f}x)"
            if has_fused else ""))
    _say("   parts (ms): " + ", ".join(f"{k} {1e3 * v[0]:.2f}" for k, v in parts.items())
         + f", python {1e3 * rec['unfused_python'][0]:.2f}")
    _say(f"   precond mech {1e3 * rec['mech_precond'][0]:.2f} ms, coupled {1e3 * rec['coupled_precond'][0]:.2f} ms")
    mm = rec["minres_mech"][0]
    _say(f"   MINRES/iteration: mech {1e3 * mm:.2f} ms, "
         f"coupled unfused {1e3 * rec['minres_coupled_unfused'][0]:.2f} ms "
         f"({rec['minres_coupled_unfused'][0] / mm:.2f}x)"
         + (f", fused {1e3 * rec['minres_coupled_fused'][0]:.2f} ms ({rec['minres_coupled_fused'][0] / mm:.2f}x)"
            if has_fused else ""))
    return rec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="16,32")
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--minres", type=int, default=40)
    ap.add_argument("--label", default="run")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    data = {}
    if os.path.exists(RESULTS):
        with open(RESULTS) as f:
            data = json.load(f)
    if a.report_only:
        json.dump(data, sys.stdout, indent=1)
        return
    for n in [int(s) for s in a.sizes.split(",")]:
        rec = measure(n, a.reps, a.minres)
        data.setdefault(a.label, {})[str(n)] = rec
        os.makedirs(os.path.dirname(RESULTS), exist_ok=True)
        with open(RESULTS, "w") as f:
            json.dump(data, f, indent=1)


if __name__ == "__main__":
    main()
