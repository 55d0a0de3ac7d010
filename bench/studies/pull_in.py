"""Magnetic pull-in of the stress-free SC 20 % cell: the stress-free states under a held field and their stability.

The hard case ``magnetostriction_saturation`` (bench/STABILITY.md: SC 20 %, paper size, the
paper's materials, b3 ramped to 1 T in 0.15 s, stress free) converges 50 and 100 mT and then
fails at 150 mT with no contact in sight (closest gap 5.3 voxels). This study asks where the
stress-free states are at those fields and whether the states on the way are stable, with :func:`fftmre.pull_in.held_field_response`: the field
held at b, the stretch F33 prescribed (lateral faces stress free), the stress P33 needed to hold
each stretch measured. Matrix relaxed (elastic, mu = 1.03 kPa: the equilibrium curve), particles
of Table 1 (contrast 7.9e7, chi = 30, mu0 ms = 2.5 T), ``fe``, defaults otherwise, tol 1e-8.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=$PWD python -m bench.studies.pull_in \
        [--n 16] [--fields 50,75,100,150] [--cap 1500] [--resume]
    ... python -m bench.studies.pull_in --ramp 40 --n 16 --cap 1800   # the hard case's own ramp
    python -m bench.studies.pull_in --report-only

Writes bench/results/pull_in.json and bench/studies/PULL_IN.md.
"""
import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent / "results" / "pull_in.json"
REPORT = HERE / "PULL_IN.md"
STRETCHES = {50: [0.95, 0.9, 0.85], 75: [0.95, 0.9, 0.85, 0.8], 100: [0.95, 0.9, 0.85, 0.8], 150: [0.95]}


def _commit():
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True,
                              text=True, check=True).stdout.strip()
    except Exception:  # pragma: no cover
        return "unknown"


def curve(n, b_mT, cap):
    import fftmre
    from fftmre.pull_in import held_field_response

    rve = fftmre.lattice("sc", 0.2, n)
    matrix, particle = fftmre.paper_materials()
    t = time.perf_counter()
    c0 = time.process_time()
    r = held_field_response(rve, [matrix, particle], b_mT * 1e-3, STRETCHES.get(b_mT, [0.95, 0.9]), tol=1e-8,
                            max_wall_time=cap)
    res = r.result
    return {"n": n, "b_mT": b_mT, "stretch": r.stretch.tolist(), "P33": r.stress.tolist(),
            "stiffness": r.stiffness.tolist(), "verdict": r.verdict, "stress_free_stretch": r.stress_free_stretch,
            "unstable_at": r.unstable_at, "sentence": r.sentence(), "complete": r.complete,
            "error": None if r.error is None else r.error[:400],
            "newton": [int(v) for v in res.newton_iterations[1:]], "krylov": [int(v) for v in res.krylov_iterations[1:]],
            "wall": time.perf_counter() - t, "cpu": time.process_time() - c0, "commit": _commit(),
            "date": time.strftime("%Y-%m-%d")}


def _sentence(r):
    """The curve's one-line verdict, from its stored numbers (with the current wording)."""
    import numpy as np
    from fftmre.pull_in import HeldFieldResponse

    unstable = tuple(r["unstable_at"]) if r.get("unstable_at") else None
    return HeldFieldResponse(b=r["b_mT"] * 1e-3, axis=2, stretch=np.asarray(r["stretch"]), stress=np.asarray(r["P33"]),
                             stiffness=np.asarray(r["stiffness"]), verdict=r["verdict"],
                             stress_free_stretch=r["stress_free_stretch"], unstable_at=unstable).sentence()


RAMP_DURATION = 0.15  # s: the hard case ramps b3 to cases.SATURATION_B in this time


def ramp(n, increments, cap):
    """The hard case's own load (b3 to 1 T in 0.15 s, stress free, viscous matrix, real contrast) at n^3
    in ``increments`` equal increments: F33 and the affine closest gap per converged increment, and
    the stop."""
    import fftmre
    from bench import cases

    rve = cases._lattice("sc", 0.2, n)
    mats = cases._materials(cases.PAPER_CONTRAST, viscous=True)
    steps = [cases._stress_free(RAMP_DURATION, increments, cases.SATURATION_B)]
    opts = dict(cases._options("paper"), max_wall_time=cap)
    t, c0 = time.perf_counter(), time.process_time()
    stop = error = None
    try:
        res = fftmre.solve(rve, mats, steps, **opts)
    except fftmre.ConvergenceError as exc:
        res, error = exc.result, str(exc)
        stop = res.info.get("stop")
    h = float(min(rve.size)) / n
    rows = []
    for k in range(1, len(res.F)):
        F = np.asarray(res.F[k])
        g = min_gap_voxels(rve, F, h)
        rows.append({"b_mT": float(res.b[k][2]) * 1e3, "F33": float(F[2, 2]), "gap_voxels": g,
                     "newton": int(res.newton_iterations[k]), "krylov": int(res.krylov_iterations[k]),
                     "cutbacks": int(res.cutbacks[k])})
    return {"n": n, "increments": increments, "cap": cap, "rows": rows, "stop_cause": None if stop is None else stop.get("cause"),
            "error": None if error is None else error[:600], "wall": time.perf_counter() - t,
            "cpu": time.process_time() - c0, "commit": _commit(), "date": time.strftime("%Y-%m-%d")}


def min_gap_voxels(rve, F, h):
    """The closest sphere surfaces moved affinely with F, in voxels."""
    from fftmre.solver.diagnosis import particle_gap

    g = particle_gap(rve.centres, rve.radii, rve.size, h, F)
    return None if g is None else g["gap_voxels"]


def report(data):
    rows = sorted(data["curves"].values(), key=lambda r: (r["n"], r["b_mT"]))
    for r in rows:
        r["sentence"] = _sentence(r)
    out = ["# Magnetic pull-in of the stress-free SC 20 % cell: stress-free states under a held field", "", __doc__.split("\n\n")[1].strip(), "",
           "Command: `" + data.get("command", "python -m bench.studies.pull_in") + "`. Machine: "
           + data.get("machine", "?") + " (shared with other jobs; CPU seconds are the measure).", "",
           "| grid | held b (mT) | F33 held | P33 to hold it (Pa) | held-field stiffness dP33/dF33 (Pa) | verdict | "
           "field ramp at F33 = 1: Newton / Krylov | Newton per stretch | Krylov per stretch | CPU (s) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ramp = len(r["newton"]) - len(r["stretch"]) + 1
        stiff = ", ".join(f"{s:.4g}" for s in r["stiffness"]) or "-"
        out.append(f"| {r['n']}^3 | {r['b_mT']:g} | " + ", ".join(f"{v:.3f}" for v in r["stretch"]) + " | "
                   + ", ".join(f"{v:.1f}" for v in r["P33"]) + f" | {stiff} | {r['verdict']} | "
                   + f"{sum(r['newton'][:ramp])} / {sum(r['krylov'][:ramp])} | "
                   + ", ".join(str(v) for v in r["newton"][ramp:]) + " | "
                   + ", ".join(str(v) for v in r["krylov"][ramp:]) + f" | {r['cpu']:.0f} |")
    out += ["", "F33 = 1.000 is the cell held at rest under the field, after the field's ramp (3 increments, "
            "not listed); each further stretch is one increment with the field held. A stop inside a curve keeps "
            "what converged before it.", ""]
    out += ["## What the numbers say", ""] + [f"- {r['sentence']}." for r in rows]
    for key, r in sorted(data.get("ramps", {}).items()):
        out += ["", f"### The hard case's ramp at {r['n']}^3 in {r['increments']} increments", "",
                f"Command: `NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=$PWD python -m bench.studies.pull_in --ramp "
                f"{r['increments']} --n {r['n']} --cap {r.get('cap', 1500):g}` (b3 to 1 T in "
                "0.15 s, stress free, viscous matrix, Table 1 particles, the paper-size options of bench.cases). "
                f"CPU {r['cpu']:.0f} s; stop: {r['stop_cause'] or 'none'}.", "",
                "| b (mT) | F33 | closest gap, affine (voxels) | Newton | Krylov | cut-backs |", "|---|---|---|---|---|---|"]
        out += [f"| {w['b_mT']:.1f} | {w['F33']:.4f} | {w['gap_voxels']:.2f} | {w['newton']} | {w['krylov']} | "
                f"{w['cutbacks']} |" for w in r["rows"]]
        if r.get("error"):
            out += ["", "Solver message: \"" + r["error"].replace("|", "\\|") + "\""]
    notes = data.get("notes")
    if notes:
        out += [""] + notes
    REPORT.write_text("\n".join(out) + "\n")


NOTES = [
    "The field alone, at rest, needs the tension P33(1) to hold the cell, growing as b^2 (the particles' response "
    "is still nearly linear: 472, 1888, 4257 Pa at 50, 100, 150 mT). Compressing the cell at a held field brings "
    "the particles of a column closer, which raises their attraction, so the held-field stiffness is the relaxed "
    "matrix's stiffness minus the field's. At 50 mT it stays positive (7.7 to 11.3 kPa) and the stress crosses zero "
    "at F33 = 0.9405. At 75 mT it dips from 6.4 to 4.3 kPa around F33 = 0.875 and then rises to 11.7 kPa as the gap "
    "closes (1.2 voxels at F33 = 0.8 on this grid, moved affinely), and the stable stress-free state is far down, "
    "at F33 = 0.830: the relaxed stress-free state runs towards near-contact between 50 and 75 mT. At 100 mT the "
    "stiffness falls from 4.5 to 1.5 kPa between F33 = 0.975 and 0.925 with 1587 Pa still to go, and the held "
    "solve from 0.90 to 0.85 did not converge within its 1500 s: undetermined. At 150 mT it is negative from rest "
    "on (-303 Pa between F33 = 1 and 0.95; 4257 then 4272 Pa): released at rest under 150 mT the cell snaps past "
    "these stretches, and any stress-free state lies closer to contact.",
    "",
    "What this says of the hard case's stop (SC 20 %, b3 ramped to 1 T in 0.15 s, viscous matrix): the path is "
    "continuous and steep, not a fold. In its 20 increments (50 mT) the ramp converges at 50 and 100 mT (16^3: "
    "F33 = 0.975, 0.886; 32^3: 0.890), held there by the viscous branch (the relaxed cell at 100 mT still needs "
    "1587 Pa of tension at F33 = 0.90). On the way to 150 mT, at 16^3, its cut-backs carry it to t = 0.0191 s "
    "(127.3 mT), where it stops with the gap at 1.09 voxels (the 20-increment ramp table below: 786 s CPU since a failed predicted start is cut back at once, 1025 s with its full-size retry); the "
    "32^3 run stops on the bench's 3600 s budget inside increment 3 instead (bench/STABILITY.md). In 40 increments (25 mT, the ramp table "
    "below, 16^3) the same path goes on: F33 = 0.888 at 100 mT and 0.798 at 125 mT (one cut-back; the closest gap, "
    "moved affinely, from 4.39 voxels at rest to 1.16), and stops at 128.5 mT with the gap at 1.06 voxels at the "
    "failed attempt's target: the field pulls the particles into near-contact, through states that are unstable "
    "at a held field (negative held-field stiffness at 150 mT from rest), and the stop comes where the gap reaches "
    "the grid's resolution. So the 20-increment stop at 150 mT at 32^3 is one of cost: smaller increments (or its own "
    "cut-backs, given the time) carry the "
    "ramp to the one-voxel gap (at 32^3 that gap is reached later, near F33 = 0.76). The solver now names that "
    "stop gap_closing (a gap resolved at rest, 4.39 voxels, that the failed attempt closes below the two voxels "
    "the grid resolves; before, only a gap under one voxel at the last converged state counted, and the stop read "
    "numerical). Not measured here: the 32^3 ramp in smaller increments.",
    "",
    "Why the 20-increment ramp stops (16^3, Newton traces of increment 3, 100 -> 150 mT): the predicted start "
    "fails (every line-search step inverts an element in the gap along the field), and from the accepted state "
    "Newton's first step overshoots: at a quarter of the increment (12.5 mT) the equilibrium residual goes from "
    "3.4e-3 to 0.40 and |J - 1| to 0.18 in the first step and stays there (stagnation after 12 iterations), at an "
    "eighth from 1.7e-3 to 0.038, and at a sixteenth Newton converges in 6 iterations: the basin shrinks like "
    "the cube of the increment on this steep stretch. Starting the cut-back sub-increments from the linear or "
    "quadratic extrapolation of the accepted states instead is worse (equilibrium residual 1.9 and 11 at the "
    "start of the quarter increment: the squeezed matrix in the gap does not extrapolate). A Krylov budget per "
    "attempt (5x the last accepted attempt's iterations, at least 2 max_krylov) changed neither the 16^3 ramp "
    "nor the 32^3 stop (wall time at increment 3 after 3064 s, 17587 Krylov iterations): there the failed "
    "predicted attempt is retried at full size, an attempt of 8000 iterations costs ~25 min, and on this path "
    "the sub-increments that converge cost 3-6x the increment before them, so a relative budget cannot tell a "
    "lost attempt from a hard good one; it was not kept.",
    "",
    "Cost: with the cell held at rest (F33 = 1, so no gap closes), the Krylov iterations per Newton step of the "
    "field ramp's last increment grow with the field, 236, 465 and 1070 at 50, 100 and 150 mT: the magnetic part "
    "of the coupled tangent (Maxwell stresses of order b^2 / mu0 = 2, 8 and 18 kPa, against the matrix's 1.03 kPa) "
    "is not in the isotropic mechanical reference medium of the preconditioner. That, not the geometry, is what "
    "makes fields above ~50 mT expensive at this matrix stiffness.",
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--fields", default="50,75,100,150", help="held fields, mT")
    ap.add_argument("--cap", type=float, default=1500.0, help="wall-clock cap per curve (s)")
    ap.add_argument("--resume", action="store_true", help="keep the curves of the results file, solve the rest")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--ramp", type=int, default=None, metavar="INCREMENTS",
                    help="instead of the held curves: the hard case's ramp to 1 T in that many increments")
    a = ap.parse_args(argv)
    data = json.loads(RESULTS.read_text()) if RESULTS.exists() else {"curves": {}}
    data["notes"] = NOTES
    if a.ramp and not a.report_only:
        data.setdefault("ramps", {})[f"{a.n}_{a.ramp}"] = ramp(a.n, a.ramp, a.cap)
        RESULTS.write_text(json.dumps(data, indent=1))
    elif not a.report_only:
        data["command"] = ("NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=$PWD python -m bench.studies.pull_in "
                           f"--n {a.n} --fields {a.fields} --cap {a.cap:g}")
        data["machine"] = f"{platform.machine()}, {os.cpu_count()} cores"
        for b in (int(v) for v in a.fields.split(",")):
            key = f"{a.n}_{b}"
            if a.resume and key in data["curves"]:
                continue
            data["curves"][key] = curve(a.n, b, a.cap)
            print(data["curves"][key]["sentence"], flush=True)
            RESULTS.write_text(json.dumps(data, indent=1))
    report(data)
    RESULTS.write_text(json.dumps(data, indent=1))  # with the sentences report() refreshed


if __name__ == "__main__":
    main()
