"""The constitutive model of a whole RVE: which law acts at which point.

Phases are given by a voxel phase map; each phase evaluates only its own points
with its own law, so a phase without a property (viscosity, magnetization,
compressibility) pays nothing for it. Stresses are in units of ``stress_scale``.
"""
from __future__ import annotations

import numpy as np

from . import neohooke as nh
from . import viscous as vb


_VISCOUS_CHUNK = 16384  # points of the full viscous tangent held at once (10.6 MB) before packing
# The stored viscous tangents only ever enter the Newton operator, never the residual: in float32 their
# relative error (6e-8) is far below the Newton tolerance and the symmetrisation's own 1e-7..1e-2, the
# converged state is that of float64 storage, and the largest per-point array of a viscous solve halves
# (fe: 8 Gauss points x 81 entries, 2.6 kB a viscous voxel instead of 5.2).
VISCOUS_TANGENT_DTYPE = np.float32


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
        # the law acting in each phase, asked for everything law-specific below
        self.laws = {pid: mat.elastic_law for pid, mat, vox, pts in self.phases}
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
        # stored tangents (laws without a matrix-free kernel, viscous branches): one array per kind,
        # each phase owning a contiguous block of rows (voxel-major, as its points), so that a fused
        # operator can find the rows of voxel e from one offset per voxel
        self._el_off = np.full(self.n_voxels, -1, np.int64)
        self._v_off = np.full(self.n_voxels, -1, np.int64)
        stored = [(pid, vox) for pid, mat, vox, pts in self.phases if not self.laws[pid].matrix_free]
        self._A_el = np.empty((sum(v.size for _, v in stored) * self.nq, 3, 3, 3, 3))
        self._stored = {}
        r = 0
        for pid, vox in stored:
            self._stored[pid] = self._A_el[r:r + vox.size * self.nq]
            self._el_off[vox] = r + self.nq * np.arange(vox.size)
            r += vox.size * self.nq
        # Maxwell branches: state only at the points of phases with mu_v > 0
        self.viscous_method = vb.method_code(viscous_update)
        self.dt = 0.0
        self.branches = []
        visc = [(pid, mat, vox, pts) for pid, mat, vox, pts in self.phases if mat.viscous]
        r = 0
        for pid, mat, vox, pts in visc:
            n = pts.size
            Fv = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
            self.branches.append({"pid": pid, "mat": mat, "pts": pts, "Fv_old": Fv, "Fv": Fv.copy(),
                                  "A": None, "flags": np.zeros(n, np.int32)})
            self._v_off[vox] = r + self.nq * np.arange(vox.size)
            r += n
        # the branch tangents as flat rows, allocated by the first stress(): packed symmetric (45 of 81
        # entries) when only the symmetric part is used, else in full
        self.viscous_tangent_dtype = VISCOUS_TANGENT_DTYPE
        self._A_v = np.empty((0, 81), self.viscous_tangent_dtype)
        self._v_sym = False
        self._A_scratch = None
        # matrix-free incompressible neo-Hookean modulus per voxel (0: the law is stored); the fused
        # operators compile that one kernel in, so a matrix-free law must be this one
        self._nh_mu = np.zeros(self.n_voxels)
        for pid, mat, vox, pts in self.phases:
            if self.laws[pid].matrix_free:
                self._nh_mu[vox] = mat.mu / self.scale
        self.failed_points = 0
        self.multiplier_geometry = False
        # the backward-Euler viscous tangent is nonsymmetric: its symmetric part for MINRES / CG,
        # the exact one when the Newton system is solved by GMRES anyway (set by CellProblem)
        self.symmetric_tangent = True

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
    def requires_positive_J(self) -> bool:
        """Whether some phase's energy is undefined at det F <= 0 (neo-Hookean: ln J, J^-2/3; the
        viscous branch). Saint-Venant-Kirchhoff is a polynomial in F and defined for any F."""
        return any(self.laws[pid].requires_positive_J or mat.viscous for pid, mat, _, _ in self.phases)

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
            law = self.laws[pid]
            A = None if law.matrix_free else self._tangent_store(pid, pts.size)
            law.stress(F, pts, mat, self.scale, P, A)
        self.failed_points = 0
        # the paper's update derives from no incremental potential: its exact tangent is slightly
        # nonsymmetric (1e-7 .. 1e-2 of its size, growing with strain and dt). Its symmetric part keeps
        # the symmetric Krylov solvers valid at the price of a linear Newton tail of that relative size;
        # it is stored packed, the full tangent passing through a scratch block of _VISCOUS_CHUNK points.
        sym = self.viscous_method == vb.BACKWARD_EULER and self.symmetric_tangent
        if self.branches:
            self._viscous_storage(sym)
        for b in self.branches:
            m = b["mat"]
            args = (m.mu_v / self.scale, m.tau_v / self.scale, self.dt, self.viscous_method)
            if not sym:
                vb.isochoric_branch(F, b["pts"], b["Fv_old"], *args, b["Fv"], P, b["A"].reshape(-1, 3, 3, 3, 3),
                                    b["flags"])
            else:
                n = b["pts"].size
                for s in range(0, n, _VISCOUS_CHUNK):
                    e = min(n, s + _VISCOUS_CHUNK)
                    if self._A_scratch is None or self._A_scratch.shape[0] < e - s:
                        self._A_scratch = np.empty((e - s, 3, 3, 3, 3))
                    At = self._A_scratch[:e - s]
                    vb.isochoric_branch(F, b["pts"][s:e], b["Fv_old"][s:e], *args, b["Fv"][s:e], P, At,
                                        b["flags"][s:e])
                    nh.pack_symmetric(At, b["A"][s:e])
            self.failed_points += int(np.count_nonzero(b["flags"]))
        if self.inc_vox.size:
            nh.pressure_stress(F, self.inc_vox, self.nq, self.w, p, self.gamma, P, Jbar)
        return P

    def tangent_apply(self, F, p, Jbar, dF, dp, dP, dc):
        """dP = dP/dF [dF] + dP/dp [dp] and dc = linearized voxel volume change (incompressible voxels).

        Must follow a call of :meth:`stress` at the same F and p (stored tangents).
        """
        for pid, mat, vox, pts in self.phases:
            law = self.laws[pid]
            if law.matrix_free:
                law.tangent_apply(F, pts, mat, self.scale, dF, dP)
            else:
                nh.stored_tangent_apply(self._stored[pid], pts, dF, dP, False)
        for b in self.branches:
            nh.flat_tangent_apply(b["A"], b["pts"], dF, dP, True, self._v_sym)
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
        A = self._stored[pid]
        assert A.shape[0] == n
        return A

    @property
    def nh_modulus(self):
        """(n_voxels,) modulus of the matrix-free incompressible neo-Hookean tangent (0: stored tangent)."""
        return self._nh_mu

    def _viscous_storage(self, sym):
        """(Re)allocate the flat viscous tangent rows: 45 (packed symmetric) or 81 entries per point."""
        width = 45 if sym else 81
        dtype = self.viscous_tangent_dtype
        if self._A_v.shape[1] != width or self._A_v.shape[0] == 0 or self._A_v.dtype != dtype:
            # the old rows go before the new ones are allocated (the stress call rewrites every row):
            # a switch from packed to full storage would otherwise hold both for a moment, the peak
            # of the whole solve (45 + 81 doubles a viscous point)
            self._A_v = np.empty((0, width), dtype)
            for b in self.branches:
                b["A"] = None
            self._A_v = np.empty((sum(b["pts"].size for b in self.branches), width), dtype)
            r = 0
            for b in self.branches:
                n = b["pts"].size
                b["A"] = self._A_v[r:r + n]
                r += n
        self._v_sym = sym
        if not sym:  # the packing scratch serves the symmetric storage only
            self._A_scratch = None

    def voxel_laws(self, Jbar, p):
        """Per-voxel description of the tangent for a fused operator (state of the last :meth:`stress`).

        Returns (mu, inc, p, gamma, Jbar, A_el, el_off, A_v, v_off, v_sym): matrix-free neo-Hookean
        modulus (0 where the tangent is stored), incompressible flag, the pressure the tangent sees (p,
        or p + gamma (Jbar - 1) with ``multiplier_geometry``), gamma, Jbar, the stored elastic tangents
        as flat rows (n, 81) (a view of the (n, 3, 3, 3, 3) store) and the viscous ones as flat rows
        (n, 45) packed symmetric if v_sym, else (n, 81),
        in ``viscous_tangent_dtype`` (float32 by default),
        with the first row of each voxel (-1: none). See :meth:`tangent_apply`.
        """
        if self.multiplier_geometry and self.inc_vox.size:
            p = p + self.gamma * (Jbar - 1.0)
        return (self._nh_mu, self.incompressible_mask, p, self.gamma, Jbar, self._A_el.reshape(-1, 81), self._el_off,
                self._A_v, self._v_off, self._v_sym)
