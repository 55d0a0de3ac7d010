"""Trigonometric collocation: spectral gradient at voxel centres."""
from __future__ import annotations

import numba
import numpy as np

from ..materials import neohooke as nh
from .base import Discretization


# The two symbol kernels work on float views of the half spectra (re, im interleaved along the
# last axis) and write one output component per pass: numba's complex arithmetic on 4-d arrays
# and three interleaved output streams were 6-10x slower (64^3, one thread: 11.7 -> 1.1 ms).

@numba.njit(cache=True, parallel=True)
def _spectral_gradient(ur, x1, x2, x3, Fr):
    """Fh[3c+j] = i xi_j uh[c]: derivative of each component along each axis (float views)."""
    nc, n1, n2, m2 = ur.shape
    for t in numba.prange(3 * nc):
        c = t // 3
        j = t % 3
        o = 3 * c + j
        for a in range(n1):
            for b in range(n2):
                if j == 2:
                    for k in range(m2 // 2):
                        s = x3[k]
                        Fr[o, a, b, 2 * k] = -s * ur[c, a, b, 2 * k + 1]
                        Fr[o, a, b, 2 * k + 1] = s * ur[c, a, b, 2 * k]
                else:
                    s = x1[a] if j == 0 else x2[b]
                    for k in range(m2 // 2):
                        Fr[o, a, b, 2 * k] = -s * ur[c, a, b, 2 * k + 1]
                        Fr[o, a, b, 2 * k + 1] = s * ur[c, a, b, 2 * k]


@numba.njit(cache=True, parallel=True)
def _spectral_divergence(Fr, x1, x2, x3, ur):
    """uh[c] = sum_j conj(i xi_j) Fh[3c+j]: the adjoint of the spectral gradient (float views)."""
    nc, n1, n2, m2 = ur.shape
    for ca in numba.prange(nc * n1):
        c = ca // n1
        a = ca % n1
        s0 = x1[a]
        for b in range(n2):
            s1 = x2[b]
            for k in range(m2 // 2):
                s2 = x3[k]
                re = (s0 * Fr[3 * c, a, b, 2 * k] + s1 * Fr[3 * c + 1, a, b, 2 * k]
                      + s2 * Fr[3 * c + 2, a, b, 2 * k])
                im = (s0 * Fr[3 * c, a, b, 2 * k + 1] + s1 * Fr[3 * c + 1, a, b, 2 * k + 1]
                      + s2 * Fr[3 * c + 2, a, b, 2 * k + 1])
                ur[c, a, b, 2 * k] = im
                ur[c, a, b, 2 * k + 1] = -re


@numba.njit(cache=True)
def _nyquist_gradient(ur, lines, sigma, Fr):
    """Fh[3c+d] = sigma_d uh[c] at the Nyquist lines (a, b, k, d) = (n1/2, 0, 0, 0), (0, n2/2, 0, 1),
    (0, 0, n3/2, 2) of the even axes: a real symbol where i xi is zero (float views)."""
    for e in range(lines.shape[0]):
        a, b, k, d = lines[e, 0], lines[e, 1], lines[e, 2], lines[e, 3]
        for c in range(ur.shape[0]):
            Fr[3 * c + d, a, b, 2 * k] = sigma[e] * ur[c, a, b, 2 * k]
            Fr[3 * c + d, a, b, 2 * k + 1] = sigma[e] * ur[c, a, b, 2 * k + 1]


@numba.njit(cache=True)
def _nyquist_divergence(Fr, lines, sigma, ur):
    """uh[c] = sigma_d Fh[3c+d] at the Nyquist lines: the adjoint of :func:`_nyquist_gradient` (a real
    symbol is its own conjugate; every other term of the divergence is zero there)."""
    for e in range(lines.shape[0]):
        a, b, k, d = lines[e, 0], lines[e, 1], lines[e, 2], lines[e, 3]
        for c in range(ur.shape[0]):
            ur[c, a, b, 2 * k] = sigma[e] * Fr[3 * c + d, a, b, 2 * k]
            ur[c, a, b, 2 * k + 1] = sigma[e] * Fr[3 * c + d, a, b, 2 * k + 1]


def _f(z):
    """The float64 view (re, im interleaved) of a contiguous complex array."""
    return z.view(np.float64)


_CHUNK = 2048  # points per parallel task of the fused tangent (a multiple of nh.TILE)


@numba.njit(cache=True, parallel=True)
def _fused_points(F, d, dFbar, nhc, inc, p, gamma, Jbar, dp, Ael, el_off, Av, v_off, v_sym, dc, stored):
    """d <- dP/dF : (d + dFbar) + pressure terms at every point, d[3 i + j, e] (one point per voxel e).

    F[e, 3 i + j] the state; per point: neo-Hookean matrix-free with nhc = mu J^-2/3, stored rows
    el_off[e] of Ael and v_off[e] of Av (flat, packed symmetric if v_sym; -1: none), inc[e]: pressure terms, writing dc[e]. The points
    go through tile blocks of :data:`fftmre.materials.neohooke.TILE` (SIMD loops). ``stored``: some
    point has a stored tangent (else the offsets, two int64 streams, are not read).
    """
    T = nh.TILE
    N = d.shape[1]
    nchunk = (N + _CHUNK - 1) // _CHUNK
    for ch in numba.prange(nchunk):
        ws = np.empty(nh.TILE_ROWS * T)
        for k0 in range(ch * _CHUNK, min(N, (ch + 1) * _CHUNK), T):
            L = min(T, N - k0)
            for k in range(L):
                for r in range(9):
                    ws[r * T + k] = F[k0 + k, r]
            # row by row: the 9 rows of d are a power of two apart (cache sets)
            for r in range(9):
                b = dFbar[r // 3, r % 3]
                for k in range(L):
                    ws[(9 + r) * T + k] = d[r, k0 + k] + b
            for k in range(L):
                ws[27 * T + k] = nhc[k0 + k]
            nh.tile_cof_dot(ws, 0, L)
            for k in range(L):
                e = k0 + k
                s = ws[30 * T + k]
                dc[e] = s
                if inc[e]:
                    ws[28 * T + k] = gamma[e] * s - dp[e]
                    ws[29 * T + k] = p[e] - gamma[e] * (Jbar[e] - 1.0)
                else:
                    ws[28 * T + k] = 0.0
                    ws[29 * T + k] = 0.0
            nh.tile_neohooke_pressure_tangent(ws, 0, L)
            if stored:
                for k in range(L):
                    e = k0 + k
                    if el_off[e] >= 0:
                        nh.tile_stored_add(Ael, el_off[e], ws, 0, k)
                    if v_off[e] >= 0:
                        nh.tile_flat_add(Av, v_off[e], ws, 0, k, v_sym)
            for r in range(9):
                for k in range(L):
                    d[r, k0 + k] = ws[(18 + r) * T + k]


class FourierCollocation(Discretization):
    """Moulinec-Suquet / Fourier-Galerkin discretization with one point per voxel.

    The derivative of a trigonometric polynomial is exact. The Nyquist frequency of an even
    axis has no real derivative (``i xi`` there would break the Hermitian symmetry of a real
    field's spectrum) and its component of the symbol is zero, except on the Nyquist line of
    axis d (the other two wave numbers zero, where the whole symbol would vanish): there it is
    the real ``(pi / h_d) e_d``, which keeps the layer pattern that a laminate with an odd number
    of stiff voxels per period needs (docs/physics.md section 8.2). A real symbol is its own
    conjugate, so gradient and divergence stay exact transposes of each other.
    """

    name = "fourier"
    nq = 1
    weights = np.ones(1)
    # "real": the Nyquist lines' symbol (pi / h_d) e_d; "zero": the common practice, kept only so
    # that bench/studies/nyquist_symbol.py can measure the two side by side
    nyquist_symbol = "real"

    def __init__(self, grid):
        super().__init__(grid)
        ks, nyq = grid.index_frequencies()
        # wave numbers (rad/m) per axis, zero at the Nyquist index; each i xi_d depends on one axis only
        self._xi = [np.ascontiguousarray(np.where(nyq[d], 0.0, ks[d] / grid.voxel_size[d]).ravel())
                    for d in range(3)]
        if self.nyquist_symbol not in ("real", "zero"):
            raise ValueError(f"nyquist_symbol must be 'real' or 'zero', got {self.nyquist_symbol!r}")
        # the Nyquist line of an even axis d, wave numbers (pi / h_d) e_d: i xi_d is zero there and
        # every other axis is at zero frequency, so the mode has no gradient at all with the common
        # symbol; the real symbol pi / h_d gives it the layer pattern a (x) e_d (-1)^(i_d)
        lines, sigma = [], []
        for d in range(3):
            if self.nyquist_symbol == "real" and nyq[d].any():
                idx = [0, 0, 0]
                idx[d] = int(np.flatnonzero(nyq[d].ravel())[0])
                lines.append(idx + [d])
                sigma.append(np.pi / grid.voxel_size[d])
        self._nyq_lines = np.array(lines, dtype=np.int64).reshape(-1, 4)
        self._nyq_sigma = np.array(sigma, dtype=np.float64)
        self._uh = {}
        self._Fh = {}
        self._Fr = {}

    def symbols(self):
        sh = [(-1, 1, 1), (1, -1, 1), (1, 1, -1)]
        D = np.array([np.broadcast_to(1j * self._xi[d].reshape(sh[d]), self.grid.cshape) for d in range(3)])
        for (a, b, k, d), sg in zip(self._nyq_lines, self._nyq_sigma):
            D[d, a, b, k] = sg
        return D[None]

    def _gradient_symbol(self, uh, Fh):
        """Fh[3c+j] = D_j uh[c] (float views)."""
        _spectral_gradient(uh, *self._xi, Fh)
        if self._nyq_sigma.size:
            _nyquist_gradient(uh, self._nyq_lines, self._nyq_sigma, Fh)

    def _divergence_symbol(self, Fh, uh):
        """uh[c] = sum_j conj(D_j) Fh[3c+j] (float views)."""
        _spectral_divergence(Fh, *self._xi, uh)
        if self._nyq_sigma.size:
            _nyquist_divergence(Fh, self._nyq_lines, self._nyq_sigma, uh)

    def _buffers(self, c):
        """Spectra and real work arrays of a c-component gradient or divergence: leading slices of one
        set sized for the most components asked so far (the displacement's 3 and the potential's 1
        share it: every call uses them only inside itself, and a leading slice starts as aligned as
        the whole, so the FFT plans run on it in place)."""
        if c not in self._uh:
            cmax = max([c] + list(self._uh))
            if cmax not in self._uh or self._uh[cmax].shape[0] != cmax:
                uh, Fh, Fr = self.grid.empty_complex(cmax), self.grid.empty_complex(3 * cmax), \
                    self.grid.empty_real(3 * cmax)
                self._uh, self._Fh, self._Fr = {cmax: uh}, {cmax: Fh}, {cmax: Fr}
            uh, Fh, Fr = self._uh[cmax], self._Fh[cmax], self._Fr[cmax]
            self._uh[c], self._Fh[c], self._Fr[c] = uh[:c], Fh[:3 * c], Fr[:3 * c]
        return self._uh[c], self._Fh[c], self._Fr[c]

    def gradient(self, u, out):
        c = u.shape[0]
        uh, Fh, Freal = self._buffers(c)
        self.grid.rfft(u, uh)
        self._gradient_symbol(_f(uh), _f(Fh))
        self.grid.irfft(Fh, Freal)  # (3c, n1, n2, n3)
        out[:, 0, :, :] = Freal.reshape(c, 3, -1).transpose(2, 0, 1)
        return out

    def divergence(self, P, out):
        c = P.shape[2]
        uh, Fh, Preal = self._buffers(c)
        Preal.reshape(3 * c, -1)[...] = P[:, 0].reshape(-1, 3 * c).T
        self.grid.rfft(Preal, Fh)
        self._divergence_symbol(_f(Fh), _f(uh))
        self.grid.irfft(uh, out)
        return out

    fused = True  # has :meth:`fused_apply`
    closed_form_reference = True  # the isotropic reference's inverse from the per-axis wave numbers

    def fused_apply(self, F, nhc, du, dFbar, laws, dp, out, dc):
        """out = divergence of dP and dc, dP the tangent action at the state F (N, 1, 3, 3), in 24 FFTs.

        The gradient stays in the component-major layout of the transforms (no transposes, no per-point
        dF, dP arrays); the cell average of dP (returned, 3 x 3) is its zero Fourier coefficient.
        """
        mu, inc, p, gamma, Jbar, A_el, el_off, A_v, v_off, v_sym = laws
        uh, Fh, Freal = self._buffers(3)
        self.grid.rfft(du, uh)
        self._gradient_symbol(_f(uh), _f(Fh))
        self.grid.irfft(Fh, Freal)
        d = Freal.reshape(9, -1)
        _fused_points(F.reshape(-1, 9), d, np.ascontiguousarray(dFbar, dtype=np.float64), nhc, inc, p, gamma,
                      Jbar, dp, A_el, el_off, A_v, v_off, v_sym, dc, A_el.size > 0 or A_v.size > 0)
        self.grid.rfft(Freal, Fh)
        dPbar = Fh[:, 0, 0, 0].real.reshape(3, 3) / self.grid.n_voxels
        self._divergence_symbol(_f(Fh), _f(uh))
        self.grid.irfft(uh, out)
        return dPbar
