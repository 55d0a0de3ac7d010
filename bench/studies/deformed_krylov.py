"""Krylov iterations of the 20 % uniaxial compression of an SC lattice versus contrast and preconditioner.

SC lattice at 20 % particles, 20 % compression in 4 increments, lateral faces stress-free, 'fe',
mixed Q1-P0 with MINRES, default penalty 50 (issue #2 item 8). Compares the pressure block of the
preconditioner ("spectral": the FFT inverse of the reference Schur complement, the old default;
"diagonal": the local augmented-Lagrangian scaling, the new default) and optionally the tangent
reference medium. Every case runs in its own subprocess with a wall-time cap; a case that hits
the cap is reported with the increments it finished.

    python -m bench.studies.deformed_krylov [--n 12] [--contrasts 1e1 1e3 1e5 8e7] [--cap 300] [--jobs 2]
    python -m bench.studies.deformed_krylov --report-only
    python -m bench.studies.deformed_krylov --diagnose   # dense block tests at 8^3
    python -m bench.studies.deformed_krylov --amg        # an AMG displacement block (needs pyamg)

Writes bench/results/deformed_krylov.json (merged by (n, contrast, variant)) and bench/studies/DEFORMED_KRYLOV.md.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "deformed_krylov.json")
REPORT = os.path.join(HERE, "DEFORMED_KRYLOV.md")
VARIANTS = {
    "spectral": dict(pressure_block="spectral"),
    "diagonal": dict(pressure_block="diagonal"),
    "diagonal+tangent": dict(pressure_block="diagonal", reference_medium="tangent"),
}


NOTES = """
- **Where the iterations go.** With the exact inverse of the displacement block (and the diagonal
  pressure block) MINRES needs 9-11 iterations at 0, 10 and 20 % compression alike; with the exact
  pressure Schur complement but the FFT displacement block it still needs 45 / 202 / 464. The
  growth with deformation is the reference medium of the displacement block: at F = I the
  eigenvalues of K0^-1 A_uu sit in two clusters (1 and the contrast), at 20 % the matrix part spreads
  over 0.13 ... ~10 (10 % of them below 0.49). A homogeneous reference cannot represent the deformed
  matrix, whose augmented-Lagrangian term gamma (cof F : grad du)^2 (gamma = 50 mu) points in a
  different direction in every voxel of the closing gaps (cof F up to ~6 away from I at 20 %).
- **Rejected.** The pressure geometric stiffness -p dcof: removing it changes nothing (869 vs 903
  iterations at 20 %, 8^3). A reference medium rebuilt from the matrix-averaged tangent (anisotropic
  C0 and gamma <cof (x) cof>, exact for a homogeneously deformed cell: 5 iterations against 59, see
  tests/test_preconditioner.py) is worse on the lattice (707 vs 485 at 20 %): the average is
  dominated by the bulk and mismatches the gaps further; `reference_medium="tangent"` is kept as an
  option, off. Scaling mu0 or gamma0 of the reference (x0.5, x2; gamma0 10 ... 100): at best -10 %.
  Penalty 10-20 instead of 50: -10 ... -20 % deformed, +25 ... +70 % at F = I. A per-voxel gamma
  scaled by 3/|cof|^2: no gain. Additive nodal block Jacobi (K0^-1 + w D^-1): -35 ... -48 % at 20 %
  but +110 % at F = I, and restricted to the deformed voxels it is worse than without; multiplicative
  Jacobi-FFT-Jacobi: worse.
- **Rejected: an algebraic multigrid displacement block** (`--amg`, section above; pyamg smoothed
  aggregation on the probed A_uu). On A_uu alone it is what the FFT reference is not: 21 CG
  iterations at 10 and 20 % where the reference needs 256 and 428. Inside the saddle point it is
  not enough: 204 / 205 MINRES iterations (four V-cycles 109 / 110) where the exact block needs 27 / 29
  and the FFT block 467 / 1051, at 3.9x the FFT block's time per iteration at 24^3 in the same run
  (140 vs 36 ms, loaded machine), plus 2.4 s of probing and set-up per tangent. In FFT-iteration
  equivalents: 296 x 3.9 = 1150 against 409 at the 24^3 5 % state (a loss), 205 x 3.9 = 800 against
  1051 at the 12^3 20 % state (a quarter saved before the set-up): no order of magnitude anywhere,
  for a new dependency and a matrix of 81 non-zeros per row (0.8 GB at 64^3). With the exact block
  MINRES would need ~30: what both miss is the augmented term gamma (cof F : grad du)^2 of the
  squeezed gaps, which the V-cycle's point smoother does not resolve either.
- **Kept: the diagonal pressure block** (`pressure_block="diagonal"`, default). The reference Schur
  complement S0(k) = B K0^-1 B^H is flat at 1/(gamma0 + 4/3 mu0) except near the Q1-P0 spurious
  pressure modes (B(k) ~ 0), which the spectral block weights up to 100x (the 1e-2 floor). Those modes
  are null at F = I but couple weakly once cof F != I, and the 100x weight turns them into a cluster
  of tiny eigenvalues: raising the floor monotonically helps (20 %, 8^3: floor 1e-5 / 1e-3 / 1e-2 /
  0.1 / 0.3 / 1 -> 9434 / 5391 / 4780 / 4108 / 3588 / 3135 Krylov for the last increment), and floor 1
  is the diagonal augmented-Lagrangian Schur approximation S^-1 ~ (gamma + 4/3 mu) per voxel, which is
  also two FFTs cheaper per iteration. It is as good or better at F = I (mixed MINRES, 12^3, rtol
  1e-8: 73 / 215 / 164 / 80 -> 63 / 167 / 133 / 80 for contrast 1e1 / 1e3 / 1e6 / 8e7) and halves
  the deformed counts (table above).
- **Result.** 12^3: contrast 1e1 1777 -> 803 Krylov, 1e3 28453 -> 15079 (84 -> 63 s), 1e5 and 8e7
  now finish (44907 Krylov / 154 s and 60334 / 942 s). With the spectral block 1e5 failed
  (increment 4 did not converge after 6 cut-backs, ~20 min) and 8e7 had not finished in 25 minutes
  before (here: capped at 270 s after 2 increments). Wall times depend on how many runs shared the
  2 cores (the 1e3 diagonal+tangent run ran alone: 19 s). 16^3, contrast 1e3: 18874 Krylov / 216 s; the
  spectral block had used 23449 for the first three increments when the 900 s cap stopped it.
  Same P33 to the digits shown.
- **What remains.** Even with the diagonal block, Krylov counts grow with deformation and contrast
  on this load (12^3: 803 / 15079 / 44907 / 60334 Krylov at contrast 1e1 / 1e3 / 1e5 / 8e7; the last
  increment dominates), far from log(contrast).
  The fix has to precondition the deformed displacement block locally: e.g. a multilevel or
  domain-decomposition correction on the gap voxels, or an inner solve of A_uu (the exact block
  gives ~10 outer iterations), or a discretization whose constraint row does not rotate with F.
"""


def run_case(n, contrast, variant):
    """One solve; prints a JSON line per finished increment (so that a capped run keeps them)."""
    import warnings

    import fftmre
    from bench.core import materials_for, uniaxial_steps
    warnings.simplefilter("ignore")
    rve = fftmre.lattice("sc", 0.2, n)
    t0 = time.perf_counter()

    def on_inc(res, k):
        print(json.dumps({"k": k, "newton": int(res.newton_iterations[-1]), "krylov": int(res.krylov_iterations[-1]),
                          "wall": time.perf_counter() - t0, "P33": float(res.P[-1][2, 2])}), flush=True)

    try:
        fftmre.solve(rve, materials_for(contrast), uniaxial_steps(0.2, 4), threads=1, planner="estimate",
                     on_increment=on_inc, **VARIANTS[variant])
    except fftmre.ConvergenceError as e:
        print(json.dumps({"error": str(e)[:200]}), flush=True)


def diagnose(n=8, contrast=1e3):
    """Linear MINRES counts at converged deformed states of the same load, and where they come from.

    Solves the 20 % compression at (n, contrast) with the increment loop of bench.core, and at
    F = I, 10 % and 20 % counts MINRES iterations (rtol 1e-6, rhs: the response to a 1 % jump of F33)
    with the spectral and the diagonal pressure block and the tangent reference; with dense
    matrices (small n only) also with the exact inverse of the displacement block (A_uu) or of the
    pressure Schur complement in place of the reference ones, and percentiles of the eigenvalues of
    the reference-preconditioned displacement block K0^-1 A_uu. Returns a list of rows.
    """
    import warnings

    import numpy as np

    import fftmre
    from bench.core import UNIAXIAL_F_GIVEN, build_problem, materials_for
    from fftmre.solver.increment import NewtonOptions, newton_solve
    from fftmre.solver.krylov import minres
    warnings.simplefilter("ignore")
    rve = fftmre.lattice("sc", 0.2, n)
    free = ~np.array(UNIAXIAL_F_GIVEN)
    pb, _ = build_problem(rve, materials_for(contrast), planner="estimate")
    pb.set_control(free, np.zeros((3, 3)))
    pre = pb.precond
    pre.pressure_block = "spectral"  # the states are solved with the old default
    opts = NewtonOptions(max_krylov=20000, max_newton=40)
    rows = []

    def dense(op):
        A = np.empty((pb.size, pb.size))
        e = np.zeros(pb.size)
        for i in range(pb.size):
            e[i] = 1.0
            A[:, i] = op(e)
            e[i] = 0.0
        return A

    for k in range(5):
        if k:
            F_t = np.eye(3)
            F_t[2, 2] = 1.0 - 0.05 * k
            newton_solve(pb, np.where(~free, F_t, pb.Fbar), opts)
        if k not in (0, 2, 4):
            continue
        pb.evaluate(pb.u, pb.p, pb.Fbar)
        jump = np.zeros((3, 3))
        jump[2, 2] = -0.01
        b = -pb.apply(np.zeros(pb.size), dFbar_given=jump)
        row = {"strain": 0.05 * k}

        def count(M):
            return minres(pb.apply, b, M, rtol=1e-6, maxiter=20000)[1].iterations

        for block in ("spectral", "diagonal"):
            pre.pressure_block = block
            row[block] = count(pb.apply_preconditioner)
        if n <= 8:
            A = dense(pb.apply)
            Mm = dense(pb.apply_preconditioner)  # diagonal pressure block
            nu, nv = 3 * pb.nv, pb.nv
            iu = np.r_[0:nu, nu + nv:pb.size]
            ip = np.arange(nu, nu + nv)
            K = A[np.ix_(iu, iu)]
            Kp = np.linalg.pinv(K, rcond=1e-13, hermitian=True)
            Bm = A[np.ix_(ip, iu)]
            Sp = np.linalg.pinv(Bm @ Kp @ Bm.T, rcond=1e-12, hermitian=True)

            def with_blocks(Mu, Mp):
                MM = np.zeros_like(A)
                MM[np.ix_(iu, iu)] = Mu
                MM[np.ix_(ip, ip)] = Mp
                return lambda r: MM @ r

            Mu, Mp = Mm[np.ix_(iu, iu)], Mm[np.ix_(ip, ip)]
            row["exact_u"] = count(with_blocks(Kp, Mp))
            row["exact_S"] = count(with_blocks(Mu, Sp))
            ev = np.linalg.eigvals(Mu @ K).real
            ev = np.sort(ev[ev > 1e-10 * ev.max()])
            row["eig_K0invK"] = [float(np.percentile(ev, q)) for q in (0, 1, 10, 50)] + [float(ev.max())]
        pre.pressure_block = "diagonal"
        pre.update_reference(pb)
        pb.set_control(free, np.zeros((3, 3)))
        row["diagonal+tangent"] = count(pb.apply_preconditioner)
        pre.__init__(pb.disc, 1.0, pb.model.ref_modulus * pb.model.incompressible_mask, lam0=-2.0 / 3.0,
                     gamma0=pb.model.penalty, pressure_block="spectral")  # back to the isotropic reference
        pb.set_control(free, np.zeros((3, 3)))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def probe_block(apply, size, nu, shape):
    """The displacement block A_uu of ``apply`` as a sparse matrix (node-major: row 3 node + c), by
    coloured probing: Q1 couples a node to its 27 neighbours only, so nodes of one colour (index mod
    p, p >= 3 dividing the axis) never share a row; 27-64 colours x 3 components of operator calls."""
    import numpy as np
    import scipy.sparse as sp
    N = nu // 3
    per = [next(q for q in range(3, s + 1) if s % q == 0) for s in shape]
    idx = np.indices(shape).reshape(3, -1)
    rows, cols, vals = [], [], []
    x = np.zeros(size)
    for col in np.ndindex(*per):
        near = []
        for ax in range(3):  # the node of this colour within +-1 of every row node, per axis
            t = np.full(N, -1)
            for o in (-1, 0, 1):
                m = (idx[ax] + o) % shape[ax]
                t = np.where((m % per[ax] == col[ax]) & (t < 0), m, t)
            near.append(t)
        ok = np.all([t >= 0 for t in near], axis=0)
        cnode = np.ravel_multi_index([np.where(ok, t, 0) for t in near], shape)
        sel = np.all([idx[ax] % per[ax] == col[ax] for ax in range(3)], axis=0)
        for c in range(3):
            x[:] = 0.0
            x[c * N:(c + 1) * N][sel] = 1.0
            y = apply(x)[:nu].reshape(3, N)
            for rc in range(3):
                rows.append(3 * np.flatnonzero(ok) + rc)
                cols.append(3 * cnode[ok] + c)
                vals.append(y[rc][ok])
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(nu, nu))
    A.eliminate_zeros()
    return A


def _rigid_modes(shape):
    import numpy as np
    X = np.indices(shape).reshape(3, -1).T.astype(float)
    X -= X.mean(axis=0)
    B = np.zeros((3 * len(X), 6))
    for c in range(3):
        B[c::3, c] = 1.0
    B[0::3, 3], B[1::3, 3] = -X[:, 1], X[:, 0]
    B[1::3, 4], B[2::3, 4] = -X[:, 2], X[:, 1]
    B[0::3, 5], B[2::3, 5] = X[:, 2], -X[:, 0]
    return B


def amg_diagnose(n=12, contrast=1e3, strains=(0.1, 0.2), timing_n=24):
    """An algebraic multigrid displacement block (pyamg smoothed aggregation on the probed A_uu,
    rigid-body near-null space, symmetric block Gauss-Seidel) against the FFT reference and the
    exact block (sparse LU), at the converged 10 / 20 % states of the 20 % compression, pressure
    filter on: CG on A_uu alone, and MINRES on the saddle point (the response to a 1 % jump of F33,
    rtol 1e-6 in each preconditioner's own norm). Then the time per MINRES iteration of both blocks
    at ``timing_n``^3 (5 % state). Needs pyamg (not an fftmre dependency)."""
    import warnings

    import numpy as np
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla
    try:
        import pyamg
    except ImportError:
        raise SystemExit("--amg needs pyamg (pip install pyamg); fftmre itself does not use it") from None
    from bench.core import UNIAXIAL_F_GIVEN, build_problem, materials_for
    import fftmre
    from fftmre.solver.increment import NewtonOptions, newton_solve
    from fftmre.solver.krylov import cg, minres
    warnings.simplefilter("ignore")
    free = ~np.array(UNIAXIAL_F_GIVEN)

    def setup(nn):
        pb, _ = build_problem(fftmre.lattice("sc", 0.2, nn), materials_for(contrast), planner="estimate", threads=1)
        pb.set_control(free, np.zeros((3, 3)))
        return pb

    def blocks(pb):
        N = pb.nv
        shape = pb.grid.shape
        A = probe_block(pb.apply, pb.size, 3 * N, shape)
        ml = pyamg.smoothed_aggregation_solver(
            sp.bsr_matrix(A, blocksize=(3, 3)), B=_rigid_modes(shape), symmetry="hermitian",
            strength=("symmetric", {"theta": 0.0}), smooth="jacobi",
            presmoother=("block_gauss_seidel", {"sweep": "symmetric", "iterations": 2}),
            postsmoother=("block_gauss_seidel", {"sweep": "symmetric", "iterations": 2}),
            max_coarse=100, coarse_solver="pinv")
        V = ml.aspreconditioner(cycle="V")

        def cycles(k):
            def f(r):
                x = V.matvec(r)
                for _ in range(k - 1):
                    x = x + V.matvec(r - A @ x)
                return x
            return f

        def with_u(fu):  # node-major block inside the (component-major) block preconditioner
            def M(r, out=None):
                z = pb._block_preconditioner(r, out)
                z[:3 * N] = fu(r[:3 * N].reshape(3, N).T.ravel()).reshape(N, 3).T.ravel()
                return z
            return M
        return A, with_u, cycles

    def jump_rhs(pb):
        pb.evaluate(pb.u, pb.p, pb.Fbar)
        jump = np.zeros((3, 3))
        jump[2, 2] = -0.01
        return -pb.apply(np.zeros(pb.size), dFbar_given=jump)

    rows = []
    pb = setup(n)
    N, shape = pb.nv, pb.grid.shape
    opts = NewtonOptions(max_krylov=20000, max_newton=40)
    for k in range(1, 5):
        F_t = np.eye(3)
        F_t[2, 2] = 1.0 - 0.05 * k
        newton_solve(pb, np.where(~free, F_t, pb.Fbar), opts)
        if not any(abs(0.05 * k - s) < 1e-9 for s in strains):
            continue
        b = jump_rhs(pb)
        A, with_u, cycles = blocks(pb)
        row = {"strain": 0.05 * k}
        # CG on A_uu alone (zero-mean random right-hand side)
        bu = A @ np.random.default_rng(0).standard_normal(3 * N)
        bu -= np.tile(bu.reshape(N, 3).mean(axis=0), N)

        def fft_u(r):
            z = np.empty((3,) + shape)
            pb.precond.apply_u(r.reshape(N, 3).T.reshape((3,) + shape).copy(), z)
            return z.reshape(3, N).T.ravel()
        row["cg_fft"] = cg(lambda v: A @ v, bu, fft_u, rtol=1e-6, maxiter=5000)[1].iterations
        row["cg_amg"] = cg(lambda v: A @ v, bu, cycles(1), rtol=1e-6, maxiter=5000)[1].iterations
        lu = sla.splu((A + 1e-8 * abs(A).max() * sp.eye(3 * N)).tocsc())

        def exact(r):
            return lu.solve(r - np.tile(r.reshape(N, 3).mean(axis=0), N))
        for key, M in (("fft", pb.apply_preconditioner), ("amg_v1", with_u(cycles(1))),
                       ("amg_v4", with_u(cycles(4))), ("exact", with_u(exact))):
            row["minres_" + key] = minres(pb.apply, b, M, rtol=1e-6, maxiter=20000)[1].iterations
        rows.append(row)
        print(json.dumps(row), flush=True)
    pb = setup(timing_n)
    F_t = np.eye(3)
    F_t[2, 2] = 0.95
    newton_solve(pb, np.where(~free, F_t, pb.Fbar), opts)
    b = jump_rhs(pb)
    t0 = time.perf_counter()
    A, with_u, cycles = blocks(pb)
    t_setup = time.perf_counter() - t0
    timing = {"n": timing_n, "setup_s": t_setup, "nnz": int(A.nnz)}
    for key, M in (("fft", pb.apply_preconditioner), ("amg_v1", with_u(cycles(1)))):
        t0 = time.perf_counter()
        info = minres(pb.apply, b, M, rtol=1e-6, maxiter=20000)[1]
        timing[key + "_ms_per_it"] = 1e3 * (time.perf_counter() - t0) / max(info.iterations, 1)
        timing[key + "_its"] = info.iterations
    print(json.dumps(timing), flush=True)
    return {"n": n, "contrast": contrast, "rows": rows, "timing": timing}


def launch(n, contrast, variant, cap):
    env = dict(os.environ, NUMBA_NUM_THREADS="1", FFTMRE_FFT_PLANNER="estimate")
    cmd = ["nice", sys.executable, "-m", "bench.studies.deformed_krylov", "--case", str(n), repr(contrast), variant]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
                            cwd=os.path.dirname(os.path.dirname(HERE))), time.perf_counter()


def collect(proc, t_start, cap):
    try:
        out, _ = proc.communicate(timeout=max(1.0, cap - (time.perf_counter() - t_start)))
        capped = False
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        capped = True
    incs, error = [], None
    for line in out.splitlines():
        try:
            d = json.loads(line)
        except ValueError:
            continue
        if "error" in d:
            error = d["error"]
        else:
            incs.append(d)
    return {"increments": incs, "capped": capped, "error": error, "cap": cap,
            "elapsed": time.perf_counter() - t_start,
            "finished": len(incs) == 4 and not capped and error is None}


def load():
    if os.path.exists(RESULTS):
        with open(RESULTS) as f:
            return json.load(f)
    return {"cases": {}}


def report(data):
    cases = data["cases"]
    lines = ["# Deformed Krylov counts: 20 % uniaxial compression of an SC lattice", "",
             "SC 20 %, 4 increments to F33 = 0.8, lateral faces stress-free, `fe`, mixed Q1-P0 + MINRES, "
             "penalty 50, one thread on the shared 2-core machine (wall times are indicative only). "
             "`spectral`: the old pressure block (FFT inverse of the reference Schur complement, scaled "
             "per voxel); `diagonal`: the local augmented-Lagrangian scaling (gamma + 4/3 mu) per voxel, "
             "the new default; `+tangent`: reference medium rebuilt from the softest phase's averaged "
             "tangent at the start of every increment. Krylov per increment in brackets; "
             "'>' marks a run stopped at the wall-time cap after the increments shown.", "",
             "Generated by `python -m bench.studies.deformed_krylov`; raw data in `bench/results/deformed_krylov.json`.", "",
             "| n | contrast | variant | Newton | Krylov (per increment) | wall (s) | P33 (Pa) |",
             "|---|---|---|---|---|---|---|"]
    for key in sorted(cases, key=lambda k: (cases[k]["n"], cases[k]["contrast"], cases[k]["variant"])):
        c = cases[key]
        incs = c["increments"]
        nw = sum(i["newton"] for i in incs)
        kr = sum(i["krylov"] for i in incs)
        wall = incs[-1]["wall"] if c["finished"] else c["cap"] if c["capped"] else c.get("elapsed", c["cap"])
        mark = "" if c["finished"] else ">"
        per = ", ".join(str(i["krylov"]) for i in incs)
        status = "" if c["finished"] else (f" (error: {c['error'][:110]})" if c["error"] else f" (capped at {c['cap']:.0f} s, {len(incs)}/4)")
        p33 = f"{incs[-1]['P33']:.4g}" if c["finished"] else "-"
        lines.append(f"| {c['n']} | {c['contrast']:.0e} | {c['variant']} | {mark}{nw} | {mark}{kr} ({per}){status} | "
                     f"{mark}{wall:.0f} | {p33} |")
    diag = data.get("diagnosis")
    if diag:
        lines += ["", f"## Linear solves at converged deformed states ({diag['n']}^3, contrast {diag['contrast']:.0e})", "",
                  "`python -m bench.studies.deformed_krylov --diagnose`. MINRES iterations to rtol 1e-6 for the response to "
                  "a 1 % jump of F33 at the converged 0 / 10 / 20 % states. `exact u`: the displacement block of "
                  "the preconditioner replaced by the exact inverse of A_uu (dense), pressure block diagonal; "
                  "`exact S`: the pressure block replaced by the exact inverse Schur complement, displacement "
                  "block the FFT reference. Last column: eigenvalues of K0^-1 A_uu (min, 1 %, 10 %, median, max).", "",
                  "| strain | spectral | diagonal | diagonal + tangent reference | exact u | exact S | eig K0^-1 A_uu |",
                  "|---|---|---|---|---|---|---|"]
        for r in diag["rows"]:
            ev = ", ".join(f"{v:.3g}" for v in r.get("eig_K0invK", []))
            lines.append(f"| {r['strain']:.2f} | {r['spectral']} | {r['diagonal']} | {r['diagonal+tangent']} | "
                         f"{r.get('exact_u', '-')} | {r.get('exact_S', '-')} | {ev} |")
    amg = data.get("amg")
    if amg:
        t = amg["timing"]
        lines += ["", f"## An algebraic multigrid displacement block ({amg['n']}^3, contrast {amg['contrast']:.0e})", "",
                  "`python -m bench.studies.deformed_krylov --amg` (needs pyamg, which fftmre does not use). A_uu probed from "
                  "the operator (27 colours x 3 components), pyamg smoothed aggregation with the rigid-body "
                  "near-null space and symmetric block Gauss-Seidel (2 sweeps), pressure filter on. CG: on A_uu "
                  "alone, random zero-mean right-hand side; MINRES: the saddle point, response to a 1 % jump of "
                  "F33, displacement block = the FFT reference, one V-cycle, four V-cycles, or the exact block "
                  "(sparse LU). rtol 1e-6 in each preconditioner's own norm.", "",
                  "| strain | CG, FFT reference | CG, AMG | MINRES, FFT | MINRES, AMG V | MINRES, AMG 4 V | "
                  "MINRES, exact block |", "|---|---|---|---|---|---|---|"]
        for r in amg["rows"]:
            lines.append(f"| {r['strain']:.2f} | {r['cg_fft']} | {r['cg_amg']} | {r['minres_fft']} | "
                         f"{r['minres_amg_v1']} | {r['minres_amg_v4']} | {r['minres_exact']} |")
        lines += ["", f"Cost at {t['n']}^3 (5 % state, one thread): {t['fft_ms_per_it']:.1f} ms per MINRES "
                      f"iteration with the FFT block ({t['fft_its']} iterations), {t['amg_v1_ms_per_it']:.1f} ms "
                      f"with one V-cycle ({t['amg_v1_its']} iterations), "
                      f"{t['amg_v1_ms_per_it'] / t['fft_ms_per_it']:.1f}x; probing and AMG set-up "
                      f"{t['setup_s']:.2f} s per tangent ({t['nnz']} non-zeros)."]
    lines += ["", "## Diagnosis", "", NOTES.strip(), ""]
    with open(REPORT, "w") as f:
        f.write("\n".join(lines))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[12])
    ap.add_argument("--contrasts", type=float, nargs="+", default=[1e1, 1e3, 1e5, 8e7])
    ap.add_argument("--variants", nargs="+", default=["spectral", "diagonal"], choices=list(VARIANTS))
    ap.add_argument("--cap", type=float, default=300.0, help="wall-time cap per case (s)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--diagnose", action="store_true",
                    help="linear counts and dense block tests at deformed states (8^3, contrast 1e3)")
    ap.add_argument("--amg", action="store_true",
                    help="an algebraic multigrid displacement block against the FFT one (12^3, contrast 1e3; "
                         "needs pyamg)")
    ap.add_argument("--case", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.case:
        run_case(int(args.case[0]), float(args.case[1]), args.case[2])
        return
    if args.amg:
        out = amg_diagnose()
        data = load()
        data["amg"] = out
        with open(RESULTS, "w") as f:
            json.dump(data, f, indent=1)
        report(data)
        return
    if args.diagnose:
        rows = diagnose()
        data = load()
        data["diagnosis"] = {"n": 8, "contrast": 1e3, "rows": rows}
        with open(RESULTS, "w") as f:
            json.dump(data, f, indent=1)
        report(data)
        return
    data = load()
    if not args.report_only:
        todo = [(n, c, v) for n in args.n for c in args.contrasts for v in args.variants]
        running = []
        while todo or running:
            while todo and len(running) < args.jobs:
                n, c, v = todo.pop(0)
                running.append(((n, c, v),) + launch(n, c, v, args.cap))
            (n, c, v), proc, t0 = running.pop(0)
            res = collect(proc, t0, args.cap)
            res.update(n=n, contrast=c, variant=v)
            data = load()  # re-read: another run may have added cases meanwhile
            data["cases"][f"{n}/{c:g}/{v}"] = res
            print(f"n={n} contrast={c:g} {v}: " + ", ".join(str(i["krylov"]) for i in res["increments"])
                  + ("" if res["finished"] else " (not finished)"), flush=True)
            os.makedirs(os.path.dirname(RESULTS), exist_ok=True)
            with open(RESULTS, "w") as f:
                json.dump(data, f, indent=1)
            report(data)
    report(data)


if __name__ == "__main__":
    main()
