"""The spectrum of the preconditioned Newton operator of a hard case, assembled densely (issue #6).

    python -m bench.studies.spectrum                     # random 20 % and SC 20 % at 8e7 (quick sizes), ~5 min
    python -m bench.studies.spectrum --cases contrast8e7_random_20 --newton 6 --scale-locked 1e3,1e5

A case (bench.cases, quick size) is taken to the state after ``--newton`` Newton iterations of
the first attempt of its first increment (``newton_solve`` as ``fftmre.solve`` runs it; SC converges
before). There the Newton operator A and a preconditioner M are assembled column by column
(one operator application per unknown: small grids only) and the eigenvalues theta of
M^1/2 A M^1/2 - the quantity that MINRES's iteration count depends on - computed densely, after a
diagonal scaling that keeps M's 13 decades from hiding its small eigenvalues in round-off.

M is the block-diagonal preconditioner that defines the Newton norms and, for cases with stiff
clusters, also the particle split that MINRES uses (fftmre.discretization.fe.particle_split.ParticleSplit).

Reported: a histogram of |theta| by decade (with how many are negative); the eigenvectors of the
smallest |theta| (pressure share, how many voxels hold 90 % of their pressure, and how many of
those voxels' 8 corner nodes touch a particle: 8 = a locked voxel); the most negative ones
(displacement share, spread). ``--scale-locked``: the same spectrum with the pressure block of the
locked voxels multiplied by each factor, a cheap test of a pressure-block change before a full solve.

Results: bench/results/spectrum.json and bench/studies/SPECTRUM.md.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np

from bench.core import build_problem, load_json, store_results, write_markdown

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "spectrum.json")
REPORT = os.path.join(HERE, "SPECTRUM.md")
MAX_UNKNOWNS = 12000  # two dense n x n matrices and an eigendecomposition: ~3 GB and minutes at 12000
DECADES = [0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 1e1, 1e3, 1e5, np.inf]


def newton_state(name, newton):
    """(problem, rve, text): the case's quick-size problem after ``newton`` Newton iterations of its
    first increment (or converged earlier)."""
    from bench import cases
    from fftmre.solver.increment import NewtonFailure, NewtonOptions, newton_solve

    rve, materials, steps, opts = cases.case(name, "quick")
    step = steps[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        problem, _ = build_problem(rve, materials, opts.get("discretization", "fe"),
                                   penalty=opts.get("penalty", 50.0), threads=1)
    if problem.size > MAX_UNKNOWNS:
        raise ValueError(f"{name}: {problem.size} unknowns, more than the {MAX_UNKNOWNS} a dense spectrum "
                         f"can take here; use a case on a smaller grid")
    given = np.asarray(step.F_given, bool)
    problem.set_control(~given, np.where(given, 0.0, np.nan_to_num(step.P_value)))
    # the first increment's end, linear from the identity (the case starts at rest)
    F_target = np.where(given, np.eye(3) + (np.nan_to_num(step.F_value) - np.eye(3)) / step.increments, np.eye(3))
    o = NewtonOptions(tol=opts.get("tol", 1e-7), max_newton=newton, max_krylov=opts.get("max_krylov", 2000))
    try:
        st = newton_solve(problem, F_target, o)
        text = f"converged in {st['newton']} Newton iterations"
    except NewtonFailure as e:
        text = f"after {newton} Newton iterations ({e})"
    # the iterate's own average gradient: problem.Fbar is still the start state if Newton failed
    problem.Fbar = problem.Fbar_iterate.copy()
    problem.evaluate(problem.u, problem.p, problem.Fbar)
    return problem, rve, text


def assemble(problem, preconditioner=None):
    """Dense A and M (symmetrized: both are symmetric up to round-off, which A's asymmetry measures); M is
    the Krylov preconditioner (``problem.apply_preconditioner``) unless another operator is given."""
    n = problem.size
    A = _dense(problem.apply, n, symmetrize=False)
    asym = float(np.abs(A - A.T).max() / np.abs(A).max())
    return 0.5 * (A + A.T), _dense(problem.apply_preconditioner if preconditioner is None else preconditioner, n), asym


def _dense(op, n, symmetrize=True):
    """The n x n matrix of a linear operator, column by column (one application per unknown)."""
    M = np.empty((n, n))
    e = np.zeros(n)
    for j in range(n):
        e[j] = 1.0
        M[:, j] = op(e)
        e[j] = 0.0
    return 0.5 * (M + M.T) if symmetrize else M


def preconditioned_spectrum(A, M):
    """theta, X: eigenvalues of M^1/2 A M^1/2 and the vectors M^1/2 v (in the unknowns' order, diagonally
    scaled by diag(M)^-1/2), over the range of M."""
    d = np.diag(M).copy()
    if not np.all(d > 0):
        raise ValueError("the preconditioner has a zero diagonal entry")
    D = 1.0 / np.sqrt(d)
    Ms = D[:, None] * M * D[None, :]
    As = A / D[:, None] / D[None, :]
    w, Q = np.linalg.eigh(Ms)
    keep = w > 1e-13 * w.max()
    S = Q[:, keep] * np.sqrt(w[keep])
    theta, V = np.linalg.eigh(S.T @ As @ S)
    return theta, S @ V


def histogram(theta):
    a = np.abs(theta)
    rows = []
    for lo, hi in zip(DECADES[:-1], DECADES[1:]):
        sel = (a >= lo) & (a < hi)
        rows.append((lo, hi, int(sel.sum()), int((sel & (theta < 0)).sum())))
    return rows


def _describe(theta, X, s, rigid):
    small = []
    for i in np.argsort(np.abs(theta))[:20]:
        x = X[:, i]
        pu, pp = float(np.sum(x[s[0]] ** 2)), float(np.sum(x[s[1]] ** 2))
        q = x[s[1]] ** 2
        top = np.argsort(q)[::-1]
        n90 = int(np.searchsorted(np.cumsum(q[top]) / max(q.sum(), 1e-300), 0.9) + 1)
        small.append({"theta": float(theta[i]), "p_share": pp / (pu + pp + 1e-300), "voxels_90": n90,
                      "rigid_nodes": [int(rigid[v]) for v in top[:min(n90, 8)]]})
    negative = []
    for i in np.argsort(theta)[:5]:
        if theta[i] >= -1e3:
            break
        x = X[:, i]
        u = (x[s[0]].reshape(3, -1) ** 2).sum(axis=0)
        pu = float(u.sum())
        top8 = float(np.sort(u)[::-1][:8].sum() / max(pu, 1e-300))
        negative.append({"theta": float(theta[i]), "u_share": pu / (pu + float(np.sum(x[s[1]] ** 2)) + 1e-300),
                         "top8_nodes_share": top8})
    return {"min_abs": float(np.abs(theta).min()), "max_abs": float(np.abs(theta).max()),
            "negative": int(np.sum(theta < 0)), "histogram": histogram(theta), "smallest": small,
            "most_negative": negative}


def analyse(name, newton, scale_locked=()):
    """The spectrum with the block-diagonal preconditioner (the Newton metric) and, where the case has
    stiff clusters, with the particle split the Krylov solver uses."""
    from bench.cases import rigid_node_count

    t0 = time.perf_counter()
    problem, rve, state = newton_state(name, newton)
    A, M, asym = assemble(problem, problem.metric)
    s = problem.slices
    rigid = rigid_node_count(rve).ravel()
    theta, X = preconditioned_spectrum(A, M)
    out = {"block": _describe(theta, X, s, rigid)}
    scaled = []
    locked = np.flatnonzero(rigid == 8)
    for alpha in scale_locked:
        Ma = M.copy()
        ip = np.arange(s[1].start, s[1].stop)[locked]
        Ma[ip, ip] *= alpha
        th, _ = preconditioned_spectrum(A, Ma)
        scaled.append({"alpha": float(alpha), "min_abs": float(np.abs(th).min()), "max_abs": float(np.abs(th).max()),
                       "below_1e-4": int(np.sum(np.abs(th) < 1e-4))})
    out["block"]["scale_locked"] = scaled
    if problem.use_particle_split():  # the same state, the Krylov preconditioner of particle_split=True
        del M
        theta, X = preconditioned_spectrum(A, _dense(problem.apply_preconditioner, problem.size))
        out["split"] = _describe(theta, X, s, rigid)
        out["split"]["scale_locked"] = []
    return {"case": name, "newton": newton, "state": state, "grid": list(problem.grid.shape),
            "unknowns": int(problem.size), "locked_voxels": int(locked.size), "asymmetry": asym,
            "preconditioners": out, "seconds": time.perf_counter() - t0}


def _fmt_decade(lo, hi):
    f = (lambda v: "0" if v == 0 else ("inf" if not np.isfinite(v) else f"{v:.0e}"))
    return f"[{f(lo)}, {f(hi)})"


def _summary(r):
    """One sentence: the eigenvalues near zero and where they live; the negative ones at particle scale."""
    tiny = [m for m in r["smallest"] if abs(m["theta"]) < 1e-4]
    on_locked = sum(1 for m in tiny if m["rigid_nodes"] and min(m["rigid_nodes"]) == 8)
    big_neg = sum(c_neg for lo, hi, c, c_neg in r["histogram"] if lo >= 1e3)
    return (f"{len(tiny)} eigenvalue(s) below 1e-4 in abs value, {on_locked} of them a pressure mode on locked "
            f"voxels only; {big_neg} negative eigenvalue(s) beyond -1e3.")


_NAMES = {"block": "block-diagonal M0 (reference inverse, diagonal pressure block): the Newton metric",
          "split": "particle split M (ParticleSplit): what MINRES uses"}


def write_report(data):
    L = ["# Spectrum of the preconditioned Newton operator", "",
         "Generated by `python -m bench.studies.spectrum` from bench/results/spectrum.json. Issue #6: why random "
         "packings stall at the real contrast while lattices converge. theta = eigenvalues of M^1/2 A M^1/2 "
         "(A the Newton operator of the mixed Q1 / per-voxel pressure system, M a preconditioner), computed densely "
         "on the quick-size grid at the state named, for the block-diagonal preconditioner (FFT inverse of the "
         "reference medium, diagonal pressure block) and for its particle split (rigid motions of the stiff "
         "clusters at the matrix's scale, their deformation at the particles'); MINRES's iteration count follows "
         "the spread of |theta| and how many eigenvalues sit near zero or on both sides of it. The states of "
         "runs before 2026-12-21 evaluated a failed Newton iterate at its start Fbar; that gave the 27 large "
         "negative eigenvalues reported then, which the true iterate does not have.", ""]
    for name, r in data.items():
        if name == "_meta" or "preconditioners" not in r:
            continue
        L += [f"## {name} ({'x'.join(map(str, r['grid']))}, {r['unknowns']} unknowns, {r['locked_voxels']} locked voxels)",
              "", f"State: {r['state']}. A symmetric to {r['asymmetry']:.0e}; {r['seconds']:.0f} s.", ""]
        for key, q in r["preconditioners"].items():
            L += [f"### {_NAMES.get(key, key)}", "",
                  f"|theta| from {q['min_abs']:.2e} to {q['max_abs']:.2e}, {q['negative']} negative. " + _summary(q), "",
                  "| abs(theta) in | count | negative |", "|---|---|---|"]
            L += [f"| {_fmt_decade(lo, hi)} | {c} | {neg} |" for lo, hi, c, neg in q["histogram"]]
            L += ["", "Smallest abs(theta): pressure share of the eigenvector, voxels holding 90 % of its pressure, "
                  "rigid corner nodes (of 8) of those voxels:", "",
                  "| theta | pressure share | voxels (90 %) | rigid nodes |", "|---|---|---|---|"]
            L += [f"| {m['theta']:.2e} | {m['p_share']:.3f} | {m['voxels_90']} | {', '.join(map(str, m['rigid_nodes']))} |"
                  for m in q["smallest"][:12]]
            if q["most_negative"]:
                L += ["", "Most negative theta (displacement share; share of the largest 8 nodes in it):", "",
                      "| theta | displacement share | top-8-node share |", "|---|---|---|"]
                L += [f"| {m['theta']:.2e} | {m['u_share']:.3f} | {m['top8_nodes_share']:.2f} |"
                      for m in q["most_negative"]]
            if q["scale_locked"]:
                L += ["", "Pressure block of the locked voxels multiplied by alpha (same A):", "",
                      "| alpha | min abs(theta) | max abs(theta) | below 1e-4 |", "|---|---|---|---|"]
                L += [f"| {m['alpha']:.0e} | {m['min_abs']:.2e} | {m['max_abs']:.2e} | {m['below_1e-4']} |"
                      for m in q["scale_locked"]]
            L.append("")
    write_markdown(L, REPORT, data.get("_meta"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="contrast8e7_random_20,contrast8e7_sc_20")
    ap.add_argument("--newton", type=int, default=6, help="Newton iterations before the spectrum (default 6)")
    ap.add_argument("--scale-locked", default="1e3,1e5,1e7", help="factors for the locked voxels' pressure block")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    data = load_json(RESULTS)
    if not a.report_only:
        alphas = [float(x) for x in a.scale_locked.split(",") if x]
        for name in a.cases.split(","):
            r = analyse(name, a.newton, alphas)
            data[name] = r
            print(f"{name}: " + "; ".join(f"{k} |theta| {q['min_abs']:.2e} .. {q['max_abs']:.2e}, {q['negative']} negative"
                                          for k, q in r["preconditioners"].items()) + f" ({r['seconds']:.0f} s)", flush=True)
        store_results(data, RESULTS)
    write_report(data)
    print(f"wrote {REPORT}")


if __name__ == "__main__":
    sys.exit(main())
