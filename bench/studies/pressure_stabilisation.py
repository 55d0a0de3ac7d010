"""Jump-stabilised Q1-P0: does a pressure-jump term make the MINRES count flat in the grid, and what
does it cost in accuracy? (a study; the package's discretisation is unchanged)

    python -m bench.studies.pressure_stabilisation --parts symbols          # ~2 min CPU
    python -m bench.studies.pressure_stabilisation --parts counts --grids 12,16,24
    python -m bench.studies.pressure_stabilisation --parts accuracy --grids 8,12,16,24,32
    python -m bench.studies.pressure_stabilisation --report-only

The constraint rows of fftmre's Newton systems are -(linearised J - 1) per voxel (voxel weight 1,
matrix modulus mu = 1, augmented Lagrangian gamma = 50 mu). The stabilised rows are

    -dJ - (delta / mu) G p,      (G p)_v = sum over the faces f of v with weight w_f of (p_v - p_nb)

i.e. -(div u) + (delta h^2 / mu) L_h p with L_h the 7-point Laplacian: the jump term of
solver-literature.md section 3.2 written for rows that carry -div u (the sign that adds to the
negative Schur complement, so A stays symmetric and its pressure block negative semidefinite).
Weights: "global" w_f = 1 on every face between two matrix voxels (translation invariant on the
homogeneous cell: FFT-diagonal); "macro" the Kechkar-Silvester local version, w_f = 1 only on the
faces inside a 2x2x2 macro-voxel (block diagonal in real space, 8 x 8 blocks).

Pressure blocks of the preconditioner: "diag" the solver's (gamma + 4/3 mu per voxel, with the
pressure filter on the real systems); "fft" (global) 1 / (1/pdiag + (delta/mu) g(k)),
g(k) = sum_a 2 (1 - cos k_a), exact on the homogeneous cell's pressure Schur approximation;
"local" (macro) the 8 x 8 block inverse of (1/pdiag) I + (delta/mu) G_macro per macro-voxel.

Parts (each merges its records into bench/results/pressure_stabilisation.json; the report
bench/studies/PRESSURE_STABILISATION.md is rewritten from it):

symbols   homogeneous incompressible matrix: the 4 x 4 symbol pencil of eigen_scaling (global term)
          and a 32 x 32 pencil over the 8 aliases k + pi s (macro term) at F = I and F33 = 0.8,
          n = 16..128, delta in DELTAS; min |theta|, counts of small |theta|, MINRES bound.
counts    SC 20 %, contrast 7.94e7, particles as exact rigid bodies (fftmre's default there): the
          first Newton system of a 2 % compression from rest and from the converged F33 = 0.9 state
          (bench/studies/rigid_coarse.py's cached states), MINRES to the solver's first-step target
          and to 1e-7 (absolute, Newton metric, as rigid_coarse measures it), per delta / variant.
accuracy  SC 20 %, 0.2 % compression, one Newton step from rest (the linear answer), solved tightly
          with and without the term: effective modulus P33 / E33 versus grid, against a Richardson
          extrapolation of the unstabilised values.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

from bench.core import load_json, store_results, write_markdown
from bench.studies import eigen_scaling as es

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "pressure_stabilisation.json")
REPORT = os.path.join(HERE, "PRESSURE_STABILISATION.md")
PARTS = ("symbols", "check", "counts", "lanczos", "accuracy")
DELTAS = (0.0, 1e-3, 1e-2, 1e-1, 1.0)
SYMBOL_N = (16, 32, 64, 128)
SYMBOL_F33 = (1.0, 0.8)
CONCLUSION = [
    "Measured on SC 20 % at contrast 7.94e7 with the particles as exact rigid bodies (fftmre's default there), "
    "12^3-32^3, and on the homogeneous matrix by symbols up to 128^3. delta is in units of h^2 / mu; with the "
    "augmented Lagrangian gamma = 50 mu the pressure Schur block is ~1/(gamma + 4/3 mu) = 0.0195 / mu, so "
    "delta = 1e-2 puts the jump term at ~0.4-0.6 x that scale at the Nyquist wave numbers.",
    "",
    "1. **The term removes the Q1-P0 pressure band completely, already at delta = 1e-3, if the pressure "
    "block of the preconditioner carries it.** Homogeneous symbols (1a, 1b): min abs(theta) at F = I goes from "
    "0.14 / 0.012 / 8e-4 / 5e-5 (16 / 32 / 64 / 128) to a grid-independent 0.29 (delta 1e-3) and 0.62 "
    "(1e-2, global, FFT block; the macro-voxel term with its 8 x 8 local block: 0.17 and 0.61), no eigenvalue "
    "below 1e-2 at any n, MINRES bound 18-35 at every n (514 / 2048 without the term at 64 / 128). The "
    "exact null modes (plane checkerboards) are gone too. With the solver's diagonal pressure block instead, "
    "the low end is equally flat but the negative interval reaches about -616 delta (global) / "
    "-308 delta (macro): delta >= 1e-2 then costs more than it gains (bound 55-539; real counts 2a: "
    "225 at 32^3 for global 1e-2 diag, 625 for 0.1 diag). At F33 = 0.8 the stabilised low end is 0.29-0.39 at "
    "every n and the bound (47-98 with the matching blocks) is set by the positive interval [0.39, 4.1], the "
    "F = I reference's misfit "
    "of the compressed matrix, not by the pressures.",
    "2. **At rest the count becomes flat: ratio 32/16 = 1.27** (tight target 1e-7: 75 / 85 / 95 at 16 / 24 / "
    "32, against 90 / 150 / 225 without the term, ratio 2.50) for the global term at delta = 1e-2 with the FFT "
    "pressure block; the macro term reaches 1.27 at delta = 0.1 (75 / 85 / 95) and 1.36 at 1e-2 (70 / 85 / 95). "
    "delta = 1e-3 is too weak on the real cell (1.47; in the symbols it sufficed - the heterogeneous pressure "
    "field near the particles needs more). At the solver's own first-step target the count was already "
    "nearly flat (35 / 45 / 50 without, 35 / 40 / 45 with). Lanczos from b (2c): without the term the "
    "smallest values MINRES meets are pressure modes (-0.094 / -0.082 at 16 / 24, pressure share 0.92-0.93); "
    "with it the pressure modes sit at -0.51 to -0.53 at 16 and 24 (global 1e-2) and -0.56 (macro 1e-2).",
    "3. **At F33 = 0.9 the term halves the count but it still grows: ratio 32/16 = 1.69** (global 1e-2, FFT "
    "block: 180 / 255 / 305 at 16 / 24 / 32; macro 1e-2 local: 175 / 245 / 300, 1.71; without: 210 / 410 / "
    "735, 3.50). The remaining growth is not in the pressures: the smallest eigenvalues MINRES meets are then "
    "displacement modes (pressure share 0.00-0.02) at 0.232 / 0.148 / 0.113 (16 / 24 / 32, ~n^-1), while the "
    "pressure modes stay at -0.52. The homogeneous compressed cell has no such mode (symbol low end 0.38 at "
    "every n, F33 = 0.8), so it belongs to the deformed heterogeneous cell - the matrix between compressed "
    "particles (the gaps along the load axis) and the F = I reference's misfit of the deformed tangent: the "
    "finite-strain / gap effect, which the reference-medium refresh (literature Q1) or recycling (Q2) target, "
    "not the pressure space.",
    "4. **Accuracy cost: small, O(h), and in the direction of grid convergence.** Linear step (section 3): the "
    "effective modulus falls by 0.26 % (contrast 1e2) / 0.34 % (7.94e7) at 32^3 with the global term at "
    "delta = 1e-2 (macro: 0.18 % / 0.24 %; delta = 1e-3: 0.08-0.11 %; delta = 0.1: 0.6-0.75 %, macro "
    "0.27-0.36 %), and the shift decays ~1/n (global 1e-2, 7.94e7: 8.8e-3 at 12^3, 4.6e-3 at 24^3, 3.4e-3 "
    "at 32^3). The unstabilised Q1-P0 moduli themselves fall with the grid (8.82 / 8.02 / 7.26 / 7.06 at "
    "12 / 16 / 24 / 32, 7.94e7), the term moves them the same way, and the grid error at 32^3 (+3.8 % to "
    "E_inf = 6.80 with the fitted order 2.4, +22 % to 5.78 with order 1: the voxelised sphere makes the "
    "extrapolation uncertain; contrast 1e2: +3.2 % / +18 %) is 10-70 x the stabilisation's shift. The macro "
    "term costs about 2/3 of the "
    "global one at the same delta.",
    "",
    "**What adopting it would take** (no package change here):",
    "",
    "- Residual: the constraint rows become -(J_v - 1) - (delta / mu_m) (G p)_v, G the face-jump Laplacian on "
    "the faces between two matrix (kept) voxels - with rigid bodies exactly the kept pressures' faces, the "
    "dropped ones need nothing. The term is linear in p, so the tangent is A plus a constant block (what "
    "this study's wrapper adds); it derives from the saddle function with -(delta / 2 mu) sum_f [p]_f^2. "
    "J - 1 is then no longer zero at the solution (it equals -(delta/mu) G p), so the convergence test on "
    "|J - 1| (tol_J) must test this row instead, and the augmented-Lagrangian stress gamma (J - 1) cof F acts "
    "at the solution (consistently, it is in the tangent).",
    "- Preconditioner: MechanicalPreconditioner's pressure block must include the term - the diagonal block "
    "is counter-productive from delta = 1e-2. Global: 1 / (1/pdiag + (delta/mu) g(k)), one FFT pair of the "
    "scalar pressure field per application (the u block takes three); exact for a uniform pdiag, i.e. with "
    "rigid bodies (only matrix pressures kept); below RIGID_MIN_RATIO the particle voxels' pdiag differs and "
    "the FFT block is only approximate. Macro: the 8 x 8 block inverse of (1/pdiag) I + (delta/mu) G_macro "
    "per macro-voxel (local, exact for any per-voxel pdiag, needs even n); this study applies it by a "
    "16-step CG, a package would precompute the blocks.",
    "- Pressure filter: with delta > 0 the plane checkerboards are no null modes (both terms penalise them), "
    "so the filter must be off: it would keep the Krylov space off modes that carry part of the stabilised "
    "solution. Counts with and without it are the same (diag vs diag_nofilter in 2a/2b), so nothing is lost.",
    "- Choice of delta: 1e-2 (global, FFT block) is the smallest value that made the rest count flat; it "
    "costs ~0.3 % of the modulus at 32^3. The term does not remove the deformed-cell growth (3.), so it is "
    "needed for grid independence but not sufficient.",
]
MU = 1.0  # the matrix modulus in the solver's units (fftmre scales stresses by it)


# ------------------------------------------------------------------ the stabilisation term

def face_weights(mask, macro=False):
    """(3, n1, n2, n3) weights of the faces between voxel v and v + e_a: 1 where both voxels are in
    ``mask`` (matrix voxels: a face touching a particle carries no jump term, the pressure may jump
    there), and with ``macro`` only the faces inside a 2x2x2 macro-voxel (v_a even)."""
    m = np.asarray(mask, bool)
    w = np.empty((3,) + m.shape)
    for a in range(3):
        w[a] = m & np.roll(m, -1, axis=a)
        if macro:
            even = (np.arange(m.shape[a]) % 2 == 0).reshape([-1 if b == a else 1 for b in range(3)])
            w[a] *= even
    return w


def jump_apply(w, p):
    """G p: per voxel the weighted sum of its pressure jumps to its 6 face neighbours (the graph
    Laplacian of the faces; symmetric positive semidefinite, zero on a uniform pressure)."""
    out = np.zeros_like(p)
    for a in range(3):
        d = w[a] * (p - np.roll(p, -1, axis=a))  # jump across the face (v, v + e_a)
        out += d
        out -= np.roll(d, 1, axis=a)
    return out


def jump_symbol(k1, k2, k3):
    """g(k) = sum_a 2 (1 - cos k_a): the symbol of G with every face weighted 1."""
    return 2.0 * ((1.0 - np.cos(k1)) + (1.0 - np.cos(k2)) + (1.0 - np.cos(k3)))


# ------------------------------------------------------------------ part 1: symbols

class Acc:
    """Streaming statistics of a spectrum (the 128^3 spectra are not kept)."""

    def __init__(self):
        self.n = self.nulls = self.b2 = self.b3 = self.b4 = 0
        self.iv = [np.inf, -np.inf, np.inf, -np.inf]  # neg min, neg max, pos min, pos max
        self.amin, self.amax = np.inf, 0.0

    def add(self, th, nulls=0):
        th = np.asarray(th).ravel()
        a = np.abs(th)
        self.n += th.size
        self.nulls += nulls
        self.b2 += int(np.sum(a < 1e-2))
        self.b3 += int(np.sum(a < 1e-3))
        self.b4 += int(np.sum(a < 1e-4))
        self.amin, self.amax = min(self.amin, float(a.min())), max(self.amax, float(a.max()))
        neg, pos = th[th < 0], th[th > 0]
        if neg.size:
            self.iv[0], self.iv[1] = min(self.iv[0], float(neg.min())), max(self.iv[1], float(neg.max()))
        if pos.size:
            self.iv[2], self.iv[3] = min(self.iv[2], float(pos.min())), max(self.iv[3], float(pos.max()))

    def stats(self, n):
        iv = [v if np.isfinite(v) else 0.0 for v in self.iv]
        return {"n": n, "modes": self.n, "exact_null": self.nulls, "min_abs": self.amin, "max_abs": self.amax,
                "below_1e-2": self.b2, "below_1e-3": self.b3, "below_1e-4": self.b4, "intervals": iv,
                "minres_bound_1e-6": es.minres_bound(iv, 1e-6)}


def _drop_nulls(th, bn, bmax):
    """theta without one zero per exact null mode of the divergence symbol (B(k) = 0)."""
    null = bn <= 1e-10 * bmax
    keep = np.ones(th.shape, bool)
    if null.any():
        i0 = np.argmin(np.abs(th[null]), axis=1)
        sub = keep[null]
        sub[np.arange(sub.shape[0]), i0] = False
        keep[null] = sub
    return th[keep], int(null.sum())


def _pdiag_of(S_ref, n):
    """The solver's pressure block, 1 / max_k b^H K0^-1 b (eigen_scaling.symbol_spectrum's default)."""
    k = es._wavenumbers(n)
    smax = 0.0
    for a in range(n):
        A0 = es.symbol(S_ref, k[a], k[:, None], k[None, :]).reshape(-1, 4, 4)
        K0, b = A0[:, :3, :3], A0[:, 3, :3]
        ok = np.abs(K0).max(axis=(1, 2)) > 1e-12
        S0 = np.einsum("fi,fij,fj->f", b[ok], np.linalg.inv(K0[ok]), np.conj(b[ok])).real
        smax = max(smax, float(S0.max(initial=0.0)))
    return 1.0 / smax


def global_spectra(S, S0, n, deltas, pdiag):
    """theta of the homogeneous pencil with the global jump term, per (delta, pressure block):
    {(delta, 'diag'|'fft'): theta}. A_pp(k) = -(delta/mu) g(k); M = diag(K0(k)^-1, m_p(k)) with
    m_p = pdiag ('diag') or 1 / (1/pdiag + (delta/mu) g(k)) ('fft')."""
    k = es._wavenumbers(n)
    out = {}
    # |B(k)| of an exact null mode is round-off; the others are >= O(1/n^2) of the stencil's scale
    bmax = float(np.abs(S[3, :3]).sum())
    for a in range(n):
        A = es.symbol(S, k[a], k[:, None], k[None, :]).reshape(-1, 4, 4)
        A0 = es.symbol(S0, k[a], k[:, None], k[None, :]).reshape(-1, 4, 4)
        g = jump_symbol(k[a], k[:, None], k[None, :] + 0.0 * k[:, None]).reshape(-1)
        if a == 0:
            A, A0, g = A[1:], A0[1:], g[1:]
        A = 0.5 * (A + np.conj(np.swapaxes(A, 1, 2)))
        Li = np.linalg.inv(np.linalg.cholesky(A0[:, :3, :3]))
        Huu = Li @ A[:, :3, :3] @ np.conj(np.swapaxes(Li, 1, 2))
        hup = np.einsum("fij,fj->fi", Li, A[:, :3, 3])
        bn = np.abs(A[:, 3, :3]).max(axis=1)
        for d in deltas:
            app = A[:, 3, 3].real - d / MU * g
            for blk in ("diag", "fft") if d > 0 else ("diag",):
                mp = np.full(g.shape, pdiag) if blk == "diag" else 1.0 / (1.0 / pdiag + d / MU * g)
                s = np.sqrt(mp)
                H = np.zeros((A.shape[0], 4, 4), complex)
                H[:, :3, :3] = Huu
                H[:, :3, 3] = hup * s[:, None]
                H[:, 3, :3] = np.conj(H[:, :3, 3])
                H[:, 3, 3] = app * mp
                th = np.linalg.eigvalsh(H)
                nn = 0
                if d == 0.0:
                    th, nn = _drop_nulls(th, bn, bmax)
                out.setdefault((d, blk), Acc()).add(th, nn)
    return {key: acc.stats(n) for key, acc in out.items()}


def macro_pressure_matrix(k1, k2, k3):
    """G_macro over the 8 aliases k + pi s (s in {0,1}^3, alias index 4 s1 + 2 s2 + s3): (..., 8, 8).
    Per axis the macro jump operator is I - S_a, S_a the pair swap inside a macro-voxel, whose
    symbol couples k and k + pi: [[cos k, -i sin k], [i sin k, -cos k]] (eigenvalues +-1)."""
    I2 = np.eye(2)
    ks = np.broadcast_arrays(np.asarray(k1, float), np.asarray(k2, float), np.asarray(k3, float))
    shp = ks[0].shape
    G = np.zeros(shp + (8, 8), complex)
    for a in range(3):
        c, s = np.cos(ks[a]), np.sin(ks[a])
        Sa = np.zeros(shp + (2, 2), complex)
        Sa[..., 0, 0], Sa[..., 0, 1], Sa[..., 1, 0], Sa[..., 1, 1] = c, -1j * s, 1j * s, -c
        Ga = I2 - Sa
        # kron over the three alias bits (axis 0 the slowest), Ga on bit a
        left = np.eye(2 ** a)
        right = np.eye(2 ** (2 - a))
        G += np.einsum("ij,...kl,mn->...ikmjln", left, Ga, right).reshape(shp + (8, 8))
    return G


def macro_spectra(S, S0, n, deltas, pdiag):
    """theta of the homogeneous pencil with the macro-voxel jump term: per reduced wave vector k
    (k_a in [0, pi), n even) a 32 x 32 pencil over the aliases k + pi s; pressure blocks 'diag'
    (pdiag) and 'local' ((1/pdiag I + (delta/mu) G_macro)^-1, the exact 8 x 8 block inverse)."""
    assert n % 2 == 0
    k = es._wavenumbers(n)
    kr = k[: n // 2]  # 0 .. pi - 2 pi/n
    al = [(s1, s2, s3) for s1 in (0, 1) for s2 in (0, 1) for s3 in (0, 1)]
    out = {}
    for a in range(n // 2):
        k2, k3 = np.meshgrid(kr, kr, indexing="ij")
        k2, k3 = k2.ravel(), k3.ravel()
        k1 = np.full(k2.shape, kr[a])
        nf = k2.size
        Huu = np.zeros((nf, 24, 24), complex)
        hup = np.zeros((nf, 24, 8), complex)
        app = np.zeros((nf, 8))
        zero = np.zeros(nf, bool)
        for j, (s1, s2, s3) in enumerate(al):
            A = es.symbol(S, k1 + np.pi * s1, k2 + np.pi * s2, k3 + np.pi * s3)
            A0 = es.symbol(S0, k1 + np.pi * s1, k2 + np.pi * s2, k3 + np.pi * s3)
            A = 0.5 * (A + np.conj(np.swapaxes(A, -1, -2)))
            if j == 0 and a == 0:
                zero = (k2 == 0) & (k3 == 0)
                A0 = A0.copy()
                A0[zero, :3, :3] = np.eye(3)  # k = 0: no displacement unknown; a dummy, removed below
                A = A.copy()
                A[zero, :3, :3] = np.eye(3)
                A[zero, :3, 3] = 0.0
                A[zero, 3, :3] = 0.0
            Li = np.linalg.inv(np.linalg.cholesky(A0[:, :3, :3]))
            Huu[:, 3 * j:3 * j + 3, 3 * j:3 * j + 3] = Li @ A[:, :3, :3] @ np.conj(np.swapaxes(Li, 1, 2))
            hup[:, 3 * j:3 * j + 3, j] = np.einsum("fij,fj->fi", Li, A[:, :3, 3])
            app[:, j] = A[:, 3, 3].real
        Gm = macro_pressure_matrix(k1, k2, k3)
        for d in deltas:
            App = np.zeros((nf, 8, 8), complex)
            App[:, np.arange(8), np.arange(8)] = app
            App -= d / MU * Gm
            for blk in ("diag", "local") if d > 0 else ("diag",):
                if blk == "diag":
                    Ms = np.broadcast_to(np.sqrt(pdiag) * np.eye(8), (nf, 8, 8))
                else:
                    Minv = np.eye(8) / pdiag + d / MU * Gm
                    w, V = np.linalg.eigh(Minv)
                    Ms = V @ (np.conj(np.swapaxes(V, 1, 2)) / np.sqrt(w)[:, :, None])  # Minv^-1/2
                H = np.zeros((nf, 32, 32), complex)
                H[:, :24, :24] = Huu
                H[:, :24, 24:] = hup @ Ms
                H[:, 24:, :24] = np.conj(np.swapaxes(H[:, :24, 24:], 1, 2))
                H[:, 24:, 24:] = np.conj(np.swapaxes(Ms, 1, 2)) @ App @ Ms
                th = np.linalg.eigvalsh(H)
                if a == 0 and zero.any():
                    # the k = 0 alias: drop its three dummy displacement values (1 each) and its
                    # pressure value (the mean pressure: the gauge; 0 at delta = 0)
                    i = np.flatnonzero(zero)[0]
                    t = list(th[i])
                    for _ in range(3):
                        t.pop(int(np.argmin(np.abs(np.array(t) - 1.0))))
                    t.pop(int(np.argmin(np.abs(np.array(t)))))
                    rest = th[~zero].ravel()
                    th = np.concatenate([rest, np.array(t)])
                th = th.ravel()
                nul = np.abs(th) < 1e-9 if d == 0.0 else np.zeros(th.shape, bool)
                out.setdefault((d, blk), Acc()).add(th[~nul], int(nul.sum()))
    return {key: acc.stats(n) for key, acc in out.items()}


def run_symbols(sizes, log=print, save=None, prev=None, macro_max=128):
    """Both terms' spectra per (F33, n), cheapest first; ``save(out)`` after each (the 128^3 macro
    pencils take minutes); rows already in ``prev`` are kept."""
    S0, _ = es.stencil(es.homogeneous_problem(8, 1.0))
    out = prev or {}
    for k in ("global", "macro"):
        out.setdefault(k, {})
    pdiag = _pdiag_of(S0, 8)  # b^H K0^-1 b does not change with h (b ~ 1/h, K0 ~ 1/h^2)
    out["pdiag"] = pdiag
    stencils = {1.0: S0}
    for F33 in SYMBOL_F33:
        if F33 not in stencils:
            stencils[F33], _ = es.stencil(es.homogeneous_problem(8, F33))

    def have(kind, F33, n):
        return any(st["n"] == n for key, rows in out[kind].items() if key.startswith(f"{F33}/") for st in rows)

    jobs = sorted([(n, kind, F33) for n in sizes for kind in ("global", "macro") for F33 in stencils
                   if not (kind == "macro" and n > macro_max)], key=lambda j: (j[0] * (8 if j[1] == "macro" else 1), j[2]))
    for n, kind, F33 in jobs:
        if have(kind, F33, n):
            continue
        S, Sr = es.rescale(stencils[F33], n / 8), es.rescale(S0, n / 8)
        t0 = time.process_time()
        res = (global_spectra if kind == "global" else macro_spectra)(S, Sr, n, DELTAS, pdiag)
        for key, st in res.items():
            rows = out[kind].setdefault(f"{F33}/{key[0]:g}/{key[1]}", [])
            rows[:] = sorted([r for r in rows if r["n"] != n] + [st], key=lambda r: r["n"])
        log(f"symbols {kind} F33={F33} n={n}: {time.process_time() - t0:.0f} s CPU; "
            + ", ".join(f"{k[0]:g}/{k[1]} {v['min_abs']:.2e}" for k, v in res.items()))
        if save:
            save(out)
    return out


def check_dense(n=4, delta=1e-2, log=print):
    """The symbol spectra against the dense spectrum of M A on the real homogeneous operator
    (eigen_scaling.homogeneous_problem, no filter) with the term added to its pressure rows, for each
    term and pressure block: max difference of the sorted nonzero theta."""
    pb = es.homogeneous_problem(n, 1.0, pressure_filter=False)
    S0, _ = es.stencil(es.homogeneous_problem(8, 1.0))
    Sr = es.rescale(S0, n / 8)
    pdiag = _pdiag_of(S0, 8)
    s = pb.slices
    shape = (n, n, n)
    k = es._wavenumbers(n)
    g = jump_symbol(k[:, None, None], k[None, :, None], k[None, None, :])
    out = {"n": n, "delta": delta}
    E = np.eye(pb.size)
    for macro in (False, True):
        w = face_weights(np.ones(shape, bool), macro=macro)

        def A(v):
            y = pb.apply(v)
            y[s[1]] -= delta / MU * jump_apply(w, v[s[1]].reshape(shape)).ravel()
            return y

        def M(r, blk):
            z = pb.apply_preconditioner(r)
            rp = r[s[1]].reshape(shape)
            if blk == "fft":
                z[s[1]] = np.fft.ifftn(np.fft.fftn(rp) / (1.0 / pdiag + delta / MU * g)).real.ravel()
            elif blk == "local":
                Gd = np.array([jump_apply(w, e.reshape(shape)).ravel() for e in np.eye(pb.nv)]).T
                z[s[1]] = np.linalg.solve(np.eye(pb.nv) / pdiag + delta / MU * Gd, rp.ravel())
            if blk != "diag":
                z[s[1]] -= z[s[1]].mean()  # the gauge, as the solver's block
            return z
        Ad = np.array([A(E[:, j]) for j in range(pb.size)]).T
        res = (macro_spectra if macro else global_spectra)(es.rescale(S0, n / 8), Sr, n, (delta,), pdiag)
        for blk in ("diag", "local" if macro else "fft"):
            Md = np.array([M(E[:, j], blk) for j in range(pb.size)]).T
            th = np.linalg.eigvals(Md @ Ad).real
            th = np.sort(th[np.abs(th) > 1e-8])
            st = res[(delta, blk)]
            neg, pos = th[th < 0], th[th > 0]
            iv = [neg.min(), neg.max(), pos.min(), pos.max()]
            key = f"{'macro' if macro else 'global'}/{blk}"
            out[key] = {"modes_dense": int(th.size), "modes_symbol": st["modes"],
                        "max_interval_diff": float(np.max(np.abs(np.array(iv) - np.array(st["intervals"])))),
                        "min_abs_diff": float(abs(np.abs(th).min() - st["min_abs"]))}
            log(f"check {key}: {out[key]}")
    return out


# ------------------------------------------------------------------ part 2: real systems (rigid bodies)

def stabilised_rigid(pb, delta, macro=False):
    """(A_stab, M variants) on the rigid-body space of a CellProblem (``pb.bodies`` set at the state):
    A_stab xi = Z^T A Z xi + the jump term on the kept pressures (faces between two kept voxels,
    i.e. matrix voxels: keep_p excludes the voxels inside a body). Preconditioners: 'diag' the
    solver's metric B0 (diagonal pressure block, pressure filter on the kept pressures), 'fft'/'local'
    B0 with its pressure block replaced by the stabilised one and no filter (the plane checkerboards
    are no null modes of the stabilised rows)."""
    bd = pb.bodies
    sl = bd.sl[2]
    shape = pb.grid.shape
    keep = np.zeros(pb.nv, bool)
    keep[bd.keep_p] = True
    w = face_weights(keep.reshape(shape), macro=macro)
    pfull = np.zeros(pb.nv)
    pm = float(np.median(pb.precond.pdiag[bd.keep_p]))
    c = delta / MU

    def A(xi):
        y = bd.apply(xi)
        if delta:
            pfull[...] = 0.0
            pfull[bd.keep_p] = xi[sl]
            y[sl] -= c * jump_apply(w, pfull.reshape(shape)).ravel()[bd.keep_p]
        return y

    k = [es._wavenumbers(m) for m in shape]
    g = jump_symbol(k[0][:, None, None], k[1][None, :, None], k[2][None, None, :])
    mfft = 1.0 / (1.0 / pm + c * g)
    wm = w  # the block inverse of the term A carries (restricted to the kept voxels)

    def local_block(r):
        """(1/pm I + c G_macro)^-1 r by conjugate gradients on the 8 x 8 blocks (SPD, few steps);
        the blocks are independent, so a global CG with this operator converges in <= 8 steps."""
        op = lambda v: v / pm + c * jump_apply(wm, v)
        x = pm * r
        res = r - op(x)
        pdir = res.copy()
        rr = float(res.ravel() @ res.ravel())
        for _ in range(16):
            if rr <= 1e-30 * float(r.ravel() @ r.ravel()):
                break
            q = op(pdir)
            al = rr / float(pdir.ravel() @ q.ravel())
            x += al * pdir
            res -= al * q
            rn = float(res.ravel() @ res.ravel())
            pdir = res + (rn / rr) * pdir
            rr = rn
        return x

    filt = bd.pfilter

    def M_new(r, kind):
        bd.pfilter = None
        try:
            z = bd.metric(r)
        finally:
            bd.pfilter = filt
        pfull[...] = 0.0
        pfull[bd.keep_p] = r[sl]
        if kind == "fft":
            zp = np.fft.ifftn(np.fft.fftn(pfull.reshape(shape)) * mfft).real
        else:
            zp = local_block(pfull.reshape(shape))
        zk = zp.ravel()[bd.keep_p]
        if pb.gauge:
            zk = zk - zk.mean()
        z[sl] = zk
        return z

    Ms = {"diag": bd.metric}
    if delta:
        Ms["local" if macro else "fft"] = lambda r: M_new(r, "local" if macro else "fft")
        Ms["diag_nofilter"] = lambda r: M_new_diag(r)

    def M_new_diag(r):
        bd.pfilter = None
        try:
            return bd.metric(r)
        finally:
            bd.pfilter = filt
    return A, Ms


def _rigid_problem(n, contrast, state):
    """rigid_coarse's SC 20 % cell with the particles as exact rigid bodies, at ``state``."""
    from bench.studies import rigid_coarse as rc
    pb, given = rc._build("sc", n, contrast)
    if not pb.use_rigid_bodies(True):
        raise RuntimeError(pb.rigid_reason)
    if state is not None:
        u, p, Fbar = state[:3]
        pb.u[...] = u
        pb.p[...] = p
        pb.Fbar = np.array(Fbar)
    R, _ = pb.newton_residual(pb.u, pb.p, pb.Fbar)
    return pb, R


def rigid_rhs(pb, R, jump):
    """The reduced right-hand side of the next Newton step with a prescribed jump (newton_solve's)."""
    bd = pb.bodies
    xj = np.zeros(pb.size)
    bd.add_affine(jump, xj)
    b = -R - bd.ZT(pb.apply(xj, dFbar_given=jump))
    return b, xj


def minres_to_targets(A, b, M, N, targets, maxiter, every=5):
    """Preconditioned MINRES (Paige-Saunders recursion, M SPD) that stops at nothing but ``maxiter`` or
    the last target: every ``every`` iterations the true residual's norm in the Newton metric N,
    ||b - A x||_N, is compared with the absolute ``targets`` (ascending strictness); returns the
    iteration count at which each was first met (None: not within maxiter). One measure for every
    preconditioner, whatever norm its own recursion minimises."""
    x = np.zeros_like(b)
    r1 = b.copy()
    y = M(b)
    beta = math.sqrt(max(float(b @ y), 0.0))
    oldb, dbar, epsln, phibar, cs, sn = 0.0, 0.0, 0.0, beta, -1.0, 0.0
    w = np.zeros_like(b)
    w2 = np.zeros_like(b)
    r2 = r1.copy()
    met = [None] * len(targets)
    for it in range(1, maxiter + 1):
        v = y / beta
        y = A(v)
        if it >= 2:
            y = y - (beta / oldb) * r1
        alfa = float(v @ y)
        y = y - (alfa / beta) * r2
        r1, r2 = r2, y
        y = M(r2)
        oldb, beta = beta, math.sqrt(max(float(r2 @ y), 0.0))
        oldeps = epsln
        dlt = cs * dbar + sn * alfa
        gbar = sn * dbar - cs * alfa
        epsln, dbar = sn * beta, -cs * beta
        gam = max(math.hypot(gbar, beta), 1e-300)
        cs, sn = gbar / gam, beta / gam
        phi, phibar = cs * phibar, sn * phibar
        w1, w2 = w2, w
        w = (v - oldeps * w1 - dlt * w2) / gam
        x += phi * w
        if it % every == 0 or it == maxiter or beta == 0.0:
            r = b - A(x)
            nr = math.sqrt(max(float(r @ N(r)), 0.0))
            for i, t in enumerate(targets):
                if met[i] is None and nr <= t:
                    met[i] = it
            if met[-1] is not None or beta == 0.0:
                break
    return met, x


def count_case(n, contrast, which, deltas, maxiter=3000, log=print, blocks=None):
    """MINRES counts of one Newton system on the rigid space per (delta, weights, preconditioner)."""
    from bench.studies import rigid_coarse as rc
    from fftmre.solver.krylov import minres
    state = rc.deformed_state("sc", n, contrast, log) if which == "deformed" else None
    pb, R = _rigid_problem(n, contrast, state)
    jump = np.zeros((3, 3))
    jump[2, 2] = rc.JUMP
    first, tight = rc._targets(pb)
    b, _ = rigid_rhs(pb, R, jump)
    N = pb.bodies.metric
    nb = math.sqrt(max(float(b @ N(b)), 0.0))
    row = {"n": n, "contrast": contrast, "which": which, "targets": [first, tight], "runs": {}}
    for macro in (False, True):
        for d in deltas:
            if macro and (d == 0 or n % 2):
                continue
            A, Ms = stabilised_rigid(pb, d, macro)
            for name, M in Ms.items():
                key = f"{'macro' if macro else 'global'}/{d:g}/{name}"
                if blocks and d > 0 and name not in blocks:
                    continue
                t0 = time.process_time()
                met, _ = minres_to_targets(A, b, M, N, [first, tight], maxiter)
                cpu = time.process_time() - t0
                r = {tag: {"iterations": maxiter if m is None else m, "converged": m is not None, "cpu": cpu}
                     for tag, m in zip(("first", "tight"), met)}
                if name == "diag" and d == 0:  # the solver's own call (fftmre.solver.krylov.minres, M = N)
                    _, info = minres(A, b, M, rtol=min(first / nb, 0.5), maxiter=maxiter)
                    r["solver_first"] = int(info.iterations)
                row["runs"][key] = r
                log(f"counts {n}^3 {which} {key}: {r['first']['iterations']} / {r['tight']['iterations']}"
                    f"{'' if r['tight']['converged'] else ' (tight not conv.)'} ({r['tight']['cpu']:.0f} s)")
    return row


def lanczos_case(n, contrast, which, variants, steps=300, log=print):
    """The smallest harmonic Ritz values of the (stabilised) rigid-space operator by eigen_scaling's
    Lanczos process (M-inner product, full reorthogonalization, started from the Newton right-hand
    side b, so the values MINRES meets on it), and the pressure share of their vectors' M-norm."""
    from bench.studies import rigid_coarse as rc
    state = rc.deformed_state("sc", n, contrast, log) if which == "deformed" else None
    pb, R = _rigid_problem(n, contrast, state)
    jump = np.zeros((3, 3))
    jump[2, 2] = rc.JUMP
    b, _ = rigid_rhs(pb, R, jump)
    sl = pb.bodies.sl
    out = {"n": n, "which": which, "steps": steps, "runs": {}}
    for d, macro, blk in variants:
        A, Ms = stabilised_rigid(pb, d, macro)
        M = Ms[blk]
        t0 = time.process_time()
        al, be, V, Z = es.lanczos(A, M, b, steps)
        th, Y, res = es.ritz_pairs(al, be, harmonic=True)
        small = []
        for i in np.argsort(np.abs(th)):
            if res[i] > 0.1 * abs(th[i]):
                continue  # not converged
            y = Y[:, i]
            x, z = y @ V[:y.size], y @ Z[:y.size]
            tot = float(x @ z)
            small.append({"theta": float(th[i]), "residual": float(res[i]),
                          "p_share": float(x[sl[2]] @ z[sl[2]]) / tot if tot > 0 else math.nan})
            if len(small) >= 6:
                break
        key = f"{'macro' if macro else 'global'}/{d:g}/{blk}"
        out["runs"][key] = {"smallest": small, "max_abs": float(np.abs(th).max()), "cpu": time.process_time() - t0}
        log(f"lanczos {n}^3 {which} {key}: " + ", ".join(f"{m['theta']:.3e} (p {m['p_share']:.2f})" for m in small))
    return out


# ------------------------------------------------------------------ part 3: accuracy (linear step)

def linear_modulus(n, contrast, deltas, macro=False, strain=0.002, rtol=1e-10, maxiter=6000, log=print):
    """P33 / E33 of one Newton step from rest (0.2 % uniaxial compression, lateral faces stress free):
    the linear answer, per delta (global jump term on the faces between two matrix voxels). Rigid
    bodies where fftmre uses them (contrast >= 1e6), else the full system (no filter: the
    stabilised rows have no null pressure modes, and without the term the plane checkerboards are
    consistent null modes that do not change the stress)."""
    from bench.studies import rigid_coarse as rc
    from fftmre.solver.krylov import minres
    pb, given = rc._build("sc", n, contrast)
    rigid = contrast >= 1e6 and pb.use_rigid_bodies(True)
    jump = np.zeros((3, 3))
    jump[2, 2] = -strain
    clusters = pb.rigid.clusters if pb.rigid is not None else []
    out = {"n": n, "contrast": contrast, "rigid": bool(rigid), "macro": macro, "E": {}, "iterations": {}}
    if rigid:
        R, _ = pb.newton_residual(pb.u, pb.p, pb.Fbar)
        b, xj = rigid_rhs(pb, R, jump)
        R_full, _ = pb.evaluate(pb.u, pb.p, pb.Fbar)
    else:
        pb.pfilter = None
        R_full, _ = pb.evaluate(pb.u, pb.p, pb.Fbar)
        b = -R_full - pb.apply(np.zeros(pb.size), dFbar_given=jump)
        mod = np.asarray(pb.model.ref_modulus).reshape(pb.nv)
        mask = mod <= mod.min() * (1 + 1e-12)  # the matrix voxels
        w = face_weights(mask.reshape(pb.grid.shape), macro=macro)
    s = pb.slices
    for d in deltas:
        t0 = time.process_time()
        if rigid:
            A, Ms = stabilised_rigid(pb, d, macro)
            M = Ms.get("local" if macro else "fft", Ms["diag"])
            x, info = minres(A, b, M, rtol=rtol, maxiter=maxiter)
            xf = pb.bodies.expand(x, xj)
        else:
            def A(v, d=d):
                y = pb.apply(v)
                if d:
                    y[s[1]] -= d / MU * jump_apply(w, v[s[1]].reshape(pb.grid.shape)).ravel()
                return y
            x, info = minres(A, b, pb.apply_preconditioner, rtol=rtol, maxiter=maxiter)
            xf = x
        _, dP33 = rc._response(pb, R_full, xf, jump, clusters)
        E = dP33 / (-strain)
        out["E"][f"{d:g}"] = E
        out["iterations"][f"{d:g}"] = [int(info.iterations), bool(info.converged)]
        log(f"accuracy {n}^3 {contrast:g} {'macro' if macro else 'global'} delta={d:g}: E = {E:.6f} "
            f"({info.iterations} it, {'ok' if info.converged else 'NOT conv.'}, {time.process_time() - t0:.0f} s)")
    return out


def richardson(ns, Es):
    """Grid-converged estimate from the unstabilised moduli: least squares E = E_inf + c n^-q over the
    given grids, q fitted (and q = 1, the voxelised interface's order, beside it)."""
    ns, Es = np.asarray(ns, float), np.asarray(Es, float)
    best = None
    for q in np.linspace(0.5, 3.0, 251):
        X = np.stack([np.ones_like(ns), ns ** -q], axis=1)
        coef, res, *_ = np.linalg.lstsq(X, Es, rcond=None)
        r = float(np.sum((X @ coef - Es) ** 2))
        if best is None or r < best[0]:
            best = (r, float(q), float(coef[0]))
    X = np.stack([np.ones_like(ns), 1.0 / ns], axis=1)
    c1 = np.linalg.lstsq(X, Es, rcond=None)[0]
    return {"E_inf": best[2], "q": best[1], "E_inf_q1": float(c1[0])}


# ------------------------------------------------------------------ report

def write_report(data):
    L = ["# Jump-stabilised Q1-P0 pressures: MINRES counts versus grid, and the accuracy cost", "",
         "Generated by `python -m bench.studies.pressure_stabilisation` (bench/studies/pressure_stabilisation.py) "
         "from bench/results/pressure_stabilisation.json (one thread). The term and the preconditioner blocks are "
         "defined in the module docstring; delta is in units of h^2 / mu (mu the matrix modulus).", ""]
    concl = data.get("conclusion") or CONCLUSION
    if concl:
        L += ["## Conclusion", ""] + concl + [""]
    sym = data.get("symbols")
    if sym:
        L += ["## 1. Homogeneous symbols", "",
              "Command: `python -m bench.studies.pressure_stabilisation --parts symbols`. theta: eigenvalues of "
              "M^1/2 A M^1/2 over all wave vectors (k = 0 out); 'null' = exact null modes of the divergence symbol "
              "(plane checkerboards, delta = 0 only). bound: two-interval MINRES bound for 1e-6.", ""]
        chk = data.get("check")
        if chk:
            L += [f"Check (`--parts check`): the dense spectrum of M A of the real homogeneous operator with the term "
                  f"added to its pressure rows, {chk['n']}^3, delta = {chk['delta']:g}, against the symbols: "
                  + "; ".join(f"{k}: {v['modes_dense']} / {v['modes_symbol']} modes, intervals within "
                              f"{v['max_interval_diff']:.1e}" for k, v in chk.items() if isinstance(v, dict))
                  + ". (By hand on 8^3, delta = 1e-2 and 1, diag block: the same intervals to 1e-13.)", ""]
        for kind, title in (("global", "global jump term (every matrix-matrix face)"),
                            ("macro", "Kechkar-Silvester macro-voxel term (faces inside 2x2x2 blocks)")):
            rows = sym.get(kind, {})
            if not rows:
                continue
            L += [f"### 1{'a' if kind == 'global' else 'b'}. {title}", "",
                  "Per cell: min abs(theta) / modes below 1e-2 / MINRES bound; then the negative (pressure) interval "
                  "and the positive one at the largest n.", ""]
            for F33 in sorted({k.split("/")[0] for k in rows}, key=lambda v: -float(v)):
                keys = sorted([k for k in rows if k.split("/")[0] == F33],
                              key=lambda k: (float(k.split("/")[1]), k.split("/")[2]))
                ns = sorted({st["n"] for k in keys for st in rows[k]})
                L += [f"F33 = {F33}:", "", "| delta | p block | " + " | ".join(f"n = {n}" for n in ns)
                      + " | intervals (largest n) |", "|---|---|" + "---|" * (len(ns) + 1)]
                for k in keys:
                    by = {st["n"]: st for st in rows[k]}
                    cells = [f"{by[n]['min_abs']:.2e} / {by[n]['below_1e-2']} / {by[n]['minres_bound_1e-6']}"
                             if n in by else "-" for n in ns]
                    iv = by[max(by)]["intervals"]
                    L.append(f"| {k.split('/')[1]} | {k.split('/')[2]} | " + " | ".join(cells)
                             + f" | [{iv[0]:.3g}, {iv[1]:.3g}] u [{iv[2]:.3g}, {iv[3]:.3g}] |")
                L.append("")
            L.append("")
    cnt = data.get("counts")
    if cnt:
        L += ["## 2. MINRES on the real systems (SC 20 %, contrast 7.94e7, rigid bodies)", "",
              "Command: `python -m bench.studies.pressure_stabilisation --parts counts --grids 12,16,24,32 --deltas "
              "0,1e-3,1e-2,1e-1` (the 32^3 row at F33 = 0.9: `--grids 32 --which deformed --deltas 0,1e-3,1e-2 "
              "--blocks fft,local`). The first "
              "Newton system of a 2 % compression from rest and from the converged F33 = 0.9 state (the same "
              "right-hand side b for every variant: the operator changes, not the load), MINRES (minres_to_targets: "
              "the Paige-Saunders recursion, true residual checked every 5 iterations in the Newton metric B0) to "
              "the solver's first-step target / to 1e-7 (absolute, rigid_coarse._targets); counts are multiples of 5. "
              "For global/0/diag (the solver's own set-up) fftmre.solver.krylov.minres to the first target gives "
              "solver_first in the JSON. "
              "'diag': the solver's metric B0 (diagonal pressure block + pressure filter), 'diag_nofilter' the same "
              "without the filter, 'fft' / 'local' the stabilised pressure block, no filter.", ""]
        keys = sorted({k for r in cnt.values() for k in r["runs"]},
                      key=lambda s: (s.split('/')[0] != 'global', float(s.split('/')[1]), s.split('/')[2]))
        for which in ("rest", "deformed"):
            rows = sorted([r for r in cnt.values() if r["which"] == which], key=lambda r: r["n"])
            if not rows:
                continue
            L += [f"### 2{'a' if which == 'rest' else 'b'}. {'at rest' if which == 'rest' else 'at F33 = 0.9'} "
                  "(iterations: solver target / 1e-7)", "",
                  "| term / delta / M | " + " | ".join(f"{r['n']}^3" for r in rows) + " | ratio 32/16 (or last/16) |",
                  "|---|" + "---|" * (len(rows) + 1)]
            for k in keys:
                cells, it16, itl = [], None, None
                for r in rows:
                    q = r["runs"].get(k)
                    if q is None:
                        cells.append("-")
                        continue
                    f, t = q["first"], q["tight"]
                    cells.append(f"{f['iterations']}{'' if f['converged'] else '*'} / {t['iterations']}"
                                 f"{'' if t['converged'] else '*'}")
                    if r["n"] == 16:
                        it16 = t["iterations"]
                    itl = (r["n"], t["iterations"])
                ratio = f"{itl[1] / it16:.2f} ({itl[0]}/16)" if it16 and itl and itl[0] > 16 else "-"
                L.append(f"| {k} | " + " | ".join(cells) + f" | {ratio} |")
            L.append("")
        L += ["'*': not converged within the cap.", ""]
    lz = data.get("lanczos")
    if lz:
        L += ["### 2c. The smallest eigenvalues MINRES meets (Lanczos from b)", "",
              "Command: `python -m bench.studies.pressure_stabilisation --parts lanczos --grids 16,24`. 300 steps of "
              "eigen_scaling.lanczos started from the right-hand side of 2a/2b; the smallest converged harmonic "
              "Ritz values (residual <= 0.1 abs(theta)) with the pressure share of their vectors' M-norm; max abs(theta): "
              "the largest harmonic Ritz value, converged or not (no projection of M's null space here: the 1e4 "
              "values at rest are round-off, not eigenvalues). The 32^3 row: `lanczos_case(32, 7.94e7, 'deformed', "
              "[(1e-2, False, 'fft')])`.", "",
              "| grid | state | term / delta / M | smallest theta (pressure share) | max abs(theta) |", "|---|---|---|---|---|"]
        for key, r in sorted(lz.items(), key=lambda kv: (kv[1]["which"], kv[1]["n"])):
            for k, q in r["runs"].items():
                L.append(f"| {r['n']}^3 | {r['which']} | {k} | " + ", ".join(
                    f"{m['theta']:.3f} ({m['p_share']:.2f})" for m in q["smallest"][:5]) + f" | {q['max_abs']:.3g} |")
        L.append("")
    acc = data.get("accuracy")
    if acc:
        L += ["## 3. Accuracy: effective modulus of the linear step", "",
              "Command: `python -m bench.studies.pressure_stabilisation --parts accuracy --grids 8,12,16,24,32`. "
              "E = P33 / E33 of one Newton step of 0.2 % uniaxial compression from rest (lateral faces stress free; "
              "3 mu_eff), MINRES to 1e-10 relative; E_inf: Richardson extrapolation of the unstabilised values "
              "(least squares E_inf + c n^-q over n >= 12, q fitted; q = 1 beside it; the voxelised sphere's volume fraction changes with n, so E(n) is not monotone and E_inf is rough). shift: E(delta) / E(0) - 1 on the same grid, the accuracy cost of the term itself.", ""]
        for c, macro in sorted({(r["contrast"], bool(r.get("macro"))) for r in acc.values()}):
            rows = sorted([r for r in acc.values() if r["contrast"] == c and bool(r.get("macro")) == macro],
                          key=lambda r: r["n"])
            if not rows:
                continue
            ds = sorted({d for r in rows for d in r["E"]}, key=float)
            ex = data.get("extrapolation", {}).get(f"{c:g}")
            L += [f"### contrast {c:g}, {'macro-voxel' if macro else 'global'} term"
                  + (" (rigid bodies)" if rows[0]["rigid"] else " (full system)"), ""]
            if ex:
                L += [f"E_inf = {ex['E_inf']:.5f} (q = {ex['q']:.2f}); with q = 1: {ex['E_inf_q1']:.5f}", ""]
            base = {r["n"]: r["E"].get("0") for r in acc.values() if r["contrast"] == c and not r.get("macro")}
            L += ["| n | E (delta=0) | err vs E_inf | " + " | ".join(f"E (delta={d})" for d in ds if d != "0") + " | "
                  + " | ".join(f"shift (delta={d})" for d in ds if d != "0") + " |",
                  "|---|---|---|" + "---|" * (2 * len([d for d in ds if d != "0"]))]
            for r in rows:
                e0 = base.get(r["n"])
                E = [r["E"].get(d) for d in ds if d != "0"]
                sh = [(e / e0 - 1.0) if (e0 and e is not None) else None for e in E]
                err0 = f"{e0 / ex['E_inf'] - 1.0:+.2e}" if (ex and e0) else "-"
                L.append(f"| {r['n']} | {'-' if e0 is None else f'{e0:.5f}'} | {err0} | "
                         + " | ".join("-" if e is None else f"{e:.5f}" for e in E) + " | "
                         + " | ".join("-" if e is None else f"{e:+.2e}" for e in sh) + " |")
            L.append("")
    write_markdown(L, REPORT, data.get("_meta"))


# ------------------------------------------------------------------ driver

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default="symbols", help=f"comma list of {', '.join(PARTS)}")
    ap.add_argument("--grids", default="", help="grids of the part (comma list)")
    ap.add_argument("--deltas", default="", help="deltas of counts/accuracy (comma list)")
    ap.add_argument("--contrasts", default="1e2,7.94e7", help="accuracy: contrasts")
    ap.add_argument("--which", default="rest,deformed", help="counts: rest, deformed")
    ap.add_argument("--maxiter", type=int, default=3000)
    ap.add_argument("--blocks", default="", help="counts: only these preconditioners for delta > 0 (diag, fft, local, "
                    "diag_nofilter)")
    ap.add_argument("--macro-max", type=int, default=128, help="symbols: largest grid of the macro pencils")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    parts = [p for p in a.parts.split(",") if p]
    if any(p not in PARTS for p in parts):
        ap.error(f"parts: {', '.join(PARTS)}")
    grids = [int(g) for g in a.grids.split(",") if g]
    deltas = [float(d) for d in a.deltas.split(",") if d]
    data = load_json(RESULTS)

    def save(key, value, merge=True):
        fresh = load_json(RESULTS)
        if merge and isinstance(value, dict) and isinstance(fresh.get(key), dict):
            fresh[key].update(value)
        else:
            fresh[key] = value
        store_results(fresh, RESULTS)
        data.clear()
        data.update(fresh)
        write_report(data)

    def log(msg):
        print(msg, flush=True)

    if not a.report_only:
        if "symbols" in parts:
            run_symbols(grids or SYMBOL_N, log, save=lambda out: save("symbols", out, merge=False),
                        prev=data.get("symbols"), macro_max=a.macro_max)
        if "check" in parts:
            save("check", check_dense(grids[0] if grids else 4, log=log), merge=False)
        if "counts" in parts:
            for which in a.which.split(","):
                for n in grids or (12, 16, 24):
                    r = count_case(n, 7.94e7, which, deltas or [0.0, 1e-3, 1e-2], a.maxiter, log,
                                   blocks=[b for b in a.blocks.split(",") if b])
                    save("counts", {f"{n}/{which}": r})
        if "lanczos" in parts:
            for which in a.which.split(","):
                for n in grids or (16, 24):
                    r = lanczos_case(n, 7.94e7, which, [(0.0, False, "diag"), (1e-2, False, "fft"),
                                                        (1e-2, True, "local")], log=log)
                    save("lanczos", {f"{n}/{which}": r})
        if "accuracy" in parts:
            for c in [float(x) for x in a.contrasts.split(",")]:
                for n in grids or (8, 12, 16, 24):
                    for macro in (False, True):
                        ds = deltas or list(DELTAS[:4])
                        r = linear_modulus(n, c, [d for d in ds if d > 0] if macro else ds, macro=macro, log=log)
                        save("accuracy", {f"{n}/{c:g}" + ("/macro" if macro else ""): r})
            ex = {}
            for c in {r["contrast"] for r in data.get("accuracy", {}).values()}:
                pts = sorted((r["n"], r["E"]["0"]) for r in data["accuracy"].values()
                             if r["contrast"] == c and "0" in r["E"] and r["n"] >= 12)
                if len(pts) >= 3:
                    ex[f"{c:g}"] = richardson(*zip(*pts))
            save("extrapolation", ex)
    write_report(data)
    print(f"wrote {REPORT}")


if __name__ == "__main__":
    sys.exit(main())
