r"""Magnetostatics of the periodic cell: the scalar-potential problem at a given deformation.

Problem
-------
On the same grid and discretization as the mechanics (``"fe"``: nodal potential at the voxel
corners, H at the 2x2x2 Gauss points; ``"fourier"``: collocation at the voxel centres), with
``F`` given at every quadrature point::

    H_q = Hbar - grad_q phi,        phi periodic, one value per node (shape (1, n1, n2, n3)),
    E(phi, Hbar) = sum_e sum_q w_q Psi_m(F_q, H_q)                       (discrete energy)
    B = -dPsi_m/dH = mu0 J (1 + g(|h|)) C^-1 H,   h = F^-T H               (fftmre.materials.magnetic)

``Psi_m`` is concave in ``H`` (``dB/dH`` is SPD), so at fixed ``F`` the potential solves a
*concave maximization*; the coupled magneto-mechanical cell problem is a saddle point, minimum in
``u`` and maximum in ``phi``.

Sign convention
---------------
Every residual here is the *gradient of the discrete energy* (the same convention as the
mechanical ``R_u = G^T (w P) = dE/du`` of :class:`fftmre.solver.increment.CellProblem`)::

    r_phi = dE/dphi   = G^T (w B)                    = disc.divergence(B)   (weak div B = 0)
    r_H   = dL/dHbar  = N (B_target - <B>)           on the B-controlled components
            with  L = E + N B_target . Hbar          (N = number of voxels)

so that the Jacobian of the stacked residual of the coupled problem is the symmetric Hessian of
one function,

    [ K_uu   K_uphi ]     K_uphi = -G_u^T w dP/dH G_phi,
    [ K_phiu -A_mag ]     A_mag  =  G^T w (dB/dH) G   (SPD),   K_phiu = K_uphi^T,

i.e. the phi-block ``-A_mag`` is negative definite. :meth:`MagneticProblem.apply` returns that
(negative definite) linearization; the standalone Newton solver :func:`solve_magnetic` runs CG
on its negative ``S = -A`` (SPD), solving ``S dx = r`` for the correction ``dx``.

Preconditioner
--------------
``k0(xi) = mu_ref sum_q w_q |D_q(xi)|^2``: the exact FFT-diagonal operator ``G^T w mu_ref G`` of a
homogeneous reference permeability for the *same* discretization (Q1 symbols for ``"fe"``,
spectral for ``"fourier"``); its inverse is applied with one real-to-complex FFT pair of one
component. The zero frequency (and for ``"fourier"`` the few modes made of the Nyquist
frequencies of two or three axes alone, which the gradient cannot see) are mapped to 0. The
B-controlled average components get the exact reference block ``1 / (N mu_ref)``. Because the preconditioner is one scalar reference medium, CG iterates do not
depend on ``mu_ref`` at all (a scalar multiple of the preconditioner gives the same iterates), and
neither does the stopping norm below; ``mu_ref`` matters only for the block balance once the
potential is coupled into a MINRES saddle-point solve. The default is the vacuum permeability
(``mu0_scaled``, = 1 in the scaled units), which has the same numerical size as the mechanical
reference modulus (= 1, the matrix shear modulus).

Norm
----
With ``M`` the preconditioner, ``mu_ref r_phi . M r_phi / N = || Pi B ||^2_rms``: the mean square
of the part of the induction that is a discrete gradient (the part violating ``div B = 0``),
whatever ``mu_ref``, grid size or cell size. The Newton solver stops when both

    e_div = || Pi B ||_rms / B_scale   and   e_avg = |<B> - B_target|_controlled / B_scale

are below ``tol``, ``B_scale = |<B>|`` with the B-controlled components taken from their target
(a fixed scale under B control): relative induction errors, independent of grid size, cell size,
field level and mu_ref. What a tolerance leaves in <B> at contrasts 31 and 1001 is measured in
bench/MAGNETIC.md (at most ~3 tol^2 there: <B> is stationary in phi).

Units
-----
The solver works in the mechanics' scaled units: stresses and energy densities in units of
``sigma0`` (the smallest rest shear modulus mu + mu_v of the phases present, as in
:func:`fftmre.solve`), fields in ``H0 = sqrt(sigma0 / mu0)`` and inductions in
``B0 = mu0 H0 = sqrt(mu0 sigma0)``; then ``mu0_scaled = 1`` and the Maxwell energy ``mu0 |H|^2/2``
is of order one stress unit when ``|H| ~ H0``. ``sigma0`` must be the mechanics' stress unit for
the coupled problem (it is by default). Examples: an elastic matrix of 1.03 kPa gives H0 = 28.6
kA/m, B0 = 36 mT (the paper's 15 mT is 0.42 B0, mu0 ms = 2.5 T is ms = 70 H0); the paper's
viscoelastic matrix (rest modulus 1.03 + 1.52 kPa) gives H0 = 45.0 kA/m, B0 = 57 mT. See
:func:`magnetic_units`. Lengths are physical (m); they cancel from every norm.
"""
from __future__ import annotations

import math
import time

import numba
import numpy as np
from numba import njit, prange

from .discretization import make_discretization
from .grid import Grid, default_thread_count
from .materials.magnetic import _inverse3, magnetic_tangents, saturation_scalars
from .materials.material import MU0, Material
from .preconditioner import MagneticPreconditioner  # noqa: F401 - part of this module's API
from .solver.krylov import cg

__all__ = [
    "MagneticProblem",
    "MagneticPreconditioner",
    "MagneticResult",
    "solve_magnetic",
    "newton_magnetic",
    "magnetic_units",
    "induction_and_tangent",
]

_CHUNK = 2048


# ---------------------------------------------------------------------------------------------
# pointwise kernels: B and dB/dH only (the magnetic-only solve needs neither P nor dP/dF)
# ---------------------------------------------------------------------------------------------

@njit(cache=True, parallel=True)
def _induction_kernel(F, H, pts, chi, ms, mu0, B, dBdH, mode, psi):
    """At the points ``pts`` of one phase: B (mode 0), B and dB/dH (mode 1), or the energy only (mode 2).

    F is (M, 3, 3) or (1, 3, 3) (one homogeneous deformation); H, B are (M, 3); dBdH (M, 3, 3);
    psi (M,) receives Psi_m = -J psi_m(|h|) when mode == 2.
    """
    n = pts.shape[0]
    homog = F.shape[0] == 1
    nchunk = (n + _CHUNK - 1) // _CHUNK
    for c in prange(nchunk):
        Fi = np.empty((3, 3))
        h = np.empty(3)
        k = np.empty(3)
        for ii in range(c * n // nchunk, (c + 1) * n // nchunk):
            m = pts[ii]
            f = 0 if homog else m
            J = _inverse3(F, f, Fi)
            H0 = H[m, 0]
            H1 = H[m, 1]
            H2 = H[m, 2]
            for i in range(3):
                h[i] = Fi[0, i] * H0 + Fi[1, i] * H1 + Fi[2, i] * H2
            for i in range(3):
                k[i] = Fi[i, 0] * h[0] + Fi[i, 1] * h[1] + Fi[i, 2] * h[2]
            s2 = h[0] * h[0] + h[1] * h[1] + h[2] * h[2]
            a, gam, p = saturation_scalars(s2, chi, ms, mu0)
            if mode == 2:
                psi[m] = -J * p
                continue
            cc = mu0 * J * a
            for i in range(3):
                B[m, i] = cc * k[i]
            if mode == 1:
                cg_ = mu0 * J * gam
                for i in range(3):
                    for j in range(3):
                        Cij = Fi[i, 0] * Fi[j, 0] + Fi[i, 1] * Fi[j, 1] + Fi[i, 2] * Fi[j, 2]
                        dBdH[m, i, j] = cc * Cij + cg_ * (k[i] * k[j])


@njit(cache=True, parallel=True)
def _tangent_apply(dBdH, G, dHbar, out):
    """out[m] = dBdH[m] @ (dHbar - G[m]) for all points (G and out may be the same array)."""
    M = G.shape[0]
    nchunk = (M + _CHUNK - 1) // _CHUNK
    for c in prange(nchunk):
        for m in range(c * M // nchunk, (c + 1) * M // nchunk):
            x0 = dHbar[0] - G[m, 0]
            x1 = dHbar[1] - G[m, 1]
            x2 = dHbar[2] - G[m, 2]
            out[m, 0] = dBdH[m, 0, 0] * x0 + dBdH[m, 0, 1] * x1 + dBdH[m, 0, 2] * x2
            out[m, 1] = dBdH[m, 1, 0] * x0 + dBdH[m, 1, 1] * x1 + dBdH[m, 1, 2] * x2
            out[m, 2] = dBdH[m, 2, 0] * x0 + dBdH[m, 2, 1] * x1 + dBdH[m, 2, 2] * x2


@njit(cache=True, parallel=True)
def _field_from_potential(G, Hbar):
    """G[m] <- Hbar - G[m] in place: H at the points from grad phi."""
    M = G.shape[0]
    nchunk = (M + _CHUNK - 1) // _CHUNK
    for c in prange(nchunk):
        for m in range(c * M // nchunk, (c + 1) * M // nchunk):
            for i in range(3):
                G[m, i] = Hbar[i] - G[m, i]


@njit(cache=True)
def _weighted_mean_vec(X, w):
    """(1/nv) sum_e sum_q w_q X[e, q, :] for X (nv, nq, 3)."""
    nv, nq = X.shape[0], X.shape[1]
    out = np.zeros(3)
    for e in range(nv):
        for q in range(nq):
            for i in range(3):
                out[i] += w[q] * X[e, q, i]
    return out / nv


@njit(cache=True, parallel=True)
def _apply_dBdF(dPdH, pts, dF, out):
    """out[m, a] = dB_a/dF_kl dF_kl = -dP_kl/dH_a dF[m, k, l] at the points pts (dPdH per phase)."""
    n = pts.shape[0]
    for ii in prange(n):
        m = pts[ii]
        for a in range(3):
            s = 0.0
            for k in range(3):
                for l in range(3):
                    s += dPdH[ii, k, l, a] * dF[m, k, l]
            out[m, a] = -s


@njit(cache=True, parallel=True)
def _apply_dPdH(dPdH, pts, dH, out):
    """out[m, k, l] = dP_kl/dH_a dH[m, a] at the points pts (dPdH stored per phase)."""
    n = pts.shape[0]
    for ii in prange(n):
        m = pts[ii]
        for k in range(3):
            for l in range(3):
                out[m, k, l] = (dPdH[ii, k, l, 0] * dH[m, 0] + dPdH[ii, k, l, 1] * dH[m, 1]
                                + dPdH[ii, k, l, 2] * dH[m, 2])


@njit(cache=True, parallel=True)
def _apply_dPdF(dPdF, pts, dF, out):
    """out[m, i, j] = dP_ij/dF_kl dF[m, k, l] at the points pts (dPdF stored per phase)."""
    n = pts.shape[0]
    for ii in prange(n):
        m = pts[ii]
        for i in range(3):
            for j in range(3):
                s = 0.0
                for k in range(3):
                    for l in range(3):
                        s += dPdF[ii, i, j, k, l] * dF[m, k, l]
                out[m, i, j] = s


def induction_and_tangent(F, H, chi, ms, mu0, tangent=True):
    """B (M, 3) and dB/dH (M, 3, 3) at points; F (M, 3, 3) or (3, 3). Reference implementation
    used by :class:`MagneticProblem` (same arithmetic as ``magnetic_tangents``)."""
    H = np.ascontiguousarray(H, dtype=np.float64).reshape(-1, 3)
    F = np.ascontiguousarray(F, dtype=np.float64).reshape(-1, 3, 3)
    M = H.shape[0]
    B = np.empty((M, 3))
    dBdH = np.empty((M, 3, 3)) if tangent else np.empty((1, 3, 3))
    _induction_kernel(F, H, np.arange(M, dtype=np.int64), float(chi), float(ms), float(mu0), B, dBdH,
                      1 if tangent else 0, np.empty(1))
    return (B, dBdH) if tangent else B


# ---------------------------------------------------------------------------------------------
# units
# ---------------------------------------------------------------------------------------------

def magnetic_units(sigma0):
    """(H0 [A/m], B0 [T]) for the stress unit sigma0 [Pa]: H0 = sqrt(sigma0/mu0), B0 = mu0 H0.

    In these units mu0 = 1, energies and stresses are in sigma0, and a saturation magnetization
    ms [A/m] becomes ms / H0.
    """
    H0 = math.sqrt(float(sigma0) / MU0)
    return H0, MU0 * H0


# ---------------------------------------------------------------------------------------------
# reference-permeability preconditioner
# ---------------------------------------------------------------------------------------------

def _aligned_empty(grid, n):
    """A flat float64 work vector whose start satisfies the FFT plans' alignment."""
    if grid.backend == "pyfftw":
        import pyfftw
        return pyfftw.empty_aligned(n, dtype=np.float64)
    return np.empty(n)


def _single_blas(fn):
    """Run with one BLAS thread: Krylov dot products are memory-bound and BLAS threads only compete
    with numba's and FFTW's (see fftmre.solve)."""
    import functools

    from threadpoolctl import threadpool_limits

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)
    return wrapper


# ---------------------------------------------------------------------------------------------
# the cell problem
# ---------------------------------------------------------------------------------------------

class MagneticProblem:
    """Scalar-potential magnetostatics of one RVE at a given deformation, on one discretization.

    Parameters
    ----------
    disc : Discretization (``"fe"`` or ``"fourier"``) on the RVE's grid.
    chi, ms : float or (n_voxels,) arrays
        Susceptibility and saturation magnetization (scaled units) per voxel; ``chi = 0`` (or
        ``ms = 0``) is the Maxwell (vacuum) response only, ``ms = inf`` a linear phase.
        Voxels with equal (chi, ms) form one phase, evaluated by one kernel call.
    mu0_scaled : float
        Vacuum permeability in the units used (1 in fftmre's scaled units).
    F : None, (3, 3), (n_points, 3, 3) or (n_voxels, nq, 3, 3)
        Deformation gradient at the quadrature points (None: identity). Per-point arrays are
        referenced, not copied: pass the mechanics' F array and it is read at every evaluate.
    mu_ref : "vacuum" | "arithmetic" | "geometric" | "harmonic" | float
        Reference permeability of the preconditioner (see the module docstring; does not change
        CG iterates).
    coupling : bool
        Also compute and keep the magnetic stress ``P`` and the blocks dP/dF, dP/dH at every
        evaluate (``fftmre.materials.magnetic.magnetic_tangents``), for the coupling hooks.
        Costs 81 + 27 + 9 doubles per point more; off for the magnetic-only solve.

    State and work arrays are allocated once; point arrays are (n_voxels, nq, 1, 3) so that
    ``disc.gradient`` / ``disc.divergence`` of the 1-component potential use them directly.
    """

    def __init__(self, disc, chi, ms, mu0_scaled=1.0, F=None, mu_ref="vacuum", coupling=False):
        self.disc = disc
        self.grid = g = disc.grid
        self.nv, self.nq = g.n_voxels, disc.nq
        self.M = self.nv * self.nq
        self.w = np.ascontiguousarray(disc.weights, dtype=np.float64)
        self.mu0 = float(mu0_scaled)
        chi = np.broadcast_to(np.asarray(chi, dtype=np.float64), (self.nv,))
        ms = np.broadcast_to(np.asarray(ms, dtype=np.float64), (self.nv,))
        if np.any(~np.isfinite(chi)) or np.any(chi < 0):
            raise ValueError("susceptibilities chi must be finite and >= 0")
        if np.any(np.isnan(ms)) or np.any(ms < 0):
            raise ValueError("saturation magnetizations ms must be >= 0 (inf: linear)")
        self.chi_vox = np.ascontiguousarray(chi)
        self.ms_vox = np.ascontiguousarray(ms)
        pairs, inverse = np.unique(np.stack([chi, ms], axis=1), axis=0, return_inverse=True)
        inverse = inverse.ravel()
        q = np.arange(self.nq, dtype=np.int64)
        self.phases = []  # (chi, ms, point indices)
        for i, (c, s) in enumerate(pairs):
            vox = np.flatnonzero(inverse == i).astype(np.int64)
            pts = np.ascontiguousarray((vox[:, None] * self.nq + q[None, :]).ravel())
            if c == 0.0 or s == 0.0:
                c, s = 0.0, 0.0
            self.phases.append((float(c), float(s), pts))
        # a phase is linear when its magnetization is off or never saturates
        self.linear = all(c == 0.0 or math.isinf(s) for c, s, _ in self.phases)
        # relative permeabilities at zero field (for reference choices and start values)
        self.mu_phase_rest = np.array([1.0 + c for c, s, _ in self.phases]) * self.mu0
        self.phase_fraction = np.array([pts.size for _, _, pts in self.phases], float) / self.M
        self.mu_ref = self._reference(mu_ref)

        # state
        self.phi = g.empty_real(1)
        self.phi[...] = 0.0
        self.Hbar = np.zeros(3)
        # work arrays at the points
        shp = (self.nv, self.nq, 1, 3)
        self.H = np.zeros(shp)
        self.B = np.zeros(shp)
        self.dBdH = np.zeros((self.M, 3, 3))
        self._work = np.zeros(shp)
        self._H2 = self.H.reshape(self.M, 3)
        self._B2 = self.B.reshape(self.M, 3)
        self._W2 = self._work.reshape(self.M, 3)
        self._psi = None
        self._dummy = np.empty(1)
        self.r_phi = g.empty_real(1)
        self.y_phi = g.empty_real(1)
        self.Bbar = np.zeros(3)
        self.set_F(F)
        self.precond = MagneticPreconditioner(disc, self.mu_ref)

        self.coupling = bool(coupling)
        if self.coupling:
            self.P = np.zeros((self.M, 3, 3))
            self._cbuf = []
            for c, s, pts in self.phases:
                n = pts.size
                self._cbuf.append(dict(F=np.empty((n, 3, 3)), H=np.empty((n, 3)), P=np.empty((n, 3, 3)),
                                       B=np.empty((n, 3)), dPdF=np.empty((n, 3, 3, 3, 3)),
                                       dPdH=np.empty((n, 3, 3, 3)), dBdH=np.empty((n, 3, 3))))
        self.set_control(np.zeros(3, bool), np.zeros(3))
        self._evaluated = False

    # -- set-up --------------------------------------------------------------------------------
    def _reference(self, mu_ref):
        mus, cs = self.mu_phase_rest, self.phase_fraction
        if isinstance(mu_ref, str):
            if mu_ref == "vacuum":
                return self.mu0
            if mu_ref == "arithmetic":
                return float(cs @ mus)
            if mu_ref == "geometric":
                return float(np.exp(cs @ np.log(mus)))
            if mu_ref == "harmonic":
                return float(1.0 / (cs @ (1.0 / mus)))
            raise ValueError(f"unknown reference permeability {mu_ref!r}: use 'vacuum', 'arithmetic', "
                             "'geometric', 'harmonic' or a number")
        return float(mu_ref)

    def set_F(self, F):
        """Deformation at the quadrature points: None (identity), (3, 3), or per point."""
        if F is None:
            F = np.eye(3)
        F = np.asarray(F, dtype=np.float64)
        if F.shape == (3, 3):
            self.F = np.ascontiguousarray(F.reshape(1, 3, 3))
            self.F_homogeneous = True
        else:
            if F.size != self.M * 9:
                raise ValueError(f"F must be (3, 3) or hold 3x3 tensors at the {self.M} quadrature points, "
                                 f"got shape {F.shape}")
            Fp = F.reshape(self.M, 3, 3)
            self.F = Fp if Fp.flags.c_contiguous else np.ascontiguousarray(Fp)
            self.F_homogeneous = False
        return self.F

    def set_control(self, free, B_target):
        """free[i]: Hbar_i is an unknown and <B>_i = B_target[i] is imposed (3 extra unknowns at most)."""
        self.free = np.asarray(free, bool).reshape(3)
        self.free_idx = np.flatnonzero(self.free)
        self.nf = self.free_idx.size
        self.B_target = np.asarray(B_target, float).reshape(3).copy()
        self.N = self.grid.n_voxels  # the nodal count equals the voxel count on a periodic grid
        self.size = self.N + self.nf
        self._R = _aligned_empty(self.grid, self.size)
        self._Y = _aligned_empty(self.grid, self.size)
        self._Z = _aligned_empty(self.grid, self.size)

    # -- residual --------------------------------------------------------------------------------
    def evaluate(self, phi=None, Hbar=None, F=None, tangent=True, out=None):
        """H, B (and dB/dH) at the points, the residual r_phi = G^T (w B) and <B>.

        Parameters: the potential (1, n1, n2, n3) (default: the stored state), Hbar (3,) (default
        the stored one) and optionally a new F (see :meth:`set_F`). Returns ``(r_phi, Bbar)``;
        ``r_phi`` is ``out`` or an internal buffer overwritten by the next call. With
        ``coupling=True`` the magnetic stress ``self.P`` and the blocks for the coupling hooks are
        refreshed too.
        """
        phi = self.phi if phi is None else phi
        Hbar = self.Hbar if Hbar is None else np.asarray(Hbar, dtype=np.float64)
        if F is not None:
            self.set_F(F)
        self.disc.gradient(phi.reshape((1,) + self.grid.shape), self.H)
        _field_from_potential(self._H2, np.ascontiguousarray(Hbar, dtype=np.float64))
        if self.coupling and tangent:
            self._coupled_tangents()
        else:
            for c, s, pts in self.phases:
                _induction_kernel(self.F, self._H2, pts, c, s, self.mu0, self._B2, self.dBdH,
                                  1 if tangent else 0, self._dummy)
        r = self.r_phi if out is None else out
        self.disc.divergence(self.B, r.reshape((1,) + self.grid.shape))
        self.Bbar = _weighted_mean_vec(self.B.reshape(self.nv, self.nq, 3), self.w)
        self._evaluated = True
        return r, self.Bbar

    def _coupled_tangents(self):
        Fsrc = self.F
        for (c, s, pts), buf in zip(self.phases, self._cbuf):
            if self.F_homogeneous:
                buf["F"][...] = Fsrc[0]
            else:
                np.take(Fsrc, pts, axis=0, out=buf["F"])
            np.take(self._H2, pts, axis=0, out=buf["H"])
            magnetic_tangents(buf["F"], buf["H"], c, s, self.mu0, buf["P"], buf["B"], buf["dPdF"],
                              buf["dPdH"], buf["dBdH"])
            self._B2[pts] = buf["B"]
            self.dBdH[pts] = buf["dBdH"]
            self.P[pts] = buf["P"]

    def energy(self):
        """Homogenized energy <Psi_m> (scaled units) at the last evaluated H and F."""
        if self._psi is None:
            self._psi = np.empty(self.M)
        for c, s, pts in self.phases:
            _induction_kernel(self.F, self._H2, pts, c, s, self.mu0, self._B2, self.dBdH, 2, self._psi)
        return float(self.w @ self._psi.reshape(self.nv, self.nq).sum(axis=0)) / self.nv

    # -- linearization ---------------------------------------------------------------------------
    def apply(self, dphi, dHbar=None, out=None):
        """Linearization at fixed F (state of the last evaluate): returns ``(y_phi, dBbar)``.

        ``y_phi = d r_phi = G^T w dB`` with ``dB = dB/dH (dHbar - grad dphi)`` (this block is the
        negative definite ``-A_mag`` for dHbar = 0), ``dBbar = <dB>``; the B-control rows are
        ``d r_H = -N dBbar``. ``y_phi`` is ``out`` or an internal buffer.
        """
        dHbar = np.zeros(3) if dHbar is None else np.ascontiguousarray(dHbar, dtype=np.float64)
        self.disc.gradient(dphi.reshape((1,) + self.grid.shape), self._work)
        _tangent_apply(self.dBdH, self._W2, dHbar, self._W2)
        y = self.y_phi if out is None else out
        self.disc.divergence(self._work, y.reshape((1,) + self.grid.shape))
        return y, _weighted_mean_vec(self._work.reshape(self.nv, self.nq, 3), self.w)

    def induction_increment(self, dH, out=None):
        """dB = dB/dH dH at the points (dH (n_points, 3)), with the stored tangent."""
        dH = np.ascontiguousarray(dH, dtype=np.float64).reshape(self.M, 3)
        out = np.empty((self.M, 3)) if out is None else out.reshape(self.M, 3)
        _tangent_apply(self.dBdH, dH, np.zeros(3), out)
        np.negative(out, out=out)
        return out

    # -- coupling hooks (need coupling=True) ----------------------------------------------------
    def _need_coupling(self):
        if not self.coupling:
            raise RuntimeError("MagneticProblem(coupling=True) is needed for the coupling blocks")
        if not self._evaluated:
            raise RuntimeError("call evaluate() first")

    def coupling_apply_F(self, dF_points, out=None):
        """dB = dB/dF : dF at every point, with dB_i/dF_kl = -dP_kl/dH_i. dF (n_points, 3, 3) -> (n_points, 3).

        The potential rows of the coupled operator are then ``disc.divergence(dB)`` (plus the
        ``-N <dB>`` rows of B-controlled averages).
        """
        self._need_coupling()
        dF = np.ascontiguousarray(dF_points, dtype=np.float64).reshape(self.M, 3, 3)
        out = np.empty((self.M, 3)) if out is None else out.reshape(self.M, 3)
        for (c, s, pts), buf in zip(self.phases, self._cbuf):
            _apply_dBdF(buf["dPdH"], pts, dF, out)
        return out

    def coupling_apply_H(self, dH_points, out=None):
        """dP = dP/dH dH at every point: dH (n_points, 3) -> (n_points, 3, 3).

        For a potential increment, ``dH = dHbar - grad dphi``; the displacement rows are then
        ``disc.divergence(dP)``.
        """
        self._need_coupling()
        dH = np.ascontiguousarray(dH_points, dtype=np.float64).reshape(self.M, 3)
        out = np.empty((self.M, 3, 3)) if out is None else out.reshape(self.M, 3, 3)
        for (c, s, pts), buf in zip(self.phases, self._cbuf):
            _apply_dPdH(buf["dPdH"], pts, dH, out)
        return out

    def stress_apply_F(self, dF_points, out=None):
        """dP_mag = dP/dF : dF (the magnetic part of the mechanical tangent), (n_points, 3, 3)."""
        self._need_coupling()
        dF = np.ascontiguousarray(dF_points, dtype=np.float64).reshape(self.M, 3, 3)
        out = np.empty((self.M, 3, 3)) if out is None else out.reshape(self.M, 3, 3)
        for (c, s, pts), buf in zip(self.phases, self._cbuf):
            _apply_dPdF(buf["dPdF"], pts, dF, out)
        return out

    # -- preconditioner --------------------------------------------------------------------------
    def apply_preconditioner(self, r, out=None):
        """z = (G^T w mu_ref G)^+ r for a potential residual (SPD; approximates the inverse of -A)."""
        out = self.grid.empty_real(1) if out is None else out
        return self.precond.apply(r, out)

    def macro_preconditioner(self, r_H):
        """Reference block of the B-controlled average rows: r_H / (N mu_ref)."""
        return np.asarray(r_H) / (self.N * self.mu_ref)

    # -- flat system (phi, free Hbar) for the standalone Newton-CG -----------------------------
    def system_residual(self):
        """R = [r_phi, N (B_target - <B>)_free] at the stored state (internal buffer)."""
        R = self._R
        self.evaluate(self.phi, self.Hbar, out=R[:self.N])
        R[self.N:] = self.N * (self.B_target - self.Bbar)[self.free_idx]
        return R

    def system_apply(self, x):
        """S x = -A x (SPD): [-G^T w dB, N <dB>_free], dB = dB/dH (dHbar - grad dphi).

        Returns an internal buffer that the next call overwrites (fine for ``krylov.cg``, which
        reads each result before the next call; copy it for MINRES, which keeps two of them).
        """
        Y = self._Y
        dHbar = np.zeros(3)
        dHbar[self.free_idx] = x[self.N:]
        yphi, dBbar = self.apply(x[:self.N], dHbar, out=Y[:self.N])
        np.negative(Y[:self.N], out=Y[:self.N])
        Y[self.N:] = self.N * dBbar[self.free_idx]
        return Y

    def system_preconditioner(self, r):
        """blockdiag((G^T w mu_ref G)^+, 1 / (N mu_ref)) r (internal buffer, as :meth:`system_apply`)."""
        Z = self._Z
        self.precond.apply(r[:self.N], Z[:self.N])
        Z[self.N:] = r[self.N:] / (self.N * self.mu_ref)
        return Z

    def B_scale(self):
        """|<B>| at the solution: prescribed components from the target, the others as computed."""
        v = np.where(self.free, self.B_target, self.Bbar)
        return float(np.linalg.norm(v))

    def norms(self, R, MR):
        """(e_div, e_avg): rms non-solenoidal induction and average-induction error over B_scale."""
        N = self.N
        scale = self.B_scale()
        num_div = math.sqrt(max(float(R[:N] @ MR[:N]), 0.0) * self.mu_ref / N)
        num_avg = float(np.abs(R[N:]).max()) / N if self.nf else 0.0
        if scale == 0.0:
            return (0.0 if num_div == 0.0 else math.inf), (0.0 if num_avg == 0.0 else math.inf)
        return num_div / scale, num_avg / scale

    def h_eulerian(self):
        """Eulerian field h = F^-T H at the points (n_points, 3) of the last evaluate."""
        F = np.broadcast_to(self.F, (self.M, 3, 3))
        return np.linalg.solve(np.swapaxes(F, -1, -2), self._H2[..., None])[..., 0]


# ---------------------------------------------------------------------------------------------
# standalone solve
# ---------------------------------------------------------------------------------------------

class MagneticResult:
    """Outcome of :func:`solve_magnetic` (SI units unless noted).

    Attributes
    ----------
    H, B : (3,) average Lagrangian field (A/m) and induction (T)
    h, b : (3,) Eulerian averages ``Fbar^-T H`` and ``det(Fbar)^-1 Fbar B`` with ``Fbar = <F>``
    energy : homogenized energy density <Psi_m> at the solution (J/m^3); ``B = -d energy / d H``
    newton, cg : Newton iterations and total CG iterations; ``cg_per_newton`` the split
    converged : bool;  norms : final (e_div, e_avg);  history : per-Newton (e_div, e_avg)
    time : wall time of the Newton loop (s); setup_time : grid, plans and problem set-up (s)
    units : dict(sigma0 [Pa], H0 [A/m], B0 [T]) of the scaled units used inside
    fields : with ``fields=True``: phi (A, nodal), H (A/m) and B (T) at the quadrature points
    problem : the :class:`MagneticProblem` (scaled units), for reuse
    """

    def __init__(self):
        self.H = self.B = self.h = self.b = None
        self.energy = math.nan
        self.newton = 0
        self.cg = 0
        self.cg_per_newton = []
        self.converged = False
        self.norms = (math.nan, math.nan)
        self.history = []
        self.time = 0.0
        self.setup_time = 0.0
        self.units = {}
        self.fields = None
        self.problem = None
        self.message = ""

    def __repr__(self):
        return (f"MagneticResult(H={self.H}, B={self.B}, newton={self.newton}, cg={self.cg}, "
                f"converged={self.converged})")


def _phase_map(rve):
    phase = np.asarray(getattr(rve, "phase", rve))
    if phase.ndim != 3 or not np.issubdtype(phase.dtype, np.integer):
        raise ValueError(f"the RVE phase map must be a 3-D integer array, got {phase.dtype} {phase.shape}")
    return phase, getattr(rve, "size", (1.0, 1.0, 1.0))


def newton_magnetic(problem, tol=1e-8, max_newton=30, max_cg=2000, krylov_tol_max=1e-2, line_search=8,
                    stagnation=4, log=None):
    """Newton-CG on the stored state (problem.phi, problem.Hbar) of ``problem``, in place.

    Each step solves S dx = R (S = -A, SPD) by preconditioned CG with an inexact-Newton forcing
    on the absolute scale of the norm, ``max(0.1 tol, min(1e-2 e, C e^2 / 2))`` where ``C`` (start
    1) is re-estimated after every full step from how far the new residual exceeds the one the
    linear model predicted (so weakly nonlinear problems, e.g. low fields, are solved nearly at
    once, and linear problems are solved to 0.1 tol directly). Then backtracking on the merit
    e_div^2 + e_avg^2. Returns a stats dict (newton, cg, cg_per_newton, history,
    converged, message, norms).
    """
    stats = dict(newton=0, cg=0, cg_per_newton=[], history=[], converged=False, message="")
    N = problem.N
    best, stalled = math.inf, 0
    curvature = 1.0  # C in e_next ~ C e^2, estimated from every full step
    backup_phi = np.empty_like(problem.phi)
    R = problem.system_residual()
    for it in range(max_newton + 1):
        if not np.all(np.isfinite(R)):
            stats["message"] = "non-finite residual"
            return stats
        MR = problem.system_preconditioner(R)
        e_div, e_avg = problem.norms(R, MR)
        stats["history"].append((e_div, e_avg))
        stats["newton"] = it
        stats["norms"] = (e_div, e_avg)
        if log:
            log(f"  magnetic newton {it}: div B {e_div:.3e}  <B> {e_avg:.3e}")
        if e_div <= tol and e_avg <= tol:
            stats["converged"] = True
            return stats
        if it == max_newton:
            stats["message"] = f"no convergence in {max_newton} Newton iterations ({e_div:.2e}, {e_avg:.2e})"
            return stats
        e = math.hypot(e_div, e_avg)
        merit = e * e
        if merit < 0.9 * best:
            best, stalled = merit, 0
        else:
            stalled += 1
            if stalled >= stagnation:
                stats["message"] = f"Newton stagnated at {e:.2e}"
                return stats
        if problem.linear:
            target = 0.1 * tol
        else:
            # the next Newton residual will be ~ C e^2 however accurately this step is solved
            target = max(0.1 * tol, min(krylov_tol_max * e, 0.5 * curvature * e * e))
        eta = min(0.5, target / max(e, 1e-300))
        dx, info = cg(problem.system_apply, R, problem.system_preconditioner, rtol=eta, maxiter=max_cg)
        stats["cg"] += info.iterations
        stats["cg_per_newton"].append(info.iterations)
        predicted = e * info.residual / max(info.initial, 1e-300)
        if log:
            log(f"    cg: {info.iterations} iterations, rtol {eta:.1e}, "
                f"{'converged' if info.converged else 'NOT converged'}")
        if info.breakdown or not np.all(np.isfinite(dx)):
            stats["message"] = f"CG broke down: {info.breakdown or 'non-finite correction'}"
            return stats
        # backtracking on the merit (the Newton correction is a descent direction for it)
        backup_phi[...] = problem.phi
        H_start = problem.Hbar.copy()
        dphi = dx[:N].reshape(problem.phi.shape)
        dH = np.zeros(3)
        dH[problem.free_idx] = dx[N:]
        alpha = 1.0
        for _ in range(line_search + 1):
            np.multiply(dphi, alpha, out=problem.phi)
            problem.phi += backup_phi
            problem.Hbar = H_start + alpha * dH
            R = problem.system_residual()
            if np.all(np.isfinite(R)):
                et = problem.norms(R, problem.system_preconditioner(R))
                mt = et[0] ** 2 + et[1] ** 2
                if mt <= (1.0 - 1e-4 * alpha) * merit or mt <= (0.1 * tol) ** 2:
                    break
            alpha *= 0.5
        else:
            alpha *= 2.0  # no sufficient decrease: the state holds the last (shortest) step tried
        stats.setdefault("alphas", []).append(alpha)
        # measured nonlinearity: a full step leaves e_new = (linear residual) + C e^2
        if alpha == 1.0:
            e_new = math.hypot(*problem.norms(R, problem.system_preconditioner(R)))
            measured = max(e_new - predicted, 0.0) / max(e * e, 1e-300)
            curvature = max(measured, 1e-2 * curvature)
    raise AssertionError("unreachable")  # pragma: no cover


@_single_blas
def solve_magnetic(rve, materials, H=None, B=None, F=None, *, discretization="fe", tol=1e-8,
                   max_newton=30, max_cg=2000, mu_ref="vacuum", linear=False, stress_scale=None,
                   fields=False, threads=None, fft_backend="auto", planner=None, verbose=0):
    """Solve the periodic magnetostatic cell problem at a fixed deformation.

    Parameters
    ----------
    rve : RVE or (n1, n2, n3) integer phase map
    materials : sequence of :class:`fftmre.Material`, indexed by phase id (chi, mu0_ms are used;
        mu and mu_v set the stress unit of the scaled system)
    H, B : 3-vectors, at most one of them
        Prescribed average Lagrangian field H (A/m) (then <B> is the output), or prescribed average
        Lagrangian induction B (T) (then Hbar is solved for). Neither: zero field.
    F : None, (3, 3), or per quadrature point ((n_voxels, nq, 3, 3) of the discretization)
        Deformation gradient held fixed (default identity).
    discretization : "fe" | "fourier"
    tol : relative induction tolerance (see the module docstring).
    mu_ref : reference permeability of the preconditioner ("vacuum" default; see MagneticProblem)
    linear : bool
        Treat every magnetizable phase as linear (ms = inf, B = mu0 (1 + chi) J C^-1 H).
    stress_scale : float (Pa), the scaled system's stress unit; default min (mu + mu_v) over the
        phases present (as :func:`fftmre.solve`).
    fields : keep phi, H, B at the points in the result.
    threads : numba/FFT threads (default 1 below 48^3 voxels, else all).

    Returns
    -------
    MagneticResult
    """
    if H is not None and B is not None:
        raise ValueError("prescribe either the average field H or the average induction B, not both")
    phase, size = _phase_map(rve)
    materials = list(materials)
    for i, m in enumerate(materials):
        if not isinstance(m, Material):
            raise TypeError(f"materials[{i}] is a {type(m).__name__}, expected fftmre.Material")
    ids = np.unique(phase)
    if ids.min() < 0 or ids.max() >= len(materials):
        raise ValueError(f"phase map uses ids {ids.tolist()} but only {len(materials)} materials were given")
    n_threads = threads or default_thread_count(phase.size, numba.config.NUMBA_NUM_THREADS)
    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(n_threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        t0 = time.perf_counter()
        sigma0 = float(stress_scale) if stress_scale else min(materials[i].rest_modulus for i in ids)
        H0, B0 = magnetic_units(sigma0)
        grid = Grid(phase.shape, size, threads=threads, backend=fft_backend, planner=planner)
        disc = make_discretization(discretization, grid)
        chi_p = np.array([m.chi for m in materials], float)
        ms_p = np.array([(math.inf if linear else m.ms / H0) if m.chi > 0 else 0.0 for m in materials])
        flat = phase.ravel()
        problem = MagneticProblem(disc, chi_p[flat], ms_p[flat], 1.0, F=F, mu_ref=mu_ref)
        if B is not None:
            Bt = np.asarray(B, float).reshape(3) / B0
            problem.set_control(np.ones(3, bool), Bt)
            # start from the Reuss estimate of the field (exact for a laminate across its layers)
            Fbar = problem.F.mean(axis=0)
            mu_R = 1.0 / (problem.phase_fraction @ (1.0 / problem.mu_phase_rest))
            problem.Hbar = (Fbar.T @ Fbar) @ Bt / (np.linalg.det(Fbar) * mu_R)
        else:
            problem.Hbar = (np.zeros(3) if H is None else np.asarray(H, float).reshape(3) / H0).copy()
        res = MagneticResult()
        res.units = dict(sigma0=sigma0, H0=H0, B0=B0)
        res.setup_time = time.perf_counter() - t0
        log = print if verbose else None
        t1 = time.perf_counter()
        st = newton_magnetic(problem, tol=tol, max_newton=max_newton, max_cg=max_cg, log=log)
        res.time = time.perf_counter() - t1
        for key in ("newton", "cg", "cg_per_newton", "history", "converged", "message"):
            setattr(res, key, st[key])
        res.norms = st.get("norms", res.norms)
        Fbar = problem.F.mean(axis=0)
        res.H = problem.Hbar * H0
        res.B = problem.Bbar * B0
        res.h = np.linalg.solve(Fbar.T, res.H)
        res.b = Fbar @ res.B / np.linalg.det(Fbar)
        res.energy = problem.energy() * sigma0
        if fields:
            res.fields = dict(phi=problem.phi.reshape(grid.shape) * H0, H=problem.H.reshape(problem.nv, problem.nq, 3) * H0,
                              B=problem.B.reshape(problem.nv, problem.nq, 3) * B0)
        res.problem = problem
        return res
    finally:
        numba.set_num_threads(previous)
