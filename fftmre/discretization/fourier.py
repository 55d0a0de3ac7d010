"""Trigonometric collocation: spectral gradient at voxel centres."""
from __future__ import annotations

import numpy as np

from .base import Discretization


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
        D = []
        for d in range(3):
            xi = ks[d] / grid.voxel_size[d]  # rad/m
            xi = np.where(nyq[d], 0.0, xi)
            D.append(np.broadcast_to(1j * xi, grid.cshape))
        self._D = np.array(D)  # (3, *cshape)
        self._uh = {}
        self._Fh = {}
        self._Fr = {}

    def symbols(self):
        return self._D[None]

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
        D = self._D
        for i in range(c):
            for j in range(3):
                np.multiply(uh[i], D[j], out=Fh[3 * i + j])
        self.grid.irfft(Fh, Freal)  # (3c, n1, n2, n3)
        out[:, 0, :, :] = Freal.reshape(c, 3, -1).transpose(2, 0, 1)
        return out

    def divergence(self, P, out):
        c = P.shape[2]
        uh, Fh, Preal = self._buffers(c)
        Preal.reshape(3 * c, -1)[...] = P[:, 0].reshape(-1, 3 * c).T
        self.grid.rfft(Preal, Fh)
        Dc = np.conj(self._D)
        for i in range(c):
            np.multiply(Fh[3 * i], Dc[0], out=uh[i])
            uh[i] += Fh[3 * i + 1] * Dc[1]
            uh[i] += Fh[3 * i + 2] * Dc[2]
        self.grid.irfft(uh, out)
        return out
