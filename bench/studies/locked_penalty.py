"""How far a random RVE with gaps of about a voxel gets under compression, against the augmentation
of its locked matrix voxels (``fftmre.cell.LOCKED_PENALTY``).

A matrix voxel whose 8 corners lie on particles, but which is inside none (a gap under a voxel between
two bodies, :func:`fftmre.discretization.fe.rigid_bodies.locking_voxels`), has its J set by the
particles' relative motion; its pressure is left out of the jump stabilisation, and it carries the
augmentation ``LOCKED_PENALTY`` x its rest shear modulus instead of the stabilised phases'
``STAB_PENALTY`` (10). 1000 was chosen for the MINRES count of a 12^3 draw with 0.42-voxel gaps at
contrast 1e3. Under compression the bodies on either side of such a voxel approach, and the
augmentation is what resists it.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=$PWD python -m bench.studies.locked_penalty
    ... python -m bench.studies.locked_penalty --reference 32     # the same spheres on a finer grid
    ... python -m bench.studies.locked_penalty --ensemble-seed 2440950710608614359   # a paper realisation again
    python -m bench.studies.locked_penalty --report-only

Cases: ``random20_voxel`` (bench/studies/predictor.py: the paper's 20 spheres, c = 0.2, every gap
>= one voxel of 16^3, real contrast, F33 = 0.8 in 20 increments, quadratic predictor) and the quick
``random_min_gap`` (bench/cases.py: 12^3, 5 spheres, gap 0.1 r, contrast 1e3, F33 = 0.8 in 4
increments). Per penalty: the increments converged, F33 reached, Newton, Krylov, CPU s, and P33 at
the increments every penalty reached, relative to the largest penalty's. ``--reference n``: the same
spheres as ``random20_voxel`` voxelised on n^3 (every gap >= 2 voxels at 32^3: no locked voxel), the
same load to the last increment every penalty reached: the resolved P33 the penalties are measured
against. ``--ensemble-seed s``: that realisation of the paper's compression ensemble at 32^3 solved
again with this code, against the one stored in bench/results/paper_ensemble/compression_32.h5.
Rows in bench/results/locked_penalty.json; bench/studies/LOCKED_PENALTY.md is written from them.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings

import numpy as np

from bench import core

HERE = os.path.dirname(os.path.abspath(__file__))
JSON = os.path.join(HERE, "..", "results", "locked_penalty.json")
REPORT = os.path.join(HERE, "LOCKED_PENALTY.md")
PENALTIES = (10.0, 100.0, 1000.0)


def _case(name):
    from bench import cases
    from bench.studies import predictor

    if name == "random20_voxel":
        rve, mats, steps = predictor._case("random20_voxel", 16)
        return rve, mats, steps, dict(predictor="quadratic", max_krylov=4000)
    rve, mats, steps, opts = cases.close_particles("min", "quick")
    return rve, mats, steps, dict(opts)


def run(name, penalty):
    import fftmre
    from fftmre import cell

    rve, mats, steps, opts = _case(name)
    saved = cell.LOCKED_PENALTY
    cell.LOCKED_PENALTY = float(penalty)
    t0, c0 = time.perf_counter(), time.process_time()
    stop = ""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                res = fftmre.solve(rve, mats, steps, threads=1, **opts)
            except fftmre.ConvergenceError as err:
                res = err.result
                stop = f"increment {res.n_increments + 1}: {res.info.get('stop', {}).get('cause', '') or err.reason}"
    finally:
        cell.LOCKED_PENALTY = saved
    return {"case": name, "penalty": float(penalty), "released": hasattr(cell, "_release_dropped"),
            "increments": int(res.n_increments),
            "F33": float(res.F[-1][2, 2]), "P33": [float(p[2, 2]) for p in res.P],
            "newton": int(np.sum(res.newton_iterations)), "krylov": int(np.sum(res.krylov_iterations)),
            "cpu": time.process_time() - c0, "wall": time.perf_counter() - t0, "stop": stop,
            "commit": core.git_commit(), "date": time.strftime("%Y-%m-%d")}


def reference(n, increments):
    """The ``random20_voxel`` spheres on n^3, the same load to its increment ``increments``."""
    import fftmre
    from fftmre.microstructure.voxelize import voxelize_spheres
    from fftmre.microstructure.partial_volume import closest_gap_voxels

    rve16, mats, steps, opts = _case("random20_voxel")
    phase = voxelize_spheres(n, rve16.size, rve16.centres, rve16.radii)
    rve = fftmre.RVE(phase=phase, size=rve16.size, centres=rve16.centres, radii=rve16.radii)
    step = steps[0]
    lam = 1.0 + (0.8 - 1.0) * increments / step.increments
    load = fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, lam]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                       increments=increments, duration=step.duration * increments / step.increments)
    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fftmre.solve(rve, mats, [load], threads=1, **opts)
    gap = closest_gap_voxels(rve)
    return {"case": f"reference_{n}", "penalty": 0.0, "increments": int(res.n_increments),
            "F33": float(res.F[-1][2, 2]), "P33": [float(p[2, 2]) for p in res.P],
            "newton": int(np.sum(res.newton_iterations)), "krylov": int(np.sum(res.krylov_iterations)),
            "cpu": time.process_time() - c0, "wall": time.perf_counter() - t0, "stop": "",
            "gap_voxels": float(gap), "commit": core.git_commit(), "date": time.strftime("%Y-%m-%d")}


def ensemble_seed(seed, load="compression", n=32):
    """A realisation of bench/studies/paper_ensemble.py's study solved again, against the stored one."""
    import importlib

    import h5py

    from bench.studies import paper_ensemble

    E = importlib.import_module("fftmre.ensemble")
    sc = paper_ensemble.scene(load, n)
    phys = sc.active_physics()
    opts = dict(sc.solve_options(), planner="estimate")
    payload = E._serialise((sc.realisation_generator(), True, sc.solver_materials(phys, every_bin=True),
                            sc.solver_steps(phys), opts))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = E._realise(payload, 0, seed, 1)
        rve = sc.realisation_generator()(seed=seed)
    from fftmre import cell
    pb = cell.build_cell_problem(rve.phase, rve.size, sc.solver_materials(phys, every_bin=True)[:int(rve.phase.max()) + 1])
    with h5py.File(paper_ensemble.path_of(load, n), "r", locking=False) as f:
        old = {k: d[()] for k, d in f[f"realisations/seed_{seed}/histories"].items()}
    a, b = rec.histories["P"][:, 2, 2], old["P"][:, 2, 2]
    return {"case": "paper_ensemble_seed", "penalty": -1.0, "released": hasattr(cell, "_release_dropped"),
            "load": load, "n": n, "seed": int(seed),
            "dropped_voxels": int(pb.bodies.between.sum()) if pb.bodies is not None else 0,
            "P33_end_new": float(a[-1]), "P33_end_old": float(b[-1]),
            "max_rel_diff": float(np.max(np.abs(a - b)) / np.max(np.abs(b))),
            "krylov_new": int(rec.histories["krylov_iterations"].sum()), "krylov_old": int(old["krylov_iterations"].sum()),
            "newton_new": int(rec.histories["newton_iterations"].sum()), "newton_old": int(old["newton_iterations"].sum()),
            "cpu": rec.run["cpu_time"], "commit": core.git_commit(),
            "old_commit": f"the stored realisation of bench/results/paper_ensemble/{load}_{n}.h5",
            "date": time.strftime("%Y-%m-%d")}


def _key(r):
    return (r["case"], r["penalty"], bool(r.get("released", False)))


def report():
    rows = core.load_rows(JSON)
    lines = ["# Locked matrix voxels: their augmentation against how far the compression gets", "",
             "Generated by `python -m bench.studies.locked_penalty --report-only` from "
             "bench/results/locked_penalty.json; the module docstring (bench/studies/locked_penalty.py) gives "
             "the cases and the command. One thread; the machine was shared (CPU seconds are the measure).",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores.", "",
             "`released`: whether the locked voxels whose pressure the rigid bodies drop keep STAB_PENALTY "
             "(fftmre.cell._release_dropped, since this study) or carried LOCKED_PENALTY too (before).", "",
             "| case | released | LOCKED_PENALTY | increments converged | F33 reached | Newton | Krylov | CPU s | stop | "
             "P33 at the last increment all reached (Pa) | rel. to the largest penalty | commit |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    seeds = [r for r in rows if r["case"] == "paper_ensemble_seed"]
    rows = [r for r in rows if r["case"] != "paper_ensemble_seed"]
    refs = [r for r in rows if r["case"].startswith("reference_")]
    for case, rel in sorted({_key(r)[::2] for r in rows} - {_key(r)[::2] for r in refs}):
        rs = sorted((r for r in rows if _key(r)[::2] == (case, rel)), key=lambda r: r["penalty"])
        common = min(r["increments"] for r in rs)
        ref = rs[-1]["P33"][common]
        for r in rs:
            p = r["P33"][common]
            lines.append(f"| {case} | {'yes' if rel else 'no'} | {r['penalty']:g} | {r['increments']} | {r['F33']:.4f} | {r['newton']} | "
                         f"{r['krylov']} | {r['cpu']:.0f} | {r['stop'] or 'converged'} | {p:.6g} (increment {common}) | "
                         f"{(p - ref) / abs(ref):+.1e} | {r['commit']} |")
    lines.append("")
    for ref in refs:
        rs = sorted((r for r in rows if r["case"] == "random20_voxel"), key=lambda r: (_key(r)[2], r["penalty"]))
        k = ref["increments"]
        p_ref = ref["P33"][k]
        lines += [f"The same spheres on {ref['case'][10:]}^3 (closest pair {ref['gap_voxels']:.2f} voxels apart at "
                  f"rest), the same load to increment {k} (F33 = {ref['F33']:.4f}): P33 = {p_ref:.6g} Pa "
                  f"({ref['newton']} Newton, {ref['krylov']} Krylov, {ref['cpu']:.0f} s CPU, {ref['commit']}). "
                  "At 16^3 against it: " + ", ".join(
                      f"{'released' if _key(r)[2] else 'before'}, LOCKED_PENALTY {r['penalty']:g}: "
                      f"{(r['P33'][k] - p_ref) / abs(p_ref):+.1%}"
                      for r in rs if r["increments"] >= k) + ".", ""]
    for r in seeds:
        lines += [f"The paper's ensemble ({r['load']}, {r['n']}^3, partial-volume voxels): seed {r['seed']}, whose "
                  f"bodies drop {r['dropped_voxels']} locked voxels' pressures, solved again with them released "
                  f"({r['commit']}): P33 at the end {r['P33_end_new']:.6g} Pa against {r['P33_end_old']:.6g} in "
                  f"{r['old_commit']} ({(r['P33_end_new'] - r['P33_end_old']) / abs(r['P33_end_old']):+.2%}; "
                  f"{r['max_rel_diff']:.2%} at most over the history), Newton {r['newton_new']} against "
                  f"{r['newton_old']}, Krylov {r['krylov_new']} against {r['krylov_old']}. Of the first three seeds "
                  "the bodies drop 5, 10 and 0 such pressures.", ""]
    with open(REPORT, "w") as f:
        f.write("\n".join(lines))
    print(f"wrote {REPORT}")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.studies.locked_penalty", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="random20_voxel,random_min_gap")
    ap.add_argument("--penalties", default=",".join(f"{p:g}" for p in PENALTIES))
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--reference", type=int, default=0, help="solve the resolved reference on this grid only")
    ap.add_argument("--ensemble-seed", type=int, default=None, help="solve this paper-ensemble realisation again")
    args = ap.parse_args(argv)
    if args.ensemble_seed is not None:
        row = ensemble_seed(args.ensemble_seed)
        core.store_row(JSON, row, key=_key)
        print(json.dumps(row), flush=True)
    elif args.reference:
        common = min(r["increments"] for r in core.load_rows(JSON) if r["case"] == "random20_voxel")  # all variants
        row = reference(args.reference, common)
        core.store_row(JSON, row, key=_key)
        print(json.dumps({k: v for k, v in row.items() if k != "P33"}), flush=True)
    elif not args.report_only:
        for name in args.cases.split(","):
            for pen in (float(p) for p in args.penalties.split(",")):
                row = run(name, pen)
                core.store_row(JSON, row, key=_key)
                print(json.dumps({k: v for k, v in row.items() if k != "P33"}), flush=True)
    report()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
