"""Whole solves with and without ``rigid_particles``: SC 20 %, real contrast, uniaxial compression.

    python -m bench.studies.rigid_particles_solve --grids 12,16 --modes rigid,default
    python -m bench.studies.rigid_particles_solve --grids 24,32 --modes rigid
    python -m bench.studies.rigid_particles_solve --resolved-random --modes rigid

One thread (NUMBA_NUM_THREADS=1, threads=1), incompressible neo-Hookean matrix (the paper's, without
its viscous branch) and particles at 7.94e7 x its modulus, F33: 1 -> 0.8 in 4 increments, lateral
faces stress free; every other option the solver's default. Prints per run the Newton and Krylov
iterations, Krylov per Newton step, wall and CPU time (one thread: the CPU time is what a quiet
machine's wall time would be) and the final P33 and F11 (the numbers of the
report). ``default`` is the solver's default (rigid_particles as ``fftmre.solve`` sets it),
``full`` forces rigid_particles=False, ``rigid`` forces True. ``--resolved-random``: instead the
random draw of ``bench.cases.resolved_random("quick")`` (20^3, 5 spheres, every gap >= 2
voxels, 8e7, 20 % compression in 4 increments) with its options, the particle split left out.
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np


def run(n, mode, F33=0.8, increments=4, contrast=7.94e7):
    import fftmre
    from fftmre import Material, Step
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rve = fftmre.lattice("sc", 0.2, n)
    matrix = fftmre.paper_materials()[0].with_(mu_v=0.0)
    mats = [matrix, Material(mu=contrast * matrix.mu)]
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, F33]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                increments=increments)
    kw = {} if mode == "default" else {"rigid_particles": mode == "rigid"}
    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fftmre.solve(rve, mats, step, threads=1, **kw)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    newton, krylov = int(res.newton_iterations.sum()), int(res.krylov_iterations.sum())
    per = res.krylov_iterations[1:] / np.maximum(res.newton_iterations[1:], 1)
    return {"n": n, "mode": mode, "rigid": res.info["rigid_particles"], "newton": newton, "krylov": krylov,
            "krylov_per_newton_max": float(per.max()), "wall": wall, "cpu": cpu, "P33": float(res.P[-1][2, 2]),
            "F11": float(res.F[-1][0, 0])}


def run_resolved_random(mode):
    import fftmre
    from bench import cases as hardcases
    rve, mats, steps, opts = hardcases.resolved_random("quick")
    opts = {k: v for k, v in opts.items() if k not in ("particle_split", "threads")}
    if mode != "default":
        opts["rigid_particles"] = mode == "rigid"
    t0, c0 = time.perf_counter(), time.process_time()
    res = fftmre.solve(rve, mats, steps, threads=1, **opts)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    newton, krylov = int(res.newton_iterations.sum()), int(res.krylov_iterations.sum())
    per = res.krylov_iterations[1:] / np.maximum(res.newton_iterations[1:], 1)
    return {"n": rve.phase.shape[0], "mode": mode, "rigid": res.info["rigid_particles"], "newton": newton,
            "krylov": krylov, "krylov_per_newton_max": float(per.max()), "wall": wall, "cpu": cpu,
            "P33": float(res.P[-1][2, 2]), "F11": float(res.F[-1][0, 0])}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", default="12,16")
    ap.add_argument("--modes", default="rigid,default")
    ap.add_argument("--increments", type=int, default=4)
    ap.add_argument("--resolved-random", action="store_true")
    a = ap.parse_args(argv)
    grids = [0] if a.resolved_random else [int(v) for v in a.grids.split(",")]
    for n in grids:
        for mode in a.modes.split(","):
            r = run_resolved_random(mode) if a.resolved_random else run(n, mode, increments=a.increments)
            print(f"{r['n']}^3 {r['mode']:8s} (rigid {r['rigid']}): {r['newton']} Newton, {r['krylov']} Krylov "
                  f"({r['krylov']/max(r['newton'],1):.0f}/Newton, max {r['krylov_per_newton_max']:.0f} in an increment), "
                  f"{r['wall']:.1f} s wall ({r['cpu']:.1f} s CPU), P33 {r['P33']:.9e} Pa, F11 {r['F11']:.9f}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
