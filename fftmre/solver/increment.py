"""One increment: the Newton-Krylov solve of the discrete cell problem.

Unknowns x = (u, p, f): the periodic displacement fluctuation u (3 per node),
one pressure p per incompressible voxel and the free components f of the
average deformation gradient. The residual is the gradient of the discrete
augmented Lagrangian

    L = sum_e [ sum_q w_q W(F_q) - p_e (Jbar_e - 1) + gamma_e/2 (Jbar_e - 1)^2 ] - N P_app : Fbar,
    F_q = Fbar + grad_q u,   Jbar_e = sum_q w_q det F_q,

    R_u = G^T (w P),   R_p = -(Jbar - 1),   R_f = N (<P> - P_app) on the free components,

and each Newton step solves the symmetric saddle-point system A dx = -R with
preconditioned MINRES, A being the exact linearization of R. Norms of R are
taken in the preconditioner metric and divided by N mu0: they are strains,
independent of grid size, matrix stiffness and stiffness contrast.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..materials import neohooke as nh
from .errors import NewtonFailure
from .krylov import cg, minres


class CellProblem:
    """Fields, residual, tangent operator and preconditioner of one RVE on one discretization."""

    def __init__(self, disc, model, precond, mu0=1.0, mixed=True):
        self.disc = disc
        self.grid = disc.grid
        self.model = model
        self.precond = precond
        self.mu0 = float(mu0)
        g = self.grid
        nv, nq = g.n_voxels, disc.nq
        self.nv, self.nq = nv, nq
        self.w = disc.weights
        # state
        self.u = g.empty_real(3)
        self.u[...] = 0.0
        self.p = model.rest_pressure()
        self.Fbar = np.eye(3)
        # work arrays (allocated once)
        self.F = np.empty((nv, nq, 3, 3))
        self.P = np.empty_like(self.F)
        self.dF = np.empty_like(self.F)
        self.dP = np.empty_like(self.F)
        self.Jbar = np.ones(nv)
        self.dc = np.zeros(nv)
        self.zu = g.empty_real(3)
        self.inc = model.inc_vox
        # mixed: pressures are Krylov unknowns beside u, a symmetric saddle point solved by MINRES;
        # otherwise (and without incompressible phases) the system is SPD and CG is used, the
        # pressures being augmented-Lagrangian multipliers updated between converged Newton solves
        self.has_constraint = self.inc.size > 0
        self.has_p = self.has_constraint and mixed
        self._zero_p = np.zeros(nv)
        self.set_control(np.zeros((3, 3), bool), np.zeros((3, 3)))

    # -- control -----------------------------------------------------------
    def set_control(self, free, P_target):
        """free[i,j]: Fbar_ij is unknown and <P>_ij = P_target_ij is imposed."""
        self.free = np.asarray(free, bool)
        self.free_idx = np.flatnonzero(self.free.ravel())
        self.nf = self.free_idx.size
        self.P_target = np.asarray(P_target, float)
        nv = self.nv
        npr = nv if self.has_p else 0
        self.slices = (slice(0, 3 * nv), slice(3 * nv, 3 * nv + npr), slice(3 * nv + npr, 3 * nv + npr + self.nf))
        self.size = 3 * nv + npr + self.nf
        self.Cff_inv = self.precond.macro_inverse(self.free_idx) / nv

    @property
    def gauge(self):
        """The mean pressure is undetermined when Fbar is fully prescribed and every phase is incompressible."""
        return self.nf == 0 and self.model.all_incompressible

    # -- residual ----------------------------------------------------------
    def evaluate(self, u, p, Fbar):
        """Stress, residual and its norms at a state. Returns (R, info dict)."""
        F = self.F
        self.disc.gradient(u, F)
        F += Fbar
        Fp = F.reshape(-1, 3, 3)
        P = self.P.reshape(-1, 3, 3)
        self.model.stress(Fp, p, P, self.Jbar)
        R = np.zeros(self.size)
        ru = R[self.slices[0]].reshape(3, *self.grid.shape)
        self.disc.divergence(self.P, ru)
        Pbar = self.disc.mean(self.P)
        if self.has_p:
            rp = R[self.slices[1]]
            rp[self.inc] = -(self.Jbar[self.inc] - 1.0)
        dPf = (Pbar - self.P_target).ravel()[self.free_idx]
        R[self.slices[2]] = self.nv * dPf
        return R, {"Pbar": Pbar, "dP_free": dPf}

    def norms(self, R, MR):
        """Dimensionless norms of the residual: equilibrium (rms strain), |J-1|max, stress BC."""
        s = self.slices
        n = self.nv * self.mu0
        eu = math.sqrt(max(float(R[s[0]] @ MR[s[0]]), 0.0) / n)
        ej = float(np.abs(self.Jbar[self.inc] - 1.0).max()) if self.has_constraint else 0.0
        ef = float(np.abs(R[s[2]]).max()) / (self.nv * self.mu0) if self.nf else 0.0
        merit = max(float(R @ MR), 0.0) / n
        return eu, ej, ef, merit

    # -- linear operator ---------------------------------------------------
    def apply(self, x, dFbar_given=None):
        """A x: the linearized residual (state of the last :meth:`evaluate`)."""
        s = self.slices
        du = x[s[0]].reshape(3, *self.grid.shape)
        dp = x[s[1]] if self.has_p else self._zero_p
        dFbar = np.zeros(9)
        dFbar[self.free_idx] = x[s[2]]
        dFbar = dFbar.reshape(3, 3)
        if dFbar_given is not None:
            dFbar = dFbar + dFbar_given
        self.disc.gradient(du, self.dF)
        self.dF += dFbar
        self.model.tangent_apply(self.F.reshape(-1, 3, 3), self.p, self.Jbar, self.dF.reshape(-1, 3, 3),
                                 dp, self.dP.reshape(-1, 3, 3), self.dc)
        y = np.zeros(self.size)
        self.disc.divergence(self.dP, y[s[0]].reshape(3, *self.grid.shape))
        if self.has_p:
            y[s[1]][self.inc] = -self.dc[self.inc]
        if self.nf:
            y[s[2]] = self.nv * self.disc.mean(self.dP).ravel()[self.free_idx]
        return y

    def apply_preconditioner(self, r):
        s = self.slices
        z = np.empty_like(r)
        self.precond.apply_u(r[s[0]].reshape(3, *self.grid.shape), self.zu)
        z[s[0]] = self.zu.ravel()
        if self.has_p:
            self.precond.apply_p(r[s[1]], z[s[1]])
            if self.gauge:  # keep the Krylov space off the undetermined mean pressure
                z[s[1]] -= z[s[1]].mean()
        z[s[2]] = self.Cff_inv @ r[s[2]]
        return z


class NewtonOptions:
    """Tolerances and bounds of the Newton-Krylov solve (all dimensionless)."""

    def __init__(self, tol=1e-8, tol_J=1e-6, max_newton=30, krylov_tol_max=1e-2, max_krylov=2000,
                 line_search=8, stagnation=4):
        self.tol = float(tol)
        self.tol_J = float(tol_J)
        self.max_newton = int(max_newton)
        self.krylov_tol_max = float(krylov_tol_max)
        self.max_krylov = int(max_krylov)
        self.line_search = int(line_search)
        self.stagnation = int(stagnation)


def _worst_voxel(problem, values):
    i = int(np.argmax(values))
    return tuple(int(v) for v in np.unravel_index(i, problem.grid.shape))


def newton_solve(problem, F_target, opts, log=None):
    """Solve one increment in place: problem.u, p, Fbar move to the converged state.

    F_target: (3, 3) average deformation gradient; its prescribed (non-free) components are
    imposed, the free ones are a start value. Returns a stats dict; raises NewtonFailure.
    """
    t0 = time.perf_counter()
    free = problem.free
    given = ~free
    # rounding floor: the stiffest phase's stress is only known to eps * its modulus
    floor = 50.0 * np.finfo(float).eps * problem.model.max_modulus / problem.mu0
    tol = max(opts.tol, floor)
    stats = {"newton": 0, "krylov": 0, "residual": [], "linear_rtol": []}
    Fbar = problem.Fbar.copy()
    best = math.inf
    stalled = 0
    for it in range(opts.max_newton + 1):
        R, info = problem.evaluate(problem.u, problem.p, Fbar)
        if not np.all(np.isfinite(R)):
            bad = ~np.isfinite(problem.P).all(axis=(1, 2, 3))
            vox = _worst_voxel(problem, bad) if bad.any() else None
            raise NewtonFailure("nonfinite", f"non-finite stress (voxel {vox})", it, vox)
        if problem.model.failed_points:
            raise NewtonFailure("return_map", f"the viscous return map did not converge at "
                                f"{problem.model.failed_points} points", it)
        MR = problem.apply_preconditioner(R)
        eu, ej, ef, merit = problem.norms(R, MR)
        jump = np.where(given, F_target - Fbar, 0.0)
        has_jump = bool(np.any(jump != 0.0))
        stats["residual"].append((eu, ej, ef))
        if log:
            log(f"  newton {it}: equilibrium {eu:.3e}  |J-1| {ej:.3e}  stress {ef:.3e}"
                + ("  (applying load)" if has_jump else ""))
        if (not has_jump and eu <= tol and ef <= tol and ej > opts.tol_J
                and problem.has_constraint and not problem.has_p):
            # equilibrium for the current multipliers: augmented-Lagrangian (Uzawa) update
            inc = problem.inc
            problem.p[inc] -= problem.model.gamma[inc] * (problem.Jbar[inc] - 1.0)
            stats["uzawa"] = stats.get("uzawa", 0) + 1
            best, stalled = math.inf, 0
            R, info = problem.evaluate(problem.u, problem.p, Fbar)
            MR = problem.apply_preconditioner(R)
            eu, ej, ef, merit = problem.norms(R, MR)
            if log:
                log(f"  multiplier update {stats['uzawa']}: equilibrium {eu:.3e}  stress {ef:.3e}")
        if not has_jump and eu <= tol and ej <= opts.tol_J and ef <= tol:
            problem.Fbar = Fbar
            stats["newton"] = it
            stats["time"] = time.perf_counter() - t0
            stats["norms"] = (eu, ej, ef)
            stats["Pbar"] = info["Pbar"]
            return stats
        if it == opts.max_newton:
            raise NewtonFailure("max_iterations",
                                f"no convergence in {opts.max_newton} Newton iterations "
                                f"(equilibrium {eu:.2e}, |J-1| {ej:.2e}, stress {ef:.2e})", it)
        # stagnation: the merit has not decreased for several iterations (once the load is applied)
        if has_jump:
            best = math.inf
        elif merit < 0.9 * best:
            best, stalled = merit, 0
        else:
            stalled += 1
            if stalled >= opts.stagnation:
                raise NewtonFailure("stagnation", f"Newton stagnated at equilibrium residual {eu:.2e} "
                                    f"(tolerance {tol:.1e})", it)
        # right-hand side: -R minus the linear response to the remaining prescribed jump
        b = -R
        if has_jump:
            b -= problem.apply(np.zeros(problem.size), dFbar_given=jump)
        if problem.gauge and problem.has_p:
            # the mean volume change cannot move when Fbar is fully prescribed: only the rest of
            # the constraint residual is in the range of the operator
            b[problem.slices[1]] -= b[problem.slices[1]].mean()
        Mb = problem.apply_preconditioner(b)
        eb = math.sqrt(max(float(b @ Mb), 0.0) / (problem.nv * problem.mu0))
        # inexact Newton forcing on an absolute scale: the rhs of a load jump is dominated by the
        # stiff particles' response, so a relative tolerance would mean nothing there
        e_ref = float(np.abs(jump).max()) if has_jump else eu
        target = max(0.1 * tol, min(opts.krylov_tol_max * e_ref, e_ref * e_ref))
        eta = min(0.5, target / max(eb, 1e-300))
        krylov = minres if problem.has_p else cg
        dx, kinfo = krylov(problem.apply, b, problem.apply_preconditioner, rtol=eta, maxiter=opts.max_krylov)
        stats["krylov"] += kinfo.iterations
        if log:
            log(f"    krylov: {kinfo.iterations} iterations, rtol {eta:.1e}, "
                f"{'converged' if kinfo.converged else 'NOT converged'} ({kinfo.residual / max(kinfo.initial, 1e-300):.1e})")
        stats["linear_rtol"].append(eta)
        if kinfo.breakdown:
            raise NewtonFailure("krylov", f"Krylov solver broke down: {kinfo.breakdown}", it)
        if not np.all(np.isfinite(dx)):
            raise NewtonFailure("nonfinite", "non-finite Newton correction", it)
        # line search: keep det F > 0 everywhere, and decrease the merit once the load is applied
        s = problem.slices
        du = dx[s[0]].reshape(3, *problem.grid.shape)
        dFf = np.zeros(9)
        dFf[problem.free_idx] = dx[s[2]]
        dFbar = dFf.reshape(3, 3) + jump
        u0, p0 = problem.u.copy(), problem.p.copy()
        alpha, accepted = 1.0, False
        Jmin_seen = None
        for _ in range(opts.line_search + 1):
            u_try = u0 + alpha * du
            p_try = p0 + alpha * dx[s[1]] if problem.has_p else p0
            F_try = Fbar + alpha * dFbar
            Rt, _ = problem.evaluate(u_try, p_try, F_try)
            J = np.empty(problem.F.shape[0] * problem.nq)
            nh.jacobians(problem.F.reshape(-1, 3, 3), J)
            Jmin_seen = float(J.min())
            ok = np.all(np.isfinite(Rt)) and Jmin_seen > 0.0 and not problem.model.failed_points
            if ok:
                if has_jump:
                    accepted = True
                    break
                mt = problem.norms(Rt, problem.apply_preconditioner(Rt))[3]
                if mt <= (1.0 - 1e-4 * alpha) * merit or alpha == 1.0 and mt <= merit:
                    accepted = True
                    break
            alpha *= 0.5
        if not accepted:
            if Jmin_seen is not None and Jmin_seen <= 0.0:
                Jall = np.empty(problem.F.shape[0] * problem.nq)
                nh.jacobians(problem.F.reshape(-1, 3, 3), Jall)
                vox = _worst_voxel(problem, -Jall.reshape(problem.nv, problem.nq).min(axis=1))
                raise NewtonFailure("negative_jacobian",
                                    f"every line-search step inverts an element (det F <= 0 near voxel {vox})",
                                    it, vox)
            # no sufficient decrease: take the shortest step and let stagnation detection decide
        problem.u[...] = u_try
        problem.p[...] = p_try
        Fbar = F_try
        if problem.gauge:
            _apply_gauge(problem, Fbar)
        stats.setdefault("alphas", []).append(alpha)
    raise AssertionError("unreachable")  # pragma: no cover


def _apply_gauge(problem, Fbar):
    """Shift the (undetermined) mean pressure so that the mean hydrostatic Cauchy stress is zero.

    Uses the stress of the last evaluation, which is the accepted line-search state.
    """
    Pbar = problem.disc.mean(problem.P)
    cof = np.empty_like(problem.dF)  # scratch: <J F^-T> is the response of <P> to a uniform pressure
    nh.cofactors(problem.F.reshape(-1, 3, 3), cof.reshape(-1, 3, 3))
    cbar = problem.disc.mean(cof)
    c = np.trace(Pbar @ Fbar.T) / np.trace(cbar @ Fbar.T)
    problem.p[problem.inc] += c
