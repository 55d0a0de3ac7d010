"""Krylov iterations per Newton step of the default solver against the grid and the contrast: the
measurement behind the target "<= 200 per Newton step, largest over smallest grid <= 1.3, contrast
8e7 over 1e1 <= 1.3" (the real-contrast solver issue, item 1).

    python -m bench.studies.krylov_flatness --cases sc20 --grids 16,32 --loads rest,compress --contrasts 1e1,7.94e7
    python -m bench.studies.krylov_flatness --cases sc20 --grids 64 --loads rest --contrasts 1e1,7.94e7
    python -m bench.studies.krylov_flatness --cases bcc20,fcc20,random20_voxel --grids 16,32 --loads rest
    python -m bench.studies.krylov_flatness --cases sc20,random20_voxel --grids 16,32 --loads rest,compress --contrasts 7.94e7 --variants plain-spectral0.1
    python -m bench.studies.krylov_flatness --report-only

Cases: the lattices at 20 % (``sc20``, ``bcc20``, ``fcc20``) and the paper's random RVE of 20 spheres at
c = 0.2 with every gap at least one voxel of the grid (``random20_voxel``, seed 1), the incompressible
elastic matrix of Table 1, particles ``contrast`` x its modulus (exact rigid bodies from 1e6 on, the
default; the full system below), uniaxial compression with stress-free lateral faces. Loads: ``rest``
F33 = 0.98 in one increment; ``compress`` F33 = 0.8 in 4 increments. Default options (tol 1e-8,
tol_J 1e-6), one thread (NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1), ``--cap`` seconds of wall time per
solve (``max_wall_time``). Rows accumulate in bench/results/krylov_flatness.json; KRYLOV_FLATNESS.md
is written from it.
"""
from __future__ import annotations

import argparse
import json
import os
import time
import warnings

import numpy as np

from bench import core

HERE = os.path.dirname(os.path.abspath(__file__))
JSON = os.path.join(HERE, "..", "results", "krylov_flatness.json")
REPORT = os.path.join(HERE, "KRYLOV_FLATNESS.md")
LOADS = {"rest": (0.98, 1), "compress": (0.8, 4)}
TARGET, RATIO = 200.0, 1.3
CONCLUSION = [
    "## Conclusion", "",
    "Variants: `default` is fftmre's default since the jump-stabilised pressures (docs/physics.md section 4.7); "
    "`plain` is `pressure_stabilisation=0`, the default before them (the rows measured at commits d849051-b736414 "
    "are that default); `plain-spectral<floor>` adds `pressure_block=\"spectral\"` to plain pressures.",
    "",
    "- **With the jump-stabilised pressures every case is below 200 Krylov iterations per Newton step**: "
    "at 8e7, SC 20 % at rest 25 / 33 / 45 (16^3 / 32^3 / 64^3) and compressed 51 / 82 / 90; BCC and FCC 23-39; "
    "the random RVE with one-voxel gaps 46 / 46 / 63 at rest and 54 / 181 compressed at 32^3 / 64^3 (16^3 stops at "
    "the gap closing in increment 4; the draw's gaps are one voxel of each grid, half as wide at 64^3 as at 32^3, "
    "and close further under the load). With plain "
    "pressures SC at rest took 45 / 117 / 474 and compressed 128 / 366 (16^3 / 32^3).",
    "- **At contrast 1e1 (the full system) the count is flat in the grid**: SC 32 / 33 / 33 at rest and "
    "40 / 46 / 52 compressed (64^3 / 16^3 = 1.04 and 1.29); BCC, FCC and the random RVE 31-51, 32^3 / 16^3 at "
    "most 1.10. The Q1-P0 pressure band was what made the count grow: with plain pressures the same rows were "
    "36 / 67 / 188 and 68 / 199.",
    "- **What still grows is the rigid-body space at 8e7**: SC at rest 1.77 from 16^3 to 64^3, compressed 1.76; "
    "BCC at rest 1.72 (22.7 to 39). The contrast ratio 8e7 / 1e1 is 0.7-1.0 on 16^3 and 32^3 except the SC lattice "
    "compressed (1.78 at 32^3) and the random RVE at rest (1.28-1.31); 1.34 / 1.73 for SC at 64^3. The growth, "
    "~n^0.4, is not in the pressures: it is that of the fictitious-domain preconditioner B0 of rigid inclusions "
    "(interior Dirichlet constraints); the exact coarse space of the rigid motions (bench/studies/RIGID_COARSE.md) "
    "did not change the count. bench/studies/RIGID_MULTIPLIER.md measured the alternative of the literature, the "
    "rigidity imposed by an augmented multiplier: flat in the grid on the lattices (SC 48^3 / 16^3 1.08 against the "
    "null space's 1.51, linear systems at rest) but with a higher constant up to 48^3-64^3, and 10x the null space's "
    "count on the random RVE with one-voxel gaps, whose squeeze stiffness its Schur block does not carry: it is not "
    "the default.",
    "- **The paper's random RVE (gap 0.1 r) with a scene's default voxels (partial volume) is flat in the grid**: "
    "2 % compression in one increment at 8e7, 178 / 147 / 144 / 165 / 175 / 181 Krylov per Newton step on 32^3 / 48^3 "
    "/ 64^3 / 96^3 / 128^3 / 160^3 (160^3 / 32^3 = 1.02), and 193 / 203 in the paper's 20 increments to F33 = 0.8 on "
    "32^3 / 64^3 (1.05; bench/studies/SUBVOXEL_GAPS.md section 5, bench/STABILITY.md `paper_random_rve`). Its "
    "interface voxels are matrix-like, so no gap narrows below the grid's own voxel as the grid is refined: the "
    "growth of the one-voxel-gap draw above is that of its gaps, which halve with h.",
    "- **The spectral pressure block** on plain pressures (`plain-spectral0.01`, `plain-spectral0.1`) preconditioned "
    "the band at rest (SC 8e7 37 / 58 / 103) but was worse compressed (201 / 394) and failed on the random RVE with "
    "one-voxel gaps; the jump term removes the band instead.",
]


def _case(name, n, contrast, load):
    import fftmre
    from fftmre import Step
    from bench import cases
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if name == "random20_voxel":
            r = (3.0 * 0.2 / (4.0 * np.pi * 20)) ** (1.0 / 3.0)
            rve = fftmre.random_spheres(n, 20, 0.2, min_gap=(1.0 / n) / r, seed=1)
        else:
            rve = fftmre.lattice(name[:-2], 0.2, n)
    F33, inc = LOADS[load]
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, F33]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                increments=inc, duration=1.0)
    return rve, cases._materials(contrast, viscous=False), [step]


def _variant(variant):
    """Solve options of a variant: "default"; "plain", plain Q1-P0 pressures (pressure_stabilisation=0,
    the default before the jump term); "plain-spectral<floor>", plain pressures with pressure_block="spectral" and the
    reference Schur complement floored at that fraction of its maximum (the floor is a class
    attribute of MechanicalPreconditioner, set here for the study only)."""
    from fftmre import preconditioner
    preconditioner.MechanicalPreconditioner.SCHUR_FLOOR = 1e-2
    if variant == "default":
        return {}
    if variant == "plain":
        return {"pressure_stabilisation": 0.0}
    if variant.startswith("plain-spectral"):
        preconditioner.MechanicalPreconditioner.SCHUR_FLOOR = float(variant[len("plain-spectral"):] or 1e-2)
        return {"pressure_block": "spectral", "pressure_stabilisation": 0.0}
    raise ValueError(f"unknown variant {variant!r}")


def run(name, n, load, contrast, cap, variant="default"):
    import fftmre
    rve, mats, steps = _case(name, n, contrast, load)
    kw = _variant(variant)
    t0, c0 = time.perf_counter(), time.process_time()
    stop = ""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = fftmre.solve(rve, mats, steps, threads=1, max_wall_time=cap, **kw)
        except fftmre.ConvergenceError as err:
            res = err.result
            stop = f"stopped in increment {res.n_increments + 1}: {res.info.get('stop', {}).get('cause', err.reason)}"
    newton, krylov = res.newton_iterations[1:].astype(int), res.krylov_iterations[1:].astype(int)
    per_inc = [k / max(m, 1) for m, k in zip(newton, krylov)]
    return {"case": name, "n": n, "load": load, "contrast": float(contrast), "variant": variant, "rigid": bool(res.info["rigid_particles"]),
            "newton": int(newton.sum()), "krylov": int(krylov.sum()),
            "per_newton": float(krylov.sum() / max(newton.sum(), 1)), "worst": float(max(per_inc, default=0.0)),
            "cpu": time.process_time() - c0, "wall": time.perf_counter() - t0, "load_avg": os.getloadavg()[0],
            "P33": float(res.P[-1][2, 2]) if len(res.P) > 1 else None, "stop": stop, "commit": core.git_commit()}


def _key(r):
    return (r["case"], r["load"], r["contrast"], r.get("variant", "default"), r["n"])


def report():
    rows = core.load_rows(JSON)
    lines = ["# Krylov iterations per Newton step against the grid and the contrast", "",
             "Generated by `python -m bench.studies.krylov_flatness --report-only` (bench/studies/krylov_flatness.py)",
             "from bench/results/krylov_flatness.json; the module docstring gives the cases, loads and commands.",
             "Default options, one thread; CPU seconds are what a quiet machine's wall time would be (the machine",
             "was shared: load column). Krylov / Newton = all Krylov iterations over all Newton steps of the solve;",
             "worst = the largest ratio of one increment. Target: <= 200, largest / smallest grid <= 1.3,",
             "8e7 / 1e1 <= 1.3 on the same problem.", "", *CONCLUSION, "",
             "| case | load | contrast | variant | grid | rigid bodies | Newton | Krylov | Krylov / Newton | worst increment "
             "| CPU s | load | P33 (Pa) | stop | commit |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p33 = "" if r["P33"] is None else f"{r['P33']:.6f}"
        lines.append(f"| {r['case']} | {r['load']} | {r['contrast']:.3g} | {r.get('variant', 'default')} | {r['n']}^3 | {'yes' if r['rigid'] else 'no'} | "
                     f"{r['newton']} | {r['krylov']} | {r['per_newton']:.0f} | {r['worst']:.0f} | {r['cpu']:.1f} | "
                     f"{r['load_avg']:.1f} | {p33} | {r['stop']} | {r['commit']} |")
    lines += ["", "Against the target (ratios of Krylov / Newton on the same case and load):", ""]
    groups = {}
    for r in rows:
        groups.setdefault((r["case"], r["load"], r.get("variant", "default")), []).append(r)
    for (case, load, variant), rs in sorted(groups.items()):
        tag = "" if variant == "default" else f" [{variant}]"
        for c in sorted({r["contrast"] for r in rs}):
            g = sorted((r for r in rs if r["contrast"] == c and not r["stop"]), key=lambda r: r["n"])
            if len(g) > 1:
                lo, hi = g[0], g[-1]
                counts = " / ".join(f"{r['per_newton']:.0f}" for r in g)
                grids = " / ".join(f"{r['n']}^3" for r in g)
                lines.append(f"- {case}{tag}, {load}, contrast {c:.3g}: {counts} at {grids}; {hi['n']}^3 over {lo['n']}^3 = "
                             f"{hi['per_newton'] / lo['per_newton']:.2f} (target <= {RATIO}); max "
                             f"{max(r['per_newton'] for r in g):.0f} (target <= {TARGET:.0f}).")
        for n in sorted({r["n"] for r in rs}):
            pair = {r["contrast"]: r for r in rs if r["n"] == n and not r["stop"]}
            if 10.0 in pair and len(pair) > 1:
                top = pair[max(pair)]
                lines.append(f"- {case}{tag}, {load}, {n}^3: contrast {max(pair):.3g} over 1e1 = "
                             f"{top['per_newton'] / pair[10.0]['per_newton']:.2f} (target <= {RATIO}).")
    core.write_markdown(lines + [""], REPORT)
    print(f"wrote {REPORT}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="sc20")
    ap.add_argument("--grids", default="16,32")
    ap.add_argument("--loads", default="rest")
    ap.add_argument("--contrasts", default="1e1,7.94e7")
    ap.add_argument("--cap", type=float, default=1800.0)
    ap.add_argument("--variants", default="default",
                    help="default, plain (no pressure-jump term), plain-spectral<floor> (e.g. plain-spectral0.1)")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    if not a.report_only:
        for name in a.cases.split(","):
            for load in a.loads.split(","):
                for c in (float(v) for v in a.contrasts.split(",")):
                    for n, v in ((int(g), v) for g in a.grids.split(",") for v in a.variants.split(",")):
                        row = run(name, n, load, c, a.cap, v)
                        core.store_row(JSON, row, _key)
                        print(json.dumps(row), flush=True)
    report()


if __name__ == "__main__":
    main()
