"""Trigonometric collocation: spectral gradient at voxel centres."""
from __future__ import annotations

import numba
import numpy as np

from .base import Discretization


@numba.njit(cache=True, parallel=True)
def _spectral_gradient(uh, x1, x2, x3, Fh):
    """Fh[3c+j] = i xi_j uh[c]: derivative of each component along each axis."""
    nc, n1, n2, n3 = uh.shape
    for a in numba.prange(n1):
        for b in range(n2):
            for k in range(n3):
                for c in range(nc):
                    v = 1j * uh[c, a, b, k]
                    Fh[3 * c, a, b, k] = x1[a] * v
                    Fh[3 * c + 1, a, b, k] = x2[b] * v
                    Fh[3 * c + 2, a, b, k] = x3[k] * v


@numba.njit(cache=True, parallel=True)
def _spectral_divergence(Fh, x1, x2, x3, uh):
    """uh[c] = sum_j conj(i xi_j) Fh[3c+j]: the adjoint of the spectral gradient."""
    nc, n1, n2, n3 = uh.shape
    for a in numba.prange(n1):
        for b in range(n2):
            for k in range(n3):
                for c in range(nc):
                    uh[c, a, b, k] = -1j * (x1[a] * Fh[3 * c, a, b, k] + x2[b] * Fh[3 * c + 1, a, b, k]
                                            + x3[k] * Fh[3 * c + 2, a, b, k])


class FourierCollocation(Discretization):
    """Moulinec-Suquet / Fourier-Galerkin discretization with one point per voxel.

    The derivative of a trigonometric polynomial is exact; the Nyquist modes of
    even axes have no real derivative and are removed (their symbol is zero), which
    keeps the gradient and divergence exact transposes of each other.
    """

    name = "fourier"
    nq = 1
    weights = np.ones(1)

    def __init__(self, grid):
        super().__init__(grid)
        ks, nyq = grid.index_frequencies()
        # wave numbers (rad/m) per axis; each symbol i xi_d depends on one axis only
        self._xi = [np.ascontiguousarray(np.where(nyq[d], 0.0, ks[d] / grid.voxel_size[d]).ravel())
                    for d in range(3)]
        self._uh = {}
        self._Fh = {}
        self._Fr = {}

    def symbols(self):
        sh = [(-1, 1, 1), (1, -1, 1), (1, 1, -1)]
        D = np.array([np.broadcast_to(1j * self._xi[d].reshape(sh[d]), self.grid.cshape) for d in range(3)])
        return D[None]

    def _buffers(self, c):
        if c not in self._uh:
            self._uh[c] = self.grid.empty_complex(c)
            self._Fh[c] = self.grid.empty_complex(3 * c)
            self._Fr[c] = self.grid.empty_real(3 * c)
        return self._uh[c], self._Fh[c], self._Fr[c]

    def gradient(self, u, out):
        c = u.shape[0]
        uh, Fh, Freal = self._buffers(c)
        self.grid.rfft(u, uh)
        _spectral_gradient(uh, *self._xi, Fh)
        self.grid.irfft(Fh, Freal)  # (3c, n1, n2, n3)
        out[:, 0, :, :] = Freal.reshape(c, 3, -1).transpose(2, 0, 1)
        return out

    def divergence(self, P, out):
        c = P.shape[2]
        uh, Fh, Preal = self._buffers(c)
        Preal.reshape(3 * c, -1)[...] = P[:, 0].reshape(-1, 3 * c).T
        self.grid.rfft(Preal, Fh)
        _spectral_divergence(Fh, *self._xi, uh)
        self.grid.irfft(uh, out)
        return out
