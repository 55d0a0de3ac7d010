"""Near-rigid particles as exact rigid bodies: do MINRES counts become flat in contrast? (issue #21)

    python -m bench.studies.rigid_coarse --quick          # SC 20 %, 12^3 and 16^3, ~4 min on one core
    python -m bench.studies.rigid_coarse --part rest --kind sc --grids 24 --contrasts 8e7
    python -m bench.studies.rigid_coarse --report-only

A prototype on the linear Newton systems of the real solver (``CellProblem.apply``, its block
preconditioner and its particle split), not a solver option. The cell is a lattice of spheres
(``fftmre.hardcases`` lattices, 20 %), incompressible neo-Hookean matrix and particles (particle
modulus = contrast x the matrix's), uniaxial compression with stress-free lateral faces, the
solver's default pressure filter. Two systems per cell:

- ``rest``: the first Newton system of a 2 % compression from rest (F33: 1 -> 0.98);
- ``deformed``: the first Newton system of the next 2 % after the solver converged the cell to
  10 % compression (two increments of 5 %; ``newton_solve`` as ``fftmre.solve`` runs it), F33:
  0.90 -> 0.88. The converged states are cached in ``$TMPDIR/fftmre_rigid_coarse`` (not kept).

Each system is solved with MINRES (fftmre.solver.krylov.minres) to the solver's own target for the
first step of an increment (absolute, in the Newton metric: ``max(0.1 tol, min(1e-2 e, e^2))`` with
e = 0.02 the jump, as ``newton_solve`` sets it) and to a tight target (1e-7, what the last Newton
steps of an increment ask for), by

- ``plain``: the block preconditioner ``fftmre.solve`` uses by default (FFT inverse of the
  matrix-like reference medium, per-voxel pressure block, pressure filter);
- ``split``: :class:`fftmre.preconditioner.ParticleSplit` (``particle_split=True``; active from
  contrast 1e4), its half-budget fallback to ``plain`` switched off;
- ``rigid``: every stiff cluster (:class:`fftmre.solver.rotation.RigidClusters`) made an exact
  rigid body (the solver's ``rigid_particles``, :mod:`fftmre.discretization.fe.rigid_bodies`,
  whose Z^T A Z includes the bodies' geometric stiffness and whose pressure filter acts on the kept
  pressures only; this study's first rows predate both). The unknowns are xi = (u on the matrix nodes, (t, w) per particle, the pressures of
  the voxels not inside one particle, the free components of Fbar); x = Z xi puts, on a particle's
  nodes, du = t + w x y - dFbar (X - X_c) (y: current node offsets from the centroid, X: reference
  offsets), so that a rigid increment of the *current* configuration gives dJ = 0 to round-off in
  every particle voxel (those pressures are dropped) and the particle's modulus drops out of the
  system Z^T A Z. The preconditioner is the fictitious extension B0 = W^T M0 W (W spreads a net
  force and torque over the particle's nodes, W^T takes the least-squares rigid fit of the FFT
  response; pressure and Fbar blocks as in M0) with the exact coarse space of the 6 N_p rigid
  unknowns, Ec = (Z^T A_uu Z) on them (dense, factorized once):
  ``rigid0`` B0 alone, ``rigid+`` B0 + Qc (additive), ``rigidB`` the balancing form
  (I - Qc A) B0 (I - A Qc) + Qc (SPD; Tang, Nabben, Vuik, Erlangga 2009), Qc = R^T Ec^-1 R.
  The stopping norm of the rigid systems is B0's (the reference-medium metric restricted to the
  rigid space), the target the same absolute number.

What the rigid system changes in the answer: the step's lateral stretch dFbar11 and the linear
response dP33 of the average stress, against the full system at the same contrast solved to the
tight target (relative differences; the particles' own strain is O(1/contrast)).

Results: bench/results/rigid_coarse.json and bench/studies/RIGID_COARSE.md.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
import warnings

import numpy as np

from bench.core import build_problem, load_json, store_results, write_markdown
from fftmre.discretization.fe.rigid_bodies import RigidBodies

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "rigid_coarse.json")
REPORT = os.path.join(HERE, "RIGID_COARSE.md")
STATES = os.path.join(tempfile.gettempdir(), "fftmre_rigid_coarse")
JUMP = -0.02            # F33 step of the measured system
DEFORMED = 0.90         # F33 of the deformed state
DEFORM_INCREMENTS = 2
TIGHT = 1e-7            # absolute target (strain) of the tight solves
METHODS = ("plain", "split", "rigid0", "rigid+", "rigidB")
CONTRASTS = (1e2, 1e4, 7.94e7)


# ------------------------------------------------------------------------------ problems and states

def _build(kind, n, contrast):
    from fftmre import hardcases
    rve = hardcases._lattice(kind, 0.2, n)
    mats = hardcases._materials(contrast, viscous=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pb, _ = build_problem(rve, mats, "fe", threads=1)
    from fftmre.loading import validate_steps
    step = validate_steps([hardcases._uniaxial(0.8, 1.0, 1)])[0]
    given = np.asarray(step.F_given, bool)
    pb.set_control(~given, np.where(given, 0.0, np.nan_to_num(step.P_value)))
    return pb, given


def _state_file(kind, n, contrast):
    return os.path.join(STATES, f"{kind}_{n}_{contrast:.3g}_{DEFORMED:g}.npz")


def deformed_state(kind, n, contrast, log=print):
    """(u, p, Fbar) converged at F33 = DEFORMED (cached)."""
    from fftmre.solver.increment import NewtonOptions, newton_solve
    path = _state_file(kind, n, contrast)
    if os.path.exists(path):
        d = np.load(path)
        return d["u"], d["p"], d["Fbar"], {"newton": int(d["newton"]), "krylov": int(d["krylov"]),
                                          "seconds": float(d["seconds"])}
    pb, given = _build(kind, n, contrast)
    pb.use_particle_split(contrast >= 1e4)  # the faster of the two on a deforming cell
    o = NewtonOptions(tol=1e-8, tol_J=1e-6, max_newton=40, max_krylov=2000)
    t0, newton, krylov = time.perf_counter(), 0, 0
    for F33 in np.linspace(1.0, DEFORMED, DEFORM_INCREMENTS + 1)[1:]:
        Fg = np.eye(3)
        Fg[2, 2] = F33
        st = newton_solve(pb, np.where(given, Fg, pb.Fbar), o)
        newton += st["newton"]
        krylov += st["krylov"]
    sec = time.perf_counter() - t0
    log(f"  state {kind} {n}^3 {contrast:.0e} F33={DEFORMED}: {newton} Newton, {krylov} Krylov, {sec:.0f} s")
    os.makedirs(STATES, exist_ok=True)
    np.savez(path, u=pb.u, p=pb.p, Fbar=pb.Fbar, newton=newton, krylov=krylov, seconds=sec)
    return pb.u.copy(), pb.p.copy(), pb.Fbar.copy(), {"newton": newton, "krylov": krylov, "seconds": sec}


def _problem_at(kind, n, contrast, state):
    pb, given = _build(kind, n, contrast)
    if state is not None:
        u, p, Fbar = state[:3]
        pb.u[...] = u
        pb.p[...] = p
        pb.Fbar = np.array(Fbar)
    R, _ = pb.evaluate(pb.u, pb.p, pb.Fbar)
    return pb, R


def _targets(pb):
    """(first-step target, tight target), absolute in the Newton metric (strain x sqrt(N mu0))."""
    floor = 50.0 * np.finfo(float).eps * pb.model.max_modulus / pb.mu0
    tol = max(1e-8, floor)
    e = abs(JUMP)
    first = max(0.1 * tol, min(1e-2 * e, e * e))
    scale = math.sqrt(pb.nv * pb.mu0)
    return first * scale, max(TIGHT, 0.1 * tol) * scale


# ------------------------------------------------------------------------------ the rigid space

class RigidSpace(RigidBodies):
    """x = Z xi: the particles of a CellProblem made exact rigid bodies at its current state, the
    solver's own space (:class:`fftmre.discretization.fe.rigid_bodies.RigidBodies`, ``rigid_particles``)
    with the coarse-space variants compared here."""

    def __init__(self, pb):
        super().__init__(pb)
        why = self.unsupported()
        if why is not None:
            raise ValueError(why)
        R, info = pb.evaluate(pb.u, pb.p, pb.Fbar)
        self.set_state(pb.u, pb.Fbar)
        self.reduce(R, info)  # the bodies' geometric stiffness at this state
        self.cl = [(flat, X, None, None) for flat, X in pb.rigid.clusters]
        self.np_ = self.n_bodies
        self.dropped_p = int(self.inside.sum()) if pb.has_p else 0

    def B0(self, r):
        """W^T M0 W r (RigidBodies.metric)."""
        return self.metric(r)

    def A(self, xi):
        return self.apply(xi)

    def coarse(self):
        """The exact coarse space of the rigid unknowns: columns of the displacement block of Z^T A Z
        on them and the Cholesky factor of Ec. Returns seconds spent."""
        from scipy.linalg import cho_factor
        t0 = time.perf_counter()
        s = self.sl
        nq = 6 * self.np_
        cols = np.zeros((self.size, nq))
        e = np.zeros(self.size)
        for j in range(nq):
            e[s[1].start + j] = 1.0
            col = self.A(e)
            e[s[1].start + j] = 0.0
            cols[:s[1].stop, j] = col[:s[1].stop]  # the displacement block only (u, q rows)
        Ec = cols[s[1]]
        self.asym = float(np.abs(Ec - Ec.T).max() / np.abs(Ec).max())
        Ec = 0.5 * (Ec + Ec.T)
        ev = np.linalg.eigvalsh(Ec)
        self.Ec_eigs = (float(ev.min()), float(ev.max()))
        self._cols = cols
        self._cho = cho_factor(Ec)
        return time.perf_counter() - t0

    def _Qsolve(self, v):
        from scipy.linalg import cho_solve
        return cho_solve(self._cho, v)

    def B_additive(self, r):
        z = self.B0(r)
        z[self.sl[1]] += self._Qsolve(r[self.sl[1]])
        return z

    def B_balanced(self, r):
        """(I - Q A) B0 (I - A Q) r + Q r, Q = R^T Ec^-1 R on the rigid unknowns."""
        s = self.sl
        a = self._Qsolve(r[s[1]])
        z = self.B0(r - self._cols @ a)
        z[s[1]] -= self._Qsolve(self._cols.T @ z)
        z[s[1]] += a
        return z

    def affine_jump(self, jump):
        """x_jump: the particles follow a macroscopic jump rigidly (u = -jump X on their nodes)."""
        x = np.zeros(self.pb.size)
        xu = x[self.pb.slices[0]].reshape(3, self.nn)
        for flat, X, _, _ in self.cl:
            xu[:, flat] = -(X @ np.asarray(jump).T).T
        return x


# ------------------------------------------------------------------------------ the measurements

def _minres_to(A, b, M, N, target, maxiter):
    """MINRES preconditioned by M until ||b - A x||_N <= target (absolute); (x, info, seconds)."""
    from fftmre.solver.increment import _solve_in_metric
    from fftmre.solver.krylov import minres
    nb = math.sqrt(max(float(b @ N(b)), 0.0))
    eta = target / max(nb, 1e-300)
    t0 = time.perf_counter()
    if eta >= 1.0:
        return np.zeros_like(b), None, 0.0
    x, info = _solve_in_metric(minres, A, b, M, N, eta, maxiter, {}, fallback=0)
    return x, info, time.perf_counter() - t0


def _row(info, sec, nb_over):
    if info is None:
        return {"iterations": 0, "converged": True, "seconds": 0.0, "reached": 0.0}
    return {"iterations": int(info.iterations), "converged": bool(info.converged), "seconds": sec,
            "per_iteration": sec / max(info.iterations, 1),
            "reached": float(info.residual) / nb_over}


def _response(pb, R, x, jump, clusters):
    """(dFbar11, dP33) of a full Newton step x: the step's lateral stretch and the average stress
    response, linear in x (matrix-modulus units). The average stress is the one the Fbar rows of the
    rigid system see, <dP> - sum over the particle nodes of r (X - X_c)^T / N with r = R_u + (A x)_u
    the nodal forces left on them: a rigid particle's stress is its multiplier, which C : dF inside it
    does not carry (its strain is zero); for the full system r is ~0 there and the term vanishes."""
    fused = pb.fused
    pb.fused = False
    try:
        y = pb.apply(x, dFbar_given=jump)
        dP = pb.disc.mean(pb.dP).copy()
    finally:
        pb.fused = fused
    r = (R + y)[pb.slices[0]].reshape(3, -1)
    for flat, X in clusters:
        dP -= r[:, flat] @ X / pb.nv
    dF = np.zeros(9)
    dF[pb.free_idx] = x[pb.slices[2]]
    return float(dF[0]), float(dP[2, 2])


def measure(kind, n, contrast, which, maxiter, log=print):
    """One system (``which``: rest | deformed) solved by every method to both targets."""
    state = None
    row = {"kind": kind, "n": n, "contrast": contrast, "which": which}
    if which == "deformed":
        state = deformed_state(kind, n, contrast, log)
        row["state"] = state[3]
    pb, R = _problem_at(kind, n, contrast, state)
    jump = np.zeros((3, 3))
    jump[2, 2] = JUMP
    first, tight = _targets(pb)
    scale = math.sqrt(pb.nv * pb.mu0)
    row["targets"] = [first / scale, tight / scale]
    N = pb.metric
    res = {}
    full_tight = None
    # plain block
    b = -R - pb.apply(np.zeros(pb.size), dFbar_given=jump)
    for tag, tgt in (("first", first), ("tight", tight)):
        x, info, sec = _minres_to(pb.apply, b, pb.metric, N, tgt, maxiter)
        res[f"plain_{tag}"] = _row(info, sec, tgt)
        if tag == "tight" and info is not None and info.converged:
            full_tight = x
    # particle split (active from SPLIT_MIN_RATIO)
    if pb.use_particle_split(True):
        xj = np.zeros(pb.size)
        pb.split.add_affine(jump, xj[pb.slices[0]].reshape(3, -1))
        bs = -R - pb.apply(xj, dFbar_given=jump)
        for tag, tgt in (("first", first), ("tight", tight)):
            x, info, sec = _minres_to(pb.apply, bs, pb.apply_preconditioner, N, tgt, maxiter)
            res[f"split_{tag}"] = _row(info, sec, tgt)
            if tag == "tight" and info is not None and info.converged and full_tight is None:
                full_tight = x + xj
        pb.use_particle_split(False)
    # rigid particles
    t0 = time.perf_counter()
    rs = RigidSpace(pb)
    t_space = time.perf_counter() - t0
    t_coarse = rs.coarse()
    xj = rs.affine_jump(jump)
    br = rs.ZT(-R - pb.apply(xj, dFbar_given=jump))
    row["rigid"] = {"particles": rs.np_, "unknowns": rs.size, "full_unknowns": pb.size,
                    "dropped_pressures": rs.dropped_p, "setup_space_s": t_space, "setup_coarse_s": t_coarse,
                    "coarse_applies": 6 * rs.np_, "Ec_eigs": rs.Ec_eigs, "Ec_asym": rs.asym}
    rigid_tight = None
    for name, M in (("rigid0", rs.B0), ("rigid+", rs.B_additive), ("rigidB", rs.B_balanced)):
        for tag, tgt in (("first", first), ("tight", tight)):
            x, info, sec = _minres_to(rs.A, br, M, rs.B0, tgt, maxiter)
            res[f"{name}_{tag}"] = _row(info, sec, tgt)
            if name == "rigidB" and tag == "tight" and info is not None and info.converged:
                rigid_tight = xj + rs.Z(x)
    row["results"] = res
    # what the rigid system changes in the step
    if full_tight is not None and rigid_tight is not None:
        cl = [(flat, X) for flat, X, _, _ in rs.cl]
        f1, p1 = _response(pb, R, full_tight, jump, cl)
        f2, p2 = _response(pb, R, rigid_tight, jump, cl)
        row["answer"] = {"dF11_full": f1, "dF11_rigid": f2, "dP33_full": p1, "dP33_rigid": p2,
                         "rel_dF11": abs(f2 - f1) / abs(f1), "rel_dP33": abs(p2 - p1) / abs(p1)}
    log(_line(row))
    return row


def _line(row):
    r = row["results"]
    cells = []
    for m in METHODS:
        a, b = r.get(f"{m}_first"), r.get(f"{m}_tight")
        if a is not None:
            cells.append(f"{m} {_its(a)}/{_its(b)}")
    ans = row.get("answer")
    return (f"{row['kind']} {row['n']}^3 {row['contrast']:.0e} {row['which']}: " + ", ".join(cells)
            + (f"; answer dP33 rel {ans['rel_dP33']:.1e}, dF11 rel {ans['rel_dF11']:.1e}" if ans else ""))


def _its(q):
    if q is None:
        return "-"
    return f"{q['iterations']}" + ("" if q["converged"] else "*")


# ------------------------------------------------------------------------------ report

def write_report(data, command):
    rows = data.get("rows", [])
    L = ["# Near-rigid particles as an exact rigid-body space (issue #21)", "",
         f"Generated by `python -m bench.studies.rigid_coarse` from bench/results/rigid_coarse.json "
         f"(last command: `{command}`). The methods, systems and targets: the module's docstring "
         "(bench/studies/rigid_coarse.py). MINRES iterations to the solver's first-step target / to the "
         "tight target (1e-7); `*` = not converged within the bound. `split` is inactive below contrast "
         "1e4 (`fftmre.preconditioner.SPLIT_MIN_RATIO`).", ""]
    for kind in sorted({r["kind"] for r in rows}):
        for which in ("rest", "deformed"):
            sel = [r for r in rows if r["kind"] == kind and r["which"] == which]
            if not sel:
                continue
            sel.sort(key=lambda r: (r["n"], r["contrast"]))
            title = ("first Newton system of 2 % compression from rest" if which == "rest" else
                     f"first Newton system of the next 2 % after converging to F33 = {DEFORMED}")
            L += [f"## {kind.upper()} 20 %, {title}", "",
                  "| grid | contrast | " + " | ".join(METHODS) + " |", "|---|---|" + "---|" * len(METHODS)]
            for r in sel:
                res = r["results"]
                L.append(f"| {r['n']}^3 | {r['contrast']:.0e} | " + " | ".join(
                    f"{_its(res.get(m + '_first'))} / {_its(res.get(m + '_tight'))}" if m + "_first" in res
                    else "-" for m in METHODS) + " |")
            L.append("")
            L += ["Time per MINRES iteration relative to `plain` (tight solves), rigid setup (the rigid "
                  "space, and Ec: 6 N_p operator applications plus its Cholesky factor), and what the rigid "
                  "system changes in the step (relative to the full system at that contrast, tight):", "",
                  "| grid | contrast | split | rigid0 | rigidB | setup space / Ec (s) | Ec eigenvalues | "
                  "rel. change dP33 | rel. change dF11 |", "|---|---|---|---|---|---|---|---|---|"]
            for r in sel:
                res = r["results"]
                base = res["plain_tight"].get("per_iteration")

                def rel(m):
                    q = res.get(m + "_tight")
                    if not q or not base or not q.get("per_iteration"):
                        return "-"
                    return f"{q['per_iteration'] / base:.2f}"
                rg = r["rigid"]
                ans = r.get("answer")
                L.append(f"| {r['n']}^3 | {r['contrast']:.0e} | {rel('split')} | {rel('rigid0')} | {rel('rigidB')} | "
                         f"{rg['setup_space_s']:.2f} / {rg['setup_coarse_s']:.2f} | "
                         f"{rg['Ec_eigs'][0]:.2e} .. {rg['Ec_eigs'][1]:.2e} | "
                         + (f"{ans['rel_dP33']:.1e} | {ans['rel_dF11']:.1e} |" if ans else "- | - |"))
            L.append("")
            if which == "deformed":
                L += ["States (solver with the particle split from 1e4, two increments): "
                      + "; ".join(f"{r['n']}^3 {r['contrast']:.0e}: {r['state']['newton']} Newton / "
                                  f"{r['state']['krylov']} Krylov / {r['state']['seconds']:.0f} s"
                                  for r in sel if "state" in r), ""]
    if data.get("conclusion"):
        L += ["## Conclusion", ""] + data["conclusion"] + [""]
    write_markdown(L, REPORT, data.get("_meta"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="SC, 12^3 and 16^3, contrasts 1e2 and 8e7")
    ap.add_argument("--kind", default="sc")
    ap.add_argument("--grids", default="12,16,24")
    ap.add_argument("--contrasts", default=",".join(f"{c:g}" for c in CONTRASTS))
    ap.add_argument("--part", default="rest,deformed")
    ap.add_argument("--maxiter", type=int, default=4000)
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    command = "python -m bench.studies.rigid_coarse " + " ".join(argv if argv is not None else sys.argv[1:])
    data = load_json(RESULTS)
    if not a.report_only:
        grids = [12, 16] if a.quick else [int(v) for v in a.grids.split(",")]
        contrasts = [1e2, 7.94e7] if a.quick else [float(v) for v in a.contrasts.split(",")]
        rows = data.setdefault("rows", [])
        for which in a.part.split(","):
            for n in grids:
                if which == "deformed" and n > 16:
                    continue  # the state alone would take more than this run's budget
                for c in contrasts:
                    r = measure(a.kind, n, c, which, a.maxiter)
                    rows[:] = [q for q in rows if (q["kind"], q["n"], q["contrast"], q["which"])
                               != (r["kind"], r["n"], r["contrast"], r["which"])] + [r]
                    store_results(data, RESULTS)
    write_report(data, command)
    print(f"wrote {REPORT}")


if __name__ == "__main__":
    sys.exit(main())
