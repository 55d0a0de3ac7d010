"""Core performance benchmarks of fftmre.

    python -m bench core --quick                 # everything, small sizes (~10-15 min on 2 cores)
    python -m bench core                         # full mode (larger grids, 20 % compression)
    python -m bench core --parts iteration --sizes 128
    python -m bench core --report-only           # regenerate bench/CORE.md from results/core.json

Parts
-----
iteration  time of one MINRES iteration (A x + M r + vector updates) over the time of the FFTs it
           performs, with a split into FFTs, gradient/divergence, constitutive kernels,
           preconditioner kernels and vector work; FFT planning time (cold wisdom).
compile    numba compile time: first call vs second call, with an empty and with the normal cache.
contrast   Newton/Krylov iterations, wall time and P33 versus particle/matrix stiffness contrast.
memory     peak RSS increase of a solve per voxel (fresh subprocess per case): mechanics, + magnetics,
           + viscosity, and both (the fully coupled viscous problem).

Every heavy case runs in its own subprocess (one at a time) so that memory, FFTW wisdom and numba
caches can be controlled and a per-case wall-time cap can be enforced. Results are merged into
bench/results/core.json under the mode ("quick" / "full") and part; bench/CORE.md is regenerated
from that file after every part.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import select
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results", "core.json")
REPORT = os.path.join(HERE, "CORE.md")

MATRIX_MU = 1.03e3  # Pa
CONTRASTS = [1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 8e7]
PARTS = ("iteration", "compile", "contrast", "memory", "threads")
UNIAXIAL_F_GIVEN = [[False, False, False], [True, False, False], [True, True, True]]

MODES = {
    "quick": dict(sizes=[32, 64], contrast_n=16, contrast_strain=0.05, contrast_increments=1,
                  contrast_cap=60.0, memory_sizes=[64],
                  # 16^3 is too small for threads: on the shared 2-core machine a 2-thread numba pool made one
                  # MINRES iteration 5x slower (88 vs 17 ms) than a single thread
                  contrast_env={"NUMBA_NUM_THREADS": "1"}),
    "full": dict(sizes=[32, 64, 128], contrast_n=24, contrast_strain=0.20, contrast_increments=4,
                 contrast_cap=240.0, memory_sizes=[64, 128],
                 contrast_env={}),
}


# ----------------------------------------------------------------------------------------------
# problem set-up (fftmre.cell.build_cell_problem, the set-up fftmre.solve runs)
# ----------------------------------------------------------------------------------------------

def materials_for(contrast, matrix_mu=MATRIX_MU):
    import fftmre
    return [fftmre.Material(mu=matrix_mu, name="matrix"), fftmre.Material(mu=contrast * matrix_mu, name="particle")]


def uniaxial_steps(strain, increments):
    import fftmre
    return [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 1.0 - strain]],
                        P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]], duration=1.0, increments=increments)]


def build_problem(rve, materials, discretization="fe", incompressibility="mixed", penalty=50.0,
                  threads=None, planner=None, particle_split=False, pressure_filter="auto", rigid_particles=False,
                  pressure_stabilisation="auto"):
    """(CellProblem, stress unit sigma0 in Pa) of ``fftmre.solve`` with these options at rest, built by
    the package's own set-up (the pressure filter or the pressure-jump term where it applies, ``solve``'s
    defaults).
    ``rigid_particles`` is False here, unlike ``solve``'s "auto": the studies built on this measure the
    full system's operators (the particles' own degrees of freedom); pass "auto" or True for the
    rigid-body space."""
    import numpy as np
    from fftmre.cell import build_cell_problem

    problem = build_cell_problem(np.asarray(rve.phase), rve.size, materials,
                                 dict(discretization=discretization, incompressibility=incompressibility,
                                      penalty=penalty, threads=threads, planner=planner,
                                      particle_split=particle_split, pressure_filter=pressure_filter,
                                      rigid_particles=rigid_particles,
                                      pressure_stabilisation=pressure_stabilisation))
    return problem, problem.model.scale


def compressed_state(problem, lam=0.9, seed=0):
    """Uniaxial control, Fbar = diag(lam^-1/2, lam^-1/2, lam) (isochoric) plus a small random u."""
    import numpy as np
    free = ~np.array(UNIAXIAL_F_GIVEN)
    problem.set_control(free, np.zeros((3, 3)))
    problem.Fbar = np.diag([lam ** -0.5, lam ** -0.5, lam])
    rng = np.random.default_rng(seed)
    h = min(problem.grid.voxel_size)
    problem.u[...] = 1e-3 * h * rng.standard_normal(problem.u.shape)
    R, info = problem.evaluate(problem.u, problem.p, problem.Fbar)
    return R


# ----------------------------------------------------------------------------------------------
# part 1: time per Krylov iteration vs its FFTs
# ----------------------------------------------------------------------------------------------

class _Profiler:
    """Exclusive wall time per category of nested wrapped calls."""

    def __init__(self):
        self.excl = {}
        self.calls = {}
        self._stack = []

    def wrap(self, cat, fn):
        import functools

        @functools.wraps(fn)  # keeps the signature visible (the Krylov solvers look for an ``out`` keyword)
        def wrapped(*a, **k):
            self._stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                el = time.perf_counter() - t0
                child = self._stack.pop()
                self.excl[cat] = self.excl.get(cat, 0.0) + el - child
                self.calls[cat] = self.calls.get(cat, 0) + 1
                if self._stack:
                    self._stack[-1] += el
        return wrapped


def _record_ffts(problem):
    """The (direction, n_components, scalar, aligned-in, aligned-out) of every FFT call in A x + M r."""
    import numpy as np
    import pyfftw
    g = problem.grid
    log = []
    orig_f, orig_b = g.rfft, g.irfft
    al = pyfftw.simd_alignment

    def isal(a):
        return a is None or a.ctypes.data % al == 0

    def rf(x, out=None):
        log.append(("r2c", 1 if x.ndim == 3 else x.shape[0], x.ndim == 3, isal(x), isal(out)))
        return orig_f(x, out)

    def ib(xh, out=None):
        log.append(("c2r", 1 if xh.ndim == 3 else xh.shape[0], xh.ndim == 3, isal(xh), isal(out)))
        return orig_b(xh, out)

    g.rfft, g.irfft = rf, ib
    from fftmre.solver.krylov import _empty
    v = _empty(problem.size)  # aligned like the Krylov vectors
    v[...] = np.random.default_rng(1).standard_normal(problem.size)
    y, z = _empty(problem.size), _empty(problem.size)
    c0 = g.fft_count
    problem.apply(v, out=y)
    problem.apply_preconditioner(y, out=z)
    count = g.fft_count - c0
    del g.rfft, g.irfft  # back to the class methods
    return log, count


def _fft_floor(grid, log, reps, raw=False):
    """Time ``reps`` repetitions of the recorded FFT sequence on aligned buffers of the same shapes."""
    import numpy as np
    bufs = {}
    rng = np.random.default_rng(2)
    for _, c, scalar, _, _ in log:
        key = (c, scalar)
        if key not in bufs:
            a = grid.empty_real(None if scalar else c)
            a[...] = rng.standard_normal(a.shape)
            b = grid.empty_complex(None if scalar else c)
            grid.rfft(a, b)
            bufs[key] = (a, b)
    ops = []
    for kind, c, scalar, _, _ in log:
        a, b = bufs[(c, scalar)]
        if raw:
            fwd, bwd = grid._plans[c]
            ops.append(fwd.execute if kind == "r2c" else bwd.execute)
        else:
            ops.append((lambda a=a, b=b: grid.rfft(a, b)) if kind == "r2c" else (lambda a=a, b=b: grid.irfft(b, a)))
    if raw:  # raw plans operate on their own internal arrays
        for c in {c for _, c, _, _, _ in log}:
            fwd, bwd = grid._plans[c]
            fwd.input_array[...] = rng.standard_normal(fwd.input_array.shape)
            fwd.execute()
    t0 = time.perf_counter()
    for _ in range(reps):
        for op in ops:
            op()
    t = time.perf_counter() - t0
    finite = all(bool(np.isfinite(a).all()) for a, _ in bufs.values())
    return t, finite


# MINRES's vector traffic per iteration, in vectors of the unknowns (solver/krylov.py _minres_cycle):
# y = y/beta - a r1 with the dot z.y (reads y, r1, z, writes y: 4), y -= c r2 (3), beta^2 = r2.y (2),
# w = (z/oldb - oldeps w1 - delta w2)/gamma and x += phi w (reads w1, w2, z, x, writes w, x: 6)
MINRES_VECTOR_STREAMS = 15


# Flops of fe's fused mechanical operator per voxel (matrix-free incompressible neo-Hookean, no stored
# tangent), counted from fe/fused.py and materials/neohooke.py (an FMA counts as 2): the two
# sum-factorised gradients F and dF 2 x 324, cof(F) : dF 44 and the tangent with the pressure terms 253
# at each of the 8 Gauss points, the divergence 360, the running mean 72, the per-voxel pressure ~30
FE_MECHANICS_FLOPS_PER_VOXEL = 2 * 324 + 8 * (44 + 253) + 360 + 72 + 30


def fma_peak(n=1024, reps=20000):
    """Double-precision FMA throughput (flop/s) numba reaches on its current thread count with the data
    in L1: 8 dependent FMAs per element over an 8 kB array per thread (the loop vectorises across
    elements; the threads work on their own arrays)."""
    import numba
    import numpy as np

    @numba.njit(fastmath={"contract"}, parallel=True)
    def kernel(a, reps):
        s, t = 1.0000001, 1e-9
        for c in numba.prange(a.shape[0]):
            for _ in range(reps):
                for i in range(a.shape[1]):
                    x = a[c, i]
                    x = x * s + t
                    x = x * s + t
                    x = x * s + t
                    x = x * s + t
                    x = x * s + t
                    x = x * s + t
                    x = x * s + t
                    x = x * s + t
                    a[c, i] = x
        return a
    nt = numba.get_num_threads()
    a = np.random.default_rng(0).random((nt, n))
    kernel(a, 1)
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        kernel(a, reps)
        best = min(best, time.perf_counter() - t0)
    return 16 * nt * n * reps / best


def _triad_kernel():
    import numba

    @numba.njit(parallel=True)
    def triad(a, b, c, s):
        """STREAM triad a = b + s c (3 words of traffic per entry)."""
        for i in numba.prange(a.size):
            a[i] = b[i] + s * c[i]
    return triad


def triad_bandwidth(n_doubles=1 << 24, reps=5):
    """Best STREAM-triad bandwidth (bytes/s) over ``reps`` runs on arrays of ``n_doubles`` (128 MB each,
    far beyond the caches), on numba's current thread count. Returns (bandwidth, all run times)."""
    import numpy as np
    triad = _triad_kernel()
    a, b, c = np.zeros(n_doubles), np.ones(n_doubles), np.full(n_doubles, 2.0)
    triad(a, b, c, 3.0)  # compile, first touch
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        triad(a, b, c, 3.0)
        times.append(time.perf_counter() - t0)
    return 3 * 8 * n_doubles / min(times), times


def _operator_bytes(problem):
    """Bytes the Newton operator must stream once per application: the state it reads (nodal u or
    per-point F, mu J^-2/3, the per-voxel pressure terms, stored tangents; under a field also the nodal
    phi or per-point H and the magnetic scalars S) and, per scheme, its own vector traffic. fe (one fused
    pass, mechanical or coupled) reads du, dp (dphi) and writes the result and dc. fourier, mechanical
    (fused): its kernels between the transforms read the gradient's 3 complex components and write 9,
    read and write the 9 real strain components at every point, and read 9 complex and write 3 for the
    divergence. fourier, coupled (the per-point path): the same spectral kernels for u and for phi
    (1 -> 3, 3 -> 1 components), and dF, dP, dH, dB written and read once each. The transforms' own
    traffic is in the FFT time."""
    import numpy as np
    laws = problem.model.voxel_laws(problem.Jbar, problem.p)
    state = sum(a.nbytes for a in laws if isinstance(a, np.ndarray))
    state += (problem._nhc.nbytes if problem._nhc is not None else 0) + problem.dc.nbytes
    coupled = bool(getattr(problem, "has_phi", False))
    if coupled:
        state += problem.magnetic.S.nbytes
    nv, V = problem.nv, problem.size * 8
    if problem._u_lin is not None:  # fe: F (and H) recomputed from the nodal fields
        return state + problem._u_lin.nbytes + (problem._phi_lin.nbytes if coupled else 0) + 2 * V
    nc = problem.grid.shape[0] * problem.grid.shape[1] * (problem.grid.shape[2] // 2 + 1)
    if not coupled:
        return state + problem.F.nbytes + 2 * 12 * nc * 16 + 18 * nv * 8
    return state + problem.F.nbytes + problem.H.nbytes + 2 * (12 + 4) * nc * 16 + 2 * (9 + 9 + 3 + 3) * nv * 8


def _precond_bytes(problem):
    """Bytes of the preconditioner's kernels between its transforms: the displacement block reads and
    writes 3 complex components (and its stored per-frequency tangent, if any); the pressure block
    (diagonal) reads its scaling and r and writes z; the potential's block (under a field) reads and
    writes 1 complex component and reads its per-frequency inverse."""
    pre = problem.precond
    g = problem.grid
    nc = g.shape[0] * g.shape[1] * (g.shape[2] // 2 + 1)
    b = 2 * 3 * nc * 16
    if getattr(pre, "_Kp", None) is not None:
        b += pre._Kp.nbytes
    if problem.has_p:
        b += 3 * problem.nv * 8
    if getattr(problem, "has_phi", False):
        b += 2 * nc * 16 + problem.mprecond.kinv.nbytes
    return b


def _streaming_roofline(parts):
    """The iteration's roofline (s): its FFTs plus every byte it must stream at the triad bandwidth."""
    return parts["fft"] + parts["vectors"] + parts["operator_stream"] + parts["precond_stream"]


def coupled_state(n, discretization, threads=None):
    """The fully coupled problem of bench/studies/coupled_operator.py at its fixed state: SC 20 %, the
    paper's materials (viscous matrix, saturating particles), Fbar = diag(lam^-1/2, lam^-1/2, lam) with
    lam = 0.97 prescribed (the symmetric system MINRES solves), Hbar = (0, 0, 5) H0, random nodal u, phi.
    Returns (problem, -residual)."""
    import warnings
    import numpy as np
    import fftmre
    from fftmre.cell import build_cell_problem
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rve = fftmre.lattice("sc", 0.2, n)
    problem = build_cell_problem(np.asarray(rve.phase), rve.size, list(fftmre.paper_materials()),
                                 dict(discretization=discretization, rigid_particles=False, threads=threads),
                                 magnetic=True)
    problem.model.begin_increment(0.1)
    lam = 0.97
    problem.set_control(np.zeros((3, 3), bool), np.zeros((3, 3)))
    rng = np.random.default_rng(0)
    h = min(problem.grid.voxel_size)
    problem.u[...] = 1e-3 * h * rng.standard_normal(problem.u.shape)
    problem.phi[...] = 0.05 * h * rng.standard_normal(problem.phi.shape)
    problem.Fbar = np.diag([lam ** -0.5, lam ** -0.5, lam])
    problem.Hbar = np.array([0.0, 0.0, 5.0])
    R, _ = problem.evaluate(problem.u, problem.p, problem.Fbar, problem.phi, problem.Hbar)
    return problem, -R


def state_problem(n, discretization, physics="mechanics", contrast=1e3, threads=None):
    """(problem, rhs) of the iteration part: ``"mechanics"`` the compressed SC 20 % lattice at ``contrast``
    (:func:`compressed_state`), ``"coupled"`` :func:`coupled_state`."""
    import fftmre
    if physics == "coupled":
        return coupled_state(n, discretization, threads)
    if physics != "mechanics":
        raise ValueError(f"physics must be 'mechanics' or 'coupled', got {physics!r}")
    problem, _ = build_problem(fftmre.lattice("sc", 0.2, n), materials_for(contrast), discretization,
                               threads=threads)
    return problem, -compressed_state(problem)


def _operator_time_per_call(discretization, physics, n, reps, threads):
    """Exclusive non-FFT time (s) of one operator application on an n^3 problem, best of 3 rounds."""
    import numpy as np
    small, _ = state_problem(n, discretization, physics, threads=threads)
    x = np.random.default_rng(3).standard_normal(small.size)
    y = np.empty(small.size)
    small.apply(x, out=y)
    prof = _Profiler()
    g = small.grid
    for obj, name in ((g, "rfft"), (g, "irfft")):
        setattr(obj, name, prof.wrap("fft", getattr(obj, name)))
    apply = prof.wrap("operator", small.apply)
    best = math.inf
    for _ in range(3):
        prof.excl.clear()
        for _ in range(reps):
            apply(x, out=y)
        best = min(best, prof.excl.get("operator", math.inf) / reps)
    return best, small.nv


def operator_compute_floor(discretization, physics="mechanics", sizes=None, reps=30, threads=None):
    """Time per voxel (s) of the operator's non-FFT work with its data in cache: the same problem on two
    small grids (12^3 and 20^3 mechanical, 0.3-3 MB; 8^3 and 12^3 coupled, 2.6-9 MB: inside this
    machine's 32 MB L3), the operator timed exclusive of the FFTs; the slope between the two sizes drops
    the per-call cost. The arithmetic floor of the operator, whatever the memory system. Returns
    (seconds per voxel, per-call overhead in s)."""
    if sizes is None:
        sizes = (8, 12) if physics == "coupled" else (12, 20)
    (t0, n0), (t1, n1) = (_operator_time_per_call(discretization, physics, n, reps, threads) for n in sizes)
    slope = (t1 - t0) / (n1 - n0)
    return slope, t0 - slope * n0


def iteration_case(n, discretization, iters=None, rounds=3, contrast=1e3, threads=None, physics="mechanics"):
    """Worker: part 1 at one grid size, discretization and physics (:func:`state_problem`). Returns a dict."""
    import numba
    import numpy as np
    from fftmre.solver.krylov import minres

    if iters is None:
        iters = {16: 30, 24: 20, 32: 12, 48: 10, 64: 8, 96: 6, 128: 5}.get(n, 5)
    t0 = time.perf_counter()
    if threads:
        numba.set_num_threads(int(threads))
    problem, b = state_problem(n, discretization, physics, contrast, threads)
    t_build = time.perf_counter() - t0  # the state's first evaluate included
    g = problem.grid
    plan_time = g.plan_time
    t_eval = None  # inside the build (state_problem evaluates the state)
    log, count = _record_ffts(problem)
    M = problem.apply_preconditioner
    stamps = []

    def A(x, out=None):  # timestamps at every operator call: the steady-state iteration time
        stamps.append((time.perf_counter(), time.process_time()))
        return problem.apply(x, out=out)
    # warm-up (compilation / cache load, first-touch of pages)
    minres(A, b, M, rtol=0.0, maxiter=2)
    _fft_floor(g, log, 1)
    it_times, floor_times, raw_times, ratios, n_its, call_times = [], [], [], [], [], []
    cpu_ratios = []  # the same ratio in process CPU time: robust to other load on one thread
    finite = True
    for _ in range(rounds):  # interleaved so that both see the same machine load
        stamps.clear()
        t0 = time.perf_counter()
        x, kinfo = minres(A, b, M, rtol=0.0, maxiter=iters)
        call_times.append((time.perf_counter() - t0) / max(kinfo.iterations, 1))
        # the k iterations call A at stamps[0..k-1] (then once more for the final true residual):
        # from the first to the k-th call is k - 1 whole iterations, without the per-call set-up
        # (fresh vectors, the initial and final residuals), which a solve of hundreds of iterations
        # amortizes and a 5-iteration timing would not
        k = kinfo.iterations
        steady = k - 1
        t_it = (stamps[k - 1][0] - stamps[0][0]) / steady
        c_it = stamps[k - 1][1] - stamps[0][1]
        c0 = time.process_time()
        t_fl, fin = _fft_floor(g, log, steady)
        cpu_ratios.append(c_it / max(time.process_time() - c0, 1e-9))
        t_fl /= steady
        t_raw, _ = _fft_floor(g, log, steady, raw=True)
        t_raw /= steady
        finite &= fin
        it_times.append(t_it)
        floor_times.append(t_fl)
        raw_times.append(t_raw)
        ratios.append(t_it / t_fl)
        n_its.append(k)
    # roofline: the FFT floor plus every stream at the bandwidth of a triad measured in this process,
    # the operator at the larger of its stream time and its in-cache (arithmetic) time
    bw, bw_times = triad_bandwidth()
    V = problem.size * 8
    op_bytes, pre_bytes = _operator_bytes(problem), _precond_bytes(problem)
    peak = fma_peak()
    flops = FE_MECHANICS_FLOPS_PER_VOXEL if (discretization == "fe" and physics == "mechanics") else None
    per_voxel, per_call = operator_compute_floor(discretization, physics, threads=threads)
    t_op_compute = per_voxel * g.n_voxels
    roof_parts = {"fft": float(np.median(floor_times)),
                  "vectors": MINRES_VECTOR_STREAMS * V / bw, "operator_stream": op_bytes / bw,
                  "operator_compute": t_op_compute, "precond_stream": pre_bytes / bw,
                  "operator_flops_roof": flops * g.n_voxels / peak if flops else None}
    roofline = _streaming_roofline(roof_parts)
    A = problem.apply
    # instrumented run: exclusive time per category
    prof = _Profiler()
    saved = {}
    targets = [(g, "rfft", "fft"), (g, "irfft", "fft"),
               (problem.disc, "gradient", "grad_div"), (problem.disc, "divergence", "grad_div"),
               (problem.disc, "mean", "mean"), (problem.model, "tangent_apply", "constitutive"),
               (problem.disc, "fused_apply", "fused"), (problem.disc, "fused_coupled_apply", "fused"),
               (problem.precond, "apply_u", "precond_kernel"), (problem.precond, "apply_p", "precond_kernel")]
    targets = [t for t in targets if hasattr(t[0], t[1])]
    for obj, name, cat in targets:
        saved[(id(obj), name)] = obj
        setattr(obj, name, prof.wrap(cat, getattr(obj, name)))
    Aw = prof.wrap("operator_glue", A)
    Mw = prof.wrap("operator_glue", M)
    t0 = time.perf_counter()
    _, kinfo = minres(Aw, b, Mw, rtol=0.0, maxiter=iters)
    t_prof = time.perf_counter() - t0
    for obj, name, cat in targets:
        delattr(obj, name)
    k = max(kinfo.iterations, 1)
    split = {c: v / k for c, v in prof.excl.items()}
    split["minres_updates"] = t_prof / k - sum(split.values())
    split["vector_work"] = split["minres_updates"] + split.get("operator_glue", 0.0)
    med = lambda a: float(np.median(a))  # noqa: E731
    nbytes_vec = problem.size * 8
    return {
        "n": n, "discretization": discretization, "physics": physics,
        "contrast": contrast if physics == "mechanics" else "paper", "voxels": g.n_voxels,
        "unknowns": problem.size, "fft_threads": g.threads, "numba_threads": numba.get_num_threads(),
        "iterations_per_round": n_its, "rounds": rounds,
        "t_iteration": med(it_times), "t_fft_floor": med(floor_times), "t_fft_raw": med(raw_times),
        "ratio": med(ratios), "ratio_all": ratios, "ratio_raw": med(it_times) / med(raw_times),
        "ratio_cpu": med(cpu_ratios), "ratio_cpu_all": cpu_ratios,
        "t_iteration_all": it_times, "t_fft_floor_all": floor_times,
        "t_per_call_iteration": med(call_times), "timing": "steady state (first to last operator call)",
        "fft_components_per_iteration": count, "fft_calls": [list(x[:3]) for x in log],
        "fft_misaligned_calls": [list(x) for x in log if not (x[3] and x[4])],
        "floor_buffers_finite": finite,
        "split": split, "t_iteration_instrumented": t_prof / k, "split_calls_per_iteration":
            {c: v / k for c, v in prof.calls.items()},
        "fused": bool(getattr(problem, "fused", False)), "planner": g.planner,
        "plan_time": plan_time, "build_time": t_build, "first_evaluate_time": t_eval,
        "vector_bytes": nbytes_vec, "fft_in_iteration_over_floor": split.get("fft", 0.0) / med(floor_times)
        / (prof.calls.get("fft", 0) / k / max(len(log), 1)),
        "loadavg": os.getloadavg(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS", ""),
        "threads_setting": int(threads) if threads else "default",
        "bandwidth": bw, "bandwidth_runs": bw_times, "roofline": roofline, "roofline_parts": roof_parts,
        "roofline_bytes": {"vectors": MINRES_VECTOR_STREAMS * V, "operator": op_bytes, "precond": pre_bytes},
        "ratio_roofline": float(np.median(it_times)) / roofline, "operator_call_overhead": per_call,
        "fma_peak": peak, "operator_flops_per_voxel": flops,
    }


def threads_case(n, discretization, counts=(1, 2), rounds=5, iters=None, contrast=1e3):
    """Worker: time per MINRES iteration on each thread count, interleaved in one process (one problem
    per count, its FFT plans on that many threads, numba switched per call), so that the machine's drift
    hits every count alike; the speed-up is taken per round. BLAS stays on one thread, as in solve."""
    import numba
    import numpy as np
    import fftmre
    from fftmre.grid import default_thread_count
    from fftmre.solver.krylov import minres

    if iters is None:
        iters = {16: 40, 24: 30, 32: 25, 48: 15, 64: 12, 96: 8, 128: 6}.get(n, 6)
    rve = fftmre.lattice("sc", 0.2, n)
    mats = materials_for(contrast)
    cases = {}
    for c in counts:
        numba.set_num_threads(c)
        pb, _ = build_problem(rve, mats, discretization, threads=c)
        b = -compressed_state(pb)
        minres(pb.apply, b, pb.apply_preconditioner, rtol=0.0, maxiter=2)  # warm-up
        cases[c] = (pb, b)
    times = {c: [] for c in counts}
    for _ in range(rounds):
        for c in counts:
            numba.set_num_threads(c)
            pb, b = cases[c]
            stamps = []

            def A(x, out=None, pb=pb):
                stamps.append(time.perf_counter())
                return pb.apply(x, out=out)
            _, info = minres(A, b, pb.apply_preconditioner, rtol=0.0, maxiter=iters)
            k = info.iterations
            times[c].append((stamps[k - 1] - stamps[0]) / (k - 1))
    bw = {}
    for c in counts:  # the memory system's own gain from more threads: the bound of every streaming part
        numba.set_num_threads(c)
        bw[c] = triad_bandwidth(reps=3)[0]
    base = counts[0]
    speedup = {c: [tb / tc for tb, tc in zip(times[base], times[c])] for c in counts}
    return {"n": n, "discretization": discretization, "counts": list(counts), "rounds": rounds,
            "iterations": iters, "t_iteration": {str(c): float(np.median(times[c])) for c in counts},
            "t_iteration_all": {str(c): times[c] for c in counts},
            "speedup": {str(c): float(np.median(speedup[c])) for c in counts},
            "speedup_all": {str(c): speedup[c] for c in counts},
            "triad_bandwidth": {str(c): bw[c] for c in counts},
            "default_threads": default_thread_count(n ** 3, numba.config.NUMBA_NUM_THREADS), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
            "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS", ""), "loadavg": os.getloadavg()}


def run_threads(mode, cfg, command):
    rows = []
    for n in cfg.get("thread_sizes", (16, 32, 64, 128)):
        for disc in ("fe", "fourier"):
            _say(f"[threads] {n}^3 {disc} ...")
            res, status, err = _run_worker("threads", {"n": n, "discretization": disc},
                                           env={"OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}, timeout=1200)
            if res:
                rows.append(res[0])
                _say(f"  speed-up 2 vs 1 thread: {res[0]['speedup'].get('2', float('nan')):.2f}")
            else:
                rows.append({"n": n, "discretization": disc, "error": status + ": " + err})
                _say(f"  failed: {status}\n{err}")
    return {"command": command, "rows": rows}


def _report_threads(sec):
    L = [f"Command: `{sec['command']}`", "",
         "SC 20 %, contrast 1e3, the iteration part's MINRES problem; per thread count one problem (FFT plans on "
         "that many threads, numba switched per call), the counts interleaved in 5 rounds in one process; "
         "t_it = steady-state time per iteration (median); speed-up = t_it(1) / t_it(2) per round (median, "
         "and every round). BLAS on one thread and OMP_WAIT_POLICY=PASSIVE (what fftmre.solve and `import "
         "fftmre` set). `solve's default`: the count fftmre.solve picks for this grid (all cores from 48^3, "
         "one below: fftmre.grid.PARALLEL_MIN_VOXELS). Target (issue #23): 2 threads >= 1.6x at 64^3 and 128^3; at "
         "smaller grids the default is the faster count (1 thread where 2 are not faster).", ""]
    rows = []
    for r in sec["rows"]:
        if "error" in r:
            rows.append([f"{r['n']}^3", r["discretization"], "-", "-", "-", "-", r["error"][:120], "-"])
            continue
        sp = r["speedup"].get("2")
        if r["n"] >= 64:
            target = "yes" if sp >= 1.6 else "**no**"
        else:  # small grids: met when the default is the faster count (within the rounds' noise)
            target = "yes" if (sp >= 0.95 if r["default_threads"] > 1 else sp <= 1.15) else "**no**"
        rows.append([f"{r['n']}^3", r["discretization"], _f(r["t_iteration"]["1"] * 1e3, ".2f"),
                     _f(r["t_iteration"]["2"] * 1e3, ".2f"), _f(sp, ".2f"),
                     " / ".join(_f(x, ".2f") for x in r["speedup_all"]["2"]), target,
                     str(r["default_threads"]),
                     _f(r["triad_bandwidth"]["2"] / r["triad_bandwidth"]["1"], ".2f") if "triad_bandwidth" in r
                     else "-"])
    L.append(_table(["grid", "disc.", "t_it 1 thread (ms)", "t_it 2 threads (ms)", "speed-up", "per round",
                     "target met", "solve's default", "triad bandwidth 2 / 1 threads"], rows))
    L += ["", "The last column bounds every part of the iteration that streams memory (vector updates, the "
          "transforms' passes, fourier's pointwise kernels): two cores of this machine share one memory "
          "system, so only the arithmetic (fe's element loop, 1.7x on 2 threads in cache) can gain the full "
          "factor."]
    return L


def compile_case(discretization, n=16, physics="mechanics"):
    """Worker: first vs second call of every kernel an iteration uses (numba compile or cache load).

    ``physics="coupled"``: first vs second whole solve of a fully coupled viscous problem (stress-free
    SC 20 % under a 20 mT ramp, paper materials, 8^3, one increment), which adds the magnetic and
    coupled kernels, GMRES and the stress measure's derivative to the mechanical ones."""
    import numpy as np
    import fftmre
    t_imp = time.perf_counter()
    if physics == "coupled":
        from fftmre import Step
        rve = fftmre.lattice("sc", 0.2, 8)
        step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]],
                    b=[0, 0, 0.02], duration=0.05, increments=1)
        out = {"discretization": discretization, "n": 8, "physics": physics}
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            fftmre.solve(rve, list(fftmre.paper_materials()), [step], discretization=discretization, threads=1)
            times.append(time.perf_counter() - t0)
        out["solve"] = {"first": times[0], "second": times[1]}
        out["total_first_minus_second"] = times[0] - times[1]
        out["wall"] = time.perf_counter() - t_imp
        return out
    rve = fftmre.lattice("sc", 0.2, n)
    mats = materials_for(1e3)
    out = {"discretization": discretization, "n": n}
    t0 = time.perf_counter()
    problem, _ = build_problem(rve, mats, discretization, planner="estimate")
    out["build"] = time.perf_counter() - t0
    free = ~np.array(UNIAXIAL_F_GIVEN)
    problem.set_control(free, np.zeros((3, 3)))
    problem.Fbar = np.diag([0.9 ** -0.5, 0.9 ** -0.5, 0.9])
    v = np.random.default_rng(0).standard_normal(problem.size)
    for label, fn in [("evaluate", lambda: problem.evaluate(problem.u, problem.p, problem.Fbar)),
                      ("apply", lambda: problem.apply(v)),
                      ("apply_preconditioner", lambda: problem.apply_preconditioner(v))]:
        t0 = time.perf_counter()
        fn()
        t1 = time.perf_counter()
        fn()
        t2 = time.perf_counter()
        out[label] = {"first": t1 - t0, "second": t2 - t1}
    out["total_first_minus_second"] = sum(out[k]["first"] - out[k]["second"]
                                          for k in ("evaluate", "apply", "apply_preconditioner"))
    out["wall"] = time.perf_counter() - t_imp
    return out


# ----------------------------------------------------------------------------------------------
# part 2: contrast sweep
# ----------------------------------------------------------------------------------------------

def contrast_case(n, contrast, discretization, incompressibility, strain, increments, max_krylov=3000,
                  max_cutbacks=2, tol=1e-8):
    import numpy as np
    import fftmre
    rve = fftmre.lattice("sc", 0.2, n)
    mats = materials_for(contrast)
    steps = uniaxial_steps(strain, increments)
    formulation, _, variant = incompressibility.partition("+")
    rec = {"n": n, "contrast": contrast, "discretization": discretization, "incompressibility": incompressibility,
           "strain": strain, "increments": increments, "max_krylov": max_krylov, "max_cutbacks": max_cutbacks,
           "tol": tol}
    t0 = time.perf_counter()
    try:
        res = fftmre.solve(rve, mats, steps, discretization=discretization, incompressibility=formulation,
                           tol=tol, max_krylov=max_krylov, max_cutbacks=max_cutbacks,
                           particle_split=variant == "split")
        rec["converged"] = True
        rec["error"] = ""
    except fftmre.ConvergenceError as e:
        res = e.result
        rec["converged"] = False
        rec["error"] = str(e)
    except Exception as e:  # a crash is a result too
        rec.update(converged=False, error=f"{type(e).__name__}: {e}", wall=time.perf_counter() - t0)
        return rec
    rec["wall"] = time.perf_counter() - t0
    rec["accepted_increments"] = int(res.n_increments)
    rec["newton"] = int(np.sum(res.newton_iterations))
    rec["krylov"] = int(np.sum(res.krylov_iterations))
    rec["cutbacks"] = int(np.sum(res.cutbacks))
    rec["P33"] = float(res.P[-1][2, 2]) if len(res.P) else None
    rec["F33"] = float(res.F[-1][2, 2]) if len(res.F) else None
    rec["F11"] = float(res.F[-1][0, 0]) if len(res.F) else None
    rec["max_J_error"] = float(res.max_J_error[-1]) if len(res.max_J_error) else None
    rec["setup_time"] = res.info.get("setup_time")
    rec["plan_time"] = res.info.get("plan_time")
    rec["krylov_cap"] = res.info.get("krylov_cap")
    rec["loadavg"] = os.getloadavg()
    import numba
    rec["numba_threads"] = numba.get_num_threads()
    return rec


def contrast_series(spec):
    """Worker: one (discretization, incompressibility) series; prints one JSON line per case."""
    cap = spec["cap"]
    for c in spec["contrasts"]:
        rec = contrast_case(spec["n"], c, spec["discretization"], spec["incompressibility"], spec["strain"],
                            spec["increments"], spec.get("max_krylov", 3000), spec.get("max_cutbacks", 2),
                            spec.get("tol", 1e-8))
        print("RESULT " + json.dumps(rec), flush=True)
        if not rec["converged"] or rec["wall"] > cap:
            break


# ----------------------------------------------------------------------------------------------
# part 3: memory
# ----------------------------------------------------------------------------------------------

def _vmrss_kb():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


MEMORY_PHYSICS = ("mechanics", "magnetics", "viscous", "coupled")


def _memory_problem(physics, strain):
    """Materials and steps of the memory part: mechanics = the 5 % compression at contrast 1e3; magnetics adds
    the paper's particle magnetization under b = 15 mT (stress free); viscous gives the matrix the paper's
    Maxwell branch; coupled is both (the fully coupled viscous problem)."""
    import fftmre
    mag = physics in ("magnetics", "coupled")
    visc = physics in ("viscous", "coupled")
    matrix = fftmre.Material(mu=MATRIX_MU, mu_v=1.52e3 if visc else 0.0, tau_v=0.22e3, name="matrix")
    particle = fftmre.Material(mu=1e3 * MATRIX_MU, chi=30.0 if mag else 0.0, mu0_ms=2.5, name="particle")
    if mag:
        steps = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]],
                             P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]], b=[0, 0, 0.015], duration=0.02,
                             increments=1)]
    else:
        steps = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 1.0 - strain]],
                             P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]], duration=0.02 if visc else 1.0,
                             increments=1)]
    return [matrix, particle], steps


def memory_case(n, discretization, incompressibility="mixed", strain=0.05, max_newton=1, max_krylov=20,
                physics="mechanics"):
    """Worker: peak RSS increase of a (bounded) solve over the RSS before it, in a fresh process."""
    import gc
    import resource
    import tracemalloc
    import numpy as np
    import fftmre
    mats, steps = _memory_problem(physics, strain)
    # warm-up on a tiny grid: numba kernels loaded/compiled, FFTW imported, before the baseline
    try:
        fftmre.solve(fftmre.lattice("sc", 0.2, 8), mats, steps, discretization=discretization,
                     incompressibility=incompressibility, tol=1e-6)
    except fftmre.ConvergenceError:
        pass
    rve = fftmre.lattice("sc", 0.2, n)
    phase_bytes = np.asarray(rve.phase).nbytes
    gc.collect()
    rss0 = _vmrss_kb()
    hwm0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # where the bytes are: the live arrays at the 15th operator call (inside the Krylov solve, the peak)
    from fftmre.solver import increment
    snap, calls = [], [0]
    orig_apply = increment.CellProblem.apply

    def apply(self, *a, **k):
        calls[0] += 1
        if calls[0] == min(15, max_krylov):
            snap.append(tracemalloc.take_snapshot())
        return orig_apply(self, *a, **k)
    increment.CellProblem.apply = apply
    tracemalloc.start(12)
    t0 = time.perf_counter()
    converged, err = True, ""
    try:
        res = fftmre.solve(rve, mats, steps, discretization=discretization, incompressibility=incompressibility,
                           tol=1e-8, max_newton=max_newton, max_krylov=max_krylov, max_cutbacks=0)
        newton, krylov = int(res.newton_iterations.sum()), int(res.krylov_iterations.sum())
    except fftmre.ConvergenceError as e:
        converged, err = False, str(e).split(". The result")[0]
        newton, krylov = None, None
    wall = time.perf_counter() - t0
    _, tpeak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    increment.CellProblem.apply = orig_apply
    hwm1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    nv = n ** 3
    breakdown = _memory_breakdown(snap[0], nv) if snap else []
    return {"n": n, "discretization": discretization, "physics": physics, "incompressibility": incompressibility,
            "voxels": nv,
            "rss_before_kb": rss0, "hwm_before_kb": hwm0, "hwm_after_kb": hwm1,
            "rss_increase_bytes": (hwm1 - rss0) * 1024, "bytes_per_voxel_rss": (hwm1 - rss0) * 1024 / nv,
            "tracemalloc_peak_bytes": tpeak, "bytes_per_voxel_tracemalloc": tpeak / nv,
            "phase_map_bytes": phase_bytes, "wall": wall, "solve_completed": converged, "stop_reason": err,
            "max_newton": max_newton, "max_krylov": max_krylov, "newton": newton, "krylov": krylov,
            "breakdown": breakdown}


def _memory_breakdown(snapshot, nv, floor=16.0):
    """Live bytes per voxel by allocating place in fftmre (its two innermost frames: the allocating line
    and its caller, since the first is often a buffer helper), largest first; places under ``floor``
    B/voxel are summed into one "other" entry."""
    acc = {}
    for st in snapshot.statistics("traceback"):
        frames = [f for f in st.traceback if "/fftmre/" in f.filename.replace("\\", "/")][-2:]  # oldest first
        key = " <- ".join(f"{f.filename.replace(chr(92), '/').split('/fftmre/')[-1]}:{f.lineno}"
                          for f in reversed(frames)) or "outside fftmre"
        acc[key] = acc.get(key, 0) + st.size
    import linecache
    rows = sorted(((k, v / nv) for k, v in acc.items()), key=lambda kv: -kv[1])
    code = {}
    for st in snapshot.statistics("traceback"):  # the caller's source line says what the array is
        frames = [f for f in st.traceback if "/fftmre/" in f.filename.replace("\\", "/")][-2:]
        if frames:
            code[" <- ".join(f"{f.filename.replace(chr(92), '/').split('/fftmre/')[-1]}:{f.lineno}"
                             for f in reversed(frames))] = linecache.getline(frames[0].filename, frames[0].lineno).strip()
    big = [[k, round(v, 1), code.get(k, "")] for k, v in rows if v >= floor]
    rest = sum(v for _, v in rows if v < floor)
    return big + ([["other (lines under %g B/voxel)" % floor, round(rest, 1)]] if rest else [])


# ----------------------------------------------------------------------------------------------
# subprocess plumbing
# ----------------------------------------------------------------------------------------------

def worker_main(argv):
    kind, spec = argv[0], json.loads(argv[1])
    if kind == "iteration":
        out = iteration_case(**spec)
    elif kind == "compile":
        out = compile_case(**spec)
    elif kind == "memory":
        out = memory_case(**spec)
    elif kind == "threads":
        out = threads_case(**spec)
    elif kind == "contrast":
        contrast_series(spec)
        return 0
    else:
        raise SystemExit(f"unknown worker {kind}")
    print("RESULT " + json.dumps(out), flush=True)
    return 0


def _run_worker(kind, spec, env=None, timeout=None):
    """Run one worker subprocess; returns (list of RESULT dicts, status, stderr tail)."""
    cmd = [sys.executable, "-m", "bench", "_worker", kind, json.dumps(spec)]
    e = dict(os.environ)
    e.update(env or {})
    proc = subprocess.Popen(cmd, cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = proc.communicate(timeout=timeout)
    results = [json.loads(l[7:]) for l in out.splitlines() if l.startswith("RESULT ")]
    status = "ok" if proc.returncode == 0 else f"exit code {proc.returncode}"
    return results, status, err[-2000:]


def _run_series(spec, cap, env=None):
    """Run a contrast series worker, killing it when one case runs past ``cap`` seconds."""
    cmd = [sys.executable, "-m", "bench", "_worker", "contrast", json.dumps(spec)]
    e = dict(os.environ)
    e.update(env or {})
    proc = subprocess.Popen(cmd, cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            bufsize=1)
    results = []
    t_case = time.perf_counter()
    killed = None
    while True:
        left = cap + 30.0 - (time.perf_counter() - t_case)  # +30 s: process start, imports, set-up
        if left <= 0:
            killed = spec["contrasts"][len(results)]
            proc.kill()  # the worker this function started, by its handle
            break
        r, _, _ = select.select([proc.stdout], [], [], min(left, 5.0))
        if not r:
            continue
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("RESULT "):
            rec = json.loads(line[7:])
            results.append(rec)
            _say(f"  {rec['discretization']:7s} {rec['incompressibility']:7s} contrast {rec['contrast']:.0e}: "
                 f"{'ok ' if rec['converged'] else 'FAIL'} newton {rec.get('newton')} krylov {rec.get('krylov')} "
                 f"{rec['wall']:.1f} s P33 {rec.get('P33')}")
            t_case = time.perf_counter()
    proc.wait()
    err = proc.stderr.read()[-2000:]
    return results, killed, err, proc.returncode


def _merge_cases(prev, new, rerun):
    """Series ``new`` (only the contrasts ``rerun``) merged into the same series of section ``prev``:
    its rows replace those contrasts, the other rows (and cap kills) are kept, each row with the command
    and cap that made it; skips, the reference contrast and the P33 errors are recomputed."""
    old = next((o for o in prev.get("series", []) if o["discretization"] == new["discretization"]
                and o["incompressibility"] == new["incompressibility"]), None)
    if old is None:
        return new
    for r in new["cases"]:
        r.setdefault("command", new["command"])
        r.setdefault("cap", new["cap"])
    kept = [dict(r, command=r.get("command", old.get("command")), cap=r.get("cap", old.get("cap")))
            for r in old["cases"] if r["contrast"] not in rerun]
    cases = sorted(kept + new["cases"], key=lambda r: r["contrast"])
    kills = {c: cap for c, cap in old.get("kills", {}).items()} if old.get("kills") else \
        ({f"{old['killed']:g}": old.get("cap")} if old.get("killed") is not None else {})
    kills = {c: cap for c, cap in kills.items() if float(c) not in rerun}
    if new["killed"] is not None:
        kills[f"{new['killed']:g}"] = new["cap"]
    done = {r["contrast"] for r in cases} | {float(c) for c in kills}
    conv = [r for r in cases if r["converged"] and r.get("P33") is not None]
    ref = max(conv, key=lambda r: r["contrast"]) if conv else None
    for r in cases:
        r.pop("P33_rel_error_vs_ref", None)
        if ref is not None and r.get("P33") is not None and r["converged"]:
            r["P33_rel_error_vs_ref"] = r["P33"] / ref["P33"] - 1.0
    stale = [f"contrast {c:g} " for c in rerun]  # the old run's word on a contrast run again is void
    notes = [n for n in (old.get("note") or "").split("; ") if n and not any(t in n + " " for t in stale)]
    notes += [new["note"]] if new["note"] else []
    return dict(new, cases=cases, killed=min((float(c) for c in kills), default=None), kills=kills,
                skipped=[c for c in CONTRASTS if c not in done], note="; ".join(notes),
                reference_contrast=ref["contrast"] if ref else None, command=None, cap=None)


def _say(msg):
    print(msg, flush=True)


# ----------------------------------------------------------------------------------------------
# orchestration
# ----------------------------------------------------------------------------------------------

def load_json(path):
    """A benchmark's results file ({} when it does not exist yet)."""
    if os.path.exists(path):
        with open(path) as fh:
            return json.load(fh)
    return {}


def store_json(data, path, default=None):
    """Write a results file atomically, so that an interrupted run never leaves half a file
    (``default``: json's converter for values it cannot write)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(data, fh, indent=1, default=default)
    os.replace(tmp, path)


def git_commit():
    """The short hash of the checkout's HEAD ("" outside a git checkout)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True).stdout.strip()
    except OSError:
        return ""


def load_rows(path):
    """The list of result rows a study keeps in ``path`` ([] before its first run)."""
    rows = load_json(path)
    return rows if isinstance(rows, list) else []


def store_row(path, row, key):
    """Replace the row of ``path`` whose ``key(row)`` matches this one's (or add it), atomically."""
    rows = [r for r in load_rows(path) if key(r) != key(row)]
    rows.append(row)
    store_json(sorted(rows, key=key), path)


def store_results(data, path):
    """Stamp a results dict with the machine and date ("_meta") and store it (:func:`store_json`)."""
    data["_meta"] = {"machine": _machine(), "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    store_json(data, path)


def write_markdown(lines, path, meta=None):
    """Write a report page from its lines, with the machine and date of ``meta`` (a results file's
    "_meta": {"machine", "date"}) as its last line."""
    lines = list(lines)
    if meta:
        lines += [f"Machine: {meta.get('machine', '')}; {meta.get('date', '')}.", ""]
    with open(path, "w") as fh:
        fh.write("\n".join(lines))


def machine_line(mach):
    """One report line describing the machine and versions a result was measured with."""
    return (f"Machine: {mach.get('cpu', '?')}, {mach.get('cores', '?')} cores; Python {mach.get('python')}, "
            f"numpy {mach.get('numpy')}, numba {mach.get('numba')}; fftmre commit {mach.get('commit')}"
            f"{' (plus uncommitted changes in fftmre/)' if mach.get('fftmre_dirty') else ''}; run {mach.get('date')}.")


def md_table(header, rows):
    """A markdown table (one string) from a header and rows of printable cells."""
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _load():
    return load_json(RESULTS)


def _save(data):
    store_json(data, RESULTS)


def _machine():
    import numba
    import numpy
    try:
        import pyfftw
        fftw = pyfftw.__version__
    except Exception:  # pragma: no cover
        fftw = None
    cpu = ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((l.split(":", 1)[1].strip() for l in fh if l.startswith("model name")), "")
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "fftmre"], cwd=ROOT, capture_output=True,
                                    text=True).stdout.strip())
    except OSError:
        commit, dirty = "", None
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {"cpu": cpu, "cores": os.cpu_count(), "load_average_at_start": load, "python": platform.python_version(),
            "numpy": numpy.__version__, "numba": numba.__version__, "pyfftw": fftw, "commit": commit,
            "fftmre_dirty": dirty, "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def run_iteration(mode, cfg, command):
    rows = []
    threads = cfg.get("threads")
    for n in cfg["sizes"]:
        cache = tempfile.mkdtemp(prefix="fftmre-bench-wisdom-")
        try:
            for disc in ("fe", "fourier"):
                _say(f"[iteration] {n}^3 {disc} threads {threads or 'default'} ...")
                t0 = time.perf_counter()
                spec = {"n": n, "discretization": disc}
                if threads:
                    spec["threads"] = threads
                if cfg.get("physics", "mechanics") != "mechanics":
                    spec["physics"] = cfg["physics"]
                # numpy's BLAS (the Krylov dot products) on one thread, as fftmre.solve runs it: its
                # spinning threads would take the cores numba's parallel operator needs
                env = {"FFTMRE_CACHE": cache, "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
                res, status, err = _run_worker("iteration", spec, env=env, timeout=900)
                if res:
                    r = res[0]
                    r["plan_cold"] = disc == "fe"  # first grid of this size with an empty wisdom cache
                    rows.append(r)
                    _say(f"  t_it {r['t_iteration'] * 1e3:.1f} ms, FFT floor {r['t_fft_floor'] * 1e3:.1f} ms, "
                         f"ratio {r['ratio']:.2f}, plan {r['plan_time']:.2f} s ({time.perf_counter() - t0:.0f} s)")
                else:
                    rows.append({"n": n, "discretization": disc, "error": status + ": " + err,
                                 "threads_setting": threads or "default",
                                 "physics": cfg.get("physics", "mechanics")})
                    _say(f"  failed: {status}\n{err}")
        finally:
            shutil.rmtree(cache, ignore_errors=True)
    return {"command": command, "rows": rows}


def run_compile(mode, cfg, command):
    rows = []
    for cache_kind in ("empty", "warm"):
        for disc, physics in (("fe", "mechanics"), ("fourier", "mechanics"), ("fe", "coupled")):
            tmp = tempfile.mkdtemp(prefix="fftmre-bench-numba-") if cache_kind == "empty" else None
            env = {"NUMBA_CACHE_DIR": tmp} if tmp else {}
            _say(f"[compile] {disc} {physics}, {cache_kind} numba cache ...")
            try:
                res, status, err = _run_worker("compile", {"discretization": disc, "physics": physics}, env=env,
                                               timeout=900)
            finally:
                if tmp:
                    shutil.rmtree(tmp, ignore_errors=True)
            if res:
                r = res[0]
                r["cache"] = cache_kind
                rows.append(r)
                _say(f"  first-second {r['total_first_minus_second']:.2f} s")
            else:
                rows.append({"discretization": disc, "physics": physics, "cache": cache_kind,
                             "error": status + ": " + err})
                _say(f"  failed: {status}\n{err}")
    return {"command": command, "rows": rows}


# "+split": the same with particle_split=True (the preconditioner for near-rigid particles under large strain)
SERIES = ("fe/mixed", "fe/penalty", "fourier/mixed", "fourier/penalty", "fe/mixed+split")
DEFAULT_SERIES = SERIES[:4]


def run_contrast(mode, cfg, command):
    series = []
    cap = cfg["contrast_cap"]
    for name in cfg.get("contrast_series", DEFAULT_SERIES):
        disc, inc = name.split("/")
        _say(f"[contrast] {disc} {inc} {cfg['contrast_n']}^3 ...")
        spec = {"n": cfg["contrast_n"], "contrasts": cfg.get("contrasts", CONTRASTS), "discretization": disc,
                "incompressibility": inc,
                "strain": cfg["contrast_strain"], "increments": cfg["contrast_increments"], "cap": cap,
                "max_krylov": 3000, "max_cutbacks": 2, "tol": 1e-8}
        res, killed, err, rc = _run_series(spec, cap, cfg.get("contrast_env"))
        done = {r["contrast"] for r in res}
        skipped = [c for c in CONTRASTS if c not in done and c != killed]
        note = ""
        if killed is not None:
            note = f"killed at contrast {killed:g} after the {cap:.0f} s cap"
        elif rc != 0:
            note = f"worker exit code {rc}: {err[-500:]}"
        elif res and (not res[-1]["converged"]):
            note = f"stopped after the failure at contrast {res[-1]['contrast']:g}"
        elif res and res[-1]["wall"] > cap:
            note = f"stopped: contrast {res[-1]['contrast']:g} took {res[-1]['wall']:.0f} s > {cap:.0f} s"
        # error from the stiffness cap: relative to the largest-contrast converged answer
        conv = [r for r in res if r["converged"] and r.get("P33") is not None]
        ref = max(conv, key=lambda r: r["contrast"]) if conv else None
        for r in res:
            if ref is not None and r.get("P33") is not None and r["converged"]:
                r["P33_rel_error_vs_ref"] = r["P33"] / ref["P33"] - 1.0
        series.append({"discretization": disc, "incompressibility": inc, "cases": res, "killed": killed,
                       "skipped": skipped, "note": note, "reference_contrast": ref["contrast"] if ref else None,
                       "cap": cap, "command": command})
    return {"command": command, "n": cfg["contrast_n"], "strain": cfg["contrast_strain"],
            "increments": cfg["contrast_increments"], "cap": cap, "matrix_mu": MATRIX_MU, "series": series,
            "env": cfg.get("contrast_env", {})}


def _mem_available_bytes():
    with open("/proc/meminfo") as fh:
        for line in fh:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return None


def run_memory(mode, cfg, command, known=()):
    """Every size x physics x scheme; a case that a smaller grid's bytes per voxel predicts to need more
    than 80 % of the available memory is skipped (its row says so) rather than run into the OOM killer."""
    rows = []
    for n in cfg["memory_sizes"]:
        for physics in cfg.get("memory_physics", MEMORY_PHYSICS):
            for disc in ("fe", "fourier"):
                _say(f"[memory] {n}^3 {disc} {physics} ...")
                # this run's smaller grids first: a row kept from an earlier run may predate a saving
                smaller = [[r for r in src if r.get("discretization") == disc and
                            r.get("physics", "mechanics") == physics and r.get("n", n) < n and
                            "bytes_per_voxel_rss" in r] for src in (rows, known)]
                smaller = smaller[0] or smaller[1]
                avail = _mem_available_bytes()
                if smaller and avail:
                    per = max(r["bytes_per_voxel_rss"] for r in smaller)
                    need = per * n ** 3
                    if need > 0.8 * avail:
                        rows.append({"n": n, "discretization": disc, "physics": physics,
                                     "error": f"skipped: {per:.0f} B/voxel (measured at a smaller grid) predicts "
                                              f"{need / 2 ** 30:.1f} GiB, above 80 % of the {avail / 2 ** 30:.1f} "
                                              "GiB available"})
                        _say("  " + rows[-1]["error"])
                        continue
                res, status, err = _run_worker("memory", {"n": n, "discretization": disc, "physics": physics},
                                               timeout=1200)
                if res:
                    r = res[0]
                    rows.append(r)
                    _say(f"  {r['bytes_per_voxel_rss']:.0f} B/voxel (RSS), {r['bytes_per_voxel_tracemalloc']:.0f} "
                         f"B/voxel (tracemalloc), {r['wall']:.0f} s")
                else:
                    rows.append({"n": n, "discretization": disc, "physics": physics, "error": status + ": " + err})
                    _say(f"  failed: {status}\n{err}")
    return {"command": command, "rows": rows}


RUNNERS = {"iteration": run_iteration, "compile": run_compile, "contrast": run_contrast, "memory": run_memory,
           "threads": run_threads}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench core", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (about 10-15 minutes)")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma list of {', '.join(PARTS)}")
    ap.add_argument("--sizes", default=None, help="grid sizes of the iteration part, e.g. 32,64,128")
    ap.add_argument("--memory-sizes", default=None, help="grid sizes of the memory part, e.g. 64,128")
    ap.add_argument("--memory-physics", default=None,
                    help=f"problems of the memory part, comma list of {', '.join(MEMORY_PHYSICS)}")
    ap.add_argument("--physics", default=None, choices=("mechanics", "coupled"),
                    help="iteration part: the mechanical problem (default) or the fully coupled viscous one")
    ap.add_argument("--threads", type=int, default=None,
                    help="iteration part: FFT and numba threads (default: fftmre's defaults)")
    ap.add_argument("--cap", type=float, default=None, help="per-case wall-time cap (s) of the contrast part")
    ap.add_argument("--series", default=None,
                    help=f"contrast part: comma list of {', '.join(SERIES)} (default all; the others are kept)")
    ap.add_argument("--contrasts", default=None,
                    help="contrast part: comma list of contrasts to (re)run, e.g. 8e7 (with --series; the other rows "
                         "of those series are kept)")
    ap.add_argument("--report-only", action="store_true", help="only regenerate bench/CORE.md")
    args = ap.parse_args(argv)
    if args.report_only:
        write_report(_load())
        _say(f"wrote {REPORT}")
        return 0
    mode = "quick" if args.quick else "full"
    cfg = dict(MODES[mode])
    if args.sizes:
        cfg["sizes"] = [int(s) for s in args.sizes.split(",")]
    if args.memory_sizes:
        cfg["memory_sizes"] = [int(s) for s in args.memory_sizes.split(",")]
    if args.memory_physics:
        cfg["memory_physics"] = [s.strip() for s in args.memory_physics.split(",") if s.strip()]
        bad = [s for s in cfg["memory_physics"] if s not in MEMORY_PHYSICS]
        if bad:
            ap.error(f"unknown --memory-physics {bad}; use {', '.join(MEMORY_PHYSICS)}")
    if args.cap:
        cfg["contrast_cap"] = args.cap
    if args.threads:
        cfg["threads"] = args.threads
    if args.physics:
        cfg["physics"] = args.physics
    if args.series:
        cfg["contrast_series"] = [x.strip() for x in args.series.split(",") if x.strip()]
        bad = [x for x in cfg["contrast_series"] if x not in SERIES]
        if bad:
            ap.error(f"unknown series {', '.join(bad)}; use {', '.join(SERIES)}")
    if args.contrasts:
        if not args.series:
            ap.error("--contrasts needs --series")
        try:
            cfg["contrasts"] = sorted(float(x) for x in args.contrasts.split(","))
        except ValueError:
            ap.error(f"--contrasts must be a comma list of numbers, got {args.contrasts!r}")
        if any(c not in CONTRASTS for c in cfg["contrasts"]):
            ap.error(f"--contrasts must be among {', '.join(f'{c:g}' for c in CONTRASTS)}")
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    for p in parts:
        if p not in RUNNERS:
            ap.error(f"unknown part {p!r}; use {', '.join(PARTS)}")
    data = _load()
    data.setdefault("machine", {})
    data["machine"][mode] = _machine()
    for p in parts:
        cmd = "python -m bench core" + (" --quick" if args.quick else "") + f" --parts {p}"
        if os.environ.get("FFTMRE_FFT_PLANNER"):
            cmd = f"FFTMRE_FFT_PLANNER={os.environ['FFTMRE_FFT_PLANNER']} " + cmd
        if p == "iteration" and args.sizes:
            cmd += f" --sizes {args.sizes}"
        if p == "iteration" and args.threads:
            cmd += f" --threads {args.threads}"
        if p == "iteration" and args.physics:
            cmd += f" --physics {args.physics}"
        if p == "memory" and args.memory_sizes:
            cmd += f" --memory-sizes {args.memory_sizes}"
        if p == "memory" and args.memory_physics:
            cmd += f" --memory-physics {args.memory_physics}"
        if p == "contrast" and args.cap:
            cmd += f" --cap {args.cap:g}"
        if p == "contrast" and args.series:
            cmd += f" --series {args.series}"
        if p == "contrast" and args.contrasts:
            cmd += f" --contrasts {args.contrasts}"
        t0 = time.perf_counter()
        if p == "memory":  # rows of smaller grids measured before predict what a bigger one needs
            known = [r for m in ("quick", "full") for r in data.get(m, {}).get("memory", {}).get("rows", [])]
            out = run_memory(mode, cfg, cmd, known)
        else:
            out = RUNNERS[p](mode, cfg, cmd)
        out["elapsed"] = time.perf_counter() - t0
        data = _load()  # merge: another invocation may have written meanwhile
        data.setdefault("machine", {})[mode] = _machine()
        data.setdefault(mode, {})
        if p == "iteration" and mode in data and "iteration" in data[mode] and (args.sizes or args.threads
                                                                                or args.physics):
            # keep the rows (sizes, thread settings) not rerun, with the command that made them
            prev = data[mode]["iteration"]
            tag = args.threads or "default"
            for r in prev.get("rows", []):
                r.setdefault("command", prev.get("command"))
            phys = cfg.get("physics", "mechanics")
            old = [r for r in prev.get("rows", []) if not (r.get("n") in cfg["sizes"]
                                                            and r.get("threads_setting", "default") == tag
                                                            and r.get("physics", "mechanics") == phys)]
            for r in out["rows"]:
                r["command"] = cmd
            out["rows"] = sorted(old + out["rows"], key=lambda r: (r.get("physics", "mechanics"),
                                                                   str(r.get("threads_setting", "default")),
                                                                   r.get("n", 0), r.get("discretization", "")))
            out["command"] = "see the command column"
        if p == "memory" and mode in data and "memory" in data[mode] and (args.memory_sizes or args.memory_physics):
            phys = cfg.get("memory_physics", MEMORY_PHYSICS)
            old = [r for r in data[mode]["memory"].get("rows", [])
                   if r.get("n") not in cfg["memory_sizes"] or r.get("physics", "mechanics") not in phys]
            out["rows"] = sorted(old + out["rows"], key=lambda r: (r.get("n", 0), r.get("physics", "mechanics"),
                                                                   r.get("discretization", "")))
            out["command"] = cmd + (" (other sizes from an earlier run)" if old else "")
        if p == "contrast" and args.series and "contrast" in data[mode]:
            # keep the series not rerun, each with the command and cap that made it
            prev = data[mode]["contrast"]
            kept = []
            for old in prev.get("series", []):
                old.setdefault("cap", prev.get("cap"))
                old.setdefault("command", prev.get("command"))
                if f"{old['discretization']}/{old['incompressibility']}" not in cfg["contrast_series"]:
                    kept.append(old)
            if args.contrasts:
                out["series"] = [_merge_cases(prev, new, cfg["contrasts"]) for new in out["series"]]
            order = {name: i for i, name in enumerate(SERIES)}
            out["series"] = sorted(kept + out["series"],
                                   key=lambda x: order[f"{x['discretization']}/{x['incompressibility']}"])
            out["command"] = "see the commands below the table"
            out["cap"] = None
        data[mode][p] = out
        _save(data)
        write_report(data)
        _say(f"[{p}] done in {out['elapsed']:.0f} s -> {RESULTS}, {REPORT}")
    return 0


# ----------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------

def _f(x, fmt=".3g", none="-"):
    if x is None:
        return none
    try:
        return format(x, fmt)
    except (TypeError, ValueError):
        return str(x)


_table = md_table


def _disc_label(r):
    """The discretization column: the scheme, and the physics when it is not the mechanical problem."""
    return r["discretization"] + (" coupled" if r.get("physics", "mechanics") == "coupled" else "")


def _report_iteration(sec):
    cmds = sorted({r.get("command") or sec["command"] for r in sec["rows"]})
    if len(cmds) == 1:
        L = [f"Command: `{cmds[0]}`", ""]
    else:
        L = ["Commands: " + "; ".join(f"`{c}`" for c in cmds) + " (threads column: `default` rows come from the "
             "command without `--threads`)", ""]
    rows, split_rows, err_rows = [], [], []
    for r in sec["rows"]:
        if "error" in r:
            err_rows.append(f"- {r['n']}^3 {_disc_label(r)}: {r['error'][:300]}")
            continue
        met = "-" if r["n"] < 64 else ("yes" if r["ratio"] <= 1.5 else "**no**")
        rows.append([f"{r['n']}^3", _disc_label(r), str(r.get("threads_setting", "default")),
                     r["fft_components_per_iteration"],
                     _f(r["t_iteration"] * 1e3, ".1f"), _f(r.get("t_per_call_iteration", 0) * 1e3 or None, ".1f"),
                     _f(r["t_fft_floor"] * 1e3, ".1f"),
                     _f(r["ratio"], ".2f"), " / ".join(_f(x, ".2f") for x in r["ratio_all"]),
                     _f(r.get("ratio_cpu"), ".2f"), met,
                     _f(r["t_fft_raw"] * 1e3, ".1f"), _f(r["ratio_raw"], ".2f"),
                     _f(r.get("fft_in_iteration_over_floor"), ".2f"), len(r["fft_misaligned_calls"]),
                     f"{r['fft_threads']}/{r['numba_threads']}", _f(r.get("loadavg", [None])[0], ".1f")])
        s = r["split"]
        tot = r["t_iteration_instrumented"]
        pc = lambda k: f"{s.get(k, 0.0) * 1e3:.1f} ({100 * s.get(k, 0.0) / tot:.0f} %)"  # noqa: E731
        split_rows.append([f"{r['n']}^3", _disc_label(r), str(r.get("threads_setting", "default")),
                           _f(tot * 1e3, ".1f"), pc("fft"), pc("grad_div"),
                           pc("constitutive"), pc("fused"), pc("precond_kernel"), pc("mean"), pc("vector_work"),
                           f"{s.get('operator_glue', 0) * 1e3:.1f} / {s.get('minres_updates', 0) * 1e3:.1f}"])
    L.append(_table(["grid", "disc.", "threads", "FFT comps/it", "t_it (ms)", "t per call / iterations (ms)",
                     "FFT floor (ms)", "ratio", "ratio per round",
                     "ratio (CPU time)", "<= 1.5 met", "raw FFTW (ms)", "ratio vs raw", "FFT in iteration / floor", "misaligned FFT calls",
                     "threads FFT/numba", "load avg"],
                    rows))
    L += ["", "Split of one instrumented iteration (ms, share of the instrumented iteration time; "
          "exclusive times, FFT time taken out of the calls that contain it). The split is of one whole MINRES "
          "call of 5-12 iterations, set-up included (fresh vectors, initial and final residuals), which "
          "lands in `vector work` / `MINRES updates`: at 128^3, 5 iterations, it is most of that column; "
          "t_it above leaves it out.", ""]
    L.append(_table(["grid", "disc.", "threads", "t_it instr. (ms)", "FFTs", "gradient/divergence", "constitutive (tangent)",
                     "fused operator (non-FFT)", "preconditioner kernels", "mean <dP>", "vector work",
                     "glue / MINRES updates"], split_rows))
    L += ["", "`fused operator`: the one-pass tangent action (`fused_apply`: gradient, tangent and divergence "
          "per voxel for fe; the pointwise tangent between the transforms for fourier), which replaces the "
          "separate gradient / tangent / divergence passes when `CellProblem.fused` is set (mechanics; the "
          "unfused path is kept as the reference and for magnetic problems)."]
    roof = []
    for r in sec["rows"]:
        if "error" in r or "roofline_parts" not in r:
            continue
        rp, rb, s = r["roofline_parts"], r["roofline_bytes"], r["split"]
        ms = lambda t: _f(None if t is None else t * 1e3, ".2f")  # noqa: E731
        mb = lambda b: _f(b / 2 ** 20, ".1f")  # noqa: E731
        rl = _streaming_roofline(rp)
        ratio = r["t_iteration"] / rl
        met = "-" if r["n"] < 64 else ("yes" if ratio <= 1.5 else "**no**")
        op = s.get("fused", 0.0) or (s.get("grad_div", 0.0) + s.get("constitutive", 0.0))
        roof.append([f"{r['n']}^3", _disc_label(r), str(r.get("threads_setting", "default")),
                     ms(r["t_iteration"]), ms(rl), _f(ratio, ".2f"), met,
                     ms(rp["fft"]), f"{mb(rb['vectors'])} / {ms(rp['vectors'])}",
                     f"{mb(rb['operator'])} / {ms(rp['operator_stream'])}",
                     f"{mb(rb['precond'])} / {ms(rp['precond_stream'])}", _f(r["bandwidth"] / 1e9, ".1f"),
                     ms(op), _f(op / rp["operator_stream"] if rp["operator_stream"] else None, ".1f"),
                     ms(rp.get("operator_flops_roof")), _f(op / rp["operator_flops_roof"]
                                                          if rp.get("operator_flops_roof") else None, ".1f"),
                     _f(r["t_iteration"] / (rl - rp["operator_stream"] + max(rp["operator_stream"],
                                                                            rp["operator_flops_roof"]))
                        if rp.get("operator_flops_roof") else None, ".2f"),
                     _f(r.get("fma_peak", 0) / 1e9 or None, ".0f"),
                     ms(rp["operator_compute"])])
    if roof:
        L += ["", "Roofline of one iteration (issue #23), every part measured in the same process as t_it: "
              "roofline = FFT floor + (vector + operator + preconditioner streams) / B, B the STREAM-triad "
              "bandwidth of numba on the same thread count (three 128 MB arrays). Streams are counted from the "
              "arrays each kernel reads and writes once: "
              f"MINRES {MINRES_VECTOR_STREAMS} vectors of the unknowns per iteration; the operator its state "
              "(nodal u or per-point F, mu J^-2/3, pressure terms, stored tangents; under a field phi or H and "
              "the magnetic scalars) and its own vector traffic (bench/core.py `_operator_bytes`); the "
              "preconditioner its kernels between the transforms. `operator / its streams`: the operator's "
              "measured non-FFT time (instrumented run) over its stream time: far above 1, the operator is "
              "arithmetic-bound and no memory roofline describes it. `operator arithmetic, small grids`: its "
              "non-FFT time per voxel on two small grids whose data stay in this machine's L3 (12^3 and 20^3, "
              "8^3 and 12^3 coupled; the slope, so the per-call cost drops out) times the voxels: for fe it "
              "exceeds the large grid's own time (short rows cost more per voxel), so it is no lower bound and "
              "is shown for reference only. `operator flop roof`: fe's mechanical operator counted at "
              f"{FE_MECHANICS_FLOPS_PER_VOXEL} flops a voxel (bench/core.py `FE_MECHANICS_FLOPS_PER_VOXEL`) at the "
              "FMA throughput numba reaches in L1 on the same thread count (`FMA peak`, all threads together, measured "
              "in the same process); "
              "`t_it / (roofline with the flop roof)` replaces the operator's stream time by the larger of it "
              "and that roof. `coupled` rows: the fully coupled viscous problem of "
              "bench/studies/coupled_operator.py (paper materials, Hbar = 5 H0, Fbar prescribed: the symmetric "
              "system MINRES solves); under stress-free control GMRES adds its basis traffic, 2 (j + 1) vectors "
              "at iteration j of a cycle. Target: t_it <= 1.5 x roofline at 64^3 and 128^3.", ""]
        L.append(_table(["grid", "disc.", "threads", "t_it (ms)", "roofline (ms)", "t_it / roofline", "<= 1.5 met",
                         "FFT floor (ms)", "vectors (MB / ms)", "operator streams (MB / ms)",
                         "preconditioner streams (MB / ms)", "triad (GB/s)", "operator, measured (ms)",
                         "operator / its streams", "operator flop roof (ms)", "operator / flop roof",
                         "t_it / (roofline with the flop roof)", "FMA peak (GFLOP/s)",
                         "operator arithmetic, small grids (ms)"], roof))
    plan = [[f"{r['n']}^3", r["discretization"] + f" (threads {r.get('threads_setting', 'default')})",
             r.get("planner", "measure"), _f(r["plan_time"], ".2f"),
             "cold (empty wisdom)" if r.get("plan_cold") else "wisdom from the previous row",
             _f(r["build_time"], ".2f"), _f(r["first_evaluate_time"], ".2f")]
            for r in sec["rows"] if "error" not in r]
    L += ["", "FFT planning (plans for 1, 3 and 9 components; FFTW_MEASURE unless the planner column says "
          "otherwise), set-up and first evaluate (s):", ""]
    L.append(_table(["grid", "disc.", "planner", "plan time", "wisdom", "problem build (incl. plans)", "first evaluate"],
                    plan))
    big = [r for r in sec["rows"] if "error" not in r and r["n"] >= 64]
    if big:
        L += ["", "Target ratio <= 1.5 at 64^3 and 128^3: " + "; ".join(
            f"{r['n']}^3 {_disc_label(r)} (threads {r.get('threads_setting', 'default')}) "
            f"{r['ratio']:.2f} {'met' if r['ratio'] <= 1.5 else 'NOT met'}" for r in big) + "."]
        worst = {}
        for r in big:
            s = {k: v for k, v in r["split"].items() if k not in ("operator_glue", "minres_updates")}
            k = max(s, key=s.get)
            worst[(r["n"], _disc_label(r), str(r.get("threads_setting", "default")))] = \
                f"{k} {100 * s[k] / r['t_iteration_instrumented']:.0f} %"
        L += ["", "Largest share of the iteration: " + "; ".join(f"{n}^3 {d} (threads {t}): {v}"
                                                          for (n, d, t), v in worst.items()) + "."]
    if err_rows:
        L += ["", "Failed cases:", ""] + err_rows
    return L


def _report_compile(sec):
    L = [f"Command: `{sec['command']}`", ""]
    rows, coupled = [], []
    for r in sec["rows"]:
        if r.get("physics", "mechanics") == "coupled":
            coupled.append([r["discretization"], r["cache"]] + (
                [r["error"][:200], "", ""] if "error" in r else
                [_f(r["solve"]["first"], ".2f"), _f(r["solve"]["second"], ".2f"),
                 _f(r["total_first_minus_second"], ".2f")]))
            continue
        if "error" in r:
            rows.append([r["discretization"], r["cache"], "error", r["error"][:200], "", "", ""])
            continue
        rows.append([r["discretization"], r["cache"]] +
                    [f"{r[k]['first']:.2f} / {r[k]['second'] * 1e3:.1f} ms" for k in
                     ("evaluate", "apply", "apply_preconditioner")] +
                    [_f(r["total_first_minus_second"], ".2f"), _f(r["build"], ".2f")])
    L.append(_table(["disc.", "numba cache", "evaluate first (s) / second", "apply first / second",
                     "preconditioner first / second", "first - second total (s)", "build (s)"], rows))
    L += ["", "`empty`: NUMBA_CACHE_DIR set to a fresh directory (true compile; fe and fourier run in separate "
          "processes, so each pays for every kernel it uses). `warm`: the normal on-disk cache (load time).", ""]
    if coupled:
        L += ["The fully coupled viscous path (magnetic and coupled kernels, GMRES, the stress measure's "
              "derivative): first and second whole solve of stress-free SC 20 % under a 20 mT ramp, paper "
              "materials, 8^3, one increment, one thread.", ""]
        L.append(_table(["disc.", "numba cache", "first solve (s)", "second solve (s)", "first - second (s)"],
                        coupled))
        L.append("")
    return L


def _report_contrast(sec):
    from fftmre.discretization.fe.particle_split import SPLIT_MIN_RATIO
    L = [f"Command: `{sec['command']}`" if sec.get("cap") is not None else "Commands: below the table.", "",
         f"SC lattice 20 %, {sec['n']}^3 voxels, matrix mu = {sec['matrix_mu']:g} Pa, both phases incompressible, "
         f"uniaxial compression {100 * sec['strain']:.0f} % in {sec['increments']} increment(s), tol 1e-8, "
         f"max_krylov 3000 raised up to 4x after a capped solve that was still converging (solve's default "
         "krylov_growth 4; `bound`: the last bound, `fixed` for rows run before the bound could grow), "
         f"max_cutbacks 2, per-case cap {_caps(sec)} (a series stops after a failure or a "
         "case over the cap). P33 error = P33(contrast) / P33(largest converged contrast of the series) - 1. "
         f"Environment of the solve processes: {sec.get('env') or 'default (all cores)'}.", ""]
    rows = []
    for s in sec["series"]:
        first = len(rows)
        for r in s["cases"]:
            rows.append([s["discretization"], s["incompressibility"], f"{r['contrast']:.0e}",
                         "yes" if r["converged"] else "**no**", _f(r.get("newton"), "d"), _f(r.get("krylov"), "d"),
                         _f(r.get("cutbacks"), "d"), _f(r.get("wall"), ".1f"), _f(r.get("P33"), ".5g"),
                         _f(r.get("P33_rel_error_vs_ref"), ".2e"), _f(r.get("max_J_error"), ".1e"),
                         _f(r.get("krylov_cap"), "d") if "krylov_cap" in r else f"{r.get('max_krylov', 3000)} fixed"])
        kills = s.get("kills") or ({f"{s['killed']:g}": s.get("cap") or sec["cap"]} if s["killed"] is not None
                                   else {})
        for c, cap in sorted(kills.items(), key=lambda kv: float(kv[0])):
            rows.append([s["discretization"], s["incompressibility"], f"{float(c):.0e}", "**killed (cap)**",
                         "", "", "", f"> {cap:.0f}", "", "", "", ""])
        for c in s["skipped"]:
            plain = s["incompressibility"].endswith("+split") and c < SPLIT_MIN_RATIO  # the split is off there
            rows.append([s["discretization"], s["incompressibility"], f"{c:.0e}",
                         f"as `mixed` (no split below {SPLIT_MIN_RATIO:.0e})" if plain else "skipped",
                         "", "", "", "", "", "", "", ""])
        rows[first:] = sorted(rows[first:], key=lambda row: float(row[2]))
    L.append(_table(["disc.", "incompr.", "contrast", "converged", "Newton", "Krylov", "cut-backs", "wall (s)",
                     "P33 (Pa)", "P33 error vs ref", "max abs(J-1)", "bound"], rows))
    # logarithmic growth = a bounded Krylov increase per decade of contrast
    growth = []
    by_name = {f"{s['discretization']}/{s['incompressibility']}": s for s in sec["series"]}
    for s in sec["series"]:
        ok = [r for r in s["cases"] if r["converged"] and r.get("krylov") is not None]
        name = f"{s['discretization']}/{s['incompressibility']}"
        lent = ""
        if name.endswith("+split") and name[:-len("+split")] in by_name:
            # below the threshold the split series is the plain one: its whole range, those rows lent
            low = [r for r in by_name[name[:-len("+split")]]["cases"] if r["converged"] and r.get("krylov")
                   is not None and r["contrast"] < SPLIT_MIN_RATIO and r["contrast"] in s["skipped"]]
            if low:
                ok = sorted(low + ok, key=lambda r: r["contrast"])
                lent = f", the rows below {SPLIT_MIN_RATIO:.0e} from {name[:-len('+split')]}"
        if len(ok) >= 3:
            steps = [f"{(b['krylov'] - a['krylov']) / math.log10(b['contrast'] / a['contrast']):+.0f}"
                     for a, b in zip(ok, ok[1:])]
            growth.append(f"- {name} ({ok[0]['contrast']:.0e} to {ok[-1]['contrast']:.0e}{lent}): "
                          f"{', '.join(steps)}")
    if any(s["incompressibility"].endswith("+split") for s in sec["series"]):
        L += ["", "`mixed+split`: the same with `particle_split=True`, which leaves the preconditioner plain below "
                  f"a particle/matrix ratio of {SPLIT_MIN_RATIO:.0e} (its rows there would repeat `mixed`)."]
    if growth:
        L += ["", "Krylov increase per decade of contrast between consecutive converged rows (the target, growth "
                  "no faster than logarithmic, is a bounded increase per decade):", ""] + growth
    notes = []
    for s in sec["series"]:
        if s["note"]:
            notes.append(f"- {s['discretization']}/{s['incompressibility']}: {s['note']}")
        for r in s["cases"]:
            if not r["converged"] and r.get("error"):
                notes.append(f"- {s['discretization']}/{s['incompressibility']} contrast {r['contrast']:g}: "
                             f"`{r['error'][:400]}`")
    if notes:
        L += ["", "Failures and stops:", ""] + notes
    cmds = {s.get("command") for s in sec["series"] if s.get("command")}
    if len(cmds) > 1 or sec.get("cap") is None:
        L += ["", "Commands of the series (rows from separate runs: their contrast, command and cap):", ""]
        for s in sec["series"]:
            name = f"{s['discretization']}/{s['incompressibility']}"
            if s.get("command"):
                L.append(f"- {name}: `{s['command']}`")
            else:
                for r in s["cases"]:
                    L.append(f"- {name} {r['contrast']:.0e}: `{r.get('command')}` (cap {r.get('cap'):.0f} s)")
    return L


def _caps(sec):
    """The per-case cap of a contrast section, per series when they differ."""
    if any(s.get("cap") is None and sec.get("cap") is None for s in sec["series"]):
        return "as listed under the table"
    caps = {s.get("cap") or sec["cap"] for s in sec["series"]}
    if len(caps) == 1:
        return f"{caps.pop():.0f} s"
    return ", ".join(f"{s['discretization']}/{s['incompressibility']} {s.get('cap') or sec['cap']:.0f} s"
                     for s in sec["series"])


def _report_memory(sec):
    L = [f"Command: `{sec['command']}`", "",
         "Peak RSS (getrusage ru_maxrss) after the solve minus VmRSS before it, in a fresh process after a tiny "
         "warm-up solve (kernels loaded); tracemalloc peak counts numpy/pyFFTW arrays only. mechanics: the 5 % "
         "uniaxial compression at contrast 1e3; magnetics: the particles magnetizable (chi = 30, mu0 ms = 2.5 T), "
         "b = 15 mT, stress free; viscous: the paper's Maxwell branch in the matrix (dt = 0.02 s); coupled: both "
         "(the fully coupled viscous problem). Each solve is bounded to one Newton iteration (Krylov capped at 20 "
         "iterations, line search included) and then stopped (every work array of a solve is allocated in its "
         "first Newton iteration). Target (issue #8): <= 1.5 kB per voxel for the fully coupled viscous problem.", ""]
    rows = []
    for r in sec["rows"]:
        phys = r.get("physics", "mechanics")
        if "error" in r:
            rows.append([f"{r['n']}^3", r["discretization"], phys, "error", r["error"][:200], "", "", ""])
            continue
        rows.append([f"{r['n']}^3", r["discretization"], phys, _f(r["rss_increase_bytes"] / 2 ** 20, ".0f"),
                     _f(r["bytes_per_voxel_rss"], ".0f"), _f(r["bytes_per_voxel_tracemalloc"], ".0f"),
                     _f(r["wall"], ".0f"), "completed" if r["solve_completed"] else "stopped at the bound"])
    L.append(_table(["grid", "disc.", "physics", "RSS increase (MiB)", "bytes/voxel (RSS)",
                     "bytes/voxel (tracemalloc)", "solve wall (s)", "solve"], rows))
    L += ["", "The bound caps the GMRES restart at 20 (its M-orthonormal basis V: 21 vectors of 5 doubles per "
          "voxel, 0.84 kB); an unbounded solve restarts after max(40, 256 MB / (8 bytes x unknowns)) iterations, "
          "so at 128^3 its basis alone is 1.6 kB per voxel. The stored viscous tangents are float32. Every "
          "array, with its bytes per voxel from the code, and what would bring the problem under 1.5 kB: "
          "bench/studies/MEMORY.md."]
    big = [r for r in sec["rows"] if r.get("breakdown") and r.get("physics") == "coupled"]
    if big:
        largest = {}
        for r in big:  # per discretization its largest grid measured
            largest[r["discretization"]] = max(largest.get(r["discretization"], 0), r["n"])
        L += ["", "Where the bytes of the fully coupled viscous problem are ("
              + ", ".join(f"{d} {n}^3" for d, n in sorted(largest.items()))
              + "; live numpy/pyFFTW arrays at the 15th operator call, inside the Krylov solve; place = allocating "
              "line <- its caller, code = the caller's line):", ""]
        for r in big:
            if r["n"] != largest[r["discretization"]]:
                continue
            brows = []
            for entry in r["breakdown"][:10]:
                code = entry[2] if len(entry) > 2 else ""
                brows.append([r["discretization"], entry[0], _f(entry[1], ".0f"), f"`{code[:90]}`" if code else ""])
            L.append(_table(["disc.", "place", "B/voxel", "code"], brows))
            L.append("")
    return L


def write_report(data):
    L = ["# fftmre core benchmarks", "",
         "Generated by `bench/core.py` from `bench/results/core.json` "
         "(regenerate with `python -m bench core --report-only`). The machine is shared and noisy (2 cores): "
         "compare the ratios, which are measured within one run, rather than absolute times.", ""]
    for mode in ("quick", "full"):
        if mode not in data:
            continue
        m = data.get("machine", {}).get(mode, {})
        L += [f"## {mode} mode", "",
              f"Machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores; Python {m.get('python')}, numpy "
              f"{m.get('numpy')}, numba {m.get('numba')}, pyFFTW {m.get('pyfftw')}; fftmre commit {m.get('commit')}"
              f"{' (fftmre/ has uncommitted changes)' if m.get('fftmre_dirty') else ''}; last run {m.get('date')}.",
              ""]
        sec = data[mode]
        if "iteration" in sec:
            L += ["### 1. Time per Krylov iteration over the time of its FFTs", "",
                  "SC 20 %, contrast 1e3, incompressible, mixed formulation (MINRES), state: homogeneous isochoric "
                  "10 % compression plus a small random displacement, evaluated once. t_it = steady-state time "
                  "per iteration of `minres` with rtol = 0 (each: `apply`, `apply_preconditioner`, vector "
                  "updates), from its first to its last operator call: the per-call set-up (fresh vectors, the "
                  "initial and final true residuals), which a solve of hundreds of iterations amortizes, is left "
                  "out (rows measured before this change, without a `t per call` value, include it). FFT floor = the same sequence "
                  "of `grid.rfft`/`irfft` calls (recorded during one iteration, same component counts) on "
                  "aligned buffers; raw FFTW = the same plans' `execute()` without pyFFTW's call overhead and "
                  "inverse normalisation. Median of 3 interleaved rounds. Target: ratio <= 1.5 at 64^3 and 128^3. "
                  "`ratio (CPU time)`: the same two runs timed in process CPU time, which other jobs on the "
                  "machine do not inflate: the reliable figure on one thread (with 2 threads it also counts the "
                  "time a thread spins waiting for the other).",
                  ""]
            L += _report_iteration(sec["iteration"]) + [""]
        if "compile" in sec:
            L += ["### Numba compile time (first call vs second call, 16^3)", ""]
            L += _report_compile(sec["compile"]) + [""]
        if "contrast" in sec:
            L += ["### 2. Iterations and wall time versus stiffness contrast", ""]
            L += _report_contrast(sec["contrast"]) + [""]
        if "memory" in sec:
            L += ["### 3. Memory per voxel", ""]
            L += _report_memory(sec["memory"]) + [""]
        if "threads" in sec:
            L += ["### 4. Two threads against one", ""]
            L += _report_threads(sec["threads"]) + [""]
    with open(REPORT, "w") as fh:
        fh.write("\n".join(L) + "\n")
