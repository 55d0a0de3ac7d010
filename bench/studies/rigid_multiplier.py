"""Rigid particles by a multiplier instead of the null space: is the Krylov count then flat in the grid?

    python -m bench.studies.rigid_multiplier --cases sc20 --grids 16,24,32
    python -m bench.studies.rigid_multiplier --report-only

With the particles exact rigid bodies (fftmre/discretization/fe/rigid_bodies.py) fftmre solves the
null-space system Z^T A Z xi = Z^T b preconditioned by the fictitious extension B0 = W^T M0 W: the
FFT inverse of a homogeneous reference medium that does not know the particles are rigid. At 8e7 its
MINRES count grows with the grid like n^0.4 (bench/studies/KRYLOV_FLATNESS.md: SC 20 % at rest
25 / 33 / 45 on 16^3 / 32^3 / 64^3), the growth expected of a fictitious-domain preconditioner of
interior Dirichlet constraints (the interface modes of the rigid constraint are not in M0).

The alternative measured here keeps every node's displacement and imposes the rigidity by a
multiplier lambda on the bodies' nodes, in augmented-Lagrangian form (the scalar template: Gorb,
Kurzanova and Kuznetsov, arXiv 1801.01578, robust in contrast and h for well-separated inclusions):

    [ A_s + E^T A_I E   E^T B^T ] [u     ]   [b_u]
    [ B E               0       ] [lambda] = [b_l]

- A_s: the Newton operator without the bodies' voxels (their stress at a rotation is zero; the
  solver's operator skips them already), with the pressures of the kept voxels and the free Fbar;
- E: the total increment on a body's nodes, du + dFbar X;
- B = I - P_rig: the part of a body's nodal field that is not a rigid motion (P_rig the least-squares
  rigid fit, t + w x y); B E u = 0 says the body moves rigidly;
- A_I: the reference medium's Q1 stiffness on the bodies' voxels (the same C0 and G0 as M0). Its
  kernel is the rigid motions, so at the solution E^T A_I E u = 0 and the answer is the null-space
  one; but A_s + E^T A_I E is the homogeneous reference medium where M0 is exact.

Preconditioner, block diagonal and SPD (MINRES): M0 on (u, p, Fbar) over the whole grid, and B A_I B
on lambda (the augmented-Lagrangian Schur complement S^-1 = S_0^-1 + W^-1 with W^-1 = A_I, S_0^-1
small where A_s vanishes). No inner solve: every block is an FFT pair, a stencil or a projection.

Both systems are solved from random right-hand sides (fixed seed) to rtol 1e-8 in the
preconditioner's metric at the rest state (F = I, stress-free lateral faces: the linear problem of
the first Newton step of the "rest" load); a check solves the multiplier system for the null-space
right-hand side Z^T b and compares Z xi with its u (they are the same problem). One thread. Rows
accumulate in bench/results/rigid_multiplier.json; RIGID_MULTIPLIER.md is written from it.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bench import core

HERE = os.path.dirname(os.path.abspath(__file__))
JSON = os.path.join(HERE, "..", "results", "rigid_multiplier.json")
REPORT = os.path.join(HERE, "RIGID_MULTIPLIER.md")
CONTRAST = 7.94e7
#: the lambda block is alpha B A_I B: 2 measured best of 0.25-4 on SC 20 % at 16^3 (0.25: 202 iterations,
#: 0.5: 155, 1: 113, 2: 105, 4: 108)
ALPHA = 2.0


def _problem(name, n):
    """The rigid-body CellProblem of a case at rest (the cells of bench/studies/krylov_flatness.py),
    uniaxial control (lateral faces stress free)."""
    from bench.studies.krylov_flatness import _case
    rve, mats, _ = _case(name, n, CONTRAST, "rest")
    pb, _ = core.build_problem(rve, mats, threads=1, rigid_particles=True)
    free = ~np.array(core.UNIAXIAL_F_GIVEN)
    pb.set_control(free, np.zeros((3, 3)))
    R, info = pb.evaluate(pb.u, pb.p, pb.Fbar)
    pb.bodies.set_state(pb.u, pb.Fbar)
    pb.bodies.reduce(R, info)
    return pb


class Multiplier:
    """The augmented multiplier system of a rigid-body CellProblem (module docstring) and its
    block preconditioner, on vectors x = (the CellProblem's full vector, lambda on the bodies' nodes)."""

    def __init__(self, pb, alpha=ALPHA):
        self.alpha = float(alpha)
        self.pb, self.rb = pb, pb.bodies
        rb = self.rb
        self.n0 = pb.size
        self.nb = rb.nodes.size
        self.size = self.n0 + 3 * self.nb
        self.su, self.sp, self.sf = pb.slices[0], pb.slices[1], pb.slices[2]
        self.pmask = np.zeros(pb.nv, bool)
        self.pmask[rb.keep_p] = True
        self.inside = rb.inside.reshape(pb.grid.shape)
        pc = pb.precond
        self.C0, self.G0 = pc.C0, pc.G0
        self.g = np.empty((pb.nv, pb.nq, 3, 3))
        self.node = pb.grid.empty_real(3)
        self.force = pb.grid.empty_real(3)

    # -- pieces --------------------------------------------------------------------------------
    def _dFbar(self, x):
        G = np.zeros(9)
        G[self.pb.free_idx] = x[self.sf]
        return G.reshape(3, 3)

    def body_increment(self, x):
        """E x: du + dFbar X on the bodies' nodes, (nb, 3)."""
        rb = self.rb
        du = x[self.su].reshape(3, -1)[:, rb.nodes].T
        return du + rb.X @ self._dFbar(x).T

    def rigid_part(self, v):
        """P_rig v: the least-squares rigid motion t + w x y of each body's nodal field v (nb, 3)."""
        rb = self.rb
        nbod = rb.n_bodies
        t = np.stack([np.bincount(rb.cid, v[:, i], nbod) for i in range(3)], axis=1) / rb.count[:, None]
        tq = np.cross(rb.Y, v)
        T = np.stack([np.bincount(rb.cid, tq[:, i], nbod) for i in range(3)], axis=1)
        w = np.einsum("cij,cj->ci", rb.Iinv, T)
        return t[rb.cid] + np.cross(w[rb.cid], rb.Y)

    def A_I(self, v):
        """The reference medium's Q1 forces on the bodies' nodes for their nodal increment v (nb, 3)."""
        pb, rb = self.pb, self.rb
        node = self.node.reshape(3, -1)
        node[...] = 0.0
        node[:, rb.nodes] = v.T
        pb.disc.gradient(self.node, self.g)
        sig = np.einsum("ijkl,vqkl->vqij", self.C0, self.g)
        gbar = self.g.mean(axis=1)
        sig += np.einsum("ijkl,vkl->vij", self.G0, gbar)[:, None]
        sig[~self.inside.ravel()] = 0.0
        pb.disc.divergence(sig, self.force)
        return self.force.reshape(3, -1)[:, rb.nodes].T

    # -- operator and preconditioner -------------------------------------------------------------
    def apply(self, x):
        pb, rb = self.pb, self.rb
        x0 = x[:self.n0].copy()
        x0[self.sp][~self.pmask] = 0.0
        y0 = pb.apply(x0).copy()
        y0[self.sp][~self.pmask] = 0.0
        lam = x[self.n0:].reshape(-1, 3)
        v = self.body_increment(x0)
        a = self.A_I(v) + (lam - self.rigid_part(lam))
        yu = y0[self.su].reshape(3, -1)
        yu[:, rb.nodes] += a.T  # every body node appears once
        if pb.nf:
            y0[self.sf] += (a.T @ rb.X).ravel()[pb.free_idx]
        yl = v - self.rigid_part(v)
        return np.concatenate([y0, yl.ravel()])

    def precondition(self, r):
        pb = self.pb
        r0 = r[:self.n0].copy()
        r0[self.sp][~self.pmask] = 0.0
        z0 = pb._block_preconditioner(r0, coarse=False).copy()
        z0[self.sp][~self.pmask] = 0.0
        rl = r[self.n0:].reshape(-1, 3)
        rl = rl - self.rigid_part(rl)
        zl = self.A_I(rl)
        zl -= self.rigid_part(zl)
        zl *= self.alpha
        return np.concatenate([z0, zl.ravel()])

    def random_rhs(self, rng):
        b = rng.standard_normal(self.size)
        b[:self.n0][self.sp][~self.pmask] = 0.0
        lam = b[self.n0:].reshape(-1, 3)
        lam -= self.rigid_part(lam)
        return b


def _count(A, b, M, rtol, maxiter):
    from fftmre.solver.krylov import minres
    t = time.perf_counter()
    x, info = minres(A, b, M, rtol=rtol, maxiter=maxiter)
    return x, {"iterations": int(info.iterations), "converged": bool(info.converged),
               "s_per_it": (time.perf_counter() - t) / max(info.iterations, 1)}


def run(name, n, rtol=1e-8, maxiter=4000, seed=0):
    """Both systems of one case and grid: MINRES iterations to ``rtol`` from a random right-hand side
    of each whole space ("random") and from random nodal forces (the u rows only, "forces", as a
    Newton residual has them: the bodies move rigidly, so the lambda rows are zero), and the check
    that the two systems are one problem (relative difference of u at rtol 1e-10)."""
    t0 = time.perf_counter()
    pb = _problem(name, n)
    rb = pb.bodies
    mp = Multiplier(pb)
    out = {"case": name, "n": n, "bodies": int(rb.n_bodies), "joined": int(rb.joined), "body_nodes": int(rb.nodes.size),
           "dropped_between": int(rb.between.sum()), "seed": seed, "rtol": rtol, "alpha": mp.alpha,
           "commit": core.git_commit(), "setup_s": time.perf_counter() - t0, "load_avg": os.getloadavg()[0]}
    rng = np.random.default_rng(seed)
    forces = np.zeros(pb.size)
    forces[mp.su] = rng.standard_normal(3 * pb.nv)
    forces[mp.sf] = rng.standard_normal(pb.nf)
    _, out["nullspace"] = _count(rb.apply, rng.standard_normal(rb.size), rb.metric, rtol, maxiter)
    xi, out["nullspace_forces"] = _count(rb.apply, rb.ZT(forces), rb.metric, rtol, maxiter)
    _, out["multiplier"] = _count(mp.apply, mp.random_rhs(rng), mp.precondition, rtol, maxiter)
    bm = np.concatenate([forces, np.zeros(3 * mp.nb)])
    _, out["multiplier_forces"] = _count(mp.apply, bm, mp.precondition, rtol, maxiter)
    xi, _ = _count(rb.apply, rb.ZT(forces), rb.metric, 1e-10, maxiter)
    xm, _ = _count(mp.apply, bm, mp.precondition, 1e-10, maxiter)
    u_null = rb.Z(xi)
    u_mult = xm[:mp.n0].copy()
    u_mult[mp.sp][~mp.pmask] = 0.0
    out["same_problem"] = {"rel_diff": float(np.linalg.norm(u_mult - u_null) / np.linalg.norm(u_null))}
    return out


CONCLUSION = [
    "## Conclusion", "",
    "- **On well-separated particles the multiplier system is flat in the grid; the null space is not.** SC 20 %: "
    "null space 52 / 68 / 80 / 88 / 103 / 116 (8^3, 16^3, 24^3, 32^3, 48^3, 64^3; random right-hand side), multiplier "
    "97 / 105 / 113 / 113 / 113 / 115; 64^3 / 16^3 is 1.71 against 1.10, and 1.02 from 32^3 on. BCC 20 %: 71 / 90 against 109 / 113 (16^3 / 32^3). The null space's "
    "growth, ~n^0.4, is what the Newton solves show (bench/studies/KRYLOV_FLATNESS.md) and what a "
    "fictitious-domain preconditioner of interior Dirichlet constraints predicts; the multiplier's augmented "
    "(1,1) block is the homogeneous reference medium, which M0 inverts exactly, and its Schur block is the "
    "bodies' own stencil.",
    "- **Its constant is higher**: the two counts meet at 64^3 (SC: 116 against 115). On the grids the paper's "
    "studies use (32^3-64^3) it would not save iterations, and each iteration carries 3 more unknowns per body "
    "node and the stencil A_I.",
    "- **On close particles it fails**: the paper's random RVE with one-voxel gaps (16^3, 14 bodies from 6 joins) "
    "needs 2323 iterations against the null space's 238. The Schur block A_I does not see the squeeze stiffness "
    "of the incompressible matrix in a gap of one voxel (S_0^-1 >> A_I there): the separation the theory "
    "assumes (inclusions apart by a multiple of their size) is what a random RVE at c = 0.2 does not have. "
    "Joined bodies also leave A_I blind to their components' relative rigid motions, so the lambda block is "
    "singular there and the two systems' solutions differ (1.9e-2); weighting those modes by A_I's diagonal "
    "made the block definite but did not change the count (2282 / 1949 at 16^3).",
    "- So the numbers do not choose the multiplier for fftmre's default: the null space stays. What a grid-flat "
    "method for the random RVE needs is a Schur block that carries the gaps' stiffness; the multiplier's "
    "flatness on lattices shows the growth is the interface, not the matrix or the pressures.",
]


def report():
    rows = core.load_rows(JSON)
    lines = ["# Rigid particles by a multiplier: MINRES counts against the grid", "",
             "Generated by `python -m bench.studies.rigid_multiplier --report-only` from "
             "bench/results/rigid_multiplier.json; the module docstring (bench/studies/rigid_multiplier.py) "
             "gives the two systems and the command.", "",
             "Columns: MINRES iterations to rtol 1e-8 (preconditioned residual norm) from a random right-hand "
             "side of the whole space (random) and from random nodal forces and macroscopic rows (forces: a "
             "Newton residual's shape); s / it of the forces solve (the multiplier's A_I and projections are "
             "numpy in this study, not kernels: its time is not the method's); same problem: relative "
             "difference of u between the two systems' solutions for the same forces at rtol 1e-10.", "",
             "| case | grid | bodies (joins) | body nodes | null space: random / forces | s / it | "
             "multiplier: random / forces | s / it | same problem | commit |",
             "|---|---|---|---|---|---|---|---|---|---|"]

    def its(d):
        return f"{d['iterations']}{'' if d['converged'] else ' (not converged)'}"
    for r in rows:
        lines.append(f"| {r['case']} | {r['n']}^3 | {r['bodies']} ({r['joined']}) | {r['body_nodes']} | "
                     f"{its(r['nullspace'])} / {its(r['nullspace_forces'])} | {r['nullspace_forces']['s_per_it']:.3f} | "
                     f"{its(r['multiplier'])} / {its(r['multiplier_forces'])} | "
                     f"{r['multiplier_forces']['s_per_it']:.3f} | {r['same_problem']['rel_diff']:.1e} | {r['commit']} |")
    lines += ["", *CONCLUSION]
    core.write_markdown(lines, REPORT)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="sc20", help="sc20, bcc20, fcc20, random20_voxel (comma-separated)")
    ap.add_argument("--grids", default="16,24")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args(argv)
    if not args.report_only:
        for name in args.cases.split(","):
            for n in (int(g) for g in args.grids.split(",")):
                row = run(name, n)
                print(row, flush=True)
                core.store_row(JSON, row, key=lambda r: (r["case"], r["n"]))
    report()


if __name__ == "__main__":
    main()
