"""A reference set of solves whose histories a refactoring must leave bit-identical.

    python -m bench.studies.behaviour_check > before.json      # on the old code
    python -m bench.studies.behaviour_check > after.json       # on the new code
    python -m bench.studies.behaviour_check --compare before.json after.json

Four solves, each small enough for one thread (5 s of CPU in all with numba's cache warm, about
95 s when it compiles; each record holds its own CPU and wall time):

- ``laminate``: two incompressible neo-Hookean layers at contrast 8e7 compressed normal to the
  layers (4 x 4 x 8, F33 = 0.9, one increment; tests/test_roundoff_floor.py has its closed form);
- ``sc_8e7``: SC 20 % at the real contrast (8e7), 12^3, uniaxial compression to F33 = 0.95 in two
  increments, the solver's defaults (the particles are exact rigid bodies);
- ``magnetostriction``: stress-free SC 20 % (8^3, contrast 1e2, viscous matrix) under a ramp of the
  Eulerian field b3 to 15 mT in two increments;
- ``viscous_relaxation``: SC 20 % (8^3, contrast 1e3, viscous matrix) compressed to F33 = 0.9 at
  1/s in two increments, then held for 0.3 s in two more (the Maxwell branch relaxes).

Per solve the JSON holds every Newton iteration's residual norms (equilibrium, |J - 1|, average
rows, merit, in the order the solver computed them), the Newton and Krylov counts per increment,
and the final F, P with full precision (JSON floats are the shortest repr that round-trips); the
final local pressure field is reduced to its sum and maximum. ``--compare`` says which entries of
two such files differ, and by how much.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np

import fftmre
from bench import cases
from fftmre import Step
from fftmre.solver import increment

X = "x"


def _laminate():
    matrix, particle = fftmre.paper_materials()
    mats = [matrix.with_(mu_v=0.0), particle.with_(chi=0.0, mu0_ms=0.0)]
    phase = np.zeros((4, 4, 8), np.int8)
    phase[:, :, 3:5] = 1
    step = Step(F=[[X, X, X], [0, X, X], [0, 0, 0.9]], P=[[0, 0, 0], [X, 0, 0], [X, X, X]], increments=1)
    return phase, mats, [step], dict(tol=1e-8, max_cutbacks=0, pressure_filter=False, threads=1)


def _sc_8e7():
    rve = fftmre.lattice("sc", 0.2, 12)
    return rve, cases._materials(8e7, viscous=False), [cases._uniaxial(0.95, 1.0, 2)], dict(threads=1)


def _magnetostriction():
    rve = fftmre.lattice("sc", 0.2, 8)
    opts = dict(tol=1e-6, max_newton=12, max_krylov=1000, max_cutbacks=1, threads=1)
    return rve, cases._materials(1e2, viscous=True), [cases._stress_free(0.15, 2, 15e-3)], opts


def _viscous_relaxation():
    rve = fftmre.lattice("sc", 0.2, 8)
    load = cases._uniaxial(0.9, 0.1, 2)
    hold = cases._uniaxial(0.9, 0.3, 2)
    opts = dict(tol=1e-6, max_newton=12, max_krylov=1000, max_cutbacks=1, threads=1)
    return rve, cases._materials(1e3, viscous=True), [load, hold], opts


SOLVES = {"laminate": _laminate, "sc_8e7": _sc_8e7, "magnetostriction": _magnetostriction,
          "viscous_relaxation": _viscous_relaxation}


def run(name):
    """The histories of one reference solve (a JSON-able dict)."""
    rve, mats, steps, opts = SOLVES[name]()
    norms = []
    original = increment.CellProblem.norms

    def recording(self, R, MR):
        out = original(self, R, MR)
        norms.append([float(v) for v in out])
        return out

    increment.CellProblem.norms = recording
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        res = fftmre.solve(rve, mats, steps, fields=True, **opts)
    finally:
        increment.CellProblem.norms = original
    p = np.asarray(res.fields["pressure"])
    return {"newton": [int(v) for v in res.newton_iterations], "krylov": [int(v) for v in res.krylov_iterations],
            "cutbacks": [int(v) for v in res.cutbacks], "residual": [float(v) for v in res.residual],
            "norms": norms, "F": np.asarray(res.F[-1]).tolist(), "P": np.asarray(res.P[-1]).tolist(),
            "pressure_sum": float(p.sum()), "pressure_max": float(np.abs(p).max()),
            "converged": bool(res.converged), "wall_s": time.perf_counter() - wall,
            "cpu_s": time.process_time() - cpu}


def compare(a, b):
    """Lines naming every entry of two behaviour files that differs (timings left out)."""
    lines = []
    for name in sorted(set(a) | set(b)):
        ra, rb = a.get(name), b.get(name)
        if ra is None or rb is None:
            lines.append(f"{name}: only in one file")
            continue
        for key in sorted(set(ra) | set(rb)):
            if key in ("wall_s", "cpu_s") or ra.get(key) == rb.get(key):
                continue
            try:
                d = float(np.max(np.abs(np.asarray(ra[key], float) - np.asarray(rb[key], float))))
                what = " (a local field, not a history)" if key.startswith("pressure") else ""
                lines.append(f"{name}.{key}: differs{what}, max abs difference {d:.3e}")
            except (ValueError, TypeError):
                lines.append(f"{name}.{key}: differs (shape)")
    return lines


def main(argv):
    if argv[:1] == ["--compare"]:
        with open(argv[1]) as fa, open(argv[2]) as fb:
            lines = compare(json.load(fa), json.load(fb))
        print("\n".join(lines) if lines else "bit-identical (timings aside)")
        return 1 if lines else 0
    names = argv or list(SOLVES)
    json.dump({n: run(n) for n in names}, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
