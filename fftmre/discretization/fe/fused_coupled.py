"""Fused coupled Q1 operator: the mechanical, magnetic and cross terms of the Newton operator in one pass.

Unknowns (du, dp, dFbar) of the mechanics and (dphi, dHbar) of the field, with H = Hbar - G phi at the
Gauss points. The per-point path of :meth:`fftmre.solver.increment.CellProblem.apply` stores dF, dP,
dH and dB at every Gauss point and walks them in seven kernels; here each tile of voxels (as in
:mod:`fftmre.discretization.fe.fused`) gathers its nodal u, du, phi, dphi, forms F, dF, H, dH at its
Gauss points by sum factorisation, applies the mechanical tangent
(:func:`fftmre.discretization.fe.fused.tile_mechanics`, the viscous branch included), adds the
magnetic Hessian and the cross terms (the arithmetic of
:func:`fftmre.materials.magnetic_model.magnetic_tangent_action`, from F, H and the three scalars S of
:func:`fftmre.materials.magnetic_model.magnetic_state`) and scatters the nodal forces G^T w dP and
the nodal fluxes G^T w dB: nothing per quadrature point is written to memory.

Sums over the cell come per slab: sum_q w dP before the field's terms (the mechanical stress whose
average the "paper" measure controls), after them, and sum_q w dB.
"""
from __future__ import annotations

import numba
import numpy as np

from .fused import (_BLOCK, _RO, _RS, _W2, _WS, T, _bil, _tile_accumulate, _tile_divergence, divergence_rows,
                    scatter, tile_mechanics)

# Magnetic work array ``wm``, beside the mechanical ``ws``: per Gauss point q a block of 12 rows of T
# points at q * _MB (H_c in rows 0-2, dH_c in 3-5, dB_c in 6-8, S in 9-11), then the nodal phi and
# dphi of the tile (4 rows of _W2 each, as fused._RU), the nodal fluxes (8 rows) and the running sums
# of sum_q dP (9 rows) and sum_q dB (3 rows).
_MB = 12 * T
_MUP = 8 * _MB
_MUD = _MUP + 4 * _W2
_MO = _MUD + 4 * _W2
_MS = _MO + 8 * T
_WM = _MS + 12 * T
N_SUMS = 21  # per slab: 9 mechanical sum_q w dP, 9 total, 3 sum_q w dB


@numba.njit(cache=True)
def _gather_scalar(wm, x, off, i, ip, j, jp, k0, L):
    """Nodal values of a scalar field x (1, n1, n2, n3) for the tile's voxels and the node after them."""
    n3 = x.shape[3]
    kl = (k0 + L) % n3
    for a in range(4):
        I = ip if a >= 2 else i
        J = jp if a % 2 else j
        row = x[0, I, J]
        o = off + a * _W2
        for k in range(L):
            wm[o + k] = row[k0 + k]
        wm[o + L] = row[kl]


@numba.njit(cache=True, error_model="numpy")
def _tile_field(wm, ih, Hb, src, R, L):
    """Rows R + d of block q = Hb_d - d phi / d X_d at Gauss point q (the field H = Hbar - grad phi)."""
    for k in range(L):
        v0 = wm[src + k]
        v1 = wm[src + k + 1]
        v2 = wm[src + _W2 + k]
        v3 = wm[src + _W2 + k + 1]
        v4 = wm[src + 2 * _W2 + k]
        v5 = wm[src + 2 * _W2 + k + 1]
        v6 = wm[src + 3 * _W2 + k]
        v7 = wm[src + 3 * _W2 + k + 1]
        x0, x1, x2, x3 = _bil(v4 - v0, v5 - v1, v6 - v2, v7 - v3)  # d/dX1 at (g2, g3)
        y0, y1, y2, y3 = _bil(v2 - v0, v3 - v1, v6 - v4, v7 - v5)  # d/dX2 at (g1, g3)
        z0, z1, z2, z3 = _bil(v1 - v0, v3 - v2, v5 - v4, v7 - v6)  # d/dX3 at (g1, g2)
        x0 = Hb[0] - x0 * ih[0]
        x1 = Hb[0] - x1 * ih[0]
        x2 = Hb[0] - x2 * ih[0]
        x3 = Hb[0] - x3 * ih[0]
        y0 = Hb[1] - y0 * ih[1]
        y1 = Hb[1] - y1 * ih[1]
        y2 = Hb[1] - y2 * ih[1]
        y3 = Hb[1] - y3 * ih[1]
        z0 = Hb[2] - z0 * ih[2]
        z1 = Hb[2] - z1 * ih[2]
        z2 = Hb[2] - z2 * ih[2]
        z3 = Hb[2] - z3 * ih[2]
        r = R * T + k
        # q = 4 g1 + 2 g2 + g3, as fused._tile_gradient
        wm[0 * _MB + r] = x0
        wm[0 * _MB + r + T] = y0
        wm[0 * _MB + r + 2 * T] = z0
        wm[1 * _MB + r] = x1
        wm[1 * _MB + r + T] = y1
        wm[1 * _MB + r + 2 * T] = z0
        wm[2 * _MB + r] = x2
        wm[2 * _MB + r + T] = y0
        wm[2 * _MB + r + 2 * T] = z1
        wm[3 * _MB + r] = x3
        wm[3 * _MB + r + T] = y1
        wm[3 * _MB + r + 2 * T] = z1
        wm[4 * _MB + r] = x0
        wm[4 * _MB + r + T] = y2
        wm[4 * _MB + r + 2 * T] = z2
        wm[5 * _MB + r] = x1
        wm[5 * _MB + r + T] = y3
        wm[5 * _MB + r + 2 * T] = z2
        wm[6 * _MB + r] = x2
        wm[6 * _MB + r + T] = y2
        wm[6 * _MB + r + 2 * T] = z3
        wm[7 * _MB + r] = x3
        wm[7 * _MB + r + T] = y3
        wm[7 * _MB + r + 2 * T] = z3


@numba.njit(cache=True, error_model="numpy")
def tile_magnetic_tangent(ws, q0, wm, m0, L):
    """dP += d2Psi_m/dF2 : dF + d2Psi_m/dFdH . dH and dB = the linearized induction, on one tile block.

    Physics: the Hessian of the magnetic energy Psi_m(F, H) contracted analytically, term for term
    the arithmetic of :func:`fftmre.materials.magnetic_model.magnetic_tangent_action` (h = F^-T H,
    k = F^-1 h; S = (cc, cg, J psi) from :func:`fftmre.materials.magnetic_model.magnetic_state`).
    F, dF, dP in rows 0-8, 9-17, 18-26 of the ws block at q0; H, dH, dB, S in rows 0-2, 3-5, 6-8,
    9-11 of the wm block at m0.
    """
    w = ws[q0:q0 + _BLOCK]  # views: constant offsets from their starts
    m = wm[m0:m0 + _MB]
    for k in range(L):
        f00 = w[0 * T + k]
        f01 = w[1 * T + k]
        f02 = w[2 * T + k]
        f10 = w[3 * T + k]
        f11 = w[4 * T + k]
        f12 = w[5 * T + k]
        f20 = w[6 * T + k]
        f21 = w[7 * T + k]
        f22 = w[8 * T + k]
        d00 = w[9 * T + k]
        d01 = w[10 * T + k]
        d02 = w[11 * T + k]
        d10 = w[12 * T + k]
        d11 = w[13 * T + k]
        d12 = w[14 * T + k]
        d20 = w[15 * T + k]
        d21 = w[16 * T + k]
        d22 = w[17 * T + k]
        H0 = m[0 * T + k]
        H1 = m[1 * T + k]
        H2 = m[2 * T + k]
        e0 = m[3 * T + k]
        e1 = m[4 * T + k]
        e2 = m[5 * T + k]
        cc = m[9 * T + k]
        cg = m[10 * T + k]
        Jpsi = m[11 * T + k]
        # F^-1 = cof(F)^T / J, as magnetic._inverse3
        c00 = f11 * f22 - f12 * f21
        c01 = f12 * f20 - f10 * f22
        c02 = f10 * f21 - f11 * f20
        iJ = 1.0 / (f00 * c00 + f01 * c01 + f02 * c02)
        i00 = c00 * iJ
        i10 = c01 * iJ
        i20 = c02 * iJ
        i01 = (f02 * f21 - f01 * f22) * iJ
        i11 = (f00 * f22 - f02 * f20) * iJ
        i21 = (f01 * f20 - f00 * f21) * iJ
        i02 = (f01 * f12 - f02 * f11) * iJ
        i12 = (f02 * f10 - f00 * f12) * iJ
        i22 = (f00 * f11 - f01 * f10) * iJ
        # h = F^-T H, k = F^-1 h
        h0 = i00 * H0 + i10 * H1 + i20 * H2
        h1 = i01 * H0 + i11 * H1 + i21 * H2
        h2 = i02 * H0 + i12 * H1 + i22 * H2
        k0 = i00 * h0 + i01 * h1 + i02 * h2
        k1 = i10 * h0 + i11 * h1 + i12 * h2
        k2 = i20 * h0 + i21 * h1 + i22 * h2
        # tr(F^-1 dF), h . dF k, k . dH
        trFD = (i00 * d00 + i10 * d01 + i20 * d02 + i01 * d10 + i11 * d11 + i21 * d12 + i02 * d20 + i12 * d21
                + i22 * d22)
        tD = (h0 * d00 * k0 + h0 * d01 * k1 + h0 * d02 * k2 + h1 * d10 * k0 + h1 * d11 * k1 + h1 * d12 * k2
              + h2 * d20 * k0 + h2 * d21 * k1 + h2 * d22 * k2)
        ke = k0 * e0 + k1 * e1 + k2 * e2
        # X = dF F^-1; av = X^T h; Dk = dF k; v = dF^T h; g = F^-T v; fe = F^-T dH
        X00 = d00 * i00 + d01 * i10 + d02 * i20
        X01 = d00 * i01 + d01 * i11 + d02 * i21
        X02 = d00 * i02 + d01 * i12 + d02 * i22
        X10 = d10 * i00 + d11 * i10 + d12 * i20
        X11 = d10 * i01 + d11 * i11 + d12 * i21
        X12 = d10 * i02 + d11 * i12 + d12 * i22
        X20 = d20 * i00 + d21 * i10 + d22 * i20
        X21 = d20 * i01 + d21 * i11 + d22 * i21
        X22 = d20 * i02 + d21 * i12 + d22 * i22
        av0 = X00 * h0 + X10 * h1 + X20 * h2
        av1 = X01 * h0 + X11 * h1 + X21 * h2
        av2 = X02 * h0 + X12 * h1 + X22 * h2
        Dk0 = d00 * k0 + d01 * k1 + d02 * k2
        Dk1 = d10 * k0 + d11 * k1 + d12 * k2
        Dk2 = d20 * k0 + d21 * k1 + d22 * k2
        v0 = d00 * h0 + d10 * h1 + d20 * h2
        v1 = d01 * h0 + d11 * h1 + d21 * h2
        v2 = d02 * h0 + d12 * h1 + d22 * h2
        g0 = i00 * v0 + i10 * v1 + i20 * v2
        g1 = i01 * v0 + i11 * v1 + i21 * v2
        g2 = i02 * v0 + i12 * v1 + i22 * v2
        fe0 = i00 * e0 + i10 * e1 + i20 * e2
        fe1 = i01 * e0 + i11 * e1 + i21 * e2
        fe2 = i02 * e0 + i12 * e1 + i22 * e2
        b0 = i00 * Dk0 + i01 * Dk1 + i02 * Dk2
        cv0 = i00 * g0 + i01 * g1 + i02 * g2
        Ce0 = i00 * fe0 + i01 * fe1 + i02 * fe2
        m[6 * T + k] = cc * Ce0 + cg * k0 * ke - cg * tD * k0 - cc * (b0 + cv0 - k0 * trFD)
        b1 = i10 * Dk0 + i11 * Dk1 + i12 * Dk2
        cv1 = i10 * g0 + i11 * g1 + i12 * g2
        Ce1 = i10 * fe0 + i11 * fe1 + i12 * fe2
        m[7 * T + k] = cc * Ce1 + cg * k1 * ke - cg * tD * k1 - cc * (b1 + cv1 - k1 * trFD)
        b2 = i20 * Dk0 + i21 * Dk1 + i22 * Dk2
        cv2 = i20 * g0 + i21 * g1 + i22 * g2
        Ce2 = i20 * fe0 + i21 * fe1 + i22 * fe2
        m[8 * T + k] = cc * Ce2 + cg * k2 * ke - cg * tD * k2 - cc * (b2 + cv2 - k2 * trFD)
        t = h0 * k0
        FX = i00 * X00 + i01 * X10 + i02 * X20
        w[18 * T + k] += (cc * (t * trFD + i00 * tD - av0 * k0 - h0 * b0 - h0 * cv0)
                                - cg * t * tD + Jpsi * (FX - i00 * trFD)
                                + cg * t * ke + cc * (fe0 * k0 + h0 * Ce0 - ke * i00))
        t = h0 * k1
        FX = i10 * X00 + i11 * X10 + i12 * X20
        w[19 * T + k] += (cc * (t * trFD + i10 * tD - av0 * k1 - h0 * b1 - h0 * cv1)
                                - cg * t * tD + Jpsi * (FX - i10 * trFD)
                                + cg * t * ke + cc * (fe0 * k1 + h0 * Ce1 - ke * i10))
        t = h0 * k2
        FX = i20 * X00 + i21 * X10 + i22 * X20
        w[20 * T + k] += (cc * (t * trFD + i20 * tD - av0 * k2 - h0 * b2 - h0 * cv2)
                                - cg * t * tD + Jpsi * (FX - i20 * trFD)
                                + cg * t * ke + cc * (fe0 * k2 + h0 * Ce2 - ke * i20))
        t = h1 * k0
        FX = i00 * X01 + i01 * X11 + i02 * X21
        w[21 * T + k] += (cc * (t * trFD + i01 * tD - av1 * k0 - h1 * b0 - h1 * cv0)
                                - cg * t * tD + Jpsi * (FX - i01 * trFD)
                                + cg * t * ke + cc * (fe1 * k0 + h1 * Ce0 - ke * i01))
        t = h1 * k1
        FX = i10 * X01 + i11 * X11 + i12 * X21
        w[22 * T + k] += (cc * (t * trFD + i11 * tD - av1 * k1 - h1 * b1 - h1 * cv1)
                                - cg * t * tD + Jpsi * (FX - i11 * trFD)
                                + cg * t * ke + cc * (fe1 * k1 + h1 * Ce1 - ke * i11))
        t = h1 * k2
        FX = i20 * X01 + i21 * X11 + i22 * X21
        w[23 * T + k] += (cc * (t * trFD + i21 * tD - av1 * k2 - h1 * b2 - h1 * cv2)
                                - cg * t * tD + Jpsi * (FX - i21 * trFD)
                                + cg * t * ke + cc * (fe1 * k2 + h1 * Ce2 - ke * i21))
        t = h2 * k0
        FX = i00 * X02 + i01 * X12 + i02 * X22
        w[24 * T + k] += (cc * (t * trFD + i02 * tD - av2 * k0 - h2 * b0 - h2 * cv0)
                                - cg * t * tD + Jpsi * (FX - i02 * trFD)
                                + cg * t * ke + cc * (fe2 * k0 + h2 * Ce0 - ke * i02))
        t = h2 * k1
        FX = i10 * X02 + i11 * X12 + i12 * X22
        w[25 * T + k] += (cc * (t * trFD + i12 * tD - av2 * k1 - h2 * b1 - h2 * cv1)
                                - cg * t * tD + Jpsi * (FX - i12 * trFD)
                                + cg * t * ke + cc * (fe2 * k1 + h2 * Ce1 - ke * i12))
        t = h2 * k2
        FX = i20 * X02 + i21 * X12 + i22 * X22
        w[26 * T + k] += (cc * (t * trFD + i22 * tD - av2 * k2 - h2 * b2 - h2 * cv2)
                                - cg * t * tD + Jpsi * (FX - i22 * trFD)
                                + cg * t * ke + cc * (fe2 * k2 + h2 * Ce2 - ke * i22))


@numba.njit(cache=True, error_model="numpy")
def _tile_flux(wm, ih, w, L):
    """Rows _MO + a = sum_q w dB_q . dN[q, a, :], the nodal fluxes of the tile's voxels (dB in rows 6-8)."""
    divergence_rows(wm, _MB, 6 * T, _MO, w * ih[0], w * ih[1], w * ih[2], L)


@numba.njit(cache=True, error_model="numpy")
def _tile_accumulate_coupled(ws, wm, L):
    """Running sums += sum_q dP_q (the total, field terms included) and sum_q dB_q per tile position."""
    for r in range(9):
        for k in range(L):
            s = 0.0
            for q in range(8):
                s += ws[q * _BLOCK + (18 + r) * T + k]
            wm[_MS + r * T + k] += s
    for r in range(3):
        for k in range(L):
            s = 0.0
            for q in range(8):
                s += wm[q * _MB + (6 + r) * T + k]
            wm[_MS + (9 + r) * T + k] += s


@numba.njit(cache=True)
def _slab_coupled(i, u, Fbar, phi, Hbar, S, du, dFbar, dphi, dHbar, ih, w, nhc, inc, p, gamma, Jbar, dp, Ael,
                  el_off, Av, v_off, v_sym, out, out_phi, dc, sums, ws, wm):
    """One slab of voxels (first index i), tile by tile: scatter into the node planes i, i + 1 of both fields."""
    n1, n2, n3 = out.shape[1], out.shape[2], out.shape[3]
    ip = (i + 1) % n1
    for r in range(9 * T):
        ws[_RS + r] = 0.0
    for r in range(12 * T):
        wm[_MS + r] = 0.0
    for j in range(n2):
        jp = (j + 1) % n2
        for k0 in range(0, n3, T):
            L = min(T, n3 - k0)
            e0 = (i * n2 + j) * n3 + k0
            tile_mechanics(ws, i, ip, j, jp, k0, L, u, Fbar, du, dFbar, ih, w, nhc, inc, p, gamma, Jbar, dp, Ael,
                           el_off, Av, v_off, v_sym, dc)
            _tile_accumulate(ws, L)  # the mechanical stress alone
            _gather_scalar(wm, dphi, _MUD, i, ip, j, jp, k0, L)
            _tile_field(wm, ih, dHbar, _MUD, 3, L)
            _gather_scalar(wm, phi, _MUP, i, ip, j, jp, k0, L)
            _tile_field(wm, ih, Hbar, _MUP, 0, L)
            for k in range(L):
                for q in range(8):
                    pt = 8 * (e0 + k) + q
                    wm[q * _MB + 9 * T + k] = S[pt, 0]
                    wm[q * _MB + 10 * T + k] = S[pt, 1]
                    wm[q * _MB + 11 * T + k] = S[pt, 2]
            for q in range(8):
                tile_magnetic_tangent(ws, q * _BLOCK, wm, q * _MB, L)
            _tile_accumulate_coupled(ws, wm, L)
            _tile_divergence(ws, ih, w, L)
            scatter(out, ws, _RO, i, ip, j, jp, k0, L)
            _tile_flux(wm, ih, w, L)
            scatter(out_phi, wm, _MO, i, ip, j, jp, k0, L)
    for r in range(9):
        s = 0.0
        for k in range(T):
            s += ws[_RS + r * T + k]
        sums[i, r] = w * s
    for r in range(12):
        s = 0.0
        for k in range(T):
            s += wm[_MS + r * T + k]
        sums[i, 9 + r] = w * s


@numba.njit(cache=True, parallel=True)
def q1_fused_coupled_apply(u, Fbar, phi, Hbar, S, du, dFbar, dphi, dHbar, ih, w, nhc, inc, p, gamma, Jbar, dp,
                           Ael, el_off, Av, v_off, v_sym, out, out_phi, dc, sums):
    """out = G^T w dP, out_phi = G^T w dB on Q1 voxels in one pass, and dc, the per-slab sums.

    dP = dP/dF : dF + d(pressure terms) + dP/dH . dH, dB = dB/dF : dF + dB/dH . dH at F = Fbar + G u,
    H = Hbar - G phi, for dF = dFbar + G du, dH = dHbar - G dphi; the mechanical arguments as
    :func:`fftmre.discretization.fe.fused.q1_fused_apply`, S (n_points, 3) the magnetic scalars of
    every point. sums (n1, 21): per slab sum_q w dP before and after the field's terms (9 + 9) and
    sum_q w dB (3). out (3, n1, n2, n3) and out_phi (1, n1, n2, n3) are overwritten.
    """
    n1 = out.shape[1]
    for i in numba.prange(n1):
        out[:, i] = 0.0
        out_phi[:, i] = 0.0
        sums[i] = 0.0
    odd = n1 % 2
    n_even = (n1 - odd + 1) // 2  # even slabs below n1 - odd
    for par in range(2):
        cnt = n_even if par == 0 else (n1 - odd) // 2
        for t in numba.prange(cnt):
            ws = np.empty(_WS)
            wm = np.empty(_WM)
            _slab_coupled(2 * t + par, u, Fbar, phi, Hbar, S, du, dFbar, dphi, dHbar, ih, w, nhc, inc, p, gamma,
                          Jbar, dp, Ael, el_off, Av, v_off, v_sym, out, out_phi, dc, sums, ws, wm)
    if odd:
        ws = np.empty(_WS)
        wm = np.empty(_WM)
        _slab_coupled(n1 - 1, u, Fbar, phi, Hbar, S, du, dFbar, dphi, dHbar, ih, w, nhc, inc, p, gamma, Jbar, dp,
                      Ael, el_off, Av, v_off, v_sym, out, out_phi, dc, sums, ws, wm)
