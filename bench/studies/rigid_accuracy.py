"""Discretization error of the rigid-body space against the full fe system at the real contrast (issue item 4).

    python -m bench.studies.rigid_accuracy --part modulus --schemes rigid,full --grids 8,10,12,14,16,18,20,24,28,32 --sens-n 12
    python -m bench.studies.rigid_accuracy --part modulus --schemes rigid --grids 40,48,56,64 --sens-n 0
    python -m bench.studies.rigid_accuracy --part modulus --schemes full --grids 40,48,56,64 --sens-n 0 --cap 1500
    python -m bench.studies.rigid_accuracy --part modulus --schemes rigid --grids 48 --sens-n 48
    python -m bench.studies.rigid_accuracy --part contrast --grids 8,12,16 --contrasts 1e4,1e5,1e6,1e7,3e7
    python -m bench.studies.rigid_accuracy --part magnetostriction --schemes rigid --grids 8,10,12,14,16,18,20,24,28,32,40 --sens-n 24
    python -m bench.studies.rigid_accuracy --part magnetostriction --schemes full --grids 8,10,12,14,16,18,20,24 --sens-n 10
    python -m bench.studies.rigid_accuracy --part contrast --quantity magnetostriction --grids 8,10,12 --contrasts 1e5,1e6,1e7,3e7
    python -m bench.studies.rigid_accuracy --part permeability --grids 8,12,16
    python -m bench.studies.rigid_accuracy --report-only

SC 20 %, the materials of Table 1 (``fftmre.paper_materials()``: matrix mu = 1.03 kPa, particles
7.94e7 x its modulus, chi = 30, mu0 ms = 2.5 T) with the matrix's viscous branch off (mu_v = 0: the
quantities are the elastic cell's). ``rigid`` is ``rigid_particles=True`` (what the default "auto"
chooses at this contrast: six unknowns per particle, their own strain dropped), ``full`` is
``rigid_particles=False`` (the full Q1-P0 system with deformable particles). ``--contrast`` replaces
the particles' modulus ratio (not needed in the end: the full system converges at 7.94e7 on every
grid run, only slowly).

Parts
-----
modulus           -P33 / (0.002 * 3 mu_matrix) after 0.2 % compression in one increment, lateral faces
                  stress free; tol 1e-10, tol_J 5e-8 (the full system's |J - 1|
                  stagnates at ~1e-8 at 7.94e7). One extra run at ``--sens-n`` with a second
                  voxelised fraction gives d(value)/dc for the correction to c = 0.2 (bench/accuracy.py's
                  ``_corrected_series``).
contrast          the full system's modulus on small grids against the contrast (1e4 .. 7.94e7), beside
                  the rigid answer: how far the capped full series sits from the real-contrast one.
magnetostriction  F33 - 1 of the stress-free cell at b3 = 15 mT in one increment (bench/accuracy.py's
                  load), tol 1e-10, tol_J 5e-8; sensitivity run as for the modulus.
permeability      the coupled solve at rest: F = I prescribed, b3 = 0.1 mT (the magnetisation's linear
                  range), <B>3 / (mu0 <H>3) with rigid_particles True and False, against solve_magnetic's
                  linear mu_eff on the same grid.

References: Richardson extrapolations (``bench.accuracy.extrapolate`` per scheme, ``extrapolate_joint``
over the schemes), errors of every row against the joint one. One thread, one solve at a time, in this
process; CPU time is time.process_time(). Rows: bench/results/rigid_accuracy.json; report:
bench/studies/RIGID_ACCURACY.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
import warnings

import numpy as np

from bench import core

HERE = os.path.dirname(os.path.abspath(__file__))
JSON = os.path.join(HERE, "..", "results", "rigid_accuracy.json")
REPORT = os.path.join(HERE, "RIGID_ACCURACY.md")
STRAIN = 0.002
B_MS = 15e-3
B_PERM = 1e-4
TOL = 1e-10
TOL_J = 5e-8  # the full system at 7.94e7 stagnates at |J - 1| ~ 1.1e-8 - 1.4e-8 (10^3, 12^3): the same for both


def _key(r):
    return (r["part"], r["scheme"], float(r["contrast"]), int(r["n"]), round(float(r["requested_vf"]), 6))


def paper_contrast():
    import fftmre
    m, p = fftmre.paper_materials()
    return p.mu / m.mu


def materials(contrast=None):
    import fftmre
    m, p = fftmre.paper_materials()
    m = dataclasses.replace(m, mu_v=0.0)
    if contrast is not None:
        p = dataclasses.replace(p, mu=contrast * m.mu)
    return [m, p], m.mu


def _rve(n, vf=0.2):
    import fftmre
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fftmre.lattice("sc", vf, n)


def _steps(part):
    import fftmre
    if part in ("modulus", "contrast"):
        return [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 1.0 - STRAIN]],
                            P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]], increments=1)]
    if part == "magnetostriction":
        return [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]],
                            b=[0, 0, B_MS], increments=1)]
    return [fftmre.Step(F=np.eye(3), b=[0, 0, B_PERM], increments=1)]  # permeability: the cell held at rest


def _warmup():
    import fftmre
    mats, _ = materials(1e6)
    for st in (_steps("modulus"), _steps("magnetostriction")):
        for rigid in (False, True):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    fftmre.solve(_rve(8), mats, st, tol=1e-5, threads=1, rigid_particles=rigid, max_cutbacks=0)
            except fftmre.ConvergenceError:
                pass


#: the options every row of this study was measured with: plain Q1-P0 pressures (the default before
#: the pressure-jump term; bench/studies/stabilised_pressures.py measures the stabilised ones against
#: this study's reference)
PLAIN = {"pressure_stabilisation": 0.0}


def run(part, scheme, n, contrast=None, vf=0.2, cap=1800.0, max_krylov=30000, options=PLAIN):
    """One solve with ``options`` (solve keywords); returns its row (value None when it did not converge)."""
    import fftmre
    mats, mu_m = materials(contrast)
    contrast = mats[1].mu / mu_m
    rve = _rve(n, vf)
    t0, c0 = time.perf_counter(), time.process_time()
    row = {"part": "modulus" if part == "contrast" else part, "scheme": scheme, "n": n, "contrast": contrast,
           "requested_vf": vf, "c_vox": float(rve.volume_fraction), "sensitivity_case": vf != 0.2,
           "converged": True, "error": ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = fftmre.solve(rve, mats, _steps(part), tol=TOL, tol_J=TOL_J, threads=1, max_krylov=max_krylov,
                               max_cutbacks=0, rigid_particles=scheme == "rigid", max_wall_time=cap, **options)
        except fftmre.ConvergenceError as exc:
            res = exc.result
            row.update(converged=False, error=str(exc).splitlines()[0][:300])
    row.update(cpu=time.process_time() - c0, wall=time.perf_counter() - t0,
               newton=int(np.sum(res.newton_iterations)), krylov=int(np.sum(res.krylov_iterations)),
               rigid=bool(res.info["rigid_particles"]), rigid_bodies=res.info.get("rigid_bodies"),
               loadavg=os.getloadavg()[0], commit=core.git_commit(), cap=cap, tol=TOL, tol_J=TOL_J)
    fl = res.info.get("equilibrium_floor")
    row["equilibrium_floor"] = float(np.max(fl)) if fl is not None and np.size(fl) else None
    ok = row["converged"] and res.n_increments >= 1
    if part in ("modulus", "contrast"):
        row["value"] = float(-res.P[-1][2, 2] / STRAIN / (3.0 * mu_m)) if ok else None
        row["F11"] = float(res.F[-1][0, 0]) if ok else None
    elif part == "magnetostriction":
        row["value"] = float(res.F[-1][2, 2] - 1.0) if ok else None
        row["F11"] = float(res.F[-1][0, 0] - 1.0) if ok else None
    else:
        mu0 = 4e-7 * math.pi
        row["value"] = float(res.B[-1][2] / (mu0 * res.H[-1][2])) if ok else None
        row["max_u_strain"] = None
    if ok:
        row["max_J_error"] = float(res.max_J_error[-1])
    return row


def run_solve_magnetic(n):
    """solve_magnetic's linear mu_eff of the same cell (chi = 30), for the permeability check."""
    import fftmre
    from fftmre.magnetostatics import solve_magnetic
    mats, _ = materials()
    lin = [dataclasses.replace(mats[0]), dataclasses.replace(mats[1])]
    c0 = time.process_time()
    res = solve_magnetic(_rve(n), lin, H=[0, 0, 1e3], linear=True, tol=1e-12)
    return {"part": "permeability", "scheme": "solve_magnetic", "n": n, "contrast": 0.0, "requested_vf": 0.2,
            "c_vox": float(_rve(n).volume_fraction), "sensitivity_case": False, "converged": bool(res.converged),
            "value": float(res.B[2] / (4e-7 * math.pi * 1e3)), "cpu": time.process_time() - c0, "krylov": int(res.cg),
            "newton": 0, "commit": core.git_commit(), "_fftmre": fftmre.__version__}


# ----------------------------------------------------------------------------------------------
# analysis and report
# ----------------------------------------------------------------------------------------------

def _series(rows, part, scheme, contrast):
    return [r for r in rows if r["part"] == part and r["scheme"] == scheme
            and abs(r["contrast"] / contrast - 1.0) < 1e-6]


def analyse(rows, part):
    """Sensitivity-corrected values, per-scheme and joint references, errors. Returns a dict."""
    from bench.accuracy import _corrected_series, extrapolate, extrapolate_joint
    C = paper_contrast()
    series = {}
    for r in rows:
        if r["part"] == part and r["scheme"] in ("rigid", "full"):
            series.setdefault((r["scheme"], round(r["contrast"] / C, 12)), []).append(r)
    out = {"series": {}}
    # the one sensitivity d(value)/dc: of the rigid series (the schemes differ by ~1/contrast)
    # on the finest grid that has a second-fraction run (the voxelised gap changes by a voxel between
    # the two fractions of a small grid, so a coarse grid's slope says more about the gap than about c)
    sens_src = series.get(("rigid", 1.0), [])
    out["sensitivities"] = {}
    for sr in (r for r in sens_src if r["sensitivity_case"] and r.get("value") is not None):
        pair = [r for r in sens_src if r["n"] == sr["n"] and not r["sensitivity_case"]] + [sr]
        out["sensitivities"][sr["n"]] = _corrected_series([dict(r) for r in pair], part)["sensitivity_dvalue_dc"]
    S = out["sensitivities"][max(out["sensitivities"])] if out["sensitivities"] else None
    out["sensitivity"] = S
    out["sensitivity_n"] = max(out["sensitivities"]) if out["sensitivities"] else None
    # a capped-contrast full series counts when it spans the grids (not the small-grid contrast sweep)
    series = {k: s for k, s in series.items() if k[1] == 1.0 or len({r["n"] for r in s}) >= 5}
    for k, s in series.items():
        main = sorted([r for r in s if not r["sensitivity_case"] and r.get("value") is not None], key=lambda r: r["n"])
        for r in main:
            r["value_c02"] = r["value"] + (S * (0.2 - r["c_vox"]) if S is not None else 0.0)
        out["series"][k] = main
    fits = {}
    for k, main in out["series"].items():
        if len(main) >= 3:
            fits[k] = extrapolate([r["n"] for r in main], [r["value_c02"] for r in main])
    out["own"] = fits
    # joint reference: the rigid series and the full series that reaches the finest grids
    rig = out["series"].get(("rigid", 1.0), [])
    fulls = sorted([k for k in out["series"] if k[0] == "full" and len(out["series"][k]) >= 3],
                   key=lambda k: (max(r["n"] for r in out["series"][k]), k[1]))
    out["joint"] = None
    if len(rig) >= 3 and fulls:
        fk = fulls[-1]
        full = out["series"][fk]
        j = extrapolate_joint([([r["n"] for r in rig], [r["value_c02"] for r in rig]),
                               ([r["n"] for r in full], [r["value_c02"] for r in full])])
        j["full_series_contrast"] = fk[1] * C
        out["joint"] = j
    ref = out["joint"]["reference"] if out["joint"] else (fits[("rigid", 1.0)]["reference"]
                                                          if ("rigid", 1.0) in fits else None)
    out["reference"] = ref
    # the reference's uncertainty: the spread of the joint fits (free order, order 1) and of the own fits of
    # the series that reach the finest grid; a series stopped on coarser grids gives a cruder own fit (listed)
    nmax = max((max(r["n"] for r in m) for m in out["series"].values() if m), default=0)
    fine = [f for k, f in fits.items() if max(r["n"] for r in out["series"][k]) == nmax]
    cands = [f["reference"] for f in fine] + [f["ref_order1"] for f in fine]
    if out["joint"]:
        cands += [out["joint"]["reference"], out["joint"]["ref_order1"]]
    out["reference_spread"] = (max(cands) - min(cands)) if cands else None
    if ref is not None:
        for main in out["series"].values():
            for r in main:
                r["err_rel"] = (r["value_c02"] - ref) / abs(ref)
    return out


def _f(x, fmt=".6g"):
    return "-" if x is None else format(x, fmt)


def contrast_table(rows, part):
    """The full system against the contrast on the grids that have several, relative to the rigid space."""
    fm = [r for r in rows if r["part"] == part and r["scheme"] == "full" and not r["sensitivity_case"]]
    multi = {n for n in {r["n"] for r in fm} if sum(r["n"] == n for r in fm) > 1}
    con = sorted([r for r in fm if r["n"] in multi], key=lambda r: (r["n"], r["contrast"]))
    if not con:
        return []
    rig = {r["n"]: r for r in rows if r["part"] == part and r["scheme"] == "rigid"
           and not r["sensitivity_case"] and r.get("value") is not None}
    body = [f"## The full system's {part} against the contrast", "",
            "Commands (each `NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 python -m bench.studies.rigid_accuracy ...`; "
            "the 7.94e7 rows are the table above's):", ""] + [f"    ... {c}" for c in COMMANDS["contrast_" + part]] + [
            "", "Relative to the rigid space on the same grid (the infinite-contrast limit of the same mesh); "
            "`floor` is the equilibrium tolerance the increment converged at, max(tol, round-off floor), where "
            "recorded:", ""]
    tab = []
    for r in con:
        rv = rig.get(r["n"])
        tab.append([r["n"], f"{r['contrast']:.3g}", _f(r.get("value"), ".10g"),
                    _f((r["value"] - rv["value"]) / abs(rv["value"]) if rv and r.get("value") is not None else None,
                       "+.2e"), _f(r.get("equilibrium_floor"), ".1e"), r["newton"], r["krylov"], f"{r['cpu']:.1f}"])
    return body + [core.md_table(["n", "contrast", "value", "(full - rigid) / |rigid|", "floor", "Newton", "Krylov",
                                  "CPU s"], tab), ""]


def report():
    rows = core.load_rows(JSON)
    C = paper_contrast()
    L = ["# Rigid-body space against the full fe system: discretization error at the real contrast", "",
         "Generated by `python -m bench.studies.rigid_accuracy --report-only` from "
         "[bench/results/rigid_accuracy.json](../results/rigid_accuracy.json); script "
         "[rigid_accuracy.py](rigid_accuracy.py).", ""]
    body = []
    concl = []
    for part, title, unit in (("modulus", "Small-strain modulus", "E_eff / (3 mu_m)"),
                              ("magnetostriction", "15 mT magnetostriction", "F33 - 1")):
        a = analyse(rows, part)
        if not a["series"]:
            continue
        body += [f"## {title} ({unit})", ""]
        body += ["Commands (each `NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 python -m bench.studies.rigid_accuracy ...`):",
                 ""] + [f"    ... {c}" for c in COMMANDS[part]] + [""]
        sens = ", ".join(f"{v:.4g} at {n}^3" for n, v in sorted(a["sensitivities"].items()))
        body += [f"Sensitivity to the voxelised fraction d(value)/dc (rigid, two fractions on one grid): {sens}; "
                 f"every value is corrected to c = 0.2 with the one of the finest grid, {_f(a['sensitivity'], '.4g')} "
                 "(raw values in the table and the json).", ""]
        for k, f in sorted(a["own"].items()):
            body.append(f"- own Richardson reference of {k[0]} at contrast {k[1] * C:.3g}: {f['reference']:.7g} "
                        f"({f['reference_kind']}; order-1 fit {f['ref_order1']:.7g}, rms {f['fit_rms']:.2g})")
        if a["joint"]:
            j = a["joint"]
            body.append(f"- **joint reference** (rigid at 7.94e7 with full at {j['full_series_contrast']:.3g}): "
                        f"{j['reference']:.7g}, {j['reference_kind']}; order-1 joint {j['ref_order1']:.7g}; rms "
                        f"{j['fit_rms']:.2g}")
        if a["reference_spread"] is not None and a["reference"]:
            body.append(f"- uncertainty of the reference (spread of the joint fits and of the own fits over the "
                        f"finest grids, {max(max(r['n'] for r in m) for m in a['series'].values())}^3, free order "
                        "and order 1): "
                        f"{a['reference_spread']:.3g} = {a['reference_spread'] / abs(a['reference']):.2e} relative")
        body.append("")
        hdr = ["n", "scheme", "contrast", "c_vox", "value", "value at c = 0.2", "error vs reference", "Newton",
               "Krylov", "CPU s", "max J-1"]
        tab = []
        kept = {id(r) for m in a["series"].values() for r in m}
        allrows = sorted([r for r in rows if r["part"] == part and r["scheme"] in ("rigid", "full") and
                          (id(r) in kept or (r["sensitivity_case"] and abs(r["contrast"] / C - 1) < 1e-6))],
                         key=lambda r: (r["n"], r["sensitivity_case"], r["scheme"] != "rigid", -r["contrast"]))
        for r in allrows:
            tab.append([r["n"], r["scheme"] + (" (other c)" if r["sensitivity_case"] else ""), f"{r['contrast']:.3g}",
                        f"{r['c_vox']:.5f}", _f(r.get("value"), ".8g") if r.get("value") is not None else
                        "not converged: " + r.get("error", "")[:80], _f(r.get("value_c02"), ".8g"),
                        _f(r.get("err_rel"), "+.3e"), r["newton"], r["krylov"], f"{r['cpu']:.1f}",
                        _f(r.get("max_J_error"), ".1e")])
        body += [core.md_table(hdr, tab), ""]
        # comparison per n: rigid against the full system at the real contrast (else the highest one run)
        cmp_rows, verdict = [], []
        rig = {r["n"]: r for r in a["series"].get(("rigid", 1.0), [])}
        for n in sorted(rig):
            fulls = [r for k, s in a["series"].items() if k[0] == "full" for r in s if r["n"] == n]
            if not fulls or rig[n].get("err_rel") is None:
                continue
            f = max(fulls, key=lambda r: r["contrast"])
            er, ef = abs(rig[n]["err_rel"]), abs(f["err_rel"])
            ok = er <= ef
            verdict.append(ok)
            cmp_rows.append([n, f"{f['contrast']:.3g}", f"{er:.4e}", f"{ef:.4e}",
                             f"{(rig[n]['value'] - f['value']) / abs(f['value']):+.2e}", "yes" if ok else "no"])
        if cmp_rows:
            body += ["Per grid, |error| of the rigid space against that of the full system (at the highest contrast "
                     "run on that grid):", "",
                     core.md_table(["n", "full at contrast", "|err| rigid", "|err| full", "rigid/full - 1",
                                    "rigid no worse"], cmp_rows), ""]
            concl.append((title, all(verdict), cmp_rows, a))
    for part in ("modulus", "magnetostriction"):
        body += contrast_table(rows, part)
    perm = sorted([r for r in rows if r["part"] == "permeability"], key=lambda r: (r["n"], r["scheme"]))
    pconcl = None
    if perm:
        body += ["## Permeability", "", "Command:", "",
                 "    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 python -m bench.studies.rigid_accuracy --part permeability "
                 "--grids 8,12,16", ""]
        tab = []
        by_n = {}
        for r in perm:
            by_n.setdefault(r["n"], {})[r["scheme"]] = r
        diffs = []
        for n, d in sorted(by_n.items()):
            for s in ("solve_magnetic", "rigid", "full"):
                if s in d:
                    r = d[s]
                    ref = d.get("solve_magnetic")
                    rel = (r["value"] - ref["value"]) / ref["value"] if ref and r.get("value") is not None else None
                    tab.append([n, s, _f(r.get("value"), ".12g"), _f(rel, "+.2e"), r["newton"], r["krylov"],
                                f"{r['cpu']:.2f}"])
            if "rigid" in d and "full" in d and d["rigid"].get("value") and d["full"].get("value"):
                diffs.append(abs(d["rigid"]["value"] / d["full"]["value"] - 1.0))
        body += [core.md_table(["n", "solve", "mu_eff", "vs solve_magnetic", "Newton", "Krylov", "CPU s"], tab), ""]
        pconcl = max(diffs) if diffs else None
    # conclusion on top
    L += ["## Conclusion", ""]
    for title, ok, cmp_rows, a in concl:
        diffs = [abs(float(c[4])) for c in cmp_rows]
        errs = [float(c[2]) for c in cmp_rows]
        ratio = [float(c[2]) / float(c[3]) - 1.0 for c in cmp_rows]
        nyes = sum(c[5] == "yes" for c in cmp_rows)
        L.append(f"- **{title}: {'yes' if ok else 'no'}, strictly** (|error| of the rigid space <= the full "
                 f"system's at {nyes} of {len(cmp_rows)} grids, n = {', '.join(str(c[0]) for c in cmp_rows)}); "
                 f"|err rigid| / |err full| - 1 lies in [{min(ratio):+.1e}, {max(ratio):+.1e}]: the two schemes' "
                 f"values differ by at most {max(diffs):.1e} relative, against errors of {min(errs):.2g}..{max(errs):.2g} "
                 f"vs the reference, whose own uncertainty is {a['reference_spread'] / abs(a['reference']):.1e}.")
    if pconcl is not None:
        L.append(f"- **Permeability: identical** - the rigid space only changes the mechanical unknowns; the coupled "
                 f"solve at rest gives the same mu_eff with rigid_particles True and False to {pconcl:.1e}.")
    L += [""] + NOTES + [""] + body
    core.write_markdown(L, REPORT)


COMMANDS = {
    "modulus": ["--part modulus --schemes rigid,full --grids 8,10,12,14,16,18,20,24,28,32 --sens-n 12",
                "--part modulus --schemes rigid --grids 40,48,56,64 --sens-n 0",
                "--part modulus --schemes full --grids 40,48 --sens-n 0",
                "--part modulus --schemes full --grids 56,64 --sens-n 0 --cap 1500",
                "--part modulus --schemes rigid --grids 32 --sens-n 32",
                "--part modulus --schemes rigid --grids 48 --sens-n 48"],
    "magnetostriction": ["--part magnetostriction --schemes rigid --grids 8,10,12,14,16,18,20,24,28,32,40 --sens-n 10",
                         "--part magnetostriction --schemes full --grids 8,10,12,14,16,18,20 --sens-n 10",
                         "--part magnetostriction --schemes full --grids 24 --sens-n 0 --cap 1100",
                         "--part magnetostriction --schemes rigid --grids 24 --sens-n 24"],
    "contrast_modulus": ["--part contrast --grids 8 --contrasts 1e3", "--part contrast --grids 8,12,16 "
                         "--contrasts 1e4,1e5,1e6,1e7,3e7"],
    "contrast_magnetostriction": ["--part contrast --quantity magnetostriction --grids 8,10,12 "
                                  "--contrasts 1e5,1e6,1e7,3e7"],
}

NOTES = [
    "Set-up: SC 20 %, `fftmre.paper_materials()` with the matrix's viscous branch off (mu_v = 0), particles "
    "7.94e7 x the matrix's modulus unless a row says otherwise; `rigid` = `rigid_particles=True` (the "
    "default `\"auto\"` at this contrast), `full` = `rigid_particles=False` (the full Q1-P0 system with deformable "
    "particles). tol = 1e-10, tol_J = 5e-8 (the full system's |J - 1| stagnates at 1.1-1.4e-8 at 7.94e7), one "
    "increment, no cut-backs, one thread, one solve at a time; CPU s is time.process_time() of the solve (the "
    "machine was shared with two other jobs). Errors are relative, of the c = 0.2-corrected value against the "
    "joint reference. No SC 20 % grid here has particles closer than a voxel (the gap is 0.27 of the period, "
    "2 voxels at 8^3), so the rigid space drops no matrix constraint (`rigid_bodies.dropped_pressures` 0 in "
    "every row): what differs is only the particles' own strain.",
    "",
    "Reading:",
    "",
    "- The full system at 7.94e7 converges on every grid run (modulus to 64^3 in 614 s CPU, 7164 MINRES "
    "iterations; magnetostriction to 24^3 in 957 s CPU, 21435 GMRES iterations, where the rigid space takes "
    "76 s and 18 s), so no capped contrast was needed: the comparison is at the real contrast on every grid.",
    "- On each grid the two schemes give the same value to 3.6e-5 (modulus) and 1.9e-6 (magnetostriction), "
    "three to four orders below the discretization error; |err rigid| and |err full| differ by at most 1.7e-4 "
    "(modulus) and 7.9e-5 (magnetostriction) OF THE ERROR ITSELF. Since both errors have the same sign at every n "
    "and are far larger than the difference of the values, which scheme's |error| is the smaller one does not "
    "depend on the reference: it is whether the rigid value lies on the reference's side of the full one. That "
    "is what the strict yes/no counts, and it flips from grid to grid for the modulus.",
    "- The difference is not the rigid limit's 1/contrast (~1e-7 at 7.94e7): the contrast tables show the full "
    "system approaching the rigid value like 1/contrast up to 1e6-1e7 (modulus at 8^3: -7.4e-3 at 1e3, -7.5e-4, "
    "-7.8e-5, -1.0e-5 at 1e6), then moving away again at 7.94e7 (-2.8e-5 at 8^3, -3.1e-5 at 12^3), and crossing it "
    "for the magnetostriction between 1e6 and 3e7 (by grid) to stay 0.7-1.3e-6 beyond it, although the full "
    "solve's floor falls 8x from 7.94e7 to 1e7: the rigid run, at the 7.94e7 floor, carries that part. Both schemes stop at fftmre's round-off floor of the equilibrium "
    "norm, ~9e-7 (50 eps mu_max / mu0 with the particles' modulus, `Result.info[\"equilibrium_floor\"]`), not at "
    "tol = 1e-10; as an rms strain correction that floor is 4.5e-4 of the applied 0.2 % strain, room for the "
    "1e-6..4e-5 differences seen. The difference between the schemes is the algebraic accuracy of the solves at this "
    "contrast, not a discretization effect of the rigid space.",
    "- The reference is the weak point, for both schemes alike: SC 20 % converges slowly (fitted orders 0.7 for "
    "the modulus over 40-64^3; for the magnetostriction 1.84 from the rigid series alone over 24-40^3, but 0.5, "
    "the scan's lower end, for it in the joint fit with the full series' coarser 16-24^3, so the points do not "
    "pin the order), through the voxelised gap between "
    "the particles along the load, and the voxelised fraction jumps between grids (d(modulus)/dc is 20 at 12^3, "
    "where the gap changes by a voxel between the two fractions, 10.3-10.9 at 32-48^3). The free-order and "
    "order-1 fits differ by 4.1 % (modulus) and 4.2 % (magnetostriction), while the finest grids' errors are 10 % "
    "(64^3, modulus) and 5.0 % (40^3, magnetostriction): the magnitudes of the finest grids' errors are uncertain by "
    "that much; the comparison of the schemes does not depend on the reference (second point).",
    "- Permeability: the rigid space's maps Z, Z^T are the identity on the potential and on Hbar "
    "(fftmre/discretization/fe/rigid_bodies.py), and `solve_magnetic` has no mechanical unknowns at all. The coupled "
    "solve with the cell held at F = I under b3 = 0.1 mT gives mu_eff equal with rigid_particles True and False "
    "and equal to solve_magnetic's linear mu_p = 31 answer to the solver tolerances (table at the end); the "
    "permeability error of the rigid default is today's fe scheme's, row for row.",
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", default="modulus", choices=["modulus", "contrast", "magnetostriction", "permeability"])
    ap.add_argument("--schemes", default="rigid,full")
    ap.add_argument("--grids", default="8,10,12")
    ap.add_argument("--contrast", type=float, default=None)
    ap.add_argument("--contrasts", default="1e4,1e5,1e6,1e7")
    ap.add_argument("--quantity", default="modulus", choices=["modulus", "magnetostriction"],
                    help="what --part contrast sweeps")
    ap.add_argument("--sens-n", type=int, default=12, help="grid of the second-fraction run (0: none)")
    ap.add_argument("--cap", type=float, default=1800.0, help="max_wall_time of each solve (s)")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    if a.report_only:
        report()
        return
    _warmup()
    grids = [int(g) for g in a.grids.split(",")]

    def keep(row):
        core.store_row(JSON, row, _key)
        print(", ".join(f"{k}={v:.9g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
                        if k in ("part", "scheme", "n", "contrast", "c_vox", "value", "newton", "krylov", "cpu", "wall",
                                 "converged", "error")), flush=True)

    if a.part == "contrast":
        for n in grids:
            for c in [float(v) for v in a.contrasts.split(",")]:
                row = run("contrast" if a.quantity == "modulus" else a.quantity, "full", n, c, cap=a.cap)
                row["series"] = "contrast"
                keep(row)
        report()
        return
    if a.part == "permeability":
        for n in grids:
            keep(run_solve_magnetic(n))
            for s in a.schemes.split(","):
                keep(run("permeability", s, n, cap=a.cap))
        report()
        return
    for s in a.schemes.split(","):
        runs = [(n, 0.2) for n in grids]
        if a.sens_n and a.sens_n in grids:
            from bench.accuracy import _other_fraction
            runs.append((a.sens_n, _other_fraction(a.sens_n)[0]))
        for n, vf in runs:
            keep(run(a.part, s, n, a.contrast, vf, cap=a.cap))
    report()


if __name__ == "__main__":
    main()
