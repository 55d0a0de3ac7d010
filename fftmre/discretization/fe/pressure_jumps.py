"""Jump-stabilised Q1-P0 pressures: a face term that lifts the discrete divergence's pressure band.

Q1 displacements with one pressure per voxel are not uniformly inf-sup stable. The voxel-mean
divergence barely sees a band of oscillating pressures (plane checkerboards not at all), whose
preconditioned eigenvalues fall like h^2..h^4, and the Krylov count of every incompressible solve
grows with the grid (bench/studies/PRESSURE_STABILISATION.md: SC 20 % at rest, 90 / 150 / 225
MINRES iterations to 1e-7 at 16^3 / 24^3 / 32^3). The constraint row of voxel v becomes

    -(Jbar_v - 1) - sum over the faces f of v of c_f (p_v - p_f),   c_f = delta / mu_phase,

with a term on the faces between two voxels of one incompressible phase whose pressures are both
unknowns (mu_phase: that phase's equilibrium shear modulus in the solver's units; delta: dimensionless, the
weight of a face relative to the voxel volume, so the term scales like h^2 lap(p) / mu and vanishes
with the grid). It is the derivative of -(1/2) sum_f c_f [p]_f^2 added to the saddle function, so
the Newton systems stay symmetric and MINRES applies. A pressure that is uniform in each phase
(a homogeneous cell, a laminate whose layers are phases) has no jump on such a face: those
answers are unchanged. Faces across a phase boundary carry no term (the pressure jumps there in
the continuum), nor faces to a voxel without a pressure unknown (inside a rigid body, a locked gap).

The preconditioner's pressure block takes the term in exactly where it is translation invariant:
on the voxels of the phase with most stabilised faces (the matrix), whose diagonal scaling d is
uniform, the block is the Fourier multiplier 1 / (1/d + c g(k)), g(k) = sum_a 2 (1 - cos k_a), one
scalar FFT pair per application; elsewhere the Jacobi value 1 / (1/d_v + sum_f c_f).
"""
from __future__ import annotations

import numba
import numpy as np

from .clusters import STIFF_RATIO


@numba.njit(cache=True)
def face_jumps(w, p, out):
    """out_v = sum over the 6 faces f of v of w_f (p_v - p_neighbour): the face-weighted graph
    Laplacian of a voxel field (w[a, i, j, k] weighs the face between voxel (i, j, k) and its
    neighbour along +e_a, periodic)."""
    n1, n2, n3 = p.shape
    out[...] = 0.0
    for i in range(n1):
        ip = i + 1 if i + 1 < n1 else 0
        for j in range(n2):
            jp = j + 1 if j + 1 < n2 else 0
            for k in range(n3):
                kp = k + 1 if k + 1 < n3 else 0
                pv = p[i, j, k]
                d = w[0, i, j, k] * (pv - p[ip, j, k])
                out[i, j, k] += d
                out[ip, j, k] -= d
                d = w[1, i, j, k] * (pv - p[i, jp, k])
                out[i, j, k] += d
                out[i, jp, k] -= d
                d = w[2, i, j, k] * (pv - p[i, j, kp])
                out[i, j, k] += d
                out[i, j, kp] -= d


def face_weights(label, coefficient):
    """(3, n1, n2, n3) face weights c_f: ``coefficient`` of voxel v where v and its +e_a neighbour
    carry the same label >= 0, else 0. ``label``: (n1, n2, n3) int, -1 where no pressure is an
    unknown; ``coefficient``: (n1, n2, n3) delta / mu per voxel."""
    label = np.asarray(label)
    w = np.zeros((3,) + label.shape)
    for a in range(3):
        same = (label >= 0) & (label == np.roll(label, -1, axis=a))
        w[a] = np.where(same, coefficient, 0.0)
    return w


class PressureJumps:
    """The stabilisation term of a cell's constraint rows, and its block of the preconditioner.

    ``label``: (n_voxels,) int, the incompressible phase of each voxel whose pressure is an
    unknown (-1 elsewhere); ``coefficient``: (n_voxels,) delta / mu of each voxel's phase (mu its
    equilibrium shear modulus, without a viscous branch's, in the solver's units); ``grid``: the
    cell's :class:`fftmre.grid.Grid`. :meth:`of_model` builds it from a material model.
    """

    def __init__(self, label, coefficient, grid):
        self.grid = grid
        shape = grid.shape
        self.label = np.asarray(label, np.int64).reshape(-1)
        self.c = np.asarray(coefficient, float).reshape(-1)
        self.w = face_weights(self.label.reshape(shape), self.c.reshape(shape))
        deg = self.w.sum(axis=0)  # Jacobi value of the term per voxel: the sum of its faces' weights
        for a in range(3):
            deg += np.roll(self.w[a], 1, axis=a)
        self.degree = deg.ravel()
        self.active = bool(self.degree.any())
        # the phase whose voxels get the Fourier block: the one with most stabilised faces
        self.fourier = np.zeros(self.label.size, bool)
        self.c_fourier = 0.0
        if self.active:
            on = self.label >= 0
            ref = int(np.argmax(np.bincount(self.label[on], weights=self.degree[on])))
            self.fourier = self.label == ref
            self.c_fourier = float(self.c[self.fourier][0])
        self._mult = []  # [(scaling, spectral, Fourier multiplier)]
        self._pr = grid.empty_real()
        self._ph = grid.empty_complex()
        self._gp = np.zeros(shape)

    @staticmethod
    def phases(model):
        """[(phase id, voxel indices)] of the phases the term acts on: incompressible and less than
        STIFF_RATIO x the softest phase's modulus (see :meth:`of_model`)."""
        mod = model.ref_modulus
        soft = float(mod[mod > 0].min()) if np.any(mod > 0) else 0.0
        return [(pid, vox) for pid, mat, vox, _ in model.phases
                if mat.incompressible and len(vox) and float(mod[vox].max()) < STIFF_RATIO * soft]

    @classmethod
    def of_model(cls, model, grid, delta, exclude=None):
        """The term of a MechanicsModel's cell, weight ``delta`` (> 0), on its deformable
        incompressible phases: those less than STIFF_RATIO x the softest phase's modulus. A stiffer
        phase's interior pressure is not stabilised: its strain is ~1/contrast of the matrix's, the
        term would change its stress by delta [p] all the same, and as exact rigid bodies
        (:mod:`.rigid_bodies`) such particles keep no pressure at all, so the full system and the
        rigid-body space solve one discrete problem. ``exclude`` (bool, n_voxels): voxels left out
        too (matrix voxels whose 8 nodes lie on stiff clusters: their J is the particles')."""
        delta = float(delta)
        if not delta > 0.0:
            raise ValueError(f"pressure stabilisation delta must be > 0, got {delta!r}")
        label = np.full(grid.n_voxels, -1, np.int64)
        c = np.zeros(grid.n_voxels)
        for pid, vox in cls.phases(model):
            mat = model.materials[pid]
            label[vox] = pid
            # the equilibrium shear modulus: a relaxed viscous branch leaves the term as no branch does
            c[vox] = delta * model.scale / mat.elastic_law.rest_shear(mat)
        if exclude is not None:
            label[np.asarray(exclude, bool).reshape(-1)] = -1
        return cls(label, c, grid)

    def without(self, dropped):
        """The same term with the voxels ``dropped`` (bool, n_voxels) no longer pressure unknowns."""
        label = self.label.copy()
        label[np.asarray(dropped, bool).reshape(-1)] = -1
        return PressureJumps(label, self.c, self.grid)

    def apply(self, p, out):
        """out = G p (n_voxels,): the term's action on a voxel pressure field, c_f-weighted jumps."""
        face_jumps(self.w, np.ascontiguousarray(p).reshape(self.grid.shape), self._gp)
        out.reshape(self.grid.shape)[...] = self._gp
        return out

    def precondition(self, r, out, pdiag, spectral=None):
        """out = the pressure block (1/d + G)^-1 r, approximated as the class docstring says; d the
        diagonal scaling of the solver's pressure block (``pdiag``, per voxel). ``spectral``: the
        reference Schur complement's inverse over its minimum (pressure_block="spectral",
        ``MechanicalPreconditioner.Sinv``), which then multiplies d on the Fourier block."""
        d = pdiag.reshape(-1)
        o = out.reshape(-1)
        rr = r.reshape(-1)
        np.divide(rr, 1.0 / d + self.degree, out=o)
        if not self.fourier.any():
            return out
        # the multiplier follows the scaling (rebuilt with the reference medium; the particle split
        # alternates two): kept for the last two scalings seen
        mult = next((m for src, spec, m in self._mult if src is pdiag and spec is spectral), None)
        if mult is None:
            dm = float(np.median(d[self.fourier]))
            k = [2.0 * np.pi * np.fft.fftfreq(n) for n in self.grid.shape]
            k[-1] = k[-1][: self.grid.cshape[-1]]
            g = 2.0 * ((1.0 - np.cos(k[0]))[:, None, None] + (1.0 - np.cos(k[1]))[None, :, None]
                       + (1.0 - np.cos(k[2]))[None, None, :])
            dk = dm if spectral is None else dm * spectral / spectral.min()
            mult = 1.0 / (1.0 / dk + self.c_fourier * g)
            self._mult = [(pdiag, spectral, mult)] + self._mult[:1]
        pr = self._pr
        pr[...] = 0.0
        pr.reshape(-1)[self.fourier] = rr[self.fourier]
        self.grid.rfft(pr, self._ph)
        self._ph *= mult
        self.grid.irfft(self._ph, pr)
        o[self.fourier] = pr.reshape(-1)[self.fourier]
        return out
