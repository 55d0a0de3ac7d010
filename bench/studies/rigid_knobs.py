"""Which answer-neutral solver knob cuts the grid growth of Krylov per Newton step with rigid particles?

    python -m bench.studies.rigid_knobs --grids 16,24,32 --variants default,tangent,spectral
    python -m bench.studies.rigid_knobs --grids 16,24,32 --variants default --load rest
    python -m bench.studies.rigid_knobs --grids 16,24,32 --variants default --contrast 10
    python -m bench.studies.rigid_knobs --report-only

The case of bench/studies/rigid_particles_solve.py: SC 20 %, incompressible neo-Hookean matrix (the
paper's, without its viscous branch), particles 7.94e7 x its modulus (exact rigid bodies, the
``rigid_particles="auto"`` default), F33: 1 -> 0.8 in 4 increments (``--load compress``) or 1 -> 0.98 in
one (``--load rest``, the at-rest target), lateral faces stress free, one thread. ``--contrast 10``: the
same cell at 1e1 (the full system: "auto" keeps it there), the contrast ratio of the target.

Variants (every one of them leaves the discrete problem as it is; the P33 column checks it):

- ``default``: the solver's defaults before this study (penalty 50, the isotropic reference, the
  diagonal pressure block), from which every other variant but ``auto`` departs;
- ``auto``: the solver's defaults as they are now (penalty and reference medium "auto");
- ``tangent``: reference_medium="tangent" (the reference refreshed from the deformed matrix tangent
  at every increment);
- ``spectral``, ``spectral3``, ``spectral4``: pressure_block="spectral", the reference Schur complement
  floored at 1e-2 (its default), 1e-3, 1e-4 of its maximum
  (``MechanicalPreconditioner.SCHUR_FLOOR``); the pressure filter does not apply to it;
- ``fp15``: forcing_power 1.5 (linear tolerance ~ residual^1.5 instead of ^2);
- ``ktol1``: krylov_tol_max 1e-1 (the cap of the relative linear tolerance, default 1e-2);
- ``pen10``, ``pen200``, ``pen5``, ``pen3``, ``pen1``: the augmentation modulus penalty 10, 200, 5, 3, 1 (default 50);
- ``pen10_tangent``, ``pen10_ktol1``: penalty 10 with the tangent reference, with krylov_tol_max 1e-1.

``<variant>@tight`` runs the variant with tol 1e-11 and tol_J 1e-10: at the default tolerances the
answer is only fixed to ~1e-6 relative in P33 (tol_J = 1e-6), so whether a variant leaves the discrete
problem as it is shows in ``X@tight`` against ``default@tight``.

Per run: Newton and Krylov iterations (total and per increment), Krylov per Newton step (mean and
worst increment), CPU and wall time, P33 and its relative difference to ``default`` on the same grid
and load, and the Ritz range (min |theta|, max |theta|) of the longest MINRES solve: each solve that
is at least as long as every earlier one is run a second time without a stopping test for as many
iterations (the same Lanczos recursion), and its tridiagonal's eigenvalues are taken; that second
solve's CPU time is subtracted from the CPU column (``cpu``), but not from the wall time.
Results accumulate in bench/results/rigid_knobs.json (one entry per variant, grid, load, contrast);
bench/studies/RIGID_KNOBS.md is written from it.
"""
from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
JSON = os.path.join(HERE, "..", "results", "rigid_knobs.json")
REPORT = os.path.join(HERE, "RIGID_KNOBS.md")

#: the solver's defaults before this study: every variant but "auto" starts from them
BASE = {"penalty": 50.0, "reference_medium": "isotropic", "pressure_block": "diagonal"}
VARIANTS = {
    "default": ({}, {}, None),
    "tangent": ({"reference_medium": "tangent"}, {}, None),
    "spectral": ({"pressure_block": "spectral"}, {}, 1e-2),
    "spectral3": ({"pressure_block": "spectral"}, {}, 1e-3),
    "spectral4": ({"pressure_block": "spectral"}, {}, 1e-4),
    "fp15": ({}, {"forcing_power": 1.5}, None),
    "ktol1": ({}, {"krylov_tol_max": 1e-1}, None),
    "pen10": ({"penalty": 10.0}, {}, None),
    "pen200": ({"penalty": 200.0}, {}, None),
    "pen5": ({"penalty": 5.0}, {}, None),
    "pen3": ({"penalty": 3.0}, {}, None),
    "pen1": ({"penalty": 1.0}, {}, None),
    "pen10_tangent": ({"penalty": 10.0, "reference_medium": "tangent"}, {}, None),
    "pen10_ktol1": ({"penalty": 10.0}, {"krylov_tol_max": 1e-1}, None),
    "auto": ({}, {}, None),
}


#: the tolerances of the "<variant>@tight" runs (default tol 1e-8, tol_J 1e-6)
TIGHT = {"tol": 1e-11, "tol_J": 1e-10}


@contextlib.contextmanager
def _patched(newton_kw, floor, ritz_log):
    """The study's instruments: NewtonOptions with extra forcing keywords, the Schur floor of the
    spectral pressure block, and MINRES wrapped to take the Ritz values of its longest solves."""
    from fftmre import preconditioner
    from fftmre.solver import increment, stepping
    saved = stepping.NewtonOptions, increment.minres, preconditioner.MechanicalPreconditioner.SCHUR_FLOOR
    base_opts, base_minres = stepping.NewtonOptions, increment.minres

    class Options(base_opts):
        def __init__(self, **kw):
            super().__init__(**{**kw, **newton_kw})

    def minres(A, b, M, rtol=1e-6, maxiter=500, **kw):
        x, info = base_minres(A, b, M, rtol=rtol, maxiter=maxiter, **kw)
        ritz = info.ritz
        if info.iterations >= ritz_log["longest"]:
            ritz_log["longest"] = info.iterations
            if info.converged:
                c0 = time.process_time()
                # the same Lanczos recursion, run as long without a stopping test: the Ritz values
                _, again = base_minres(A, b, M, rtol=0.0, maxiter=info.iterations, check=0)
                ritz_log["cpu"] += time.process_time() - c0
                ritz = again.ritz
            if ritz is not None:
                ritz_log["worst"] = {"increment": ritz_log["increment"], "iterations": info.iterations,
                                     "rtol": rtol, "theta_min": ritz[0], "theta_max": ritz[1], "negative": ritz[2]}
        ritz_log["solves"].append([ritz_log["increment"], info.iterations])
        return x, info

    stepping.NewtonOptions, increment.minres = Options, minres
    if floor is not None:
        preconditioner.MechanicalPreconditioner.SCHUR_FLOOR = floor
    try:
        yield
    finally:
        stepping.NewtonOptions, increment.minres, preconditioner.MechanicalPreconditioner.SCHUR_FLOOR = saved


def run(n, variant, load="compress", contrast=7.94e7):
    """One solve; returns its row (see the module docstring)."""
    import fftmre
    from fftmre import Material, Step
    base, _, tight = variant.partition("@")
    kw, newton_kw, floor = VARIANTS[base]
    kw = kw if base == "auto" else {**BASE, **kw}
    if tight:  # "@tight": both solves far below the default tolerances, to compare the answers themselves
        kw = {**kw, **TIGHT}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rve = fftmre.lattice("sc", 0.2, n)
    matrix = fftmre.paper_materials()[0].with_(mu_v=0.0)
    mats = [matrix, Material(mu=contrast * matrix.mu)]
    F33, increments = (0.8, 4) if load == "compress" else (0.98, 1)
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, F33]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                increments=increments)
    ritz = {"longest": 0, "cpu": 0.0, "worst": None, "increment": 1, "solves": []}

    def on_increment(result, k):
        ritz["increment"] = k + 1

    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings(), _patched(newton_kw, floor, ritz):
        warnings.simplefilter("ignore")
        res = fftmre.solve(rve, mats, step, threads=1, on_increment=on_increment, **kw)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0 - ritz["cpu"]
    newton, krylov = res.newton_iterations[1:].astype(int), res.krylov_iterations[1:].astype(int)
    per = krylov / np.maximum(newton, 1)
    return {"n": n, "variant": variant, "load": load, "contrast": contrast,
            "rigid": bool(res.info["rigid_particles"]), "pressure_filter": bool(res.info["pressure_filter"]),
            "newton": int(newton.sum()), "krylov": int(krylov.sum()),
            "newton_inc": newton.tolist(), "krylov_inc": krylov.tolist(),
            "kpn": float(krylov.sum() / max(newton.sum(), 1)), "kpn_worst": float(per.max()),
            "cutbacks": int(np.asarray(res.cutbacks).sum()),
            "wall": wall, "cpu": cpu, "ritz_cpu": ritz["cpu"], "P33": float(res.P[-1][2, 2]),
            "F11": float(res.F[-1][0, 0]), "worst_solve": ritz["worst"], "solves": ritz["solves"]}


HEAD = """# Krylov iterations per Newton step with rigid particles: what still grows with the grid

Generated by `python -m bench.studies.rigid_knobs --report-only` (bench/studies/rigid_knobs.py) from
bench/results/rigid_knobs.json. SC 20 %, the paper's matrix without its viscous branch, particles
7.94e7 x its modulus (exact rigid bodies), lateral faces stress free, one thread
(`NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1`); "compress": F33 = 0.8 in 4 increments, "rest": F33 = 0.98
in one. The machine was shared and loaded (load 7-15 during these runs): wall times are 5-15x the CPU
times, which are what a quiet machine's wall time would be. `default` is the solver before this study
(penalty 50, isotropic reference, diagonal pressure block); every other row changes one knob from it.
Commands:

    python -m bench.studies.rigid_knobs --grids 16,24,32 --variants default,pen10,tangent
    python -m bench.studies.rigid_knobs --grids 16 --variants spectral,spectral3,fp15,ktol1,pen200,pen3,pen1,pen10_tangent
    python -m bench.studies.rigid_knobs --grids 24 --variants pen10_tangent
    python -m bench.studies.rigid_knobs --grids 16,24,32 --variants default,pen10,pen5,tangent --load rest
    python -m bench.studies.rigid_knobs --grids 16 --variants default@tight,pen10_tangent@tight,pen10@tight,tangent@tight
    python -m bench.studies.rigid_knobs --grids 16,24,32 --variants default --contrast 10
    python -m bench.studies.rigid_knobs --grids 16,32,64 --variants auto --load rest

(spectral4, fp15 and ktol1 beyond 16^3 and pen10_tangent at 32^3 were left out for time: 32^3 runs took
15-30 min of wall time on the loaded machine.)

## Conclusion

1. **The growth with the grid is the Q1-P0 pressure band; the finite-strain gap modes are a
   grid-independent factor on top.** Krylov per Newton step, default: at rest 42 / 71 / 105 at
   16^3 / 24^3 / 32^3 (n^1.3), compressed 124 / 219 / 361 (n^1.5; worst increment 209 / 378 / 605).
   The Ritz values of the longest MINRES solve split the two effects:
   - the smallest |theta| falls with the grid, at rest 0.23 / 0.082 / 0.031 (n^-2.6 from 16 to 24,
     n^-3.4 from 24 to 32: the slope of the near-Nyquist pressure band of bench/studies/EIGEN_SCALING.md,
     0.097 / 0.026 / 0.009 on SC at 1e2), compressed 0.087 / 0.042 / 0.027;
   - the largest |theta| hardly moves with the grid, at rest 47 / 64 / 81, compressed 582 / 487 / 460,
     but grows with the compression (47 -> 582 at 16^3) and in proportion to the augmentation modulus
     (16^3 compressed: 2002 / 582 / 214 / 200 at penalty 200 / 50 / 10 / 3, while the smallest stays
     0.03-0.09): the gaps' augmented term gamma (cof F : grad du)^2, which the F = I reference
     misses (bench/studies/DEFORMED_KRYLOV.md). The tangent reference brings it to 158 / 147 at 16^3 / 24^3.
   The knobs that lower the top cut the count by a constant factor and leave the growth: Krylov per
   Newton from 16^3 to 24^3 x1.77 (default), x1.65 (penalty 10), x1.61 (tangent), x1.67 (both). A
   grid-independent count needs a pressure space without the band (a stable pressure discretization
   or a coarse space for the band), not a knob.
2. **The knobs** (Krylov relative to default on the same grid, compressed):
   - `reference_medium="tangent"`: -25 % / -32 % / -28 % at 16^3 / 24^3 / 32^3, the same answer
     (16^3 with tol 1e-11, tol_J 1e-10: P33 -3584.835324 against -3584.835325, 7e-11; at the default
     tolerances the answer itself is only fixed to ~1e-6: default and default@tight differ by 9e-7);
     at rest it is the isotropic reference (F = I at the start of the increment).
   - `penalty` 10: -50 % / -46 % / -40 %, at rest -23 % / -15 % / -14 %; with the tangent reference
     -58 % / -55 % (16^3 / 24^3). Penalty 3 and 5 are no better, 1 worse (-26 %), 200 triples the count.
     **It is not answer-neutral with the pressure filter on**: the filter leaves the plane-checkerboard
     part of Jbar - 1 to the augmentation term alone, so gamma sets it. In this compression P33 agrees
     to 3e-11 (16^3, tight tolerances), but SC 20 %, 8^3, contrast 1e6, 10 % shear in one increment
     gives P13 171.45790 Pa at penalty 50 and 171.44353 at 10 (-8.4e-5; the full system alike: 171.45722
     and 171.44286), and with `pressure_filter=False` 172.0333065 and 172.0333067 (1e-9). Hence not a
     default here, and `Newton.penalty`'s changes_answer=False in fftmre/options.py holds only without
     the filter.
   - `pressure_block="spectral"`: +65 % (floor 1e-2 of the Schur maximum), +126 % (floor 1e-3) at
     16^3; it weights the modes where the Q1-P0 divergence symbol vanishes up to 1/floor, and the filter
     (which needs the diagonal block) is off with it. The lower floors make it worse, not better.
   - Forcing: forcing_power 1.5 +3 %; krylov_tol_max 1e-1 -16 % (16^3 only; P33 +1.1e-6, i.e. at the
     tolerance).
3. **Default changed**: `reference_medium="auto"` (the new default) takes the tangent reference where
   the particles are rigid bodies and the isotropic one elsewhere (on the full system the tangent
   misfits the gaps further, bench/studies/DEFORMED_KRYLOV.md). tests/test_krylov_bounds.py bounds its
   12^3 counts (943 Krylov against 1233 isotropic).
4. **Target not met.** At rest with the current defaults (`--grids 16,32,64 --variants auto --load rest`)
   42 / 105 / 398 Krylov per Newton step at 16^3 / 32^3 / 64^3, the smallest |theta| 0.23 / 0.031 /
   0.0024: the pressure band keeps falling (h^3.7 from 32^3 to 64^3) and sets the count. With the new default 97 / 156 / 258 Krylov per Newton step at 16^3 / 24^3 /
   32^3 (32^3: 19 Newton, 4903 Krylov, worst increment 364 per Newton step, 75.9 s CPU, P33 1.8e-8
   from the default's); the target asks <= 200 at 16^3, 32^3 and 64^3 with a largest/smallest ratio
   <= 1.3 (here 2.7 from 16^3 to 32^3). Penalty 10 with it: 66 / 110 at 16^3 / 24^3 (32^3 not run;
   penalty 10 alone 227 there), still growing like the pressure band. At contrast 1e1 (the full
   system, the rows below) the count grows alike: 65 / 104 / 170 per Newton step at 16^3 / 24^3 /
   32^3 (x2.6 from 16^3 to 32^3; largest |theta| 26-30 at every grid), so the growth is not the
   particles' stiffness; with the new default 8e7 costs 1.5x the 1e1 count at 16^3 and at 32^3. The paper case (32^3, the paper's viscous matrix, 20 increments to F33 = 0.8;
   `NUMBA_NUM_THREADS=1 python -m bench.hard_cases --size paper --cases contrast8e7_sc_20 --cap 1900
   --threads 1`, to a scratch JSON): 67 Newton, 13507 Krylov (bench/studies/RIGID_PARTICLES.md with
   the isotropic reference: 68 / 20651, -35 %), 3 Newton steps in every increment, Krylov per
   increment 279 at the first, 704 at the 12th; 537 s wall at load ~9 (40 ms per Krylov iteration
   against the 17 ms of the earlier 356 s run: the machine, not the method); final P33 -2488.097075
   Pa, -6.4e-7 from that run's. Against the target (<= 12000 Krylov, <= 120 s): not met.
5. **The quick hard cases with the new default** (8^3 / 12^3, 20 % compression in 4 increments, 8e7;
   `python -m bench.hard_cases --quick --cases contrast8e7_sc_20,contrast8e7_bcc_20,contrast8e7_fcc_20
   --cap 300 --threads 1`, written to a scratch JSON, not to bench/results/hard_cases.json): SC 20 %
   18 Newton / 643 Krylov (bench/STABILITY.md: 18 / 809), BCC 20 % 14 / 572 (15 / 746), FCC 20 %
   14 / 587 (15 / 728); final P33 within 1.6e-7, 1.6e-7, 2.3e-7 of those rows.
"""


def _key(r):
    return f"{r['variant']}|{r['n']}|{r['load']}|{r['contrast']:g}"


def save(row):
    """Add (or replace) a row in the JSON file, under a lock: several runs may write it at once."""
    os.makedirs(os.path.dirname(JSON), exist_ok=True)
    with open(JSON + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        rows = load_rows()
        rows[_key(row)] = row
        with open(JSON, "w") as f:
            json.dump({"rows": list(rows.values())}, f, indent=1)


def load_rows():
    if not os.path.exists(JSON):
        return {}
    with open(JSON) as f:
        return {_key(r): r for r in json.load(f)["rows"]}


def _fmt_ritz(w):
    if not w:
        return "-"
    return f"{w['theta_min']:.2e} .. {w['theta_max']:.2f} ({w['iterations']} it., inc. {w['increment']})"


def table(rows, load, contrast):
    """Markdown rows of one load and contrast, grouped by grid, default first."""
    sel = [r for r in rows.values() if r["load"] == load and r["contrast"] == contrast]
    order = list(VARIANTS)
    sel.sort(key=lambda r: (r["n"], "@" in r["variant"], order.index(r["variant"].partition("@")[0])))
    ref = {(r["n"], "@" in r["variant"]): r for r in sel if r["variant"].partition("@")[0] == "default"}
    out = ["| grid | variant | Newton | Krylov | Krylov / Newton (worst inc.) | Krylov per increment | CPU s (wall) "
           "| P33 (Pa) | rel. to default | Ritz of the longest solve |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in sel:
        d = ref.get((r["n"], "@" in r["variant"]))
        rel = "" if d is None or r is d else f"{(r['P33'] - d['P33']) / abs(d['P33']):+.1e}"
        dk = "" if d is None or r is d else f" ({100 * (r['krylov'] / d['krylov'] - 1):+.0f} %)"
        out.append(f"| {r['n']}^3 | {r['variant']} | {r['newton']} | {r['krylov']}{dk} | {r['kpn']:.0f} "
                   f"({r['kpn_worst']:.0f}) | {' / '.join(map(str, r['krylov_inc']))} | {r['cpu']:.1f} ({r['wall']:.1f}) "
                   f"| {r['P33']:.6f} | {rel} | {_fmt_ritz(r['worst_solve'])} |")
    return "\n".join(out)


def report(head=""):
    rows = load_rows()
    parts = [head.rstrip() + "\n"] if head else []
    for load, contrast, title in (("compress", 7.94e7, "SC 20 %, 8e7 (rigid bodies), F33 = 0.8 in 4 increments"),
                                  ("rest", 7.94e7, "SC 20 %, 8e7 (rigid bodies), F33 = 0.98 in 1 increment (at rest)"),
                                  ("compress", 10.0, "SC 20 %, 1e1 (full system), F33 = 0.8 in 4 increments"),
                                  ("rest", 10.0, "SC 20 %, 1e1 (full system), F33 = 0.98 in 1 increment")):
        if any(r["load"] == load and r["contrast"] == contrast for r in rows.values()):
            parts.append(f"## {title}\n\n{table(rows, load, contrast)}\n")
    return "\n".join(parts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", default="16,24,32")
    ap.add_argument("--variants", default="default")
    ap.add_argument("--load", default="compress", choices=("compress", "rest"))
    ap.add_argument("--contrast", type=float, default=7.94e7)
    ap.add_argument("--report-only", action="store_true", help="only write RIGID_KNOBS.md from the JSON file")
    a = ap.parse_args(argv)
    if a.report_only:
        with open(REPORT, "w") as f:
            f.write(report(HEAD))
        print(f"wrote {REPORT}")
        return 0
    for variant in a.variants.split(","):  # compiles (or loads) each path's kernels outside the timed solves
        run(8, variant, "compress" if "tangent" in variant else "rest", a.contrast)
    for n in (int(v) for v in a.grids.split(",")):
        for variant in a.variants.split(","):
            r = run(n, variant, a.load, a.contrast)
            save(r)
            print(f"{n}^3 {variant:9s} {a.load} {a.contrast:g} (rigid {r['rigid']}): {r['newton']} Newton, "
                  f"{r['krylov']} Krylov ({r['kpn']:.0f}/Newton, worst increment {r['kpn_worst']:.0f}; "
                  f"{r['krylov_inc']}), {r['cpu']:.1f} s CPU ({r['wall']:.1f} s wall), P33 {r['P33']:.9e}, "
                  f"Ritz {_fmt_ritz(r['worst_solve'])}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
