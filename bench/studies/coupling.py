"""Monolithic versus staggered magneto-mechanical Newton on the magnetostriction case (issue #3).

SC lattice 20 %, stress-free RVE, Eulerian b ramped to 15 mT along e3, particle shear modulus
capped at 100 x the matrix's (the magnetic contrast, chi = 30, is the paper's). Per increment:
Newton and Krylov iterations and wall time of each scheme, and the final stretch (they must agree).

    python -m bench.studies.coupling [--n 8] [--increments 3] [--quick]
"""
import argparse
import json
import time
from pathlib import Path

import fftmre
from fftmre import Step

OUT = Path(__file__).parent.parent / "results" / "coupling.json"
MD = Path(__file__).parent / "COUPLING.md"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--increments", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="n = 8, 2 increments")
    a = ap.parse_args(argv)
    n, inc = (8, 2) if a.quick else (a.n, a.increments)
    matrix, particle = fftmre.paper_materials()
    mats = [matrix.with_(mu_v=0.0), particle.with_(mu=100 * matrix.mu)]
    rve = fftmre.lattice("sc", 0.2, n)
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]],
                b=[0, 0, 15e-3], duration=1.0, increments=inc)
    fftmre.solve(fftmre.lattice("sc", 0.2, 6), mats, [Step(**{**step.__dict__, "increments": 1})])  # compile
    rows = {}
    for scheme in ("monolithic", "staggered"):
        t = time.perf_counter()
        r = fftmre.solve(rve, mats, [step], coupling=scheme, max_newton=80)
        rows[scheme] = {"newton": r.newton_iterations[1:].tolist(), "krylov": r.krylov_iterations[1:].tolist(),
                        "wall_time": r.wall_time[1:].tolist(), "total_s": time.perf_counter() - t,
                        "F33": float(r.F[-1, 2, 2])}
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps({"n": n, "increments": inc, "rows": rows}, indent=2))
    lines = ["# Monolithic versus staggered coupling\n",
             f"`python -m bench.studies.coupling{' --quick' if a.quick else ''}`: SC 20 %, {n}^3 voxels, stress-free, "
             f"b = 15 mT along e3 in {inc} increments, particle modulus capped at 100 x the matrix's, `fe`. "
             "One run on a shared 2-core machine.\n",
             "| scheme | Newton per increment | Krylov per increment | time per increment (s) | final F33 |",
             "|---|---|---|---|---|"]
    for k, v in rows.items():
        lines.append(f"| {k} | {v['newton']} | {v['krylov']} | {[round(x, 2) for x in v['wall_time']]} | "
                     f"{v['F33']:.8f} |")
    MD.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
