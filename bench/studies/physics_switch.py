"""Time saved by simulating only the effects a load needs (issue #7 item 2).

Same RVE and mechanical load, solved (a) with a zero field forced on versus no field, and (b) with
a viscous branch versus without; repeats interleaved, medians reported as ratios measured in one
run. The answers agree to solver tolerance (tests/test_physics_switches.py).

    python -m bench.studies.physics_switch [--n 12] [--repeats 3]
"""
import argparse
import json
import statistics
import time
from pathlib import Path

import fftmre
from fftmre import Material, Step

OUT = Path(__file__).parent.parent / "results" / "physics_switch.json"
MD = Path(__file__).parent / "PHYSICS_SWITCH.md"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="n = 8, 2 repeats")
    a = ap.parse_args(argv)
    n, reps = (8, 2) if a.quick else (a.n, a.repeats)
    rve = fftmre.lattice("sc", 0.2, n)
    matrix = Material(mu=1.0e3, mu_v=1.5e3, tau_v=0.2e3)
    particle = Material(mu=1.0e5, chi=30.0, mu0_ms=2.5)
    load = dict(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])
    cases = {
        "no field (magnetic solve skipped)": ([matrix.with_(mu_v=0.0), particle], [Step(increments=2, **load)]),
        "zero field solved": ([matrix.with_(mu_v=0.0), particle], [Step(b=[0, 0, 0], increments=2, **load)]),
        "elastic matrix (no branch)": ([matrix.with_(mu_v=0.0), particle.with_(chi=0.0)],
                                       [Step(duration=0.1, increments=2, **load)]),
        "viscous matrix": ([matrix, particle.with_(chi=0.0)], [Step(duration=0.1, increments=2, **load)]),
    }
    fftmre.solve(rve, *cases["zero field solved"])  # compile once, outside the timings
    times = {k: [] for k in cases}
    iters = {}
    for _ in range(reps):
        for k, (mats, steps) in cases.items():
            t = time.perf_counter()
            r = fftmre.solve(rve, mats, steps)
            times[k].append(time.perf_counter() - t)
            iters[k] = (int(r.newton_iterations.sum()), int(r.krylov_iterations.sum()))
    med = {k: statistics.median(v) for k, v in times.items()}
    ratios = {"zero field / no field": med["zero field solved"] / med["no field (magnetic solve skipped)"],
              "viscous / elastic": med["viscous matrix"] / med["elastic matrix (no branch)"]}
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps({"n": n, "repeats": reps, "median_s": med, "iterations": iters, "ratios": ratios},
                              indent=2))
    lines = ["# Only the effects a load needs\n", f"`python -m bench.studies.physics_switch{' --quick' if a.quick else ''}`: "
             f"SC 20 %, {n}^3, 3 % compression in 2 increments, particle contrast 100, median of {reps} "
             "interleaved repeats on this machine (shared, noisy: read the ratios).\n",
             "| case | Newton | Krylov | median time (s) |", "|---|---|---|---|"]
    for k in cases:
        lines.append(f"| {k} | {iters[k][0]} | {iters[k][1]} | {med[k]:.2f} |")
    lines += ["", "| ratio | value |", "|---|---|"] + [f"| {k} | {v:.2f} |" for k, v in ratios.items()]
    MD.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
