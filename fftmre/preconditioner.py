"""Reference-medium Green operators, built once per solve, applied with FFTs.

For a homogeneous isotropic reference (shear modulus mu0, lambda0 = 0) the
discrete operator G^T C0 G of any discretization is a 3x3 Hermitian matrix per
frequency, K0(k) = sum_q w_q D_q^H C0 D_q, whose inverse is exact for that
discretization (Ladecky et al. 2023). The pressure block is, by default, the
augmented-Lagrangian Schur complement approximation S^-1 ~ (gamma + 4/3 mu) per
voxel ("diagonal"), or the exact reference Schur complement
S0(k) = B(k) K0(k)^-1 B(k)^H scaled per voxel by the local stiffness ("spectral");
both give stiff particles and the soft matrix the same conditioning, and they
differ only on the Q1-P0 spurious pressure modes (see _build). The reference
medium can be rebuilt from the deformed state (update_reference).
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, parallel=True)
def apply_hermitian3(Kp, xr, outr):
    """out[:, f] = K[:, :, f] @ x[:, f] for every frequency f, K Hermitian and packed (see pack_hermitian3).

    x, out: float views (3, 2 nf) of complex (3, nf) arrays (re, im interleaved). Half the memory
    traffic of the full complex 3x3 per frequency, and no complex arithmetic (which numba does not
    vectorize here).
    """
    n = Kp.shape[1]
    nchunk = (n + 1023) // 1024
    for ch in numba.prange(nchunk):
        for f in range(ch * 1024, min(n, (ch + 1) * 1024)):
            a0r = xr[0, 2 * f]
            a0i = xr[0, 2 * f + 1]
            a1r = xr[1, 2 * f]
            a1i = xr[1, 2 * f + 1]
            a2r = xr[2, 2 * f]
            a2i = xr[2, 2 * f + 1]
            d0 = Kp[0, f]
            d1 = Kp[1, f]
            d2 = Kp[2, f]
            br = Kp[3, f]  # K01
            bi = Kp[4, f]
            cr = Kp[5, f]  # K02
            ci = Kp[6, f]
            er = Kp[7, f]  # K12
            ei = Kp[8, f]
            # row 0: d0 a0 + K01 a1 + K02 a2
            outr[0, 2 * f] = d0 * a0r + (br * a1r - bi * a1i) + (cr * a2r - ci * a2i)
            outr[0, 2 * f + 1] = d0 * a0i + (br * a1i + bi * a1r) + (cr * a2i + ci * a2r)
            # row 1: conj(K01) a0 + d1 a1 + K12 a2
            outr[1, 2 * f] = (br * a0r + bi * a0i) + d1 * a1r + (er * a2r - ei * a2i)
            outr[1, 2 * f + 1] = (br * a0i - bi * a0r) + d1 * a1i + (er * a2i + ei * a2r)
            # row 2: conj(K02) a0 + conj(K12) a1 + d2 a2
            outr[2, 2 * f] = (cr * a0r + ci * a0i) + (er * a1r + ei * a1i) + d2 * a2r
            outr[2, 2 * f + 1] = (cr * a0i - ci * a0r) + (er * a1i - ei * a1r) + d2 * a2i


@numba.njit(cache=True, parallel=True)
def apply_isotropic_fourier(x1, x2, x3, mu0, m, xr, outr):
    """out = K0(xi)^-1 x with K0 = mu0 |xi|^2 I + m xi xi^T (isotropic reference, Fourier symbols i xi):
    K0^-1 = (I - m / (mu0 + m) xi xi^T / |xi|^2) / (mu0 |xi|^2), zero where xi = 0. The wave numbers
    come per axis (x1, x2, x3), so nothing is stored per frequency. x, out: float views (3, n1, n2, 2 m3)."""
    n1, n2, m2 = xr.shape[1], xr.shape[2], xr.shape[3]
    f = m / (mu0 + m)
    for a in numba.prange(n1):
        for b in range(n2):
            for k in range(m2 // 2):
                s0, s1, s2 = x1[a], x2[b], x3[k]
                q = s0 * s0 + s1 * s1 + s2 * s2
                if q == 0.0:
                    for c in range(3):
                        outr[c, a, b, 2 * k] = 0.0
                        outr[c, a, b, 2 * k + 1] = 0.0
                    continue
                c1 = 1.0 / (mu0 * q)
                c2 = f / q
                dr = s0 * xr[0, a, b, 2 * k] + s1 * xr[1, a, b, 2 * k] + s2 * xr[2, a, b, 2 * k]
                di = s0 * xr[0, a, b, 2 * k + 1] + s1 * xr[1, a, b, 2 * k + 1] + s2 * xr[2, a, b, 2 * k + 1]
                outr[0, a, b, 2 * k] = c1 * (xr[0, a, b, 2 * k] - c2 * s0 * dr)
                outr[0, a, b, 2 * k + 1] = c1 * (xr[0, a, b, 2 * k + 1] - c2 * s0 * di)
                outr[1, a, b, 2 * k] = c1 * (xr[1, a, b, 2 * k] - c2 * s1 * dr)
                outr[1, a, b, 2 * k + 1] = c1 * (xr[1, a, b, 2 * k + 1] - c2 * s1 * di)
                outr[2, a, b, 2 * k] = c1 * (xr[2, a, b, 2 * k] - c2 * s2 * dr)
                outr[2, a, b, 2 * k + 1] = c1 * (xr[2, a, b, 2 * k + 1] - c2 * s2 * di)


@numba.njit(cache=True)
def apply_isotropic_nyquist_lines(lines, sigma, mu0, m, xr, outr):
    """The same inverse at the Nyquist lines (a, b, k, d) of the Fourier scheme, where the symbol is
    the real sigma_d e_d: K0^-1 = (I - m / (mu0 + m) e_d e_d^T) / (mu0 sigma_d^2) (overwrites the
    zeros :func:`apply_isotropic_fourier` wrote there)."""
    f = m / (mu0 + m)
    for e in range(lines.shape[0]):
        a, b, k, d = lines[e, 0], lines[e, 1], lines[e, 2], lines[e, 3]
        c1 = 1.0 / (mu0 * sigma[e] * sigma[e])
        for c in range(3):
            g = c1 * (1.0 - f) if c == d else c1
            outr[c, a, b, 2 * k] = g * xr[c, a, b, 2 * k]
            outr[c, a, b, 2 * k + 1] = g * xr[c, a, b, 2 * k + 1]


def pack_hermitian3(K):
    """(3, 3, nf) Hermitian -> (9, nf) float: K00, K11, K22 (real), then re/im of K01, K02, K12."""
    return np.ascontiguousarray(np.stack([K[0, 0].real, K[1, 1].real, K[2, 2].real,
                                          K[0, 1].real, K[0, 1].imag, K[0, 2].real, K[0, 2].imag,
                                          K[1, 2].real, K[1, 2].imag]))


def unpack_hermitian3(Kp):
    """The inverse of :func:`pack_hermitian3`: (9, nf) -> (3, 3, nf) complex."""
    K = np.empty((3, 3, Kp.shape[1]), dtype=np.complex128)
    for i in range(3):
        K[i, i] = Kp[i]
    K[0, 1] = Kp[3] + 1j * Kp[4]
    K[0, 2] = Kp[5] + 1j * Kp[6]
    K[1, 2] = Kp[7] + 1j * Kp[8]
    K[1, 0] = np.conj(K[0, 1])
    K[2, 0] = np.conj(K[0, 2])
    K[2, 1] = np.conj(K[1, 2])
    return K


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


def anisotropic_reference_stiffness(D, weights, C0, G0):
    """K0[i, k, freq] of an anisotropic reference medium: sum_q w_q D_q^H C0 D_q + B^H G0 B.

    C0, G0: (3, 3, 3, 3) major-symmetric tangents (dP_ij / dF_kl): C0 acts at every quadrature point,
    G0 on the voxel-mean gradient B = sum_q w_q D_q (the augmented-Lagrangian term gamma cof (x) cof,
    which the constraint sees only through the voxel-mean dilatation). With the isotropic C0 and
    G0 = gamma0 I (x) I this is :func:`reference_stiffness`.
    """
    cs = D.shape[2:]
    # O[j, l] = sum_q w_q conj(D_qj) D_ql: C0 is the same at every point, so the quadrature sum
    # factors out and the build costs 9 + 81 array operations whatever the number of points
    O = np.einsum("q,qj...,ql...->jl...", weights, np.conj(D), D)
    B = np.tensordot(weights, D, axes=(0, 0))
    OB = np.conj(B)[:, None] * B[None, :]
    K = np.einsum("ijkl,jl...->ik...", np.asarray(C0, dtype=np.complex128), O)
    K += np.einsum("ijkl,jl...->ik...", np.asarray(G0, dtype=np.complex128), OB)
    assert K.shape == (3, 3) + cs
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

    #: the spectral pressure block floors the reference Schur complement S0(k) at this fraction of its
    #: maximum (the modes the voxel-mean divergence cannot see need only a finite weight)
    SCHUR_FLOOR = 1e-2

    def __init__(self, disc, mu0, local_modulus, lam0=0.0, gamma0=0.0, pressure_block="diagonal",
                 schur_floor=None):
        if pressure_block not in ("diagonal", "spectral"):
            raise ValueError(f"pressure_block must be 'diagonal' or 'spectral', got {pressure_block!r}")
        self.pressure_block = pressure_block
        self.schur_floor = float(self.SCHUR_FLOOR if schur_floor is None else schur_floor)
        if not 0.0 < self.schur_floor <= 1.0:
            raise ValueError(f"schur_floor must be in (0, 1], got {schur_floor!r}")
        grid = disc.grid
        self.grid = grid
        self.disc = disc
        self.mu0 = float(mu0)
        self.lam0 = float(lam0)
        self.gamma0 = float(gamma0)
        I = np.eye(3)
        # the reference tangents (dP/dF at the points, and on the voxel-mean gradient): isotropic
        # until update_reference() replaces them by the deformed matrix's
        self.C0 = (self.mu0 * (np.einsum("ik,jl->ijkl", I, I) + np.einsum("il,jk->ijkl", I, I))
                   + self.lam0 * np.einsum("ij,kl->ijkl", I, I))
        self.G0 = self.gamma0 * np.einsum("ij,kl->ijkl", I, I)
        self.cbar = I.copy()  # direction of the constraint row: dJ = cbar : grad du
        self.reference = "isotropic"
        self.s = np.sqrt(np.asarray(local_modulus, dtype=np.float64) / self.mu0).reshape(grid.shape)
        self._build(isotropic=True)
        self._uh = grid.empty_complex(3)
        self._vh = grid.empty_complex(3)
        self._pr = grid.empty_real()
        self._ph = grid.empty_complex()

    def _build(self, isotropic=False):
        """Kinv and the pressure Schur complement from C0, G0 and cbar."""
        grid, disc = self.grid, self.disc
        D = disc.symbols()
        if isotropic:
            K0 = reference_stiffness(D, disc.weights, self.mu0, self.lam0, self.gamma0)
        else:
            K0 = anisotropic_reference_stiffness(D, disc.weights, self.C0, self.G0)
        Kinv = invert_hermitian3(K0)
        Kinv[:, :, 0, 0, 0] = 0.0  # the mean of a fluctuation is zero
        Kinv = Kinv.reshape(3, 3, -1)
        # what apply_u reads: 9 doubles per frequency, or nothing for the isotropic reference of the
        # Fourier scheme, whose inverse has a closed form in the per-axis wave numbers
        closed_form = isotropic and disc.closed_form_reference and self.mu0 + self.lam0 + self.gamma0 > -self.mu0
        self._Kp = None if closed_form else pack_hermitian3(Kinv)
        B = np.tensordot(disc.weights, D, axes=(0, 0))  # (3, *cshape)
        # the constraint row of the reference: dJ = cbar_ij d_j u_i
        Bf = np.tensordot(self.cbar, B, axes=(1, 0)).reshape(3, -1) if not isotropic else B.reshape(3, -1)
        S0 = np.einsum("if,ikf,kf->f", Bf, Kinv, np.conj(Bf)).real.reshape(grid.cshape)
        # modes the voxel-mean divergence cannot see (k = 0, Q1-P0 checkerboards, Nyquist)
        # are floored: they are (near-)null modes of the system and only need a finite weight
        Smax = S0.max() if S0.size > 1 else 1.0
        S0[0, 0, 0] = Smax  # the mean pressure is set by the macroscopic stress rows
        self.Sinv = 1.0 / np.maximum(S0, self.schur_floor * Smax)
        # "diagonal": the augmented-Lagrangian Schur complement approximation S^-1 ~ (gamma + 4/3 mu)
        # per voxel (Fortin-Glowinski; Benzi-Olshanskii). With gamma = 50 mu the reference S0(k) is
        # flat at 1/Smax except near the Q1-P0 spurious pressure modes (B(k) ~ 0), which "spectral"
        # weights up to 100x. At F = I those modes are null and the weight is harmless; once the
        # matrix deforms they couple weakly (cof F != I) and the 100x weight turns them into a
        # cluster of tiny eigenvalues of the preconditioned operator: measured at 8^3, SC 20 %,
        # contrast 1e3, MINRES to 1e-6 at 20 % compression 869 (spectral) vs 485 (diagonal) iterations.
        # It is also two FFTs cheaper per iteration.
        self.pdiag = (self.s * self.s / Smax).ravel()
        del D, K0, Kinv

    @property
    def Kinv(self):
        """The reference inverse K0(k)^-1 (3, 3, n_frequencies), complex (unpacked: a copy)."""
        if self._Kp is not None:
            return unpack_hermitian3(self._Kp)
        cols = []
        for j in range(3):  # K0^-1 e_j at every frequency, by the kernel apply_u uses
            e = self.grid.empty_complex(3)
            e[...] = 0.0
            e[j] = 1.0
            o = self.grid.empty_complex(3)
            self._apply_closed_form(e, o)
            cols.append(o.reshape(3, -1))
        return np.stack(cols, axis=1)

    def _apply_closed_form(self, xh, out):
        """out = K0^-1 xh for the isotropic Fourier reference (complex (3, *cshape) arrays)."""
        m = self.mu0 + self.lam0 + self.gamma0
        apply_isotropic_fourier(*self.disc._xi, self.mu0, m, xh.view(np.float64), out.view(np.float64))
        if self.disc._nyq_sigma.size:
            apply_isotropic_nyquist_lines(self.disc._nyq_lines, self.disc._nyq_sigma, self.mu0, m,
                                          xh.view(np.float64), out.view(np.float64))

    def update_reference(self, problem):
        """Replace the isotropic reference by the tangent of the soft phase at the current state.

        The isotropic reference is the exact rest tangent of the matrix; at finite strain the
        matrix tangent is anisotropic and, above all, the augmented-Lagrangian term gamma
        (cof F : grad du)^2 penalises a different direction than gamma (div du)^2: with gamma = 50 mu
        a 10 % stretch makes a mismatch of ~5 mu in the bulk of the matrix. This averages, over the
        points of the softest phase(s), dP/dF (material + pressure geometric stiffness) and
        gamma cof (x) cof, and rebuilds the 3x3 inverse per frequency (same cost as the first build).
        Exact for a homogeneously deformed cell (tests/test_preconditioner.py); on the SC lattice it
        is worse than the rest tangent (bench/studies/DEFORMED_KRYLOV.md: the bulk-dominated average misfits
        the gaps further), hence an option. Must follow problem.evaluate() at the state (it uses
        problem.F, p, Jbar), and problem.set_control() after it (the macro block follows C0 + G0).
        """
        model = problem.model
        nq, w = problem.nq, problem.w
        F = problem.F.reshape(-1, 3, 3)
        rm = model.ref_modulus
        sel_v = np.flatnonzero(rm <= rm.min() * (1.0 + 1e-9))
        npts = F.shape[0]
        dF = np.zeros((npts, 3, 3))
        dP = np.empty((npts, 3, 3))
        dc = np.zeros(problem.nv)
        dp = np.zeros(problem.nv)
        wv = np.tile(w, sel_v.size) / sel_v.size  # point weights of the selected voxels, summing to 1
        pts = (sel_v[:, None] * nq + np.arange(nq)[None, :]).ravel()
        cof = np.empty((npts, 3, 3))
        from .materials.neohooke import cofactors
        cofactors(F, cof)
        cof_v = np.tensordot(cof.reshape(problem.nv, nq, 3, 3), w, axes=(1, 0))  # voxel means (nv, 3, 3)
        gam = model.gamma
        Cavg = np.zeros((3, 3, 3, 3))
        for k in range(3):
            for l in range(3):
                dF[...] = 0.0
                dF[:, k, l] = 1.0
                dP[...] = 0.0
                model.tangent_apply(F, problem.p, problem.Jbar, dF, dp, dP, dc)
                Cavg[:, :, k, l] = np.tensordot(wv, dP[pts], axes=(0, 0))
        # the uniform dF also excited the augmented term gamma cof_q (cbar_e : dF); move it to G0
        gq = np.repeat(gam[sel_v], nq) * wv
        Cq = np.einsum("m,mij,mkl->ijkl", gq, cof[pts], np.repeat(cof_v[sel_v], nq, axis=0))
        G0 = np.einsum("e,eij,ekl->ijkl", gam[sel_v] / sel_v.size, cof_v[sel_v], cof_v[sel_v])
        C0 = Cavg - Cq
        # major symmetry (the tangent of an energy; averaging keeps it, round-off aside)
        C0 = 0.5 * (C0 + C0.transpose(2, 3, 0, 1))
        G0 = 0.5 * (G0 + G0.transpose(2, 3, 0, 1))
        self.C0, self.G0 = C0, G0
        self.cbar = cof_v[sel_v].mean(axis=0)
        self.reference = "tangent"
        self._build(isotropic=False)

    def macro_inverse(self, free_idx):
        """Inverse of the reference stiffness restricted to the free components of Fbar (9x9 Voigt-free)."""
        C0 = (self.C0 + self.G0).reshape(9, 9)
        sub = C0[np.ix_(free_idx, free_idx)]
        return np.linalg.inv(sub) if sub.size else sub

    def apply_u(self, r, out):
        """out = K0^-1 r for a nodal vector field r (3, n1, n2, n3)."""
        self.grid.rfft(r, self._uh)
        if self._Kp is None:
            self._apply_closed_form(self._uh, self._vh)
        else:
            apply_hermitian3(self._Kp, self._uh.reshape(3, -1).view(np.float64),
                             self._vh.reshape(3, -1).view(np.float64))
        self.grid.irfft(self._vh, out)
        return out

    def apply_p(self, r, out, pdiag=None):
        """out = s * IFFT(FFT(s * r) / Sn): the locally scaled inverse reference Schur complement.

        With pressure_block="diagonal": out = s^2 r / max_k S0(k), the local augmented-Lagrangian scaling.
        """
        if self.pressure_block == "diagonal":
            np.multiply(self.pdiag if pdiag is None else pdiag, r.ravel(), out=out.reshape(-1))
            return out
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
    vanishes (the mean; for ``"fourier"`` also the modes made of the Nyquist frequencies of two or three
    axes alone) are mapped to 0.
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
