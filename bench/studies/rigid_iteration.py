"""Where the time of one MINRES iteration on the rigid-body space goes, and what two threads buy.

    python -m bench.studies.rigid_iteration --grids 32,64 --threads 1,2
    python -m bench.studies.rigid_iteration --report-only

SC 20 %, particles 7.94e7 x the matrix (exact rigid bodies, ``rigid_particles=True``), the
incompressible elastic matrix of Table 1, the Newton system at Fbar = diag(0.9^-1/2, 0.9^-1/2, 0.9)
(bench/core.py ``compressed_state``). Each grid and thread count runs in its own process (numba's
thread count is fixed per process). Per iteration, in one run:

- ``iteration``: a MINRES solve of ``--iters`` iterations (rtol 0) on Z^T A Z + G, preconditioned by B0
  (``RigidBodies.apply`` and ``.metric``), wall and process CPU time per iteration;
- ``fused (skip)``: the fused Q1 operator as the solve calls it, skipping the voxels inside a body;
  ``fused (all)``: the same walk over every voxel (what it cost before the skip);
- ``FFT block``: the displacement block of the preconditioner (``MechanicalPreconditioner.apply_u``:
  3 forward and 3 inverse real FFTs and the 3 x 3 Hermitian solve per wave vector);
- ``FFT pair``: the 6 component FFTs alone;
- ``Z``, ``Z^T``, ``B0 spread/fit``: the rigid space's maps (B0 without its FFT block);
- the rest of the iteration (MINRES vector updates, the pressure block and filter, glue).

Each time is the fastest of several rounds (three solves; five rounds of calls per part). Ratios are
to the ``FFT pair`` of the same process. Rows accumulate in
bench/results/rigid_iteration.json; bench/studies/RIGID_ITERATION.md is written from it.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from bench import core

HERE = os.path.dirname(os.path.abspath(__file__))
JSON = os.path.join(HERE, "..", "results", "rigid_iteration.json")
REPORT = os.path.join(HERE, "RIGID_ITERATION.md")


def _timed(fn, reps, rounds=5):
    """(wall, cpu) seconds per call of fn: the fastest of ``rounds`` rounds of ``reps`` calls (after
    one warm-up call), so that another job's burst on the shared machine does not count."""
    fn()
    best = (float("inf"), float("inf"))
    for _ in range(rounds):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(reps):
            fn()
        w, c = (time.perf_counter() - t0) / reps, (time.process_time() - c0) / reps
        best = min(best, (w, c))
    return best


def measure(n, threads, iters):
    import warnings

    import numba
    import numpy as np

    import fftmre
    from bench import cases
    from bench.core import build_problem, compressed_state
    from fftmre.solver.krylov import minres

    numba.set_num_threads(threads)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rve = fftmre.lattice("sc", 0.2, n)
    mats = cases._materials(cases.PAPER_CONTRAST, viscous=False)
    t0 = time.perf_counter()
    pb, _ = build_problem(rve, mats, threads=threads, rigid_particles=True)
    t_build = time.perf_counter() - t0
    compressed_state(pb)
    R, _ = pb.newton_residual(pb.u, pb.p, pb.Fbar)
    bodies = pb.bodies
    b = -R
    A, M = bodies.apply, bodies.metric
    minres(A, b, M, rtol=0.0, maxiter=3)  # warm-up: kernels loaded, pages touched
    stamps = []

    def A_stamped(x, out=None):
        stamps.append((time.perf_counter(), time.process_time()))
        return A(x)
    k = iters - 1  # first to last operator call: whole iterations without the solve's set-up
    it_wall = it_cpu = float("inf")
    for _ in range(3):  # the fastest of three solves
        stamps.clear()
        minres(A_stamped, b, M, rtol=0.0, maxiter=iters)
        it_wall = min(it_wall, (stamps[iters - 1][0] - stamps[0][0]) / k)
        it_cpu = min(it_cpu, (stamps[iters - 1][1] - stamps[0][1]) / k)
    reps = max(4, iters // 10)
    xi = np.random.default_rng(1).standard_normal(bodies.size)
    x = bodies.Z(xi)
    out = np.zeros(pb.size)
    skip_tiles = pb._rigid_tiles
    parts = {}
    parts["fused (skip)"] = _timed(lambda: pb.apply(x, out=out), reps)
    pb._rigid_tiles = None
    parts["fused (all)"] = _timed(lambda: pb.apply(x, out=out), reps)
    pb._rigid_tiles = skip_tiles
    ru, zu = pb.grid.empty_real(3), pb.grid.empty_real(3)
    ru[...] = np.random.default_rng(2).standard_normal(ru.shape)
    parts["FFT block"] = _timed(lambda: pb.precond.apply_u(ru, zu), reps)
    g = pb.grid
    spec = g.rfft(ru)
    parts["FFT pair"] = _timed(lambda: (g.rfft(ru, out=spec), g.irfft(spec, out=zu)), reps)
    parts["Z"] = _timed(lambda: bodies.Z(xi, out=out), reps)
    parts["Z^T"] = _timed(lambda: bodies.ZT(x), reps)
    metric = _timed(lambda: M(xi), reps)
    parts["B0 spread/fit"] = tuple(m - f for m, f in zip(metric, parts["FFT block"]))
    inside = int(bodies.inside.sum())
    return {"n": n, "threads": threads, "iters": iters, "iteration": (it_wall, it_cpu), "parts": parts,
            "voxels_inside": inside, "voxels": int(g.n_voxels), "bodies": int(bodies.n_bodies),
            "unknowns": int(bodies.size), "build_s": t_build, "plan_s": float(getattr(g, "plan_time", 0.0)),
            "fft_threads": int(g.threads), "load": os.getloadavg()[0], "commit": core.git_commit()}


def _key(r):
    return (r["n"], r["threads"])


def report():
    rows = core.load_rows(JSON)
    names = ["fused (skip)", "fused (all)", "FFT block", "FFT pair", "Z", "Z^T", "B0 spread/fit"]
    lines = ["# One MINRES iteration on the rigid-body space: where the time goes", "",
             "Generated by `python -m bench.studies.rigid_iteration --report-only` (bench/studies/rigid_iteration.py)",
             "from bench/results/rigid_iteration.json; the module docstring gives the case and the command. Times in",
             "ms per call (wall / process CPU); x: wall time over the FFT pair of the same run. The machine was",
             "shared (load: 1-minute load average at the end of the run): compare ratios, not absolute times.", "",
             "| grid | threads | iteration ms (CPU) | x FFT pair | " + " | ".join(names) + " | rest of the iteration "
             "| inside-body voxels | load | commit |",
             "|---|---|---|---|" + "---|" * len(names) + "---|---|---|---|"]
    for r in rows:
        fp = r["parts"]["FFT pair"][0]
        it = r["iteration"]
        cells = [f"{1e3 * r['parts'][k][0]:.2f} ({r['parts'][k][0] / fp:.1f}x)" for k in names]
        used = (r["parts"]["fused (skip)"][0] + r["parts"]["FFT block"][0] + r["parts"]["Z"][0]
                + r["parts"]["Z^T"][0] + r["parts"]["B0 spread/fit"][0])
        lines.append(f"| {r['n']}^3 | {r['threads']} | {1e3 * it[0]:.2f} ({1e3 * it[1]:.2f}) | {it[0] / fp:.1f} | "
                     + " | ".join(cells) + f" | {1e3 * (it[0] - used):.2f} | "
                     f"{r['voxels_inside']} of {r['voxels']} | {r['load']:.1f} | {r['commit']} |")
    by = {(r["n"], r["threads"]): r for r in rows}
    lines += ["", "Two threads over one, per iteration (wall): " + ", ".join(
        f"{n}^3 {by[(n, 1)]['iteration'][0] / by[(n, 2)]['iteration'][0]:.2f}x"
        for n in sorted({r['n'] for r in rows}) if (n, 1) in by and (n, 2) in by) + "."]
    core.write_markdown(lines + [""], REPORT)
    print(f"wrote {REPORT}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", default="32")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--worker", nargs=3, type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        n, t, iters = a.worker
        print(json.dumps(measure(n, t, iters)))
        return
    if not a.report_only:
        for n in [int(g) for g in a.grids.split(",")]:
            for t in [int(v) for v in a.threads.split(",")]:
                env = dict(os.environ, NUMBA_NUM_THREADS=str(max(t, 1)), OMP_NUM_THREADS="1")
                out = subprocess.run([sys.executable, "-m", "bench.studies.rigid_iteration", "--worker", str(n),
                                      str(t), str(a.iters)], env=env, capture_output=True, text=True, check=True)
                row = json.loads(out.stdout.strip().splitlines()[-1])
                core.store_row(JSON, row, _key)
                print(f"{n}^3 threads {t}: {1e3 * row['iteration'][0]:.2f} ms per iteration", flush=True)
    report()


if __name__ == "__main__":
    main()
