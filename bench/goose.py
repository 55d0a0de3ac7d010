"""The shared comparison problem of de Geus et al. (GooseFFT, muSpectre): issue #8 item 4.

    python -m bench.goose --quick       # reference transcription + fftmre, F12 = 1 and 0.5 (~5 min)
    python -m bench.goose               # full mode: also the load path F12 = 0.1 .. 1 and more loads
    FFTMRE_MUSPECTRE_PYTHON=/path/to/venv/bin/python python -m bench.goose --parts peers   # vs muSpectre

Problem: 32^3 grid, a 9^3-voxel cubic inclusion at a corner (phase[-9:, :9, -9:] = 1), Saint-Venant-
Kirchhoff phases, matrix K = 0.833, mu = 0.386, inclusion 10x both; Fbar = I + e1 (x) e2 (F12 = 1)
applied in one increment with every component prescribed; Newton to ~1e-5. Published reference
<P>_12 = 1.12770 (32^3, their even-grid variant).

Parts
-----
reference  a vectorised numpy transcription of GooseFFT's even-grid Fourier-Galerkin Newton-CG
           (projection with the Nyquist planes removed, CG tol 1e-8, stop when |dF|/|F| < 1e-5), run
           here: <P>_12, Newton and CG iterations, wall time, and min det F of its solution.
fftmre     fftmre.solve with discretization "fourier" (Moulinec-Suquet collocation: the same
           discretization as GooseFFT's) and "fe" (trilinear voxel elements: a different
           discretization, so its <P>_12 differs by discretization error), tol 1e-5, on 1 and 2
           threads: <P>_12, Newton / Krylov iterations, set-up (incl. FFT plans) and solve times.
           fftmre's line search accepts inverted points (det F <= 0) only when every phase's energy
           is defined there, as Saint-Venant-Kirchhoff's is; the GooseFFT solution at F12 = 1 has
           such points. The same problem at F12 = 0.5 (no inversion) is compared as well.

peers      (only with --parts peers) GooseFFT's scheme (the transcription), fftmre ("fourier" and "fe") and muSpectre one after the
           other in one run at 32^3 and 64^3 (full mode; quick: 32^3; ``--peer-sizes``), F12 = 1, one
           thread each, the inclusion scaled with the grid: wall and CPU time side by side. muSpectre is
           the pip package ``muspectre`` (0.27.0 installs from a manylinux wheel for CPython 3.11), run
           in the interpreter $FFTMRE_MUSPECTRE_PYTHON names (else this one); without it the part
           records why the column is missing. Its Fourier derivative rejects even grids, so it runs
           with its ``averaged_upwind`` gradient stencil (see case_muspectre).

Results: bench/results/goose.json; `python -m bench.report` writes the table into bench/REPORT.md.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from .accuracy import emit, run_case, run_parts, say

import os

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results", "goose.json")
PUBLISHED_P12 = 1.12770
MATRIX = dict(K=0.833, mu=0.386)
PARTS = ("reference", "fftmre", "peers")
# the suite (python -m bench) runs the default parts within its budget; the peers part (tens of minutes at
# 64^3, and muSpectre installed apart) runs when asked for with --parts peers
DEFAULT_PARTS = ("reference", "fftmre")
MODES = {
    "quick": dict(n=32, ref_loads=[1.0, 0.5], loads=[1.0, 0.5], threads=[1, 2], fail_threads=[1, 2], max_cutbacks=0,
                  path_increments=None, cap=600.0, peer_sizes=[32]),
    "full": dict(n=32, ref_loads=[1.0, 0.8, 0.7, 0.6, 0.5], loads=[1.0, 0.7, 0.5], threads=[1, 2], fail_threads=[1, 2],
                 max_cutbacks=6, path_increments=10, cap=1800.0, peer_sizes=[32, 64]),
}


def phase_map(n=32, size=9):
    import numpy as np
    ph = np.zeros((n, n, n), dtype=np.int64)
    ph[-size:, :size, -size:] = 1
    return ph


# ----------------------------------------------------------------------------------------------
# reference: GooseFFT's scheme, transcribed (vectorised), in fftmre's index convention
# F_ij = delta_ij + du_i/dX_j, P = F S, div P = 0 (the published <P>_12 = 1.12770 is reproduced)
# ----------------------------------------------------------------------------------------------

def goose_reference(n=32, F12=1.0, newton_tol=1e-5, cg_tol=1e-8, workers=1, max_newton=50, nyquist="vector", size=9):
    """nyquist="vector": GooseFFT's even-grid variant (a frequency with any Nyquist component is dropped);
    "axis": only the Nyquist component of the wave vector is zeroed (fftmre's "fourier" symbols)."""
    import numpy as np
    import scipy.fft as sfft
    import scipy.sparse.linalg as sla
    M = n ** 3
    ph = phase_map(n, size).ravel() > 0
    K = np.where(ph, 10 * MATRIX["K"], MATRIX["K"])
    mu = np.where(ph, 10 * MATRIX["mu"], MATRIX["mu"])
    lam = K - 2.0 * mu / 3.0
    m = np.fft.fftfreq(n) * n
    mr = np.fft.rfftfreq(n) * n
    q = np.stack(np.meshgrid(m, m, mr, indexing="ij"))
    q2 = (q ** 2).sum(0)
    # even grid: the Nyquist planes carry no compatible gradient (GooseFFT's "_even" variant)
    if nyquist == "axis" and n % 2 == 0:
        q = np.where(np.abs(q) == n / 2, 0.0, q)
        q2 = (q ** 2).sum(0)
        keep = q2 > 0
    else:
        keep = (q2 > 0) & ~((np.abs(q) == n / 2).any(0) if n % 2 == 0 else np.zeros(q2.shape, bool))
    inv = np.where(keep, 1.0 / np.where(q2 > 0, q2, 1.0), 0.0)
    qf = np.moveaxis(q, 0, -1)  # (.., 3)
    I = np.eye(3)

    def G(A):
        """Compatible projection: Gamma(A)_ij = q_j q_l A_il / |q|^2 (A as (M, 3, 3))."""
        Ah = sfft.rfftn(A.reshape(n, n, n, 9), axes=(0, 1, 2), workers=workers).reshape(q2.shape + (3, 3))
        v = np.einsum("...il,...l->...i", Ah, qf) * inv[..., None]
        Gh = v[..., :, None] * qf[..., None, :]
        return sfft.irfftn(Gh.reshape(q2.shape + (9,)), s=(n, n, n), axes=(0, 1, 2), workers=workers).reshape(M, 3, 3)

    def constitutive(F):
        E = 0.5 * (np.einsum("mki,mkj->mij", F, F) - I)
        S = lam[:, None, None] * np.trace(E, axis1=1, axis2=2)[:, None, None] * I + 2.0 * mu[:, None, None] * E
        P = F @ S
        # dP_ij/dF_kl = delta_ik S_lj + lam F_ij F_kl + mu (F_il F_kj + (F F^T)_ik delta_jl)
        FFt = F @ np.swapaxes(F, 1, 2)
        K4 = (np.einsum("ik,mlj->mijkl", I, S) + lam[:, None, None, None, None] * np.einsum("mij,mkl->mijkl", F, F)
              + mu[:, None, None, None, None] * (np.einsum("mil,mkj->mijkl", F, F) + np.einsum("mik,jl->mijkl", FFt, I)))
        return P, K4.reshape(M, 9, 9)

    t0, c0 = time.perf_counter(), time.process_time()
    F = np.broadcast_to(I, (M, 3, 3)).copy()
    P, K4 = constitutive(F)
    ncg = [0]

    def A(x):
        ncg[0] += 1
        return G((K4 @ x.reshape(M, 9, 1)).reshape(M, 3, 3)).ravel()

    op = sla.LinearOperator((9 * M, 9 * M), matvec=A, dtype=float)
    D = np.zeros((M, 3, 3))
    D[:, 0, 1] = F12
    b = -A(D.ravel())
    F += D
    Fn = np.linalg.norm(F)
    hist = []
    it = 0
    while True:
        dF, _ = sla.cg(op, b, rtol=cg_tol, maxiter=5000)
        F += dF.reshape(M, 3, 3)
        P, K4 = constitutive(F)
        b = -G(P).ravel()
        hist.append(float(np.linalg.norm(dF) / Fn))
        it += 1
        if (hist[-1] < newton_tol and it > 1) or it >= max_newton:
            break
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    detF = np.linalg.det(F)
    Pbar = P.mean(axis=0)
    return {"n": n, "F12": F12, "P12": float(Pbar[0, 1]), "P21": float(Pbar[1, 0]), "Pbar": Pbar.tolist(),
            "newton": it, "cg_matvecs": ncg[0], "newton_history": hist, "detF_min": float(detF.min()),
            "inverted_points": int((detF <= 0).sum()), "wall": wall, "cpu": cpu, "workers": workers, "nyquist": nyquist,
            "inclusion": size,
            "converged": hist[-1] < newton_tol}


def case_reference(spec):
    for F12 in spec["loads"]:
        emit(goose_reference(spec["n"], F12, workers=spec.get("workers", 1), size=spec.get("size", 9)))
    for F12 in spec.get("axis_loads", []):  # fftmre's Nyquist treatment, to separate it from solver differences
        emit(goose_reference(spec["n"], F12, workers=spec.get("workers", 1), nyquist="axis"))


def case_fftmre(spec):
    import warnings
    import fftmre
    from .accuracy import _timed_solve
    warnings.simplefilter("ignore")
    n, disc, threads = spec["n"], spec["disc"], spec["threads"]
    mats = [fftmre.Material(law="svk", mu=MATRIX["mu"], K=MATRIX["K"], name="matrix"),
            fftmre.Material(law="svk", mu=10 * MATRIX["mu"], K=10 * MATRIX["K"], name="inclusion")]
    # warm-up (kernels loaded), not timed
    fftmre.solve(phase_map(8, 2), mats, fftmre.Step(F=[[1, 0.1, 0], [0, 1, 0], [0, 0, 1]], P=[["x"] * 3] * 3),
                 discretization=disc, tol=1e-5)
    for F12, incs, cut in spec["runs"]:
        step = fftmre.Step(F=[[1, F12, 0], [0, 1, 0], [0, 0, 1]], P=[["x"] * 3] * 3, increments=incs)
        c0 = time.process_time()
        res, rec = _timed_solve(phase_map(n, spec.get("size", 9)), mats, step, discretization=disc, tol=spec["tol"],
                                threads=threads, max_cutbacks=cut, max_krylov=5000, fields=True)
        rec["cpu"] = time.process_time() - c0  # set-up + solve, this process (all threads)
        rec.update(disc=disc, n=n, F12_target=F12, increments=incs, max_cutbacks=cut, threads_requested=threads,
                   inclusion=spec.get("size", 9),
                   F12_reached=float(res.F[-1][0, 1]) if len(res.F) else None,
                   P12=float(res.P[-1][0, 1]) if rec["converged"] else None,
                   P21=float(res.P[-1][1, 0]) if rec["converged"] else None,
                   increment_wall=[float(x) for x in res.wall_time[1:]],
                   newton_per_increment=[int(x) for x in res.newton_iterations[1:]],
                   krylov_per_increment=[int(x) for x in res.krylov_iterations[1:]],
                   J_min=float(res.fields["J"].min()) if rec["converged"] and res.fields else None)
        emit(rec)


# ----------------------------------------------------------------------------------------------
# muSpectre (pip package ``muspectre``), driven through its Python API on the same problem
# ----------------------------------------------------------------------------------------------

MUSPECTRE_PYTHON_ENV = "FFTMRE_MUSPECTRE_PYTHON"
MUSPECTRE_STENCIL = "averaged_upwind"


def _young_poisson(K, mu):
    """(E, nu) of bulk modulus K and shear modulus mu (muSpectre's elastic laws take E and nu)."""
    return 9.0 * K * mu / (3.0 * K + mu), (3.0 * K - 2.0 * mu) / (2.0 * (3.0 * K + mu))


def muspectre_python():
    """(interpreter that imports muSpectre, None) or (None, why not).

    Looked for in $FFTMRE_MUSPECTRE_PYTHON (e.g. a virtual environment's python where
    ``pip install muspectre`` succeeded), then in this interpreter.
    """
    import subprocess
    tried = []
    for exe in [os.environ.get(MUSPECTRE_PYTHON_ENV), sys.executable]:
        if not exe:
            continue
        try:
            p = subprocess.run([exe, "-c", "import muSpectre, muFFT; print(muSpectre.version.description())"],
                               capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired) as e:
            tried.append(f"{exe}: {e}")
            continue
        if p.returncode == 0:
            return exe, None
        tried.append(f"{exe}: {(p.stderr.strip().splitlines() or ['import failed'])[-1]}")
    return None, ("muSpectre is not importable (" + "; ".join(tried) + "). Install it with `pip install muspectre` "
                  f"(a virtual environment is fine: point ${MUSPECTRE_PYTHON_ENV} at its python).")


def case_muspectre(spec):
    """One muSpectre Newton-CG solve of the shared problem; wall and CPU time of set-up and solve.

    muSpectre's Fourier derivative accepts odd grids only ("Only an odd number of grid points is
    supported by this stencil"), so on the even grids of this problem its projection uses a discrete
    gradient stencil (default ``averaged_upwind``: the derivative at the voxel centre averaged over the
    voxel's edges, one quadrature point, i.e. a trilinear hexahedron with one-point integration).
    MaterialLinearElastic1 under finite strain is Saint-Venant-Kirchhoff (S = C : E, P = F S).
    Stopping: CG relative residual ``cg_tol``; Newton stops when |dF|/|Delta F| < tol or the stress
    divergence norm < tol, whichever comes first (muSpectre's two criteria).
    """
    import numpy as np
    import muSpectre as msp
    import muFFT
    n, size, F12 = spec["n"], spec.get("size", 9), spec["F12"]
    stencil = spec.get("stencil", MUSPECTRE_STENCIL)
    t0, c0 = time.perf_counter(), time.process_time()
    grad = list(getattr(muFFT.Stencils3D, stencil))
    nq = len(grad) // 3
    cell = msp.Cell([n] * 3, [1.0] * 3, msp.Formulation.finite_strain, grad,
                    weights=[1.0 / nq] * nq if nq > 1 else None)
    law = msp.material.MaterialLinearElastic1_3d
    matrix = law.make(cell, "matrix", *_young_poisson(MATRIX["K"], MATRIX["mu"]))
    incl = law.make(cell, "inclusion", *_young_poisson(10 * MATRIX["K"], 10 * MATRIX["mu"]))
    # muSpectre numbers pixels with x fastest (column-major): pixel id = x + n y + n^2 z
    ph = phase_map(n, size).ravel(order="F")
    for pid in range(n ** 3):
        (incl if ph[pid] else matrix).add_pixel(pid)
    cell.initialise()
    krylov = msp.solvers.KrylovSolverCG(cell, spec.get("cg_tol", 1e-8), spec.get("max_cg", 5000),
                                        msp.Verbosity.Silent)
    t1, c1 = time.perf_counter(), time.process_time()
    DF = np.zeros((3, 3))
    DF[0, 1] = F12
    r = msp.solvers.newton_cg(cell, DF, krylov, spec.get("tol", 1e-5), spec.get("tol", 1e-5), msp.Verbosity.Silent)
    t2, c2 = time.perf_counter(), time.process_time()
    P = np.asarray(r.stress).reshape(-1, nq, 9).mean(axis=(0, 1))  # column-major 3x3: P_ij at i + 3 j
    emit({"n": n, "inclusion": size, "F12": F12, "stencil": stencil, "P12": float(P[3]), "P21": float(P[1]),
          "converged": bool(r.success), "message": str(r.message), "newton": int(r.nb_it), "cg_matvecs": int(r.nb_fev),
          "setup_time": t1 - t0, "solve_time": t2 - t1, "wall": t2 - t0, "cpu": c2 - c0, "solve_cpu": c2 - c1,
          "version": msp.version.description()})


CASES = {"reference": case_reference, "fftmre": case_fftmre, "muspectre": case_muspectre}


def run_reference(cfg):
    say(f"[reference] GooseFFT transcription {cfg['n']}^3, F12 = {cfg['ref_loads']} ...")
    res, status, err, el = run_case("bench.goose", "reference", {"n": cfg["n"], "loads": cfg["ref_loads"],
                                                                 "axis_loads": [1.0, 0.5]}, cfg["cap"])
    for r in res:
        say(f"   F12 {r['F12']} (Nyquist {r['nyquist']}): <P>_12 {r['P12']:.6f}, Newton {r['newton']}, CG {r['cg_matvecs']}, "
            f"{r['wall']:.1f} s, min det F {r['detF_min']:.3f}")
    if status != "ok":
        say(f"   {status}: {err[-400:]}")
    return {"rows": res, "status": status, "elapsed": el, "published_P12": PUBLISHED_P12}


def run_fftmre(cfg):
    rows, notes = [], []
    for disc in ("fourier", "fe"):
        for threads in cfg["threads"]:
            runs = []
            for F12 in cfg["loads"]:
                if F12 == 1.0 and threads not in cfg["fail_threads"]:
                    continue
                runs.append((F12, 1, cfg["max_cutbacks"] if F12 == 1.0 else 2))
            if cfg.get("path_increments") and threads == cfg["threads"][-1]:
                runs.append((1.0, cfg["path_increments"], 6))
            spec = {"n": cfg["n"], "disc": disc, "threads": threads, "tol": 1e-5, "runs": runs}
            say(f"[fftmre] {disc}, {threads} thread(s): {runs} ...")
            res, status, err, el = run_case("bench.goose", "fftmre", spec, cfg["cap"])
            for r in res:
                say(f"   F12 {r['F12_target']} in {r['increments']}: {'ok' if r['converged'] else 'FAILED'} "
                    f"<P>_12 {r.get('P12')}, Newton {r['newton']}, Krylov {r['krylov']}, solve {r['solve_time']:.1f} s"
                    + ("" if r["converged"] else f" ({r['error'][:160]})"))
            rows += res
            if status != "ok":
                notes.append(f"{disc} threads {threads}: {status}: {err[-300:]}")
                say(f"   {status}")
    return {"rows": rows, "notes": notes}


def run_peers(cfg):
    """GooseFFT's scheme (transcription), muSpectre and fftmre side by side, one after the other in this run.

    Every code on one thread, F12 = 1 in one increment, the inclusion scaled with the grid
    (9 n / 32 voxels: the same geometry refined). Times: wall and CPU of set-up + solve per code.
    """
    rows, notes = [], []
    exe, why = muspectre_python()
    if why:
        notes.append(why)
        say(f"[peers] no muSpectre column: {why}")
    for n in cfg["peer_sizes"]:
        size = round(9 * n / 32)
        cap = cfg["cap"] * (n / 32) ** 3
        res, status, err, _ = run_case("bench.goose", "reference", {"n": n, "size": size, "loads": [1.0]}, cap)
        rows += [dict(r, code="GooseFFT scheme (numpy transcription)", disc="fourier, vector Nyquist") for r in res]
        if status != "ok":
            notes.append(f"GooseFFT transcription {n}^3: {status}: {err[-300:]}")
        for disc in ("fourier", "fe"):
            spec = {"n": n, "size": size, "disc": disc, "threads": 1, "tol": 1e-5, "runs": [(1.0, 1, 0)]}
            res, status, err, _ = run_case("bench.goose", "fftmre", spec, cap)
            rows += [dict(r, code="fftmre", F12=r["F12_target"], wall=(r.get("setup_time") or 0.0) + r["solve_time"],
                          cg_matvecs=r["krylov"]) for r in res]
            if status != "ok":
                notes.append(f"fftmre {disc} {n}^3: {status}: {err[-300:]}")
        if exe:
            spec = {"n": n, "size": size, "F12": 1.0, "stencil": MUSPECTRE_STENCIL, "tol": 1e-5, "cg_tol": 1e-8}
            res, status, err, _ = run_case("bench.goose", "muspectre", spec, cap, python=exe)
            rows += [dict(r, code=f"muSpectre {r.get('version', '')}", disc=f"projection, {r['stencil']} stencil")
                     for r in res]
            if status != "ok":
                notes.append(f"muSpectre {n}^3: {status}: {err[-300:]}")
        for r in rows:
            if r["n"] == n:
                say(f"   {n}^3 {r['code']:38s} {r['disc']:34s} <P>_12 {r.get('P12')}, Newton {r.get('newton')}, "
                    f"mat-vecs {r.get('cg_matvecs')}, wall {r['wall']:.1f} s, CPU {r.get('cpu', float('nan')):.1f} s")
    return {"rows": rows, "notes": notes, "muspectre_python": exe}


RUNNERS = {"reference": run_reference, "fftmre": run_fftmre, "peers": run_peers}


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "_case":
        CASES[argv[1]](json.loads(argv[2]))
        return 0
    ap = argparse.ArgumentParser(prog="python -m bench.goose", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--parts", default=",".join(DEFAULT_PARTS), help=f"comma list of {', '.join(PARTS)}")
    ap.add_argument("--peer-sizes", default=None, help="grid sizes of the peers part, e.g. 32,64")
    args = ap.parse_args(argv)
    cfg = dict(MODES["quick" if args.quick else "full"])
    if args.peer_sizes:
        cfg["peer_sizes"] = [int(x) for x in args.peer_sizes.split(",")]
    return run_parts(ap, args, "goose", RESULTS, RUNNERS, PARTS, cfg)


if __name__ == "__main__":
    sys.exit(main())
