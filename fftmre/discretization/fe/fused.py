"""Fused Q1 operator: y = G^T w (A(F) : (G du + dFbar) + pressure terms), one pass over the voxels.

The unfused path (``q1_gradient`` -> tangent kernels -> ``q1_divergence``) stores the gradient
increment dF and the stress increment dP at every Gauss point (2 x 72 doubles per voxel) and
walks them three times. Here each row of voxels (fixed i, j) gathers its nodal values, forms dF at
its Gauss points by sum factorisation, applies the tangent of its law (matrix-free neo-Hookean
from F, plus stored tangents where a law has no matrix-free kernel), adds the per-voxel
pressure terms and scatters its nodal forces: nothing per quadrature point is written to memory.
The voxels of a row go through in tiles of ``TILE`` (a flat work array with a compile-time row stride,
see :data:`fftmre.materials.neohooke.TILE`), so that every loop over a tile compiles to SIMD.
F = Fbar + G u is recomputed from the nodal u of the linearization point (cheaper than reading the
stored F back in point-major order).

Sum factorisation: on the unit voxel with Gauss coordinates s0 = 1/2 - 1/(2 sqrt 3), s1 = 1 - s0,
the 1-D shape weight at Gauss point g of node a is W[g, a] = s1 if g == a else s0, and

    d u / d X_1 (g1, g2, g3) = (1/h_1) sum_{a2, a3} W[g2, a2] W[g3, a3] (u[1, a2, a3] - u[0, a2, a3]),

independent of g1 (a trilinear field is linear along each axis); likewise for X_2, X_3. The
transpose sums the Gauss-point stresses along the derivative axis, applies the same (symmetric)
bilinear weights and gives +-1/h_d to the two node layers.

Races: voxel slab i writes the node planes i and i + 1 only, so the even slabs, then the odd ones,
run in parallel without conflicts; on an odd axis the last slab (which wraps onto plane 0) goes
alone in a third pass.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ...materials import neohooke as nh

S0 = 0.5 - 0.5 / math.sqrt(3.0)
S1 = 1.0 - S0


T = nh.TILE
_BLOCK = nh.TILE_ROWS * nh.TILE  # one tile block per Gauss point q, at q * _BLOCK
_RO = 8 * _BLOCK  # nodal forces of the tile: rows 8 c + a
_RU = _RO + 24 * nh.TILE  # nodal values of the tile: rows 4 c + 2 a1 + a2, k + a3 (one more than a tile)
_W2 = nh.TILE + 8
_RS = _RU + 12 * _W2  # running sums of sum_q dP over the slab, per tile position: rows 3 i + j
_WS = _RS + 9 * nh.TILE


@numba.njit(cache=True, inline="always")
def _bil(d00, d01, d10, d11):
    """Bilinear Gauss-point values (2 g + h) of 4 corner values d_xy (W is symmetric: also the transpose)."""
    e00 = S1 * d00 + S0 * d10
    e01 = S1 * d01 + S0 * d11
    e10 = S0 * d00 + S1 * d10
    e11 = S0 * d01 + S1 * d11
    return S1 * e00 + S0 * e01, S0 * e00 + S1 * e01, S1 * e10 + S0 * e11, S0 * e10 + S1 * e11


@numba.njit(cache=True, inline="always")
def _tile_gradient(ws, ih, Fb, R, L):
    """Rows R + 3c + d of block q = d u_c / d X_d at Gauss point q of voxel k, + Fb; nodal values from _RU."""
    for c in range(3):
        b0 = Fb[c, 0]
        b1 = Fb[c, 1]
        b2 = Fb[c, 2]
        u = _RU + 4 * c * _W2
        r = (R + 3 * c) * T
        for k in range(L):
            v0 = ws[u + k]
            v1 = ws[u + k + 1]
            v2 = ws[u + _W2 + k]
            v3 = ws[u + _W2 + k + 1]
            v4 = ws[u + 2 * _W2 + k]
            v5 = ws[u + 2 * _W2 + k + 1]
            v6 = ws[u + 3 * _W2 + k]
            v7 = ws[u + 3 * _W2 + k + 1]
            x0, x1, x2, x3 = _bil(v4 - v0, v5 - v1, v6 - v2, v7 - v3)  # d/dX1 at (g2, g3)
            y0, y1, y2, y3 = _bil(v2 - v0, v3 - v1, v6 - v4, v7 - v5)  # d/dX2 at (g1, g3)
            z0, z1, z2, z3 = _bil(v1 - v0, v3 - v2, v5 - v4, v7 - v6)  # d/dX3 at (g1, g2)
            x0 = x0 * ih[0] + b0
            x1 = x1 * ih[0] + b0
            x2 = x2 * ih[0] + b0
            x3 = x3 * ih[0] + b0
            y0 = y0 * ih[1] + b1
            y1 = y1 * ih[1] + b1
            y2 = y2 * ih[1] + b1
            y3 = y3 * ih[1] + b1
            z0 = z0 * ih[2] + b2
            z1 = z1 * ih[2] + b2
            z2 = z2 * ih[2] + b2
            z3 = z3 * ih[2] + b2
            # q = 4 g1 + 2 g2 + g3
            ws[0 * _BLOCK + r + k] = x0
            ws[0 * _BLOCK + r + T + k] = y0
            ws[0 * _BLOCK + r + 2 * T + k] = z0
            ws[1 * _BLOCK + r + k] = x1
            ws[1 * _BLOCK + r + T + k] = y1
            ws[1 * _BLOCK + r + 2 * T + k] = z0
            ws[2 * _BLOCK + r + k] = x2
            ws[2 * _BLOCK + r + T + k] = y0
            ws[2 * _BLOCK + r + 2 * T + k] = z1
            ws[3 * _BLOCK + r + k] = x3
            ws[3 * _BLOCK + r + T + k] = y1
            ws[3 * _BLOCK + r + 2 * T + k] = z1
            ws[4 * _BLOCK + r + k] = x0
            ws[4 * _BLOCK + r + T + k] = y2
            ws[4 * _BLOCK + r + 2 * T + k] = z2
            ws[5 * _BLOCK + r + k] = x1
            ws[5 * _BLOCK + r + T + k] = y3
            ws[5 * _BLOCK + r + 2 * T + k] = z2
            ws[6 * _BLOCK + r + k] = x2
            ws[6 * _BLOCK + r + T + k] = y2
            ws[6 * _BLOCK + r + 2 * T + k] = z3
            ws[7 * _BLOCK + r + k] = x3
            ws[7 * _BLOCK + r + T + k] = y3
            ws[7 * _BLOCK + r + 2 * T + k] = z3


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")
def _tile_gradient_F(ws, ih, Fb, L):
    """F = Fb + G u into rows 0-8 of every block."""
    _tile_gradient(ws, ih, Fb, 0, L)


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")
def _tile_gradient_dF(ws, ih, Fb, L):
    """dF = dFb + G du into rows 9-17 of every block."""
    _tile_gradient(ws, ih, Fb, 9, L)


@numba.njit(cache=True, inline="always")
def divergence_rows(ws, blk, r, o, a, b, g, L):
    """Rows o + a T = sum_q w X_q . dN[q, a, :] of the tile's voxels: the Q1 divergence (nodal forces or
    fluxes) of the 3 rows r, r + T, r + 2 T of a flux X_q held at the 8 Gauss points in blocks of blk
    (a, b, g: w / h per axis)."""
    for k in range(L):
        # sums along the derivative axis, at the two remaining Gauss coordinates
        s0, s1, s2, s3 = _bil(ws[r + k] + ws[4 * blk + r + k], ws[blk + r + k] + ws[5 * blk + r + k],
                              ws[2 * blk + r + k] + ws[6 * blk + r + k],
                              ws[3 * blk + r + k] + ws[7 * blk + r + k])
        t0, t1, t2, t3 = _bil(ws[r + T + k] + ws[2 * blk + r + T + k],
                              ws[blk + r + T + k] + ws[3 * blk + r + T + k],
                              ws[4 * blk + r + T + k] + ws[6 * blk + r + T + k],
                              ws[5 * blk + r + T + k] + ws[7 * blk + r + T + k])
        u0, u1, u2, u3 = _bil(ws[r + 2 * T + k] + ws[blk + r + 2 * T + k],
                              ws[2 * blk + r + 2 * T + k] + ws[3 * blk + r + 2 * T + k],
                              ws[4 * blk + r + 2 * T + k] + ws[5 * blk + r + 2 * T + k],
                              ws[6 * blk + r + 2 * T + k] + ws[7 * blk + r + 2 * T + k])
        s0 *= a
        s1 *= a
        s2 *= a
        s3 *= a
        t0 *= b
        t1 *= b
        t2 *= b
        t3 *= b
        u0 *= g
        u1 *= g
        u2 *= g
        u3 *= g
        # node a = 4 a1 + 2 a2 + a3: -+ s[a2, a3], -+ t[a1, a3], -+ u[a1, a2]
        ws[o + k] = -s0 - t0 - u0
        ws[o + T + k] = -s1 - t1 + u0
        ws[o + 2 * T + k] = -s2 + t0 - u1
        ws[o + 3 * T + k] = -s3 + t1 + u1
        ws[o + 4 * T + k] = s0 - t2 - u2
        ws[o + 5 * T + k] = s1 - t3 + u2
        ws[o + 6 * T + k] = s2 + t2 - u3
        ws[o + 7 * T + k] = s3 + t3 + u3


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")
def _tile_divergence(ws, ih, w, L):
    """Rows _RO + 8 c + a = sum_q w dP_q[c, :] . dN[q, a, :], the nodal forces of voxel k (dP in rows 18-26)."""
    for c in range(3):
        divergence_rows(ws, _BLOCK, (18 + 3 * c) * T, _RO + 8 * c * T, w * ih[0], w * ih[1], w * ih[2], L)


@numba.njit(cache=True, error_model="numpy")
def _tile_accumulate(ws, L):
    """Running sums += sum_q dP_q per tile position (independent adds: SIMD, no serial chain)."""
    for r in range(9):
        for k in range(L):
            ws[_RS + r * T + k] += (ws[(18 + r) * T + k] + ws[_BLOCK + (18 + r) * T + k]
                                    + ws[2 * _BLOCK + (18 + r) * T + k] + ws[3 * _BLOCK + (18 + r) * T + k]
                                    + ws[4 * _BLOCK + (18 + r) * T + k] + ws[5 * _BLOCK + (18 + r) * T + k]
                                    + ws[6 * _BLOCK + (18 + r) * T + k] + ws[7 * _BLOCK + (18 + r) * T + k])


@numba.njit(cache=True)
def _gather(ws, x, i, ip, j, jp, k0, L):
    """Nodal values of the tile's voxels (k0 .. k0 + L - 1) and the node after the last one (periodic)."""
    n3 = x.shape[3]
    kl = (k0 + L) % n3
    for c in range(3):
        for a in range(4):
            I = ip if a >= 2 else i
            J = jp if a % 2 else j
            row = x[c, I, J]
            o = _RU + (4 * c + a) * _W2
            for k in range(L):
                ws[o + k] = row[k0 + k]
            ws[o + L] = row[kl]


@numba.njit(cache=True)
def tile_mechanics(ws, i, ip, j, jp, k0, L, u, Fbar, du, dFbar, ih, w, nhc, inc, p, gamma, Jbar, dp, Ael, el_off,
                   Av, v_off, v_sym, dc):
    """Rows 0-8 F, 9-17 dF and 18-26 dP = dP/dF : dF + pressure terms of every Gauss point of one tile; writes dc."""
    n2, n3 = u.shape[2], u.shape[3]
    e0 = (i * n2 + j) * n3 + k0
    _gather(ws, du, i, ip, j, jp, k0, L)
    _tile_gradient_dF(ws, ih, dFbar, L)
    _gather(ws, u, i, ip, j, jp, k0, L)
    _tile_gradient_F(ws, ih, Fbar, L)
    for k in range(L):
        for q in range(8):
            ws[q * _BLOCK + 27 * T + k] = nhc[8 * (e0 + k) + q]
    # pressure terms: dc = sum_q w cof : dF per voxel, then a = gamma dc - dp, pt = p - gamma (Jbar - 1)
    for q in range(8):
        nh.tile_cof_dot(ws, q * _BLOCK, L)
    for k in range(L):
        e = e0 + k
        s = 0.0
        for q in range(8):
            s += ws[q * _BLOCK + 30 * T + k]
        s *= w
        dc[e] = s
        if inc[e]:
            a = gamma[e] * s - dp[e]
            pt = p[e] - gamma[e] * (Jbar[e] - 1.0)
        else:
            a = 0.0
            pt = 0.0
        for q in range(8):
            ws[q * _BLOCK + 28 * T + k] = a
            ws[q * _BLOCK + 29 * T + k] = pt
    for q in range(8):
        nh.tile_neohooke_pressure_tangent(ws, q * _BLOCK, L)
    # laws without a matrix-free kernel (their nhc is 0) and viscous branches: stored tangents
    for k in range(L):
        e = e0 + k
        if el_off[e] >= 0:
            for q in range(8):
                nh.tile_stored_add(Ael, el_off[e] + q, ws, q * _BLOCK, k)
        if v_off[e] >= 0:
            for q in range(8):
                nh.tile_flat_add(Av, v_off[e] + q, ws, q * _BLOCK, k, v_sym)


@numba.njit(cache=True)
def scatter(out, ws, base, i, ip, j, jp, k0, L):
    """out[c] at the 8 nodes of the tile's voxels += nodal forces ws[base + (8 c + a) T + k] (periodic)."""
    n3 = out.shape[3]
    kl = (k0 + L) % n3
    for c in range(out.shape[0]):
        for a in range(4):
            I = ip if a >= 2 else i
            J = jp if a % 2 else j
            row = out[c, I, J]
            f0 = base + (8 * c + 2 * a) * T
            f1 = f0 + T
            for k in range(L):
                row[k0 + k] += ws[f0 + k]
            for k in range(L - 1):
                row[k0 + k + 1] += ws[f1 + k]
            row[kl] += ws[f1 + L - 1]


def tiles(shape, active=None):
    """The tiles of the fused operator's voxel walk: (row_ptr, seg), row (i, j) of the grid ``shape``
    owning the tiles seg[row_ptr[i n2 + j]:row_ptr[i n2 + j + 1]] = (first k, length <= TILE).

    ``active`` (bool, ``shape``): only these voxels are visited (runs of consecutive active voxels,
    cut into tiles); None: every voxel. A voxel left out contributes nothing to the operator and its
    dc is 0: for the voxels inside a rigid body whose stress is zero at every rigid motion.
    """
    n1, n2, n3 = shape
    if active is None:
        starts = np.arange(0, n3, T)
        lens = np.minimum(T, n3 - starts)
        seg = np.tile(np.stack([starts, lens], axis=1), (n1 * n2, 1)).astype(np.int64)
        row_ptr = np.arange(n1 * n2 + 1, dtype=np.int64) * starts.size
        return row_ptr, seg
    act = np.asarray(active, bool).reshape(n1 * n2, n3)
    edge = np.diff(np.concatenate([np.zeros((n1 * n2, 1), np.int8), act.astype(np.int8),
                                   np.zeros((n1 * n2, 1), np.int8)], axis=1), axis=1)
    rows, first = np.nonzero(edge == 1)
    _, last = np.nonzero(edge == -1)  # row-major order: the k-th run's start and end pair up
    count = np.zeros(n1 * n2, np.int64)
    seg = []
    for r, a, b in zip(rows, first, last):
        for k0 in range(a, b, T):
            seg.append((k0, min(T, b - k0)))
            count[r] += 1
    row_ptr = np.concatenate([[0], np.cumsum(count)]).astype(np.int64)
    return row_ptr, np.array(seg, np.int64).reshape(-1, 2)


@numba.njit(cache=True)
def _slab(i, u, Fbar, du, dFbar, ih, w, nhc, inc, p, gamma, Jbar, dp, Ael, el_off, Av, v_off, v_sym, out, dc,
          dPsum, ws, row_ptr, seg):
    """One slab of voxels (first index i), row by row and tile by tile: scatter into node planes i, i + 1."""
    n1, n2 = out.shape[1], out.shape[2]
    ip = (i + 1) % n1
    for r in range(9 * T):
        ws[_RS + r] = 0.0
    for j in range(n2):
        jp = (j + 1) % n2
        for t in range(row_ptr[i * n2 + j], row_ptr[i * n2 + j + 1]):
            k0 = seg[t, 0]
            L = seg[t, 1]
            tile_mechanics(ws, i, ip, j, jp, k0, L, u, Fbar, du, dFbar, ih, w, nhc, inc, p, gamma, Jbar, dp, Ael,
                           el_off, Av, v_off, v_sym, dc)
            _tile_accumulate(ws, L)
            _tile_divergence(ws, ih, w, L)
            scatter(out, ws, _RO, i, ip, j, jp, k0, L)
    for r in range(9):
        s = 0.0
        for k in range(T):
            s += ws[_RS + r * T + k]
        dPsum[i, r] = w * s


@numba.njit(cache=True, parallel=True)
def q1_fused_apply(u, Fbar, du, dFbar, ih, w, nhc, inc, p, gamma, Jbar, dp, Ael, el_off, Av, v_off, v_sym, out, dc,
                   dPsum, row_ptr, seg):
    """y = G^T w (dP/dF : (G du + dFbar) + d(pressure terms)) on Q1 voxels, and dc, sum_q w dP.

    F = Fbar + G u at the Gauss points. Per point: isochoric neo-Hookean matrix-free with
    nhc = mu J^-2/3 (0 where the law is stored), plus the stored rows el_off[e] + q of Ael and
    v_off[e] + q of Av (flat rows, packed symmetric if v_sym; -1: none); inc[e]: the pressure terms of
    :func:`fftmre.materials.neohooke.pressure_tangent_apply`, writing dc[e]. dPsum (n1, 9):
    per-slab sums of sum_q w dP (their total / N is the cell average of dP). out (3, n1, n2, n3)
    is overwritten. (row_ptr, seg): the voxels visited, from :func:`tiles`; the others add nothing,
    and their dc is 0.
    """
    n1 = out.shape[1]
    m = dc.size // n1
    for i in numba.prange(n1):
        out[:, i] = 0.0
        dPsum[i] = 0.0
        dc[i * m:(i + 1) * m] = 0.0
    odd = n1 % 2
    n_even = (n1 - odd + 1) // 2  # even slabs below n1 - odd
    for par in range(2):
        cnt = n_even if par == 0 else (n1 - odd) // 2
        for t in numba.prange(cnt):
            ws = np.empty(_WS)
            _slab(2 * t + par, u, Fbar, du, dFbar, ih, w, nhc, inc, p, gamma, Jbar, dp, Ael, el_off, Av, v_off,
                  v_sym, out, dc, dPsum, ws, row_ptr, seg)
    if odd:
        ws = np.empty(_WS)
        _slab(n1 - 1, u, Fbar, du, dFbar, ih, w, nhc, inc, p, gamma, Jbar, dp, Ael, el_off, Av, v_off, v_sym, out,
              dc, dPsum, ws, row_ptr, seg)
