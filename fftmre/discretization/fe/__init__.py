"""Trilinear (Q1) voxel finite elements with 2x2x2 Gauss quadrature.

Nodes sit at voxel corners: node (i, j, k) is the corner shared by voxels
(i-a1, j-a2, k-a3), a in {0,1}^3, so nodal and voxel fields have the same shape
on a periodic grid. The gradient and its transpose are local stencils evaluated
in real space; only the preconditioner needs FFTs.

The Q1 machinery the solver asks this scheme for lives beside it: the stiff clusters on the nodes
(``clusters.py``), their exact rigid-body space (``rigid_bodies.py``), the particle split of the
preconditioner (``particle_split.py``) and the filter of the Q1-P0 spurious pressures
(``pressure_filter.py``); docs/physics.md sections 8.1 and 9.
"""
from __future__ import annotations

import numba
import numpy as np

from ..base import Discretization
from .clusters import RigidClusters
from .fused import q1_fused_apply, tiles
from .fused_coupled import N_SUMS, q1_fused_coupled_apply
from .nodes import _CORNERS, corner_sum, node_max
from .particle_split import ParticleSplit
from .pressure_filter import SpuriousPressureFilter
from .pressure_jumps import PressureJumps
from .rigid_bodies import RigidBodies, locking_voxels

_GAUSS = (0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0))
def shape_gradients(h, points=None):
    """dN[q, a, d]: derivative along d (1/m) of the shape function of corner a at Gauss point q."""
    if points is None:
        points = [(g1, g2, g3) for g1 in _GAUSS for g2 in _GAUSS for g3 in _GAUSS]
    L = lambda a, t: t if a else 1.0 - t  # noqa: E731 - 1-D linear shape functions
    dN = np.zeros((len(points), 8, 3))
    for q, xi in enumerate(points):
        for a, corner in enumerate(_CORNERS):
            for d in range(3):
                val = (2.0 * corner[d] - 1.0) / h[d]
                for e in range(3):
                    if e != d:
                        val *= L(corner[e], xi[e])
                dN[q, a, d] = val
    return dN


@numba.njit(cache=True, parallel=True)
def q1_gradient(u, dN, out):
    """grad u at Gauss points: out[e,q,c,d] = sum_a dN[q,a,d] u[c, node(e,a)]."""
    nc, n1, n2, n3 = u.shape
    nq = dN.shape[0]
    for i in numba.prange(n1):
        ui = np.empty((8, nc))
        for j in range(n2):
            for k in range(n3):
                e = (i * n2 + j) * n3 + k
                for a in range(8):
                    ii = (i + (a >> 2)) % n1
                    jj = (j + ((a >> 1) & 1)) % n2
                    kk = (k + (a & 1)) % n3
                    for c in range(nc):
                        ui[a, c] = u[c, ii, jj, kk]
                for q in range(nq):
                    for c in range(nc):
                        for d in range(3):
                            s = 0.0
                            for a in range(8):
                                s += dN[q, a, d] * ui[a, c]
                            out[e, q, c, d] = s


@numba.njit(cache=True, parallel=True)
def q1_divergence(P, dN, w, out):
    """Nodal forces f[c,n] = sum over voxels e touching node n of sum_q w_q P[e,q,c,:] . dN[q,a(e,n),:]."""
    nc, n1, n2, n3 = out.shape
    nq = dN.shape[0]
    for i in numba.prange(n1):
        for j in range(n2):
            for k in range(n3):
                for c in range(nc):
                    out[c, i, j, k] = 0.0
                for a in range(8):
                    ii = (i - (a >> 2)) % n1
                    jj = (j - ((a >> 1) & 1)) % n2
                    kk = (k - (a & 1)) % n3
                    e = (ii * n2 + jj) * n3 + kk
                    for q in range(nq):
                        for c in range(nc):
                            s = 0.0
                            for d in range(3):
                                s += P[e, q, c, d] * dN[q, a, d]
                            out[c, i, j, k] += w[q] * s


class TrilinearFE(Discretization):
    """Q1 voxel elements, 8 Gauss points per voxel, fields at the voxel corners."""

    name = "fe"
    nq = 8
    weights = np.full(8, 1.0 / 8.0)

    def __init__(self, grid):
        super().__init__(grid)
        self.dN = shape_gradients(grid.voxel_size)
        self._ih = np.array([1.0 / h for h in grid.voxel_size])
        self._dPsum = None
        self._all_tiles = None
        self._sums = None

    def symbols(self):
        ks, _ = self.grid.index_frequencies()
        D = np.zeros((self.nq, 3) + self.grid.cshape, dtype=np.complex128)
        for a, (a1, a2, a3) in enumerate(_CORNERS):
            phase = np.exp(1j * (ks[0] * a1 + ks[1] * a2 + ks[2] * a3))
            for q in range(self.nq):
                for d in range(3):
                    if self.dN[q, a, d] != 0.0:
                        D[q, d] += self.dN[q, a, d] * phase
        return D

    def gradient(self, u, out):
        q1_gradient(u, self.dN, out)
        return out

    def divergence(self, P, out):
        q1_divergence(P, self.dN, self.weights, out)
        return out

    fused = True  # has :meth:`fused_apply`
    fused_at_displacement = True  # fused_apply recomputes F from the linearization point (u, Fbar)
    fft_components = (1, 3)  # the preconditioners transform scalars and vectors only

    def rigid_clusters(self, voxel_modulus):
        """The stiff clusters of a rest modulus ratio map (n1, n2, n3) on the voxel-corner nodes
        (:class:`~fftmre.discretization.fe.clusters.RigidClusters`); None if there is none."""
        rigid = RigidClusters(voxel_modulus, self.grid.voxel_size)
        return rigid if len(rigid) else None

    def rigid_bodies(self, problem):
        """The stiff clusters of ``problem`` (a CellProblem on these nodes) as exact rigid bodies:
        :class:`fftmre.discretization.fe.rigid_bodies.RigidBodies`."""
        return RigidBodies(problem)

    def particle_split(self, clusters, voxel_modulus):
        """The particle split of the displacement preconditioner on ``clusters`` (from
        :meth:`rigid_clusters`): :class:`~fftmre.discretization.fe.particle_split.ParticleSplit`."""
        return ParticleSplit(clusters, voxel_modulus)

    def has_spurious_pressures(self):
        """Whether one pressure per voxel on this grid has plane-checkerboard modes no nodal force sees."""
        return SpuriousPressureFilter.applies(self.grid.shape)

    def pressure_filter(self, clusters=None):
        """The filter of the spurious pressure modes
        (:class:`~fftmre.discretization.fe.pressure_filter.SpuriousPressureFilter`), leaving out the
        matrix voxels whose 8 nodes all lie on the stiff ``clusters`` (their J is the particles')."""
        locked = None
        if clusters is not None:
            stiff = clusters.stiff.reshape(self.grid.shape)
            locked = (corner_sum(node_max(stiff)) == 8) & ~stiff
        return SpuriousPressureFilter(self.grid.shape, exclude=locked)

    def pressure_jumps(self, model, delta, clusters=None):
        """The jump-stabilisation term of the constraint rows
        (:class:`~fftmre.discretization.fe.pressure_jumps.PressureJumps`), weight ``delta``, leaving
        out the matrix voxels whose J the stiff ``clusters`` set (the pressures exact rigid bodies drop,
        :func:`~fftmre.discretization.fe.rigid_bodies.locking_voxels`), so that the full system and
        the rigid-body space carry the same term."""
        locked = self.locked_voxels(clusters) if clusters is not None else None
        return PressureJumps.of_model(model, self.grid, delta, exclude=locked)

    def locked_voxels(self, clusters):
        """(n1, n2, n3) bool: the voxels outside the stiff ``clusters`` whose J the clusters set
        (:func:`~fftmre.discretization.fe.rigid_bodies.locking_voxels` on the clusters' nodes)."""
        stiff = clusters.stiff.reshape(self.grid.shape)
        return locking_voxels(node_max(stiff) > 0, stiff)

    def fused_tiles(self, active=None):
        """The voxel walk of :meth:`fused_apply` over the voxels ``active`` (bool, grid shape; None:
        all), for its ``tiles`` argument."""
        return tiles(self.grid.shape, active)

    def fused_apply(self, u, Fbar, nhc, du, dFbar, laws, dp, out, dc, tiles=None):
        """out = G^T w dP and dc in one pass, dP the tangent action at F = Fbar + G u.

        ``nhc``: mu J^-2/3 per point (:func:`fftmre.materials.neohooke.isochoric_factor`); ``laws``:
        :meth:`fftmre.materials.model.MechanicsModel.voxel_laws`. Returns the cell average of dP (3, 3).
        Same result as gradient -> tangent_apply -> divergence, without per-point dF, dP fields.
        ``tiles`` (:meth:`fused_tiles`): visit only these voxels (the others add nothing; their dc is 0).
        """
        mu, inc, p, gamma, Jbar, A_el, el_off, A_v, v_off, v_sym = laws
        if self._dPsum is None:
            self._dPsum = np.empty((self.grid.shape[0], 9))
        if tiles is None:
            if self._all_tiles is None:
                self._all_tiles = self.fused_tiles()
            tiles = self._all_tiles
        q1_fused_apply(u, np.ascontiguousarray(Fbar, dtype=np.float64), du,
                       np.ascontiguousarray(dFbar, dtype=np.float64), self._ih, float(self.weights[0]), nhc, inc, p,
                       gamma, Jbar, dp, A_el, el_off, A_v, v_off, v_sym, out, dc, self._dPsum, *tiles)
        return self._dPsum.sum(axis=0).reshape(3, 3) / self.grid.n_voxels

    fused_coupled = True  # has :meth:`fused_coupled_apply`

    def fused_coupled_apply(self, u, Fbar, phi, Hbar, nhc, S, du, dFbar, dphi, dHbar, laws, dp, out, out_phi, dc):
        """The coupled Newton operator in one pass: out = G^T w dP, out_phi = G^T w dB, and dc.

        At F = Fbar + G u, H = Hbar - G phi (phi (1, n1, n2, n3), Hbar (3,), scaled field units) for
        dF = dFbar + G du, dH = dHbar - G dphi: dP the mechanical tangent action (as
        :meth:`fused_apply`, ``nhc`` and ``laws`` the same) plus the magnetic Hessian and cross
        terms from the scalars ``S`` (n_points, 3) of
        :func:`fftmre.materials.magnetic_model.magnetic_state`; dB the linearized induction. Same
        result as the per-point path (gradient -> tangents -> divergence). Returns the cell averages
        (dP_mech (3, 3) before the field's terms, dP (3, 3) with them, dB (3,)).
        """
        mu, inc, p, gamma, Jbar, A_el, el_off, A_v, v_off, v_sym = laws
        if self._sums is None:
            self._sums = np.empty((self.grid.shape[0], N_SUMS))
        q1_fused_coupled_apply(u, np.ascontiguousarray(Fbar, dtype=np.float64), phi,
                               np.ascontiguousarray(Hbar, dtype=np.float64), S, du,
                               np.ascontiguousarray(dFbar, dtype=np.float64), dphi,
                               np.ascontiguousarray(dHbar, dtype=np.float64), self._ih, float(self.weights[0]), nhc,
                               inc, p, gamma, Jbar, dp, A_el, el_off, A_v, v_off, v_sym, out, out_phi, dc, self._sums)
        tot = self._sums.sum(axis=0) / self.grid.n_voxels
        return tot[:9].reshape(3, 3), tot[9:18].reshape(3, 3), tot[18:21]
