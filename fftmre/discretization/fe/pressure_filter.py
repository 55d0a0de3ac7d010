"""The spurious pressure modes of Q1-P0 (one pressure per voxel): the plane checkerboards, and the
filter that takes them out of the diagonal pressure block (docs/physics.md section 4.6).

The trilinear scheme provides it (:meth:`fftmre.discretization.fe.TrilinearFE.pressure_filter`);
the solver asks the scheme whether its grid has such modes and for the filter.
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def plane_checkerboard_moments(r, w, c):
    """c = V^T (w r) for the plane checkerboards of a voxel field r weighted by w (n1, n2, n3):
    c[k] = sum_ij (-1)^(i+j) w r[i, j, k] (planes normal to 3), then n2 entries for planes normal to 2,
    then n1 for planes normal to 1."""
    n1, n2, n3 = r.shape
    c[:] = 0.0
    for i in range(n1):
        for j in range(n2):
            for k in range(n3):
                v = w[i, j, k] * r[i, j, k]
                c[k] += v if (i + j) % 2 == 0 else -v
                c[n3 + j] += v if (i + k) % 2 == 0 else -v
                c[n3 + n2 + i] += v if (j + k) % 2 == 0 else -v


@numba.njit(cache=True)
def add_plane_checkerboards(y, w, out):
    """out += w * V y: the plane checkerboards weighted by y (layout of plane_checkerboard_moments),
    times the voxel weight w (n1, n2, n3)."""
    n1, n2, n3 = out.shape
    for i in range(n1):
        for j in range(n2):
            for k in range(n3):
                s = y[k] if (i + j) % 2 == 0 else -y[k]
                s += y[n3 + j] if (i + k) % 2 == 0 else -y[n3 + j]
                s += y[n3 + n2 + i] if (j + k) % 2 == 0 else -y[n3 + n2 + i]
                out[i, j, k] += w[i, j, k] * s


class SpuriousPressureFilter:
    """Removes the spurious pressure modes of Q1-P0 (one pressure per voxel) from the pressure block.

    On a periodic grid the voxel checkerboard of any grid plane, p = (-1)^(i+j) on plane k and 0
    elsewhere (likewise for the other two orientations), exerts no nodal force: B^T p = 0 for the
    undeformed Q1 divergence (its symbol vanishes wherever two wave numbers are at Nyquist). These
    3n - 2 modes carry no physics at F = I; in a deformed cell B^T is no longer blind to them and
    they become near-null modes of the Schur complement: the Newton pressure fills with plane
    checkerboards, MINRES stalls on them, and |J - 1| stops falling (a random 20 % draw, 20^3, every
    gap >= 2 voxels, particles capped at 1e4: at its stalled Newton step 80 % of the pressure's energy lies within one
    wave number of the two-axis Nyquist lines, 5.7 % of the Fourier modes; bench/studies/PRESSURE_FILTER.md).

    The filter takes them out of the preconditioner's pressure block in the metric of that block:
    M_p = D - V (V^T D^-1 V)^+ V^T (D: the diagonal pressure block), which is zero on D^-1 V and
    D elsewhere. Krylov corrections then never build these modes, the Newton norms ignore the
    constraint residual along D^-1 V, and |J - 1| is measured on the controlled part
    (:meth:`controlled`). A field that varies along one axis only (a laminate, a homogeneous cell)
    has no component in these modes: such solutions are unchanged. Axes must be even in pairs
    (a plane checkerboard on an odd axis pair does not close periodically); the orientations whose
    two in-plane axes are not both even are left out.

    ``exclude``: voxels taken out of V (their rows of V set to zero), for matrix voxels whose 8 nodes
    all lie on near-rigid particles: their J is set by the particles' motion, and a checkerboard through
    them is no spurious mode; filtering them stalled a random draw with 26 such voxels that converges
    without them (7 Newton / 7098 Krylov iterations; unfiltered 20 / 50821).
    """

    def __init__(self, shape, exclude=None):
        n1, n2, n3 = (int(v) for v in shape)
        self.shape = (n1, n2, n3)
        # voxels left out of V (locked between near-rigid particles: their checkerboards are not spurious)
        self.m = np.ones(self.shape) if exclude is None else (~np.asarray(exclude, bool)).reshape(self.shape) * 1.0
        use = self._orientations(self.shape)
        self.keep = np.concatenate([np.full(n3, use[2]), np.full(n2, use[1]), np.full(n1, use[0])])
        self._c = np.empty(n1 + n2 + n3)
        self._cache = {}

    @staticmethod
    def _orientations(shape):
        """Per plane normal (axis 1, 2, 3): whether both in-plane axes are even."""
        even = [int(n) % 2 == 0 for n in shape]
        return [even[1] and even[2], even[0] and even[2], even[0] and even[1]]

    @staticmethod
    def applies(shape):
        """Whether a grid of this shape has any spurious plane-checkerboard modes."""
        return any(SpuriousPressureFilter._orientations(shape))

    def _gram_pinv(self, D):
        """(V^T D^-1 V)^+ for the diagonal pressure block D (cached per array)."""
        key = id(D)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is D:
            return hit[1]
        n1, n2, n3 = self.shape
        w = self.m / D.reshape(self.shape)
        sa = np.array([1.0, -1.0])
        si, sj, sk = (np.resize(sa, n) for n in self.shape)
        G = np.zeros((n1 + n2 + n3, n1 + n2 + n3))
        o3, o2, o1 = 0, n3, n3 + n2
        # same orientation: planes are disjoint, the checkerboard squared is 1
        G[o3:o3 + n3, o3:o3 + n3] = np.diag(w.sum(axis=(0, 1)))
        G[o2:o2 + n2, o2:o2 + n2] = np.diag(w.sum(axis=(0, 2)))
        G[o1:o1 + n1, o1:o1 + n1] = np.diag(w.sum(axis=(1, 2)))
        # plane k (normal 3) against plane j (normal 2): (-1)^(i+j) (-1)^(i+k) = (-1)^(j+k) on their line
        B32 = np.einsum("ijk->kj", w) * np.outer(sk, sj)
        B31 = np.einsum("ijk->ki", w) * np.outer(sk, si)
        B21 = np.einsum("ijk->ji", w) * np.outer(sj, si)
        G[o3:o3 + n3, o2:o2 + n2] = B32
        G[o2:o2 + n2, o3:o3 + n3] = B32.T
        G[o3:o3 + n3, o1:o1 + n1] = B31
        G[o1:o1 + n1, o3:o3 + n3] = B31.T
        G[o2:o2 + n2, o1:o1 + n1] = B21
        G[o1:o1 + n1, o2:o2 + n2] = B21.T
        k = self.keep
        Gk = G[np.ix_(k, k)]
        # the full checkerboard lies in all three orientations: G is singular by design
        W = np.zeros_like(G)
        W[np.ix_(k, k)] = np.linalg.pinv(Gk, rcond=1e-12, hermitian=True)
        if len(self._cache) > 4:
            self._cache.clear()
        self._cache[key] = (D, W)
        return W

    def _coefficients(self, D, r):
        plane_checkerboard_moments(r.reshape(self.shape), self.m, self._c)
        return self._gram_pinv(D) @ self._c

    def correct(self, D, r, z):
        """z -= V (V^T D^-1 V)^+ V^T r: turns z = D r into M_p r (in place; r, z: (n_voxels,))."""
        y = self._coefficients(D, r)
        add_plane_checkerboards(-y, self.m, z.reshape(self.shape))
        return z

    def controlled(self, D, e):
        """The part of a constraint residual e the filtered pressure acts on: e - D^-1 V (V^T D^-1 V)^+ V^T e."""
        y = self._coefficients(D, e)
        out = np.array(e, dtype=np.float64).reshape(self.shape)
        add_plane_checkerboards(-y, self.m / D.reshape(self.shape), out)
        return out.ravel()
