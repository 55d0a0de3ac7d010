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

import inspect
import math
import time

import numpy as np

from ..materials import neohooke as nh
from .errors import NewtonFailure, Reason
from .krylov import KrylovInfo, cg, gmres, minres


class CellProblem:
    """Fields, residual, tangent operator and preconditioner of one RVE on one discretization.

    With a :class:`~fftmre.materials.magnetic_model.MagneticModel` the unknowns gain the nodal
    potential fluctuation phi (H_q = Hbar - grad_q phi) and the free components h of Hbar
    (B- or b-control); the residual of phi is G^T (w B), the gradient of the same energy, so the
    system stays symmetric: a minimum in u, a maximum in phi (MINRES).
    """

    def __init__(self, disc, model, precond, mu0=1.0, mixed=True, magnetic=None, magnetic_precond=None,
                 particle_split=False, pressure_filter=False, rigid_particles=False, pressure_stabilisation=0.0):
        self.disc = disc
        self.grid = g = disc.grid
        self.model = model
        self.precond = precond
        self.mu0 = float(mu0)
        nv, nq = g.n_voxels, disc.nq
        self.nv, self.nq = nv, nq
        self.w = disc.weights
        # state
        self.u = g.empty_real(3)
        self.u[...] = 0.0
        self.p = model.rest_pressure()
        self.Fbar = np.eye(3)
        self.Fbar_iterate = self.Fbar  # the average gradient of the current Newton iterate (newton_solve)
        # work arrays (allocated once)
        self.F = np.empty((nv, nq, 3, 3))
        self.P = np.empty_like(self.F)
        self._dF = self._dP = None  # per-point increments of the unfused operator, allocated on first use
        self.Jbar = np.ones(nv)
        self.dc = np.zeros(nv)
        self.zu = g.empty_real(3)
        self.inc = model.inc_vox
        self._inc_all = self.inc.size == self.nv  # every voxel constrained: no gather/scatter needed
        # mixed: pressures are Krylov unknowns beside u, a symmetric saddle point solved by MINRES;
        # otherwise (and without incompressible phases) the system is SPD and CG is used, the
        # pressures being augmented-Lagrangian multipliers updated between converged Newton solves
        self.has_constraint = self.inc.size > 0
        self.magnetic = magnetic
        self.has_phi = magnetic is not None
        self.has_p = self.has_constraint and (mixed or self.has_phi)  # a field makes it a saddle point anyway
        self._zero_p = np.zeros(nv)
        if self.has_phi:
            self.mprecond = magnetic_precond
            self.phi = g.empty_real(1)
            self.phi[...] = 0.0
            self.Hbar = np.zeros(3)
            self.H = np.empty((nv, nq, 1, 3))
            self.zphi = g.empty_real(1)
        # per-point dH, dB of the unfused coupled operator: allocated on first use like dF, dP (the fused
        # coupled operator never touches them: 2 x 24 bytes a point that a Q1 solve would hold unused)
        self._dH = self._dB = None
        self.P_offset = np.zeros((3, 3))  # <P> - <P_mech> of the last evaluation (lagged in the Jacobian)
        # fused operator (Q1 mechanics): one pass over the voxels, no per-point dF, dP fields; the
        # unfused path stays as the reference (self.fused = False)
        # under a field, when the discretization fuses the coupled operator too and the magnetic
        # tangent is the matrix-free action it compiles in
        if self.has_phi:
            self._fusable = bool(disc.fused_coupled) and bool(getattr(magnetic, "matrix_free", False))
        else:
            self._fusable = bool(disc.fused)
        self.fused = self._fusable
        self._nhc = np.zeros(nv * nq) if self._fusable else None  # mu J^-2/3 per point at the state
        # linearization point of a fused operator that recomputes F from it (Q1)
        self._u_lin = g.empty_real(3) if self._fusable and disc.fused_at_displacement else None
        self._Fbar_lin = np.eye(3)
        # stiff particles follow the rotation of a Newton direction, not its tangent: the scheme's
        # clusters on its nodes (fe/clusters.py), None without nodes or stiff clusters
        self.rigid = disc.rigid_clusters(model.ref_modulus.reshape(g.shape))
        # and of the fused coupled operator, which recomputes H = Hbar - G phi from these
        self._phi_lin = g.empty_real(1) if self._fusable and self.has_phi else None
        self._Hbar_lin = np.zeros(3)
        self.split = None
        self._pdiag_krylov = self._lock_scale = self._pdiag_src = self._rt = None
        if particle_split:
            self.use_particle_split()
        # jump-stabilised pressures (the scheme's pressure_jumps): the constraint rows gain -G p, on
        # every incompressible phase (jumps_all) or on the pressures the rigid bodies keep (jumps)
        self.jumps_delta = float(pressure_stabilisation) if self.has_p else 0.0
        self.jumps_all = self.jumps = None
        if self.jumps_delta:
            self.jumps_all = disc.pressure_jumps(model, self.jumps_delta, self.rigid)
            self.jumps = self.jumps_all
        self._gp = np.zeros(nv)  # G p at the last evaluated state
        self._gdp = np.zeros(nv)
        # Q1-P0's plane-checkerboard pressures: out of the pressure block (the scheme's pressure_filter);
        # with the jump term they are no null modes, and the filter would keep the Krylov space off them
        self.pfilter = None
        applicable = (mixed and self.has_constraint and self._inc_all and disc.has_spurious_pressures()
                      and precond.pressure_block == "diagonal" and self.jumps is None)
        if pressure_filter is True and not applicable:
            raise ValueError("pressure_filter=True needs discretization 'fe', incompressibility 'mixed', "
                             "pressure_block 'diagonal', every phase incompressible, two even grid axes and "
                             "no pressure stabilisation (pressure_stabilisation=0)")
        if pressure_filter and applicable:
            self.pfilter = disc.pressure_filter(self.rigid)
        self.J_raw = 0.0  # max |Jbar - 1| of the last norms(), filtered modes included
        # coarse pressure correction (coarse_pressure): voxels of each incompressible phase, and the
        # inverse of the Schur complement on their uniform pressures (None: off)
        self._coarse_vox = [vox for _, mat, vox, _ in model.phases if mat.incompressible and len(vox)]
        self._coarse_C = None
        self.coarse_on = False
        self.bodies = None  # the particles as exact rigid bodies (use_rigid_bodies)
        self.rigid_reason = None
        self.set_control(np.zeros((3, 3), bool), np.zeros((3, 3)))
        self.use_rigid_bodies(rigid_particles)

    def use_rigid_bodies(self, mode=True):
        """Make every stiff cluster an exact rigid body in the Newton systems (True), never (False),
        or where the scene allows it (``"auto"``: :meth:`RigidBodies.unsupported` with auto=True);
        returns whether the bodies are in use (``self.bodies``; else ``self.rigid_reason`` says why).

        The discretization provides the space (its ``rigid_bodies`` factory,
        :mod:`fftmre.discretization.fe.rigid_bodies`). Raises ValueError for True where it cannot
        apply: no such space, the particle split, percolating clusters. Under a field the space is the
        identity on the magnetic unknowns (phi, free Hbar)."""
        if not (mode is True or mode is False or mode == "auto"):
            raise ValueError(f"rigid_particles must be 'auto', True or False, got {mode!r}")
        self.bodies, self.rigid_reason, self._rigid_tiles = None, None, None
        self.jumps = self.jumps_all
        if mode is False:
            return False
        factory = getattr(self.disc, "rigid_bodies", None)
        bodies = None
        if factory is None:
            why = f"the {self.disc.name!r} discretization has no rigid-body space (use discretization 'fe')"
        elif self.split is not None:
            why = "the particle split (particle_split=True) and rigid particles exclude each other"
        else:
            bodies = factory(self)
            why = bodies.unsupported(auto=mode == "auto")
        if why is None:
            self.bodies = bodies
            if self.jumps_all is not None:  # no term on faces to pressures the bodies drop
                self.jumps = self.jumps_all.without(bodies.free_J)
            if getattr(self.disc, "fused_tiles", None) is not None:
                # a voxel inside a body stays a rotation with zero stress, so it adds nothing to
                # Z^T A Z: the mechanical operator skips it (SC 20 %: a fifth of its cost)
                self._rigid_tiles = self.disc.fused_tiles(~bodies.inside.reshape(self.grid.shape))
            return True
        self.rigid_reason = why
        if mode == "auto":
            return False
        raise ValueError(f"rigid_particles=True: {why}; pass rigid_particles=False (or 'auto')")

    def newton_residual(self, u, p, Fbar, phi=None, Hbar=None):
        """:meth:`evaluate` with the residual in the Newton unknowns: Z^T R on the rigid bodies' space
        when they are in use (``info``'s average stresses then include the bodies' reactions)."""
        R, info = self.evaluate(u, p, Fbar, phi, Hbar)
        if self.bodies is not None:
            self.bodies.set_state(u, Fbar)
            R = self.bodies.reduce(R, info)
        return R, info

    def use_particle_split(self, on=True):
        """Precondition the Krylov solves with the particle split (ParticleSplit) or not; returns
        whether it is in use (it needs Q1 nodes and clusters stiffer than SPLIT_MIN_RATIO).

        The Newton norms keep the block-diagonal metric (:meth:`metric`), in which a particle's
        internal residual counts at the matrix's scale, so that its stress converges too."""
        self.split = self._lock_scale = self._pdiag_src = self._pdiag_krylov = self._rt = None
        if not on or self.rigid is None:
            return False
        g = self.grid
        split = self.disc.particle_split(self.rigid, self.model.ref_modulus.reshape(g.shape))
        if not split.n_clusters:
            return False
        self.split = split
        self._su = (g.empty_real(3), g.empty_real(3))
        # matrix voxels whose 8 nodes all move with clusters have no deformation of their own: their
        # J = 1 rows are (near-)dependent on the particles' rigid motions, pressure modes of eigenvalue
        # ~1/kappa (bench/studies/SPECTRUM.md); weighting them like particle voxels lifts them
        locked = split.locked_voxels() & self.model.incompressible_mask
        if locked.any():
            self._lock_scale = np.where(locked, float(split.kappa.max()), 1.0)
        return True

    @property
    def dF(self):
        if self._dF is None:
            self._dF = np.empty_like(self.F)
        return self._dF

    @dF.setter
    def dF(self, value):
        self._dF = value

    @property
    def dP(self):
        if self._dP is None:
            self._dP = np.empty_like(self.F)
        return self._dP

    @dP.setter
    def dP(self, value):
        self._dP = value

    @property
    def dH(self):
        if self._dH is None and self.has_phi:
            self._dH = np.empty_like(self.H)
        return self._dH

    @dH.setter
    def dH(self, value):
        self._dH = value

    @property
    def dB(self):
        if self._dB is None and self.has_phi:
            self._dB = np.empty((self.nv * self.nq, 3))
        return self._dB

    @dB.setter
    def dB(self, value):
        self._dB = value

    # -- control -----------------------------------------------------------
    def set_control(self, free, P_target, H_free=None, B_target=None, stress_measure="paper"):
        """free[i,j]: Fbar_ij is unknown and <P_mech>_ij = P_target_ij is imposed.

        H_free[k]: Hbar_k is unknown and <B>_k = B_target_k (a callable of Fbar for b-control).
        """
        self.free = np.asarray(free, bool)
        self.free_idx = np.flatnonzero(self.free.ravel())
        self.nf = self.free_idx.size
        self.P_target = np.asarray(P_target, float)
        self.H_free = np.zeros(3, bool) if H_free is None else np.asarray(H_free, bool)
        self.h_idx = np.flatnonzero(self.H_free)
        self.nh = self.h_idx.size if self.has_phi else 0
        self.B_target = B_target
        self.stress_measure = stress_measure
        # under a field the controlled averages (<P_mech>, a b-control target) are not derivatives of
        # the energy: their exact rows make the Newton system nonsymmetric (GMRES)
        self.nonsymmetric = self.has_phi and (self.nf > 0 or callable(B_target))
        self.model.symmetric_tangent = not self.nonsymmetric
        nv = self.nv
        sizes = [3 * nv, nv if self.has_p else 0, self.nf, nv if self.has_phi else 0, self.nh]
        ends = np.cumsum(sizes)
        # slices: 0 u, 1 p, 2 free Fbar, 3 phi, 4 free Hbar
        self.slices = tuple(slice(int(e - n), int(e)) for e, n in zip(ends, sizes))
        self.size = int(ends[-1])
        self.Cff_inv = self.precond.macro_inverse(self.free_idx) / nv
        if self.has_phi:
            self.Chh_inv = 1.0 / (nv * self.mprecond.mu_ref)

    @property
    def gauge(self):
        """The mean pressure is undetermined when Fbar is fully prescribed and every phase is incompressible."""
        return self.nf == 0 and self.model.all_incompressible

    def _B_target(self, Fbar):
        t = self.B_target
        return t(Fbar) if callable(t) else np.asarray(t, float)

    # -- residual ----------------------------------------------------------
    def evaluate(self, u, p, Fbar, phi=None, Hbar=None):
        """Stress, residual and its norms at a state. Returns (R, info dict)."""
        F = self.F
        self.disc.gradient(u, F)
        F += Fbar
        Fp = F.reshape(-1, 3, 3)
        P = self.P.reshape(-1, 3, 3)
        self.model.stress(Fp, p, P, self.Jbar)
        if self._u_lin is not None:
            self._u_lin[...] = u
            self._Fbar_lin = np.array(Fbar, dtype=float)
        if self._fusable:
            nh.isochoric_factor(Fp, self.model.nh_modulus, self.nq, self._nhc)
        R = np.zeros(self.size)
        s = self.slices
        info = {}
        if self.has_phi:
            phi = self.phi if phi is None else phi
            Hbar = self.Hbar if Hbar is None else Hbar
            Pmech_bar = self.disc.mean(self.P)
            self.disc.gradient(phi, self.H)
            np.subtract(Hbar, self.H, out=self.H)
            self.magnetic.evaluate(Fp, self.H.reshape(-1, 3), P)
            if self._phi_lin is not None:
                self._phi_lin[...] = phi
                self._Hbar_lin = np.array(Hbar, dtype=float)
            B = self.magnetic.B
            self.disc.divergence(B.reshape(self.nv, self.nq, 1, 3), R[s[3]].reshape(1, *self.grid.shape))
            Bbar = np.tensordot(self.w, B.reshape(self.nv, self.nq, 3).mean(axis=0), axes=(0, 0))
            info["Bbar"] = Bbar
            info["Hbar"] = np.array(Hbar)
        ru = R[s[0]].reshape(3, *self.grid.shape)
        self.disc.divergence(self.P, ru)
        Pbar = self.disc.mean(self.P)
        if self.has_phi:
            self._lin = (np.array(Fbar, float), Bbar)
            info["Pmech"] = self._mechanical_measure(Pbar, Pmech_bar, Fbar, Bbar)
            self.P_offset = Pbar - info["Pmech"]
        else:
            info["Pmech"] = Pbar
            self.P_offset = np.zeros((3, 3))
        info["Pbar"] = Pbar
        if self.has_p:
            rp = R[s[1]]
            rp[self.inc] = -(self.Jbar[self.inc] - 1.0)
            if self.jumps is not None:
                rp -= self.jumps.apply(p, self._gp)
        dPf = (info["Pmech"] - self.P_target).ravel()[self.free_idx]
        R[s[2]] = self.nv * dPf
        info["dP_free"] = dPf
        if self.nh:
            dB = (self._B_target(Fbar) - Bbar)[self.h_idx]
            R[s[4]] = self.nv * dB
            info["dB_free"] = dB
        return R, info

    def _mechanical_measure(self, Pbar, Pmech_bar, Fbar, Bbar):
        """The average stress the mechanical control acts on (docs/physics.md section 6)."""
        if self.stress_measure == "paper":
            return Pmech_bar
        # "danas": total average stress minus the Maxwell stress of bbar in the surrounding vacuum
        return Pbar - _vacuum_maxwell(Fbar, Bbar)

    def norms(self, R, MR):
        """Dimensionless norms of the residual: equilibrium (rms strain and field), |J-1|max, averages."""
        if self.bodies is not None:
            return self.bodies.norms(R, MR)
        s = self.slices
        n = self.nv * self.mu0
        eu = float(R[s[0]] @ MR[s[0]])
        if self.has_phi:
            eu += float(R[s[3]] @ MR[s[3]])
        eu = math.sqrt(max(eu, 0.0) / n)
        ej = float(np.abs(self.constraint_error()[self.inc]).max()) if self.has_constraint else 0.0
        self.J_raw = ej
        if self.pfilter is not None:
            # the constraint is enforced where the filtered pressure acts; plane checkerboards of
            # J - 1 (zero on every 2x2 block of a plane) are left to the discretization
            ej = float(np.abs(self.pfilter.controlled(self.precond.pdiag, self.Jbar - 1.0)).max())
        ef = float(np.abs(R[s[2]]).max()) / (self.nv * self.mu0) if self.nf else 0.0
        if self.nh:
            ef = max(ef, float(np.abs(R[s[4]]).max()) / self.nv)
        merit = max(float(R @ MR), 0.0) / n
        return eu, ej, ef, merit

    def constraint_error(self):
        """(n_voxels,) what the constraint rows ask to vanish at the last evaluated state: Jbar - 1,
        plus G p with stabilised pressures (then J - 1 = -G p is the discrete incompressibility,
        zero on the average over each connected stabilised region)."""
        e = self.Jbar - 1.0
        if self.jumps is not None:
            e += self._gp
        return e

    # -- linear operator ---------------------------------------------------
    def apply(self, x, dFbar_given=None, dHbar_given=None, out=None):
        """A x: the linearized residual (state of the last :meth:`evaluate`); into ``out`` if given."""
        s = self.slices
        du = x[s[0]].reshape(3, *self.grid.shape)
        dp = x[s[1]] if self.has_p else self._zero_p
        dFbar = np.zeros(9)
        dFbar[self.free_idx] = x[s[2]]
        dFbar = dFbar.reshape(3, 3)
        if dFbar_given is not None:
            dFbar = dFbar + dFbar_given
        if self.fused and self.has_phi:
            return self._apply_fused_coupled(x, du, dp, dFbar, dHbar_given, out)
        if self.fused:
            return self._apply_fused(x, du, dp, dFbar, out)
        self.disc.gradient(du, self.dF)
        self.dF += dFbar
        self.model.tangent_apply(self.F.reshape(-1, 3, 3), self.p, self.Jbar, self.dF.reshape(-1, 3, 3),
                                 dp, self.dP.reshape(-1, 3, 3), self.dc)
        if out is None:
            y = np.zeros(self.size)
        else:
            y = out
            y[...] = 0.0
        if self.has_phi:
            dPmech_bar = self.disc.mean(self.dP)
            dHbar = np.zeros(3)
            dHbar[self.h_idx] = x[s[4]]
            if dHbar_given is not None:
                dHbar = dHbar + dHbar_given
            self.disc.gradient(x[s[3]].reshape(1, *self.grid.shape), self.dH)
            np.subtract(dHbar, self.dH, out=self.dH)
            self.magnetic.tangent_apply(self.dF.reshape(-1, 3, 3), self.dH.reshape(-1, 3),
                                        self.dP.reshape(-1, 3, 3), self.dB)
            self.disc.divergence(self.dB.reshape(self.nv, self.nq, 1, 3), y[s[3]].reshape(1, *self.grid.shape))
            dBbar = np.tensordot(self.w, self.dB.reshape(self.nv, self.nq, 3).mean(axis=0), axes=(0, 0))
            if self.nh:
                dBt = _directional(self._B_target, self._lin[0], dFbar) if callable(self.B_target) else 0.0
                y[s[4]] = self.nv * (dBt - dBbar)[self.h_idx]
        self.disc.divergence(self.dP, y[s[0]].reshape(3, *self.grid.shape))
        if self.has_p:
            self._pressure_rows(y[s[1]], dp)
        if self.nf:
            if not self.has_phi:
                dPc = self.disc.mean(self.dP)
            elif self.stress_measure == "paper":
                dPc = dPmech_bar
            else:
                Fb, Bb = self._lin
                dPc = self.disc.mean(self.dP) - _directional(lambda F, B: _vacuum_maxwell(F, B), Fb, dFbar,
                                                             Bb, dBbar)
            y[s[2]] = self.nv * dPc.ravel()[self.free_idx]
        return y

    def _apply_fused(self, x, du, dp, dFbar, out=None):
        """:meth:`apply` for mechanics on a discretization with a fused operator (same result)."""
        s = self.slices
        y = np.empty(self.size) if out is None else out
        laws = self.model.voxel_laws(self.Jbar, self.p)
        yu = y[s[0]].reshape(3, *self.grid.shape)
        if self._u_lin is not None:  # Q1: F recomputed from the nodal u
            dPbar = self.disc.fused_apply(self._u_lin, self._Fbar_lin, self._nhc, du, dFbar, laws, dp, yu, self.dc,
                                          tiles=self._rigid_tiles)
        else:
            dPbar = self.disc.fused_apply(self.F, self._nhc, du, dFbar, laws, dp, yu, self.dc)
        if self.has_p:
            self._pressure_rows(y[s[1]], dp)
        if self.nf:
            y[s[2]] = self.nv * dPbar.ravel()[self.free_idx]
        return y

    def _apply_fused_coupled(self, x, du, dp, dFbar, dHbar_given=None, out=None):
        """:meth:`apply` under a field on a discretization with a fused coupled operator (same result)."""
        s = self.slices
        y = np.empty(self.size) if out is None else out
        dHbar = np.zeros(3)
        dHbar[self.h_idx] = x[s[4]]
        if dHbar_given is not None:
            dHbar = dHbar + dHbar_given
        laws = self.model.voxel_laws(self.Jbar, self.p)
        shape = self.grid.shape
        dPmech_bar, dPbar, dBbar = self.disc.fused_coupled_apply(
            self._u_lin, self._Fbar_lin, self._phi_lin, self._Hbar_lin, self._nhc, self.magnetic.S, du, dFbar,
            x[s[3]].reshape(1, *shape), dHbar, laws, dp, y[s[0]].reshape(3, *shape), y[s[3]].reshape(1, *shape),
            self.dc)
        if self.has_p:
            self._pressure_rows(y[s[1]], dp)
        if self.nh:
            dBt = _directional(self._B_target, self._lin[0], dFbar) if callable(self.B_target) else 0.0
            y[s[4]] = self.nv * (dBt - dBbar)[self.h_idx]
        if self.nf:
            if self.stress_measure == "paper":
                dPc = dPmech_bar
            else:
                Fb, Bb = self._lin
                dPc = dPbar - _directional(lambda F, B: _vacuum_maxwell(F, B), Fb, dFbar, Bb, dBbar)
            y[s[2]] = self.nv * dPc.ravel()[self.free_idx]
        return y

    def _pressure_rows(self, yp, dp):
        """yp = -dc on the constrained voxels (the linearized J = 1 rows), 0 elsewhere; minus G dp
        with stabilised pressures."""
        if self._inc_all:  # no gather/scatter
            np.negative(self.dc, out=yp)
        else:
            yp[...] = 0.0
            yp[self.inc] = -self.dc[self.inc]
        if self.jumps is not None:
            yp -= self.jumps.apply(dp, self._gdp)

    def metric(self, r, out=None):
        """The block-diagonal preconditioner M0 r, which defines the Newton norms (:meth:`norms`); with
        rigid bodies its restriction to their space (``RigidBodies.metric``), on reduced vectors."""
        if self.bodies is not None:
            return self.bodies.metric(r, out)
        return self._block_preconditioner(r, out, coarse=False)

    @property
    def coarse_applicable(self):
        """Whether :meth:`coarse_pressure` can act: mechanics with pressure unknowns (mixed), free
        Fbar components (otherwise the uniform pressure is the gauge) and no field (whose potential
        makes the displacement block indefinite); not with rigid bodies, whose reduced unknowns keep no
        pressure inside the particles (the stiff phase has no mean pressure of its own to correct)."""
        return (self.has_p and not self.has_phi and not self.gauge and bool(self._coarse_vox)
                and self.bodies is None)

    def coarse_pressure(self, maxiter=50, log=None):
        """Add to the Krylov preconditioner's pressure block the exact inverse of the Schur complement
        on the uniform pressure of each incompressible phase, at the current linearization:

            M_p = D^-1 + Z (Z^T S Z)^-1 Z^T,   S = B A^-1 B^T,

        Z the phase indicators, A the (u, Fbar) block, B the pressure rows. The local scaling D^-1 sees
        each voxel's own stiffness; a phase's mean pressure may be resisted instead by a stiffer
        phase: in an incompressible laminate at contrast 8e7 compressed normal to its layers the
        matrix's mean pressure can change its volume only by stretching the stiff layers in plane
        (the lateral stretch is shared), and Z^T S Z is 1e-6 of what D^-1 assumes. That one isolated
        eigenvalue, 1e-14 of the largest, is beyond any Krylov method in float64 (MINRES stalls at
        the start residual, and |J - 1| with it); with the coarse term it is gone (a 4x4x8 such
        laminate compressed to F33 = 0.9, the stalled Newton system: MINRES 450 iterations without
        progress before, 19 iterations to 2e-5 after).
        Costs one CG solve on A per phase (a few iterations unless the phases interlock), so it is
        switched on only after a Krylov solve that made no progress (:func:`newton_solve`) and
        updated at every Newton step from then on; those steps' Krylov solves then go to COARSE_ETA,
        since an inexact step leaves the iterate off along the mode, where Newton's quadratic terms are
        large (the same laminate in two increments stalls again in the second with the usual forcing,
        converges in 4 Newton steps with COARSE_ETA). The Newton norms (:meth:`metric`) do not use it.
        Returns whether the correction is in force: only where a mean-pressure mode is near-singular
        (COARSE_RATIO)."""
        self._coarse_C = None
        if not self.coarse_applicable:
            return False
        s1 = self.slices[1]

        def A_q(v):
            x = v.copy()
            x[s1] = 0.0
            y = self.apply(x)
            y[s1] = 0.0
            return y

        def M_q(r):
            x = r.copy()
            x[s1] = 0.0
            z = self._block_preconditioner(x, coarse=False)
            z[s1] = 0.0
            return z

        k = len(self._coarse_vox)
        g, y = [], []
        for vox in self._coarse_vox:
            x = np.zeros(self.size)
            x[s1][vox] = 1.0
            gi = self.apply(x)
            gi[s1] = 0.0
            yi, info = cg(A_q, gi, M_q, rtol=1e-6, maxiter=maxiter)
            if info.breakdown or not np.all(np.isfinite(yi)):
                if log:
                    log(f"    coarse pressure: CG on the displacement block failed ({info.breakdown or 'non-finite'})")
                return False
            g.append(gi)
            y.append(yi)
        Sc = np.array([[float(g[i] @ y[j]) for j in range(k)] for i in range(k)])
        Sc = 0.5 * (Sc + Sc.T)
        w, V = np.linalg.eigh(Sc)
        if not np.all(np.isfinite(w)) or w.min() <= 1e-12 * max(w.max(), 0.0):
            return False
        # what the local scaling assumes on the same modes: Z^T diag(1/pdiag) Z; their ratio is the
        # preconditioned eigenvalue of each mean-pressure mode
        d = np.array([float((1.0 / self.precond.pdiag.ravel()[vox]).sum()) for vox in self._coarse_vox])
        ratio = float(np.linalg.eigvalsh(Sc / np.sqrt(np.outer(d, d))).min())
        if log:
            log(f"    coarse pressure: the phases' mean pressures at {ratio:.1e} of the local scaling")
        if not ratio < COARSE_RATIO:  # no near-singular mean-pressure mode: nothing to mend
            return False
        self._coarse_C = (V / w) @ V.T
        return True

    def apply_preconditioner(self, r, out=None):
        """M r for the Krylov solver (into ``out`` if given, which must not be ``r``): the block-diagonal
        M0 of :meth:`metric`, or with stiff clusters its particle split (ParticleSplit), applied in the
        variables (du + E dFbar, dp, dFbar) as T^-1 M~ T^-T. With rigid bodies: :meth:`metric`."""
        if self.bodies is not None:
            return self.bodies.metric(r, out)
        if self.split is None:
            return self._block_preconditioner(r, out)
        s, sp = self.slices, self.split
        nf = self.nf
        if self._rt is None or self._rt.size != r.size:  # the free Fbar components set its size
            self._rt = np.empty_like(r)
        rt = self._rt
        rt[...] = r
        ru = r[s[0]].reshape(3, -1)
        if nf:
            rt[s[2]] -= sp.moments(ru).ravel()[self.free_idx]
        pdiag = None
        if self._lock_scale is not None:
            if self._pdiag_src is not self.precond.pdiag:  # rebuilt by update_reference
                self._pdiag_src = self.precond.pdiag
                self._pdiag_krylov = self.precond.pdiag * self._lock_scale
            pdiag = self._pdiag_krylov
        z = self._block_preconditioner(rt, out, pdiag=pdiag)
        zu = z[s[0]].reshape(3, -1)
        sp.apply(self.precond, ru, zu, self._su)
        if nf:
            G = np.zeros(9)
            G[self.free_idx] = z[s[2]]
            sp.add_affine(G.reshape(3, 3), zu)
        return z

    def _block_preconditioner(self, r, out=None, pdiag=None, coarse=True):
        s = self.slices
        z = np.empty_like(r) if out is None else out
        zu = z[s[0]].reshape(3, *self.grid.shape)
        if zu.ctypes.data % 64 == 0:  # the inverse FFT writes the block in place (aligned like its plan)
            self.precond.apply_u(r[s[0]].reshape(3, *self.grid.shape), zu)
        else:
            self.precond.apply_u(r[s[0]].reshape(3, *self.grid.shape), self.zu)
            zu[...] = self.zu
        if self.has_p:
            if self.jumps is not None:
                self.jumps.precondition(r[s[1]], z[s[1]], self.precond.pdiag if pdiag is None else pdiag,
                                        self.precond.Sinv if self.precond.pressure_block == "spectral" else None)
            else:
                self.precond.apply_p(r[s[1]], z[s[1]], pdiag)
            if self.pfilter is not None:
                self.pfilter.correct(self.precond.pdiag if pdiag is None else pdiag, r[s[1]], z[s[1]])
            if self.gauge:  # keep the Krylov space off the undetermined mean pressure
                z[s[1]] -= z[s[1]].mean()
            if coarse and self._coarse_C is not None:
                rp, zp = r[s[1]], z[s[1]]
                t = self._coarse_C @ np.array([rp[vox].sum() for vox in self._coarse_vox])
                for vox, ti in zip(self._coarse_vox, t):
                    zp[vox] += ti
        z[s[2]] = self.Cff_inv @ r[s[2]]
        if self.has_phi:
            self.mprecond.apply(r[s[3]], self.zphi)
            z[s[3]] = self.zphi.ravel()
            z[s[4]] = self.Chh_inv * r[s[4]]
        return z


def _solve_in_metric(krylov, A, b, M, N, eta, maxiter, kw, passes=4, fallback=0.5):
    """Krylov iterations preconditioned with M until ||b - A x||_N <= eta ||b||_N.

    With the particle split, M weighs a particle's internal residual by 1/kappa, N (the Newton
    metric) at the matrix's scale: a solve converged in M's norm can leave residual forces inside
    the particles that make their stress wrong. Each pass solves for the correction of the current
    residual, its tolerance (in M's norm) scaled by how far the N-norm still is from the target.
    After ``fallback`` of the budget, the rest goes to N itself (the plain block preconditioner),
    started afresh: on a cell at rest the plain preconditioner can be far better than the split
    (random 20 % at 8e7, 20^3, first solve to 1e-8: 176 vs > 6000 iterations), on a deformed one far
    worse (SC 20 %, 8e7, 20 % compression: 28170 plain vs 11165 in all; bench/studies/PARTICLE_SPLIT.md)."""
    nb = math.sqrt(max(float(b @ N(b)), 0.0))
    total = KrylovInfo()
    total.initial = nb
    x, r, rt, P = None, b, eta, M
    budget = int(fallback * maxiter) if fallback else maxiter
    for _ in range(2 * passes):
        left = min(budget, maxiter) - total.iterations
        if left <= 0:
            if P is N or budget >= maxiter:
                break
            # from scratch: the residual the split leaves is what the plain preconditioner does worst
            # (random 20 %, 12^3, at rest: 341 iterations from zero, > 3000 from the split's iterate)
            P, budget, rt, x, r = N, maxiter, eta, None, b
            continue
        d, info = krylov(A, r, P, rtol=min(rt, 0.5), maxiter=left, **kw)
        total.iterations += info.iterations
        total.negative_curvature |= info.negative_curvature
        total.breakdown = info.breakdown
        total.ritz = info.ritz
        x = d if x is None else x + d
        r = b - A(x)
        nr = math.sqrt(max(float(r @ N(r)), 0.0))
        total.residual = nr
        if nr <= eta * nb or info.breakdown or not np.isfinite(nr):
            break
        if P is N:
            rt = eta * nb / nr
        else:
            reached = info.residual / info.initial if info.initial > 0 else 1.0
            rt = max(0.5 * reached * eta * nb / nr, 1e-14)
    total.converged = total.residual <= eta * nb
    return x, total


def _block_mask(problem, magnetic_block):
    """The unknowns of one block of the staggered coupling, in the Newton unknowns (the rigid
    bodies' space when they are in use: (u, bodies, p, Fbar) mechanical, (phi, Hbar) magnetic)."""
    if problem.bodies is not None:
        s, size, mag = problem.bodies.sl, problem.bodies.size, (4, 5)
    else:
        s, size, mag = problem.slices, problem.size, (3, 4)
    keep = np.zeros(size, bool)
    for k in (mag if magnetic_block else [k for k in range(len(s)) if k not in mag]):
        keep[s[k]] = True
    return keep


def _masked(op, keep):
    """The operator restricted to the unknowns kept, identity on the others."""
    def apply(x):
        y = op(np.where(keep, x, 0.0))
        return np.where(keep, y, x)
    return apply


def _vacuum_maxwell(Fbar, Bbar):
    """J sigma_M Fbar^-T: the Maxwell stress of bbar = Fbar <B> / J in vacuum, as a nominal stress (mu0 = 1)."""
    J = np.linalg.det(Fbar)
    b = Fbar @ Bbar / J
    sigma_M = np.outer(b, b) - 0.5 * (b @ b) * np.eye(3)
    return J * sigma_M @ np.linalg.inv(Fbar).T


def _directional(f, F, dF, B=None, dB=None, h=1e-30):
    """Directional derivative of a smooth matrix function by the complex step (exact to round-off)."""
    if B is None:
        return f(F + 1j * h * dF).imag / h
    return f(F + 1j * h * dF, B + 1j * h * dB).imag / h


class NewtonOptions:
    """Tolerances and bounds of the Newton-Krylov solve (all dimensionless)."""

    def __init__(self, tol=1e-8, tol_J=1e-6, max_newton=30, krylov_tol_max=1e-2, max_krylov=2000,
                 line_search=8, stagnation=4, forcing_power=2.0, forcing_power_coef=1.0, uzawa_ratio=0.0,
                 coupling="monolithic", gmres_memory=256e6, retry_krylov_tol_max=1e-4, rotation_update=True,
                 krylov_growth=4.0, uzawa_aitken=True, coarse_pressure=True):
        self.tol = float(tol)
        # switch the coarse pressure correction on after a Krylov solve without progress (CellProblem.coarse_pressure)
        self.coarse_pressure = bool(coarse_pressure)
        self.tol_J = float(tol_J)
        self.max_newton = int(max_newton)
        self.krylov_tol_max = float(krylov_tol_max)
        self.retry_krylov_tol_max = float(retry_krylov_tol_max)
        self.retry = False  # set by the stepping between a failed attempt and the end of its increment
        self.attempt = {}  # the statistics of the last Newton attempt (kept when it fails)
        self.deadline = None  # time.perf_counter() value after which no Newton iteration starts
        self.max_krylov = int(max_krylov)
        if not float(krylov_growth) >= 1.0:
            raise ValueError(f"krylov_growth must be a number >= 1 (1: a fixed max_krylov), got {krylov_growth!r}")
        # the bound of the next Krylov solve: starts at max_krylov, doubles (up to krylov_growth x
        # max_krylov) after a solve that stopped at it while still converging, and stays raised for
        # the rest of the solve (the increments after a hard one are as hard)
        self.krylov_cap = self.max_krylov
        self.krylov_cap_max = int(float(krylov_growth) * self.max_krylov)
        self.capped = []  # (iterations, residual ratio) of the solves that stopped at the bound, this attempt
        self.stalled = []  # the same of those that quit before it, without converging (no progress)
        self.line_search = int(line_search)
        self.stagnation = int(stagnation)
        self.forcing_power = float(forcing_power)
        self.forcing_power_coef = float(forcing_power_coef)
        self.uzawa_ratio = float(uzawa_ratio)
        self.uzawa_aitken = bool(uzawa_aitken)  # Aitken relaxation of the multiplier updates
        if coupling not in ("monolithic", "staggered"):
            raise ValueError(f"coupling must be 'monolithic' or 'staggered', got {coupling!r}")
        self.coupling = coupling
        self.gmres_memory = float(gmres_memory)
        self.rotation_update = bool(rotation_update)  # stiff particles rotate finitely along a step
        if coupling == "staggered":
            self.stagnation = max(self.stagnation, 8)  # each block's merit moves every other step


    def restart(self, n):
        """GMRES restart length for n unknowns: as long as the basis (one vector per iteration) fits in
        ``gmres_memory`` bytes, at least 40. The nonsymmetric part of the Newton systems is a few
        macroscopic rows, so unrestarted GMRES converges like MINRES; a short restart loses that
        (FCC under 50 mT at 6^3: GMRES(40) stalled at 1e-1 after 2000 iterations, GMRES(2000)
        converged in about 100)."""
        return int(min(self.max_krylov, max(40, self.gmres_memory // (8.0 * n))))


# a capped Krylov solve that got its residual below this fraction of its start was still converging:
# a longer one gives Newton a better step (SC 20 %, 8^3, contrast 1e5, 20 % compression: max_krylov
# 200 / 400 fail after 30 Newton steps at 1.3e-8 / 2.9e-8, 800 converges in 43 Newton / 29025 Krylov,
# 2000 in 20 / 16222); one that did not (MINRES stalled at 0.92-0.96 on near-contact and sub-voxel
# gaps, bench/STABILITY.md) would only spend the longer bound to the same end
KRYLOV_PROGRESS = 0.9
# coarse pressure correction (CellProblem.coarse_pressure): in force when a phase's mean pressure sits
# below COARSE_RATIO of the local scaling's estimate (1.4e-6 in the laminate at 8e7 compressed normal
# to its layers; O(0.1-1) where the matrix can deform around the particles), and the linear
# tolerance of the Newton steps while it is
COARSE_RATIO = 1e-3
COARSE_ETA = 1e-6


def _raise_krylov_cap(opts, kinfo, log=None):
    """Double ``opts.krylov_cap`` (up to ``krylov_cap_max``) after a solve stopped at it while converging;
    record an unconverged solve (iterations, residual reached / initial) for the error message, in
    ``opts.capped`` if it stopped at the bound, in ``opts.stalled`` if it quit before it."""
    if kinfo.converged or kinfo.negative_curvature or kinfo.breakdown:
        return
    reached = kinfo.residual / kinfo.initial if kinfo.initial > 0 else 1.0
    reached = reached if math.isfinite(reached) else math.inf
    if kinfo.iterations < opts.krylov_cap:  # MINRES quit a restart cycle that gained less than 10 %
        opts.stalled.append((kinfo.iterations, reached))
        return
    opts.capped.append((kinfo.iterations, reached))
    if opts.krylov_cap >= opts.krylov_cap_max:
        return
    if reached <= KRYLOV_PROGRESS:
        opts.krylov_cap = min(2 * opts.krylov_cap, opts.krylov_cap_max)
        if log:
            log(f"    krylov bound raised to {opts.krylov_cap} (the last solve stopped at {reached:.1e} of its start)")


def krylov_hint(capped, cap_max, stalled=()):
    """What the Krylov solves that did not converge in a failed Newton attempt say, for the error
    message ("" when none, or when the bound could still grow). One stalled solve (residual above
    KRYLOV_PROGRESS of its start at the bound, or one that quit before it for lack of progress) makes
    the attempt a stalled one.

    capped, stalled: [(iterations, residual reached / initial)] of the solves that stopped at their
    bound and of those that quit before it; cap_max: the largest bound.
    """
    if not capped and not stalled:
        return ""
    worst = max(r for _, r in [*capped, *stalled])
    its = max(k for k, _ in [*capped, *stalled])
    if stalled or worst > KRYLOV_PROGRESS:
        n = len(capped) + len(stalled)
        return (f"{n} Krylov solves of the last attempt stalled (residual still at {worst:.2g} of its start "
                f"after {its} iterations at worst): a near-singular Newton system, e.g. particles in or near "
                "contact or closer than a voxel, which longer solves do not mend; give the particles room or "
                "refine the grid, or ")
    if its >= cap_max:
        return (f"{len(capped)} Krylov solves of the last attempt stopped at their largest bound ({its} "
                f"iterations) while still converging (residual at {worst:.2g} of its start at worst): raise "
                "max_krylov or krylov_growth, or ")
    return ""


def _worst_voxel(problem, values):
    i = int(np.argmax(values))
    return tuple(int(v) for v in np.unravel_index(i, problem.grid.shape))


# safety factor of the round-off floor over the estimate c ~ 1 of equilibrium_floor
ROUNDOFF_FACTOR = 50.0


def equilibrium_floor(problem):
    """The round-off floor of the equilibrium and stress-control norms at the last evaluated state
    (dimensionless, the units of ``tol``); ``newton_solve`` uses ``max(tol, floor)``.

    The exact discrete solution, stored and evaluated in float64, does not give R = 0. Its state
    (u, p, Fbar) is only known to relative round-off eps ~ 2.2e-16, and each stress component is
    a sum of terms whose size is that of the stress and of the tangent reached, not of the
    result (at 8e7, P11 = 0 in a compressed stiff layer is the difference of two terms ~ 1e8
    matrix moduli): an error eps |F| in F changes P by eps C |F|, C ~ mu_max (1 + |F|^2); the
    pressure term p J F^-T is rounded to eps |p| |F|^2; and so to the largest of

        T = max(mu_max, max|p|) * max(1, max|F|)^2,  max|P|

    per point. These errors are uncorrelated from point to point. G^T (w P) gathers them into
    nodal forces of the same size, and the Newton norm (:meth:`CellProblem.norms`, the reference
    Green operator of modulus mu0, divided by N mu0) of such a white noise is sqrt(g) eps T / mu0
    with g ~ 0.25 the lattice Green function at the origin (the N and sqrt(N) cancel: the norm is
    an rms). The stress-control norm |<P> - P_target| / mu0 is smaller, eps T / mu0 / sqrt(N).

        floor = ROUNDOFF_FACTOR * eps * T / mu0

    with the factor 50 covering the sums of a few dozen terms per node (8 elements x their
    points) and their non-random part. At rest T = mu_max, the stiffest phase's modulus; it grows
    with the stretch and the pressure the load forces on the stiff phase. The voxels inside exact
    rigid bodies (:meth:`CellProblem.use_rigid_bodies`) are left out: their stress is not in the
    reduced residual Z^T R, so a rigid particle's modulus does not raise the floor."""
    eps = np.finfo(float).eps
    F, P, p, mod = problem.F, problem.P, problem.p, problem.model.ref_modulus
    if problem.bodies is not None:
        # a voxel inside a rigid body has no stress of its own in the Newton system (Z^T R), so
        # its modulus rounds nothing: the floor is that of the deformable voxels
        keep = ~problem.bodies.inside
        F, P, mod = F[keep], P[keep], mod[keep]
        p = p[keep] if p.size == keep.size else p
    fmax = max(1.0, float(np.abs(F).max())) if F.size else 1.0
    pmax = float(np.abs(p).max()) if p.size else 0.0
    T = max(float(mod.max()) if mod.size else 0.0, pmax) * fmax * fmax
    T = max(T, float(np.abs(P).max()) if P.size else 0.0)
    return ROUNDOFF_FACTOR * eps * T / problem.mu0


def augmentation_floor(problem):
    """The round-off floor the augmentation term of an incompressible phase adds (units of ``tol``).

    gamma (Jbar - 1) cof F, gamma = penalty x the phase's modulus, is one term per voxel whose
    Jbar - 1 is known to eps only: it is rounded to eps gamma |F|^2, and alike in every voxel of a
    uniform phase (a laminate layer), so that the stress-control rows see it undiminished. Below
    :func:`equilibrium_floor` wherever gamma_max <= 50 mu_max (the default penalty 50); above it a
    state may stall between the two (a laminate at 8e7 with penalty 1000), and ``newton_solve``
    accepts it at this floor instead of stopping on stagnation."""
    gamma = problem.model.gamma
    if not gamma.size:
        return 0.0
    fmax = max(1.0, float(np.abs(problem.F).max()))
    return np.finfo(float).eps * float(gamma.max()) * fmax * fmax / problem.mu0


def stagnation_message(eu, ej, ef, tol, opts, floor, best_J):
    """Why a stalled Newton solve failed: (message, hint). The message names each quantity that did
    not meet its tolerance, with its value and its tolerance; the hint (or None) says what to change
    when that is not a smaller increment."""
    unmet, met = [], []
    (unmet if eu > tol else met).append(f"equilibrium residual {eu:.2e} (tolerance {tol:.1e})")
    (unmet if ej > opts.tol_J else met).append(f"|J-1| {ej:.2e} (tol_J {opts.tol_J:.1e})")
    if ef:
        (unmet if ef > tol else met).append(f"stress-control residual {ef:.2e} (tolerance {tol:.1e})")
    msg = "Newton stagnated above tolerance: " + ", ".join(unmet)
    if tol == floor and tol > opts.tol and (eu > tol or ef > tol):
        msg += (f" (the equilibrium tolerance is the round-off floor of the stress and tangent reached, "
                f"above tol = {opts.tol:.1e})")
    if met:
        msg += "; met: " + ", ".join(met)
    hint = None
    if ej > opts.tol_J and eu <= tol and ef <= tol:
        # equilibrium reached and J stopped moving: the constraint asks for more than the Newton-Krylov
        # corrections resolve on this grid and contrast (J itself is computed to ~1e-15)
        msg += (f"; |J-1| did not go below {best_J:.1e} in this attempt: tol_J = {opts.tol_J:.1e} is below what "
                "the solve reaches on this grid and contrast")
        hint = f"raise tol_J above {best_J:.1e}, or soften the stiffest phase."
    return msg, hint


class _CoarseRestart(Exception):
    """The coarse pressure correction was switched on: start the increment again (newton_solve)."""


class _OutOfTime(Exception):
    """The wall-clock budget ran out inside a Krylov solve, after ``applications`` operator products."""

    def __init__(self, applications):
        super().__init__(applications)
        self.applications = applications


def _with_deadline(op, deadline):
    """``op`` as ``op(x, out=None)``, raising :class:`_OutOfTime` once ``time.perf_counter()`` passes
    ``deadline``: one Krylov solve of thousands of iterations would otherwise overrun the budget by
    its whole length (a 32^3 coupled solve: minutes)."""
    try:
        takes_out = "out" in inspect.signature(op).parameters
    except (TypeError, ValueError):  # pragma: no cover - builtins
        takes_out = False
    count = [0]

    def timed(x, out=None):
        count[0] += 1
        if time.perf_counter() > deadline:
            raise _OutOfTime(count[0] - 1)
        if takes_out:
            return op(x, out=out)
        y = op(x)
        if out is None:
            return y
        out[...] = y
        return out
    return timed


def newton_solve(problem, F_target, opts, log=None, H_target=None):
    """Solve one increment in place: problem.u, p, Fbar (and phi, Hbar) move to the converged state.

    F_target: (3, 3) average deformation gradient; its prescribed (non-free) components are
    imposed, the free ones are a start value. H_target: (3,) scaled average field, imposed on
    the components that are not free (magnetic problems only). Returns a stats dict; raises
    NewtonFailure.
    """
    t0 = time.perf_counter()
    # only a coarse-pressure restart goes back to the start state, and it can happen only where the
    # correction can act and is not on yet: elsewhere no copy of u, p is held through the solve
    may_restart = bool(opts.coarse_pressure and problem.coarse_applicable and not problem.coarse_on)
    u0, p0 = (problem.u.copy(), problem.p.copy()) if may_restart else (None, None)
    try:
        return _newton_attempt(problem, F_target, opts, log, H_target, may_restart=may_restart)
    except _CoarseRestart as restart:  # once: the correction stays in force from here on
        problem.u[...], problem.p[...] = u0, p0
        spent = restart.args[0]
    stats = _newton_attempt(problem, F_target, opts, log, H_target, may_restart=False)
    stats["krylov"] += spent
    stats["time"] = time.perf_counter() - t0
    return stats


def _newton_attempt(problem, F_target, opts, log=None, H_target=None, may_restart=False):
    """The Newton iterations of :func:`newton_solve` from the current state; raises _CoarseRestart
    (if ``may_restart``) when a stalled Krylov solve switches the coarse pressure correction on."""
    t0 = time.perf_counter()
    free = problem.free
    given = ~free
    stats = {"newton": 0, "krylov": 0, "residual": [], "linear_rtol": [], "floor": 0.0}
    opts.attempt = stats  # what a failed attempt met (negative curvature), for the diagnosis of a stop
    Fbar = problem.Fbar.copy()
    magnetic = problem.has_phi
    H_given = ~problem.H_free if magnetic else np.zeros(3, bool)
    if H_target is None:
        H_target = problem.Hbar if magnetic else np.zeros(3)
    best = best_J = math.inf
    stalled = 0
    opts.capped, opts.stalled = [], []
    uzawa_prev, omega = None, 1.0  # last multiplier update and its relaxation (Aitken)
    bodies = problem.bodies  # the particles as rigid bodies: the Newton unknowns are their space's
    evaluated = None  # the residual of the state the line search left, evaluated there last
    for it in range(opts.max_newton + 1):
        if opts.deadline is not None and time.perf_counter() > opts.deadline:
            raise NewtonFailure(Reason.WALL_TIME, "the wall-clock budget (max_wall_time) ran out", it)
        if evaluated is not None:
            R, info = evaluated
            evaluated = None
        else:
            R, info = problem.newton_residual(problem.u, problem.p, Fbar)
        problem.Fbar_iterate = Fbar  # problem.Fbar keeps the last converged state until this one converges
        if not np.all(np.isfinite(R)):
            bad = ~np.isfinite(problem.P).all(axis=(1, 2, 3))
            vox = _worst_voxel(problem, bad) if bad.any() else None
            raise NewtonFailure(Reason.NONFINITE, f"non-finite stress (voxel {vox})", it, vox)
        if problem.model.failed_points:
            raise NewtonFailure(Reason.RETURN_MAP, f"the viscous return map did not converge at "
                                f"{problem.model.failed_points} points", it)
        MR = problem.metric(R)
        eu, ej, ef, merit = problem.norms(R, MR)
        del MR  # a full-size vector that would otherwise live through the Krylov solve
        # the residual of this state is only known to round-off: no tolerance below that
        floor = equilibrium_floor(problem)
        stats["floor"] = max(stats["floor"], floor)
        tol = max(opts.tol, floor)
        jump = np.where(given, F_target - Fbar, 0.0)
        hjump = np.where(H_given, H_target - problem.Hbar, 0.0) if magnetic else None
        has_jump = bool(np.any(jump != 0.0)) or magnetic and bool(np.any(hjump != 0.0))
        if not has_jump:  # the start state of a load jump is not a state of this increment
            best_J = min(best_J, ej)
        stats["residual"].append((eu, ej, ef))
        if log:
            log(f"  newton {it}: equilibrium {eu:.3e}  |J-1| {ej:.3e}  stress {ef:.3e}"
                + ("  (applying load)" if has_jump else ""))
        # equilibrium good enough for the current multipliers: exact (uzawa_ratio = 0) or relative
        # to the constraint error, so that multipliers and displacements converge together
        eq_ok = max(tol, opts.uzawa_ratio * ej)
        if (not has_jump and eu <= eq_ok and ef <= eq_ok and ej > opts.tol_J
                and problem.has_constraint and not problem.has_p):
            # equilibrium for the current multipliers: augmented-Lagrangian (Uzawa) update, a fixed
            # point p <- p + d(p) that contracts slowly on the modes the constraint barely sees (SC
            # 20 %, 24^3, contrast 10, 20 % compression: |J-1| x0.85-0.9 per update, 23 updates did not
            # reach 1e-6); Aitken's relaxation omega_k = -omega_(k-1) d_(k-1).(d_k - d_(k-1)) / |d_k -
            # d_(k-1)|^2 extrapolates along that slow mode
            inc = problem.inc
            d = -problem.model.gamma[inc] * (problem.Jbar[inc] - 1.0)
            if uzawa_prev is not None and opts.uzawa_aitken:
                dd = d - uzawa_prev
                den = float(dd @ dd)
                if den > 0.0:
                    omega = min(max(-omega * float(uzawa_prev @ dd) / den, 0.1), 20.0)
            problem.p[inc] += omega * d
            uzawa_prev = d
            stats["uzawa"] = stats.get("uzawa", 0) + 1
            best, stalled = math.inf, 0
            R, info = problem.newton_residual(problem.u, problem.p, Fbar)
            MR = problem.metric(R)
            eu, ej, ef, merit = problem.norms(R, MR)
            del MR
            if log:
                log(f"  multiplier update {stats['uzawa']}: equilibrium {eu:.3e}  stress {ef:.3e}")
        converged = not has_jump and eu <= tol and ej <= opts.tol_J and ef <= tol
        if not converged and not has_jump and ej <= opts.tol_J:
            # no longer improving within the rounding of the augmentation term: as converged as
            # float64 allows (augmentation_floor), so accepted with that floor, not cut back
            aug = augmentation_floor(problem)
            if aug > tol and eu <= aug and ef <= aug and merit >= 0.9 * best:
                converged, floor = True, aug
        if converged:
            problem.Fbar = Fbar
            stats["newton"] = it
            stats["time"] = time.perf_counter() - t0
            stats["norms"] = (eu, ej, ef)
            stats["J_raw"] = problem.J_raw
            stats["floor"] = floor  # the one the accepted state met
            stats["Pbar"] = info["Pbar"]
            stats["Pmech"] = info["Pmech"]
            if magnetic:
                stats["Bbar"], stats["Hbar"] = info["Bbar"], info["Hbar"]
            return stats
        if it == opts.max_newton:
            raise NewtonFailure(Reason.MAX_ITERATIONS,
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
                nc = stats.get("negative_curvature", 0)
                msg, hint = stagnation_message(eu, ej, ef, tol, opts, floor, best_J)
                raise NewtonFailure(Reason.STAGNATION, msg
                                    + (f"; the tangent had negative curvature in {nc} Newton steps (a loss of "
                                       "stability: buckling, or an increment too large)" if nc else ""), it,
                                    hint=hint)
        # right-hand side: -R minus the linear response to the remaining prescribed jump
        # R is this iteration's own array (evaluate's), not read again: negated in place, one
        # full-size vector less through the Krylov solve (the rigid bodies' reduction may keep its own)
        b = np.negative(R, out=R) if bodies is None else -R
        # the jump's displacement: only a prescribed jump or the rigid bodies' expansion read it
        x_jump = np.zeros(problem.size) if has_jump or bodies is not None else None
        u_jump = None
        if has_jump:
            if problem.split is not None:
                # the stiff clusters follow a prescribed jump rigidly (u = -jump (X - X_c) on their
                # nodes) instead of taking its strain at their stiffness: the rest is a soft problem
                u_jump = x_jump[problem.slices[0]]
                problem.split.add_affine(jump, u_jump.reshape(3, -1))
            elif bodies is not None:  # likewise, exactly: the bodies' centroids follow the jump
                bodies.add_affine(jump, x_jump)
            y_jump = problem.apply(x_jump, dFbar_given=jump, dHbar_given=hjump)
            b -= y_jump if bodies is None else bodies.ZT(y_jump)
            del y_jump
        if problem.gauge and problem.has_p and bodies is not None:
            bodies.project_gauge(b)
        elif problem.gauge and problem.has_p:
            # the mean volume change cannot move when Fbar is fully prescribed: only the rest of
            # the constraint residual is in the range of the operator
            b[problem.slices[1]] -= b[problem.slices[1]].mean()
        Mb = problem.metric(b)
        eb = math.sqrt(max(float(b @ Mb), 0.0) / (problem.nv * problem.mu0))
        del Mb
        # inexact Newton forcing on an absolute scale: the rhs of a load jump is dominated by the
        # stiff particles' response, so a relative tolerance would mean nothing there
        e_ref = max(float(np.abs(jump).max()), float(np.abs(hjump).max()) if magnetic else 0.0) if has_jump else eu
        # a retry after a failed attempt solves its linear systems tighter: near a singular tangent
        # (magnetic attraction against the matrix) a loose step can leave Newton's basin (FCC 30 %,
        # 50 mT, viscous shear: stagnation at every cut-back with a cap of 1e-2, 11 Newton steps with
        # 1e-4), while elsewhere the loose cap is cheaper (SC, same load: 7 vs 13 Newton steps)
        cap = min(opts.krylov_tol_max, opts.retry_krylov_tol_max) if opts.retry else opts.krylov_tol_max
        target = max(0.1 * tol, min(cap * e_ref, opts.forcing_power_coef * e_ref ** opts.forcing_power))
        eta = min(0.5, target / max(eb, 1e-300))
        krylov = gmres if problem.nonsymmetric else minres if problem.has_p or magnetic else cg
        kw = {"truncate": True} if krylov is cg else {"restart": opts.restart(problem.size)} if krylov is gmres else {}
        A_op, M_op, N_op = problem.apply, problem.apply_preconditioner, problem.metric
        if bodies is not None:  # Z^T A Z on the rigid space, preconditioned by its metric B0
            A_op = bodies.apply
        if magnetic and opts.coupling == "staggered":
            # block Gauss-Seidel Newton: alternate the mechanical (u, p, Fbar) and the magnetic
            # (phi, Hbar) unknowns, each step solving its own block with the other frozen
            keep = _block_mask(problem, magnetic_block=bool(it % 2))
            b = np.where(keep, b, 0.0)
            A_op = _masked(A_op, keep)
            M_op = _masked(problem.apply_preconditioner, keep)
            N_op = _masked(problem.metric, keep)
        coarse_ok = krylov is minres and opts.coarse_pressure and problem.coarse_applicable
        if problem.coarse_on:
            # at this Newton step's linearization; off again once no mean-pressure mode needs it
            problem.coarse_on = coarse_ok and problem.coarse_pressure(log=log)
            if not problem.coarse_on:
                problem._coarse_C = None
            else:
                eta = min(eta, COARSE_ETA)
        if opts.deadline is not None:
            A_op = _with_deadline(A_op, opts.deadline)
        try:
            if problem.split is None:
                # with the coarse pressure term, in its norm: there the mean-pressure residual weighs what
                # its (small) Schur complement says, so that the step resolves it before the iterate drifts
                dx, kinfo = krylov(A_op, b, M_op, rtol=eta, maxiter=opts.krylov_cap, **kw)
            else:
                dx, kinfo = _solve_in_metric(krylov, A_op, b, M_op, N_op, eta, opts.krylov_cap, kw)
        except _OutOfTime as exc:  # the iterate is the last Newton state: nothing of this solve is kept
            stats["krylov"] += exc.applications
            raise NewtonFailure(Reason.WALL_TIME, f"the wall-clock budget (max_wall_time) ran out inside a "
                                f"Krylov solve, after {exc.applications} operator products", it) from None
        reached = kinfo.residual / kinfo.initial if kinfo.initial > 0 else 1.0
        if (may_restart and coarse_ok and not problem.coarse_on and not kinfo.converged
                and not kinfo.negative_curvature and not reached <= KRYLOV_PROGRESS):
            # no progress at all: a near-singular mean-pressure mode (coarse_pressure)? The iterate has
            # drifted along it already (an error the residual barely sees, and Newton's quadratic
            # terms along it are large): start the increment again with the correction in force
            stats["krylov"] += kinfo.iterations
            problem.coarse_on = problem.coarse_pressure(log=log)
            if log:
                log(f"    krylov: {kinfo.iterations} iterations without progress ({reached:.1e}); "
                    + ("the increment starts again with the coarse pressure correction" if problem.coarse_on
                       else "the coarse pressure correction does not apply"))
            if problem.coarse_on:
                raise _CoarseRestart(stats["krylov"])
        if kinfo.negative_curvature:
            stats["negative_curvature"] = stats.get("negative_curvature", 0) + 1
        stats["krylov"] += kinfo.iterations
        if log:
            log(f"    krylov: {kinfo.iterations} iterations, rtol {eta:.1e}, "
                f"{'converged' if kinfo.converged else 'NOT converged'} ({kinfo.residual / max(kinfo.initial, 1e-300):.1e})"
                + (" - negative curvature, truncated" if kinfo.negative_curvature else "")
                + (" - Ritz |theta| {:.1e} to {:.1e}, {} negative".format(*kinfo.ritz) if kinfo.ritz else ""))
        stats["linear_rtol"].append(eta)
        _raise_krylov_cap(opts, kinfo, log)
        if kinfo.breakdown:
            raise NewtonFailure(Reason.KRYLOV, f"Krylov solver broke down: {kinfo.breakdown}", it)
        if not np.all(np.isfinite(dx)):
            raise NewtonFailure(Reason.NONFINITE, "non-finite Newton correction", it)
        if bodies is not None:
            dx = bodies.expand(dx, x_jump)
        # line search: keep det F > 0 everywhere, and decrease the merit once the load is applied
        s = problem.slices
        du = (dx[s[0]] if u_jump is None else dx[s[0]] + u_jump).reshape(3, *problem.grid.shape)
        dFf = np.zeros(9)
        dFf[problem.free_idx] = dx[s[2]]
        dFbar = dFf.reshape(3, 3) + jump
        u0, p0 = problem.u.copy(), problem.p.copy()
        if magnetic:
            phi0, H0 = problem.phi.copy(), problem.Hbar.copy()
            dphi = dx[s[3]].reshape(problem.phi.shape)
            dH = hjump.copy()
            dH[problem.h_idx] += dx[s[4]]
        phi_try = H_try = None
        alpha, accepted = 1.0, False
        Jmin_seen = None
        # rigid bodies: always the finite rotation, which keeps them exactly rigid
        rotate = opts.rotation_update or bodies is not None
        rigid = bodies.rigid if bodies is not None else problem.rigid  # the bodies may join clusters
        fits = rigid.rotations(u0, Fbar, du, dFbar) if rigid is not None and rotate else None
        for _ in range(opts.line_search + 1):
            u_try = u0 + alpha * du
            if fits is not None:
                u_try += rigid.correction(fits, alpha, problem.zu)
            p_try = p0 + alpha * dx[s[1]] if problem.has_p else p0
            F_try = Fbar + alpha * dFbar
            if magnetic:
                phi_try, H_try = phi0 + alpha * dphi, H0 + alpha * dH
            Rt, info_t = problem.newton_residual(u_try, p_try, F_try, phi_try, H_try)
            J = np.empty(problem.F.shape[0] * problem.nq)
            nh.jacobians(problem.F.reshape(-1, 3, 3), J)
            Jmin_seen = float(J.min())
            # inverted points are rejected unless every phase's energy is defined there (SVK)
            J_ok = Jmin_seen > 0.0 or not (problem.model.requires_positive_J or magnetic)
            ok = np.all(np.isfinite(Rt)) and J_ok and not problem.model.failed_points
            if ok:
                if has_jump:
                    accepted = True
                    break
                mt = problem.norms(Rt, problem.metric(Rt))[3]
                if mt <= (1.0 - 1e-4 * alpha) * merit or alpha == 1.0 and mt <= merit:
                    accepted = True
                    break
            alpha *= 0.5
        if not accepted:
            if Jmin_seen is not None and Jmin_seen <= 0.0 and (problem.model.requires_positive_J or magnetic):
                Jall = np.empty(problem.F.shape[0] * problem.nq)
                nh.jacobians(problem.F.reshape(-1, 3, 3), Jall)
                vox = _worst_voxel(problem, -Jall.reshape(problem.nv, problem.nq).min(axis=1))
                raise NewtonFailure(Reason.NEGATIVE_JACOBIAN,
                                    f"every line-search step inverts an element (det F <= 0 near voxel {vox})",
                                    it, vox)
            # no sufficient decrease: take the shortest step and let stagnation detection decide
        problem.u[...] = u_try
        problem.p[...] = p_try
        Fbar = F_try
        if magnetic:
            problem.phi[...] = phi_try
            problem.Hbar = H_try
        if problem.gauge:
            _apply_gauge(problem, Fbar, info_t["Pmech"])
        else:
            # the line search's last evaluation is of this state (the problem's arrays too): the next
            # iteration starts from it instead of evaluating the stress, the return map and the
            # field again (one evaluation a Newton iteration; the same numbers)
            evaluated = (Rt, info_t)
        taken = alpha if accepted else 2.0 * alpha  # the loop halves alpha once more after its last try
        stats.setdefault("alphas", []).append(taken)
        if log and (taken < 1.0 or not accepted):
            log(f"    line search: step {taken:.3g}" + ("" if accepted else " (no sufficient decrease, shortest step taken)"))
    raise AssertionError("unreachable")  # pragma: no cover


def _apply_gauge(problem, Fbar, Pbar):
    """Shift the (undetermined) mean pressure so that the mean hydrostatic mechanical Cauchy stress is zero.

    Pbar: average mechanical stress of the last evaluation, which is the accepted line-search state.
    """
    cof = np.empty_like(problem.F)  # scratch: <J F^-T> is the response of <P> to a uniform pressure
    nh.cofactors(problem.F.reshape(-1, 3, 3), cof.reshape(-1, 3, 3))
    cbar = problem.disc.mean(cof)
    c = np.trace(Pbar @ Fbar.T) / np.trace(cbar @ Fbar.T)
    problem.p[problem.inc] += c
