"""Which effect makes the Newton solves slow: the smallest eigenvalues of the preconditioned Newton
operator versus grid and contrast (issue #21).

    python -m bench.studies.eigen_scaling --quick          # every part at small sizes
    python -m bench.studies.eigen_scaling                  # the full sizes
    python -m bench.studies.eigen_scaling --parts symbols,dense --quick
    python -m bench.studies.eigen_scaling --report-only

theta: the eigenvalues of M^1/2 A M^1/2, A the Newton operator of the mixed Q1 / per-voxel pressure
(Q1-P0) system, M the block-diagonal preconditioner (FFT inverse of the isotropic reference medium,
diagonal pressure block 1/(gamma + 4/3 mu) per voxel), optionally with the spurious-pressure filter
and the particle split - what preconditioned MINRES's iteration count depends on.

Parts (each merges its records into bench/results/eigen_scaling.json; the report is rewritten from it):

symbols   homogeneous incompressible matrix, exact by symbols: A and M are translation invariant, so
          theta is the union over the wave vectors k of the eigenvalues of a 4 x 4 pencil (3
          displacements, 1 pressure). The 27-point stencils are read off the real operator (one
          application per unknown on an 8^3 cell) and checked against it on a 12^3 cell; at F = I and
          at homogeneous isochoric uniaxial compression (lateral faces stress free). n = 8 .. 128.
homog     MINRES iterations of the real solver on a homogeneous cell (b = A x, x random), against
          the grid, with the two-interval MINRES bound of the symbol spectrum beside them.
counts    MINRES iterations of the first Newton step of SC 20 % at rest (0.2 % and 2 % uniaxial
          compression in one increment), as fftmre.solve runs it (tolerance, split passes), per
          contrast, grid and preconditioner variant.
increment every Newton step of such an increment (contrast 1e2 at 0.2 %, 8e7 at 2 %), and where the
          constraint residual lives after the first step.
dense     SC 20 % at rest, the full spectrum (dense, column by column; 8^3 and 12^3): counts near
          zero and in the high cluster, to calibrate the Lanczos estimates.
lanczos   SC 20 % at rest, the smallest |theta| at 12^3 .. 32^3 by the Lanczos process of
          preconditioned MINRES (M-inner product, full reorthogonalization, random start), Ritz and
          harmonic Ritz values with their residuals, and where the eigenvectors live.
deformed  SC 20 % solved to F33 = 0.9 and 0.8: the next step's MINRES count, Lanczos (and dense on
          8^3) spectra, plain block and split.

Each run of a part stays under ~5 minutes on one thread (2-core machine); the quick mode holds the
sizes of the report's quick tables.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
import warnings

import numpy as np

from bench.core import build_problem, load_json, materials_for, store_results, write_markdown

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "eigen_scaling.json")
REPORT = os.path.join(HERE, "EIGEN_SCALING.md")
UNIAXIAL_GIVEN = np.array([[False, False, False], [True, False, False], [True, True, True]])
PARTS = ("symbols", "homog", "counts", "increment", "second", "dense", "lanczos", "deformed")

_B, _S = "block+filter", "split+filter"
# (grid, contrast, variant) of the dense and Lanczos runs and (grid, contrast, F33) of the compressed
# states: the plain block at 8e7 is left to the dense spectra (its stiff cluster holds Lanczos for more
# steps than fit in memory), the split only exists above 1e4
SIZES = {
    "quick": dict(symbols=[8, 12, 16, 24, 32, 48, 64], homog=[16, 24, 32], counts=[16, 24],
                  counts_contrasts=[1.0, 1e1, 1e2, 1e4, 8e7], counts_48=False,
                  dense=[(8, 1e2, _B), (8, 8e7, _B), (8, 8e7, _S)],
                  lanczos=[(12, 1e2, _B), (16, 1e2, _B), (12, 8e7, _S), (16, 8e7, _S)],
                  lanczos_steps={12: 1500, 16: 1500, 24: 1000, 32: 600},
                  deformed=[(n, c, f) for f in (0.9, 0.8) for n in (8, 12) for c in (1e2, 8e7)]
                  + [(16, 1e2, 0.9), (16, 1e2, 0.8), (16, 8e7, 0.8), (24, 1e2, 0.8)],
                  deformed_dense=[8], increment=[16, 24], second=[16, 24]),
    "full": dict(symbols=[8, 12, 16, 24, 32, 48, 64, 96, 128], homog=[16, 32, 48], counts=[16, 24, 32],
                 counts_contrasts=[1.0, 1e1, 1e2, 1e4, 8e7], counts_48=True,
                 dense=[(12, 8e7, _B)],
                 lanczos=[(12, 1e2, _B), (16, 1e2, _B), (24, 1e2, _B), (32, 1e2, _B), (12, 8e7, _S),
                          (16, 8e7, _S), (24, 8e7, _S), (32, 8e7, _S), (12, 8e7, _B)],
                 lanczos_steps={12: 1500, 16: 1500, 24: 1000, 32: 1500},
                 deformed=[], deformed_dense=[8], increment=[16, 24, 32, 48], second=[16, 24, 32]),
}
COUNT_MAXITER = 6000
COMPRESSIONS = (1.0, 0.9, 0.8)  # F33 of the homogeneous states of the symbol part


def _quiet_build(rve, materials, **kw):
    with warnings.catch_warnings():  # voxelised fraction off the request on coarse grids: expected
        warnings.simplefilter("ignore")
        # the study measures plain Q1-P0 (the band the pressure-jump term removes) unless told otherwise
        kw.setdefault("pressure_stabilisation", 0.0)
        problem, _ = build_problem(rve, materials, threads=1, **kw)
    return problem


# ------------------------------------------------------------------ part 1: homogeneous symbols

def homogeneous_problem(n, F33=1.0, pressure_filter=False):
    """A homogeneous incompressible matrix cell (matrix modulus 1 in the solver's units) at the
    homogeneous uniaxial state F = diag(F33^-1/2, F33^-1/2, F33) with stress-free lateral faces
    (the pressure that makes P11 = P22 = 0), every average component prescribed (no macro unknowns)."""
    from fftmre.materials import neohooke as nh
    from fftmre.microstructure.rve import RVE
    problem = _quiet_build(RVE(np.zeros((n, n, n), np.int8)), materials_for(1.0)[:1],
                           pressure_filter=pressure_filter)
    problem.set_control(np.zeros((3, 3), bool), np.zeros((3, 3)))
    F = np.diag([F33 ** -0.5, F33 ** -0.5, F33])
    problem.p[...] = 0.0
    problem.evaluate(problem.u, problem.p, F)
    P0 = problem.disc.mean(problem.P)
    cof = np.empty((1, 3, 3))
    nh.cofactors(F[None], cof)
    # P = P_iso - p cof F: the uniform pressure that cancels the lateral stress
    problem.p[...] = P0[0, 0] / cof[0, 0, 0]
    problem.evaluate(problem.u, problem.p, F)
    problem.Fbar = F
    return problem


def _responses(op, problem):
    """R[i, j, a, b, c]: component i (u1, u2, u3, p) at grid offset (a, b, c) of op applied to a unit
    value of component j at the origin (node 0 for u, voxel 0 for p)."""
    n1, n2, n3 = problem.grid.shape
    nv = problem.nv
    s = problem.slices
    R = np.zeros((4, 4, n1, n2, n3))
    for j in range(4):
        e = np.zeros(problem.size)
        e[s[0].start + j * nv if j < 3 else s[1].start] = 1.0
        y = op(e)
        R[:3, j] = y[s[0]].reshape(3, n1, n2, n3)
        R[3, j] = y[s[1]].reshape(n1, n2, n3)
    return R


def stencil(problem):
    """The 4 x 4 x 3 x 3 x 3 stencil of the Newton operator of a homogeneous cell (offsets -1, 0, 1),
    and how much of the response lies outside it (0 for a nearest-neighbour operator)."""
    R = _responses(problem.apply, problem)
    idx = [-1, 0, 1]
    S = R[:, :, idx][:, :, :, idx][:, :, :, :, idx]
    outside = float(np.abs(R).sum() - np.abs(S).sum()) / float(np.abs(R).sum())
    return S, outside


def rescale(S, factor):
    """The stencil of the same cell on a grid ``factor`` times finer: with the voxel-mean quadrature
    weights the u-u block scales like 1/h^2 and the divergence like 1/h (theta does not change)."""
    T = S.copy()
    T[:3, :3] *= factor ** 2
    T[:3, 3] *= factor
    T[3, :3] *= factor
    return T


def symbol(S, k1, k2, k3):
    """A(k) (..., 4, 4) for wave numbers k1, k2, k3 (radians per voxel, broadcastable), from a stencil:
    A_ij(k) = sum_d S_ij(d) exp(-i k.d)."""
    e1, e2, e3 = (np.exp(-1j * np.asarray(k)[..., None] * np.array([-1.0, 0.0, 1.0])) for k in (k1, k2, k3))
    # (..., 3) each: sum over the 27 offsets as three small contractions
    return np.einsum("ijabc,...a,...b,...c->...ij", S, e1, e2, e3, optimize=True)


def _wavenumbers(n):
    return 2.0 * np.pi * np.fft.fftfreq(n) * 1.0  # radians per voxel, grid order


def symbol_spectrum(S_state, S_ref, n, pdiag=None):
    """theta over all wave vectors of an n^3 grid (k = 0 out: the mean displacement is no unknown and
    the mean pressure is the gauge) for the operator stencil S_state and the preconditioner
    M(k) = diag(K0(k)^-1, pdiag), K0 the reference (the F = I stencil's u-u block). pdiag (the
    diagonal pressure block) defaults to the solver's, 1 / max_k S0(k), S0 = b^H K0^-1 b.

    Returns (stats dict, theta of the modes that are not exact null modes)."""
    k = _wavenumbers(n)
    if pdiag is None:
        smax = 0.0
        for a in range(n):
            A0 = symbol(S_ref, k[a], k[:, None], k[None, :]).reshape(-1, 4, 4)
            K0 = A0[:, :3, :3]
            b = A0[:, 3, :3]
            ok = np.abs(K0).max(axis=(1, 2)) > 1e-12
            S0 = np.einsum("fi,fij,fj->f", b[ok], np.linalg.inv(K0[ok]), np.conj(b[ok])).real
            smax = max(smax, float(S0.max(initial=0.0)))
        pdiag = 1.0 / smax
    thetas, nulls = [], 0
    bmax = 0.0
    for a in range(n):
        A = symbol(S_state, k[a], k[:, None], k[None, :]).reshape(-1, 4, 4)
        A0 = symbol(S_ref, k[a], k[:, None], k[None, :]).reshape(-1, 4, 4)
        if a == 0:
            A, A0 = A[1:], A0[1:]  # k = 0
        A = 0.5 * (A + np.conj(np.swapaxes(A, 1, 2)))
        Minv = np.zeros_like(A0)
        Minv[:, :3, :3] = A0[:, :3, :3]
        Minv[:, 3, 3] = 1.0 / pdiag
        L = np.linalg.cholesky(Minv)
        Li = np.linalg.inv(L)
        H = Li @ A @ np.conj(np.swapaxes(Li, 1, 2))
        th = np.linalg.eigvalsh(0.5 * (H + np.conj(np.swapaxes(H, 1, 2))))
        # exact null pressure modes: the divergence symbol vanishes (B^T p = 0); one theta is 0 there
        bn = np.abs(A[:, 3, :3]).max(axis=1)
        bmax = max(bmax, float(bn.max()))
        thetas.append((th, bn))
    th_all = []
    for th, bn in thetas:
        null = bn <= 1e-10 * bmax
        nulls += int(null.sum())
        keep = np.ones(th.shape, bool)
        if null.any():
            i0 = np.argmin(np.abs(th[null]), axis=1)
            sub = keep[null]
            sub[np.arange(sub.shape[0]), i0] = False
            keep[null] = sub
        th_all.append(th[keep])
    theta = np.concatenate(th_all)
    a = np.abs(theta)
    neg, pos = theta[theta < 0], theta[theta > 0]
    st = {"n": n, "modes": int(theta.size), "exact_null": nulls, "pdiag": pdiag,
          "min_abs": float(a.min()), "max_abs": float(a.max()),
          "below_1e-2": int(np.sum(a < 1e-2)), "below_1e-3": int(np.sum(a < 1e-3)),
          "below_1e-4": int(np.sum(a < 1e-4)), "negative": int(neg.size),
          "intervals": [float(neg.min()) if neg.size else 0.0, float(neg.max()) if neg.size else 0.0,
                        float(pos.min()) if pos.size else 0.0, float(pos.max()) if pos.size else 0.0]}
    st["minres_bound_1e-6"] = minres_bound(st["intervals"], 1e-6)
    return st, theta


def minres_bound(iv, rtol):
    """Iterations after which the two-interval MINRES bound 2 ((sqrt(ad) - sqrt(bc)) / (sqrt(ad) +
    sqrt(bc)))^(k/2) on [-a, -b] u [c, d] falls below rtol (Greenbaum, Iterative Methods, 3.1)."""
    a, b, c, d = -iv[0], -iv[1], iv[2], iv[3]
    if not (a > 0 and b > 0 and c > 0 and d > 0):
        return None
    q = (math.sqrt(a * d) - math.sqrt(b * c)) / (math.sqrt(a * d) + math.sqrt(b * c))
    return int(math.ceil(2.0 * math.log(rtol / 2.0) / math.log(q)))


def check_symbols(n=12, F33=0.8):
    """Max relative difference between the stencil symbol and the FFT of the real operator's response
    on an n^3 cell (F = I and a compressed state), and between the preconditioner's u block
    (apply_u's response) and the inverse of the F = I stencil's K0, and between pdiag and the
    solver's."""
    out = {"n": n}
    for F in (1.0, F33):
        pb = homogeneous_problem(n, F)
        S, outside = stencil(homogeneous_problem(8, F))
        S = rescale(S, n / 8)
        R = _responses(pb.apply, pb)
        A_fft = np.fft.fftn(R, axes=(2, 3, 4))  # sum_m R(m) exp(-i k m)
        k = _wavenumbers(n)
        A_st = np.moveaxis(symbol(S, k[:, None, None], k[None, :, None], k[None, None, :]), (3, 4), (0, 1))
        out[f"operator_F33={F}"] = float(np.abs(A_fft - A_st).max() / np.abs(A_fft).max())
        out[f"outside_stencil_F33={F}"] = outside
    pb = homogeneous_problem(n, 1.0)
    S = rescale(stencil(homogeneous_problem(8, 1.0))[0], n / 8)
    Rm = _responses(pb.apply_preconditioner, pb)
    Mu = np.fft.fftn(Rm[:3, :3], axes=(2, 3, 4)).reshape(3, 3, -1).transpose(2, 0, 1)
    k = _wavenumbers(n)
    K0 = symbol(S, k[:, None, None], k[None, :, None], k[None, None, :]).reshape(-1, 4, 4)[:, :3, :3]
    err = np.abs(Mu[1:] @ K0[1:] - np.eye(3)).max()
    out["preconditioner_u"] = float(err)
    st, _ = symbol_spectrum(S, S, n)
    out["pdiag_rel"] = float(abs(st["pdiag"] - pb.precond.pdiag[0]) / pb.precond.pdiag[0])
    return out


def run_symbols(sizes, log=print):
    S0, _ = stencil(homogeneous_problem(8, 1.0))
    out = {"check": check_symbols(), "states": {}}
    log(f"symbols: check {out['check']}")
    for F33 in COMPRESSIONS:
        S, _ = stencil(homogeneous_problem(8, F33))
        rows = []
        for n in sizes:
            t0 = time.perf_counter()
            st, theta = symbol_spectrum(S, S0, n)
            st["seconds"] = time.perf_counter() - t0
            rows.append(st)
            log(f"symbols F33={F33} n={n}: min|theta| {st['min_abs']:.3e}, <1e-2 {st['below_1e-2']}, "
                f"<1e-3 {st['below_1e-3']}, null {st['exact_null']}, max {st['max_abs']:.3g} "
                f"({st['seconds']:.1f} s)")
        out["states"][str(F33)] = rows
    return out


def run_homog(sizes, log=print, rtol=1e-6, seed=0):
    """MINRES iterations on a homogeneous cell at F = I, b = A x for a random x (a consistent system
    that excites every wave vector), with and without the pressure filter."""
    from fftmre.solver.krylov import minres
    rows = []
    for n in sizes:
        row = {"n": n}
        for filt in (False, "auto"):
            pb = homogeneous_problem(n, 1.0, pressure_filter=filt)
            rng = np.random.default_rng(seed)
            x = rng.standard_normal(pb.size)
            b = pb.apply(x)
            b[pb.slices[1]] -= b[pb.slices[1]].mean()
            t0 = time.perf_counter()
            _, info = minres(pb.apply, b, pb.apply_preconditioner, rtol=rtol, maxiter=COUNT_MAXITER)
            key = "filter" if filt else "block"
            row[key] = info.iterations if info.converged else -info.iterations
            row[key + "_seconds"] = time.perf_counter() - t0
        rows.append(row)
        log(f"homog n={n}: MINRES {row['block']} (block), {row['filter']} (filter)")
    return {"rtol": rtol, "rows": rows}


# ------------------------------------------------------------------ part 2: Newton-step MINRES counts

VARIANTS = {"block": dict(particle_split=False, pressure_filter=False),
            "block+filter": dict(particle_split=False, pressure_filter="auto"),
            "split+filter": dict(particle_split=True, pressure_filter="auto")}
_KRYLOV = re.compile(r"krylov: (\d+) iterations, rtol (\S+), (converged|NOT converged)")


def sc_problem(n, contrast, variant):
    import fftmre
    rve = fftmre.lattice("sc", 0.2, n)
    return _quiet_build(rve, materials_for(contrast), **VARIANTS[variant]), rve


def first_newton_step(n, contrast, strain, variant, maxiter=COUNT_MAXITER, rtol=None):
    """Iterations of the first MINRES solve of an increment from rest to F33 = 1 - strain (lateral
    faces stress free), as newton_solve runs it (its forcing term, the split's passes); None when the
    variant does not apply (the split needs clusters stiffer than SPLIT_MIN_RATIO).

    rtol: instead of the forcing term (an absolute target, so a relative tolerance that falls with
    the contrast: the right-hand side of a load jump grows with the particles' stiffness), this
    relative tolerance in the Newton metric - the same system and preconditioner, a contrast-fair
    count."""
    from fftmre.solver import increment
    from fftmre.solver.increment import NewtonFailure, NewtonOptions, newton_solve
    problem, _ = sc_problem(n, contrast, variant)
    if variant.startswith("split") and problem.split is None:
        return None
    problem.set_control(~UNIAXIAL_GIVEN, np.zeros((3, 3)))
    F = np.eye(3)
    F[2, 2] = 1.0 - strain
    opts = NewtonOptions(tol=1e-8, max_newton=1, max_krylov=maxiter, krylov_growth=1.0)
    lines = []
    t0 = time.perf_counter()
    saved = increment.minres, increment._solve_in_metric
    if rtol is not None:
        # newton_solve looks both up in its module at call time: fix the tolerance it passes on
        def fixed(A, b, M, **kw):
            return saved[0](A, b, M, **{**kw, "rtol": rtol})

        def fixed_in_metric(kr, A, b, M, N, eta, mx, kw):  # its passes keep their own tolerances
            return saved[1](saved[0] if kr is fixed else kr, A, b, M, N, rtol, mx, kw)
        increment.minres, increment._solve_in_metric = fixed, fixed_in_metric
    try:
        newton_solve(problem, F, opts, log=lines.append)
    except NewtonFailure:
        pass
    finally:
        increment.minres, increment._solve_in_metric = saved
    for ln in lines:
        m = _KRYLOV.search(ln)
        if m:
            return {"iterations": int(m.group(1)), "rtol": float(m.group(2)),
                    "converged": m.group(3) == "converged", "seconds": time.perf_counter() - t0}
    raise RuntimeError("no Krylov solve in the first Newton step: " + " | ".join(lines))


def run_counts(sizes, contrasts, with48, log=print, prev=None):
    rows = dict(prev or {})
    cases = [(n, c, s, v, None) for n in sizes for c in contrasts for s in (0.002, 0.02) for v in VARIANTS]
    if with48:
        cases += [(48, 1e2, s, "block+filter", None) for s in (0.002, 0.02)]
    for n, c, s, v, t in cases:
        key = f"{n}/{c:g}/{s:g}/{v}" + ("" if t is None else f"/rtol{t:g}")
        if key in rows:
            continue
        r = first_newton_step(n, c, s, v, rtol=t)
        rows[key] = r
        log(f"counts {key}: " + ("n/a" if r is None else f"{r['iterations']} (rtol {r['rtol']:.1e}, "
                                 f"{'ok' if r['converged'] else 'NOT converged'}, {r['seconds']:.0f} s)"))
        yield rows


def whole_increment(n, contrast, strain, variant="block+filter", max_wall=280.0):
    """Every Krylov solve of one increment from rest to F33 = 1 - strain, with fftmre.solve's Newton
    options (tol 1e-8): [(iterations, rtol, converged)] per Newton step, and the total."""
    from fftmre.solver.increment import NewtonFailure, NewtonOptions, newton_solve
    problem, _ = sc_problem(n, contrast, variant)
    problem.set_control(~UNIAXIAL_GIVEN, np.zeros((3, 3)))
    F = np.eye(3)
    F[2, 2] = 1.0 - strain
    opts = NewtonOptions(tol=1e-8, tol_J=1e-6, max_newton=30, max_krylov=2000)
    opts.deadline = time.perf_counter() + max_wall
    lines = []
    t0 = time.perf_counter()
    err = ""
    try:
        newton_solve(problem, F, opts, log=lines.append)
    except NewtonFailure as e:
        err = str(e)
    solves = [(int(m.group(1)), float(m.group(2)), m.group(3) == "converged")
              for m in (_KRYLOV.search(ln) for ln in lines) if m]
    return {"n": n, "contrast": contrast, "strain": strain, "variant": variant, "solves": solves,
            "krylov": sum(s[0] for s in solves), "error": err, "seconds": time.perf_counter() - t0}


def nyquist_band(shape):
    """Wave vectors within one wave number of a two-axis Nyquist line (where the Q1-P0 divergence
    symbol vanishes), as a boolean array over the full FFT grid."""
    near = [np.minimum(np.abs(np.arange(n) - n // 2), n - np.abs(np.arange(n) - n // 2)) <= 1 for n in shape]
    a1, a2, a3 = np.meshgrid(*near, indexing="ij")
    return (a1 & a2) | (a1 & a3) | (a2 & a3)


def residual_after_first_step(n, contrast, strain, variant="block+filter"):
    """Where the constraint residual J - 1 lives after the first Newton step of the increment: its
    energy share in the two-axis Nyquist band (which holds the fraction 'band' of the wave vectors)
    before and after the step, and its rms."""
    from fftmre.solver.increment import NewtonFailure, NewtonOptions, newton_solve
    problem, _ = sc_problem(n, contrast, variant)
    problem.set_control(~UNIAXIAL_GIVEN, np.zeros((3, 3)))
    F = np.eye(3)
    F[2, 2] = 1.0 - strain
    try:
        newton_solve(problem, F, NewtonOptions(tol=1e-8, max_newton=1, max_krylov=COUNT_MAXITER))
    except NewtonFailure:
        pass
    e = (problem.Jbar - 1.0).reshape(problem.grid.shape)
    band = nyquist_band(e.shape)
    ph = np.abs(np.fft.fftn(e)) ** 2
    return {"band_share": float(ph[band].sum() / max(ph.sum(), 1e-300)), "band": float(band.mean()),
            "rms": float(np.sqrt(np.mean(e ** 2)))}


def second_step(n, contrast=1e2, strain=0.002, nsmall=12):
    """What the second Newton step of the increment has to resolve: its right-hand side b = -R after
    the first step (shares of b's M-norm in u and p; the Nyquist-band share of its pressure rows),
    and the harmonic Ritz values of the Lanczos process started from b, run for as many steps as
    MINRES took on it (the eigenvalues MINRES meets), with where their vectors live."""
    from fftmre.solver.increment import NewtonFailure, NewtonOptions, newton_solve
    from fftmre.solver.krylov import minres
    t0 = time.perf_counter()
    problem, rve = sc_problem(n, contrast, "block+filter")
    problem.set_control(~UNIAXIAL_GIVEN, np.zeros((3, 3)))
    F = np.eye(3)
    F[2, 2] = 1.0 - strain
    try:
        newton_solve(problem, F, NewtonOptions(tol=1e-8, max_newton=1, max_krylov=COUNT_MAXITER))
    except NewtonFailure:
        pass
    problem.Fbar = problem.Fbar_iterate.copy()
    R, _ = problem.evaluate(problem.u, problem.p, problem.Fbar)
    b = -R
    s = problem.slices
    Mb = problem.apply_preconditioner(b)
    nb = float(b @ Mb)
    e = b[s[1]].reshape(problem.grid.shape)
    band = nyquist_band(e.shape)
    ph = np.abs(np.fft.fftn(e)) ** 2
    eu = math.sqrt(max(float(R[s[0]] @ problem.metric(R)[s[0]]), 0.0) / (problem.nv * problem.mu0))
    rtol = max(0.1 * 1e-8, min(1e-2 * eu, eu ** 2)) / math.sqrt(max(nb, 1e-300) / (problem.nv * problem.mu0))
    _, info = minres(problem.apply, b, problem.apply_preconditioner, rtol=min(rtol, 0.5), maxiter=COUNT_MAXITER)
    out = {"n": n, "contrast": contrast, "u_share": float(b[s[0]] @ Mb[s[0]]) / nb,
           "p_share": float(b[s[1]] @ Mb[s[1]]) / nb, "p_band_share": float(ph[band].sum() / max(ph.sum(), 1e-300)),
           "band": float(band.mean()), "minres": info.iterations, "rtol": float(rtol)}
    al, be, V, Z = lanczos(problem.apply, problem.apply_preconditioner, b, max(info.iterations, 10),
                           null_projector(problem))
    thh, Yh, resh = ritz_pairs(al, be, harmonic=True)
    small = []
    for i in np.argsort(np.abs(thh))[:nsmall]:
        y = Yh[:, i]
        x, z = y @ V[:y.size], y @ Z[:y.size]
        d = describe_vector(problem, rve, x, z)
        d.update(theta=float(thh[i]), residual=float(resh[i]),
                 weight=float(abs(Z[0] @ x)))  # |<x, v_1>_M|: how much of b lies along it
        small.append(d)
    out["smallest"] = small
    out["seconds"] = time.perf_counter() - t0
    return out


# ------------------------------------------------------------------ parts 3 and 4: spectra of SC 20 %

def rest_operator(n, contrast, variant, strain=0.02):
    """SC 20 % at rest, uniaxial control (the first Newton system of an increment): (problem, rve)."""
    problem, rve = sc_problem(n, contrast, variant)
    problem.set_control(~UNIAXIAL_GIVEN, np.zeros((3, 3)))
    problem.evaluate(problem.u, problem.p, np.eye(3))
    return problem, rve


def null_projector(problem):
    """A function removing from a vector its components in the null space of the Krylov
    preconditioner M (Euclidean projection onto range(M), which leaves M v unchanged): the three
    uniform displacements (K0^-1 is zero at k = 0) and, with the pressure filter, the filtered
    pressures D^-1 V (V the plane checkerboards, D the diagonal pressure block). Lanczos in M's
    inner product cannot see these components, so round-off accumulates in them and, normalised
    by a small beta, destroys the basis's orthogonality (12^3, contrast 1e2, 1200 steps: 1.4 with
    the filter, 1e-15 without)."""
    from fftmre.discretization.fe.pressure_filter import add_plane_checkerboards
    s = problem.slices
    nv = problem.nv
    N = None
    pf = problem.pfilter
    if pf is not None:
        D = problem.precond.pdiag
        if problem.split is not None and problem._lock_scale is not None:
            D = problem.precond.pdiag * problem._lock_scale
        cols = []
        for i in np.flatnonzero(pf.keep):
            y = np.zeros(pf.keep.size)
            y[i] = 1.0
            out = np.zeros(pf.shape)
            add_plane_checkerboards(y, pf.m, out)
            cols.append(out.ravel() / D)
        U, sv, _ = np.linalg.svd(np.array(cols).T, full_matrices=False)
        N = np.ascontiguousarray(U[:, sv > 1e-10 * sv.max()])

    def project(v):
        vu = v[s[0]].reshape(3, nv)
        vu -= vu.mean(axis=1, keepdims=True)
        if N is not None:
            vp = v[s[1]]
            vp -= N @ (N.T @ vp)
        return v
    return project


def lanczos(A, M, v0, m, project=None):
    """m steps of the preconditioned Lanczos process of MINRES (the M-inner product, full
    reorthogonalization twice): returns (alphas, betas, V, Z), V M-orthonormal (V^T M V = I, stored as
    rows), Z = M V, A M V_m = V_m T_m + beta_m v_(m+1) e_m^T. ``project``: removes M's null space from
    a vector (:func:`null_projector`)."""
    n = v0.size
    V = np.empty((m + 1, n))
    Z = np.empty((m + 1, n))
    project = project or (lambda v: v)
    v0 = project(v0.copy())
    z = M(v0)
    beta = math.sqrt(float(v0 @ z))
    V[0], Z[0] = v0 / beta, z / beta
    alphas, betas = [], []
    for j in range(m):
        w = A(Z[j])
        c = Z[:j + 1] @ w
        w -= c @ V[:j + 1]
        c2 = Z[:j + 1] @ w
        w -= c2 @ V[:j + 1]
        project(w)
        alphas.append(float(c[j] + c2[j]))
        z = M(w)
        beta = math.sqrt(max(float(w @ z), 0.0))
        betas.append(beta)
        # an invariant subspace (a symmetric cell has few distinct eigenvalues): what is left of w is
        # round-off of A M v, which normalising would turn into a garbage direction
        if beta <= 1e-10 * (abs(alphas[-1]) + (betas[-2] if j else 0.0)):
            return np.array(alphas), np.array(betas), V[:j + 1], Z[:j + 1]
        V[j + 1], Z[j + 1] = w / beta, z / beta
    return np.array(alphas), np.array(betas), V, Z


def ritz_pairs(alphas, betas, harmonic=False):
    """(theta, Y, residual): Ritz (or harmonic Ritz, target 0) values of the Lanczos tridiagonal, their
    coefficient vectors (columns, |y| = 1) and the M-norm residuals ||A M x - theta x||_M of x = V y."""
    from scipy.linalg import eigh
    m = alphas.size
    T = np.diag(alphas) + np.diag(betas[:m - 1], 1) + np.diag(betas[:m - 1], -1)
    bm = betas[m - 1]
    if not harmonic:
        th, Y = np.linalg.eigh(T)
        res = np.abs(bm * Y[-1])
        return th, Y, res
    G = T @ T
    G[-1, -1] += bm * bm
    try:
        mu, Y = eigh(T, G)  # T y = mu (T^2 + b^2 e e^T) y, theta = 1 / mu
    except np.linalg.LinAlgError:  # G numerically singular (an exact zero of T): the general solver
        from scipy.linalg import eig
        w, Yc = eig(T, G)
        ok = np.isfinite(w)
        mu, Y = w[ok].real, Yc[:, ok].real
    keep = np.abs(mu) > 1e-300
    th = 1.0 / mu[keep]
    Y = Y[:, keep]
    Y /= np.linalg.norm(Y, axis=0)
    R = T @ Y - Y * th
    res = np.sqrt(np.sum(R * R, axis=0) + (bm * Y[-1]) ** 2)
    return th, Y, res


def describe_vector(problem, rve, x, z):
    """Where an eigenvector lives: its pressure share (x_p . z_p / x . z, the share of the M-norm for a
    block-diagonal M), and of its primal pressure z_p the energy shares on particle voxels, on matrix
    voxels with a corner on a particle (interface, locked = all 8), and within one wave number of the
    two-axis Nyquist lines (where the Q1-P0 divergence symbol vanishes)."""
    from bench.cases import rigid_node_count
    s = problem.slices
    tot = float(x @ z)
    p_share = float(x[s[1]] @ z[s[1]]) / tot if tot > 0 else math.nan
    zp = z[s[1]].reshape(problem.grid.shape)
    q = zp ** 2
    qt = max(float(q.sum()), 1e-300)
    rc = rigid_node_count(rve)
    n1, n2, n3 = zp.shape
    ph = np.abs(np.fft.fftn(zp)) ** 2
    band = nyquist_band((n1, n2, n3))
    return {"p_share": p_share, "particle": float(q[rc < 0].sum() / qt),
            "interface": float(q[rc > 0].sum() / qt), "locked": float(q[rc == 8].sum() / qt),
            "nyquist": float(ph[band].sum() / max(ph.sum(), 1e-300)), "nyquist_modes": float(band.mean())}


def _true_residual(problem, x, z, theta):
    """||A M x - theta x||_M / ||x||_M by the operators themselves (not the Lanczos recursion, which
    round-off on the stiff cluster's scale can break)."""
    r = problem.apply(z) - theta * x
    nx = float(x @ z)
    return math.sqrt(max(float(r @ problem.apply_preconditioner(r)), 0.0) / nx) if nx > 0 else math.inf


def _converged(d):
    return max(d["residual"], d.get("true_residual", 0.0)) <= 0.1 * abs(d["theta"])


def _resolved(r):
    """Whether a Lanczos run reached the low end: a converged harmonic Ritz value below 0.5 (under the
    bulk of the soft spectrum) and at least 5 of the 40 smallest converged. With the plain block at contrast 8e7 the stiff cluster (up to 8e7) holds the
    process for more steps than stored here, and the smallest converged values are cluster members."""
    return r.get("min_abs") is not None and r["min_abs"] < 0.5 and r.get("converged_small", 0) >= 5


def run_lanczos(n, contrast, variant, m, seed=0, nsmall=40, log=print, state=None):
    """``state``: (problem, rve) at the linearization point (default: at rest, :func:`rest_operator`)."""
    t0 = time.perf_counter()
    problem, rve = rest_operator(n, contrast, variant) if state is None else state
    if variant.startswith("split") and problem.split is None:
        return None
    rng = np.random.default_rng(seed)
    v0 = rng.standard_normal(problem.size)
    al, be, V, Z = lanczos(problem.apply, problem.apply_preconditioner, v0, m, null_projector(problem))
    out = {"n": n, "contrast": contrast, "variant": variant, "steps": int(al.size), "unknowns": int(problem.size)}
    # loss of M-orthogonality of the last basis vector (round-off on the stiff cluster's scale)
    out["orthogonality"] = float(np.abs(Z[:-1] @ V[-1]).max()) if len(V) > 1 else 0.0
    th, Y, res = ritz_pairs(al, be)
    out["max_abs"] = float(np.abs(th).max())
    out["max_res"] = float(res[np.argmax(np.abs(th))])
    out["ritz_above_1e3"] = int(np.sum(np.abs(th) > 1e3))
    out["ritz_min_abs"] = float(np.abs(th).min())
    thh, Yh, resh = ritz_pairs(al, be, harmonic=True)
    order = np.argsort(np.abs(thh))[:nsmall]
    small = []
    for i in order:
        y = Yh[:, i]
        x = y @ V[:y.size]
        z = y @ Z[:y.size]
        d = describe_vector(problem, rve, x, z)
        d.update(theta=float(thh[i]), residual=float(resh[i]),
                 true_residual=_true_residual(problem, x, z, float(thh[i])))
        small.append(d)
    del V, Z
    out["smallest"] = small
    conv = [d for d in small if _converged(d)]
    out["converged_small"] = len(conv)
    out["min_abs"] = float(min(abs(d["theta"]) for d in conv)) if conv else None
    out["seconds"] = time.perf_counter() - t0
    log(f"lanczos n={n} c={contrast:g} {variant}: {al.size} steps, smallest harmonic |theta| "
        f"{abs(small[0]['theta']):.3e} (res {small[0]['residual']:.1e}), converged small {len(conv)}, "
        f"max |theta| {out['max_abs']:.3g} ({out['seconds']:.0f} s)")
    return out


def run_dense(n, contrast, variant, log=print, state=None):
    """The full spectrum of SC 20 % at rest (or at ``state``) by dense assembly (bench.studies.spectrum's routines)."""
    from bench.studies.spectrum import _dense, preconditioned_spectrum
    t0 = time.perf_counter()
    problem, rve = rest_operator(n, contrast, variant) if state is None else state
    if variant.startswith("split") and problem.split is None:
        return None
    A = _dense(problem.apply, problem.size)
    M = _dense(problem.apply_preconditioner, problem.size)
    theta, X = preconditioned_spectrum(A, M)
    a = np.abs(theta)
    out = {"n": n, "contrast": contrast, "variant": variant, "unknowns": int(problem.size),
           "range": int(theta.size), "min_abs": float(a.min()), "max_abs": float(a.max()),
           "below_1e-2": int(np.sum(a < 1e-2)), "below_1e-3": int(np.sum(a < 1e-3)),
           "below_1e-4": int(np.sum(a < 1e-4)), "above_1e3": int(np.sum(a > 1e3)),
           "negative": int(np.sum(theta < 0))}
    # the nodes of the particles' voxels: the stiff cluster's displacement unknowns
    from fftmre.discretization.fe import node_max
    out["particle_node_dofs"] = int(3 * np.count_nonzero(node_max(np.asarray(rve.phase) > 0)))
    order = np.argsort(a)[:20]
    s = problem.slices
    small = []
    for i in order:
        w = X[:, i]  # M^1/2-scaled vector: its squares are the M-norm shares
        pu, pp = float(np.sum(w[s[0]] ** 2)), float(np.sum(w[s[1]] ** 2))
        small.append({"theta": float(theta[i]), "p_share": pp / (pu + pp + float(np.sum(w[s[2]] ** 2)))})
    out["smallest"] = small
    out["seconds"] = time.perf_counter() - t0
    log(f"dense n={n} c={contrast:g} {variant}: |theta| {out['min_abs']:.3e} .. {out['max_abs']:.3g}, "
        f"<1e-2 {out['below_1e-2']}, >1e3 {out['above_1e3']} ({out['seconds']:.0f} s)")
    return out


# ------------------------------------------------------------------ part 5: a compressed state

def deformed_state(n, contrast, F33=0.9, increments=2, max_krylov=4000):
    """SC 20 % solved to F33 (lateral faces stress free) in equal increments by newton_solve, with the
    particle split where it applies (fftmre's choice at 20 % compression: bench/studies/PARTICLE_SPLIT.md).
    Returns (problem, rve, stats)."""
    from fftmre.solver.increment import NewtonOptions, newton_solve
    t0 = time.perf_counter()
    problem, rve = sc_problem(n, contrast, "split+filter")
    problem.set_control(~UNIAXIAL_GIVEN, np.zeros((3, 3)))
    opts = NewtonOptions(tol=1e-7, max_newton=40, max_krylov=max_krylov)
    stats = {"newton": 0, "krylov": 0, "F33": F33, "increments": increments}
    for i in range(1, increments + 1):
        F = np.eye(3)
        F[2, 2] = 1.0 - (1.0 - F33) * i / increments
        st = newton_solve(problem, F, opts)
        stats["newton"] += st["newton"]
        stats["krylov"] += st["krylov"]
    stats["seconds"] = time.perf_counter() - t0
    problem.evaluate(problem.u, problem.p, problem.Fbar)
    return problem, rve, stats


def step_count(problem, strain, maxiter=COUNT_MAXITER):
    """MINRES iterations of the first Newton step of a further compression by ``strain`` from the
    problem's converged state, with the solver's forcing term (the state is kept)."""
    from fftmre.solver.increment import NewtonFailure, NewtonOptions, newton_solve
    keep = problem.u.copy(), problem.p.copy(), problem.Fbar.copy()
    F = problem.Fbar.copy()
    F[2, 2] -= strain
    lines = []
    t0 = time.perf_counter()
    try:
        newton_solve(problem, F, NewtonOptions(tol=1e-8, max_newton=1, max_krylov=maxiter, krylov_growth=1.0),
                     log=lines.append)
    except NewtonFailure:
        pass
    finally:
        problem.u[...], problem.p[...], problem.Fbar = keep
        problem.Fbar_iterate = problem.Fbar
        problem.evaluate(problem.u, problem.p, problem.Fbar)
    for ln in lines:
        m = _KRYLOV.search(ln)
        if m:
            return {"iterations": int(m.group(1)), "rtol": float(m.group(2)), "converged": m.group(3) == "converged",
                    "seconds": time.perf_counter() - t0}
    raise RuntimeError("no Krylov solve: " + " | ".join(lines))


def run_deformed(n, contrast, m, F33=0.9, dense=False, log=print):
    """At SC 20 % compressed to F33 (in 5 % increments): the solve's cost, the MINRES count of the
    next step (0.5 % more), and the smallest |theta| by Lanczos (and densely on small grids), plain
    block and split."""
    from fftmre.solver.increment import NewtonFailure
    try:
        problem, rve, st = deformed_state(n, contrast, F33, increments=max(1, round((1.0 - F33) / 0.05)))
    except NewtonFailure as e:
        log(f"deformed n={n} c={contrast:g} F33={F33}: the solve failed ({e})")
        return {"n": n, "contrast": contrast, "F33": F33, "error": str(e)}
    log(f"deformed n={n} c={contrast:g}: solved to F33 = {F33} in {st['newton']} Newton / {st['krylov']} Krylov "
        f"({st['seconds']:.0f} s)")
    out = {"n": n, "contrast": contrast, "F33": F33, "solve": st, "variants": {}}
    for v in ("block+filter", "split+filter"):
        on = problem.use_particle_split(v == "split+filter")
        if v == "split+filter" and not on:
            continue
        r = {"count": step_count(problem, 0.005)}
        log(f"deformed n={n} c={contrast:g} {v}: next step {r['count']['iterations']} MINRES iterations (rtol "
            f"{r['count']['rtol']:.1e})")
        r["lanczos"] = run_lanczos(n, contrast, v, m, log=log, state=(problem, rve))
        if dense:
            r["dense"] = run_dense(n, contrast, v, log=log, state=(problem, rve))
        out["variants"][v] = r
    return out


# ------------------------------------------------------------------ report

def _slope(ns, vals):
    """Least-squares exponent p of vals ~ n^p."""
    x, y = np.log(np.asarray(ns, float)), np.log(np.asarray(vals, float))
    return float(np.polyfit(x, y, 1)[0]) if len(ns) >= 2 else math.nan


def _cmd(mode, parts):
    return f"`python -m bench.studies.eigen_scaling --parts {parts}{' --quick' if mode == 'quick' else ''}`"


#: written from the tables below (2026-12-23); a rerun regenerates the tables, not this text
CONCLUSION = """## Conclusion

Measured on SC 20 % (one particle per cell) and on the homogeneous matrix; random packings, whose
near-contacts add their own small eigenvalues (bench/studies/SPECTRUM.md), are not part of this study.

1. **The Q1-P0 pressure space sets the grid dependence, through a thin band of near-Nyquist pressure
   modes - not through contrast.**
   - Homogeneous matrix, exact (table 1): the smallest abs(theta) are pressure modes at
     k = (pi, pi +- 2 pi/n, pi +- 2 pi/n) (one axis at Nyquist, the two others one wave number off it),
     where the Q1-P0 divergence symbol vanishes to second order: min abs(theta) = 0.48, 0.14, 0.036,
     0.012, 2.5e-3, 8.0e-4 at n = 8, 16, 24, 32, 48, 64, i.e. ~h^4 asymptotically (n^-3.9 from 32 to
     64, n^-4.0 from 64 to 128: 5.0e-5), faster than the h^2 of solver-literature.md section 0. The
     band is thin but fills with the grid: no eigenvalue below 1e-2 up to 32^3, then 44 / 92 / 424 /
     1108 at 48 / 64 / 96 / 128 (1.3e-4 of the 4 n^3 modes at 128^3, n^3.6 from 64 to 128); below 1e-3,
     12 / 44 / 152 at 64 / 96 / 128. Homogeneous compression to F33 = 0.8 moves this low end by
     < 15 % but spreads the rest: the positive eigenvalues go from [1, 1.62] to [0.39, 4.1] (the
     reference medium at F = I misfits the compressed matrix), which triples the MINRES bound. MINRES on the homogeneous cell (1b, b = A x, x random) needs
     only 21 / 34 / 38 / 42 iterations at 16 / 24 / 32 / 48 for 1e-6: a few isolated small
     eigenvalues cost a few iterations each; the two-interval bound (which assumes a filled
     interval) overestimates 2-7x.
   - SC 20 % at rest, contrast 1e2 (3b): the smallest abs(theta) are the same modes (pressure share
     0.8-0.9 of the M-norm, >= 99 % of their pressure energy within one wave number of the two-axis
     Nyquist lines, which hold 9-16 % of the wave vectors) at 0.7-0.8 x the homogeneous values:
     0.39, 0.19, 0.097, 0.026, 0.0091 at 8, 12, 16, 24, 32 (n^-2 from 8 to 16, n^-3.3 from 16 to
     24, n^-3.6 from 24 to 32: the homogeneous symbol's slope there).
   - The MINRES counts follow (2, 2b, 2c): the first Newton step of 0.2 % compression (its
     right-hand side, the response to a uniform load jump, barely touches these modes) hardly grows
     with the grid: 87 / 109 / 123 / 127 at 16 / 24 / 32 / 48. The second step, at a looser relative
     tolerance (4e-5), grows like n^1.4: 132 / 220 / 343 / 624 - the issue's 219 / 466 / 751 are
     exactly these two steps. Its right-hand side (the nonlinear residual) is smooth (0.1-0.6 % of
     its pressure rows' energy in the Nyquist band) but carries a weight of 6e-4 to 4e-2 along the
     near-Nyquist pressure modes, and the smallest eigenvalues MINRES meets on it are these modes
     (pressure share 0.84-0.97, Nyquist share 0.99-1.00): -0.235, -0.083, -0.035 at 16, 24, 32,
     falling like the band's low end.
2. **The particles' stiffness does not move the low end; it adds a high cluster.** At rest, plain
   block: min abs(theta) 0.389 at contrast 1e2 and 0.371 at 8e7 on 8^3 (dense), 0.186 and 0.178 on
   12^3 (Lanczos, dense); at 8e7, 531 (8^3) and 1689 (12^3) eigenvalues above 1e3 up to 8.0e7 - the
   particle voxels' nodes carry 537 and 1695 displacement unknowns, the pointwise bound of section 0. MINRES does not absorb a cluster spread over five decades as
   cheaply as CG absorbs a tight one, and the solver's absolute forcing term asks a relative tolerance
   of 8e-12 at 8e7 (6e-6 at 1e2): the first step at rest costs 445 / 577 / 619 at 16 / 24 / 32 (2),
   5x contrast 1e2, growing ~n^0.5. The particle split removes the cluster (max abs(theta) 27-58)
   but has a low end of its own, 10x below the plain block's: modes with pressure share 0.00 of the
   M-norm, whose pressure lives entirely in the particle voxels, at 0.020-0.031, nearly flat in the
   grid (0.0305 / 0.0243 / 0.0272 / 0.0229 / 0.0203 at 8 / 12 / 16 / 24 / 32) and in the strain; hence 1.3-6x more iterations than
   the plain block at rest (2).
3. **Finite strain next to stiff particles is what costs thousands.** At F33 = 0.9 the low end
   barely moves (8^3, 8e7: 0.37 -> 0.31; 1e2: the rest values within 6 %). At F33 = 0.8 a
   displacement mode (pressure share <= 0.02) comes down to 0.055 / 0.057 / 0.064 at 8 / 12 / 16
   (contrast 1e2; ~0.063 at 24^3, not fully converged) - flat in the grid - and to 0.030 at 8^3,
   8e7 (dense, plain block: 12x below rest). The next step's MINRES count there: at 1e2, 159 / 303 /
   421 / 694 at 8 / 12 / 16 / 24 (~n^1.3; at 24^3 the pressure band, -0.040, has crossed below the
   displacement mode); at 8e7 with the plain block 4999 (8^3) and > 6000 (12^3, 16^3) - spectrum
   [0.030, 8e7] and a relative tolerance of 2e-11 - and with the split 1146 / 1274 / 3000 (spectrum
   [0.030, 1.1e3], [0.024, 127], [0.027, 582]).

**What it implies for the method** (items of /work/shared/research/solver-literature.md):

- Section 6 item 1 (a uniformly stable, modulus-weighted pressure space) is what grid independence
  needs: the Q1-P0 band is real, falls like h^3-h^4, and is what every Newton step after the first
  pays for. At 16^3-32^3 it sits at 0.01-0.1, though, and it is not what makes the real-contrast
  solves cost thousands. Section 0's reading of "lambda_min ~ 5e-4 at 24^3" as the Q1-P0 band does not
  hold on SC with the pressure filter on: bench/studies/SPECTRUM.md's 4.8e-4 at 8^3 were the plane
  checkerboards the filter now removes (dense 8^3 here: 0.30-0.39 at rest and at F33 = 0.9).
- Section 6 item 2 (the particles as exact rigid bodies, section 5): the high cluster is the
  particles' own displacement unknowns (531 of 537, 1689 of 1695) and is all that contrast adds to
  the spectrum at rest; an exact 6-per-particle coarse space or null-space elimination takes it out. The split does
  take it out but leaves its 0.02-0.03 low end, pressure-in-particle modes, which an exact rigid
  formulation (particle pressures dropped, section 5 sketch step 2) would not have - to be measured.
- Finite strain: the displacement low end at F33 = 0.8 (0.03-0.06, at 1e2 and 8e7 alike, flat in
  the grid) belongs to
  the deformed tangent of the heterogeneous cell, not to the pressure space or the contrast; neither
  item 1 nor item 2 removes it (in the homogeneous cell compression only spreads the spectrum to
  [0.39, 4.1] - the misfit of the F = I reference). Its cost is multiplied by the top of the spectrum (8e7 with the plain block), so item 2 comes
  first; then the quick wins Q1 (refresh the reference medium per increment) and Q2 (recycle the
  Krylov vectors of these modes across Newton steps: they persist from step to step) target it.
""".splitlines() + [""]


def write_report(data):
    L = ["# Eigenvalues of the preconditioned Newton operator versus grid and contrast", "",
         "Generated by `python -m bench.studies.eigen_scaling` (bench/studies/eigen_scaling.py) from "
         "bench/results/eigen_scaling.json; every table names the command that fills it (one thread, "
         "`NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1`). Issue #21: which effect keeps MINRES at hundreds to "
         "thousands of iterations per Newton step - the Q1-P0 pressure space, the particles' stiffness, "
         "or finite strain. theta = eigenvalues of M^1/2 A M^1/2 (A the Newton operator of the mixed Q1 / "
         "per-voxel pressure system, M the preconditioner); the matrix modulus is 1 in these units.", ""]
    L += CONCLUSION
    for mode in ("full", "quick"):
        sec = data.get(mode)
        if not sec:
            continue
        L += [f"## Tables ({mode} mode)", ""]
        if "symbols" in sec:
            sy = sec["symbols"]
            ch = sy["check"]
            L += ["### 1. Homogeneous incompressible matrix, exact by symbols", "",
                  "Command: " + _cmd(mode, "symbols") + ". Per wave vector k a 4 x 4 pencil (3 displacements, "
                  "1 pressure); the 27-point stencils are read off the solver's operator on an 8^3 cell. Checks "
                  f"on a {ch['n']}^3 cell: stencil symbol vs the FFT of the operator's response, max relative "
                  f"difference {ch['operator_F33=1.0']:.1e} at F = I and {ch['operator_F33=0.8']:.1e} at F33 = 0.8; "
                  f"preconditioner u block times K0(k) - I: {ch['preconditioner_u']:.1e}; pressure block vs the "
                  f"solver's pdiag: {ch['pdiag_rel']:.1e}. Exact null modes (B(k) = 0, taken out: the filter's "
                  "plane checkerboards, 3n - 2 for even n, the mean pressure being the gauge) are counted "
                  "apart. MINRES bound: iterations for 1e-6 from the two-interval bound on the extreme "
                  "eigenvalues of each sign.", ""]
            for F33, rows in sy["states"].items():
                head = ("F = I" if float(F33) == 1.0 else
                        f"homogeneous uniaxial compression F33 = {F33} (lateral faces stress free, reference at F = I)")
                L += [f"{head}:", "", "| n | modes | exact null | min abs(theta) | below 1e-2 | below 1e-3 | below 1e-4 "
                      "| negative interval | positive interval | MINRES bound (1e-6) |", "|---|---|---|---|---|---|---|---|---|---|"]
                for r in rows:
                    iv = r["intervals"]
                    L.append(f"| {r['n']} | {r['modes']} | {r['exact_null']} | {r['min_abs']:.3e} | {r['below_1e-2']} "
                             f"| {r['below_1e-3']} | {r['below_1e-4']} | [{iv[0]:.3g}, {iv[1]:.3g}] | [{iv[2]:.3g}, {iv[3]:.3g}] "
                             f"| {r['minres_bound_1e-6']} |")
                ns = [r["n"] for r in rows]
                cnt = [(r["n"], r["below_1e-2"]) for r in rows if r["below_1e-2"] > 0]
                L += ["", f"min abs(theta) ~ n^{_slope(ns, [r['min_abs'] for r in rows]):.2f} over all n, "
                      f"n^{_slope(ns[-2:], [r['min_abs'] for r in rows[-2:]]):.2f} over the last two"
                      + (f"; count below 1e-2 ~ n^{_slope(*zip(*cnt[-2:])):.2f} over the last two" if len(cnt) > 1 else "")
                      + ".", ""]
        if "homog" in sec:
            h = sec["homog"]
            L += ["### 1b. MINRES on the homogeneous cell (the solver's operator and preconditioner)", "",
                  "Command: " + _cmd(mode, "homog") + f". b = A x, x random (seed 0), rtol {h['rtol']:g} in the "
                  "M-norm; negative = not converged within that many.", "",
                  "| n | block | block + filter |", "|---|---|---|"]
            L += [f"| {r['n']} | {r['block']} | {r['filter']} |" for r in h["rows"]]
            ns = [r["n"] for r in h["rows"]]
            if all(r["filter"] > 0 for r in h["rows"]) and len(ns) > 1:
                L += ["", f"Iterations ~ n^{_slope(ns, [r['filter'] for r in h['rows']]):.2f} (with the filter)."]
            L.append("")
        if "counts" in sec:
            C = sec["counts"]
            L += ["### 2. MINRES iterations of the first Newton step, SC 20 % at rest", "",
                  "Command: " + _cmd(mode, "counts") + ". Uniaxial compression to F33 = 1 - strain in one increment, "
                  "lateral faces stress free; the first Newton system as `newton_solve` solves it (tolerance from "
                  f"its forcing term, tol 1e-8; split: its passes in the Newton metric), bound {COUNT_MAXITER}. "
                  "block: no pressure filter; block+filter: the default; split+filter: `particle_split=True` "
                  "(only for clusters stiffer than 1e4). '>N': not converged in N.", ""]
            keys = [k.split("/") for k in C]
            grids = sorted({int(k[0]) for k in keys})
            contrasts = sorted({float(k[1]) for k in keys})
            for tol, strain in [("", e) for e in ("0.002", "0.02")]:
                what = "the solver's forcing term"
                L += [f"strain {float(strain) * 100:g} %, {what}:", "", "| grid | variant | "
                      + " | ".join(f"{c:g}" for c in contrasts) + " |", "|---|---|" + "---|" * len(contrasts)]
                for n in grids:
                    for v in VARIANTS:
                        cells = []
                        for c in contrasts:
                            r = C.get(f"{n}/{c:g}/{float(strain):g}/{v}{tol}", "missing")
                            cells.append("-" if r == "missing" else "n/a" if r is None else
                                         (str(r["iterations"]) if r["converged"] else f">{r['iterations']}"))
                        if any(x != "-" for x in cells):
                            L.append(f"| {n}^3 | {v} | " + " | ".join(cells) + " |")
                L.append("")
        if "increment" in sec:
            L += ["### 2b. Every Newton step of one increment, SC 20 % from rest", "",
                  "Command: " + _cmd(mode, "increment") + ". The increment as `fftmre.solve` runs it (tol 1e-8, "
                  "block preconditioner + filter, the default at these contrasts' first increment), each Krylov "
                  "solve as iterations @ the relative tolerance its forcing term gave it.", "",
                  "After the first step: the share of the constraint residual J - 1 (its energy) within one wave "
                  "number of the two-axis Nyquist lines, against the share of such wave vectors.", "",
                  "| grid | contrast | strain | MINRES per Newton step (iterations @ rtol) | total | s | J - 1 after "
                  "step 1: rms, Nyquist-band share (band) | note |",
                  "|---|---|---|---|---|---|---|---|"]
            for key, r in sorted(sec["increment"].items(), key=lambda kv: (kv[1]["contrast"], kv[1]["n"])):
                steps = ", ".join(f"{k}@{t:.0e}" + ("" if ok else " (not converged)") for k, t, ok in r["solves"])
                af = r.get("after_first")
                afs = f"{af['rms']:.1e}, {af['band_share']:.2f} ({af['band']:.3f})" if af else "-"
                L.append(f"| {r['n']}^3 | {r['contrast']:g} | {r['strain'] * 100:g} % | {steps} | {r['krylov']} | "
                         f"{r['seconds']:.0f} | {afs} | {r['error'][:80]} |")
            L.append("")
        if "second" in sec:
            L += ["### 2c. What the second Newton step resolves (contrast 1e2, 0.2 %)", "",
                  "Command: " + _cmd(mode, "second") + ". Its right-hand side b = -R after the first step: shares of "
                  "b's M-norm in the displacement and pressure rows, the Nyquist-band share of its pressure rows; "
                  "MINRES on it at the solver's forcing tolerance; the harmonic Ritz values of the Lanczos process "
                  "started from b, for as many steps as MINRES took (the eigenvalues MINRES meets), with the weight "
                  "of b along each (|<x, b>_M| / |b|_M) and where its vector lives.", "",
                  "| grid | MINRES (rtol) | b: u share, p share | p rows: Nyquist-band share (band) | smallest harmonic "
                  "Ritz values (residual, weight, pressure share, Nyquist share) |", "|---|---|---|---|---|"]
            for key, r in sorted(sec["second"].items(), key=lambda kv: int(kv[0])):
                sm = "; ".join(f"{m['theta']:.2e} ({m['residual']:.0e}, {m['weight']:.0e}, {m['p_share']:.2f}, "
                               f"{m['nyquist']:.2f})" for m in r["smallest"][:6])
                L.append(f"| {r['n']}^3 | {r['minres']} ({r['rtol']:.0e}) | {r['u_share']:.2f}, {r['p_share']:.2f} | "
                         f"{r['p_band_share']:.3f} ({r['band']:.3f}) | {sm} |")
            L.append("")
        if "dense" in sec:
            L += ["### 3a. Full spectra (dense), SC 20 % at rest", "",
                  "Command: " + _cmd(mode, "dense") + ". The first Newton operator at F = I (uniaxial control); "
                  "M: the Krylov preconditioner of the variant. particle node dofs: 3 x the nodes of particle "
                  "voxels (the size the pointwise bound gives the high cluster).", "",
                  "| grid | contrast | variant | unknowns | min abs(theta) | below 1e-2 | below 1e-3 | below 1e-4 | "
                  "above 1e3 | particle node dofs | max abs(theta) | negative |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
            for key, r in sec["dense"].items():
                if r is None:
                    continue
                L.append(f"| {r['n']}^3 | {r['contrast']:g} | {r['variant']} | {r['unknowns']} | {r['min_abs']:.2e} | "
                         f"{r['below_1e-2']} | {r['below_1e-3']} | {r['below_1e-4']} | {r['above_1e3']} | "
                         f"{r['particle_node_dofs']} | {r['max_abs']:.2e} | {r['negative']} |")
            L.append("")
        if "lanczos" in sec:
            L += ["### 3b. Smallest abs(theta) by Lanczos, SC 20 % at rest", "",
                  "Command: " + _cmd(mode, "lanczos") + ". The Lanczos process of preconditioned MINRES on the "
                  "first Newton operator (M-inner product, full reorthogonalization, random start, seed 0), "
                  "harmonic Ritz values (target 0) with their residuals ||A M x - theta x||_M; 'converged' = "
                  "residual <= 0.1 abs(theta). Shares: of the eigenvector's M-norm in the pressure; of its pressure "
                  "energy on particle voxels, on interface voxels (a corner on a particle), within one wave "
                  "number of the two-axis Nyquist lines (the band holds the fraction 'band modes' of all "
                  "wave vectors). SC 20 % has no locked voxels (matrix voxels whose 8 corners all touch the "
                  "particle, `bench.cases.locked_voxels`) on 8^3-32^3, so none of these modes is a locked-voxel "
                  "mode; the random packings of bench/studies/SPECTRUM.md have them.", "",
                  "| grid | contrast | variant | steps | smallest harmonic abs(theta) (residual) | converged of the 40 "
                  "smallest | smallest converged | max abs(theta) | Ritz values above 1e3 | s |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
            for key, r in sec["lanczos"].items():
                if r is None:
                    continue
                s0 = r["smallest"][0]
                mc = ("-" if r["min_abs"] is None else f"{r['min_abs']:.2e}" if _resolved(r)
                      else f"low end not resolved ({r['min_abs']:.1e})")
                L.append(f"| {r['n']}^3 | {r['contrast']:g} | {r['variant']} | {r['steps']} | {abs(s0['theta']):.2e} "
                         f"({s0['residual']:.0e}) | {r['converged_small']} | {mc} | {r['max_abs']:.2e} | "
                         f"{r['ritz_above_1e3']} | {r['seconds']:.0f} |")
            groups = {}
            for r in sec["lanczos"].values():
                if r is not None and _resolved(r):
                    groups.setdefault((r["contrast"], r["variant"]), []).append((r["n"], r["min_abs"]))
            for r in (data.get("quick", {}).get("dense", {}) | sec.get("dense", {})).values():
                if r is not None:
                    g = groups.setdefault((r["contrast"], r["variant"]), [])
                    if all(n != r["n"] for n, _ in g):
                        g.append((r["n"], r["min_abs"]))
            fits = [f"contrast {c:g}, {v}: " + ", ".join(f"{m:.3g} ({n}^3)" for n, m in sorted(g))
                    + (f" -> min abs(theta) ~ n^{_slope(*zip(*sorted(g))):.2f}" if len(g) > 1 else "")
                    for (c, v), g in sorted(groups.items())]
            L += ["", "Scaling of the smallest abs(theta) with the grid (Lanczos, with the dense 8^3/12^3 values of 3a):", ""]
            L += [f"- {f}" for f in fits]
            L += ["", "The 12 smallest converged harmonic Ritz values of each run:", "",
                  "| grid | contrast | variant | theta | residual | pressure share | on particles | interface | "
                  "Nyquist band | band modes |", "|---|---|---|---|---|---|---|---|---|---|"]
            for key, r in sec["lanczos"].items():
                if r is None or not _resolved(r):
                    continue
                conv = [d for d in r["smallest"] if _converged(d)][:12]
                for d in conv:
                    L.append(f"| {r['n']}^3 | {r['contrast']:g} | {r['variant']} | {d['theta']:.3e} | {d['residual']:.0e} | "
                             f"{d['p_share']:.3f} | {d['particle']:.2f} | {d['interface']:.2f} | {d['nyquist']:.2f} | "
                             f"{d['nyquist_modes']:.3f} |")
            L.append("")
        if "deformed" in sec:
            L += ["### 4. SC 20 % compressed (F33 = 0.9 and 0.8)", "",
                  "Command: " + _cmd(mode, "deformed") + ". The cell solved to F33 in 5 % increments (newton_solve, "
                  "tol 1e-7, particle split where it applies); there: the MINRES iterations of the next increment's "
                  "first Newton step (0.5 % more, the solver's forcing term), the smallest abs(theta) by Lanczos "
                  "(as in 3b) and, on 8^3, the dense spectrum.", "",
                  "| grid | contrast | F33 | solve: Newton / Krylov | variant | next-step MINRES (rtol) | Lanczos steps "
                  "| smallest converged abs(theta) | converged of 40 | max abs(theta) | dense min abs(theta) | dense "
                  "below 1e-2 | dense above 1e3 | p share of the smallest |", "|" + "---|" * 14]
            for key, r in sorted(sec["deformed"].items(), key=lambda kv: (-kv[1].get("F33", 0.9), kv[1]["contrast"],
                                                                          kv[1]["n"])):
                if "error" in r:
                    L.append(f"| {r['n']}^3 | {r['contrast']:g} | {r.get('F33', 0.9)} | failed: {r['error'][:60]} |"
                             + " |" * 10)
                    continue
                for v, q in r["variants"].items():
                    lz, dn = q.get("lanczos") or {}, q.get("dense")
                    conv = [d for d in lz.get("smallest", []) if _converged(d)]
                    ok = bool(conv) and _resolved(lz)
                    mc = f"{min(abs(d['theta']) for d in conv):.2e}" if ok else "not resolved"
                    ps = f"{conv[0]['p_share']:.2f}" if ok else "-"
                    dd = (f"{dn['min_abs']:.2e} | {dn['below_1e-2']} | {dn['above_1e3']}" if dn else "- | - | -")
                    c = q["count"]
                    L.append(f"| {r['n']}^3 | {r['contrast']:g} | {r.get('F33', 0.9)} | {r['solve']['newton']} / "
                             f"{r['solve']['krylov']} | {v} | {c['iterations']}{'' if c['converged'] else ' (not conv.)'} "
                             f"({c.get('rtol', float('nan')):.0e}) | {lz.get('steps', '-')} | {mc} | {len(conv)} | "
                             f"{lz.get('max_abs', float('nan')):.2e} | {dd} | {ps} |")
            L.append("")
    write_markdown(L, REPORT, data.get("_meta"))


# ------------------------------------------------------------------ driver

def _cases(default, grids, contrasts, third):
    """The configured (grid, contrast, x) cases, or, where the command line names grids, contrasts or
    the third key (variants, F33), the product of the named ones with the configured others."""
    if not (grids or contrasts or third):
        return list(default)
    gs = grids or sorted({g for g, _, _ in default})
    cs = contrasts or sorted({c for _, c, _ in default})
    ts = third or sorted({t for _, _, t in default}, key=str)
    return [(g, c, t) for g in gs for c in cs for t in ts]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (the report's quick tables)")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma list of {', '.join(PARTS)}")
    ap.add_argument("--grids", default="", help="override the part's grids (comma list)")
    ap.add_argument("--contrasts", default="", help="override the contrasts of counts/dense/lanczos")
    ap.add_argument("--variants", default="", help="override the variants of dense/lanczos")
    ap.add_argument("--F33", default="", help="deformed part: override the compressed states (comma list of F33)")
    ap.add_argument("--steps", type=int, default=0, help="override the Lanczos steps")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    mode = "quick" if a.quick else "full"
    cfg = SIZES[mode]
    parts = [p for p in a.parts.split(",") if p]
    bad = [p for p in parts if p not in PARTS]
    if bad:
        ap.error(f"unknown part(s) {', '.join(bad)}; use {', '.join(PARTS)}")
    grids = [int(g) for g in a.grids.split(",") if g]
    contrasts = [float(c) for c in a.contrasts.split(",") if c]
    variants = [v for v in a.variants.split(",") if v]
    if any(v not in VARIANTS for v in variants):
        ap.error(f"variants: {', '.join(VARIANTS)}")
    data = load_json(RESULTS)

    touched = set()

    def save():
        # other runs of this study (other parts, in parallel) may have stored since: merge into theirs
        fresh = load_json(RESULTS)
        fs = fresh.setdefault(mode, {})
        for part in touched:
            if isinstance(sec.get(part), dict) and part in ("counts", "increment", "second", "dense", "lanczos",
                                                            "deformed"):
                fs.setdefault(part, {}).update(sec[part])
            else:
                fs[part] = sec[part]
        store_results(fresh, RESULTS)
        data.clear()
        data.update(fresh)
        write_report(data)

    def log(msg):
        print(msg, flush=True)

    sec = data.setdefault(mode, {})
    if not a.report_only:
        if "symbols" in parts:
            sec["symbols"] = run_symbols(grids or cfg["symbols"], log)
            touched.add("symbols")
            save()
        if "homog" in parts:
            sec["homog"] = run_homog(grids or cfg["homog"], log)
            touched.add("homog")
            save()
        if "counts" in parts:
            for rows in run_counts(grids or cfg["counts"], contrasts or cfg["counts_contrasts"],
                                   cfg["counts_48"] and not grids, log, prev=sec.get("counts")):
                sec["counts"] = rows
                touched.add("counts")
                save()
        if "increment" in parts:
            d = sec.setdefault("increment", {})
            cases = ([(n, 1e2, 0.002) for n in (grids or cfg["increment"])]
                     + [(n, 8e7, 0.02) for n in (grids or cfg["increment"]) if n <= 32])
            for n, c, e in cases:
                key = f"{n}/{c:g}/{e:g}"
                if key in d and "after_first" in d[key]:
                    continue
                if key in d:
                    d[key]["after_first"] = residual_after_first_step(n, c, e)
                    touched.add("increment")
                    save()
                    continue
                d[key] = r = whole_increment(n, c, e)
                r["after_first"] = residual_after_first_step(n, c, e)
                log(f"increment {key}: " + ", ".join(f"{k}@{t:.0e}" for k, t, _ in r["solves"])
                    + f" = {r['krylov']} ({r['seconds']:.0f} s) {r['error']}")
                touched.add("increment")
                save()
        if "second" in parts:
            d = sec.setdefault("second", {})
            for n in grids or cfg["second"]:
                d[str(n)] = r = second_step(n)
                log(f"second n={n}: MINRES {r['minres']} (rtol {r['rtol']:.1e}), b in p {r['p_share']:.2f}, "
                    f"band {r['p_band_share']:.3f}; smallest " + ", ".join(f"{m['theta']:.2e}" for m in r["smallest"][:5])
                    + f" ({r['seconds']:.0f} s)")
                touched.add("second")
                save()
        if "dense" in parts:
            d = sec.setdefault("dense", {})
            for n, c, v in _cases(cfg["dense"], grids, contrasts, variants):
                d[f"{n}/{c:g}/{v}"] = run_dense(n, c, v, log)
                touched.add("dense")
                save()
        if "lanczos" in parts:
            d = sec.setdefault("lanczos", {})
            for n, c, v in _cases(cfg["lanczos"], grids, contrasts, variants):
                d[f"{n}/{c:g}/{v}"] = run_lanczos(n, c, v, a.steps or cfg["lanczos_steps"].get(n, 600), log=log)
                touched.add("lanczos")
                save()
        if "deformed" in parts:
            d = sec.setdefault("deformed", {})
            F33s = [float(f) for f in a.F33.split(",") if f]
            for n, c, F33 in _cases(cfg["deformed"], grids, contrasts, F33s):
                d[f"{n}/{c:g}/{F33:g}"] = run_deformed(n, c, a.steps or cfg["lanczos_steps"].get(n, 1500), F33,
                                                       dense=n in cfg["deformed_dense"], log=log)
                touched.add("deformed")
                save()
    write_report(data)
    print(f"wrote {REPORT}")


if __name__ == "__main__":
    sys.exit(main())
