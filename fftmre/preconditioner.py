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

from .discretization.fe import corner_sum, node_max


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
        closed_form = isotropic and disc.name == "fourier" and self.mu0 + self.lam0 + self.gamma0 > -self.mu0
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
        apply_isotropic_fourier(*self.disc._xi, self.mu0, self.mu0 + self.lam0 + self.gamma0,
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
        is worse than the rest tangent (bench/DEFORMED_KRYLOV.md: the bulk-dominated average misfits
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


@numba.njit(cache=True)
def rigid_remainder(r, nodes, ptr, Y, Iinv, out):
    """out[:, node] = r - (t + w x y) on each stiff cluster's nodes, 0 elsewhere: the part of a nodal
    field a rigid motion of its cluster cannot carry (least-squares fit t, w; y = node offset from the
    cluster centroid, Iinv the inverse of sum |y|^2 I - y y^T). r, out: (3, n_nodes)."""
    out[...] = 0.0
    for c in range(ptr.size - 1):
        a, b = ptr[c], ptr[c + 1]
        t0 = t1 = t2 = 0.0
        for k in range(a, b):
            n = nodes[k]
            t0 += r[0, n]
            t1 += r[1, n]
            t2 += r[2, n]
        m = 1.0 / (b - a)
        t0 *= m
        t1 *= m
        t2 *= m
        q0 = q1 = q2 = 0.0  # sum y x (r - t)
        for k in range(a, b):
            n = nodes[k]
            d0, d1, d2 = r[0, n] - t0, r[1, n] - t1, r[2, n] - t2
            y0, y1, y2 = Y[k, 0], Y[k, 1], Y[k, 2]
            q0 += y1 * d2 - y2 * d1
            q1 += y2 * d0 - y0 * d2
            q2 += y0 * d1 - y1 * d0
        w0 = Iinv[c, 0, 0] * q0 + Iinv[c, 0, 1] * q1 + Iinv[c, 0, 2] * q2
        w1 = Iinv[c, 1, 0] * q0 + Iinv[c, 1, 1] * q1 + Iinv[c, 1, 2] * q2
        w2 = Iinv[c, 2, 0] * q0 + Iinv[c, 2, 1] * q1 + Iinv[c, 2, 2] * q2
        for k in range(a, b):
            n = nodes[k]
            y0, y1, y2 = Y[k, 0], Y[k, 1], Y[k, 2]
            out[0, n] = r[0, n] - t0 - (w1 * y2 - w2 * y1)
            out[1, n] = r[1, n] - t1 - (w2 * y0 - w0 * y2)
            out[2, n] = r[2, n] - t2 - (w0 * y1 - w1 * y0)


@numba.njit(cache=True)
def cluster_moments(r, nodes, Y, out):
    """out (3, 3) = sum over the cluster nodes of r[:, node] (X - X_c)^T: E^T r, the first moment of a
    nodal force field over the clusters (what a macroscopic strain with rigid particles works against)."""
    out[...] = 0.0
    for k in range(nodes.size):
        n = nodes[k]
        for i in range(3):
            for j in range(3):
                out[i, j] += r[i, n] * Y[k, j]


@numba.njit(cache=True)
def subtract_affine(G, nodes, Y, out):
    """out[:, node] -= G (X - X_c) on the cluster nodes: minus E G, the rigid-particle part of a strain G."""
    for k in range(nodes.size):
        n = nodes[k]
        for i in range(3):
            out[i, n] -= G[i, 0] * Y[k, 0] + G[i, 1] * Y[k, 1] + G[i, 2] * Y[k, 2]


#: clusters below this modulus ratio keep the plain reference: the split pays off from ~1e4 on (SC 20 %,
#: 20 % compression in 4 increments, pressure filter on, Krylov iterations plain / split, 8^3: 1e2
#: 1688 / 5025, 1e3 4816 / 6165, 1e4 10373 / 7486, 1e5 17848 / 7465, 1e6 24157 / 7685, 8e7 26043 / 6039;
#: 24^3: 1e3 22813 / 33015, 1e4 66169 / 38062; bench/CORE.md)
SPLIT_MIN_RATIO = 1e4


class ParticleSplit:
    """The displacement block of the preconditioner split into rigid motions and particle deformation.

    With a homogeneous reference of the matrix's modulus, the preconditioned Newton operator of a
    cell with near-rigid particles has a cluster of eigenvalues spread from ~1e5 to the contrast
    (8e7): the particles' own deformation modes, which the reference sees as soft. Here every nodal
    field is split, on the nodes of each stiff cluster (:class:`fftmre.solver.rotation.RigidClusters`),
    into the cluster's least-squares rigid motion and the remainder (an orthogonal projection P), and

        M_u = (I - P) K0^-1 (I - P) + P K0^-1 P / kappa        (kappa: the cluster's modulus ratio),

    in the variables (du + E dFbar, dp, dFbar), where E dFbar = dFbar (X - X_c) on each cluster:
    a macroscopic strain then moves the particles rigidly instead of deforming them. The particle
    cluster collapses onto the matrix's spectrum (SC 20 %, 8^3, 8e7: |theta| from 4.8e-4..7.9e7 to
    4.8e-4..28; bench/SPECTRUM.md). The cost is a second K0^-1 per application (6 FFTs more).
    Nodes that two clusters share (sub-voxel gaps) stay out of both: the projection stays orthogonal.
    """

    def __init__(self, rigid, voxel_modulus):
        """rigid: RigidClusters of the Q1 nodes; voxel_modulus: (n1, n2, n3) rest modulus ratio per voxel."""
        vm = np.asarray(voxel_modulus, float)
        n_nodes = vm.size
        modulus = node_max(vm).ravel()  # a node's modulus: the stiffest voxel it touches
        owner = np.zeros(n_nodes, np.int64)
        for flat, _ in rigid.clusters:
            owner[flat] += 1
        nodes, Y, ptr, Iinv, kap = [], [], [0], [], []
        for flat, X in rigid.clusters:
            keep = owner[flat] == 1
            if keep.sum() < 4 or modulus[flat].max() < SPLIT_MIN_RATIO:
                continue
            f, y = flat[keep], X[keep] - X[keep].mean(axis=0)
            inertia = np.eye(3) * np.einsum("ni,ni->", y, y) - y.T @ y
            nodes.append(f)
            Y.append(y)
            ptr.append(ptr[-1] + f.size)
            Iinv.append(np.linalg.inv(inertia))
            kap.append(float(modulus[f].max()))
        self.shared_nodes = int(np.count_nonzero(owner > 1))
        self._on_cluster = (owner > 0).reshape(vm.shape)
        self._soft_voxel = ~rigid.stiff
        self.n_clusters = len(nodes)
        self.nodes = np.concatenate(nodes) if nodes else np.zeros(0, np.int64)
        self.Y = np.concatenate(Y) if Y else np.zeros((0, 3))
        self.ptr = np.asarray(ptr, np.int64)
        self.Iinv = np.asarray(Iinv).reshape(-1, 3, 3)
        self.inv_kappa = np.zeros(n_nodes)
        for c in range(self.n_clusters):
            self.inv_kappa[self.nodes[self.ptr[c]:self.ptr[c + 1]]] = 1.0 / kap[c]
        self.kappa = np.asarray(kap)
        self._P = np.empty((3, n_nodes))
        self._G = np.empty((3, 3))

    def locked_voxels(self):
        """(n_voxels,) bool: soft voxels whose 8 corner nodes all lie on stiff clusters."""
        return ((corner_sum(self._on_cluster) == 8) & self._soft_voxel).ravel()

    def remainder(self, r, out):
        """out = P r (flat (3, n_nodes) views of nodal fields)."""
        rigid_remainder(r, self.nodes, self.ptr, self.Y, self.Iinv, out)
        return out

    def moments(self, ru):
        """E^T r: sum over the cluster nodes of r (X - X_c)^T, (3, 3)."""
        cluster_moments(ru, self.nodes, self.Y, self._G)
        return self._G

    def add_affine(self, G, out):
        """out -= E G: the nodal field G (X - X_c) on the cluster nodes, subtracted."""
        subtract_affine(np.ascontiguousarray(G, dtype=np.float64), self.nodes, self.Y, out)

    def apply(self, precond, ru, zu, scratch):
        """zu = M_u ru for the split block (flat (3, n_nodes) arrays; ru is left unchanged).

        scratch: two spare nodal fields (3, n1, n2, n3)."""
        shape = scratch[0].shape
        P = self._P
        self.remainder(ru, P)
        precond.apply_u(P.reshape(shape), scratch[1])
        self.remainder(scratch[1].reshape(3, -1), zu)
        zu *= self.inv_kappa                       # P K0^-1 P r / kappa
        rz = scratch[0].reshape(3, -1)
        np.subtract(ru, P, out=rz)
        precond.apply_u(scratch[0], scratch[1])
        a = scratch[1].reshape(3, -1)
        zu += a
        zu -= self.remainder(a, P)                 # + (I - P) K0^-1 (I - P) r
        return zu


# ------------------------------------------------------------------ Q1-P0 spurious pressure modes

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
    wave number of the two-axis Nyquist lines, 5.7 % of the Fourier modes; bench/PRESSURE_FILTER.md).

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
