"""Near-rigid particles as exact rigid bodies: do MINRES counts become flat in contrast? (issue #21)

    python -m bench.studies.rigid_coarse --quick     # SC 20 %, 12^3 and 16^3, 1e2 and 8e7: ~3 min CPU
    python -m bench.studies.rigid_coarse --kind bcc --grids 12,16 --part rest,deformed
    python -m bench.studies.rigid_coarse --grids 24 --contrasts 7.94e7 --maxiter 3000
    python -m bench.studies.rigid_coarse --grids 32 --contrasts 1e4,7.94e7 --methods rigid0,rigidB
    python -m bench.studies.rigid_coarse --report-only

(the first deformed run of a cell also converges its state: up to ~3 min CPU at 32^3). Each run
adds its rows to the results file (a run of some ``--methods`` keeps the others' results of a row).
The report's tables came from the default run at 12^3 and 16^3 for SC and BCC, then
``--methods plain,rigid0,rigidB`` (timings) and ``--methods rigidT`` / ``rigidP`` (deformed), and
24^3 / 32^3 as above.

A prototype on the linear Newton systems of the real solver (``CellProblem.apply``, its block
preconditioner and its particle split), not a solver option. The cell is a lattice of spheres
(``bench.cases`` lattices, 20 %), incompressible neo-Hookean matrix and particles (particle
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
  matrix-like reference medium, per-voxel pressure block, pressure filter), one minres call as
  ``newton_solve`` makes it (minres accepts a true residual within 10x of its target);
- ``split``: :class:`fftmre.discretization.fe.particle_split.ParticleSplit` (``particle_split=True``; active from
  contrast 1e4) through ``_solve_in_metric`` as ``newton_solve`` runs it (passes until the
  Newton-metric target is met), its half-budget fallback to ``plain`` switched off;
- ``rigid``: every stiff cluster (:class:`fftmre.discretization.fe.clusters.RigidClusters`) made an exact
  rigid body (the solver's ``rigid_particles``, :mod:`fftmre.discretization.fe.rigid_bodies`,
  whose Z^T A Z includes the bodies' geometric stiffness and whose pressure filter acts on the kept
  pressures only; this study measures its own earlier prototype, without either). The unknowns are xi = (u on the matrix nodes, (t, w) per particle, the pressures of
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
  ``rigidT`` (deformed cells only): ``rigid0`` with the reference medium rebuilt from the deformed
  matrix's tangent (``MechanicalPreconditioner.update_reference``) for the preconditioner only.
  ``rigidP`` (deformed cells only): ``rigid0`` with the pressure block of each voxel multiplied by
  8 / (8 - k), k its corner nodes on particles.
  The stopping norm of the rigid systems is B0's (the reference-medium metric restricted to the
  rigid space), the target the same absolute number, through ``_solve_in_metric`` like the split.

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

import numba
import numpy as np

from bench.core import build_problem, load_json, store_results, write_markdown

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "rigid_coarse.json")
REPORT = os.path.join(HERE, "RIGID_COARSE.md")
STATES = os.path.join(tempfile.gettempdir(), "fftmre_rigid_coarse")
JUMP = -0.02            # F33 step of the measured system
DEFORMED = 0.90         # F33 of the deformed state
DEFORM_INCREMENTS = 2
TIGHT = 1e-7            # absolute target (strain) of the tight solves
METHODS = ("plain", "split", "rigid0", "rigid+", "rigidB", "rigidT", "rigidP")
CONTRASTS = (1e2, 1e4, 7.94e7)


# ------------------------------------------------------------------------------ problems and states

def _build(kind, n, contrast):
    from bench import cases as hardcases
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
    t0, newton, krylov = time.process_time(), 0, 0
    for F33 in np.linspace(1.0, DEFORMED, DEFORM_INCREMENTS + 1)[1:]:
        Fg = np.eye(3)
        Fg[2, 2] = F33
        st = newton_solve(pb, np.where(given, Fg, pb.Fbar), o)
        newton += st["newton"]
        krylov += st["krylov"]
    sec = time.process_time() - t0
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

@numba.njit(cache=True)
def rigid_to_nodes(q, G, nodes, ptr, X, Y, out):
    """out[:, node] = t + w x y - G X on each particle's nodes, q = (t, w) per particle; out (3, n_nodes)."""
    for c in range(ptr.size - 1):
        t0, t1, t2 = q[6 * c], q[6 * c + 1], q[6 * c + 2]
        w0, w1, w2 = q[6 * c + 3], q[6 * c + 4], q[6 * c + 5]
        for k in range(ptr[c], ptr[c + 1]):
            n = nodes[k]
            y0, y1, y2 = Y[k, 0], Y[k, 1], Y[k, 2]
            x0, x1, x2 = X[k, 0], X[k, 1], X[k, 2]
            out[0, n] = t0 + w1 * y2 - w2 * y1 - (G[0, 0] * x0 + G[0, 1] * x1 + G[0, 2] * x2)
            out[1, n] = t1 + w2 * y0 - w0 * y2 - (G[1, 0] * x0 + G[1, 1] * x1 + G[1, 2] * x2)
            out[2, n] = t2 + w0 * y1 - w1 * y0 - (G[2, 0] * x0 + G[2, 1] * x1 + G[2, 2] * x2)


@numba.njit(cache=True)
def nodes_to_rigid(r, nodes, ptr, X, Y, q, mom):
    """The transpose of rigid_to_nodes: q = (sum r, sum y x r) per particle, mom = sum r X^T (3, 3)."""
    mom[...] = 0.0
    for c in range(ptr.size - 1):
        f0 = f1 = f2 = m0 = m1 = m2 = 0.0
        for k in range(ptr[c], ptr[c + 1]):
            n = nodes[k]
            r0, r1, r2 = r[0, n], r[1, n], r[2, n]
            y0, y1, y2 = Y[k, 0], Y[k, 1], Y[k, 2]
            f0 += r0
            f1 += r1
            f2 += r2
            m0 += y1 * r2 - y2 * r1
            m1 += y2 * r0 - y0 * r2
            m2 += y0 * r1 - y1 * r0
            for j in range(3):
                mom[0, j] += r0 * X[k, j]
                mom[1, j] += r1 * X[k, j]
                mom[2, j] += r2 * X[k, j]
        q[6 * c], q[6 * c + 1], q[6 * c + 2] = f0, f1, f2
        q[6 * c + 3], q[6 * c + 4], q[6 * c + 5] = m0, m1, m2


@numba.njit(cache=True)
def spread_force(q, nodes, ptr, Y, Iinv, out):
    """W: out[:, node] = F / n_c + (I^-1 tau) x y, a particle's net force F and torque tau as nodal forces."""
    for c in range(ptr.size - 1):
        m = 1.0 / (ptr[c + 1] - ptr[c])
        F0, F1, F2 = q[6 * c] * m, q[6 * c + 1] * m, q[6 * c + 2] * m
        t0, t1, t2 = q[6 * c + 3], q[6 * c + 4], q[6 * c + 5]
        a0 = Iinv[c, 0, 0] * t0 + Iinv[c, 0, 1] * t1 + Iinv[c, 0, 2] * t2
        a1 = Iinv[c, 1, 0] * t0 + Iinv[c, 1, 1] * t1 + Iinv[c, 1, 2] * t2
        a2 = Iinv[c, 2, 0] * t0 + Iinv[c, 2, 1] * t1 + Iinv[c, 2, 2] * t2
        for k in range(ptr[c], ptr[c + 1]):
            n = nodes[k]
            y0, y1, y2 = Y[k, 0], Y[k, 1], Y[k, 2]
            out[0, n] = F0 + a1 * y2 - a2 * y1
            out[1, n] = F1 + a2 * y0 - a0 * y2
            out[2, n] = F2 + a0 * y1 - a1 * y0


@numba.njit(cache=True)
def rigid_fit(z, nodes, ptr, Y, Iinv, q):
    """W^T: q = (mean z, I^-1 sum y x z) per particle, the least-squares rigid motion of a nodal field."""
    for c in range(ptr.size - 1):
        m = 1.0 / (ptr[c + 1] - ptr[c])
        f0 = f1 = f2 = m0 = m1 = m2 = 0.0
        for k in range(ptr[c], ptr[c + 1]):
            n = nodes[k]
            z0, z1, z2 = z[0, n], z[1, n], z[2, n]
            y0, y1, y2 = Y[k, 0], Y[k, 1], Y[k, 2]
            f0 += z0
            f1 += z1
            f2 += z2
            m0 += y1 * z2 - y2 * z1
            m1 += y2 * z0 - y0 * z2
            m2 += y0 * z1 - y1 * z0
        q[6 * c], q[6 * c + 1], q[6 * c + 2] = f0 * m, f1 * m, f2 * m
        for i in range(3):
            q[6 * c + 3 + i] = Iinv[c, i, 0] * m0 + Iinv[c, i, 1] * m1 + Iinv[c, i, 2] * m2


@numba.njit(cache=True)
def gather(x, idx, out):
    """out (3, n_idx) = x[:, idx]."""
    for i in range(3):
        for k in range(idx.size):
            out[i, k] = x[i, idx[k]]


@numba.njit(cache=True)
def scatter(v, idx, out):
    """out[:, idx] = v (3, n_idx)."""
    for i in range(3):
        for k in range(idx.size):
            out[i, idx[k]] = v[i, k]


def corner_count(node_field):
    """Per voxel, the sum of a nodal field over its 8 corners (node (i, j, k) = corner (0, 0, 0))."""
    out = np.zeros(node_field.shape)
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                out += np.roll(node_field, (-a, -b, -c), axis=(0, 1, 2))
    return out


class RigidSpace:
    """x = Z xi: the particles of a CellProblem made exact rigid bodies at its current state."""

    def __init__(self, pb):
        if pb.rigid is None:
            raise ValueError("no stiff clusters in this cell")
        g = pb.grid
        nn = g.n_voxels
        owner = np.zeros(nn, np.int64)
        for flat, _ in pb.rigid.clusters:
            owner[flat] += 1
        if np.any(owner > 1):
            raise ValueError("nodes shared by two particles (sub-voxel gaps): merge them first; "
                             "not in this prototype")
        u = pb.u.reshape(3, -1)
        label = np.full(nn, -1, np.int64)
        self.cl = []
        for c, (flat, X) in enumerate(pb.rigid.clusters):
            y = X @ np.asarray(pb.Fbar).T + u[:, flat].T
            y -= y.mean(axis=0)
            inertia = np.eye(3) * np.einsum("ni,ni->", y, y) - y.T @ y
            self.cl.append((flat, X, y, np.linalg.inv(inertia)))
            label[flat] = c
        self.free = np.flatnonzero(label < 0)
        lab3 = label.reshape(g.shape)
        same = lab3 >= 0
        for a in (0, 1):
            for b in (0, 1):
                for c in (0, 1):
                    same &= np.roll(lab3, (-a, -b, -c), axis=(0, 1, 2)) == lab3
        self.keep_p = np.flatnonzero(~same.ravel()) if pb.has_p else np.zeros(0, np.int64)
        self.dropped_p = int(same.sum()) if pb.has_p else 0
        self.pb, self.nn, self.np_ = pb, nn, len(self.cl)
        nu, nq, npk, nf = 3 * self.free.size, 6 * self.np_, self.keep_p.size, pb.nf
        self.sl = (slice(0, nu), slice(nu, nu + nq), slice(nu + nq, nu + nq + npk),
                   slice(nu + nq + npk, nu + nq + npk + nf))
        self.size = nu + nq + npk + nf
        self.nodes = np.concatenate([c[0] for c in self.cl]).astype(np.int64)
        self.ptr = np.cumsum([0] + [c[0].size for c in self.cl]).astype(np.int64)
        self.X = np.ascontiguousarray(np.concatenate([c[1] for c in self.cl]))
        self.Y = np.ascontiguousarray(np.concatenate([c[2] for c in self.cl]))
        self.Iinv = np.ascontiguousarray(np.stack([c[3] for c in self.cl]))
        self._mom = np.zeros((3, 3))
        self._ru = np.zeros((3, nn))
        self._G = np.zeros(9)
        self._rp = np.zeros(pb.nv)
        self._zp = np.zeros(pb.nv)
        self._zu = g.empty_real(3)

    def _macro(self, f):
        G = self._G
        G[:] = 0.0
        G[self.pb.free_idx] = f
        return G.reshape(3, 3)

    def Z(self, xi):
        pb, s = self.pb, self.sl
        x = np.zeros(pb.size)
        xu = x[pb.slices[0]].reshape(3, self.nn)
        scatter(xi[s[0]].reshape(3, -1), self.free, xu)
        rigid_to_nodes(xi[s[1]], self._macro(xi[s[3]]), self.nodes, self.ptr, self.X, self.Y, xu)
        if pb.has_p:
            x[pb.slices[1]][self.keep_p] = xi[s[2]]
        x[pb.slices[2]] = xi[s[3]]
        return x

    def ZT(self, x):
        pb, s = self.pb, self.sl
        xi = np.empty(self.size)
        xu = x[pb.slices[0]].reshape(3, self.nn)
        gather(xu, self.free, xi[s[0]].reshape(3, -1))
        nodes_to_rigid(xu, self.nodes, self.ptr, self.X, self.Y, xi[s[1]], self._mom)
        if pb.has_p:
            xi[s[2]] = x[pb.slices[1]][self.keep_p]
        xi[s[3]] = x[pb.slices[2]] - self._mom.ravel()[pb.free_idx]
        return xi

    def B0(self, r, precond=None, Cff_inv=None):
        """W^T M0 W r: the block preconditioner, a particle's net force and torque spread over its
        nodes (W) and the rigid least-squares fit of the FFT response taken back (W^T). ``precond``,
        ``Cff_inv``: another reference medium than the problem's (and its macroscopic block)."""
        pb, s = self.pb, self.sl
        precond = pb.precond if precond is None else precond
        Cff_inv = pb.Cff_inv if Cff_inv is None else Cff_inv
        z = np.empty(self.size)
        ru = self._ru
        scatter(r[s[0]].reshape(3, -1), self.free, ru)
        spread_force(r[s[1]], self.nodes, self.ptr, self.Y, self.Iinv, ru)
        zu3 = self._zu
        precond.apply_u(ru.reshape(3, *pb.grid.shape), zu3)
        zu = zu3.reshape(3, -1)
        gather(zu, self.free, z[s[0]].reshape(3, -1))
        rigid_fit(zu, self.nodes, self.ptr, self.Y, self.Iinv, z[s[1]])
        if pb.has_p:
            rp, zp = self._rp, self._zp
            rp[:] = 0.0
            rp[self.keep_p] = r[s[2]]
            precond.apply_p(rp, zp, None)
            if pb.pfilter is not None:
                pb.pfilter.correct(precond.pdiag, rp, zp)
            z[s[2]] = zp[self.keep_p]
        z[s[3]] = Cff_inv @ r[s[3]]
        return z

    def tangent_reference(self):
        """B0 with the reference medium rebuilt from the current matrix tangent
        (MechanicalPreconditioner.update_reference), the problem's own left as it is."""
        from fftmre.preconditioner import MechanicalPreconditioner
        pb, p0 = self.pb, self.pb.precond
        p1 = MechanicalPreconditioner(pb.disc, p0.mu0, pb.model.ref_modulus * pb.model.incompressible_mask,
                                      lam0=p0.lam0, gamma0=p0.gamma0)
        p1.update_reference(pb)
        cff = p1.macro_inverse(pb.free_idx) / pb.nv
        return lambda r: self.B0(r, p1, cff)

    def locked_pressure_block(self):
        """B0 with the pressure block of each kept voxel multiplied by 8 / (8 - k), k its corner nodes
        on particles: more weight where the rigid motions leave the voxel's J less freedom."""
        pb = self.pb
        on = np.zeros(self.nn)
        for flat, *_ in self.cl:
            on[flat] = 1.0
        k = corner_count(on.reshape(pb.grid.shape)).ravel()
        p0 = pb.precond
        scaled = p0.pdiag * 8.0 / np.maximum(8.0 - k, 1.0)

        def apply(r):
            keep = p0.pdiag
            p0.pdiag = scaled
            try:
                return self.B0(r)
            finally:
                p0.pdiag = keep
        return apply

    def A(self, xi):
        return self.apply(xi)

    def coarse(self):
        """The exact coarse space of the rigid unknowns: columns of the displacement block of Z^T A Z
        on them and the Cholesky factor of Ec. Returns seconds spent."""
        from scipy.linalg import cho_factor
        t0 = time.process_time()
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
        return time.process_time() - t0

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

def _minres_to(A, b, M, N, target, maxiter, direct=False):
    """MINRES preconditioned by M until ||b - A x||_N <= target (absolute); (x, info, seconds).

    ``direct``: one call of minres with M = N, as newton_solve makes it for the block preconditioner
    (minres accepts a true residual within 10x of its target); otherwise _solve_in_metric, as
    newton_solve does with the particle split, which adds passes until the N-norm target is met."""
    from fftmre.solver.increment import _solve_in_metric
    from fftmre.solver.krylov import minres
    nb = math.sqrt(max(float(b @ N(b)), 0.0))
    eta = target / max(nb, 1e-300)
    t0 = time.process_time()  # one thread: CPU time is what a quiet machine's wall time would be
    if eta >= 1.0:
        return np.zeros_like(b), None, 0.0
    if direct:
        x, info = minres(A, b, M, rtol=eta, maxiter=maxiter)
    else:
        x, info = _solve_in_metric(minres, A, b, M, N, eta, maxiter, {}, fallback=0)
    return x, info, time.process_time() - t0


def _row(info, sec, target):
    """What a solve did; ``reached``: its final residual in the Newton metric over the target."""
    if info is None:
        return {"iterations": 0, "converged": True, "seconds": 0.0, "reached": 0.0}
    return {"iterations": int(info.iterations), "converged": bool(info.converged), "seconds": sec,
            "per_iteration": sec / max(info.iterations, 1),
            "reached": float(info.residual) / target}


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


def measure(kind, n, contrast, which, maxiter, log=print, methods=METHODS):
    """One system (``which``: rest | deformed) solved by the ``methods`` to both targets."""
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
    for tag, tgt in (("first", first), ("tight", tight)) if "plain" in methods else ():
        x, info, sec = _minres_to(pb.apply, b, pb.metric, N, tgt, maxiter, direct=True)
        res[f"plain_{tag}"] = _row(info, sec, tgt)
        if tag == "tight" and info is not None and info.converged:
            full_tight = x
    # particle split (active from SPLIT_MIN_RATIO)
    if "split" in methods and pb.use_particle_split(True):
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
    t0 = time.process_time()
    rs = RigidSpace(pb)
    t_space = time.process_time() - t0
    t_coarse = rs.coarse()
    xj = rs.affine_jump(jump)
    br = rs.ZT(-R - pb.apply(xj, dFbar_given=jump))
    row["rigid"] = {"particles": rs.np_, "unknowns": rs.size, "full_unknowns": pb.size,
                    "dropped_pressures": rs.dropped_p, "setup_space_s": t_space, "setup_coarse_s": t_coarse,
                    "coarse_applies": 6 * rs.np_, "Ec_eigs": rs.Ec_eigs, "Ec_asym": rs.asym}
    rigid_tight = None
    variants = [("rigid0", rs.B0), ("rigid+", rs.B_additive), ("rigidB", rs.B_balanced)]
    if which == "deformed" and "rigidT" in methods:
        variants.append(("rigidT", rs.tangent_reference()))
    if which == "deformed" and "rigidP" in methods:
        variants.append(("rigidP", rs.locked_pressure_block()))
    for name, M in variants:
        if name not in methods:
            continue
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
         "1e4 (`fftmre.discretization.fe.particle_split.SPLIT_MIN_RATIO`).", ""]
    for kind in sorted({r["kind"] for r in rows}, key=lambda k: (k != "sc", k)):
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
            L += ["Time per MINRES iteration relative to `plain` (tight solves; CPU time of solves run minutes "
                  "apart on the shared machine, so +-30 %: the cost table below is the cleaner measure), rigid "
                  "setup (the rigid space, and Ec: 6 N_p operator applications plus its Cholesky factor), and "
                  "what the rigid system changes in the step (relative to the full system at that contrast, "
                  "tight):", "",
                  "| grid | contrast | split | rigid0 | rigidB | setup space / Ec (s) | Ec eigenvalues | "
                  "rel. change dP33 | rel. change dF11 |", "|---|---|---|---|---|---|---|---|---|"]
            for r in sel:
                res = r["results"]
                base = res.get("plain_tight", {}).get("per_iteration")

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
                                  f"{r['state']['krylov']} Krylov / {r['state']['seconds']:.0f} s CPU"
                                  for r in sel if "state" in r), ""]
    if data.get("costs"):
        c = data["costs"]
        keys = [k for k in c[0] if k not in ("kind", "n")]
        L += ["## Cost of one application (CPU ms, one thread, best of 5 rounds, cell at rest, contrast 8e7)", "",
              "| cell | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
        L += [f"| {q['kind'].upper()} {q['n']}^3 | " + " | ".join(f"{q[k]:.2f}" for k in keys) + " |" for q in c]
        L += ["", "A plain iteration is one A and one M0, a rigid one one Z^T A Z and one B0 (or B). Z, Z^T, "
              "W and W^T are numba loops over the nodes (`rigid_to_nodes`, `nodes_to_rigid`, `spread_force`, "
              "`rigid_fit`, `gather`, `scatter`), as in the solves of the tables' per-iteration ratios.", ""]
    L += _conclusion(rows, data.get("costs", ()))
    write_markdown(L, REPORT, data.get("_meta"))


def costs(kind, n, contrast=7.94e7, repeat=20):
    """CPU ms per application of the pieces of one MINRES iteration, on the cell at rest (best of 5
    rounds of ``repeat``)."""
    pb, _ = _problem_at(kind, n, contrast, None)
    rs = RigidSpace(pb)
    rs.coarse()
    rng = np.random.default_rng(0)
    xi, x = rng.standard_normal(rs.size), rng.standard_normal(pb.size)
    ru, zu = pb.grid.empty_real(3), pb.grid.empty_real(3)
    ru[...] = rng.standard_normal(ru.shape)

    def ms(f, *a):
        # the best of 5 rounds: other processes on the shared cores only ever add time
        f(*a)
        best = math.inf
        for _ in range(5):
            t0 = time.process_time()
            for _ in range(repeat):
                f(*a)
            best = min(best, (time.process_time() - t0) / repeat * 1e3)
        return best
    out = {"kind": kind, "n": n, "operator A": ms(pb.apply, x), "block preconditioner M0": ms(pb.metric, x),
           "FFT reference inverse K0^-1 alone": ms(pb.precond.apply_u, ru, zu),
           "Z": ms(rs.Z, xi), "Z^T": ms(rs.ZT, x), "Z^T A Z": ms(rs.A, xi), "B0": ms(rs.B0, xi),
           "balanced B (B0 + coarse)": ms(rs.B_balanced, xi)}
    print(out)
    return out


def _its_of(r, m, tag):
    """Iterations of a solve, inf if it did not converge, None if it was not run."""
    q = r["results"].get(f"{m}_{tag}")
    return None if q is None else q["iterations"] if q["converged"] else math.inf


def _span(v):
    v = [x for x in v if x is not None]
    if not v:
        return "not run"
    lo, hi = min(v), max(v)
    f = (lambda x: "not converged" if x == math.inf else str(x))
    return f(hi) if lo == hi else f"{f(lo)}-{f(hi)}"


def _rest_sentence(rows):
    """At rest: the largest rigidB count over all cells for the first-step target, and per grid the
    largest for the tight one."""
    rest = [r for r in rows if r["which"] == "rest" and r["contrast"] >= 1e4]
    first = [v for r in rest for v in [_its_of(r, "rigidB", "first")] if v is not None]
    tight = {}
    for r in rest:
        v = _its_of(r, "rigidB", "tight")
        if v is not None:
            tight[r["n"]] = max(tight.get(r["n"], 0), v)
    if not first:
        return "not measured."
    return (f"for the solver's first-step target yes, at most {max(first)} on every cell and grid measured "
            f"({min(tight)}^3 to {max(tight)}^3); for the tight target at most "
            + ", ".join(f"{tight[n]} at {n}^3" for n in sorted(tight)) + ".")


def _conclusion(rows, costs=()):
    """The summary, computed from the rows: flatness in contrast, growth with the grid, the change in
    the answer, the cost; then what the package would need (prose)."""
    if not rows:
        return []
    L = ["## Conclusion", ""]
    real = [r for r in rows if r["contrast"] >= 1e4]
    for kind in sorted({r["kind"] for r in rows}, key=lambda k: (k != "sc", k)):
        for which in ("rest", "deformed"):
            sel = [r for r in real if r["kind"] == kind and r["which"] == which]
            if not sel:
                continue
            grids = sorted({r["n"] for r in sel})
            parts = []
            for n in grids:
                at = [r for r in sel if r["n"] == n]
                rb = [(_its_of(r, "rigidB", "first"), _its_of(r, "rigidB", "tight")) for r in at]
                pl = [_its_of(r, "plain", "tight") for r in at]
                sp = [_its_of(r, "split", "tight") for r in at]
                rt = [_its_of(r, "rigidT", "tight") for r in at]
                parts.append(f"{n}^3: rigidB {_span([a for a, _ in rb])} (first target) / "
                             f"{_span([b for _, b in rb])} (tight)"
                             + (f", rigidT {_span([_its_of(r, 'rigidT', 'first') for r in at])} / {_span(rt)}"
                                if any(v is not None for v in rt) else "")
                             + f"; plain {_span(pl)}, split {_span(sp)} (tight)")
            ends = [r for r in sel if r["contrast"] > 1e7]
            grow = ""
            if len({r["n"] for r in ends}) > 1:
                a = min(ends, key=lambda r: r["n"])
                b = max(ends, key=lambda r: r["n"])
                ta, tb = _its_of(a, "rigidB", "tight"), _its_of(b, "rigidB", "tight")
                if ta and tb and max(ta, tb) < math.inf:
                    grow = (f"; at 8e7 the tight count grows from {ta} to {tb} from {a['n']}^3 to {b['n']}^3, "
                            f"like n^{math.log(tb / ta) / math.log(b['n'] / a['n']):.1f}")
            low = sorted((r for r in rows if r["kind"] == kind and r["which"] == which and r["contrast"] < 1e3
                          and _its_of(r, "plain", "tight") not in (None, math.inf)), key=lambda r: r["n"])
            if len(low) > 1 and low[-1]["n"] > low[0]["n"]:
                pa, pb_ = _its_of(low[0], "plain", "tight"), _its_of(low[-1], "plain", "tight")
                grow += (f" (the plain block at contrast 1e2: {pa} to {pb_} from {low[0]['n']}^3 to "
                         f"{low[-1]['n']}^3, like n^{math.log(pb_ / pa) / math.log(low[-1]['n'] / low[0]['n']):.1f})")
            L.append(f"- {kind.upper()} {which}, contrast 1e4..8e7: " + "; ".join(parts) + grow + ".")
    ratio = [_its_of(r, "split", "tight") / _its_of(r, "rigidB", "tight") for r in rows
             if r["contrast"] > 1e7 and _its_of(r, "split", "tight") and _its_of(r, "rigidB", "tight")
             and _its_of(r, "split", "tight") < math.inf]
    if ratio:
        L.append(f"- At 8e7 the particle split needed {min(ratio):.0f}-{max(ratio):.0f} x the iterations of "
                 "`rigidB` (tight target, where both converged).")
    gain = [1.0 - _its_of(r, "rigidT", "tight") / _its_of(r, "rigid0", "tight") for r in rows
            if _its_of(r, "rigidT", "tight") and _its_of(r, "rigid0", "tight") and r["contrast"] >= 1e4]
    if gain:
        L.append(f"- The reference medium rebuilt from the deformed matrix's tangent (`rigidT`) takes "
                 f"{100 * min(gain):.0f}-{100 * max(gain):.0f} % off the tight counts of `rigid0` in the deformed cells.")
    ch = [r["answer"]["rel_dP33"] for r in rows if r.get("answer") and r["contrast"] > 1e7]
    ch4 = [r["answer"]["rel_dP33"] for r in rows if r.get("answer") and 1e3 < r["contrast"] < 1e5]
    ch2 = [r["answer"]["rel_dP33"] for r in rows if r.get("answer") and r["contrast"] < 1e3]
    L.append(f"- Change in the step's average-stress response dP33 from making the particles rigid: "
             f"{min(ch2):.1e}..{max(ch2):.1e} at 1e2, {min(ch4):.1e}..{max(ch4):.1e} at 1e4, "
             f"{min(ch):.1e}..{max(ch):.1e} at 8e7 (there the tight target's own accuracy, 1e-7): "
             "about 10 / contrast, so the rigid model is the 8e7 answer, not the 1e2 one."
             if ch and ch4 and ch2 else "- (answer change: not all contrasts measured)")
    big = sorted(r["rigid"]["setup_coarse_s"] for r in rows)
    if costs:
        parts = [f"{q['n']}^3 {(q['Z^T A Z'] + q['B0']) / (q['operator A'] + q['block preconditioner M0']):.2f} "
                 f"({(q['Z^T A Z'] + q['balanced B (B0 + coarse)']) / (q['operator A'] + q['block preconditioner M0']):.2f} "
                 "with the coarse space)" for q in costs]
        L.append("- Cost of an iteration relative to a plain one (operator + preconditioner, the cost table): "
                 + ", ".join(parts) + f". The coarse space costs 6 N_p operator applications and a 6 N_p "
                 f"Cholesky factor: median {big[len(big) // 2]:.2f} s, at most {big[-1]:.2f} s CPU here.")
    L += ["",
          "**Does it work?** *Flat in contrast: yes.* With every particle an exact rigid body the Newton "
          "system no longer contains the particle modulus: the counts at 1e4 and 8e7 agree within a few "
          "iterations, SC and BCC, at rest and deformed (and at 1e2, where the rigid model is no longer "
          "the answer), while the plain block needs thousands of iterations or does not converge at 8e7 "
          "and the particle split several times more (bullets above). *At rest <= ~200:* "
          + _rest_sentence(rows) + " *Bounded when deformed: in contrast yes, in the grid no*: the deformed counts "
          "grow faster than n (exponents above, beside those of the plain block at contrast 1e2), so the "
          "rigid space alone does not meet issue #21's <= 200 at 32^3 and 64^3. What is left has no "
          "particle modulus in it: an incompressible matrix around rigid inclusions on Q1-P0, whose "
          "near-null pressure band shrinks with h (bench/studies/SPECTRUM.md; issue #21's small-strain rows) - "
          "the likely cause, not measured here. Scaling the pressure block of the interface voxels up by "
          "their number of rigid corners (`rigidP`) makes it worse; rebuilding the reference medium from "
          "the deformed matrix's tangent (`rigidT`) helps a little (bullet above) without changing the "
          "growth. "
          "The exact coarse space on the 6 N_p rigid unknowns adds nothing measurable (`rigid0` = "
          "`rigidB` within a few iterations): once the particles' deformation modes are gone, the "
          "rigid motions are no outliers of the fictitious-extension preconditioner B0, whose rigid "
          "block (the least-squares rigid fit of the FFT response to the net force and torque) is "
          "already close to exact; the package needs no coarse factorization. Verdict: the rigid "
          "elimination is the treatment of the particles to put in the package (it removes the "
          "contrast and the particles' pressures; an iteration is one plain iteration plus O(particle "
          "nodes) gathers); the grid "
          "growth that is left belongs to the pressure space, the next target of issue #21.",
          "",
          "**What it takes in the package.** (1) `fftmre/solver/rigid.py`: the map x = Z xi and its "
          "transpose, the spreading W and the rigid fit W^T (the numba kernels of this study, beside "
          "`rigid_remainder` in fftmre/discretization/fe/particle_split.py), the dropped pressures; built from "
          "`RigidClusters` at each Newton state (y = current node offsets). (2) `CellProblem` "
          "(fftmre/solver/increment.py): a rigid mode whose `apply`, `apply_preconditioner` and `metric` "
          "act on xi (Z^T A Z, W^T M0 W), and `newton_solve` maps the step back, x = x_jump + Z xi with "
          "x_jump = -jump (X - X_c) on the particles (what the split already does); the line search's "
          "finite rotation (`RigidClusters.correction`) then keeps the particles exactly rigid, so their "
          "stress is zero and their residual is the constraint force. (3) Norms and the stress control "
          "on the reduced residual Z^T R (net force and torque per particle; the Fbar rows include "
          "- sum r (X - X_c)^T, the particles' multiplier stress), and `Result.P` from the same average; "
          "the round-off floor 50 eps x contrast on the tolerance goes away. (4) The choice from the "
          "scene: rigid above a contrast of ~1e6 (answer change ~1e-5), the plain block below. (5) Not "
          "covered here: particles sharing nodes (gaps below a voxel: merge them into one body, or "
          "keep them deformable), percolating clusters, the `fourier` scheme (no nodes), and the "
          "field-coupled system (phi unknowns pass through Z unchanged; untested).",
          ""]
    return L


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="SC, 12^3 and 16^3, contrasts 1e2 and 8e7")
    ap.add_argument("--kind", default="sc")
    ap.add_argument("--grids", default="12,16,24")
    ap.add_argument("--contrasts", default=",".join(f"{c:g}" for c in CONTRASTS))
    ap.add_argument("--part", default="rest,deformed,cost")
    ap.add_argument("--maxiter", type=int, default=4000)
    ap.add_argument("--methods", default=",".join(METHODS), help="a subset of " + ",".join(METHODS))
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    command = "python -m bench.studies.rigid_coarse " + " ".join(argv if argv is not None else sys.argv[1:])
    data = load_json(RESULTS)
    if not a.report_only:
        grids = [12, 16] if a.quick else [int(v) for v in a.grids.split(",")]
        contrasts = [1e2, 7.94e7] if a.quick else [float(v) for v in a.contrasts.split(",")]
        for which in a.part.split(","):
            if which == "cost":
                c = [costs(a.kind, n) for n in grids]
                data = load_json(RESULTS)
                data["costs"] = [q for q in data.get("costs", []) if (q["kind"], q["n"]) not in
                                 {(v["kind"], v["n"]) for v in c}] + c
                store_results(data, RESULTS)
                continue
            for n in grids:
                for c in contrasts:
                    r = measure(a.kind, n, c, which, a.maxiter, methods=a.methods.split(","))
                    data = load_json(RESULTS)  # another run may have stored rows meanwhile
                    rows = data.setdefault("rows", [])
                    key = (r["kind"], r["n"], r["contrast"], r["which"])
                    old = [q for q in rows if (q["kind"], q["n"], q["contrast"], q["which"]) == key]
                    if old:  # a run of some methods only keeps the others' results
                        old[0]["results"].update(r["results"])
                        r = {**old[0], **r, "results": old[0]["results"]}
                    rows[:] = [q for q in rows if (q["kind"], q["n"], q["contrast"], q["which"]) != key] + [r]
                    store_results(data, RESULTS)
    write_report(data, command)
    print(f"wrote {REPORT}")


if __name__ == "__main__":
    sys.exit(main())
