"""Reference-medium Green operators, built once per solve, applied with FFTs.

For a homogeneous isotropic reference (shear modulus mu0, lambda0 = 0) the
discrete operator G^T C0 G of any discretization is a 3x3 Hermitian matrix per
frequency, K0(k) = sum_q w_q D_q^H C0 D_q, whose inverse is exact for that
discretization (Ladecky et al. 2023). The pressure block uses the exact
reference Schur complement S0(k) = B(k) K0(k)^-1 B(k)^H, scaled per voxel by the
local stiffness so that stiff particles and the soft matrix see the same
conditioning.
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, parallel=True)
def apply_hermitian3(Kinv, x, out):
    """out[:, f] = Kinv[:, :, f] @ x[:, f] for every frequency f (flattened)."""
    n = x.shape[1]
    for f in numba.prange(n):
        a0 = x[0, f]
        a1 = x[1, f]
        a2 = x[2, f]
        out[0, f] = Kinv[0, 0, f] * a0 + Kinv[0, 1, f] * a1 + Kinv[0, 2, f] * a2
        out[1, f] = Kinv[1, 0, f] * a0 + Kinv[1, 1, f] * a1 + Kinv[1, 2, f] * a2
        out[2, f] = Kinv[2, 0, f] * a0 + Kinv[2, 1, f] * a1 + Kinv[2, 2, f] * a2


def reference_stiffness(D, weights, mu0, lam0=0.0, gamma0=0.0):
    """K0[i, k, freq]: the discrete operator of an isotropic reference medium.

    Energy per voxel: sum_q w_q [mu0 |sym grad u|^2 * 2 / 2 + lam0/2 (div_q u)^2] + gamma0/2 (mean div u)^2,
    i.e. C0 = mu0 (I4 + I4^T) + lam0 I x I at every quadrature point plus gamma0 on the
    voxel-mean dilatation (the augmented-Lagrangian term of the incompressibility constraint).
    """
    nq = D.shape[0]
    cs = D.shape[2:]
    K = np.zeros((3, 3) + cs, dtype=np.complex128)
    for q in range(nq):
        Dq = D[q]
        Dc = np.conj(Dq)
        nrm = (Dq * Dc).real.sum(axis=0)
        for i in range(3):
            K[i, i] += weights[q] * mu0 * nrm
            for k in range(3):
                K[i, k] += weights[q] * (mu0 * Dc[k] * Dq[i] + lam0 * Dc[i] * Dq[k])
    if gamma0:
        B = np.tensordot(weights, D, axes=(0, 0))
        Bc = np.conj(B)
        for i in range(3):
            for k in range(3):
                K[i, k] += gamma0 * Bc[i] * B[k]
    return K


def invert_hermitian3(K):
    """Batched inverse of 3x3 matrices K[:, :, ...]; singular frequencies (all-zero rows) give 0."""
    A = np.moveaxis(K.reshape(3, 3, -1), 2, 0)  # (n, 3, 3)
    scale = np.abs(A).max(axis=(1, 2))
    ok = scale > 1e-12 * scale.max()
    inv = np.zeros_like(A)
    inv[ok] = np.linalg.inv(A[ok])
    return np.ascontiguousarray(np.moveaxis(inv, 0, 2)).reshape(K.shape)


class MechanicalPreconditioner:
    """Block-diagonal SPD preconditioner diag(K0^-1, S^-1, F-block) for the saddle-point Newton system.

    Parameters
    ----------
    disc : Discretization
    mu0 : float, reference shear modulus (scaled units)
    local_modulus : (n_voxels,) local stiffness for the pressure block (0 where no pressure)
    """

    def __init__(self, disc, mu0, local_modulus, lam0=0.0, gamma0=0.0):
        grid = disc.grid
        self.grid = grid
        self.mu0 = float(mu0)
        D = disc.symbols()
        self.lam0 = float(lam0)
        self.gamma0 = float(gamma0)
        K0 = reference_stiffness(D, disc.weights, self.mu0, self.lam0, self.gamma0)
        Kinv = invert_hermitian3(K0)
        Kinv[:, :, 0, 0, 0] = 0.0  # the mean of a fluctuation is zero
        self.Kinv = Kinv.reshape(3, 3, -1)
        B = np.tensordot(disc.weights, D, axes=(0, 0))  # (3, *cshape)
        Bf = B.reshape(3, -1)
        S0 = np.einsum("if,ikf,kf->f", Bf, self.Kinv, np.conj(Bf)).real.reshape(grid.cshape)
        # modes the voxel-mean divergence cannot see (k = 0, Q1-P0 checkerboards, Nyquist)
        # are floored: they are (near-)null modes of the system and only need a finite weight
        Smax = S0.max() if S0.size > 1 else 1.0
        S0[0, 0, 0] = Smax  # the mean pressure is set by the macroscopic stress rows
        self.Sinv = 1.0 / np.maximum(S0, 1e-2 * Smax)
        self.s = np.sqrt(np.asarray(local_modulus, dtype=np.float64) / self.mu0).reshape(grid.shape)
        self._uh = grid.empty_complex(3)
        self._vh = grid.empty_complex(3)
        self._pr = grid.empty_real()
        self._ph = grid.empty_complex()
        del D, K0

    def macro_inverse(self, free_idx):
        """Inverse of the reference stiffness restricted to the free components of Fbar (9x9 Voigt-free)."""
        I = np.eye(3)
        C0 = (self.mu0 * (np.einsum("ik,jl->ijkl", I, I) + np.einsum("il,jk->ijkl", I, I))
              + (self.lam0 + self.gamma0) * np.einsum("ij,kl->ijkl", I, I)).reshape(9, 9)
        sub = C0[np.ix_(free_idx, free_idx)]
        return np.linalg.inv(sub) if sub.size else sub

    def apply_u(self, r, out):
        """out = K0^-1 r for a nodal vector field r (3, n1, n2, n3)."""
        self.grid.rfft(r, self._uh)
        apply_hermitian3(self.Kinv, self._uh.reshape(3, -1), self._vh.reshape(3, -1))
        self.grid.irfft(self._vh, out)
        return out

    def apply_p(self, r, out):
        """out = s * IFFT(FFT(s * r) / Sn): the locally scaled inverse reference Schur complement."""
        np.multiply(self.s, r.reshape(self.grid.shape), out=self._pr)
        self.grid.rfft(self._pr, self._ph)
        self._ph *= self.Sinv
        self.grid.irfft(self._ph, self._pr)
        o = out.reshape(self.grid.shape)
        np.multiply(self.s, self._pr, out=o)
        return out


class MagneticPreconditioner:
    """Inverse of the reference operator G^T w mu_ref G of the discretization, by FFT.

    ``k0(xi) = mu_ref sum_q w_q |D_q(xi)|^2`` is a real scalar per frequency; frequencies where it
    vanishes (the mean; for ``"fourier"`` also the Nyquist-only modes) are mapped to 0.
    """

    def __init__(self, disc, mu_ref):
        self.grid = grid = disc.grid
        self.mu_ref = float(mu_ref)
        if not self.mu_ref > 0:
            raise ValueError(f"reference permeability must be > 0, got {mu_ref}")
        D = disc.symbols()
        k0 = np.zeros(grid.cshape)
        for q in range(D.shape[0]):
            for d in range(3):
                k0 += disc.weights[q] * (D[q, d].real ** 2 + D[q, d].imag ** 2)
        del D
        kmax = k0.max()
        ok = k0 > 1e-12 * kmax
        kinv = np.zeros(grid.cshape)
        kinv[ok] = 1.0 / (self.mu_ref * k0[ok])
        kinv[0, 0, 0] = 0.0
        self.kinv = kinv
        self.symbol = k0  # sum_q w_q |D_q|^2 (1/m^2)
        self._rh = grid.empty_complex(1)
        self._zr = grid.empty_real(1)

    def apply(self, r, out):
        """out = (G^T w mu_ref G)^+ r for a nodal scalar field (any shape with n1*n2*n3 entries)."""
        g = self.grid
        g.rfft(r.reshape((1,) + g.shape), self._rh)
        self._rh *= self.kinv
        g.irfft(self._rh, self._zr)
        out.reshape(self._zr.shape)[...] = self._zr
        return out
