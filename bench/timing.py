"""Where the time goes, scaling, memory and compile time (issue #8 items 3 and 5).

    python -m bench.timing --quick                  # every part, small sizes
    python -m bench.timing                          # full mode (64^3 split, 128^3 ratio, 64^3 memory)
    python -m bench.timing --quick --parts split,memory

Parts
-----
split     one instrumented solve per case: exclusive wall time of FFTs (Grid.rfft/irfft),
          gradient/divergence/mean (the discretization), constitutive kernels (MechanicsModel.stress /
          tangent_apply without the return map), the viscous return map (isochoric_branch), magnetic
          kernels (MagneticModel.evaluate / tangent_apply), preconditioner kernels, Krylov vector work
          (minres/cg/gmres outside A and M), operator glue (CellProblem.evaluate/apply/
          apply_preconditioner outside their callees), Newton glue (line search, norms), I/O (fields
          and checkpoint of every increment written to HDF5 with fftmre.output.ResultWriter) and the
          rest of the time loop. Shares of the solve time per increment.
ratio     time per Krylov iteration over the FFT floor (bench/core.py's iteration_case: MINRES with
          rtol 0 on the 10 % compressed SC 20 % state at contrast 1e3; the same FFT calls alone on
          aligned buffers), 32^3 and 64^3 (128^3 full), fe and fourier, default threads (2 from
          32^3 on), and on 1 thread at 64^3 (and 128^3 full).
scaling   time per increment and per Krylov iteration versus n (16..48, 96 full) on 1 and 2 threads
          (SC 20 %, contrast 1e1, 1 % compression, tol 1e-6); fitted exponent of N = n^3.
blas      the same solve with numpy's OpenBLAS left multi-threaded (its default) and single-threaded:
          Krylov dot products are numpy calls, and their threads fight numba's and FFTW's.
memory    peak RSS increase per voxel of a bounded solve (one Newton iteration, 20 Krylov
          iterations), fresh subprocess per case: mechanics, + magnetics (b = 15 mT), + viscosity,
          + both (the fully coupled viscous problem); fe and fourier, 32^3 (64^3 full).
compile   numba compile time: a tiny solve in a process with an empty NUMBA_CACHE_DIR, first vs
          second call, for mechanics and for the fully coupled viscous problem; FFT plan time and
          set-up time of the solves (Result.info) are reported by every part beside the solve time.

Workers run with OPENBLAS_NUM_THREADS=1 (see bench/accuracy.py) except in the blas part.
Results: bench/results/timing.json.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

from .accuracy import BENCH_ENV, emit, run_case, run_parts, say

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results", "timing.json")
PARTS = ("split", "ratio", "scaling", "blas", "memory", "compile")
MODES = {
    "quick": dict(split_cases=[(32, "fe", "mechanics"), (32, "fourier", "mechanics"), (32, "fe", "viscous"),
                               (16, "fe", "coupled"), (16, "fourier", "coupled")],
                  ratio_sizes=[32, 64], ratio_one_thread=[64, 128], scaling_sizes=[16, 32, 48], scaling_threads=[1, 2],
                  blas_sizes=[24], memory_n=32, cap=600.0),
    "full": dict(split_cases=[(64, "fe", "mechanics"), (64, "fourier", "mechanics"), (32, "fe", "viscous"),
                              (32, "fourier", "viscous"), (24, "fe", "coupled"), (24, "fourier", "coupled")],
                 ratio_sizes=[32, 64, 128], ratio_one_thread=[64, 128], scaling_sizes=[16, 24, 32, 48, 64], scaling_threads=[1, 2],
                 blas_sizes=[24, 48, 64], memory_n=64, cap=1800.0),
}
PHYSICS = ("mechanics", "magnetics", "viscous", "coupled")


def _problem(n, physics, contrast=1e1, strain=0.01):
    """(rve, materials, steps) of a standard increment for each physics combination."""
    import fftmre
    from .accuracy import _materials, _sc, _uniaxial
    rve = _sc(n)
    mag = physics in ("magnetics", "coupled")
    visc = physics in ("viscous", "coupled")
    mats = _materials(contrast, chi=30.0 if mag else 0.0, viscous=visc)
    if mag:
        steps = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]],
                             b=[0, 0, 0.015], duration=0.02, increments=1)]
    else:
        steps = _uniaxial(strain, increments=1, duration=0.02)
    return rve, mats, steps


# ----------------------------------------------------------------------------------------------
# split: exclusive time per category of one instrumented solve
# ----------------------------------------------------------------------------------------------

def case_split(spec):
    import numpy as np
    import fftmre
    from fftmre.discretization.fe import TrilinearFE
    from fftmre.discretization.fourier import FourierCollocation
    from fftmre.discretization.base import Discretization
    from fftmre.grid import Grid
    from fftmre.materials import model as model_mod
    from fftmre.materials.magnetic_model import MagneticModel
    from fftmre.materials.model import MechanicsModel
    from fftmre.output import ResultWriter
    from fftmre.preconditioner import MagneticPreconditioner, MechanicalPreconditioner
    from fftmre.solver import increment, stepping
    from fftmre.solver.increment import CellProblem
    from .accuracy import _warmup
    from .core import _Profiler
    n, disc, physics = spec["n"], spec["disc"], spec["physics"]
    _warmup(disc, magnetic=physics in ("magnetics", "coupled"), viscous=physics in ("viscous", "coupled"))
    rve, mats, steps = _problem(n, physics, contrast=spec.get("contrast", 1e1))
    prof = _Profiler()
    patches = []

    def patch(owner, name, cat):
        if name not in vars(owner):  # inherited: patch on the subclass that is used
            orig = getattr(owner, name)
        else:
            orig = vars(owner)[name]
        patches.append((owner, name, vars(owner).get(name, None), name in vars(owner)))
        setattr(owner, name, prof.wrap(cat, orig))

    patch(Grid, "rfft", "fft")
    patch(Grid, "irfft", "fft")
    for cls in (TrilinearFE, FourierCollocation):
        patch(cls, "gradient", "grad_div")
        patch(cls, "divergence", "grad_div")
    patch(Discretization, "mean", "grad_div")
    patch(MechanicsModel, "stress", "constitutive")
    patch(MechanicsModel, "tangent_apply", "constitutive")
    patch(model_mod.vb, "isochoric_branch", "return_map")
    patch(MagneticModel, "evaluate", "magnetic_kernels")
    patch(MagneticModel, "tangent_apply", "magnetic_kernels")
    patch(MechanicalPreconditioner, "apply_u", "precond_kernels")
    patch(MechanicalPreconditioner, "apply_p", "precond_kernels")
    patch(MagneticPreconditioner, "apply", "precond_kernels")
    patch(CellProblem, "evaluate", "operator_glue")
    patch(CellProblem, "apply", "operator_glue")
    patch(CellProblem, "apply_preconditioner", "operator_glue")
    patch(increment, "minres", "krylov_vector_work")
    patch(increment, "cg", "krylov_vector_work")
    patch(increment, "gmres", "krylov_vector_work")
    patch(stepping, "newton_solve", "newton_glue")

    tmp = tempfile.mkdtemp(prefix="fftmre-bench-io-")
    path = os.path.join(tmp, "run.h5")
    import h5py
    with h5py.File(path, "w") as f:  # the groups ResultWriter.snapshot/checkpoint write into
        f.create_group("history")
        f.create_group("fields")
        f.create_group("checkpoint")
        f.create_group("solver")
        g = f.create_group("rve")
        g.create_dataset("phase", data=np.asarray(rve.phase))
        g.attrs["size"] = np.asarray(rve.size, float)
    writer = ResultWriter(path)

    def write_io(result, k):
        writer.snapshot(k, float(result.time[-1]), result.current_fields())
        writer.checkpoint(result.checkpoint())

    io_cb = prof.wrap("io", write_io)
    t0 = time.perf_counter()
    err = ""
    try:
        res = fftmre.solve(rve, mats, steps, discretization=disc, tol=spec.get("tol", 1e-6), max_krylov=5000,
                           on_increment=io_cb, max_cutbacks=2)
    except fftmre.ConvergenceError as e:
        res, err = e.result, str(e)[:300]
    total = time.perf_counter() - t0
    for owner, name, orig, own in patches:
        if own:
            setattr(owner, name, orig)
        else:
            delattr(owner, name)
    io_bytes = os.path.getsize(path)
    shutil.rmtree(tmp, ignore_errors=True)
    setup = res.info.get("setup_time") or 0.0
    split = dict(prof.excl)
    # the rest: grid/plan/model set-up (its first evaluate is in the categories above), the time loop
    accounted = sum(split.values())
    split["setup_and_loop_rest"] = max(total - accounted, 0.0)
    n_inc = max(1, int(res.n_increments))
    emit({"n": n, "disc": disc, "physics": physics, "total": total, "setup_time": setup,
          "plan_time": res.info.get("plan_time"), "solve_time": total - setup, "increments": n_inc,
          "newton": int(np.sum(res.newton_iterations)), "krylov": int(np.sum(res.krylov_iterations)),
          "split": split, "calls": dict(prof.calls), "io_bytes": io_bytes, "error": err,
          "threads": res.info.get("threads"), "contrast": spec.get("contrast", 1e1)})


# ----------------------------------------------------------------------------------------------
# ratio (bench/core.py's measurement), scaling, blas
# ----------------------------------------------------------------------------------------------

def case_ratio(spec):
    from .core import iteration_case
    r = iteration_case(spec["n"], spec["disc"], threads=spec.get("threads"))
    emit(r)


def case_scaling(spec):
    import numba
    from .accuracy import _timed_solve, _warmup
    _warmup(spec["disc"])
    for n in spec["sizes"]:
        rve, mats, steps = _problem(n, "mechanics")
        threads = spec["threads"]
        res, rec = _timed_solve(rve, mats, steps, discretization=spec["disc"], tol=1e-6, threads=threads,
                                max_krylov=5000)
        rec.update(n=n, disc=spec["disc"], threads_requested=threads, numba_threads_config=numba.config.NUMBA_NUM_THREADS,
                   t_krylov=rec["solve_time"] / max(rec["krylov"], 1), blas=os.environ.get("OPENBLAS_NUM_THREADS", "default"))
        emit(rec)


# ----------------------------------------------------------------------------------------------
# memory
# ----------------------------------------------------------------------------------------------

def _vmrss_kb():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def case_memory(spec):
    import gc
    import resource
    import tracemalloc
    import fftmre
    from .accuracy import _warmup
    n, disc, physics = spec["n"], spec["disc"], spec["physics"]
    _warmup(disc, magnetic=physics in ("magnetics", "coupled"), viscous=physics in ("viscous", "coupled"))
    rve, mats, steps = _problem(n, physics, contrast=1e2)
    gc.collect()
    rss0 = _vmrss_kb()
    tracemalloc.start()
    t0 = time.perf_counter()
    done = True
    try:
        fftmre.solve(rve, mats, steps, discretization=disc, tol=1e-8, max_newton=1, max_krylov=20, max_cutbacks=0)
    except fftmre.ConvergenceError:
        done = False
    wall = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    nv = n ** 3
    emit({"n": n, "disc": disc, "physics": physics, "voxels": nv, "rss_before_kb": rss0, "hwm_after_kb": hwm,
          "bytes_per_voxel_rss": (hwm - rss0) * 1024 / nv, "bytes_per_voxel_tracemalloc": peak / nv,
          "wall": wall, "solve_completed": done})


# ----------------------------------------------------------------------------------------------
# compile
# ----------------------------------------------------------------------------------------------

def case_compile(spec):
    import fftmre
    from .accuracy import _timed_solve
    disc = spec["disc"]
    out = {"disc": disc, "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR", "")}
    t_imp = time.perf_counter()
    for physics in ("mechanics", "coupled"):
        rve, mats, steps = _problem(8, physics)
        for label in ("first", "second"):
            _, rec = _timed_solve(rve, mats, steps, discretization=disc, tol=1e-5, max_cutbacks=1)
            out[f"{physics}_{label}"] = rec["wall"]
            out[f"{physics}_{label}_setup"] = rec["setup_time"]
            out[f"{physics}_{label}_plan"] = rec["plan_time"]
        out[f"{physics}_compile"] = out[f"{physics}_first"] - out[f"{physics}_second"]
    out["total_wall"] = time.perf_counter() - t_imp
    out["fftmre_version"] = fftmre.__version__
    emit(out)


CASES = {"split": case_split, "ratio": case_ratio, "scaling": case_scaling, "memory": case_memory,
         "compile": case_compile}


# ----------------------------------------------------------------------------------------------
# orchestration
# ----------------------------------------------------------------------------------------------

def _run(kind, spec, cap, env=None):
    say(f"[{kind}] {json.dumps(spec)} {env or ''} ...")
    res, status, err, el = run_case("bench.timing", kind, spec, cap, env=env)
    if status != "ok":
        say(f"   {status}: {err[-400:]}")
    return res, status, err, el


def run_split(cfg):
    rows = []
    for n, disc, physics in cfg["split_cases"]:
        res, status, err, el = _run("split", {"n": n, "disc": disc, "physics": physics, "tol": 1e-6}, cfg["cap"])
        for r in res:
            tot = r["total"]
            say(f"   solve {tot:.1f} s (set-up {r['setup_time']:.2f} s), Newton {r['newton']}, Krylov {r['krylov']}: " +
                ", ".join(f"{k} {100 * v / max(tot, 1e-12):.0f} %" for k, v in sorted(r["split"].items(), key=lambda kv: -kv[1])))
        rows += res or [{"n": n, "disc": disc, "physics": physics, "error": f"{status}: {err[-300:]}"}]
    return {"rows": rows, "problem": "SC 20 %, contrast 1e1, tol 1e-6, one increment: mechanics / viscous = 1 % "
                                     "compression (the paper's viscous matrix, dt = 0.02 s); coupled = b 15 mT, "
                                     "stress free, viscous matrix"}


def run_ratio(cfg):
    rows = []
    cases = [(n, None) for n in cfg["ratio_sizes"]] + [(n, 1) for n in cfg.get("ratio_one_thread", [])]
    for n, threads in cases:
        for disc in ("fe", "fourier"):
            spec = {"n": n, "disc": disc}
            if threads:
                spec["threads"] = threads
            res, status, err, el = _run("ratio", spec, cfg["cap"])
            for r in res:
                say(f"   t_it {1e3 * r['t_iteration']:.1f} ms, FFT floor {1e3 * r['t_fft_floor']:.1f} ms, "
                    f"ratio {r['ratio']:.2f}")
            rows += res or [{"n": n, "discretization": disc, "error": f"{status}: {err[-300:]}"}]
    return {"rows": rows}


def run_scaling(cfg):
    rows = []
    for disc in ("fe", "fourier"):
        for t in cfg["scaling_threads"]:
            sizes = [n for n in cfg["scaling_sizes"]]
            res, status, err, el = _run("scaling", {"disc": disc, "sizes": sizes, "threads": t}, cfg["cap"])
            for r in res:
                say(f"   {r['n']}^3 threads {t}: {r['time_per_increment']:.2f} s/increment, Krylov {r['krylov']}, "
                    f"{1e3 * r['t_krylov']:.1f} ms/Krylov")
            rows += res
            if status != "ok":
                rows.append({"disc": disc, "threads_requested": t, "error": f"{status}: {err[-300:]}"})
    return {"rows": rows, "problem": "SC 20 %, incompressible, contrast 1e1, 1 % compression, one increment, tol 1e-6"}


def run_blas(cfg):
    rows = []
    for label, env in (("single-threaded OpenBLAS", {}), ("default OpenBLAS threads", {"OPENBLAS_NUM_THREADS": None})):
        for disc in ("fe", "fourier"):
            res, status, err, el = _run("scaling", {"disc": disc, "sizes": cfg["blas_sizes"], "threads": None},
                                        cfg["cap"], env=env)
            for r in res:
                r["blas_setting"] = label
                say(f"   {label} {disc} {r['n']}^3: {r['time_per_increment']:.2f} s/increment, "
                    f"{1e3 * r['t_krylov']:.1f} ms/Krylov")
            rows += res
    return {"rows": rows}


def run_memory(cfg):
    rows = []
    for disc in ("fe", "fourier"):
        for physics in PHYSICS:
            res, status, err, el = _run("memory", {"n": cfg["memory_n"], "disc": disc, "physics": physics}, cfg["cap"])
            for r in res:
                say(f"   {r['bytes_per_voxel_rss']:.0f} B/voxel (RSS), {r['bytes_per_voxel_tracemalloc']:.0f} (tracemalloc)")
            rows += res or [{"n": cfg["memory_n"], "disc": disc, "physics": physics, "error": f"{status}: {err[-300:]}"}]
    return {"rows": rows}


def run_compile(cfg):
    rows = []
    for disc in ("fe", "fourier"):
        tmp = tempfile.mkdtemp(prefix="fftmre-bench-numba-")
        try:
            res, status, err, el = _run("compile", {"disc": disc}, cfg["cap"], env={"NUMBA_CACHE_DIR": tmp})
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        for r in res:
            r["cache"] = "empty"
            say(f"   compile: mechanics {r['mechanics_compile']:.1f} s, coupled viscous {r['coupled_compile']:.1f} s")
        rows += res or [{"disc": disc, "error": f"{status}: {err[-300:]}"}]
        res, status, err, el = _run("compile", {"disc": disc}, cfg["cap"])
        for r in res:
            r["cache"] = "warm"
            say(f"   cache load: mechanics {r['mechanics_compile']:.1f} s, coupled viscous {r['coupled_compile']:.1f} s")
        rows += res
    return {"rows": rows}


RUNNERS = {"split": run_split, "ratio": run_ratio, "scaling": run_scaling, "blas": run_blas, "memory": run_memory,
           "compile": run_compile}


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "_case":
        CASES[argv[1]](json.loads(argv[2]))
        return 0
    ap = argparse.ArgumentParser(prog="python -m bench.timing", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--parts", default=",".join(PARTS))
    args = ap.parse_args(argv)
    return run_parts(ap, args, "timing", RESULTS, RUNNERS, PARTS, MODES["quick" if args.quick else "full"],
                     env=lambda p: dict(BENCH_ENV) if p != "blas" else "see rows")


if __name__ == "__main__":
    sys.exit(main())
