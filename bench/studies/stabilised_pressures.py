"""Jump-stabilised pressures (fftmre's default with "fe"): how far the answer moves, toward or away
from the grid-converged one, and what it saves in Krylov iterations.

    python -m bench.studies.stabilised_pressures --part modulus --grids 8,10,12,14,16,18,20,24,28,32,40,48,56,64
    python -m bench.studies.stabilised_pressures --part magnetostriction --grids 8,10,12,14,16,18,20,24,28,32
    python -m bench.studies.stabilised_pressures --part permeability --grids 8,12,16
    python -m bench.studies.stabilised_pressures --part penalty --grids 12,24
    python -m bench.studies.stabilised_pressures --report-only

The cells and loads are bench/studies/rigid_accuracy.py's: SC 20 %, Table 1's materials with the
matrix's viscous branch off, particles 7.94e7 x the matrix as exact rigid bodies; ``modulus`` the
effective modulus after 0.2 % uniaxial compression, ``magnetostriction`` F33 - 1 of the stress-free
cell at 15 mT, ``permeability`` <B>3 / (mu0 <H>3) at 0.1 mT with F = I; tol 1e-10. That study's rows
were measured with plain Q1-P0 pressures (``pressure_stabilisation=0``); its Richardson reference
(rigid and full series, extrapolated jointly) is the grid-converged value here, so the errors of both
discretizations are against the same number. The stabilised rows are solved with ``solve``'s
default pressure treatment (delta = DEFAULT_DELTA, no augmentation on the matrix).

``penalty``: P33 of 2 % compression (one increment) at penalty 10, 50 and 1000, stabilised and plain.

One thread, one solve at a time; CPU time is time.process_time(). Rows:
bench/results/stabilised_pressures.json; report: bench/studies/STABILISED_PRESSURES.md.
"""
from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np

from bench import core
from bench.studies import rigid_accuracy as ra

HERE = os.path.dirname(os.path.abspath(__file__))
JSON = os.path.join(HERE, "..", "results", "stabilised_pressures.json")
REPORT = os.path.join(HERE, "STABILISED_PRESSURES.md")
PARTS = ("modulus", "magnetostriction", "permeability", "penalty")
PENALTIES = (10.0, 50.0, 1000.0)


def _key(r):
    return (r["part"], r.get("variant", "stabilised"), int(r["n"]), float(r.get("penalty", 0.0)))


def run(part, n):
    """One row of ``part`` on n^3 with the default (stabilised) pressures."""
    row = ra.run(part, "rigid", n, options={})
    row.update(variant="stabilised", loadavg=os.getloadavg()[0])
    return row


def run_penalty(n, penalty, stabilised):
    """P33 of SC 20 % at 7.94e7, 2 % uniaxial compression in one increment, at this penalty."""
    import fftmre
    mats, mu_m = ra.materials()
    step = fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.98]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                       increments=1)
    c0 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fftmre.solve(ra._rve(n), mats, step, tol=ra.TOL, threads=1, penalty=penalty,
                           **({} if stabilised else ra.PLAIN))
    return {"part": "penalty", "variant": "stabilised" if stabilised else "plain", "n": n, "penalty": penalty,
            "P33": float(res.P[-1][2, 2]), "newton": int(res.newton_iterations.sum()),
            "krylov": int(res.krylov_iterations.sum()), "cpu": time.process_time() - c0,
            "commit": core.git_commit(), "loadavg": os.getloadavg()[0]}


def _store(row):
    core.store_row(JSON, row, _key)


# ----------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------

_f = ra._f


def accuracy_table(rows, plain_rows, part):
    """Per grid: the plain and the stabilised value, corrected to c = 0.2 with rigid_accuracy's
    sensitivity, their errors against its reference, and the Krylov counts."""
    ana = ra.analyse([dict(r) for r in plain_rows], part)
    ref, S = ana["reference"], ana["sensitivity"]
    plain = {r["n"]: r for r in ana["series"].get(("rigid", 1.0), [])}
    stab = {r["n"]: r for r in rows if r["part"] == part and r.get("value") is not None}
    out, worse = [], []
    for n in sorted(set(plain) | set(stab)):
        p, s = plain.get(n), stab.get(n)
        sv = None if s is None else s["value"] + (S * (0.2 - s["c_vox"]) if S is not None else 0.0)
        pe = None if p is None or ref is None else p["err_rel"]
        se = None if sv is None or ref is None else (sv - ref) / abs(ref)
        ok = None if pe is None or se is None else abs(se) <= abs(pe)
        if ok is False:
            worse.append(n)
        shift = None if p is None or sv is None else sv / p["value_c02"] - 1.0
        out.append([f"{n}^3", _f(p and p["value_c02"]), _f(pe, "+.2e"), _f(sv), _f(se, "+.2e"), _f(shift, "+.2e"),
                    "-" if ok is None else ("yes" if ok else "**no**"), _f(p and p.get("krylov"), "d"),
                    _f(s and s.get("krylov"), "d"), _f(s and s.get("cpu"), ".1f")])
    hdr = ["grid", "plain (c = 0.2)", "plain error", "stabilised (c = 0.2)", "stabilised error", "shift",
           "|error| no larger", "Krylov plain", "Krylov stabilised", "CPU stabilised (s)"]
    return ref, ana.get("reference_spread"), core.md_table(hdr, out), worse


def permeability_table(rows, plain_rows):
    plain = {r["n"]: r for r in plain_rows if r["part"] == "permeability" and r["scheme"] == "rigid"}
    stab = {r["n"]: r for r in rows if r["part"] == "permeability" and r.get("value") is not None}
    out, dev = [], []
    for n in sorted(set(plain) & set(stab)):
        d = stab[n]["value"] / plain[n]["value"] - 1.0
        dev.append(abs(d))
        out.append([f"{n}^3", _f(plain[n]["value"], ".9g"), _f(stab[n]["value"], ".9g"), _f(d, "+.1e")])
    return core.md_table(["grid", "plain", "stabilised", "relative difference"], out), max(dev, default=None)


def penalty_table(rows):
    out, spread = [], {}
    for variant in ("stabilised", "plain"):
        for n in sorted({r["n"] for r in rows if r["part"] == "penalty" and r["variant"] == variant}):
            rs = {r["penalty"]: r for r in rows if r["part"] == "penalty" and r["variant"] == variant and r["n"] == n}
            vals = [rs[p]["P33"] for p in PENALTIES if p in rs]
            sp = (max(vals) - min(vals)) / abs(np.mean(vals)) if len(vals) > 1 else None
            spread[(variant, n)] = sp
            out.append([variant, f"{n}^3"] + [(_f(rs[p]["P33"], ".9g") + f" ({rs[p]['krylov']})") if p in rs else "-"
                                               for p in PENALTIES] + [_f(sp, ".1e")])
    hdr = ["pressures", "grid"] + [f"P33 at penalty {p:g} (Krylov)" for p in PENALTIES] + ["relative spread"]
    return core.md_table(hdr, out), spread


def report():
    rows = core.load_rows(JSON)
    plain_rows = core.load_rows(ra.JSON)
    lines = ["# Jump-stabilised pressures: the answer against the grid-converged reference, and the Krylov count", "",
             "Generated by `python -m bench.studies.stabilised_pressures --report-only` from "
             "bench/results/stabilised_pressures.json (stabilised rows) and bench/results/rigid_accuracy.json "
             "(plain rows and the reference). The method and the cells: the module docstring; the term: "
             "docs/physics.md section 4.7.", ""]
    summary = []
    for part, what in (("modulus", "effective modulus -P33 / (3 mu 0.002)"),
                       ("magnetostriction", "F33 - 1 at 15 mT, stress free")):
        ref, spread, table, worse = accuracy_table(rows, plain_rows, part)
        lines += [f"## {part}: {what}", "",
                  f"Reference (rigid_accuracy's joint Richardson extrapolation): {_f(ref)} (spread of the fits "
                  f"{_f(spread, '.2g')}).", "", table, ""]
        have = [r for r in rows if r["part"] == part and r.get("value") is not None]
        if have:
            where = "every grid measured" if not worse else "every grid but " + ", ".join(f"{n}^3" for n in worse)
            summary.append(f"- {part}: the stabilised error is no larger than the plain one on {where} "
                           f"({len(have)} grids).")
    table, dev = permeability_table(rows, plain_rows)
    lines += ["## permeability: <B>3 / (mu0 <H>3) at 0.1 mT, F = I", "", table, ""]
    if dev is not None:
        summary.append(f"- permeability: plain and stabilised agree to {dev:.1e} (relative).")
    table, spread = penalty_table(rows)
    lines += ["## penalty: P33 of 2 % compression at three augmentation moduli", "", table, ""]
    st = [v for (var, _), v in spread.items() if var == "stabilised" and v is not None]
    pl = [v for (var, _), v in spread.items() if var == "plain" and v is not None]
    if st:
        plain = f"; the plain one by {max(pl):.1e}." if pl else "."
        summary.append(f"- penalty: the stabilised P33 spreads by at most {max(st):.1e} over penalties 10 / 50 / 1000 "
                       f"(stabilised pressures use the fixed augmentation STAB_PENALTY = 10, not the penalty){plain}")
    first = next(i for i, l in enumerate(lines) if l.startswith("## "))
    lines[first:first] = ["## Summary", ""] + summary + [""]
    core.write_markdown(lines, REPORT)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=PARTS, default="modulus")
    ap.add_argument("--grids", default="8,12,16")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    if not a.report_only:
        for n in (int(g) for g in a.grids.split(",")):
            if a.part == "penalty":
                for stabilised in (True, False):
                    for p in PENALTIES:
                        row = run_penalty(n, p, stabilised)
                        _store(row)
                        print(row, flush=True)
            else:
                row = run(a.part, n)
                _store(row)
                print({k: row.get(k) for k in ("part", "n", "value", "newton", "krylov", "cpu")}, flush=True)
    report()


if __name__ == "__main__":
    main()
