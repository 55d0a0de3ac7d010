"""Where a GMRES iteration's time goes on the coupled Newton systems, and what selective
re-orthogonalization saves (bench/studies/GMRES_COST.md).

Under a field with stress-free (or otherwise free) macroscopic components the Newton systems are
nonsymmetric, and fftmre solves them with M-orthonormal GMRES whose restart is long (up to
512 MB of basis): a short restart stalls on these systems (see ``NewtonOptions.restart``). Every
iteration then passes over the stored basis, 2 x (j + 1) vectors at iteration j, in each Gram-Schmidt
sweep. This study times, on the first increments of real problems, the operator products A, the
preconditioner M and the rest of GMRES (the basis passes and vector updates) apart, with the
Gram-Schmidt pass always repeated (classical Gram-Schmidt twice, the method before) and repeated
only where the Daniel-Gragg-Kaufman-Stewart test asks for it (the default), and checks that the
answers agree.

Cases:
  random_mag   the paper's random RVE (ensemble scene ``random_magnetostriction_ensemble_full``,
               first seed: 20 spheres, c = 0.2, gap 0.1 r, partial-volume voxels, Table 1's
               materials) under the scene's stress-free ramp of b3, first K increments
  sc_mag       SC 20 %, the hard case ``magnetostriction_15mT`` at the paper size (32^3, contrast
               8e7, viscous matrix), first K increments of the fast ramp

Command (one process, CPU seconds, one thread):

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=$PWD python -m bench.studies.gmres_cost run --increments 4
    python -m bench.studies.gmres_cost --report-only
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "bench" / "results" / "gmres_cost.json"
MD = ROOT / "bench" / "studies" / "GMRES_COST.md"
MODES = ("before", "always", "selective")
# the "before" arm: GMRES as it was at this commit (classical Gram-Schmidt twice through BLAS),
# loaded from git so that both run in one process on the same problem
BEFORE = "20c0570"


def _gmres_before():
    import subprocess

    src = subprocess.run(["git", "show", f"{BEFORE}:fftmre/solver/krylov.py"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    import importlib.util
    import tempfile

    path = Path(tempfile.mkdtemp(prefix="fftmre_gmres_before_")) / "krylov_before.py"
    path.write_text(src)  # a real file: numba's cache=True needs one
    spec = importlib.util.spec_from_file_location("krylov_before", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.gmres


def _problem(case, n, increments):
    import fftmre
    from fftmre.scene import Scene

    if case == "random_mag":
        sc = Scene.from_toml(ROOT / "examples" / "random_magnetostriction_ensemble_full.toml",
                             overrides={"rve.n": n} if n else None).validate()
        physics = sc.active_physics()
        rve = sc.realisation_generator()(seed=sc.ensemble_seeds[0])
        mats = sc.solver_materials(physics, every_bin=True)
        steps = sc.solver_steps(physics)[:1]
        opts = sc.solve_options()
    elif case == "sc_mag":
        from bench.cases import case as hard_case

        rve, mats, steps, opts = hard_case("magnetostriction_15mT", "paper")
        opts = dict(opts)
    else:
        raise KeyError(case)
    step = steps[0]
    # the first `increments` increments of the first step (a ramp from zero), same increment length
    frac = increments / step.increments
    short = dataclasses.replace(step, duration=step.duration * frac, increments=increments,
                                b=None if step.b is None else [float(v) * frac for v in step.b])
    short.validate()
    return fftmre, rve, mats, [short], opts


class _Timer:
    """Counts CPU seconds inside A and M of every GMRES call, and of the calls themselves."""

    def __init__(self):
        self.t = {"gmres": 0.0, "A": 0.0, "M": 0.0}
        self.iterations = 0
        self.reorth = 0
        self.calls = 0

    def wrap(self, gmres):
        def timed(A, b, M, **kw):
            def tA(*a):
                t0 = time.process_time()
                r = A(*a)
                self.t["A"] += time.process_time() - t0
                return r

            def tM(*a):
                t0 = time.process_time()
                r = M(*a)
                self.t["M"] += time.process_time() - t0
                return r

            t0 = time.process_time()
            x, info = gmres(tA, b, tM, **kw)
            self.t["gmres"] += time.process_time() - t0
            self.iterations += info.iterations
            self.reorth += getattr(info, "reorthogonalizations", info.iterations)
            self.calls += 1
            return x, info
        return timed


def run_case(case, mode, n, increments):
    import functools

    from fftmre.solver import increment as inc
    from fftmre.solver import krylov

    fftmre, rve, mats, steps, opts = _problem(case, n, increments)
    timer = _Timer()
    orig = inc.gmres
    inc.gmres = timer.wrap(_gmres_before() if mode == "before"
                           else functools.partial(krylov.gmres, reorthogonalize=mode))
    try:
        t0 = time.process_time()
        w0 = time.perf_counter()
        res = fftmre.solve(rve, mats, steps, threads=1, **opts)
        cpu = time.process_time() - t0
        wall = time.perf_counter() - w0
    finally:
        inc.gmres = orig
    F = np.asarray(res.F)[-1]
    m = np.asarray(res.m)[-1]
    return {"case": case, "mode": mode, "grid": int(rve.shape[0]), "increments": increments,
            "converged": bool(res.converged), "newton": int(sum(res.newton_iterations)),
            "krylov": int(sum(res.krylov_iterations)), "gmres_calls": timer.calls,
            "gmres_iterations": timer.iterations, "reorthogonalized": timer.reorth,
            "cpu": cpu, "wall": wall, "cpu_gmres": timer.t["gmres"], "cpu_A": timer.t["A"], "cpu_M": timer.t["M"],
            "F33": float(F[2, 2]), "F11": float(F[0, 0]), "m3": float(m[2])}


def report(rows):
    lines = ["# GMRES on the coupled Newton systems: where an iteration's time goes, and a leaner GMRES",
             "", "Generated by `python -m bench.studies.gmres_cost --report-only` from bench/results/gmres_cost.json;"
             " the module docstring (bench/studies/gmres_cost.py) gives the cases and the command. CPU seconds"
             " (`time.process_time`), one thread, the three variants of a case in one process one after the other"
             " (the machine's other core ran another job throughout).", "",
             "Variants: `before` is GMRES as it was at commit " + BEFORE + ": the basis V and Z = M V both stored"
             " (2 vectors per iteration), classical Gram-Schmidt always twice, each pass three sweeps over the basis"
             " (Z^T w, then w -= V h and M w -= Z h by BLAS gemv), one M per iteration. `always` and `selective` are"
             " the GMRES of fftmre now: only V stored (1 vector per iteration, half the memory), each pass two sweeps"
             " (V . M w, then one chunked update of w), z = M v taken from the M application that measures the new"
             " vector (two M per iteration, a third per repeated pass), the correction M (V^T y); `always` repeats"
             " every pass, `selective` (the default) only where the pass kept less than 1 % of the vector's squared"
             " M-norm. `basis + vectors` = GMRES's time minus its A and M calls.", "",
             "| case | grid | increments | variant | Newton | GMRES its | repeated passes | CPU s | GMRES CPU s |"
             " of which A | M | basis + vectors | per iteration: basis + vectors (ms) | A (ms) | F33 | m3 (A/m) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        rest = r["cpu_gmres"] - r["cpu_A"] - r["cpu_M"]
        it = max(r["gmres_iterations"], 1)
        lines.append(f"| {r['case']} | {r['grid']}^3 | {r['increments']} | {r['mode']} | {r['newton']} | "
                     f"{r['gmres_iterations']} | {r['reorthogonalized']} | {r['cpu']:.1f} | {r['cpu_gmres']:.1f} | "
                     f"{r['cpu_A']:.1f} | {r['cpu_M']:.1f} | {rest:.1f} ({rest / max(r['cpu_gmres'], 1e-9) * 100:.0f} %) | "
                     f"{rest / it * 1e3:.1f} | {r['cpu_A'] / it * 1e3:.1f} | {r['F33']:.10f} | {r['m3']:.4f} |")
    lines.append("")
    by = {}
    for r in rows:
        by.setdefault((r["case"], r["grid"], r["increments"]), {})[r["mode"]] = r
    for key, d in by.items():
        if "before" in d and "selective" in d:
            a, s = d["before"], d["selective"]
            ra = a["cpu_gmres"] - a["cpu_A"] - a["cpu_M"]
            rs = s["cpu_gmres"] - s["cpu_A"] - s["cpu_M"]
            lines.append(f"- {key[0]} {key[1]}^3: whole solve {a['cpu']:.1f} -> {s['cpu']:.1f} CPU s "
                         f"({s['cpu'] / a['cpu']:.2f}x); GMRES's own work {ra:.1f} -> {rs:.1f} s; iterations "
                         f"{a['gmres_iterations']} -> {s['gmres_iterations']}; F33 differs by "
                         f"{abs(a['F33'] - s['F33']):.1e}, m3 by {abs(a['m3'] - s['m3']) / max(abs(a['m3']), 1e-300):.1e} (relative).")
    lines += ["", "What the numbers say:", "",
              "- The three variants take the same iterations and give the same answers (to round-off), so the"
              " difference is cost alone. In `before`, GMRES's own work (the Gram-Schmidt sweeps over the stored"
              " basis, at restarts of up to ~200 vectors) was 36-44 % of the solve's GMRES time, nearly as much as the"
              " operator A.",
              "- The first pass almost never needs repeating on these systems (1 of 1381 iterations): it keeps"
              " 1.5-80 % (median 31 %) of the new vector's squared M-norm (measured on the 16^3 random case), so the"
              " Daniel-Gragg-Kaufman-Stewart test with its usual eta = 1/sqrt(2) would repeat nearly every pass"
              " while eta = 0.1 repeats one. Skipping the second pass is what PETSc's GMRES does by default;"
              " here a cycle additionally ends on its true residual.",
              "- Keeping only V trades one basis sweep per pass for one M application per iteration: M (FFTs of"
              " the reference medium) costs ~5 % of A, a sweep over ~100 stored vectors ~25 %.",
              "- Memory: the basis is (m + 1) x 8 bytes x unknowns, 40 (m + 1) B per voxel with u, p and phi"
              " (5 unknowns per voxel), half of what V and Z took: at the default restart bound (256 MB of basis,"
              " at least 40 vectors) 1640 B per voxel at 128^3 instead of 3280.",
              "- Where a quantity is only round-off-determined, any change of the Krylov method's round-off moves"
              " it, and two tests had to say so. (1) tests/test_rigid_field.py: the full system's particle pressure"
              " at contrast 1e7 (SC 20 %, 8^3, 20 mT) is -230.9593 / -230.9613 / -230.9648 Pa with the before /"
              " always / selective variants, all converged to the same tolerance, the rigid-body system's"
              " -230.96048 Pa with each: the reference resolves it to a few 1e-5, not the 1e-5 the test asked."
              " (2) tests/test_fused_coupled.py: at 50 mT the 8^3 cell's second increment is near a bifurcation"
              " (GMRES solves of ~1600 iterations on 2560 unknowns; with tol 1e-8 the before variant's fused and"
              " per-point operators led Newton to F33 = 0.96897 and 0.96714); the fused/per-point comparison now"
              " runs at 30 mT, where every variant gives 468-469 iterations with either operator.", ""]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.studies.gmres_cost", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", nargs="?", default="run", choices=("run",))
    ap.add_argument("--cases", default="random_mag,sc_mag")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--n", type=int, default=None, help="grid of the random case (default: the scene's 32)")
    ap.add_argument("--increments", type=int, default=4)
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args(argv)
    rows = json.loads(OUT.read_text()) if OUT.exists() else []
    if not args.report_only:
        for case in args.cases.split(","):
            for mode in args.modes.split(","):
                r = run_case(case, mode, args.n, args.increments)
                print(json.dumps(r), flush=True)
                rows = [x for x in rows if (x["case"], x["mode"], x["grid"], x["increments"])
                        != (r["case"], r["mode"], r["grid"], r["increments"])] + [r]
                OUT.parent.mkdir(parents=True, exist_ok=True)
                OUT.write_text(json.dumps(rows, indent=1))
    MD.write_text(report(rows))
    print(MD.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
