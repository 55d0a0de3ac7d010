"""The constitutive model of a whole RVE: which law acts at which point.

Phases are given by a voxel phase map; each phase evaluates only its own points
with its own law, so a phase without a property (viscosity, magnetization,
compressibility) pays nothing for it. Stresses are in units of ``stress_scale``.
"""
from __future__ import annotations

import numpy as np

from . import neohooke as nh
from . import viscous as vb


class MechanicsModel:
    """Stress and tangent action of all phases at all quadrature points.

    Parameters
    ----------
    materials : sequence of Material, indexed by phase id
    phase : (n_voxels,) int array
    nq, weights : quadrature points per voxel and their weights
    stress_scale : float (Pa), divides every modulus
    """

    def __init__(self, materials, phase, nq, weights, stress_scale, penalty=1.0, viscous_update="backward_euler"):
        self.materials = list(materials)
        self.nq = int(nq)
        self.w = np.ascontiguousarray(weights, dtype=np.float64)
        self.scale = float(stress_scale)
        phase = np.asarray(phase).ravel()
        self.n_voxels = phase.size
        ids = np.unique(phase)
        if ids.min() < 0 or ids.max() >= len(self.materials):
            raise ValueError(
                f"phase map uses ids {ids.tolist()} but {len(self.materials)} materials were given "
                "(materials are indexed by phase id: 0 = matrix, 1 = particles, ...)")
        q = np.arange(self.nq)
        self.phases = []  # (material, voxel idx, point idx)
        for pid in ids:
            vox = np.flatnonzero(phase == pid).astype(np.int64)
            pts = (vox[:, None] * self.nq + q[None, :]).ravel().astype(np.int64)
            self.phases.append((int(pid), self.materials[pid], vox, pts))
        inc = [vox for pid, mat, vox, pts in self.phases if mat.incompressible]
        self.inc_vox = np.sort(np.concatenate(inc)) if inc else np.zeros(0, np.int64)
        self.incompressible_mask = np.zeros(self.n_voxels, bool)
        self.incompressible_mask[self.inc_vox] = True
        # Augmentation modulus gamma = penalty * (mu + mu_v): the linearized incompressible phase
        # at rest is then an isotropic deviatoric medium with shear modulus mu + mu_v plus gamma
        # on the voxel-mean dilatation, the same ratio in every phase, which is exactly what the
        # reference-medium preconditioner inverts.
        self.penalty = float(penalty)
        self.gamma = np.zeros(self.n_voxels)
        self.ref_modulus = np.zeros(self.n_voxels)  # local stiffness for preconditioner scaling
        for pid, mat, vox, pts in self.phases:
            self.ref_modulus[vox] = mat.rest_modulus / self.scale
            if mat.incompressible:
                self.gamma[vox] = self.penalty * mat.rest_modulus / self.scale
        self._stored = {}
        # Maxwell branches: state only at the points of phases with mu_v > 0
        self.viscous_method = vb.method_code(viscous_update)
        self.dt = 0.0
        self.branches = []
        for pid, mat, vox, pts in self.phases:
            if mat.viscous:
                n = pts.size
                Fv = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
                self.branches.append({"pid": pid, "mat": mat, "pts": pts, "Fv_old": Fv, "Fv": Fv.copy(),
                                      "A": np.empty((n, 3, 3, 3, 3)), "flags": np.zeros(n, np.int32)})
        self.failed_points = 0
        self.multiplier_geometry = False

    # -- internal state (viscous branches) ----------------------------------
    @property
    def has_state(self) -> bool:
        return bool(self.branches)

    def begin_increment(self, dt):
        """Time step (s) of the increment being solved; Fv_old is the last accepted state."""
        self.dt = float(dt)

    def accept(self):
        """The increment converged: its Fv becomes the start of the next one."""
        for b in self.branches:
            b["Fv_old"][...] = b["Fv"]

    def state(self):
        """Accepted internal variables, {"Fv_<phase id>": (n_points, 3, 3)} (for checkpoints)."""
        return {f"Fv_{b['pid']}": b["Fv_old"].copy() for b in self.branches}

    def set_state(self, state):
        for b in self.branches:
            key = f"Fv_{b['pid']}"
            if key in state:
                b["Fv_old"][...] = state[key]

    def max_det_Fv_error(self):
        """max |det Fv - 1| over the accepted viscous state (the backward-Euler drift)."""
        err = 0.0
        for b in self.branches:
            err = max(err, float(np.abs(np.linalg.det(b["Fv_old"]) - 1.0).max()))
        return err

    @property
    def all_incompressible(self) -> bool:
        return self.inc_vox.size == self.n_voxels

    @property
    def max_modulus(self) -> float:
        return float(self.ref_modulus.max())

    def rest_pressure(self):
        """Pressure (scaled) of the stress-free reference state: zero with the isochoric energies."""
        return np.zeros(self.n_voxels)

    def stress(self, F, p, P, Jbar):
        """P at all points for F (n_points, 3, 3) and voxel pressure p; Jbar for incompressible voxels."""
        for pid, mat, vox, pts in self.phases:
            mu = mat.mu / self.scale
            if mat.law == "svk":
                A = self._tangent_store(pid, pts.size)
                K = mat.K / self.scale
                nh.saint_venant_kirchhoff(F, pts, K - 2.0 * mu / 3.0, mu, P, A)
            elif mat.kappa is not None:
                A = self._tangent_store(pid, pts.size)
                nh.compressible_neohooke(F, pts, mu, mat.kappa / self.scale, P, A)
            else:
                nh.neohooke_stress(F, pts, mu, P)
        self.failed_points = 0
        for b in self.branches:
            m = b["mat"]
            vb.isochoric_branch(F, b["pts"], b["Fv_old"], m.mu_v / self.scale, m.tau_v / self.scale, self.dt,
                                self.viscous_method, b["Fv"], P, b["A"], b["flags"])
            self.failed_points += int(np.count_nonzero(b["flags"]))
            if self.viscous_method == vb.BACKWARD_EULER:
                # the paper's update derives from no incremental potential: its exact tangent is
                # slightly nonsymmetric (1e-7 .. 1e-2 of its size, growing with strain and dt). Its
                # symmetric part keeps the symmetric Krylov solvers valid at the price of a linear
                # Newton tail of that relative size.
                A = b["A"].reshape(-1, 9, 9)
                A += np.swapaxes(A, 1, 2)
                A *= 0.5
        if self.inc_vox.size:
            nh.pressure_stress(F, self.inc_vox, self.nq, self.w, p, self.gamma, P, Jbar)
        return P

    def tangent_apply(self, F, p, Jbar, dF, dp, dP, dc):
        """dP = dP/dF [dF] + dP/dp [dp] and dc = linearized voxel volume change (incompressible voxels).

        Must follow a call of :meth:`stress` at the same F and p (stored tangents).
        """
        for pid, mat, vox, pts in self.phases:
            if mat.law == "svk" or mat.kappa is not None:
                nh.stored_tangent_apply(self._stored[pid], pts, dF, dP, False)
            else:
                nh.neohooke_tangent_apply(F, pts, mat.mu / self.scale, dF, dP)
        for b in self.branches:
            nh.stored_tangent_apply(b["A"], b["pts"], dF, dP, True)
        if self.inc_vox.size:
            if self.multiplier_geometry:
                # geometric stiffness of the multiplier p alone: the penalty's share gamma (Jbar - 1) is
                # large and indefinite away from the solution and vanishes at it (Jbar = 1), so Newton
                # keeps its asymptotic rate while CG sees an SPD operator. Passing p + gamma (Jbar - 1)
                # makes the kernel's total pressure p - gamma (Jbar - 1) equal to p.
                p = p + self.gamma * (Jbar - 1.0)
            nh.pressure_tangent_apply(F, self.inc_vox, self.nq, self.w, p, self.gamma, Jbar, dF, dp, dP, dc)
        return dP

    def _tangent_store(self, pid, n):
        A = self._stored.get(pid)
        if A is None or A.shape[0] != n:
            A = np.empty((n, 3, 3, 3, 3))
            self._stored[pid] = A
        return A
