"""What a viscous realisation of the paper's ensemble spends its time on, and two savings: a Newton
iteration that starts from the residual its line search evaluated, and the tangent reference medium
taken from Newton's last evaluation of the accepted state (both from the same commit).

    git worktree add --detach /tmp/before <the commit before>      # the "before" row
    python -m bench.studies.viscous_cost --n 32 --increments 8 --seed 7347442707431823221 --before /tmp/before
    python -m bench.studies.viscous_cost --round packed_rows --before /tmp/before   # a later change, its own json
    python -m bench.studies.viscous_cost --report-only

The problem: one realisation of the paper's compression ensemble (``fftmre.scenes.random_ensemble
(full=True, n=n)``: 20 spheres, c = 0.2, gap 0.1 r, partial-volume voxels, Table 1's viscous matrix,
real contrast, uniaxial compression at 0.1 1/s, lateral faces stress free), its first ``increments``
increments of the 40 to F33 = 0.8, one thread, solved by this checkout and, with ``--before``, by
another; each run in its own process after a warm-up solve that loads the kernels. Per run: process
CPU time of the solve, of the viscous return map with its tangent and of the fused Q1 operator (the
kernels wrapped with ``time.process_time``), the number of stress evaluations, and how far the two
runs' histories (P33, Newton and Krylov counts per increment) are apart.

Each change measured this way is a round (``ROUNDS``): its pair of runs in its own json, its own table.
Every worker also times the stored-row kernel of the fused operator alone (``tile_flat_add`` on random
rows: 210000 points, the viscous Gauss points of a 32^3 realisation, packed symmetric and full; best of 7).

Results: bench/results/viscous_cost.json (round ``evaluations``), bench/results/viscous_cost_<round>.json;
report: bench/studies/VISCOUS_COST.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "bench" / "results" / "viscous_cost.json"
#: the changes measured, in order: round -> what the "before" and "this" rows differ by
ROUNDS = {
    "evaluations": "a Newton iteration starts from the residual its line search evaluated; the tangent reference "
                   "medium is built from Newton's last evaluation of the accepted state (15721de, dc47a56)",
    "packed_rows": "the fused operator's packed symmetric viscous rows applied by a written-out kernel "
                   "(materials/neohooke.py `_tile_packed_add`: each entry read once, nine independent sums)",
}
REPORT = ROOT / "bench" / "studies" / "VISCOUS_COST.md"
SEED = 7347442707431823221  # the fastest of the 16 paper-ensemble draws at 32^3


class _Timers:
    """Wrap module functions with CPU-time and call counters."""

    def __init__(self):
        self.t = {}
        self.calls = {}
        self._undo = []

    def wrap(self, module, name, label):
        orig = getattr(module, name, None)
        if orig is None:  # an older fftmre (the --before checkout)
            return

        def timed(*a, **k):
            t0 = time.process_time()
            try:
                return orig(*a, **k)
            finally:
                self.t[label] = self.t.get(label, 0.0) + time.process_time() - t0
                self.calls[label] = self.calls.get(label, 0) + 1

        setattr(module, name, timed)
        self._undo.append((module, name, orig))

    def restore(self):
        for module, name, orig in reversed(self._undo):
            setattr(module, name, orig)
        self._undo = []


def _problem(n, increments, seed):
    import fftmre
    from bench.studies import paper_ensemble as pe

    sc = pe.scene("compression", n)
    physics = sc.active_physics()
    rve = sc.realisation_generator()(seed=seed)
    materials = sc.solver_materials(physics, every_bin=True)
    full = sc.solver_steps(physics)[0]
    F = [list(row) for row in full.F]
    F[2][2] = 1.0 - (1.0 - full.F[2][2]) * increments / full.increments
    step = fftmre.Step(F=F, P=full.P, duration=full.duration * increments / full.increments,
                       increments=increments)
    return rve, materials, [step], sc.solve_options()


def time_row_kernel(points=210000, repeats=7):
    """Best-of-``repeats`` CPU ms of ``tile_flat_add`` over ``points`` random float32 rows, packed and full."""
    import numba
    from fftmre.materials import neohooke as nh

    T = nh.TILE
    block = nh.TILE_ROWS * T

    @numba.njit
    def drive(A, ws, sym):
        for p in range(A.shape[0]):
            nh.tile_flat_add(A, p, ws, ((p // T) % 8) * block, p % T, sym)

    out = {}
    rng = np.random.default_rng(0)
    for sym, width in ((True, 45), (False, 81)):
        A = rng.standard_normal((points, width)).astype(np.float32)
        ws = rng.standard_normal(8 * block)
        drive(A[:10], ws, sym)
        best = np.inf
        for _ in range(repeats):
            t0 = time.process_time()
            drive(A, ws, sym)
            best = min(best, time.process_time() - t0)
        out["packed" if sym else "full"] = 1e3 * best
    return out


def run_one(n, increments, seed):
    import fftmre
    import fftmre.discretization.fe as fe
    from fftmre.materials import model as model_mod
    from fftmre.materials import viscous as vb

    rve, materials, steps, options = _problem(n, increments, seed)
    timers = _Timers()
    timers.wrap(vb, "isochoric_branch", "viscous return map + tangent")
    timers.wrap(model_mod.nh, "pack_symmetric", "pack symmetric")
    timers.wrap(fe, "q1_fused_apply", "fused Q1 operator")
    evaluations = {"n": 0}
    from fftmre.solver import increment as inc_mod
    orig_eval = inc_mod.CellProblem.evaluate

    def counted(self, *a, **k):
        evaluations["n"] += 1
        return orig_eval(self, *a, **k)

    inc_mod.CellProblem.evaluate = counted
    try:
        c0, w0 = time.process_time(), time.perf_counter()
        res = fftmre.solve(rve, materials, steps, threads=1, **options)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    finally:
        inc_mod.CellProblem.evaluate = orig_eval
        timers.restore()
    return {"cpu": cpu, "wall": wall, "kernels_cpu": timers.t, "kernel_calls": timers.calls,
            "row_kernel_ms": time_row_kernel(),
            "evaluations": evaluations["n"], "fftmre": str(Path(fftmre.__file__).parents[1]),
            "P33": [float(x) for x in np.asarray(res.P)[:, 2, 2]],
            "newton": [int(x) for x in res.newton_iterations], "krylov": [int(x) for x in res.krylov_iterations]}


def _commit(root=ROOT):
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
    except Exception:
        return "unknown"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--increments", type=int, default=8)
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--round", default="evaluations", choices=list(ROUNDS),
                    help="which change the pair of runs measures (its own json and table)")
    ap.add_argument("--before", help="a checkout of fftmre to solve the same problem with (e.g. the commit "
                                     "before the change), for a second row")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print("RESULT " + json.dumps(run_one(args.n, args.increments, args.seed)))
        return
    if not args.report_only:
        runs = []
        # each run in a fresh process (its kernels loaded from the numba cache before the solve's timer);
        # --before: the same problem solved by another checkout of fftmre, e.g. the commit before this one
        variants = [(ROOT, "this")]
        if args.before:
            variants.insert(0, (Path(args.before).resolve(), "before"))
        for root, label in variants:
            # this file run as a script on the fftmre (and bench) of ``root``
            env = dict(os.environ, PYTHONPATH=str(root), NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--n", str(args.n),
                   "--increments", str(args.increments), "--seed", str(args.seed)]
            # the warm-up: the first increment of a 1-increment solve compiles or loads every kernel
            subprocess.run(cmd[:3] + ["--n", "12", "--increments", "1"], env=env, cwd=root, check=True,
                           capture_output=True)
            out = subprocess.run(cmd, env=env, cwd=root, check=True, capture_output=True, text=True).stdout
            run = json.loads(next(line[7:] for line in out.splitlines() if line.startswith("RESULT ")))
            run["label"], run["commit"] = label, _commit(root)
            runs.append(run)
            print(f"{label}: CPU {run['cpu']:.1f} s", flush=True)
        load = os.getloadavg()[0]
        data = {"n": args.n, "increments": args.increments, "seed": args.seed, "runs": runs, "commit": _commit(),
                "load_average": load, "machine": platform.processor() or platform.machine(),
                "date": time.strftime("%Y-%m-%d %H:%M:%S")}
        data["round"] = args.round
        out = _results(args.round)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(data, indent=1))
    write_report({r: json.loads(_results(r).read_text()) for r in ROUNDS if _results(r).exists()})


def _results(round_):
    return RESULTS if round_ == "evaluations" else RESULTS.with_name(f"viscous_cost_{round_}.json")


def write_report(rounds):
    """VISCOUS_COST.md from {round: its json data}, one section per round in ROUNDS order."""
    labels = ["viscous return map + tangent", "pack symmetric", "fused Q1 operator"]

    def row(r):
        k = r["kernels_cpu"]
        cells = [f"{k[lab]:.1f} ({r['kernel_calls'][lab]})" if lab in k else "-" for lab in labels]
        v = k.get(labels[0], 0.0) + k.get(labels[1], 0.0)
        rk = r.get("row_kernel_ms")
        rk = f"{rk['packed']:.1f} / {rk['full']:.1f}" if rk else "-"
        return (f"| {r['label']} ({r['commit']}) | {r['cpu']:.1f} | {r['wall']:.1f} | {r['evaluations']} | "
                + " | ".join(cells) + f" | {v:.1f} ({100 * v / r['cpu']:.0f} %) | {rk} |")

    lines = [
        "# The cost of the viscous branch in a paper-ensemble realisation",
        "",
        "Generated by bench/studies/viscous_cost.py (the module docstring gives the problem and the commands), one "
        "section per change measured. A shared 2-core machine: CPU seconds are the figures to compare; each run in "
        "its own process, kernels loaded from the cache by a warm-up solve first. The problem: one realisation of "
        "the paper's compression ensemble, its first increments of the 40 to F33 = 0.8, one thread. CPU seconds of "
        "the solve and of its kernels (calls in parentheses: the return map per viscous phase bin and evaluation, "
        "in chunks of 16384 points); `row kernel`: `tile_flat_add` alone on 210000 random rows, packed symmetric / "
        "full (CPU ms, best of 7).",
    ]
    for name, data in rounds.items():
        runs = data["runs"]
        n, inc = data["n"], data["increments"]
        this = next(r for r in runs if r["label"] == "this")
        before = next((r for r in runs if r["label"] == "before"), None)
        cmd = f"python -m bench.studies.viscous_cost --n {n} --increments {inc} --seed {data['seed']}"
        if name != "evaluations":
            cmd += f" --round {name}"
        if before is not None:
            cmd += f" --before <checkout of {before['commit']}>"
        lines += [
            "",
            f"## {ROUNDS[name]}",
            "",
            f"`{cmd}` -> bench/results/{_results(name).name}; {data['date']}, load average "
            f"{data['load_average']:.1f}; {n}^3, seed {data['seed']}, the first {inc} increments.",
            "",
            "| run | solve CPU (s) | wall (s) | stress evaluations | " + " | ".join(labels)
            + " | viscous share | row kernel (ms) |",
            "|---|---|---|---|" + "---|" * len(labels) + "---|---|",
        ]
        lines += [row(r) for r in runs]
        if before is None:
            continue
        dP = max(abs(a - b) / max(abs(b), 1e-300) for a, b in zip(this["P33"][1:], before["P33"][1:]))
        same = this["P33"] == before["P33"] and this["newton"] == before["newton"] \
            and this["krylov"] == before["krylov"]
        counts = (f"Newton {sum(before['newton'])} -> {sum(this['newton'])}, Krylov {sum(before['krylov'])} -> "
                  f"{sum(this['krylov'])}")
        cpu = (f"the solve {before['cpu']:.1f} -> {this['cpu']:.1f} s CPU "
               f"(**{100 * (1 - this['cpu'] / before['cpu']):.0f} % less**)")
        if name == "evaluations":
            lines += [
                "",
                f"- {before['evaluations']} -> {this['evaluations']} stress evaluations: a Newton iteration starts "
                "from the residual of the trial its line search took (it evaluated the same state twice), and the "
                "tangent reference medium (the default with rigid particles) is built from Newton's last evaluation "
                f"of the accepted state instead of a new one; {cpu}; {counts}; P33 per increment within {dP:.1e} "
                "relative (the reference tangent now has the increment's own Fv_old, not the accepted one advanced "
                "by a further step of the last dt; without a viscous branch or rigid particles the histories are "
                "the same to the bit).",
                "",
                "Measured and not kept: computing the viscous tangent only when the operator first needs it (the "
                "return map split into its local Newton iteration and its tangent, recomputed from the converged "
                "Fv, the same numbers to the bit). Before the evaluations above were removed it saved a fifth of "
                "the viscous kernels (6 % of this solve); after, every evaluation but the accepted state's is "
                "linearized and that state's tangent builds the reference medium, so it computed the tangent at "
                "352 of 368 chunks and cost 13 % more in the viscous kernels than computing both together (the "
                "recomputed state and Jacobian): 133.5 s against 125.8 s CPU on this problem (commit 15721de, "
                "bench/results/viscous_cost_lazy.json).",
            ]
        else:
            fo = (before["kernels_cpu"].get(labels[2], 0.0), this["kernels_cpu"].get(labels[2], 0.0))
            rk = (before.get("row_kernel_ms"), this.get("row_kernel_ms"))
            kern = (f"the packed row kernel {rk[0]['packed']:.1f} -> {rk[1]['packed']:.1f} ms, the full one "
                    f"{rk[0]['full']:.1f} -> {rk[1]['full']:.1f} ms; " if rk[0] and rk[1] else "")
            lines += [
                "",
                f"- {kern}the fused operator {fo[0]:.1f} -> {fo[1]:.1f} s CPU over the solve; {cpu}; {counts}; "
                + ("P33, Newton and Krylov counts of every increment **the same to the bit** (the same products "
                   "summed in the same order)." if same else f"P33 per increment within {dP:.1e} relative."),
            ]
            lines += [
                "- The same written-out full-row kernel applies the stored tangents of laws without a matrix-free "
                "one (Saint-Venant-Kirchhoff, compressible neo-Hookean; `tile_stored_add`, now on flat (n, 81) "
                "views): 22.8 -> 16.6 ms on 262144 random float64 rows, bit-identical; on the GooseFFT problem "
                "(bench/goose.py, 32^3, F12 = 1, one thread) <P>_12 the same to the bit, fe 6.2 -> 6.1 s and "
                "fourier 2.08 -> 1.98 s CPU (its stored tangent is a small part there).",
                "- Measured and not taken: letting the compiler contract the products into FMAs (`fastmath="
                "{\"contract\"}`) brings the packed kernel to 10.5 ms and the full one to 13.5, but changes the "
                "operator at round-off, so the solves would no longer repeat the earlier realisations bit for bit; "
                "and starting the return map's local Newton from the previous evaluation's Fv instead of the "
                "linearized predictor (16^3 realisation, its 84 return-map calls, 423808 points): from the "
                "predictor 78 % of the points converge after one step and the polishing one, 21 % need no step "
                "at all (dt = 0), and the warm start moves 20 % from two iterations to one but needs a second "
                "residual to choose its start: 7.2 -> 7.7 us a point, slower, so the return map is its "
                "linearization and tangent (the 9 x 9 solves and the chain rule), not its iterations.",
            ]
    REPORT.write_text("\n".join(lines) + "\n")
    print(f"wrote {REPORT}")


if __name__ == "__main__":
    main()
